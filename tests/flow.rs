//! The optical flow estimator (teacher input): GPU against its CPU reference, endpoint error on
//! synthetic textures with known motion and on the world's ground-truth flow (release mode).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{assert_close, gpu};
use ivmp::geometry::Rig;
use ivmp::gpu::params::check_layout;
use ivmp::gpu::{BuildOptions, DType, Family, GraphBuilder};
use ivmp::ops::flow::{FlowEstimator, FlowParams, mean_epe};
use ivmp::ops::{HostTensor, View};
use ivmp::sim::render::Environment;
use ivmp::sim::{TownFamily, World, WorldParams};
use ivmp::util::Rng;

/// Runs the estimator on the GPU. Inputs sit in wider tensors (channel views with `pre`
/// channels before) and the flow is written into channels 1..3 of a 4-channel tensor, so the
/// view plumbing is exercised too.
fn run_gpu(est: &FlowEstimator, prev: &HostTensor, cur: &HostTensor, pre: usize) -> HostTensor {
    let gpu = gpu();
    let (n, h, w, c) = (cur.n, cur.h, cur.w, cur.c);
    let ct = pre + c + 1;
    let mut g = GraphBuilder::for_gpu(gpu);
    let a = g.input("prev", &[n, h, w, ct], DType::F32).unwrap();
    let b = g.input("cur", &[n, h, w, ct], DType::F32).unwrap();
    let o = g.transient("flow", &[n, h, w, 4]).unwrap();
    g.output(o);
    let av = View::of(&g, a).unwrap().slice(pre, c).unwrap();
    let bv = View::of(&g, b).unwrap().slice(pre, c).unwrap();
    let ov = View::of(&g, o).unwrap().slice(1, 2).unwrap();
    est.add(&mut g, "of", av, bv, ov).unwrap();
    let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
    let embed = |t: &HostTensor| {
        let mut v = vec![-9.0f32; n * h * w * ct];
        for p in 0..n * h * w {
            v[p * ct + pre..p * ct + pre + c].copy_from_slice(&t.data[p * c..(p + 1) * c]);
        }
        v
    };
    graph.write(a, &embed(prev)).unwrap();
    graph.write(b, &embed(cur)).unwrap();
    graph.run().unwrap();
    let out = graph.read(o).unwrap();
    HostTensor::from_vec(n, h, w, 4, out.to_vec()).channels(1, 2)
}

/// A smooth random texture: a sum of sinusoids with wavelengths of 6 to 40 pixels, so it can
/// be sampled exactly at any moved position.
struct Texture {
    waves: Vec<[f32; 4]>,
}

impl Texture {
    fn new(rng: &mut Rng) -> Texture {
        let waves = (0..16)
            .map(|_| {
                let lambda = rng.range(6.0, 40.0);
                let th = rng.range(0.0, std::f32::consts::TAU);
                let k = std::f32::consts::TAU / lambda;
                [
                    k * th.cos(),
                    k * th.sin(),
                    rng.range(0.0, 6.3),
                    rng.range(0.03, 0.08),
                ]
            })
            .collect();
        Texture { waves }
    }
    fn at(&self, x: f32, y: f32) -> f32 {
        0.5 + self
            .waves
            .iter()
            .map(|[kx, ky, ph, a]| a * (kx * x + ky * y + ph).sin())
            .sum::<f32>()
    }
}

#[derive(Clone, Copy, Debug)]
enum Motion {
    Translate(f32, f32),
    /// Radians about the image centre.
    Rotate(f32),
    /// Scale about the image centre.
    Zoom(f32),
}

impl Motion {
    /// Where the point seen at p in frame t was in frame t-1.
    fn source(self, p: [f32; 2], c: [f32; 2]) -> [f32; 2] {
        match self {
            Motion::Translate(dx, dy) => [p[0] - dx, p[1] - dy],
            Motion::Rotate(a) => {
                let (s, co) = (-a).sin_cos();
                let (x, y) = (p[0] - c[0], p[1] - c[1]);
                [c[0] + co * x - s * y, c[1] + s * x + co * y]
            }
            Motion::Zoom(k) => [c[0] + (p[0] - c[0]) / k, c[1] + (p[1] - c[1]) / k],
        }
    }
}

