// flow.wgsl: dense optical flow, coarse-to-fine iterative Lucas-Kanade (see docs/flow.md).
// Per camera, flow f from frame t-1 to frame t at the pixels of frame t: I_t(p) ~ I_{t-1}(p - f).
// Kernels, in the order the frame graph runs them:
//   flow_grey      NHWC view [n, h, w, c] -> channel mean into a pyramid tensor [2n, h, w, 1]
//                  (images t-1 at 0..n, images t at n..2n).
//   flow_down      next pyramid level: [1 3 3 1]/8 binomial blur and 2x decimation, so coarse
//                  pixel i is centred on fine 2i + 0.5 (a 2x2 box average aliases: sinusoids
//                  near 3 px wavelength survive it and wreck the coarse gradients).
//   flow_upsample  coarse flow [n, ch, cw, 2] -> 2x bilinear, times 2, into the level's flow
//                  (or zeros at the coarsest level).
//   flow_products  per pixel: symmetric gradient g and residual r of the warped image t-1,
//                  -> [n, h, w, 5] = (G = g g^T as xx, xy, yy; b = g r + G f), zero where p - f
//                  leaves the image.
//   flow_box_h     horizontal window sum of the 5 products (separable box, radius `radius`),
//                  8 pixels of a row per invocation.
//   flow_solve     vertical window sum, regularised 2x2 solve (sum G) f' = sum b, clamped
//                  step f' - f, written in place; 8 pixels of a column per invocation.
// The other kernels run one invocation per pixel with (x, y, image) in gid.xyz: no integer division
// (scalarised on llvmpipe), and every load is unconditional (clamped index, zero weight instead
// of a branch) because masked loads in divergent branches are slow there.

struct FlowParams {
    n: u32,
    h: u32,
    w: u32,
    c: u32,
    in_cs: u32,
    in_co: u32,
    img_off: u32,
    radius: u32,
    f_cs: u32,
    f_co: u32,
    ch: u32,
    cw: u32,
    c_cs: u32,
    c_co: u32,
    zero: u32,
    pad0: u32,
    lambda: f32,
    max_step: f32,
    pad1: f32,
    pad2: f32,
}

@group(0) @binding(0) var<uniform> fp: FlowParams;

// ---- flow_grey: x (view), pyr ----
@group(0) @binding(1) var<storage, read_write> fg_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> fg_y: array<f32>;

@compute @workgroup_size(8, 8)
fn flow_grey(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= fp.w || gid.y >= fp.h) { return; }
    let pix = (gid.z * fp.h + gid.y) * fp.w + gid.x;
    let b = pix * fp.in_cs + fp.in_co;
    var s = 0.0;
    for (var k = 0u; k < fp.c; k++) { s += fg_x[b + k]; }
    fg_y[((gid.z + fp.img_off) * fp.h + gid.y) * fp.w + gid.x] = s / f32(fp.c);
}

// ---- flow_down: fine level (size ch x cw), coarse level (size h x w); 2n images ----
@group(0) @binding(1) var<storage, read_write> fd_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> fd_y: array<f32>;

@compute @workgroup_size(8, 8)
fn flow_down(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= fp.w || gid.y >= fp.h) { return; }
    let wt = vec4<f32>(0.125, 0.375, 0.375, 0.125);
    var acc = 0.0;
    for (var j = 0u; j < 4u; j++) {
        // Rows 2y-1 .. 2y+2 of the fine level, clamped to its edge.
        let yi = u32(clamp(i32(2u * gid.y + j) - 1, 0, i32(fp.ch) - 1));
        let row = (gid.z * fp.ch + yi) * fp.cw;
        let x0 = u32(max(i32(2u * gid.x) - 1, 0));
        let x3 = min(2u * gid.x + 2u, fp.cw - 1u);
        let v = vec4<f32>(fd_x[row + x0], fd_x[row + 2u * gid.x], fd_x[row + min(2u * gid.x + 1u, fp.cw - 1u)], fd_x[row + x3]);
        acc += wt[j] * dot(wt, v);
    }
    fd_y[(gid.z * fp.h + gid.y) * fp.w + gid.x] = acc;
}

// ---- flow_upsample: coarse flow (view), level flow (view) ----
@group(0) @binding(1) var<storage, read_write> fu_c: array<f32>;
@group(0) @binding(2) var<storage, read_write> fu_f: array<f32>;

