//! `ivmp bench soak`: drives the synthetic world for N frames through the whole pipeline (world
//! render -> Engine::step -> controller), episode after episode, and reports frame times
//! (median, p99), resident memory (after warm-up, peak, final), GPU buffer bytes, errors and the
//! hash of every frame's outputs (maps and plan bits), for leak and determinism checks.

use std::io::Write;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::eval::drive::{self, Driver, MAX_DEVIATION, Policy, TIMEOUT};
use crate::model::weights::Weights;
use crate::sim::{World, WorldParams};
use crate::util::Fnv;

/// Frame at which resident memory is taken as the post-warm-up baseline.
pub const WARMUP_FRAMES: usize = 1000;

#[derive(Clone, Debug, Serialize)]
pub struct SoakReport {
    pub adapter: String,
    pub weights_hash: String,
    pub frames: usize,
    pub episodes: usize,
    pub errors: usize,
    pub first_error: Option<String>,
    /// `Engine::step` wall time (network + planner, one submit).
    pub median_ms: f64,
    pub p99_ms: f64,
    /// Whole tick: world render + step + controller.
    pub median_tick_ms: f64,
    /// Resident set (KiB) after frame `min(WARMUP_FRAMES, frames)`, at the end, and the peak.
    pub rss_after_warmup_kib: u64,
    pub rss_final_kib: u64,
    pub rss_peak_kib: u64,
    /// (final - after warm-up) / after warm-up, in percent.
    pub rss_growth_percent: f64,
    /// Resident set between episodes (the last world dropped, the next not built): the first
    /// boundary after `WARMUP_FRAMES` and the one after the last frame. They leave out the
    /// current town and its traffic, but not pages the allocator kept after freeing them.
    pub rss_between_episodes_warm_kib: u64,
    pub rss_between_episodes_final_kib: u64,
    pub rss_between_episodes_growth_percent: f64,
    /// The resident set at the same two boundaries right after `trim_heap` has handed the
    /// allocator's free pages back to the kernel: what the process really holds there. The
    /// raw figures are read before each trim; the per-frame figures after the first boundary
    /// follow one trim (which may lower them by a few MB).
    /// `None` with `trim` off (`--no-trim`): the per-frame figures then follow no trim at all.
    pub rss_trimmed_between_episodes_warm_kib: Option<u64>,
    pub rss_trimmed_between_episodes_final_kib: Option<u64>,
    pub rss_trimmed_between_episodes_growth_percent: Option<f64>,
    /// Live heap bytes (`heap_live_bytes`) at the same two episode boundaries: the leak check.
    pub heap_between_episodes_warm_bytes: Option<u64>,
    pub heap_between_episodes_final_bytes: Option<u64>,
    pub gpu_buffer_bytes: u64,
    /// Hash of the last frame's maps and plan.
    pub last_hash: String,
    pub fallbacks: usize,
}

/// (VmRSS, VmHWM) in KiB from /proc/self/status; zeros where there is no procfs.
pub fn rss_kib() -> (u64, u64) {
    let Ok(s) = std::fs::read_to_string("/proc/self/status") else {
        return (0, 0);
    };
    let field = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Bytes the allocator has handed out and not had back (glibc `mallinfo2`: `uordblks` +
/// `hblkhd`), or `None` off glibc. Unlike the resident set this falls when memory is freed, so
/// it tells a leak from pages the allocator keeps.
pub fn heap_live_bytes() -> Option<u64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        #[repr(C)]
        struct Mallinfo2 {
            arena: usize,
            ordblks: usize,
            smblks: usize,
            hblks: usize,
            hblkhd: usize,
            usmblks: usize,
            fsmblks: usize,
            uordblks: usize,
            fordblks: usize,
            keepcost: usize,
        }
        unsafe extern "C" {
            fn mallinfo2() -> Mallinfo2;
        }
        // SAFETY: glibc's mallinfo2 takes no arguments and returns the struct by value.
        let m = unsafe { mallinfo2() };
        Some((m.uordblks + m.hblkhd) as u64)
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        None
    }
}

/// Hands the allocator's free pages back to the kernel (glibc `malloc_trim(0)`, every arena);
/// false off glibc. Resident memory read after it counts what is held, not what was once used.
pub fn trim_heap() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> i32;
        }
        // SAFETY: glibc's malloc_trim only releases free memory; it takes a padding in bytes.
        unsafe { malloc_trim(0) };
        true
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// (resident KiB, resident KiB after `trim_heap` if `trim`, live heap bytes) at an episode
/// boundary.
fn boundary_sample(trim: bool) -> (u64, Option<u64>, Option<u64>) {
    let rss = rss_kib().0;
    let heap = heap_live_bytes();
    let trimmed = (trim && trim_heap()).then(|| rss_kib().0);
    (rss, trimmed, heap)
}

fn growth_percent(from: u64, to: u64) -> f64 {
    if from == 0 {
        return f64::NAN;
    }
    (to as f64 - from as f64) / from as f64 * 100.0
}

