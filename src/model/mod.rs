//! The IVMP networks as frame graphs: configs (small, paper), weight schema, student/teacher/IL.

pub mod config;
pub mod temporal;
