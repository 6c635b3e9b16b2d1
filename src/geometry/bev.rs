//! Planar geometry of the bird's-eye view: the SE(2) ego motion `Se2`, the BEV grid `BevGrid`
//! (metres <-> continuous cell coordinates) and the 2x3 cell-space warp matrix between two ego
//! frames. Grid convention (used by the whole crate): cell (row r, col q) has its centre at ego
//! x = x_max - (r + 0.5) * cell (forward is up) and y = y_max - (q + 0.5) * cell (left is left).

/// A planar rigid motion: rotation by `yaw` then translation by (x, y).
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Se2 {
    /// Translation along x (m).
    pub x: f32,
    /// Translation along y (m).
    pub y: f32,
    /// Rotation (rad), counter-clockwise positive.
    pub yaw: f32,
}

impl Se2 {
    /// No motion.
    pub const IDENTITY: Se2 = Se2 {
        x: 0.0,
        y: 0.0,
        yaw: 0.0,
    };
    /// `R(yaw) p + (x, y)`: a point of the moved frame in the reference frame (for an ego pose:
    /// ego frame -> world).
    pub fn apply(&self, p: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.yaw.sin_cos();
        [c * p[0] - s * p[1] + self.x, s * p[0] + c * p[1] + self.y]
    }
    /// The inverse motion: `inverse().apply(apply(p)) == p`.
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
    /// Ego x (m) of the grid's top edge: row r's centres lie at x = x_max - (r + 0.5) * cell.
    pub x_max: f32,
    /// Ego y (m) of the grid's left edge: col q's centres lie at y = y_max - (q + 0.5) * cell.
    pub y_max: f32,
    /// Cell size (m), the same along x and y.
    pub cell: f32,
    /// Rows, along x: row 0 is the farthest forward.
    pub rows: usize,
    /// Columns, along y: column 0 is the farthest left.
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
    /// The ego-frame point (x, y) at continuous (col, row) cell coordinates; the inverse of
    /// [`BevGrid::to_cell`].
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
