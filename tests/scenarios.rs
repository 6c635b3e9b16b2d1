//! The closed-loop scenario suite (`ivmp drive --scenario`): every scenario is deterministic for
//! a seed, its event happens, and the privileged expert passes it; the safety metrics (time to
//! collision, footprint distance) on hand-made cases; the blackout reaches the cameras.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "common/png.rs"]
mod png;

use ivmp::eval::drive::{DriveReport, Driver, Policy, run_scenario};
use ivmp::model::config::ModelConfig;
use ivmp::sim::agents::{AgentKind, AgentState, footprint_distance, time_to_collision};
use ivmp::sim::town::TownFamily;
use ivmp::sim::{Scenario, ScenarioKind};

fn expert(kind: ScenarioKind, episodes: usize, seed: u64, towns: &str) -> DriveReport {
    let mut d = Driver::new(Policy::Expert, &ModelConfig::small(), seed).unwrap();
    run_scenario(&mut d, "expert", towns, kind, episodes, seed, (0, 1), None).unwrap()
}

#[test]
fn every_scenario_is_deterministic_for_a_seed() {
    for kind in ScenarioKind::ALL {
        let a = serde_json::to_string(&expert(kind, 2, 4000, "seen")).unwrap();
        let b = serde_json::to_string(&expert(kind, 2, 4000, "seen")).unwrap();
        assert_eq!(a, b, "{kind}: two runs differ");
    }
}

#[test]
fn the_expert_passes_every_scenario_and_its_event_happens() {
    for kind in ScenarioKind::ALL {
        for towns in ["seen", "unseen"] {
            let r = expert(kind, 3, 4100, towns);
            assert_eq!(r.scenario, kind.name());
            for e in &r.results {
                assert!(e.success, "{kind} in {towns} towns, seed {}: {e:?}", e.seed);
                assert_eq!(e.scenario, kind.name());
                let scripted =
                    !matches!(kind, ScenarioKind::NightFog | ScenarioKind::CameraBlackout);
                // The event is triggered while the policy drives, not during the history.
                assert_eq!(
                    e.event_seconds.is_some_and(|t| t >= 0.0),
                    scripted,
                    "{kind} seed {}: event at {:?}",
                    e.seed,
                    e.event_seconds
                );
            }
        }
    }
}

#[test]
fn scripted_agents_are_in_the_world_and_ids_stay_sorted() {
    let w = Scenario::world(ScenarioKind::PedestrianCrossing, 7, TownFamily::Grid).unwrap();
    let agents = w.agents();
    assert!(agents.windows(2).all(|p| p[0].id < p[1].id));
    let scripted: Vec<_> = agents.iter().filter(|a| a.id >= 10_000).collect();
    assert_eq!(scripted.len(), 2, "the parked car and the pedestrian");
    assert!(scripted.iter().any(|a| a.kind == AgentKind::Pedestrian));
    // The ego sees them: its snapshot (what the renderer and labels use) holds them.
    let s = w.snapshot();
    assert!(s.find(10_000).is_some() && s.find(10_001).is_some());
}

#[test]
fn the_blackout_darkens_the_front_camera_only_inside_its_window() {
    let mut w = Scenario::world(ScenarioKind::CameraBlackout, 3, TownFamily::Grid).unwrap();
    let cfg = ModelConfig::small();
    let d = Driver::new(Policy::Expert, &cfg, 3).unwrap();
    let (a, b) = w.scenario.as_ref().unwrap().blackout.unwrap();
    w.step((a - 0.5) as f32, None);
    let before = d.cameras(&w);
    assert!(before[0].rgb.iter().any(|&v| v > 0), "before the window");
    w.step(1.0, None);
    assert!(w.time >= a && w.time < b);
    let during = d.cameras(&w);
    assert!(during[0].rgb.iter().all(|&v| v == 0), "CAM_FRONT is black");
    assert!(during[1..].iter().all(|f| f.rgb.iter().any(|&v| v > 0)));
    w.step((b - w.time) as f32 + 0.1, None);
    assert!(d.cameras(&w)[0].rgb.iter().any(|&v| v > 0), "recovered");
}

fn car(x: f32, y: f32, yaw: f32, speed: f32) -> AgentState {
    AgentState {
        id: 1,
        kind: AgentKind::Car,
        x,
        y,
        yaw,
        length: 4.0,
        width: 2.0,
        height: 1.5,
        speed,
        parked: false,
        color: [0; 3],
    }
}

