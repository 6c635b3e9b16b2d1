//! Episode rules of the closed-loop benchmark on scripted drivers: a stop times out, a hard
//! turn leaves the road, driving blind into traffic collides; results are deterministic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use ivmp::eval::drive::{Driver, Policy, episode_in};
use ivmp::model::config::ModelConfig;
use ivmp::plan::{State, Trajectory};
use ivmp::sim::WorldParams;
use ivmp::sim::town::TownFamily;

fn fixed(speed: f32, curvature: f32) -> Trajectory {
    let mut states = [State::default(); 10];
    let (mut x, mut y, mut h) = (0f32, 0f32, 0f32);
    for s in states.iter_mut() {
        let ds = speed * 0.5;
        h += curvature * ds;
        x += ds * h.cos();
        y += ds * h.sin();
        *s = State {
            x,
            y,
            heading: h,
            curvature,
            speed,
            accel: 0.0,
        };
    }
    Trajectory { states }
}

fn run(policy: Policy, seed: u64, density: f32) -> ivmp::eval::drive::EpisodeResult {
    let cfg = ModelConfig::small();
    let mut d = Driver::new(policy, &cfg, seed).unwrap();
    episode_in(
        &mut d,
        seed,
        WorldParams::new(seed, TownFamily::Grid, density),
    )
    .unwrap()
}

#[test]
fn a_car_that_stops_times_out() {
    let r = run(Policy::Fixed(Box::new(fixed(0.0, 0.0))), 3, 0.0);
    assert_eq!(r.reason, "timeout", "{r:?}");
    assert!(!r.success);
}

#[test]
fn the_expert_reaches_the_goal_in_time() {
    // The benchmark's goal must be reachable: the privileged expert gets there well inside the
    // timeout in seen and unseen towns with the benchmark's traffic.
    use ivmp::eval::drive::{TIMEOUT, episode, family};
    let mut d = Driver::new(Policy::Expert, &ModelConfig::small(), 1).unwrap();
    for (seed, towns) in [(1000, "seen"), (1001, "seen"), (1000, "unseen")] {
        let r = episode(&mut d, seed, family(towns, seed)).unwrap();
        assert!(
            r.success && r.reason == "goal",
            "{towns} seed {seed}: {r:?}"
        );
        assert!(r.seconds < TIMEOUT, "{r:?}");
        assert!(r.right_lane_rate > 0.9, "{r:?}");
    }
}

#[test]
fn a_hard_turn_leaves_the_road() {
    // To the right: the road edge (lane + shoulder) is nearer than the 4 m route deviation.
    let r = run(Policy::Fixed(Box::new(fixed(8.0, -0.25))), 3, 0.0);
    assert_eq!(r.reason, "off_road", "{r:?}");
}

#[test]
fn driving_blind_into_dense_traffic_collides_deterministically() {
    // Straight at 12 m/s ignoring everything; seeds picked so a collision comes before the
    // first turn. The same seed gives the same result twice.
    let mut found = None;
    for seed in 0..12u64 {
        let r = run(Policy::Fixed(Box::new(fixed(12.0, 0.0))), seed, 1.5);
        if r.reason == "collision" {
            found = Some((seed, r));
            break;
        }
    }
    let (seed, r) = found.expect("some seed collides");
    let again = run(Policy::Fixed(Box::new(fixed(12.0, 0.0))), seed, 1.5);
    assert_eq!(
        (r.reason.as_str(), r.seconds),
        (again.reason.as_str(), again.seconds)
    );
}

#[test]
fn merge_combines_shards_and_refuses_mixed_benchmarks() {
    use ivmp::eval::drive::{DriveReport, EpisodeResult};
    let ep = |seed: u64, success: bool| EpisodeResult {
        seed,
        family: "Grid".into(),
        success,
        reason: if success { "goal" } else { "collision" }.into(),
        seconds: 10.0,
        right_lane_rate: 0.5,
        ..Default::default()
    };
    let shard = |variant: &str, towns: &str, eps: Vec<EpisodeResult>| {
        DriveReport::from_results(variant, towns, eps)
    };
    let a = shard("ivmp-s", "seen", vec![ep(0, true), ep(2, false)]);
    let b = shard("ivmp-s", "seen", vec![ep(1, false), ep(2, false)]);
    let m = DriveReport::merge(vec![a.clone(), b]).unwrap();
    assert_eq!(m.episodes, 3, "the shared seed 2 counts once");
    assert!((m.success_rate - 1.0 / 3.0).abs() < 1e-6);
    assert_eq!(m.failures.get("collision"), Some(&2));
    let other = shard("ivmp-t", "seen", vec![ep(1, true)]);
    let e = DriveReport::merge(vec![a.clone(), other]).unwrap_err();
    assert!(e.to_string().contains("ivmp-t"), "{e}");
    let unseen = shard("ivmp-s", "unseen", vec![ep(1, true)]);
    assert!(DriveReport::merge(vec![a.clone(), unseen]).is_err());
    let clash = shard("ivmp-s", "seen", vec![ep(0, false)]);
    let e = DriveReport::merge(vec![a, clash]).unwrap_err();
    assert!(e.to_string().contains("seed 0"), "{e}");
    assert!(DriveReport::merge(Vec::new()).is_err());
}

#[test]
fn latency_bench_times_every_variant_on_the_same_frames() {
    use ivmp::eval::latency;
    use ivmp::model::arch::Variant;
    use ivmp::model::weights::Weights;
    let cfg = ModelConfig::small();
    let ws = || {
        vec![
            Weights::random(&cfg, Variant::Student, 1),
            Weights::random(&cfg, Variant::Teacher, 1),
        ]
    };
    let e = latency::run(Default::default(), ws(), 0, 1, false, |_| {}).unwrap_err();
    assert!(e.to_string().contains("frames"), "{e}");
    let e = latency::run(Default::default(), Vec::new(), 2, 1, false, |_| {}).unwrap_err();
    assert!(e.to_string().contains("weights"), "{e}");
    let mut frames = 0;
    // Profiled: every node of each variant's graph gets a GPU time (lavapipe has timestamps).
    let r = latency::run(Default::default(), ws(), 2, 1, true, |n| frames = n).unwrap();
    assert_eq!(r.frames, 2);
    assert_eq!(
        frames,
        latency::WARMUP + 2,
        "warm-up frames are driven, not timed"
    );
    let names: Vec<&str> = r.rows.iter().map(|r| r.variant.as_str()).collect();
    assert_eq!(names, ["ivmp-s", "ivmp-t"]);
    for row in &r.rows {
        assert!(
            row.median_ms > 0.0 && row.p90_ms >= row.median_ms,
            "{row:?}"
        );
        let p = row.profile.as_ref().expect("profiled");
        assert!(p.nodes.len() > 20, "{} nodes", p.nodes.len());
        assert!(p.nodes.windows(2).all(|w| w[0].median_ms >= w[1].median_ms));
        let total = p.phases.iter().find(|x| x.0 == "step total").unwrap().1;
        let gpu = p.phases.iter().find(|x| x.0.starts_with("gpu")).unwrap().1;
        assert!(gpu > 0.0 && gpu <= total, "gpu {gpu} of {total} ms");
    }
    let t = &r.rows[1].profile.as_ref().unwrap().kernels;
    assert!(
        t.iter().any(|k| k.0 == "FlowSolve"),
        "the teacher's profile shows its flow estimator: {t:?}"
    );
}
