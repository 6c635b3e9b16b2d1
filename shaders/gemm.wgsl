// gemm.wgsl: 1x1 convolution as a GEMM over pixels: y[m, n] = act(sum_k x[m, k] w[k, n] + b[n])
// [+ res[m, n]], m over all n*h*w pixels of a channel view, weights [K][cout_g4] vec4 (padded).
// `gemm_reg`: register tile (TM rows x 4*TC4 columns per invocation), no workgroup memory:
//   the fast variant on llvmpipe, which serialises invocations of a workgroup.
// `gemm_wg`: 64x64 workgroup tile with K steps of 16 staged in workgroup memory, 16x16
//   invocations of 4x4 outputs each: the classic variant for discrete GPUs.
// Params, bindings, accumulate and epilogue: conv_common.wgsl.

override TM: u32 = 16u;
// 1: the input is scaled per (image, channel) on load by SE's gate, which the squeeze kernel
// wrote into the bias buffer from vec4 GOFF on ([n, cin]); every tile lies in one image (the op
// checks h * w % TM == 0). x * s is the product SE's scale kernel stores, so the result is
// the same as scale-then-GEMM, without the scaled tensor's write and read.
override GATE: u32 = 0u;
override GOFF: u32 = 0u;
// 1: the vec4 input loads come from `xt`, the graph's storage-texture copy of x's binding
// (vec4 i at texel (i % 1024, i / 1024), `Kernel::staged_slots`): on hosts where llvmpipe's
// storage-buffer loads are its slow per-lane loop, a texel fetch is about 3x cheaper, and
// cheaper still than a sampled texture's on every host measured (benches/RESULTS.md). The same
// floats, the same sums.
override XTEX: u32 = 0u;
@group(0) @binding(6) var xt: texture_storage_2d<rgba32float, read>;

// 1: the tile also writes the frame norm's block partials of its outputs (norm.wgsl with
// NORM_BLOCK = TM): per output channel the TM rows' mean, then their sum of squared deviations
// from it, both in row order, as `norm_partial` computes them, into `gst` as (mean, M2) pairs at
// [tile][cout_g] (tile = global block index). The norm's statistics then need no pass that
// reads the output again. The op guarantees ACT none, no residual, TM = 16, whole tiles that
// never straddle a group of rows, cout_g a multiple of 4.
override STATS: u32 = 0u;
@group(0) @binding(7) var<storage, read_write> gst: array<vec4<f32>>;

fn m2_acc(m2: mat4x4<f32>, v: mat4x4<f32>, mean: mat4x4<f32>) -> mat4x4<f32> {
    let d = v - mean;
    return mat4x4<f32>(fma(d[0], d[0], m2[0]), fma(d[1], d[1], m2[1]), fma(d[2], d[2], m2[2]), fma(d[3], d[3], m2[3]));
}

// Column vec4 j (channels c0..c0 + 4) of a tile's partials.
fn store_partials(t: u32, c0: u32, mean: vec4<f32>, m2: vec4<f32>) {
    if (c0 < p.cout_g) {
        let i = (t * p.cout_g + c0) / 2u;
        gst[i] = vec4<f32>(mean.x, m2.x, mean.y, m2.y);
        gst[i + 1u] = vec4<f32>(mean.z, m2.z, mean.w, m2.w);
    }
}

