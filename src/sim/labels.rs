//! BEV labels on the model's output grid (`BevGrid`, crate convention: row r at ego x =
//! x_max - (r+0.5)*cell, col q at y = y_max - (q+0.5)*cell), in the ego frame of t0:
//! `LabelMaps` `[steps][rows][cols]` u8 with bit c set for class c of `CLASSES` (overlapping
//! binary masks). Static classes come from the town raster, agents from their footprints.

use glam::Vec2;

use super::agents::{AgentKind, AgentState, Snapshot};
use super::town::{DIVIDER_LABEL, JUNCTION, ROAD, SHOULDER, Town};
use crate::geometry::{BevGrid, Se2};

pub const CLASSES: [&str; 4] = ["drivable", "lane_divider", "vehicle", "pedestrian"];
pub const DRIVABLE: u8 = 1;
pub const LANE_DIVIDER: u8 = 2;
pub const VEHICLE: u8 = 4;
pub const PEDESTRIAN: u8 = 8;

/// The small model's grid: 128 x 128 cells of 0.5 m, x and y in [-32, 32] m.
pub const DEFAULT_GRID: BevGrid = BevGrid {
    x_max: 32.0,
    y_max: 32.0,
    cell: 0.5,
    rows: 128,
    cols: 128,
};

#[derive(Clone, Debug, PartialEq)]
pub struct LabelMaps {
    pub steps: usize,
    pub rows: usize,
    pub cols: usize,
    /// `[steps][rows][cols]`, bit c = class c.
    pub bits: Vec<u8>,
}

impl LabelMaps {
    pub fn get(&self, step: usize, class: usize, r: usize, q: usize) -> bool {
        self.bits[(step * self.rows + r) * self.cols + q] >> class & 1 == 1
    }
    /// One class of one step as 0/1 bytes `[rows][cols]`.
    pub fn mask(&self, step: usize, class: usize) -> Vec<u8> {
        let n = self.rows * self.cols;
        self.bits[step * n..(step + 1) * n]
            .iter()
            .map(|b| b >> class & 1)
            .collect()
    }
    /// Share of cells set per class over all steps.
    pub fn class_shares(&self) -> [f64; 4] {
        let mut c = [0u64; 4];
        for b in &self.bits {
            for (k, ck) in c.iter_mut().enumerate() {
                *ck += (*b >> k & 1) as u64;
            }
        }
        c.map(|v| v as f64 / self.bits.len().max(1) as f64)
    }
}

fn cell_center(grid: &BevGrid, r: usize, q: usize) -> [f32; 2] {
    [
        grid.x_max - (r as f32 + 0.5) * grid.cell,
        grid.y_max - (q as f32 + 0.5) * grid.cell,
    ]
}

/// Drivable area and lane dividers around `pose` (world pose of the grid's ego frame).
pub fn static_layer(town: &Town, grid: &BevGrid, pose: &Se2) -> Vec<u8> {
    let mut out = vec![0u8; grid.rows * grid.cols];
    for r in 0..grid.rows {
        for q in 0..grid.cols {
            let w = pose.apply(cell_center(grid, r, q));
            let Some(i) = town.raster.index(Vec2::from(w)) else {
                continue;
            };
            let s = town.raster.surface[i];
            let mut b = 0;
            if s == ROAD || s == SHOULDER || s == JUNCTION {
                b |= DRIVABLE;
            }
            if town.raster.paint[i] & DIVIDER_LABEL != 0 {
                b |= LANE_DIVIDER;
            }
            out[r * grid.cols + q] = b;
        }
    }
    out
}

/// ORs vehicle and pedestrian footprints (world-frame agents) into one map of the grid at `pose`.
pub fn draw_agents(grid: &BevGrid, pose: &Se2, agents: &[AgentState], out: &mut [u8]) {
    let inv = pose.inverse();
    for a in agents {
        let c = Vec2::from(inv.apply([a.x, a.y]));
        let yaw = a.yaw - pose.yaw;
        let ped = a.kind == AgentKind::Pedestrian;
        // Pedestrians are small next to a cell: widen them so each covers at least one cell.
        let (bit, half, radius) = if ped {
            (PEDESTRIAN, Vec2::ZERO, a.width * 0.5 + 0.25)
        } else {
            (VEHICLE, Vec2::new(a.length * 0.5, a.width * 0.5), 0.0)
        };
        let ext = if ped { radius } else { half.length() };
        let [c0, r0] = grid.to_cell([c.x + ext, c.y + ext]);
        let [c1, r1] = grid.to_cell([c.x - ext, c.y - ext]);
        let (rlo, rhi) = (
            r0.floor().max(0.0) as usize,
            (r1.ceil().max(0.0) as usize).min(grid.rows),
        );
        let (qlo, qhi) = (
            c0.floor().max(0.0) as usize,
            (c1.ceil().max(0.0) as usize).min(grid.cols),
        );
        let (dx, dy) = (Vec2::from_angle(yaw), Vec2::from_angle(yaw).perp());
        for r in rlo..rhi {
            for q in qlo..qhi {
                let p = Vec2::from(cell_center(grid, r, q)) - c;
                let inside = if ped {
                    p.length() <= radius
                } else {
                    p.dot(dx).abs() <= half.x && p.dot(dy).abs() <= half.y
                };
                if inside {
                    out[r * grid.cols + q] |= bit;
                }
            }
        }
    }
}

/// Labels for a sample: the static layer at `pose_t0` plus agents of each snapshot (t0 first),
/// all in the ego frame of t0.
pub fn sample_labels(town: &Town, grid: &BevGrid, pose_t0: &Se2, snaps: &[&Snapshot]) -> LabelMaps {
    let st = static_layer(town, grid, pose_t0);
    let n = grid.rows * grid.cols;
    let mut bits = Vec::with_capacity(n * snaps.len());
    for s in snaps {
        let mut m = st.clone();
        draw_agents(grid, pose_t0, &s.agents, &mut m);
        bits.extend_from_slice(&m);
    }
    LabelMaps {
        steps: snaps.len(),
        rows: grid.rows,
        cols: grid.cols,
        bits,
    }
}
