//! `ivmp bench planner`: for N in {1024, 4096, 16384} trajectories of ten steps, the median ms of
//! the GPU sampler, the GPU cost + argmin (map packing, cost, selection), one whole `plan()`
//! (submit, wait, readback), and the multi-threaded CPU reference of cost + argmin (and of the
//! sampler) on the same trajectories and maps, plus whether both argmins agree.

use serde::Serialize;

use crate::error::Result;
use crate::gpu::{BuildOptions, DType, Gpu, GraphBuilder};
use crate::plan::cost::{self, CostContext, CostTerms, CostWeights, HostMaps};
use crate::plan::route::{Route, RouteFrame};
use crate::plan::{
    CTX_LEN, CostEvaluator, Maps, Planner, PlannerConfig, STATE_FLOATS, State, sampler, select,
};
use crate::util::{Rng, median};

#[derive(Clone, Debug, Serialize)]
pub struct PlannerRow {
    pub n: usize,
    /// GPU sampler alone.
    pub sample_ms: f64,
    /// GPU cost + argmin: map packing + cost + top-k selection.
    pub gpu_ms: f64,
    /// Per-node GPU times of cost + argmin from timestamp queries (empty without them).
    pub gpu_nodes_ms: Vec<(String, f64)>,
    /// One `Planner::plan` with resident maps: sample + cost + argmin, submit, wait, readback.
    pub plan_ms: f64,
    /// CPU reference (std::thread::scope over `cpu_threads`): cost + argmin, and sampling.
    pub cpu_ms: f64,
    pub cpu_sample_ms: f64,
    pub argmin_agrees: bool,
    pub gpu_argmin: usize,
    pub cpu_argmin: usize,
    /// The adapter's FMA throughput and copy bandwidth measured right before this row: this
    /// machine's speed swings with other load, so read the times against them.
    pub fma_gflops: f64,
    pub copy_gbps: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct PlannerReport {
    pub adapter: String,
    pub device_type: String,
    pub lp_num_threads: Option<String>,
    pub cpu_threads: usize,
    pub samples: usize,
    pub footprint_points: u32,
    pub rows: Vec<PlannerRow>,
}

/// Maps with a few vehicles and pedestrians on a drivable band, noise everywhere.
fn bench_maps(seed: u64, grid: crate::geometry::BevGrid) -> HostMaps {
    let mut rng = Rng::new(seed);
    let mut m = HostMaps::empty_road(grid);
    m.fill_rect(0, [-32.0, 32.0], [8.0, 32.0], 0.05);
    for _ in 0..8 {
        let (x, y) = (rng.range(-5.0, 40.0), rng.range(-10.0, 10.0));
        let c = if rng.f32() < 0.7 { 2 } else { 3 };
        m.fill_rect(c, [x, x + 4.5], [y, y + 2.0], rng.range(0.4, 1.0));
    }
    for cell in m.data.chunks_mut(8) {
        for c in [0usize, 2, 3] {
            let p = (cell[2 * c] + rng.range(-0.03, 0.03)).clamp(0.0, 1.0);
            cell[2 * c] = p;
            cell[2 * c + 1] = 1.0 - p;
        }
    }
    m
}

fn time_ms(samples: usize, mut f: impl FnMut() -> Result<f64>) -> Result<f64> {
    f()?; // warm-up
    let mut v = Vec::with_capacity(samples);
    for _ in 0..samples {
        v.push(f()?);
    }
    Ok(median(&v))
}

/// Runs the planner benchmark; `samples` timed repetitions per number (median).
pub fn run(gpu: &Gpu, samples: usize, mut progress: impl FnMut(&str)) -> Result<PlannerReport> {
    let samples = samples.max(5);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let weights = CostWeights::default();
    let route = Route {
        lanes_left: 1,
        lanes_right: 1,
        ..Route::arc(0.01, 3.5, 10.0)
    };
    let ego = State {
        y: 0.3,
        heading: 0.02,
        speed: 9.0,
        accel: 0.3,
        ..State::default()
    };
    let (mut fma, fma_flops) = crate::ops::roofline::fma_graph(gpu, 16384, 256)?;
    let (mut copy, copy_bytes) = crate::ops::roofline::copy_graph(gpu, 1 << 20)?;
    let mut rows = Vec::new();
    for n in [1024usize, 4096, 16384] {
        progress(&format!("n = {n}"));
        let fma_gflops =
            fma_flops / time_ms(samples, || Ok(fma.run_repeated(1)?.as_secs_f64() * 1e3))? / 1e6;
        let copy_gbps =
            copy_bytes / time_ms(samples, || Ok(copy.run_repeated(1)?.as_secs_f64() * 1e3))? / 1e6;
        let mut cfg = PlannerConfig::default();
        cfg.sampler.n = n;
        cfg.read_all = true;
        let maps = bench_maps(n as u64, cfg.cost.grid);
        let mut planner = Planner::new(gpu, &cfg, &weights)?;
        planner.plan(&ego, &route, Maps::Host(&maps.data))?;
        let traj = planner.trajectories()?.to_vec();
        let (sp, ctx_floats) = planner.nodes().last_inputs();
        let (sp, ctx_floats) = (*sp, ctx_floats.to_vec());
        // Whole plans without the debug readback of every trajectory.
        cfg.read_all = false;
        let mut lean = Planner::new(gpu, &cfg, &weights)?;
        lean.write_maps(&maps.data)?;
        let plan_ms = time_ms(samples, || {
            let t = std::time::Instant::now();
            lean.plan(&ego, &route, Maps::Resident)?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })?;

        // Sampler alone.
        let mut g = GraphBuilder::for_gpu(gpu);
        let ctx = g.input("bench.ctx", &[CTX_LEN], DType::F32)?;
        let out = g.transient("bench.traj", &[n * STATE_FLOATS])?;
        g.output(out);
        sampler::add(&mut g, "plan.sample", &sp, ctx, out)?;
        let mut sg = g.build(gpu, BuildOptions::default())?;
        sg.write(ctx, &ctx_floats)?;
        let reps = (16384 / n).clamp(1, 8);
        let sample_ms = time_ms(samples, || {
            Ok(sg.run_repeated(reps)?.as_secs_f64() * 1e3 / reps as f64)
        })?;

        // Cost + argmin alone, on the sampler's trajectories.
        let rf = RouteFrame::new(&route, &ego)?;
        let cctx = CostContext {
            route: &rf,
            a0: sp.a0,
        };
        let profile = BuildOptions { profile: true };
        let mut ev = CostEvaluator::new(gpu, n, &cfg.cost, &weights, cfg.top_k, profile)?;
        ev.load(&maps.data, &traj, &cctx)?;
        let (_, ranked, _) = ev.run()?;
        let mut node_ms: Vec<Vec<(String, f64)>> = Vec::new();
        let gpu_ms = time_ms(samples, || {
            let g = ev.graph_mut();
            let d = g.run_repeated(reps)?.as_secs_f64() * 1e3 / reps as f64;
            g.run()?;
            node_ms.push(g.timings().iter().map(|t| (t.name.clone(), t.ms)).collect());
            Ok(d)
        })?;
        let gpu_nodes_ms = match node_ms.first() {
            Some(first) => (0..first.len())
                .map(|j| {
                    let v: Vec<f64> = node_ms.iter().map(|r| r[j].1).collect();
                    (first[j].0.clone(), median(&v))
                })
                .collect(),
            None => Vec::new(),
        };

        // CPU reference, same inputs.
        let mut cpu_costs: Vec<CostTerms> = Vec::new();
        let cpu_ms = time_ms(samples, || {
            let t = std::time::Instant::now();
            cpu_costs = cost::evaluate_all(&traj, &cctx, &maps, &weights, &cfg.cost, threads);
            let _ = select::select_cpu(&cpu_costs, cfg.top_k + 1);
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })?;
        let cpu_sample_ms = time_ms(samples, || {
            let t = std::time::Instant::now();
            let v = sampler::sample_cpu(&sp, &ctx_floats, threads);
            std::hint::black_box(v);
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })?;
        let cpu_rank = select::select_cpu(&cpu_costs, cfg.top_k + 1);
        let gpu_argmin = ranked.first().copied().unwrap_or(usize::MAX);
        let cpu_argmin = cpu_rank.first().copied().unwrap_or(usize::MAX);
        rows.push(PlannerRow {
            n,
            sample_ms,
            gpu_ms,
            gpu_nodes_ms,
            plan_ms,
            cpu_ms,
            cpu_sample_ms,
            argmin_agrees: gpu_argmin == cpu_argmin,
            gpu_argmin,
            cpu_argmin,
            fma_gflops,
            copy_gbps,
        });
    }
    let s = gpu.summary();
    Ok(PlannerReport {
        adapter: s.name,
        device_type: s.device_type,
        lp_num_threads: s.lp_num_threads.value,
        cpu_threads: threads,
        samples,
        footprint_points: PlannerConfig::default().cost.footprint.n_long
            * PlannerConfig::default().cost.footprint.n_lat,
        rows,
    })
}

/// Plain-text table of a report.
pub fn table(r: &PlannerReport) -> String {
    let mut s = format!(
        "adapter: {} ({}), LP_NUM_THREADS={}, CPU reference on {} threads, {} footprint points, \
         median of {}\n\n",
        r.adapter,
        r.device_type,
        r.lp_num_threads.as_deref().unwrap_or("-"),
        r.cpu_threads,
        r.footprint_points,
        r.samples
    );
    s += &format!(
        "{:>6} {:>10} {:>14} {:>9} {:>12} {:>14} {:>7} {:>8} {:>9}   {}\n",
        "N",
        "sample ms",
        "cost+argmin ms",
        "plan ms",
        "cpu cost ms",
        "cpu sample ms",
        "agree",
        "FMA GF/s",
        "copy GB/s",
        "gpu nodes (ms)"
    );
    for x in &r.rows {
        let nodes: Vec<String> = x
            .gpu_nodes_ms
            .iter()
            .map(|(n, m)| format!("{n} {m:.3}"))
            .collect();
        s += &format!(
            "{:>6} {:>10.3} {:>14.3} {:>9.3} {:>12.3} {:>14.3} {:>7} {:>8.1} {:>9.2}   {}\n",
            x.n,
            x.sample_ms,
            x.gpu_ms,
            x.plan_ms,
            x.cpu_ms,
            x.cpu_sample_ms,
            x.argmin_agrees,
            x.fma_gflops,
            x.copy_gbps,
            nodes.join(", ")
        );
    }
    s
}
