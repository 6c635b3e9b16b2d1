//! L_M of a weights file on some windows with BN in inference mode (running statistics) and in
//! training mode (batch statistics): a large gap means the running statistics lag. Ends with
//! the IoU per class at t0 (p > 0.5) over the windows in each mode, and in a third: batch
//! statistics with the backbone's taken per frame (six images), as a streaming engine that
//! normalised by the frame it computes would see them; that mode also at lower thresholds.
//! The file is read as `backbone_norm = running` whatever it says, so that the modes are
//! burn's (a `frame` file's deployed maps are the third mode's).
//! `cargo run --release -p ivmp-train --example bn_modes -- WEIGHTS DATA_DIR [windows]`

use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::module::Module;
use ivmp::model::weights::Weights;
use ivmp_train::data::TrainData;
use ivmp_train::loss;
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{Setup, TrainConfig};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let w = Weights {
        backbone_norm: ivmp::model::weights::BackboneNorm::Running,
        ..Weights::load(&PathBuf::from(args.next().context("WEIGHTS")?))?
    };
    let data = TrainData::open(&PathBuf::from(args.next().context("DATA_DIR")?))?;
    let n: usize = args.next().map_or(Ok(4), |s| s.parse())?;
    let s = Setup::new(&w.config, w.variant, &data.ds.rig, TrainConfig::default())?;
    let inf = IvmpNet::from_weights(&w, &s.idev)?;
    // Untracked parameters: BN takes its training path without an autodiff graph (one that no
    // backward consumes is never freed).
    let trn = IvmpNet::from_weights(&w, &s.dev)?.no_grad();
    // Per mode and class: (intersection, union) cell counts at t0.
    let mut iou = [[(0f64, 0f64); ivmp::model::config::CLASSES]; 5];
    // The per-frame mode at lower thresholds: is a class found at all, or only not confident?
    const THRESHOLDS: [f32; 3] = [0.3, 0.2, 0.1];
    let mut low = [[(0f64, 0f64); ivmp::model::config::CLASSES]; THRESHOLDS.len()];
    for i in 0..n {
        let win = data.window(i * data.items.len() / n, w.variant.has_flow())?;
        let mut row = Vec::new();
        for (m, (net, dev, ix)) in [
            (&inf, &s.idev, &s.ilift),
            (&trn, &s.dev, &s.lift),
            (&trn, &s.dev, &s.lift),
            (&trn, &s.dev, &s.lift),
            (&inf, &s.idev, &s.ilift),
        ]
        .into_iter()
        .enumerate()
        {
            let (input, plan) = (win.input(&s.cfg, dev)?, ix.plan(&win.poses, dev));
            let to = |t: burn::tensor::Tensor<4>, d: &burn::tensor::Device| {
                burn::tensor::Tensor::<4>::from_data(t.into_data(), d)
            };
            let mut c = match m {
                2 => net.forward_chunk_framewise(&s.arch, &input, &plan)?,
                3 => {
                    // Backbone on running statistics, the BEV part on batch statistics.
                    let i_in = win.input(&s.cfg, &s.idev)?;
                    let (d, x) = inf.features(&s.arch, i_in.images, i_in.flow)?;
                    net.lift_and_bev(&s.arch, &input, &plan, to(d, dev), to(x, dev))
                }
                4 => {
                    // Backbone on batch statistics, the BEV part on running ones.
                    let t_in = win.input(&s.cfg, &s.dev)?;
                    let (d, x) = trn.features(&s.arch, t_in.images, t_in.flow)?;
                    net.lift_and_bev(&s.arch, &input, &plan, to(d, dev), to(x, dev))
                }
                _ => net.forward_chunk(&s.arch, &input, &plan)?,
            };
            let out = c.wins.remove(0);
            let probs = loss::class_probs(out.logits.clone()).narrow(0, 0, 1);
            let labels = win.label_tensor(dev).narrow(0, 0, 1);
            let count = |acc: &mut (f64, f64), c: usize, th: f32| {
                let pc = probs.clone().narrow(1, c, 1).greater_elem(th).float();
                let lc = labels.clone().narrow(1, c, 1);
                acc.0 += (pc.clone() * lc.clone()).sum().into_scalar::<f32>() as f64;
                acc.1 += (pc + lc).clamp_max(1.0).sum().into_scalar::<f32>() as f64;
            };
            for (c, acc) in iou[m].iter_mut().enumerate() {
                count(acc, c, 0.5);
            }
            if m == 2 {
                for (t, th) in THRESHOLDS.iter().enumerate() {
                    for (c, acc) in low[t].iter_mut().enumerate() {
                        count(acc, c, *th);
                    }
                }
            }
            let lm = loss::map_ce(out.logits.clone(), win.label_tensor(dev), [1.0; 4]);
            let p = loss::class_probs(out.logits).narrow(1, 0, 1);
            row.push((
                lm.into_scalar::<f32>(),
                p.clone().mean().into_scalar::<f32>(),
                p.greater_elem(0.5).float().mean().into_scalar::<f32>(),
            ));
        }
        println!(
            "window {i}: (L_M, mean p_drivable, share p>0.5) inference {:?} | batch-stat {:?}",
            row[0], row[1]
        );
    }
    let table = |v: &[(f64, f64)]| -> String {
        v.iter()
            .map(|(i, u)| format!("{:.3}", if *u > 0.0 { i / u } else { 0.0 }))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    for (m, name) in [
        "inference (running statistics)",
        "batch statistics (the window's 30 images in the backbone)",
        "batch statistics, backbone per frame (6 images)",
        "backbone running, BEV part batch statistics",
        "backbone batch statistics, BEV part running",
    ]
    .iter()
    .enumerate()
    {
        println!(
            "IoU at t0 d/l/v/p over {n} windows, {name}: {}",
            table(&iou[m])
        );
    }
    for (t, th) in THRESHOLDS.iter().enumerate() {
        println!(
            "IoU at t0 d/l/v/p at p > {th}, backbone per frame: {}",
            table(&low[t])
        );
    }
    Ok(())
}
