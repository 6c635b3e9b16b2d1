//! The frame graph: multi-node composition vs composed CPU references, liveness aliasing,
//! determinism, params layouts vs naga, and build-time errors that name node and tensor.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{assert_close, gpu};
use ivmp::gpu::graph::{Interval, Placement, Pool, find_live_overlap, plan_placements};
use ivmp::gpu::params::check_layout;
use ivmp::gpu::{BuildOptions, DType, Family, Gpu, GpuOptions, GraphBuilder, Kernel, NodeDesc};
use ivmp::ops::conv2d::Conv2d;
use ivmp::ops::resample::Resample;
use ivmp::ops::{Act, HostTensor, View};
use ivmp::util::Rng;

/// x -> conv a (SiLU) -> down2x -> conv b -> up2x, concat [up, conv a] by channel offsets ->
/// conv c (3x3, dilation 2, residual = conv a output) -> out.
fn build_chain(rng: &mut Rng) -> Chain {
    build_chain_on(gpu(), rng)
}

/// The built chain: graph, input and output tensors, the host input and the CPU reference output.
type Chain = (
    ivmp::gpu::Graph,
    ivmp::gpu::TensorId,
    ivmp::gpu::TensorId,
    HostTensor,
    HostTensor,
);

/// [`build_chain`] on a given device.
fn build_chain_on(gpu: &Gpu, rng: &mut Rng) -> Chain {
    let (n, h, w, c0, c1, c2) = (2, 12, 16, 5, 8, 6);
    let ca = Conv2d::new(c0, c1, 3).act(Act::Silu);
    let cb = Conv2d::new(c1, c2, 1).act(Act::Relu);
    let cc = Conv2d::new(c2 + c1, c1, 3).dilation(2);
    let wa = rng.vec(c1 * c0 * 9, -0.4, 0.4);
    let ba = rng.vec(c1, -0.1, 0.1);
    let wb = rng.vec(c2 * c1, -0.4, 0.4);
    let bb = rng.vec(c2, -0.1, 0.1);
    let wc = rng.vec(c1 * (c2 + c1) * 9, -0.3, 0.3);
    let bc = rng.vec(c1, -0.1, 0.1);
    let x = HostTensor::from_vec(n, h, w, c0, rng.vec(n * h * w * c0, -1.0, 1.0));

    let mut g = GraphBuilder::for_gpu(gpu);
    let xt = g.input("x", &[n, h, w, c0], DType::F32).unwrap();
    let cat = g.transient("cat", &[n, h, w, c2 + c1]).unwrap();
    let d = g.transient("down", &[n, h / 2, w / 2, c1]).unwrap();
    let bt = g.transient("b", &[n, h / 2, w / 2, c2]).unwrap();
    let out = g.transient("out", &[n, h, w, c1]).unwrap();
    g.output(out);
    let xv = View::of(&g, xt).unwrap();
    let catv = View::of(&g, cat).unwrap();
    let a_in_cat = catv.slice(c2, c1).unwrap();
    ca.add(&mut g, "a", xv, &wa, &ba, a_in_cat, None).unwrap();
    let (dv, bv, outv) = (
        View::of(&g, d).unwrap(),
        View::of(&g, bt).unwrap(),
        View::of(&g, out).unwrap(),
    );
    Resample::Down2x.add(&mut g, "down", a_in_cat, dv).unwrap();
    cb.add(&mut g, "b", dv, &wb, &bb, bv, None).unwrap();
    Resample::Up2x
        .add(&mut g, "up", bv, catv.slice(0, c2).unwrap())
        .unwrap();
    cc.add(&mut g, "c", catv, &wc, &bc, outv, Some(a_in_cat))
        .unwrap();
    let graph = g.build(gpu, BuildOptions { profile: true }).unwrap();
    graph.write(xt, &x.data).unwrap();

    let a = ca.cpu(&x, &wa, &ba, None);
    let dd = Resample::Down2x.cpu(&a);
    let b = cb.cpu(&dd, &wb, &bb, None);
    let up = Resample::Up2x.cpu(&b);
    let mut cat_h = HostTensor::zeros(n, h, w, c2 + c1);
    for p in 0..n * h * w {
        cat_h.data[p * (c2 + c1)..p * (c2 + c1) + c2]
            .copy_from_slice(&up.data[p * c2..(p + 1) * c2]);
        cat_h.data[p * (c2 + c1) + c2..(p + 1) * (c2 + c1)]
            .copy_from_slice(&a.data[p * c1..(p + 1) * c1]);
    }
    let want = cc.cpu(&cat_h, &wc, &bc, Some(&a));
    (graph, xt, out, x, want)
}

