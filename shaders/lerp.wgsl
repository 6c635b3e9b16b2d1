// lerp.wgsl: bilinear sampling weights along one axis, included by the resampling families
// (preprocess, resample, warp, flow).

// Bilinear sample weights along one axis with zero outside [0, n): (i0, i1, w0, w1), where a
// weight is 0 for an index outside the grid.
fn lerp_axis_zero(s: f32, n: u32) -> vec4<f32> {
    let f = floor(s);
    let t = s - f;
    let i0 = i32(f);
    let i1 = i0 + 1;
    let w0 = select(0.0, 1.0 - t, i0 >= 0 && i0 < i32(n));
    let w1 = select(0.0, t, i1 >= 0 && i1 < i32(n));
    return vec4<f32>(f32(clamp(i0, 0, i32(n) - 1)), f32(clamp(i1, 0, i32(n) - 1)), w0, w1);
}

// PyTorch align_corners=False source coordinate, clamped like torch's upsample_bilinear2d:
// (i0, i1, lambda) with i1 = min(i0 + 1, n - 1).
fn lerp_axis_clamp(s_in: f32, n: u32) -> vec3<f32> {
    let s = max(s_in, 0.0);
    let i0 = min(u32(floor(s)), n - 1u);
    let i1 = min(i0 + 1u, n - 1u);
    let t = s - f32(i0);
    return vec3<f32>(f32(i0), f32(i1), t);
}
