// act.wgsl: the fused activations (codes as `ops::Act::code`), included by the families that
// apply one in their epilogue (conv_common, se).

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
