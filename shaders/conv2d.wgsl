// conv2d.wgsl: direct 2-D convolution on channels-last (NHWC) tensors with fused bias (BN folded
// at load), activation and optional residual add: y = act(conv(x, w) + b) [+ res].
// Input/output/residual are channel views (stride = total channels, offset = first channel), so
// a concat is two convs writing at different offsets.
//
// `conv2d` (dense, any groups): each invocation computes TP (4/8/16) consecutive output pixels of
// one row x 4*TC4 (4/8/16) output channels of one group: the register tile that llvmpipe needs
// (docs/design.md). Weights are repacked [g][ky][kx][ci][cout_g4] (vec4,
// zero-padded to a multiple of TC4), bias [g][cout_g4].
// `conv2d_dw` (depthwise, groups = C): TP pixels x 4 channels; weights [ky][kx][C4] (vec4). With
// TP = 8, no dilation and 3x3 / 5x5 kernels it slides a row window (`conv2d_dw_slide`).
// Params, bindings, accumulate and epilogue: conv_common.wgsl.

override TP: u32 = 16u;
override KH: u32 = 3u;
override KW: u32 = 3u;
override STRIDE: u32 = 1u;
override DIL: u32 = 1u;

// 1: `conv2d_up` applies a 1x1 8 -> 8 conv after the activation (store_post, conv2d_up.wgsl).
override POST: u32 = 0u;

const INVALID: u32 = 0xffffffffu;

fn ldx(b: u32, ci: u32) -> f32 {
    // Taps outside the image read 0 (b == INVALID), never a neighbour's value.
    return select(0.0, xs(b + ci), b != INVALID);
}

fn ldv(b: u32, ci4: u32) -> vec4<f32> {
    // XV4 only: b is a multiple of 4.
    return select(vec4<f32>(0.0), x[(b >> 2u) + ci4], b != INVALID);
}

fn store_px(pix: u32, cbase: u32, c_end: u32, bm: mat4x4<f32>, a: mat4x4<f32>) {
    if (POST != 0u) { store_post(pix, a[0] + bm[0], a[1] + bm[1]); return; }
    // Constant column indices (TC4 guards fold away): no dynamic indexing of the tile.
    store4(pix, cbase, c_end, a[0] + bm[0]);
    if (TC4 > 1u && cbase + 4u < c_end) { store4(pix, cbase + 4u, c_end, a[1] + bm[1]); }
    if (TC4 > 2u && cbase + 8u < c_end) { store4(pix, cbase + 8u, c_end, a[2] + bm[2]); }
    if (TC4 > 2u && cbase + 12u < c_end) { store4(pix, cbase + 12u, c_end, a[3] + bm[3]); }
}

fn tap(rowbase: u32, ox: u32, kx: u32, cin_off: u32) -> u32 {
    let ix = i32(ox * STRIDE + kx * DIL) - i32(p.pad_x);
    if (ix < 0 || ix >= i32(p.iw)) { return INVALID; }
    return (rowbase + u32(ix)) * p.in_cs + cin_off;
}


fn ldx4(b: u32, nc: u32) -> vec4<f32> {
    // Branch-free (divergent branches run both sides on llvmpipe): taps outside the image or
    // channels past the last read 0.
    let ok = b != INVALID;
    if (XV4 != 0u) { return select(vec4<f32>(0.0), x[b >> 2u], ok); }
    return vec4<f32>(
        select(0.0, xs(b), ok),
        select(0.0, xs(b + 1u), ok && nc > 1u),
        select(0.0, xs(b + 2u), ok && nc > 2u),
        select(0.0, xs(b + 3u), ok && nc > 3u));
}


