//! Closed-loop driving in the synthetic world (`ivmp drive`, and the loop under `ivmp demo`):
//! every 0.5 s the cameras are rendered, the network + planner plan through the `Engine` (or a
//! baseline plans), and the controller tracks the plan at its rate while traffic reacts.
//! An episode succeeds when the goal (`GOAL_DISTANCE` along the route) is reached before the
//! timeout with no collision, no off-road and no route deviation above `MAX_DEVIATION`; the right-lane rate is the share of
//! ticks within half a lane of the route's lane centre (a lane of the route's direction).

use serde::{Deserialize, Serialize};

use crate::engine::{EgoMotion, Engine, EngineOptions, Frame, StepOutput};
use crate::error::{Error, Result};
use crate::geometry::Se2;
use crate::geometry::rig::Rig;
use crate::model::weights::Weights;
use crate::plan::controller::{Bicycle, Controller, ControllerConfig, Reference, Vehicle};
use crate::plan::route::Route;
use crate::plan::{PlannerConfig, State, Trajectory};
use crate::sim::render::{CameraFrame, Environment};
use crate::sim::town::{LANE_W, TownFamily};
use crate::sim::{EgoControl, Snapshot, World, WorldParams};

/// Route deviation that ends an episode as failed (m from the route polyline).
pub const MAX_DEVIATION: f32 = 4.0;
/// Episode timeout (simulated seconds after the 2 s history).
pub const TIMEOUT: f32 = 40.0;
/// The goal: this far along the route from the start (m). The world's route runs on past it
/// (the planner always has a route ahead), and the expert reaches it well inside `TIMEOUT`
/// (its success rate is a row of the benchmark).
pub const GOAL_DISTANCE: f32 = 100.0;

/// Whether the ego has driven `GOAL_DISTANCE` along its route (or reached the route's end).
pub fn goal_reached(world: &World) -> bool {
    world.ego.s >= GOAL_DISTANCE || world.goal_reached()
}
/// Planning period (s).
pub const PLAN_DT: f32 = 0.5;

/// Who plans.
pub enum Policy {
    /// A network through the Engine (student, teacher, student-nd; IL tracks its regression).
    Net(Box<Engine>),
    /// Keep the current speed and heading: a straight constant-velocity trajectory.
    ConstantVelocity,
    /// Track the same ego-frame trajectory every period (scripted tests of the episode rules).
    Fixed(Box<Trajectory>),
    /// The world's privileged expert drives (it sees every agent): the benchmark's upper bound
    /// and the check that its goal can be reached in time.
    Expert,
}

/// Perceive -> plan -> track, 0.5 s per call.
pub struct Driver {
    pub policy: Policy,
    rig: Rig,
    env: Environment,
    controller: Controller,
    threads: usize,
    prev: Option<Snapshot>,
}

/// What one planning step saw and did.
pub struct Tick {
    /// The six rendered cameras (empty for the baselines, which plan without them).
    pub frames: Vec<CameraFrame>,
    pub out: Option<StepOutput>,
    pub route_ego: Vec<[f32; 2]>,
    pub collided: bool,
    pub off_road: bool,
    pub in_route_lane: usize,
    pub ticks: usize,
    pub deviation: f32,
}

fn to_ego(pose: &Se2, pts: &[glam::Vec2]) -> Vec<[f32; 2]> {
    let inv = pose.inverse();
    pts.iter().map(|p| inv.apply([p.x, p.y])).collect()
}

fn dist_to_polyline(p: [f32; 2], line: &[glam::Vec2]) -> f32 {
    line.iter()
        .map(|q| ((q.x - p[0]).powi(2) + (q.y - p[1]).powi(2)).sqrt())
        .fold(f32::INFINITY, f32::min)
}

impl Driver {
    pub fn new(
        policy: Policy,
        weights_cfg: &crate::model::config::ModelConfig,
        seed: u64,
    ) -> Result<Driver> {
        Ok(Driver {
            policy,
            rig: Rig::nuscenes_like(weights_cfg.image_w as u32, weights_cfg.image_h as u32),
            env: Environment::sample(seed),
            controller: Controller::new(ControllerConfig::default(), Bicycle::default())?,
            threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            prev: None,
        })
    }

    /// A network policy from weights (the engine is built once and reused across episodes).
    pub fn engine(weights: Weights) -> Result<Engine> {
        Self::engine_on(weights, Default::default(), false)
    }

