//! Integration tests of the synthetic world, its labels, renderer and data set (release mode).

use ivmp::sim::{TownFamily, World, WorldParams};

fn families() -> [TownFamily; 4] {
    [
        TownFamily::Grid,
        TownFamily::Suburb,
        TownFamily::Downtown,
        TownFamily::Unseen,
    ]
}

/// 100 seeded episodes of the expert without rendering: never off the drivable area, never
/// in contact with another agent.
#[test]
fn expert_never_collides_or_leaves_the_road() {
    let mut total_dist = 0.0;
    let mut stopped = 0;
    for ep in 0..100u64 {
        let fam = families()[(ep % 4) as usize];
        let mut p = WorldParams::new(1000 + ep, fam, 0.5 + (ep % 3) as f32 * 0.3);
        p.route_length = 300.0;
        let mut w = World::new(p);
        let x0 = w.ego_state();
        let mut dist = 0.0;
        for step in 0..300 {
            let before = w.ego_state();
            w.step(0.1, None);
            let after = w.ego_state();
            dist += ((after.x - before.x).powi(2) + (after.y - before.y).powi(2)).sqrt();
            assert!(
                !w.ego_off_road(),
                "episode {ep} ({fam:?}) step {step}: ego off road at {after:?}"
            );
            if let Some(id) = w.ego_collision() {
                panic!(
                    "episode {ep} ({fam:?}) step {step}: ego collides with agent {id} at {after:?}"
                );
            }
            if w.goal_reached() {
                break;
            }
        }
        let _ = x0;
        if dist < 20.0 {
            stopped += 1;
        }
        total_dist += dist;
    }
    eprintln!("expert: {total_dist:.0} m over 100 episodes, {stopped} episodes moved < 20 m");
    assert!(
        total_dist > 100.0 * 100.0,
        "the expert barely drives: {total_dist} m"
    );
    assert!(stopped < 15, "{stopped} episodes nearly stood still");
}

/// No two agents (or an agent and the ego) overlap at any recorded frame.
#[test]
fn agents_do_not_overlap() {
    for seed in 0..12u64 {
        let fam = families()[(seed % 4) as usize];
        let mut w = World::new(WorldParams::new(50 + seed, fam, 1.0));
        for frame in 0..40 {
            let s = w.snapshot();
            let mut all = s.agents.clone();
            all.push(s.ego_agent());
            for i in 0..all.len() {
                for j in i + 1..all.len() {
                    assert!(
                        !all[i].overlaps(&all[j], 0.0),
                        "seed {seed} frame {frame}: agents {} and {} overlap: {:?} {:?}",
                        all[i].id,
                        all[j].id,
                        all[i],
                        all[j]
                    );
                }
            }
            w.step(0.5, None);
        }
    }
}
