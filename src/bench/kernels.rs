//! `ivmp bench kernels`: the adapter's roofline (FMA GFLOP/s, copy GB/s), then every kernel
//! family at the shapes the models use: median ms, GFLOP/s, GB/s and fraction of the FMA peak.

use serde::Serialize;

use crate::error::Result;
use crate::gpu::{BuildOptions, DType, Gpu, Graph, GraphBuilder};
use crate::ops::conv2d::{Conv2d, SlideTile, Tile};
use crate::ops::flow::FlowEstimator;
use crate::ops::gemm::{self, GemmVariant};
use crate::ops::preprocess::{self, Crop, PreprocessParams};
use crate::ops::resample::Resample;
use crate::ops::se::{self, SeWeights};
use crate::ops::softmax::{self, SoftmaxParams};
use crate::ops::{Act, View, roofline, upconv, warp};
use crate::util::{Rng, median};

#[derive(Clone, Debug, Serialize)]
pub struct Roofline {
    pub fma_gflops: f64,
    pub copy_gbps: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct KernelRow {
    pub name: String,
    pub shape: String,
    pub median_ms: f64,
    pub gflops: f64,
    pub gbps: f64,
    pub peak_fraction: f64,
    /// Fraction of what the roofline model allows at this kernel's arithmetic intensity:
    /// achieved / min(FMA peak, flops per byte x copy bandwidth). Equals `peak_fraction` for
    /// compute-bound kernels; for memory-bound ones (the softmaxes, resampling, the planner's
    /// cost) it is the share of the copy bandwidth they reach, which may exceed 1 where their
    /// bytes stay in cache.
    pub roofline_fraction: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct KernelReport {
    pub adapter: String,
    pub device_type: String,
    pub lp_num_threads: Option<String>,
    pub samples: usize,
    pub roofline: Roofline,
    pub kernels: Vec<KernelRow>,
}

struct Case {
    name: String,
    shape: String,
    graph: Graph,
    flops: f64,
    bytes: f64,
    reps: usize,
}

fn input_nhwc(g: &mut GraphBuilder, name: &str, s: [usize; 4]) -> Result<View> {
    let t = g.input(name, &s, DType::F32)?;
    View::of(g, t)
}

fn out_nhwc(g: &mut GraphBuilder, name: &str, s: [usize; 4]) -> Result<View> {
    let t = g.transient(name, &s)?;
    g.output(t);
    View::of(g, t)
}

/// An explicit kernel and tile for a conv case (`None`: what `Conv2d::add` picks).
enum CaseTile {
    /// `conv2d` with this register tile.
    Plain(Tile),
    /// `conv2d_slide` with this tile.
    Slide(SlideTile),
}

#[allow(clippy::too_many_arguments)]
fn conv_case(
    gpu: &Gpu,
    name: &str,
    conv: Conv2d,
    n: usize,
    h: usize,
    w: usize,
    tile: Option<CaseTile>,
    rng: &mut Rng,
) -> Result<Case> {
    let mut g = GraphBuilder::for_gpu(gpu);
    let x = input_nhwc(&mut g, "x", [n, h, w, conv.cin])?;
    let (oh, ow) = conv.out_hw(h, w)?;
    let y = out_nhwc(&mut g, "y", [n, oh, ow, conv.cout])?;
    let wt = rng.vec(conv.weight_shape().iter().product(), -0.1, 0.1);
    let b = rng.vec(conv.cout, -0.1, 0.1);
    match tile {
        None => {
            conv.add(&mut g, name, x, &wt, &b, y, None)?;
        }
        Some(CaseTile::Plain(t)) => {
            let (wp, bp) = conv.repack(&wt, &b, t);
            let wt = g.persistent("w", &[wp.len()], Some(&wp))?;
            let bt = g.persistent("b", &[bp.len()], Some(&bp))?;
            conv.add_packed(&mut g, name, x, wt, bt, y, None, t)?;
        }
        Some(CaseTile::Slide(t)) => {
            let (wp, bp) = conv.repack(&wt, &b, t.tile());
            let wt = g.persistent("w", &[wp.len()], Some(&wp))?;
            let bt = g.persistent("b", &[bp.len()], Some(&bp))?;
            conv.add_slide_packed(&mut g, name, x, wt, bt, y, None, t)?;
        }
    }
    let graph = g.build(gpu, BuildOptions::default())?;
    graph.write(x.t, &rng.vec(n * h * w * conv.cin, -1.0, 1.0))?;
    let flops = 2.0 * conv.macs(n, h, w) as f64;
    let bytes = 4.0 * (n * h * w * conv.cin + n * oh * ow * conv.cout) as f64;
    let reps = ((2e8 / flops).ceil() as usize).clamp(1, 64);
    Ok(Case {
        name: name.into(),
        shape: format!(
            "{n}x{h}x{w}x{} -> {} k{} s{} g{}",
            conv.cin, conv.cout, conv.kh, conv.stride, conv.groups
        ),
        graph,
        flops,
        bytes,
        reps,
    })
}

fn gemm_case(gpu: &Gpu, name: &str, variant: GemmVariant, rng: &mut Rng) -> Result<Case> {
    let (h, w, k, nout) = (64, 64, 160, 64);
    let conv = Conv2d::new(k, nout, 1);
    let mut g = GraphBuilder::for_gpu(gpu);
    let x = input_nhwc(&mut g, "x", [1, h, w, k])?;
    let y = out_nhwc(&mut g, "y", [1, h, w, nout])?;
    let wt = rng.vec(k * nout, -0.1, 0.1);
    let b = rng.vec(nout, -0.1, 0.1);
    gemm::add(&conv, &mut g, name, x, &wt, &b, y, None, variant)?;
    let graph = g.build(gpu, BuildOptions::default())?;
    graph.write(x.t, &rng.vec(h * w * k, -1.0, 1.0))?;
    let flops = 2.0 * (h * w * k * nout) as f64;
    Ok(Case {
        name: name.into(),
        shape: format!("{}x{k} @ {k}x{nout}", h * w),
        graph,
        flops,
        bytes: 4.0 * (h * w * (k + nout) + k * nout) as f64,
        reps: 16,
    })
}

fn simple_case(
    gpu: &Gpu,
    name: &str,
    shape: String,
    flops: f64,
    bytes: f64,
    build: impl FnOnce(&mut GraphBuilder) -> Result<Vec<(crate::gpu::TensorId, usize)>>,
    rng: &mut Rng,
) -> Result<Case> {
    let mut g = GraphBuilder::for_gpu(gpu);
    let inputs = build(&mut g)?;
    let graph = g.build(gpu, BuildOptions::default())?;
    for (t, len) in inputs {
        if graph.tensors()[t.0].dtype == DType::U32 {
            let words: Vec<u32> = (0..len).map(|_| rng.next_u64() as u32).collect();
            graph.write_bytes(t, 0, bytemuck::cast_slice(&words))?;
        } else {
            graph.write(t, &rng.vec(len, -1.0, 1.0))?;
        }
    }
    Ok(Case {
        name: name.into(),
        shape,
        graph,
        flops,
        bytes,
        reps: 8,
    })
}

fn cases(gpu: &Gpu, rng: &mut Rng) -> Result<Vec<Case>> {
    let mut v = Vec::new();
    // The BEV fusion conv: 64x64 cells, 5 frames x 32 channels -> 64 (small config shape).
    let c3 = Conv2d::new(160, 64, 3);
    v.push(conv_case(gpu, "conv3x3", c3, 1, 64, 64, None, rng)?);
    v.push(gemm_case(
        gpu,
        "gemm",
        GemmVariant::for_adapter(64, gpu.is_software()),
        rng,
    )?);
    // Per-variant tables: register tile sizes of the 3x3 conv and both GEMM kernels.
    for (tp, tc4) in [(4, 1), (8, 2), (16, 2), (8, 4), (16, 4)] {
        let t = Tile {
            tp,
            tc4,
            wg: 16,
            rows: 1,
        };
        v.push(conv_case(
            gpu,
            &format!("conv3x3[{}px x {}ch]", tp, 4 * tc4),
            c3,
            1,
            64,
            64,
            Some(CaseTile::Plain(t)),
            rng,
        )?);
    }
    // The sliding-window kernel (the CPU adapters' default for dense 3x3 stride 1).
    for (tp, rows) in [(16, 1), (16, 2), (16, 4)] {
        let t = SlideTile {
            tp,
            rows,
            tc4: 4,
            wg: 16,
        };
        v.push(conv_case(
            gpu,
            &format!("conv3x3[slide {tp}px x {rows}]"),
            c3,
            1,
            64,
            64,
            Some(CaseTile::Slide(t)),
            rng,
        )?);
    }
    v.push(gemm_case(
        gpu,
        "gemm[workgroup 64x64]",
        GemmVariant::Workgroup,
        rng,
    )?);
    v.push(gemm_case(
        gpu,
        "gemm[register 16x16]",
        GemmVariant::Register { tm: 16, tc4: 4 },
        rng,
    )?);
    // Backbone shapes (small config: six 64x176 images, stride-2 stem, MBConv blocks).
    v.push(conv_case(
        gpu,
        "conv3x3_s2_stem",
        Conv2d::new(3, 16, 3).stride(2).act(Act::Silu),
        6,
        64,
        176,
        None,
        rng,
    )?);
    v.push(conv_case(
        gpu,
        "dwconv3x3",
        Conv2d::new(64, 64, 3).groups(64).act(Act::Silu),
        6,
        16,
        44,
        None,
        rng,
    )?);
    v.push(conv_case(
        gpu,
        "conv3x3_dilated2",
        Conv2d::new(160, 64, 3).dilation(2).act(Act::Relu),
        1,
        64,
        64,
        None,
        rng,
    )?);
    // The student's BEV head: the two fusion convs (5 x 32 -> 16 channels, dilation 1 and 2)
    // and U's upsampling + 3x3 (16 -> 8 at 128x128), fused and as the two separate nodes.
    for (name, dil) in [("bev_fusion_d1", 1), ("bev_fusion_d2", 2)] {
        let c = Conv2d::new(160, 16, 3).dilation(dil).act(Act::Relu);
        v.push(conv_case(gpu, name, c, 1, 64, 64, None, rng)?);
    }
    {
        let (h, w, cin, cout) = (64, 64, 16, 8);
        let c = Conv2d::new(cin, cout, 3).act(Act::Relu);
        let wt = rng.vec(cout * cin * 9, -0.1, 0.1);
        let b = rng.vec(cout, -0.1, 0.1);
        let flops = 2.0 * c.macs(1, 2 * h, 2 * w) as f64;
        let bytes = 4.0 * (h * w * cin + 4 * h * w * cout) as f64;
        for fused in [true, false] {
            let name = if fused {
                "up2x_conv3x3"
            } else {
                "up2x_conv3x3[separate]"
            };
            v.push(simple_case(
                gpu,
                name,
                format!("{h}x{w}x{cin} -> up 2x -> {}x{}x{cout} k3", 2 * h, 2 * w),
                flops,
                bytes,
                |g| {
                    let x = input_nhwc(g, "x", [1, h, w, cin])?;
                    let y = out_nhwc(g, "y", [1, 2 * h, 2 * w, cout])?;
                    if fused {
                        upconv::add(&c, g, name, x, &wt, &b, y, None)?;
                    } else {
                        let up = g.transient("up", &[1, 2 * h, 2 * w, cin])?;
                        let up = View::of(g, up)?;
                        Resample::Up2x.add(g, "up", x, up)?;
                        c.add(g, name, up, &wt, &b, y, None)?;
                    }
                    Ok(vec![(x.t, h * w * cin)])
                },
                rng,
            )?);
        }
        // U's whole tail in one node: the fused 3x3 plus the 1x1 8 -> 8 conv and residual.
        let post = Conv2d::new(cout, cout, 1);
        let w2 = rng.vec(cout * cout, -0.1, 0.1);
        let b2 = rng.vec(cout, -0.1, 0.1);
        let flops = flops + 2.0 * (4 * h * w * cout * cout) as f64;
        let bytes = 4.0 * (h * w * cin + 8 * h * w * cout) as f64;
        // And with the next BEV step's input: the tail's 2x2 mean written by the same node
        // (`[+down]`) against a `downsample2x` node after it.
        for down in [None, Some(false), Some(true)] {
            let name = match down {
                None => "up2x_conv3x3_conv1x1",
                Some(false) => "up2x_conv3x3_conv1x1+downsample2x",
                Some(true) => "up2x_conv3x3_conv1x1[+down]",
            };
            let extra = if down.is_some() { 2 * h * w * cout } else { 0 };
            v.push(simple_case(
                gpu,
                name,
                format!(
                    "{h}x{w}x{cin} -> up 2x -> {}x{}x{cout} k3 -> k1 + res{}",
                    2 * h,
                    2 * w,
                    if down.is_some() { " -> 2x2 mean" } else { "" }
                ),
                flops + (extra * 4) as f64 / 2.0,
                bytes + 4.0 * extra as f64,
                |g| {
                    let x = input_nhwc(g, "x", [1, h, w, cin])?;
                    let r = input_nhwc(g, "res", [1, 2 * h, 2 * w, cout])?;
                    let y = out_nhwc(g, "y", [1, 2 * h, 2 * w, cout])?;
                    let d = match down {
                        Some(_) => Some(out_nhwc(g, "d", [1, h, w, cout])?),
                        None => None,
                    };
                    let fused = d.filter(|_| down == Some(true) && gpu.is_software());
                    upconv::add_tail(
                        &c,
                        &post,
                        g,
                        name,
                        x,
                        (&wt, &b),
                        (&w2, &b2),
                        y,
                        Some(r),
                        fused,
                    )?;
                    if let (Some(d), None) = (d, fused) {
                        Resample::Down2x.add(g, "down", y, d)?;
                    }
                    Ok(vec![(x.t, h * w * cin), (r.t, 4 * h * w * cout)])
                },
                rng,
            )?);
        }
    }
    {
        let (n, h, w, c, hid) = (6, 16, 44, 64, 16);
        let w1 = rng.vec(hid * c, -0.1, 0.1);
        let b1 = rng.vec(hid, -0.1, 0.1);
        let w2 = rng.vec(c * hid, -0.1, 0.1);
        let b2 = rng.vec(c, -0.1, 0.1);
        v.push(simple_case(
            gpu,
            "squeeze_excitation",
            format!("{n}x{h}x{w}x{c}, hidden {hid}"),
            (n * h * w * c * 2 + 4 * n * c * hid) as f64,
            (8 * n * h * w * c) as f64,
            |g| {
                let x = input_nhwc(g, "x", [n, h, w, c])?;
                let y = out_nhwc(g, "y", [n, h, w, c])?;
                se::add(
                    g,
                    "se",
                    x,
                    hid,
                    &SeWeights {
                        w1: &w1,
                        b1: &b1,
                        w2: &w2,
                        b2: &b2,
                    },
                    y,
                )?;
                Ok(vec![(x.t, n * h * w * c)])
            },
            rng,
        )?);
    }
    {
        // BatchNorm by a frame's own statistics at the backbone's widest activation (the
        // stem's output: six 32x88 images, 16 channels): reads x three times, writes y once.
        let (n, h, w, c) = (6, 32, 88, 16);
        let gamma = rng.vec(c, 0.5, 1.5);
        let beta = rng.vec(c, -0.1, 0.1);
        v.push(simple_case(
            gpu,
            "frame_norm",
            format!("{n}x{h}x{w}x{c}, statistics + apply (SiLU)"),
            (n * h * w * c * 8) as f64,
            (16 * n * h * w * c) as f64,
            |g| {
                let x = input_nhwc(g, "x", [n, h, w, c])?;
                let y = out_nhwc(g, "y", [n, h, w, c])?;
                crate::ops::norm::add(g, "bn", x, 1, &gamma, &beta, Act::Silu, y, None)?;
                Ok(vec![(x.t, n * h * w * c)])
            },
            rng,
        )?);
    }
    {
        // An MBConv's expand BN then its depthwise 3x3 at block 1's shape (six 16x44 images, 64
        // channels): apply and conv as two nodes, and the conv normalising as it loads
        // (`Conv2d::add_prenormed`, CPU adapters). The statistics dispatches run in both.
        let (n, h, w, c) = (6, 16, 44, 64);
        let dw = Conv2d::new(c, c, 3).groups(c).act(Act::Silu);
        let gamma = rng.vec(c, 0.5, 1.5);
        let beta = rng.vec(c, -0.1, 0.1);
        let wt = rng.vec(c * 9, -0.3, 0.3);
        let b = rng.vec(c, -0.1, 0.1);
        let flops = (n * h * w * c * (18 + 8)) as f64;
        let fused = [false, true];
        for fuse in fused.into_iter().filter(|&f| !f || gpu.is_software()) {
            let name = if fuse {
                "norm_dwconv3x3[prenormed]"
            } else {
                "norm_dwconv3x3"
            };
            v.push(simple_case(
                gpu,
                name,
                format!("{n}x{h}x{w}x{c}, frame BN (SiLU) -> dw 3x3"),
                flops,
                (4 * 4 * n * h * w * c) as f64,
                |g| {
                    let x = input_nhwc(g, "x", [n, h, w, c])?;
                    let y = out_nhwc(g, "y", [n, h, w, c])?;
                    if fuse {
                        let st =
                            crate::ops::norm::add_stats(g, "bn", x, 1, &gamma, &beta, Act::Silu)?;
                        dw.add_prenormed(g, "dw", x, st, &wt, &b, y)?;
                    } else {
                        let t = g.transient("xn", &[n, h, w, c])?;
                        let xn = View::of(g, t)?;
                        crate::ops::norm::add(g, "bn", x, 1, &gamma, &beta, Act::Silu, xn, None)?;
                        dw.add(g, "dw", xn, &wt, &b, y, None)?;
                    }
                    Ok(vec![(x.t, n * h * w * c)])
                },
                rng,
            )?);
        }
    }
    {
        // An MBConv's expand GEMM and its frame BN's statistics at block 1's shape (six 32x88
        // images, 16 -> 64 channels): the norm's partial node reading the GEMM's output, and the
        // register GEMM writing the partials itself (`gemm::add_with_partials`, CPU adapters).
        let (n, h, w, k, c) = (6, 32, 88, 16, 64);
        let conv = Conv2d::new(k, c, 1);
        let gamma = rng.vec(c, 0.5, 1.5);
        let beta = rng.vec(c, -0.1, 0.1);
        let wt = rng.vec(k * c, -0.3, 0.3);
        let b = rng.vec(c, -0.1, 0.1);
        let variant = GemmVariant::for_adapter(c, gpu.is_software());
        let m = n * h * w;
        let flops = (2 * m * k * c + 3 * m * c) as f64;
        for fuse in [false, true]
            .into_iter()
            .filter(|&f| !f || gpu.is_software())
        {
            let name = if fuse {
                "gemm_norm_stats[partials]"
            } else {
                "gemm_norm_stats"
            };
            v.push(simple_case(
                gpu,
                name,
                format!("{m}x{k} @ {k}x{c}, frame BN statistics"),
                flops,
                (4 * m * (k + c)) as f64,
                |g| {
                    let x = input_nhwc(g, "x", [n, h, w, k])?;
                    let y = out_nhwc(g, "y", [n, h, w, c])?;
                    let partials = if fuse {
                        let pp = crate::ops::norm::producer_partials(g, "bn", y, 1, 16)?;
                        gemm::add_with_partials(&conv, g, "expand", x, &wt, &b, y, variant, pp)?;
                        crate::ops::norm::Partials::Producer(pp)
                    } else {
                        gemm::add(&conv, g, "expand", x, &wt, &b, y, None, variant)?;
                        crate::ops::norm::Partials::Node {
                            block: crate::ops::norm::BLOCK,
                        }
                    };
                    let beta = &beta;
                    crate::ops::norm::add_stats_with(
                        g,
                        "bn",
                        y,
                        1,
                        &gamma,
                        beta,
                        Act::Silu,
                        partials,
                    )?;
                    Ok(vec![(x.t, m * k)])
                },
                rng,
            )?);
        }
    }
    for (name, mode, h, w, c) in [
        ("upsample2x", Resample::Up2x, 64, 64, 32),
        ("downsample2x", Resample::Down2x, 128, 128, 8),
    ] {
        let (oh, ow) = mode.out_hw(h, w);
        v.push(simple_case(
            gpu,
            name,
            format!("{h}x{w}x{c} -> {oh}x{ow}x{c}"),
            (oh * ow * c * 8) as f64,
            (4 * (h * w * c + oh * ow * c)) as f64,
            |g| {
                let x = input_nhwc(g, "x", [1, h, w, c])?;
                let y = out_nhwc(g, "y", [1, oh, ow, c])?;
                mode.add(g, name, x, y)?;
                Ok(vec![(x.t, h * w * c)])
            },
            rng,
        )?);
    }
    {
        let (n, h, w, d) = (6, 8, 22, 41);
        v.push(simple_case(
            gpu,
            "softmax_depth",
            format!("{n}x{h}x{w} x {d} bins"),
            (n * h * w * d * 4) as f64,
            (8 * n * h * w * d) as f64,
            |g| {
                let x = input_nhwc(g, "x", [n, h, w, d + 64])?;
                let y = out_nhwc(g, "y", [n, h, w, d + 64])?;
                let xv = x.slice(0, d)?;
                softmax::add(g, "softmax", x.t, y.t, SoftmaxParams::over_channels(xv))?;
                Ok(vec![(x.t, n * h * w * (d + 64))])
            },
            rng,
        )?);
    }
    {
        // The maps' softmax fused with the planner's packing (the engine's M.softmax).
        let (n, h, w) = (11, 128, 128);
        let cells = n * h * w;
        v.push(simple_case(
            gpu,
            "softmax_maps",
            format!("{n}x{h}x{w} x 4 pairs + packing"),
            (cells * 4 * 8) as f64,
            (cells * (32 + 32 + 4 * crate::ops::map_pack::WORDS)) as f64,
            |g| {
                let x = input_nhwc(g, "x", [n, h, w, 8])?;
                let y = out_nhwc(g, "y", [n, h, w, 8])?;
                let shape = crate::ops::map_pack::PackShape {
                    n,
                    rows: h,
                    cols: w,
                };
                let pm = crate::ops::map_pack::PackedMaps::declare(
                    g,
                    "packed",
                    "flags",
                    shape,
                    crate::ops::map_pack::Calibration::IDENTITY,
                )?;
                g.output(pm.flags);
                softmax::add_maps(
                    g,
                    "softmax_maps",
                    x.t,
                    y.t,
                    SoftmaxParams::class_pairs(x, 4),
                    &pm,
                )?;
                Ok(vec![(x.t, cells * 8)])
            },
            rng,
        )?);
    }
    {
        let (sw, sh, dw, dh) = (1600, 900, 176, 64);
        v.push(simple_case(
            gpu,
            "preprocess",
            format!("6 x {sw}x{sh} RGB8 -> 6x{dh}x{dw}x3"),
            (6 * dw * dh * 3 * 12) as f64,
            (6 * (dw * dh * 16 + dw * dh * 12)) as f64,
            |g| {
                let img = g.input("images", &[6 * sw * sh], DType::U32)?;
                let y = out_nhwc(g, "y", [6, dh, dw, 3])?;
                for cam in 0..6 {
                    let crop = Crop {
                        x: 0.0,
                        y: 0.0,
                        w: sw as f32,
                        h: sh as f32,
                    };
                    let p = PreprocessParams::new(sw, sh, cam * sw * sh, cam, crop, y);
                    preprocess::add(g, &format!("pre{cam}"), img, p, y)?;
                }
                Ok(vec![(img, 6 * sw * sh)])
            },
            rng,
        )?);
    }
    {
        let (h, w, c) = (64, 64, 32);
        let grid = crate::geometry::BevGrid {
            x_max: 32.0,
            y_max: 32.0,
            cell: 1.0,
            rows: h,
            cols: w,
        };
        let m = crate::geometry::warp_matrix(
            &grid,
            &crate::geometry::Se2 {
                x: 1.3,
                y: 0.2,
                yaw: 0.05,
            },
        );
        v.push(simple_case(
            gpu,
            "bev_warp",
            format!("4 x {h}x{w}x{c}"),
            (4 * h * w * c * 8) as f64,
            (4 * 4 * h * w * c * 2) as f64,
            |g| {
                let x = input_nhwc(g, "x", [4, h, w, c])?;
                let y = out_nhwc(g, "y", [4, h, w, c])?;
                warp::add(g, "warp", x, y, m)?;
                Ok(vec![(x.t, 4 * h * w * c)])
            },
            rng,
        )?);
    }
    {
        // Teacher input: flow between two frames of the six cameras (small config shape).
        let (n, h, w, c) = (6, 64, 176, 3);
        let est = FlowEstimator::default();
        let (flops, bytes) = est.cost(n, h, w, c);
        v.push(simple_case(
            gpu,
            "optical_flow",
            format!(
                "2 x {n}x{h}x{w}x{c} -> {n}x{h}x{w}x2, {} levels x {} it",
                est.level_sizes(h, w).len(),
                est.iterations
            ),
            flops,
            bytes,
            |g| {
                let a = input_nhwc(g, "prev", [n, h, w, c])?;
                let b = input_nhwc(g, "cur", [n, h, w, c])?;
                let y = out_nhwc(g, "flow", [n, h, w, 2])?;
                est.add(g, "flow", a, b, y)?;
                Ok(vec![(a.t, n * h * w * c), (b.t, n * h * w * c)])
            },
            rng,
        )?);
    }
    Ok(v)
}

/// Runs the whole kernel benchmark. `samples` FMA/kernel pairs per kernel (>= 10).
pub fn run(gpu: &Gpu, samples: usize, mut progress: impl FnMut(&str)) -> Result<KernelReport> {
    let samples = samples.max(10);
    let mut rng = Rng::new(0x5eed);
    let (mut fma, fma_flops) = roofline::fma_graph(gpu, 16384, 1024)?;
    let (mut copy, copy_bytes) = roofline::copy_graph(gpu, 4 << 20)?;
    copy.write(
        copy.tensors()
            .iter()
            .position(|t| t.name == "copy.src")
            .map(crate::gpu::TensorId)
            .expect("src"),
        &vec![1.0; 16 << 20],
    )?;
    progress("roofline");
    let fma_ms = crate::bench::time_graph(&mut fma, 1, samples)?;
    let copy_ms = crate::bench::time_graph(&mut copy, 1, samples)?;
    let mut fma_all: Vec<f64> = fma_ms.iter().map(|ms| fma_flops / ms / 1e6).collect();
    let copy_gbps = copy_bytes / median(&copy_ms) / 1e6;

    let mut rows = Vec::new();
    for mut case in cases(gpu, &mut rng)? {
        progress(&case.name);
        case.graph.run_repeated(1)?;
        let mut ks = Vec::with_capacity(samples);
        let mut fr = Vec::with_capacity(samples);
        let mut rf = Vec::with_capacity(samples);
        // GFLOP/s the copy roofline allows at this intensity.
        let mem_bound = case.flops / case.bytes * copy_gbps;
        for _ in 0..samples {
            let f = fma.run_repeated(1)?.as_secs_f64() * 1e3;
            let k = case.graph.run_repeated(case.reps)?.as_secs_f64() * 1e3 / case.reps as f64;
            let peak = fma_flops / f / 1e6;
            fma_all.push(peak);
            fr.push(case.flops / k / 1e6 / peak);
            rf.push(case.flops / k / 1e6 / peak.min(mem_bound));
            ks.push(k);
        }
        let ms = median(&ks);
        rows.push(KernelRow {
            name: case.name,
            shape: case.shape,
            median_ms: ms,
            gflops: case.flops / ms / 1e6,
            gbps: case.bytes / ms / 1e6,
            peak_fraction: median(&fr),
            roofline_fraction: median(&rf),
        });
    }
    let s = gpu.summary();
    Ok(KernelReport {
        adapter: s.name,
        device_type: s.device_type,
        lp_num_threads: s.lp_num_threads.value,
        samples,
        roofline: Roofline {
            fma_gflops: median(&fma_all),
            copy_gbps,
        },
        kernels: rows,
    })
}

/// Plain-text table of a report.
pub fn table(r: &KernelReport) -> String {
    let mut s = format!(
        "adapter: {} ({}), LP_NUM_THREADS={}\nroofline: FMA {:.1} GFLOP/s, copy {:.2} GB/s (median of {} samples)\n\n",
        r.adapter,
        r.device_type,
        r.lp_num_threads.as_deref().unwrap_or("-"),
        r.roofline.fma_gflops,
        r.roofline.copy_gbps,
        r.samples
    );
    s += &format!(
        "{:<26} {:<34} {:>9} {:>9} {:>8} {:>6} {:>9}\n",
        "kernel", "shape", "ms", "GFLOP/s", "GB/s", "peak", "roofline"
    );
    for k in &r.kernels {
        s += &format!(
            "{:<26} {:<34} {:>9.3} {:>9.2} {:>8.2} {:>5.0}% {:>8.0}%\n",
            k.name,
            k.shape,
            k.median_ms,
            k.gflops,
            k.gbps,
            100.0 * k.peak_fraction,
            100.0 * k.roofline_fraction
        );
    }
    s
}
