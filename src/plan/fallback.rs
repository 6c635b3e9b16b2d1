//! Safe fallback policy: when the plan cannot be trusted the planner returns sample 0, the safe
//! stop (route-following lateral, comfortable deceleration to standstill), which was sampled and
//! scored with every other sample, flagged with the reason. [`decide`] checks the planner's
//! reasons in the order of [`FallbackReason`]'s variants; the engine adds `CameraDropped`.

use serde::{Deserialize, Serialize};

/// Why the safe stop was returned instead of the argmin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum FallbackReason {
    /// The maps hold `count` NaN/Inf values (any channel, any step).
    NonFiniteMaps {
        /// NaN/Inf values counted over all channels and steps.
        count: u32,
    },
    /// No sample is feasible with a finite cost.
    NoFeasibleSample,
    /// Every selectable sample reads a vehicle/pedestrian probability >= `p_block` somewhere on
    /// its footprint.
    AllBlocked {
        /// The blocking probability of the cost config.
        p_block: f32,
    },
    /// The best cost exceeds the configured ceiling.
    CostAboveThreshold {
        /// Total cost of the argmin.
        best: f32,
        /// [`FallbackConfig::max_cost`].
        threshold: f32,
    },
    /// Camera `camera` (rig order) delivered no image for `frames` frames in a row (the engine's
    /// dropped-frame policy: the first drop reuses the last image, a second one stops).
    CameraDropped {
        /// Index of the camera in rig order ([`crate::geometry::CAMERA_NAMES`]).
        camera: u32,
        /// Consecutive frames without an image (>= 2).
        frames: u32,
    },
}

/// What selection counted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectionStats {
    /// NaN/Inf values in the maps (all channels, all eleven steps).
    pub non_finite_map_values: u32,
    /// Samples that are feasible with a finite cost (may be selected).
    pub n_selectable: u32,
    /// Selectable samples whose highest vehicle/pedestrian footprint probability is below
    /// `p_block`.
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