fn tile_stats(t: u32, cb: u32, bm: mat4x4<f32>,
              a0: mat4x4<f32>, a1: mat4x4<f32>, a2: mat4x4<f32>, a3: mat4x4<f32>,
              a4: mat4x4<f32>, a5: mat4x4<f32>, a6: mat4x4<f32>, a7: mat4x4<f32>,
              a8: mat4x4<f32>, a9: mat4x4<f32>, a10: mat4x4<f32>, a11: mat4x4<f32>,
              a12: mat4x4<f32>, a13: mat4x4<f32>, a14: mat4x4<f32>, a15: mat4x4<f32>) {
    // The stored values (store_rows adds the bias the same way), summed from zero in row order.
    let v0 = a0 + bm; let v1 = a1 + bm; let v2 = a2 + bm; let v3 = a3 + bm;
    let v4 = a4 + bm; let v5 = a5 + bm; let v6 = a6 + bm; let v7 = a7 + bm;
    let v8 = a8 + bm; let v9 = a9 + bm; let v10 = a10 + bm; let v11 = a11 + bm;
    let v12 = a12 + bm; let v13 = a13 + bm; let v14 = a14 + bm; let v15 = a15 + bm;
    var s = mat4x4<f32>();
    s = s + v0; s = s + v1; s = s + v2; s = s + v3; s = s + v4; s = s + v5; s = s + v6; s = s + v7;
    s = s + v8; s = s + v9; s = s + v10; s = s + v11; s = s + v12; s = s + v13; s = s + v14; s = s + v15;
    let n = f32(TM);
    let mean = mat4x4<f32>(s[0] / n, s[1] / n, s[2] / n, s[3] / n);
    var m2 = mat4x4<f32>();
    m2 = m2_acc(m2, v0, mean); m2 = m2_acc(m2, v1, mean); m2 = m2_acc(m2, v2, mean); m2 = m2_acc(m2, v3, mean);
    m2 = m2_acc(m2, v4, mean); m2 = m2_acc(m2, v5, mean); m2 = m2_acc(m2, v6, mean); m2 = m2_acc(m2, v7, mean);
    m2 = m2_acc(m2, v8, mean); m2 = m2_acc(m2, v9, mean); m2 = m2_acc(m2, v10, mean); m2 = m2_acc(m2, v11, mean);
    m2 = m2_acc(m2, v12, mean); m2 = m2_acc(m2, v13, mean); m2 = m2_acc(m2, v14, mean); m2 = m2_acc(m2, v15, mean);
    let c0 = cb * TC4 * 4u;
    store_partials(t, c0, mean[0], m2[0]);
    if (TC4 > 1u) { store_partials(t, c0 + 4u, mean[1], m2[1]); }
    if (TC4 > 2u) {
        store_partials(t, c0 + 8u, mean[2], m2[2]);
        store_partials(t, c0 + 12u, mean[3], m2[3]);
    }
}

fn xv(i: u32) -> vec4<f32> {
    if (XTEX != 0u) { return textureLoad(xt, vec2<u32>(i & 1023u, i >> 10u)); }
    return x[i];
}

// Input vec4 k4 of the row at channel offset b, times SE's gate s when GATE (else s is 1 and
// unused).
fn gated(b: u32, k4: u32, s: vec4<f32>) -> vec4<f32> {
    let v = xv((b >> 2u) + k4);
    if (GATE != 0u) { return v * s; }
    return v;
}

fn store_row(row: u32, c0: u32, v: vec4<f32>) {
    store4(row, c0, p.cout_g, v + bias[c0 / 4u]);
}

