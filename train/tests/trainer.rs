//! The trainer's own machinery on the committed fixture (`tests/fixtures/tiny`, one sequence
//! of 3 samples): matrix-product convolutions against burn's `Conv2d` (outputs and gradients),
//! a chunk of windows against the same windows one by one, depth targets, precise BN, and
//! `ivmp-train --resume` continuing a run bit for bit.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::tensor::{Device, Tensor, TensorData};
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp::util::Rng;
use ivmp_train::conv::{ConvGeom, conv2d};
use ivmp_train::data::{Chunk, Load, TrainData, depth_onehot, sem_targets};
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{self, Setup, TrainConfig};

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny")
}

fn fixture() -> TrainData {
    TrainData::open(&fixture_dir()).expect("fixture dataset")
}

fn vals<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .unwrap()
        .to_vec()
}

/// |a - b| <= atol + rtol |b| everywhere.
fn assert_close(what: &str, a: &[f32], b: &[f32], atol: f32, rtol: f32) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= atol + rtol * y.abs(),
            "{what}: element {i}: {x} vs {y} (atol {atol}, rtol {rtol})"
        );
    }
}

fn random(shape: [usize; 4], rng: &mut Rng, dev: &Device) -> Tensor<4> {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
    Tensor::from_data(TensorData::new(v, shape), dev)
}

#[test]
fn matmul_convs_match_burn_conv2d_with_gradients() {
    let dev = Device::flex().autodiff();
    let mut rng = Rng::new(11);
    // (n, cin, cout, h, w, k, stride, dil, groups): output-shift (cout < cin), im2col
    // (cout >= cin, strided), 1x1, dilated, depthwise (taps), odd sizes, a dilation whose
    // outer taps fall wholly in the padding.
    let cases = [
        (2, 12, 5, 9, 13, 3, 1, 1, 1),
        (1, 20, 6, 16, 16, 3, 1, 2, 1),
        (3, 3, 8, 11, 17, 3, 2, 1, 1),
        (2, 4, 10, 8, 8, 3, 1, 1, 1),
        (2, 6, 9, 7, 5, 1, 1, 1, 1),
        (2, 8, 8, 10, 12, 3, 2, 1, 8),
        (1, 5, 5, 9, 9, 5, 1, 1, 5),
        (1, 10, 3, 4, 6, 3, 1, 4, 1),
    ];
    for (n, ci, co, h, w, k, s, d, g) in cases {
        let p = d * (k - 1) / 2;
        let mut conv = Conv2dConfig::new([ci, co], [k, k])
            .with_stride([s, s])
            .with_dilation([d, d])
            .with_groups(g)
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .init(&dev);
        conv.weight = burn::module::Param::from_tensor(random([co, ci / g, k, k], &mut rng, &dev));
        let x = random([n, ci, h, w], &mut rng, &dev);
        let wv = conv.weight.val().detach().require_grad();
        let bv = conv.bias.as_ref().unwrap().val().detach().require_grad();
        let xa = x.clone().require_grad();
        let ya = conv.forward(xa.clone());
        let ga = (ya.clone() * ya.clone()).sum().backward();
        let xb = x.clone().require_grad();
        let geom = ConvGeom {
            k,
            stride: s,
            dil: d,
            groups: g,
        };
        let yb = conv2d(xb.clone(), wv.clone(), Some(bv.clone()), geom);
        let gb = (yb.clone() * yb.clone()).sum().backward();
        let what = format!("{ci}->{co} k{k} s{s} d{d} g{g}");
        assert_eq!(ya.dims(), yb.dims(), "{what}: output shape");
        assert_close(&format!("{what} y"), &vals(&yb), &vals(&ya), 1e-5, 1e-5);
        // The inference device (no graph: its own formulation of the output shift).
        let idev = Device::flex();
        let on = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), &idev);
        let bi = Tensor::<1>::from_data(bv.to_data(), &idev);
        let yi = conv2d(on(&x), on(&wv), Some(bi), geom);
        assert_close(
            &format!("{what} y (inference)"),
            &vals(&yi),
            &vals(&ya),
            1e-5,
            1e-5,
        );
        assert_close(
            &format!("{what} dx"),
            &vals(&xb.grad(&gb).unwrap()),
            &vals(&xa.grad(&ga).unwrap()),
            1e-4,
            1e-4,
        );
        assert_close(
            &format!("{what} dw"),
            &vals(&wv.grad(&gb).unwrap()),
            &vals(&conv.weight.val().grad(&ga).unwrap()),
            1e-3,
            1e-4,
        );
        assert_close(
            &format!("{what} db"),
            &vals(&bv.grad(&gb).unwrap()),
            &vals(&conv.bias.as_ref().unwrap().val().grad(&ga).unwrap()),
            1e-3,
            1e-4,
        );
    }
}

