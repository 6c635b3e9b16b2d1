// conv2d_up.wgsl: bilinear 2x upsampling (align_corners=False, edge-clamped, as `upsample2x`)
// fused into the 3x3 convolution that follows it (stride 1, padding 1, one group): y =
// act(conv(up2x(x), w) + b) [+ res], x at the low resolution (p.ih x p.iw), y at 2x
// (p.oh = 2 ih, p.ow = 2 iw). `ops::upconv`; weights, params, bindings and epilogue as
// `conv2d`'s; window, tile and tap code from conv2d_slide.wgsl.
//
// Why: the upsampled tensor is 4x the input, and on llvmpipe storage accesses (scalar loops
// over the lanes) bound both kernels. Here an invocation computes 16 output columns x 4 output
// rows; per 4 input channels it loads the 4 low-resolution rows x 10 columns that the six
// upsampled rows x 18 columns its taps read depend on, and forms those in registers: 40 loads
// instead of the upsample's 4 loads + 1 store per upsampled value and the conv's 6 x 18 window
// loads; the upsampled tensor is never written.
//
// Upsampled column X = 2m reads (m - 1, m) with weights (0.25, 0.75), X = 2m + 1 reads
// (m, m + 1) with (0.75, 0.25), indices clamped to the grid (which reproduces the clamped
// edge: X = 0 is x[0]); rows the same. Taps outside the upsampled grid read 0 (the conv's
// padding). Horizontal then vertical, as `upsample2x`, so the upsampled values agree with it
// up to the clamped edges' rounding.

// POST = 1 (U's tail, `upconv::add_tail`): the 1x1 conv after this one, y = W2 t + b2 [+ res]
// with t = act(conv(up2x(x)) + b), 8 channels each, applied to the tile in registers before the
// store, so t is never written nor read back. W2 and b2 follow the conv's bias in the bias
// buffer: vec4 2 + 2k + h holds W2[4h .. 4h + 4][k], vec4 18 + h holds b2[4h .. 4h + 4]. Loaded
// once per invocation (the same address on every lane) into private memory.
struct Post {
    m00: mat4x4<f32>, m01: mat4x4<f32>, m10: mat4x4<f32>, m11: mat4x4<f32>, b: vec4<f32>, c: vec4<f32>,
}

var<private> post: Post;

fn load_post() -> Post {
    var q = Post();
    // m{h}{j}: output half h, input half j; column i is input channel 4j + i.
    for (var i = 0u; i < 4u; i++) {
        q.m00[i] = bias[2u + 2u * i];
        q.m10[i] = bias[3u + 2u * i];
        q.m01[i] = bias[10u + 2u * i];
        q.m11[i] = bias[11u + 2u * i];
    }
    q.b = bias[18u];
    q.c = bias[19u];
    return q;
}

// The fused tail of one pixel: v0, v1 = conv + bias (channels 0..3, 4..7) before activation.
fn store_post(pix: u32, v0: vec4<f32>, v1: vec4<f32>) {
    let t0 = activate4(v0, ACT);
    let t1 = activate4(v1, ACT);
    store4_lin(pix, 0u, 8u, post.m00 * t0 + post.m01 * t1 + post.b);
    store4_lin(pix, 4u, 8u, post.m10 * t0 + post.m11 * t1 + post.c);
}

// DOWN = 1 (with POST): the tile also writes its output's 2x2 means (`downsample2x`'s sum,
// in its order) into `dn`, pixel (img, Y / 2, X / 2) at channel DN_CO of a view with channel
// stride DN_CS: the next BEV step's down(S) without the pass that reads S back. Whole tiles
// only (ow a multiple of 16, oh of 4) and whole-vec4 views (the op checks).
override DOWN: u32 = 0u;
override DN_CS: u32 = 8u;
override DN_CO: u32 = 0u;
@group(0) @binding(6) var<storage, read_write> dn: array<vec4<f32>>;

// What `store_post` stores at pixel `pix` (residual included; YV4), stored, and returned.
fn post_px(pix: u32, a: mat4x4<f32>, bm: mat4x4<f32>) -> mat2x4<f32> {
    let t0 = activate4(a[0] + bm[0], ACT);
    let t1 = activate4(a[1] + bm[1], ACT);
    var o0 = post.m00 * t0 + post.m01 * t1 + post.b;
    var o1 = post.m10 * t0 + post.m11 * t1 + post.c;
    if (RES != 0u) {
        let rb = pix * p.res_cs + p.res_co;
        o0 += res[rb >> 2u];
        o1 += res[(rb >> 2u) + 1u];
    }
    let ob = pix * p.out_cs + p.out_co;
    y[ob >> 2u] = o0;
    y[(ob >> 2u) + 1u] = o1;
    return mat2x4<f32>(o0, o1);
}

