//! The C API of ivmp (`include/ivmp.h`): `extern "C"` functions over [`ivmp_rt::engine::Engine`]
//! for vehicle stacks in C and C++.
//!
//! Every function checks each pointer for NULL and alignment and each length before it touches
//! anything, runs its body under [`std::panic::catch_unwind`] (no panic crosses the boundary:
//! it becomes `IVMP_ERR_INTERNAL`), maps the engine's [`Error`] to an [`ivmp_status`] by its
//! variant ([`status_of`]) and leaves the message for [`ivmp_last_error`] (thread-local).
//!
//! The C frame becomes an engine [`Frame`] in one function ([`frame_from_c`]) and a
//! [`StepOutput`] becomes an [`ivmp_plan`] in one function ([`plan_from_output`]); those two are
//! all that knows the engine's input and output types.
//!
//! The types keep their C names (`ivmp_status`, `IVMP_OK`, ...) so that each Rust item reads as
//! its declaration in the header; `tests/header.rs` holds the two sides together (function
//! names, constants, struct sizes and field offsets against the C compiler).
#![deny(unsafe_op_in_unsafe_fn)]
#![allow(non_camel_case_types)]

use std::cell::RefCell;
use std::ffi::{CStr, CString, c_char};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;

use ivmp_rt::engine::{EgoMotion, Engine, EngineOptions, Frame, StepOutput};
use ivmp_rt::error::Error;
use ivmp_rt::geometry::Se2;
use ivmp_rt::geometry::rig::{CAMERA_NAMES, Rig};
use ivmp_rt::gpu::GpuOptions;
use ivmp_rt::model::weights::Weights;
use ivmp_rt::plan::fallback::FallbackReason;
use ivmp_rt::plan::route::Route;
use ivmp_rt::plan::{MAP_CHANNELS, MAP_STEPS, PlannerConfig, STEPS, State};

/// Cameras per frame (`IVMP_CAMERAS`).
pub const IVMP_CAMERAS: usize = 6;
/// States per plan (`IVMP_PLAN_STEPS`).
pub const IVMP_PLAN_STEPS: usize = 10;
/// Maps per step (`IVMP_MAP_STEPS`).
pub const IVMP_MAP_STEPS: usize = 11;
/// Channels per map cell (`IVMP_MAP_CHANNELS`).
pub const IVMP_MAP_CHANNELS: usize = 8;
/// `IVMP_VERSION` / `ivmp_version()`.
pub const IVMP_VERSION: &str = env!("CARGO_PKG_VERSION");

const _: () = {
    assert!(IVMP_CAMERAS == CAMERA_NAMES.len());
    assert!(IVMP_CAMERAS == ivmp_rt::model::config::CAMERAS);
    assert!(IVMP_PLAN_STEPS == STEPS);
    assert!(IVMP_MAP_STEPS == MAP_STEPS);
    assert!(IVMP_MAP_CHANNELS == MAP_CHANNELS);
};

/// Smallest and largest accepted `image_width` / `image_height`.
const MIN_IMAGE_SIDE: u32 = 8;
const MAX_IMAGE_SIDE: u32 = 16384;
/// More route points than this is taken for a garbage count (the engine resamples to 128).
const MAX_ROUTE_POINTS: usize = 1 << 20;

/// What a function returns (`ivmp_status`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ivmp_status {
    /// Success.
    IVMP_OK = 0,
    /// A required pointer is NULL or misaligned, or the options are unusable.
    IVMP_ERR_INVALID_ARGUMENT = 1,
    /// The frame's content or a length was refused; the engine is unchanged.
    IVMP_ERR_BAD_INPUT = 2,
    /// Adapter, device, lost device or failed readback.
    IVMP_ERR_GPU = 3,
    /// The weights file cannot be read or does not fit the network.
    IVMP_ERR_IO = 4,
    /// An internal inconsistency or a caught panic.
    IVMP_ERR_INTERNAL = 5,
}
use ivmp_status::*;

