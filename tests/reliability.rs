//! Reliability of the embedding API (issue 10): every malformed input is a typed error naming
//! the field and leaves the engine's state untouched; the dropped-camera policy (reuse once,
//! then the flagged safe stop); injected device faults surface as errors and `recover` brings
//! the engine back; the same frames give the same output hashes in separate processes.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use ivmp::engine::{EgoMotion, Engine, Fault, Frame, StepOutput, camera_images};
use ivmp::geometry::Se2;
use ivmp::model::config::ModelConfig;
use ivmp::plan::fallback::FallbackReason;
use ivmp::plan::route::Route;
use ivmp::util::Rng;

fn engine() -> Engine {
    common::engine(11)
}

/// Seeded random RGB8 images of frame `k` for the six cameras.
fn images(k: usize) -> Vec<Vec<u8>> {
    let cfg = ModelConfig::small();
    let mut r = Rng::new(100 + k as u64);
    (0..6)
        .map(|_| {
            (0..cfg.image_w * cfg.image_h * 3)
                .map(|_| (r.next_u64() & 0xff) as u8)
                .collect()
        })
        .collect()
}

fn frame<'a>(imgs: &'a [Vec<u8>], k: usize, route: &'a Route) -> Frame<'a> {
    Frame {
        images: std::array::from_fn(|c| imgs[c].as_slice()),
        stamp: k as f64 * 0.5,
        ego_pose: Se2 {
            x: k as f32 * 4.0,
            y: 0.1 * k as f32,
            yaw: 0.01 * k as f32,
        },
        ego: EgoMotion::at_speed(8.0),
        route,
    }
}

fn same(a: &StepOutput, b: &StepOutput, what: &str) {
    assert!(
        a.maps
            .iter()
            .zip(&b.maps)
            .all(|(x, y)| x.to_bits() == y.to_bits()),
        "{what}: maps differ"
    );
    assert_eq!(a.plan, b.plan, "{what}: plans differ");
    assert_eq!(a.fallback, b.fallback, "{what}: fallbacks differ");
}

fn err(e: &mut Engine, f: &Frame) -> String {
    e.step(f)
        .expect_err("bad input must be refused")
        .to_string()
}

