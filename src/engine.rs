//! The embedding API: one `Engine` per vehicle. `step` takes the six
//! new camera images, the ego pose and state and the route, validates them, runs the streaming
//! network and the planner in one submit, and returns the eleven maps, the plan with the cost of
//! every term (the explanation), the runners-up and the fallback reason when the safe stop was
//! returned. Nothing is allocated on the GPU per frame.
//!
//! Input policy (docs/reliability.md): malformed input is a typed error naming the field and
//! leaves the engine's state untouched. A camera that delivers no image (an empty slice) for one
//! frame is replaced by its last image; a second drop in a row drives the flagged safe stop
//! (`FallbackReason::CameraDropped`). A GPU failure (lost device, failed readback) is an error
//! from `step`; the engine then refuses frames until `recover` rebuilds it.

use std::path::PathBuf;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::geometry::Se2;
use crate::geometry::frustum::PillarIndex;
use crate::geometry::rig::Rig;
use crate::gpu::graph::NodeTiming;
use crate::gpu::{Gpu, GpuOptions};
use crate::model::arch::{PLAN_STEPS, STATE, Variant};
use crate::model::config::CAMERAS;
use crate::model::net::{FlowSource, FrameInput, Mode, NetOptions};
use crate::model::weights::Weights;
use crate::pipeline::Pipeline;
use crate::plan::fallback::FallbackReason;
use crate::plan::route::Route;
use crate::plan::{Candidate, Plan, PlannerConfig, State, Trajectory};

/// How to build an engine.
#[derive(Clone)]
pub struct EngineOptions {
    /// Which adapter to open.
    pub gpu: GpuOptions,
    /// The network weights; `None` loads `weights/ivmp-s.safetensors` embedded in the binary.
    pub weights: Option<Weights>,
    /// Camera rig at the size of the images passed to `step` (its intrinsics' `width` x
    /// `height` must be `image_width` x `image_height`); the engine scales it with the images
    /// to the network's input.
    pub rig: Rig,
    /// Width (pixels) of the images passed to `step`.
    pub image_width: usize,
    /// Image height (pixels).
    pub image_height: usize,
    /// Planner settings; `cost.grid` is replaced by the model's output grid.
    pub planner: PlannerConfig,
    /// Per-node GPU timestamps in `StepOutput::timings` (when the adapter has them).
    pub profile: bool,
    /// Longest wait for a frame's GPU work and readback; past it `step` returns
    /// [`Error::Timeout`] and the engine needs `recover`. `None` waits without a deadline.
    pub readback_timeout: Option<std::time::Duration>,
}

/// Physical limits of the ego state `step` accepts (beyond them the input is a sensor fault):
/// the highest speed (m/s).
pub const MAX_SPEED: f32 = 70.0;
/// Lowest accepted ego speed (m/s; negative: reversing).
pub const MIN_SPEED: f32 = -10.0;
/// Largest accepted |ego acceleration| (m/s^2).
pub const MAX_ABS_ACCEL: f32 = 20.0;
/// Largest accepted |ego curvature| (1/m).
pub const MAX_ABS_CURVATURE: f32 = 1.0;
/// Fastest plausible ego motion between frames (m/s); a faster pose jump needs `reset()`.
pub const MAX_POSE_SPEED: f64 = 100.0;

/// Device faults `Engine::inject_fault` can cause (tests of the failure path).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// `wgpu::Device::destroy`: every later GPU call fails and the device-lost callback fires.
    DeviceLost,
    /// The readback buffer is destroyed, so the next frame's `map_async` fails.
    MapFailure,
}

/// The six camera images of a frame from a slice of any length, or an error naming the count.
pub fn camera_images<'a>(images: &[&'a [u8]]) -> Result<[&'a [u8]; CAMERAS]> {
    images.try_into().map_err(|_| {
        Error::param(
            "images",
            format!(
                "expected {CAMERAS} cameras ({}), found {}",
                crate::geometry::CAMERA_NAMES.join(", "),
                images.len()
            ),
        )
    })
}

