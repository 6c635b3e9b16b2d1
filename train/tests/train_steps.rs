//! CI-sized training: 20 AdamW steps of IVMP-S-ND (L_M + L_P) on the 3-sample fixture lower
//! the loss on those samples, and the result exports to weights the runtime accepts.

use std::path::Path;
use std::time::Instant;

use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp_train::data::TrainData;
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{self, Setup, TrainConfig};

#[test]
fn twenty_steps_on_the_fixture_lower_the_loss() {
    let cfg = ModelConfig::small();
    let data = TrainData::open(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny"))
        .expect("fixture dataset");
    let tc = TrainConfig::default();
    let setup = Setup::new(&cfg, Variant::StudentNd, &data.ds.rig, tc.clone()).unwrap();
    let w0 = Weights::random(&cfg, Variant::StudentNd, 5);
    let mut net = IvmpNet::from_weights(&w0, &setup.dev).unwrap();
    let wins: Vec<_> = (0..data.items.len())
        .map(|i| data.window(i, false).unwrap())
        .collect();
    let total = |net: &IvmpNet| -> f32 {
        wins.iter()
            .map(|w| train::loss(&setup, net, None, w).unwrap().1["total"])
            .sum::<f32>()
            / wins.len() as f32
    };
    let before = total(&net);
    let mut optim = train::optimizer(&tc);
    let t0 = Instant::now();
    let mut curve = Vec::new();
    for step in 0..20 {
        let (n, parts) =
            train::step(&setup, net, &mut optim, None, &wins[step % wins.len()]).unwrap();
        net = n;
        curve.push(parts["total"]);
    }
    let per_step = t0.elapsed().as_secs_f64() / 20.0;
    let after = total(&net);
    println!("loss {before:.4} -> {after:.4} in 20 steps ({per_step:.2} s/step); curve {curve:?}");
    assert!(after < before, "loss did not decrease: {before} -> {after}");
    let w = net.valid_weights(&w0).unwrap();
    let back = Weights::from_bytes(&w.to_bytes().unwrap(), Path::new("mem")).unwrap();
    assert_eq!(back.variant, Variant::StudentNd);
}
