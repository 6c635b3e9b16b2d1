//! `ivmp bench splat`: the lift + splat at the small and paper configs: points, non-empty
//! pillars, median ms of the gather and scatter paths, the CPU reference in the same run, and
//! the gather's effective bandwidth.

use serde::Serialize;

use crate::error::Result;
use crate::geometry::frustum::PillarIndex;
use crate::geometry::rig::Rig;
use crate::gpu::{BuildOptions, DType, Gpu, GraphBuilder};
use crate::model::config::{CAMERAS, ModelConfig};
use crate::ops::View;
use crate::ops::splat::{self, FeatLayout, SplatMode, SplatPath};
use crate::util::{Rng, median};

#[derive(Clone, Debug, Serialize)]
pub struct SplatRow {
    pub config: String,
    pub points: usize,
    pub points_kept: usize,
    pub pillars: usize,
    pub gather_ms: f64,
    pub scatter_ms: f64,
    pub scatter_mode: String,
    pub cpu_ms: f64,
    pub gbps: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct SplatReport {
    pub adapter: String,
    pub samples: usize,
    pub configs: Vec<SplatRow>,
}

pub fn run(gpu: &Gpu, samples: usize) -> Result<SplatReport> {
    let samples = samples.max(5);
    let mut rows = Vec::new();
    let mut rng = Rng::new(7);
    for cfg in [ModelConfig::small(), ModelConfig::paper()] {
        let lift = cfg.lift();
        let rig = Rig::nuscenes_like(lift.image_w as u32, lift.image_h as u32);
        let index = PillarIndex::cached(&rig, &lift)?;
        let (d, c) = (lift.bins, cfg.channels);
        let cs = d + c;
        let n_pix = CAMERAS * lift.feat_h() * lift.feat_w();
        let feat_data = rng.vec(n_pix * cs, 0.0, 1.0 / d as f32);
        let scatter_mode = match SplatPath::select(true, gpu.has_f32_atomics()) {
            SplatPath::ScatterF32 => SplatMode::ScatterF32,
            _ => SplatMode::ScatterFixed {
                max_per_pillar: 2 * index.max_per_pillar,
            },
        };
        let mut times = Vec::new();
        for mode in [SplatMode::Gather(&index), scatter_mode] {
            let mut g = GraphBuilder::for_gpu(gpu);
            let feat = g.input(
                "feat",
                &[CAMERAS, lift.feat_h(), lift.feat_w(), cs],
                DType::F32,
            )?;
            let out = g.transient("bev", &[1, lift.grid.rows, lift.grid.cols, c])?;
            g.output(out);
            let ov = View::of(&g, out)?;
            let layout = FeatLayout {
                t: feat,
                cs,
                depth_off: 0,
                ctx_off: d,
                c,
            };
            let h = splat::add(&mut g, "splat", &lift, CAMERAS, mode, layout, ov)?;
            let mut graph = g.build(gpu, BuildOptions::default())?;
            graph.write(feat, &feat_data)?;
            if let Some(r) = h.rig {
                graph.write(r, &crate::geometry::rig_matrices(&rig))?;
            }
            times.push(median(&crate::bench::time_graph(&mut graph, 4, samples)?));
        }
        let layout = FeatLayout {
            t: crate::gpu::TensorId(0),
            cs,
            depth_off: 0,
            ctx_off: d,
            c,
        };
        let mut cpu = Vec::new();
        for _ in 0..samples.min(7) {
            let t0 = std::time::Instant::now();
            std::hint::black_box(splat::cpu_gather(&feat_data, layout, &index));
            cpu.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let kept = index.points_kept();
        let bytes = 4.0 * (kept * (1 + 2 * c) + index.pillars * (c + 1)) as f64;
        rows.push(SplatRow {
            config: cfg.name.clone(),
            points: index.points_total,
            points_kept: kept,
            pillars: index.non_empty(),
            gather_ms: times[0],
            scatter_ms: times[1],
            scatter_mode: format!("{:?}", scatter_mode.path()),
            cpu_ms: median(&cpu),
            gbps: bytes / times[0] / 1e6,
        });
    }
    Ok(SplatReport {
        adapter: gpu.info.name.clone(),
        samples,
        configs: rows,
    })
}

pub fn table(r: &SplatReport) -> String {
    let mut s = format!("adapter: {}\n", r.adapter);
    s += &format!(
        "{:<7} {:>8} {:>8} {:>8} {:>10} {:>11} {:>13} {:>8} {:>7}\n",
        "config",
        "points",
        "kept",
        "pillars",
        "gather ms",
        "scatter ms",
        "scatter path",
        "cpu ms",
        "GB/s"
    );
    for c in &r.configs {
        s += &format!(
            "{:<7} {:>8} {:>8} {:>8} {:>10.3} {:>11.3} {:>13} {:>8.3} {:>7.2}\n",
            c.config,
            c.points,
            c.points_kept,
            c.pillars,
            c.gather_ms,
            c.scatter_ms,
            c.scatter_mode,
            c.cpu_ms,
            c.gbps
        );
    }
    s
}
