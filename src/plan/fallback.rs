//! Safe fallback policy: when the plan cannot be trusted the planner returns sample 0, the safe
//! stop (route-following lateral, comfortable deceleration to standstill), which was sampled and
//! scored with every other sample, flagged with the reason. Checked in this order.

use serde::{Deserialize, Serialize};

/// Why the safe stop was returned instead of the argmin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum FallbackReason {
    /// The maps hold `count` NaN/Inf values (any channel, any step).
    NonFiniteMaps { count: u32 },
    /// No sample is feasible with a finite cost.
    NoFeasibleSample,
    /// Every selectable sample reads a vehicle/pedestrian probability >= `p_block` somewhere on
    /// its footprint.
    AllBlocked { p_block: f32 },
    /// The best cost exceeds the configured ceiling.
    CostAboveThreshold { best: f32, threshold: f32 },
    /// Camera `camera` (rig order) delivered no image for `frames` frames in a row (the engine's
    /// dropped-frame policy: the first drop reuses the last image, a second one stops).
    CameraDropped { camera: u32, frames: u32 },
}

/// What selection counted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectionStats {
    pub non_finite_map_values: u32,
    pub n_selectable: u32,
    pub n_clear: u32,
}

/// Fallback settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FallbackConfig {
    /// Best costs above this return the safe stop.
    pub max_cost: f32,
}

impl Default for FallbackConfig {
    fn default() -> Self {
        FallbackConfig { max_cost: 60.0 }
    }
}

/// The policy: `None` keeps the argmin.
pub fn decide(
    stats: &SelectionStats,
    best_cost: Option<f32>,
    p_block: f32,
    cfg: &FallbackConfig,
) -> Option<FallbackReason> {
    if stats.non_finite_map_values > 0 {
        return Some(FallbackReason::NonFiniteMaps {
            count: stats.non_finite_map_values,
        });
    }
    let Some(best) = best_cost.filter(|_| stats.n_selectable > 0) else {
        return Some(FallbackReason::NoFeasibleSample);
    };
    if stats.n_clear == 0 {
        return Some(FallbackReason::AllBlocked { p_block });
    }
    if best > cfg.max_cost {
        return Some(FallbackReason::CostAboveThreshold {
            best,
            threshold: cfg.max_cost,
        });
    }
    None
}