/// Why the safe stop was returned (`ivmp_fallback_code`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ivmp_fallback_code {
    /// The lowest-cost trajectory was returned.
    IVMP_FALLBACK_NONE = 0,
    /// The maps hold non-finite values.
    IVMP_FALLBACK_NON_FINITE_MAPS = 1,
    /// No sample is feasible with a finite cost.
    IVMP_FALLBACK_NO_FEASIBLE_SAMPLE = 2,
    /// Every selectable sample is blocked.
    IVMP_FALLBACK_ALL_BLOCKED = 3,
    /// The best cost is above the ceiling.
    IVMP_FALLBACK_COST_ABOVE_THRESHOLD = 4,
    /// A camera dropped two or more frames in a row.
    IVMP_FALLBACK_CAMERA_DROPPED = 5,
}
use ivmp_fallback_code::*;

/// How to build an engine (`ivmp_options`).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ivmp_options {
    /// NUL-terminated path of a .safetensors file, or NULL for the embedded student.
    pub weights_path: *const c_char,
    /// Size of the images passed to `ivmp_engine_step`.
    pub image_width: u32,
    /// See `image_width`.
    pub image_height: u32,
    /// NUL-terminated adapter name substring, or NULL.
    pub adapter: *const c_char,
    /// Nonzero: per-node GPU timestamps.
    pub profile: i32,
}

/// The ego pose in the world (`ivmp_pose`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ivmp_pose {
    /// m
    pub x: f64,
    /// m
    pub y: f64,
    /// rad, counter-clockwise
    pub yaw: f64,
}

/// The ego's motion now (`ivmp_motion`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ivmp_motion {
    /// 1/m, left positive
    pub curvature: f32,
    /// m/s
    pub speed: f32,
    /// m/s^2
    pub accel: f32,
}

/// The lane centre to follow (`ivmp_route`).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ivmp_route {
    /// `points` (x, y) pairs in the ego frame.
    pub xy: *const f32,
    /// Number of (x, y) pairs.
    pub points: usize,
    /// m
    pub lane_width: f32,
    /// Same-direction lanes to the left.
    pub lanes_left: u32,
    /// Same-direction lanes to the right.
    pub lanes_right: u32,
    /// Reference speed (m/s).
    pub speed: f32,
}

/// One frame of input (`ivmp_frame`).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ivmp_frame {
    /// RGB8 images in camera order; NULL = dropped.
    pub images: [*const u8; IVMP_CAMERAS],
    /// Byte length of each image (0 for a dropped one).
    pub image_len: [usize; IVMP_CAMERAS],
    /// Seconds, increasing.
    pub stamp: f64,
    /// Pose in the world.
    pub ego_pose: ivmp_pose,
    /// Curvature, speed, acceleration.
    pub ego_motion: ivmp_motion,
    /// The route.
    pub route: ivmp_route,
}

/// One planned state (`ivmp_state`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ivmp_state {
    /// m, ego frame
    pub x: f32,
    /// m, ego frame
    pub y: f32,
    /// rad
    pub heading: f32,
    /// 1/m
    pub curvature: f32,
    /// m/s
    pub speed: f32,
    /// m/s^2
    pub accel: f32,
}

/// The chosen trajectory's cost terms (`ivmp_cost_terms`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ivmp_cost_terms {
    /// Sum of the terms.
    pub total: f32,
    /// Vehicle occupancy term.
    pub vehicle: f32,
    /// Pedestrian occupancy term.
    pub pedestrian: f32,
    /// Non-drivable area term.
    pub non_drivable: f32,
    /// Route distance term.
    pub route: f32,
    /// Lane change term.
    pub lane_change: f32,
    /// Longitudinal comfort.
    pub comfort_lon: f32,
    /// Lateral comfort.
    pub comfort_lat: f32,
    /// Jerk.
    pub comfort_jerk: f32,
    /// Curvature.
    pub comfort_curvature: f32,
    /// Highest obstacle probability on the footprint.
    pub max_obstacle_p: f32,
    /// Nonzero: feasible.
    pub feasible: i32,
}

/// The fallback and its numbers (`ivmp_fallback`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ivmp_fallback {
    /// Which fallback, if any.
    pub code: ivmp_fallback_code,
    /// Non-finite map values.
    pub non_finite_count: u32,
    /// Blocking probability.
    pub p_block: f32,
    /// Best cost found.
    pub best_cost: f32,
    /// Cost ceiling.
    pub threshold: f32,
    /// Camera index (rig order).
    pub camera: u32,
    /// Drops in a row.
    pub frames: u32,
}