/// Frames t-1 and t (3 channels, slightly different per channel), the true flow and a mask of
/// pixels that are at least `margin` pixels inside both frames. One camera per motion.
fn synthetic(
    motions: &[Motion],
    h: usize,
    w: usize,
    seed: u64,
    margin: f32,
) -> (HostTensor, HostTensor, HostTensor, Vec<bool>) {
    let n = motions.len();
    let mut rng = Rng::new(seed);
    let mut prev = HostTensor::zeros(n, h, w, 3);
    let mut cur = HostTensor::zeros(n, h, w, 3);
    let mut gt = HostTensor::zeros(n, h, w, 2);
    let mut mask = vec![false; n * h * w];
    let c = [(w as f32 - 1.0) * 0.5, (h as f32 - 1.0) * 0.5];
    for (i, m) in motions.iter().enumerate() {
        let tex = Texture::new(&mut rng);
        for y in 0..h {
            for x in 0..w {
                let p = [x as f32, y as f32];
                let s = m.source(p, c);
                for ch in 0..3 {
                    let gain = 0.9 + 0.1 * ch as f32;
                    let o = prev.idx(i, y, x, ch);
                    prev.data[o] = gain * tex.at(p[0], p[1]);
                    cur.data[o] = gain * tex.at(s[0], s[1]);
                }
                let o = gt.idx(i, y, x, 0);
                gt.data[o] = p[0] - s[0];
                gt.data[o + 1] = p[1] - s[1];
                let inside = |q: [f32; 2]| {
                    q[0] >= margin
                        && q[1] >= margin
                        && q[0] <= w as f32 - 1.0 - margin
                        && q[1] <= h as f32 - 1.0 - margin
                };
                mask[(i * h + y) * w + x] = inside(p) && inside(s);
            }
        }
    }
    (prev, cur, gt, mask)
}

fn per_camera_epe(a: &HostTensor, b: &HostTensor, mask: &[bool]) -> Vec<f64> {
    let hw = a.h * a.w;
    (0..a.n)
        .map(|i| {
            let one = |t: &HostTensor| {
                HostTensor::from_vec(
                    1,
                    t.h,
                    t.w,
                    2,
                    t.data[i * hw * 2..(i + 1) * hw * 2].to_vec(),
                )
            };
            mean_epe(&one(a), &one(b), Some(&mask[i * hw..(i + 1) * hw])).0
        })
        .collect()
}

#[test]
fn flow_params_layout() {
    check_layout::<FlowParams>(Family::Flow).unwrap();
}

/// The GPU graph computes what the CPU reference computes, step for step (two images, odd
/// sizes, a wider radius and a non-default iteration count, channel views in and out).
#[test]
fn gpu_matches_cpu_reference() {
    let motions = [Motion::Translate(1.3, -0.7), Motion::Rotate(0.03)];
    let (prev, cur, _, _) = synthetic(&motions, 45, 77, 11, 0.0);
    for est in [
        FlowEstimator::default(),
        FlowEstimator {
            levels: 3,
            iterations: 2,
            radius: 4,
            lambda: 1e-4,
            max_step: 0.5,
        },
    ] {
        let want = est.cpu(&prev, &cur).unwrap();
        let got = run_gpu(&est, &prev, &cur, 2);
        assert_close(&format!("flow {est:?}"), &got.data, &want.data, 2e-3, 1e-3);
    }
}

/// Known motions of a smooth texture at the small network resolution (64x176): mean EPE
/// inside the frame (4 px margin, both frames).
#[test]
fn synthetic_motions_epe() {
    let cases = [
        (
            "translation (0.4, -0.3) px",
            Motion::Translate(0.4, -0.3),
            0.05,
        ),
        (
            "translation (3.2, 1.7) px",
            Motion::Translate(3.2, 1.7),
            0.08,
        ),
        (
            "translation (-6.5, 2.5) px",
            Motion::Translate(-6.5, 2.5),
            0.15,
        ),
        ("rotation 2 deg", Motion::Rotate(2f32.to_radians()), 0.15),
        ("zoom 1.04", Motion::Zoom(1.04), 0.15),
    ];
    let motions: Vec<Motion> = cases.iter().map(|c| c.1).collect();
    let (prev, cur, gt, mask) = synthetic(&motions, 64, 176, 3, 4.0);
    let est = FlowEstimator::default();
    let flow = run_gpu(&est, &prev, &cur, 0);
    let epe = per_camera_epe(&flow, &gt, &mask);
    let zero = HostTensor::zeros(gt.n, gt.h, gt.w, 2);
    let base = per_camera_epe(&zero, &gt, &mask);
    for ((name, _, thr), (e, b)) in cases.iter().zip(epe.iter().zip(&base)) {
        eprintln!("{name}: mean EPE {e:.4} px (zero flow {b:.3} px), threshold {thr}");
    }
    for ((name, _, thr), e) in cases.iter().zip(&epe) {
        assert!(*e < *thr, "{name}: mean EPE {e} px >= {thr}");
    }
}