/// `ours` and `theirs` on x: the same output shape and values, and the same gradient at x of
/// the output weighted by random weights (so that every output element's gradient differs).
fn assert_same_op(
    what: &str,
    x: &Tensor<4>,
    rng: &mut Rng,
    ours: impl Fn(Tensor<4>) -> Tensor<4>,
    theirs: impl Fn(Tensor<4>) -> Tensor<4>,
) {
    let wt = random(theirs(x.clone()).dims(), rng, &x.device());
    let run = |f: &dyn Fn(Tensor<4>) -> Tensor<4>| {
        let xg = x.clone().require_grad();
        let y = f(xg.clone());
        let g = (y.clone() * wt.clone()).sum().backward();
        (y, xg.grad(&g).unwrap())
    };
    let ((ya, ga), (yb, gb)) = (run(&theirs), run(&ours));
    assert_eq!(ya.dims(), yb.dims(), "{what}: output shape");
    assert_close(what, &vals(&yb), &vals(&ya), 1e-6, 1e-5);
    assert_close(&format!("{what} dx"), &vals(&gb), &vals(&ga), 1e-6, 1e-5);
}

/// The resampling the BEV part trains with equals burn's `interpolate` (bilinear,
/// align_corners = false) and `avg_pool2d` (2x2, stride 2), outputs and input gradients,
/// at odd and even sizes and an extent of one.
#[test]
fn resampling_matches_burn_interpolate_and_avg_pool_with_gradients() {
    use burn::tensor::module::{avg_pool2d, interpolate};
    use burn::tensor::ops::{AvgPoolOptions, InterpolateMode, InterpolateOptions};
    let dev = Device::flex().autodiff();
    let mut rng = Rng::new(12);
    for shape in [[2, 3, 5, 7], [1, 4, 1, 6], [1, 2, 8, 8]] {
        let x = random(shape, &mut rng, &dev);
        assert_same_op(
            &format!("up2x {shape:?}"),
            &x,
            &mut rng,
            ivmp_train::resample::up2x,
            |x| {
                interpolate(
                    x,
                    InterpolateOptions::new(InterpolateMode::Bilinear)
                        .with_align_corners(false)
                        .with_scale_factor([2.0, 2.0]),
                )
            },
        );
        if shape[2] % 2 == 0 && shape[3] % 2 == 0 {
            assert_same_op(
                &format!("down2x {shape:?}"),
                &x,
                &mut rng,
                ivmp_train::resample::down2x,
                |x| avg_pool2d(x, AvgPoolOptions::new([2, 2]).with_stride([2, 2])),
            );
        }
    }
}

/// `plan_loss_through_maps = false` keeps L_P's gradient off the network: with L_P the only
/// loss, no tensor bigger than the planner's cost weights gets a non-zero gradient, where the
/// paper's end-to-end form reaches the backbone; the loss value is the same.
#[test]
fn the_planning_loss_can_be_kept_off_the_maps() {
    use burn::module::{ModuleVisitor, Param};
    struct Count<'a> {
        grads: &'a burn::tensor::Gradients,
        big_nonzero: usize,
        small_nonzero: usize,
    }
    impl ModuleVisitor for Count<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = p.val().grad(self.grads)
                && vals(&g).iter().any(|v| *v != 0.0)
            {
                if p.val().dims().iter().product::<usize>() > 16 {
                    self.big_nonzero += 1;
                } else {
                    self.small_nonzero += 1;
                }
            }
        }
    }
    let cfg = ModelConfig::small();
    let data = fixture();
    let variant = Variant::StudentNd;
    let win = data.window(1, false).unwrap();
    let mut seen = Vec::new();
    for through in [true, false] {
        let tc = TrainConfig {
            lambdas: ivmp_train::loss::Lambdas {
                m: 0.0,
                p: 1.0,
                depth: 0.0,
                ..Default::default()
            },
            plan_loss_through_maps: through,
            ..TrainConfig::default()
        };
        let s = Setup::new(&cfg, variant, &data.ds.rig, tc).unwrap();
        let net = IvmpNet::from_weights(&Weights::random(&cfg, variant, 5), &s.dev).unwrap();
        let (loss, parts) = train::loss(&s, &net, None, &win).unwrap();
        let grads = loss.backward();
        let mut c = Count {
            grads: &grads,
            big_nonzero: 0,
            small_nonzero: 0,
        };
        net.visit(&mut c);
        println!(
            "through maps {through}: L_P {:?}, {} network tensors and {} small ones with a gradient",
            parts.get("L_P"),
            c.big_nonzero,
            c.small_nonzero
        );
        assert!(
            c.small_nonzero > 0,
            "the planner's weights learn either way"
        );
        if through {
            assert!(c.big_nonzero > 20, "{} tensors", c.big_nonzero);
        } else {
            assert_eq!(c.big_nonzero, 0);
        }
        seen.push(parts.get("L_P").copied());
    }
    assert!(seen[0].is_some_and(|v| v > 0.0), "{seen:?}");
    assert_eq!(seen[0], seen[1]);
}