@compute @workgroup_size(WG)
fn conv2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let t = gid.x;
    if (t >= p.n * p.oh * p.tiles_w) { return; }
    let tile = t % p.tiles_w;
    let row = t / p.tiles_w;
    let oy = row % p.oh;
    let img = row / p.oh;
    let ox0 = tile * TP;
    let g = wid.z / p.cblocks;
    let cb = wid.z % p.cblocks;
    let cin_off = p.in_co + g * p.cin_g;
    var a0 = mat4x4<f32>(); var a1 = mat4x4<f32>(); var a2 = mat4x4<f32>(); var a3 = mat4x4<f32>();
    var a4 = mat4x4<f32>(); var a5 = mat4x4<f32>(); var a6 = mat4x4<f32>(); var a7 = mat4x4<f32>();
    var a8 = mat4x4<f32>(); var a9 = mat4x4<f32>(); var a10 = mat4x4<f32>(); var a11 = mat4x4<f32>();
    var a12 = mat4x4<f32>(); var a13 = mat4x4<f32>(); var a14 = mat4x4<f32>(); var a15 = mat4x4<f32>();
    let iy0 = i32(oy * STRIDE) - i32(p.pad_y);
    for (var ky = 0u; ky < KH; ky++) {
        let iy = iy0 + i32(ky * DIL);
        if (iy < 0 || iy >= i32(p.ih)) { continue; }
        let rowbase = (img * p.ih + u32(iy)) * p.iw;
        for (var kx = 0u; kx < KW; kx++) {
            let b0 = tap(rowbase, ox0, kx, cin_off); let b1 = tap(rowbase, ox0 + 1u, kx, cin_off);
            let b2 = tap(rowbase, ox0 + 2u, kx, cin_off); let b3 = tap(rowbase, ox0 + 3u, kx, cin_off);
            var b4 = INVALID; var b5 = INVALID; var b6 = INVALID; var b7 = INVALID;
            var b8 = INVALID; var b9 = INVALID; var b10 = INVALID; var b11 = INVALID;
            var b12 = INVALID; var b13 = INVALID; var b14 = INVALID; var b15 = INVALID;
            if (TP > 4u) {
                b4 = tap(rowbase, ox0 + 4u, kx, cin_off);
                b5 = tap(rowbase, ox0 + 5u, kx, cin_off);
                b6 = tap(rowbase, ox0 + 6u, kx, cin_off);
                b7 = tap(rowbase, ox0 + 7u, kx, cin_off);
            }
            if (TP > 8u) {
                b8 = tap(rowbase, ox0 + 8u, kx, cin_off);
                b9 = tap(rowbase, ox0 + 9u, kx, cin_off);
                b10 = tap(rowbase, ox0 + 10u, kx, cin_off);
                b11 = tap(rowbase, ox0 + 11u, kx, cin_off);
                b12 = tap(rowbase, ox0 + 12u, kx, cin_off);
                b13 = tap(rowbase, ox0 + 13u, kx, cin_off);
                b14 = tap(rowbase, ox0 + 14u, kx, cin_off);
                b15 = tap(rowbase, ox0 + 15u, kx, cin_off);
            }
            let wb = ((g * KH + ky) * KW + kx) * p.cin_g * p.cout_g4 + cb * TC4;
            if (XV4 != 0u) {
                for (var ci4 = 0u; ci4 < p.cin_g / 4u; ci4++) {
                    let v0 = ldv(b0, ci4); let v1 = ldv(b1, ci4); let v2 = ldv(b2, ci4); let v3 = ldv(b3, ci4);
                    var v4 = vec4<f32>(); var v5 = vec4<f32>(); var v6 = vec4<f32>(); var v7 = vec4<f32>();
                    var v8 = vec4<f32>(); var v9 = vec4<f32>(); var v10 = vec4<f32>(); var v11 = vec4<f32>();
                    var v12 = vec4<f32>(); var v13 = vec4<f32>(); var v14 = vec4<f32>(); var v15 = vec4<f32>();
                    if (TP > 4u) { v4 = ldv(b4, ci4); v5 = ldv(b5, ci4); v6 = ldv(b6, ci4); v7 = ldv(b7, ci4); }
                    if (TP > 8u) {
                        v8 = ldv(b8, ci4); v9 = ldv(b9, ci4); v10 = ldv(b10, ci4); v11 = ldv(b11, ci4);
                        v12 = ldv(b12, ci4); v13 = ldv(b13, ci4); v14 = ldv(b14, ci4); v15 = ldv(b15, ci4);
                    }
                    // The four input channels in order (x, y, z, w): the same summation order as
                    // the scalar loop, so both paths give identical bits.
                    {
                        let w = load_w(wb + (4u * ci4 + 0u) * p.cout_g4);
                        a0 = acc16(a0, v0.x, w); a1 = acc16(a1, v1.x, w); a2 = acc16(a2, v2.x, w); a3 = acc16(a3, v3.x, w);
                        if (TP > 4u) { a4 = acc16(a4, v4.x, w); a5 = acc16(a5, v5.x, w); a6 = acc16(a6, v6.x, w); a7 = acc16(a7, v7.x, w); }
                        if (TP > 8u) {
                            a8 = acc16(a8, v8.x, w); a9 = acc16(a9, v9.x, w); a10 = acc16(a10, v10.x, w); a11 = acc16(a11, v11.x, w);
                            a12 = acc16(a12, v12.x, w); a13 = acc16(a13, v13.x, w); a14 = acc16(a14, v14.x, w); a15 = acc16(a15, v15.x, w);
                        }
                    }
                    {
                        let w = load_w(wb + (4u * ci4 + 1u) * p.cout_g4);
                        a0 = acc16(a0, v0.y, w); a1 = acc16(a1, v1.y, w); a2 = acc16(a2, v2.y, w); a3 = acc16(a3, v3.y, w);
                        if (TP > 4u) { a4 = acc16(a4, v4.y, w); a5 = acc16(a5, v5.y, w); a6 = acc16(a6, v6.y, w); a7 = acc16(a7, v7.y, w); }
                        if (TP > 8u) {
                            a8 = acc16(a8, v8.y, w); a9 = acc16(a9, v9.y, w); a10 = acc16(a10, v10.y, w); a11 = acc16(a11, v11.y, w);
                            a12 = acc16(a12, v12.y, w); a13 = acc16(a13, v13.y, w); a14 = acc16(a14, v14.y, w); a15 = acc16(a15, v15.y, w);
                        }
                    }
                    {
                        let w = load_w(wb + (4u * ci4 + 2u) * p.cout_g4);
                        a0 = acc16(a0, v0.z, w); a1 = acc16(a1, v1.z, w); a2 = acc16(a2, v2.z, w); a3 = acc16(a3, v3.z, w);
                        if (TP > 4u) { a4 = acc16(a4, v4.z, w); a5 = acc16(a5, v5.z, w); a6 = acc16(a6, v6.z, w); a7 = acc16(a7, v7.z, w); }
                        if (TP > 8u) {
                            a8 = acc16(a8, v8.z, w); a9 = acc16(a9, v9.z, w); a10 = acc16(a10, v10.z, w); a11 = acc16(a11, v11.z, w);
                            a12 = acc16(a12, v12.z, w); a13 = acc16(a13, v13.z, w); a14 = acc16(a14, v14.z, w); a15 = acc16(a15, v15.z, w);
                        }
                    }
                    {
                        let w = load_w(wb + (4u * ci4 + 3u) * p.cout_g4);
                        a0 = acc16(a0, v0.w, w); a1 = acc16(a1, v1.w, w); a2 = acc16(a2, v2.w, w); a3 = acc16(a3, v3.w, w);
                        if (TP > 4u) { a4 = acc16(a4, v4.w, w); a5 = acc16(a5, v5.w, w); a6 = acc16(a6, v6.w, w); a7 = acc16(a7, v7.w, w); }
                        if (TP > 8u) {
                            a8 = acc16(a8, v8.w, w); a9 = acc16(a9, v9.w, w); a10 = acc16(a10, v10.w, w); a11 = acc16(a11, v11.w, w);
                            a12 = acc16(a12, v12.w, w); a13 = acc16(a13, v13.w, w); a14 = acc16(a14, v14.w, w); a15 = acc16(a15, v15.w, w);
                        }
                    }
                }
                continue;
            }
            for (var ci = 0u; ci < p.cin_g; ci++) {
                let w = load_w(wb + ci * p.cout_g4);
                a0 = acc16(a0, ldx(b0, ci), w);
                a1 = acc16(a1, ldx(b1, ci), w);
                a2 = acc16(a2, ldx(b2, ci), w);
                a3 = acc16(a3, ldx(b3, ci), w);
                if (TP > 4u) {
                    a4 = acc16(a4, ldx(b4, ci), w);
                    a5 = acc16(a5, ldx(b5, ci), w);
                    a6 = acc16(a6, ldx(b6, ci), w);
                    a7 = acc16(a7, ldx(b7, ci), w);
                }
                if (TP > 8u) {
                    a8 = acc16(a8, ldx(b8, ci), w);
                    a9 = acc16(a9, ldx(b9, ci), w);
                    a10 = acc16(a10, ldx(b10, ci), w);
                    a11 = acc16(a11, ldx(b11, ci), w);
                    a12 = acc16(a12, ldx(b12, ci), w);
                    a13 = acc16(a13, ldx(b13, ci), w);
                    a14 = acc16(a14, ldx(b14, ci), w);
                    a15 = acc16(a15, ldx(b15, ci), w);
                }
            }
        }
    }
    let cbase = g * p.cout_g + cb * TC4 * 4u;
    let c_end = g * p.cout_g + p.cout_g;
    let bm = load_bias(g * p.cout_g4 + cb * TC4);
    let pix0 = (img * p.oh + oy) * p.ow + ox0;
    let nvalid = min(TP, p.ow - ox0);
    if (0u < nvalid) { store_px(pix0 + 0u, cbase, c_end, bm, a0); }
    if (1u < nvalid) { store_px(pix0 + 1u, cbase, c_end, bm, a1); }
    if (2u < nvalid) { store_px(pix0 + 2u, cbase, c_end, bm, a2); }
    if (3u < nvalid) { store_px(pix0 + 3u, cbase, c_end, bm, a3); }
    if (4u < nvalid) { store_px(pix0 + 4u, cbase, c_end, bm, a4); }
    if (5u < nvalid) { store_px(pix0 + 5u, cbase, c_end, bm, a5); }
    if (6u < nvalid) { store_px(pix0 + 6u, cbase, c_end, bm, a6); }
    if (7u < nvalid) { store_px(pix0 + 7u, cbase, c_end, bm, a7); }
    if (8u < nvalid) { store_px(pix0 + 8u, cbase, c_end, bm, a8); }
    if (9u < nvalid) { store_px(pix0 + 9u, cbase, c_end, bm, a9); }
    if (10u < nvalid) { store_px(pix0 + 10u, cbase, c_end, bm, a10); }
    if (11u < nvalid) { store_px(pix0 + 11u, cbase, c_end, bm, a11); }
    if (12u < nvalid) { store_px(pix0 + 12u, cbase, c_end, bm, a12); }
    if (13u < nvalid) { store_px(pix0 + 13u, cbase, c_end, bm, a13); }
    if (14u < nvalid) { store_px(pix0 + 14u, cbase, c_end, bm, a14); }
    if (15u < nvalid) { store_px(pix0 + 15u, cbase, c_end, bm, a15); }
}