impl Default for ivmp_fallback {
    fn default() -> Self {
        ivmp_fallback {
            code: IVMP_FALLBACK_NONE,
            non_finite_count: 0,
            p_block: 0.0,
            best_cost: 0.0,
            threshold: 0.0,
            camera: 0,
            frames: 0,
        }
    }
}

/// Host wall time by phase (`ivmp_timing`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ivmp_timing {
    /// ms
    pub validate_ms: f64,
    /// ms
    pub upload_ms: f64,
    /// ms
    pub encode_ms: f64,
    /// ms
    pub gpu_ms: f64,
    /// ms
    pub readback_ms: f64,
    /// ms
    pub output_ms: f64,
    /// ms
    pub wall_ms: f64,
    /// ms, sum of the profiled nodes
    pub profiled_gpu_ms: f64,
    /// Nodes with a GPU timestamp.
    pub profiled_nodes: u32,
}

/// What a step returns besides the maps (`ivmp_plan`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ivmp_plan {
    /// The trajectory to drive.
    pub states: [ivmp_state; IVMP_PLAN_STEPS],
    /// Its cost terms.
    pub explanation: ivmp_cost_terms,
    /// Why the safe stop was returned, if it was.
    pub fallback: ivmp_fallback,
    /// Bit c: camera c's last image was reused.
    pub reused_cameras: u32,
    /// Host phases.
    pub timing: ivmp_timing,
}

/// The engine behind the opaque `ivmp_engine*`.
pub struct ivmp_engine {
    engine: Engine,
    /// Reused every step: no large allocation per frame.
    out: StepOutput,
    /// Reused every step (the route's points).
    route: Route,
    width: usize,
    height: usize,
    maps_len: usize,
    /// Set while a call runs; still set afterwards only if a panic unwound through it.
    poisoned: bool,
}

// The handle may move between threads (README: one thread at a time).
const _: () = {
    const fn send<T: Send>() {}
    send::<ivmp_engine>();
};

/// A failure on its way out: the status and the message for `ivmp_last_error`.
#[derive(Debug)]
struct Failure {
    status: ivmp_status,
    message: String,
}

fn fail(status: ivmp_status, message: impl Into<String>) -> Failure {
    Failure {
        status,
        message: message.into(),
    }
}

fn invalid(message: impl Into<String>) -> Failure {
    fail(IVMP_ERR_INVALID_ARGUMENT, message)
}

fn bad_input(message: impl Into<String>) -> Failure {
    fail(IVMP_ERR_BAD_INPUT, message)
}

/// The status of an engine error, by its variant (exhaustive: a new variant must be placed).
pub fn status_of(e: &Error) -> ivmp_status {
    match e {
        Error::NoAdapter { .. }
        | Error::AdapterNotFound { .. }
        | Error::Device { .. }
        | Error::Gpu { .. }
        // A missed readback deadline leaves the engine like a GPU failure: recover.
        | Error::Timeout { .. } => IVMP_ERR_GPU,
        // A frame (or a value) the engine refuses.
        Error::Param { .. } => IVMP_ERR_BAD_INPUT,
        // The rig is made from the options' image size.
        Error::Rig { .. } => IVMP_ERR_INVALID_ARGUMENT,
        // A weights file's tensors that do not fit the network (the schema, the planner's
        // weights); reading and parsing it.
        Error::Shape { .. } | Error::Tensor { .. } | Error::File { .. } | Error::Io { .. } => {
            IVMP_ERR_IO
        }
        // The frame graph's own consistency; the nuScenes tooling is never reached from here.
        Error::Node { .. }
        | Error::NuscenesMissingTable { .. }
        | Error::NuscenesForeignKey { .. }
        | Error::NuscenesMissingImage { .. }
        | Error::NuscenesMissingCamera { .. }
        | Error::Nuscenes { .. } => IVMP_ERR_INTERNAL,
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Failure {
        fail(status_of(&e), e.to_string())
    }
}

thread_local! {
    /// This thread's last message (`ivmp_last_error`); empty after a success.
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    LAST_ERROR.with(|e| {
        let mut e = e.borrow_mut();
        // Successes in a row allocate nothing.
        if message.is_empty() && e.is_empty() {
            return;
        }
        // A message with a NUL inside would be cut there by C: replace it.
        *e = CString::new(message.replace('\0', "\u{FFFD}")).unwrap_or_default();
    });
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic with a non-string payload".to_string()
    }
}