/// The ego's motion at a frame. Its pose in its own frame is zero by definition, so only the
/// motion is given; the world pose is [`Frame::ego_pose`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct EgoMotion {
    /// Path curvature (1/m, left positive).
    pub curvature: f32,
    /// Speed along the heading (m/s).
    pub speed: f32,
    /// Longitudinal acceleration (m/s^2).
    pub accel: f32,
}

impl EgoMotion {
    /// Driving straight at `speed` m/s, no acceleration.
    pub fn at_speed(speed: f32) -> EgoMotion {
        EgoMotion {
            speed,
            ..EgoMotion::default()
        }
    }

    /// The planner's state: this motion at the origin of the ego frame.
    pub fn state(&self) -> State {
        State {
            curvature: self.curvature,
            speed: self.speed,
            accel: self.accel,
            ..State::default()
        }
    }
}

/// One frame of input.
pub struct Frame<'a> {
    /// Six RGB8 images of [`EngineOptions::image_width`] x
    /// [`EngineOptions::image_height`] pixels (`width * height * 3` bytes each), rig camera
    /// order. An empty slice marks a dropped frame of that camera (see the module's policy).
    pub images: [&'a [u8]; CAMERAS],
    /// Seconds; must increase from frame to frame.
    pub stamp: f64,
    /// Ego pose in the world.
    pub ego_pose: Se2,
    /// Ego motion (curvature, speed, acceleration).
    pub ego: EgoMotion,
    /// Lane centre to follow, in the ego frame.
    pub route: &'a Route,
}

/// What one [`Engine::step`] returns.
#[derive(Clone, Debug, Default, Serialize)]
pub struct StepOutput {
    /// `[11, X, Y, 8]` probabilities: channel 2c = class c (drivable, lane divider, vehicle,
    /// pedestrian), 2c + 1 = not class c.
    pub maps: Vec<f32>,
    /// The trajectory to drive (ten states 0.5 s apart, in the ego frame at this frame): the
    /// argmin, or the safe stop when `fallback` is set.
    pub plan: Trajectory,
    /// Per-term costs of the chosen trajectory.
    pub explanation: crate::plan::cost::CostTerms,
    /// The ranked runners-up (with a fallback: starting with the argmin that was not driven).
    pub top_k: Vec<Candidate>,
    /// `Some(reason)` when the safe stop was returned.
    pub fallback: Option<FallbackReason>,
    /// Cameras whose dropped frame was replaced by their last image this step.
    pub reused_cameras: Vec<String>,
    /// IL variant only: the regressed trajectory.
    pub il: Option<Trajectory>,
    /// Per-node GPU times (empty unless built with `profile` on an adapter with timestamps).
    pub timings: Vec<NodeTiming>,
    /// Host wall time of this step by phase.
    pub phases: StepPhases,
    /// Host wall time of the whole step (ms).
    pub wall_ms: f64,
}

/// Host wall time of one [`Engine::step`] by phase, in milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepPhases {
    /// Checking the frame.
    pub validate_ms: f64,
    /// The planner's inputs and the six images written to the GPU (RGB8 packing included).
    pub upload_ms: f64,
    /// Encoding and submitting the frame's passes.
    pub encode_ms: f64,
    /// Submit to idle: the GPU work (on a software adapter, the compute itself).
    pub gpu_ms: f64,
    /// Mapping the staging buffer and copying the outputs out of it.
    pub readback_ms: f64,
    /// Decoding the plan and building the output (maps copied, explanation).
    pub output_ms: f64,
}

