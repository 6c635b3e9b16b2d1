// softmax.wgsl: numerically stable softmax over one axis (max subtracted before exp), for any
// strided layout: element (o, a) of row o = (o1, o0) = (o / outer_div, o % outer_div) sits at
// off + o1 * stride1 + o0 * stride0 + a * axis_stride. Depth bins of a pixel (stride1 = channels)
// and the two-way class pairs of a BEV map (outer_div = classes, stride0 = 2) both fit.
// One invocation per row; in place allowed.

struct SoftmaxParams {
    outer: u32,
    outer_div: u32,
    stride0: u32,
    stride1: u32,
    len: u32,
    axis_stride: u32,
    in_off: u32,
    out_off: u32,
}

// outer_div and len as specialisation constants: a division by a constant is a multiply and a
// shift, a division by a uniform value is scalarised per lane on llvmpipe.
override OUTER_DIV: u32 = 1u;
override LEN: u32 = 2u;

@group(0) @binding(0) var<uniform> sm: SoftmaxParams;
// PAIRS4: two-way softmaxes of consecutive channel pairs (LEN 2, stride0 2, axis stride 1)
// whose rows start whole vec4s (stride1, offsets multiples of 4, OUTER_DIV even): one
// invocation per vec4 = two pairs, one load and one store (the generic loop makes three
// passes of loads per row, each a lane loop on llvmpipe). The same operations in the same order.
override PAIRS4: u32 = 0u;

@group(0) @binding(1) var<storage, read_write> sm_x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> sm_y: array<vec4<f32>>;

fn xs(i: u32) -> f32 {
    return sm_x[i >> 2u][i & 3u];
}

fn pair2(a: f32, b: f32) -> vec2<f32> {
    let m = max(max(-3.4028235e38, a), b);
    let s = (0.0 + exp(a - m)) + exp(b - m);
    let inv = 1.0 / s;
    return vec2<f32>(exp(a - m) * inv, exp(b - m) * inv);
}

@compute @workgroup_size(64)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>) {
    let o = gid.x + gid.y * 65535u * 64u;
    if (PAIRS4 != 0u) {
        if (2u * o >= sm.outer) { return; }
        // max(.., 1): the expression must stay valid when OUTER_DIV is 1 (the generic path).
        let half = max(OUTER_DIV / 2u, 1u);
        let q = ((o / half) * sm.stride1 + (o % half) * 4u) >> 2u;
        let v = sm_x[(sm.in_off >> 2u) + q];
        sm_y[(sm.out_off >> 2u) + q] = vec4<f32>(pair2(v.x, v.y), pair2(v.z, v.w));
        return;
    }
    if (o >= sm.outer) { return; }
    let base = (o / OUTER_DIV) * sm.stride1 + (o % OUTER_DIV) * sm.stride0;
    var m = -3.4028235e38;
    for (var a = 0u; a < LEN; a++) {
        m = max(m, xs(sm.in_off + base + a * sm.axis_stride));
    }
    var s = 0.0;
    for (var a = 0u; a < LEN; a++) {
        s += exp(xs(sm.in_off + base + a * sm.axis_stride) - m);
    }
    let inv = 1.0 / s;
    for (var a = 0u; a < LEN; a++) {
        let v = exp(xs(sm.in_off + base + a * sm.axis_stride) - m) * inv;
        let i = sm.out_off + base + a * sm.axis_stride;
        sm_y[i >> 2u][i & 3u] = v;
    }
}

// softmax_maps: the M maps' two-way softmax (PAIRS4 layout, exactly the class pairs of
// SoftmaxParams::class_pairs with four classes) fused with the planner's map packing: besides
// M it writes the packed words (map_pack.wgsl) and the non-finite count of M, so that the
// planner needs no pass of its own over M. The probabilities are the ones `softmax` computes
// (pair2, same order); invocation g takes the runs g, g + n_inv, .. of PACK_RUN cells (RUNS_PER
// of them, n_inv = ceil(cells / (PACK_RUN * RUNS_PER))), each walked right to left so that the
// right neighbour's 1 - p_drivable is at hand (one two-float load and a pair2 per run).
@group(0) @binding(3) var<storage, read_write> sm_packed: array<u32>;
@group(0) @binding(4) var<storage, read_write> sm_bad: array<f32>;

fn sm_store(cell: u32, vp: u32, nd: u32) {
    let d = pack_dst(cell);
    sm_packed[d.w0] = vp;
    sm_packed[d.w1] = select(vp, 0u, d.first_col);
    sm_packed[d.w2] = select(vp, 0u, d.first_row);
    sm_packed[d.w3] = select(vp, 0u, d.first_col || d.first_row);
    sm_packed[d.w4] = nd;
    sm_packed[d.w5] = select(nd, 0u, d.first_row);
}

@compute @workgroup_size(64)
fn softmax_maps(@builtin(global_invocation_id) gid: vec3<u32>) {
    let g = gid.x + gid.y * 65535u * 64u;
    // Four class pairs per cell.
    let n_runs = sm.outer / (4u * PACK_RUN);
    let n_inv = (n_runs + RUNS_PER - 1u) / RUNS_PER;
    if (g >= n_inv) { return; }
    let xo = sm.in_off >> 2u;
    let yo = sm.out_off >> 2u;
    let st = sm.stride1 >> 2u;
    var bad = 0u;
    for (var j = 0u; j < RUNS_PER; j++) {
        let run = g + j * n_inv;
        if (run < n_runs) {
            let c0 = run * PACK_RUN;
            // 1 - p_drivable right of the run; 0 past the last column (map_pack.wgsl).
            var nd_r = 0.0;
            let right = c0 + PACK_RUN;
            if (right % MAP_COLS != 0u) {
                let q = xo + right * st;
                nd_r = read_nd(pair2(sm_x[q].x, sm_x[q].y).x);
            }
            for (var k = PACK_RUN; k > 0u; k--) {
                let cell = c0 + k - 1u;
                let va = sm_x[xo + cell * st];
                let vb = sm_x[xo + cell * st + 1u];
                let a = vec4<f32>(pair2(va.x, va.y), pair2(va.z, va.w));
                let b = vec4<f32>(pair2(vb.x, vb.y), pair2(vb.z, vb.w));
                sm_y[yo + cell * st] = a;
                sm_y[yo + cell * st + 1u] = b;
                bad = bad + bad4(a) + bad4(b);
                let nd = read_nd(a.x);
                sm_store(cell, pack_vp(b.x, b.z), pack_nd(nd, nd_r));
                nd_r = nd;
            }
        }
    }
    sm_bad[g] = f32(bad);
}
