// common.wgsl: helpers shared by every kernel family (prefixed to each family's source).

const ACT_NONE: u32 = 0u;
const ACT_RELU: u32 = 1u;
const ACT_SILU: u32 = 2u;
const ACT_SIGMOID: u32 = 3u;

fn sigmoid1(v: f32) -> f32 {
    return 1.0 / (1.0 + exp(-v));
}

fn sigmoid4(v: vec4<f32>) -> vec4<f32> {
    return 1.0 / (1.0 + exp(-v));
}

fn activate4(v: vec4<f32>, act: u32) -> vec4<f32> {
    switch act {
        case 1u: { return max(v, vec4<f32>(0.0)); }
        case 2u: { return v * sigmoid4(v); }
        case 3u: { return sigmoid4(v); }
        default: { return v; }
    }
}

fn activate1(v: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(v, 0.0); }
        case 2u: { return v * sigmoid1(v); }
        case 3u: { return sigmoid1(v); }
        default: { return v; }
    }
}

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