/// One vehicle's planning engine: the GPU context, the frame graph (network + planner) and the
/// streaming state (temporal history, last images, dropped-frame counts, fault state).
///
/// `Engine` is `Send` (asserted at compile time), not `Sync`: one thread steps it at a time.
///
/// ```no_run
/// use ivmp::engine::{EgoMotion, Engine, EngineOptions, Frame};
/// use ivmp::geometry::{Se2, rig::Rig};
/// use ivmp::plan::{PlannerConfig, route::Route};
///
/// # fn main() -> ivmp::Result<()> {
/// let (w, h) = (176, 64); // the shipped student's input size
/// let mut engine = Engine::new(EngineOptions {
///     gpu: Default::default(),
///     weights: None, // the student embedded in the library
///     rig: Rig::nuscenes_like(w as u32, h as u32),
///     image_width: w,
///     image_height: h,
///     planner: PlannerConfig::default(),
///     profile: false,
///     readback_timeout: Some(std::time::Duration::from_secs(1)),
/// })?;
/// let images = vec![vec![128u8; w * h * 3]; 6]; // six RGB8 cameras, rig order
/// let route = Route::straight(3.5, 1, 1, 10.0);
/// let out = engine.step(&Frame {
///     images: std::array::from_fn(|c| images[c].as_slice()),
///     stamp: 0.0,
///     ego_pose: Se2::IDENTITY,
///     ego: EgoMotion::at_speed(8.0),
///     route: &route,
/// })?;
/// println!("plan ends at {:?}, fallback {:?}", out.plan.states[9], out.fallback);
/// # Ok(())
/// # }
/// ```
pub struct Engine {
    gpu: Gpu,
    pipe: Pipeline,
    opts: EngineOptions,
    last_stamp: Option<f64>,
    last_pose: Option<Se2>,
    /// Each camera's last delivered image (reused once when it drops a frame).
    last_images: Vec<Vec<u8>>,
    /// Consecutive dropped frames per camera.
    dropped: [u32; CAMERAS],
    /// Set by a GPU failure: the engine refuses frames until `recover`.
    failed: Option<String>,
    /// The lift's pillar index for the rig, built once and reused by `recover` (the engine's
    /// own: a recalibrated rig means a new engine, and nothing stays behind in the process).
    index: std::sync::Arc<PillarIndex>,
    /// The network variant the weights hold.
    pub variant: Variant,
    /// FNV-1a hash of the weights ([`Weights::hash`]), to tell runs with different weights apart.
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
    /// Opens the GPU and builds the frame graph for `opts` (the embedded student weights when
    /// `opts.weights` is `None`). Errors: the embedded weights do not load, no adapter matches
    /// or opens, the rig or the planner config is rejected (the error names the field), or
    /// building the graph fails on the GPU.
    pub fn new(opts: EngineOptions) -> Result<Engine> {
        let gpu = Gpu::new(&opts.gpu)?;
        Self::with_gpu(gpu, opts)
    }

    /// Like [`Engine::new`] on a GPU context the caller made, e.g. around the device its stack
    /// already renders or computes on ([`Gpu::from_wgpu`]); `opts.gpu` is not used. `recover`
    /// on such an engine rebuilds the frame graph on the same device.
    pub fn with_gpu(gpu: Gpu, mut opts: EngineOptions) -> Result<Engine> {
        let weights = match opts.weights.take() {
            Some(w) => w,
            None => embedded_weights()?,
        };
        let rig = crate::model::net::network_rig(
            &opts.rig,
            &weights,
            opts.image_width,
            opts.image_height,
        )?;
        let index = std::sync::Arc::new(PillarIndex::build(&rig, &weights.config.lift())?);
        let pipe = Self::build(&gpu, &opts, &weights, &index)?;
        let variant = weights.variant;
        let weights_hash = weights.hash();
        opts.weights = Some(weights);
        Ok(Engine {
            gpu,
            pipe,
            last_stamp: None,
            last_pose: None,
            last_images: vec![Vec::new(); CAMERAS],
            dropped: [0; CAMERAS],
            failed: None,
            index,
            variant,
            weights_hash,
            opts,
        })
    }

    fn build(
        gpu: &Gpu,
        opts: &EngineOptions,
        weights: &Weights,
        index: &std::sync::Arc<PillarIndex>,
    ) -> Result<Pipeline> {
        let mut planner = opts.planner.clone();
        planner.cost.grid = weights.config.output;
        // The teacher computes its optical flow on the GPU from consecutive frames.
        let flow = FlowSource::deployed(weights.variant);
        let net = NetOptions::new(Mode::Streaming, opts.image_width, opts.image_height)
            .profile(opts.profile)
            .flow(flow)
            .index(index.clone());
        let mut pipe = Pipeline::build(gpu, weights, &opts.rig, &net, &planner)?;
        pipe.net.graph.set_deadline(opts.readback_timeout);
        Ok(pipe)
    }

