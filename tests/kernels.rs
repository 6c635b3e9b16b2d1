//! Every WGSL kernel against its CPU reference on seeded random shapes and data (lavapipe in CI).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{assert_close, gpu};
use ivmp::gpu::{BuildOptions, DType, GraphBuilder, TensorId};
use ivmp::ops::conv2d::{Conv2d, SlideTile, Tile};
use ivmp::ops::gemm::{self, GemmVariant};
use ivmp::ops::map_pack::{self, Calibration, PackShape, PackedMaps};
use ivmp::ops::norm;
use ivmp::ops::preprocess::{self, Crop, PreprocessParams};
use ivmp::ops::resample::Resample;
use ivmp::ops::se::{self, SeWeights};
use ivmp::ops::softmax::{self, SoftmaxParams};
use ivmp::ops::{Act, HostTensor, View, upconv, warp};
use ivmp::util::Rng;

const SENTINEL: f32 = -777.0;

/// An NHWC input tensor with `extra` channels around the view: `pre` before, the rest after.
fn input_view(
    g: &mut GraphBuilder,
    name: &str,
    s: [usize; 4],
    pre: usize,
    post: usize,
) -> (TensorId, View) {
    let t = g
        .input(name, &[s[0], s[1], s[2], pre + s[3] + post], DType::F32)
        .unwrap();
    let v = View::of(g, t).unwrap().slice(pre, s[3]).unwrap();
    (t, v)
}

fn embed(h: &HostTensor, pre: usize, post: usize, fill: f32) -> Vec<f32> {
    let ct = pre + h.c + post;
    let mut v = vec![fill; h.n * h.h * h.w * ct];
    for p in 0..h.n * h.h * h.w {
        v[p * ct + pre..p * ct + pre + h.c].copy_from_slice(&h.data[p * h.c..(p + 1) * h.c]);
    }
    v
}

fn rand_host(rng: &mut Rng, n: usize, h: usize, w: usize, c: usize) -> HostTensor {
    HostTensor::from_vec(n, h, w, c, rng.vec(n * h * w * c, -1.0, 1.0))
}

/// Output channels outside the written view must keep their sentinel.
/// Two GPU results are the same bits (`what` says which and where).
fn assert_same_bits(what: &str, a: &[f32], b: &[f32]) {
    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
    assert!(bits(a) == bits(b), "{what}");
}

fn check_untouched(got: &[f32], ct: usize, pre: usize, c: usize) {
    for (i, v) in got.iter().enumerate() {
        let ch = i % ct;
        if ch < pre || ch >= pre + c {
            assert_eq!(*v, SENTINEL, "channel {ch} outside the view was written");
        }
    }
}

fn random_act(rng: &mut Rng) -> Act {
    [Act::None, Act::Relu, Act::Silu, Act::Sigmoid][rng.int(0, 3)]
}

enum ConvPath {
    Auto,
    Tile(Tile),
    Gemm(GemmVariant),
}

fn run_conv_case(seed: u64, path_pick: usize) {
    run_conv_case_aligned(seed, path_pick, false)
}

/// `aligned`: channel counts and view stride/offset multiples of 4, so the dense and depthwise
/// kernels take their vec4 input and output paths (`XV4`, `YV4`, asserted below).
fn run_conv_case_aligned(seed: u64, path_pick: usize, aligned: bool) {
    let mut rng = Rng::new(seed);
    let gpu = gpu();
    // path_pick 2: the depthwise sliding-window path (3x3 / 5x5, no dilation, 8-pixel tile).
    let slide = path_pick == 2;
    let k = if slide {
        [3, 5][rng.int(0, 1)]
    } else {
        [1, 3, 5, 7][rng.int(0, 3)]
    };
    let stride = rng.int(1, 2);
    let dil = if k == 1 || slide { 1 } else { rng.int(1, 4) };
    let groups_kind = if slide { 2 } else { rng.int(0, 2) };
    let (cin, cout, groups) = match groups_kind {
        0 => (rng.int(1, 24), rng.int(1, 40), 1),
        1 => {
            let gr = 2;
            (2 * rng.int(1, 8), 2 * rng.int(1, 10), gr)
        }
        _ => {
            let c = rng.int(1, 19);
            (c, c, c)
        }
    };
    let groups = if cin == 1 && groups > 1 { 1 } else { groups };
    let (cin, cout, groups) = if aligned {
        // Groups of 4k channels each (depthwise: 4k channels).
        let a = |c: usize| c.div_ceil(4) * 4;
        match groups {
            1 => (a(cin), a(cout), 1),
            g if g == cin => (a(cin), a(cin), a(cin)),
            g => (g * a(cin / g), g * a(cout / g), g),
        }
    } else {
        (cin, cout, groups)
    };
    let pad = rng.int(0, dil * (k - 1) / 2 + 1);
    let conv = Conv2d::new(cin, cout, k)
        .stride(stride)
        .dilation(dil)
        .padding(pad, rng.int(0, pad))
        .groups(groups)
        .act(random_act(&mut rng));
    let n = rng.int(1, 3);
    let ek = dil * (k - 1) + 1;
    let h = rng.int(ek.saturating_sub(2 * conv.pad_y).max(1), 19);
    let w = rng.int(ek.saturating_sub(2 * conv.pad_x).max(1), 37);
    let (oh, ow) = conv.out_hw(h, w).unwrap();
    let residual = rng.int(0, 1) == 1;
    let (xpre, xpost, ypre, ypost) = (rng.int(0, 3), rng.int(0, 2), rng.int(0, 3), rng.int(0, 2));
    let (xpre, xpost, ypre, ypost) = if aligned {
        let mut q = || 4 * rng.int(0, 1);
        (q(), q(), q(), q())
    } else {
        (xpre, xpost, ypre, ypost)
    };
    let rpre = if aligned { 4 } else { 1 };

    let x = rand_host(&mut rng, n, h, w, cin);
    let wts = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
    let bias = rng.vec(cout, -0.5, 0.5);
    let res = residual.then(|| rand_host(&mut rng, n, oh, ow, cout));

    let mut g = GraphBuilder::for_gpu(gpu);
    let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], xpre, xpost);
    let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, cout], ypre, ypost);
    let rt = res
        .as_ref()
        .map(|_| input_view(&mut g, "res", [n, oh, ow, cout], rpre, 0));
    g.output(yt);
    let path = match path_pick {
        0 => ConvPath::Auto,
        2 => ConvPath::Tile(Tile {
            tp: 8,
            tc4: 1,
            wg: [1, 8, 16][rng.int(0, 2)],
            // Output rows per invocation: every count, heights that are and are not multiples
            // (1 where a single channel made the layer dense).
            rows: if conv.is_depthwise() {
                rng.int(1, 4)
            } else {
                1
            },
        }),
        1 if gemm::is_pointwise(&conv) => ConvPath::Gemm(GemmVariant::Workgroup),
        1 => {
            let tp = [4, 8, 16][rng.int(0, 2)];
            let tc4 = if conv.is_depthwise() {
                1
            } else {
                [1, 2, 4][rng.int(0, 2)]
            };
            ConvPath::Tile(Tile {
                tp,
                tc4,
                wg: [1, 8, 64][rng.int(0, 2)],
                rows: 1,
            })
        }
        _ if gemm::is_pointwise(&conv) => ConvPath::Gemm(GemmVariant::Register {
            tm: [4, 8, 16][rng.int(0, 2)],
            tc4: [1, 2, 4][rng.int(0, 2)],
        }),
        _ => ConvPath::Auto,
    };
    let rv = rt.map(|(_, v)| v);
    match path {
        ConvPath::Auto => {
            conv.add(&mut g, "conv", xv, &wts, &bias, yv, rv).unwrap();
        }
        ConvPath::Tile(t) => {
            let (wp, bp) = conv.repack(&wts, &bias, t);
            let wt = g.persistent("w", &[wp.len()], Some(&wp)).unwrap();
            let bt = g.persistent("b", &[bp.len()], Some(&bp)).unwrap();
            conv.add_packed(&mut g, "conv", xv, wt, bt, yv, rv, t)
                .unwrap();
        }
        ConvPath::Gemm(v) => {
            gemm::add(&conv, &mut g, "conv", xv, &wts, &bias, yv, rv, v).unwrap();
        }
    }
    if aligned && g.nodes()[0].kernel != ivmp::gpu::Kernel::GemmWg {
        // The register GEMM's aligned input comes from the staged texture copy.
        let texture = (g.nodes()[0].kernel == ivmp::gpu::Kernel::GemmReg).then_some("XTEX");
        for c in ["XV4", "YV4"].into_iter().chain(texture) {
            let v = g.nodes()[0].constants.iter().find(|(k, _)| *k == c);
            assert_eq!(
                v.map(|c| c.1),
                Some(1.0),
                "seed {seed}: aligned case not on the vec4 path ({c})"
            );
        }
    }
    let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
    graph.write(xt, &embed(&x, xpre, xpost, 9.0)).unwrap();
    graph
        .write(yt, &vec![SENTINEL; n * oh * ow * (ypre + cout + ypost)])
        .unwrap();
    if let (Some((rt, _)), Some(r)) = (rt, &res) {
        graph.write(rt, &embed(r, rpre, 0, 5.0)).unwrap();
    }
    graph.run().unwrap();
    let got = graph.read(yt).unwrap();
    let want = conv.cpu(&x, &wts, &bias, res.as_ref());
    let ct = ypre + cout + ypost;
    check_untouched(got, ct, ypre, cout);
    let got_view: Vec<f32> = (0..n * oh * ow)
        .flat_map(|p| got[p * ct + ypre..p * ct + ypre + cout].to_vec())
        .collect();
    assert_close(
        &format!("conv seed {seed} {conv:?} n{n} {h}x{w}"),
        &got_view,
        &want.data,
        1e-4,
        1e-4,
    );
}

#[test]
fn conv2d_matches_cpu_reference_on_random_layers() {
    for seed in 0..24 {
        run_conv_case(seed, 0);
    }
}