/// Frames t-1, t of the synthetic world (six cameras, 176x64, `dt` seconds apart, RGB in
/// [0, 1]), the ground-truth flow and its valid mask.
fn world_pair(
    seed: u64,
    fam: TownFamily,
    dt: f32,
) -> (HostTensor, HostTensor, HostTensor, Vec<bool>) {
    let rig = Rig::nuscenes_like(176, 64);
    let env = Environment::clear();
    let mut w = World::new(WorldParams::new(seed, fam, 0.6));
    w.step(4.0, None);
    let prev_snap = w.snapshot();
    let f0 = w.render(&rig, None, &env, 2);
    w.step(dt, None);
    let f1 = w.render(&rig, Some(&prev_snap), &env, 2);
    let (n, h, wd) = (f1.len(), f1[0].height, f1[0].width);
    let to_host = |fr: &[ivmp::sim::render::CameraFrame]| {
        let mut d = Vec::with_capacity(n * h * wd * 3);
        for c in fr {
            d.extend(c.rgb.iter().map(|&v| v as f32 / 255.0));
        }
        HostTensor::from_vec(n, h, wd, 3, d)
    };
    let mut gt = HostTensor::zeros(n, h, wd, 2);
    let mut mask = Vec::with_capacity(n * h * wd);
    for (c, fr) in f1.iter().enumerate() {
        for i in 0..h * wd {
            let o = (c * h * wd + i) * 2;
            gt.data[o] = fr.flow[i][0];
            gt.data[o + 1] = fr.flow[i][1];
            mask.push(fr.flow_valid[i]);
        }
    }
    (to_host(&f0), to_host(&f1), gt, mask)
}

/// Two consecutive frames of the synthetic world: the estimate must be much closer to the
/// renderer's ground-truth flow than zero flow is, over the valid pixels whose true flow is at
/// most 16 px (what a 4-level pyramid at 176 px width can reach; the near field of the side and
/// rear cameras moves by 20-500 px per 0.5 s). At the simulator step (0.1 s) and the data set
/// interval (0.5 s); thresholds are the measured values with a margin (docs/flow.md).
#[test]
fn world_flow_beats_zero_flow() {
    let est = FlowEstimator::default();
    let mut rows = Vec::new();
    for (seed, fam) in [(77u64, TownFamily::Grid), (5, TownFamily::Downtown)] {
        for (dt, cap) in [(0.1f32, 16.0f32), (ivmp::sim::FRAME_DT, 16.0)] {
            let (prev, cur, gt, valid) = world_pair(seed, fam, dt);
            let mask: Vec<bool> = valid
                .iter()
                .enumerate()
                .map(|(p, &v)| v && gt.data[2 * p].hypot(gt.data[2 * p + 1]) <= cap)
                .collect();
            let flow = run_gpu(&est, &prev, &cur, 0);
            let (epe, cnt) = mean_epe(&flow, &gt, Some(&mask));
            let zero = HostTensor::zeros(gt.n, gt.h, gt.w, 2);
            let (base, _) = mean_epe(&zero, &gt, Some(&mask));
            let (all, _) = mean_epe(&flow, &gt, Some(&valid));
            let (all0, _) = mean_epe(&zero, &gt, Some(&valid));
            eprintln!(
                "world seed {seed} {fam:?} dt {dt} s, |gt| <= {cap} px: mean EPE {epe:.3} px, \
                 zero flow {base:.3} px, {cnt} px (all valid: {all:.2} vs {all0:.2})"
            );
            assert!(cnt > 20_000, "only {cnt} pixels counted");
            rows.push((seed, dt, epe, base));
        }
    }
    for (seed, dt, epe, base) in rows {
        let (abs, rel) = if dt < 0.2 { (3.5, 0.7) } else { (6.0, 0.9) };
        assert!(
            epe < abs && epe < rel * base,
            "seed {seed} dt {dt}: EPE {epe} px vs zero flow {base} px"
        );
    }
}