    /// Rebuilds the device and the network after a GPU failure (or at any time); the temporal
    /// history starts again as after `reset`. An engine made [`Engine::with_gpu`] on a device
    /// that was lost needs a new engine on a new device instead.
    pub fn recover(&mut self) -> Result<()> {
        let weights = self
            .opts
            .weights
            .as_ref()
            .ok_or_else(|| Error::param("engine", "no weights kept to rebuild from"))?;
        if self.gpu.owns_device() {
            self.gpu = Gpu::new(&self.opts.gpu)?;
        }
        self.pipe = Self::build(&self.gpu, &self.opts, weights, &self.index)?;
        self.failed = None;
        self.reset();
        Ok(())
    }

    /// Test hook: makes the device fail the way a driver can (see `Fault`).
    #[doc(hidden)]
    pub fn inject_fault(&mut self, fault: Fault) {
        match fault {
            Fault::DeviceLost => self.gpu.device.destroy(),
            Fault::MapFailure => self.pipe.net.graph.inject_map_failure(),
        }
    }

    /// `Some(reason)` after a GPU failure, until `recover`.
    pub fn failure(&self) -> Option<&str> {
        self.failed.as_deref()
    }

    /// Bytes of GPU memory the engine's frame graph holds (arena + persistent).
    pub fn gpu_bytes(&self) -> u64 {
        let (a, p) = self.pipe.net.graph.memory_bytes();
        a + p
    }