#[test]
fn conv2d_tile_variants_match_cpu_reference() {
    for seed in 100..124 {
        run_conv_case(seed, 1);
    }
}

#[test]
fn depthwise_sliding_window_matches_cpu_reference() {
    for seed in 300..332 {
        run_conv_case(seed, 2);
    }
}

/// Conv weights are read from a texture copy of their tensor (`Kernel::texture_slots`): a
/// whole write and a partial write after the build (crossing texture rows) must both reach it.
#[test]
fn weights_written_after_build_reach_the_texture_copy() {
    let gpu = gpu();
    let mut rng = Rng::new(350);
    let conv = Conv2d::new(64, 64, 3).padding(1, 1);
    let (h, w) = (6, 9);
    let x = rand_host(&mut rng, 1, h, w, 64);
    let t = conv.tile(w, gpu.is_software());
    let n_w: usize = conv.weight_shape().iter().product();
    let (w0, w1, w2) = (
        rng.vec(n_w, -0.5, 0.5),
        rng.vec(n_w, -0.5, 0.5),
        rng.vec(n_w, -0.5, 0.5),
    );
    let bias = rng.vec(64, -0.5, 0.5);
    // A graph of the one conv on repacked weights `packed`: (graph, x, y, weights tensor).
    let build = |packed: &[f32]| {
        let mut g = GraphBuilder::for_gpu(gpu);
        let xt = g.input("x", &[1, h, w, 64], DType::F32).unwrap();
        let yt = g.input("y", &[1, h, w, 64], DType::F32).unwrap();
        g.output(yt);
        let (xv, yv) = (View::of(&g, xt).unwrap(), View::of(&g, yt).unwrap());
        let (_, bp) = conv.repack(&w0, &bias, t);
        let wt = g.persistent("w", &[packed.len()], Some(packed)).unwrap();
        let bt = g.persistent("b", &[bp.len()], Some(&bp)).unwrap();
        if conv.slides() && gpu.is_software() {
            let st = conv.slide_tile();
            conv.add_slide_packed(&mut g, "c", xv, wt, bt, yv, None, st)
                .unwrap();
        } else {
            conv.add_packed(&mut g, "c", xv, wt, bt, yv, None, t)
                .unwrap();
        }
        let graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &x.data).unwrap();
        (graph, yt, wt)
    };
    let (p0, p1, p2) = (
        conv.repack(&w0, &bias, t).0,
        conv.repack(&w1, &bias, t).0,
        conv.repack(&w2, &bias, t).0,
    );
    // 9216 vec4s: nine texture rows of 1024.
    assert!(p0.len() > 8 * 4096);
    let (mut graph, yt, wt) = build(&p0);
    let out = |graph: &mut ivmp::gpu::Graph| {
        graph.run().unwrap();
        graph.read(yt).unwrap().to_vec()
    };
    let got = out(&mut graph);
    assert_close(
        "initial",
        &got,
        &conv.cpu(&x, &w0, &bias, None).data,
        1e-4,
        1e-4,
    );
    graph.write(wt, &p1).unwrap();
    let got = out(&mut graph);
    assert_close(
        "whole write",
        &got,
        &conv.cpu(&x, &w1, &bias, None).data,
        1e-4,
        1e-4,
    );
    // From the middle of texture row 3 to the end: w2's packed words, as bytes at an offset.
    let from = 3 * 4096 + 1000;
    graph
        .write_bytes(wt, 4 * from as u64, bytemuck::cast_slice(&p2[from..]))
        .unwrap();
    let got = out(&mut graph);
    let mut mixed = p1.clone();
    mixed[from..].copy_from_slice(&p2[from..]);
    let (mut fresh, yt2, _) = build(&mixed);
    fresh.run().unwrap();
    let want = fresh.read(yt2).unwrap().to_vec();
    assert!(
        got.iter()
            .zip(&want)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "a partial weights write did not reach the texture"
    );
    // The partial write changed the output (so the comparison can fail).
    let w1_out = conv.cpu(&x, &w1, &bias, None);
    assert!(
        got.iter()
            .zip(&w1_out.data)
            .any(|(a, b)| (a - b).abs() > 1e-3)
    );
}

/// The depthwise sliding window with 2-4 output rows per invocation sums every output in the
/// order the 1-row tile does: the same bits (held to the CPU reference above); rows > 1 off
/// that path are refused with the node's name.
#[test]
fn depthwise_row_tiles_give_the_same_bits() {
    let gpu = gpu();
    let mut rng = Rng::new(340);
    for (k, stride, h, w, c) in [
        (3, 1, 13, 21, 12),
        (3, 2, 17, 30, 8),
        (5, 1, 9, 19, 4),
        (5, 2, 11, 25, 16),
    ] {
        let conv = Conv2d::new(c, c, k)
            .stride(stride)
            .padding(k / 2, k / 2)
            .groups(c)
            .act(Act::Silu);
        let (oh, ow) = conv.out_hw(h, w).unwrap();
        let x = rand_host(&mut rng, 2, h, w, c);
        let wts = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
        let bias = rng.vec(c, -0.5, 0.5);
        let run = |rows: usize| -> Vec<f32> {
            let t = Tile {
                tp: 8,
                tc4: 1,
                wg: 8,
                rows,
            };
            let mut g = GraphBuilder::for_gpu(gpu);
            let xt = g.input("x", &[2, h, w, c], DType::F32).unwrap();
            let yt = g.input("y", &[2, oh, ow, c], DType::F32).unwrap();
            g.output(yt);
            let (xv, yv) = (View::of(&g, xt).unwrap(), View::of(&g, yt).unwrap());
            let (wp, bp) = conv.repack(&wts, &bias, t);
            let wt = g.persistent("w", &[wp.len()], Some(&wp)).unwrap();
            let bt = g.persistent("b", &[bp.len()], Some(&bp)).unwrap();
            conv.add_packed(&mut g, "dw", xv, wt, bt, yv, None, t)
                .unwrap();
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &x.data).unwrap();
            graph.write(yt, &vec![SENTINEL; 2 * oh * ow * c]).unwrap();
            graph.run().unwrap();
            graph.read(yt).unwrap().to_vec()
        };
        let one = run(1);
        assert!(
            one.iter().all(|v| *v != SENTINEL),
            "k{k} s{stride}: an output was not written"
        );
        for rows in 2..=4 {
            let got = run(rows);
            let same = one
                .iter()
                .zip(&got)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "k{k} s{stride} rows {rows}: not the 1-row tile's bits"
            );
        }
    }
    // Rows > 1 on a layer off the sliding window (dilation 2): a clear error naming the node.
    let conv = Conv2d::new(8, 8, 3).dilation(2).padding(2, 2).groups(8);
    let mut g = GraphBuilder::for_gpu(gpu);
    let xt = g.input("x", &[1, 9, 9, 8], DType::F32).unwrap();
    let yt = g.input("y", &[1, 9, 9, 8], DType::F32).unwrap();
    let (xv, yv) = (View::of(&g, xt).unwrap(), View::of(&g, yt).unwrap());
    let t = Tile {
        tp: 8,
        tc4: 1,
        wg: 8,
        rows: 2,
    };
    let (wp, bp) = conv.repack(&vec![0.1; 72], &[0.0; 8], t);
    let wt = g.persistent("w", &[wp.len()], Some(&wp)).unwrap();
    let bt = g.persistent("b", &[bp.len()], Some(&bp)).unwrap();
    let err = conv
        .add_packed(&mut g, "dw.dilated", xv, wt, bt, yv, None, t)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("dw.dilated") && err.contains("rows 2"),
        "{err}"
    );
}

#[test]
fn conv2d_vec4_input_path_matches_cpu_reference() {
    // Dense auto / tile variants / GEMM variants / depthwise sliding window, all on aligned views.
    for seed in 400..406 {
        run_conv_case_aligned(seed, 0, true);
        run_conv_case_aligned(seed + 100, 1, true);
        run_conv_case_aligned(seed + 200, 2, true);
        run_conv_case_aligned(seed + 300, 3, true);
    }
}

