//! `ivmp bench planner`: for N in {1024, 4096, 16384} trajectories of ten steps, the median ms of
//! the GPU sampler; the GPU cost + argmin on maps packed by their producer (the engine's path:
//! the network's fused softmax writes the packed maps) and on maps the planner packs itself
//! (its `plan_maps` node, the standalone path); one whole `plan()` (submit, wait, readback);
//! the multi-threaded CPU reference of cost + argmin (and of the sampler) on the same
//! trajectories and maps, plus whether both argmins agree. Once per report: the maps' softmax
//! of the small config, plain and fused with the packing, so that the fused path's whole cost
//! is `gpu_ms` + (`fused_ms` - `plain_ms`).

use serde::Serialize;

use crate::error::Result;
use crate::gpu::{BuildOptions, DType, Gpu, Graph, GraphBuilder};
use crate::ops::View;
use crate::ops::map_pack::{Calibration, PackedMaps};
use crate::ops::softmax::{self, SoftmaxParams};
use crate::plan::cost::{self, CostContext, CostTerms, CostWeights, HostMaps};
use crate::plan::route::{Route, RouteFrame};
use crate::plan::{
    CTX_LEN, CostEvaluator, EvalMaps, MAP_CHANNELS, MAP_STEPS, Maps, Planner, PlannerConfig,
    STATE_FLOATS, State, sampler, select,
};
use crate::util::{Rng, median};

