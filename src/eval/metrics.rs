//! Metrics: BEV IoU per class (binary: p_class >= 0.5 vs the label bit), L2 to the expert at
//! 1..5 s in both conventions (at the step, mean up to the step), collisions of a plan against
//! ground-truth future occupancy with the ego box rotated by heading, off-drivable steps.

use serde::Serialize;

use crate::geometry::BevGrid;
use crate::model::config::{CLASSES, FUTURE_MAPS};

/// Running intersection / union counts per (step, class).
#[derive(Clone, Debug, Default, Serialize)]
pub struct IouAcc {
    pub inter: Vec<[u64; CLASSES]>,
    pub union: Vec<[u64; CLASSES]>,
}

impl IouAcc {
    pub fn new() -> Self {
        IouAcc {
            inter: vec![[0; CLASSES]; FUTURE_MAPS],
            union: vec![[0; CLASSES]; FUTURE_MAPS],
        }
    }
    /// `maps` `[11, rows, cols, 8]` probabilities, `bits` `[11][rows][cols]` label bits.
    pub fn add(&mut self, maps: &[f32], bits: &[u8], cells: usize) {
        for t in 0..FUTURE_MAPS {
            for i in 0..cells {
                let b = bits[t * cells + i];
                for c in 0..CLASSES {
                    let pred = maps[(t * cells + i) * 2 * CLASSES + 2 * c] >= 0.5;
                    let gt = b & (1 << c) != 0;
                    self.inter[t][c] += (pred && gt) as u64;
                    self.union[t][c] += (pred || gt) as u64;
                }
            }
        }
    }
    /// Adds another accumulator's counts.
    pub fn merge(&mut self, o: &IouAcc) {
        for t in 0..FUTURE_MAPS {
            for c in 0..CLASSES {
                self.inter[t][c] += o.inter[t][c];
                self.union[t][c] += o.union[t][c];
            }
        }
    }
    /// IoU of class c at step t (NaN when neither prediction nor label has the class).
    pub fn iou(&self, t: usize, c: usize) -> f64 {
        ratio(self.inter[t][c], self.union[t][c])
    }
    /// IoU of class c over all steps.
    pub fn iou_all(&self, c: usize) -> f64 {
        let i: u64 = self.inter.iter().map(|v| v[c]).sum();
        let u: u64 = self.union.iter().map(|v| v[c]).sum();
        ratio(i, u)
    }
}

/// Intersection over union; NaN for an empty union.
fn ratio(inter: u64, union: u64) -> f64 {
    if union == 0 {
        f64::NAN
    } else {
        inter as f64 / union as f64
    }
}

/// The probability thresholds of [`SweepAcc`]: 0.1 .. 0.9 (0.5 is what [`IouAcc`] counts).
pub const SWEEP: [f32; 9] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];

/// Intersection / union counts at t0 per class at each threshold of [`SWEEP`]
/// (`p_class >= threshold`): how far a class's IoU is held back by where its probabilities
/// sit rather than by what the maps see (a calibration diagnostic; the reported IoU stays at
/// 0.5).
#[derive(Clone, Debug, Default)]
pub struct SweepAcc {
    inter: [[u64; CLASSES]; SWEEP.len()],
    union: [[u64; CLASSES]; SWEEP.len()],
}

impl SweepAcc {
    /// `maps` and `bits` as [`IouAcc::add`]; only the t0 map is read.
    pub fn add(&mut self, maps: &[f32], bits: &[u8], cells: usize) {
        for (i, &b) in bits.iter().take(cells).enumerate() {
            for c in 0..CLASSES {
                let p = maps[i * 2 * CLASSES + 2 * c];
                let gt = b & (1 << c) != 0;
                for (k, &th) in SWEEP.iter().enumerate() {
                    let pred = p >= th;
                    self.inter[k][c] += (pred && gt) as u64;
                    self.union[k][c] += (pred || gt) as u64;
                }
            }
        }
    }
    /// IoU at t0 of class c at threshold `SWEEP[k]` (NaN when neither has the class).
    pub fn iou(&self, k: usize, c: usize) -> f64 {
        ratio(self.inter[k][c], self.union[k][c])
    }
}

