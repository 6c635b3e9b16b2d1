//! Episode rules of the closed-loop benchmark on scripted drivers: a stop times out, a hard
//! turn leaves the road, driving blind into traffic collides; results are deterministic.

use ivmp::eval::drive::{Driver, Policy, episode_in};
use ivmp::model::config::ModelConfig;
use ivmp::plan::{State, Trajectory};
use ivmp::sim::WorldParams;
use ivmp::sim::town::TownFamily;

fn fixed(speed: f32, curvature: f32) -> Trajectory {
    let mut states = [State::default(); 10];
    let (mut x, mut y, mut h) = (0f32, 0f32, 0f32);
    for s in states.iter_mut() {
        let ds = speed * 0.5;
        h += curvature * ds;
        x += ds * h.cos();
        y += ds * h.sin();
        *s = State {
            x,
            y,
            heading: h,
            curvature,
            speed,
            accel: 0.0,
        };
    }
    Trajectory { states }
}

fn run(policy: Policy, seed: u64, density: f32) -> ivmp::eval::drive::EpisodeResult {
    let cfg = ModelConfig::small();
    let mut d = Driver::new(policy, &cfg, seed).unwrap();
    episode_in(
        &mut d,
        seed,
        WorldParams::new(seed, TownFamily::Grid, density),
    )
    .unwrap()
}

#[test]
fn a_car_that_stops_times_out() {
    let r = run(Policy::Fixed(Box::new(fixed(0.0, 0.0))), 3, 0.0);
    assert_eq!(r.reason, "timeout", "{r:?}");
    assert!(!r.success);
}

#[test]
fn a_hard_turn_leaves_the_road() {
    // To the right: the road edge (lane + shoulder) is nearer than the 4 m route deviation.
    let r = run(Policy::Fixed(Box::new(fixed(8.0, -0.25))), 3, 0.0);
    assert_eq!(r.reason, "off_road", "{r:?}");
}

#[test]
fn driving_blind_into_dense_traffic_collides_deterministically() {
    // Straight at 12 m/s ignoring everything; seeds picked so a collision comes before the
    // first turn. The same seed gives the same result twice.
    let mut found = None;
    for seed in 0..12u64 {
        let r = run(Policy::Fixed(Box::new(fixed(12.0, 0.0))), seed, 1.5);
        if r.reason == "collision" {
            found = Some((seed, r));
            break;
        }
    }
    let (seed, r) = found.expect("some seed collides");
    let again = run(Policy::Fixed(Box::new(fixed(12.0, 0.0))), seed, 1.5);
    assert_eq!(
        (r.reason.as_str(), r.seconds),
        (again.reason.as_str(), again.seconds)
    );
}
