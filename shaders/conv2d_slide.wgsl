// conv2d_slide.wgsl: dense 3x3 convolution, stride 1, any dilation, padding and groups, with a
// sliding row window: the CPU-adapter path of `Conv2d` where it applies
// (`ops::conv2d::SlideTile`). Same params, bindings, weights ([g][ky][kx][ci][cout_g4] vec4)
// and fused epilogue as `conv2d` (conv_common.wgsl, conv2d.wgsl).
//
// Why: on llvmpipe every storage load is a scalar loop over the SIMD lanes, so loads, not FMAs,
// bound the dense conv. `conv2d` loads one input vec4 per output pixel and tap (9 per pixel for
// 3x3). Here an invocation computes TP (8 or 16) output pixels of each of ROWS (1 ..= 4) rows:
// all taps of one input row are served from one window of TP + 2 vec4s loaded once, and each
// tap's weights are loaded once for all rows (input row ky + r feeds output row r at tap row
// ky). Per 4 input channels that is (KH + ROWS - 1) * (TP + 2) input loads and 3 * KH * 4 * TC4
// weight loads for TP * ROWS pixels, against 9 * TP + 9 * 4 * TC4 for TP pixels in `conv2d`:
// 4.7x fewer loads per output for 16 px x 4 rows x 16 channels.
//
// Dilation d: the output pixels of a tile are d columns apart (ox = ox0 + p * d) and its rows d
// apart, so the taps of pixel p at kx are window entry p + kx (a conv with dilation d is d x d
// interleaved dilation-1 convs): the same window code for every d. Summation order per output:
// input channel blocks of 4, then ky, kx, the 4 channels in order (not `conv2d`'s order; both
// are held to the f64 CPU reference).

override ROWS: u32 = 1u; // 1 ..= 4

// The dilation is `p.dil`, not conv2d.wgsl's `DIL` constant: one pipeline for every dilation
// (the student's d1 and d2 fusion convs), since each specialisation of this kernel costs
// llvmpipe ~10 s to compile and the runtime multiplies in the index math cost nothing
// measurable next to the FMAs.

// One input row's window: TP + 2 vec4s (4 input channels of TP + 2 columns d apart).
struct Win {
    v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>, v4: vec4<f32>, v5: vec4<f32>,
    v6: vec4<f32>, v7: vec4<f32>, v8: vec4<f32>, v9: vec4<f32>, v10: vec4<f32>, v11: vec4<f32>,
    v12: vec4<f32>, v13: vec4<f32>, v14: vec4<f32>, v15: vec4<f32>, v16: vec4<f32>, v17: vec4<f32>,
}

// One output row's register tile: TP pixels x 4 * TC4 channels. Struct fields with constant
// names stay in registers after inlining (llvmpipe keeps indexed private arrays in memory).
struct Acc {
    a0: mat4x4<f32>, a1: mat4x4<f32>, a2: mat4x4<f32>, a3: mat4x4<f32>,
    a4: mat4x4<f32>, a5: mat4x4<f32>, a6: mat4x4<f32>, a7: mat4x4<f32>,
    a8: mat4x4<f32>, a9: mat4x4<f32>, a10: mat4x4<f32>, a11: mat4x4<f32>,
    a12: mat4x4<f32>, a13: mat4x4<f32>, a14: mat4x4<f32>, a15: mat4x4<f32>,
}

// Window entry j of one input row: 4 input channels (from `c0`, `nc` of them valid) at column
// ix0 + j * d; zero outside the image and past the group's channels. Branch-free selects:
// divergent branches run both sides on llvmpipe. XV4: one vec4 load; else four component
// loads (the same values, so both paths give the same bits).
fn win_load(rowbase: u32, ok_row: bool, ix0: i32, j: u32, c0: u32, nc: u32) -> vec4<f32> {
    let ix = ix0 + i32(j * p.dil);
    let ok = ok_row && ix >= 0 && ix < i32(p.iw);
    let b = (rowbase + u32(clamp(ix, 0, i32(p.iw) - 1))) * p.in_cs + c0;
    if (XV4 != 0u) { return select(vec4<f32>(0.0), x[b >> 2u], ok); }
    return vec4<f32>(
        select(0.0, xs(b), ok),
        select(0.0, xs(b + 1u), ok && nc > 1u),
        select(0.0, xs(b + 2u), ok && nc > 2u),
        select(0.0, xs(b + 3u), ok && nc > 3u));
}

