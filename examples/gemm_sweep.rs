//! Sweeps the register GEMM's tile (TM rows x TC4 vec4 columns) at the backbone's 1x1 shapes,
//! each timed against an FMA run right before it (fraction of the measured peak, median of 7).
#![allow(clippy::unwrap_used, clippy::expect_used)]
use ivmp::gpu::*;
use ivmp::ops::{
    View,
    conv2d::Conv2d,
    gemm::{self, GemmVariant},
    roofline,
};
fn main() -> anyhow::Result<()> {
    ivmp::cli::ensure_lp_threads();
    let gpu = Gpu::new(&Default::default())?;
    let (mut fma, fflops) = roofline::fma_graph(&gpu, 16384, 1024)?;
    let mut rng = ivmp::util::Rng::new(1);
    // (pixels, K, N): block 1 expand, block 2 expand, block 1 project, head.
    for (m, k, n) in [
        (6 * 32 * 88, 16, 64),
        (6 * 16 * 44, 24, 96),
        (6 * 16 * 44, 64, 24),
        (6 * 8 * 22, 40, 64),
        (4096, 160, 64),
    ] {
        for (tm, tc4) in [(16, 4), (8, 4), (4, 4), (16, 2), (8, 2), (4, 2), (8, 1)] {
            let conv = Conv2d::new(k, n, 1);
            let mut g = GraphBuilder::for_gpu(&gpu);
            let x = g.input("x", &[1, 1, m, k], DType::F32)?;
            let y = g.transient("y", &[1, 1, m, n])?;
            g.output(y);
            let (xv, yv) = (View::of(&g, x)?, View::of(&g, y)?);
            gemm::add(
                &conv,
                &mut g,
                "g",
                xv,
                &rng.vec(k * n, -0.1, 0.1),
                &vec![0.0; n],
                yv,
                None,
                GemmVariant::Register { tm, tc4 },
            )?;
            let mut graph = g.build(&gpu, BuildOptions::default())?;
            graph.run_repeated(1)?;
            let mut fr = Vec::new();
            let mut ms = Vec::new();
            for _ in 0..7 {
                let f = fma.run_repeated(1)?.as_secs_f64();
                let t = graph.run_repeated(2)?.as_secs_f64() / 2.0;
                ms.push(t * 1e3);
                fr.push((2.0 * (m * k * n) as f64 / t) / (fflops / f));
            }
            println!(
                "{m}x{k} @ {k}x{n} tm {tm} tc4 {tc4}: {:.2} ms, {:.1}% of FMA peak",
                ivmp::util::median(&ms),
                100.0 * ivmp::util::median(&fr)
            );
        }
    }
    Ok(())
}