/// Every parameter of every variant gets a gradient from one window's loss, and a non-zero
/// one: no op of the training graph lets go of it (a hand-written SiLU that asked
/// `is_require_grad`, true for leaves only, handed intermediates on as constants and cut
/// the backbone off).
#[test]
fn every_parameter_gets_a_gradient() {
    use burn::module::{ModuleVisitor, Param};
    struct Check<'a> {
        grads: &'a burn::tensor::Gradients,
        params: usize,
        missing: usize,
        zero: usize,
    }
    impl ModuleVisitor for Check<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            // BatchNorm running statistics are state, not trained; the planner's cost weights
            // (4 values or fewer) are not read by IL, and may see the same feature on the
            // human's trajectory and the winning sample (the loss tests cover them).
            if !p.val().is_require_grad() || p.val().dims().iter().product::<usize>() <= 4 {
                return;
            }
            self.params += 1;
            match p.val().grad(self.grads) {
                None => {
                    self.missing += 1;
                    eprintln!("no gradient: {:?}", p.val().dims());
                }
                Some(g) => {
                    if vals(&g).iter().all(|v| *v == 0.0) {
                        self.zero += 1;
                        eprintln!("zero gradient: {:?}", p.val().dims());
                    }
                }
            }
        }
    }
    let cfg = ModelConfig::small();
    let data = fixture();
    for variant in [Variant::StudentNd, Variant::Teacher, Variant::Il] {
        let s = Setup::new(&cfg, variant, &data.ds.rig, TrainConfig::default()).unwrap();
        let net = IvmpNet::from_weights(&Weights::random(&cfg, variant, 5), &s.dev).unwrap();
        let win = data.window(1, variant.has_flow()).unwrap();
        let (loss, _) = train::loss(&s, &net, None, &win).unwrap();
        let grads = loss.backward();
        let mut c = Check {
            grads: &grads,
            params: 0,
            missing: 0,
            zero: 0,
        };
        net.visit(&mut c);
        println!("{}: {} parameters", variant.name(), c.params);
        assert!(
            c.params > 50,
            "{}: {} parameters visited",
            variant.name(),
            c.params
        );
        assert_eq!(
            (c.missing, c.zero),
            (0, 0),
            "{}: parameters without / with zero gradient",
            variant.name()
        );
    }
}

/// The forward of a chunk (frames shared, each splatted once, warps per window) equals the
/// forward of each window on its own (inference device: BN on running statistics).
#[test]
fn a_chunk_forward_equals_its_windows_one_by_one() {
    let cfg = ModelConfig::small();
    let data = fixture();
    let tc = TrainConfig {
        chunk: 3,
        ..TrainConfig::default()
    };
    for variant in [Variant::Teacher, Variant::Il] {
        let s = Setup::new(&cfg, variant, &data.ds.rig, tc.clone()).unwrap();
        let w = Weights::random(&cfg, variant, 3);
        let net = IvmpNet::from_weights(&w, &s.idev).unwrap();
        let load = Load {
            flow: variant.has_flow(),
            depth: false,
        };
        let ch = data.chunk(0, 0, 3, load).unwrap();
        assert_eq!((ch.len(), ch.images.len()), (3, 7));
        let out = net
            .forward_chunk(
                &s.arch,
                &ch.input(&cfg, &s.idev).unwrap(),
                &s.ilift.plan_chunk(&ch.poses, 3, &s.idev),
            )
            .unwrap();
        for i in 0..3 {
            let win = data.load(i, load).unwrap();
            assert_eq!(win.poses, ch.wins[i].poses, "window {i}: poses");
            let one = net
                .forward(
                    &s.arch,
                    &win.input(&cfg, &s.idev).unwrap(),
                    &s.ilift.plan(&win.poses, &s.idev),
                )
                .unwrap();
            let o = &out.wins[i];
            let what = format!("{} window {i}", variant.name());
            assert_close(
                &format!("{what} F_b"),
                &vals(&o.fb),
                &vals(&one.fb),
                1e-5,
                1e-5,
            );
            assert_close(
                &format!("{what} logits"),
                &vals(&o.logits),
                &vals(&one.logits),
                1e-4,
                1e-4,
            );
            if let (Some(a), Some(b)) = (&o.il, &one.il) {
                assert_close(&format!("{what} IL"), &vals(a), &vals(b), 1e-4, 1e-4);
            }
        }
    }
}

