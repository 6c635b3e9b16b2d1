//! Sweeps the depthwise sliding window's output rows per invocation (`Tile::rows`) at the
//! student's four depthwise shapes, each timed against an FMA run right before it (fraction of
//! the measured peak, median of 9).
#![allow(clippy::unwrap_used, clippy::expect_used)]
use ivmp::gpu::*;
use ivmp::ops::{
    Act, View,
    conv2d::{Conv2d, Tile},
    roofline,
};
fn main() -> anyhow::Result<()> {
    ivmp::cli::ensure_lp_threads();
    let gpu = Gpu::new(&Default::default())?;
    let (mut fma, fflops) = roofline::fma_graph(&gpu, 16384, 1024)?;
    let mut rng = ivmp::util::Rng::new(1);
    // (channels, input h, w, stride): blocks 0..3 of the small config (six images).
    for (c, h, w, s) in [
        (16, 32, 88, 1),
        (64, 32, 88, 2),
        (96, 16, 44, 2),
        (160, 8, 22, 1),
    ] {
        let conv = Conv2d::new(c, c, 3)
            .stride(s)
            .padding(1, 1)
            .groups(c)
            .act(Act::Silu);
        let (oh, ow) = conv.out_hw(h, w)?;
        for rows in [1, 2, 3, 4] {
            let t = Tile {
                tp: 8,
                tc4: 1,
                wg: 16,
                rows,
            };
            let mut g = GraphBuilder::for_gpu(&gpu);
            let x = g.input("x", &[6, h, w, c], DType::F32)?;
            let y = g.transient("y", &[6, oh, ow, c])?;
            g.output(y);
            let (xv, yv) = (View::of(&g, x)?, View::of(&g, y)?);
            let wts = rng.vec(c * 9, -0.1, 0.1);
            let (wp, bp) = conv.repack(&wts, &vec![0.0; c], t);
            let wt = g.persistent("w", &[wp.len()], Some(&wp))?;
            let bt = g.persistent("b", &[bp.len()], Some(&bp))?;
            conv.add_packed(&mut g, "dw", xv, wt, bt, yv, None, t)?;
            let mut graph = g.build(&gpu, BuildOptions::default())?;
            graph.write(x, &rng.vec(6 * h * w * c, -1.0, 1.0))?;
            graph.run_repeated(1)?;
            let mut fr = Vec::new();
            let mut ms = Vec::new();
            let flops = 2.0 * conv.macs(6, h, w) as f64;
            for _ in 0..9 {
                let f = fma.run_repeated(1)?.as_secs_f64();
                let t = graph.run_repeated(4)?.as_secs_f64() / 4.0;
                ms.push(t * 1e3);
                fr.push((flops / t) / (fflops / f));
            }
            println!(
                "dw 6x{h}x{w}x{c} s{s} rows {rows}: {:.3} ms, {:.2}% of FMA peak",
                ivmp::util::median(&ms),
                100.0 * ivmp::util::median(&fr)
            );
        }
    }
    Ok(())
}
