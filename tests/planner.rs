//! Planner on lavapipe: sampler, cost and selection kernels against their CPU references, the
//! behaviours the cost must show, every fallback reason, and the controller's tracking error.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::sync::OnceLock;

use ivmp::gpu::params::check_layout;
use ivmp::gpu::{BuildOptions, DType, Family, Gpu, GpuOptions, GraphBuilder};
use ivmp::ops::map_pack::{self, Calibration, PackShape, PackedMaps};
use ivmp::plan::controller::{Bicycle, Controller, ControllerConfig, Reference, Vehicle};
use ivmp::plan::cost::{
    self, CostConfig, CostContext, CostParams, CostTerms, CostWeights, HostMaps,
};
use ivmp::plan::fallback::FallbackReason;
use ivmp::plan::route::{Route, RouteFrame};
use ivmp::plan::sampler::{self, SampleKind, SampleParams};
use ivmp::plan::select::{self, SelectParams};
use ivmp::plan::{
    CostEvaluator, EvalMaps, Maps, Planner, PlannerConfig, STATE_FLOATS, State, Trajectory,
};
use ivmp::util::Rng;

fn gpu() -> &'static Gpu {
    static G: OnceLock<Gpu> = OnceLock::new();
    G.get_or_init(|| {
        ivmp::cli::ensure_lp_threads();
        Gpu::new(&GpuOptions::default()).expect("a GPU adapter (lavapipe)")
    })
}

/// Sampler states: positions up to ~100 m, f32 and GPU transcendental differences.
const TRAJ_ATOL: f32 = 2e-3;
const TRAJ_RTOL: f32 = 1e-4;
/// Costs: sums of ~60 bilinear reads and hinge terms.
const COST_ATOL: f32 = 1e-3;
const COST_RTOL: f32 = 1e-4;

fn close(a: f32, b: f32, atol: f32, rtol: f32) -> bool {
    (a - b).abs() <= atol + rtol * b.abs() || (a.is_nan() && b.is_nan())
}

/// Every term of every sample of `gpu` within the cost tolerance of `cpu` (`what` labels the
/// failure); the largest absolute difference.
fn assert_costs_close(what: &str, gpu: &[CostTerms], cpu: &[CostTerms]) -> f32 {
    let mut worst = 0f32;
    for (i, (g, r)) in gpu.iter().zip(cpu).enumerate() {
        let (ga, ra) = (g.to_array(), r.to_array());
        for j in 0..ga.len() {
            assert!(
                close(ga[j], ra[j], COST_ATOL, COST_RTOL),
                "{what} sample {i} term {j}: gpu {} cpu {}",
                ga[j],
                ra[j]
            );
            worst = worst.max((ga[j] - ra[j]).abs());
        }
    }
    worst
}

fn cfg(n: usize) -> PlannerConfig {
    let mut c = PlannerConfig::default();
    c.sampler.n = n;
    c.read_all = true;
    c
}

/// Maps with random vehicle/pedestrian blobs, non-drivable patches and per-cell noise.
fn random_maps(seed: u64) -> HostMaps {
    let mut rng = Rng::new(seed);
    let grid = CostConfig::default().grid;
    let mut m = HostMaps::empty_road(grid);
    for _ in 0..6 {
        let (x, y) = (rng.range(0.0, 40.0), rng.range(-12.0, 12.0));
        let c = if rng.f32() < 0.7 { 2 } else { 3 };
        m.fill_rect(
            c,
            [x, x + rng.range(1.0, 5.0)],
            [y, y + rng.range(1.0, 3.0)],
            rng.range(0.3, 1.0),
        );
    }
    for _ in 0..3 {
        let (x, y) = (rng.range(-10.0, 40.0), rng.range(-20.0, 20.0));
        m.fill_rect(0, [x, x + 8.0], [y, y + 4.0], rng.range(0.0, 0.5));
    }
    for cell in m.data.chunks_mut(8) {
        for c in [0usize, 2, 3] {
            let p = (cell[2 * c] + rng.range(-0.05, 0.05)).clamp(0.0, 1.0);
            cell[2 * c] = p;
            cell[2 * c + 1] = 1.0 - p;
        }
    }
    m
}

fn ego(speed: f32) -> State {
    State {
        speed,
        ..State::default()
    }
}

fn trajectory_row(all: &[f32], i: usize) -> Trajectory {
    Trajectory::from_slice(&all[i * STATE_FLOATS..(i + 1) * STATE_FLOATS])
}

#[test]
fn params_layouts_match_wgsl() {
    check_layout::<SampleParams>(Family::PlanSample).unwrap();
    check_layout::<CostParams>(Family::PlanCost).unwrap();
    check_layout::<CostParams>(Family::PlanCostI64).unwrap();
    check_layout::<ivmp::plan::cost::MapsParams>(Family::PlanMaps).unwrap();
    check_layout::<SelectParams>(Family::PlanSelect).unwrap();
}