/// The sliding-window 3x3 kernel (`conv2d_slide`) on every tile it takes (8 / 16 pixels x 1..4
/// rows, 1 / 2 / 4 vec4 channels), dilation 1..4, any padding, groups 1 or 2, with and without
/// the vec4 input / output paths, partial channel blocks, residual and activation. Each case
/// compiles its own pipeline (5-30 s on llvmpipe, so CI's budget allows 8 cases): every (pixels,
/// rows) pair once, the shipped 16 x 4 x 4 tile among them.
#[test]
fn conv2d_slide_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 700..708 {
        let mut rng = Rng::new(seed);
        let aligned = seed % 2 == 0;
        let groups = [1, 1, 2][rng.int(0, 2)];
        let (cin_g, cout_g) = if aligned {
            (4 * rng.int(1, 6), 4 * rng.int(1, 6))
        } else {
            (rng.int(1, 21), rng.int(1, 21))
        };
        let (cin, cout) = (groups * cin_g, groups * cout_g);
        let dil = rng.int(1, 4);
        let pad_y = rng.int(0, dil + 1);
        let conv = Conv2d::new(cin, cout, 3)
            .dilation(dil)
            .padding(pad_y, rng.int(0, dil + 1))
            .groups(groups)
            .act(random_act(&mut rng));
        let n = rng.int(1, 2);
        let ek = 2 * dil + 1;
        let h = rng.int(ek.saturating_sub(2 * conv.pad_y).max(1), 23);
        let w = rng.int(ek.saturating_sub(2 * conv.pad_x).max(1), 41);
        let (oh, ow) = conv.out_hw(h, w).unwrap();
        // Every (pixels, rows) pair once; channel blocks 1, 2, 4 in turn, 4 on the 16 x 4 tile.
        let i = (seed - 700) as usize;
        let tile = SlideTile {
            tp: [8, 16][(i / 4) % 2],
            rows: 1 + i % 4,
            tc4: [1, 2, 4][(i + i / 4) % 3],
            wg: [1, 8, 16][rng.int(0, 2)],
        };
        // Unaligned cases start the views at channel 1..3: the component paths.
        let q = |rng: &mut Rng| {
            if aligned {
                4 * rng.int(0, 1)
            } else {
                rng.int(1, 3)
            }
        };
        let (xpre, xpost, ypre, ypost) = (q(&mut rng), q(&mut rng), q(&mut rng), q(&mut rng));
        let x = rand_host(&mut rng, n, h, w, cin);
        let wts = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
        let bias = rng.vec(cout, -0.5, 0.5);
        let res = (rng.int(0, 1) == 1).then(|| rand_host(&mut rng, n, oh, ow, cout));
        let rpre = if aligned { 4 } else { 1 };

        let mut g = GraphBuilder::for_gpu(gpu);
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], xpre, xpost);
        let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, cout], ypre, ypost);
        let rt = res
            .as_ref()
            .map(|_| input_view(&mut g, "res", [n, oh, ow, cout], rpre, 0));
        g.output(yt);
        let (wp, bp) = conv.repack(&wts, &bias, tile.tile());
        let wt = g.persistent("w", &[wp.len()], Some(&wp)).unwrap();
        let bt = g.persistent("b", &[bp.len()], Some(&bp)).unwrap();
        conv.add_slide_packed(&mut g, "conv", xv, wt, bt, yv, rt.map(|(_, v)| v), tile)
            .unwrap();
        let node = &g.nodes()[0];
        assert_eq!(node.kernel, ivmp::gpu::Kernel::Conv2dSlide);
        let xv4 = node.constants.iter().any(|(k, v)| *k == "XV4" && *v == 1.0);
        assert_eq!(xv4, aligned, "seed {seed}: vec4 input path");
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &embed(&x, xpre, xpost, 9.0)).unwrap();
        graph
            .write(yt, &vec![SENTINEL; n * oh * ow * (ypre + cout + ypost)])
            .unwrap();
        if let (Some((rt, _)), Some(r)) = (rt, &res) {
            graph.write(rt, &embed(r, rpre, 0, 5.0)).unwrap();
        }
        graph.run().unwrap();
        let got = graph.read(yt).unwrap();
        let want = conv.cpu(&x, &wts, &bias, res.as_ref());
        let ct = ypre + cout + ypost;
        check_untouched(got, ct, ypre, cout);
        let got_view: Vec<f32> = (0..n * oh * ow)
            .flat_map(|p| got[p * ct + ypre..p * ct + ypre + cout].to_vec())
            .collect();
        assert_close(
            &format!("slide seed {seed} {conv:?} {tile:?} n{n} {h}x{w}"),
            &got_view,
            &want.data,
            1e-4,
            1e-4,
        );
    }
}

/// `Conv2d::add`'s kernel choice: on CPU adapters every dense 3x3 stride-1 conv (any dilation,
/// padding, groups) takes `conv2d_slide` and nothing else does; on GPUs none does.
#[test]
fn conv2d_add_routes_dense_3x3_stride_1_to_the_sliding_window_on_cpu_adapters() {
    use ivmp::gpu::Kernel;
    let cases = [
        (Conv2d::new(16, 8, 3), true),
        (
            Conv2d::new(6, 10, 3).dilation(2).padding(1, 0).groups(2),
            true,
        ),
        (Conv2d::new(5, 7, 3).padding(0, 0), true),
        (Conv2d::new(16, 8, 3).stride(2), false),
        (Conv2d::new(16, 8, 5), false),
        (Conv2d::new(8, 8, 3).groups(8), false),
    ];
    for software in [true, false] {
        for (conv, slides) in cases {
            let mut g = GraphBuilder::for_gpu(gpu());
            g.software = software;
            let (_, xv) = input_view(&mut g, "x", [1, 9, 11, conv.cin], 0, 0);
            let (oh, ow) = conv.out_hw(9, 11).unwrap();
            let (_, yv) = input_view(&mut g, "y", [1, oh, ow, conv.cout], 0, 0);
            let w = vec![0.0; conv.weight_shape().iter().product()];
            conv.add(&mut g, "conv", xv, &w, &vec![0.0; conv.cout], yv, None)
                .unwrap();
            let k = g.nodes()[0].kernel;
            assert_eq!(
                k == Kernel::Conv2dSlide,
                software && slides,
                "software {software}: {conv:?} on {k:?}"
            );
        }
    }
}

/// The upsampling-fused 3x3 conv (`conv2d_up`) against the upsampling's and the conv's CPU
/// references in turn: sizes that leave partial tiles (and 1-pixel inputs, all edge), vec4 and
/// component paths, partial channel blocks, residual and activation.
#[test]
fn upsample_conv_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 800..806 {
        let mut rng = Rng::new(seed);
        let aligned = seed % 2 == 0;
        let (cin, cout) = if aligned {
            (4 * rng.int(1, 5), 4 * rng.int(1, 5))
        } else {
            (rng.int(1, 19), rng.int(1, 19))
        };
        let conv = Conv2d::new(cin, cout, 3).act(random_act(&mut rng));
        let (n, h, w) = (rng.int(1, 2), rng.int(1, 13), rng.int(1, 21));
        let (oh, ow) = (2 * h, 2 * w);
        // Unaligned cases start the views at channel 1..3: the component paths.
        let q = |rng: &mut Rng| {
            if aligned {
                4 * rng.int(0, 1)
            } else {
                rng.int(1, 3)
            }
        };
        let (xpre, xpost, ypre, ypost) = (q(&mut rng), q(&mut rng), q(&mut rng), q(&mut rng));
        let x = rand_host(&mut rng, n, h, w, cin);
        let wts = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
        let bias = rng.vec(cout, -0.5, 0.5);
        let res = (rng.int(0, 1) == 1).then(|| rand_host(&mut rng, n, oh, ow, cout));
        let rpre = if aligned { 4 } else { 1 };

        let mut g = GraphBuilder::for_gpu(gpu);
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], xpre, xpost);
        let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, cout], ypre, ypost);
        let rt = res
            .as_ref()
            .map(|_| input_view(&mut g, "res", [n, oh, ow, cout], rpre, 0));
        g.output(yt);
        upconv::add(
            &conv,
            &mut g,
            "upconv",
            xv,
            &wts,
            &bias,
            yv,
            rt.map(|(_, v)| v),
        )
        .unwrap();
        let node = &g.nodes()[0];
        assert_eq!(node.kernel, ivmp::gpu::Kernel::Conv2dUp);
        let xv4 = node.constants.iter().any(|(k, v)| *k == "XV4" && *v == 1.0);
        assert_eq!(xv4, aligned, "seed {seed}: vec4 input path");
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &embed(&x, xpre, xpost, 9.0)).unwrap();
        graph
            .write(yt, &vec![SENTINEL; n * oh * ow * (ypre + cout + ypost)])
            .unwrap();
        if let (Some((rt, _)), Some(r)) = (rt, &res) {
            graph.write(rt, &embed(r, rpre, 0, 5.0)).unwrap();
        }
        graph.run().unwrap();
        let got = graph.read(yt).unwrap();
        let want = upconv::cpu(&conv, &x, &wts, &bias, res.as_ref());
        let ct = ypre + cout + ypost;
        check_untouched(got, ct, ypre, cout);
        let got_view: Vec<f32> = (0..n * oh * ow)
            .flat_map(|p| got[p * ct + ypre..p * ct + ypre + cout].to_vec())
            .collect();
        assert_close(
            &format!("upconv seed {seed} {conv:?} n{n} {h}x{w}"),
            &got_view,
            &want.data,
            1e-4,
            1e-4,
        );
    }
}

/// U's fused tail (`upconv::add_tail`: the upsampling-fused 3x3 conv to 8 channels, its
/// activation, then a 1x1 8 -> 8 conv in registers) against the two convs' CPU references in
/// turn: partial tiles, offset views (vec4 and component paths), with and without residual.
#[test]
fn fused_tail_matches_cpu_reference() {
    let gpu = gpu();
    let nc = upconv::TAIL_CHANNELS;
    // Two seeds (each case compiles a register-heavy pipeline): aligned views with a residual,
    // unaligned without.
    for seed in [820, 823] {
        let mut rng = Rng::new(seed);
        let aligned = seed % 2 == 0;
        let cin = if aligned {
            4 * rng.int(1, 4)
        } else {
            rng.int(1, 17)
        };
        let conv = Conv2d::new(cin, nc, 3).act(random_act(&mut rng));
        let post = Conv2d::new(nc, nc, 1);
        assert!(upconv::applies_tail(&conv, &post));
        assert!(!upconv::applies_tail(&conv, &post.act(Act::Relu)));
        let (n, h, w) = (rng.int(1, 2), rng.int(1, 11), rng.int(1, 19));
        let (oh, ow) = (2 * h, 2 * w);
        let pre = |rng: &mut Rng| {
            if aligned {
                4 * rng.int(0, 1)
            } else {
                rng.int(1, 3)
            }
        };
        let (xpre, xpost, ypre, ypost) =
            (pre(&mut rng), pre(&mut rng), pre(&mut rng), pre(&mut rng));
        let x = rand_host(&mut rng, n, h, w, cin);
        let w1 = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
        let b1 = rng.vec(nc, -0.5, 0.5);
        let w2 = rng.vec(nc * nc, -0.5, 0.5);
        let b2 = rng.vec(nc, -0.5, 0.5);
        let res = (seed % 4 < 2).then(|| rand_host(&mut rng, n, oh, ow, nc));
        let rpre = if aligned { 4 } else { 1 };

        let mut g = GraphBuilder::for_gpu(gpu);
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], xpre, xpost);
        let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, nc], ypre, ypost);
        let rt = res
            .as_ref()
            .map(|_| input_view(&mut g, "res", [n, oh, ow, nc], rpre, 0));
        g.output(yt);
        upconv::add_tail(
            &conv,
            &post,
            &mut g,
            "tail",
            xv,
            (&w1, &b1),
            (&w2, &b2),
            yv,
            rt.map(|(_, v)| v),
            None,
        )
        .unwrap();
        assert_eq!(g.nodes().len(), 1, "one node");
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &embed(&x, xpre, xpost, 9.0)).unwrap();
        graph
            .write(yt, &vec![SENTINEL; n * oh * ow * (ypre + nc + ypost)])
            .unwrap();
        if let (Some((rt, _)), Some(r)) = (rt, &res) {
            graph.write(rt, &embed(r, rpre, 0, 5.0)).unwrap();
        }
        graph.run().unwrap();
        let got = graph.read(yt).unwrap();
        let want = upconv::cpu_tail(&conv, &post, &x, (&w1, &b1), (&w2, &b2), res.as_ref());
        let ct = ypre + nc + ypost;
        check_untouched(got, ct, ypre, nc);
        let got_view: Vec<f32> = (0..n * oh * ow)
            .flat_map(|p| got[p * ct + ypre..p * ct + ypre + nc].to_vec())
            .collect();
        assert_close(
            &format!(
                "tail seed {seed} {conv:?} n{n} {h}x{w} res {}",
                res.is_some()
            ),
            &got_view,
            &want.data,
            1e-4,
            1e-4,
        );
    }
}

