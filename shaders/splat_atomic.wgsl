// splat_atomic.wgsl: the scatter-add lift + splat with f32 atomics (needs the adapter feature
// SHADER_FLOAT32_ATOMIC; kept in its own family so the other splat kernels compile without it).
// Same point geometry and params as splat.wgsl (both in splat_common.wgsl); accumulates
// straight into the BEV view, which `splat_clear_view` zeroes first. Summation order varies run to run (not bit-deterministic);
// use the gather or fixed-point path where bits matter.


@group(0) @binding(0) var<uniform> sp: SplatParams;
@group(0) @binding(1) var<storage, read_write> a_feat: array<f32>;
@group(0) @binding(2) var<storage, read_write> a_rig: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> a_out: array<atomic<f32>>;

fn point_pillar(cam: u32, i: u32, j: u32, bin: u32) -> u32 {
    return splat_pillar(sp, a_rig[cam * 4u], a_rig[cam * 4u + 1u], a_rig[cam * 4u + 2u], a_rig[cam * 4u + 3u], i, j, bin);
}

@compute @workgroup_size(64)
fn splat_scatter_f32(@builtin(global_invocation_id) gid: vec3<u32>) {
    let bin = gid.x % sp.bins;
    let j = gid.x / sp.bins;
    let i = gid.y;
    let cam = gid.z;
    if (j >= sp.fw) { return; }
    let pillar = point_pillar(cam, i, j, bin);
    if (pillar == 0xffffffffu) { return; }
    let base = ((cam * sp.fh + i) * sp.fw + j) * sp.feat_cs;
    let pi = a_feat[base + sp.depth_off + bin];
    for (var c = 0u; c < sp.c; c++) {
        atomicAdd(&a_out[pillar * sp.out_cs + sp.out_co + c], pi * a_feat[base + sp.ctx_off + c]);
    }
}

@compute @workgroup_size(64)
fn splat_clear_view(@builtin(global_invocation_id) gid: vec3<u32>) {
    let pillar = gid.x + gid.y * 65535u * 64u;
    if (pillar >= sp.pillars) { return; }
    for (var c = 0u; c < sp.c; c++) {
        atomicStore(&a_out[pillar * sp.out_cs + sp.out_co + c], 0.0);
    }
}