// Output pixels (Y, X), (Y, X + 1), (Y + 1, X), (Y + 1, X + 1) of image img (Y, X even) and
// their mean into `dn`.
fn down_quad(img: u32, oy: u32, ox: u32, q00: mat4x4<f32>, q01: mat4x4<f32>, q10: mat4x4<f32>, q11: mat4x4<f32>, bm: mat4x4<f32>) {
    let pix = (img * p.oh + oy) * p.ow + ox;
    let v00 = post_px(pix, q00, bm);
    let v01 = post_px(pix + 1u, q01, bm);
    let v10 = post_px(pix + p.ow, q10, bm);
    let v11 = post_px(pix + p.ow + 1u, q11, bm);
    let db = (((img * (p.oh / 2u) + oy / 2u) * (p.ow / 2u) + ox / 2u) * DN_CS + DN_CO) >> 2u;
    dn[db] = 0.25 * (v00[0] + v01[0] + v10[0] + v11[0]);
    dn[db + 1u] = 0.25 * (v00[1] + v01[1] + v10[1] + v11[1]);
}

// Row pair (r0, r1) at output row oy of a DOWN tile: 8 quads along the 16 columns.
fn down_rows(img: u32, oy: u32, ox0: u32, r0: ptr<function, Acc>, r1: ptr<function, Acc>, bm: mat4x4<f32>) {
    let a = *r0;
    let b = *r1;
    down_quad(img, oy, ox0, a.a0, a.a1, b.a0, b.a1, bm);
    down_quad(img, oy, ox0 + 2u, a.a2, a.a3, b.a2, b.a3, bm);
    down_quad(img, oy, ox0 + 4u, a.a4, a.a5, b.a4, b.a5, bm);
    down_quad(img, oy, ox0 + 6u, a.a6, a.a7, b.a6, b.a7, bm);
    down_quad(img, oy, ox0 + 8u, a.a8, a.a9, b.a8, b.a9, bm);
    down_quad(img, oy, ox0 + 10u, a.a10, a.a11, b.a10, b.a11, bm);
    down_quad(img, oy, ox0 + 12u, a.a12, a.a13, b.a12, b.a13, bm);
    down_quad(img, oy, ox0 + 14u, a.a14, a.a15, b.a14, b.a15, bm);
}

// Low-resolution column window entry k (column m0 - 1 + k, clamped) of row `iy` (clamped).
fn up_load(rb: u32, m: i32, c0: u32, nc: u32) -> vec4<f32> {
    let b = (rb + u32(clamp(m, 0, i32(p.iw) - 1))) * p.in_cs + c0;
    if (XV4 != 0u) { return x[b >> 2u]; }
    return vec4<f32>(
        xs(b),
        select(0.0, xs(b + 1u), nc > 1u),
        select(0.0, xs(b + 2u), nc > 2u),
        select(0.0, xs(b + 3u), nc > 3u));
}

