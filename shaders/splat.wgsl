// splat.wgsl: the fused lift + splat (Lift-Splat eq. 1) without the (cams, D, H, W, C) tensor.
// Camera features `feat` [cams, fh, fw, feat_cs] hold depth probabilities pi (softmaxed
// logits) at channels [depth_off, depth_off + D) and context f at [ctx_off, ctx_off + C).
// `splat_gather`: per pillar and vec4 channel block, sum over the pillar's points (precomputed,
//   ordered) of pi_d * f: fixed order, no atomics, bit-identical run to run.
// `splat_scatter_fixed`: per point (geometry from a per-frame rig buffer), atomic add of
//   round(pi_d * f * SCALE) into i32 accumulators; a point count per pillar and a magnitude
//   bound per value keep every sum inside i32 (overflow sets a flag the host turns into an
//   error). `splat_resolve_fixed` converts the accumulators into the BEV view.
// `splat_clear`: zeroes a range of words (accumulators, counts, flag) before a scatter.


@group(0) @binding(0) var<uniform> sp: SplatParams;

// ---- gather: feat, offsets, entries, out ----
@group(0) @binding(1) var<storage, read_write> g_feat: array<f32>;
@group(0) @binding(2) var<storage, read_write> g_offsets: array<u32>;
@group(0) @binding(3) var<storage, read_write> g_entries: array<u32>;
@group(0) @binding(4) var<storage, read_write> g_out: array<f32>;

// Number of vec4 channel blocks = lanes of a workgroup (C / 4 rounded up).
override GATHER_WG: u32 = 8u;
// Pillars per workgroup, walked one after the other (llvmpipe pays per workgroup launched).
override GATHER_PPW: u32 = 8u;

// One workgroup per pillar, one lane per vec4 channel block. The pillar, its entry range and
// every entry/pi load are the same in all lanes (workgroup-uniform), so llvmpipe loads them once
// and runs the loop unmasked; only the feature loads differ per lane.
@compute @workgroup_size(GATHER_WG)
fn splat_gather(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let c0 = lid.x * 4u;
    if (c0 >= sp.c) { return; }
    let nc = min(4u, sp.c - c0);
    let first = (wid.x + wid.y * 65535u) * GATHER_PPW;
    for (var q = 0u; q < GATHER_PPW; q++) {
    let pillar = first + q;
    if (pillar >= sp.pillars) { return; }
    let e0 = g_offsets[pillar];
    let e1 = g_offsets[pillar + 1u];
    var acc = vec4<f32>(0.0);
    for (var e = e0; e < e1; e++) {
        let pt = g_entries[e];
        let base = (pt >> 8u) * sp.feat_cs;
        let pi = g_feat[base + sp.depth_off + (pt & 0xffu)];
        let fb = base + sp.ctx_off + c0;
        let f = vec4<f32>(
            g_feat[fb],
            select(0.0, g_feat[fb + 1u], nc > 1u),
            select(0.0, g_feat[fb + 2u], nc > 2u),
            select(0.0, g_feat[fb + 3u], nc > 3u));
        acc = fma(vec4<f32>(pi), f, acc);
    }
    let ob = pillar * sp.out_cs + sp.out_co + c0;
    for (var k = 0u; k < 4u; k++) {
        if (k < nc) { g_out[ob + k] = acc[k]; }
    }
    }
}

// ---- fixed-point scatter: feat, rig, acc, counts, flag ----
@group(0) @binding(1) var<storage, read_write> s_feat: array<f32>;
// Per camera 4 vec4: rows of M = R K^-1 (xyz) and the translation t (xyz).
@group(0) @binding(2) var<storage, read_write> s_rig: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> s_acc: array<atomic<i32>>;
@group(0) @binding(4) var<storage, read_write> s_counts: array<atomic<u32>>;
@group(0) @binding(5) var<storage, read_write> s_flag: array<atomic<u32>>;

const FLAG_VALUE_BOUND: u32 = 1u;
const FLAG_PILLAR_COUNT: u32 = 2u;

// Pillar of point (cam, i, j, bin), or 0xffffffff when outside the bounds.
fn point_pillar(cam: u32, i: u32, j: u32, bin: u32) -> u32 {
    return splat_pillar(sp, s_rig[cam * 4u], s_rig[cam * 4u + 1u], s_rig[cam * 4u + 2u], s_rig[cam * 4u + 3u], i, j, bin);
}

@compute @workgroup_size(64)
fn splat_scatter_fixed(@builtin(global_invocation_id) gid: vec3<u32>) {
    // gid.x = bin + bins * j, gid.y = i, gid.z = cam: no runtime division per point.
    let bin = gid.x % sp.bins;
    let j = gid.x / sp.bins;
    let i = gid.y;
    let cam = gid.z;
    if (j >= sp.fw) { return; }
    let pillar = point_pillar(cam, i, j, bin);
    if (pillar == 0xffffffffu) { return; }
    let n = atomicAdd(&s_counts[pillar], 1u) + 1u;
    if (n > sp.max_per_pillar) { atomicOr(&s_flag[0], FLAG_PILLAR_COUNT); }
    let base = ((cam * sp.fh + i) * sp.fw + j) * sp.feat_cs;
    let pi = s_feat[base + sp.depth_off + bin];
    for (var c = 0u; c < sp.c; c++) {
        let v = pi * s_feat[base + sp.ctx_off + c];
        if (!(abs(v) <= sp.max_abs)) {
            atomicOr(&s_flag[0], FLAG_VALUE_BOUND);
            continue;
        }
        atomicAdd(&s_acc[pillar * sp.c + c], i32(round(v * sp.scale)));
    }
}

// ---- resolve: acc, out ----
@group(0) @binding(1) var<storage, read_write> r_acc: array<i32>;
@group(0) @binding(2) var<storage, read_write> r_out: array<f32>;

@compute @workgroup_size(64)
fn splat_resolve_fixed(@builtin(global_invocation_id) gid: vec3<u32>) {
    let pillar = gid.x + gid.y * 65535u * 64u;
    if (pillar >= sp.pillars) { return; }
    let inv = 1.0 / sp.scale;
    for (var c = 0u; c < sp.c; c++) {
        r_out[pillar * sp.out_cs + sp.out_co + c] = f32(r_acc[pillar * sp.c + c]) * inv;
    }
}

// ---- clear: one buffer of words ----
@group(0) @binding(1) var<storage, read_write> z_buf: array<u32>;

@compute @workgroup_size(64)
fn splat_clear(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i < sp.clear_words) { z_buf[i] = 0u; }
}
