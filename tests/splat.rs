//! Lift + splat on lavapipe: geometry (rig -> pixel -> pillar), one-hot depth, gather and both
//! scatter paths vs CPU references, bit-identical gather, the fixed-point overflow bound.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{assert_close, gpu};
use ivmp::geometry::frustum::{LiftConfig, PillarIndex, pack_point};
use ivmp::geometry::rig::Rig;
use ivmp::gpu::{BuildOptions, DType, Graph, GraphBuilder, TensorId};
use ivmp::model::config::ModelConfig;
use ivmp::ops::View;
use ivmp::ops::splat::{self, FeatLayout, SplatHandles, SplatMode, SplatPath};
use ivmp::util::Rng;

fn small() -> (LiftConfig, Rig) {
    let cfg = ModelConfig::small().lift();
    (
        cfg,
        Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32),
    )
}

struct Built {
    graph: Graph,
    feat: TensorId,
    out: TensorId,
    h: SplatHandles,
    layout: FeatLayout,
}

fn build(cfg: &LiftConfig, rig: &Rig, path: SplatPath, max_pp: usize) -> Built {
    let gpu = gpu();
    let (d, c) = (cfg.bins, 8);
    let cs = d + c + 3;
    let mut g = GraphBuilder::for_gpu(gpu);
    let feat = g
        .input(
            "feat",
            &[rig.len(), cfg.feat_h(), cfg.feat_w(), cs],
            DType::F32,
        )
        .unwrap();
    let out = g
        .transient("bev", &[1, cfg.grid.rows, cfg.grid.cols, c + 2])
        .unwrap();
    g.output(out);
    let ov = View::of(&g, out).unwrap().slice(1, c).unwrap();
    let layout = FeatLayout {
        t: feat,
        cs,
        depth_off: 2,
        ctx_off: 2 + d,
        c,
    };
    let index = PillarIndex::cached(rig, cfg).unwrap();
    let mode = match path {
        SplatPath::Gather => SplatMode::Gather(&index),
        SplatPath::ScatterF32 => SplatMode::ScatterF32,
        SplatPath::ScatterFixed => SplatMode::ScatterFixed {
            max_per_pillar: max_pp,
        },
    };
    let h = splat::add(&mut g, "splat", cfg, rig.len(), mode, layout, ov).unwrap();
    let graph = g.build(gpu, BuildOptions::default()).unwrap();
    if let Some(r) = h.rig {
        graph.write(r, &ivmp::geometry::rig_matrices(rig)).unwrap();
    }
    Built {
        graph,
        feat,
        out,
        h,
        layout,
    }
}

fn view_of(out: &[f32], c: usize) -> Vec<f32> {
    out.chunks(c + 2)
        .flat_map(|p| p[1..1 + c].to_vec())
        .collect()
}

fn random_feat(rng: &mut Rng, b: &Built, cfg: &LiftConfig, cams: usize) -> Vec<f32> {
    let n = cams * cfg.feat_h() * cfg.feat_w();
    let mut f = rng.vec(n * b.layout.cs, -1.0, 1.0);
    for p in 0..n {
        // A real depth distribution: positive, summing to one.
        let s: f32 = (0..cfg.bins)
            .map(|k| f[p * b.layout.cs + 2 + k].exp())
            .sum();
        for k in 0..cfg.bins {
            let v = f[p * b.layout.cs + 2 + k].exp() / s;
            f[p * b.layout.cs + 2 + k] = v;
        }
    }
    f
}