#[derive(Clone, Debug, Serialize)]
pub struct PlannerRow {
    pub n: usize,
    /// GPU sampler alone.
    pub sample_ms: f64,
    /// GPU cost + argmin on packed maps (cost + top-k selection): what the planner adds to the
    /// engine's frame after the sampler, where the network's fused softmax packs the maps (here
    /// they are packed on the host by the CPU reference, the same words).
    pub gpu_ms: f64,
    /// Per-node GPU times of `gpu_ms` from timestamp queries (empty without them).
    pub gpu_nodes_ms: Vec<(String, f64)>,
    /// GPU map packing + cost + argmin: a planner on maps that did not come from the fused
    /// softmax (`Planner`, `CostEvaluator::new`), its own `plan_maps` node included.
    pub standalone_ms: f64,
    /// Per-node GPU times of `standalone_ms` (`eval.maps` is the packing node).
    pub standalone_nodes_ms: Vec<(String, f64)>,
    /// One `Planner::plan` with resident maps: sample + packing + cost + argmin, submit, wait,
    /// readback.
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

/// The maps' softmax of the small config (S -> M `[11, 128, 128, 8]`), median GPU ms per run.
#[derive(Clone, Debug, Serialize)]
pub struct MapsSoftmax {
    /// `softmax` alone (what the network runs when no planner follows).
    pub plain_ms: f64,
    /// `softmax_maps`: the same M plus the planner's packed maps and non-finite counts (what the
    /// engine runs); `fused_ms - plain_ms` is what the packing adds to the frame.
    pub fused_ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct PlannerReport {
    pub adapter: String,
    pub device_type: String,
    pub lp_num_threads: Option<String>,
    pub cpu_threads: usize,
    pub samples: usize,
    pub footprint_points: u32,
    pub maps_softmax: MapsSoftmax,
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

/// S -> M on the small config's maps, plain or fused with the packing (the graph, S's id).
fn maps_softmax_graph(gpu: &Gpu, fused: bool) -> Result<(Graph, crate::gpu::TensorId)> {
    let grid = PlannerConfig::default().cost.grid;
    let shape = [MAP_STEPS, grid.rows, grid.cols, MAP_CHANNELS];
    let mut g = GraphBuilder::for_gpu(gpu);
    let s = g.input("S", &shape, DType::F32)?;
    let m = g.transient("M", &shape)?;
    g.output(m);
    let p = SoftmaxParams::class_pairs(View::of(&g, s)?, MAP_CHANNELS / 2);
    if fused {
        let pm = PackedMaps::declare(
            &mut g,
            "M.packed",
            "M.flags",
            cost::pack_shape(&grid),
            Calibration::IDENTITY,
        )?;
        g.output(pm.flags);
        softmax::add_maps(&mut g, "M.softmax", s, m, p, &pm)?;
    } else {
        softmax::add(&mut g, "M.softmax", s, m, p)?;
    }
    Ok((g.build(gpu, BuildOptions::default())?, s))
}

/// Median GPU ms per step of each node of an evaluator's graph (timestamps), and of the
/// whole graph (`reps` runs per sample, wall time).
fn time_graph(
    ev: &mut CostEvaluator,
    samples: usize,
    reps: usize,
) -> Result<(f64, Vec<(String, f64)>)> {
    let mut node_ms: Vec<Vec<(String, f64)>> = Vec::new();
    let ms = time_ms(samples, || {
        let g = ev.graph_mut();
        let d = g.run_repeated(reps)?.as_secs_f64() * 1e3 / reps as f64;
        g.run()?;
        node_ms.push(g.timings().iter().map(|t| (t.name.clone(), t.ms)).collect());
        Ok(d)
    })?;
    let nodes = match node_ms.first() {
        Some(first) => (0..first.len())
            .map(|j| {
                let v: Vec<f64> = node_ms.iter().map(|r| r[j].1).collect();
                (first[j].0.clone(), median(&v))
            })
            .collect(),
        None => Vec::new(),
    };
    Ok((ms, nodes))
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
    // The maps' softmax, plain and fused, on the same logits, alternated.
    progress("maps softmax");
    let (mut plain, s_plain) = maps_softmax_graph(gpu, false)?;
    let (mut fused, s_fused) = maps_softmax_graph(gpu, true)?;
    let mut rng = Rng::new(5);
    let grid = PlannerConfig::default().cost.grid;
    let logits = rng.vec(MAP_STEPS * grid.rows * grid.cols * MAP_CHANNELS, -6.0, 6.0);
    plain.write(s_plain, &logits)?;
    fused.write(s_fused, &logits)?;
    let (mut t_plain, mut t_fused) = (Vec::new(), Vec::new());
    plain.run_repeated(1)?;
    fused.run_repeated(1)?;
    for _ in 0..samples {
        t_plain.push(plain.run_repeated(4)?.as_secs_f64() * 1e3 / 4.0);
        t_fused.push(fused.run_repeated(4)?.as_secs_f64() * 1e3 / 4.0);
    }
    let maps_softmax = MapsSoftmax {
        plain_ms: median(&t_plain),
        fused_ms: median(&t_fused),
    };
    drop((plain, fused));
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

        // Cost + argmin alone, on the sampler's trajectories: on maps packed by their producer
        // (the engine's path), then with the planner's own packing node.
        let rf = RouteFrame::new(&route, &ego)?;
        let cctx = CostContext {
            route: &rf,
            a0: sp.a0,
        };
        let profile = BuildOptions { profile: true };
        let mut ev = CostEvaluator::with_maps(
            gpu,
            n,
            &cfg.cost,
            &weights,
            cfg.top_k,
            profile,
            EvalMaps::Host,
        )?;
        ev.load(&maps.data, &traj, &cctx)?;
        let (_, ranked, _) = ev.run()?;
        let (gpu_ms, gpu_nodes_ms) = time_graph(&mut ev, samples, reps)?;
        drop(ev);
        let mut ev = CostEvaluator::new(gpu, n, &cfg.cost, &weights, cfg.top_k, profile)?;
        ev.load(&maps.data, &traj, &cctx)?;
        let (_, ranked_standalone, _) = ev.run()?;
        let (standalone_ms, standalone_nodes_ms) = time_graph(&mut ev, samples, reps)?;
        drop(ev);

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
        let standalone_argmin = ranked_standalone.first().copied().unwrap_or(usize::MAX);
        rows.push(PlannerRow {
            n,
            sample_ms,
            gpu_ms,
            gpu_nodes_ms,
            standalone_ms,
            standalone_nodes_ms,
            plan_ms,
            cpu_ms,
            cpu_sample_ms,
            argmin_agrees: gpu_argmin == cpu_argmin && standalone_argmin == cpu_argmin,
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
        maps_softmax,
        rows,
    })
}

/// Plain-text table of a report.
pub fn table(r: &PlannerReport) -> String {
    let mut s = format!(
        "adapter: {} ({}), LP_NUM_THREADS={}, CPU reference on {} threads, {} footprint points, \
         median of {}\n\
         maps softmax [11, 128, 128, 8]: plain {:.3} ms, fused with the planner's packing {:.3} ms\n\
         cost+argmin: on packed maps (the engine's path, packed by the fused softmax); \
         standalone: + the planner's own packing node\n\n",
        r.adapter,
        r.device_type,
        r.lp_num_threads.as_deref().unwrap_or("-"),
        r.cpu_threads,
        r.footprint_points,
        r.samples,
        r.maps_softmax.plain_ms,
        r.maps_softmax.fused_ms,
    );
    s += &format!(
        "{:>6} {:>10} {:>14} {:>14} {:>9} {:>12} {:>14} {:>7} {:>8} {:>9}   {}\n",
        "N",
        "sample ms",
        "cost+argmin ms",
        "standalone ms",
        "plan ms",
        "cpu cost ms",
        "cpu sample ms",
        "agree",
        "FMA GF/s",
        "copy GB/s",
        "gpu nodes, standalone (ms)"
    );
    for x in &r.rows {
        let nodes: Vec<String> = x
            .standalone_nodes_ms
            .iter()
            .map(|(n, m)| format!("{n} {m:.3}"))
            .collect();
        s += &format!(
            "{:>6} {:>10.3} {:>14.3} {:>14.3} {:>9.3} {:>12.3} {:>14.3} {:>7} {:>8.1} {:>9.2}   {}\n",
            x.n,
            x.sample_ms,
            x.gpu_ms,
            x.standalone_ms,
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
