// gemm.wgsl: 1x1 convolution as a GEMM over pixels: y[m, n] = act(sum_k x[m, k] w[k, n] + b[n])
// [+ res[m, n]], m over all n*h*w pixels of a channel view, weights [K][cout_g4] vec4 (padded).
// `gemm_reg`: register tile (TM rows x TC4 vec4 columns per invocation), no workgroup memory:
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

const MAX_TM: u32 = 16u;
const MAX_TC4: u32 = 8u;
const MAX_ACC: u32 = 64u;

@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> wt: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> res: array<f32>;

fn store_row(row: u32, c0: u32, v_in: vec4<f32>) {
    let cvalid = min(4u, p.cout_g - c0);
    var v = activate4(v_in + bias[c0 / 4u], ACT);
    if (RES != 0u) {
        let rb = row * p.res_cs + p.res_co + c0;
        for (var k = 0u; k < 4u; k++) {
            if (k < cvalid) { v[k] += res[rb + k]; }
        }
    }
    let ob = row * p.out_cs + p.out_co + c0;
    for (var k = 0u; k < 4u; k++) {
        if (k < cvalid) { y[ob + k] = v[k]; }
    }
}

@compute @workgroup_size(WG)
fn gemm_reg(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let m_total = p.n * p.ih * p.iw;
    let t = gid.x;
    if (t >= p.tiles_w) { return; }
    let r0 = t * TM;
    let cb = wid.z;
    var acc: array<vec4<f32>, MAX_ACC>;
    for (var i = 0u; i < TM * TC4; i++) { acc[i] = vec4<f32>(0.0); }
    var xb: array<u32, MAX_TM>;
    for (var r = 0u; r < TM; r++) {
        xb[r] = min(r0 + r, m_total - 1u) * p.in_cs + p.in_co;
    }
    for (var k = 0u; k < p.cin_g; k++) {
        var wv: array<vec4<f32>, MAX_TC4>;
        let wrow = k * p.cout_g4 + cb * TC4;
        for (var j = 0u; j < TC4; j++) { wv[j] = wt[wrow + j]; }
        for (var r = 0u; r < TM; r++) {
            let xv = vec4<f32>(x[xb[r] + k]);
            for (var j = 0u; j < TC4; j++) {
                acc[r * TC4 + j] = fma(xv, wv[j], acc[r * TC4 + j]);
            }
        }
    }
    for (var j = 0u; j < TC4; j++) {
        let c0 = (cb * TC4 + j) * 4u;
        if (c0 >= p.cout_g) { break; }
        for (var r = 0u; r < TM; r++) {
            if (r0 + r >= m_total) { break; }
            store_row(r0 + r, c0, acc[r * TC4 + j]);
        }
    }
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