#[test]
fn sampler_gpu_matches_cpu_and_is_deterministic() {
    let route = Route {
        lanes_left: 1,
        lanes_right: 1,
        ..Route::arc(0.02, 3.5, 10.0)
    };
    for (n, seed, v) in [
        (64usize, 1u32, 0.0f32),
        (1000, 2, 6.0),
        (4096, 3, 12.0),
        (16384, 4, 9.0),
    ] {
        let mut c = cfg(n);
        c.sampler.seed = seed;
        let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
        let e = State {
            y: 0.4,
            heading: 0.05,
            curvature: 0.01,
            speed: v,
            accel: 0.5,
            x: 0.0,
        };
        let maps = HostMaps::empty_road(c.cost.grid);
        p.plan(&e, &route, Maps::Host(&maps.data)).unwrap();
        let gpu_traj = p.trajectories().unwrap().to_vec();
        let (sp, ctx) = p.nodes().last_inputs();
        let cpu_traj = sampler::sample_cpu(sp, ctx, 2);
        let mut worst = 0f32;
        for (i, (a, b)) in gpu_traj.iter().zip(&cpu_traj).enumerate() {
            assert!(
                close(*a, *b, TRAJ_ATOL, TRAJ_RTOL),
                "n={n} sample {} state {} field {}: gpu {a} cpu {b}",
                i / 60,
                (i % 60) / 6,
                i % 6
            );
            worst = worst.max((a - b).abs());
        }
        // Same seed, same inputs: bit-identical on a second run.
        p.plan(&e, &route, Maps::Resident).unwrap();
        assert_eq!(
            p.trajectories().unwrap(),
            &gpu_traj[..],
            "n={n}: not deterministic"
        );
        // The first state of sample 0 starts near the ego and moves forward.
        let t0 = trajectory_row(&gpu_traj, 0);
        assert!(
            t0.states[0].x >= 0.0 && t0.states[0].y.abs() < 1.0,
            "{:?}",
            t0.states[0]
        );
        eprintln!("sampler n={n}: max |gpu - cpu| = {worst:.2e}");
    }
    // Another seed changes the jittered and clothoid samples.
    let route = Route::straight(3.5, 0, 0, 10.0);
    let mut outs = Vec::new();
    for seed in [7u32, 8] {
        let mut c = cfg(1024);
        c.sampler.seed = seed;
        let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
        let maps = HostMaps::empty_road(c.cost.grid);
        p.plan(&ego(8.0), &route, Maps::Host(&maps.data)).unwrap();
        outs.push(p.trajectories().unwrap().to_vec());
    }
    let last = 1023 * STATE_FLOATS;
    assert_ne!(
        outs[0][last..],
        outs[1][last..],
        "seed does not reach the clothoid samples"
    );
}

#[test]
fn samples_are_feasible_and_cover_the_families() {
    let c = cfg(4096);
    let route = Route {
        lanes_left: 2,
        lanes_right: 1,
        ..Route::straight(3.5, 2, 1, 12.0)
    };
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let maps = HostMaps::empty_road(c.cost.grid);
    p.plan(&ego(10.0), &route, Maps::Host(&maps.data)).unwrap();
    let traj = p.trajectories().unwrap();
    let costs = p.costs().unwrap();
    let lim = c.sampler.limits;
    let (mut feasible, mut max_abs_y, mut stops, mut lane_changes) = (0, 0f32, 0, 0);
    for i in 0..4096 {
        let t = trajectory_row(traj, i);
        let row = CostTerms::from_slice(&costs[i * 12..i * 12 + 12]);
        for s in &t.states {
            assert!(
                s.speed >= 0.0 && s.speed <= lim.v_max + 1e-3,
                "sample {i}: {s:?}"
            );
            assert!(
                s.accel >= lim.a_min - 1e-3 && s.accel <= lim.a_max + 1e-3,
                "sample {i}: {s:?}"
            );
            if c.sampler.kind(i) == SampleKind::Clothoid {
                assert!(
                    s.curvature.abs() <= lim.kappa_max + 1e-5,
                    "sample {i}: {s:?}"
                );
            }
        }
        feasible += row.feasible as usize;
        max_abs_y = max_abs_y.max(t.states[9].y.abs());
        stops += (t.states[9].speed < 0.1) as usize;
        lane_changes += (row.lane_change > 0.0) as usize;
    }
    assert!(
        feasible >= 4096 * 95 / 100,
        "only {feasible} of 4096 samples are feasible"
    );
    assert!(
        max_abs_y > 6.5,
        "no sample reaches two lanes over (max |y| {max_abs_y})"
    );
    assert!(stops >= 20, "only {stops} stopping samples");
    assert!(
        lane_changes >= 100,
        "only {lane_changes} lane-changing samples"
    );
    // Safe stop: lateral back to the centre, comfortable deceleration to standstill.
    let s0 = trajectory_row(traj, 0);
    for w in s0.states.windows(2) {
        assert!(w[1].speed <= w[0].speed + 1e-4);
        assert!(w[1].accel >= -c.sampler.stop_decel - 1e-3);
    }
    // From 10 m/s at 2 m/s^2 after a 0.5 s jerk-limited onset: <= 1 m/s left at 5 s.
    assert!(
        s0.states[9].speed < 1.0,
        "safe stop ends at {} m/s",
        s0.states[9].speed
    );
    assert!(s0.states[9].y.abs() < 1e-3);
}

