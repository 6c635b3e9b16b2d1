//! Training steps hold their memory: the student's (with its frozen teacher's forward on the
//! inference device) resident size stays flat over steps on the committed fixture. Its own
//! test binary, so that no other test's allocations share the process.

use std::path::Path;

use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp_train::data::TrainData;
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{self, Setup, Teacher, TrainConfig};

fn resident_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    let kb: f64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/self/status");
    kb / 1024.0
}

#[test]
fn student_steps_do_not_grow_memory() {
    let cfg = ModelConfig::small();
    let data = TrainData::open(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny"))
        .expect("fixture dataset");
    let tc = TrainConfig::default();
    let s = Setup::new(&cfg, Variant::Student, &data.ds.rig, tc.clone()).unwrap();
    let tw = Weights::random(&cfg, Variant::Teacher, 2);
    let teacher = Teacher {
        arch: tw.arch(),
        net: IvmpNet::from_weights(&tw, &s.idev).unwrap(),
        cache: None,
    };
    let mut net =
        IvmpNet::from_weights(&Weights::random(&cfg, Variant::Student, 1), &s.dev).unwrap();
    let mut optim = train::optimizer(&tc);
    let win = data.window(1, true).unwrap();
    let mut step = |net: IvmpNet| {
        train::step(&s, net, &mut optim, Some(&teacher), &win)
            .unwrap()
            .0
    };
    for _ in 0..3 {
        net = step(net);
    }
    let before = resident_mb();
    for _ in 0..6 {
        net = step(net);
    }
    let grown = resident_mb() - before;
    println!("resident {before:.0} MB after 3 steps, +{grown:.0} MB over 6 more");
    // A per-step leak of the teacher's activations (~130 MB per step at this size) would
    // add ~800 MB; allocator noise is tens of MB.
    assert!(grown < 250.0, "6 steps grew the process by {grown:.0} MB");
}
