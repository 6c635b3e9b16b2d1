//! Sets a weights file's `backbone_norm` (`frame` or `running`) and, optionally, its
//! `map_pos_weight` (the positive weights its maps were trained with, four numbers) without
//! touching a tensor: weights trained on batch statistics and shipped with running ones can be
//! read normalised per frame, and weights trained before the planner undid the weighting can
//! say which weights their run used (docs/training.md, "BatchNorm at deployment" and "Reading
//! the maps"). Writes OUT through a temporary file and reads it back before renaming it.
//! `cargo run --release -p ivmp-train --example retag_norm -- IN OUT frame|running [1,4,4,8]`

use std::path::PathBuf;

use anyhow::{Context, Result, ensure};
use ivmp::model::weights::{BackboneNorm, Weights};
use ivmp::ops::map_pack::Calibration;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let src = PathBuf::from(args.next().context("IN")?);
    let dst = PathBuf::from(args.next().context("OUT")?);
    let norm = BackboneNorm::parse(&args.next().context("frame|running")?)?;
    let mut w = Weights::load(&src)?;
    if w.backbone_norm != norm {
        w.metadata.insert(
            "backbone_norm_retagged_from".into(),
            format!("{} ({})", w.backbone_norm.name(), src.display()),
        );
    }
    w.backbone_norm = norm;
    if let Some(list) = args.next() {
        let v: Vec<f32> = list
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("map_pos_weight {list:?}: four numbers, e.g. 1,4,4,8"))?;
        let pw: [f32; 4] = v
            .try_into()
            .map_err(|v: Vec<f32>| anyhow::anyhow!("map_pos_weight: 4 numbers, got {}", v.len()))?;
        let cal = Calibration::new(pw, "map_pos_weight")?;
        if cal != w.calibration {
            w.metadata.insert(
                "map_pos_weight_retagged_from".into(),
                format!("{:?} ({})", w.calibration.pos_weight, src.display()),
            );
        }
        w.calibration = cal;
    }
    let tmp = dst.with_extension("tmp");
    std::fs::write(&tmp, w.to_bytes()?).with_context(|| format!("writing {}", tmp.display()))?;
    let back = Weights::load(&tmp)?;
    ensure!(
        back.tensors == w.tensors
            && back.backbone_norm == norm
            && back.calibration == w.calibration,
        "{} does not read back as written",
        tmp.display()
    );
    std::fs::rename(&tmp, &dst).with_context(|| format!("renaming to {}", dst.display()))?;
    println!(
        "{}: backbone_norm = {}, map_pos_weight = {:?}",
        dst.display(),
        norm.name(),
        w.calibration.pos_weight
    );
    Ok(())
}