/// L2 (m) between plan and expert positions, steps 1..10 at 0.5 s.
pub fn l2_per_step(plan: &[[f32; 2]], expert: &[[f32; 2]]) -> Vec<f32> {
    plan.iter()
        .zip(expert)
        .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
        .collect()
}

/// (at-step, mean-up-to) L2 at 1, 2, 3, 4, 5 s from a per-step L2 (10 steps of 0.5 s).
pub fn l2_at_seconds(per_step: &[f32]) -> ([f32; 5], [f32; 5]) {
    let mut at = [0f32; 5];
    let mut upto = [0f32; 5];
    for s in 1..=5 {
        let k = 2 * s - 1;
        at[s - 1] = per_step[k];
        upto[s - 1] = per_step[..=k].iter().sum::<f32>() / (k + 1) as f32;
    }
    (at, upto)
}

/// Ego footprint cells of a state (x, y, heading) on `grid` (box `length x width`, centred).
pub fn footprint_cells(
    grid: &BevGrid,
    x: f32,
    y: f32,
    heading: f32,
    length: f32,
    width: f32,
) -> Vec<(usize, usize)> {
    let (s, c) = heading.sin_cos();
    let step = grid.cell * 0.5;
    let mut cells = Vec::new();
    let nl = (length / step).ceil() as i32;
    let nw = (width / step).ceil() as i32;
    for i in 0..=nl {
        for j in 0..=nw {
            let u = -0.5 * length + length * i as f32 / nl as f32;
            let v = -0.5 * width + width * j as f32 / nw as f32;
            let p = [x + c * u - s * v, y + s * u + c * v];
            let [q, r] = grid.to_cell(p);
            if q >= 0.0 && r >= 0.0 && (q as usize) < grid.cols && (r as usize) < grid.rows {
                let cell = (r as usize, q as usize);
                if !cells.contains(&cell) {
                    cells.push(cell);
                }
            }
        }
    }
    cells
}

/// Per step 1..10: whether any footprint cell of the ego box at `traj[k]` satisfies `bad` on
/// the label bits of step k + 1.
fn footprint_any(
    grid: &BevGrid,
    bits: &[u8],
    traj: &[[f32; 3]],
    length: f32,
    width: f32,
    bad: impl Fn(u8) -> bool,
) -> Vec<bool> {
    let cells = grid.rows * grid.cols;
    traj.iter()
        .enumerate()
        .map(|(k, s)| {
            footprint_cells(grid, s[0], s[1], s[2], length, width)
                .iter()
                .any(|&(r, q)| bad(bits[(k + 1) * cells + r * grid.cols + q]))
        })
        .collect()
}

/// Per step: whether the ego box overlaps label class `class`.
pub fn hits(
    grid: &BevGrid,
    bits: &[u8],
    traj: &[[f32; 3]],
    class: usize,
    length: f32,
    width: f32,
) -> Vec<bool> {
    footprint_any(grid, bits, traj, length, width, |b| b & (1 << class) != 0)
}