/// The fused tail writing its output's 2x2 mean as well (`upconv::add_tail` with `down`, the
/// next BEV step's input, into a channel view as the network's `cat`) against the tail
/// followed by a `Resample::Down2x` node: the same bits in y and in the mean; the mean
/// against the CPU reference (the tail's, then the downsampling's); the channels around the
/// view untouched. A down view of the wrong size, or outputs that are not whole 16 x 4
/// tiles, is refused naming the node.
#[test]
fn fused_tail_writing_the_next_steps_mean_equals_tail_then_downsample() {
    let gpu = gpu();
    if !gpu.is_software() {
        return; // The fused tail is the CPU adapters' path.
    }
    let nc = upconv::TAIL_CHANNELS;
    for seed in [830, 831] {
        let mut rng = Rng::new(seed);
        let cin = 4 * rng.int(1, 4);
        let conv = Conv2d::new(cin, nc, 3).act(random_act(&mut rng));
        let post = Conv2d::new(nc, nc, 1);
        // Outputs of whole 16 x 4 tiles: inputs 8k wide, 2k high.
        let (n, h, w) = (rng.int(1, 2), 2 * rng.int(1, 4), 8 * rng.int(1, 3));
        let (oh, ow) = (2 * h, 2 * w);
        let x = rand_host(&mut rng, n, h, w, cin);
        let w1 = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
        let b1 = rng.vec(nc, -0.5, 0.5);
        let w2 = rng.vec(nc * nc, -0.5, 0.5);
        let b2 = rng.vec(nc, -0.5, 0.5);
        let res = (seed % 2 == 0).then(|| rand_host(&mut rng, n, oh, ow, nc));
        // The mean goes to channels 4..12 of a 16-channel tensor (as `cat`'s last slice).
        let (dpre, dpost) = (4, 4);
        let what = format!("seed {seed} {conv:?} n{n} {h}x{w} res {}", res.is_some());
        let mut outs = Vec::new();
        for fused in [false, true] {
            let mut g = GraphBuilder::for_gpu(gpu);
            let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], 0, 0);
            let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, nc], 0, 0);
            let (dt, dv) = input_view(&mut g, "d", [n, h, w, nc], dpre, dpost);
            let rt = res
                .as_ref()
                .map(|_| input_view(&mut g, "res", [n, oh, ow, nc], 0, 0));
            g.output(yt);
            g.output(dt);
            let (c1w, c2w) = ((&w1[..], &b1[..]), (&w2[..], &b2[..]));
            let rv = rt.map(|(_, v)| v);
            if fused {
                upconv::add_tail(&conv, &post, &mut g, "tail", xv, c1w, c2w, yv, rv, Some(dv))
                    .unwrap();
                assert_eq!(g.nodes().len(), 1, "{what}: one node");
            } else {
                upconv::add_tail(&conv, &post, &mut g, "tail", xv, c1w, c2w, yv, rv, None).unwrap();
                Resample::Down2x.add(&mut g, "down", yv, dv).unwrap();
            }
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &x.data).unwrap();
            graph
                .write(dt, &vec![SENTINEL; n * h * w * (dpre + nc + dpost)])
                .unwrap();
            if let (Some((rt, _)), Some(r)) = (rt, &res) {
                graph.write(rt, &r.data).unwrap();
            }
            graph.run().unwrap();
            outs.push((
                graph.read(yt).unwrap().to_vec(),
                graph.read(dt).unwrap().to_vec(),
            ));
        }
        assert_same_bits(
            &format!("{what}: the tails' outputs differ"),
            &outs[0].0,
            &outs[1].0,
        );
        assert_same_bits(&format!("{what}: the means differ"), &outs[0].1, &outs[1].1);
        let ct = dpre + nc + dpost;
        check_untouched(&outs[1].1, ct, dpre, nc);
        let tail = upconv::cpu_tail(&conv, &post, &x, (&w1, &b1), (&w2, &b2), res.as_ref());
        let want = Resample::Down2x.cpu(&tail);
        let got: Vec<f32> = (0..n * h * w)
            .flat_map(|p| outs[1].1[p * ct + dpre..p * ct + dpre + nc].to_vec())
            .collect();
        assert_close(&what, &got, &want.data, 1e-4, 1e-4);
    }
    // A down view of the wrong size; outputs 20 wide (not whole 16-column tiles).
    for (w, dw) in [(8, 4), (10, 10)] {
        let mut g = GraphBuilder::for_gpu(gpu);
        let (_, xv) = input_view(&mut g, "x", [1, 2, w, 4], 0, 0);
        let (_, yv) = input_view(&mut g, "y", [1, 4, 2 * w, nc], 0, 0);
        let (_, dv) = input_view(&mut g, "d", [1, 2, dw, nc], 0, 0);
        let conv = Conv2d::new(4, nc, 3);
        let post = Conv2d::new(nc, nc, 1);
        let e = upconv::add_tail(
            &conv,
            &post,
            &mut g,
            "bev.step3.tail",
            xv,
            (&[0.1; 288], &[0.0; 8]),
            (&[0.1; 64], &[0.0; 8]),
            yv,
            None,
            Some(dv),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("bev.step3.tail") && e.contains("2x2 mean"),
            "{e}"
        );
    }
}

#[test]
fn gemm_variants_match_cpu_reference() {
    let gpu = gpu();
    for seed in 200..216 {
        let mut rng = Rng::new(seed);
        // Every other seed K is a multiple of 4 (the vec4 input path); the rest any K.
        let (cin, cout) = (rng.int(1, 70), rng.int(1, 70));
        let cin = if seed % 2 == 0 {
            cin.div_ceil(4) * 4
        } else {
            cin
        };
        let (n, h, w) = (rng.int(1, 2), rng.int(1, 17), rng.int(1, 23));
        let conv = Conv2d::new(cin, cout, 1).act(random_act(&mut rng));
        let x = rand_host(&mut rng, n, h, w, cin);
        let wts = rng.vec(cin * cout, -0.5, 0.5);
        let bias = rng.vec(cout, -0.5, 0.5);
        let want = conv.cpu(&x, &wts, &bias, None);
        for variant in [
            GemmVariant::Workgroup,
            GemmVariant::Register { tm: 16, tc4: 4 },
            GemmVariant::Register { tm: 4, tc4: 1 },
            GemmVariant::Register { tm: 8, tc4: 2 },
        ] {
            let mut g = GraphBuilder::for_gpu(gpu);
            let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], 0, 0);
            let yt = g.transient("y", &[n, h, w, cout]).unwrap();
            g.output(yt);
            let yv = View::of(&g, yt).unwrap();
            gemm::add(&conv, &mut g, "gemm", xv, &wts, &bias, yv, None, variant).unwrap();
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &x.data).unwrap();
            graph.run().unwrap();
            assert_close(
                &format!("gemm seed {seed} {variant:?} {cin}->{cout}"),
                graph.read(yt).unwrap(),
                &want.data,
                1e-4,
                1e-4,
            );
        }
    }
}