// Depthwise fast path (DIL = 1, KW = 3 or 5, KH <= 5, STRIDE = 1 or 2, TP = 8): a sliding
// row window. Each input vec4 of a kernel row is loaded once and used by every output pixel
// whose window covers it, (TP - 1) * STRIDE + KW loads per kernel row instead of TP * KW. On
// llvmpipe every per-lane load is a scalarised gather: loads, not FMAs, bound this kernel.
// ROWS (1 ..= 4) output rows per invocation share the input rows their windows overlap in
// ((ROWS - 1) * STRIDE + KH rows instead of ROWS * KH) and one load of the weights: for 2 rows
// at stride 1, 49 loads per 16 outputs instead of 78. Each output still sums its kernel rows
// in ascending order, each row as the 1-row tile does: the same bits for every ROWS.
fn dw_fast() -> bool {
    return DIL == 1u && (KW == 3u || KW == 5u) && KH <= 5u && STRIDE <= 2u && TP == 8u;
}

// PRE 1: the input is a conv's raw output whose per-frame BatchNorm (`ops::norm::add_stats`)
// this kernel applies as it loads each window value, act(x * scale + shift) with PRE_ACT, the
// image's group's scale and shift read from the `res` binding (the norm's stats tensor: vec4
// PRE_SC + group * PRE_GS + c4, the shift PRE_SH further on; PRE_IMGS images per group), and
// padding stays zero. `norm_apply`'s expression: the same bits as normalising first, without
// the normalised tensor's write and read.
override PRE: u32 = 0u;
override PRE_ACT: u32 = 0u;
override PRE_SC: u32 = 0u;
override PRE_SH: u32 = 0u;
override PRE_GS: u32 = 0u;
override PRE_IMGS: u32 = 1u;

