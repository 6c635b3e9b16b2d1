//! Deployed latency (`ivmp bench engine`, and the report's speed claim): the per-frame latency of several weights through
//! `Engine::step` (preprocess, network, the teacher's GPU optical flow, planner, one readback),
//! on the same rendered world frames, interleaved frame by frame in one process, so that the
//! ratio between variants holds under whatever load the machine has. Takes weights of one
//! config (six cameras of its image size); gives per-variant median and p90 step times.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::eval::drive::{self, Driver, Policy};
use crate::model::weights::Weights;
use crate::sim::{World, WorldParams};
use crate::util::{median, percentile};

/// Frames of each world before timing starts (the streaming ring fills, pipelines compile).
pub const WARMUP: usize = 5;
/// Frames driven in one world before the next world starts (the expert drives; no goal ends it).
const FRAMES_PER_WORLD: usize = 30;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EngineRow {
    pub variant: String,
    pub weights_hash: String,
    /// `Engine::step` wall time over the timed frames.
    pub median_ms: f64,
    pub p90_ms: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EngineReport {
    pub adapter: String,
    pub config: String,
    /// Timed frames per variant (after `WARMUP`).
    pub frames: usize,
    pub rows: Vec<EngineRow>,
}

impl EngineReport {
    pub fn row(&self, variant: &str) -> Option<&EngineRow> {
        self.rows.iter().find(|r| r.variant == variant)
    }
}

/// Steps every weights' engine on the same frames, round robin, until `frames` are timed each.
pub fn run(
    gpu: crate::gpu::GpuOptions,
    weights: Vec<Weights>,
    frames: usize,
    seed: u64,
    mut progress: impl FnMut(usize),
) -> Result<EngineReport> {
    if frames == 0 {
        return Err(Error::param(
            "frames",
            "bench engine needs at least one timed frame",
        ));
    }
    let Some(first) = weights.first() else {
        return Err(Error::param(
            "weights",
            "bench engine needs at least one weights file",
        ));
    };
    let cfg = first.config.clone();
    if let Some(w) = weights.iter().find(|w| w.config.name != cfg.name) {
        return Err(Error::param(
            "weights",
            format!(
                "every weights file must have the same config to share frames: {} is {:?}, {} is {:?}",
                first.variant.name(),
                cfg.name,
                w.variant.name(),
                w.config.name
            ),
        ));
    }
    let names: Vec<String> = weights.iter().map(|w| w.variant.name().into()).collect();
    let hashes: Vec<String> = weights
        .iter()
        .map(|w| format!("{:016x}", w.hash()))
        .collect();
    // One driver and one world per variant, all from the same seed, all driven by the expert:
    // every engine sees the same frames while each keeps its own history.
    let mut drivers = weights
        .into_iter()
        .map(|w| {
            let engine = Driver::engine_on(w, gpu.clone())?;
            Driver::new(Policy::Net(Box::new(engine)), &cfg, seed)
        })
        .collect::<Result<Vec<_>>>()?;
    let adapter = match &drivers[0].policy {
        Policy::Net(e) => e.gpu().info.name.clone(),
        _ => unreachable!("bench engine builds network policies only"),
    };
    let mut ms = vec![Vec::with_capacity(frames); drivers.len()];
    let mut done = 0usize;
    for k in 0u64.. {
        if ms[0].len() >= frames {
            break;
        }
        let params = || WorldParams::new(seed + k, drive::family("seen", k), 0.6);
        let mut worlds: Vec<World> = drivers.iter().map(|_| World::new(params())).collect();
        for (d, w) in drivers.iter_mut().zip(&mut worlds) {
            d.reset();
            w.step(1.0, None);
        }
        // Each world starts with a cleared history: only its streaming frames are timed.
        for j in 0..FRAMES_PER_WORLD {
            if ms[0].len() >= frames {
                break;
            }
            for (i, (d, w)) in drivers.iter_mut().zip(&mut worlds).enumerate() {
                let tick = d.tick(w, true)?;
                if let (true, Some(out)) = (j >= WARMUP, tick.out) {
                    ms[i].push(out.wall_ms);
                }
            }
            done += 1;
            progress(done);
        }
    }
    let rows = names
        .into_iter()
        .zip(hashes)
        .zip(&ms)
        .map(|((variant, weights_hash), v)| EngineRow {
            variant,
            weights_hash,
            median_ms: median(v),
            p90_ms: percentile(v, 0.9),
        })
        .collect();
    Ok(EngineReport {
        adapter,
        config: cfg.name.clone(),
        frames: ms[0].len(),
        rows,
    })
}

pub fn table(r: &EngineReport) -> String {
    let mut s = format!(
        "adapter: {} ({} config, {} timed frames per variant, interleaved)\n",
        r.adapter, r.config, r.frames
    );
    s += &format!(
        "{:<10} {:>10} {:>10}  weights\n",
        "variant", "median ms", "p90 ms"
    );
    for row in &r.rows {
        s += &format!(
            "{:<10} {:>10.1} {:>10.1}  {}\n",
            row.variant, row.median_ms, row.p90_ms, row.weights_hash
        );
    }
    s
}
