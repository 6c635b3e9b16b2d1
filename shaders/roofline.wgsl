// roofline.wgsl: the adapter's measured peaks. `fma`: 8 independent vec4 FMA chains per
// invocation (flops = n * iters * 64); `copy`: vec4 copy (bytes = 2 * 16 * n).

struct RooflineParams {
    n: u32,
    iters: u32,
    seed: f32,
    pad0: u32,
}

@group(0) @binding(0) var<uniform> rp: RooflineParams;
@group(0) @binding(1) var<storage, read_write> buf_a: array<vec4<f32>>;

@compute @workgroup_size(64)
fn fma_peak(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= rp.n) { return; }
    let s = rp.seed + f32(i) * 1e-7;
    var a0 = vec4<f32>(s, s + 0.1, s + 0.2, s + 0.3);
    var a1 = a0 + 0.01; var a2 = a0 + 0.02; var a3 = a0 + 0.03;
    var a4 = a0 + 0.04; var a5 = a0 + 0.05; var a6 = a0 + 0.06; var a7 = a0 + 0.07;
    let m = vec4<f32>(0.999);
    let c = vec4<f32>(0.001);
    for (var k = 0u; k < rp.iters; k++) {
        a0 = fma(a0, m, c); a1 = fma(a1, m, c); a2 = fma(a2, m, c); a3 = fma(a3, m, c);
        a4 = fma(a4, m, c); a5 = fma(a5, m, c); a6 = fma(a6, m, c); a7 = fma(a7, m, c);
    }
    buf_a[i] = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
}

@group(0) @binding(2) var<storage, read_write> buf_b: array<vec4<f32>>;

@compute @workgroup_size(64)
fn copy(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= rp.n) { return; }
    buf_b[i] = buf_a[i];
}