    /// The same on a chosen adapter.
    /// An engine for `weights` (their config's image size and rig); `profile` turns on
    /// per-node GPU timestamps (one compute pass per node).
    pub fn engine_on(
        weights: Weights,
        gpu: crate::gpu::GpuOptions,
        profile: bool,
    ) -> Result<Engine> {
        let cfg = weights.config.clone();
        Engine::new(EngineOptions {
            gpu,
            weights: Some(weights),
            rig: Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32),
            image_width: cfg.image_w,
            image_height: cfg.image_h,
            planner: PlannerConfig::default(),
            profile,
            readback_timeout: None,
        })
    }

    /// Starts an episode (clears the network's history).
    pub fn reset(&mut self) {
        self.prev = None;
        if let Policy::Net(e) = &mut self.policy {
            e.reset();
        }
    }

    /// One planning period. With `expert` the world's expert drives (history frames) but the
    /// network still sees the frame.
    pub fn tick(&mut self, world: &mut World, expert: bool) -> Result<Tick> {
        // Baselines plan without cameras: rendering for them would only cost time.
        let frames = match self.policy {
            Policy::Net(_) => world.render(&self.rig, self.prev.as_ref(), &self.env, self.threads),
            _ => Vec::new(),
        };
        let pose = world.ego_pose();
        let es = world.ego_state();
        let route_ego = to_ego(&pose, &world.route_ahead(1.0, 80.0));
        let route = Route {
            centre: if route_ego.len() >= 2 {
                route_ego.clone()
            } else {
                vec![[0.0, 0.0], [50.0, 0.0]]
            },
            lane_width: LANE_W,
            lanes_left: 0,
            lanes_right: 0,
            speed: 8.0,
        };
        let ego = es.in_own_frame();
        let (out, plan) = match &mut self.policy {
            Policy::Net(engine) => {
                let out = engine.step(&Frame {
                    images: std::array::from_fn(|c| frames[c].rgb.as_slice()),
                    stamp: world.time,
                    ego_pose: pose,
                    ego: EgoMotion {
                        curvature: ego.curvature,
                        speed: ego.speed,
                        accel: ego.accel,
                    },
                    route: &route,
                })?;
                // IL drives its regressed trajectory with the same controller.
                let plan = out.il.unwrap_or(out.plan);
                (Some(out), Some(plan))
            }
            Policy::Fixed(traj) => (None, Some(**traj)),
            // The world's expert drives itself: there is no plan to track.
            Policy::Expert => (None, None),
            Policy::ConstantVelocity => {
                let v = es.speed;
                let states = std::array::from_fn(|k| State {
                    x: v * PLAN_DT * (k + 1) as f32,
                    speed: v,
                    ..State::default()
                });
                (None, Some(Trajectory { states }))
            }
        };
        self.prev = Some(world.snapshot());
        let mut t = Tick {
            frames,
            out,
            route_ego,
            collided: false,
            off_road: false,
            in_route_lane: 0,
            ticks: 0,
            deviation: 0.0,
        };
        if expert {
            world.step(PLAN_DT, None);
            return Ok(t);
        }
        let reference = plan.map(|p| Reference::from_plan(&ego, &p));
        self.controller.reset();
        let n = (PLAN_DT * self.controller.cfg.rate_hz).round() as usize;
        for i in 0..n {
            let control = reference.as_ref().map(|reference| {
                let p = world.ego_pose();
                let rel = pose.inverse().compose(&p);
                let v = Vehicle {
                    x: rel.x,
                    y: rel.y,
                    heading: rel.yaw,
                    speed: world.ego_state().speed,
                    steer: 0.0,
                };
                let cmd = self
                    .controller
                    .command(&v, reference, i as f32 * self.controller.dt());
                EgoControl {
                    accel: cmd.accel,
                    curvature: cmd.steer.tan() / self.controller.vehicle.wheelbase,
                }
            });
            world.step(self.controller.dt(), control);
            t.collided |= world.ego_collision().is_some();
            t.off_road |= world.ego_off_road();
            let now = world.ego_pose();
            let d = dist_to_polyline([now.x, now.y], world.route_polyline());
            t.deviation = t.deviation.max(d);
            t.in_route_lane += (d <= 0.5 * LANE_W) as usize;
            t.ticks += 1;
        }
        Ok(t)
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub family: String,
    pub success: bool,
    /// "goal", "collision", "off_road", "route_deviation", "timeout".
    pub reason: String,
    pub seconds: f32,
    pub right_lane_rate: f32,
}

/// The seeded town family of episode `i` (seen families rotate; unseen is one family).
pub fn family(towns: &str, i: u64) -> TownFamily {
    if towns == "unseen" {
        TownFamily::Unseen
    } else {
        TownFamily::SEEN[(i % 3) as usize]
    }
}