// Scale (.s) and shift (.b) of the 4 channels from c4 of image `img` (PRE), else identity.
struct PreNorm { s: vec4<f32>, b: vec4<f32> }

fn pre_norm(img: u32, c4: u32) -> PreNorm {
    if (PRE == 0u) { return PreNorm(vec4<f32>(1.0), vec4<f32>(0.0)); }
    let g4 = (img / PRE_IMGS) * PRE_GS + c4;
    return PreNorm(res[PRE_SC + g4], res[PRE_SH + g4]);
}

fn ldrow(rowbase: u32, ix: i32, cin_off: u32, nc: u32, pn: PreNorm) -> vec4<f32> {
    let inside = ix >= 0 && ix < i32(p.iw);
    let v = ldx4(select(INVALID, (rowbase + u32(max(ix, 0))) * p.in_cs + cin_off, inside), nc);
    if (PRE != 0u) { return select(vec4<f32>(0.0), activate4(fma(v, pn.s, pn.b), PRE_ACT), inside); }
    return v;
}

// One input row's window: 7 * STRIDE + KW vec4s (at most 19).
struct DwWin {
    v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>, v4: vec4<f32>, v5: vec4<f32>,
    v6: vec4<f32>, v7: vec4<f32>, v8: vec4<f32>, v9: vec4<f32>, v10: vec4<f32>, v11: vec4<f32>,
    v12: vec4<f32>, v13: vec4<f32>, v14: vec4<f32>, v15: vec4<f32>, v16: vec4<f32>, v17: vec4<f32>,
    v18: vec4<f32>,
}