/// Register GEMMs read their input rows from one staging texture that the graph refills
/// before each of them (`Kernel::staged_slots`): a chain of three, one fed by the previous
/// node's output and of another size, is right in a plain and a profiled build, twice in a
/// row, and the profiled build gives the same bits; so does a build whose texture limit is too
/// small for the inputs, where the GEMMs fall back to storage loads (`XTEX` 0).
#[test]
fn gemm_chain_shares_the_staged_input_texture() {
    let gpu = gpu();
    let mut rng = Rng::new(230);
    let (n, h, w) = (2, 13, 47);
    let (c0, c1, c2) = (36, 20, 44);
    let a = Conv2d::new(c0, c1, 1).act(Act::Relu);
    let b = Conv2d::new(c1, c2, 1);
    let c = Conv2d::new(c0, c2, 1).act(Act::Relu);
    let x = rand_host(&mut rng, n, h, w, c0);
    let x2 = rand_host(&mut rng, n, h, w, c0);
    let wa = rng.vec(c0 * c1, -0.5, 0.5);
    let ba = rng.vec(c1, -0.5, 0.5);
    let wb = rng.vec(c1 * c2, -0.5, 0.5);
    let bb = rng.vec(c2, -0.5, 0.5);
    let wc = rng.vec(c0 * c2, -0.5, 0.5);
    let bc = rng.vec(c2, -0.5, 0.5);
    let ya = a.cpu(&x, &wa, &ba, None);
    let want_b = b.cpu(&ya, &wb, &bb, None);
    let want_c = c.cpu(&x2, &wc, &bc, None);
    let variant = GemmVariant::Register { tm: 16, tc4: 4 };
    let mut bits = Vec::new();
    for (profile, small_textures) in [(false, false), (true, false), (false, true)] {
        let mut g = GraphBuilder::for_gpu(gpu);
        if small_textures {
            g.max_texture_dim = 1;
        }
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, c0], 0, 0);
        let (x2t, x2v) = input_view(&mut g, "x2", [n, h, w, c0], 0, 0);
        let y1 = g.transient("y1", &[n, h, w, c1]).unwrap();
        let y2 = g.transient("y2", &[n, h, w, c2]).unwrap();
        let y3 = g.transient("y3", &[n, h, w, c2]).unwrap();
        g.output(y2);
        g.output(y3);
        let v = |g: &GraphBuilder, t| View::of(g, t).unwrap();
        let (v1, v2, v3) = (v(&g, y1), v(&g, y2), v(&g, y3));
        gemm::add(&a, &mut g, "a", xv, &wa, &ba, v1, None, variant).unwrap();
        gemm::add(&b, &mut g, "b", v1, &wb, &bb, v2, None, variant).unwrap();
        gemm::add(&c, &mut g, "c", x2v, &wc, &bc, v3, None, variant).unwrap();
        let xtex = if small_textures { 0.0 } else { 1.0 };
        for node in g.nodes() {
            assert!(
                node.constants.contains(&("XTEX", xtex)),
                "{}: XTEX is not {xtex}",
                node.name
            );
        }
        let mut graph = g.build(gpu, BuildOptions { profile }).unwrap();
        for round in 0..2 {
            graph.write(xt, &x.data).unwrap();
            graph.write(x2t, &x2.data).unwrap();
            graph.run().unwrap();
            let what = format!("profile {profile} small textures {small_textures} round {round}");
            let got_b = graph.read(y2).unwrap().to_vec();
            let got_c = graph.read(y3).unwrap().to_vec();
            assert_close(&format!("{what} b"), &got_b, &want_b.data, 1e-4, 1e-4);
            assert_close(&format!("{what} c"), &got_c, &want_c.data, 1e-4, 1e-4);
            bits.push((got_b, got_c));
        }
    }
    assert!(
        bits.windows(2).all(|p| p[0] == p[1]),
        "outputs differ between builds or runs"
    );
}

#[test]
fn squeeze_excitation_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 300..310 {
        let mut rng = Rng::new(seed);
        let (n, h, w, c, hid) = (
            rng.int(1, 6),
            rng.int(1, 9),
            rng.int(1, 13),
            rng.int(1, 100),
            rng.int(1, 24),
        );
        let x = rand_host(&mut rng, n, h, w, c);
        let w1 = rng.vec(hid * c, -0.5, 0.5);
        let b1 = rng.vec(hid, -0.5, 0.5);
        let w2 = rng.vec(c * hid, -0.5, 0.5);
        let b2 = rng.vec(c, -0.5, 0.5);
        let sw = SeWeights {
            w1: &w1,
            b1: &b1,
            w2: &w2,
            b2: &b2,
        };
        let mut g = GraphBuilder::for_gpu(gpu);
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, c], 2, 1);
        let (yt, yv) = input_view(&mut g, "y", [n, h, w, c], 1, 0);
        g.output(yt);
        se::add(&mut g, "se", xv, hid, &sw, yv).unwrap();
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &embed(&x, 2, 1, 3.0)).unwrap();
        graph
            .write(yt, &vec![SENTINEL; n * h * w * (c + 1)])
            .unwrap();
        graph.run().unwrap();
        let (want, _) = se::cpu(&x, hid, &sw);
        let got = graph.read(yt).unwrap();
        check_untouched(got, c + 1, 1, c);
        let view: Vec<f32> = (0..n * h * w)
            .flat_map(|p| got[p * (c + 1) + 1..(p + 1) * (c + 1)].to_vec())
            .collect();
        assert_close(&format!("se seed {seed}"), &view, &want.data, 1e-5, 1e-4);
    }
}

/// BatchNorm by the view's own statistics (`ops::norm`) against its CPU reference: views with
/// channel offsets on both sides, every activation, with and without a residual, one to three
/// groups of images; the statistics are each group's (Act::None without a residual: every
/// channel of every group comes out with mean beta and standard deviation |gamma|); two runs
/// give the same bits.
#[test]
fn frame_norm_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 700..712 {
        let mut rng = Rng::new(seed);
        let groups = rng.int(1, 3);
        let (n, h, w, mut c) = (
            groups * rng.int(1, 3),
            rng.int(1, 12),
            rng.int(1, 17),
            rng.int(1, 70),
        );
        // Even seeds: vec4-aligned views and channels (the kernels' V4 path), odd ones not.
        let v4 = seed % 2 == 0;
        if v4 {
            c = c.next_multiple_of(4);
        }
        let (xp, yp, rp) = if v4 {
            ((4, 4), (0, 4), (8, 0))
        } else {
            ((2, 1), (1, 2), (0, 3))
        };
        let act = if seed == 700 {
            Act::None
        } else {
            random_act(&mut rng)
        };
        let with_res = seed != 700 && rng.int(0, 1) == 1;
        let mut x = rand_host(&mut rng, n, h, w, c);
        // An offset and a scale per channel, as a conv's output has before its BN.
        for (i, v) in x.data.iter_mut().enumerate() {
            let ch = i % c;
            *v = *v * (0.1 + ch as f32 * 0.37 % 3.0) + (ch as f32 * 0.91 % 5.0) - 2.0;
        }
        let gamma = rng.vec(c, -2.0, 2.0);
        let beta = rng.vec(c, -1.0, 1.0);
        let r = rand_host(&mut rng, n, h, w, c);
        let mut g = GraphBuilder::for_gpu(gpu);
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, c], xp.0, xp.1);
        let (yt, yv) = input_view(&mut g, "y", [n, h, w, c], yp.0, yp.1);
        let (rt, rv) = input_view(&mut g, "r", [n, h, w, c], rp.0, rp.1);
        g.output(yt);
        norm::add(
            &mut g,
            "bn",
            xv,
            groups,
            &gamma,
            &beta,
            act,
            yv,
            with_res.then_some(rv),
        )
        .unwrap();
        let want_v4 = if v4 { 1.0 } else { 0.0 };
        assert!(
            g.nodes()
                .iter()
                .all(|nd| nd.kernel == ivmp::gpu::Kernel::NormFinal
                    || nd.constants.contains(&("V4", want_v4))),
            "seed {seed}: V4 is not {want_v4}"
        );
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &embed(&x, xp.0, xp.1, 3.0)).unwrap();
        graph.write(rt, &embed(&r, rp.0, rp.1, 5.0)).unwrap();
        let yct = c + yp.0 + yp.1;
        graph.write(yt, &vec![SENTINEL; n * h * w * yct]).unwrap();
        let mut bits = Vec::new();
        for _ in 0..2 {
            graph.run().unwrap();
            bits.push(graph.read(yt).unwrap().to_vec());
        }
        assert!(bits[0] == bits[1], "seed {seed}: two runs differ");
        let got = &bits[0];
        check_untouched(got, yct, yp.0, c);
        let view: Vec<f32> = (0..n * h * w)
            .flat_map(|p| got[p * yct + yp.0..p * yct + yp.0 + c].to_vec())
            .collect();
        let want = norm::cpu(
            &x.data,
            c,
            groups,
            &gamma,
            &beta,
            act,
            with_res.then_some(&r.data[..]),
        );
        let what = format!(
            "frame norm seed {seed} {n}x{h}x{w}x{c} in {groups} groups {act:?} res {with_res}"
        );
        assert_close(&what, &view, &want, 1e-4, 1e-4);
        let per = n / groups * h * w;
        if act == Act::None && !with_res && per > 1 {
            // Each group's statistics in f64: every channel comes out with mean beta and
            // standard deviation |gamma| sqrt(var / (var + eps)).
            let m = per as f64;
            let stat = |col: &[f64]| {
                let mean = col.iter().sum::<f64>() / m;
                let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / m;
                (mean, var)
            };
            for (gi, ch) in (0..groups).flat_map(|gi| (0..c).map(move |ch| (gi, ch))) {
                let rows = gi * per..(gi + 1) * per;
                let xc: Vec<f64> = rows.clone().map(|p| x.data[p * c + ch] as f64).collect();
                let yc: Vec<f64> = rows.map(|p| view[p * c + ch] as f64).collect();
                let (_, xvar) = stat(&xc);
                let (mean, var) = stat(&yc);
                let g = gamma[ch].abs() as f64;
                let sd_want = g * (xvar / (xvar + norm::EPS as f64)).sqrt();
                assert!(
                    (mean - beta[ch] as f64).abs() < 1e-4 * (1.0 + g),
                    "{what}: group {gi} channel {ch} mean {mean} vs beta {}",
                    beta[ch]
                );
                assert!(
                    (var.sqrt() - sd_want).abs() < 1e-4 * (1.0 + g),
                    "{what}: group {gi} channel {ch} sd {} vs {sd_want}",
                    var.sqrt()
                );
            }
        }
    }
}

