// norm.wgsl: BatchNorm by the statistics of the tensor it normalises (one frame's six images),
// as training normalises, instead of by running statistics folded into the conv before it.
// `norm_stats`: per channel of a view of `m` rows (pixels of all its images), the mean and the
// biased variance, two passes in row order (the CPU reference's order and formula).
// `norm_apply`: y = act(gamma (x - mean) / sqrt(var + eps) + beta) [+ res], any views.

struct NormParams {
    m: u32,
    c: u32,
    in_cs: u32,
    in_co: u32,
    out_cs: u32,
    out_co: u32,
    res_cs: u32,
    res_co: u32,
    eps: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

override ACT: u32 = 0u;
override RES: u32 = 0u;

@group(0) @binding(0) var<uniform> np: NormParams;
@group(0) @binding(1) var<storage, read_write> nm_x: array<f32>;
// gamma [c] then beta [c].
@group(0) @binding(2) var<storage, read_write> nm_gb: array<f32>;
// mean [c] then variance [c] (`norm_stats` writes, `norm_apply` reads).
@group(0) @binding(3) var<storage, read_write> nm_stats: array<f32>;
@group(0) @binding(4) var<storage, read_write> nm_y: array<f32>;
@group(0) @binding(5) var<storage, read_write> nm_res: array<f32>;

@compute @workgroup_size(64)
fn norm_stats(@builtin(global_invocation_id) gid: vec3<u32>) {
    // One invocation per channel: a fixed summation order, so the statistics (and the frame)
    // are the same bits on every run.
    let ch = gid.x;
    if (ch >= np.c) { return; }
    var s = 0.0;
    for (var r = 0u; r < np.m; r++) { s += nm_x[r * np.in_cs + np.in_co + ch]; }
    let mean = s / f32(np.m);
    var v = 0.0;
    for (var r = 0u; r < np.m; r++) {
        let d = nm_x[r * np.in_cs + np.in_co + ch] - mean;
        v = fma(d, d, v);
    }
    nm_stats[ch] = mean;
    nm_stats[np.c + ch] = v / f32(np.m);
}

@compute @workgroup_size(64)
fn norm_apply(@builtin(global_invocation_id) gid: vec3<u32>) {
    // One invocation per element, channels fastest (`Kernel::flat_dispatch`).
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= np.m * np.c) { return; }
    let ch = i % np.c;
    let r = i / np.c;
    let scale = nm_gb[ch] / sqrt(nm_stats[np.c + ch] + np.eps);
    var v = activate1(fma(nm_x[r * np.in_cs + np.in_co + ch] - nm_stats[ch], scale, nm_gb[np.c + ch]), ACT);
    if (RES != 0u) { v += nm_res[r * np.res_cs + np.res_co + ch]; }
    nm_y[r * np.out_cs + np.out_co + ch] = v;
}