// One low-resolution row (10 columns from m0 - 1), interpolated along x into the 18 upsampled
// columns X0 - 1 .. X0 + 16 (X0 = 2 m0); columns outside [0, ow) are 0.
fn up_row(img: u32, iy: i32, m0: i32, c0: u32, nc: u32) -> Win {
    let rb = (img * p.ih + u32(clamp(iy, 0, i32(p.ih) - 1))) * p.iw;
    let h0 = up_load(rb, m0 - 1, c0, nc);
    let h1 = up_load(rb, m0, c0, nc);
    let h2 = up_load(rb, m0 + 1, c0, nc);
    let h3 = up_load(rb, m0 + 2, c0, nc);
    let h4 = up_load(rb, m0 + 3, c0, nc);
    let h5 = up_load(rb, m0 + 4, c0, nc);
    let h6 = up_load(rb, m0 + 5, c0, nc);
    let h7 = up_load(rb, m0 + 6, c0, nc);
    let h8 = up_load(rb, m0 + 7, c0, nc);
    let h9 = up_load(rb, m0 + 8, c0, nc);
    let x0 = 2 * m0 - 1;
    let z = vec4<f32>(0.0);
    let ow = i32(p.ow);
    var s = Win();
    // Entry j is column x0 + j: odd columns (j even) weight (0.75, 0.25), even ones (0.25, 0.75).
    s.v0 = select(z, mix(h0, h1, 0.25), x0 >= 0);
    s.v1 = select(z, mix(h0, h1, 0.75), x0 + 1 < ow);
    s.v2 = select(z, mix(h1, h2, 0.25), x0 + 2 < ow);
    s.v3 = select(z, mix(h1, h2, 0.75), x0 + 3 < ow);
    s.v4 = select(z, mix(h2, h3, 0.25), x0 + 4 < ow);
    s.v5 = select(z, mix(h2, h3, 0.75), x0 + 5 < ow);
    s.v6 = select(z, mix(h3, h4, 0.25), x0 + 6 < ow);
    s.v7 = select(z, mix(h3, h4, 0.75), x0 + 7 < ow);
    s.v8 = select(z, mix(h4, h5, 0.25), x0 + 8 < ow);
    s.v9 = select(z, mix(h4, h5, 0.75), x0 + 9 < ow);
    s.v10 = select(z, mix(h5, h6, 0.25), x0 + 10 < ow);
    s.v11 = select(z, mix(h5, h6, 0.75), x0 + 11 < ow);
    s.v12 = select(z, mix(h6, h7, 0.25), x0 + 12 < ow);
    s.v13 = select(z, mix(h6, h7, 0.75), x0 + 13 < ow);
    s.v14 = select(z, mix(h7, h8, 0.25), x0 + 14 < ow);
    s.v15 = select(z, mix(h7, h8, 0.75), x0 + 15 < ow);
    s.v16 = select(z, mix(h8, h9, 0.25), x0 + 16 < ow);
    s.v17 = select(z, mix(h8, h9, 0.75), x0 + 17 < ow);
    return s;
}

// Upsampled row between two x-interpolated low-resolution rows (weight t on `b`); 0 when the
// row `y` lies outside [0, oh).
fn up_mix(a: ptr<function, Win>, b: ptr<function, Win>, t: f32, y: i32) -> Win {
    let ok = y >= 0 && y < i32(p.oh);
    let z = vec4<f32>(0.0);
    var s = Win();
    s.v0 = select(z, mix((*a).v0, (*b).v0, t), ok);
    s.v1 = select(z, mix((*a).v1, (*b).v1, t), ok);
    s.v2 = select(z, mix((*a).v2, (*b).v2, t), ok);
    s.v3 = select(z, mix((*a).v3, (*b).v3, t), ok);
    s.v4 = select(z, mix((*a).v4, (*b).v4, t), ok);
    s.v5 = select(z, mix((*a).v5, (*b).v5, t), ok);
    s.v6 = select(z, mix((*a).v6, (*b).v6, t), ok);
    s.v7 = select(z, mix((*a).v7, (*b).v7, t), ok);
    s.v8 = select(z, mix((*a).v8, (*b).v8, t), ok);
    s.v9 = select(z, mix((*a).v9, (*b).v9, t), ok);
    s.v10 = select(z, mix((*a).v10, (*b).v10, t), ok);
    s.v11 = select(z, mix((*a).v11, (*b).v11, t), ok);
    s.v12 = select(z, mix((*a).v12, (*b).v12, t), ok);
    s.v13 = select(z, mix((*a).v13, (*b).v13, t), ok);
    s.v14 = select(z, mix((*a).v14, (*b).v14, t), ok);
    s.v15 = select(z, mix((*a).v15, (*b).v15, t), ok);
    s.v16 = select(z, mix((*a).v16, (*b).v16, t), ok);
    s.v17 = select(z, mix((*a).v17, (*b).v17, t), ok);
    return s;
}