/// Runs one function's body: a panic becomes `IVMP_ERR_INTERNAL`, every outcome sets the
/// thread's last message (empty on success).
fn guard(function: &str, body: impl FnOnce() -> Result<(), Failure>) -> ivmp_status {
    let outcome = catch_unwind(AssertUnwindSafe(body)).unwrap_or_else(|p| {
        Err(fail(
            IVMP_ERR_INTERNAL,
            format!("panic: {}", panic_message(&*p)),
        ))
    });
    match outcome {
        Ok(()) => {
            set_last_error("");
            IVMP_OK
        }
        Err(f) => {
            set_last_error(&format!("{function}: {}", f.message));
            f.status
        }
    }
}

/// `p` as a shared reference, or an invalid-argument failure naming `name`.
///
/// # Safety
/// `p` is NULL or points to a valid `T` that outlives `'a` and is not mutated meanwhile.
unsafe fn arg_ref<'a, T>(p: *const T, name: &str) -> Result<&'a T, Failure> {
    if p.is_null() {
        return Err(invalid(format!("{name} is NULL")));
    }
    if !p.is_aligned() {
        return Err(invalid(format!(
            "{name} is misaligned ({p:p}, needs {})",
            std::mem::align_of::<T>()
        )));
    }
    // SAFETY: non-NULL and aligned checked above; validity and lifetime are the caller's
    // contract.
    Ok(unsafe { &*p })
}

/// `p` as an exclusive reference, or an invalid-argument failure naming `name`.
///
/// # Safety
/// `p` is NULL or points to a valid `T`, not otherwise accessed during `'a`.
unsafe fn arg_mut<'a, T>(p: *mut T, name: &str) -> Result<&'a mut T, Failure> {
    if p.is_null() {
        return Err(invalid(format!("{name} is NULL")));
    }
    if !p.is_aligned() {
        return Err(invalid(format!(
            "{name} is misaligned ({p:p}, needs {})",
            std::mem::align_of::<T>()
        )));
    }
    // SAFETY: non-NULL and aligned checked above; exclusivity is the caller's contract.
    Ok(unsafe { &mut *p })
}

/// A NUL-terminated C string argument, `None` for NULL.
///
/// # Safety
/// `p` is NULL or a NUL-terminated string valid for the call.
unsafe fn arg_str<'a>(p: *const c_char, name: &str) -> Result<Option<&'a CStr>, Failure> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-NULL; NUL termination and validity are the caller's contract.
    let s = unsafe { CStr::from_ptr(p) };
    if s.is_empty() {
        return Err(invalid(format!(
            "{name} is an empty string (pass NULL for the default)"
        )));
    }
    Ok(Some(s))
}

#[cfg(unix)]
fn path_of(s: &CStr, _name: &str) -> Result<PathBuf, Failure> {
    use std::os::unix::ffi::OsStrExt;
    Ok(PathBuf::from(std::ffi::OsStr::from_bytes(s.to_bytes())))
}

#[cfg(not(unix))]
fn path_of(s: &CStr, name: &str) -> Result<PathBuf, Failure> {
    s.to_str()
        .map(PathBuf::from)
        .map_err(|e| invalid(format!("{name} is not UTF-8: {e}")))
}

impl ivmp_engine {
    fn check_usable(&self) -> Result<(), Failure> {
        if self.poisoned {
            return Err(fail(
                IVMP_ERR_INTERNAL,
                "an earlier call panicked inside this engine; destroy it and create a new one",
            ));
        }
        Ok(())
    }

    /// Runs `body` with the poison flag set: only a panic leaves it set.
    fn with_poison<R>(&mut self, body: impl FnOnce(&mut Self) -> R) -> R {
        self.poisoned = true;
        let r = body(self);
        self.poisoned = false;
        r
    }
}

