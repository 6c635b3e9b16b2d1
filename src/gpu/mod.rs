//! GPU layer: device selection, kernel registry, params layout checks, the frame graph.

pub mod context;
pub mod graph;
pub mod kernels;
pub mod params;

pub use context::{Gpu, GpuOptions};
pub use graph::{BuildOptions, DType, Graph, GraphBuilder, NodeDesc, NodeId, TensorId};
pub use kernels::{Family, Kernel};

use std::sync::{Arc, Mutex};

/// Collects errors that wgpu reports outside an error scope (validation of a submit, device
/// loss) so the next `Graph::run` returns them instead of wgpu's default panic.
#[derive(Clone, Default)]
pub struct ErrorSink(Arc<Mutex<Option<String>>>);

impl ErrorSink {
    /// Records an error; only the first one since the last `take` is kept.
    pub fn push(&self, e: String) {
        let mut g = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if g.is_none() {
            *g = Some(e);
        }
    }
    /// The recorded error, if any, clearing it.
    pub fn take(&self) -> Option<String> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).take()
    }
}

/// Workgroups needed to cover `n` items with `per` items per workgroup.
pub fn groups(n: usize, per: usize) -> u32 {
    n.div_ceil(per.max(1)) as u32
}

/// Dispatch size for a 1-D kernel over `n` items with `wg` invocations per workgroup, folded
/// into y when it exceeds 65535 workgroups (kernels index `gid.x + gid.y * 65535 * wg`).
pub fn flat_dispatch(n: usize, wg: usize) -> [u32; 3] {
    let g = n.div_ceil(wg).max(1);
    if g <= 65535 {
        [g as u32, 1, 1]
    } else {
        [65535, g.div_ceil(65535) as u32, 1]
    }
}
