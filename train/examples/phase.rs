//! Scratch: time the phases of one S-ND chunk training step.
use anyhow::Result;
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp_train::data::{Load, TrainData};
use ivmp_train::loss;
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{Setup, TrainConfig};
use std::time::Instant;

fn main() -> Result<()> {
    let mut a = std::env::args().skip(1);
    let data = TrainData::open(std::path::Path::new(&a.next().unwrap()))?;
    let k: usize = a.next().map_or(8, |s| s.parse().unwrap());
    let cfg = ModelConfig::small();
    let tc = TrainConfig {
        chunk: k,
        ..TrainConfig::default()
    };
    let s = Setup::new(&cfg, Variant::StudentNd, &data.ds.rig, tc)?;
    let w = Weights::random(&cfg, Variant::StudentNd, 1);
    let net = IvmpNet::from_weights(&w, &s.dev)?;
    for r in 0..3 {
        let t = Instant::now();
        let ch = data.chunk(
            r,
            0,
            k,
            Load {
                flow: false,
                depth: true,
            },
        )?;
        let t_load = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let input = ch.input(&cfg, &s.dev)?;
        let plan = s.lift.plan_chunk(&ch.poses, k, &s.dev);
        let t_in = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (d, c) = net.features(&s.arch, input.images.clone(), None)?;
        let _ = d.clone().sum().into_scalar::<f32>();
        let t_feat = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let fb = plan.apply(d, c);
        let _ = fb.clone().sum().into_scalar::<f32>();
        let t_lift = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let out = net.forward(&s.arch, &input, &plan)?;
        let _ = out.logits.clone().sum().into_scalar::<f32>();
        let t_full = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let lm = loss::map_ce(out.logits.clone(), ch.label_tensor(&s.dev), [1.0; 4]);
        let _ = lm.clone().into_scalar::<f32>();
        let t_lm = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let g = lm.backward();
        let t_b = t.elapsed().as_secs_f64();
        drop(g);
        let t = Instant::now();
        let (tot, _) = ivmp_train::train::loss_chunk(&s, &net, None, &ch)?;
        let t_loss = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _ = tot.backward();
        let t_b2 = t.elapsed().as_secs_f64();
        println!(
            "K={k} load {t_load:.3} input {t_in:.3} feat {t_feat:.3} lift {t_lift:.3} full-fwd {t_full:.3} L_M {t_lm:.3} bwd(L_M) {t_b:.3} | full loss {t_loss:.3} bwd {t_b2:.3}"
        );
    }
    Ok(())
}
