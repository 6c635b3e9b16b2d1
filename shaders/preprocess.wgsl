// preprocess.wgsl: one camera image, RGBA8 packed in u32 (any size, at `src_off` words of the
// image buffer), cropped to (crop_x, crop_y, crop_w, crop_h) source pixels and resized
// bilinearly (align_corners=False, edge-clamped) to dst_w x dst_h, normalised
// (v / 255 - mean) / std, written as NHWC f32 (3 channels of a view) at batch index `img`.

struct PreprocessParams {
    src_w: u32,
    src_h: u32,
    src_off: u32,
    img: u32,
    dst_w: u32,
    dst_h: u32,
    out_cs: u32,
    out_co: u32,
    crop_x: f32,
    crop_y: f32,
    crop_w: f32,
    crop_h: f32,
    mean_r: f32,
    mean_g: f32,
    mean_b: f32,
    pad0: f32,
    inv_std_r: f32,
    inv_std_g: f32,
    inv_std_b: f32,
    pad1: f32,
}

@group(0) @binding(0) var<uniform> pp: PreprocessParams;
@group(0) @binding(1) var<storage, read_write> pp_img: array<u32>;
@group(0) @binding(2) var<storage, read_write> pp_y: array<f32>;

fn pp_px(xx: u32, yy: u32) -> vec3<f32> {
    return unpack4x8unorm(pp_img[pp.src_off + yy * pp.src_w + xx]).xyz;
}

@compute @workgroup_size(64)
fn preprocess(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= pp.dst_w * pp.dst_h) { return; }
    let ox = i % pp.dst_w;
    let oy = i / pp.dst_w;
    let sx = pp.crop_x + (f32(ox) + 0.5) * pp.crop_w / f32(pp.dst_w) - 0.5;
    let sy = pp.crop_y + (f32(oy) + 0.5) * pp.crop_h / f32(pp.dst_h) - 0.5;
    let lx = lerp_axis_clamp(sx, pp.src_w);
    let ly = lerp_axis_clamp(sy, pp.src_h);
    let x0 = u32(lx.x); let x1 = u32(lx.y); let y0 = u32(ly.x); let y1 = u32(ly.y);
    let top = mix(pp_px(x0, y0), pp_px(x1, y0), lx.z);
    let bot = mix(pp_px(x0, y1), pp_px(x1, y1), lx.z);
    let v = (mix(top, bot, ly.z) - vec3<f32>(pp.mean_r, pp.mean_g, pp.mean_b))
        * vec3<f32>(pp.inv_std_r, pp.inv_std_g, pp.inv_std_b);
    let ob = ((pp.img * pp.dst_h + oy) * pp.dst_w + ox) * pp.out_cs + pp.out_co;
    pp_y[ob] = v.x;
    pp_y[ob + 1u] = v.y;
    pp_y[ob + 2u] = v.z;
}