/// The C frame as an engine frame: the one place that knows `Frame`'s fields. Checks every
/// pointer and length (messages name the C field); `route` is filled with the route's points
/// and borrowed by the result. The engine checks the values (stamp, pose, ranges).
///
/// # Safety
/// Each non-NULL `f.images[c]` is valid for `f.image_len[c]` bytes and `f.route.xy` (when not
/// NULL) for `2 * f.route.points` floats, all unmodified during `'a`.
unsafe fn frame_from_c<'a>(
    f: &ivmp_frame,
    (width, height): (usize, usize),
    route: &'a mut Route,
) -> Result<Frame<'a>, Failure> {
    let expected = width * height * 3;
    let mut images: [&'a [u8]; IVMP_CAMERAS] = [&[]; IVMP_CAMERAS];
    for (c, image) in images.iter_mut().enumerate() {
        let (p, len, name) = (f.images[c], f.image_len[c], CAMERA_NAMES[c]);
        if p.is_null() {
            if len != 0 {
                return Err(invalid(format!(
                    "frame->images[{c}] ({name}) is NULL but frame->image_len[{c}] is {len} (a \
                     dropped frame has NULL and length 0)"
                )));
            }
            continue;
        }
        if len != expected {
            return Err(bad_input(format!(
                "frame->image_len[{c}] ({name}) is {len}, expected {expected} ({width} x \
                 {height} RGB8, the engine's image size)"
            )));
        }
        // SAFETY: non-NULL, u8 needs no alignment, `len` is small (a checked image size);
        // validity for `len` bytes during 'a is the caller's contract.
        *image = unsafe { std::slice::from_raw_parts(p, len) };
    }

    let r = &f.route;
    if r.points < 2 {
        return Err(bad_input(format!(
            "frame->route.points is {}; the route needs at least 2 points",
            r.points
        )));
    }
    if r.points > MAX_ROUTE_POINTS {
        return Err(bad_input(format!(
            "frame->route.points is {}, more than {MAX_ROUTE_POINTS}",
            r.points
        )));
    }
    if r.xy.is_null() {
        return Err(invalid(format!(
            "frame->route.xy is NULL with frame->route.points = {}",
            r.points
        )));
    }
    if !r.xy.is_aligned() {
        return Err(invalid(format!(
            "frame->route.xy is misaligned ({:p}, floats need 4)",
            r.xy
        )));
    }
    // SAFETY: non-NULL and aligned (checked), 2 * points floats bounded by MAX_ROUTE_POINTS;
    // validity is the caller's contract.
    let xy = unsafe { std::slice::from_raw_parts(r.xy, 2 * r.points) };
    route.centre.clear();
    route
        .centre
        .extend(xy.chunks_exact(2).map(|p| [p[0], p[1]]));
    route.lane_width = r.lane_width;
    route.lanes_left = r.lanes_left;
    route.lanes_right = r.lanes_right;
    route.speed = r.speed;
    let route: &'a Route = route;

    let m = &f.ego_motion;
    Ok(Frame {
        images,
        stamp: f.stamp,
        // The engine keeps the pose in f32 (the header says so).
        ego_pose: Se2 {
            x: f.ego_pose.x as f32,
            y: f.ego_pose.y as f32,
            yaw: f.ego_pose.yaw as f32,
        },
        ego: EgoMotion {
            curvature: m.curvature,
            speed: m.speed,
            accel: m.accel,
        },
        route,
    })
}

/// The engine's fallback reason as the C struct.
fn fallback_to_c(reason: Option<FallbackReason>) -> ivmp_fallback {
    let none = ivmp_fallback::default();
    match reason {
        None => none,
        Some(FallbackReason::NonFiniteMaps { count }) => ivmp_fallback {
            code: IVMP_FALLBACK_NON_FINITE_MAPS,
            non_finite_count: count,
            ..none
        },
        Some(FallbackReason::NoFeasibleSample) => ivmp_fallback {
            code: IVMP_FALLBACK_NO_FEASIBLE_SAMPLE,
            ..none
        },
        Some(FallbackReason::AllBlocked { p_block }) => ivmp_fallback {
            code: IVMP_FALLBACK_ALL_BLOCKED,
            p_block,
            ..none
        },
        Some(FallbackReason::CostAboveThreshold { best, threshold }) => ivmp_fallback {
            code: IVMP_FALLBACK_COST_ABOVE_THRESHOLD,
            best_cost: best,
            threshold,
            ..none
        },
        Some(FallbackReason::CameraDropped { camera, frames }) => ivmp_fallback {
            code: IVMP_FALLBACK_CAMERA_DROPPED,
            camera,
            frames,
            ..none
        },
    }
}

