//! The adapter's roofline: an FMA-throughput kernel (GFLOP/s) and a copy kernel (GB/s), each a
//! one-node graph over a flat `[n * 4]` f32 buffer.

use crate::error::Result;
use crate::gpu::{BuildOptions, Gpu, Graph, GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;

gpu_params! {
    /// Mirrors `RooflineParams` in roofline.wgsl.
    pub struct RooflineParams {
        /// Invocations (`fma`) or vec4 elements copied (`copy`).
        pub n: u32,
        /// Iterations of the eight FMA chains (`fma`; 0 for `copy`).
        pub iters: u32,
        /// Start value of the FMA chains (offset per invocation by 1e-7 * index).
        pub seed: f32,
        /// Padding, 0.
        pub pad0: u32,
    }
}

/// A built FMA graph and the FLOPs one run performs.
pub fn fma_graph(gpu: &Gpu, invocations: usize, iters: usize) -> Result<(Graph, f64)> {
    let mut g = GraphBuilder::for_gpu(gpu);
    let out = g.transient("fma.out", &[invocations * 4])?;
    g.output(out);
    let p = RooflineParams {
        n: invocations as u32,
        iters: iters as u32,
        seed: 0.5,
        pad0: 0,
    };
    g.node(NodeDesc::new(
        "fma",
        Kernel::Fma,
        &p,
        vec![out],
        Kernel::Fma.flat_dispatch(invocations)?,
    ))?;
    let flops = invocations as f64 * iters as f64 * 8.0 * 4.0 * 2.0;
    Ok((g.build(gpu, BuildOptions::default())?, flops))
}

/// A built copy graph over `vec4s` vec4 elements and the bytes one run moves.
pub fn copy_graph(gpu: &Gpu, vec4s: usize) -> Result<(Graph, f64)> {
    let mut g = GraphBuilder::for_gpu(gpu);
    let a = g.input("copy.src", &[vec4s * 4], crate::gpu::DType::F32)?;
    let b = g.transient("copy.dst", &[vec4s * 4])?;
    g.output(b);
    add_copy(&mut g, "copy", a, b, vec4s)?;
    Ok((g.build(gpu, BuildOptions::default())?, vec4s as f64 * 32.0))
}

/// Adds a node copying the first `vec4s` vec4 elements of `src` into `dst` (the bandwidth
/// probe above; the teacher keeps its previous frame's images with it).
pub fn add_copy(
    g: &mut GraphBuilder,
    name: &str,
    src: TensorId,
    dst: TensorId,
    vec4s: usize,
) -> Result<NodeId> {
    let p = RooflineParams {
        n: vec4s as u32,
        iters: 0,
        seed: 0.0,
        pad0: 0,
    };
    g.node(NodeDesc::new(
        name,
        Kernel::Copy,
        &p,
        vec![src, dst],
        Kernel::Copy.flat_dispatch(vec4s)?,
    ))
}
