//! Closed-loop driving in the synthetic world (`ivmp drive`, and the loop under `ivmp demo`):
//! every 0.5 s the cameras are rendered, the network + planner plan through the `Engine` (or a
//! baseline plans), and the controller tracks the plan at its rate while traffic reacts.
//! An episode succeeds when the goal (`GOAL_DISTANCE` along the route) is reached before the
//! timeout with no collision, no off-road and no route deviation above `MAX_DEVIATION`; the right-lane rate is the share of
//! ticks within half a lane of the route's lane centre (a lane of the route's direction).
//! Scripted scenarios (`sim::scenario`) run through the same loop with their own world, goal,
//! lighting and success rule (`run_scenario`). Every episode also reports the minimum
//! time-to-collision and distance to any agent, the hard-brake count and the fallbacks.

use serde::{Deserialize, Serialize};

use crate::engine::{EgoMotion, Engine, EngineOptions, Frame, StepOutput};
use crate::error::{Error, Result};
use crate::geometry::Se2;
use crate::geometry::rig::Rig;
use crate::model::weights::Weights;
use crate::plan::controller::{Bicycle, Controller, ControllerConfig, Reference, Vehicle};
use crate::plan::route::Route;
use crate::plan::{PlannerConfig, State, Trajectory};
use crate::sim::agents::{footprint_distance, time_to_collision};
use crate::sim::render::{CameraFrame, Environment};
use crate::sim::town::{LANE_W, TownFamily};
use crate::sim::{EgoControl, ScenarioKind, Snapshot, World, WorldParams};

/// Route deviation that ends an episode as failed (m from the route polyline).
pub const MAX_DEVIATION: f32 = 4.0;
/// Episode timeout (simulated seconds after the 2 s history).
pub const TIMEOUT: f32 = crate::sim::scenario::ROUTE_TIMEOUT;
/// The goal: this far along the route from the start (m). The world's route runs on past it
/// (the planner always has a route ahead), and the expert reaches it well inside `TIMEOUT`
/// (its success rate is a row of the benchmark).
pub const GOAL_DISTANCE: f32 = crate::sim::scenario::ROUTE_GOAL_DISTANCE;
/// A deceleration above this is a hard brake (m/s^2, about 0.4 g).
pub const HARD_BRAKE: f32 = 4.0;
/// Time-to-collision horizon (s) and the range of agents it is computed for (m).
pub const TTC_HORIZON: f32 = 5.0;
const TTC_RANGE: f32 = 40.0;

/// Whether the ego has driven to its goal along the route (`GOAL_DISTANCE`, or the scenario's
/// goal), or reached the route's end.
pub fn goal_reached(world: &World) -> bool {
    let goal = world.scenario.as_ref().map_or(GOAL_DISTANCE, |s| s.goal_s);
    world.ego.s >= goal || world.goal_reached()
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
    /// The network's output grid (labels of critical moments are sampled on it).
    grid: crate::geometry::BevGrid,
    prev: Option<Snapshot>,
    /// Whether the ego was braking harder than `HARD_BRAKE` at the last control step.
    braking: bool,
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
    /// Minimum over the control steps of the time to collision with any agent (s).
    pub min_ttc: Option<f32>,
    /// Minimum footprint distance to any agent within range (m).
    pub min_distance: Option<f32>,
    /// Hard brakes begun in this period.
    pub hard_brakes: usize,
}

fn min_opt(a: Option<f32>, b: Option<f32>) -> Option<f32> {
    match (a, b) {
        (Some(x), Some(y)) => Some(x.min(y)),
        (x, None) => x,
        (None, y) => y,
    }
}

