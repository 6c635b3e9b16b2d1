//! BEV warp by an SE(2) ego motion: x `[n, h, w, c]` (view, in the previous ego frame) ->
//! y `[n, h, w, c]` (view, in the current ego frame), bilinear, zero outside.
//! Grid convention (used by the whole crate): cell (row r, col q) has its centre at ego
//! x = x_max - (r + 0.5) * cell (forward is up) and y = y_max - (q + 0.5) * cell (left is left).

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, flat_dispatch};
use crate::gpu_params;
use crate::ops::{HostTensor, View};

gpu_params! {
    /// Mirrors `WarpParams` in warp.wgsl.
    pub struct WarpParams {
        pub n: u32,
        pub h: u32,
        pub w: u32,
        pub c: u32,
        pub in_cs: u32,
        pub in_co: u32,
        pub out_cs: u32,
        pub out_co: u32,
        pub m00: f32,
        pub m01: f32,
        pub m02: f32,
        pub pad0: f32,
        pub m10: f32,
        pub m11: f32,
        pub m12: f32,
        pub pad1: f32,
    }
}

/// A planar rigid motion: rotation by `yaw` then translation by (x, y).
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Se2 {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
}

impl Se2 {
    pub const IDENTITY: Se2 = Se2 {
        x: 0.0,
        y: 0.0,
        yaw: 0.0,
    };
    pub fn apply(&self, p: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.yaw.sin_cos();
        [c * p[0] - s * p[1] + self.x, s * p[0] + c * p[1] + self.y]
    }
    pub fn inverse(&self) -> Se2 {
        let (s, c) = self.yaw.sin_cos();
        Se2 {
            x: -(c * self.x + s * self.y),
            y: -(-s * self.x + c * self.y),
            yaw: -self.yaw,
        }
    }
    /// `self * o` (apply `o` first).
    pub fn compose(&self, o: &Se2) -> Se2 {
        let [x, y] = self.apply([o.x, o.y]);
        Se2 {
            x,
            y,
            yaw: self.yaw + o.yaw,
        }
    }
}

/// The BEV grid geometry (metres): `rows` along x, `cols` along y.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BevGrid {
    pub x_max: f32,
    pub y_max: f32,
    pub cell: f32,
    pub rows: usize,
    pub cols: usize,
}

impl BevGrid {
    /// Continuous (col, row) cell coordinates (cell centres at +0.5) of an ego-frame point.
    pub fn to_cell(&self, p: [f32; 2]) -> [f32; 2] {
        [
            (self.y_max - p[1]) / self.cell,
            (self.x_max - p[0]) / self.cell,
        ]
    }
    pub fn to_ego(&self, cr: [f32; 2]) -> [f32; 2] {
        [
            self.x_max - cr[1] * self.cell,
            self.y_max - cr[0] * self.cell,
        ]
    }
}

/// The 2x3 cell-space matrix sampling a map kept in the previous ego frame at the cells of the
/// current one; `prev_from_cur` maps current-frame points into the previous frame
/// (`pose_prev^-1 * pose_cur`).
pub fn warp_matrix(grid: &BevGrid, prev_from_cur: &Se2) -> [f32; 6] {
    // cell -> ego(cur) -> ego(prev) -> cell, all affine: build from three points.
    let f = |cr: [f32; 2]| grid.to_cell(prev_from_cur.apply(grid.to_ego(cr)));
    let o = f([0.0, 0.0]);
    let ex = f([1.0, 0.0]);
    let ey = f([0.0, 1.0]);
    [
        ex[0] - o[0],
        ey[0] - o[0],
        o[0],
        ex[1] - o[1],
        ey[1] - o[1],
        o[1],
    ]
}

impl WarpParams {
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
            flat_dispatch(x.n * x.h * x.w, 64),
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
