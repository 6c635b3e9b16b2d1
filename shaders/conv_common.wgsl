// conv_common.wgsl: what the dense/depthwise conv (conv2d.wgsl) and the GEMM (gemm.wgsl)
// share, prefixed to both families after act.wgsl: the params layout, the bindings, the
// register-tile accumulate and weight load, and the fused epilogue store.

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
    tiles_h: u32,
    dil: u32,
}

override TC4: u32 = 4u;
override ACT: u32 = 0u;
override RES: u32 = 0u;
override WG: u32 = 8u;
// 1 when the input view's channel stride and offset and the channels a K loop runs over are
// multiples of 4 (every pixel's channels then start a whole vec4): four channels per load.
override XV4: u32 = 0u;
// 1 when the output (and residual) views' stride and offset and the channels per group are
// multiples of 4: every full vec4 of outputs is one store.
override YV4: u32 = 0u;

// Activations are bound as vec4s: on llvmpipe every storage access of a lane is its own scalar
// loop, so one vec4 access costs about what one f32 access does. `xs`, `ys` and `rs` address
// single channels for views that are not vec4-aligned.
@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read_write> x: array<vec4<f32>>;
// The weights are a read-only storage texture (`Kernel::texture_slots`): vec4 i is texel
// (i % 1024, i / 1024) (`TEX_WIDTH`). llvmpipe fetches its texels with one vector gather where a
// storage load loops over the lanes, and without the sampled texture's per-lane mip arithmetic:
// weights are most of a register tile's loads.
@group(0) @binding(2) var wt: texture_storage_2d<rgba32float, read>;
@group(0) @binding(3) var<storage, read_write> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> res: array<vec4<f32>>;

fn xs(i: u32) -> f32 {
    return x[i >> 2u][i & 3u];
}

fn ys(i: u32, v: f32) {
    y[i >> 2u][i & 3u] = v;
}

fn rs(i: u32) -> f32 {
    return res[i >> 2u][i & 3u];
}

// The register tile is written out as named variables (a0..a15, one mat4x4 = 16 output
// channels per pixel) rather than an array: llvmpipe keeps loop-indexed private arrays in
// memory, named values stay in registers. TC4 (1, 2, 4) and the kernels' pixel counts are
// override constants; the `if` guards on them fold away when the pipeline is specialised.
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

fn wtl(i: u32) -> vec4<f32> {
    return textureLoad(wt, vec2<u32>(i & 1023u, i >> 10u));
}

fn load_w(i: u32) -> mat4x4<f32> {
    var w = mat4x4<f32>();
    w[0] = wtl(i);
    if (TC4 > 1u) { w[1] = wtl(i + 1u); }
    if (TC4 > 2u) {
        w[2] = wtl(i + 2u);
        w[3] = wtl(i + 3u);
    }
    return w;
}

// The weights of 4 consecutive input channels (x, y, z, w of an input vec4; a tap of a 3x3
// conv, a K step of 4 in the GEMM): 4 x TC4 vec4s, `p.cout_g4` apart.
struct W4 {
    w0: mat4x4<f32>, w1: mat4x4<f32>, w2: mat4x4<f32>, w3: mat4x4<f32>,
}

fn load_w4(i: u32) -> W4 {
    return W4(load_w(i), load_w(i + p.cout_g4), load_w(i + 2u * p.cout_g4), load_w(i + 3u * p.cout_g4));
}

// One pixel's (GEMM: row's) tile takes all four channels of v back to back, in order x, y, z, w:
// with more accumulators than registers, each is then reloaded and stored once per 4 FMAs
// rather than once per FMA, and each output's sum keeps the channel order.
fn acc_px(a: mat4x4<f32>, v: vec4<f32>, w: W4) -> mat4x4<f32> {
    return acc16(acc16(acc16(acc16(a, v.x, w.w0), v.y, w.w1), v.z, w.w2), v.w, w.w3);
}

// The TC4 bias vec4s of one output-channel block, loaded once per invocation (a per-pixel
// reload costs as many storage accesses as a small-K GEMM's inputs).
fn load_bias(i: u32) -> mat4x4<f32> {
    var b = mat4x4<f32>();
    b[0] = bias[i];
    if (TC4 > 1u) { b[1] = bias[i + 1u]; }
    if (TC4 > 2u) {
        b[2] = bias[i + 2u];
        b[3] = bias[i + 3u];
    }
    return b;
}

// act(v) [+ res] into channels c0..min(c0 + 4, c_end) of pixel (GEMM: row) `pix`.
fn store4(pix: u32, c0: u32, c_end: u32, v_in: vec4<f32>) {
    store4_lin(pix, c0, c_end, activate4(v_in, ACT));
}

// v [+ res] into channels c0..min(c0 + 4, c_end) of pixel `pix` (no activation).
fn store4_lin(pix: u32, c0: u32, c_end: u32, v_in: vec4<f32>) {
    let cvalid = min(4u, c_end - c0);
    var v = v_in;
    let rb = pix * p.res_cs + p.res_co + c0;
    let ob = pix * p.out_cs + p.out_co + c0;
    // Full vec4 (the common case, uniform across lanes): straight-line loads and stores.
    if (cvalid == 4u) {
        if (YV4 != 0u) {
            if (RES != 0u) { v += res[rb >> 2u]; }
            y[ob >> 2u] = v;
            return;
        }
        if (RES != 0u) { v += vec4<f32>(rs(rb), rs(rb + 1u), rs(rb + 2u), rs(rb + 3u)); }
        ys(ob, v.x); ys(ob + 1u, v.y); ys(ob + 2u, v.z); ys(ob + 3u, v.w);
        return;
    }
    for (var k = 0u; k < 4u; k++) {
        if (k < cvalid) {
            if (RES != 0u) { v[k] += rs(rb + k); }
            ys(ob + k, v[k]);
        }
    }
}