@compute @workgroup_size(8, 8)
fn flow_upsample(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= fp.w || gid.y >= fp.h) { return; }
    let o = ((gid.z * fp.h + gid.y) * fp.w + gid.x) * fp.f_cs + fp.f_co;
    // Uniform branch: the coarsest level starts from zero flow.
    if (fp.zero != 0u) {
        fu_f[o] = 0.0;
        fu_f[o + 1u] = 0.0;
        return;
    }
    // Coarse pixel i covers fine pixels 2i, 2i+1 (2x2 average pyramid), so fine x maps to coarse
    // (x + 0.5) / 2 - 0.5 and displacements double.
    let ly = lerp_axis_clamp((f32(gid.y) + 0.5) * 0.5 - 0.5, fp.ch);
    let lx = lerp_axis_clamp((f32(gid.x) + 0.5) * 0.5 - 0.5, fp.cw);
    let r0 = gid.z * fp.ch;
    let b00 = ((r0 + u32(ly.x)) * fp.cw + u32(lx.x)) * fp.c_cs + fp.c_co;
    let b01 = ((r0 + u32(ly.x)) * fp.cw + u32(lx.y)) * fp.c_cs + fp.c_co;
    let b10 = ((r0 + u32(ly.y)) * fp.cw + u32(lx.x)) * fp.c_cs + fp.c_co;
    let b11 = ((r0 + u32(ly.y)) * fp.cw + u32(lx.y)) * fp.c_cs + fp.c_co;
    for (var k = 0u; k < 2u; k++) {
        let top = mix(fu_c[b00 + k], fu_c[b01 + k], lx.z);
        let bot = mix(fu_c[b10 + k], fu_c[b11 + k], lx.z);
        fu_f[o + k] = 2.0 * mix(top, bot, ly.z);
    }
}

// ---- flow_products: pyr level, flow (view), products ----
@group(0) @binding(1) var<storage, read_write> fpr_i: array<f32>;
@group(0) @binding(2) var<storage, read_write> fpr_f: array<f32>;
@group(0) @binding(3) var<storage, read_write> fpr_p: array<f32>;

// Bilinear sample of image `img` of the level at (sx, sy), clamped to the edge.
fn flow_sample(img: u32, sx: f32, sy: f32) -> f32 {
    let x = clamp(sx, 0.0, f32(fp.w - 1u));
    let y = clamp(sy, 0.0, f32(fp.h - 1u));
    let x0 = u32(floor(x));
    let y0 = u32(floor(y));
    let x1 = min(x0 + 1u, fp.w - 1u);
    let y1 = min(y0 + 1u, fp.h - 1u);
    let tx = x - f32(x0);
    let ty = y - f32(y0);
    let r0 = (img * fp.h + y0) * fp.w;
    let r1 = (img * fp.h + y1) * fp.w;
    let top = mix(fpr_i[r0 + x0], fpr_i[r0 + x1], tx);
    let bot = mix(fpr_i[r1 + x0], fpr_i[r1 + x1], tx);
    return mix(top, bot, ty);
}

