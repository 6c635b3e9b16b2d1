//! The ceiling the lift sets: ground-truth depth and per-pixel classes lifted through a model
//! config's own frustum (feature-pixel centre rays at its stride, depth rounded to its bins,
//! 1-point-per-ray into its pillars, the five input frames warped into t0 by their poses) give
//! a BEV map per class at t0; its IoU against the labels is the most any network with that
//! lift can reach from what the rays touch (it cannot see what no ray hits). Takes a data set
//! with depth (`dataset generate`), gives IoU per class for the config's lift and, to
//! separate the effects, for exact depth into 0.5 m cells (no bins, no pillars).
//!
//! A pixel's class is the label of the t0 cell its exact surface point falls in (the renderer
//! keeps no per-pixel class; for ground and for agents' boxes the two agree).

use serde::Serialize;

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::model::config::{CAMERAS, CLASS_NAMES, CLASSES, ModelConfig, PAST_FRAMES};

/// IoU per class of the two oracles.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct OracleReport {
    pub config: String,
    pub samples: usize,
    /// The config's lift: centre rays at its stride, depth rounded to its bins, its pillars.
    pub iou_lift: Vec<(String, f64)>,
    /// The same rays with exact depth into the output cells.
    pub iou_exact: Vec<(String, f64)>,
    /// Object-level: a labelled region (4-connected component of a class at t0) counts
    /// whole when any of the lift's points lands on it: the ceiling for a network that
    /// completes every object it glimpses, and for vehicles and pedestrians the share of the
    /// object area that is seen at all.
    pub iou_objects: Vec<(String, f64)>,
}

impl OracleReport {
    pub fn table(&self) -> String {
        let row = |name: &str, v: &[(String, f64)]| {
            let mut s = format!("{name:<26}");
            for (_, x) in v {
                s += &format!("{x:>14.3}");
            }
            s + "\n"
        };
        let mut s = format!(
            "Lift oracle, config {:?}, {} samples (IoU at t0)\n{:<26}",
            self.config, self.samples, ""
        );
        for c in CLASS_NAMES {
            s += &format!("{c:>14}");
        }
        s += "\n";
        s += &row("bins + pillars (the lift)", &self.iou_lift);
        s += &row("exact depth, 0.5 m cells", &self.iou_exact);
        s += &row("objects the lift touches", &self.iou_objects);
        s
    }
}