/// (time to collision, footprint distance) of the ego against the nearest agents now.
fn safety(world: &World) -> (Option<f32>, Option<f32>) {
    let me = world.ego.agent();
    let (mut ttc, mut dist) = (None, None);
    for a in world.agents() {
        if a.pos().distance(me.pos()) > TTC_RANGE {
            continue;
        }
        dist = min_opt(dist, Some(footprint_distance(&me, &a)));
        ttc = min_opt(ttc, time_to_collision(&me, &a, TTC_HORIZON, 0.1));
    }
    (ttc, dist)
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
            grid: weights_cfg.output,
            prev: None,
            braking: false,
        })
    }

    /// Renders the cameras with `env` from now on (scenarios set their own lighting).
    pub fn set_environment(&mut self, env: Environment) {
        self.env = env;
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

    /// The six cameras as the network gets them now: rendered with this driver's lighting, with
    /// CAM_FRONT black inside a scenario's blackout window.
    pub fn cameras(&self, world: &World) -> Vec<CameraFrame> {
        let mut frames = world.render(&self.rig, self.prev.as_ref(), &self.env, self.threads);
        if let Some(front) = frames.first_mut()
            && world
                .scenario
                .as_ref()
                .is_some_and(|s| s.front_camera_black(world.time))
        {
            front.rgb.fill(0);
        }
        frames
    }

    /// Starts an episode (clears the network's history).
    pub fn reset(&mut self) {
        self.prev = None;
        self.braking = false;
        if let Policy::Net(e) = &mut self.policy {
            e.reset();
        }
    }

    /// One planning period. With `expert` the world's expert drives (history frames) but the
    /// network still sees the frame.
    pub fn tick(&mut self, world: &mut World, expert: bool) -> Result<Tick> {
        // Baselines plan without cameras: rendering for them would only cost time.
        let frames = match self.policy {
            Policy::Net(_) => self.cameras(world),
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
            min_ttc: None,
            min_distance: None,
            hard_brakes: 0,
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
            let (ttc, dist) = safety(world);
            t.min_ttc = min_opt(t.min_ttc, ttc);
            t.min_distance = min_opt(t.min_distance, dist);
            let braking = world.ego_state().accel < -HARD_BRAKE;
            t.hard_brakes += (braking && !self.braking) as usize;
            self.braking = braking;
        }
        Ok(t)
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub family: String,
    pub success: bool,
    /// "goal", "collision", "off_road", "route_deviation", "timeout"; a scenario's own
    /// success ("stopped_behind").
    pub reason: String,
    pub seconds: f32,
    pub right_lane_rate: f32,
    /// The scenario (`ScenarioKind::name`), empty for the route benchmark.
    #[serde(default)]
    pub scenario: String,
    /// Minimum time to collision with any agent (s, constant velocities, up to
    /// `TTC_HORIZON`); None when no agent came within it.
    #[serde(default)]
    pub min_ttc: Option<f32>,
    /// Minimum footprint distance to any agent within 40 m (m).
    #[serde(default)]
    pub min_distance: Option<f32>,
    /// Hard brakes (decelerations above `HARD_BRAKE`) begun.
    #[serde(default)]
    pub hard_brakes: usize,
    /// Planning periods in which the engine returned its safe stop.
    #[serde(default)]
    pub fallbacks: usize,
    /// When the scenario's event was triggered (s after the history; negative: during it).
    #[serde(default)]
    pub event_seconds: Option<f32>,
    /// Network policies: what the maps and the cost held at the episode's most critical
    /// planning period (the one `--pictures` draws for the first episode).
    #[serde(default)]
    pub critical: Option<CriticalSummary>,
}

/// The most critical planning period of a network policy's episode in numbers: whether the
/// predicted maps carried the agents that were there, and what the chosen plan's cost was made of.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CriticalSummary {
    /// Seconds after the history.
    pub seconds: f32,
    pub min_ttc: Option<f32>,
    pub min_distance: Option<f32>,
    /// Mean predicted vehicle probability at t0 over the cells labelled vehicle (None: no
    /// vehicle on the grid).
    pub seen_vehicle: Option<f32>,
    /// The same for pedestrians.
    pub seen_pedestrian: Option<f32>,
    /// The chosen (driven) plan's weighted cost terms.
    pub terms: crate::plan::cost::CostTerms,
    /// The fallback's reason when the safe stop was driven.
    pub fallback: Option<String>,
}

/// Mean t0 probability of class `c` over the cells whose label has bit `c` (`maps`
/// `[11, cells, 8]`, `bits` the t0 labels `[cells]`).
pub fn seen_probability(maps: &[f32], bits: &[u8], c: usize) -> Option<f32> {
    let (mut sum, mut n) = (0f64, 0usize);
    for (i, b) in bits.iter().enumerate() {
        if b >> c & 1 == 1 {
            sum += maps[i * 8 + 2 * c] as f64;
            n += 1;
        }
    }
    (n > 0).then(|| (sum / n as f64) as f32)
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
    drive_world(driver, seed, World::new(params), None)
}

/// The planning period of a network policy's episode where it came closest to a collision
/// (smallest time to collision, else smallest distance): what `ivmp drive --pictures` draws.
pub struct CriticalMoment {
    /// Seconds after the history.
    pub seconds: f32,
    pub min_ttc: Option<f32>,
    pub min_distance: Option<f32>,
    /// The grid of the maps and labels.
    pub grid: crate::geometry::BevGrid,
    pub out: StepOutput,
    /// Ground-truth labels (bits) at the start of the period, on the maps' grid.
    pub labels: Vec<u8>,
    pub route_ego: Vec<[f32; 2]>,
    /// The front camera's image as the network got it (RGB8, width x height).
    pub front: (usize, usize, Vec<u8>),
}