/// Per step: whether any footprint cell is outside the drivable label (class 0).
pub fn off_drivable(
    grid: &BevGrid,
    bits: &[u8],
    traj: &[[f32; 3]],
    length: f32,
    width: f32,
) -> Vec<bool> {
    footprint_any(grid, bits, traj, length, width, |b| b & 1 == 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> BevGrid {
        BevGrid {
            x_max: 8.0,
            y_max: 8.0,
            cell: 1.0,
            rows: 16,
            cols: 16,
        }
    }

    #[test]
    fn iou_of_known_masks() {
        let cells = 4;
        // Class 2 (vehicle): prediction covers cells 0,1; label covers 1,2 -> IoU 1/3.
        let mut maps = vec![0f32; FUTURE_MAPS * cells * 8];
        let mut bits = vec![0u8; FUTURE_MAPS * cells];
        for t in 0..FUTURE_MAPS {
            maps[(t * cells) * 8 + 4] = 0.9;
            maps[(t * cells + 1) * 8 + 4] = 0.6;
            maps[(t * cells + 3) * 8 + 4] = 0.49; // below threshold
            bits[t * cells + 1] = 1 << 2;
            bits[t * cells + 2] = 1 << 2;
        }
        let mut acc = IouAcc::new();
        acc.add(&maps, &bits, cells);
        assert!((acc.iou(0, 2) - 1.0 / 3.0).abs() < 1e-12);
        assert!((acc.iou_all(2) - 1.0 / 3.0).abs() < 1e-12);
        assert!(acc.iou(0, 3).is_nan(), "absent class has no IoU");
    }

    /// The sweep at 0.5 equals the reported t0 IoU on random maps; a known mask at other
    /// thresholds.
    #[test]
    fn the_threshold_sweep_counts_what_iou_counts_at_one_half() {
        let cells = 64;
        let mut rng = crate::util::Rng::new(31);
        let maps = rng.vec(FUTURE_MAPS * cells * 8, 0.0, 1.0);
        let bits: Vec<u8> = (0..FUTURE_MAPS * cells)
            .map(|_| (rng.next_u64() & 15) as u8)
            .collect();
        let (mut acc, mut sw) = (IouAcc::new(), SweepAcc::default());
        acc.add(&maps, &bits, cells);
        sw.add(&maps, &bits, cells);
        let half = SWEEP
            .iter()
            .position(|&t| t == 0.5)
            .expect("0.5 in the sweep");
        for c in 0..CLASSES {
            assert_eq!(
                sw.iou(half, c).to_bits(),
                acc.iou(0, c).to_bits(),
                "class {c}"
            );
        }
        // Vehicle at 0.9, 0.6, 0.49 on cells 0, 1, 3, labelled on 1, 2: at 0.3 cells 0, 1, 3
        // are predicted (IoU 1/4), at 0.7 cell 0 only (0/3).
        let mut maps = vec![0f32; cells * 8];
        let mut bits = vec![0u8; cells];
        maps[4] = 0.9;
        maps[8 + 4] = 0.6;
        maps[3 * 8 + 4] = 0.49;
        bits[1] = 1 << 2;
        bits[2] = 1 << 2;
        let mut sw = SweepAcc::default();
        sw.add(&maps, &bits, cells);
        let at = |t: f32| SWEEP.iter().position(|&x| x == t).expect("threshold");
        assert!((sw.iou(at(0.3), 2) - 0.25).abs() < 1e-12);
        assert_eq!(sw.iou(at(0.7), 2), 0.0);
        assert!(sw.iou(at(0.5), 3).is_nan());
    }

    #[test]
    fn l2_of_known_trajectories() {
        let expert: Vec<[f32; 2]> = (1..=10).map(|k| [k as f32, 0.0]).collect();
        let plan: Vec<[f32; 2]> = (1..=10).map(|k| [k as f32, 0.1 * k as f32]).collect();
        let per = l2_per_step(&plan, &expert);
        let (at, upto) = l2_at_seconds(&per);
        assert!((at[0] - 0.2).abs() < 1e-6 && (at[4] - 1.0).abs() < 1e-6);
        assert!((upto[0] - 0.15).abs() < 1e-6);
        assert!((upto[4] - 0.55).abs() < 1e-6);
    }

    #[test]
    fn a_known_collision_needs_the_heading() {
        let g = grid();
        let cells = g.rows * g.cols;
        let mut bits = vec![1u8; FUTURE_MAPS * cells];
        // A vehicle cell 2 m to the left and 2 m ahead of the ego at step 1.
        let [q, r] = g.to_cell([2.0, 2.0]);
        bits[cells + r as usize * g.cols + q as usize] |= 1 << 2;
        let straight = [[0.0, 0.0, 0.0]];
        let diagonal = [[0.0, 0.0, std::f32::consts::FRAC_PI_4]];
        assert_eq!(hits(&g, &bits, &straight, 2, 4.6, 1.0), vec![false]);
        assert_eq!(hits(&g, &bits, &diagonal, 2, 4.6, 1.0), vec![true]);
        // Off-drivable: clear the drivable bit under the ego.
        let [q0, r0] = g.to_cell([0.0, 0.0]);
        bits[cells + r0 as usize * g.cols + q0 as usize] &= !1;
        assert_eq!(off_drivable(&g, &bits, &straight, 4.6, 1.0), vec![true]);
    }
}