/// The engine's output as the C plan: the one place that knows `StepOutput`'s fields (the maps
/// are copied by the caller).
fn plan_from_output(out: &StepOutput) -> Result<ivmp_plan, Failure> {
    let s = |s: &State| ivmp_state {
        x: s.x,
        y: s.y,
        heading: s.heading,
        curvature: s.curvature,
        speed: s.speed,
        accel: s.accel,
    };
    let e = &out.explanation;
    let fallback = fallback_to_c(out.fallback);
    let mut reused_cameras = 0u32;
    for name in &out.reused_cameras {
        let c = CAMERA_NAMES
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| fail(IVMP_ERR_INTERNAL, format!("unknown camera {name:?}")))?;
        reused_cameras |= 1 << c;
    }
    let p = &out.phases;
    Ok(ivmp_plan {
        states: std::array::from_fn(|k| s(&out.plan.states[k])),
        explanation: ivmp_cost_terms {
            total: e.total,
            vehicle: e.vehicle,
            pedestrian: e.pedestrian,
            non_drivable: e.non_drivable,
            route: e.route,
            lane_change: e.lane_change,
            comfort_lon: e.comfort_lon,
            comfort_lat: e.comfort_lat,
            comfort_jerk: e.comfort_jerk,
            comfort_curvature: e.comfort_curvature,
            max_obstacle_p: e.max_obstacle_p,
            feasible: i32::from(e.feasible),
        },
        fallback,
        reused_cameras,
        timing: ivmp_timing {
            validate_ms: p.validate_ms,
            upload_ms: p.upload_ms,
            encode_ms: p.encode_ms,
            gpu_ms: p.gpu_ms,
            readback_ms: p.readback_ms,
            output_ms: p.output_ms,
            wall_ms: out.wall_ms,
            profiled_gpu_ms: out.timings.iter().map(|t| t.ms).sum(),
            profiled_nodes: u32::try_from(out.timings.len()).unwrap_or(u32::MAX),
        },
    })
}

fn create(options: &ivmp_options) -> Result<Box<ivmp_engine>, Failure> {
    let (w, h) = (options.image_width, options.image_height);
    for (v, name) in [(w, "image_width"), (h, "image_height")] {
        if !(MIN_IMAGE_SIDE..=MAX_IMAGE_SIDE).contains(&v) {
            return Err(invalid(format!(
                "options->{name} is {v}, expected {MIN_IMAGE_SIDE} ..= {MAX_IMAGE_SIDE}"
            )));
        }
    }
    // SAFETY: the caller's contract on `options` (header): NULL or NUL-terminated strings.
    let weights_path = unsafe { arg_str(options.weights_path, "options->weights_path") }?;
    // SAFETY: as above.
    let adapter = unsafe { arg_str(options.adapter, "options->adapter") }?;
    let adapter = adapter
        .map(|a| {
            a.to_str()
                .map(str::to_string)
                .map_err(|e| invalid(format!("options->adapter is not UTF-8: {e}")))
        })
        .transpose()?;
    let weights = match weights_path {
        Some(p) => Weights::load(&path_of(p, "options->weights_path")?)?,
        None => ivmp_rt::engine::embedded_weights()?,
    };
    let grid = weights.config.output;
    let maps_len = MAP_STEPS * grid.rows * grid.cols * MAP_CHANNELS;
    let (width, height) = (w as usize, h as usize);
    let engine = Engine::new(EngineOptions {
        gpu: GpuOptions { adapter },
        weights: Some(weights),
        rig: Rig::nuscenes_like(w, h),
        image_width: width,
        image_height: height,
        planner: PlannerConfig::default(),
        profile: options.profile != 0,
        readback_timeout: None,
    })?;
    Ok(Box::new(ivmp_engine {
        engine,
        out: StepOutput::default(),
        route: Route {
            centre: Vec::new(),
            lane_width: 0.0,
            lanes_left: 0,
            lanes_right: 0,
            speed: 0.0,
        },
        width,
        height,
        maps_len,
        poisoned: false,
    }))
}

