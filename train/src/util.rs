//! Small helpers of the trainer: the seeded sample order (shuffled epochs) and the loss-curve
//! PNG drawn from the CSV log (total loss per step and its 50-step running mean).

use std::path::Path;

use anyhow::{Context, Result};
use burn::tensor::Tensor;
use ivmp::util::Rng;

/// `steps` item indices: a fresh seeded permutation of `0..n` per epoch.
pub fn order(n: usize, seed: u64, steps: usize) -> Vec<usize> {
    let mut rng = Rng::new(seed ^ 0x5eed_0da7a);
    let mut out = Vec::with_capacity(steps + n);
    while out.len() < steps {
        let mut p: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = rng.int(0, i);
            p.swap(i, j);
        }
        out.extend(p);
    }
    out.truncate(steps);
    out
}

/// Draws column `total` of the CSV log: grey per step, black running mean; log-free y axis
/// from 0 to the 99th percentile.
pub fn loss_png(csv: &Path, png: &Path) -> Result<()> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let ys: Vec<f32> = text
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(2)?.parse().ok())
        .collect();
    let (w, h) = (800u32, 400u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    if ys.len() >= 2 {
        let mut sorted = ys.clone();
        sorted.sort_by(f32::total_cmp);
        let top = sorted[(sorted.len() * 99 / 100).min(sorted.len() - 1)].max(1e-6);
        let px = |i: usize, y: f32| {
            let x = (i as f32 / (ys.len() - 1) as f32 * (w - 1) as f32) as u32;
            let yy = ((1.0 - (y / top).clamp(0.0, 1.0)) * (h - 1) as f32) as u32;
            (x.min(w - 1), yy.min(h - 1))
        };
        for (i, y) in ys.iter().enumerate() {
            let (x, yy) = px(i, *y);
            img.put_pixel(x, yy, image::Rgb([170, 170, 170]));
        }
        let win = 50usize;
        let mut acc = 0f32;
        let mut prev: Option<(u32, u32)> = None;
        for i in 0..ys.len() {
            acc += ys[i];
            if i >= win {
                acc -= ys[i - win];
            }
            let m = acc / (i + 1).min(win) as f32;
            let (x, yy) = px(i, m);
            // A connected line: fill the segment from the previous point.
            let (x0, y0) = prev.unwrap_or((x, yy));
            let n = x.abs_diff(x0).max(yy.abs_diff(y0)).max(1);
            for k in 0..=n {
                let f = k as f32 / n as f32;
                let xi = (x0 as f32 + f * (x as f32 - x0 as f32)).round() as u32;
                let yi = (y0 as f32 + f * (yy as f32 - y0 as f32)).round() as u32;
                for d in 0..2 {
                    img.put_pixel(xi.min(w - 1), (yi + d).min(h - 1), image::Rgb([0, 0, 0]));
                }
            }
            prev = Some((x, yy));
        }
    }
    let tmp = png.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, png).with_context(|| format!("writing {}", png.display()))?;
    Ok(())
}

/// Wall time per phase of training steps (forward parts, losses, backward, update), summed
/// over calls, for the profile example: [`phase`] adds, [`take_phases`] reads and resets.
static PHASES: std::sync::Mutex<Vec<(&'static str, f64)>> = std::sync::Mutex::new(Vec::new());

/// Runs `f` and adds its wall time to phase `name`. burn's Flex backend computes eagerly, so a
/// forward part's time is its own (a backward pass is one phase).
pub fn phase<T>(name: &'static str, f: impl FnOnce() -> T) -> T {
    let t = std::time::Instant::now();
    let r = f();
    let dt = t.elapsed().as_secs_f64();
    if let Ok(mut p) = PHASES.lock() {
        match p.iter_mut().find(|(n, _)| *n == name) {
            Some((_, s)) => *s += dt,
            None => p.push((name, dt)),
        }
    }
    r
}

/// The phase times summed since the last call, in first-seen order; resets them.
pub fn take_phases() -> Vec<(&'static str, f64)> {
    PHASES
        .lock()
        .map(|mut p| std::mem::take(&mut *p))
        .unwrap_or_default()
}

/// A tensor's values on the host as f32, in its row-major order.
pub fn host<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .expect("f32 tensor data")
        .to_vec()
}
