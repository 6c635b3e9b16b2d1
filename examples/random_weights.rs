//! Writes seeded random (UNTRAINED) weights, for trying the pipeline before training:
//! cargo run --release --example random_weights -- OUT.safetensors [variant]
#![allow(clippy::unwrap_used, clippy::expect_used)]
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = args
        .get(1)
        .ok_or_else(|| anyhow::anyhow!("usage: random_weights OUT [variant]"))?;
    let v = ivmp::model::arch::Variant::parse(args.get(2).map_or("ivmp-s", |s| s.as_str()))?;
    let w = ivmp::model::weights::Weights::random(&ivmp::model::config::ModelConfig::small(), v, 1);
    w.save(std::path::Path::new(out))?;
    println!("wrote untrained {} weights to {out}", v.name());
    Ok(())
}
