//! Geometry shared by the world, the data set and the model: the six-camera rig (intrinsics,
//! camera-to-ego extrinsics, projection) in nuScenes axis conventions, and the lift frustum /
//! pillar index.

pub mod frustum;
pub mod rig;

pub use rig::{CAMERA_NAMES, Camera, Extrinsics, Intrinsics, NUM_CAMERAS, Projection, Rig};