/// GPU costs equal the CPU reference within tolerance, and the GPU ranking (argmin + top-k)
/// equals the CPU ranking, on random maps for many seeds.
#[test]
fn gpu_argmin_equals_cpu_argmin_on_random_maps() {
    let w = CostWeights::default();
    let mut c = cfg(1024);
    let route = Route {
        lanes_left: 1,
        lanes_right: 1,
        ..Route::arc(-0.01, 3.5, 9.0)
    };
    let mut worst = 0f32;
    for seed in 0..12u64 {
        c.sampler.seed = seed as u32;
        let mut p = Planner::new(gpu(), &c, &w).unwrap();
        let maps = random_maps(seed);
        let e = ego(4.0 + seed as f32);
        let plan = p.plan(&e, &route, Maps::Host(&maps.data)).unwrap();
        let traj = p.trajectories().unwrap().to_vec();
        let gpu_costs: Vec<CostTerms> = p
            .costs()
            .unwrap()
            .chunks(12)
            .map(CostTerms::from_slice)
            .collect();
        let rf = RouteFrame::new(&route, &e).unwrap();
        let ctx = CostContext {
            route: &rf,
            a0: e.accel,
        };
        let cpu_costs = cost::evaluate_all(&traj, &ctx, &maps, &w, &c.cost, 2);
        worst = worst.max(assert_costs_close(
            &format!("seed {seed}"),
            &gpu_costs,
            &cpu_costs,
        ));
        let cpu_rank = select::select_cpu(&cpu_costs, c.top_k + 1);
        let mut gpu_rank = vec![plan.chosen.index];
        gpu_rank.extend(plan.runners_up.iter().map(|r| r.index));
        eprintln!(
            "seed {seed}: chosen {} {:?} fallback {:?} total {}",
            plan.chosen.index, plan.chosen.kind, plan.fallback, plan.chosen.costs.total
        );
        if plan.fallback.is_none() {
            assert_eq!(gpu_rank, cpu_rank, "seed {seed}: ranking differs");
        } else {
            assert_eq!(plan.runners_up[0].index, cpu_rank[0], "seed {seed}");
        }
        // The reported winner's costs and states are the ones in the full tables.
        let best = plan
            .runners_up
            .first()
            .filter(|_| plan.fallback.is_some())
            .unwrap_or(&plan.chosen);
        assert_eq!(best.costs, gpu_costs[best.index]);
        assert_eq!(best.trajectory, trajectory_row(&traj, best.index));
    }
    eprintln!("cost max |gpu - cpu| = {worst:.2e}");
}

