//! Per-node profile of one streaming frame of the small student (random weights).
#![allow(clippy::unwrap_used, clippy::expect_used)]
use ivmp::model::{arch::Variant, config::ModelConfig, net::*, weights::Weights};
fn main() {
    ivmp::cli::ensure_lp_threads();
    let gpu = ivmp::gpu::Gpu::new(&Default::default()).unwrap();
    let cfg = ModelConfig::small();
    let rig = ivmp::geometry::rig::Rig::nuscenes_like(176, 64);
    let w = Weights::random(&cfg, Variant::Student, 1);
    let img = vec![100u8; 176 * 64 * 3];
    let opts = NetOptions::new(Mode::Streaming, 176, 64).profile(true);
    let mut net = Net::build(&gpu, &w, &rig, &opts).unwrap();
    let f = || FrameInput {
        images: std::array::from_fn(|_| img.as_slice()),
        width: 176,
        height: 64,
        pose: Default::default(),
        flow: None,
    };
    for _ in 0..3 {
        net.run(&[f()], [0.0; 6]).unwrap();
    }
    let t0 = std::time::Instant::now();
    net.run(&[f()], [0.0; 6]).unwrap();
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let mut t = net.graph.timings().to_vec();
    let sum: f64 = t.iter().map(|x| x.ms).sum();
    let mut groups: std::collections::BTreeMap<String, f64> = Default::default();
    for x in &t {
        let k = x.name.split('.').take(2).collect::<Vec<_>>().join(".");
        *groups.entry(k).or_default() += x.ms;
    }
    t.sort_by(|a, b| b.ms.total_cmp(&a.ms));
    println!("wall {wall:.1} ms, sum of nodes {sum:.1} ms");
    for x in t.iter().take(12) {
        println!("{:>8.2} {}", x.ms, x.name);
    }
    for x in net
        .graph
        .timings()
        .iter()
        .filter(|x| x.name.starts_with("bev.step3") || x.name.starts_with("backbone.blocks.1"))
    {
        println!("detail {:>8.2} {}", x.ms, x.name);
    }
    let mut g: Vec<_> = groups.into_iter().collect();
    g.sort_by(|a, b| b.1.total_cmp(&a.1));
    for (k, v) in g.iter().take(12) {
        println!("group {:>8.2} {}", v, k);
    }
}
