//! Model configurations: `small` (the shipped default, sized for CPU training and a <= 100 ms
//! lavapipe frame) and `paper` (the IVMP paper's scale). Both: six cameras, five past frames
//! 0.5 s apart, eleven maps (t0 .. t0 + 5 s), four classes.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::BevGrid;
use crate::geometry::frustum::LiftConfig;

pub const CAMERAS: usize = 6;
pub const PAST_FRAMES: usize = 5;
pub const FUTURE_MAPS: usize = 11;
pub const CLASSES: usize = 4;
pub const CLASS_NAMES: [&str; CLASSES] = ["drivable", "lane_divider", "vehicle", "pedestrian"];
pub const FRAME_DT: f32 = 0.5;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub name: String,
    /// Network input size per camera.
    pub image_w: usize,
    pub image_h: usize,
    /// Feature stride of the image backbone.
    pub stride: usize,
    /// Context channels C per camera pixel and BEV pillar.
    pub channels: usize,
    pub depth_start: f32,
    pub depth_step: f32,
    pub depth_bins: usize,
    /// Pillars (lift-splat grid).
    pub pillars: BevGrid,
    /// Output maps (2x the pillar resolution).
    pub output: BevGrid,
    pub z_min: f32,
    pub z_max: f32,
}

impl ModelConfig {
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
        }
    }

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
        }
    }

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "small" => Ok(Self::small()),
            "paper" => Ok(Self::paper()),
            _ => Err(Error::param(
                "config",
                format!("unknown config {name:?} (small, paper)"),
            )),
        }
    }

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