/// The planner's own packing node (`plan_maps`) writes the CPU reference's words bit for bit
/// (16-bit unorm, clamped, NaN as 0, taps past the edges 0) and counts every non-finite value,
/// on grids whose column counts take each run length; twice with the same bits.
#[test]
fn map_packing_matches_the_cpu_reference() {
    let cal = Calibration::new([1.5, 4.0, 4.0, 8.0], "test").unwrap();
    for (seed, rows, cols, calib) in [
        (1u64, 128, 128, Calibration::IDENTITY),
        (2, 9, 10, Calibration::IDENTITY),
        (3, 6, 7, Calibration::IDENTITY),
        (4, 2, 2, Calibration::IDENTITY),
        (5, 128, 128, cal),
        (6, 9, 10, cal),
    ] {
        let shape = PackShape { n: 11, rows, cols };
        let mut rng = Rng::new(seed);
        // Calibrated: probabilities as a softmax gives them (outside [0, 1] the odds formula
        // has a pole).
        let (lo, hi) = if calib.is_identity() {
            (-0.2, 1.2)
        } else {
            (0.0, 1.0)
        };
        let mut maps = rng.vec(shape.cells() * 8, lo, hi);
        // Exact rounding ties of x * 65535, the ends, and non-finite values.
        for k in 0..64 {
            let i = rng.int(0, maps.len() - 1);
            maps[i] = (rng.int(0, 65534) as f32 + 0.5) / 65535.0;
            let j = rng.int(0, maps.len() - 1);
            maps[j] = [0.0, 1.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0][k % 6];
        }
        let mut g = GraphBuilder::for_gpu(gpu());
        let m = g.input("maps", &[11, rows, cols, 8], DType::F32).unwrap();
        let pm = PackedMaps::declare(&mut g, "packed", "flags", shape, calib).unwrap();
        cost::add_prep(&mut g, "pack", m, &pm).unwrap();
        g.output(pm.packed);
        g.output(pm.flags);
        let mut graph = g.build(gpu(), BuildOptions::default()).unwrap();
        graph.write(m, &maps).unwrap();
        let (want, flags) = map_pack::pack(&maps, shape, &calib);
        let steps = calib.pack_steps();
        for run in 0..2 {
            graph.run().unwrap();
            let got: Vec<u32> = graph
                .read(pm.packed)
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect();
            let diff = map_pack::first_word_apart(&got, &want, steps);
            assert!(
                diff.is_none(),
                "seed {seed} run {run}: word {diff:?}: gpu {:#x} cpu {:#x}",
                got[diff.unwrap_or(0)],
                want[diff.unwrap_or(0)]
            );
            assert_eq!(
                graph.read(pm.flags).unwrap(),
                flags.as_slice(),
                "seed {seed}"
            );
        }
        let bad = maps.iter().filter(|v| !v.is_finite()).count() as f32;
        assert_eq!(flags.iter().sum::<f32>(), bad);
    }
}

/// Cost + argmin on maps packed on the host by the CPU reference (what a planner behind the
/// network's fused softmax reads) equal cost + argmin on maps packed by the GPU node, bit for
/// bit, and the CPU reference of the cost within tolerance.
#[test]
fn host_packed_and_gpu_packed_maps_give_the_same_costs() {
    costs_on_packed_maps(Calibration::IDENTITY);
    // Maps read through a calibration: the GPU's packing may round one 16-bit step away from
    // the host's, so both runs are checked against the CPU reference within tolerance.
    costs_on_packed_maps(Calibration::new([1.5, 4.0, 4.0, 8.0], "test").unwrap());
}

fn costs_on_packed_maps(calibration: Calibration) {
    let w = CostWeights {
        calibration,
        ..CostWeights::default()
    };
    let c = cfg(1024);
    let route = Route {
        lanes_left: 1,
        lanes_right: 1,
        ..Route::arc(0.015, 3.5, 9.0)
    };
    let e = ego(7.0);
    let mut p = Planner::new(gpu(), &c, &w).unwrap();
    let maps = random_maps(31);
    p.plan(&e, &route, Maps::Host(&maps.data)).unwrap();
    let traj = p.trajectories().unwrap().to_vec();
    let rf = RouteFrame::new(&route, &e).unwrap();
    let ctx = CostContext {
        route: &rf,
        a0: e.accel,
    };
    let mut runs = Vec::new();
    for how in [EvalMaps::Gpu, EvalMaps::Host] {
        let mut ev = CostEvaluator::with_maps(
            gpu(),
            1024,
            &c.cost,
            &w,
            c.top_k,
            BuildOptions::default(),
            how,
        )
        .unwrap();
        ev.load(&maps.data, &traj, &ctx).unwrap();
        runs.push(ev.run().unwrap());
    }
    let bits = |v: &[CostTerms]| -> Vec<u32> {
        v.iter()
            .flat_map(|t| t.to_array())
            .map(f32::to_bits)
            .collect()
    };
    if calibration.is_identity() {
        assert_eq!(bits(&runs[0].0), bits(&runs[1].0));
        assert_eq!(runs[0].1, runs[1].1);
    }
    let cpu = cost::evaluate_all(&traj, &ctx, &maps, &w, &c.cost, 2);
    for run in &runs {
        assert_costs_close(&format!("{calibration:?}"), &run.0, &cpu);
    }
    assert_eq!(runs[1].1, select::select_cpu(&cpu, c.top_k + 1));
    if !calibration.is_identity() {
        // The calibration moved the map terms (the comparison above holds either way).
        let plain = cost::evaluate_all(&traj, &ctx, &maps, &CostWeights::default(), &c.cost, 2);
        let lower = cpu
            .iter()
            .zip(&plain)
            .filter(|(a, b)| a.vehicle < b.vehicle)
            .count();
        assert!(lower > 0, "no sample's vehicle term changed");
    }
}