#[test]
fn multi_node_graph_matches_composed_references() {
    let mut rng = Rng::new(1);
    let (mut graph, _, out, _, want) = build_chain(&mut rng);
    graph.run().unwrap();
    assert_close("chain", graph.read(out).unwrap(), &want.data, 1e-4, 1e-4);
    // Profiling: one timing per node when the adapter has timestamps.
    if gpu().has_timestamps() {
        let names: Vec<&str> = graph.timings().iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, vec!["a", "down", "b", "up", "c"]);
        assert!(
            graph
                .timings()
                .iter()
                .all(|t| t.ms >= 0.0 && t.ms.is_finite())
        );
    }
}

#[test]
fn same_graph_twice_is_bit_identical() {
    let mut rng = Rng::new(2);
    let (mut graph, _, out, _, _) = build_chain(&mut rng);
    graph.run().unwrap();
    let first = graph.read(out).unwrap().to_vec();
    for _ in 0..3 {
        graph.run().unwrap();
        let again = graph.read(out).unwrap();
        assert!(
            first
                .iter()
                .zip(again)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "run-to-run difference"
        );
    }
    // A second graph built from the same inputs and weights gives the same bits too.
    let mut rng = Rng::new(2);
    let (mut g2, _, out2, _, _) = build_chain(&mut rng);
    g2.run().unwrap();
    assert!(
        first
            .iter()
            .zip(g2.read(out2).unwrap())
            .all(|(a, b)| a.to_bits() == b.to_bits())
    );
}

#[test]
fn aliasing_never_overlaps_live_tensors() {
    // A long chain with skip connections: each node reads its predecessor and one older tensor,
    // so intervals overlap in many patterns. Results must match the CPU, and the placement must
    // pass the structural check.
    let gpu = gpu();
    let mut rng = Rng::new(3);
    let (n, h, w, c) = (1, 8, 8, 4);
    let mut g = GraphBuilder::for_gpu(gpu);
    let xt = g.input("x", &[n, h, w, c], DType::F32).unwrap();
    let x = HostTensor::from_vec(n, h, w, c, rng.vec(n * h * w * c, -1.0, 1.0));
    let mut host = vec![x.clone()];
    let mut ts = vec![xt];
    let conv = Conv2d::new(2 * c, c, 3).act(Act::Relu);
    for i in 0..16 {
        let skip = rng.int(0, ts.len() - 1);
        let cat = g.transient(&format!("cat{i}"), &[n, h, w, 2 * c]).unwrap();
        let catv = View::of(&g, cat).unwrap();
        let prev = *ts.last().unwrap();
        // Copy both inputs into the concat with identity 1x1 convs (reads prev and skip).
        let mut eye = vec![0f32; c * c];
        for k in 0..c {
            eye[k * c + k] = 1.0;
        }
        let id = Conv2d::new(c, c, 1);
        let (pv, sv) = (View::of(&g, prev).unwrap(), View::of(&g, ts[skip]).unwrap());
        id.add(
            &mut g,
            &format!("cp{i}a"),
            pv,
            &eye,
            &vec![0.0; c],
            catv.slice(0, c).unwrap(),
            None,
        )
        .unwrap();
        id.add(
            &mut g,
            &format!("cp{i}b"),
            sv,
            &eye,
            &vec![0.0; c],
            catv.slice(c, c).unwrap(),
            None,
        )
        .unwrap();
        let wt = rng.vec(c * 2 * c * 9, -0.3, 0.3);
        let b = rng.vec(c, -0.1, 0.1);
        let y = g.transient(&format!("y{i}"), &[n, h, w, c]).unwrap();
        let yv = View::of(&g, y).unwrap();
        conv.add(&mut g, &format!("conv{i}"), catv, &wt, &b, yv, None)
            .unwrap();
        let mut cat_h = HostTensor::zeros(n, h, w, 2 * c);
        let (p_h, s_h) = (host.last().unwrap().clone(), host[skip].clone());
        for p in 0..n * h * w {
            cat_h.data[p * 2 * c..p * 2 * c + c].copy_from_slice(&p_h.data[p * c..(p + 1) * c]);
            cat_h.data[p * 2 * c + c..(p + 1) * 2 * c]
                .copy_from_slice(&s_h.data[p * c..(p + 1) * c]);
        }
        host.push(conv.cpu(&cat_h, &wt, &b, None));
        ts.push(y);
    }
    let last = *ts.last().unwrap();
    g.output(last);
    let mut graph = g.build(gpu, BuildOptions::default()).unwrap();
    graph.write(xt, &x.data).unwrap();
    graph.run().unwrap();
    assert_close(
        "aliased chain",
        graph.read(last).unwrap(),
        &host.last().unwrap().data,
        1e-4,
        1e-4,
    );
    assert_eq!(graph.live_overlap(), None);
    // Aliasing must actually happen (the arena is smaller than the sum of transients).
    let transient_bytes: u64 = graph.tensors().iter().map(|t| t.bytes()).sum();
    assert!(
        graph.memory_bytes().0 < transient_bytes / 2,
        "no reuse: {:?} vs {transient_bytes}",
        graph.memory_bytes()
    );
}