#[test]
fn points_project_to_their_pixel_and_pillar_for_all_cameras() {
    let (cfg, rig) = small();
    let index = PillarIndex::build(&rig, &cfg).unwrap();
    let mats = ivmp::geometry::rig_matrices(&rig);
    let (fh, fw) = (cfg.feat_h(), cfg.feat_w());
    for cam in 0..rig.len() {
        let (i, j, k) = (fh / 2, fw / 2, 6);
        let (u, v) = cfg.pixel_uv(i, j);
        let p = ivmp::geometry::point_ego(&mats[cam * 16..cam * 16 + 16], u, v, cfg.depth(k));
        // Independent formula (rig quaternion + intrinsics) lands on the same point.
        let q = rig.unproject(cam, u, v, cfg.depth(k));
        assert!((p - q).length() < 1e-3, "cam {cam}: {p} vs {q}");
        let (pu, pv, pd) = rig.project_cam(cam, p).expect("visible in its own camera");
        assert!((pu - u).abs() < 1e-2 && (pv - v).abs() < 1e-2 && (pd - cfg.depth(k)).abs() < 1e-3);
        // The pillar by hand from the grid convention: row from x, column from y.
        let row = ((cfg.grid.x_max - p.x) / cfg.grid.cell).floor() as usize;
        let col = ((cfg.grid.y_max - p.y) / cfg.grid.cell).floor() as usize;
        let pillar = row * cfg.grid.cols + col;
        assert_eq!(cfg.pillar_of(p), Some(pillar));
        let pixel = (cam * fh + i) * fw + j;
        let (e0, e1) = (
            index.offsets[pillar] as usize,
            index.offsets[pillar + 1] as usize,
        );
        assert!(
            index.entries[e0..e1].contains(&pack_point(pixel, k)),
            "cam {cam} point not in its pillar"
        );
        // And in no other pillar.
        assert_eq!(
            index
                .entries
                .iter()
                .filter(|&&e| e == pack_point(pixel, k))
                .count(),
            1
        );
    }
    // Every camera contributes points (the rig covers all directions).
    assert!(
        index.non_empty() > cfg.grid.rows * cfg.grid.cols / 4,
        "{}",
        index.non_empty()
    );
}

#[test]
fn one_hot_depth_puts_a_feature_only_in_its_pillar() {
    let (cfg, rig) = small();
    let b = build(&cfg, &rig, SplatPath::Gather, 0);
    let mut g = b.graph;
    let n = rig.len() * cfg.feat_h() * cfg.feat_w();
    let mats = ivmp::geometry::rig_matrices(&rig);
    for (cam, k) in [(0, 3), (3, 10), (5, 20)] {
        let mut feat = vec![0f32; n * b.layout.cs];
        let (i, j) = (cfg.feat_h() - 2, 3);
        let pix = (cam * cfg.feat_h() + i) * cfg.feat_w() + j;
        feat[pix * b.layout.cs + 2 + k] = 1.0;
        let fvals: Vec<f32> = (0..8).map(|c| 0.5 + c as f32).collect();
        feat[pix * b.layout.cs + 2 + cfg.bins..pix * b.layout.cs + 2 + cfg.bins + 8]
            .copy_from_slice(&fvals);
        g.write(b.feat, &feat).unwrap();
        g.run().unwrap();
        let got = view_of(g.read(b.out).unwrap(), 8);
        let (u, v) = cfg.pixel_uv(i, j);
        let want_pillar = cfg.pillar_of(ivmp::geometry::point_ego(
            &mats[cam * 16..],
            u,
            v,
            cfg.depth(k),
        ));
        assert!(
            want_pillar.is_some(),
            "test point must fall inside the grid"
        );
        for p in 0..cfg.grid.rows * cfg.grid.cols {
            let cell = &got[p * 8..p * 8 + 8];
            if Some(p) == want_pillar {
                assert_eq!(cell, &fvals[..], "cam {cam} bin {k}");
            } else {
                assert!(
                    cell.iter().all(|&v| v == 0.0),
                    "feature leaked into pillar {p}"
                );
            }
        }
    }
}