/// Orders (ttc, distance) pairs: a smaller TTC is more critical; without TTC, smaller distance.
fn more_critical(a: (Option<f32>, Option<f32>), b: (Option<f32>, Option<f32>)) -> bool {
    match (a.0, b.0) {
        (Some(x), Some(y)) => x < y,
        (Some(_), None) => true,
        (None, Some(_)) => false,
        (None, None) => a.1.unwrap_or(f32::INFINITY) < b.1.unwrap_or(f32::INFINITY),
    }
}

/// Runs one episode in `world` to its end; with `critical`, keeps the network's most critical
/// planning period.
pub fn drive_world(
    driver: &mut Driver,
    seed: u64,
    mut world: World,
    mut critical: Option<&mut Option<CriticalMoment>>,
) -> Result<EpisodeResult> {
    let family = world.params.town.family;
    let scenario = world.scenario.as_ref().map(|s| s.kind);
    driver.reset();
    world.step(1.0, None);
    for _ in 0..4 {
        driver.tick(&mut world, true)?;
    }
    let t0 = world.time;
    debug_assert!((t0 - crate::sim::scenario::EVENTS_FROM).abs() < 1e-6);
    let (mut t_sim, mut in_lane, mut ticks) = (0f32, 0usize, 0usize);
    let (mut min_ttc, mut min_distance) = (None, None);
    let (mut hard_brakes, mut fallbacks) = (0, 0);
    let grid = driver.grid;
    let net = matches!(driver.policy, Policy::Net(_));
    let mut summary: Option<CriticalSummary> = None;
    let reason = loop {
        let labels = (net || critical.is_some()).then(|| world.labels(&grid).bits);
        let t = driver.tick(&mut world, false)?;
        t_sim += PLAN_DT;
        in_lane += t.in_route_lane;
        ticks += t.ticks;
        hard_brakes += t.hard_brakes;
        fallbacks += t.out.as_ref().is_some_and(|o| o.fallback.is_some()) as usize;
        if let (Some(out), Some(labels)) = (&t.out, labels) {
            let worse = summary.as_ref().is_none_or(|c| {
                more_critical((t.min_ttc, t.min_distance), (c.min_ttc, c.min_distance))
            });
            if worse {
                let cells = grid.rows * grid.cols;
                let t0_bits = &labels[..cells];
                summary = Some(CriticalSummary {
                    seconds: t_sim - PLAN_DT,
                    min_ttc: t.min_ttc,
                    min_distance: t.min_distance,
                    seen_vehicle: seen_probability(&out.maps, t0_bits, 2),
                    seen_pedestrian: seen_probability(&out.maps, t0_bits, 3),
                    terms: out.explanation,
                    fallback: out.fallback.as_ref().map(|f| format!("{f:?}")),
                });
                if let (Some(slot), Some(f)) = (critical.as_deref_mut(), t.frames.first()) {
                    *slot = Some(CriticalMoment {
                        seconds: t_sim - PLAN_DT,
                        min_ttc: t.min_ttc,
                        min_distance: t.min_distance,
                        grid,
                        out: out.clone(),
                        labels,
                        route_ego: t.route_ego.clone(),
                        front: (f.width, f.height, f.rgb.clone()),
                    });
                }
            }
        }
        min_ttc = min_opt(min_ttc, t.min_ttc);
        min_distance = min_opt(min_distance, t.min_distance);
        if t.collided {
            break "collision";
        }
        if t.off_road {
            break "off_road";
        }
        if t.deviation > MAX_DEVIATION {
            break "route_deviation";
        }
        if let Some(r) = world.scenario.as_ref().and_then(|s| s.success(&world.ego)) {
            break r;
        }
        if goal_reached(&world) {
            break "goal";
        }
        if t_sim >= world.scenario.as_ref().map_or(TIMEOUT, |s| s.timeout) {
            break "timeout";
        }
    };
    Ok(EpisodeResult {
        seed,
        family: format!("{family:?}"),
        success: SUCCESS.contains(&reason),
        reason: reason.into(),
        seconds: t_sim,
        right_lane_rate: in_lane as f32 / ticks.max(1) as f32,
        scenario: scenario.map_or(String::new(), |k| k.name().to_string()),
        min_ttc,
        min_distance,
        hard_brakes,
        fallbacks,
        event_seconds: world
            .scenario
            .as_ref()
            .and_then(|s| s.triggered_at)
            .map(|t| (t - t0) as f32),
        critical: summary,
    })
}

/// Episode end reasons that count as success.
pub const SUCCESS: [&str; 2] = ["goal", "stopped_behind"];

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct DriveReport {
    pub variant: String,
    pub towns: String,
    /// The scenario (`ScenarioKind::name`), empty for the route benchmark.
    #[serde(default)]
    pub scenario: String,
    pub episodes: usize,
    pub success_rate: f32,
    pub right_lane_rate: f32,
    pub failures: std::collections::BTreeMap<String, usize>,
    /// Minimum time to collision over the episodes (s), when any agent came within the horizon.
    #[serde(default)]
    pub min_ttc: Option<f32>,
    /// Median over the episodes of each episode's minimum time to collision (episodes without
    /// one count as the horizon).
    #[serde(default)]
    pub median_min_ttc: Option<f32>,
    pub results: Vec<EpisodeResult>,
}