#[test]
fn placement_planner_respects_liveness_on_random_intervals() {
    for seed in 0..200 {
        let mut rng = Rng::new(seed);
        let k = rng.int(1, 40);
        let sizes: Vec<u64> = (0..k).map(|_| rng.int(1, 5000) as u64).collect();
        let ivs: Vec<Interval> = (0..k)
            .map(|_| {
                let a = rng.int(0, 30);
                Interval {
                    first: a,
                    last: a + rng.int(0, 10),
                }
            })
            .collect();
        let cap = 1 << 16;
        let spots = plan_placements(&sizes, &ivs, 256, cap).unwrap();
        let pl: Vec<Placement> = spots
            .iter()
            .zip(&sizes)
            .map(|(&(b, o), &s)| Placement {
                pool: Pool::Arena,
                buffer: b,
                offset: o,
                size: s,
            })
            .collect();
        assert!(
            pl.iter()
                .all(|p| p.offset % 256 == 0 && p.offset + p.size <= cap)
        );
        let opt: Vec<Option<Interval>> = ivs.iter().copied().map(Some).collect();
        assert_eq!(find_live_overlap(&pl, &opt), None, "seed {seed}");
    }
}

#[test]
fn overlap_check_catches_a_bad_placement() {
    let pl = vec![
        Placement {
            pool: Pool::Arena,
            buffer: 0,
            offset: 0,
            size: 512,
        },
        Placement {
            pool: Pool::Arena,
            buffer: 0,
            offset: 256,
            size: 512,
        },
    ];
    let live = vec![
        Some(Interval { first: 0, last: 3 }),
        Some(Interval { first: 2, last: 5 }),
    ];
    assert_eq!(find_live_overlap(&pl, &live), Some((0, 1)));
    let dead = vec![
        Some(Interval { first: 0, last: 1 }),
        Some(Interval { first: 2, last: 5 }),
    ];
    assert_eq!(find_live_overlap(&pl, &dead), None);
}

