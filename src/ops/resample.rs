//! 2x resampling of NHWC views: bilinear upsampling `[n, h, w, c] -> [n, 2h, 2w, c]` (PyTorch
//! `align_corners=False`) and 2x2 average downsampling `[n, h, w, c] -> [n, h/2, w/2, c]`.

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId};
use crate::gpu_params;
use crate::ops::{HostTensor, View};

gpu_params! {
    /// Mirrors `ResampleParams` in resample.wgsl.
    pub struct ResampleParams {
        /// Batch.
        pub n: u32,
        /// Input height.
        pub ih: u32,
        /// Input width.
        pub iw: u32,
        /// Channels resampled (the views' `c`).
        pub c: u32,
        /// Channel stride of the input view.
        pub in_cs: u32,
        /// First channel of the input view.
        pub in_co: u32,
        /// Output height.
        pub oh: u32,
        /// Output width.
        pub ow: u32,
        /// Channel stride of the output view.
        pub out_cs: u32,
        /// First channel of the output view.
        pub out_co: u32,
        /// Padding, 0.
        pub pad0: u32,
        /// Padding, 0.
        pub pad1: u32,
    }
}

/// A 2x resampling of an NHWC view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resample {
    /// Bilinear 2x upsampling (PyTorch `align_corners=False`, edge-clamped).
    Up2x,
    /// 2x2 mean (odd trailing rows / columns are dropped).
    Down2x,
}

impl Resample {
    /// Output (height, width) for an `h x w` input.
    pub fn out_hw(self, h: usize, w: usize) -> (usize, usize) {
        match self {
            Resample::Up2x => (2 * h, 2 * w),
            Resample::Down2x => (h / 2, w / 2),
        }
    }

    /// Adds the node `x` -> `y`; `y` must be `[x.n, oh, ow, x.c]` ([`Resample::out_hw`]).
    pub fn add(self, g: &mut GraphBuilder, name: &str, x: View, y: View) -> Result<NodeId> {
        let (oh, ow) = self.out_hw(x.h, x.w);
        if oh == 0 || ow == 0 || (y.n, y.h, y.w, y.c) != (x.n, oh, ow, x.c) {
            return Err(Error::node(
                name,
                format!(
                    "output view [{}, {}, {}, {}], expected [{}, {oh}, {ow}, {}]",
                    y.n, y.h, y.w, y.c, x.n, x.c
                ),
            ));
        }
        let p = ResampleParams {
            n: x.n as u32,
            ih: x.h as u32,
            iw: x.w as u32,
            c: x.c as u32,
            in_cs: x.c_total as u32,
            in_co: x.c_off as u32,
            oh: oh as u32,
            ow: ow as u32,
            out_cs: y.c_total as u32,
            out_co: y.c_off as u32,
            ..Default::default()
        };
        let k = match self {
            Resample::Up2x => Kernel::Upsample2x,
            Resample::Down2x => Kernel::Downsample2x,
        };
        g.node(
            NodeDesc::new(name, k, &p, vec![x.t, y.t], k.dispatch([ow, oh, x.n])?)
                .with_constants(&[("V4", crate::ops::vec4_constant(&[x, y], x.c))]),
        )
    }

    /// CPU reference.
    pub fn cpu(self, x: &HostTensor) -> HostTensor {
        let (oh, ow) = self.out_hw(x.h, x.w);
        let mut y = HostTensor::zeros(x.n, oh, ow, x.c);
        let axis = |o: usize, n: usize| {
            let s = ((o as f32 + 0.5) * 0.5 - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, s - i0 as f32)
        };
        for n in 0..x.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    for c in 0..x.c {
                        let v = match self {
                            Resample::Up2x => {
                                let (y0, y1, ty) = axis(oy, x.h);
                                let (x0, x1, tx) = axis(ox, x.w);
                                let top = x.at(n, y0, x0, c) * (1.0 - tx) + x.at(n, y0, x1, c) * tx;
                                let bot = x.at(n, y1, x0, c) * (1.0 - tx) + x.at(n, y1, x1, c) * tx;
                                top * (1.0 - ty) + bot * ty
                            }
                            Resample::Down2x => {
                                0.25 * (x.at(n, 2 * oy, 2 * ox, c)
                                    + x.at(n, 2 * oy, 2 * ox + 1, c)
                                    + x.at(n, 2 * oy + 1, 2 * ox, c)
                                    + x.at(n, 2 * oy + 1, 2 * ox + 1, c))
                            }
                        };
                        let i = y.idx(n, oy, ox, c);
                        y.data[i] = v;
                    }
                }
            }
        }
        y
    }
}
