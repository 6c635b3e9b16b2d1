//! Image preprocessing: RGB8 of any size (packed RGBA8 words) -> crop -> bilinear resize
//! (align_corners=False) -> `(v / 255 - mean) / std` -> NHWC f32 `[n, h, w, 3]` view, one node
//! per camera. Per-frame sizes are changed with [`crate::gpu::Graph::set_params`].

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::ops::{HostTensor, View};

gpu_params! {
    /// Mirrors `PreprocessParams` in preprocess.wgsl.
    pub struct PreprocessParams {
        /// Source image width (pixels).
        pub src_w: u32,
        /// Source image height (pixels).
        pub src_h: u32,
        /// Word offset of the image in the images buffer (one RGBA8 word per pixel).
        pub src_off: u32,
        /// Batch index of the image in the output view.
        pub img: u32,
        /// Output width (pixels).
        pub dst_w: u32,
        /// Output height (pixels).
        pub dst_h: u32,
        /// Channel stride of the output view.
        pub out_cs: u32,
        /// First channel of the output view.
        pub out_co: u32,
        /// Left edge of the crop (source pixels).
        pub crop_x: f32,
        /// Top edge of the crop (source pixels).
        pub crop_y: f32,
        /// Crop width (source pixels), resized to `dst_w`.
        pub crop_w: f32,
        /// Crop height (source pixels), resized to `dst_h`.
        pub crop_h: f32,
        /// Mean of the red channel (on values in [0, 1]).
        pub mean_r: f32,
        /// Mean of the green channel.
        pub mean_g: f32,
        /// Mean of the blue channel.
        pub mean_b: f32,
        /// Padding, 0.
        pub pad0: f32,
        /// 1 / standard deviation of the red channel.
        pub inv_std_r: f32,
        /// 1 / standard deviation of the green channel.
        pub inv_std_g: f32,
        /// 1 / standard deviation of the blue channel.
        pub inv_std_b: f32,
        /// Padding, 0.
        pub pad1: f32,
    }
}

/// ImageNet per-channel means (RGB, on values in [0, 1]): the statistics EfficientNet
/// backbones are trained with.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet per-channel standard deviations (RGB, on values in [0, 1]).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A source-pixel crop rectangle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crop {
    /// Left edge (source pixels).
    pub x: f32,
    /// Top edge (source pixels).
    pub y: f32,
    /// Width (source pixels).
    pub w: f32,
    /// Height (source pixels).
    pub h: f32,
}

impl PreprocessParams {
    /// Params for one image at batch index `img` of `y`.
    pub fn new(
        src_w: usize,
        src_h: usize,
        src_off: usize,
        img: usize,
        crop: Crop,
        y: View,
    ) -> Self {
        PreprocessParams {
            src_w: src_w as u32,
            src_h: src_h as u32,
            src_off: src_off as u32,
            img: img as u32,
            dst_w: y.w as u32,
            dst_h: y.h as u32,
            out_cs: y.c_total as u32,
            out_co: y.c_off as u32,
            crop_x: crop.x,
            crop_y: crop.y,
            crop_w: crop.w,
            crop_h: crop.h,
            mean_r: IMAGENET_MEAN[0],
            mean_g: IMAGENET_MEAN[1],
            mean_b: IMAGENET_MEAN[2],
            inv_std_r: 1.0 / IMAGENET_STD[0],
            inv_std_g: 1.0 / IMAGENET_STD[1],
            inv_std_b: 1.0 / IMAGENET_STD[2],
            ..Default::default()
        }
    }
}

impl PreprocessParams {
    /// One whole `src_w x src_h` image resized to `[1, dst_h, dst_w, 3]` (the engine's crop:
    /// the full image), for [`cpu`] outside a graph.
    pub fn full(src_w: usize, src_h: usize, dst_w: usize, dst_h: usize) -> Self {
        let y = View {
            t: crate::gpu::TensorId(0),
            n: 1,
            h: dst_h,
            w: dst_w,
            c_total: 3,
            c_off: 0,
            c: 3,
        };
        let crop = Crop {
            x: 0.0,
            y: 0.0,
            w: src_w as f32,
            h: src_h as f32,
        };
        PreprocessParams::new(src_w, src_h, 0, 0, crop, y)
    }
}

/// Packs RGB8 bytes (`w * h * 3`) into the RGBA8 words the kernel reads.
pub fn pack_rgb8(rgb: &[u8]) -> Vec<u32> {
    let mut out = Vec::new();
    pack_rgb8_into(rgb, &mut out);
    out
}

/// [`pack_rgb8`] into a caller's buffer (cleared first; no allocation once it has the
/// capacity), for the per-frame path.
pub fn pack_rgb8_into(rgb: &[u8], out: &mut Vec<u32>) {
    out.clear();
    out.extend(
        rgb.chunks_exact(3)
            .map(|p| u32::from_le_bytes([p[0], p[1], p[2], 255])),
    );
}

/// Adds one preprocessing node reading image words from `images` (u32) into batch `img` of `y`.
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    images: TensorId,
    p: PreprocessParams,
    y: View,
) -> Result<NodeId> {
    if y.c != 3 || p.img as usize >= y.n {
        return Err(Error::node(
            name,
            format!("output view needs 3 channels and batch > {}", p.img),
        ));
    }
    let need = p.src_off as usize + (p.src_w * p.src_h) as usize;
    if need > g.info(images).len() {
        return Err(Error::node(
            name,
            format!(
                "image of {}x{} at word {} does not fit the image buffer",
                p.src_w, p.src_h, p.src_off
            ),
        ));
    }
    g.node(NodeDesc::new(
        name,
        Kernel::Preprocess,
        &p,
        vec![images, y.t],
        Kernel::Preprocess.flat_dispatch(y.w * y.h)?,
    ))
}

/// CPU reference for one image: RGB8 `src_w x src_h` -> `[1, dst_h, dst_w, 3]`.
pub fn cpu(rgb: &[u8], p: &PreprocessParams) -> HostTensor {
    let (dw, dh) = (p.dst_w as usize, p.dst_h as usize);
    let (sw, sh) = (p.src_w as usize, p.src_h as usize);
    let axis = |s: f32, n: usize| {
        let s = s.max(0.0);
        let i0 = (s.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, s - i0 as f32)
    };
    let px = |x: usize, y: usize, c: usize| rgb[(y * sw + x) * 3 + c] as f32 / 255.0;
    let mean = [p.mean_r, p.mean_g, p.mean_b];
    let inv = [p.inv_std_r, p.inv_std_g, p.inv_std_b];
    let mut out = HostTensor::zeros(1, dh, dw, 3);
    for oy in 0..dh {
        for ox in 0..dw {
            let sx = p.crop_x + (ox as f32 + 0.5) * p.crop_w / dw as f32 - 0.5;
            let sy = p.crop_y + (oy as f32 + 0.5) * p.crop_h / dh as f32 - 0.5;
            let (x0, x1, tx) = axis(sx, sw);
            let (y0, y1, ty) = axis(sy, sh);
            for c in 0..3 {
                let top = px(x0, y0, c) * (1.0 - tx) + px(x1, y0, c) * tx;
                let bot = px(x0, y1, c) * (1.0 - tx) + px(x1, y1, c) * tx;
                let v = top * (1.0 - ty) + bot * ty;
                let i = out.idx(0, oy, ox, c);
                out.data[i] = (v - mean[c]) * inv[c];
            }
        }
    }
    out
}
