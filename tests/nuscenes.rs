//! nuScenes import/export (release mode, CPU only): a tiny world split is exported in the
//! nuScenes schema and imported back; the samples must match (labels within one cell, poses
//! within 1e-4), every table must follow the published schema with every foreign key
//! resolving, and each broken input must give the typed error naming what is wrong while
//! leaving no output behind.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ivmp::Error;
use ivmp::data::nuscenes::{self, ExportOptions, ImportOptions, Tables, import::MapLayers};
use ivmp::data::{self, Dataset, GenOptions, Split};
use serde_json::Value;

const VERSION: &str = "v1.0-ivmp";

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ivmp_nusc_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// (world data set, its nuScenes export), made once per test binary.
fn fixture() -> &'static (PathBuf, PathBuf) {
    static F: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    F.get_or_init(|| {
        let world = tmp("world");
        let opt = GenOptions {
            samples_per_drive: 3,
            ..GenOptions::default()
        };
        // Two drives (3 + 1 samples) so that scenes, logs and maps are more than one.
        data::generate(&world, Split::Test, 4, 5, &opt, |_| {}).unwrap();
        let ns = tmp("export");
        nuscenes::export(&world, &ns, &ExportOptions::default(), |_, _| {}).unwrap();
        (world, ns)
    })
}

