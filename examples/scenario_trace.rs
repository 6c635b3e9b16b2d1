//! Traces a scripted scenario with the expert driving: every 0.5 s of world time, the ego's arc
//! length, speed and acceleration, whether the event has triggered, and each scripted agent's
//! position relative to the ego (world axes, m) and speed. For designing and checking scenarios.
//!
//! `cargo run --release --example scenario_trace -- cut-in 1007 [seen|unseen]`
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use ivmp::sim::{Scenario, ScenarioKind};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: scenario_trace SCENARIO SEED [seen|unseen]";
    let name = args.get(1).ok_or_else(|| anyhow::anyhow!(usage))?;
    let kind = ScenarioKind::parse(name)
        .ok_or_else(|| anyhow::anyhow!("{name:?}: not a scenario ({usage})"))?;
    let seed: u64 = args.get(2).ok_or_else(|| anyhow::anyhow!(usage))?.parse()?;
    let towns = args.get(3).map_or("seen", |s| s.as_str());
    let mut w = Scenario::world(kind, seed, ivmp::eval::drive::family(towns, seed))?;
    let sc = w.scenario.clone().expect("a scenario world");
    println!(
        "{kind} seed {seed}: {:?} town, goal at {:.1} m, event at {:.1} m",
        w.params.town.family, sc.goal_s, sc.event_s
    );
    for k in 0..(10.0 * (sc.timeout + 3.0)) as usize {
        w.step(0.1, None);
        if k % 5 == 4 {
            let agents: Vec<String> = w
                .scenario
                .as_ref()
                .map(|s| s.agents())
                .unwrap_or_default()
                .iter()
                .map(|a| {
                    format!(
                        "{}: ({:.1}, {:.1}) {:.1} m/s",
                        a.id,
                        a.x - w.ego.state.x,
                        a.y - w.ego.state.y,
                        a.speed
                    )
                })
                .collect();
            println!(
                "t {:5.1} s {:6.1} m v {:5.2} a {:5.2} triggered {:?} {agents:?}",
                w.time,
                w.ego.s,
                w.ego.state.speed,
                w.ego.state.accel,
                w.scenario.as_ref().and_then(|s| s.triggered_at)
            );
        }
        if w.ego.s >= sc.goal_s {
            println!("goal at {:.1} s", w.time);
            break;
        }
    }
    Ok(())
}
