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
    /// With `profile`: per node and per host phase, medians over the timed frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile: Option<FrameProfile>,
}

/// One node's GPU time (median over the timed frames).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeStat {
    pub name: String,
    pub kernel: String,
    pub median_ms: f64,
}

/// Where one streaming frame's time goes: GPU timestamps per node and the host phases of
/// `Engine::step`, each a median over the timed frames.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FrameProfile {
    /// Every node, slowest first.
    pub nodes: Vec<NodeStat>,
    /// Per kernel: the sum of its nodes' medians, slowest first.
    pub kernels: Vec<(String, f64)>,
    /// Sum of the node medians.
    pub gpu_nodes_ms: f64,
    /// Median of each host phase (`StepPhases`).
    pub phases: Vec<(String, f64)>,
}

/// What a profile keeps of one timed step.
#[derive(Clone)]
struct StepSample {
    timings: Vec<crate::gpu::graph::NodeTiming>,
    phases: crate::engine::StepPhases,
    wall_ms: f64,
}

impl FrameProfile {
    fn from_steps(steps: &[StepSample]) -> FrameProfile {
        let mut nodes: Vec<NodeStat> = Vec::new();
        if let Some(first) = steps.first() {
            for (i, t) in first.timings.iter().enumerate() {
                let v: Vec<f64> = steps
                    .iter()
                    .filter_map(|s| s.timings.get(i).map(|x| x.ms))
                    .collect();
                nodes.push(NodeStat {
                    name: t.name.clone(),
                    kernel: t.kernel.clone(),
                    median_ms: median(&v),
                });
            }
        }
        let mut kernels: Vec<(String, f64)> = Vec::new();
        for n in &nodes {
            match kernels.iter_mut().find(|k| k.0 == n.kernel) {
                Some(k) => k.1 += n.median_ms,
                None => kernels.push((n.kernel.clone(), n.median_ms)),
            }
        }
        kernels.sort_by(|a, b| b.1.total_cmp(&a.1));
        let gpu_nodes_ms = nodes.iter().map(|n| n.median_ms).sum();
        nodes.sort_by(|a, b| b.median_ms.total_cmp(&a.median_ms));
        type Get = fn(&StepSample) -> f64;
        let phases: [(&str, Get); 7] = [
            ("validate", |s| s.phases.validate_ms),
            ("upload", |s| s.phases.upload_ms),
            ("encode+submit", |s| s.phases.encode_ms),
            ("gpu (submit to idle)", |s| s.phases.gpu_ms),
            ("readback", |s| s.phases.readback_ms),
            ("plan decode + output", |s| s.phases.output_ms),
            ("step total", |s| s.wall_ms),
        ];
        let phases = phases
            .iter()
            .map(|(name, get)| {
                let v: Vec<f64> = steps.iter().map(get).collect();
                (name.to_string(), median(&v))
            })
            .collect();
        FrameProfile {
            nodes,
            kernels,
            gpu_nodes_ms,
            phases,
        }
    }

    /// Host phases, the `top` slowest nodes and the per-kernel totals as text.
    pub fn table(&self, top: usize) -> String {
        let mut s = String::from("  host phases (ms): ");
        s += &self
            .phases
            .iter()
            .map(|(n, v)| format!("{n} {v:.2}"))
            .collect::<Vec<_>>()
            .join(", ");
        s += &format!(
            "\n  GPU nodes: {} nodes, {:.2} ms in all; slowest:\n",
            self.nodes.len(),
            self.gpu_nodes_ms
        );
        for n in self.nodes.iter().take(top) {
            s += &format!("    {:<28} {:<18} {:>8.3}\n", n.name, n.kernel, n.median_ms);
        }
        s += "  per kernel (ms): ";
        s += &self
            .kernels
            .iter()
            .map(|(k, v)| format!("{k} {v:.2}"))
            .collect::<Vec<_>>()
            .join(", ");
        s += "\n";
        s
    }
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
    profile: bool,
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
            let engine = Driver::engine_on(w, gpu.clone(), profile)?;
            Driver::new(Policy::Net(Box::new(engine)), &cfg, seed)
        })
        .collect::<Result<Vec<_>>>()?;
    let adapter = match &drivers[0].policy {
        Policy::Net(e) => e.gpu().info.name.clone(),
        _ => unreachable!("bench engine builds network policies only"),
    };
    let mut ms = vec![Vec::with_capacity(frames); drivers.len()];
    // Profiled steps keep their timings only (a step's maps are megabytes).
    let mut outs: Vec<Vec<StepSample>> = vec![Vec::new(); drivers.len()];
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
                    if profile {
                        outs[i].push(StepSample {
                            timings: out.timings,
                            phases: out.phases,
                            wall_ms: out.wall_ms,
                        });
                    }
                }
            }
            done += 1;
            progress(done);
        }
    }
    let rows = names
        .into_iter()
        .zip(hashes)
        .zip(ms.iter().zip(&outs))
        .map(|((variant, weights_hash), (v, o))| EngineRow {
            variant,
            weights_hash,
            median_ms: median(v),
            p90_ms: percentile(v, 0.9),
            profile: profile.then(|| FrameProfile::from_steps(o)),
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
    for row in &r.rows {
        if let Some(p) = &row.profile {
            s += &format!(
                "\n{} ({} config), profiled (one compute pass per node):\n{}",
                row.variant,
                r.config,
                p.table(10)
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::StepPhases;
    use crate::gpu::graph::NodeTiming;

    fn sample(ms: [f64; 3], upload: f64, wall: f64) -> StepSample {
        let node = |name: &str, kernel: &str, ms: f64| NodeTiming {
            name: name.into(),
            kernel: kernel.into(),
            ms,
        };
        StepSample {
            timings: vec![
                node("a.dw", "Conv2dDepthwise", ms[0]),
                node("b.conv", "Conv2d", ms[1]),
                node("c.dw", "Conv2dDepthwise", ms[2]),
            ],
            phases: StepPhases {
                upload_ms: upload,
                ..Default::default()
            },
            wall_ms: wall,
        }
    }

    #[test]
    fn profile_takes_medians_per_node_and_sums_per_kernel() {
        let steps = [
            sample([1.0, 5.0, 2.0], 0.5, 10.0),
            sample([3.0, 4.0, 2.0], 0.7, 12.0),
            sample([2.0, 9.0, 4.0], 0.1, 30.0),
        ];
        let p = FrameProfile::from_steps(&steps);
        let names: Vec<(&str, f64)> = p
            .nodes
            .iter()
            .map(|n| (n.name.as_str(), n.median_ms))
            .collect();
        assert_eq!(names, [("b.conv", 5.0), ("a.dw", 2.0), ("c.dw", 2.0)]);
        assert_eq!(
            p.kernels,
            [
                ("Conv2d".to_string(), 5.0),
                ("Conv2dDepthwise".to_string(), 4.0)
            ]
        );
        assert_eq!(p.gpu_nodes_ms, 9.0);
        let phase = |n: &str| p.phases.iter().find(|x| x.0 == n).map(|x| x.1);
        assert_eq!(phase("upload"), Some(0.5));
        assert_eq!(phase("step total"), Some(12.0));
        assert!(p.table(2).contains("b.conv"));
    }
}