impl DriveReport {
    pub fn from_results(variant: &str, towns: &str, results: Vec<EpisodeResult>) -> DriveReport {
        let n = results.len().max(1) as f32;
        let mut failures = std::collections::BTreeMap::new();
        for r in results.iter().filter(|r| !r.success) {
            *failures.entry(r.reason.clone()).or_insert(0) += 1;
        }
        let mut ttcs: Vec<f64> = results
            .iter()
            .map(|r| r.min_ttc.unwrap_or(TTC_HORIZON) as f64)
            .collect();
        ttcs.sort_by(f64::total_cmp);
        DriveReport {
            variant: variant.into(),
            towns: towns.into(),
            scenario: results
                .first()
                .map_or(String::new(), |r| r.scenario.clone()),
            episodes: results.len(),
            success_rate: results.iter().filter(|r| r.success).count() as f32 / n,
            right_lane_rate: results.iter().map(|r| r.right_lane_rate).sum::<f32>() / n,
            failures,
            min_ttc: results.iter().fold(None, |m, r| min_opt(m, r.min_ttc)),
            median_min_ttc: (!ttcs.is_empty()).then(|| crate::util::median(&ttcs) as f32),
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
        let scenario = first.scenario.clone();
        if let Some(p) = parts
            .iter()
            .find(|p| p.variant != variant || p.towns != towns || p.scenario != scenario)
        {
            return Err(Error::param(
                "drive merge",
                format!(
                    "shards of different benchmarks: {variant:?} in {towns:?} towns (scenario {scenario:?}) and {:?} in {:?} towns (scenario {:?})",
                    p.variant, p.towns, p.scenario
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

/// Reads an `ivmp drive --json` output: one report, or a list (`--scenario all`).
pub fn read_reports(p: &std::path::Path) -> Result<Vec<DriveReport>> {
    let s = std::fs::read_to_string(p).map_err(|e| Error::Io {
        path: p.to_path_buf(),
        source: e,
    })?;
    let bad = |e: serde_json::Error| Error::File {
        path: p.to_path_buf(),
        reason: format!("not an `ivmp drive --json` report: {e}"),
    };
    let v: serde_json::Value = serde_json::from_str(&s).map_err(bad)?;
    if v.is_array() {
        serde_json::from_value(v).map_err(bad)
    } else {
        serde_json::from_value(v).map(|r| vec![r]).map_err(bad)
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

/// Episodes `shard.0` of every `shard.1` among `0..episodes` of scenario `kind`, seeds
/// `seed + i`; `critical` receives the most critical moment of the first episode run (network
/// policies only).
#[allow(clippy::too_many_arguments)]
pub fn run_scenario(
    driver: &mut Driver,
    variant: &str,
    towns: &str,
    kind: ScenarioKind,
    episodes: usize,
    seed: u64,
    shard: (usize, usize),
    mut critical: Option<&mut Option<CriticalMoment>>,
) -> Result<DriveReport> {
    let mut results = Vec::new();
    for i in (0..episodes).filter(|i| i % shard.1 == shard.0) {
        let s = seed + i as u64;
        let world = crate::sim::Scenario::world(kind, s, family(towns, s))?;
        if let Some(sc) = &world.scenario {
            driver.set_environment(sc.environment.clone());
        }
        let keep = if results.is_empty() {
            critical.as_deref_mut()
        } else {
            None
        };
        results.push(drive_world(driver, s, world, keep)?);
    }
    let mut r = DriveReport::from_results(variant, towns, results);
    r.scenario = kind.name().to_string();
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seen_probability_averages_the_class_channel_over_labelled_cells() {
        // Three cells: vehicle (bit 2) on cells 0 and 2, a pedestrian (bit 3) nowhere.
        let bits = [0b0100u8, 0b0001, 0b0101];
        let mut maps = vec![0.0f32; 11 * 3 * 8];
        for (i, p) in [0.2f32, 0.9, 0.6].into_iter().enumerate() {
            maps[i * 8 + 4] = p;
            maps[i * 8 + 5] = 1.0 - p;
        }
        let v = seen_probability(&maps, &bits, 2).unwrap();
        assert!((v - 0.4).abs() < 1e-6, "{v}");
        assert_eq!(seen_probability(&maps, &bits, 3), None);
        // Drivable (bit 0) on cells 1 and 2 reads channel 0.
        maps[8] = 0.5;
        maps[16] = 1.0;
        assert!((seen_probability(&maps, &bits, 0).unwrap() - 0.75).abs() < 1e-6);
    }
}
