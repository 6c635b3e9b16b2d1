//! Times the dense 3x3 convs of the student's BEV head (fusion d1 / d2, init, U's conv1) on
//! `conv2d` (the default tile) against `conv2d_slide` tiles, U's upsampling + conv1 as two
//! nodes against `conv2d_up`, and the fusion conv against a Winograd F(2x2, 3x3) lower bound
//! (its GEMM stage alone); interleaved, median of 9 runs, and each graph's build time (its
//! pipeline compile: run with MESA_SHADER_CACHE_DISABLE=true for cold compiles).
//! `cargo run --release --example slide_sweep [fusion.d1|fusion.d2|init.conv|u.conv1|u.up|winograd]`.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use ivmp::gpu::*;
use ivmp::ops::{
    Act, View,
    conv2d::{Conv2d, SlideTile},
    resample::Resample,
    upconv,
};

/// U's tail at 64x64 -> 128x128: upsampling then `conv` as two nodes, or fused.
fn build_up(gpu: &Gpu, conv: Conv2d, h: usize, w: usize, fused: bool) -> anyhow::Result<Graph> {
    let mut rng = ivmp::util::Rng::new(1);
    let mut g = GraphBuilder::for_gpu(gpu);
    let x = g.input("x", &[1, h, w, conv.cin], DType::F32)?;
    let y = g.transient("y", &[1, 2 * h, 2 * w, conv.cout])?;
    g.output(y);
    let wts = rng.vec(conv.weight_shape().iter().product(), -0.1, 0.1);
    let b = vec![0.0; conv.cout];
    let (xv, yv) = (View::of(&g, x)?, View::of(&g, y)?);
    if fused {
        upconv::add(&conv, &mut g, "c", xv, &wts, &b, yv, None)?;
    } else {
        let up = g.transient("up", &[1, 2 * h, 2 * w, conv.cin])?;
        let up = View::of(&g, up)?;
        Resample::Up2x.add(&mut g, "up", xv, up)?;
        conv.add(&mut g, "c", up, &wts, &b, yv, None)?;
    }
    let graph = g.build(gpu, BuildOptions::default())?;
    graph.write(x, &rng.vec(h * w * conv.cin, -1.0, 1.0))?;
    Ok(graph)
}

fn build(
    gpu: &Gpu,
    conv: Conv2d,
    h: usize,
    w: usize,
    slide: Option<SlideTile>,
) -> anyhow::Result<Graph> {
    let mut rng = ivmp::util::Rng::new(1);
    let mut g = GraphBuilder::for_gpu(gpu);
    let x = g.input("x", &[1, h, w, conv.cin], DType::F32)?;
    let (oh, ow) = conv.out_hw(h, w)?;
    let y = g.transient("y", &[1, oh, ow, conv.cout])?;
    g.output(y);
    let wts = rng.vec(conv.weight_shape().iter().product(), -0.1, 0.1);
    let b = vec![0.0; conv.cout];
    let (xv, yv) = (View::of(&g, x)?, View::of(&g, y)?);
    match slide {
        None => {
            let t = conv.tile(ow, true);
            let (wp, bp) = conv.repack(&wts, &b, t);
            let wt = g.persistent("w", &[wp.len()], Some(&wp))?;
            let bt = g.persistent("b", &[bp.len()], Some(&bp))?;
            conv.add_packed(&mut g, "c", xv, wt, bt, yv, None, t)?;
        }
        Some(t) => {
            let (wp, bp) = conv.repack(&wts, &b, t.tile());
            let wt = g.persistent("w", &[wp.len()], Some(&wp))?;
            let bt = g.persistent("b", &[bp.len()], Some(&bp))?;
            conv.add_slide_packed(&mut g, "c", xv, wt, bt, yv, None, t)?;
        }
    }
    let graph = g.build(gpu, BuildOptions::default())?;
    graph.write(x, &rng.vec(h * w * conv.cin, -1.0, 1.0))?;
    Ok(graph)
}

