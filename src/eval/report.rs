//! `ivmp report`: runs the open-loop evaluation and the closed-loop benchmark for the given
//! weights and writes a markdown report (tables shaped like the paper's Tables I and II) and a
//! plot of L2 against the horizon.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::eval::drive::{self, DriveReport, Driver, Policy};
use crate::eval::open_loop::{self, EvalReport};
use crate::gpu::Gpu;
use crate::model::config::ModelConfig;
use crate::model::weights::Weights;

pub struct ReportOptions<'a> {
    pub data: &'a Path,
    pub weights: Vec<&'a Path>,
    pub samples: usize,
    pub episodes: usize,
    pub seed: u64,
}

/// L2 (mean up to the step) against the horizon, one line per variant.
fn l2_plot(rs: &[EvalReport]) -> RgbImage {
    let (w, h, m) = (480u32, 320u32, 40u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let ymax = rs.iter().flat_map(|r| r.l2_upto).fold(1.0f64, f64::max);
    let colors = [
        [200, 30, 30],
        [30, 90, 200],
        [30, 160, 60],
        [150, 60, 170],
        [230, 140, 20],
    ];
    for x in m..w - m {
        img.put_pixel(x, h - m, Rgb([0, 0, 0]));
    }
    for y in m..h - m {
        img.put_pixel(m, y, Rgb([0, 0, 0]));
    }
    for (i, r) in rs.iter().enumerate() {
        let pts: Vec<(f64, f64)> = (0..5)
            .map(|s| {
                let x = m as f64 + (s as f64 + 1.0) / 5.0 * (w - 2 * m) as f64;
                let y = (h - m) as f64 - r.l2_upto[s] / ymax * (h - 2 * m) as f64;
                (x, y)
            })
            .collect();
        for win in pts.windows(2) {
            for k in 0..=100 {
                let f = k as f64 / 100.0;
                let (x, y) = (
                    win[0].0 + (win[1].0 - win[0].0) * f,
                    win[0].1 + (win[1].1 - win[0].1) * f,
                );
                if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                    img.put_pixel(x as u32, y as u32, Rgb(colors[i % colors.len()]));
                }
            }
        }
    }
    img
}

pub fn run(gpu: &Gpu, opts: &ReportOptions, out: &Path) -> Result<String> {
    std::fs::create_dir_all(out).map_err(|e| Error::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    let ds = Dataset::open(opts.data)?;
    let mut evals = Vec::new();
    let mut drives: Vec<DriveReport> = Vec::new();
    for p in &opts.weights {
        let w = Weights::load(p)?;
        evals.push(open_loop::evaluate(
            gpu,
            &w,
            &ds,
            opts.samples,
            &p.display().to_string(),
        )?);
        for towns in ["seen", "unseen"] {
            let cfg = w.config.clone();
            let mut d = Driver::new(
                Policy::Net(Box::new(Driver::engine(w.clone())?)),
                &cfg,
                opts.seed,
            )?;
            drives.push(drive::run(
                &mut d,
                w.variant.name(),
                towns,
                opts.episodes / 2,
                opts.seed,
                (0, 1),
            )?);
        }
    }
    for towns in ["seen", "unseen"] {
        let mut d = Driver::new(Policy::ConstantVelocity, &ModelConfig::small(), opts.seed)?;
        drives.push(drive::run(
            &mut d,
            "constant-velocity",
            towns,
            opts.episodes / 2,
            opts.seed,
            (0, 1),
        )?);
    }
    let plot = out.join("l2_horizon.png");
    l2_plot(&evals).save(&plot).map_err(|e| Error::File {
        path: plot.clone(),
        reason: e.to_string(),
    })?;
    let mut md = format!(
        "# ivmp report\n\nAdapter: {}. Data: {} ({} samples evaluated per variant). Closed loop: {} episodes per variant, half in unseen towns, seeds from {}.\n\n## Open loop\n\n```\n{}```\n\n![L2 against horizon](l2_horizon.png)\n\n## Closed loop\n\n| variant | towns | episodes | success rate | right-lane rate | failures |\n|---|---|---|---|---|---|\n",
        gpu.info.name,
        opts.data.display(),
        opts.samples,
        opts.episodes,
        opts.seed,
        open_loop::table(&evals, &gpu.info.name)
    );
    for d in &drives {
        md += &format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:?} |\n",
            d.variant, d.towns, d.episodes, d.success_rate, d.right_lane_rate, d.failures
        );
    }
    let p = out.join("report.md");
    std::fs::write(&p, &md).map_err(|e| Error::Io { path: p, source: e })?;
    Ok(md)
}