/// SE's gate fused into the register GEMM that follows it (`gemm::add_gated`: squeeze node,
/// then the GEMM scaling x as it loads it) against SE's and the 1x1 conv's CPU references in
/// turn; several images (each tile within one), TM 16 with a residual, TM 8 without. The ungated
/// scale + GEMM pair on the same data gives the same bits (the same products and sums).
#[test]
fn se_gate_fused_into_gemm_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 330..332 {
        let mut rng = Rng::new(seed);
        let tm = if seed % 2 == 0 { 16 } else { 8 };
        let (n, h, w) = (rng.int(1, 3), 2 * rng.int(1, 4), 8 * rng.int(1, 3));
        let (c, cout, hid) = (4 * rng.int(1, 12), rng.int(1, 40), rng.int(1, 12));
        let x = rand_host(&mut rng, n, h, w, c);
        let (w1, b1) = (rng.vec(hid * c, -0.5, 0.5), rng.vec(hid, -0.5, 0.5));
        let (w2, b2) = (rng.vec(c * hid, -0.5, 0.5), rng.vec(c, -0.5, 0.5));
        let sw = SeWeights {
            w1: &w1,
            b1: &b1,
            w2: &w2,
            b2: &b2,
        };
        let conv = Conv2d::new(c, cout, 1).act(random_act(&mut rng));
        let (wc, bc) = (rng.vec(c * cout, -0.5, 0.5), rng.vec(cout, -0.5, 0.5));
        let res = (seed % 2 == 0).then(|| rand_host(&mut rng, n, h, w, cout));
        let variant = GemmVariant::Register { tm, tc4: 4 };
        let run = |fused: bool| -> Vec<f32> {
            let mut g = GraphBuilder::for_gpu(gpu);
            let (xt, xv) = input_view(&mut g, "x", [n, h, w, c], 4, 0);
            let (yt, yv) = input_view(&mut g, "y", [n, h, w, cout], 0, 0);
            let rt = res
                .as_ref()
                .map(|_| input_view(&mut g, "res", [n, h, w, cout], 0, 0));
            g.output(yt);
            if fused {
                assert!(gemm::gate_applies(&conv, xv, variant));
                let sw = &sw;
                gemm::add_gated(
                    &conv,
                    &mut g,
                    "proj",
                    xv,
                    &wc,
                    &bc,
                    yv,
                    rt.map(|(_, v)| v),
                    variant,
                    Box::new(move |g, s| se::add_squeeze(g, "se", xv, hid, sw, s).map(|_| ())),
                    None,
                )
                .unwrap();
                assert!(
                    g.nodes()
                        .iter()
                        .all(|n| n.kernel != ivmp::gpu::Kernel::SeScale)
                );
            } else {
                let d = g.transient("d", &[n, h, w, c]).unwrap();
                let dv = View::of(&g, d).unwrap();
                se::add(&mut g, "se", xv, hid, &sw, dv).unwrap();
                gemm::add(
                    &conv,
                    &mut g,
                    "proj",
                    dv,
                    &wc,
                    &bc,
                    yv,
                    rt.map(|(_, v)| v),
                    variant,
                )
                .unwrap();
            }
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &embed(&x, 4, 0, 3.0)).unwrap();
            if let (Some((rt, _)), Some(r)) = (rt, &res) {
                graph.write(rt, &r.data).unwrap();
            }
            graph.run().unwrap();
            graph.read(yt).unwrap().to_vec()
        };
        let got = run(true);
        let (scaled, _) = se::cpu(&x, hid, &sw);
        let want = conv.cpu(&scaled, &wc, &bc, res.as_ref());
        let what = format!("gated gemm seed {seed} tm {tm} n{n} {h}x{w} {c}->{cout}");
        assert_close(&what, &got, &want.data, 1e-4, 1e-4);
        assert_eq!(got, run(false), "{what}: fused and unfused bits");
    }
}

#[test]
fn resample_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 400..420 {
        let mut rng = Rng::new(seed);
        let mode = if seed % 2 == 0 {
            Resample::Up2x
        } else {
            Resample::Down2x
        };
        // Seeds 412..: channels, strides and offsets multiples of 4 (the vec4 path, asserted).
        let aligned = seed >= 412;
        let (n, h, w, c) = (rng.int(1, 3), rng.int(2, 17), rng.int(2, 21), rng.int(1, 9));
        let c = if aligned { c.div_ceil(4) * 4 } else { c };
        let ((xpre, xpost), (ypre, ypost)) = if aligned {
            ((4, 0), (0, 4))
        } else {
            ((1, 2), (2, 1))
        };
        let (oh, ow) = mode.out_hw(h, w);
        let x = rand_host(&mut rng, n, h, w, c);
        let mut g = GraphBuilder::for_gpu(gpu);
        let (xt, xv) = input_view(&mut g, "x", [n, h, w, c], xpre, xpost);
        let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, c], ypre, ypost);
        g.output(yt);
        mode.add(&mut g, "rs", xv, yv).unwrap();
        let v4 = g.nodes()[0].constants.iter().find(|(k, _)| *k == "V4");
        assert_eq!(v4.map(|c| c.1 == 1.0), Some(aligned), "seed {seed}: V4");
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &embed(&x, xpre, xpost, 4.0)).unwrap();
        let ct = ypre + c + ypost;
        graph.write(yt, &vec![SENTINEL; n * oh * ow * ct]).unwrap();
        graph.run().unwrap();
        let got = graph.read(yt).unwrap();
        check_untouched(got, ct, ypre, c);
        let view: Vec<f32> = (0..n * oh * ow)
            .flat_map(|p| got[p * ct + ypre..p * ct + ypre + c].to_vec())
            .collect();
        assert_close(
            &format!("{mode:?} seed {seed}"),
            &view,
            &mode.cpu(&x).data,
            1e-6,
            1e-5,
        );
    }
}

#[test]
fn softmax_matches_cpu_reference_and_is_stable() {
    let gpu = gpu();
    for seed in 500..516 {
        let mut rng = Rng::new(seed);
        let (n, h, w) = (rng.int(1, 3), rng.int(1, 9), rng.int(1, 9));
        // Seeds 512..: class pairs on vec4-aligned rows (the kernel's PAIRS4 path, asserted).
        let aligned = seed >= 512;
        let pairs = seed % 2 == 0 || aligned;
        let (c_view, classes) = if pairs { (8, 4) } else { (rng.int(1, 45), 0) };
        let pre = if aligned { 4 } else { rng.int(0, 3) };
        let ct = pre + c_view + if aligned { 4 } else { 2 };
        let scale = if seed % 3 == 0 { 1e4 } else { 5.0 };
        let data = rng.vec(n * h * w * ct, -scale, scale);
        let mut g = GraphBuilder::for_gpu(gpu);
        let xt = g.input("x", &[n, h, w, ct], DType::F32).unwrap();
        let yt = g.input("y", &[n, h, w, ct], DType::F32).unwrap();
        g.output(yt);
        let v = View::of(&g, xt).unwrap().slice(pre, c_view).unwrap();
        let p = if pairs {
            SoftmaxParams::class_pairs(v, classes)
        } else {
            SoftmaxParams::over_channels(v)
        };
        assert_eq!(p.pairs4(), aligned, "seed {seed}: PAIRS4");
        softmax::add(&mut g, "sm", xt, yt, p).unwrap();
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &data).unwrap();
        graph.write(yt, &vec![SENTINEL; data.len()]).unwrap();
        graph.run().unwrap();
        let mut want = vec![SENTINEL; data.len()];
        let mut src = data.clone();
        softmax::cpu(&mut src, &p, &mut want);
        let got = graph.read(yt).unwrap();
        assert!(
            got.iter().all(|v| v.is_finite()),
            "softmax produced NaN/Inf at scale {scale}"
        );
        assert_close(&format!("softmax seed {seed}"), got, &want, 1e-6, 1e-4);
    }
}

/// The maps' softmax fused with the planner's packing (`softmax_maps`) writes the probabilities
/// the plain softmax writes, bit for bit (and the CPU reference's within 1e-6 + 1e-4 |x|), the
/// packing reference's words of them bit for bit, and their non-finite count; on grids whose
/// column counts take each run length, strided views, NaN/Inf logits; twice with the same bits.
#[test]
fn fused_maps_softmax_matches_softmax_and_the_packing_reference() {
    let gpu = gpu();
    let cal = Calibration::new([1.5, 4.0, 4.0, 8.0], "test").unwrap();
    for (seed, n, rows, cols, pre, post, calib) in [
        (700u64, 11, 128, 128, 0, 0, Calibration::IDENTITY),
        (701, 3, 9, 10, 4, 4, Calibration::IDENTITY),
        (702, 2, 6, 7, 4, 0, Calibration::IDENTITY),
        (703, 1, 2, 2, 0, 4, Calibration::IDENTITY),
        (704, 11, 128, 128, 0, 0, cal),
        (705, 3, 9, 10, 4, 4, cal),
    ] {
        let mut rng = Rng::new(seed);
        let ct = pre + 8 + post;
        let mut data = rng.vec(n * rows * cols * ct, -9.0, 9.0);
        let shape = PackShape { n, rows, cols };
        // NaN and +-Inf logits in a few cells (a pair with Inf is NaN after the softmax).
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let cell = rng.int(0, shape.cells() - 1);
            data[cell * ct + pre + rng.int(0, 7)] = bad;
        }
        let mut g = GraphBuilder::for_gpu(gpu);
        let xt = g.input("s", &[n, rows, cols, ct], DType::F32).unwrap();
        let plain = g
            .input("m.plain", &[n, rows, cols, ct], DType::F32)
            .unwrap();
        let fused = g
            .input("m.fused", &[n, rows, cols, ct], DType::F32)
            .unwrap();
        let pm = PackedMaps::declare(&mut g, "m.packed", "m.flags", shape, calib).unwrap();
        for t in [plain, fused, pm.packed, pm.flags] {
            g.output(t);
        }
        let v = View::of(&g, xt).unwrap().slice(pre, 8).unwrap();
        let p = SoftmaxParams::class_pairs(v, 4);
        softmax::add(&mut g, "plain", xt, plain, p).unwrap();
        softmax::add_maps(&mut g, "fused", xt, fused, p, &pm).unwrap();
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        graph.write(xt, &data).unwrap();
        for t in [plain, fused] {
            graph.write(t, &vec![SENTINEL; data.len()]).unwrap();
        }
        let mut first: Option<Vec<u32>> = None;
        for _ in 0..2 {
            graph.run().unwrap();
            let bits =
                |t| -> Vec<u32> { graph.read(t).unwrap().iter().map(|v| v.to_bits()).collect() };
            let (m_plain, m_fused) = (bits(plain), bits(fused));
            assert_eq!(
                m_fused, m_plain,
                "seed {seed}: fused M differs from the softmax's"
            );
            let m: Vec<f32> = graph.read(fused).unwrap().to_vec();
            let mut want = vec![SENTINEL; data.len()];
            softmax::cpu(&mut data.clone(), &p, &mut want);
            let finite: Vec<usize> = (0..m.len()).filter(|&i| want[i].is_finite()).collect();
            let pick = |v: &[f32]| finite.iter().map(|&i| v[i]).collect::<Vec<f32>>();
            assert_close(
                &format!("fused softmax seed {seed}"),
                &pick(&m),
                &pick(&want),
                1e-6,
                1e-4,
            );
            // The packing reference on the GPU's own M (the view's eight channels per cell).
            let cells: Vec<f32> = m
                .chunks(ct)
                .flat_map(|c| c[pre..pre + 8].to_vec())
                .collect();
            let (words, flags) = map_pack::pack(&cells, shape, &calib);
            let got = bits(pm.packed);
            let apart = map_pack::first_word_apart(&got, &words, calib.pack_steps());
            assert!(
                apart.is_none(),
                "seed {seed}: packed word {apart:?}: gpu {:#x} cpu {:#x}",
                got[apart.unwrap_or(0)],
                words[apart.unwrap_or(0)]
            );
            assert_eq!(
                graph.read(pm.flags).unwrap(),
                flags.as_slice(),
                "seed {seed}: flags"
            );
            let bad: f32 = flags.iter().sum();
            assert!(bad >= 2.0, "seed {seed}: {bad} non-finite values counted");
            let all: Vec<u32> = m_fused.iter().chain(&got).copied().collect();
            if let Some(f) = &first {
                assert_eq!(f, &all, "seed {seed}: not bit-identical run to run");
            }
            first = Some(all);
        }
    }
}