@compute @workgroup_size(8, 8)
fn flow_products(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= fp.w || gid.y >= fp.h) { return; }
    let x = gid.x;
    let y = gid.y;
    let pix = (gid.z * fp.h + y) * fp.w + x;
    let fo = pix * fp.f_cs + fp.f_co;
    let fx = fpr_f[fo];
    let fy = fpr_f[fo + 1u];
    let sx = f32(x) - fx;
    let sy = f32(y) - fy;
    // Image t-1 warped by the current flow, its central differences at the warped point.
    let a = gid.z;
    var wv: f32;
    var gx0: f32;
    var gy0: f32;
    // The five samples at (sx, sy) and one pixel either side read 12 distinct pixels of a 4 x 4
    // patch around (X0, Y0) where none of them is clamped: load those once (12 loads, not 20)
    // and blend each sample with its own fractions, which are flow_sample's. Each sample's
    // cell is checked against the patch (floor(sx + 1) can round to X0 + 2), so both paths give
    // the same bits; the rest (borders, far flows) calls flow_sample.
    let x0 = floor(sx);
    let y0 = floor(sy);
    let fast = x0 >= 1.0 && y0 >= 1.0 && x0 + 2.0 <= f32(fp.w - 1u) && y0 + 2.0 <= f32(fp.h - 1u)
        && floor(sx + 1.0) == x0 + 1.0 && floor(sx - 1.0) == x0 - 1.0
        && floor(sy + 1.0) == y0 + 1.0 && floor(sy - 1.0) == y0 - 1.0;
    if (fast) {
        let cx = u32(x0);
        let cy = u32(y0);
        let rm = (a * fp.h + cy - 1u) * fp.w + cx;
        let r0 = rm + fp.w;
        let r1 = r0 + fp.w;
        let r2 = r1 + fp.w;
        let p01 = fpr_i[rm]; let p02 = fpr_i[rm + 1u];
        let p10 = fpr_i[r0 - 1u]; let p11 = fpr_i[r0]; let p12 = fpr_i[r0 + 1u]; let p13 = fpr_i[r0 + 2u];
        let p20 = fpr_i[r1 - 1u]; let p21 = fpr_i[r1]; let p22 = fpr_i[r1 + 1u]; let p23 = fpr_i[r1 + 2u];
        let p31 = fpr_i[r2]; let p32 = fpr_i[r2 + 1u];
        let tx = sx - x0;
        let ty = sy - y0;
        let txp = (sx + 1.0) - (x0 + 1.0);
        let txm = (sx - 1.0) - (x0 - 1.0);
        let typ = (sy + 1.0) - (y0 + 1.0);
        let tym = (sy - 1.0) - (y0 - 1.0);
        wv = mix(mix(p11, p12, tx), mix(p21, p22, tx), ty);
        let sxp = mix(mix(p12, p13, txp), mix(p22, p23, txp), ty);
        let sxm = mix(mix(p10, p11, txm), mix(p20, p21, txm), ty);
        let syp = mix(mix(p21, p22, tx), mix(p31, p32, tx), typ);
        let sym = mix(mix(p01, p02, tx), mix(p11, p12, tx), tym);
        gx0 = 0.5 * (sxp - sxm);
        gy0 = 0.5 * (syp - sym);
    } else {
        wv = flow_sample(a, sx, sy);
        gx0 = 0.5 * (flow_sample(a, sx + 1.0, sy) - flow_sample(a, sx - 1.0, sy));
        gy0 = 0.5 * (flow_sample(a, sx, sy + 1.0) - flow_sample(a, sx, sy - 1.0));
    }
    // Image t and its central differences (one-sided at the border through the clamp).
    let rb = (gid.z + fp.n) * fp.h;
    let row = (rb + y) * fp.w;
    let xl = select(x - 1u, 0u, x == 0u);
    let xr = min(x + 1u, fp.w - 1u);
    let yu = select(y - 1u, 0u, y == 0u);
    let yd = min(y + 1u, fp.h - 1u);
    let cur = fpr_i[row + x];
    let gx1 = 0.5 * (fpr_i[row + xr] - fpr_i[row + xl]);
    let gy1 = 0.5 * (fpr_i[(rb + yd) * fp.w + x] - fpr_i[(rb + yu) * fp.w + x]);
    // Symmetric gradient: converges faster than either image's gradient alone.
    let gx = 0.5 * (gx0 + gx1);
    let gy = 0.5 * (gy0 + gy1);
    let inside = sx >= 0.0 && sy >= 0.0 && sx <= f32(fp.w - 1u) && sy <= f32(fp.h - 1u);
    let m = select(0.0, 1.0, inside);
    let r = (wv - cur) * m;
    let gxx = gx * gx * m;
    let gxy = gx * gy * m;
    let gyy = gy * gy * m;
    // The window solves for one flow at its centre p, but each pixel q was warped with its own
    // flow f_q; r_q at f_p ~ r_q - g_q . (f_p - f_q), so q contributes G_q f_q + g_q r_q to the
    // right-hand side of G f_p = b. (Using g r alone keeps every high-frequency error of the
    // field and diverges after a few iterations.)
    let o = pix * 5u;
    fpr_p[o] = gxx;
    fpr_p[o + 1u] = gxy;
    fpr_p[o + 2u] = gyy;
    fpr_p[o + 3u] = gx * r + gxx * fx + gxy * fy;
    fpr_p[o + 4u] = gy * r + gxy * fx + gyy * fy;
}

// ---- flow_box_h: products, row sums ----
@group(0) @binding(1) var<storage, read_write> fb_p: array<f32>;
@group(0) @binding(2) var<storage, read_write> fb_s: array<f32>;

// Window radius of the box sums (FlowParams::radius, as a constant so the tap loops unroll).
override FLOW_R: u32 = 3u;
// Outputs per invocation of the box sums: their 8 + 2r taps are loaded once, not 8 (2r + 1)
// times. Each output still adds its own taps left to right (top to bottom), so the sums are
// the one-output-per-invocation kernel's, bit for bit.
const FLOW_PX: u32 = 8u;

// The window sums of one invocation's outputs: products xx, xy, yy, bx in `a`, by in `b`.
struct BoxSums {
    a: array<vec4<f32>, FLOW_PX>,
    b: array<f32, FLOW_PX>,
}

