// se.wgsl: squeeze-excitation. `se_squeeze`: one workgroup per image computes the channel means
// of a view, h = silu(W1 mean + b1), s = sigmoid(W2 h + b2) (W1 [hidden, C], W2 [C, hidden],
// PyTorch 1x1-conv layouts). `se_scale`: y = x * s per channel (in place allowed).
// `se_pool`: global mean per channel (the IL head).

struct SeParams {
    n: u32,
    hw: u32,
    c: u32,
    hidden: u32,
    in_cs: u32,
    in_co: u32,
    out_cs: u32,
    out_co: u32,
}

const SE_MAX_C: u32 = 2048u;
const SE_MAX_H: u32 = 512u;

@group(0) @binding(0) var<uniform> sp: SeParams;
@group(0) @binding(1) var<storage, read_write> se_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> se_w1: array<f32>;
@group(0) @binding(3) var<storage, read_write> se_b1: array<f32>;
@group(0) @binding(4) var<storage, read_write> se_w2: array<f32>;
@group(0) @binding(5) var<storage, read_write> se_b2: array<f32>;
@group(0) @binding(6) var<storage, read_write> se_s: array<f32>;

var<workgroup> se_mean: array<f32, SE_MAX_C>;
var<workgroup> se_hid: array<f32, SE_MAX_H>;

@compute @workgroup_size(64)
fn se_squeeze(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let img = wid.x;
    let inv = 1.0 / f32(sp.hw);
    for (var c = lid.x; c < sp.c; c += 64u) {
        var s = 0.0;
        for (var i = 0u; i < sp.hw; i++) {
            s += se_x[(img * sp.hw + i) * sp.in_cs + sp.in_co + c];
        }
        se_mean[c] = s * inv;
    }
    workgroupBarrier();
    for (var r = lid.x; r < sp.hidden; r += 64u) {
        var h = se_b1[r];
        for (var c = 0u; c < sp.c; c++) { h = fma(se_w1[r * sp.c + c], se_mean[c], h); }
        se_hid[r] = activate1(h, ACT_SILU);
    }
    workgroupBarrier();
    for (var c = lid.x; c < sp.c; c += 64u) {
        var v = se_b2[c];
        for (var r = 0u; r < sp.hidden; r++) { v = fma(se_w2[c * sp.hidden + r], se_hid[r], v); }
        se_s[img * sp.c + c] = sigmoid1(v);
    }
}

@compute @workgroup_size(64)
fn se_scale(@builtin(global_invocation_id) gid: vec3<u32>) {
    // bindings 1 (x), 2 (s), 3 (y) for this entry point. gid = (pixel, image): one invocation
    // per pixel loops over its channels, so a frame dispatches a few dozen workgroups instead
    // of one per (pixel, 64 channels), whose per-workgroup cost dominated on llvmpipe.
    let px = gid.x;
    if (px >= sp.hw) { return; }
    let img = gid.y;
    let pix = img * sp.hw + px;
    let ib = pix * sp.in_cs + sp.in_co;
    let ob = pix * sp.out_cs + sp.out_co;
    let sb = img * sp.c;
    for (var c = 0u; c < sp.c; c++) {
        se_b1[ob + c] = se_x[ib + c] * se_w1[sb + c];
    }
}

@compute @workgroup_size(64)
fn se_pool(@builtin(global_invocation_id) gid: vec3<u32>) {
    // Global mean per (image, channel): bindings 1 (x) and 2 (y, [n, 1, 1, out_cs] view).
    let i = gid.x;
    if (i >= sp.n * sp.c) { return; }
    let c = i % sp.c;
    let img = i / sp.c;
    var s = 0.0;
    for (var k = 0u; k < sp.hw; k++) {
        s += se_x[(img * sp.hw + k) * sp.in_cs + sp.in_co + c];
    }
    se_w1[img * sp.out_cs + sp.out_co + c] = s / f32(sp.hw);
}
