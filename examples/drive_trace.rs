//! Traces a network variant driving one scripted scenario: every planning period (0.5 s) the
//! ego's arc length and speed, the plan's end point and end speed, its weighted cost terms and
//! the fallback's reason when the safe stop was driven. For the per-scenario failure analysis
//! (docs/scenarios.md).
//!
//! `cargo run --release --example drive_trace -- weights/ivmp-s.safetensors pedestrian-crossing 1004`
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use ivmp::eval::drive::{Driver, Policy};
use ivmp::sim::{Scenario, ScenarioKind};

fn main() -> anyhow::Result<()> {
    ivmp::cli::ensure_lp_threads();
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: drive_trace WEIGHTS SCENARIO SEED [seen|unseen]";
    let weights = args.get(1).ok_or_else(|| anyhow::anyhow!(usage))?;
    let name = args.get(2).ok_or_else(|| anyhow::anyhow!(usage))?;
    let kind = ScenarioKind::parse(name)
        .ok_or_else(|| anyhow::anyhow!("{name:?}: not a scenario ({usage})"))?;
    let seed: u64 = args.get(3).ok_or_else(|| anyhow::anyhow!(usage))?.parse()?;
    let towns = args.get(4).map_or("seen", |s| s.as_str());
    let w = ivmp::model::weights::Weights::load(std::path::Path::new(weights))?;
    let cfg = w.config.clone();
    let mut driver = Driver::new(Policy::Net(Box::new(Driver::engine(w)?)), &cfg, seed)?;
    let mut world = Scenario::world(kind, seed, ivmp::eval::drive::family(towns, seed))?;
    let sc = world.scenario.clone().expect("a scenario world");
    println!(
        "{kind} seed {seed}: goal at {:.1} m, event at {:.1} m, timeout {:.0} s",
        sc.goal_s, sc.event_s, sc.timeout
    );
    // As `drive_world`: one settling second, four history periods with the expert driving.
    driver.reset();
    world.step(1.0, None);
    for _ in 0..4 {
        driver.tick(&mut world, true)?;
    }
    println!("t s v | plan end x, end v | total route veh ped nd | max p | fallback");
    let mut t = 0.0f32;
    while t < sc.timeout {
        let tick = driver.tick(&mut world, false)?;
        t += 0.5;
        let out = tick.out.as_ref().expect("a network step");
        let end = out.plan.states[9];
        let e = &out.explanation;
        println!(
            "{t:5.1} {:6.1} {:4.1} | {:5.1} {:4.1} | {:6.2} {:6.2} {:5.2} {:5.2} {:5.2} | {:.3} | {}",
            world.ego.s,
            world.ego.state.speed,
            end.x,
            end.speed,
            e.total,
            e.route,
            e.vehicle,
            e.pedestrian,
            e.non_drivable,
            e.max_obstacle_p,
            out.fallback
                .as_ref()
                .map_or(String::new(), |f| format!("{f:?}"))
        );
        if tick.collided || tick.off_road {
            println!(
                "ended: {}",
                if tick.collided {
                    "collision"
                } else {
                    "off road"
                }
            );
            break;
        }
        if world
            .scenario
            .as_ref()
            .and_then(|s| s.success(&world.ego))
            .is_some()
        {
            println!("ended: success");
            break;
        }
    }
    Ok(())
}
