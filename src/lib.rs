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
