//! The image-free baseline: each BEV cell's class frequency over a training split, per step
//! and class `[11][rows * cols][4]`, thresholded per class at the threshold that maximises its
//! IoU on that same training split (chosen there, never on the split it is scored on). What a
//! map can get right without any camera: the road layout the ego usually sits in.

use serde::Serialize;

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::eval::metrics::IouAcc;
use crate::geometry::BevGrid;
use crate::model::config::{CLASS_NAMES, CLASSES, FUTURE_MAPS};

/// Thresholds tried when fitting (the frequency is a share of training samples).
const THRESHOLDS: [f32; 19] = [
    0.02, 0.05, 0.08, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.8,
    0.9, 0.95,
];

/// (class name, value) per class.
type PerClass = Vec<(String, f64)>;

#[derive(Clone, Debug, Serialize)]
pub struct Prior {
    pub grid: BevGrid,
    /// Training samples counted.
    pub samples: usize,
    /// `[11][cells][4]` share of training samples with the class in the cell.
    pub freq: Vec<f32>,
    /// Per class, the threshold with the best training IoU over all eleven steps.
    pub threshold: [f32; CLASSES],
}

fn each_labels(ds: &Dataset, max: usize, mut f: impl FnMut(&[u8]) -> Result<()>) -> Result<usize> {
    let mut n = 0;
    for si in 0..ds.num_sequences() {
        let seq = ds.sequence(si)?;
        for &t0 in &seq.meta.samples {
            if n >= max {
                return Ok(n);
            }
            f(&seq.labels(t0)?.bits)?;
            n += 1;
        }
    }
    Ok(n)
}

impl Prior {
    /// Counts the class frequencies of up to `max_samples` samples of `train` and fits the
    /// thresholds on them.
    pub fn fit(train: &Dataset, max_samples: usize) -> Result<Prior> {
        let grid = train.meta.grid;
        let cells = grid.rows * grid.cols;
        let mut count = vec![0u32; FUTURE_MAPS * cells * CLASSES];
        let n = each_labels(train, max_samples, |bits| {
            if bits.len() != FUTURE_MAPS * cells {
                return Err(Error::param(
                    "labels",
                    format!("{} cells, the grid has {}", bits.len(), FUTURE_MAPS * cells),
                ));
            }
            for (i, b) in bits.iter().enumerate() {
                for c in 0..CLASSES {
                    count[i * CLASSES + c] += ((b >> c) & 1) as u32;
                }
            }
            Ok(())
        })?;
        if n == 0 {
            return Err(Error::param("prior", "the training split has no samples"));
        }
        let freq: Vec<f32> = count.iter().map(|&k| k as f32 / n as f32).collect();
        // IoU of each threshold on the training labels, all steps pooled.
        let mut inter = vec![[0u64; CLASSES]; THRESHOLDS.len()];
        let mut union = vec![[0u64; CLASSES]; THRESHOLDS.len()];
        each_labels(train, max_samples, |bits| {
            for (i, b) in bits.iter().enumerate() {
                for c in 0..CLASSES {
                    let gt = (b >> c) & 1 != 0;
                    let f = freq[i * CLASSES + c];
                    for (k, &th) in THRESHOLDS.iter().enumerate() {
                        let pred = f >= th;
                        inter[k][c] += (pred && gt) as u64;
                        union[k][c] += (pred || gt) as u64;
                    }
                }
            }
            Ok(())
        })?;
        let threshold = std::array::from_fn(|c| {
            let iou = |k: usize| inter[k][c] as f64 / union[k][c].max(1) as f64;
            let best = (0..THRESHOLDS.len())
                .max_by(|&a, &b| iou(a).total_cmp(&iou(b)).then(b.cmp(&a)))
                .unwrap_or(0);
            THRESHOLDS[best]
        });
        Ok(Prior {
            grid,
            samples: n,
            freq,
            threshold,
        })
    }

    /// The prior as the network's map layout `[11, rows, cols, 8]` (class c's probability at
    /// channel 2c): 1 where the frequency reaches `threshold[c]`, else 0.
    pub fn maps(&self, threshold: [f32; CLASSES]) -> Vec<f32> {
        let cells = self.grid.rows * self.grid.cols;
        let mut m = vec![0f32; FUTURE_MAPS * cells * 2 * CLASSES];
        for i in 0..FUTURE_MAPS * cells {
            for c in 0..CLASSES {
                let on = self.freq[i * CLASSES + c] >= threshold[c];
                m[i * 2 * CLASSES + 2 * c] = on as u8 as f32;
                m[i * 2 * CLASSES + 2 * c + 1] = 1.0 - on as u8 as f32;
            }
        }
        m
    }

    /// IoU per class at t0 and over all steps on up to `max_samples` samples of `ds`, at the
    /// fitted thresholds and at 0.5 (the networks' threshold).
    pub fn score(&self, ds: &Dataset, max_samples: usize) -> Result<PriorReport> {
        if ds.meta.grid != self.grid {
            return Err(Error::param(
                "prior",
                format!(
                    "the prior's grid {:?} differs from the data set's {:?}",
                    self.grid, ds.meta.grid
                ),
            ));
        }
        let cells = self.grid.rows * self.grid.cols;
        let (fit, half) = (self.maps(self.threshold), self.maps([0.5; CLASSES]));
        let (mut a, mut b) = (IouAcc::new(), IouAcc::new());
        let n = each_labels(ds, max_samples, |bits| {
            a.add(&fit, bits, cells);
            b.add(&half, bits, cells);
            Ok(())
        })?;
        let row = |acc: &IouAcc| -> (PerClass, PerClass) {
            let t0 = (0..CLASSES)
                .map(|c| (CLASS_NAMES[c].to_string(), acc.iou(0, c)))
                .collect();
            let all = (0..CLASSES)
                .map(|c| (CLASS_NAMES[c].to_string(), acc.iou_all(c)))
                .collect();
            (t0, all)
        };
        let ((iou_t0, iou_all_steps), (iou_t0_at_half, _)) = (row(&a), row(&b));
        Ok(PriorReport {
            train_samples: self.samples,
            samples: n,
            threshold: self.threshold,
            iou_t0,
            iou_all_steps,
            iou_t0_at_half,
        })
    }
}

/// The prior's row of `ivmp eval`.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct PriorReport {
    pub train_samples: usize,
    pub samples: usize,
    /// Per class, fitted on the training split.
    pub threshold: [f32; CLASSES],
    /// IoU per class at t0 and over all eleven steps, at the fitted thresholds.
    pub iou_t0: Vec<(String, f64)>,
    pub iou_all_steps: Vec<(String, f64)>,
    /// IoU per class at t0 with every threshold at 0.5.
    pub iou_t0_at_half: Vec<(String, f64)>,
}

impl PriorReport {
    pub fn table_row(&self) -> String {
        let mut s = format!("{:<11} {:>7} ", "prior", self.samples);
        for (a, b) in self.iou_t0.iter().zip(&self.iou_all_steps) {
            s += &format!("{:>7.3} ({:>6.3}) ", a.1, b.1);
        }
        s += &format!(
            "\n  (image-free per-cell class frequency of {} training samples, thresholds {:?} fitted \
             there; at 0.5: {})\n",
            self.train_samples,
            self.threshold,
            self.iou_t0_at_half
                .iter()
                .map(|(_, v)| format!("{v:.3}"))
                .collect::<Vec<_>>()
                .join(" / ")
        );
        s
    }
}