#[test]
fn depth_targets_take_the_nearest_surface_of_each_patch() {
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let lift = cfg.lift();
    let (fw, s, d) = (lift.feat_w(), lift.stride, lift.bins);
    let fh = lift.feat_h();
    // One frame, six cameras, all sky except: camera 0 patch (0, 0) with 20.3 m and one
    // pixel at 10.2 m (-> bin 6); camera 1 patch (1, 2) at 200 m (beyond the bins: none);
    // camera 2 patch (0, 1) at 3.4 m (bin round(-0.6) = -1: none), (0, 3) at 3.6 m (bin 0).
    let mut frame = vec![0f32; 6 * w * h];
    for y in 0..s {
        for x in 0..s {
            frame[y * w + x] = 20.3;
            frame[w * h + (s + y) * w + 2 * s + x] = 200.0;
            frame[2 * w * h + y * w + s + x] = 3.4;
            frame[2 * w * h + y * w + 3 * s + x] = 3.6;
        }
    }
    frame[3 * w + 5] = 10.2;
    let (t, n) = depth_onehot(&[frame], w, h, &cfg);
    assert_eq!(n, 2);
    assert_eq!(t.len(), 6 * d * fh * fw);
    assert_eq!(t.iter().sum::<f32>(), 2.0);
    assert_eq!(t[6 * fh * fw], 1.0, "camera 0, bin 6, pixel (0, 0)");
    assert_eq!(t[2 * d * fh * fw + 3], 1.0, "camera 2, bin 0, pixel (0, 3)");
}

/// Two ground points placed by the rig's forward projection (`Rig::project`, not the
/// back-projection the targets use), one seen by the front camera and one behind: each lands
/// on its own cell's classes, every other pixel (sky) gets no target. Neighbouring cells hold
/// other classes, so a cell, a camera or an axis off by one reads the wrong bits.
#[test]
fn semantic_targets_take_the_classes_of_the_cell_under_each_pixel() {
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let lift = cfg.lift();
    let (fh, fw, s) = (lift.feat_h(), lift.feat_w(), lift.stride);
    let grid = cfg.output;
    let rig = ivmp::geometry::Rig::nuscenes_like(w as u32, h as u32);
    let mats = ivmp::geometry::rig_matrices(&rig);
    // Every cell a lane divider, except the two target cells and the rows beside them.
    let mut bits = vec![0b0010u8; grid.rows * grid.cols];
    let centre = |r: usize, q: usize| {
        glam::Vec3::new(
            grid.x_max - (r as f32 + 0.5) * grid.cell,
            grid.y_max - (q as f32 + 0.5) * grid.cell,
            0.0,
        )
    };
    let cases = [((50usize, 66usize), 0b0101u8), ((80, 62), 0b1001)];
    let mut depth = vec![0f32; 6 * w * h];
    let mut expect = Vec::new();
    for &((r, q), b) in &cases {
        bits[r * grid.cols + q] = b;
        let p = rig.project(centre(r, q)).expect("the point is seen");
        let (x, y) = (p.u as usize, p.v as usize);
        depth[p.cam * w * h + y * w + x] = p.depth;
        expect.push((p.cam, y / s, x / s, b));
    }
    assert_ne!(expect[0].0, expect[1].0, "two cameras");
    let (t, m, n) = sem_targets(&depth, (w, h), &mats, &bits, &grid, &cfg);
    assert_eq!(n, 2);
    assert_eq!((t.len(), m.len()), (6 * 4 * fh * fw, 6 * fh * fw));
    assert_eq!(m.iter().sum::<f32>(), 2.0);
    for &(cam, fy, fx, b) in &expect {
        assert_eq!(
            m[(cam * fh + fy) * fw + fx],
            1.0,
            "camera {cam} pixel ({fy}, {fx})"
        );
        for k in 0..4 {
            let want = ((b >> k) & 1) as f32;
            assert_eq!(
                t[((cam * 4 + k) * fh + fy) * fw + fx],
                want,
                "camera {cam} pixel ({fy}, {fx}) class {k}"
            );
        }
    }
    assert_eq!(t.iter().sum::<f32>(), 4.0, "no other pixel has a class");
}