// The 8 output pixels of one row (4 channels each); named fields stay in registers.
struct DwAcc {
    a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>,
    a4: vec4<f32>, a5: vec4<f32>, a6: vec4<f32>, a7: vec4<f32>,
}

// The KW weights of one kernel row.
struct DwRow {
    w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32>, w4: vec4<f32>,
}

fn dw_load_row(ky: u32, c4: u32) -> DwRow {
    var r = DwRow();
    if (ky >= KH) { return r; }
    let wb = ky * KW * p.cout_g4 + c4;
    r.w0 = wtl(wb); r.w1 = wtl(wb + p.cout_g4); r.w2 = wtl(wb + 2u * p.cout_g4);
    if (KW == 5u) { r.w3 = wtl(wb + 3u * p.cout_g4); r.w4 = wtl(wb + 4u * p.cout_g4); }
    return r;
}

// Kernel row `ky` of the weights loaded up front (a select chain: no indexed private array).
fn dw_pick(ky: u32, r0: DwRow, r1: DwRow, r2: DwRow, r3: DwRow, r4: DwRow) -> DwRow {
    var r = r0;
    if (ky == 1u) { r = r1; }
    if (ky == 2u) { r = r2; }
    if (ky == 3u) { r = r3; }
    if (ky == 4u) { r = r4; }
    return r;
}

fn dw_load_win(rowbase: u32, ix0: i32, cin_off: u32, nc: u32, pn: PreNorm) -> DwWin {
    let nl = 7u * STRIDE + KW;
    var s = DwWin();
    s.v0 = ldrow(rowbase, ix0 + 0, cin_off, nc, pn);
    s.v1 = ldrow(rowbase, ix0 + 1, cin_off, nc, pn);
    s.v2 = ldrow(rowbase, ix0 + 2, cin_off, nc, pn);
    s.v3 = ldrow(rowbase, ix0 + 3, cin_off, nc, pn);
    s.v4 = ldrow(rowbase, ix0 + 4, cin_off, nc, pn);
    s.v5 = ldrow(rowbase, ix0 + 5, cin_off, nc, pn);
    s.v6 = ldrow(rowbase, ix0 + 6, cin_off, nc, pn);
    s.v7 = ldrow(rowbase, ix0 + 7, cin_off, nc, pn);
    s.v8 = ldrow(rowbase, ix0 + 8, cin_off, nc, pn);
    s.v9 = ldrow(rowbase, ix0 + 9, cin_off, nc, pn);
    if (nl > 10u) {
        if (nl > 10u) { s.v10 = ldrow(rowbase, ix0 + 10, cin_off, nc, pn); }
        if (nl > 11u) { s.v11 = ldrow(rowbase, ix0 + 11, cin_off, nc, pn); }
        if (nl > 12u) { s.v12 = ldrow(rowbase, ix0 + 12, cin_off, nc, pn); }
        if (nl > 13u) { s.v13 = ldrow(rowbase, ix0 + 13, cin_off, nc, pn); }
        if (nl > 14u) { s.v14 = ldrow(rowbase, ix0 + 14, cin_off, nc, pn); }
        if (nl > 15u) { s.v15 = ldrow(rowbase, ix0 + 15, cin_off, nc, pn); }
        if (nl > 16u) { s.v16 = ldrow(rowbase, ix0 + 16, cin_off, nc, pn); }
        if (nl > 17u) { s.v17 = ldrow(rowbase, ix0 + 17, cin_off, nc, pn); }
        if (nl > 18u) { s.v18 = ldrow(rowbase, ix0 + 18, cin_off, nc, pn); }
    }
    return s;
}