fn load_win(img: u32, iy: i32, ix0: i32, c0: u32, nc: u32) -> Win {
    let ok_row = iy >= 0 && iy < i32(p.ih);
    let rb = (img * p.ih + u32(clamp(iy, 0, i32(p.ih) - 1))) * p.iw;
    var s = Win();
    s.v0 = win_load(rb, ok_row, ix0, 0u, c0, nc);
    s.v1 = win_load(rb, ok_row, ix0, 1u, c0, nc);
    s.v2 = win_load(rb, ok_row, ix0, 2u, c0, nc);
    s.v3 = win_load(rb, ok_row, ix0, 3u, c0, nc);
    s.v4 = win_load(rb, ok_row, ix0, 4u, c0, nc);
    s.v5 = win_load(rb, ok_row, ix0, 5u, c0, nc);
    s.v6 = win_load(rb, ok_row, ix0, 6u, c0, nc);
    s.v7 = win_load(rb, ok_row, ix0, 7u, c0, nc);
    s.v8 = win_load(rb, ok_row, ix0, 8u, c0, nc);
    s.v9 = win_load(rb, ok_row, ix0, 9u, c0, nc);
    if (TP > 8u) {
        s.v10 = win_load(rb, ok_row, ix0, 10u, c0, nc);
        s.v11 = win_load(rb, ok_row, ix0, 11u, c0, nc);
        s.v12 = win_load(rb, ok_row, ix0, 12u, c0, nc);
        s.v13 = win_load(rb, ok_row, ix0, 13u, c0, nc);
        s.v14 = win_load(rb, ok_row, ix0, 14u, c0, nc);
        s.v15 = win_load(rb, ok_row, ix0, 15u, c0, nc);
        s.v16 = win_load(rb, ok_row, ix0, 16u, c0, nc);
        s.v17 = win_load(rb, ok_row, ix0, 17u, c0, nc);
    }
    return s;
}

// Tap kx = 0, 1, 2 of one window row into one output row: pixel p reads window entry p + kx.
// Three written-out shifts: named fields need constant names.
fn row_k0(a: ptr<function, Acc>, s: ptr<function, Win>, w: W4) {
    (*a).a0 = acc_px((*a).a0, (*s).v0, w); (*a).a1 = acc_px((*a).a1, (*s).v1, w);
    (*a).a2 = acc_px((*a).a2, (*s).v2, w); (*a).a3 = acc_px((*a).a3, (*s).v3, w);
    (*a).a4 = acc_px((*a).a4, (*s).v4, w); (*a).a5 = acc_px((*a).a5, (*s).v5, w);
    (*a).a6 = acc_px((*a).a6, (*s).v6, w); (*a).a7 = acc_px((*a).a7, (*s).v7, w);
    if (TP > 8u) {
        (*a).a8 = acc_px((*a).a8, (*s).v8, w); (*a).a9 = acc_px((*a).a9, (*s).v9, w);
        (*a).a10 = acc_px((*a).a10, (*s).v10, w); (*a).a11 = acc_px((*a).a11, (*s).v11, w);
        (*a).a12 = acc_px((*a).a12, (*s).v12, w); (*a).a13 = acc_px((*a).a13, (*s).v13, w);
        (*a).a14 = acc_px((*a).a14, (*s).v14, w); (*a).a15 = acc_px((*a).a15, (*s).v15, w);
    }
}

fn row_k1(a: ptr<function, Acc>, s: ptr<function, Win>, w: W4) {
    (*a).a0 = acc_px((*a).a0, (*s).v1, w); (*a).a1 = acc_px((*a).a1, (*s).v2, w);
    (*a).a2 = acc_px((*a).a2, (*s).v3, w); (*a).a3 = acc_px((*a).a3, (*s).v4, w);
    (*a).a4 = acc_px((*a).a4, (*s).v5, w); (*a).a5 = acc_px((*a).a5, (*s).v6, w);
    (*a).a6 = acc_px((*a).a6, (*s).v7, w); (*a).a7 = acc_px((*a).a7, (*s).v8, w);
    if (TP > 8u) {
        (*a).a8 = acc_px((*a).a8, (*s).v9, w); (*a).a9 = acc_px((*a).a9, (*s).v10, w);
        (*a).a10 = acc_px((*a).a10, (*s).v11, w); (*a).a11 = acc_px((*a).a11, (*s).v12, w);
        (*a).a12 = acc_px((*a).a12, (*s).v13, w); (*a).a13 = acc_px((*a).a13, (*s).v14, w);
        (*a).a14 = acc_px((*a).a14, (*s).v15, w); (*a).a15 = acc_px((*a).a15, (*s).v16, w);
    }
}

