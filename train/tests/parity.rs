//! Runtime WGSL forward (`Net`, Mode::Full, lavapipe) vs the burn training forward of the same
//! weights on the committed fixture (`tests/fixtures/tiny`, 3 samples): map logits agree within
//! 1e-3 (max abs), the IL trajectory too, and the GPU planner picks the same trajectory on both
//! maps. Weights: the shipped `weights/<variant>.safetensors` when present, else seeded random
//! weights after two burn training steps (so BN statistics and w have moved).

use std::path::Path;
use std::sync::OnceLock;

use burn::tensor::Device;
use ivmp::gpu::{Gpu, GpuOptions};
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::net::{Mode, Net, NetOptions};
use ivmp::model::weights::{BackboneNorm, Weights};
use ivmp::plan::{Maps, Planner, PlannerConfig, State};
use ivmp_train::data::TrainData;
use ivmp_train::loss;
use ivmp_train::model::{self, IvmpNet};
use ivmp_train::train::{self, Setup, TrainConfig};

fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| {
        ivmp::cli::ensure_lp_threads();
        Gpu::new(&GpuOptions::default()).expect("a GPU adapter (install mesa-vulkan-drivers)")
    })
}

fn fixture() -> TrainData {
    TrainData::open(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny"))
        .expect("fixture dataset")
}

fn values(t: burn::tensor::Tensor<4>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .unwrap()
        .to_vec()
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(
            0f32,
            |m, v| if v.is_nan() { f32::INFINITY } else { m.max(v) },
        )
}

/// The shipped weights, or random weights after two training steps on the fixture.
fn weights(variant: Variant, data: &TrainData, cfg: &ModelConfig) -> (Weights, &'static str) {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../weights")
        .join(format!("{}.safetensors", variant.name()));
    if shipped.exists() {
        return (Weights::load(&shipped).unwrap(), "shipped");
    }
    let tc = TrainConfig::default();
    let w0 = Weights::random(cfg, variant, 21);
    // The student needs a teacher to train; its graph equals S-ND's, which trains alone.
    let train_as = if variant == Variant::Student {
        Variant::StudentNd
    } else {
        variant
    };
    let setup = Setup::new(cfg, train_as, &data.ds.rig, tc.clone()).unwrap();
    let mut net = IvmpNet::from_weights(&w0, &setup.dev).unwrap();
    let mut optim = train::optimizer(&tc);
    for i in 0..2 {
        let win = data.window(i, variant.has_flow()).unwrap();
        net = train::step(&setup, net, &mut optim, None, &win).unwrap().0;
    }
    (net.valid_weights(&w0).unwrap(), "random + 2 steps")
}

/// Both backbone normalisations, whichever the weights carry and the other.
fn parity(variant: Variant) {
    let cfg = ModelConfig::small();
    let data = fixture();
    let (w, kind) = weights(variant, &data, &cfg);
    for norm in [BackboneNorm::Frame, BackboneNorm::Running] {
        let w = Weights {
            backbone_norm: norm,
            ..w.clone()
        };
        parity_of(
            variant,
            &cfg,
            &data,
            &w,
            &format!("{kind}, {}", norm.name()),
        );
    }
}

fn parity_of(variant: Variant, cfg: &ModelConfig, data: &TrainData, w: &Weights, kind: &str) {
    let (cfg, w) = (cfg.clone(), w.clone());
    let rig = data.ds.rig.clone();
    let win = data.window(2, variant.has_flow()).unwrap();
    let frames = win.frames();

    let mut net = Net::build(gpu(), &w, &rig, &NetOptions::native(&w, Mode::Full)).unwrap();
    net.run(&frames, win.ego).unwrap();
    let gpu_logits = net.logits().unwrap().to_vec();
    let gpu_maps = net.maps().unwrap().to_vec();
    let gpu_il = net.il_trajectory().unwrap().map(|t| t.to_vec());

    let dev = Device::flex();
    let bnet = IvmpNet::from_weights(&w, &dev).unwrap();
    let setup = Setup::new(&cfg, variant, &rig, TrainConfig::default()).unwrap();
    let input = win.input(&cfg, &dev).unwrap();
    let out = bnet
        .forward(&setup.arch, &input, &setup.ilift.plan(&win.poses, &dev))
        .unwrap();
    // burn is NCHW, the runtime NHWC.
    let logits = values(out.logits.clone().permute([0, 2, 3, 1]));
    let maps = values(model::maps(out.logits.clone()).permute([0, 2, 3, 1]));
    let scale = gpu_logits.iter().fold(0f32, |m, v| m.max(v.abs()));
    let err = max_abs(&logits, &gpu_logits);
    println!(
        "{} ({kind}): logits max |x| {scale:.3}, max abs err {err:.2e}, maps err {:.2e}",
        variant.name(),
        max_abs(&maps, &gpu_maps)
    );
    assert!(scale > 1e-2, "degenerate logits");
    assert!(err <= 1e-3, "{}: logits differ by {err}", variant.name());

    if let Some(g) = gpu_il {
        let t = out
            .il
            .unwrap()
            .to_data()
            .convert::<f32>()
            .as_slice::<f32>()
            .unwrap()
            .to_vec();
        let e = max_abs(&t, &g);
        println!("{}: IL trajectory max abs err {e:.2e}", variant.name());
        assert!(e <= 1e-3, "IL trajectory differs by {e}");
    }

    // The same chosen trajectory from the GPU planner on both maps.
    let cw = ivmp::pipeline::cost_weights(&w).unwrap();
    let pcfg = PlannerConfig::default();
    let mut planner = Planner::new(gpu(), &pcfg, &cw).unwrap();
    let ego = State::from_slice(&win.ego);
    let route = loss::route_of(&win.route, setup.tc.route_speed);
    let a = planner.plan(&ego, &route, Maps::Host(&gpu_maps)).unwrap();
    let b = planner.plan(&ego, &route, Maps::Host(&maps)).unwrap();
    println!(
        "{}: chosen sample {} (cost {:.4}) vs {} (cost {:.4})",
        variant.name(),
        a.chosen.index,
        a.chosen.costs.total,
        b.chosen.index,
        b.chosen.costs.total
    );
    assert_eq!(
        a.chosen.index, b.chosen.index,
        "different chosen trajectories"
    );
    // Under a fallback the safe stop is chosen on both; the argmin behind it must agree too.
    let argmin = |p: &ivmp::plan::Plan| match p.fallback {
        Some(_) => p.runners_up.first().map(|c| c.index),
        None => Some(p.chosen.index),
    };
    println!(
        "{}: argmin {:?} vs {:?}",
        variant.name(),
        argmin(&a),
        argmin(&b)
    );
    assert_eq!(argmin(&a), argmin(&b), "different argmin trajectories");
    assert_eq!(
        a.fallback.map(|f| std::mem::discriminant(&f)),
        b.fallback.map(|f| std::mem::discriminant(&f))
    );
}

#[test]
fn parity_student_runtime_vs_burn() {
    parity(Variant::Student);
}

#[test]
fn parity_teacher_runtime_vs_burn() {
    parity(Variant::Teacher);
}

/// `small4u` (the lift at stride 4 from the upsampled stride-8 head plus the skip): the
/// teacher's weights reconfigured there with the skip moved off zero, so both the skip and
/// the upsampled flow features are in the comparison.
#[test]
fn parity_upsampled_head_runtime_vs_burn() {
    let data = fixture();
    let (w, kind) = weights(Variant::Teacher, &data, &ModelConfig::small());
    let cfg = ModelConfig::small4u();
    let mut w = w.reconfigure(&cfg).unwrap();
    for (name, (_, v)) in w.tensors.iter_mut() {
        if name.starts_with("backbone.skip.") {
            for (i, x) in v.iter_mut().enumerate() {
                *x = 0.05 * ((i as f32) * 0.61).sin();
            }
        }
    }
    parity_of(
        Variant::Teacher,
        &cfg,
        &data,
        &w,
        &format!("{kind}, small4u"),
    );
}

#[test]
fn parity_il_runtime_vs_burn() {
    parity(Variant::Il);
}