#[test]
fn preprocess_matches_cpu_reference() {
    let gpu = gpu();
    for seed in 600..606 {
        let mut rng = Rng::new(seed);
        let cams = rng.int(1, 3);
        let (dw, dh) = (rng.int(4, 40), rng.int(4, 24));
        let sizes: Vec<(usize, usize)> = (0..cams)
            .map(|_| (rng.int(8, 300), rng.int(8, 200)))
            .collect();
        let total: usize = sizes.iter().map(|(w, h)| w * h).sum();
        let mut g = GraphBuilder::for_gpu(gpu);
        let img = g.input("images", &[total], DType::U32).unwrap();
        let yt = g.transient("y", &[cams, dh, dw, 3]).unwrap();
        g.output(yt);
        let yv = View::of(&g, yt).unwrap();
        let mut off = 0;
        let mut params = Vec::new();
        let mut rgbs = Vec::new();
        for (cam, &(sw, sh)) in sizes.iter().enumerate() {
            let rgb: Vec<u8> = (0..sw * sh * 3).map(|_| rng.int(0, 255) as u8).collect();
            let cx = rng.range(0.0, sw as f32 * 0.3);
            let cy = rng.range(0.0, sh as f32 * 0.3);
            let crop = Crop {
                x: cx,
                y: cy,
                w: sw as f32 - cx - rng.range(0.0, 3.0),
                h: sh as f32 - cy,
            };
            let p = PreprocessParams::new(sw, sh, off, cam, crop, yv);
            preprocess::add(&mut g, &format!("pre{cam}"), img, p, yv).unwrap();
            off += sw * sh;
            params.push(p);
            rgbs.push(rgb);
        }
        let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
        let mut words = Vec::new();
        for rgb in &rgbs {
            words.extend(preprocess::pack_rgb8(rgb));
        }
        graph
            .write_bytes(img, 0, bytemuck::cast_slice(&words))
            .unwrap();
        graph.run().unwrap();
        let got = graph.read(yt).unwrap();
        let per = dh * dw * 3;
        for (cam, (rgb, p)) in rgbs.iter().zip(&params).enumerate() {
            let want = preprocess::cpu(rgb, p);
            assert_close(
                &format!("preprocess seed {seed} cam {cam}"),
                &got[cam * per..(cam + 1) * per],
                &want.data,
                1e-4,
                1e-4,
            );
        }
    }
}

/// `aligned`: views whose stride and offset are multiples of 4 (the kernel's V4 path, asserted);
/// the channels outside the input view hold NaN either way.
fn run_warp(x: &HostTensor, m: [f32; 6], aligned: bool) -> Vec<f32> {
    let gpu = gpu();
    let (xpre, ypost) = if aligned { (4, 4) } else { (1, 2) };
    let mut g = GraphBuilder::for_gpu(gpu);
    let (xt, xv) = input_view(&mut g, "x", [x.n, x.h, x.w, x.c], xpre, 0);
    let (yt, yv) = input_view(&mut g, "y", [x.n, x.h, x.w, x.c], 0, ypost);
    g.output(yt);
    warp::add(&mut g, "warp", xv, yv, m).unwrap();
    let v4 = g.nodes()[0]
        .constants
        .iter()
        .any(|(k, v)| *k == "V4" && *v == 1.0);
    assert_eq!(v4, aligned, "V4 path");
    let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
    graph.write(xt, &embed(x, xpre, 0, f32::NAN)).unwrap();
    let ct = x.c + ypost;
    graph
        .write(yt, &vec![SENTINEL; x.n * x.h * x.w * ct])
        .unwrap();
    graph.run().unwrap();
    let got = graph.read(yt).unwrap();
    check_untouched(got, ct, 0, x.c);
    (0..x.n * x.h * x.w)
        .flat_map(|p| got[p * ct..p * ct + x.c].to_vec())
        .collect()
}

#[test]
fn bev_warp_matches_cpu_reference() {
    for seed in 700..712 {
        let mut rng = Rng::new(seed);
        // Seeds 708..: 4-aligned views and channel counts (the vec4 path).
        let aligned = seed >= 708;
        let (h, w, c) = (rng.int(4, 24), rng.int(4, 24), rng.int(1, 6));
        let c = if aligned { c.div_ceil(4) * 4 } else { c };
        let grid = ivmp::geometry::BevGrid {
            x_max: h as f32 * 0.25,
            y_max: w as f32 * 0.25,
            cell: 0.5,
            rows: h,
            cols: w,
        };
        let motion = ivmp::geometry::Se2 {
            x: rng.range(-2.0, 2.0),
            y: rng.range(-2.0, 2.0),
            yaw: rng.range(-0.4, 0.4),
        };
        let m = ivmp::geometry::warp_matrix(&grid, &motion);
        let nb = rng.int(1, 2);
        let x = rand_host(&mut rng, nb, h, w, c);
        let got = run_warp(&x, m, aligned);
        assert!(
            got.iter().all(|v| v.is_finite()),
            "NaN outside the view leaked into the warp"
        );
        assert_close(
            &format!("warp seed {seed}"),
            &got,
            &warp::cpu(&x, m).data,
            1e-4,
            1e-4,
        );
    }
}

#[test]
fn bev_warp_identity_and_one_cell_shift() {
    let mut rng = Rng::new(9);
    let (h, w) = (12, 10);
    let x = rand_host(&mut rng, 1, h, w, 3);
    let grid = ivmp::geometry::BevGrid {
        x_max: 6.0,
        y_max: 5.0,
        cell: 1.0,
        rows: h,
        cols: w,
    };
    let id = run_warp(
        &x,
        ivmp::geometry::warp_matrix(&grid, &ivmp::geometry::Se2::IDENTITY),
        false,
    );
    assert_eq!(id, x.data, "warp by the identity must be the identity");
    // The previous frame's ego was 1 m behind: a point at row r in the previous map is at row
    // r + 1 (further back) now; prev_from_cur translates current points forward by +1 m.
    let shifted = run_warp(
        &x,
        ivmp::geometry::warp_matrix(
            &grid,
            &ivmp::geometry::Se2 {
                x: 1.0,
                y: 0.0,
                yaw: 0.0,
            },
        ),
        false,
    );
    for r in 0..h {
        for q in 0..w {
            for c in 0..3 {
                let got = shifted[(r * w + q) * 3 + c];
                let want = if r == 0 { 0.0 } else { x.at(0, r - 1, q, c) };
                assert!(
                    (got - want).abs() < 1e-6,
                    "shift at ({r},{q},{c}): {got} vs {want}"
                );
            }
        }
    }
}

/// The vec4 paths (`XV4`/`YV4`) run the scalar paths' operations in the same order: the same
/// conv on the same data through a 4-aligned view and through an offset-1 view gives the same
/// bits (dense 3x3 and the register-tile GEMM).
#[test]
fn vec4_and_scalar_paths_give_identical_bits() {
    let gpu = gpu();
    let mut rng = Rng::new(900);
    for (k, cin, cout) in [(3, 16, 8), (3, 24, 16), (1, 40, 16)] {
        let conv = Conv2d::new(cin, cout, k).act(Act::Relu);
        let (n, h, w) = (1, 9, 21);
        let x = rand_host(&mut rng, n, h, w, cin);
        let wts = rng.vec(conv.weight_shape().iter().product(), -0.5, 0.5);
        let bias = rng.vec(cout, -0.5, 0.5);
        let (oh, ow) = conv.out_hw(h, w).unwrap();
        let mut outs = Vec::new();
        for pre in [4, 1] {
            let mut g = GraphBuilder::for_gpu(gpu);
            let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], pre, 0);
            let (yt, yv) = input_view(&mut g, "y", [n, oh, ow, cout], pre, 0);
            g.output(yt);
            conv.add(&mut g, "conv", xv, &wts, &bias, yv, None).unwrap();
            let c = &g.nodes()[0].constants;
            let on = |name: &str| c.iter().any(|(k, v)| *k == name && *v == 1.0);
            assert_eq!(
                (on("XV4"), on("YV4")),
                (pre == 4, pre == 4),
                "k{k} pre {pre}"
            );
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &embed(&x, pre, 0, 9.0)).unwrap();
            graph.run().unwrap();
            let got = graph.read(yt).unwrap();
            let ct = pre + cout;
            let view: Vec<u32> = (0..n * oh * ow)
                .flat_map(|p| got[p * ct + pre..p * ct + pre + cout].to_vec())
                .map(f32::to_bits)
                .collect();
            outs.push(view);
        }
        assert!(
            outs[0] == outs[1],
            "k{k} {cin}->{cout}: vec4 and scalar paths differ"
        );
    }
}

