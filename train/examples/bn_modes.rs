//! L_M of a weights file on some windows with BN in inference mode (running statistics) and in
//! training mode (batch statistics): a large gap means the running statistics lag.
//! `cargo run --release -p ivmp-train --example bn_modes -- WEIGHTS DATA_DIR [windows]`

use std::path::PathBuf;

use anyhow::{Context, Result};
use ivmp::model::weights::Weights;
use ivmp_train::data::TrainData;
use ivmp_train::loss;
use ivmp_train::model::IvmpNet;
use ivmp_train::train::{Setup, TrainConfig};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let w = Weights::load(&PathBuf::from(args.next().context("WEIGHTS")?))?;
    let data = TrainData::open(&PathBuf::from(args.next().context("DATA_DIR")?))?;
    let n: usize = args.next().map_or(Ok(4), |s| s.parse())?;
    let s = Setup::new(&w.config, w.variant, &data.ds.rig, TrainConfig::default())?;
    let inf = IvmpNet::from_weights(&w, &s.idev)?;
    let trn = IvmpNet::from_weights(&w, &s.dev)?;
    for i in 0..n {
        let win = data.window(i * data.items.len() / n, w.variant.has_flow())?;
        let mut row = Vec::new();
        for (net, dev, ix) in [(&inf, &s.idev, &s.ilift), (&trn, &s.dev, &s.lift)] {
            let out = net.forward(&s.arch, &win.input(&s.cfg, dev)?, &ix.plan(&win.poses, dev))?;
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
    Ok(())
}
