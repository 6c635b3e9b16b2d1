//! Geometry shared by the world, the data set and the model: the six-camera rig (intrinsics,
//! camera-to-ego extrinsics, projection) in nuScenes axis conventions, and the lift frustum /
//! pillar index, and the planar BEV geometry (`Se2`, `BevGrid`, the ego-motion warp matrix).
//! Depends on nothing in the crate above `util` and `error`.

pub mod bev;
pub mod frustum;
pub mod rig;

pub use bev::{BevGrid, Se2, warp_matrix};
pub use rig::{
    CAMERA_NAMES, Camera, Extrinsics, Intrinsics, NUM_CAMERAS, Projection, Rig, point_ego,
    rig_matrices,
};
