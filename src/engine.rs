//! The embedding API (DESIGN.md "Public API"): one `Engine` per vehicle. `step` takes the six
//! new camera images, the ego pose and state and the route, validates them, runs the streaming
//! network and the planner in one submit, and returns the eleven maps, the plan with the cost of
//! every term (the explanation), the runners-up and the fallback reason when the safe stop was
//! returned. Nothing is allocated on the GPU per frame.

use std::path::PathBuf;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::geometry::rig::Rig;
use crate::gpu::graph::NodeTiming;
use crate::gpu::{Gpu, GpuOptions};
use crate::model::arch::{PLAN_STEPS, STATE, Variant};
use crate::model::config::CAMERAS;
use crate::model::net::{FlowSource, FrameInput, Mode, Net};
use crate::model::weights::Weights;
use crate::ops::warp::Se2;
use crate::plan::route::Route;
use crate::plan::{Candidate, Plan, PlannerConfig, State, Trajectory};

/// How to build an engine.
pub struct EngineOptions {
    pub gpu: GpuOptions,
    /// The network weights; `None` loads `weights/ivmp-s.safetensors` embedded in the binary.
    pub weights: Option<Weights>,
    /// Camera rig at the size of the images passed to `step`.
    pub rig: Rig,
    /// Size of the images passed to `step`.
    pub image_width: usize,
    pub image_height: usize,
    pub planner: PlannerConfig,
    /// Per-node GPU timestamps in `StepOutput::timings` (when the adapter has them).
    pub profile: bool,
}

/// One frame of input.
pub struct Frame<'a> {
    /// Six RGB8 images (`width * height * 3` bytes each), rig camera order.
    pub images: [&'a [u8]; CAMERAS],
    pub width: usize,
    pub height: usize,
    /// Seconds; must increase from frame to frame.
    pub stamp: f64,
    /// Ego pose in the world.
    pub ego_pose: Se2,
    /// Ego state in its own frame (x = y = heading = 0), speed and acceleration.
    pub ego_state: State,
    /// Lane centre to follow, in the ego frame.
    pub route: &'a Route,
    /// Unused (the engine's teacher estimates its flow on the GPU); kept for stacks that
    /// bring their own flow to `Net` directly.
    pub flow: Option<&'a [f32]>,
}

#[derive(Clone, Debug, Serialize)]
pub struct StepOutput {
    /// `[11, X, Y, 8]` probabilities: channel 2c = class c (drivable, lane divider, vehicle,
    /// pedestrian), 2c + 1 = not class c.
    pub maps: Vec<f32>,
    pub plan: Trajectory,
    /// Per-term costs of the chosen trajectory.
    pub explanation: crate::plan::cost::CostTerms,
    pub top_k: Vec<Candidate>,
    /// `Some(reason)` when the safe stop was returned.
    pub fallback: Option<String>,
    /// IL variant only: the regressed trajectory.
    pub il: Option<Trajectory>,
    pub timings: Vec<NodeTiming>,
    pub wall_ms: f64,
}

pub struct Engine {
    gpu: Gpu,
    net: Net,
    last_stamp: Option<f64>,
    pub variant: Variant,
    pub weights_hash: u64,
}

/// The weights shipped in the binary, when they have been trained and committed.
pub fn embedded_weights() -> Result<Weights> {
    match crate::model::weights::EMBEDDED_STUDENT {
        Some(b) => Weights::from_bytes(b, &PathBuf::from("<embedded weights/ivmp-s.safetensors>")),
        None => Err(Error::File {
            path: PathBuf::from("weights/ivmp-s.safetensors"),
            reason: "no trained weights are embedded in this build yet; pass --weights".into(),
        }),
    }
}

impl Engine {
    pub fn new(opts: EngineOptions) -> Result<Engine> {
        let gpu = Gpu::new(&opts.gpu)?;
        let weights = match opts.weights {
            Some(w) => w,
            None => embedded_weights()?,
        };
        let mut planner = opts.planner;
        planner.cost.grid = weights.config.output;
        // The teacher computes its optical flow on the GPU from consecutive frames.
        let flow = if weights.variant.has_flow() {
            FlowSource::Estimator(crate::ops::flow::FlowEstimator::default())
        } else {
            FlowSource::Host
        };
        let net = Net::build_full(
            &gpu,
            &weights,
            &opts.rig,
            Mode::Streaming,
            opts.image_width,
            opts.image_height,
            opts.profile,
            Some(&planner),
            flow,
        )?;
        Ok(Engine {
            gpu,
            net,
            last_stamp: None,
            variant: weights.variant,
            weights_hash: weights.hash(),
        })
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Scene cut or relocalisation: forget the temporal history.
    pub fn reset(&mut self) {
        self.net.reset();
        self.last_stamp = None;
    }

    fn validate(&self, f: &Frame) -> Result<()> {
        if !f.stamp.is_finite() {
            return Err(Error::param(
                "stamp",
                format!("non-finite stamp {}", f.stamp),
            ));
        }
        if let Some(last) = self.last_stamp
            && f.stamp <= last
        {
            return Err(Error::param(
                "stamp",
                format!(
                    "{} does not increase (last frame {last}); call reset() after a jump back",
                    f.stamp
                ),
            ));
        }
        let p = f.ego_pose;
        if !(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite()) {
            return Err(Error::param("ego_pose", format!("non-finite pose {p:?}")));
        }
        if !f.ego_state.is_finite() {
            return Err(Error::param(
                "ego_state",
                format!("non-finite state {:?}", f.ego_state),
            ));
        }
        if f.route.centre.len() < 2 || f.route.centre.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::param("route", "needs at least two finite points"));
        }
        for (cam, img) in f.images.iter().enumerate() {
            if img.len() != f.width * f.height * 3 || f.width == 0 || f.height == 0 {
                return Err(Error::param(
                    "images",
                    format!(
                        "camera {}: {} bytes for {}x{} RGB8 (expected {})",
                        crate::geometry::CAMERA_NAMES[cam],
                        img.len(),
                        f.width,
                        f.height,
                        f.width * f.height * 3
                    ),
                ));
            }
        }
        Ok(())
    }

    /// One frame through the network and the planner.
    pub fn step(&mut self, f: &Frame) -> Result<StepOutput> {
        self.validate(f)?;
        let t0 = std::time::Instant::now();
        let input = FrameInput {
            images: f.images,
            width: f.width,
            height: f.height,
            pose: f.ego_pose,
            flow: f.flow,
        };
        let plan: Plan = self.net.run_and_plan(&[input], &f.ego_state, f.route)?;
        self.last_stamp = Some(f.stamp);
        let il = self
            .net
            .il_trajectory()?
            .map(|t| Trajectory::from_slice(&t[..PLAN_STEPS * STATE]));
        Ok(StepOutput {
            maps: self.net.maps()?.to_vec(),
            plan: plan.chosen.trajectory,
            explanation: plan.chosen.costs,
            top_k: plan.runners_up.clone(),
            fallback: plan.fallback.map(|r| format!("{r:?}")),
            il,
            timings: self.net.graph.timings().to_vec(),
            wall_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }
}
