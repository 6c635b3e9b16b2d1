//! Numerically stable softmax over one strided axis of a flat f32 tensor (see softmax.wgsl for
//! the addressing). Helpers build the two layouts the model needs: the depth bins of every
//! pixel of an NHWC view, and the per-class two-way (class / not class) pairs of a BEV map.
//! [`add_maps`] is the maps' softmax `[n, H, W, 8]` fused with the planner's map packing
//! (`ops::map_pack`: packed words `[n * H * W * 6]`, non-finite counts).

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::ops::View;
use crate::ops::map_pack::{self, PackedMaps};

gpu_params! {
    /// Mirrors `SoftmaxParams` in softmax.wgsl.
    pub struct SoftmaxParams {
        /// Rows o (independent softmaxes).
        pub outer: u32,
        /// Row o splits as (o1, o0) = (o / outer_div, o % outer_div).
        pub outer_div: u32,
        /// Element stride per o0.
        pub stride0: u32,
        /// Element stride per o1.
        pub stride1: u32,
        /// Elements per row (the softmax axis).
        pub len: u32,
        /// Element stride along the axis.
        pub axis_stride: u32,
        /// Element offset of the input.
        pub in_off: u32,
        /// Element offset of the output (the same as `in_off` in place).
        pub out_off: u32,
    }
}

impl SoftmaxParams {
    /// Softmax over the channels of an NHWC view (e.g. the depth logits of every pixel).
    pub fn over_channels(v: View) -> Self {
        SoftmaxParams {
            outer: (v.n * v.h * v.w) as u32,
            outer_div: 1,
            stride0: 0,
            stride1: v.c_total as u32,
            len: v.c as u32,
            axis_stride: 1,
            in_off: v.c_off as u32,
            out_off: v.c_off as u32,
        }
    }

    /// Two-way softmax of `classes` consecutive (class, not-class) channel pairs per pixel.
    pub fn class_pairs(v: View, classes: usize) -> Self {
        SoftmaxParams {
            outer: (v.n * v.h * v.w * classes) as u32,
            outer_div: classes as u32,
            stride0: 2,
            stride1: v.c_total as u32,
            len: 2,
            axis_stride: 1,
            in_off: v.c_off as u32,
            out_off: v.c_off as u32,
        }
    }

    /// Whether the kernel's vec4 path applies: two-way softmaxes of consecutive channel pairs,
    /// two per vec4, every vec4 whole (see softmax.wgsl).
    pub fn pairs4(&self) -> bool {
        self.len == 2
            && self.axis_stride == 1
            && self.stride0 == 2
            && self.outer_div.is_multiple_of(2)
            && self.stride1.is_multiple_of(4)
            && self.in_off.is_multiple_of(4)
            && self.out_off.is_multiple_of(4)
    }

    fn max_index(&self) -> usize {
        let o = self.outer.saturating_sub(1) as usize;
        let (o1, o0) = (o / self.outer_div as usize, o % self.outer_div as usize);
        o1 * self.stride1 as usize
            + o0 * self.stride0 as usize
            + self.len.saturating_sub(1) as usize * self.axis_stride as usize
    }
}

/// Adds a softmax node; `x` and `y` may be the same tensor (in place).
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    x: TensorId,
    y: TensorId,
    p: SoftmaxParams,
) -> Result<NodeId> {
    if p.len == 0 || p.outer == 0 || p.outer_div == 0 {
        return Err(Error::node(name, "softmax over an empty axis"));
    }
    for (t, off) in [(x, p.in_off), (y, p.out_off)] {
        let info = g.info(t);
        if off as usize + p.max_index() >= info.len() {
            return Err(Error::node(
                name,
                format!(
                    "softmax reaches past the end of tensor {:?} {:?}",
                    info.name, info.shape
                ),
            ));
        }
    }
    let pairs4 = p.pairs4();
    let rows = if pairs4 {
        p.outer as usize / 2
    } else {
        p.outer as usize
    };
    g.node(
        NodeDesc::new(
            name,
            Kernel::Softmax,
            &p,
            vec![x, y],
            Kernel::Softmax.flat_dispatch(rows)?,
        )
        .with_constants(&[
            ("OUTER_DIV", p.outer_div as f64),
            ("LEN", p.len as f64),
            ("PAIRS4", if pairs4 { 1.0 } else { 0.0 }),
        ]),
    )
}

/// Adds the maps' two-way softmax fused with the planner's map packing (`softmax_maps`): `y`
/// gets what [`add`] would write (the same pair2 arithmetic), `pm` the packed words and the
/// non-finite counts of `y`, so the planner reads the maps without a pass of its own. `p` must
/// be [`SoftmaxParams::class_pairs`] of four classes on a view whose vec4s are whole
/// ([`SoftmaxParams::pairs4`]), `x` and `y` distinct, covering `pm.shape`'s cells.
pub fn add_maps(
    g: &mut GraphBuilder,
    name: &str,
    x: TensorId,
    y: TensorId,
    p: SoftmaxParams,
    pm: &PackedMaps,
) -> Result<NodeId> {
    let classes = map_pack::CHANNELS as u32 / 2;
    if !p.pairs4() || p.outer_div != classes || p.stride1 < map_pack::CHANNELS as u32 {
        return Err(Error::node(
            name,
            format!("the fused maps softmax takes {classes} whole class pairs per cell, got {p:?}"),
        ));
    }
    if x == y {
        return Err(Error::node(
            name,
            "the fused maps softmax cannot run in place",
        ));
    }
    let cells = (p.outer / classes) as usize;
    if cells != pm.shape.cells() {
        return Err(Error::node(
            name,
            format!("{cells} cells, the packed maps hold {:?}", pm.shape),
        ));
    }
    for (t, off) in [(x, p.in_off), (y, p.out_off)] {
        let info = g.info(t);
        if off as usize + p.max_index() >= info.len() {
            return Err(Error::node(
                name,
                format!(
                    "softmax reaches past the end of tensor {:?} {:?}",
                    info.name, info.shape
                ),
            ));
        }
    }
    g.expect_shape(name, pm.packed, &[pm.shape.words()])?;
    g.expect_shape(name, pm.flags, &[pm.shape.invocations()])?;
    g.node(
        NodeDesc::new(
            name,
            Kernel::SoftmaxMaps,
            &p,
            vec![x, y, pm.packed, pm.flags],
            Kernel::SoftmaxMaps.flat_dispatch(pm.shape.invocations())?,
        )
        .with_constants(&pm.constants()),
    )
}

/// CPU reference on flat data, in place, same addressing.
pub fn cpu(data: &mut [f32], p: &SoftmaxParams, out: &mut [f32]) {
    for o in 0..p.outer as usize {
        let base = (o / p.outer_div as usize) * p.stride1 as usize
            + (o % p.outer_div as usize) * p.stride0 as usize;
        let idx = |a: usize| base + a * p.axis_stride as usize;
        let vals: Vec<f64> = (0..p.len as usize)
            .map(|a| data[p.in_off as usize + idx(a)] as f64)
            .collect();
        let m = vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = vals.iter().map(|v| (v - m).exp()).sum();
        for (a, v) in vals.iter().enumerate() {
            out[p.out_off as usize + idx(a)] = ((v - m).exp() / s) as f32;
        }
    }
}