/// Hash of one frame's outputs: the maps' and the plan's bits.
pub fn frame_hash(out: &crate::engine::StepOutput) -> u64 {
    let mut h = Fnv::default();
    h.write_f32(&out.maps);
    for s in &out.plan.states {
        h.write_f32(&s.to_array());
    }
    if let Some(r) = &out.fallback {
        h.write(format!("{r:?}").as_bytes());
    }
    h.0
}

/// Runs `frames` frames; `hashes` receives one `frame hash` line per frame. With `trim` the
/// two episode-boundary samples also read resident memory after `trim_heap`.
pub fn run(
    gpu: crate::gpu::GpuOptions,
    weights: Weights,
    frames: usize,
    seed: u64,
    trim: bool,
    mut hashes: Option<&mut dyn Write>,
    mut progress: impl FnMut(usize),
) -> Result<SoakReport> {
    let cfg = weights.config.clone();
    let weights_hash = format!("{:016x}", weights.hash());
    let engine = Driver::engine_on(weights, gpu, false)?;
    let adapter = engine.gpu().info.name.clone();
    let mut driver = Driver::new(Policy::Net(Box::new(engine)), &cfg, seed)?;
    let (mut step_ms, mut tick_ms) = (Vec::with_capacity(frames), Vec::with_capacity(frames));
    let (mut errors, mut first_error, mut fallbacks) = (0usize, None, 0usize);
    let (mut episodes, mut n) = (0usize, 0usize);
    let (mut rss_warm, mut rss_max, mut last_hash) = (0u64, 0u64, 0u64);
    let mut boundary_warm = None;
    while n < frames {
        if boundary_warm.is_none() && n >= WARMUP_FRAMES.min(frames) {
            boundary_warm = Some(boundary_sample(trim));
        }
        let params = WorldParams::new(
            seed + episodes as u64,
            drive::family("seen", episodes as u64),
            0.6,
        );
        let mut world = World::new(params);
        driver.reset();
        world.step(1.0, None);
        episodes += 1;
        let mut t_sim = 0f32;
        // Expert-driven history frames first, then the planner drives (as `ivmp drive`).
        let mut k = 0usize;
        while n < frames {
            let expert = k < 4;
            k += 1;
            let t0 = std::time::Instant::now();
            let tick = match driver.tick(&mut world, expert) {
                Ok(t) => t,
                Err(e) => {
                    errors += 1;
                    first_error.get_or_insert_with(|| e.to_string());
                    n += 1;
                    break;
                }
            };
            tick_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            n += 1;
            if let Some(out) = &tick.out {
                step_ms.push(out.wall_ms);
                fallbacks += out.fallback.is_some() as usize;
                last_hash = frame_hash(out);
                if let Some(w) = hashes.as_mut() {
                    writeln!(w, "{n} {last_hash:016x}").map_err(|e| Error::Io {
                        path: "soak hashes".into(),
                        source: e,
                    })?;
                }
            }
            let rss = rss_kib().0;
            rss_max = rss_max.max(rss);
            if n == WARMUP_FRAMES.min(frames) {
                rss_warm = rss;
            }
            progress(n);
            if expert {
                continue;
            }
            t_sim += drive::PLAN_DT;
            if tick.collided
                || tick.off_road
                || tick.deviation > MAX_DEVIATION
                || drive::goal_reached(&world)
                || t_sim >= TIMEOUT
            {
                break;
            }
        }
    }
    // Every world is dropped here: the between-episodes figure after the last frame.
    let rss_peak = rss_kib().1;
    let last = boundary_sample(trim);
    let (rss_final, trimmed_final, heap_final) = last;
    let (boundary_warm, trimmed_warm, heap_warm) = boundary_warm.unwrap_or(last);
    let gpu_buffer_bytes = match &driver.policy {
        Policy::Net(e) => e.gpu_bytes(),
        _ => 0,
    };
    Ok(SoakReport {
        adapter,
        weights_hash,
        frames: n,
        episodes,
        errors,
        first_error,
        median_ms: crate::util::median(&step_ms),
        p99_ms: crate::util::percentile(&step_ms, 0.99),
        median_tick_ms: crate::util::median(&tick_ms),
        rss_after_warmup_kib: rss_warm,
        rss_final_kib: rss_final,
        rss_peak_kib: rss_peak.max(rss_max),
        rss_growth_percent: growth_percent(rss_warm, rss_final),
        rss_between_episodes_warm_kib: boundary_warm,
        rss_between_episodes_final_kib: rss_final,
        rss_between_episodes_growth_percent: growth_percent(boundary_warm, rss_final),
        rss_trimmed_between_episodes_warm_kib: trimmed_warm,
        rss_trimmed_between_episodes_final_kib: trimmed_final,
        rss_trimmed_between_episodes_growth_percent: trimmed_warm
            .zip(trimmed_final)
            .map(|(a, b)| growth_percent(a, b)),
        heap_between_episodes_warm_bytes: heap_warm,
        heap_between_episodes_final_bytes: heap_final,
        gpu_buffer_bytes,
        last_hash: format!("{last_hash:016x}"),
        fallbacks,
    })
}
