//! `cargo bench --bench kernels`: the same benchmark as `ivmp bench kernels`, printed as a table.
#![allow(clippy::unwrap_used, clippy::expect_used)]

fn main() -> anyhow::Result<()> {
    // What `ivmp` does at start (the library leaves the environment alone): lavapipe on every core.
    ivmp::cli::ensure_lp_threads();
    let gpu = ivmp::gpu::Gpu::new(&ivmp::gpu::GpuOptions::default())?;
    let report = ivmp::bench::kernels::run(&gpu, 15, |name| eprintln!("  bench {name}"))?;
    print!("{}", ivmp::bench::kernels::table(&report));
    Ok(())
}