#[test]
fn params_structs_match_naga_layouts() {
    use ivmp::ops::{conv2d::ConvParams, preprocess::PreprocessParams, resample::ResampleParams};
    use ivmp::ops::{
        roofline::RooflineParams, se::SeParams, softmax::SoftmaxParams, warp::WarpParams,
    };
    check_layout::<ConvParams>(Family::Conv2d).unwrap();
    check_layout::<ConvParams>(Family::Gemm).unwrap();
    check_layout::<SeParams>(Family::Se).unwrap();
    check_layout::<ivmp::ops::norm::NormParams>(Family::Norm).unwrap();
    check_layout::<ResampleParams>(Family::Resample).unwrap();
    check_layout::<SoftmaxParams>(Family::Softmax).unwrap();
    check_layout::<PreprocessParams>(Family::Preprocess).unwrap();
    check_layout::<WarpParams>(Family::Warp).unwrap();
    check_layout::<RooflineParams>(Family::Roofline).unwrap();
    check_layout::<ivmp::ops::splat::SplatParams>(Family::Splat).unwrap();
    check_layout::<ivmp::ops::splat::SplatParams>(Family::SplatAtomic).unwrap();
    for k in Kernel::ALL {
        assert!(
            k.family()
                .source()
                .contains(&format!("struct {}", k.params_struct())),
            "{k:?}"
        );
        ivmp::gpu::params::check_bindings(*k).unwrap();
    }
}

#[test]
fn binding_check_catches_a_wrong_table() {
    use ivmp::gpu::params::check_binding_row;
    let src = Family::Resample.source();
    let row = |params: &str, names: &[&str]| {
        check_binding_row(src, "resample", "upsample2x", params, names, &[])
    };
    assert!(row("ResampleParams", &["rs_x", "rs_y"]).is_ok());
    // Swapped storage bindings, one too few, a wrong params struct: each refused.
    assert!(row("ResampleParams", &["rs_y", "rs_x"]).is_err());
    assert!(row("ResampleParams", &["rs_x"]).is_err());
    assert!(row("SoftmaxParams", &["rs_x", "rs_y"]).is_err());
    // Texture slots: the conv weights must be a read-only rgba32float storage texture.
    let conv = Family::Conv2d.source();
    let names = ["x", "wt", "bias", "y", "res"];
    let tex = |src: &str, slots: &[usize]| {
        check_binding_row(src, "conv2d", "conv2d", "ConvParams", &names, slots)
    };
    assert!(tex(conv, &[1]).is_ok());
    assert!(tex(conv, &[]).is_err(), "wt checked as a storage buffer");
    assert!(tex(conv, &[0]).is_err(), "x checked as a texture");
    let decl = "var wt: texture_storage_2d<rgba32float, read>;";
    let load = "textureLoad(wt, vec2<u32>(i & 1023u, i >> 10u))";
    assert!(conv.contains(decl) && conv.contains(load));
    let sampled = conv
        .replace(decl, "var wt: texture_2d<f32>;")
        .replace(load, "textureLoad(wt, vec2<u32>(i & 1023u, i >> 10u), 0)");
    let read_write = conv.replace(decl, "var wt: texture_storage_2d<rgba32float, read_write>;");
    for other in [sampled, read_write] {
        let e = tex(&other, &[1]).unwrap_err();
        assert!(
            e.contains("is not a texture_storage_2d<rgba32float, read>"),
            "{e}"
        );
    }
    // A workgroup size other than the shader's, or a literal where it has an override.
    use ivmp::gpu::kernels::Wg;
    use ivmp::gpu::params::check_workgroup_row;
    let wg = |entry: &str, fam: Family, wg: Wg| check_workgroup_row(fam.source(), "t", entry, wg);
    assert!(wg("upsample2x", Family::Resample, Wg::Fixed([8, 8, 1])).is_ok());
    assert!(wg("upsample2x", Family::Resample, Wg::Fixed([64, 1, 1])).is_err());
    assert!(wg("conv2d", Family::Conv2d, Wg::Override("WG")).is_ok());
    assert!(wg("conv2d", Family::Conv2d, Wg::Override("TW")).is_err());
    assert!(wg("conv2d", Family::Conv2d, Wg::Fixed([64, 1, 1])).is_err());
}