/// Bad shapes and parameters are errors that name the node.
#[test]
fn rejects_bad_shapes_and_params() {
    let mut g = GraphBuilder::new();
    let a = g.input("a", &[2, 32, 48, 3], DType::F32).unwrap();
    let b = g.input("b", &[2, 32, 40, 3], DType::F32).unwrap();
    let o = g.transient("o", &[2, 32, 48, 2]).unwrap();
    let (av, bv, ov) = (
        View::of(&g, a).unwrap(),
        View::of(&g, b).unwrap(),
        View::of(&g, o).unwrap(),
    );
    let est = FlowEstimator::default();
    let e = est.add(&mut g, "of", av, bv, ov).unwrap_err().to_string();
    assert!(e.contains("of"), "{e}");
    assert!(est.add(&mut g, "of2", av, av, av).is_err());
    let bad = FlowEstimator { lambda: 0.0, ..est };
    assert!(bad.add(&mut g, "of3", av, av, ov).is_err());
    let wide = FlowEstimator {
        radius: ivmp::ops::flow::MAX_RADIUS + 1,
        ..est
    };
    let e = wide.add(&mut g, "of5", av, av, ov).unwrap_err().to_string();
    assert!(e.contains("radius"), "{e}");
    assert!(est.add(&mut g, "of4", av, av, ov).is_ok());
}

/// Cost report (not a check): ms per frame for six cameras at the small and paper sizes.
/// `cargo test --release --test flow flow_timing -- --ignored --nocapture`
#[test]
#[ignore]
fn flow_timing() {
    let gpu = gpu();
    eprintln!("adapter: {}", gpu.summary().name);
    let est = FlowEstimator::default();
    for (h, w) in [(64usize, 176usize), (128, 352)] {
        let n = 6;
        let mut g = GraphBuilder::for_gpu(gpu);
        let a = g.input("prev", &[n, h, w, 3], DType::F32).unwrap();
        let b = g.input("cur", &[n, h, w, 3], DType::F32).unwrap();
        let o = g.transient("flow", &[n, h, w, 2]).unwrap();
        g.output(o);
        let (av, bv, ov) = (
            View::of(&g, a).unwrap(),
            View::of(&g, b).unwrap(),
            View::of(&g, o).unwrap(),
        );
        est.add(&mut g, "of", av, bv, ov).unwrap();
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        let mut rng = Rng::new(1);
        graph.write(a, &rng.vec(n * h * w * 3, 0.0, 1.0)).unwrap();
        graph.write(b, &rng.vec(n * h * w * 3, 0.0, 1.0)).unwrap();
        graph.run().unwrap();
        let mut ms: Vec<f64> = (0..7)
            .map(|_| graph.run_repeated(3).unwrap().as_secs_f64() * 1e3 / 3.0)
            .collect();
        ms.sort_by(f64::total_cmp);
        let (fl, by) = est.cost(n, h, w, 3);
        eprintln!(
            "{n} x {h}x{w}: {:.2} ms per frame (median of 7), {} dispatches, {:.0} MFLOP, {:.0} MB",
            ms[3],
            est.dispatches(h, w),
            fl / 1e6,
            by / 1e6
        );
    }
}

/// Parameter sweep on the world pairs (not a check).
#[test]
#[ignore]
fn flow_sweep() {
    let pairs: Vec<_> = [(77u64, TownFamily::Grid), (5, TownFamily::Downtown)]
        .iter()
        .map(|&(s, f)| world_pair(s, f, 0.1))
        .collect();
    for (it, r, lam) in [
        (5, 3, 1e-5),
        (10, 3, 1e-5),
        (5, 2, 1e-5),
        (5, 4, 1e-5),
        (5, 3, 1e-4),
        (5, 3, 1e-3),
        (8, 4, 1e-4),
    ] {
        let est = FlowEstimator {
            iterations: it,
            radius: r,
            lambda: lam,
            ..Default::default()
        };
        let mut line = format!("it {it} r {r} lambda {lam}:");
        for (prev, cur, gt, valid) in &pairs {
            let mask: Vec<bool> = valid
                .iter()
                .enumerate()
                .map(|(p, &v)| v && gt.data[2 * p].hypot(gt.data[2 * p + 1]) <= 16.0)
                .collect();
            let flow = run_gpu(&est, prev, cur, 0);
            line += &format!(" {:.3}", mean_epe(&flow, gt, Some(&mask)).0);
        }
        eprintln!("{line}");
    }
}
