//! ivmp: interpretable end-to-end vision-based motion planning (IVMP) with every numeric step in
//! WGSL compute shaders on wgpu. Layers in data-flow order: `gpu` -> `ops` -> (model, plan) ->
//! (eval) -> cli; each depends only on the ones before it.

pub mod bench;
pub mod cli;
pub mod data;
pub mod engine;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod gpu;
pub mod model;
pub mod ops;
pub mod plan;
pub mod sim;
pub mod util;

pub use error::{Error, Result};

// Several layers name the same quantity in their own terms (the world's frame period, the
// model's map steps, the planner's horizon); these tie the pairs, so that changing one side
// alone does not compile.
const _: () = {
    assert!(model::config::CAMERAS == geometry::rig::NUM_CAMERAS);
    assert!(model::config::FUTURE_MAPS == plan::MAP_STEPS);
    assert!(model::config::FUTURE_MAPS == data::FUTURE_STEPS + 1);
    assert!(model::config::PAST_FRAMES == data::PAST_FRAMES);
    assert!(model::config::CLASSES == sim::labels::CLASSES.len());
    assert!(model::arch::PLAN_STEPS == plan::STEPS);
    assert!(model::arch::S_CHANNELS == plan::MAP_CHANNELS);
    assert!(model::config::FRAME_DT == sim::FRAME_DT);
    assert!(model::config::FRAME_DT == plan::DT);
    assert!(model::config::FRAME_DT == eval::drive::PLAN_DT);
};
