//! Evaluation helpers: pictures of predicted maps, metrics.

pub mod demo;
pub mod drive;
pub mod latency;
pub mod metrics;
pub mod open_loop;
pub mod oracle;
pub mod picture;
pub mod prior;
pub mod report;
