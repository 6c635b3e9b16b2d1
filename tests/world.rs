//! Integration tests of the synthetic world, its labels, renderer and data set (release mode).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use ivmp::sim::{TownFamily, World, WorldParams};

#[path = "common/png.rs"]
mod png;

fn families() -> [TownFamily; 4] {
    [
        TownFamily::Grid,
        TownFamily::Suburb,
        TownFamily::Downtown,
        TownFamily::Unseen,
    ]
}

/// 100 seeded episodes of the expert without rendering: never off the drivable area, never
/// in contact with another agent.
#[test]
fn expert_never_collides_or_leaves_the_road() {
    let mut total_dist = 0.0;
    let mut stopped = 0;
    for ep in 0..100u64 {
        let fam = families()[(ep % 4) as usize];
        let mut p = WorldParams::new(1000 + ep, fam, 0.5 + (ep % 3) as f32 * 0.3);
        p.route_length = 300.0;
        let mut w = World::new(p);
        let x0 = w.ego_state();
        let mut dist = 0.0;
        for step in 0..300 {
            let before = w.ego_state();
            w.step(0.1, None);
            let after = w.ego_state();
            dist += ((after.x - before.x).powi(2) + (after.y - before.y).powi(2)).sqrt();
            assert!(
                !w.ego_off_road(),
                "episode {ep} ({fam:?}) step {step}: ego off road at {after:?}"
            );
            if let Some(id) = w.ego_collision() {
                panic!(
                    "episode {ep} ({fam:?}) step {step}: ego collides with agent {id} at {after:?}"
                );
            }
            if w.goal_reached() {
                break;
            }
        }
        let _ = x0;
        if dist < 20.0 {
            stopped += 1;
        }
        total_dist += dist;
    }
    eprintln!("expert: {total_dist:.0} m over 100 episodes, {stopped} episodes moved < 20 m");
    assert!(
        total_dist > 100.0 * 100.0,
        "the expert barely drives: {total_dist} m"
    );
    assert!(stopped < 15, "{stopped} episodes nearly stood still");
}

/// No two agents (or an agent and the ego) overlap at any recorded frame.
#[test]
fn agents_do_not_overlap() {
    for seed in 0..12u64 {
        let fam = families()[(seed % 4) as usize];
        let mut w = World::new(WorldParams::new(50 + seed, fam, 1.0));
        for frame in 0..40 {
            let s = w.snapshot();
            let mut all = s.agents.clone();
            all.push(s.ego_agent());
            for i in 0..all.len() {
                for j in i + 1..all.len() {
                    assert!(
                        !all[i].overlaps(&all[j], 0.0),
                        "seed {seed} frame {frame}: agents {} and {} overlap: {:?} {:?}",
                        all[i].id,
                        all[j].id,
                        all[i],
                        all[j]
                    );
                }
            }
            w.step(0.5, None);
        }
    }
}

use ivmp::data::{self, GenOptions, Split};
use ivmp::geometry::Rig;
use ivmp::sim::{Environment, labels};

fn small_opts(threads: usize) -> GenOptions {
    GenOptions {
        samples_per_drive: 2,
        threads,
        ..GenOptions::default()
    }
}