/// Runs one episode to its end.
pub fn episode(driver: &mut Driver, seed: u64, family: TownFamily) -> Result<EpisodeResult> {
    episode_in(driver, seed, WorldParams::new(seed, family, 0.6))
}

/// Runs one episode in a world with explicit parameters.
pub fn episode_in(driver: &mut Driver, seed: u64, params: WorldParams) -> Result<EpisodeResult> {
    let family = params.town.family;
    let mut world = World::new(params);
    driver.reset();
    world.step(1.0, None);
    for _ in 0..4 {
        driver.tick(&mut world, true)?;
    }
    let (mut t_sim, mut in_lane, mut ticks) = (0f32, 0usize, 0usize);
    let reason = loop {
        let t = driver.tick(&mut world, false)?;
        t_sim += PLAN_DT;
        in_lane += t.in_route_lane;
        ticks += t.ticks;
        if t.collided {
            break "collision";
        }
        if t.off_road {
            break "off_road";
        }
        if t.deviation > MAX_DEVIATION {
            break "route_deviation";
        }
        if goal_reached(&world) {
            break "goal";
        }
        if t_sim >= TIMEOUT {
            break "timeout";
        }
    };
    Ok(EpisodeResult {
        seed,
        family: format!("{family:?}"),
        success: reason == "goal",
        reason: reason.into(),
        seconds: t_sim,
        right_lane_rate: in_lane as f32 / ticks.max(1) as f32,
    })
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct DriveReport {
    pub variant: String,
    pub towns: String,
    pub episodes: usize,
    pub success_rate: f32,
    pub right_lane_rate: f32,
    pub failures: std::collections::BTreeMap<String, usize>,
    pub results: Vec<EpisodeResult>,
}

impl DriveReport {
    pub fn from_results(variant: &str, towns: &str, results: Vec<EpisodeResult>) -> DriveReport {
        let n = results.len().max(1) as f32;
        let mut failures = std::collections::BTreeMap::new();
        for r in results.iter().filter(|r| !r.success) {
            *failures.entry(r.reason.clone()).or_insert(0) += 1;
        }
        DriveReport {
            variant: variant.into(),
            towns: towns.into(),
            episodes: results.len(),
            success_rate: results.iter().filter(|r| r.success).count() as f32 / n,
            right_lane_rate: results.iter().map(|r| r.right_lane_rate).sum::<f32>() / n,
            failures,
            results,
        }
    }

    /// Combines shards of the same variant and towns (`ivmp drive merge`). Shards of different
    /// variants or towns, or two shards that disagree on one seed's episode, are an error: a
    /// merged report must describe one benchmark.
    pub fn merge(parts: Vec<DriveReport>) -> Result<DriveReport> {
        let Some(first) = parts.first() else {
            return Err(Error::param("drive merge", "no shard reports given"));
        };
        let (variant, towns) = (first.variant.clone(), first.towns.clone());
        if let Some(p) = parts
            .iter()
            .find(|p| p.variant != variant || p.towns != towns)
        {
            return Err(Error::param(
                "drive merge",
                format!(
                    "shards of different benchmarks: {variant:?} in {towns:?} towns and {:?} in {:?} towns",
                    p.variant, p.towns
                ),
            ));
        }
        let mut all: Vec<EpisodeResult> = parts.into_iter().flat_map(|p| p.results).collect();
        all.sort_by_key(|r| r.seed);
        if let Some(w) = all
            .windows(2)
            .find(|w| w[0].seed == w[1].seed && w[0] != w[1])
        {
            return Err(Error::param(
                "drive merge",
                format!(
                    "two shards disagree on episode seed {}: {:?} vs {:?}",
                    w[0].seed, w[0].reason, w[1].reason
                ),
            ));
        }
        all.dedup_by_key(|r| r.seed);
        Ok(DriveReport::from_results(&variant, &towns, all))
    }
}

/// Episodes `shard.0` of every `shard.1` among `0..episodes`, seeds `seed + i`.
pub fn run(
    driver: &mut Driver,
    variant: &str,
    towns: &str,
    episodes: usize,
    seed: u64,
    shard: (usize, usize),
) -> Result<DriveReport> {
    let mut results = Vec::new();
    for i in (0..episodes).filter(|i| i % shard.1 == shard.0) {
        let s = seed + i as u64;
        results.push(episode(driver, s, family(towns, s))?);
    }
    Ok(DriveReport::from_results(variant, towns, results))
}
