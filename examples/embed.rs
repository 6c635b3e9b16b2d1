//! How a vehicle stack embeds ivmp: one `Engine`, `step` per camera frame, `reset` on a scene
//! cut. Runs on seeded random weights unless `--weights FILE` is given (pass trained weights).
//!
//! cargo run --release --example embed [-- --weights weights/ivmp-s.safetensors]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use ivmp::engine::{Engine, EngineOptions, Frame};
use ivmp::geometry::Se2;
use ivmp::geometry::rig::Rig;
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp::plan::route::Route;
use ivmp::plan::{PlannerConfig, State};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let weights = match args.iter().position(|a| a == "--weights") {
        Some(i) => Weights::load(std::path::Path::new(&args[i + 1]))?,
        None => Weights::random(&ModelConfig::small(), Variant::Student, 1),
    };
    let cfg = weights.config.clone();
    let (w, h) = (cfg.image_w, cfg.image_h);
    let mut engine = Engine::new(EngineOptions {
        gpu: Default::default(),
        weights: Some(weights),
        rig: Rig::nuscenes_like(w as u32, h as u32),
        image_width: w,
        image_height: h,
        planner: PlannerConfig::default(),
        profile: false,
    })?;
    let route = Route::straight(3.5, 1, 0, 10.0);
    let images: Vec<Vec<u8>> = (0..6).map(|c| vec![(40 * c) as u8; w * h * 3]).collect();
    for k in 0..5 {
        let out = engine.step(&Frame {
            images: std::array::from_fn(|c| images[c].as_slice()),
            width: w,
            height: h,
            stamp: 0.5 * k as f64,
            ego_pose: Se2 {
                x: 4.0 * k as f32,
                y: 0.0,
                yaw: 0.0,
            },
            ego_state: State::at_speed(8.0),
            route: &route,
            flow: None,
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
                .map(|r| format!(", FALLBACK {r}"))
                .unwrap_or_default(),
            out.wall_ms
        );
    }
    engine.reset();
    Ok(())
}