/// The semantic loss against the formula by hand: weighted binary cross entropy with logits,
/// masked, the mean over the masked pixels and the four classes.
#[test]
fn semantic_loss_is_the_masked_weighted_binary_cross_entropy() {
    let dev = Device::flex();
    let mut rng = Rng::new(5);
    let (n, hh, ww) = (2usize, 3usize, 2usize);
    let px = n * hh * ww;
    let x: Vec<f32> = (0..px * 4).map(|_| rng.range(-30.0, 30.0)).collect();
    let t: Vec<f32> = (0..px * 4)
        .map(|_| (rng.range(0.0, 1.0) > 0.5) as u8 as f32)
        .collect();
    let m: Vec<f32> = (0..px).map(|i| (i % 3 != 0) as u8 as f32).collect();
    let count = m.iter().sum::<f32>() as usize;
    let pw = [1.0, 4.0, 4.0, 8.0];
    let tensor = |v: &[f32], c: usize| {
        Tensor::<4>::from_data(TensorData::new(v.to_vec(), [n, c, hh, ww]), &dev)
    };
    let got = vals(&ivmp_train::loss::sem_bce(
        tensor(&x, 4),
        tensor(&t, 4),
        tensor(&m, 1),
        count,
        pw,
    ))[0];
    let mut want = 0f64;
    for b in 0..n {
        for (c, &pwc) in pw.iter().enumerate() {
            for p in 0..hh * ww {
                let i = (b * 4 + c) * hh * ww + p;
                if m[b * hh * ww + p] == 0.0 {
                    continue;
                }
                let sig = 1.0 / (1.0 + (-(x[i] as f64)).exp());
                let (y, wt) = (t[i] as f64, if t[i] > 0.5 { pwc as f64 } else { 1.0 });
                // -log of a probability that rounds to 0 in f64 is the logit's size.
                let nll = if y > 0.5 {
                    -sig.max(1e-300).ln()
                } else {
                    -(1.0 - sig).max(1e-300).ln()
                };
                want += wt * nll;
            }
        }
    }
    want /= (count * 4) as f64;
    assert!(
        (got as f64 - want).abs() <= 1e-5 + 1e-5 * want.abs(),
        "sem_bce {got} vs {want}"
    );
}

/// After precise BN on a single window, inference (running statistics) reproduces the
/// training-mode forward (batch statistics) of that window.
#[test]
fn precise_bn_makes_inference_normalise_as_training_did() {
    let cfg = ModelConfig::small();
    let data = fixture();
    let s = Setup::new(
        &cfg,
        Variant::StudentNd,
        &data.ds.rig,
        TrainConfig::default(),
    )
    .unwrap();
    let w = Weights::random(&cfg, Variant::StudentNd, 4);
    let net = IvmpNet::from_weights(&w, &s.dev).unwrap();
    let win = data.window(1, false).unwrap();
    let train_mode = net
        .forward(
            &s.arch,
            &win.input(&cfg, &s.dev).unwrap(),
            &s.lift.plan(&win.poses, &s.dev),
        )
        .unwrap();
    // Inference: the net's snapshot on the plain device, BN on its running statistics.
    let infer = |n: &IvmpNet| {
        n.valid()
            .forward(
                &s.arch,
                &win.input(&cfg, &s.idev).unwrap(),
                &s.ilift.plan(&win.poses, &s.idev),
            )
            .unwrap()
    };
    let before = infer(&net);
    let fixed = train::precise_bn(&s, &net, &w, &[Chunk::of(&win)]).unwrap();
    let after = infer(&fixed);
    let t = vals(&train_mode.logits);
    let gap = |o: &[f32]| {
        o.iter()
            .zip(&t)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max)
    };
    let (g0, g1) = (gap(&vals(&before.logits)), gap(&vals(&after.logits)));
    println!("max |inference - training| logits: running stats {g0:.3e}, precise BN {g1:.3e}");
    assert!(
        g0 > 1e-2,
        "the initial running statistics already fit ({g0})"
    );
    assert!(g1 < 2e-3, "precise BN leaves a gap of {g1}");
}

fn run_train(args: &[&str]) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ivmp-train"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("ivmp-train runs");
    assert!(
        out.status.success(),
        "ivmp-train {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `weights/train.json` with `edits`, one validation window and no timed checkpoint, written
/// into `base`.
fn test_config(base: &Path, edits: &[(&str, serde_json::Value)]) -> std::path::PathBuf {
    let mut tc: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/train.json"),
        )
        .unwrap(),
    )
    .unwrap();
    tc["val_samples"] = 1.into();
    tc["checkpoint_minutes"] = 1000.0.into();
    for (k, v) in edits {
        tc[*k] = v.clone();
    }
    let cfg = base.join("train.json");
    std::fs::write(&cfg, tc.to_string()).unwrap();
    cfg
}

