//! Shared test helpers: one GPU context per test binary (lavapipe in CI).
#![allow(dead_code)]

use std::sync::OnceLock;

use ivmp::gpu::{Gpu, GpuOptions};

pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| {
        lavapipe_env();
        Gpu::new(&GpuOptions::default()).expect("a GPU adapter (install mesa-vulkan-drivers)")
    })
}

/// What the CLI does at start (the library never touches the environment): lavapipe on all
/// cores (it renders on one thread without LP_NUM_THREADS) and no Vulkan loader warning.
pub fn lavapipe_env() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(ivmp::cli::ensure_lp_threads);
}

/// Asserts |a - b| <= atol + rtol * |b| elementwise with a helpful message.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let (max, ok) = ivmp::ops::compare(got, want, atol, rtol);
    if !ok {
        let i = got
            .iter()
            .zip(want)
            .position(|(a, b)| (a - b).is_nan() || (a - b).abs() > atol + rtol * b.abs())
            .unwrap();
        panic!(
            "{what}: max abs err {max}, first bad index {i}: got {} want {} (atol {atol}, rtol {rtol})",
            got[i], want[i]
        );
    }
}

/// An engine on the small config with seeded random student weights.
pub fn engine(seed: u64) -> ivmp::engine::Engine {
    lavapipe_env();
    ivmp::engine::Engine::new(options(seed)).unwrap()
}

/// The options of [`engine`]: the small config at its own image size, seeded random student
/// weights, the default planner, no profiling, no readback deadline.
pub fn options(seed: u64) -> ivmp::engine::EngineOptions {
    let cfg = ivmp::model::config::ModelConfig::small();
    ivmp::engine::EngineOptions {
        gpu: Default::default(),
        weights: Some(ivmp::model::weights::Weights::random(
            &cfg,
            ivmp::model::arch::Variant::Student,
            seed,
        )),
        rig: ivmp::geometry::rig::Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32),
        image_width: cfg.image_w,
        image_height: cfg.image_h,
        planner: ivmp::plan::PlannerConfig::default(),
        profile: false,
        readback_timeout: None,
    }
}

/// Frame `k` of a straight drive at 8 m/s (4 m and 0.5 s per frame) with the same images.
pub fn frame<'a>(
    imgs: &'a [Vec<u8>],
    k: usize,
    route: &'a ivmp::plan::route::Route,
    w: usize,
    h: usize,
) -> ivmp::engine::Frame<'a> {
    let _ = (w, h); // the engine knows its image size (EngineOptions)
    ivmp::engine::Frame {
        images: std::array::from_fn(|c| imgs[c].as_slice()),
        stamp: k as f64 * 0.5,
        ego_pose: ivmp::geometry::Se2 {
            x: k as f32 * 4.0,
            y: 0.0,
            yaw: 0.0,
        },
        ego: ivmp::engine::EgoMotion::at_speed(8.0),
        route,
    }
}
