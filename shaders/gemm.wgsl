// gemm.wgsl: 1x1 convolution as a GEMM over pixels: y[m, n] = act(sum_k x[m, k] w[k, n] + b[n])
// [+ res[m, n]], m over all n*h*w pixels of a channel view, weights [K][cout_g4] vec4 (padded).
// `gemm_reg`: register tile (TM rows x 4*TC4 columns per invocation), no workgroup memory:
//   the fast variant on llvmpipe, which serialises invocations of a workgroup.
// `gemm_wg`: 64x64 workgroup tile with K steps of 16 staged in workgroup memory, 16x16
//   invocations of 4x4 outputs each: the classic variant for discrete GPUs.

struct ConvParams {
    n: u32,
    ih: u32,
    iw: u32,
    in_cs: u32,
    in_co: u32,
    oh: u32,
    ow: u32,
    out_cs: u32,
    out_co: u32,
    res_cs: u32,
    res_co: u32,
    cin_g: u32,
    cout_g: u32,
    cout_g4: u32,
    groups: u32,
    pad_y: u32,
    pad_x: u32,
    tiles_w: u32,
    cblocks: u32,
    pad0: u32,
}

override TM: u32 = 16u;
override TC4: u32 = 4u;
override ACT: u32 = 0u;
override RES: u32 = 0u;
override WG: u32 = 8u;

@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> wt: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> res: array<f32>;

fn store_row(row: u32, c0: u32, v_in: vec4<f32>) {
    let cvalid = min(4u, p.cout_g - c0);
    var v = activate4(v_in + bias[c0 / 4u], ACT);
    let rb = row * p.res_cs + p.res_co + c0;
    let ob = row * p.out_cs + p.out_co + c0;
    // Full vec4 (the common case, uniform across lanes): straight-line loads and stores.
    if (cvalid == 4u) {
        if (RES != 0u) { v += vec4<f32>(res[rb], res[rb + 1u], res[rb + 2u], res[rb + 3u]); }
        y[ob] = v.x; y[ob + 1u] = v.y; y[ob + 2u] = v.z; y[ob + 3u] = v.w;
        return;
    }
    for (var k = 0u; k < 4u; k++) {
        if (k < cvalid) {
            if (RES != 0u) { v[k] += res[rb + k]; }
            y[ob + k] = v[k];
        }
    }
}

// Named accumulators (r0..r15 rows, one mat4x4 = 16 columns each) instead of an array: see
// conv2d.wgsl for why. TM (4/8/16) and TC4 (1/2/4) guards fold away at specialisation.
fn acc16(a: mat4x4<f32>, xv: f32, w: mat4x4<f32>) -> mat4x4<f32> {
    var r = a;
    let v = vec4<f32>(xv);
    r[0] = fma(v, w[0], a[0]);
    if (TC4 > 1u) { r[1] = fma(v, w[1], a[1]); }
    if (TC4 > 2u) {
        r[2] = fma(v, w[2], a[2]);
        r[3] = fma(v, w[3], a[3]);
    }
    return r;
}

fn load_w(i: u32) -> mat4x4<f32> {
    var w = mat4x4<f32>();
    w[0] = wt[i];
    if (TC4 > 1u) { w[1] = wt[i + 1u]; }
    if (TC4 > 2u) {
        w[2] = wt[i + 2u];
        w[3] = wt[i + 3u];
    }
    return w;
}

fn store_rows(row: u32, cb: u32, a: mat4x4<f32>) {
    // Constant column indices (TC4 guards fold away): no dynamic indexing of the tile.
    let c0 = cb * TC4 * 4u;
    store_row(row, c0, a[0]);
    if (TC4 > 1u && c0 + 4u < p.cout_g) { store_row(row, c0 + 4u, a[1]); }
    if (TC4 > 2u && c0 + 8u < p.cout_g) { store_row(row, c0 + 8u, a[2]); }
    if (TC4 > 2u && c0 + 12u < p.cout_g) { store_row(row, c0 + 12u, a[3]); }
}

