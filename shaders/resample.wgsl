// resample.wgsl: `upsample2x`: bilinear 2x (PyTorch align_corners=False, edge-clamped);
// `downsample2x`: 2x2 average (what bilinear 0.5x with align_corners=False computes on even
// sizes). Both read and write channel views of NHWC tensors; one invocation per output element.

struct ResampleParams {
    n: u32,
    ih: u32,
    iw: u32,
    c: u32,
    in_cs: u32,
    in_co: u32,
    oh: u32,
    ow: u32,
    out_cs: u32,
    out_co: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> rs: ResampleParams;
@group(0) @binding(1) var<storage, read_write> rs_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> rs_y: array<f32>;

fn rs_in(img: u32, yy: u32, xx: u32, c: u32) -> f32 {
    return rs_x[((img * rs.ih + yy) * rs.iw + xx) * rs.in_cs + rs.in_co + c];
}

@compute @workgroup_size(64)
fn upsample2x(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= rs.n * rs.oh * rs.ow * rs.c) { return; }
    let c = i % rs.c;
    let pix = i / rs.c;
    let ox = pix % rs.ow;
    let oy = (pix / rs.ow) % rs.oh;
    let img = pix / (rs.ow * rs.oh);
    let ly = lerp_axis_clamp((f32(oy) + 0.5) * 0.5 - 0.5, rs.ih);
    let lx = lerp_axis_clamp((f32(ox) + 0.5) * 0.5 - 0.5, rs.iw);
    let y0 = u32(ly.x); let y1 = u32(ly.y); let x0 = u32(lx.x); let x1 = u32(lx.y);
    let top = mix(rs_in(img, y0, x0, c), rs_in(img, y0, x1, c), lx.z);
    let bot = mix(rs_in(img, y1, x0, c), rs_in(img, y1, x1, c), lx.z);
    rs_y[pix * rs.out_cs + rs.out_co + c] = mix(top, bot, ly.z);
}

@compute @workgroup_size(64)
fn downsample2x(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= rs.n * rs.oh * rs.ow * rs.c) { return; }
    let c = i % rs.c;
    let pix = i / rs.c;
    let ox = pix % rs.ow;
    let oy = (pix / rs.ow) % rs.oh;
    let img = pix / (rs.ow * rs.oh);
    let s = rs_in(img, 2u * oy, 2u * ox, c) + rs_in(img, 2u * oy, 2u * ox + 1u, c)
        + rs_in(img, 2u * oy + 1u, 2u * ox, c) + rs_in(img, 2u * oy + 1u, 2u * ox + 1u, c);
    rs_y[pix * rs.out_cs + rs.out_co + c] = 0.25 * s;
}
