//! The per-frame path allocates no large buffer: with a caller-owned `StepOutput`,
//! `Engine::step_into` reuses the maps' and runners-up' storage, and the images are packed
//! into the network's own scratch. A counting global allocator measures the bytes every
//! thread of the process allocates during a few streamed frames (the driver's and wgpu's
//! small per-submit allocations included).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use ivmp::engine::StepOutput;
use ivmp::model::config::ModelConfig;
use ivmp::plan::route::Route;

struct Counting;

static BYTES: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        BYTES.fetch_add(l.size() as u64, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        BYTES.fetch_add(new as u64, Ordering::Relaxed);
        unsafe { System.realloc(p, l, new) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn step_into_makes_no_large_allocation_per_frame() {
    let mut e = common::engine(4);
    let cfg = ModelConfig::small();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let mut rng = ivmp::util::Rng::new(9);
    let imgs: Vec<Vec<u8>> = (0..6)
        .map(|_| (0..w * h * 3).map(|_| rng.int(0, 255) as u8).collect())
        .collect();
    let route = Route::straight(3.5, 1, 1, 10.0);
    let frame = |k: usize| common::frame(&imgs, k, &route, w, h);
    let mut out = StepOutput::default();
    for k in 0..3 {
        e.step_into(&frame(k), &mut out).unwrap();
    }
    let maps_bytes = (out.maps.len() * 4) as u64;
    assert!(maps_bytes > 1 << 20, "the maps are megabytes: {maps_bytes}");
    let frames = 5u64;
    let b0 = BYTES.load(Ordering::Relaxed);
    for k in 3..3 + frames as usize {
        e.step_into(&frame(k), &mut out).unwrap();
    }
    let per_frame = (BYTES.load(Ordering::Relaxed) - b0) / frames;
    // What `step` allocates for comparison: a fresh output every frame.
    let b1 = BYTES.load(Ordering::Relaxed);
    let fresh = e.step(&frame(3 + frames as usize)).unwrap();
    let step_bytes = BYTES.load(Ordering::Relaxed) - b1;
    assert_eq!(fresh.maps.len(), out.maps.len());
    assert!(
        step_bytes >= maps_bytes,
        "step allocates its maps ({step_bytes} B, maps {maps_bytes} B)"
    );
    assert!(
        per_frame < maps_bytes / 16,
        "step_into allocated {per_frame} B per frame (maps are {maps_bytes} B)"
    );
    eprintln!("step_into: {per_frame} B allocated per frame; step: {step_bytes} B");
}
