//! Model configurations: `small` (the shipped default, sized for CPU training and a <= 100 ms
//! lavapipe frame) and `paper` (the IVMP paper's scale). Both: six cameras, five past frames
//! 0.5 s apart, eleven maps (t0 .. t0 + 5 s), four classes.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::BevGrid;
use crate::geometry::frustum::LiftConfig;

/// Cameras per frame (the rig's six, [`crate::geometry::CAMERA_NAMES`] order).
pub const CAMERAS: usize = 6;
/// Frames the temporal fusion concatenates: the current one and the four before it, `FRAME_DT`
/// apart.
pub const PAST_FRAMES: usize = 5;
/// Maps per output: t0 and the ten future steps (t0 .. t0 + 5 s, `FRAME_DT` apart).
pub const FUTURE_MAPS: usize = 11;
/// Map classes: drivable, lane divider, vehicle, pedestrian.
pub const CLASSES: usize = 4;
/// Class names, in channel-pair order (channel 2c = class c).
pub const CLASS_NAMES: [&str; CLASSES] = ["drivable", "lane_divider", "vehicle", "pedestrian"];
/// Seconds between frames, between maps and between plan states.
pub const FRAME_DT: f32 = 0.5;

/// The sizes of one model: input, backbone stride, channels, depth bins and both BEV grids.
/// Stored as JSON in every weights file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// `small`, `paper` or a custom name (only `paper` selects the paper's backbone trunk in
    /// [`Arch::new`](crate::model::arch::Arch::new)).
    pub name: String,
    /// Network input width per camera (pixels).
    pub image_w: usize,
    /// Network input height per camera (pixels).
    pub image_h: usize,
    /// Feature stride of the image backbone.
    pub stride: usize,
    /// Context channels C per camera pixel and BEV pillar.
    pub channels: usize,
    /// First depth bin centre (m along the optical axis).
    pub depth_start: f32,
    /// Depth bin spacing (m).
    pub depth_step: f32,
    /// Depth bins D.
    pub depth_bins: usize,
    /// Pillars (lift-splat grid).
    pub pillars: BevGrid,
    /// Output maps (2x the pillar resolution).
    pub output: BevGrid,
    /// Lowest ego z (m) of a lifted point (inclusive).
    pub z_min: f32,
    /// Highest ego z (m) of a lifted point (exclusive).
    pub z_max: f32,
    /// Lift at `stride` from a trunk that runs to `2 * stride`: the head's output is
    /// bilinearly upsampled 2x and `backbone.skip` (a 1x1 conv of the trunk's last feature map
    /// at `stride`) is added to it. Every trained receptive field of the `2 * stride` trunk is
    /// kept, and with the skip at zero the lift reads exactly the upsampled head. Absent in
    /// files before it (false).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_up: bool,
}

impl ModelConfig {
    /// The shipped default: 176 x 64 input, stride 8, C = 32, 32 depth bins from 4 m, 64 x 64
    /// pillars of 1 m, 128 x 128 output cells of 0.5 m (+-32 m).
    pub fn small() -> Self {
        ModelConfig {
            name: "small".into(),
            image_w: 176,
            image_h: 64,
            stride: 8,
            channels: 32,
            depth_start: 4.0,
            depth_step: 1.0,
            depth_bins: 32,
            pillars: BevGrid {
                x_max: 32.0,
                y_max: 32.0,
                cell: 1.0,
                rows: 64,
                cols: 64,
            },
            output: BevGrid {
                x_max: 32.0,
                y_max: 32.0,
                cell: 0.5,
                rows: 128,
                cols: 128,
            },
            z_min: -10.0,
            z_max: 10.0,
            head_up: false,
        }
    }

    /// The paper's scale: 352 x 128 input, stride 16, C = 64, 41 depth bins from 4 m, 100 x 100
    /// pillars of 1 m, 200 x 200 output cells of 0.5 m (+-50 m).
    pub fn paper() -> Self {
        ModelConfig {
            name: "paper".into(),
            image_w: 352,
            image_h: 128,
            stride: 16,
            channels: 64,
            depth_start: 4.0,
            depth_step: 1.0,
            depth_bins: 41,
            pillars: BevGrid {
                x_max: 50.0,
                y_max: 50.0,
                cell: 1.0,
                rows: 100,
                cols: 100,
            },
            output: BevGrid {
                x_max: 50.0,
                y_max: 50.0,
                cell: 0.5,
                rows: 200,
                cols: 200,
            },
            z_min: -10.0,
            z_max: 10.0,
            head_up: false,
        }
    }

    /// [`ModelConfig::small`] at feature stride 4 (the backbone's last strided block keeps its
    /// resolution): four times the lift's rays, for the lift's ceiling (docs/training.md, "The
    /// lift's ceiling"). Not shipped: no weights are trained for it yet.
    pub fn small4() -> Self {
        ModelConfig {
            name: "small4".into(),
            stride: 4,
            ..Self::small()
        }
    }

    /// [`ModelConfig::small`]'s trunk to stride 8, lifted at stride 4 (`head_up`): four times
    /// the lift's rays like `small4`, but every block keeps its stride, so the shipped `small`
    /// weights go on with the skip at zero (`Weights::reconfigure`).
    pub fn small4u() -> Self {
        ModelConfig {
            name: "small4u".into(),
            stride: 4,
            head_up: true,
            ..Self::small()
        }
    }

    /// The stride of the image trunk's last feature map: `stride`, or twice it with `head_up`.
    pub fn trunk_stride(&self) -> usize {
        if self.head_up {
            2 * self.stride
        } else {
            self.stride
        }
    }

    /// `small`, `small4`, `small4u` or `paper`; any other name is an `Error::Param`.
    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "small" => Ok(Self::small()),
            "small4" => Ok(Self::small4()),
            "small4u" => Ok(Self::small4u()),
            "paper" => Ok(Self::paper()),
            _ => Err(Error::param(
                "config",
                format!("unknown config {name:?} (small, small4, small4u, paper)"),
            )),
        }
    }

    /// The lift geometry of this config (input size, stride, depth bins, pillar grid, z bounds).
    pub fn lift(&self) -> LiftConfig {
        LiftConfig {
            image_w: self.image_w,
            image_h: self.image_h,
            stride: self.stride,
            depth_start: self.depth_start,
            depth_step: self.depth_step,
            bins: self.depth_bins,
            grid: self.pillars,
            z_min: self.z_min,
            z_max: self.z_max,
        }
    }
}