/// A device opened without optional features (no SHADER_INT64: the cost kernel's 32-bit
/// loads, `plan_cost`) on the adapter of [`gpu`].
fn gpu_without_int64() -> Gpu {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    let adapter = adapters
        .into_iter()
        .find(|a| a.get_info().name == gpu().info.name)
        .expect("the adapter of gpu()");
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("no int64"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))
    .unwrap();
    Gpu::from_wgpu(&adapter, &device, &queue).unwrap()
}

/// The cost kernel's two load paths (u64 where the adapter has SHADER_INT64, u32 otherwise)
/// give the same cost bits and ranking, both within tolerance of the CPU reference.
#[test]
fn cost_kernels_with_and_without_int64_agree_bit_for_bit() {
    let plain = gpu_without_int64();
    assert!(!plain.has_int64());
    if !gpu().has_int64() {
        eprintln!("the adapter has no SHADER_INT64: only the u32 path exists here");
    }
    let w = CostWeights::default();
    let c = cfg(2048);
    let route = Route {
        lanes_left: 1,
        lanes_right: 1,
        ..Route::arc(-0.012, 3.5, 11.0)
    };
    let e = ego(9.0);
    let mut p = Planner::new(gpu(), &c, &w).unwrap();
    let maps = random_maps(44);
    p.plan(&e, &route, Maps::Host(&maps.data)).unwrap();
    let traj = p.trajectories().unwrap().to_vec();
    let rf = RouteFrame::new(&route, &e).unwrap();
    let ctx = CostContext {
        route: &rf,
        a0: e.accel,
    };
    let mut runs = Vec::new();
    for g in [gpu(), &plain] {
        let mut ev =
            CostEvaluator::new(g, 2048, &c.cost, &w, c.top_k, BuildOptions::default()).unwrap();
        ev.load(&maps.data, &traj, &ctx).unwrap();
        runs.push(ev.run().unwrap());
    }
    let bits = |v: &[CostTerms]| -> Vec<u32> {
        v.iter()
            .flat_map(|t| t.to_array())
            .map(f32::to_bits)
            .collect()
    };
    assert_eq!(bits(&runs[0].0), bits(&runs[1].0));
    assert_eq!(runs[0].1, runs[1].1);
    let cpu = cost::evaluate_all(&traj, &ctx, &maps, &w, &c.cost, 2);
    assert_costs_close("int64", &runs[1].0, &cpu);
    assert_eq!(runs[1].1, select::select_cpu(&cpu, c.top_k + 1));
}

#[test]
fn ties_go_to_the_lowest_index() {
    // With every weight zero every feasible sample costs exactly 0.
    let w = CostWeights {
        w_map: [0.0; 3],
        w_route: 0.0,
        w_lane: 0.0,
        w_comfort: [0.0; 4],
        ..CostWeights::DEFAULT
    };
    let c = cfg(2048);
    let mut p = Planner::new(gpu(), &c, &w).unwrap();
    let maps = random_maps(99);
    let plan = p
        .plan(
            &ego(8.0),
            &Route::straight(3.5, 1, 1, 8.0),
            Maps::Host(&maps.data),
        )
        .unwrap();
    let costs: Vec<CostTerms> = p
        .costs()
        .unwrap()
        .chunks(12)
        .map(CostTerms::from_slice)
        .collect();
    let expect: Vec<usize> = (0..2048)
        .filter(|&i| costs[i].selectable())
        .take(6)
        .collect();
    let mut got = vec![plan.chosen.index];
    got.extend(plan.runners_up.iter().map(|r| r.index));
    assert_eq!(got, expect);
    assert_eq!(select::select_cpu(&costs, 6), expect);
}

fn straight_traj(y: f32, heading: f32, speed: f32) -> Trajectory {
    Trajectory {
        states: std::array::from_fn(|k| State {
            x: speed * 0.5 * (k + 1) as f32,
            y,
            heading,
            curvature: 0.0,
            speed,
            accel: 0.0,
        }),
    }
}

/// Evaluates trajectories on the GPU (cost kernels on hand-made input) and on the CPU.
fn eval_both(
    maps: &HostMaps,
    trajs: &[Trajectory],
    w: &CostWeights,
) -> (Vec<CostTerms>, Vec<CostTerms>) {
    let c = CostConfig::default();
    let route = Route::straight(3.5, 1, 1, 8.0);
    let e = ego(8.0);
    let rf = RouteFrame::new(&route, &e).unwrap();
    let ctx = CostContext {
        route: &rf,
        a0: 0.0,
    };
    let flat: Vec<f32> = trajs.iter().flat_map(|t| t.to_vec()).collect();
    let mut ev = CostEvaluator::new(gpu(), trajs.len(), &c, w, 1, BuildOptions::default()).unwrap();
    ev.load(&maps.data, &flat, &ctx).unwrap();
    let (g, _, _) = ev.run().unwrap();
    let r = trajs
        .iter()
        .map(|t| cost::evaluate(t, &ctx, maps, w, &c))
        .collect();
    (g, r)
}