pub fn lift_oracle(ds: &Dataset, cfg: &ModelConfig, max_samples: usize) -> Result<OracleReport> {
    let lift = cfg.lift();
    let grid = ds.meta.grid;
    let (iw, ih) = (ds.meta.image_width as usize, ds.meta.image_height as usize);
    if (iw, ih) != (cfg.image_w, cfg.image_h) {
        return Err(Error::param(
            "lift oracle",
            format!(
                "the data set's images are {iw}x{ih}, config {:?} takes {}x{}",
                cfg.name, cfg.image_w, cfg.image_h
            ),
        ));
    }
    let cells = grid.rows * grid.cols;
    let mats = crate::geometry::rig_matrices(&ds.rig);
    let (fh, fw) = (lift.feat_h(), lift.feat_w());
    let mut inter = [[0u64; CLASSES]; 3];
    let mut union = [[0u64; CLASSES]; 3];
    let mut n = 0;
    let cell_of = |p: [f32; 2]| -> Option<usize> {
        let [c, r] = grid.to_cell(p);
        (c >= 0.0 && r >= 0.0 && (c as usize) < grid.cols && (r as usize) < grid.rows)
            .then(|| r as usize * grid.cols + c as usize)
    };
    'outer: for si in 0..ds.num_sequences() {
        let seq = ds.sequence(si)?;
        for &t0 in &seq.meta.samples {
            if n >= max_samples {
                break 'outer;
            }
            let labels = seq.labels(t0)?;
            let bits = &labels.bits[..cells];
            let cur = seq.meta.frames[t0].ego.pose().inverse();
            // [oracle][class][cell]
            let mut pred = vec![vec![vec![false; cells]; CLASSES]; 2];
            for f in t0 + 1 - PAST_FRAMES..=t0 {
                let to_t0 = cur.compose(&seq.meta.frames[f].ego.pose());
                for cam in 0..CAMERAS {
                    let depth = seq.depth(f, cam)?;
                    let m = &mats[cam * 16..cam * 16 + 16];
                    for i in 0..fh {
                        for j in 0..fw {
                            let (u, v) = lift.pixel_uv(i, j);
                            let (x, y) = ((u as usize).min(iw - 1), (v as usize).min(ih - 1));
                            let d = depth[y * iw + x];
                            if d <= 0.0 {
                                continue;
                            }
                            let p = crate::geometry::point_ego(m, u, v, d);
                            let Some(cell) = cell_of(to_t0.apply([p.x, p.y])) else {
                                continue;
                            };
                            let class = bits[cell];
                            if class == 0 {
                                continue;
                            }
                            let mut mark = |o: usize, cell: usize| {
                                for (c, row) in pred[o].iter_mut().enumerate() {
                                    if class & (1 << c) != 0 {
                                        row[cell] = true;
                                    }
                                }
                            };
                            mark(1, cell);
                            let k = ((d - lift.depth_start) / lift.depth_step).round();
                            if k < 0.0 || k as usize >= lift.bins {
                                continue;
                            }
                            let q = crate::geometry::point_ego(m, u, v, lift.depth(k as usize));
                            let Some(pillar) = lift.pillar_of(q) else {
                                continue;
                            };
                            let (pr, pc) = (pillar / lift.grid.cols, pillar % lift.grid.cols);
                            let centre = lift.grid.to_ego([pc as f32 + 0.5, pr as f32 + 0.5]);
                            // The pillar's square, warped into t0, on the output cells.
                            let h = lift.grid.cell * 0.5;
                            let steps = (lift.grid.cell / grid.cell).round().max(1.0) as usize;
                            for a in 0..steps {
                                for b in 0..steps {
                                    let off = |t: usize| {
                                        -h + (t as f32 + 0.5) * lift.grid.cell / steps as f32
                                    };
                                    let pt = [centre[0] + off(a), centre[1] + off(b)];
                                    if let Some(c2) = cell_of(to_t0.apply(pt)) {
                                        mark(0, c2);
                                    }
                                }
                            }
                        }
                    }
                }
            }
            let objects: Vec<Vec<bool>> = (0..CLASSES)
                .map(|c| touched_components(bits, c, &pred[0][c], grid.rows, grid.cols))
                .collect();
            pred.push(objects);
            for o in 0..3 {
                for c in 0..CLASSES {
                    for (i, b) in bits.iter().enumerate() {
                        let gt = b & (1 << c) != 0;
                        let p = pred[o][c][i];
                        inter[o][c] += (p && gt) as u64;
                        union[o][c] += (p || gt) as u64;
                    }
                }
            }
            n += 1;
        }
    }
    let iou = |o: usize| -> Vec<(String, f64)> {
        (0..CLASSES)
            .map(|c| {
                (
                    CLASS_NAMES[c].to_string(),
                    inter[o][c] as f64 / union[o][c].max(1) as f64,
                )
            })
            .collect()
    };
    Ok(OracleReport {
        config: cfg.name.clone(),
        samples: n,
        iou_lift: iou(0),
        iou_exact: iou(1),
        iou_objects: iou(2),
    })
}

/// The cells of every 4-connected component of class `c` in `bits` that holds a `hit` cell.
fn touched_components(bits: &[u8], c: usize, hit: &[bool], rows: usize, cols: usize) -> Vec<bool> {
    let on = |i: usize| bits[i] & (1 << c) != 0;
    let mut out = vec![false; rows * cols];
    let mut seen = vec![false; rows * cols];
    let mut stack = Vec::new();
    let mut comp = Vec::new();
    for start in 0..rows * cols {
        if seen[start] || !on(start) {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        comp.clear();
        let mut touched = false;
        while let Some(i) = stack.pop() {
            comp.push(i);
            touched |= hit[i];
            let (r, q) = (i / cols, i % cols);
            let mut push = |j: usize| {
                if !seen[j] && on(j) {
                    seen[j] = true;
                    stack.push(j);
                }
            };
            if r > 0 {
                push(i - cols);
            }
            if r + 1 < rows {
                push(i + cols);
            }
            if q > 0 {
                push(i - 1);
            }
            if q + 1 < cols {
                push(i + 1);
            }
        }
        if touched {
            for &i in &comp {
                out[i] = true;
            }
        }
    }
    out
}