fn row_k2(a: ptr<function, Acc>, s: ptr<function, Win>, w: W4) {
    (*a).a0 = acc_px((*a).a0, (*s).v2, w); (*a).a1 = acc_px((*a).a1, (*s).v3, w);
    (*a).a2 = acc_px((*a).a2, (*s).v4, w); (*a).a3 = acc_px((*a).a3, (*s).v5, w);
    (*a).a4 = acc_px((*a).a4, (*s).v6, w); (*a).a5 = acc_px((*a).a5, (*s).v7, w);
    (*a).a6 = acc_px((*a).a6, (*s).v8, w); (*a).a7 = acc_px((*a).a7, (*s).v9, w);
    if (TP > 8u) {
        (*a).a8 = acc_px((*a).a8, (*s).v10, w); (*a).a9 = acc_px((*a).a9, (*s).v11, w);
        (*a).a10 = acc_px((*a).a10, (*s).v12, w); (*a).a11 = acc_px((*a).a11, (*s).v13, w);
        (*a).a12 = acc_px((*a).a12, (*s).v14, w); (*a).a13 = acc_px((*a).a13, (*s).v15, w);
        (*a).a14 = acc_px((*a).a14, (*s).v16, w); (*a).a15 = acc_px((*a).a15, (*s).v17, w);
    }
}

// Bias, activation, residual and store of one output row's tile; pixels d apart.
fn store_row_tile(a: ptr<function, Acc>, pix0: u32, step: u32, nvalid: u32, cbase: u32, c_end: u32, bm: mat4x4<f32>) {
    if (0u < nvalid) { store_px(pix0, cbase, c_end, bm, (*a).a0); }
    if (1u < nvalid) { store_px(pix0 + step, cbase, c_end, bm, (*a).a1); }
    if (2u < nvalid) { store_px(pix0 + 2u * step, cbase, c_end, bm, (*a).a2); }
    if (3u < nvalid) { store_px(pix0 + 3u * step, cbase, c_end, bm, (*a).a3); }
    if (4u < nvalid) { store_px(pix0 + 4u * step, cbase, c_end, bm, (*a).a4); }
    if (5u < nvalid) { store_px(pix0 + 5u * step, cbase, c_end, bm, (*a).a5); }
    if (6u < nvalid) { store_px(pix0 + 6u * step, cbase, c_end, bm, (*a).a6); }
    if (7u < nvalid) { store_px(pix0 + 7u * step, cbase, c_end, bm, (*a).a7); }
    if (8u < nvalid) { store_px(pix0 + 8u * step, cbase, c_end, bm, (*a).a8); }
    if (9u < nvalid) { store_px(pix0 + 9u * step, cbase, c_end, bm, (*a).a9); }
    if (10u < nvalid) { store_px(pix0 + 10u * step, cbase, c_end, bm, (*a).a10); }
    if (11u < nvalid) { store_px(pix0 + 11u * step, cbase, c_end, bm, (*a).a11); }
    if (12u < nvalid) { store_px(pix0 + 12u * step, cbase, c_end, bm, (*a).a12); }
    if (13u < nvalid) { store_px(pix0 + 13u * step, cbase, c_end, bm, (*a).a13); }
    if (14u < nvalid) { store_px(pix0 + 14u * step, cbase, c_end, bm, (*a).a14); }
    if (15u < nvalid) { store_px(pix0 + 15u * step, cbase, c_end, bm, (*a).a15); }
}