fn store_rows(row: u32, cb: u32, bm: mat4x4<f32>, a: mat4x4<f32>) {
    // Constant column indices (TC4 guards fold away): no dynamic indexing of the tile.
    let c0 = cb * TC4 * 4u;
    store4(row, c0, p.cout_g, a[0] + bm[0]);
    if (TC4 > 1u && c0 + 4u < p.cout_g) { store4(row, c0 + 4u, p.cout_g, a[1] + bm[1]); }
    if (TC4 > 2u && c0 + 8u < p.cout_g) { store4(row, c0 + 8u, p.cout_g, a[2] + bm[2]); }
    if (TC4 > 2u && c0 + 12u < p.cout_g) { store4(row, c0 + 12u, p.cout_g, a[3] + bm[3]); }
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
    if (XV4 != 0u) {
        let gbase = GOFF + (r0 / (p.ih * p.iw)) * (p.cin_g / 4u);
        // Each row's tile takes the four K values of one input vec4 back to back (`acc_px`):
        // the same per-output order, K ascending, as the scalar loop below.
        for (var k4 = 0u; k4 < p.cin_g / 4u; k4++) {
            let w = load_w4(4u * k4 * p.cout_g4 + cb * TC4);
            var s = vec4<f32>(1.0);
            if (GATE != 0u) { s = bias[gbase + k4]; }
            a0 = acc_px(a0, gated(b0, k4, s), w); a1 = acc_px(a1, gated(b1, k4, s), w);
            a2 = acc_px(a2, gated(b2, k4, s), w); a3 = acc_px(a3, gated(b3, k4, s), w);
            if (TM > 4u) {
                a4 = acc_px(a4, gated(b4, k4, s), w); a5 = acc_px(a5, gated(b5, k4, s), w);
                a6 = acc_px(a6, gated(b6, k4, s), w); a7 = acc_px(a7, gated(b7, k4, s), w);
            }
            if (TM > 8u) {
                a8 = acc_px(a8, gated(b8, k4, s), w); a9 = acc_px(a9, gated(b9, k4, s), w);
                a10 = acc_px(a10, gated(b10, k4, s), w); a11 = acc_px(a11, gated(b11, k4, s), w);
                a12 = acc_px(a12, gated(b12, k4, s), w); a13 = acc_px(a13, gated(b13, k4, s), w);
                a14 = acc_px(a14, gated(b14, k4, s), w); a15 = acc_px(a15, gated(b15, k4, s), w);
            }
        }
    } else {
    for (var k = 0u; k < p.cin_g; k++) {
        let w = load_w(k * p.cout_g4 + cb * TC4);
        a0 = acc16(a0, xs(b0 + k), w);
        a1 = acc16(a1, xs(b1 + k), w);
        a2 = acc16(a2, xs(b2 + k), w);
        a3 = acc16(a3, xs(b3 + k), w);
        if (TM > 4u) {
            a4 = acc16(a4, xs(b4 + k), w);
            a5 = acc16(a5, xs(b5 + k), w);
            a6 = acc16(a6, xs(b6 + k), w);
            a7 = acc16(a7, xs(b7 + k), w);
        }
        if (TM > 8u) {
            a8 = acc16(a8, xs(b8 + k), w);
            a9 = acc16(a9, xs(b9 + k), w);
            a10 = acc16(a10, xs(b10 + k), w);
            a11 = acc16(a11, xs(b11 + k), w);
            a12 = acc16(a12, xs(b12 + k), w);
            a13 = acc16(a13, xs(b13 + k), w);
            a14 = acc16(a14, xs(b14 + k), w);
            a15 = acc16(a15, xs(b15 + k), w);
        }
    }
    }
    let nvalid = min(TM, m_total - r0);
    let bm = load_bias(cb * TC4);
    if (0u < nvalid) { store_rows(r0 + 0u, cb, bm, a0); }
    if (1u < nvalid) { store_rows(r0 + 1u, cb, bm, a1); }
    if (2u < nvalid) { store_rows(r0 + 2u, cb, bm, a2); }
    if (3u < nvalid) { store_rows(r0 + 3u, cb, bm, a3); }
    if (4u < nvalid) { store_rows(r0 + 4u, cb, bm, a4); }
    if (5u < nvalid) { store_rows(r0 + 5u, cb, bm, a5); }
    if (6u < nvalid) { store_rows(r0 + 6u, cb, bm, a6); }
    if (7u < nvalid) { store_rows(r0 + 7u, cb, bm, a7); }
    if (8u < nvalid) { store_rows(r0 + 8u, cb, bm, a8); }
    if (9u < nvalid) { store_rows(r0 + 9u, cb, bm, a9); }
    if (10u < nvalid) { store_rows(r0 + 10u, cb, bm, a10); }
    if (11u < nvalid) { store_rows(r0 + 11u, cb, bm, a11); }
    if (12u < nvalid) { store_rows(r0 + 12u, cb, bm, a12); }
    if (13u < nvalid) { store_rows(r0 + 13u, cb, bm, a13); }
    if (14u < nvalid) { store_rows(r0 + 14u, cb, bm, a14); }
    if (15u < nvalid) { store_rows(r0 + 15u, cb, bm, a15); }
    if (STATS != 0u) {
        tile_stats(t, cb, bm, a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15);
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
            if (row < m_total && k < p.cin_g) { v = xs(row * p.in_cs + p.in_co + k); }
            tile_a[kk * 64u + r] = v;
        }
        {
            let kk = li / 16u;
            let c = li % 16u;
            var v = vec4<f32>(0.0);
            if (k0 + kk < p.cin_g && col40 + c < p.cout_g4) {
                v = wtl((k0 + kk) * p.cout_g4 + col40 + c);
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