#[test]
fn time_to_collision_and_distance_on_hand_made_cases() {
    // Head-on, centres 10 m apart, 5 m/s each: the fronts (6 m apart) meet after 0.6 s.
    let a = car(0.0, 0.0, 0.0, 5.0);
    let b = car(10.0, 0.0, std::f32::consts::PI, 5.0);
    let t = time_to_collision(&a, &b, 5.0, 0.1).unwrap();
    assert!((t - 0.6).abs() < 0.051, "{t}");
    assert!((footprint_distance(&a, &b) - 6.0).abs() < 1e-4);
    // Side by side in parallel lanes at the same speed: 1.5 m apart, never colliding.
    let c = car(0.0, 3.5, 0.0, 5.0);
    assert!(time_to_collision(&a, &c, 5.0, 0.1).is_none());
    assert!((footprint_distance(&a, &c) - 1.5).abs() < 1e-4);
    // Overlapping now: TTC and distance 0.
    let d = car(1.0, 0.5, 0.3, 0.0);
    assert_eq!(time_to_collision(&a, &d, 5.0, 0.1), Some(0.0));
    assert_eq!(footprint_distance(&a, &d), 0.0);
    // Diagonal corner to corner: (3, 3) from the corner (2, 1) of a to the corner (5, 4) of b.
    let e = car(7.0, 5.0, 0.0, 0.0);
    assert!((footprint_distance(&a, &e) - 18f32.sqrt()).abs() < 1e-4);
}

#[test]
fn merging_shards_of_different_scenarios_is_an_error() {
    let a = expert(ScenarioKind::LeadBraking, 1, 10, "seen");
    let b = expert(ScenarioKind::CutIn, 1, 11, "seen");
    let e = DriveReport::merge(vec![a.clone(), b])
        .unwrap_err()
        .to_string();
    assert!(e.contains("lead-braking") && e.contains("cut-in"), "{e}");
    let m = DriveReport::merge(vec![a.clone(), a]).unwrap();
    assert_eq!(m.episodes, 1);
}

#[test]
fn the_critical_moment_picture_reads_back_with_an_independent_png_reader() {
    use ivmp::eval::drive::CriticalMoment;
    let grid = ModelConfig::small().output;
    let n = 11 * grid.rows * grid.cols * 8;
    let mut rng = ivmp::util::Rng::new(5);
    let (w, h) = (176usize, 64usize);
    let c = CriticalMoment {
        seconds: 4.5,
        min_ttc: Some(1.2),
        min_distance: Some(0.8),
        grid,
        out: ivmp::engine::StepOutput {
            maps: rng.vec(n, 0.0, 1.0),
            ..Default::default()
        },
        labels: (0..11 * grid.rows * grid.cols)
            .map(|_| rng.int(0, 15) as u8)
            .collect(),
        route_ego: vec![[0.0, 0.0], [20.0, 1.0]],
        front: (
            w,
            h,
            (0..w * h * 3).map(|_| rng.int(0, 255) as u8).collect(),
        ),
    };
    let dir = std::env::temp_dir().join(format!("ivmp-critical-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("strip.png");
    ivmp::eval::demo::save_critical(&c, &p).unwrap();
    let want = ivmp::eval::demo::critical_strip(&c);
    let got = png::read(&p);
    assert_eq!(
        (got.width, got.height),
        (want.width() as usize, want.height() as usize)
    );
    assert_eq!((got.bit_depth, got.channels), (8, 3));
    let want: Vec<u16> = want.as_raw().iter().map(|&v| v as u16).collect();
    assert_eq!(got.samples, want);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn scenario_reports_read_back_as_written() {
    let a = expert(ScenarioKind::StalledVehicle, 1, 20, "seen");
    let b = expert(ScenarioKind::NightFog, 1, 21, "unseen");
    let dir = std::env::temp_dir().join(format!("ivmp-scen-json-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (one, list) = (dir.join("one.json"), dir.join("list.json"));
    std::fs::write(&one, serde_json::to_string_pretty(&a).unwrap()).unwrap();
    std::fs::write(
        &list,
        serde_json::to_string_pretty(&vec![a.clone(), b.clone()]).unwrap(),
    )
    .unwrap();
    let r1 = ivmp::eval::drive::read_reports(&one).unwrap();
    let r2 = ivmp::eval::drive::read_reports(&list).unwrap();
    let js = |r: &DriveReport| serde_json::to_string(r).unwrap();
    assert_eq!(r1.iter().map(js).collect::<Vec<_>>(), vec![js(&a)]);
    assert_eq!(r2.iter().map(js).collect::<Vec<_>>(), vec![js(&a), js(&b)]);
    // A generic JSON reader sees the fields the issue names, per episode.
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&list).unwrap()).unwrap();
    let e = &v[0]["results"][0];
    for k in [
        "reason",
        "min_ttc",
        "min_distance",
        "hard_brakes",
        "fallbacks",
        "scenario",
    ] {
        assert!(e.get(k).is_some(), "episode field {k} missing: {e}");
    }
    assert_eq!(v[1]["scenario"], "night-fog");
    assert!(ivmp::eval::drive::read_reports(&dir.join("missing.json")).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}
