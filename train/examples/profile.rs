//! Where a training step's time goes (small config, one window): data loading, the image
//! backbone forward, the full forward, loss and backward, the optimiser step.
//! `cargo run --release -p ivmp-train --example profile -- DATA_DIR [variant]`

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use burn::optim::GradientsParams;
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp_train::data::TrainData;
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{self, Setup, Teacher, TrainConfig};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().context("usage: profile DATA_DIR [variant]")?);
    let variant = Variant::parse(&args.next().unwrap_or_else(|| "ivmp-s-nd".into()))?;
    let cfg = ModelConfig::small();
    let data = TrainData::open(&dir)?;
    let tc = TrainConfig::default();
    let s = Setup::new(&cfg, variant, &data.ds.rig, tc.clone())?;
    let teacher = (variant == Variant::Student).then(|| {
        let w = Weights::random(&cfg, Variant::Teacher, 2);
        Teacher {
            arch: w.arch(),
            net: IvmpNet::from_weights(&w, &s.idev).expect("teacher"),
        }
    });
    let w = Weights::random(&cfg, variant, 1);
    let mut net = IvmpNet::from_weights(&w, &s.dev)?;
    let mut optim = train::optimizer(&tc);
    println!("lift points (5 frames): {}", s.lift.points);
    for _ in 0..2 {
        let win = data.window(0, variant.has_flow())?;
        let input = win.input(&cfg, &s.dev)?;
        let plan = s.lift.plan(&win.poses, &s.dev);
        let t = Instant::now();
        let (d, c) = net.features(&s.arch, input.images.clone(), input.flow.clone())?;
        let l = d.clone().mean() + c.clone().mean();
        let _ = l.backward();
        let t_feat = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (d, c) = net.features(&s.arch, input.images.clone(), input.flow.clone())?;
        let fb = plan.apply(d, c);
        let _ = fb.mean().backward();
        let t_lift = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (d, c) = net.features(&s.arch, input.images.clone(), input.flow.clone())?;
        let fb = plan.apply(d.detach(), c.detach()).require_grad();
        let _ = fb.mean().backward();
        let t_lift_only = t.elapsed().as_secs_f64();
        println!(
            "features fwd+bwd {t_feat:.3} s, + lift fwd+bwd {t_lift:.3} s, lift alone (detached input) {t_lift_only:.3} s"
        );
    }
    {
        use burn::tensor::module::interpolate;
        use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
        use burn::tensor::{Distribution, Tensor};
        let x = Tensor::<4>::random([1, 16, 64, 64], Distribution::Default, &s.dev).require_grad();
        let t = Instant::now();
        for _ in 0..11 {
            let y = interpolate(
                x.clone(),
                InterpolateOptions::new(InterpolateMode::Bilinear)
                    .with_align_corners(false)
                    .with_scale_factor([2.0, 2.0]),
            );
            let _ = y.sum().backward();
        }
        println!(
            "11x interpolate 16ch 64->128 fwd+bwd {:.3} s",
            t.elapsed().as_secs_f64()
        );
        let y =
            Tensor::<4>::random([1, 16, 128, 128], Distribution::Default, &s.dev).require_grad();
        let t = Instant::now();
        for _ in 0..11 {
            let z = net.u_conv1.forward(y.clone());
            let _ = z.sum().backward();
        }
        println!(
            "11x conv3x3 16->8 at 128x128 fwd+bwd {:.3} s",
            t.elapsed().as_secs_f64()
        );
        let y = Tensor::<4>::random([1, 160, 64, 64], Distribution::Default, &s.dev).require_grad();
        let t = Instant::now();
        let z = net.fusion_d2.conv.forward(y.clone());
        let _ = z.sum().backward();
        println!(
            "1x fusion d2 conv3x3 dil2 160->16 at 64x64 fwd+bwd {:.3} s",
            t.elapsed().as_secs_f64()
        );
    }
    for i in 0..3 {
        let t = Instant::now();
        let win = data.window(
            i % data.items.len(),
            variant.has_flow() || teacher.is_some(),
        )?;
        let t_load = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let input = win.input(&cfg, &s.dev)?;
        let plan = s.lift.plan(&win.poses, &s.dev);
        let out = net.forward(&s.arch, &input, &plan)?;
        let _ = out.logits.clone().sum().into_scalar::<f32>();
        let t_fwd = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (total, _) = train::loss(&s, &net, teacher.as_ref(), &win)?;
        let t_loss = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let g = total.backward();
        let g = GradientsParams::from_grads(g, &net);
        let t_bwd = t.elapsed().as_secs_f64();
        let t = Instant::now();
        net = optim.step(tc.lr as f32, net, &[g]);
        let t_opt = t.elapsed().as_secs_f64();
        println!(
            "{}: load {t_load:.3} s, forward {t_fwd:.3} s, forward+loss {t_loss:.3} s, backward {t_bwd:.3} s, adamw {t_opt:.3} s",
            variant.name()
        );
    }
    Ok(())
}
