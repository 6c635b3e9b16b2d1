//! `ivmp bench frame`: per-frame latency of the student and teacher, streaming and full
//! recompute, at the small and paper configs (seeded random weights: the timing does not
//! depend on their values), with the five slowest nodes of a profiled frame; `--profile` adds
//! the per-node and host-phase profile of `Engine::step` (`eval::latency`).

use serde::Serialize;

use crate::error::Result;
use crate::geometry::Se2;
use crate::geometry::rig::Rig;
use crate::gpu::Gpu;
use crate::gpu::graph::NodeTiming;
use crate::model::arch::Variant;
use crate::model::config::{CAMERAS, ModelConfig, PAST_FRAMES};
use crate::model::net::{FrameInput, Mode, Net, NetOptions};
use crate::model::weights::Weights;
use crate::util::{Rng, median};

#[derive(Clone, Debug, Serialize)]
pub struct FrameRow {
    pub config: String,
    pub variant: String,
    pub mode: String,
    pub median_ms: f64,
    pub gflop: f64,
    pub gflops: f64,
    pub nodes: usize,
    pub slowest: Vec<NodeTiming>,
}

#[derive(Clone, Debug, Serialize)]
pub struct FrameReport {
    pub adapter: String,
    pub samples: usize,
    pub rows: Vec<FrameRow>,
    /// `--profile`: `Engine::step` of S and T per config, per node and host phase.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub profiles: Vec<crate::eval::latency::EngineReport>,
}

pub fn run(
    gpu: &Gpu,
    configs: &[ModelConfig],
    samples: usize,
    mut progress: impl FnMut(&str),
) -> Result<FrameReport> {
    let mut rows = Vec::new();
    let mut rng = Rng::new(3);
    for cfg in configs {
        let rig = Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
        let n = cfg.image_w * cfg.image_h;
        let imgs: Vec<Vec<u8>> = (0..CAMERAS)
            .map(|_| (0..n * 3).map(|_| rng.int(0, 255) as u8).collect())
            .collect();
        let flow = rng.vec(CAMERAS * n * 2, -2.0, 2.0);
        for variant in [Variant::Student, Variant::Teacher] {
            let w = Weights::random(cfg, variant, 1);
            for mode in [Mode::Streaming, Mode::Full] {
                progress(&format!("{} {} {:?}", cfg.name, variant.name(), mode));
                let frames = if mode == Mode::Full { PAST_FRAMES } else { 1 };
                let input: Vec<FrameInput> = (0..frames)
                    .map(|k| FrameInput {
                        images: std::array::from_fn(|c| imgs[c].as_slice()),
                        width: cfg.image_w,
                        height: cfg.image_h,
                        pose: Se2 {
                            x: k as f32,
                            y: 0.0,
                            yaw: 0.0,
                        },
                        flow: variant.has_flow().then_some(flow.as_slice()),
                    })
                    .collect();
                let mut net = Net::build(gpu, &w, &rig, &NetOptions::native(&w, mode))?;
                net.run(&input, [0.0; 6])?;
                let mut ms = Vec::new();
                for _ in 0..samples {
                    let t0 = std::time::Instant::now();
                    net.run(&input, [0.0; 6])?;
                    ms.push(t0.elapsed().as_secs_f64() * 1e3);
                }
                let opts = NetOptions::native(&w, mode).profile(true);
                let mut prof = Net::build(gpu, &w, &rig, &opts)?;
                prof.run(&input, [0.0; 6])?;
                prof.run(&input, [0.0; 6])?;
                let mut t = prof.graph.timings().to_vec();
                t.sort_by(|a, b| b.ms.total_cmp(&a.ms));
                t.truncate(5);
                let med = median(&ms);
                rows.push(FrameRow {
                    config: cfg.name.clone(),
                    variant: variant.name().into(),
                    mode: format!("{mode:?}").to_lowercase(),
                    median_ms: med,
                    gflop: net.nodes.flops as f64 / 1e9,
                    gflops: net.nodes.flops as f64 / med / 1e6,
                    nodes: net.graph.node_names().count(),
                    slowest: t,
                });
            }
        }
    }
    Ok(FrameReport {
        adapter: gpu.info.name.clone(),
        samples,
        rows,
        profiles: Vec::new(),
    })
}

pub fn table(r: &FrameReport) -> String {
    let mut s = format!("adapter: {} (median of {} frames)\n", r.adapter, r.samples);
    s += &format!(
        "{:<6} {:<8} {:<10} {:>10} {:>7} {:>8} {:>6}  slowest nodes (ms)\n",
        "config", "variant", "mode", "ms/frame", "GFLOP", "GFLOP/s", "nodes"
    );
    for row in &r.rows {
        let slow: Vec<String> = row
            .slowest
            .iter()
            .map(|t| format!("{} {:.2}", t.name, t.ms))
            .collect();
        s += &format!(
            "{:<6} {:<8} {:<10} {:>10.2} {:>7.3} {:>8.2} {:>6}  {}\n",
            row.config,
            row.variant,
            row.mode,
            row.median_ms,
            row.gflop,
            row.gflops,
            row.nodes,
            slow.join(", ")
        );
    }
    for p in &r.profiles {
        s += &format!(
            "\nprofile, `Engine::step` streaming:\n{}",
            crate::eval::latency::table(p)
        );
    }
    s
}