/// Builds an engine; `*out` is the new engine, or NULL on failure.
///
/// # Safety
/// `options` is NULL or a valid `ivmp_options` whose strings are NULL or NUL-terminated; `out`
/// is NULL or valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ivmp_engine_create(
    options: *const ivmp_options,
    out: *mut *mut ivmp_engine,
) -> ivmp_status {
    guard("ivmp_engine_create", || {
        // SAFETY: the caller's contract on `out`.
        let out = unsafe { arg_mut(out, "out") }?;
        *out = std::ptr::null_mut();
        // SAFETY: the caller's contract on `options`.
        let options = unsafe { arg_ref(options, "options") }?;
        *out = Box::into_raw(create(options)?);
        Ok(())
    })
}

/// One frame through the network and the planner.
///
/// # Safety
/// `engine` is NULL or a live engine from `ivmp_engine_create` not used by another thread
/// during the call; `frame` is NULL or a valid frame whose buffers are valid for their lengths;
/// `out_plan` is NULL or valid for a write; `maps_out` is NULL or valid for `maps_len` floats;
/// no output overlaps an input.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ivmp_engine_step(
    engine: *mut ivmp_engine,
    frame: *const ivmp_frame,
    out_plan: *mut ivmp_plan,
    maps_out: *mut f32,
    maps_len: usize,
) -> ivmp_status {
    guard("ivmp_engine_step", || {
        // SAFETY: the caller's contract on `engine`.
        let h = unsafe { arg_mut(engine, "engine") }?;
        h.check_usable()?;
        // SAFETY: the caller's contract on `frame`.
        let frame = unsafe { arg_ref(frame, "frame") }?;
        // SAFETY: the caller's contract on `out_plan`.
        let out_plan = unsafe { arg_mut(out_plan, "out_plan") }?;
        if maps_out.is_null() {
            if maps_len != 0 {
                return Err(invalid(format!(
                    "maps_out is NULL but maps_len is {maps_len} (pass NULL and 0 to skip the \
                     maps)"
                )));
            }
        } else {
            if !maps_out.is_aligned() {
                return Err(invalid(format!(
                    "maps_out is misaligned ({maps_out:p}, floats need 4)"
                )));
            }
            if maps_len < h.maps_len {
                return Err(bad_input(format!(
                    "maps_len is {maps_len}, the maps need {} floats (ivmp_engine_maps_len)",
                    h.maps_len
                )));
            }
        }
        h.with_poison(|h| {
            // SAFETY: the caller's contract on the frame's buffers; they are read only during
            // this call.
            let f = unsafe { frame_from_c(frame, (h.width, h.height), &mut h.route) }?;
            h.engine.step_into(&f, &mut h.out)?;
            let plan = plan_from_output(&h.out)?;
            if !maps_out.is_null() {
                let maps = &h.out.maps;
                if maps.len() != h.maps_len {
                    return Err(fail(
                        IVMP_ERR_INTERNAL,
                        format!(
                            "the engine returned {} map floats, not {}",
                            maps.len(),
                            h.maps_len
                        ),
                    ));
                }
                // SAFETY: maps_out is non-NULL, aligned and valid for maps_len >= maps.len()
                // floats (checked above, validity by contract) and does not overlap the
                // engine's own buffer.
                unsafe { std::ptr::copy_nonoverlapping(maps.as_ptr(), maps_out, maps.len()) };
            }
            *out_plan = plan;
            Ok(())
        })
    })
}

/// The floats `ivmp_engine_step` writes into `maps_out`.
///
/// # Safety
/// `engine` is NULL or a live engine; `out_len` is NULL or valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ivmp_engine_maps_len(
    engine: *const ivmp_engine,
    out_len: *mut usize,
) -> ivmp_status {
    guard("ivmp_engine_maps_len", || {
        // SAFETY: the caller's contract on `engine`.
        let h = unsafe { arg_ref(engine, "engine") }?;
        // SAFETY: the caller's contract on `out_len`.
        let out_len = unsafe { arg_mut(out_len, "out_len") }?;
        h.check_usable()?;
        *out_len = h.maps_len;
        Ok(())
    })
}

/// Forgets the temporal history.
///
/// # Safety
/// `engine` is NULL or a live engine not used by another thread during the call.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ivmp_engine_reset(engine: *mut ivmp_engine) -> ivmp_status {
    guard("ivmp_engine_reset", || {
        // SAFETY: the caller's contract on `engine`.
        let h = unsafe { arg_mut(engine, "engine") }?;
        h.check_usable()?;
        h.with_poison(|h| h.engine.reset());
        Ok(())
    })
}