    /// The GPU context the engine runs on.
    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Scene cut or relocalisation: forget the temporal history.
    pub fn reset(&mut self) {
        self.pipe.reset();
        self.last_stamp = None;
        self.last_pose = None;
        for i in &mut self.last_images {
            i.clear();
        }
        self.dropped = [0; CAMERAS];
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
        if let (Some(q), Some(last)) = (self.last_pose, self.last_stamp) {
            let dist = (((p.x - q.x) as f64).powi(2) + ((p.y - q.y) as f64).powi(2)).sqrt();
            let v = dist / (f.stamp - last);
            if v > MAX_POSE_SPEED {
                return Err(Error::param(
                    "ego_pose",
                    format!(
                        "moved {dist:.1} m in {:.3} s ({v:.0} m/s > {MAX_POSE_SPEED}); call \
                         reset() after a relocalisation",
                        f.stamp - last
                    ),
                ));
            }
        }
        let e = &f.ego;
        if !(e.curvature.is_finite() && e.speed.is_finite() && e.accel.is_finite()) {
            return Err(Error::param("ego", format!("non-finite motion {e:?}")));
        }
        let range = |name: &str, v: f32, lo: f32, hi: f32| {
            if v < lo || v > hi {
                Err(Error::param(
                    format!("ego.{name}"),
                    format!("{v} is outside [{lo}, {hi}]"),
                ))
            } else {
                Ok(())
            }
        };
        range("speed", e.speed, MIN_SPEED, MAX_SPEED)?;
        range("accel", e.accel, -MAX_ABS_ACCEL, MAX_ABS_ACCEL)?;
        range(
            "curvature",
            e.curvature,
            -MAX_ABS_CURVATURE,
            MAX_ABS_CURVATURE,
        )?;
        if f.route.centre.len() < 2 || f.route.centre.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::param("route", "needs at least two finite points"));
        }
        if !(f.route.lane_width.is_finite() && f.route.lane_width > 0.0) {
            return Err(Error::param(
                "route.lane_width",
                format!("{} is not a positive width", f.route.lane_width),
            ));
        }
        let (w, h) = (self.opts.image_width, self.opts.image_height);
        for (cam, img) in f.images.iter().enumerate() {
            let name = crate::geometry::CAMERA_NAMES[cam];
            if img.is_empty() {
                if self.last_images[cam].is_empty() {
                    return Err(Error::param(
                        "images",
                        format!("camera {name} dropped its frame and has no earlier one to reuse"),
                    ));
                }
            } else if img.len() != w * h * 3 {
                return Err(Error::param(
                    "images",
                    format!(
                        "camera {name}: {} bytes for {w}x{h} RGB8 (expected {})",
                        img.len(),
                        w * h * 3
                    ),
                ));
            }
        }
        Ok(())
    }

    /// One frame through the network and the planner.
    pub fn step(&mut self, f: &Frame) -> Result<StepOutput> {
        let mut out = StepOutput::default();
        self.step_into(f, &mut out)?;
        Ok(out)
    }

    /// [`Engine::step`] into a caller-owned output: its buffers (the maps' 5.8 MB at the
    /// small config, the runners-up) are reused, so a stack that keeps one `StepOutput` makes
    /// no large allocation per frame (`tests/alloc.rs` counts them). On an error `out` is
    /// left as it was.
    pub fn step_into(&mut self, f: &Frame, out: &mut StepOutput) -> Result<()> {
        if let Some(why) = &self.failed {
            return Err(Error::gpu(
                "engine",
                format!("an earlier GPU failure ({why}) left the engine unusable; call recover()"),
            ));
        }
        let t0 = std::time::Instant::now();
        self.validate(f)?;
        let validate_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut dropped = self.dropped;
        for (c, img) in f.images.iter().enumerate() {
            dropped[c] = if img.is_empty() { dropped[c] + 1 } else { 0 };
        }
        let last = &self.last_images;
        let images: [&[u8]; CAMERAS] = std::array::from_fn(|c| {
            if f.images[c].is_empty() {
                last[c].as_slice()
            } else {
                f.images[c]
            }
        });
        let input = FrameInput {
            images,
            width: self.opts.image_width,
            height: self.opts.image_height,
            pose: f.ego_pose,
            flow: None,
        };
        let run = self.pipe.step(&[input], &f.ego.state(), f.route);
        let mut plan: Plan = match run {
            Ok(p) => p,
            Err(e) => {
                if matches!(e, Error::Gpu { .. } | Error::Timeout { .. }) {
                    self.failed = Some(e.to_string());
                }
                return Err(e);
            }
        };
        // The frame ran: commit the new state.
        self.last_stamp = Some(f.stamp);
        self.last_pose = Some(f.ego_pose);
        self.dropped = dropped;
        for (c, img) in f.images.iter().enumerate() {
            if !img.is_empty() {
                self.last_images[c].clear();
                self.last_images[c].extend_from_slice(img);
            }
        }
        if let Some((cam, &n)) = dropped.iter().enumerate().max_by_key(|(_, n)| **n)
            && n >= 2
        {
            plan.force_fallback(FallbackReason::CameraDropped {
                camera: cam as u32,
                frames: n,
            });
        }
        let il = self
            .pipe
            .net
            .il_trajectory()?
            .map(|t| Trajectory::from_slice(&t[..PLAN_STEPS * STATE]));
        let t_out = std::time::Instant::now();
        let maps = self.pipe.net.maps()?;
        out.maps.clear();
        out.maps.extend_from_slice(maps);
        out.reused_cameras.clear();
        out.reused_cameras.extend(
            dropped
                .iter()
                .enumerate()
                .filter(|(_, n)| **n == 1)
                .map(|(c, _)| crate::geometry::CAMERA_NAMES[c].to_string()),
        );
        out.plan = plan.chosen.trajectory;
        out.explanation = plan.chosen.costs;
        out.top_k.clear();
        out.top_k.extend_from_slice(&plan.runners_up);
        out.fallback = plan.fallback;
        out.il = il;
        out.timings.clear();
        out.timings.extend_from_slice(self.pipe.net.graph.timings());
        let (upload_ms, decode_ms) = self.pipe.host_times();
        let rt = self.pipe.net.graph.run_times();
        let mut phases = StepPhases {
            validate_ms,
            upload_ms,
            encode_ms: rt.encode_ms,
            gpu_ms: rt.wait_ms,
            readback_ms: rt.readback_ms,
            output_ms: decode_ms,
        };
        phases.output_ms += t_out.elapsed().as_secs_f64() * 1e3;
        out.phases = phases;
        out.wall_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }
}

// A stack moves its engine to the thread that owns the cameras: it must be `Send`. It is not
// `Sync` by design (`step` takes `&mut self`); share one behind a mutex if needed.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Engine>();
    assert_send::<StepOutput>();
};
