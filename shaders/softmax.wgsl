// softmax.wgsl: numerically stable softmax over one axis (max subtracted before exp), for any
// strided layout: element (o, a) of row o = (o1, o0) = (o / outer_div, o % outer_div) sits at
// off + o1 * stride1 + o0 * stride0 + a * axis_stride. Depth bins of a pixel (stride1 = channels)
// and the two-way class pairs of a BEV map (outer_div = classes, stride0 = 2) both fit.
// One invocation per row; in place allowed.

struct SoftmaxParams {
    outer: u32,
    outer_div: u32,
    stride0: u32,
    stride1: u32,
    len: u32,
    axis_stride: u32,
    in_off: u32,
    out_off: u32,
}

// outer_div and len as specialisation constants: a division by a constant is a multiply and a
// shift, a division by a uniform value is scalarised per lane on llvmpipe.
override OUTER_DIV: u32 = 1u;
override LEN: u32 = 2u;

@group(0) @binding(0) var<uniform> sm: SoftmaxParams;
@group(0) @binding(1) var<storage, read_write> sm_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> sm_y: array<f32>;

@compute @workgroup_size(64)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>) {
    let o = gid.x + gid.y * 65535u * 64u;
    if (o >= sm.outer) { return; }
    let base = (o / OUTER_DIV) * sm.stride1 + (o % OUTER_DIV) * sm.stride0;
    var m = -3.4028235e38;
    for (var a = 0u; a < LEN; a++) {
        m = max(m, sm_x[sm.in_off + base + a * sm.axis_stride]);
    }
    var s = 0.0;
    for (var a = 0u; a < LEN; a++) {
        s += exp(sm_x[sm.in_off + base + a * sm.axis_stride] - m);
    }
    let inv = 1.0 / s;
    for (var a = 0u; a < LEN; a++) {
        let v = exp(sm_x[sm.in_off + base + a * sm.axis_stride] - m) * inv;
        sm_y[sm.out_off + base + a * sm.axis_stride] = v;
    }
}
