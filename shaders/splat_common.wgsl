// splat_common.wgsl: lift-splat params and point geometry, shared by splat.wgsl and
// splat_atomic.wgsl (two families because f32 atomics need an adapter feature).

struct SplatParams {
    pillars: u32,
    c: u32,
    bins: u32,
    feat_cs: u32,
    depth_off: u32,
    ctx_off: u32,
    out_cs: u32,
    out_co: u32,
    // Scatter only:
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

// Pillar of feature pixel (i, j) at depth bin `bin` through camera rows m = R K^-1 (r0..r2)
// and translation t: p = d * M (u, v, 1) + t; 0xffffffff outside the x/y/z bounds.
fn splat_pillar(p: SplatParams, r0: vec4<f32>, r1: vec4<f32>, r2: vec4<f32>, t: vec4<f32>, i: u32, j: u32, bin: u32) -> u32 {
    let u = (f32(j) + 0.5) * f32(p.stride);
    let v = (f32(i) + 0.5) * f32(p.stride);
    let d = p.depth_start + f32(bin) * p.depth_step;
    let q = vec3<f32>(u, v, 1.0);
    let e = d * vec3<f32>(dot(r0.xyz, q), dot(r1.xyz, q), dot(r2.xyz, q)) + t.xyz;
    if (!(e.z >= p.z_min && e.z < p.z_max)) { return 0xffffffffu; }
    let col = (p.y_max - e.y) / p.cell;
    let row = (p.x_max - e.x) / p.cell;
    if (!(col >= 0.0 && row >= 0.0)) { return 0xffffffffu; }
    let ci = u32(floor(col));
    let ri = u32(floor(row));
    if (ci >= p.cols || ri >= p.rows) { return 0xffffffffu; }
    return ri * p.cols + ci;
}
