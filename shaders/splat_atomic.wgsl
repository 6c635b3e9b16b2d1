// splat_atomic.wgsl: the scatter-add lift + splat with f32 atomics (needs the adapter feature
// SHADER_FLOAT32_ATOMIC; kept in its own family so the other splat kernels compile without it).
// Same point geometry and params as splat.wgsl; accumulates straight into the BEV view, which
// `splat_clear_view` zeroes first. Summation order varies run to run (not bit-deterministic);
// use the gather or fixed-point path where bits matter.

struct SplatParams {
    pillars: u32,
    c: u32,
    bins: u32,
    feat_cs: u32,
    depth_off: u32,
    ctx_off: u32,
    out_cs: u32,
    out_co: u32,
    cams: u32,
    fh: u32,
    fw: u32,
    stride: u32,
    rows: u32,
    cols: u32,
    max_per_pillar: u32,
    clear_words: u32,
    depth_start: f32,
    depth_step: f32,
    x_max: f32,
    y_max: f32,
    cell: f32,
    z_min: f32,
    z_max: f32,
    scale: f32,
    max_abs: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> sp: SplatParams;
@group(0) @binding(1) var<storage, read_write> a_feat: array<f32>;
@group(0) @binding(2) var<storage, read_write> a_rig: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> a_out: array<atomic<f32>>;

fn point_pillar(cam: u32, i: u32, j: u32, bin: u32) -> u32 {
    let u = (f32(j) + 0.5) * f32(sp.stride);
    let v = (f32(i) + 0.5) * f32(sp.stride);
    let d = sp.depth_start + f32(bin) * sp.depth_step;
    let q = vec3<f32>(u, v, 1.0);
    let r0 = a_rig[cam * 4u];
    let r1 = a_rig[cam * 4u + 1u];
    let r2 = a_rig[cam * 4u + 2u];
    let t = a_rig[cam * 4u + 3u];
    let p = d * vec3<f32>(dot(r0.xyz, q), dot(r1.xyz, q), dot(r2.xyz, q)) + t.xyz;
    if (!(p.z >= sp.z_min && p.z < sp.z_max)) { return 0xffffffffu; }
    let col = (sp.y_max - p.y) / sp.cell;
    let row = (sp.x_max - p.x) / sp.cell;
    if (!(col >= 0.0 && row >= 0.0)) { return 0xffffffffu; }
    let ci = u32(floor(col));
    let ri = u32(floor(row));
    if (ci >= sp.cols || ri >= sp.rows) { return 0xffffffffu; }
    return ri * sp.cols + ci;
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