fn import_opts() -> ImportOptions {
    ImportOptions {
        version: VERSION.into(),
        split: Split::Test,
        ..ImportOptions::default()
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

fn wrap(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}

/// Cells of `a` (one class, one step) with no cell of `b` within one cell (Chebyshev).
fn unmatched(a: &[u8], b: &[u8], rows: usize, cols: usize) -> usize {
    let mut n = 0;
    for r in 0..rows {
        for q in 0..cols {
            if a[r * cols + q] == 0 {
                continue;
            }
            let mut ok = false;
            for dr in -1i64..=1 {
                for dq in -1i64..=1 {
                    let (rr, qq) = (r as i64 + dr, q as i64 + dq);
                    if rr >= 0
                        && qq >= 0
                        && (rr as usize) < rows
                        && (qq as usize) < cols
                        && b[rr as usize * cols + qq as usize] != 0
                    {
                        ok = true;
                    }
                }
            }
            n += (!ok) as usize;
        }
    }
    n
}

/// Distance from p to a polyline.
fn dist_to(p: [f32; 2], line: &[[f32; 2]]) -> f32 {
    let mut best = f32::MAX;
    for w in line.windows(2) {
        let (a, b) = (w[0], w[1]);
        let d = [b[0] - a[0], b[1] - a[1]];
        let l2 = d[0] * d[0] + d[1] * d[1];
        let t = if l2 > 0.0 {
            (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        best = best.min((p[0] - a[0] - t * d[0]).hypot(p[1] - a[1] - t * d[1]));
    }
    best
}

#[test]
fn round_trip_gives_the_same_samples() {
    let (world, ns) = fixture();
    let back = tmp("roundtrip");
    let sum = nuscenes::import(ns, &back, &import_opts(), |_, _| {}).unwrap();
    let a = Dataset::open(world).unwrap();
    let b = Dataset::open(&back).unwrap();
    data::check(&back).unwrap();
    assert_eq!(sum.samples, a.meta.samples);
    assert_eq!(b.meta.samples, a.meta.samples);
    assert_eq!(b.num_sequences(), a.num_sequences());
    assert!(!sum.resized);
    // Every frame is a key frame; those that are no t0 are skipped (4 + 10 per drive).
    assert_eq!(sum.skipped_samples, 14 * a.num_sequences());
    // The rig comes back exactly (up to f32 through f64).
    for (ca, cb) in a.rig.cameras.iter().zip(&b.rig.cameras) {
        let (ka, kb) = (ca.intrinsics, cb.intrinsics);
        for (x, y) in [
            (ka.fx, kb.fx),
            (ka.fy, kb.fy),
            (ka.cx, kb.cx),
            (ka.cy, kb.cy),
        ] {
            assert!(
                (x - y).abs() < 1e-4,
                "{}: intrinsics {ka:?} vs {kb:?}",
                ca.name
            );
        }
        for i in 0..3 {
            let (x, y) = (ca.extrinsics.translation[i], cb.extrinsics.translation[i]);
            assert!((x - y).abs() < 1e-4, "{}: translation", ca.name);
        }
        for i in 0..4 {
            let (x, y) = (ca.extrinsics.rotation[i], cb.extrinsics.rotation[i]);
            assert!((x - y).abs() < 1e-6, "{}: rotation", ca.name);
        }
    }
    let (mut worst_pose, mut worst_speed, mut worst_route) = (0f32, 0f32, 0f32);
    // Per class: cells set in the world's labels, and cells that differ at all.
    let (mut set, mut differ) = ([0usize; 4], [0usize; 4]);
    for i in 0..a.num_sequences() {
        let (sa, sb) = (a.sequence(i).unwrap(), b.sequence(i).unwrap());
        assert_eq!(sa.meta.samples, sb.meta.samples);
        assert_eq!(sa.meta.frames.len(), sb.meta.frames.len());
        for (fa, fb) in sa.meta.frames.iter().zip(&sb.meta.frames) {
            // Agents: every annotated one is a world agent at the same place.
            for ag in &fb.agents {
                let m = fa
                    .agents
                    .iter()
                    .map(|o| (o.x - ag.x).hypot(o.y - ag.y))
                    .fold(f32::MAX, f32::min);
                assert!(m < 1e-4, "annotated agent {ag:?} is not a world agent");
            }
        }
        for j in 0..sa.num_samples() {
            let (x, y) = (sa.sample(j).unwrap(), sb.sample(j).unwrap());
            assert_eq!(x.images, y.images, "seq {i} sample {j}: images differ");
            for (p, q) in x.past_poses.iter().zip(&y.past_poses) {
                let e = (p.x - q.x)
                    .abs()
                    .max((p.y - q.y).abs())
                    .max(wrap(p.yaw - q.yaw).abs());
                worst_pose = worst_pose.max(e);
            }
            for (p, q) in x.future.iter().zip(&y.future) {
                let e = (p[0] - q[0])
                    .abs()
                    .max((p[1] - q[1]).abs())
                    .max(wrap(p[2] - q[2]).abs());
                worst_pose = worst_pose.max(e);
                worst_speed = worst_speed.max((p[4] - q[4]).abs());
            }
            // The route comes back as the ego's own path: on the world's route.
            for p in &y.route {
                worst_route = worst_route.max(dist_to(*p, &x.route));
            }
            let (la, lb) = (&x.labels, &y.labels);
            assert_eq!((la.steps, la.rows, la.cols), (lb.steps, lb.rows, lb.cols));
            for step in 0..la.steps {
                for class in 0..4 {
                    let (ma, mb) = (la.mask(step, class), lb.mask(step, class));
                    set[class] += ma.iter().filter(|v| **v != 0).count();
                    differ[class] += ma.iter().zip(&mb).filter(|(p, q)| p != q).count();
                    let bad = unmatched(&ma, &mb, la.rows, la.cols)
                        + unmatched(&mb, &ma, la.rows, la.cols);
                    assert_eq!(
                        bad, 0,
                        "seq {i} sample {j} step {step} class {class}: {bad} cells not within one cell"
                    );
                }
            }
        }
    }
    println!(
        "round trip: worst pose error {worst_pose:e}, worst speed error {worst_speed:.3} m/s, route off by {worst_route:.3} m; label cells set per class {set:?}, differing {differ:?}"
    );
    // Every class is exercised (the fixture has traffic and pedestrians in view).
    assert!(set.iter().all(|n| *n > 0), "a class never appears: {set:?}");
    assert!(worst_pose < 1e-4, "poses differ by {worst_pose}");
    // Speed by finite differences over 2 Hz key frames: close to the world's, not equal.
    assert!(worst_speed < 1.5, "speed differs by {worst_speed} m/s");
    assert!(
        worst_route < 1.0,
        "route is {worst_route} m off the world's"
    );
    let _ = std::fs::remove_dir_all(&back);
}

fn load(ns: &Path) -> Tables {
    nuscenes::load_tables(ns, VERSION).unwrap()
}

#[test]
fn every_foreign_key_resolves() {
    let (world, ns) = fixture();
    let t = load(ns);
    nuscenes::check_foreign_keys(&t).unwrap();
    let ds = Dataset::open(world).unwrap();
    assert_eq!(t.scene.len(), ds.num_sequences());
    assert_eq!(t.log.len(), t.scene.len());
    assert_eq!(t.map.len(), t.log.len());
    // Chains: scene -> samples, instance -> annotations, sample_data per channel.
    for sc in &t.scene {
        let mut tok = sc.first_sample_token.clone();
        let mut n = 1;
        loop {
            let s = t.sample.iter().find(|s| s.token == tok).unwrap();
            assert_eq!(s.scene_token, sc.token);
            if s.next.is_empty() {
                break;
            }
            let nx = t.sample.iter().find(|x| x.token == s.next).unwrap();
            assert_eq!(nx.prev, s.token);
            assert!(nx.timestamp > s.timestamp);
            tok = s.next.clone();
            n += 1;
        }
        assert_eq!(tok, sc.last_sample_token);
        assert_eq!(n, sc.nbr_samples);
    }
    for inst in &t.instance {
        let mut tok = inst.first_annotation_token.clone();
        let mut n = 1;
        loop {
            let a = t.sample_annotation.iter().find(|a| a.token == tok).unwrap();
            assert_eq!(a.instance_token, inst.token);
            if a.next.is_empty() {
                break;
            }
            tok = a.next.clone();
            n += 1;
        }
        assert_eq!(tok, inst.last_annotation_token);
        assert_eq!(n, inst.nbr_annotations);
    }
    for sd in &t.sample_data {
        if !sd.next.is_empty() {
            let nx = t.sample_data.iter().find(|x| x.token == sd.next).unwrap();
            assert_eq!(nx.prev, sd.token);
            assert_eq!(nx.calibrated_sensor_token, sd.calibrated_sensor_token);
        }
        assert!(ns.join(&sd.filename).is_file(), "{} missing", sd.filename);
    }
    for m in &t.map {
        assert!(ns.join(&m.filename).is_file(), "{} missing", m.filename);
    }
    // The map expansion of every log's location loads with all its tokens resolving.
    for l in &t.log {
        let p = ns
            .join("maps/expansion")
            .join(format!("{}.json", l.location));
        let m = MapLayers::load(&p).unwrap();
        assert!(!m.drivable.is_empty() && !m.dividers.is_empty());
    }
}

fn is_token(v: &Value) -> bool {
    v.as_str()
        .is_some_and(|s| s.len() == 32 && s.chars().all(|c| c.is_ascii_hexdigit()))
}
fn is_ref(v: &Value) -> bool {
    is_token(v) || v.as_str() == Some("")
}
fn is_nums(v: &Value, n: usize) -> bool {
    v.as_array()
        .is_some_and(|a| a.len() == n && a.iter().all(Value::is_number))
}
fn is_unit_quat(v: &Value) -> bool {
    is_nums(v, 4) && {
        let n: f64 = v
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap().powi(2))
            .sum();
        (n.sqrt() - 1.0).abs() < 1e-6
    }
}
fn is_us(v: &Value) -> bool {
    // Integer microseconds of a plausible epoch (after 2001).
    v.as_i64().is_some_and(|t| t > 1_000_000_000_000_000)
}

#[test]
fn tables_follow_the_nuscenes_schema() {
    let (_, ns) = fixture();
    type Check = fn(&Value) -> bool;
    let s: Check = |v| v.is_string();
    let tok: Check = is_token;
    let rf: Check = is_ref;
    let int: Check = |v| v.is_i64() || v.is_u64();
    let t3: Check = |v| is_nums(v, 3);
    let q: Check = is_unit_quat;
    let us: Check = is_us;
    let toks: Check = |v| v.as_array().is_some_and(|a| a.iter().all(is_token));
    let b: Check = Value::is_boolean;
    let k3: Check = |v| {
        v.as_array()
            .is_some_and(|a| a.is_empty() || (a.len() == 3 && a.iter().all(|r| is_nums(r, 3))))
    };
    let vis: Check = |v| matches!(v.as_str(), Some("1" | "2" | "3" | "4"));
    let schema: Vec<(&str, Vec<(&str, Check)>)> = vec![
        (
            "attribute",
            vec![("token", tok), ("name", s), ("description", s)],
        ),
        (
            "calibrated_sensor",
            vec![
                ("token", tok),
                ("sensor_token", tok),
                ("translation", t3),
                ("rotation", q),
                ("camera_intrinsic", k3),
            ],
        ),
        (
            "category",
            vec![("token", tok), ("name", s), ("description", s)],
        ),
        (
            "ego_pose",
            vec![
                ("token", tok),
                ("translation", t3),
                ("rotation", q),
                ("timestamp", us),
            ],
        ),
        (
            "instance",
            vec![
                ("token", tok),
                ("category_token", tok),
                ("nbr_annotations", int),
                ("first_annotation_token", tok),
                ("last_annotation_token", tok),
            ],
        ),
        (
            "log",
            vec![
                ("token", tok),
                ("logfile", s),
                ("vehicle", s),
                ("date_captured", s),
                ("location", s),
            ],
        ),
        (
            "map",
            vec![
                ("token", tok),
                ("log_tokens", toks),
                ("category", s),
                ("filename", s),
            ],
        ),
        (
            "sample",
            vec![
                ("token", tok),
                ("timestamp", us),
                ("prev", rf),
                ("next", rf),
                ("scene_token", tok),
            ],
        ),
        (
            "sample_annotation",
            vec![
                ("token", tok),
                ("sample_token", tok),
                ("instance_token", tok),
                ("visibility_token", vis),
                ("attribute_tokens", toks),
                ("translation", t3),
                ("size", t3),
                ("rotation", q),
                ("prev", rf),
                ("next", rf),
                ("num_lidar_pts", int),
                ("num_radar_pts", int),
            ],
        ),
        (
            "sample_data",
            vec![
                ("token", tok),
                ("sample_token", tok),
                ("ego_pose_token", tok),
                ("calibrated_sensor_token", tok),
                ("timestamp", us),
                ("fileformat", s),
                ("is_key_frame", b),
                ("height", int),
                ("width", int),
                ("filename", s),
                ("prev", rf),
                ("next", rf),
            ],
        ),
        (
            "scene",
            vec![
                ("token", tok),
                ("log_token", tok),
                ("nbr_samples", int),
                ("first_sample_token", tok),
                ("last_sample_token", tok),
                ("name", s),
                ("description", s),
            ],
        ),
        (
            "sensor",
            vec![("token", tok), ("channel", s), ("modality", s)],
        ),
        (
            "visibility",
            vec![("token", vis), ("level", s), ("description", s)],
        ),
    ];
    assert_eq!(schema.len(), nuscenes::TABLES.len());
    for (table, fields) in &schema {
        let p = ns.join(VERSION).join(format!("{table}.json"));
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let recs = v
            .as_array()
            .unwrap_or_else(|| panic!("{table}: not a list"));
        assert!(!recs.is_empty(), "{table}: empty");
        for r in recs {
            let o = r.as_object().unwrap();
            let mut keys: Vec<&str> = o.keys().map(String::as_str).collect();
            let mut want: Vec<&str> = fields.iter().map(|f| f.0).collect();
            keys.sort();
            want.sort();
            assert_eq!(keys, want, "{table}: fields of {r}");
            for (f, ok) in fields {
                assert!(ok(&o[*f]), "{table}.{f} = {} breaks the schema", o[*f]);
            }
        }
    }
    // Cameras carry a 3x3 intrinsic, sensors have their modality, files are relative paths.
    let t = load(ns);
    for cs in &t.calibrated_sensor {
        let sensor = t
            .sensor
            .iter()
            .find(|s| s.token == cs.sensor_token)
            .unwrap();
        assert_eq!(
            cs.camera_intrinsic.len(),
            if sensor.modality == "camera" { 3 } else { 0 },
            "{}",
            sensor.channel
        );
    }
    let channels: Vec<&str> = t.sensor.iter().map(|s| s.channel.as_str()).collect();
    for c in ivmp::geometry::CAMERA_NAMES {
        assert!(channels.contains(&c));
    }
    for sd in &t.sample_data {
        assert!(sd.filename.starts_with("samples/") && !sd.filename.starts_with('/'));
    }
    // The map expansion has every layer the devkit's NuScenesMap reads.
    let l = &t.log[0];
    let p = ns
        .join("maps/expansion")
        .join(format!("{}.json", l.location));
    let m: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    for k in [
        "version",
        "canvas_edge",
        "polygon",
        "line",
        "node",
        "drivable_area",
        "road_segment",
        "road_block",
        "lane",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
        "road_divider",
        "lane_divider",
        "traffic_light",
        "lane_connector",
        "arcline_path_3",
        "connectivity",
    ] {
        assert!(m.get(k).is_some(), "map expansion lacks {k}");
    }
    let lanes = m["lane"].as_array().unwrap();
    assert!(!lanes.is_empty());
    let first = lanes[0]["token"].as_str().unwrap();
    let arcs = m["arcline_path_3"][first].as_array().unwrap();
    assert!(!arcs.is_empty());
    for k in [
        "start_pose",
        "end_pose",
        "shape",
        "radius",
        "segment_length",
    ] {
        assert!(arcs[0].get(k).is_some(), "arcline path lacks {k}");
    }
}

/// Imports a damaged copy of the export and returns the error; checks nothing was left behind.
fn import_broken(name: &str, damage: impl FnOnce(&Path)) -> Error {
    let (_, ns) = fixture();
    let root = tmp(&format!("broken_{name}"));
    copy_dir(ns, &root);
    damage(&root);
    let out = tmp(&format!("broken_{name}_out"));
    let e = nuscenes::import(&root, &out, &import_opts(), |_, _| {}).unwrap_err();
    assert!(!out.exists(), "{name}: {} was left behind", out.display());
    let parent = out.parent().unwrap();
    let stem = out.file_name().unwrap().to_string_lossy().to_string();
    for entry in std::fs::read_dir(parent).unwrap() {
        let n = entry.unwrap().file_name().to_string_lossy().to_string();
        assert!(
            !n.starts_with(&format!(".{stem}.partial")),
            "{name}: partial output {n} left behind"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
    e
}

fn edit_table(root: &Path, table: &str, f: impl FnOnce(&mut Vec<Value>)) {
    let p = root.join(VERSION).join(format!("{table}.json"));
    let mut v: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn missing_table_is_named() {
    let e = import_broken("table", |r| {
        std::fs::remove_file(r.join(VERSION).join("ego_pose.json")).unwrap()
    });
    let msg = e.to_string();
    match e {
        Error::NuscenesMissingTable { path } => {
            assert!(path.ends_with(format!("{VERSION}/ego_pose.json")), "{msg}")
        }
        e => panic!("expected NuscenesMissingTable, got {e}"),
    }
    assert!(msg.contains("ego_pose.json"), "{msg}");
}

#[test]
fn broken_foreign_key_is_named() {
    let bad = "0123456789abcdef0123456789abcdef";
    let mut which = String::new();
    let e = import_broken("fk", |r| {
        edit_table(r, "sample_data", |v| {
            which = v[3]["token"].as_str().unwrap().to_string();
            v[3]["ego_pose_token"] = Value::String(bad.into());
        })
    });
    let msg = e.to_string();
    match e {
        Error::NuscenesForeignKey {
            table,
            record,
            field,
            token,
            target,
        } => {
            assert_eq!(
                (
                    table.as_str(),
                    field.as_str(),
                    token.as_str(),
                    target.as_str()
                ),
                ("sample_data", "ego_pose_token", bad, "ego_pose")
            );
            assert_eq!(record, which);
        }
        e => panic!("expected NuscenesForeignKey, got {e}"),
    }
    assert!(msg.contains("sample_data") && msg.contains(bad), "{msg}");
}

#[test]
fn missing_image_is_named() {
    let mut gone = PathBuf::new();
    let e = import_broken("image", |r| {
        let t = nuscenes::load_tables(r, VERSION).unwrap();
        // An image of the last frame, so that everything before it is written first.
        let sd = t
            .sample_data
            .iter()
            .rev()
            .find(|sd| sd.fileformat == "png")
            .unwrap();
        gone = r.join(&sd.filename);
        std::fs::remove_file(&gone).unwrap();
    });
    let msg = e.to_string();
    match e {
        Error::NuscenesMissingImage { path } => assert_eq!(path, gone),
        e => panic!("expected NuscenesMissingImage, got {e}"),
    }
    assert!(msg.contains(gone.to_str().unwrap()), "{msg}");
}

#[test]
fn camera_missing_from_a_sample_is_named() {
    let mut sample = String::new();
    let e = import_broken("camera", |r| {
        let t = nuscenes::load_tables(r, VERSION).unwrap();
        let cam = t
            .sensor
            .iter()
            .find(|s| s.channel == "CAM_BACK_LEFT")
            .unwrap()
            .token
            .clone();
        let calib: Vec<String> = t
            .calibrated_sensor
            .iter()
            .filter(|c| c.sensor_token == cam)
            .map(|c| c.token.clone())
            .collect();
        sample = t.sample[7].token.clone();
        let s = sample.clone();
        // Drop the camera's sample_data of one sample, relinking its neighbours.
        edit_table(r, "sample_data", |v| {
            let i = v
                .iter()
                .position(|sd| {
                    sd["sample_token"] == s.as_str()
                        && calib
                            .iter()
                            .any(|c| sd["calibrated_sensor_token"] == c.as_str())
                })
                .unwrap();
            let gone = v.remove(i);
            for sd in v.iter_mut() {
                if sd["next"] == gone["token"] {
                    sd["next"] = gone["next"].clone();
                }
                if sd["prev"] == gone["token"] {
                    sd["prev"] = gone["prev"].clone();
                }
            }
        });
    });
    let msg = e.to_string();
    match e {
        Error::NuscenesMissingCamera { camera, sample: s } => {
            assert_eq!(
                (camera.as_str(), s.as_str()),
                ("CAM_BACK_LEFT", sample.as_str())
            )
        }
        e => panic!("expected NuscenesMissingCamera, got {e}"),
    }
    assert!(msg.contains("CAM_BACK_LEFT"), "{msg}");
}

#[test]
fn splits_pick_scenes_and_short_scenes_are_skipped() {
    let (_, ns) = fixture();
    let t = load(ns);
    let first = t.scene[0].name.clone();
    let out = tmp("splits");
    let opt = ImportOptions {
        scenes: Some(vec![first.clone(), "scene-9999".into()]),
        ..import_opts()
    };
    let sum = nuscenes::import(ns, &out, &opt, |_, _| {}).unwrap();
    assert_eq!(sum.scenes, 1);
    assert_eq!(sum.missing_scenes, vec!["scene-9999".to_string()]);
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.meta.sequences.len(), 1);
    assert_eq!(ds.meta.sequences[0].name, first);
    let seq = ds.sequence(0).unwrap();
    let src = seq.meta.source.as_ref().unwrap();
    assert_eq!(src.dataset, "nuscenes");
    assert_eq!(src.sample_tokens.len(), seq.meta.frames.len());
    let _ = std::fs::remove_dir_all(&out);
    // An output that exists and is not empty is refused, untouched.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "x").unwrap();
    assert!(nuscenes::import(ns, &out, &import_opts(), |_, _| {}).is_err());
    assert!(out.join("keep.txt").is_file());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn import_resizes_images_and_scales_intrinsics() {
    let (world, ns) = fixture();
    let out = tmp("resize");
    let opt = ImportOptions {
        width: 88,
        height: 30,
        ..import_opts()
    };
    let sum = nuscenes::import(ns, &out, &opt, |_, _| {}).unwrap();
    assert!(sum.resized);
    data::check(&out).unwrap();
    let a = Dataset::open(world).unwrap();
    let b = Dataset::open(&out).unwrap();
    assert_eq!(b.rig.image_size(), (88, 30));
    // A point ahead projects where the halved, top-cropped image has it.
    let p = glam::Vec3::new(15.0, 1.0, 0.3);
    let (u, v, _) = a.rig.project_cam(0, p).unwrap();
    let (u2, v2, _) = b.rig.project_cam(0, p).unwrap();
    // 176x64 -> 88x32 -> crop 2 rows from the top.
    assert!(
        (u2 - u * 0.5).abs() < 1e-3 && (v2 - (v * 0.5 - 2.0)).abs() < 1e-3,
        "{u},{v} -> {u2},{v2}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// nuScenes-style input: 16:9 JPEG images of another size with their own intrinsics are
/// decoded, resized to the width, cropped from the top, and the intrinsics follow.
#[test]
fn jpeg_16_9_cameras_are_resized_and_cropped_from_the_top() {
    let (_, ns) = fixture();
    let root = tmp("jpeg");
    copy_dir(ns, &root);
    let (w, h) = (320u32, 180u32);
    // Red encodes the column, green the row (in units of 2 pixels: JPEG keeps smooth ramps).
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 90])
    });
    let t = nuscenes::load_tables(&root, VERSION).unwrap();
    edit_table(&root, "sample_data", |v| {
        for sd in v.iter_mut().filter(|sd| sd["fileformat"] == "png") {
            let old = root.join(sd["filename"].as_str().unwrap());
            std::fs::remove_file(&old).unwrap();
            let name = sd["filename"].as_str().unwrap().replace(".png", ".jpg");
            img.save(root.join(&name)).unwrap();
            sd["filename"] = Value::String(name);
            sd["fileformat"] = Value::String("jpg".into());
            sd["width"] = w.into();
            sd["height"] = h.into();
        }
    });
    let cams: Vec<String> = t
        .sensor
        .iter()
        .filter(|s| s.modality == "camera")
        .map(|s| s.token.clone())
        .collect();
    edit_table(&root, "calibrated_sensor", |v| {
        for cs in v.iter_mut() {
            if cams.iter().any(|c| cs["sensor_token"] == c.as_str()) {
                cs["camera_intrinsic"] =
                    serde_json::json!([[200.0, 0.0, 159.5], [0.0, 200.0, 89.5], [0.0, 0.0, 1.0]]);
            }
        }
    });
    let out = tmp("jpeg_out");
    let sum = nuscenes::import(&root, &out, &import_opts(), |_, _| {}).unwrap();
    assert!(sum.resized);
    data::check(&out).unwrap();
    let ds = Dataset::open(&out).unwrap();
    // s = 176 / 320 = 0.55: 99 rows, the top 35 cropped; centres at +0.5 in the project.
    let k = ds.rig.cameras[2].intrinsics;
    assert_eq!((k.width, k.height), (176, 64));
    assert!(
        (k.fx - 110.0).abs() < 1e-3 && (k.fy - 110.0).abs() < 1e-3,
        "{k:?}"
    );
    assert!(
        (k.cx - 88.0).abs() < 1e-3 && (k.cy - (90.0 * 0.55 - 35.0)).abs() < 1e-3,
        "{k:?}"
    );
    let seq = ds.sequence(0).unwrap();
    let px = seq.image(0, 0).unwrap();
    for (x, y) in [(10u32, 0u32), (100, 30), (170, 63)] {
        let i = ((y * 176 + x) * 3) as usize;
        // The source pixel under this one: ((x, y + 35) + 0.5) / 0.55 - 0.5.
        let (sx, sy) = (
            (x as f32 + 0.5) / 0.55 - 0.5,
            (y as f32 + 35.5) / 0.55 - 0.5,
        );
        let (r, g) = (sx * 255.0 / w as f32, sy * 255.0 / h as f32);
        assert!(
            (px[i] as f32 - r).abs() < 6.0,
            "red at {x},{y}: {} vs {r}",
            px[i]
        );
        assert!(
            (px[i + 1] as f32 - g).abs() < 6.0,
            "green at {x},{y}: {} vs {g}",
            px[i + 1]
        );
    }
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&out);
}

/// An imported recording has no world to regenerate a town from: export says so, writes nothing.
#[test]
fn exporting_an_imported_recording_is_refused() {
    let (_, ns) = fixture();
    let back = tmp("reexport_src");
    nuscenes::import(ns, &back, &import_opts(), |_, _| {}).unwrap();
    let out = tmp("reexport_out");
    let e = nuscenes::export(&back, &out, &ExportOptions::default(), |_, _| {}).unwrap_err();
    assert!(matches!(e, Error::Nuscenes { .. }), "{e}");
    assert!(e.to_string().contains("world parameters"), "{e}");
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&back);
}

#[test]
fn tables_from_one_json_object_parse_like_the_folder() {
    // The fuzz entry point reads the same records and checks the same keys as load_tables.
    let (_, ns) = fixture();
    let dir = ns.join(VERSION);
    let mut obj = serde_json::Map::new();
    for t in nuscenes::TABLES {
        let s = std::fs::read_to_string(dir.join(format!("{t}.json"))).unwrap();
        obj.insert(t.to_string(), serde_json::from_str(&s).unwrap());
    }
    let bytes = serde_json::to_vec(&obj).unwrap();
    assert_eq!(nuscenes::parse_tables(&bytes).unwrap(), load(ns));
    let mut missing = obj.clone();
    missing.remove("sensor");
    let e = nuscenes::parse_tables(&serde_json::to_vec(&missing).unwrap()).unwrap_err();
    assert!(matches!(e, Error::NuscenesMissingTable { .. }), "{e}");
    assert!(e.to_string().contains("sensor.json"), "{e}");
    let mut broken = obj;
    broken["sample"][0]["scene_token"] = Value::String("f".repeat(32));
    let e = nuscenes::parse_tables(&serde_json::to_vec(&broken).unwrap()).unwrap_err();
    assert!(matches!(e, Error::NuscenesForeignKey { .. }), "{e}");
}
