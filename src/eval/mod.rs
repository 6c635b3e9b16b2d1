//! Evaluation helpers: pictures of predicted maps, metrics.

pub mod demo;
pub mod picture;
