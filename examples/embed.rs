//! How a vehicle stack embeds ivmp: the stack opens its own wgpu device (as one that already
//! renders or computes on the GPU does) and hands it to the engine, then calls `step` per
//! camera frame and `reset` on a scene cut. Runs on seeded random weights unless
//! `--weights FILE` is given (pass trained weights).
//!
//! cargo run --release --example embed [-- --weights weights/ivmp-s.safetensors]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use ivmp::engine::{EgoMotion, Engine, EngineOptions, Frame};
use ivmp::geometry::Se2;
use ivmp::geometry::rig::Rig;
use ivmp::gpu::Gpu;
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp::plan::PlannerConfig;
use ivmp::plan::route::Route;

/// The host's own device: any adapter, opened with the adapter's limits (the large BEV
/// tensors need more than WebGPU's default binding size).
fn host_device() -> anyhow::Result<(wgpu::Adapter, wgpu::Device, wgpu::Queue)> {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        ..Default::default()
    }))?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("host device"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;
    Ok((adapter, device, queue))
}

fn main() -> anyhow::Result<()> {
    // lavapipe (the CPU Vulkan driver) renders on one thread unless told otherwise; the
    // library never sets the environment, so the host does, before any Vulkan instance.
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: first thing in main, no other thread exists yet.
        unsafe { std::env::set_var("LP_NUM_THREADS", n.to_string()) };
    }
    let args: Vec<String> = std::env::args().collect();
    let weights = match args.iter().position(|a| a == "--weights") {
        Some(i) => Weights::load(std::path::Path::new(&args[i + 1]))?,
        None => Weights::random(&ModelConfig::small(), Variant::Student, 1),
    };
    let cfg = weights.config.clone();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let (adapter, device, queue) = host_device()?;
    println!("host device on {}", adapter.get_info().name);
    let gpu = Gpu::from_wgpu(&adapter, &device, &queue)?;
    let mut engine = Engine::with_gpu(
        gpu,
        EngineOptions {
            gpu: Default::default(),
            weights: Some(weights),
            rig: Rig::nuscenes_like(w as u32, h as u32),
            image_width: w,
            image_height: h,
            planner: PlannerConfig::default(),
            profile: false,
            readback_timeout: Some(std::time::Duration::from_secs(5)),
        },
    )?;
    let route = Route::straight(3.5, 1, 0, 10.0);
    let images: Vec<Vec<u8>> = (0..6).map(|c| vec![(40 * c) as u8; w * h * 3]).collect();
    for k in 0..5 {
        let out = engine.step(&Frame {
            images: std::array::from_fn(|c| images[c].as_slice()),
            stamp: 0.5 * k as f64,
            ego_pose: Se2 {
                x: 4.0 * k as f32,
                y: 0.0,
                yaw: 0.0,
            },
            ego: EgoMotion::at_speed(8.0),
            route: &route,
        })?;
        let end = out.plan.states[9];
        println!(
            "frame {k}: plan ends at ({:.1}, {:.1}) m, cost {:.2} (route {:.2}, vehicle {:.2}, non-drivable {:.2}){} in {:.0} ms",
            end.x,
            end.y,
            out.explanation.total,
            out.explanation.route,
            out.explanation.vehicle,
            out.explanation.non_drivable,
            out.fallback
                .map(|r| format!(", FALLBACK {r:?}"))
                .unwrap_or_default(),
            out.wall_ms
        );
    }
    engine.reset();
    Ok(())
}
