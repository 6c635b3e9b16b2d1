//! Sweeps register tile and workgroup size of the 3x3 conv at the BEV fusion shape, each timed
//! against an FMA run right before it (fraction of the measured peak, median of 9 pairs).
#![allow(clippy::unwrap_used, clippy::expect_used)]
use ivmp::gpu::*;
use ivmp::ops::{
    View,
    conv2d::{Conv2d, Tile},
    roofline,
};
fn main() -> anyhow::Result<()> {
    ivmp::cli::ensure_lp_threads();
    let gpu = Gpu::new(&Default::default())?;
    let (mut fma, fflops) = roofline::fma_graph(&gpu, 16384, 1024)?;
    let conv = Conv2d::new(160, 64, 3);
    let mut rng = ivmp::util::Rng::new(1);
    for (tp, tc4, wg) in [
        (16, 4, 8),
        (16, 4, 4),
        (16, 4, 16),
        (16, 4, 32),
        (8, 4, 8),
        (16, 2, 8),
    ] {
        let mut g = GraphBuilder::for_gpu(&gpu);
        let x = g.input("x", &[1, 64, 64, 160], DType::F32)?;
        let y = g.transient("y", &[1, 64, 64, 64])?;
        g.output(y);
        let t = Tile {
            tp,
            tc4,
            wg,
            rows: 1,
        };
        let (wp, bp) = conv.repack(&rng.vec(64 * 160 * 9, -0.1, 0.1), &vec![0.0; 64], t);
        let wt = g.persistent("w", &[wp.len()], Some(&wp))?;
        let bt = g.persistent("b", &[bp.len()], Some(&bp))?;
        let (xv, yv) = (View::of(&g, x)?, View::of(&g, y)?);
        conv.add_packed(&mut g, "c", xv, wt, bt, yv, None, t)?;
        let mut graph = g.build(&gpu, BuildOptions::default())?;
        graph.run_repeated(1)?;
        let mut fr = Vec::new();
        for _ in 0..9 {
            let f = fma.run_repeated(1)?.as_secs_f64();
            let k = graph.run_repeated(2)?.as_secs_f64() / 2.0;
            fr.push((2.0 * conv.macs(1, 64, 64) as f64 / k) / (fflops / f));
        }
        println!(
            "tp {tp} tc4 {tc4} wg {wg}: {:.0}% of FMA peak",
            100.0 * ivmp::util::median(&fr)
        );
    }
    Ok(())
}
