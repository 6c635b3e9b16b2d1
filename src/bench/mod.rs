//! Benchmarks shared by `ivmp bench` and `benches/`: medians over repeated runs, each kernel run
//! paired with an FMA roofline run right before it (this machine's speed swings; a fraction of
//! peak is only meaningful against a peak measured at the same moment).

pub mod frame;
pub mod kernels;
pub mod planner;
pub mod soak;
pub mod splat;

use crate::error::Result;
use crate::gpu::Graph;

/// Times `graph` `reps` times per sample, `samples` samples; returns per-run ms.
pub fn time_graph(graph: &mut Graph, reps: usize, samples: usize) -> Result<Vec<f64>> {
    graph.run_repeated(1)?; // warm-up: pipeline creation, first-touch of memory
    let mut out = Vec::with_capacity(samples);
    for _ in 0..samples {
        let d = graph.run_repeated(reps)?;
        out.push(d.as_secs_f64() * 1e3 / reps as f64);
    }
    Ok(out)
}
