//! ivmp: interpretable end-to-end vision-based motion planning (IVMP) with every numeric step in
//! WGSL compute shaders on wgpu. Layers in data-flow order: `gpu` -> `geometry` -> `ops` ->
//! (`model` | `plan`, which never use each other) -> `pipeline` -> `engine` -> tooling (`sim`,
//! `data`, `eval`, `bench`) -> `cli`; each depends only on the ones before it
//! (docs/architecture.md).

// Tooling (benchmarks, CLI, data sets, evaluation, the synthetic world) is exempt from the
// runtime lints of Cargo.toml: it runs offline, where a panic names its cause well enough. It
// builds with the `tools` feature (default; the runtime alone: `--no-default-features`).
#[cfg(feature = "tools")]
#[allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]
pub mod bench;
#[cfg(feature = "tools")]
#[allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]
pub mod cli;
#[cfg(feature = "tools")]
#[allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]
pub mod data;
pub mod engine;
pub mod error;
#[cfg(feature = "tools")]
#[allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]
pub mod eval;
pub mod geometry;
pub mod gpu;
pub mod model;
pub mod ops;
pub mod pipeline;
pub mod plan;
#[cfg(feature = "tools")]
#[allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]
pub mod sim;
pub mod util;

pub use error::{Error, Result};

// Several layers name the same quantity in their own terms (the world's frame period, the
// model's map steps, the planner's horizon); these tie the pairs, so that changing one side
// alone does not compile.
const _: () = {
    assert!(model::config::CAMERAS == geometry::rig::NUM_CAMERAS);
    assert!(model::config::FUTURE_MAPS == plan::MAP_STEPS);
    assert!(model::arch::PLAN_STEPS == plan::STEPS);
    assert!(model::arch::S_CHANNELS == plan::MAP_CHANNELS);
    assert!(model::config::FRAME_DT == plan::DT);
    // The cost weights a fresh model carries are the planner's defaults, in the planner's order.
    let d = plan::cost::CostWeights::DEFAULT;
    let want: [&[f32]; 4] = [&d.w_map, &[d.w_route], &[d.w_lane], &d.w_comfort];
    let mut i = 0;
    while i < 4 {
        let (name, init) = model::arch::PLANNER_INIT[i];
        let (a, b) = (
            name.as_bytes(),
            plan::cost::CostWeights::NAMES[i].as_bytes(),
        );
        assert!(a.len() == b.len());
        let mut j = 0;
        while j < a.len() {
            assert!(a[j] == b[j]);
            j += 1;
        }
        assert!(init.len() == want[i].len());
        let mut k = 0;
        while k < init.len() {
            assert!(init[k] == want[i][k]);
            k += 1;
        }
        i += 1;
    }
};

// The same ties for the tooling's own names of these quantities.
#[cfg(feature = "tools")]
const _: () = {
    assert!(model::config::FUTURE_MAPS == data::FUTURE_STEPS + 1);
    assert!(model::config::PAST_FRAMES == data::PAST_FRAMES);
    assert!(model::config::CLASSES == sim::labels::CLASSES.len());
    assert!(model::config::FRAME_DT == sim::FRAME_DT);
    assert!(model::config::FRAME_DT == eval::drive::PLAN_DT);
};