#[test]
fn a_trajectory_through_a_vehicle_costs_more_than_one_clear_of_it() {
    let grid = CostConfig::default().grid;
    let mut maps = HostMaps::empty_road(grid);
    // A parked car 14-19 m ahead in the ego lane.
    maps.fill_rect(2, [14.0, 19.0], [-1.0, 1.0], 0.95);
    let w = CostWeights::default();
    let through = straight_traj(0.0, 0.0, 8.0);
    let clear = straight_traj(3.5, 0.0, 8.0);
    let (g, r) = eval_both(&maps, &[through, clear], &w);
    for (a, b) in [(&g[0], &g[1]), (&r[0], &r[1])] {
        assert!(a.vehicle > 5.0, "through: {a:?}");
        assert!(b.vehicle < 1e-6, "clear: {b:?}");
        assert!(a.vehicle > b.vehicle + 5.0);
        assert!(a.max_obstacle_p > 0.9 && b.max_obstacle_p < 1e-6);
    }
    for (x, y) in g.iter().zip(&r) {
        assert!(
            close(x.vehicle, y.vehicle, COST_ATOL, COST_RTOL),
            "{x:?} vs {y:?}"
        );
    }
}

#[test]
fn the_ego_box_is_rotated_by_heading() {
    let grid = CostConfig::default().grid;
    let mut maps = HostMaps::empty_road(grid);
    // The front-left of a box at (10, 0) with heading 45 deg lies near (12.1, 2.1); the same box
    // at heading 0 reaches only |y| <= 0.95.
    maps.fill_rect(2, [11.0, 13.5], [1.6, 3.2], 1.0);
    let hold = |heading: f32| Trajectory {
        states: std::array::from_fn(|_| State {
            x: 10.0,
            heading,
            ..State::default()
        }),
    };
    let w = CostWeights::default();
    let (g, r) = eval_both(&maps, &[hold(std::f32::consts::FRAC_PI_4), hold(0.0)], &w);
    for terms in [&g, &r] {
        assert!(terms[0].vehicle > 1.0, "rotated box misses: {:?}", terms[0]);
        assert!(
            terms[1].vehicle < 1e-6,
            "unrotated box hits: {:?}",
            terms[1]
        );
    }
    assert!(close(g[0].vehicle, r[0].vehicle, COST_ATOL, COST_RTOL));
}

#[test]
fn on_an_empty_straight_road_the_route_following_sample_wins() {
    let c = cfg(4096);
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let maps = HostMaps::empty_road(c.cost.grid);
    let route = Route::straight(3.5, 1, 1, 10.0);
    let plan = p.plan(&ego(10.0), &route, Maps::Host(&maps.data)).unwrap();
    assert_eq!(plan.fallback, None);
    // Sample 1 is the first lattice sample: end offset 0, target speed = route speed.
    assert_eq!(plan.chosen.index, 1, "{:?}", plan.chosen);
    assert_eq!(plan.chosen.kind, SampleKind::Lattice);
    let t = plan.trajectory();
    for (k, s) in t.states.iter().enumerate() {
        assert!(s.y.abs() < 1e-4 && s.heading.abs() < 1e-4, "{s:?}");
        assert!((s.x - 5.0 * (k + 1) as f32).abs() < 1e-3, "{s:?}");
    }
    assert!(plan.costs().total < 1e-3, "{:?}", plan.costs());
    assert_eq!(plan.runners_up.len(), 5);
    for r in &plan.runners_up {
        assert!(r.costs.total >= plan.costs().total);
    }
}

#[test]
fn avoids_a_parked_car_by_changing_lanes() {
    let c = cfg(4096);
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let mut maps = HostMaps::empty_road(c.cost.grid);
    maps.fill_rect(2, [25.0, 45.0], [-1.0, 1.0], 0.95);
    let plan = p
        .plan(
            &ego(10.0),
            &Route::straight(3.5, 1, 0, 10.0),
            Maps::Host(&maps.data),
        )
        .unwrap();
    assert_eq!(plan.fallback, None);
    assert!(plan.costs().vehicle < 0.5, "{:?}", plan.costs());
    let end = plan.trajectory().states[9];
    eprintln!(
        "avoid: {:?} {:?} end {end:?}",
        plan.chosen.index,
        plan.costs()
    );
    assert!(end.y > 1.5 || end.x < 22.0, "does not avoid: end {end:?}");
}

