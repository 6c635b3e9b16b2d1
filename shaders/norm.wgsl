// norm.wgsl: BatchNorm by the statistics of the tensor it normalises (one frame's six images),
// as training normalises, instead of by running statistics folded into the conv before it.
// Three entry points, in order:
// The rows (pixels) are `groups` runs of `m` rows (frames of six images each, in full mode five
// of them), each normalised by its own statistics.
// `norm_partial`: per group, channel and block of NORM_BLOCK rows, the block's mean and sum of
//   squared deviations (two passes over the block);
// `norm_final`: per group and channel, the group's blocks combined in block order (Chan et
//   al.'s pairwise update) into the mean and the biased variance over its rows, written as
//   the scale gamma / sqrt(var + eps) and shift beta - mean * scale;
// `norm_apply`: y = act(x * scale + shift) [+ res] with the row's group's scale and shift.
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
    groups: u32,
    pad0: u32,
}

// Rows per block of the partials: 256 for `norm_partial`; a producer that writes the partials
// itself (the register GEMM's STATS epilogue, gemm.wgsl) uses its tile's rows, and `norm_final`
// is specialised to the same.
override NORM_BLOCK: u32 = 256u;

override ACT: u32 = 0u;
override RES: u32 = 0u;
// 1 when the channel count and every view's stride and offset are multiples of 4: one
// invocation per 4 channels, vec4 loads and stores (`ops::vec4_constant`).
override V4: u32 = 0u;

@group(0) @binding(0) var<uniform> np: NormParams;
// Activations bound as vec4s (scalar access through `ld`/`st`): on llvmpipe one vec4 access
// costs about what one f32 access does.
@group(0) @binding(1) var<storage, read_write> nm_x: array<vec4<f32>>;
// gamma [c] then beta [c].
@group(0) @binding(2) var<storage, read_write> nm_gb: array<f32>;
// Partials: [groups][blocks][c] (mean, M2) pairs; then scale [groups][c] and shift [groups][c].
@group(0) @binding(3) var<storage, read_write> nm_stats: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> nm_y: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> nm_res: array<vec4<f32>>;

fn ld_x(i: u32) -> f32 { return nm_x[i >> 2u][i & 3u]; }
fn ld_s(i: u32) -> f32 { return nm_stats[i >> 2u][i & 3u]; }
fn st_s(i: u32, v: f32) { nm_stats[i >> 2u][i & 3u] = v; }

// Channels per invocation of `norm_partial` and `norm_apply`.
fn lanes() -> u32 {
    if (V4 != 0u) { return 4u; }
    return 1u;
}

fn block_rows(b: u32) -> u32 {
    return min(NORM_BLOCK, np.m - b * NORM_BLOCK);
}

@compute @workgroup_size(64)
fn norm_partial(@builtin(global_invocation_id) gid: vec3<u32>) {
    // Invocation = (channel lane group, block of a row group), lane groups fastest; a lane
    // group is `lanes()` channels; `gb` counts blocks over all row groups.
    let i = gid.x + gid.y * 65535u * 64u;
    let lg = np.c / lanes();
    if (i >= lg * np.blocks * np.groups) { return; }
    let c0 = (i % lg) * lanes();
    let gb = i / lg;
    let b = gb % np.blocks;
    let r0 = (gb / np.blocks) * np.m + b * NORM_BLOCK;
    let n = block_rows(b);
    var s = vec4<f32>(0.0);
    for (var r = r0; r < r0 + n; r++) { s += ld4(r, c0); }
    let mean = s / f32(n);
    var m2 = vec4<f32>(0.0);
    for (var r = r0; r < r0 + n; r++) {
        let d = ld4(r, c0) - mean;
        m2 = fma(d, d, m2);
    }
    for (var k = 0u; k < lanes(); k++) {
        let j = gb * np.c + c0 + k;
        st_s(2u * j, mean[k]);
        st_s(2u * j + 1u, m2[k]);
    }
}