#[test]
fn every_malformed_input_is_a_named_error_and_leaves_the_state_untouched() {
    let route = Route::straight(3.5, 1, 1, 10.0);
    let frames: Vec<Vec<Vec<u8>>> = (0..4).map(images).collect();
    let mut e = engine();
    let mut reference = engine();
    for (k, imgs) in frames.iter().enumerate().take(2) {
        e.step(&frame(imgs, k, &route)).unwrap();
        reference.step(&frame(imgs, k, &route)).unwrap();
    }
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);

    // Camera count (slices from a dynamic source).
    let five: Vec<&[u8]> = frames[2][..5].iter().map(|v| v.as_slice()).collect();
    let m = camera_images(&five).unwrap_err().to_string();
    assert!(
        m.contains("expected 6 cameras") && m.contains("found 5"),
        "{m}"
    );
    // Image sizes: a wrong byte count for the engine's image size, an image one row longer.
    let long = vec![7u8; w * (h + 1) * 3];
    let mut f = frame(&frames[2], 2, &route);
    f.images[0] = &long;
    let m = err(&mut e, &f);
    assert!(
        m.contains("CAM_FRONT") && m.contains(&format!("{w}x{h}")),
        "{m}"
    );
    let short = vec![7u8; w * h * 3 - 3];
    let mut f = frame(&frames[2], 2, &route);
    f.images[2] = &short;
    let m = err(&mut e, &f);
    assert!(m.contains("CAM_FRONT_RIGHT") && m.contains("bytes"), "{m}");
    // Stamps: non-finite, equal to the last, going back.
    for s in [f64::NAN, f64::INFINITY, 0.5, 0.2] {
        let mut f = frame(&frames[2], 2, &route);
        f.stamp = s;
        let m = err(&mut e, &f);
        assert!(m.contains("stamp"), "{s}: {m}");
    }
    // Poses: non-finite, and a jump no vehicle makes in 0.5 s.
    let mut f = frame(&frames[2], 2, &route);
    f.ego_pose.yaw = f32::NAN;
    assert!(err(&mut e, &f).contains("ego_pose"));
    let mut f = frame(&frames[2], 2, &route);
    f.ego_pose.x = 500.0;
    let m = err(&mut e, &f);
    assert!(m.contains("ego_pose") && m.contains("reset()"), "{m}");
    // Ego motion: non-finite, out of physical range.
    type Spoil = fn(&mut EgoMotion);
    let cases: [(&str, Spoil); 6] = [
        ("ego", |s| s.speed = f32::NAN),
        ("ego", |s| s.curvature = f32::INFINITY),
        ("ego.speed", |s| s.speed = 120.0),
        ("ego.speed", |s| s.speed = -30.0),
        ("ego.accel", |s| s.accel = 45.0),
        ("ego.curvature", |s| s.curvature = 3.0),
    ];
    for (field, bad) in cases {
        let mut f = frame(&frames[2], 2, &route);
        bad(&mut f.ego);
        let m = err(&mut e, &f);
        assert!(m.contains(field), "{field}: {m}");
    }
    // Route: fewer than two points, a non-finite point, a zero lane width.
    let one = Route {
        centre: vec![[0.0, 0.0]],
        ..route.clone()
    };
    let nan = Route {
        centre: vec![[0.0, 0.0], [f32::NAN, 1.0], [20.0, 0.0]],
        ..route.clone()
    };
    let narrow = Route {
        lane_width: 0.0,
        ..route.clone()
    };
    assert!(err(&mut e, &frame(&frames[2], 2, &one)).contains("route"));
    assert!(err(&mut e, &frame(&frames[2], 2, &nan)).contains("route"));
    assert!(err(&mut e, &frame(&frames[2], 2, &narrow)).contains("route.lane_width"));

    // None of that touched the state: the next frames equal those of an engine that never saw
    // the bad input, bit for bit.
    for (k, imgs) in frames.iter().enumerate().skip(2) {
        let a = e.step(&frame(imgs, k, &route)).unwrap();
        let b = reference.step(&frame(imgs, k, &route)).unwrap();
        same(&a, &b, &format!("frame {k}"));
    }
}

#[test]
fn a_dropped_camera_frame_reuses_the_last_image_once_then_stops_safely() {
    let route = Route::straight(3.5, 1, 1, 10.0);
    let frames: Vec<Vec<Vec<u8>>> = (0..5).map(images).collect();
    let mut e = engine();
    let mut reference = engine();

    // Nothing to reuse on the very first frame: an error naming the camera.
    let mut f = frame(&frames[0], 0, &route);
    f.images[3] = &[];
    let m = err(&mut e, &f);
    assert!(m.contains("CAM_BACK") && m.contains("dropped"), "{m}");

    for (k, imgs) in frames.iter().enumerate().take(2) {
        e.step(&frame(imgs, k, &route)).unwrap();
        reference.step(&frame(imgs, k, &route)).unwrap();
    }
    // Frame 2: CAM_BACK drops. The engine must see frame 1's CAM_BACK image instead.
    let mut f = frame(&frames[2], 2, &route);
    f.images[3] = &[];
    let a = e.step(&f).unwrap();
    let mut patched = frames[2].clone();
    patched[3] = frames[1][3].clone();
    let b = reference.step(&frame(&patched, 2, &route)).unwrap();
    same(&a, &b, "one drop reuses the last image");
    assert_eq!(a.reused_cameras, vec!["CAM_BACK".to_string()]);
    assert!(b.reused_cameras.is_empty());

    // Frame 3: a second drop in a row gives the flagged safe stop.
    let mut f = frame(&frames[3], 3, &route);
    f.images[3] = &[];
    let a = e.step(&f).unwrap();
    let mut patched = frames[3].clone();
    patched[3] = frames[1][3].clone();
    let b = reference.step(&frame(&patched, 3, &route)).unwrap();
    let reason = a.fallback.expect("a second drop must stop");
    assert_eq!(
        reason,
        FallbackReason::CameraDropped {
            camera: 3,
            frames: 2
        }
    );
    assert!(
        a.maps
            .iter()
            .zip(&b.maps)
            .all(|(x, y)| x.to_bits() == y.to_bits())
    );
    // The safe stop decelerates to standstill and is not the argmin the reference drove
    // (unless the reference fell back too).
    let v = a.plan.states.map(|s| s.speed);
    assert!(v.windows(2).all(|p| p[1] <= p[0] + 1e-4), "{v:?}");
    assert!(v[9] < 8.0, "{v:?}");
    if b.fallback.is_none() {
        assert_eq!(
            a.top_k[0].trajectory, b.plan,
            "the argmin heads the runners-up"
        );
    }

    // Frame 4: the camera is back, so is normal planning (no CameraDropped).
    let a = e.step(&frame(&frames[4], 4, &route)).unwrap();
    assert!(a.reused_cameras.is_empty());
    assert!(
        !matches!(a.fallback, Some(FallbackReason::CameraDropped { .. })),
        "the policy must clear once the camera delivers"
    );
}

