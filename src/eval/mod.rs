//! Evaluation helpers: pictures of predicted maps, metrics.

pub mod picture;