/// Rebuilds the device and the network (after `IVMP_ERR_GPU`).
///
/// # Safety
/// `engine` is NULL or a live engine not used by another thread during the call.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ivmp_engine_recover(engine: *mut ivmp_engine) -> ivmp_status {
    guard("ivmp_engine_recover", || {
        // SAFETY: the caller's contract on `engine`.
        let h = unsafe { arg_mut(engine, "engine") }?;
        h.check_usable()?;
        h.with_poison(|h| h.engine.recover())?;
        Ok(())
    })
}

/// Frees an engine; NULL is a no-op.
///
/// # Safety
/// `engine` is NULL or a live engine from `ivmp_engine_create`, not used afterwards.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ivmp_engine_destroy(engine: *mut ivmp_engine) -> ivmp_status {
    guard("ivmp_engine_destroy", || {
        if engine.is_null() {
            return Ok(());
        }
        if !engine.is_aligned() {
            return Err(invalid(format!("engine is misaligned ({engine:p})")));
        }
        // SAFETY: a pointer from Box::into_raw in ivmp_engine_create, destroyed once (the
        // caller's contract).
        drop(unsafe { Box::from_raw(engine) });
        Ok(())
    })
}

/// This thread's last message; empty after a success; never NULL.
#[unsafe(no_mangle)]
pub extern "C" fn ivmp_last_error() -> *const c_char {
    // The CString lives in the thread-local until the next call on this thread replaces it.
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The library's version (static).
#[unsafe(no_mangle)]
pub extern "C" fn ivmp_version() -> *const c_char {
    const V: &CStr =
        match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
            Ok(v) => v,
            Err(_) => panic!("the version has a NUL inside"),
        };
    V.as_ptr()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The engine formats the reason with `{:?}` (engine.rs): every variant reads back to
    /// itself and lands in its C code and fields.
    #[test]
    fn every_fallback_reason_reads_back_from_the_engines_text() {
        let none = ivmp_fallback::default();
        let cases = [
            (
                FallbackReason::NonFiniteMaps { count: 7 },
                ivmp_fallback {
                    code: IVMP_FALLBACK_NON_FINITE_MAPS,
                    non_finite_count: 7,
                    ..none
                },
            ),
            (
                FallbackReason::NoFeasibleSample,
                ivmp_fallback {
                    code: IVMP_FALLBACK_NO_FEASIBLE_SAMPLE,
                    ..none
                },
            ),
            (
                FallbackReason::AllBlocked { p_block: 0.5 },
                ivmp_fallback {
                    code: IVMP_FALLBACK_ALL_BLOCKED,
                    p_block: 0.5,
                    ..none
                },
            ),
            (
                FallbackReason::CostAboveThreshold {
                    best: 61.25,
                    threshold: 60.0,
                },
                ivmp_fallback {
                    code: IVMP_FALLBACK_COST_ABOVE_THRESHOLD,
                    best_cost: 61.25,
                    threshold: 60.0,
                    ..none
                },
            ),
            (
                FallbackReason::CameraDropped {
                    camera: 4,
                    frames: 2,
                },
                ivmp_fallback {
                    code: IVMP_FALLBACK_CAMERA_DROPPED,
                    camera: 4,
                    frames: 2,
                    ..none
                },
            ),
        ];
        for (reason, c) in cases {
            assert_eq!(fallback_to_c(Some(reason)), c);
        }
        assert_eq!(fallback_to_c(None), none);
    }

    #[test]
    fn a_panic_becomes_an_internal_status_with_its_message() {
        let s = guard("f", || panic!("boom"));
        assert_eq!(s, IVMP_ERR_INTERNAL);
        // SAFETY: the pointer is this thread's last message, read before the next call.
        let msg = unsafe { CStr::from_ptr(ivmp_last_error()) }
            .to_str()
            .unwrap()
            .to_string();
        assert!(msg.starts_with("f: panic: boom"), "{msg}");
        assert_eq!(guard("f", || Ok(())), IVMP_OK);
        // SAFETY: as above.
        assert!(unsafe { CStr::from_ptr(ivmp_last_error()) }.is_empty());
    }
}