#[test]
fn each_fallback_reason_triggers() {
    let route = Route::straight(3.5, 1, 1, 10.0);
    let e = ego(10.0);
    let base = cfg(1024);
    let grid = base.cost.grid;
    let check_safe_stop = |plan: &ivmp::plan::Plan| {
        assert_eq!(plan.chosen.index, 0);
        assert_eq!(plan.chosen.kind, SampleKind::SafeStop);
        let s = plan.trajectory().states;
        assert!(s[9].speed < s[0].speed && s[9].speed < 1.0, "{s:?}");
    };

    // NaN in one map cell.
    let mut p = Planner::new(gpu(), &base, &CostWeights::default()).unwrap();
    let mut maps = HostMaps::empty_road(grid);
    let i = maps.index(3, 5, 7);
    maps.data[i + 4] = f32::NAN;
    maps.data[i + 1] = f32::INFINITY;
    let plan = p.plan(&e, &route, Maps::Host(&maps.data)).unwrap();
    assert_eq!(
        plan.fallback,
        Some(FallbackReason::NonFiniteMaps { count: 2 })
    );
    check_safe_stop(&plan);
    // The same planner recovers on clean maps.
    let clean = HostMaps::empty_road(grid);
    assert_eq!(
        p.plan(&e, &route, Maps::Host(&clean.data))
            .unwrap()
            .fallback,
        None
    );

    // Every sample through high-probability vehicles.
    let mut blocked = HostMaps::empty_road(grid);
    blocked.fill_rect(2, [-40.0, 40.0], [-40.0, 40.0], 0.9);
    let plan = p.plan(&e, &route, Maps::Host(&blocked.data)).unwrap();
    assert_eq!(
        plan.fallback,
        Some(FallbackReason::AllBlocked { p_block: 0.5 })
    );
    check_safe_stop(&plan);
    // Evaluated: the returned safe stop carries its real cost.
    assert!(
        plan.costs().vehicle > 100.0 && plan.costs().max_obstacle_p > 0.89,
        "{:?}",
        plan.costs()
    );

    // Best cost above the ceiling (a light obstacle everywhere: clear of p_block, costly).
    let mut c = base.clone();
    c.fallback.max_cost = 20.0;
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let mut grey = HostMaps::empty_road(grid);
    grey.fill_rect(2, [-40.0, 40.0], [-40.0, 40.0], 0.3);
    let plan = p.plan(&e, &route, Maps::Host(&grey.data)).unwrap();
    match plan.fallback {
        Some(FallbackReason::CostAboveThreshold { best, threshold }) => {
            assert!(best > 20.0 && threshold == 20.0);
            assert_eq!(best, plan.runners_up[0].costs.total);
        }
        other => panic!("expected CostAboveThreshold, got {other:?}"),
    }
    check_safe_stop(&plan);

    // No feasible sample: cost-side limits tighter than anything the sampler makes.
    let mut c = base.clone();
    c.cost.limits.v_max = 1.0;
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let plan = p.plan(&e, &route, Maps::Host(&clean.data)).unwrap();
    assert_eq!(plan.fallback, Some(FallbackReason::NoFeasibleSample));
    assert!(plan.runners_up.is_empty());
    check_safe_stop(&plan);

    // Invalid inputs are errors, not panics.
    assert!(
        p.plan(&State { x: f32::NAN, ..e }, &route, Maps::Resident)
            .is_err()
    );
    let bad_route = Route {
        centre: vec![[0.0, 0.0]],
        ..route.clone()
    };
    assert!(p.plan(&e, &bad_route, Maps::Resident).is_err());
    assert!(p.plan(&e, &route, Maps::Host(&clean.data[..10])).is_err());
}

#[test]
fn weights_load_from_tensors_with_defaults() {
    let d = CostWeights::default();
    assert_eq!(CostWeights::from_tensors(&HashMap::new()).unwrap(), d);
    let mut t = HashMap::new();
    t.insert("planner.w_map".to_string(), vec![1.0, 2.0, 3.0]);
    t.insert("planner.w_lane".to_string(), vec![7.0]);
    let w = CostWeights::from_tensors(&t).unwrap();
    assert_eq!(w.w_map, [1.0, 2.0, 3.0]);
    assert_eq!(w.w_lane, 7.0);
    assert_eq!(w.w_route, d.w_route);
    assert_eq!(CostWeights::from_tensors(&w.to_tensors()).unwrap(), w);
    t.insert("planner.w_comfort".to_string(), vec![1.0]);
    let e = CostWeights::from_tensors(&t).unwrap_err().to_string();
    assert!(e.contains("planner.w_comfort"), "{e}");
}