// One kernel row (weights w) of one input row's window into one output row's 8 pixels.
fn dw_acc_row(acc: ptr<function, DwAcc>, s: ptr<function, DwWin>, w: DwRow) {
    var a = *acc;
    let v = *s;
    let w0 = w.w0; let w1 = w.w1; let w2 = w.w2; let w3 = w.w3; let w4 = w.w4;
    if (STRIDE == 1u) {
        a.a0 = fma(v.v0, w0, fma(v.v1, w1, fma(v.v2, w2, a.a0)));
        a.a1 = fma(v.v1, w0, fma(v.v2, w1, fma(v.v3, w2, a.a1)));
        a.a2 = fma(v.v2, w0, fma(v.v3, w1, fma(v.v4, w2, a.a2)));
        a.a3 = fma(v.v3, w0, fma(v.v4, w1, fma(v.v5, w2, a.a3)));
        a.a4 = fma(v.v4, w0, fma(v.v5, w1, fma(v.v6, w2, a.a4)));
        a.a5 = fma(v.v5, w0, fma(v.v6, w1, fma(v.v7, w2, a.a5)));
        a.a6 = fma(v.v6, w0, fma(v.v7, w1, fma(v.v8, w2, a.a6)));
        a.a7 = fma(v.v7, w0, fma(v.v8, w1, fma(v.v9, w2, a.a7)));
        if (KW == 5u) {
            a.a0 = fma(v.v3, w3, fma(v.v4, w4, a.a0));
            a.a1 = fma(v.v4, w3, fma(v.v5, w4, a.a1));
            a.a2 = fma(v.v5, w3, fma(v.v6, w4, a.a2));
            a.a3 = fma(v.v6, w3, fma(v.v7, w4, a.a3));
            a.a4 = fma(v.v7, w3, fma(v.v8, w4, a.a4));
            a.a5 = fma(v.v8, w3, fma(v.v9, w4, a.a5));
            a.a6 = fma(v.v9, w3, fma(v.v10, w4, a.a6));
            a.a7 = fma(v.v10, w3, fma(v.v11, w4, a.a7));
        }
    }
    if (STRIDE == 2u) {
        a.a0 = fma(v.v0, w0, fma(v.v1, w1, fma(v.v2, w2, a.a0)));
        a.a1 = fma(v.v2, w0, fma(v.v3, w1, fma(v.v4, w2, a.a1)));
        a.a2 = fma(v.v4, w0, fma(v.v5, w1, fma(v.v6, w2, a.a2)));
        a.a3 = fma(v.v6, w0, fma(v.v7, w1, fma(v.v8, w2, a.a3)));
        a.a4 = fma(v.v8, w0, fma(v.v9, w1, fma(v.v10, w2, a.a4)));
        a.a5 = fma(v.v10, w0, fma(v.v11, w1, fma(v.v12, w2, a.a5)));
        a.a6 = fma(v.v12, w0, fma(v.v13, w1, fma(v.v14, w2, a.a6)));
        a.a7 = fma(v.v14, w0, fma(v.v15, w1, fma(v.v16, w2, a.a7)));
        if (KW == 5u) {
            a.a0 = fma(v.v3, w3, fma(v.v4, w4, a.a0));
            a.a1 = fma(v.v5, w3, fma(v.v6, w4, a.a1));
            a.a2 = fma(v.v7, w3, fma(v.v8, w4, a.a2));
            a.a3 = fma(v.v9, w3, fma(v.v10, w4, a.a3));
            a.a4 = fma(v.v11, w3, fma(v.v12, w4, a.a4));
            a.a5 = fma(v.v13, w3, fma(v.v14, w4, a.a5));
            a.a6 = fma(v.v15, w3, fma(v.v16, w4, a.a6));
            a.a7 = fma(v.v17, w3, fma(v.v18, w4, a.a7));
        }
    }
    *acc = a;
}

fn dw_store_row(acc: ptr<function, DwAcc>, img: u32, oy: u32, ox0: u32, c0: u32, b: vec4<f32>) {
    if (oy >= p.oh) { return; }
    let a = *acc;
    let pix0 = (img * p.oh + oy) * p.ow + ox0;
    let nvalid = min(TP, p.ow - ox0);
    if (0u < nvalid) { store4(pix0 + 0u, c0, p.groups, a.a0 + b); }
    if (1u < nvalid) { store4(pix0 + 1u, c0, p.groups, a.a1 + b); }
    if (2u < nvalid) { store4(pix0 + 2u, c0, p.groups, a.a2 + b); }
    if (3u < nvalid) { store4(pix0 + 3u, c0, p.groups, a.a3 + b); }
    if (4u < nvalid) { store4(pix0 + 4u, c0, p.groups, a.a4 + b); }
    if (5u < nvalid) { store4(pix0 + 5u, c0, p.groups, a.a5 + b); }
    if (6u < nvalid) { store4(pix0 + 6u, c0, p.groups, a.a6 + b); }
    if (7u < nvalid) { store4(pix0 + 7u, c0, p.groups, a.a7 + b); }
}