fn read_tree(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

/// The same seed gives byte-identical data sets, whatever the thread count; the reader and the
/// checker accept them; the ego's own lane is drivable in every label map.
#[test]
fn dataset_is_deterministic_and_valid() {
    let base = std::env::temp_dir().join(format!("ivmp_world_ds_{}", std::process::id()));
    let (a, b) = (base.join("a"), base.join("b"));
    let _ = std::fs::remove_dir_all(&base);
    data::generate(&a, Split::Val, 3, 7, &small_opts(2), |_| {}).unwrap();
    data::generate(&b, Split::Val, 3, 7, &small_opts(1), |_| {}).unwrap();
    let (ta, tb) = (read_tree(&a), read_tree(&b));
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs between runs", x.0);
    }
    let r = data::check(&a).unwrap();
    assert_eq!(
        (r.samples, r.cameras, r.past_frames, r.future_steps),
        (3, 6, 5, 10)
    );
    assert!(r.class_shares["drivable"] > 0.05 && r.class_shares["lane_divider"] > 0.001);
    let ds = data::Dataset::open(&a).unwrap();
    let mut n = 0;
    for i in 0..ds.num_sequences() {
        let seq = ds.sequence(i).unwrap();
        for j in 0..seq.num_samples() {
            let s = seq.sample(j).unwrap();
            n += 1;
            assert_eq!(s.images.len(), 5);
            assert!(
                s.images
                    .iter()
                    .all(|f| f.len() == 6 && f.iter().all(|im| im.len() == 176 * 64 * 3))
            );
            assert_eq!(
                (s.labels.steps, s.future.len(), s.past_poses.len()),
                (11, 10, 5)
            );
            assert!(s.route.len() > 10);
            let g = labels::DEFAULT_GRID;
            for step in 0..11 {
                // The ego footprint and where the expert drives are drivable in every map.
                let mut pts = vec![
                    [0.0, 0.0],
                    [2.0, 0.7],
                    [2.0, -0.7],
                    [-2.0, 0.7],
                    [-2.0, -0.7],
                ];
                pts.extend(s.future.iter().map(|f| [f[0], f[1]]));
                for p in pts {
                    let [c, r] = g.to_cell(p);
                    assert!(
                        s.labels.get(step, 0, r as usize, c as usize),
                        "ego lane not drivable at {p:?} step {step}"
                    );
                }
            }
        }
    }
    assert_eq!(n, 3);
    // A broken file is reported by name.
    let seq0 = a.join(&ds.meta.sequences[0].name).join("labels");
    let first = std::fs::read_dir(&seq0)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    std::fs::write(&first, b"not a png").unwrap();
    let e = data::check(&a).unwrap_err().to_string();
    assert!(
        e.contains(&first.file_name().unwrap().to_string_lossy().to_string()),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// A vehicle's 3-D box centre projects into a pixel whose rendered depth matches its distance
/// (up to the box's half size, or less when something nearer hides it) and whose BEV cell is
/// labelled vehicle.
#[test]
fn vehicle_centre_depth_and_label_agree() {
    let rig = Rig::nuscenes_like(352, 128);
    let mut matched = 0;
    for seed in 0..6u64 {
        let mut w = World::new(WorldParams::new(
            300 + seed,
            families()[(seed % 3) as usize],
            1.2,
        ));
        w.step(3.0, None);
        let frames = w.render(&rig, None, &Environment::clear(), 2);
        let lm = w.labels(&labels::DEFAULT_GRID);
        let inv = w.ego_pose().inverse();
        for a in w.agents().iter().filter(|a| a.kind.is_vehicle()) {
            let [x, y] = inv.apply([a.x, a.y]);
            let p = glam::Vec3::new(x, y, a.height * 0.5);
            if x.abs() > 30.0 || y.abs() > 30.0 {
                continue;
            }
            let [c, r] = labels::DEFAULT_GRID.to_cell([x, y]);
            assert!(
                lm.get(0, 2, r as usize, c as usize),
                "seed {seed}: vehicle {} centre not labelled",
                a.id
            );
            let Some(pr) = rig.project(p) else { continue };
            let f = &frames[pr.cam];
            let d = f.depth[pr.v as usize * f.width + pr.u as usize];
            let tol = 0.5 * (a.length * a.length + a.width * a.width).sqrt() + 0.3;
            assert!(
                d < pr.depth + tol,
                "seed {seed}: vehicle {} depth {d} vs centre {}",
                a.id,
                pr.depth
            );
            if (d - pr.depth).abs() <= tol && d > 0.0 {
                matched += 1;
            }
        }
    }
    assert!(
        matched >= 10,
        "only {matched} vehicles seen unoccluded at their centre"
    );
}

/// Ground-truth flow warps frame t-1 onto frame t with low photometric error (static world).
#[test]
fn flow_warps_previous_frame() {
    let rig = Rig::nuscenes_like(352, 128);
    let mut w = World::new(WorldParams::new(77, TownFamily::Grid, 0.0));
    w.step(4.0, None);
    let env = Environment::clear();
    let prev = w.snapshot();
    let f0 = w.render(&rig, None, &env, 2);
    w.step(0.5, None);
    assert!(w.ego_state().speed > 2.0, "the ego must move for this test");
    let f1 = w.render(&rig, Some(&prev), &env, 2);
    let (mut warped, mut ident, mut n) = (0f64, 0f64, 0usize);
    for c in 0..6 {
        let (a, b) = (&f0[c], &f1[c]);
        let (wd, ht) = (b.width, b.height);
        let px = |im: &[u8], x: usize, y: usize, ch: usize| im[(y * wd + x) * 3 + ch] as f64;
        for y in 0..ht {
            for x in 0..wd {
                let i = y * wd + x;
                if !b.flow_valid[i] || b.depth[i] == 0.0 {
                    continue;
                }
                let sx = x as f32 + 0.5 - b.flow[i][0] - 0.5;
                let sy = y as f32 + 0.5 - b.flow[i][1] - 0.5;
                if sx < 0.0 || sy < 0.0 || sx >= (wd - 1) as f32 || sy >= (ht - 1) as f32 {
                    continue;
                }
                let (x0, y0) = (sx as usize, sy as usize);
                let (tx, ty) = ((sx - x0 as f32) as f64, (sy - y0 as f32) as f64);
                for ch in 0..3 {
                    let v = px(&a.rgb, x0, y0, ch) * (1.0 - tx) * (1.0 - ty)
                        + px(&a.rgb, x0 + 1, y0, ch) * tx * (1.0 - ty)
                        + px(&a.rgb, x0, y0 + 1, ch) * (1.0 - tx) * ty
                        + px(&a.rgb, x0 + 1, y0 + 1, ch) * tx * ty;
                    warped += (v - px(&b.rgb, x, y, ch)).abs();
                    ident += (px(&a.rgb, x, y, ch) - px(&b.rgb, x, y, ch)).abs();
                }
                n += 3;
            }
        }
    }
    let (warped, ident) = (warped / n as f64, ident / n as f64);
    eprintln!("photometric error: warped {warped:.2}, unwarped {ident:.2} (of 255), {n} samples");
    assert!(n > 100_000);
    assert!(
        warped < 6.0 && warped < 0.5 * ident,
        "warped {warped} unwarped {ident}"
    );
}

/// Threads split the image, never the result.
#[test]
fn render_does_not_depend_on_threads() {
    let rig = Rig::nuscenes_like(176, 64);
    let mut w = World::new(WorldParams::new(5, TownFamily::Downtown, 1.0));
    w.step(2.0, None);
    let prev = w.snapshot();
    w.step(0.5, None);
    let env = Environment::sample(9);
    let a = w.render(&rig, Some(&prev), &env, 1);
    let b = w.render(&rig, Some(&prev), &env, 3);
    assert!(a == b);
}

/// The 16-bit depth and flow PNGs hold, as the PNG spec reads them (big-endian samples,
/// decoded without the `image` crate), exactly the rendered frame quantised as documented.
#[test]
fn written_depth_and_flow_decode_per_spec() {
    let rig = Rig::nuscenes_like(176, 64);
    let mut w = World::new(WorldParams::new(5, TownFamily::Suburb, 0.8));
    w.step(4.0, None);
    let prev = w.snapshot();
    w.step(0.5, None);
    let frames = w.render(&rig, Some(&prev), &Environment::clear(), 2);
    let dir = std::env::temp_dir().join(format!("ivmp_png_spec_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (mut ground, mut moving) = (0usize, 0usize);
    for (c, f) in frames.iter().enumerate() {
        let name = format!("cam{c}");
        data::write_camera(&dir, &name, f).unwrap();
        let rgb = png::read(&dir.join(format!("{name}.png")));
        assert_eq!(
            (rgb.width, rgb.height, rgb.bit_depth, rgb.channels),
            (176, 64, 8, 3)
        );
        assert!(rgb.samples.iter().zip(&f.rgb).all(|(a, b)| *a == *b as u16));
        let d = png::read(&dir.join(format!("{name}_depth.png")));
        assert_eq!(
            (d.width, d.height, d.bit_depth, d.channels),
            (176, 64, 16, 1)
        );
        for (i, (&got, &want)) in d.samples.iter().zip(&f.depth).enumerate() {
            let want = (want * 100.0).round().clamp(0.0, 65535.0) as u16;
            assert_eq!(got, want, "camera {c} pixel {i}: depth (cm)");
        }
        let fl = png::read(&dir.join(format!("{name}_flow.png")));
        assert_eq!((fl.bit_depth, fl.channels), (16, 3));
        for (i, px) in fl.samples.chunks_exact(3).enumerate() {
            let ok = f.flow_valid[i];
            assert_eq!(px[2], ok as u16, "camera {c} pixel {i}: flow validity");
            for (k, &got) in px[..2].iter().enumerate() {
                let v = if ok { f.flow[i][k] } else { 0.0 };
                let want = (v * 64.0 + 32768.0).round().clamp(0.0, 65535.0) as u16;
                assert_eq!(got, want, "camera {c} pixel {i}: flow component {k}");
            }
            moving += (ok && f.flow[i][0].abs() + f.flow[i][1].abs() > 0.5) as usize;
        }
        // The bottom row looks at the ground a few metres away, not hundreds.
        let row = &d.samples[63 * 176..];
        ground += row.iter().filter(|&&v| v > 100 && v < 2000).count();
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        ground > 6 * 100,
        "bottom rows at 1-20 m: {ground} of {}",
        6 * 176
    );
    assert!(moving > 1000, "only {moving} pixels move");
}

/// `Sequence::image` / `depth` / `flow` return what the files hold as the PNG spec decodes
/// them; with the test above, they return what was rendered.
#[test]
fn sequence_reads_depth_and_flow_as_written() {
    let dir = std::env::temp_dir().join(format!("ivmp_seq_png_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    data::generate(&dir, Split::Train, 1, 3, &small_opts(2), |_| {}).unwrap();
    let ds = data::Dataset::open(&dir).unwrap();
    let seq = ds.sequence(0).unwrap();
    let cams = ivmp::geometry::CAMERA_NAMES;
    for frame in [0, 4] {
        for (c, cam) in cams.iter().enumerate() {
            let fdir = dir.join("seq_00000/frames").join(format!("{frame:06}"));
            let rgb = png::read(&fdir.join(format!("{cam}.png")));
            let img = seq.image(frame, c).unwrap();
            assert!(rgb.samples.iter().zip(&img).all(|(a, b)| *a == *b as u16));
            let d = png::read(&fdir.join(format!("{cam}_depth.png")));
            let depth = seq.depth(frame, c).unwrap();
            assert_eq!(depth.len(), d.samples.len());
            for (i, (got, raw)) in depth.iter().zip(&d.samples).enumerate() {
                assert_eq!(*got, *raw as f32 / 100.0, "{cam} frame {frame} pixel {i}");
            }
            let fl = png::read(&fdir.join(format!("{cam}_flow.png")));
            let (flow, valid) = seq.flow(frame, c).unwrap();
            for (i, px) in fl.samples.chunks_exact(3).enumerate() {
                assert_eq!(valid[i], px[2] != 0, "{cam} frame {frame} pixel {i}");
                assert_eq!(flow[i][0], (px[0] as f32 - 32768.0) / 64.0);
                assert_eq!(flow[i][1], (px[1] as f32 - 32768.0) / 64.0);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `ivmp dataset flow` stores, for every input frame, the estimator's flow as the PNG spec
/// decodes it (KITTI quantisation, all valid), `Sequence::flow_est` reads it back, and the
/// marker names the estimator: a different one, or none, is refused with the command to run.
#[test]
fn estimated_flow_is_stored_as_computed() {
    use ivmp::data::flow_est;
    use ivmp::ops::flow::FlowEstimator;
    let dir = std::env::temp_dir().join(format!("ivmp_flow_est_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    data::generate(&dir, Split::Train, 2, 4, &small_opts(2), |_| {}).unwrap();
    let est = FlowEstimator::default();
    let missing = flow_est::require(&dir, &est).unwrap_err().to_string();
    assert!(missing.contains("ivmp dataset flow"), "{missing}");
    let done = std::sync::atomic::AtomicUsize::new(0);
    let meta = flow_est::precompute(&dir, &est, 2, &|n| {
        done.fetch_max(n, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    let ds = data::Dataset::open(&dir).unwrap();
    let seq = ds.sequence(0).unwrap();
    let frames = seq.meta.samples.last().unwrap() + 1;
    assert_eq!(meta.frames, frames);
    assert_eq!(done.into_inner(), frames);
    assert_eq!(flow_est::require(&dir, &est).unwrap(), meta);
    let (w, h) = (176, 64);
    let images = |f: usize| {
        let rgb: Vec<Vec<u8>> = (0..6).map(|c| seq.image(f, c).unwrap()).collect();
        flow_est::network_images(&rgb, w, h)
    };
    let mut moving = 0usize;
    for f in [0, 1, frames - 1] {
        let cur = images(f);
        let prev = if f == 0 { cur.clone() } else { images(f - 1) };
        let want = est.cpu(&prev, &cur).unwrap();
        for (c, cam) in ivmp::geometry::CAMERA_NAMES.iter().enumerate() {
            let path = dir
                .join("seq_00000/frames")
                .join(format!("{f:06}"))
                .join(format!("{cam}_flow_est.png"));
            let png = png::read(&path);
            assert_eq!(
                (png.width, png.height, png.bit_depth, png.channels),
                (w, h, 16, 3)
            );
            let (flow, valid) = seq.flow_est(f, c).unwrap();
            for (i, px) in png.samples.chunks_exact(3).enumerate() {
                assert_eq!(px[2], 1, "{cam} frame {f} pixel {i}: valid");
                assert!(valid[i]);
                for k in 0..2 {
                    let v = want.data[(c * h * w + i) * 2 + k];
                    let q = (v * 64.0 + 32768.0).round().clamp(0.0, 65535.0) as u16;
                    assert_eq!(px[k], q, "{cam} frame {f} pixel {i} component {k}");
                    assert_eq!(flow[i][k], (px[k] as f32 - 32768.0) / 64.0);
                    if f == 0 {
                        assert!(v.abs() < 1e-3, "frame 0 against itself: {v}");
                    }
                }
                moving += (f > 0 && flow[i][0].abs() > 0.5) as usize;
            }
        }
    }
    assert!(moving > 1000, "only {moving} pixels move");
    // A marker from another estimator is refused.
    let marker = dir.join(flow_est::MARKER);
    let mut other = meta.clone();
    other.estimator.iterations += 1;
    std::fs::write(&marker, serde_json::to_vec(&other).unwrap()).unwrap();
    let err = flow_est::require(&dir, &est).unwrap_err().to_string();
    assert!(err.contains("run `ivmp dataset flow` again"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
