//! Shared test helpers: one GPU context per test binary (lavapipe in CI).
#![allow(dead_code)]

use std::sync::OnceLock;

use ivmp::gpu::{Gpu, GpuOptions};

pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| {
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            // SAFETY: set before the first Vulkan instance exists; silences a loader warning.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir()) };
        }
        Gpu::new(&GpuOptions::default()).expect("a GPU adapter (install mesa-vulkan-drivers)")
    })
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