// Invocation t: image, row tile (4 output rows from Y0 = 4 rt), column tile (16 output columns
// from X0 = 16 ct). TP must be 16 (the window and store code of conv2d_slide.wgsl).
@compute @workgroup_size(WG)
fn conv2d_up(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let t = gid.x;
    if (t >= p.n * p.tiles_h * p.tiles_w) { return; }
    let ct = t % p.tiles_w;
    let rt = (t / p.tiles_w) % p.tiles_h;
    let img = t / (p.tiles_w * p.tiles_h);
    let ox0 = ct * 16u;
    let oy0 = rt * 4u;
    let cb = wid.z;
    var a0 = Acc();
    var a1 = Acc();
    var a2 = Acc();
    var a3 = Acc();
    // Low-resolution column m0 and row i0 under the tile's first output column and row.
    let m0 = i32(ox0 / 2u);
    let i0 = i32(oy0 / 2u);
    let y0 = i32(oy0);
    let kstep = p.cin_g * p.cout_g4;
    // A last partial channel block reads zeros past cin_g (as conv2d_slide).
    for (var ci4 = 0u; ci4 < (p.cin_g + 3u) / 4u; ci4++) {
        let c0 = p.in_co + 4u * ci4;
        let nc = p.cin_g - 4u * ci4;
        let wb = 4u * ci4 * p.cout_g4 + cb * TC4;
        // Upsampled rows y0 - 1 .. y0 + 4 (u_0 .. u_5) from low-resolution rows i0 - 1 .. i0 + 2
        // (g0 .. g3). Output row r reads u_{ky + r} at tap row ky: windows s_r = u_{ky + r},
        // shifted up one row per ky, the newest formed from g2 and g3 (u_4: weight 0.25 on
        // g3, u_5: 0.75). A loop over ky, not three written-out passes: a third of the code
        // for llvmpipe to compile.
        var g0 = up_row(img, i0 - 1, m0, c0, nc);
        var g1 = up_row(img, i0, m0, c0, nc);
        var g2 = up_row(img, i0 + 1, m0, c0, nc);
        var s0 = up_mix(&g0, &g1, 0.25, y0 - 1);
        var s1 = up_mix(&g0, &g1, 0.75, y0);
        var s2 = up_mix(&g1, &g2, 0.25, y0 + 1);
        var s3 = up_mix(&g1, &g2, 0.75, y0 + 2);
        var g3 = Win();
        for (var ky = 0u; ky < 3u; ky++) {
            let wbase = wb + 3u * ky * kstep;
            {
                let w = load_w4(wbase);
                row_k0(&a0, &s0, w); row_k0(&a1, &s1, w); row_k0(&a2, &s2, w); row_k0(&a3, &s3, w);
            }
            {
                let w = load_w4(wbase + kstep);
                row_k1(&a0, &s0, w); row_k1(&a1, &s1, w); row_k1(&a2, &s2, w); row_k1(&a3, &s3, w);
            }
            {
                let w = load_w4(wbase + 2u * kstep);
                row_k2(&a0, &s0, w); row_k2(&a1, &s1, w); row_k2(&a2, &s2, w); row_k2(&a3, &s3, w);
            }
            if (ky == 0u) { g3 = up_row(img, i0 + 2, m0, c0, nc); }
            // At ky = 2 this forms a row that nothing reads (18 mixes): cheaper than a branch
            // around the struct shifts, with which llvmpipe's LLVM (SROA) spent over 15 minutes
            // compiling one pipeline.
            let next = up_mix(&g2, &g3, select(0.25, 0.75, ky == 1u), y0 + 3 + i32(ky));
            s0 = s1; s1 = s2; s2 = s3; s3 = next;
        }
    }
    let c_end = p.cout_g;
    let bm = load_bias(cb * TC4);
    if (POST != 0u) { post = load_post(); }
    if (DOWN != 0u) {
        down_rows(img, oy0, ox0, &a0, &a1, bm);
        down_rows(img, oy0 + 2u, ox0, &a2, &a3, bm);
        return;
    }
    let nvalid = min(16u, p.ow - ox0);
    let pix0 = (img * p.oh + oy0) * p.ow + ox0;
    store_row_tile(&a0, pix0, 1u, nvalid, cb * TC4 * 4u, c_end, bm);
    if (oy0 + 1u < p.oh) { store_row_tile(&a1, pix0 + p.ow, 1u, nvalid, cb * TC4 * 4u, c_end, bm); }
    if (oy0 + 2u < p.oh) { store_row_tile(&a2, pix0 + 2u * p.ow, 1u, nvalid, cb * TC4 * 4u, c_end, bm); }
    if (oy0 + 3u < p.oh) { store_row_tile(&a3, pix0 + 3u * p.ow, 1u, nvalid, cb * TC4 * 4u, c_end, bm); }
}
