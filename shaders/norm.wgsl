// norm.wgsl: BatchNorm by the statistics of the tensor it normalises (one frame's six images),
// as training normalises, instead of by running statistics folded into the conv before it.
// Three entry points, in order:
// `norm_partial`: per channel and block of NORM_BLOCK rows (pixels), the block's mean and sum of
//   squared deviations (two passes over the block);
// `norm_final`: per channel, the blocks combined in block order (Chan et al.'s pairwise
//   update) into the mean and the biased variance over all rows, written as the per-channel
//   scale gamma / sqrt(var + eps) and shift beta - mean * scale;
// `norm_apply`: y = act(x * scale + shift) [+ res], any views.
// Fixed orders throughout: the same bits on every run (`ops::norm::cpu` follows them).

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
    blocks: u32,
    pad0: u32,
    pad1: u32,
}

const NORM_BLOCK: u32 = 256u;

override ACT: u32 = 0u;
override RES: u32 = 0u;

@group(0) @binding(0) var<uniform> np: NormParams;
@group(0) @binding(1) var<storage, read_write> nm_x: array<f32>;
// gamma [c] then beta [c].
@group(0) @binding(2) var<storage, read_write> nm_gb: array<f32>;
// Partials: [blocks][c] (mean, M2) pairs; then scale [c] and shift [c] after them.
@group(0) @binding(3) var<storage, read_write> nm_stats: array<f32>;
@group(0) @binding(4) var<storage, read_write> nm_y: array<f32>;
@group(0) @binding(5) var<storage, read_write> nm_res: array<f32>;

fn block_rows(b: u32) -> u32 {
    return min(NORM_BLOCK, np.m - b * NORM_BLOCK);
}

@compute @workgroup_size(64)
fn norm_partial(@builtin(global_invocation_id) gid: vec3<u32>) {
    // Invocation = (channel, block), channels fastest.
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= np.c * np.blocks) { return; }
    let ch = i % np.c;
    let b = i / np.c;
    let r0 = b * NORM_BLOCK;
    let n = block_rows(b);
    var s = 0.0;
    for (var r = r0; r < r0 + n; r++) { s += nm_x[r * np.in_cs + np.in_co + ch]; }
    let mean = s / f32(n);
    var m2 = 0.0;
    for (var r = r0; r < r0 + n; r++) {
        let d = nm_x[r * np.in_cs + np.in_co + ch] - mean;
        m2 = fma(d, d, m2);
    }
    nm_stats[2u * i] = mean;
    nm_stats[2u * i + 1u] = m2;
}

@compute @workgroup_size(64)
fn norm_final(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ch = gid.x;
    if (ch >= np.c) { return; }
    var n = f32(block_rows(0u));
    var mean = nm_stats[2u * ch];
    var m2 = nm_stats[2u * ch + 1u];
    for (var b = 1u; b < np.blocks; b++) {
        let nb = f32(block_rows(b));
        let i = b * np.c + ch;
        let d = nm_stats[2u * i] - mean;
        let nt = n + nb;
        mean = fma(d, nb / nt, mean);
        m2 = m2 + nm_stats[2u * i + 1u] + d * d * (n * nb / nt);
        n = nt;
    }
    let scale = nm_gb[ch] / sqrt(m2 / n + np.eps);
    let at = 2u * np.blocks * np.c;
    nm_stats[at + ch] = scale;
    nm_stats[at + np.c + ch] = fma(-mean, scale, nm_gb[np.c + ch]);
}

@compute @workgroup_size(64)
fn norm_apply(@builtin(global_invocation_id) gid: vec3<u32>) {
    // One invocation per element, channels fastest (`Kernel::flat_dispatch`).
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= np.m * np.c) { return; }
    let ch = i % np.c;
    let r = i / np.c;
    let at = 2u * np.blocks * np.c;
    var v = activate1(fma(nm_x[r * np.in_cs + np.in_co + ch], nm_stats[at + ch], nm_stats[at + np.c + ch]), ACT);
    if (RES != 0u) { v += nm_res[r * np.res_cs + np.res_co + ch]; }
    nm_y[r * np.out_cs + np.out_co + ch] = v;
}
