// warp.wgsl: warps BEV maps by an SE(2) motion given as a 2x3 affine map in cell units: the
// output cell centre (ox + 0.5, oy + 0.5) samples the input at M (ox + 0.5, oy + 0.5, 1) - 0.5,
// bilinearly, zero outside (grid_sample padding_mode="zeros"). NHWC channel views; one
// invocation per output cell, looping over channels.

struct WarpParams {
    n: u32,
    h: u32,
    w: u32,
    c: u32,
    in_cs: u32,
    in_co: u32,
    out_cs: u32,
    out_co: u32,
    m00: f32,
    m01: f32,
    m02: f32,
    pad0: f32,
    m10: f32,
    m11: f32,
    m12: f32,
    pad1: f32,
}

@group(0) @binding(0) var<uniform> wp: WarpParams;
// Bound as vec4s: with V4 (both views' stride and offset and the channel count multiples of 4)
// four channels move per load and store (on llvmpipe each storage access of a lane is its own
// loop); `xs`/`ys` address single channels otherwise.
@group(0) @binding(1) var<storage, read_write> wp_x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> wp_y: array<vec4<f32>>;

override V4: u32 = 0u;

fn xs(i: u32) -> f32 {
    return wp_x[i >> 2u][i & 3u];
}

@compute @workgroup_size(64)
fn bev_warp(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= wp.n * wp.h * wp.w) { return; }
    let ox = i % wp.w;
    let oy = (i / wp.w) % wp.h;
    let img = i / (wp.w * wp.h);
    let cx = f32(ox) + 0.5;
    let cy = f32(oy) + 0.5;
    let sx = wp.m00 * cx + wp.m01 * cy + wp.m02 - 0.5;
    let sy = wp.m10 * cx + wp.m11 * cy + wp.m12 - 0.5;
    let lx = lerp_axis_zero(sx, wp.w);
    let ly = lerp_axis_zero(sy, wp.h);
    let x0 = u32(lx.x); let x1 = u32(lx.y); let y0 = u32(ly.x); let y1 = u32(ly.y);
    let w00 = lx.z * ly.z; let w01 = lx.w * ly.z; let w10 = lx.z * ly.w; let w11 = lx.w * ly.w;
    let b00 = ((img * wp.h + y0) * wp.w + x0) * wp.in_cs + wp.in_co;
    let b01 = ((img * wp.h + y0) * wp.w + x1) * wp.in_cs + wp.in_co;
    let b10 = ((img * wp.h + y1) * wp.w + x0) * wp.in_cs + wp.in_co;
    let b11 = ((img * wp.h + y1) * wp.w + x1) * wp.in_cs + wp.in_co;
    let ob = i * wp.out_cs + wp.out_co;
    if (V4 != 0u) {
        for (var c4 = 0u; c4 < wp.c / 4u; c4++) {
            var v = vec4<f32>(0.0);
            if (w00 != 0.0) { v += w00 * wp_x[(b00 >> 2u) + c4]; }
            if (w01 != 0.0) { v += w01 * wp_x[(b01 >> 2u) + c4]; }
            if (w10 != 0.0) { v += w10 * wp_x[(b10 >> 2u) + c4]; }
            if (w11 != 0.0) { v += w11 * wp_x[(b11 >> 2u) + c4]; }
            wp_y[(ob >> 2u) + c4] = v;
        }
        return;
    }
    for (var c = 0u; c < wp.c; c++) {
        var v = 0.0;
        // Skip zero-weight taps so NaN/Inf outside the footprint cannot leak in.
        if (w00 != 0.0) { v += w00 * xs(b00 + c); }
        if (w01 != 0.0) { v += w01 * xs(b01 + c); }
        if (w10 != 0.0) { v += w10 * xs(b10 + c); }
        if (w11 != 0.0) { v += w11 * xs(b11 + c); }
        let o = ob + c;
        wp_y[o >> 2u][o & 3u] = v;
    }
}
