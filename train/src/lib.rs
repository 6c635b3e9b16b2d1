//! ivmp-train: offline CPU training of the IVMP networks in burn 0.22.1 (Flex + autodiff).
//! Modules mirror `ivmp::model::cpu::forward` and export `ivmp::model::weights::Weights`
//! the runtime loads; losses follow the paper (eqs. 3, 6-11).

pub mod conv;
pub mod data;
pub mod lift;
pub mod loss;
pub mod model;
pub mod optim;
pub mod peer;
pub mod resample;
pub mod tcache;
pub mod train;
pub mod util;