#[test]
fn gather_and_scatter_match_cpu_references() {
    let (cfg, rig) = small();
    let mut rng = Rng::new(11);
    let mut modes = vec![SplatPath::Gather, SplatPath::ScatterFixed];
    if gpu().has_f32_atomics() {
        modes.push(SplatPath::ScatterF32);
    }
    let index = PillarIndex::cached(&rig, &cfg).unwrap();
    for mode in modes {
        let b = build(&cfg, &rig, mode, 2 * index.max_per_pillar);
        let feat = random_feat(&mut rng, &b, &cfg, rig.len());
        let mut g = b.graph;
        g.write(b.feat, &feat).unwrap();
        g.run().unwrap();
        if let Some(f) = b.h.flag {
            splat::check_flag("splat", g.read(f).unwrap(), 2 * index.max_per_pillar).unwrap();
        }
        let got = view_of(g.read(b.out).unwrap(), 8);
        let gather_ref = splat::cpu_gather(&feat, b.layout, &index);
        let scatter_ref =
            splat::cpu_scatter(&feat, b.layout, &cfg, &ivmp::geometry::rig_matrices(&rig));
        // Both CPU paths agree with each other (same geometry), and the GPU with them. The
        // fixed-point path adds up to one rounding of 2^-17 per point.
        assert_close(
            "cpu gather vs cpu scatter",
            &gather_ref,
            &scatter_ref,
            1e-4,
            1e-4,
        );
        let atol = if mode == SplatPath::ScatterFixed {
            2e-3
        } else {
            1e-4
        };
        assert_close(&format!("{mode:?}"), &got, &scatter_ref, atol, 1e-4);
    }
}

#[test]
fn gather_is_bit_identical_across_runs() {
    let (cfg, rig) = small();
    let mut rng = Rng::new(12);
    for mode in [SplatPath::Gather, SplatPath::ScatterFixed] {
        let b = build(&cfg, &rig, mode, 4096);
        let feat = random_feat(&mut rng, &b, &cfg, rig.len());
        let mut g = b.graph;
        g.write(b.feat, &feat).unwrap();
        g.run().unwrap();
        let first: Vec<u32> = g.read(b.out).unwrap().iter().map(|v| v.to_bits()).collect();
        for run in 0..9 {
            g.run().unwrap();
            let again: Vec<u32> = g.read(b.out).unwrap().iter().map(|v| v.to_bits()).collect();
            assert!(first == again, "{mode:?} run {run} differs");
        }
    }
}

#[test]
fn fixed_point_overflow_is_an_error_not_a_wrong_sum() {
    let (cfg, rig) = small();
    let index = PillarIndex::cached(&rig, &cfg).unwrap();
    let max_pp = 2 * index.max_per_pillar;
    let b = build(&cfg, &rig, SplatPath::ScatterFixed, max_pp);
    let mut rng = Rng::new(13);
    let mut feat = random_feat(&mut rng, &b, &cfg, rig.len());
    let mut g = b.graph;
    // A value above the bound 2^31 / (2^16 * max_pp) in a pixel whose points land in pillars.
    let bound = i32::MAX as f32 / (65536.0 * max_pp as f32);
    let pix = cfg.feat_h() - 1;
    for k in 0..cfg.bins {
        feat[pix * b.layout.cs + 2 + k] = 1.0;
    }
    feat[pix * b.layout.cs + 2 + cfg.bins] = 2.0 * bound;
    g.write(b.feat, &feat).unwrap();
    g.run().unwrap();
    let e = splat::check_flag("splat", g.read(b.h.flag.unwrap()).unwrap(), max_pp).unwrap_err();
    assert!(e.to_string().contains("overflow"), "{e}");
    // Too many points per pillar for the declared bound is refused too.
    let b = build(&cfg, &rig, SplatPath::ScatterFixed, 1);
    let feat = random_feat(&mut rng, &b, &cfg, rig.len());
    let mut g = b.graph;
    g.write(b.feat, &feat).unwrap();
    g.run().unwrap();
    let e = splat::check_flag("splat", g.read(b.h.flag.unwrap()).unwrap(), 1).unwrap_err();
    assert!(e.to_string().contains("more than 1 points"), "{e}");
}

#[test]
fn static_rig_selects_gather_dynamic_selects_scatter() {
    assert_eq!(SplatPath::select(false, true), SplatPath::Gather);
    assert_eq!(SplatPath::select(true, true), SplatPath::ScatterF32);
    assert_eq!(SplatPath::select(true, false), SplatPath::ScatterFixed);
}