fn conv2d_dw_slide(img: u32, oy0: u32, ox0: u32, c4: u32) {
    let c0 = c4 * 4u;
    let cin_off = p.in_co + c0;
    let nc = p.groups - c0;
    let r0 = dw_load_row(0u, c4);
    let r1 = dw_load_row(1u, c4);
    let r2 = dw_load_row(2u, c4);
    let r3 = dw_load_row(3u, c4);
    let r4 = dw_load_row(4u, c4);
    var acc0 = DwAcc(); var acc1 = DwAcc(); var acc2 = DwAcc(); var acc3 = DwAcc();
    let pn = pre_norm(img, c4);
    let iy0 = i32(oy0 * STRIDE) - i32(p.pad_y);
    let ix0 = i32(ox0 * STRIDE) - i32(p.pad_x);
    // Input row j feeds output row r at kernel row j - r * STRIDE.
    let nrows = (ROWS - 1u) * STRIDE + KH;
    for (var j = 0u; j < nrows; j++) {
        let iy = iy0 + i32(j);
        if (iy < 0 || iy >= i32(p.ih)) { continue; }
        var s = dw_load_win((img * p.ih + u32(iy)) * p.iw, ix0, cin_off, nc, pn);
        if (j < KH) { dw_acc_row(&acc0, &s, dw_pick(j, r0, r1, r2, r3, r4)); }
        if (ROWS > 1u && j >= STRIDE && j - STRIDE < KH) {
            dw_acc_row(&acc1, &s, dw_pick(j - STRIDE, r0, r1, r2, r3, r4));
        }
        if (ROWS > 2u && j >= 2u * STRIDE && j - 2u * STRIDE < KH) {
            dw_acc_row(&acc2, &s, dw_pick(j - 2u * STRIDE, r0, r1, r2, r3, r4));
        }
        if (ROWS > 3u && j >= 3u * STRIDE && j - 3u * STRIDE < KH) {
            dw_acc_row(&acc3, &s, dw_pick(j - 3u * STRIDE, r0, r1, r2, r3, r4));
        }
    }
    let b = bias[c4];
    dw_store_row(&acc0, img, oy0, ox0, c0, b);
    if (ROWS > 1u) { dw_store_row(&acc1, img, oy0 + 1u, ox0, c0, b); }
    if (ROWS > 2u) { dw_store_row(&acc2, img, oy0 + 2u, ox0, c0, b); }
    if (ROWS > 3u) { dw_store_row(&acc3, img, oy0 + 3u, ox0, c0, b); }
}