#[test]
fn planner_reuses_its_graph() {
    // A device of its own: the shared one's pipeline cache grows with the tests running beside
    // this one (other constants, e.g. a calibration, are other pipelines).
    let _ = gpu(); // the adapter's environment, as every test sets it
    let own = Gpu::new(&GpuOptions::default()).unwrap();
    let c = cfg(1024);
    let mut p = Planner::new(&own, &c, &CostWeights::default()).unwrap();
    let maps = random_maps(5);
    let route = Route::arc(0.03, 3.5, 8.0);
    let a = p.plan(&ego(7.0), &route, Maps::Host(&maps.data)).unwrap();
    let pipelines = own.pipeline_count();
    for _ in 0..3 {
        let b = p.plan(&ego(7.0), &route, Maps::Resident).unwrap();
        assert_eq!(a, b);
    }
    assert_eq!(own.pipeline_count(), pipelines);
}

#[test]
fn controller_tracks_a_curved_reference() {
    // S-curve: 8 m/s, curvature +-0.04 1/m (lateral accel 2.6 m/s^2), 24 s, 20 Hz.
    let mut pts = Vec::new();
    let (mut x, mut y, mut h) = (0f32, 0f32, 0f32);
    let (v, dt) = (8.0f32, 0.05f32);
    for i in 0..=480 {
        let t = i as f32 * dt;
        pts.push([t, x, y, v, 0.0]);
        let k = 0.04 * (std::f32::consts::TAU * t / 12.0).sin().signum();
        h += v * k * dt;
        x += v * h.cos() * dt;
        y += v * h.sin() * dt;
    }
    let r = Reference { pts };
    let mut ctl = Controller::new(ControllerConfig::default(), Bicycle::default()).unwrap();
    let mut veh = Vehicle {
        speed: v,
        ..Vehicle::default()
    };
    let (max_e, rms) = ctl.track(&mut veh, &r, 22.0, 1.0);
    eprintln!("controller: max cross-track {max_e:.3} m, rms {rms:.3} m");
    assert!(max_e < 0.4, "max cross-track error {max_e} m");
    assert!(rms < 0.15, "rms cross-track error {rms} m");
    // It must actually have followed the curve (not stood still near the start).
    assert!(veh.x.hypot(veh.y) > 100.0, "{veh:?}");

    // Tracking a planned ten-state trajectory (a clothoid sample) at 10 Hz.
    let mut c = cfg(256);
    c.sampler.seed = 3;
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let maps = HostMaps::empty_road(c.cost.grid);
    let e = ego(8.0);
    p.plan(&e, &Route::arc(0.04, 3.5, 8.0), Maps::Host(&maps.data))
        .unwrap();
    let plan_traj = trajectory_row(p.trajectories().unwrap(), 1);
    let r = Reference::from_plan(&e, &plan_traj);
    let cfg10 = ControllerConfig {
        rate_hz: 10.0,
        ..ControllerConfig::default()
    };
    let mut ctl = Controller::new(cfg10, Bicycle::default()).unwrap();
    let mut veh = Vehicle {
        speed: 8.0,
        ..Vehicle::default()
    };
    let (max_e, _) = ctl.track(&mut veh, &r, 4.5, 0.0);
    eprintln!("controller on a plan at 10 Hz: max cross-track {max_e:.3} m");
    assert!(max_e < 0.3, "max cross-track error {max_e} m on the plan");
    assert!(
        Controller::new(
            ControllerConfig {
                rate_hz: 5.0,
                ..cfg10
            },
            Bicycle::default()
        )
        .is_err()
    );
}

/// The calibration specialises the packing: a planner refuses weights that read the maps
/// through another one, naming the setting, and keeps scoring with its own.
#[test]
fn a_planner_keeps_the_calibration_it_was_built_with() {
    let c = cfg(256);
    let mut p = Planner::new(gpu(), &c, &CostWeights::default()).unwrap();
    let other = CostWeights {
        calibration: Calibration::new([1.0, 4.0, 4.0, 8.0], "test").unwrap(),
        ..CostWeights::default()
    };
    let e = p.set_weights(&other).unwrap_err().to_string();
    assert!(e.contains("planner.calibration"), "{e}");
    // Behind a producer that packs with another calibration: refused when built.
    let mut g = GraphBuilder::for_gpu(gpu());
    let pm = PackedMaps::declare(
        &mut g,
        "packed",
        "flags",
        cost::pack_shape(&c.cost.grid),
        Calibration::IDENTITY,
    )
    .unwrap();
    let e = ivmp::plan::PlannerNodes::add_packed(&mut g, &pm, &c, &other)
        .err()
        .expect("a calibration mismatch is refused")
        .to_string();
    assert!(e.contains("planner.calibration"), "{e}");
    assert!(p.nodes().weights().calibration.is_identity());
    let w = CostWeights {
        w_route: 3.0,
        ..CostWeights::default()
    };
    p.set_weights(&w).unwrap();
    assert_eq!(p.nodes().weights().w_route, 3.0);
}
