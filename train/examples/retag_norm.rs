//! Sets a weights file's `backbone_norm` (`frame` or `running`) without touching a tensor:
//! weights trained on batch statistics and shipped with running ones can be read normalised
//! per frame (docs/training.md, "BatchNorm at deployment"). Writes OUT through a temporary
//! file and reads it back before renaming it into place.
//! `cargo run --release -p ivmp-train --example retag_norm -- IN OUT frame|running`

use std::path::PathBuf;

use anyhow::{Context, Result, ensure};
use ivmp::model::weights::{BackboneNorm, Weights};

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
    let tmp = dst.with_extension("tmp");
    std::fs::write(&tmp, w.to_bytes()?).with_context(|| format!("writing {}", tmp.display()))?;
    let back = Weights::load(&tmp)?;
    ensure!(
        back.tensors == w.tensors && back.backbone_norm == norm,
        "{} does not read back as written",
        tmp.display()
    );
    std::fs::rename(&tmp, &dst).with_context(|| format!("renaming to {}", dst.display()))?;
    println!("{}: backbone_norm = {}", dst.display(), norm.name());
    Ok(())
}