#[test]
fn injected_device_faults_surface_as_errors_and_recover_rebuilds_the_engine() {
    let route = Route::straight(3.5, 1, 1, 10.0);
    let frames: Vec<Vec<Vec<u8>>> = (0..3).map(images).collect();
    let mut fresh = engine();
    let want = fresh.step(&frame(&frames[0], 0, &route)).unwrap();
    for fault in [Fault::MapFailure, Fault::DeviceLost] {
        let mut e = engine();
        e.step(&frame(&frames[0], 0, &route)).unwrap();
        e.inject_fault(fault);
        let m = err(&mut e, &frame(&frames[1], 1, &route));
        assert!(m.contains("GPU error"), "{fault:?}: {m}");
        assert!(e.failure().is_some(), "{fault:?}");
        // Refused until recovered, with a message that says what to do.
        let m = err(&mut e, &frame(&frames[2], 2, &route));
        assert!(m.contains("recover()"), "{fault:?}: {m}");
        e.recover().unwrap();
        assert!(e.failure().is_none());
        // History starts again: the first frame after recovery equals a fresh engine's.
        let got = e.step(&frame(&frames[0], 0, &route)).unwrap();
        same(&got, &want, &format!("{fault:?}: after recover"));
        e.step(&frame(&frames[1], 1, &route)).unwrap();
    }
}

#[test]
fn two_processes_give_identical_output_hashes_for_every_frame() {
    let dir = std::env::temp_dir().join(format!("ivmp-det-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let run = |name: &str| -> (String, serde_json::Value) {
        let path = dir.join(name);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_ivmp"))
            .args(["bench", "soak", "--frames", "6", "--json", "--hashes"])
            .arg(&path)
            .output()
            .expect("running ivmp");
        assert!(
            out.status.success(),
            "ivmp bench soak failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (std::fs::read_to_string(&path).unwrap(), report)
    };
    let (a, ra) = run("a.txt");
    let (b, rb) = run("b.txt");
    assert_eq!(a.lines().count(), 6, "{a}");
    assert_eq!(a, b, "per-frame hashes differ between processes");
    assert_eq!(ra["errors"], 0);
    assert_eq!(ra["last_hash"], rb["last_hash"]);
    // Trimming only hands pages back: the trimmed resident set is never above the raw one.
    let (raw, trimmed) = (
        ra["rss_between_episodes_final_kib"].as_u64().unwrap(),
        ra["rss_trimmed_between_episodes_final_kib"]
            .as_u64()
            .unwrap(),
    );
    assert!(
        trimmed > 0 && trimmed <= raw,
        "trimmed {trimmed} KiB vs raw {raw} KiB"
    );
    // `ivmp info` names the same embedded weights hash the soak ran.
    let info = std::process::Command::new(env!("CARGO_BIN_EXE_ivmp"))
        .args(["info", "--json"])
        .output()
        .unwrap();
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(info["embedded_weights"]["hash"], ra["weights_hash"]);
    let _ = std::fs::remove_dir_all(&dir);
}
