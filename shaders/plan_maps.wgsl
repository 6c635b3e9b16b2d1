// plan_maps.wgsl: packs the eleven maps M [11, H, W, 8] (pairs (p_class, p_not) for drivable,
// lane divider, vehicle, pedestrian) into the cost kernel's layout (map_pack.wgsl) and counts
// their NaN/Inf values (all eight channels), for maps that did not come from the network's
// fused softmax (`softmax_maps`, which writes the same words itself). Invocation g handles the
// runs g, g + n_inv, .. (RUNS_PER of them; neighbouring lanes take neighbouring runs), each
// PACK_RUN cells of one row walked right to left so that the right neighbour's 1 - p_drivable
// is at hand, and writes its own non-finite count: no barriers or atomics, which are costly on
// llvmpipe. CPU reference: `ops::map_pack::pack`.

struct MapsParams {
    n_runs: u32,
    n_inv: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> mp: MapsParams;
@group(0) @binding(1) var<storage, read_write> mp_raw: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> mp_packed: array<u32>;
@group(0) @binding(3) var<storage, read_write> mp_bad: array<f32>;

fn mp_store(cell: u32, vp: u32, nd: u32) {
    let d = pack_dst(cell);
    mp_packed[d.w0] = vp;
    mp_packed[d.w1] = select(vp, 0u, d.first_col);
    mp_packed[d.w2] = select(vp, 0u, d.first_row);
    mp_packed[d.w3] = select(vp, 0u, d.first_col || d.first_row);
    mp_packed[d.w4] = nd;
    mp_packed[d.w5] = select(nd, 0u, d.first_row);
}

@compute @workgroup_size(64)
fn plan_maps(@builtin(global_invocation_id) gid: vec3<u32>) {
    let g = gid.x + gid.y * 65535u * 64u;
    if (g >= mp.n_inv) { return; }
    var bad = 0u;
    for (var j = 0u; j < RUNS_PER; j++) {
        let run = g + j * mp.n_inv;
        if (run < mp.n_runs) {
            let c0 = run * PACK_RUN;
            // 1 - p_drivable right of the run; 0 past the last column (map_pack.wgsl).
            var nd_r = 0.0;
            let right = c0 + PACK_RUN;
            if (right % MAP_COLS != 0u) {
                nd_r = read_nd(mp_raw[2u * right].x);
            }
            for (var k = PACK_RUN; k > 0u; k--) {
                let cell = c0 + k - 1u;
                let a = mp_raw[2u * cell];
                let b = mp_raw[2u * cell + 1u];
                bad = bad + bad4(a) + bad4(b);
                let nd = read_nd(a.x);
                mp_store(cell, pack_vp(b.x, b.z), pack_nd(nd, nd_r));
                nd_r = nd;
            }
        }
    }
    mp_bad[g] = f32(bad);
}