@compute @workgroup_size(WG)
fn gemm_reg(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let m_total = p.n * p.ih * p.iw;
    let t = gid.x;
    if (t >= p.tiles_w) { return; }
    let r0 = t * TM;
    let cb = wid.z;
    let last = m_total - 1u;
    var a0 = mat4x4<f32>(); var a1 = mat4x4<f32>(); var a2 = mat4x4<f32>(); var a3 = mat4x4<f32>();
    var a4 = mat4x4<f32>(); var a5 = mat4x4<f32>(); var a6 = mat4x4<f32>(); var a7 = mat4x4<f32>();
    var a8 = mat4x4<f32>(); var a9 = mat4x4<f32>(); var a10 = mat4x4<f32>(); var a11 = mat4x4<f32>();
    var a12 = mat4x4<f32>(); var a13 = mat4x4<f32>(); var a14 = mat4x4<f32>(); var a15 = mat4x4<f32>();
    let b0 = min(r0 + 0u, last) * p.in_cs + p.in_co;
    let b1 = min(r0 + 1u, last) * p.in_cs + p.in_co;
    let b2 = min(r0 + 2u, last) * p.in_cs + p.in_co;
    let b3 = min(r0 + 3u, last) * p.in_cs + p.in_co;
    let b4 = min(r0 + 4u, last) * p.in_cs + p.in_co;
    let b5 = min(r0 + 5u, last) * p.in_cs + p.in_co;
    let b6 = min(r0 + 6u, last) * p.in_cs + p.in_co;
    let b7 = min(r0 + 7u, last) * p.in_cs + p.in_co;
    let b8 = min(r0 + 8u, last) * p.in_cs + p.in_co;
    let b9 = min(r0 + 9u, last) * p.in_cs + p.in_co;
    let b10 = min(r0 + 10u, last) * p.in_cs + p.in_co;
    let b11 = min(r0 + 11u, last) * p.in_cs + p.in_co;
    let b12 = min(r0 + 12u, last) * p.in_cs + p.in_co;
    let b13 = min(r0 + 13u, last) * p.in_cs + p.in_co;
    let b14 = min(r0 + 14u, last) * p.in_cs + p.in_co;
    let b15 = min(r0 + 15u, last) * p.in_cs + p.in_co;
    for (var k = 0u; k < p.cin_g; k++) {
        let w = load_w(k * p.cout_g4 + cb * TC4);
        a0 = acc16(a0, x[b0 + k], w);
        a1 = acc16(a1, x[b1 + k], w);
        a2 = acc16(a2, x[b2 + k], w);
        a3 = acc16(a3, x[b3 + k], w);
        if (TM > 4u) {
            a4 = acc16(a4, x[b4 + k], w);
            a5 = acc16(a5, x[b5 + k], w);
            a6 = acc16(a6, x[b6 + k], w);
            a7 = acc16(a7, x[b7 + k], w);
        }
        if (TM > 8u) {
            a8 = acc16(a8, x[b8 + k], w);
            a9 = acc16(a9, x[b9 + k], w);
            a10 = acc16(a10, x[b10 + k], w);
            a11 = acc16(a11, x[b11 + k], w);
            a12 = acc16(a12, x[b12 + k], w);
            a13 = acc16(a13, x[b13 + k], w);
            a14 = acc16(a14, x[b14 + k], w);
            a15 = acc16(a15, x[b15 + k], w);
        }
    }
    let nvalid = min(TM, m_total - r0);
    if (0u < nvalid) { store_rows(r0 + 0u, cb, a0); }
    if (1u < nvalid) { store_rows(r0 + 1u, cb, a1); }
    if (2u < nvalid) { store_rows(r0 + 2u, cb, a2); }
    if (3u < nvalid) { store_rows(r0 + 3u, cb, a3); }
    if (4u < nvalid) { store_rows(r0 + 4u, cb, a4); }
    if (5u < nvalid) { store_rows(r0 + 5u, cb, a5); }
    if (6u < nvalid) { store_rows(r0 + 6u, cb, a6); }
    if (7u < nvalid) { store_rows(r0 + 7u, cb, a7); }
    if (8u < nvalid) { store_rows(r0 + 8u, cb, a8); }
    if (9u < nvalid) { store_rows(r0 + 9u, cb, a9); }
    if (10u < nvalid) { store_rows(r0 + 10u, cb, a10); }
    if (11u < nvalid) { store_rows(r0 + 11u, cb, a11); }
    if (12u < nvalid) { store_rows(r0 + 12u, cb, a12); }
    if (13u < nvalid) { store_rows(r0 + 13u, cb, a13); }
    if (14u < nvalid) { store_rows(r0 + 14u, cb, a14); }
    if (15u < nvalid) { store_rows(r0 + 15u, cb, a15); }
}

var<workgroup> tile_a: array<f32, 1024>;
var<workgroup> tile_b: array<vec4<f32>, 256>;

@compute @workgroup_size(16, 16)
fn gemm_wg(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let m_total = p.n * p.ih * p.iw;
    let tx = lid.x;
    let ty = lid.y;
    let li = ty * 16u + tx;
    let row0 = wid.x * 64u;
    let col40 = wid.y * 16u;
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) { acc[i] = vec4<f32>(0.0); }
    for (var k0 = 0u; k0 < p.cin_g; k0 += 16u) {
        for (var q = 0u; q < 4u; q++) {
            let e = li + q * 256u;
            let r = e % 64u;
            let kk = e / 64u;
            let row = row0 + r;
            let k = k0 + kk;
            var v = 0.0;
            if (row < m_total && k < p.cin_g) { v = x[row * p.in_cs + p.in_co + k]; }
            tile_a[kk * 64u + r] = v;
        }
        {
            let kk = li / 16u;
            let c = li % 16u;
            var v = vec4<f32>(0.0);
            if (k0 + kk < p.cin_g && col40 + c < p.cout_g4) {
                v = wt[(k0 + kk) * p.cout_g4 + col40 + c];
            }
            tile_b[li] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < 16u; kk++) {
            let b = tile_b[kk * 16u + tx];
            for (var i = 0u; i < 4u; i++) {
                acc[i] = fma(vec4<f32>(tile_a[kk * 64u + ty * 4u + i]), b, acc[i]);
            }
        }
        workgroupBarrier();
    }
    let c0 = (col40 + tx) * 4u;
    if (c0 < p.cout_g) {
        for (var i = 0u; i < 4u; i++) {
            let row = row0 + ty * 4u + i;
            if (row < m_total) { store_row(row, c0, acc[i]); }
        }
    }
}