@compute @workgroup_size(WG)
fn conv2d_dw(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    // Row tiles of ROWS rows (p.tiles_h per image; ROWS = 1 off the fast path).
    let t = gid.x;
    if (t >= p.n * p.tiles_h * p.tiles_w) { return; }
    let tile = t % p.tiles_w;
    let row = t / p.tiles_w;
    let oy = (row % p.tiles_h) * ROWS;
    let img = row / p.tiles_h;
    let ox0 = tile * TP;
    if (dw_fast()) {
        conv2d_dw_slide(img, oy, ox0, wid.z);
        return;
    }
    // Depthwise: one vec4 of channels per invocation (TC4 = 1), groups = channels.
    let c0 = wid.z * 4u;
    let cin_off = p.in_co + c0;
    let nc = p.groups - c0;
    var a0 = mat4x4<f32>(); var a1 = mat4x4<f32>(); var a2 = mat4x4<f32>(); var a3 = mat4x4<f32>();
    var a4 = mat4x4<f32>(); var a5 = mat4x4<f32>(); var a6 = mat4x4<f32>(); var a7 = mat4x4<f32>();
    var a8 = mat4x4<f32>(); var a9 = mat4x4<f32>(); var a10 = mat4x4<f32>(); var a11 = mat4x4<f32>();
    var a12 = mat4x4<f32>(); var a13 = mat4x4<f32>(); var a14 = mat4x4<f32>(); var a15 = mat4x4<f32>();
    let iy0 = i32(oy * STRIDE) - i32(p.pad_y);
    for (var ky = 0u; ky < KH; ky++) {
        let iy = iy0 + i32(ky * DIL);
        if (iy < 0 || iy >= i32(p.ih)) { continue; }
        let rowbase = (img * p.ih + u32(iy)) * p.iw;
        for (var kx = 0u; kx < KW; kx++) {
            let b0 = tap(rowbase, ox0, kx, cin_off); let b1 = tap(rowbase, ox0 + 1u, kx, cin_off);
            let b2 = tap(rowbase, ox0 + 2u, kx, cin_off); let b3 = tap(rowbase, ox0 + 3u, kx, cin_off);
            var b4 = INVALID; var b5 = INVALID; var b6 = INVALID; var b7 = INVALID;
            var b8 = INVALID; var b9 = INVALID; var b10 = INVALID; var b11 = INVALID;
            var b12 = INVALID; var b13 = INVALID; var b14 = INVALID; var b15 = INVALID;
            if (TP > 4u) {
                b4 = tap(rowbase, ox0 + 4u, kx, cin_off);
                b5 = tap(rowbase, ox0 + 5u, kx, cin_off);
                b6 = tap(rowbase, ox0 + 6u, kx, cin_off);
                b7 = tap(rowbase, ox0 + 7u, kx, cin_off);
            }
            if (TP > 8u) {
                b8 = tap(rowbase, ox0 + 8u, kx, cin_off);
                b9 = tap(rowbase, ox0 + 9u, kx, cin_off);
                b10 = tap(rowbase, ox0 + 10u, kx, cin_off);
                b11 = tap(rowbase, ox0 + 11u, kx, cin_off);
                b12 = tap(rowbase, ox0 + 12u, kx, cin_off);
                b13 = tap(rowbase, ox0 + 13u, kx, cin_off);
                b14 = tap(rowbase, ox0 + 14u, kx, cin_off);
                b15 = tap(rowbase, ox0 + 15u, kx, cin_off);
            }
            let w = wtl((ky * KW + kx) * p.cout_g4 + wid.z);
            a0[0] = fma(ldx4(b0, nc), w, a0[0]);
            a1[0] = fma(ldx4(b1, nc), w, a1[0]);
            a2[0] = fma(ldx4(b2, nc), w, a2[0]);
            a3[0] = fma(ldx4(b3, nc), w, a3[0]);
            if (TP > 4u) {
                a4[0] = fma(ldx4(b4, nc), w, a4[0]);
                a5[0] = fma(ldx4(b5, nc), w, a5[0]);
                a6[0] = fma(ldx4(b6, nc), w, a6[0]);
                a7[0] = fma(ldx4(b7, nc), w, a7[0]);
            }
            if (TP > 8u) {
                a8[0] = fma(ldx4(b8, nc), w, a8[0]);
                a9[0] = fma(ldx4(b9, nc), w, a9[0]);
                a10[0] = fma(ldx4(b10, nc), w, a10[0]);
                a11[0] = fma(ldx4(b11, nc), w, a11[0]);
                a12[0] = fma(ldx4(b12, nc), w, a12[0]);
                a13[0] = fma(ldx4(b13, nc), w, a13[0]);
                a14[0] = fma(ldx4(b14, nc), w, a14[0]);
                a15[0] = fma(ldx4(b15, nc), w, a15[0]);
            }
        }
    }
    let cbase = c0;
    let c_end = p.groups;
    let bm = load_bias(wid.z);
    let pix0 = (img * p.oh + oy) * p.ow + ox0;
    let nvalid = min(TP, p.ow - ox0);
    if (0u < nvalid) { store_px(pix0 + 0u, cbase, c_end, bm, a0); }
    if (1u < nvalid) { store_px(pix0 + 1u, cbase, c_end, bm, a1); }
    if (2u < nvalid) { store_px(pix0 + 2u, cbase, c_end, bm, a2); }
    if (3u < nvalid) { store_px(pix0 + 3u, cbase, c_end, bm, a3); }
    if (4u < nvalid) { store_px(pix0 + 4u, cbase, c_end, bm, a4); }
    if (5u < nvalid) { store_px(pix0 + 5u, cbase, c_end, bm, a5); }
    if (6u < nvalid) { store_px(pix0 + 6u, cbase, c_end, bm, a6); }
    if (7u < nvalid) { store_px(pix0 + 7u, cbase, c_end, bm, a7); }
    if (8u < nvalid) { store_px(pix0 + 8u, cbase, c_end, bm, a8); }
    if (9u < nvalid) { store_px(pix0 + 9u, cbase, c_end, bm, a9); }
    if (10u < nvalid) { store_px(pix0 + 10u, cbase, c_end, bm, a10); }
    if (11u < nvalid) { store_px(pix0 + 11u, cbase, c_end, bm, a11); }
    if (12u < nvalid) { store_px(pix0 + 12u, cbase, c_end, bm, a12); }
    if (13u < nvalid) { store_px(pix0 + 13u, cbase, c_end, bm, a13); }
    if (14u < nvalid) { store_px(pix0 + 14u, cbase, c_end, bm, a14); }
    if (15u < nvalid) { store_px(pix0 + 15u, cbase, c_end, bm, a15); }
}