#[test]
fn ring_buffer_warps_past_frames_into_the_current_ego_frame() {
    use ivmp::geometry::Se2;
    use ivmp::model::temporal::Temporal;
    use ivmp::ops::HostTensor;
    use ivmp::ops::warp;
    let (cfg, rig) = small();
    let gpu = gpu();
    let c = 8;
    let cs = cfg.bins + c + 3;
    let mut g = GraphBuilder::for_gpu(gpu);
    let feat = g
        .input(
            "feat",
            &[rig.len(), cfg.feat_h(), cfg.feat_w(), cs],
            DType::F32,
        )
        .unwrap();
    let fb = g
        .transient("fb", &[1, cfg.grid.rows, cfg.grid.cols, 5 * c])
        .unwrap();
    g.output(fb);
    let fbv = View::of(&g, fb).unwrap();
    let mut temporal = Temporal::add(&mut g, "t", cfg.grid, c).unwrap();
    let layout = FeatLayout {
        t: feat,
        cs,
        depth_off: 2,
        ctx_off: 2 + cfg.bins,
        c,
    };
    let index = PillarIndex::cached(&rig, &cfg).unwrap();
    let slot0 = temporal.slot_view(&g, 0).unwrap();
    let h = splat::add(
        &mut g,
        "lift",
        &cfg,
        rig.len(),
        SplatMode::Gather(&index),
        layout,
        slot0,
    )
    .unwrap();
    temporal.add_warps(&mut g, fbv).unwrap();
    let graph = g.build(gpu, BuildOptions::default()).unwrap();
    let mut graph = graph;
    let mut rng = Rng::new(21);
    let poses = [
        Se2 {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        },
        Se2 {
            x: 1.0,
            y: 0.0,
            yaw: 0.0,
        },
        Se2 {
            x: 2.2,
            y: 0.3,
            yaw: 0.05,
        },
        Se2 {
            x: 3.1,
            y: 0.4,
            yaw: 0.1,
        },
        Se2 {
            x: 4.0,
            y: 0.7,
            yaw: 0.12,
        },
        Se2 {
            x: 5.0,
            y: 1.0,
            yaw: 0.15,
        },
        Se2 {
            x: 6.0,
            y: 1.2,
            yaw: 0.2,
        },
    ];
    let mut bevs: Vec<HostTensor> = Vec::new();
    for (t, pose) in poses.iter().enumerate() {
        let slot = temporal.begin_frame(&graph, *pose).unwrap();
        h.retarget(&graph, slot * c).unwrap();
        let n = rig.len() * cfg.feat_h() * cfg.feat_w();
        let mut f = rng.vec(n * cs, 0.0, 1.0);
        for p in 0..n {
            let s: f32 = f[p * cs + 2..p * cs + 2 + cfg.bins].iter().sum();
            for k in 0..cfg.bins {
                f[p * cs + 2 + k] /= s;
            }
        }
        graph.write(feat, &f).unwrap();
        graph.run().unwrap();
        let bev = splat::cpu_gather(&f, layout, &index);
        bevs.push(HostTensor::from_vec(
            1,
            cfg.grid.rows,
            cfg.grid.cols,
            c,
            bev,
        ));
        let got = graph.read(fb).unwrap();
        // Block k = frame t - (4 - k) (the oldest seen while history is short), warped into
        // frame t's ego coordinates; block 4 is frame t itself.
        for k in 0..5 {
            let src = (t as i64 - (4 - k as i64)).max(0) as usize;
            let m = ivmp::geometry::warp_matrix(&cfg.grid, &poses[src].inverse().compose(pose));
            let want = warp::cpu(&bevs[src], m);
            let block: Vec<f32> = got
                .chunks(5 * c)
                .flat_map(|p| p[k * c..(k + 1) * c].to_vec())
                .collect();
            assert_close(
                &format!("frame {t} block {k} (src {src})"),
                &block,
                &want.data,
                1e-4,
                1e-4,
            );
        }
    }
    // After a reset every block repeats the only frame there is (identity warp).
    temporal.reset();
    let slot = temporal.begin_frame(&graph, poses[0]).unwrap();
    h.retarget(&graph, slot * c).unwrap();
    graph.run().unwrap();
    let got = graph.read(fb).unwrap();
    let last = bevs.last().unwrap();
    for k in 0..5 {
        let block: Vec<f32> = got
            .chunks(5 * c)
            .flat_map(|p| p[k * c..(k + 1) * c].to_vec())
            .collect();
        assert_eq!(block, last.data, "after reset, block {k}");
    }
}
