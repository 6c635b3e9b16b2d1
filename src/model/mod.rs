//! The IVMP networks as frame graphs: configs (small, paper), weight schema, student/teacher/IL.

pub mod arch;
pub mod config;
pub mod cpu;
pub mod net;
pub mod temporal;
pub mod weights;