/// The losses logged in `d/s.csv`, one line per step without the seconds column (which
/// differs from run to run).
fn losses(d: &Path) -> Vec<String> {
    std::fs::read_to_string(d.join("s.csv"))
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            [&f[..1], &f[2..]].concat().join(",")
        })
        .collect()
}

/// Runs `a` and `b` (`s.*` in each) ended with the same checkpoint (weights and AdamW
/// moments), final weights and logged losses, bit for bit.
fn assert_same_run(a: &Path, b: &Path, what: &str) {
    let (ta, tb) = (
        tensors(&a.join("s.ckpt.safetensors")),
        tensors(&b.join("s.ckpt.safetensors")),
    );
    assert!(ta.iter().any(|(n, _)| n.starts_with("adamw.m.")));
    assert!(ta.iter().any(|(n, _)| n.starts_with("adamw.v.")));
    assert_eq!(ta.len(), tb.len());
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "checkpoint tensor {} differs {what}", x.0);
    }
    assert_eq!(
        tensors(&a.join("s.safetensors")),
        tensors(&b.join("s.safetensors")),
        "final weights differ {what}"
    );
    assert_eq!(losses(a), losses(b), "logged losses differ {what}");
}

/// The tensors of a checkpoint (weights + AdamW moments), read with the safetensors crate.
fn tensors(p: &Path) -> Vec<(String, Vec<u8>)> {
    let b = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&b).unwrap();
    let mut v: Vec<(String, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.data().to_vec()))
        .collect();
    v.sort();
    v
}