/// The register GEMM writing its output's frame-norm block partials (`gemm::add_with_partials`,
/// `norm::Partials::Producer`) against the GEMM followed by the norm's own partial node over the
/// same 16-row blocks: the same bits (output, statistics, normalised result, with and without a
/// residual, one or two groups, channel offsets on the input); and against the CPU reference
/// (the GEMM's, then `norm::cpu_blocks` with 16-row blocks). No `.bn.partial` node remains.
/// A GEMM with an activation or a residual is refused, naming the node.
#[test]
fn gemm_writing_the_frame_norm_partials_equals_gemm_then_norm() {
    let gpu = gpu();
    if !gpu.is_software() {
        return; // The register GEMM is the CPU adapters' kernel.
    }
    let variant = |cout: usize| GemmVariant::for_adapter(cout, true);
    for seed in 740..748 {
        let mut rng = Rng::new(seed);
        let groups = rng.int(1, 2);
        // Rows per group a multiple of 16: images of 4 x 4k pixels.
        let (n, h, w) = (groups * rng.int(1, 3), 4 * rng.int(1, 3), 4 * rng.int(1, 6));
        let (cin, cout) = (4 * rng.int(1, 12), 4 * rng.int(1, 20));
        let conv = Conv2d::new(cin, cout, 1);
        let act = if seed == 740 {
            Act::Silu
        } else {
            random_act(&mut rng)
        };
        let with_res = seed % 2 == 1;
        let x = rand_host(&mut rng, n, h, w, cin);
        let wc = rng.vec(cout * cin, -0.5, 0.5);
        // Biases far from zero: the statistics must see them.
        let bc = rng.vec(cout, -3.0, 3.0);
        let (gamma, beta) = (rng.vec(cout, -2.0, 2.0), rng.vec(cout, -1.0, 1.0));
        let r = rand_host(&mut rng, n, h, w, cout);
        let what = format!(
            "seed {seed} {n}x{h}x{w}x{cin} -> {cout} in {groups} groups, norm {act:?}, residual {with_res}"
        );
        let mut outs = Vec::new();
        for fused in [false, true] {
            let mut g = GraphBuilder::for_gpu(gpu);
            let (xt, xv) = input_view(&mut g, "x", [n, h, w, cin], 4, 8);
            let (yt, yv) = input_view(&mut g, "y", [n, h, w, cout], 0, 0);
            let (zt, zv) = input_view(&mut g, "z", [n, h, w, cout], 0, 0);
            let (rt, rv) = input_view(&mut g, "r", [n, h, w, cout], 0, 0);
            g.output(yt);
            g.output(zt);
            let res = with_res.then_some(rv);
            let partials = if fused {
                assert!(
                    gemm::writes_partials(&conv, yv, groups, variant(cout)),
                    "{what}"
                );
                let pp = norm::producer_partials(&mut g, "bn", yv, groups, 16).unwrap();
                gemm::add_with_partials(&conv, &mut g, "gemm", xv, &wc, &bc, yv, variant(cout), pp)
                    .unwrap();
                norm::Partials::Producer(pp)
            } else {
                gemm::add(&conv, &mut g, "gemm", xv, &wc, &bc, yv, None, variant(cout)).unwrap();
                norm::Partials::Node { block: 16 }
            };
            norm::add_with(
                &mut g, "bn", yv, groups, &gamma, &beta, act, zv, res, partials,
            )
            .unwrap();
            let partial_nodes = g
                .nodes()
                .iter()
                .filter(|nd| nd.kernel == ivmp::gpu::Kernel::NormPartial)
                .count();
            assert_eq!(partial_nodes, usize::from(!fused), "{what}");
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &embed(&x, 4, 8, 3.0)).unwrap();
            graph.write(rt, &r.data).unwrap();
            graph.run().unwrap();
            outs.push((
                graph.read(yt).unwrap().to_vec(),
                graph.read(zt).unwrap().to_vec(),
            ));
        }
        assert_same_bits(
            &format!("{what}: the GEMM's outputs differ"),
            &outs[0].0,
            &outs[1].0,
        );
        assert_same_bits(
            &format!("{what}: the normalised outputs differ with the partials from the GEMM"),
            &outs[0].1,
            &outs[1].1,
        );
        let y = conv.cpu(&x, &wc, &bc, None);
        assert_close(&what, &outs[1].0, &y.data, 1e-5, 1e-5);
        let want = norm::cpu_blocks(
            &y.data,
            cout,
            groups,
            &gamma,
            &beta,
            act,
            with_res.then_some(&r.data[..]),
            16,
        );
        assert_close(&what, &outs[1].1, &want, 1e-4, 1e-4);
    }
    // An activation before the norm, or a residual, cannot take the partials.
    for (act, res) in [(Act::Silu, false), (Act::None, true)] {
        let mut g = GraphBuilder::for_gpu(gpu);
        let (_, xv) = input_view(&mut g, "x", [6, 4, 8, 8], 0, 0);
        let (_, yv) = input_view(&mut g, "y", [6, 4, 8, 8], 0, 0);
        let conv = Conv2d::new(8, 8, 1).act(act);
        let pp = norm::producer_partials(&mut g, "bn", yv, 1, 16).unwrap();
        let e = if res {
            gemm::add_gated(
                &conv,
                &mut g,
                "blocks.9.project",
                xv,
                &[0.1; 64],
                &[0.0; 8],
                yv,
                Some(xv),
                variant(8),
                Box::new(|_, _| Ok(())),
                Some(pp),
            )
        } else {
            gemm::add_with_partials(
                &conv,
                &mut g,
                "blocks.9.project",
                xv,
                &[0.1; 64],
                &[0.0; 8],
                yv,
                variant(8),
                pp,
            )
        }
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("blocks.9.project") && e.contains("partials"),
            "{e}"
        );
    }
}

#[test]
fn depthwise_conv_normalising_its_input_on_load_equals_norm_then_conv() {
    let gpu = gpu();
    if !gpu.is_software() {
        return; // The fused path is the CPU adapters' depthwise sliding window.
    }
    for seed in 720..728 {
        let mut rng = Rng::new(seed);
        let groups = rng.int(1, 2);
        let (n, h, w, c) = (
            groups * rng.int(1, 3),
            rng.int(3, 13),
            rng.int(9, 30),
            4 * rng.int(1, 12),
        );
        let k = [3, 5][rng.int(0, 1)];
        let dw = Conv2d::new(c, c, k)
            .stride(rng.int(1, 2))
            .groups(c)
            .act(random_act(&mut rng));
        let act = if seed == 720 {
            Act::Silu
        } else {
            random_act(&mut rng)
        };
        let xp = [(0, 0), (4, 8)][rng.int(0, 1)];
        let mut x = rand_host(&mut rng, n, h, w, c);
        for (i, v) in x.data.iter_mut().enumerate() {
            *v = *v * (0.2 + (i % c) as f32 * 0.13 % 2.0) + ((i % c) as f32 * 0.7 % 3.0) - 1.0;
        }
        let (gamma, beta) = (rng.vec(c, -2.0, 2.0), rng.vec(c, -1.0, 1.0));
        let wt = rng.vec(c * k * k, -0.5, 0.5);
        let b = rng.vec(c, -0.2, 0.2);
        let (oh, ow) = dw.out_hw(h, w).unwrap();
        let what = format!("seed {seed} {n}x{h}x{w}x{c} in {groups} groups, {dw:?}, norm {act:?}");
        let mut outs = Vec::new();
        for fused in [false, true] {
            let mut g = GraphBuilder::for_gpu(gpu);
            let (xt, xv) = input_view(&mut g, "x", [n, h, w, c], xp.0, xp.1);
            let yt = g.transient("y", &[n, oh, ow, c]).unwrap();
            g.output(yt);
            let yv = View::of(&g, yt).unwrap();
            if fused {
                assert!(dw.takes_prenormed(xv, true), "{what}");
                let st = norm::add_stats(&mut g, "bn", xv, groups, &gamma, &beta, act).unwrap();
                dw.add_prenormed(&mut g, "dw", xv, st, &wt, &b, yv).unwrap();
                assert!(
                    g.nodes()
                        .iter()
                        .all(|nd| nd.kernel != ivmp::gpu::Kernel::NormApply),
                    "{what}: a normalised tensor is still written"
                );
            } else {
                let nt = g.transient("xn", &[n, h, w, c]).unwrap();
                let nv = View::of(&g, nt).unwrap();
                norm::add(&mut g, "bn", xv, groups, &gamma, &beta, act, nv, None).unwrap();
                dw.add(&mut g, "dw", nv, &wt, &b, yv, None).unwrap();
            }
            let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
            graph.write(xt, &embed(&x, xp.0, xp.1, 3.0)).unwrap();
            graph.run().unwrap();
            outs.push(graph.read(yt).unwrap().to_vec());
        }
        assert_same_bits(
            &format!("{what}: fused and unfused differ"),
            &outs[0],
            &outs[1],
        );
        let xn = HostTensor::from_vec(
            n,
            h,
            w,
            c,
            norm::cpu(&x.data, c, groups, &gamma, &beta, act, None),
        );
        let want = dw.cpu(&xn, &wt, &b, None);
        assert_close(&what, &outs[1], &want.data, 1e-4, 1e-4);
    }
    // A view that is not whole vec4s is refused, naming the node.
    let mut g = GraphBuilder::for_gpu(gpu);
    let (_, xv) = input_view(&mut g, "x", [6, 8, 16, 8], 1, 3);
    let yt = g.transient("y", &[6, 8, 16, 8]).unwrap();
    let yv = View::of(&g, yt).unwrap();
    let dw = Conv2d::new(8, 8, 3).groups(8);
    let st = norm::add_stats(&mut g, "bn", xv, 1, &[1.0; 8], &[0.0; 8], Act::None).unwrap();
    let e = dw
        .add_prenormed(&mut g, "blocks.9.dw", xv, st, &[0.1; 72], &[0.0; 8], yv)
        .unwrap_err()
        .to_string();
    assert!(e.contains("blocks.9.dw") && e.contains("vec4"), "{e}");
}