// Invocation t: image, row tile, column tile (p.tiles_w column tiles per row, p.tiles_h row
// tiles per image). Column tile = (group, phase): ox0 = group * TP * d + phase; row tile
// likewise with ROWS * d rows per group. Tiles of the last group may start past the edge.
@compute @workgroup_size(WG)
fn conv2d_slide(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let t = gid.x;
    let rows_t = p.tiles_h;
    if (t >= p.n * rows_t * p.tiles_w) { return; }
    let ct = t % p.tiles_w;
    let rt = (t / p.tiles_w) % rows_t;
    let img = t / (p.tiles_w * rows_t);
    let ox0 = (ct / p.dil) * TP * p.dil + ct % p.dil;
    let oy0 = (rt / p.dil) * ROWS * p.dil + rt % p.dil;
    if (ox0 >= p.ow || oy0 >= p.oh) { return; }
    let g = wid.z / p.cblocks;
    let cb = wid.z % p.cblocks;
    let cin_off = p.in_co + g * p.cin_g;
    var a0 = Acc();
    var a1 = Acc();
    var a2 = Acc();
    var a3 = Acc();
    let ix0 = i32(ox0) - i32(p.pad_x);
    let iy0 = i32(oy0) - i32(p.pad_y);
    let d = i32(p.dil);
    let kstep = p.cin_g * p.cout_g4;
    // Blocks of 4 input channels; a last partial block reads zeros past cin_g, times the
    // weights that follow in the buffer (the next tap's; past the end at the group's last tap,
    // where wgpu's bounds checks clamp or zero the read): finite, so the products are zeros.
    for (var ci4 = 0u; ci4 < (p.cin_g + 3u) / 4u; ci4++) {
        let c0 = cin_off + 4u * ci4;
        let nc = p.cin_g - 4u * ci4;
        // s_r holds input row ky + r (in steps of d), which output row r reads at tap row ky.
        var s0 = load_win(img, iy0, ix0, c0, nc);
        var s1 = Win(); var s2 = Win(); var s3 = Win();
        if (ROWS > 1u) { s1 = load_win(img, iy0 + d, ix0, c0, nc); }
        if (ROWS > 2u) { s2 = load_win(img, iy0 + 2 * d, ix0, c0, nc); }
        if (ROWS > 3u) { s3 = load_win(img, iy0 + 3 * d, ix0, c0, nc); }
        for (var ky = 0u; ky < KH; ky++) {
            let wbase = ((g * KH + ky) * 3u) * kstep + 4u * ci4 * p.cout_g4 + cb * TC4;
            {
                let w = load_w4(wbase);
                row_k0(&a0, &s0, w);
                if (ROWS > 1u) { row_k0(&a1, &s1, w); }
                if (ROWS > 2u) { row_k0(&a2, &s2, w); }
                if (ROWS > 3u) { row_k0(&a3, &s3, w); }
            }
            {
                let w = load_w4(wbase + kstep);
                row_k1(&a0, &s0, w);
                if (ROWS > 1u) { row_k1(&a1, &s1, w); }
                if (ROWS > 2u) { row_k1(&a2, &s2, w); }
                if (ROWS > 3u) { row_k1(&a3, &s3, w); }
            }
            {
                let w = load_w4(wbase + 2u * kstep);
                row_k2(&a0, &s0, w);
                if (ROWS > 1u) { row_k2(&a1, &s1, w); }
                if (ROWS > 2u) { row_k2(&a2, &s2, w); }
                if (ROWS > 3u) { row_k2(&a3, &s3, w); }
            }
            if (ky + 1u < KH) {
                // Shift the windows up one row; only the newest row is loaded.
                let next = load_win(img, iy0 + i32(ky + ROWS) * d, ix0, c0, nc);
                if (ROWS == 1u) { s0 = next; }
                if (ROWS == 2u) { s0 = s1; s1 = next; }
                if (ROWS == 3u) { s0 = s1; s1 = s2; s2 = next; }
                if (ROWS == 4u) { s0 = s1; s1 = s2; s2 = s3; s3 = next; }
            }
        }
    }
    let cbase = g * p.cout_g + cb * TC4 * 4u;
    let c_end = g * p.cout_g + p.cout_g;
    let bm = load_bias(g * p.cout_g4 + cb * TC4);
    // Pixels ox0 + k * d for k < nvalid lie inside the row.
    let nvalid = min(TP, (p.ow - ox0 + p.dil - 1u) / p.dil);
    let pix0 = (img * p.oh + oy0) * p.ow + ox0;
    store_row_tile(&a0, pix0, p.dil, nvalid, cbase, c_end, bm);
    if (ROWS > 1u && oy0 + p.dil < p.oh) { store_row_tile(&a1, pix0 + p.dil * p.ow, p.dil, nvalid, cbase, c_end, bm); }
    if (ROWS > 2u && oy0 + 2u * p.dil < p.oh) { store_row_tile(&a2, pix0 + 2u * p.dil * p.ow, p.dil, nvalid, cbase, c_end, bm); }
    if (ROWS > 3u && oy0 + 3u * p.dil < p.oh) { store_row_tile(&a3, pix0 + 3u * p.dil * p.ow, p.dil, nvalid, cbase, c_end, bm); }
}
