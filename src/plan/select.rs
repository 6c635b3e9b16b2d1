//! Selection: keys `[N]` (order-preserving u32 of each total, `u32::MAX` for samples that may
//! not win) -> the best sample and the top-k runners-up by (cost, index), ties to the lowest
//! index, in one workgroup (`plan_select` in plan_select.wgsl: one pass over the keys into
//! per-lane sorted lists, then k + 1 merge rounds), plus the counts the fallback policy needs;
//! all gathered into one small output `[HEADER + (k + 2) * SLOT]`.
//! [`select_cpu`] is the CPU reference.

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::plan::cost::{COST_STRIDE, CostTerms};

gpu_params! {
    /// Mirrors `SelectParams` in plan_select.wgsl.
    pub struct SelectParams {
        /// Samples N (keys, cost rows, trajectories).
        pub n: u32,
        /// Ranks to return: the winner and `top_k` runners-up (1 ..= 16); one more slot holds the
        /// safe stop.
        pub k_total: u32,
        /// Entries of the maps' non-finite count tensor (`plan.map_flags`), summed into the header.
        pub n_flags: u32,
        /// Padding, 0.
        pub pad0: u32,
        /// A selectable sample whose highest vehicle/pedestrian probability is below this counts as
        /// collision-free (`n_clear`).
        pub p_block: f32,
        /// Padding, 0.
        pub pad1: f32,
        /// Padding, 0.
        pub pad2: f32,
        /// Padding, 0.
        pub pad3: f32,
    }
}

/// Output header: non-finite map values, selectable samples, collision-free selectable
/// samples, samples selected.
pub const HEADER: usize = 4;
/// Floats per output slot: index (-1 for none), 12 cost values, 60 states, 3 pad.
pub const SLOT: usize = 76;
/// Most runners-up (`picked` in the shader holds 17 entries: 16 ranks + the safe stop).
pub const MAX_TOP_K: usize = 15;

/// Output floats for `top_k` runners-up.
pub fn out_len(top_k: usize) -> usize {
    HEADER + (top_k + 2) * SLOT
}

/// Order-preserving map of an f32 to u32 (same as plan_cost.wgsl).
pub fn key_of(c: &CostTerms) -> u32 {
    if !c.selectable() {
        return u32::MAX;
    }
    let b = c.total.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// CPU reference: indices of the best `k_total` selectable samples by (key, index).
pub fn select_cpu(costs: &[CostTerms], k_total: usize) -> Vec<usize> {
    let mut idx: Vec<(u32, usize)> = costs
        .iter()
        .enumerate()
        .map(|(i, c)| (key_of(c), i))
        .filter(|(k, _)| *k != u32::MAX)
        .collect();
    idx.sort_unstable();
    idx.into_iter().take(k_total).map(|(_, i)| i).collect()
}

/// Adds `plan_select`.
#[allow(clippy::too_many_arguments)]
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    p: &SelectParams,
    keys: TensorId,
    costs: TensorId,
    traj: TensorId,
    flags: TensorId,
    out: TensorId,
) -> Result<NodeId> {
    if p.k_total as usize > MAX_TOP_K + 1 || p.k_total == 0 {
        return Err(Error::node(
            name,
            format!("top-k of {} (1 ..= 16 ranks)", p.k_total),
        ));
    }
    g.expect_shape(name, keys, &[p.n as usize])?;
    g.expect_shape(name, costs, &[p.n as usize * COST_STRIDE])?;
    g.expect_shape(name, flags, &[p.n_flags as usize])?;
    g.expect_shape(name, out, &[HEADER + (p.k_total as usize + 1) * SLOT])?;
    // One workgroup: 32 invocations on software adapters (it runs on one thread, and a barrier
    // costs a switch per SIMD group of it), 256 on GPUs.
    let wg = if g.software { 32.0 } else { 256.0 };
    g.node(
        NodeDesc::new(
            name,
            Kernel::PlanSelect,
            p,
            vec![keys, costs, traj, flags, out],
            [1, 1, 1],
        )
        .with_constants(&[("SEL_WG", wg)]),
    )
}