// Channels c0.. of row r: a vec4 load (V4) or one channel in .x.
fn ld4(r: u32, c0: u32) -> vec4<f32> {
    let i = r * np.in_cs + np.in_co + c0;
    if (V4 != 0u) { return nm_x[i >> 2u]; }
    return vec4<f32>(ld_x(i), 0.0, 0.0, 0.0);
}

// Workgroups of 8: a frame has only c (or c / 4) of these invocations, and llvmpipe runs a
// workgroup on one thread; with 8 they spread over its threads.
@compute @workgroup_size(8)
fn norm_final(@builtin(global_invocation_id) gid: vec3<u32>) {
    // Invocation = (channel lane group, row group), lane groups fastest. With V4 (c a multiple
    // of 4) four channels' pairs are two vec4 loads per block, the same arithmetic per channel.
    let lg = np.c / lanes();
    if (gid.x >= lg * np.groups) { return; }
    let c0 = (gid.x % lg) * lanes();
    let g = gid.x / lg;
    let first = g * np.blocks * np.c + c0;
    var n = f32(block_rows(0u));
    var mm = ld_pairs(first);
    var mean = mm[0];
    var m2 = mm[1];
    for (var b = 1u; b < np.blocks; b++) {
        let nb = f32(block_rows(b));
        mm = ld_pairs(first + b * np.c);
        let d = mm[0] - mean;
        let nt = n + nb;
        mean = fma(d, vec4<f32>(nb / nt), mean);
        m2 = m2 + mm[1] + d * d * (n * nb / nt);
        n = nt;
    }
    let at = 2u * np.groups * np.blocks * np.c + g * np.c;
    for (var k = 0u; k < lanes(); k++) {
        let ch = c0 + k;
        let scale = nm_gb[ch] / sqrt(m2[k] / n + np.eps);
        st_s(at + ch, scale);
        st_s(at + np.groups * np.c + ch, fma(-mean[k], scale, nm_gb[np.c + ch]));
    }
}

// The (mean, M2) pairs of channels i.. (pair index i = block * c + channel): 4 channels' with
// V4 (two vec4s; i is a multiple of 4 there), else channel i's in .x.
fn ld_pairs(i: u32) -> mat2x4<f32> {
    if (V4 != 0u) {
        let a = nm_stats[i >> 1u];
        let b = nm_stats[(i >> 1u) + 1u];
        return mat2x4<f32>(vec4<f32>(a.x, a.z, b.x, b.z), vec4<f32>(a.y, a.w, b.y, b.w));
    }
    return mat2x4<f32>(vec4<f32>(ld_s(2u * i), 0.0, 0.0, 0.0), vec4<f32>(ld_s(2u * i + 1u), 0.0, 0.0, 0.0));
}

@compute @workgroup_size(64)
fn norm_apply(@builtin(global_invocation_id) gid: vec3<u32>) {
    // One invocation per row and channel group, groups fastest (`Kernel::flat_dispatch`).
    let i = gid.x + gid.y * 65535u * 64u;
    let lg = np.c / lanes();
    if (i >= np.m * np.groups * lg) { return; }
    let c0 = (i % lg) * lanes();
    let r = i / lg;
    // This row group's scale at `at`, its shift at `at + sh`.
    let at = 2u * np.groups * np.blocks * np.c + (r / np.m) * np.c;
    let sh = np.groups * np.c;
    let xi = r * np.in_cs + np.in_co + c0;
    let yi = r * np.out_cs + np.out_co + c0;
    let ri = r * np.res_cs + np.res_co + c0;
    if (V4 != 0u) {
        // `at`, `sh` and c are multiples of 4 here: scale and shift are whole vec4s.
        var v = activate4(fma(nm_x[xi >> 2u], nm_stats[(at + c0) >> 2u], nm_stats[(at + sh + c0) >> 2u]), ACT);
        if (RES != 0u) { v += nm_res[ri >> 2u]; }
        nm_y[yi >> 2u] = v;
        return;
    }
    var v = activate1(fma(ld_x(xi), ld_s(at + c0), ld_s(at + sh + c0)), ACT);
    if (RES != 0u) { v += nm_res[ri >> 2u][ri & 3u]; }
    nm_y[yi >> 2u][yi & 3u] = v;
}