// Adds tap t (weight wt: 1, or 0 off the image) to every output whose window holds it: output
// p takes taps p ..= p + 2r (a branch uniform over the workgroup). The weight is exact, so the
// vec4 product adds what the scalar one did.
fn box_tap(s: ptr<function, BoxSums>, t: u32, wt: f32, v: vec4<f32>, v4: f32) {
    for (var p = 0u; p < FLOW_PX; p++) {
        if (t >= p && t <= p + 2u * FLOW_R) {
            (*s).a[p] += wt * v;
            (*s).b[p] += wt * v4;
        }
    }
}

@compute @workgroup_size(8, 8)
fn flow_box_h(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x0 = gid.x * FLOW_PX;
    if (x0 >= fp.w || gid.y >= fp.h) { return; }
    let row = (gid.z * fp.h + gid.y) * fp.w;
    var s: BoxSums;
    // Uniform trip counts; taps outside the row are loaded clamped and weighted zero.
    for (var t = 0u; t < FLOW_PX + 2u * FLOW_R; t++) {
        let xi = i32(x0 + t) - i32(FLOW_R);
        let wt = select(0.0, 1.0, xi >= 0 && xi < i32(fp.w));
        let b = (row + u32(clamp(xi, 0, i32(fp.w) - 1))) * 5u;
        box_tap(&s, t, wt, vec4<f32>(fb_p[b], fb_p[b + 1u], fb_p[b + 2u], fb_p[b + 3u]), fb_p[b + 4u]);
    }
    for (var p = 0u; p < FLOW_PX; p++) {
        if (x0 + p < fp.w) {
            let o = (row + x0 + p) * 5u;
            fb_s[o] = s.a[p].x; fb_s[o + 1u] = s.a[p].y; fb_s[o + 2u] = s.a[p].z;
            fb_s[o + 3u] = s.a[p].w; fb_s[o + 4u] = s.b[p];
        }
    }
}

// ---- flow_solve: row sums, flow (view) ----
@group(0) @binding(1) var<storage, read_write> fs_s: array<f32>;
@group(0) @binding(2) var<storage, read_write> fs_f: array<f32>;

@compute @workgroup_size(8, 8)
fn flow_solve(@builtin(global_invocation_id) gid: vec3<u32>) {
    let y0 = gid.y * FLOW_PX;
    if (gid.x >= fp.w || y0 >= fp.h) { return; }
    var s: BoxSums;
    for (var t = 0u; t < FLOW_PX + 2u * FLOW_R; t++) {
        let yi = i32(y0 + t) - i32(FLOW_R);
        let wt = select(0.0, 1.0, yi >= 0 && yi < i32(fp.h));
        let b = ((gid.z * fp.h + u32(clamp(yi, 0, i32(fp.h) - 1))) * fp.w + gid.x) * 5u;
        box_tap(&s, t, wt, vec4<f32>(fs_s[b], fs_s[b + 1u], fs_s[b + 2u], fs_s[b + 3u]), fs_s[b + 4u]);
    }
    for (var p = 0u; p < FLOW_PX; p++) {
        if (y0 + p < fp.h) {
            flow_solve_at(gid.x, y0 + p, gid.z, s.a[p], s.b[p]);
        }
    }
}

// The regularised 2x2 solve of pixel (x, y) of image z from its window sums (xx, xy, yy, bx | by).
fn flow_solve_at(x: u32, y: u32, z: u32, s: vec4<f32>, s4: f32) {
    let s0 = s.x; let s1 = s.y; let s2 = s.z; let s3 = s.w;
    // Tikhonov term per window pixel pulling towards the current flow: flat windows keep it
    // instead of blowing up.
    let win = f32(2u * FLOW_R + 1u);
    let lam = fp.lambda * win * win;
    let o = ((z * fp.h + y) * fp.w + x) * fp.f_cs + fp.f_co;
    let f = vec2<f32>(fs_f[o], fs_f[o + 1u]);
    let bx = s3 + lam * f.x;
    let by = s4 + lam * f.y;
    let a = s0 + lam;
    let d = s2 + lam;
    let det = a * d - s1 * s1;
    let fn_ = vec2<f32>(d * bx - s1 * by, a * by - s1 * bx) / det;
    // A step longer than max_step (level pixels) is linearisation noise: shorten it.
    var du = fn_ - f;
    let len = length(du);
    du = du * select(1.0, fp.max_step / len, len > fp.max_step);
    fs_f[o] = f.x + du.x;
    fs_f[o + 1u] = f.y + du.y;
}
