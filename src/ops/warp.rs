//! BEV warp by an SE(2) ego motion: x `[n, h, w, c]` (view, in the previous ego frame) ->
//! y `[n, h, w, c]` (view, in the current ego frame), bilinear, zero outside.
//! The matrix and the grid convention: `geometry::bev`.

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId};
use crate::gpu_params;
use crate::ops::{HostTensor, View};

gpu_params! {
    /// Mirrors `WarpParams` in warp.wgsl.
    pub struct WarpParams {
        /// Batch.
        pub n: u32,
        /// Height (rows), the same for input and output.
        pub h: u32,
        /// Width (columns), the same for input and output.
        pub w: u32,
        /// Channels warped.
        pub c: u32,
        /// Channel stride of the input view.
        pub in_cs: u32,
        /// First channel of the input view.
        pub in_co: u32,
        /// Channel stride of the output view.
        pub out_cs: u32,
        /// First channel of the output view.
        pub out_co: u32,
        /// Input column per output column: row 0 of the 2x3 cell-space matrix, in
        /// [`warp_matrix`](crate::geometry::warp_matrix) order.
        pub m00: f32,
        /// Input column per output row.
        pub m01: f32,
        /// Input column offset.
        pub m02: f32,
        /// Padding, 0.
        pub pad0: f32,
        /// Input row per output column (row 1 of the matrix).
        pub m10: f32,
        /// Input row per output row.
        pub m11: f32,
        /// Input row offset.
        pub m12: f32,
        /// Padding, 0.
        pub pad1: f32,
    }
}

impl WarpParams {
    /// Params warping view `x` into view `y` by the cell-space matrix `m`
    /// ([`warp_matrix`](crate::geometry::warp_matrix)).
    pub fn new(x: View, y: View, m: [f32; 6]) -> Self {
        WarpParams {
            n: x.n as u32,
            h: x.h as u32,
            w: x.w as u32,
            c: x.c as u32,
            in_cs: x.c_total as u32,
            in_co: x.c_off as u32,
            out_cs: y.c_total as u32,
            out_co: y.c_off as u32,
            m00: m[0],
            m01: m[1],
            m02: m[2],
            m10: m[3],
            m11: m[4],
            m12: m[5],
            ..Default::default()
        }
    }
}

/// Adds a warp node; update the matrix per frame with `Graph::set_params`.
pub fn add(g: &mut GraphBuilder, name: &str, x: View, y: View, m: [f32; 6]) -> Result<NodeId> {
    if (y.n, y.h, y.w, y.c) != (x.n, x.h, x.w, x.c) {
        return Err(Error::node(name, "warp output view must match its input"));
    }
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::node(name, format!("non-finite warp matrix {m:?}")));
    }
    g.node(
        NodeDesc::new(
            name,
            Kernel::BevWarp,
            &WarpParams::new(x, y, m),
            vec![x.t, y.t],
            Kernel::BevWarp.flat_dispatch(x.n * x.h * x.w)?,
        )
        .with_constants(&[("V4", crate::ops::vec4_constant(&[x, y], x.c))]),
    )
}

/// CPU reference.
pub fn cpu(x: &HostTensor, m: [f32; 6]) -> HostTensor {
    let mut y = HostTensor::zeros(x.n, x.h, x.w, x.c);
    let tap = |i: i64, n: usize| i >= 0 && (i as usize) < n;
    for n in 0..x.n {
        for oy in 0..x.h {
            for ox in 0..x.w {
                let cx = ox as f32 + 0.5;
                let cy = oy as f32 + 0.5;
                let sx = m[0] * cx + m[1] * cy + m[2] - 0.5;
                let sy = m[3] * cx + m[4] * cy + m[5] - 0.5;
                let (fx, fy) = (sx.floor(), sy.floor());
                let (tx, ty) = (sx - fx, sy - fy);
                let (x0, y0) = (fx as i64, fy as i64);
                for c in 0..x.c {
                    let mut v = 0f32;
                    for (yy, wy) in [(y0, 1.0 - ty), (y0 + 1, ty)] {
                        for (xx, wx) in [(x0, 1.0 - tx), (x0 + 1, tx)] {
                            if tap(yy, x.h) && tap(xx, x.w) && wx * wy != 0.0 {
                                v += wx * wy * x.at(n, yy as usize, xx as usize, c);
                            }
                        }
                    }
                    let i = y.idx(n, oy, ox, c);
                    y.data[i] = v;
                }
            }
        }
    }
    y
}