/// Four steps in one run, and two steps then `--resume` for two more, give the same weights,
/// optimizer state, loss log and final weights, bit for bit.
#[test]
fn resume_continues_a_run_bit_for_bit() {
    let base = std::env::temp_dir().join(format!("ivmp_resume_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let cfg = test_config(
        &base,
        &[
            ("steps", 4.into()),
            ("chunk", 2.into()),
            ("val_every", 2.into()),
            ("precise_bn_windows", 2.into()),
            ("class_pos_weight", serde_json::json!([1.0, 4.0, 4.0, 8.0])),
        ],
    );
    let fx = fixture_dir();
    let (fx, cfg) = (fx.to_str().unwrap(), cfg.to_str().unwrap());
    let (a, b) = (base.join("a"), base.join("b"));
    let out = |d: &Path| d.join("s.safetensors").to_str().unwrap().to_string();
    let common = ["ivmp-s-nd", "--data", fx, "--val", fx, "--config", cfg];
    run_train(&[&common[..], &["--out", &out(&a)]].concat());
    run_train(&[&common[..], &["--out", &out(&b), "--steps", "2"]].concat());
    let ck = b.join("s.ckpt.safetensors");
    let ck = ck.to_str().unwrap();
    run_train(&[&common[..], &["--out", &out(&b), "--resume", ck]].concat());
    assert_same_run(&a, &b, "after resume");
    // The log has each step once.
    assert_eq!(losses(&a).len(), 5);
    // The weights say which positive weights their maps were trained with (the planner
    // undoes them).
    for d in [&a, &b] {
        let w = ivmp::model::weights::Weights::load(Path::new(&out(d))).unwrap();
        assert_eq!(w.calibration.pos_weight, [1.0, 4.0, 4.0, 8.0]);
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// Data parallelism over two processes (`--peer-socket`, `--rank`): a run with `workers` 2
/// whose two chunks per step are computed by two processes that exchange their gradients
/// gives the bits of the same run in one process (two threads), in the weights, the
/// checkpoint (AdamW state included) and the logged losses; the follower writes nothing.
#[test]
fn two_processes_train_as_one() {
    let base = std::env::temp_dir().join(format!("ivmp_peer_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let cfg = test_config(
        &base,
        &[
            ("steps", 3.into()),
            ("chunk", 1.into()),
            ("workers", 2.into()),
            ("val_every", 3.into()),
            ("precise_bn_windows", 1.into()),
        ],
    );
    let fx = fixture_dir();
    let (fx, cfg) = (fx.to_str().unwrap(), cfg.to_str().unwrap());
    let (a, b, f) = (base.join("a"), base.join("b"), base.join("f"));
    let out = |d: &Path| d.join("s.safetensors").to_str().unwrap().to_string();
    let common = ["ivmp-s-nd", "--data", fx, "--val", fx, "--config", cfg];
    run_train(&[&common[..], &["--out", &out(&a)]].concat());
    let sock = base.join("peer.sock");
    let sock = sock.to_str().unwrap();
    let follower = std::process::Command::new(env!("CARGO_BIN_EXE_ivmp-train"))
        .args(
            [
                &common[..],
                &["--out", &out(&f), "--peer-socket", sock, "--rank", "1"],
            ]
            .concat(),
        )
        .spawn()
        .expect("the follower starts");
    run_train(
        &[
            &common[..],
            &["--out", &out(&b), "--peer-socket", sock, "--rank", "0"],
        ]
        .concat(),
    );
    let o = follower.wait_with_output().expect("the follower ends");
    assert!(o.status.success(), "follower failed");
    assert_same_run(&a, &b, "between one and two processes");
    assert_eq!(losses(&a).len(), 4);
    assert!(!f.exists(), "the follower wrote {}", f.display());
    assert!(
        !Path::new(sock).exists(),
        "the leader left its socket behind"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// The teacher trains on the estimator's flow by default: a data set without a finished
/// `ivmp dataset flow` is refused with the command to run, before any step.
#[test]
fn teacher_refuses_data_without_estimated_flow() {
    let fx = fixture_dir();
    let fx = fx.to_str().unwrap();
    let dir = std::env::temp_dir().join(format!("ivmp_noflow_{}", std::process::id()));
    let out = dir.join("t.safetensors");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_ivmp-train"))
        .args(["ivmp-t", "--data", fx, "--out", out.to_str().unwrap()])
        .output()
        .expect("ivmp-train runs");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "trained without estimated flow");
    assert!(err.contains("ivmp dataset flow"), "{err}");
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// IEEE 754 binary16 (little-endian bits) to f32, written from the format's definition.
fn f16_bits_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f32;
    match exp {
        0 => sign * frac * 2f32.powi(-24),
        31 if frac == 0.0 => sign * f32::INFINITY,
        31 => f32::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

/// `--teacher-cache`: a student run with a cold cache (3 windows, 4 steps: three written, one
/// read back) and the same run with the cache warm (every window read, no flow loaded) give
/// the same weights, AdamW state and losses, bit for bit; the files decode, read by the
/// safetensors layout alone (8-byte little-endian header length, JSON header, F16 data), to
/// the values the cache's reader returns and to the teacher's forward within f16 rounding; a
/// damaged file is an error naming it.
#[test]
fn a_teacher_cache_gives_the_same_run_cold_and_warm() {
    let base = std::env::temp_dir().join(format!("ivmp_tcache_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let cfg = ModelConfig::small();
    let tw = Weights::random(&cfg, Variant::Teacher, 2);
    let tpath = base.join("t.safetensors");
    tw.save(&tpath).unwrap();
    let conf = test_config(
        &base,
        &[
            ("steps", 4.into()),
            ("chunk", 1.into()),
            ("val_every", 4.into()),
            ("precise_bn_windows", 1.into()),
        ],
    );
    let fx = fixture_dir();
    let cache_root = base.join("cache");
    let (fxs, confs, ts, cs) = (
        fx.to_str().unwrap(),
        conf.to_str().unwrap(),
        tpath.to_str().unwrap(),
        cache_root.to_str().unwrap(),
    );
    let (a, b) = (base.join("a"), base.join("b"));
    let out = |d: &Path| d.join("s.safetensors").to_str().unwrap().to_string();
    let common = [
        "ivmp-s",
        "--data",
        fxs,
        "--val",
        fxs,
        "--config",
        confs,
        "--teacher",
        ts,
        "--flow",
        "exact",
        "--teacher-cache",
        cs,
    ];
    run_train(&[&common[..], &["--out", &out(&a)]].concat());
    let data = fixture();
    let cache = ivmp_train::tcache::TeacherCache::open(
        &cache_root,
        &tw,
        ivmp::data::flow_est::FlowInput::Exact,
        &data,
    )
    .unwrap();
    let mut files: Vec<String> = std::fs::read_dir(&cache.dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let want: Vec<String> = data
        .items
        .iter()
        .map(|&o| {
            cache
                .path(o)
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    assert_eq!(files, want, "one file per window, no temporary left");
    run_train(&[&common[..], &["--out", &out(&b)]].concat());
    assert_same_run(&a, &b, "with a cold and a warm teacher cache");

    // The teacher's forward on window 1, here, against its file read by the layout alone.
    let s = Setup::new(&cfg, Variant::Student, &data.ds.rig, TrainConfig::default()).unwrap();
    let teacher = train::Teacher {
        arch: tw.arch(),
        net: IvmpNet::from_weights(&tw, &s.idev).unwrap(),
        cache: None,
    };
    let win = data.window(1, true).unwrap();
    let origin = win.origin;
    let fresh = teacher.outputs(&s, &Chunk::of(&win)).unwrap();
    let got = cache
        .get(origin, &s.idev)
        .unwrap()
        .expect("window 1 cached");
    let bytes = std::fs::read(cache.path(origin)).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    assert_eq!(header["__metadata__"]["format"], "ivmp-teacher-cache");
    for (name, ours, f32s) in [
        ("fb", vals(&got.fb), vals(&fresh[0].fb)),
        ("logits", vals(&got.logits), vals(&fresh[0].logits)),
    ] {
        let h = &header[name];
        assert_eq!(h["dtype"], "F16", "{name}");
        let shape: Vec<usize> = h["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let (lo, hi) = (
            h["data_offsets"][0].as_u64().unwrap() as usize,
            h["data_offsets"][1].as_u64().unwrap() as usize,
        );
        let raw = &bytes[8 + n + lo..8 + n + hi];
        assert_eq!(raw.len(), 2 * shape.iter().product::<usize>(), "{name}");
        let decoded: Vec<f32> = raw
            .chunks_exact(2)
            .map(|b| f16_bits_to_f32(u16::from_le_bytes([b[0], b[1]])))
            .collect();
        assert!(
            decoded == ours,
            "{name}: the cache's reader and the layout disagree"
        );
        // f16 keeps 11 significant bits: half an ulp is 2^-11 relative.
        assert_close(name, &decoded, &f32s, 1e-6, 5e-4);
        assert!(decoded.iter().any(|v| *v != 0.0), "{name} is all zeros");
    }
    // A torn file names itself.
    std::fs::write(cache.path(origin), &bytes[..bytes.len() / 2]).unwrap();
    let err = format!("{:#}", cache.get(origin, &s.idev).err().expect("an error"));
    assert!(
        err.contains(&cache.path(origin).display().to_string()),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// `small` weights at `small4u` (`Weights::reconfigure`: the skip starts at zero) give the
/// lift the bilinear 2x of what they gave it at `small`: the context exactly (every op on
/// the way is linear after the trunk), the depth logits too (softmax of the upsampled logits);
/// with the skip moved off zero the context changes. The trunk is shared: the same weights
/// and the same images give the same stride-8 features at both configs.
#[test]
fn the_upsampled_head_starts_as_the_stride_8_head_upsampled() {
    let dev = Device::flex();
    let mut rng = Rng::new(41);
    let (c8, c4) = (ModelConfig::small(), ModelConfig::small4u());
    let w8 = Weights::random(&c8, Variant::StudentNd, 9);
    let w4 = w8.clone().reconfigure(&c4).unwrap();
    let x = random([6, 3, c8.image_h, c8.image_w], &mut rng, &dev);
    let net8 = IvmpNet::from_weights(&w8, &dev).unwrap();
    let net4 = IvmpNet::from_weights(&w4, &dev).unwrap();
    let (a8, a4) = (
        ivmp::model::arch::Arch::new(&c8),
        ivmp::model::arch::Arch::new(&c4),
    );
    let (d8, x8) = net8.features(&a8, x.clone(), None).unwrap();
    let (d4, x4) = net4.features(&a4, x.clone(), None).unwrap();
    let (l4, l8) = (c4.lift(), c8.lift());
    assert_eq!(x4.dims(), [6, c4.channels, l4.feat_h(), l4.feat_w()]);
    assert_eq!(
        (l4.feat_h(), l4.feat_w()),
        (2 * l8.feat_h(), 2 * l8.feat_w())
    );
    let up = ivmp_train::resample::up2x(x8.clone());
    assert_close("context", &vals(&x4), &vals(&up), 1e-5, 1e-5);
    // Depth: the upsampled distribution is a different one, but its logits are the upsampled
    // logits, so log pi4 - up(log pi8) is constant over the bins of each pixel.
    let diff = d4.log() - ivmp_train::resample::up2x(d8.log());
    let spread = diff.clone().max_dim(1) - diff.min_dim(1);
    let worst = vals(&spread).into_iter().fold(0f32, f32::max);
    assert!(
        worst < 1e-3,
        "depth logits are not the upsampled ones: {worst}"
    );
    // The skip is wired: moved off zero, it changes the context.
    let mut w4b = w4.clone();
    let (_, sk) = w4b.tensors.get_mut("backbone.skip.weight").unwrap();
    for (i, v) in sk.iter_mut().enumerate() {
        *v = 0.05 * ((i as f32) * 0.37).sin();
    }
    let net4b = IvmpNet::from_weights(&w4b, &dev).unwrap();
    let (_, x4b) = net4b.features(&a4, x, None).unwrap();
    let moved = vals(&(x4b - x4).abs()).into_iter().fold(0f32, f32::max);
    assert!(moved > 1e-3, "the skip has no effect: {moved}");
}