mod wrong {
    // Same name as the WGSL struct, fields swapped: the check must refuse it.
    ivmp::gpu_params! {
        pub struct WarpParams {
            pub h: u32, pub n: u32, pub w: u32, pub c: u32, pub in_cs: u32, pub in_co: u32,
            pub out_cs: u32, pub out_co: u32, pub m00: f32, pub m01: f32, pub m02: f32,
            pub pad0: f32, pub m10: f32, pub m11: f32, pub m12: f32, pub pad1: f32,
        }
    }
    // Right names, one field short (size differs).
    ivmp::gpu_params! {
        pub struct RooflineParams { pub n: u32, pub iters: u32, pub seed: f32 }
    }
}

#[test]
fn params_layout_check_catches_mismatches() {
    assert!(check_layout::<wrong::WarpParams>(Family::Warp).is_err());
    assert!(check_layout::<wrong::RooflineParams>(Family::Roofline).is_err());
}

#[test]
fn build_errors_name_node_and_tensor() {
    let gpu = gpu();
    let mut g = GraphBuilder::for_gpu(gpu);
    let x = g.input("cam_features", &[1, 4, 4, 3], DType::F32).unwrap();
    let y = g.transient("out", &[1, 4, 4, 8]).unwrap();
    let xv = View::of(&g, x).unwrap();
    let yv = View::of(&g, y).unwrap();
    // Wrong weight size: names the weight tensor and both shapes.
    let e = Conv2d::new(3, 8, 3)
        .add(&mut g, "stem", xv, &[0.0; 10], &[0.0; 8], yv, None)
        .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("stem.weight") && msg.contains("[8, 3, 3, 3]"),
        "{msg}"
    );
    // Input channels disagree with the layer: names the node.
    let e = Conv2d::new(4, 8, 1)
        .add(&mut g, "mix", xv, &[0.0; 32], &[0.0; 8], yv, None)
        .unwrap_err();
    assert!(
        e.to_string().contains("\"mix\"") && e.to_string().contains("3 channels"),
        "{e}"
    );
    // Wrong binding count.
    let p = ivmp::ops::softmax::SoftmaxParams::default();
    let e = g
        .node(NodeDesc::new(
            "bad",
            Kernel::Softmax,
            &p,
            vec![x],
            [1, 1, 1],
        ))
        .unwrap_err();
    assert!(
        e.to_string().contains("\"bad\"") && e.to_string().contains("2 storage bindings"),
        "{e}"
    );
    // Duplicate tensor names and empty shapes are refused.
    assert!(g.input("cam_features", &[1], DType::F32).is_err());
    assert!(g.transient("empty", &[0, 3]).is_err());
    // Writing a transient or the wrong length is an error naming the tensor.
    let mut g = GraphBuilder::for_gpu(gpu);
    let x = g.input("x", &[1, 2, 2, 1], DType::F32).unwrap();
    let y = g.transient("y", &[1, 2, 2, 1]).unwrap();
    g.output(y);
    let (xv, yv) = (View::of(&g, x).unwrap(), View::of(&g, y).unwrap());
    Resample::Up2x.add(&mut g, "u", xv, yv).unwrap_err();
    let y2 = g.transient("y2", &[1, 4, 4, 1]).unwrap();
    g.output(y2);
    let y2v = View::of(&g, y2).unwrap();
    Resample::Up2x.add(&mut g, "u", xv, y2v).unwrap();
    let e = g
        .build(gpu, BuildOptions::default())
        .err()
        .expect("unused transient y must be refused");
    assert!(e.to_string().contains("\"y\""), "{e}");
}

#[test]
fn pipelines_are_cached_by_kernel_and_constants() {
    // A device of its own: the shared one's cache grows with the tests running beside this.
    let _ = gpu(); // the adapter's environment, as every test sets it
    let own = Gpu::new(&GpuOptions::default()).unwrap();
    let mut rng = Rng::new(4);
    let _ = build_chain_on(&own, &mut rng);
    let before = own.pipeline_count();
    let mut rng = Rng::new(5);
    let _ = build_chain_on(&own, &mut rng);
    assert_eq!(
        own.pipeline_count(),
        before,
        "rebuilding the same graph compiled new pipelines"
    );
}