fn main() -> anyhow::Result<()> {
    ivmp::cli::ensure_lp_threads();
    let gpu = Gpu::new(&Default::default())?;
    let only = std::env::args().nth(1);
    let shapes = [
        ("fusion.d1", Conv2d::new(160, 16, 3).act(Act::Relu), 64, 64),
        (
            "fusion.d2",
            Conv2d::new(160, 16, 3).dilation(2).act(Act::Relu),
            64,
            64,
        ),
        ("init.conv", Conv2d::new(32, 16, 3).act(Act::Relu), 64, 64),
        ("u.conv1", Conv2d::new(16, 8, 3).act(Act::Relu), 128, 128),
    ];
    // `SLIDE_TILES=16x4,8x2`: the slide tiles (px x rows) to time; default 16x2 and 16x4.
    let slide_tiles: Vec<(usize, usize)> = std::env::var("SLIDE_TILES")
        .unwrap_or_else(|_| "16x2,16x4".into())
        .split(',')
        .map(|t| {
            let (tp, rows) = t.split_once('x').expect("SLIDE_TILES: TPxROWS,...");
            (tp.parse().unwrap(), rows.parse().unwrap())
        })
        .collect();
    let mut sets: Vec<(String, Vec<(String, Graph)>)> = Vec::new();
    let timed = |f: &mut dyn FnMut() -> anyhow::Result<Graph>| -> anyhow::Result<(Graph, f64)> {
        let t = std::time::Instant::now();
        let g = f()?;
        Ok((g, t.elapsed().as_secs_f64()))
    };
    for (name, conv, h, w) in shapes {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let tc4 = conv.tile(w, true).tc4;
        let mut v = Vec::new();
        let (g, s) = timed(&mut || build(&gpu, conv, h, w, None))?;
        println!("{name:<10} {:<16} build {s:6.1} s", "conv2d");
        v.push(("conv2d".to_string(), g));
        for &(tp, rows) in &slide_tiles {
            let t = SlideTile {
                tp,
                rows,
                tc4,
                wg: 16,
            };
            let label = format!("slide {tp}px x {rows}");
            let (g, s) = timed(&mut || build(&gpu, conv, h, w, Some(t)))?;
            println!("{name:<10} {label:<16} build {s:6.1} s");
            v.push((label, g));
        }
        sets.push((name.to_string(), v));
    }
    if only.as_deref().is_none_or(|o| o == "u.up") {
        let conv = Conv2d::new(16, 8, 3).act(Act::Relu);
        let mut v = Vec::new();
        for (label, fused) in [("up + conv", false), ("conv2d_up", true)] {
            let (g, s) = timed(&mut || build_up(&gpu, conv, 64, 64, fused))?;
            println!("{:<10} {label:<16} build {s:6.1} s", "u.up");
            v.push((label.to_string(), g));
        }
        sets.push(("u.up".to_string(), v));
    }
    if only.as_deref().is_none_or(|o| o == "winograd") {
        // Winograd F(2x2, 3x3) on the fusion shape is 16 GEMMs of 1024 tiles x 160 -> 16 (one per
        // transformed tap) plus the transforms: the GEMMs alone, as one 16384 x 160 @ 160 x 16
        // GEMM, bound it from below, against the sliding-window conv.
        let mut rng = ivmp::util::Rng::new(2);
        let mut g = GraphBuilder::for_gpu(&gpu);
        let x = g.input("x", &[1, 128, 128, 160], DType::F32)?;
        let y = g.transient("y", &[1, 128, 128, 16])?;
        g.output(y);
        let (xv, yv) = (View::of(&g, x)?, View::of(&g, y)?);
        Conv2d::new(160, 16, 1).add(
            &mut g,
            "gemm",
            xv,
            &rng.vec(160 * 16, -0.1, 0.1),
            &[0.0; 16],
            yv,
            None,
        )?;
        let gemm = g.build(&gpu, BuildOptions::default())?;
        gemm.write(x, &rng.vec(128 * 128 * 160, -1.0, 1.0))?;
        let conv = Conv2d::new(160, 16, 3).act(Act::Relu);
        let slide = build(&gpu, conv, 64, 64, Some(conv.slide_tile()))?;
        sets.push((
            "winograd".to_string(),
            vec![
                ("gemm stage only".to_string(), gemm),
                ("slide 16px x 4".to_string(), slide),
            ],
        ));
    }
    for (name, mut variants) in sets {
        let mut times = vec![Vec::new(); variants.len()];
        for (_, g) in variants.iter_mut() {
            g.run_repeated(1)?;
        }
        for _ in 0..9 {
            for (i, (_, g)) in variants.iter_mut().enumerate() {
                times[i].push(g.run_repeated(2)?.as_secs_f64() * 1e3 / 2.0);
            }
        }
        for (i, (v, _)) in variants.iter().enumerate() {
            println!(
                "{name:<10} {v:<16} {:8.2} ms",
                ivmp::util::median(&times[i])
            );
        }
    }
    Ok(())
}
