//! Scripted closed-loop scenarios (`ivmp drive --scenario NAME`): a named family that, for a
//! seed, builds a `World` with agents placed relative to the ego's route (arc length along its
//! reference path, lateral offset from its lane centre, left positive) and triggers their events
//! by the distance or time to a trigger point, plus the scenario's own success rule where the
//! route goal does not fit (a stalled car may be passed by stopping behind it). Deterministic for
//! (scenario, seed, town family); scripted agents are ordinary `AgentState`s to the renderer,
//! the labels, the traffic and the collision check.

use glam::Vec2;
use serde::{Deserialize, Serialize};

use super::agents::{AgentKind, AgentState, EGO_LENGTH};
use super::expert::{Ego, RefPath};
use super::render::{Environment, Weather};
use super::town::{LANE_W, LaneKind, Town, TownFamily};
use super::traffic::{Traffic, Vehicle};
use super::{World, WorldParams};
use crate::util::Rng;

/// Ids of scripted agents start here (traffic numbers its agents from 1).
pub const ACTOR_ID0: u32 = 10_000;
/// Traffic density of the event scenarios (the route scenarios keep the benchmark's 0.6).
pub const SCENARIO_DENSITY: f32 = 0.4;
/// No event triggers before this world time (s): the closed loop's warm-up (1 s) and the 2 s
/// history the expert drives, so every event happens while the policy drives.
pub const EVENTS_FROM: f64 = 3.0;
/// The route benchmark's goal: this far along the route from the start (m).
pub const ROUTE_GOAL_DISTANCE: f32 = 100.0;
/// The route benchmark's timeout (simulated seconds after the history).
pub const ROUTE_TIMEOUT: f32 = 40.0;
/// The event scenarios' timeout.
pub const EVENT_TIMEOUT: f32 = 60.0;

/// The named scenario families.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScenarioKind {
    /// A pedestrian steps out from behind a parked car 12-20 m ahead.
    PedestrianCrossing,
    /// A stopped car in the ego lane just past a curve; pass by stopping or a lane change.
    StalledVehicle,
    /// A car from the adjacent lane cuts in 6-12 m ahead and brakes.
    CutIn,
    /// The lead car brakes hard (6-8 m/s^2) from cruise, stops, then drives on.
    LeadBraking,
    /// An oncoming car drifts over the divider by half a lane, then corrects.
    OncomingDrift,
    /// A crossing car takes the junction on the route just before the ego gets there.
    JunctionCrossing,
    /// The default route benchmark at night in fog.
    NightFog,
    /// The default route benchmark; the front camera delivers black frames for 2 s.
    CameraBlackout,
}

impl ScenarioKind {
    /// Every scenario, in the order of `--list-scenarios` and the report.
    pub const ALL: [ScenarioKind; 8] = [
        ScenarioKind::PedestrianCrossing,
        ScenarioKind::StalledVehicle,
        ScenarioKind::CutIn,
        ScenarioKind::LeadBraking,
        ScenarioKind::OncomingDrift,
        ScenarioKind::JunctionCrossing,
        ScenarioKind::NightFog,
        ScenarioKind::CameraBlackout,
    ];

    /// The command-line name (`pedestrian-crossing`, ...).
    pub fn name(self) -> &'static str {
        match self {
            ScenarioKind::PedestrianCrossing => "pedestrian-crossing",
            ScenarioKind::StalledVehicle => "stalled-vehicle",
            ScenarioKind::CutIn => "cut-in",
            ScenarioKind::LeadBraking => "lead-braking",
            ScenarioKind::OncomingDrift => "oncoming-drift",
            ScenarioKind::JunctionCrossing => "junction-crossing",
            ScenarioKind::NightFog => "night-fog",
            ScenarioKind::CameraBlackout => "camera-blackout",
        }
    }

    /// Parses a command-line name.
    pub fn parse(s: &str) -> Option<ScenarioKind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// One line: what happens and what counts as success.
    pub fn description(self) -> &'static str {
        match self {
            ScenarioKind::PedestrianCrossing => {
                "a pedestrian steps out from behind a car parked at the kerb when the ego's front is 12-20 m from it and crosses at 1.4-1.8 m/s; success: 30 m past the crossing within 60 s, no collision"
            }
            ScenarioKind::StalledVehicle => {
                "a stopped car in the ego lane 4-10 m past a curve; success: stopped behind it (below 0.2 m/s for 1.5 s, within 25 m) or 30 m past it within 60 s, no collision"
            }
            ScenarioKind::CutIn => {
                "a car comes up in the lane to the left, overtakes, cuts in 6-12 m ahead of the ego's front over 2 s braking at 3.5 m/s^2 to 3 m/s, then drives on; success: the route goal within 60 s, no collision"
            }
            ScenarioKind::LeadBraking => {
                "the lead car brakes at 6-8 m/s^2 from its 8-9.5 m/s cruise to a stop, waits 2 s and drives on; success: 100 m along the route within 60 s, no collision"
            }
            ScenarioKind::OncomingDrift => {
                "an oncoming car drifts half a lane over the divider 4 s before meeting the ego and corrects 1.6 s before; success: 30 m past the meeting point within 60 s, no collision"
            }
            ScenarioKind::JunctionCrossing => {
                "a crossing car reaches the first junction on the route 0.7-1.3 s before the ego would and takes it; success: 30 m past the junction within 60 s, no collision"
            }
            ScenarioKind::NightFog => {
                "the route benchmark's world (traffic 0.6) at night in fog; success as the route benchmark (100 m within 40 s)"
            }
            ScenarioKind::CameraBlackout => {
                "the route benchmark's world; CAM_FRONT delivers black frames from 5 s to 7 s of world time (2-4 s after the history), then recovers; success as the route benchmark"
            }
        }
    }
}

impl std::fmt::Display for ScenarioKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Where a scripted agent is in its script.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Before its trigger.
    Wait,
    /// Acting, since the given world time.
    Act(f64),
    /// Holding (stopped, or drifted), since the given world time.
    Hold(f64),
    /// Going back to normal, since the given world time.
    Back(f64),
    /// Script over: keeps its speed and lane.
    Done,
}

/// One scripted agent: its state and its position along the ego's reference path.
#[derive(Clone, Debug)]
struct Actor {
    agent: AgentState,
    /// Arc length along the ego's path (path followers; walkers: where they cross).
    s: f32,
    /// Lateral offset from the ego's lane centre (left positive).
    lat: f32,
    /// +1 drives with the ego, -1 towards it.
    dir: f32,
    /// Not yet in the world (appears at its trigger).
    hidden: bool,
    phase: Phase,
}

/// The scenario-specific parameters and state.
#[derive(Clone, Debug)]
enum Script {
    Route,
    Crossing {
        s_cross: f32,
        trigger_gap: f32,
        far_lat: f32,
        speed: f32,
    },
    Stalled {
        s_stall: f32,
        still_for: f32,
    },
    CutIn {
        gap: f32,
        s_window: f32,
        v_slow: f32,
    },
    LeadBraking {
        t_trigger: f64,
        decel: f32,
        v_cruise: f32,
    },
    Drift {
        s_meet: f32,
        lane_lat: f32,
        v: f32,
    },
    Junction {
        approach: usize,
        conn: usize,
        /// Arc length where the ego's connector starts.
        cs: f32,
        lead_s: f32,
        v: f32,
        spawned: bool,
    },
}

/// A scenario instance: its scripted agents, triggers and success rule, stepped by the `World`.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub kind: ScenarioKind,
    pub seed: u64,
    /// The route goal: this far along the ego's path (m).
    pub goal_s: f32,
    /// Episode timeout (simulated seconds after the history): the route benchmark's 40 s, 60 s
    /// for the event scenarios (an event makes a fair driver wait: a crossing, a queue).
    pub timeout: f32,
    /// Arc length of the scenario's event (the crossing, the stalled car, ...), for pictures.
    pub event_s: f32,
    /// World time at which the event was triggered.
    pub triggered_at: Option<f64>,
    /// World-time window in which CAM_FRONT delivers black frames.
    pub blackout: Option<(f64, f64)>,
    /// The lighting the cameras are rendered with.
    pub environment: Environment,
    actors: Vec<Actor>,
    script: Script,
}

/// (position, heading) at arc length `s` of `path`, `lat` to its left.
fn at(path: &RefPath, s: f32, lat: f32) -> (Vec2, f32) {
    let (p, h, _) = path.at(s);
    (p + Vec2::from_angle(h).perp() * lat, h)
}

/// Whether the path over `[a, b]` is open road: no junction, at most a gentle bend (curvature
/// below 1/40 m, heading change below 0.2 rad), so lateral offsets stay on their lanes.
fn straight(path: &RefPath, a: f32, b: f32) -> bool {
    if a < 0.0 || b > path.length() {
        return false;
    }
    if path.connectors.iter().any(|&(_, cs, ce)| ce > a && cs < b) {
        return false;
    }
    let h0 = path.at(a).1;
    let mut s = a;
    while s <= b {
        let (_, h, k) = path.at(s);
        if (h - h0).abs() > 0.2 || k.abs() > 0.025 {
            return false;
        }
        s += 1.0;
    }
    true
}

/// The route lane under path point `s` (a road lane of the route within 0.6 m), with its index.
fn road_lane_at(town: &Town, ego: &Ego, s: f32) -> Option<(usize, u8)> {
    let p = ego.path.at(s).0;
    ego.route.lanes.iter().copied().find_map(|l| {
        let lane = &town.lanes[l];
        let LaneKind::Road { index, .. } = lane.kind else {
            return None;
        };
        let near = lane.pts.iter().any(|q| q.distance(p) < 1.0);
        near.then_some((l, index))
    })
}

/// Lateral offset of the first non-drivable point to the left (`side` 1) or right (-1) of the
/// path at `s`, scanning from the lane centre.
fn kerb(town: &Town, path: &RefPath, s: f32, side: f32) -> f32 {
    let mut lat = 0.0;
    while lat < 20.0 && town.raster.drivable(at(path, s, side * lat).0) {
        lat += 0.25;
    }
    side * lat
}

fn car(id: u32, rng: &mut Rng) -> AgentState {
    const COLORS: [[u8; 3]; 4] = [[200, 30, 30], [30, 60, 160], [230, 230, 230], [25, 25, 28]];
    AgentState {
        id,
        kind: AgentKind::Car,
        x: 0.0,
        y: 0.0,
        yaw: 0.0,
        length: 4.5,
        width: 1.9,
        height: 1.55,
        speed: 0.0,
        parked: false,
        color: COLORS[rng.int(0, COLORS.len() - 1)],
    }
}

fn smoothstep(u: f32) -> f32 {
    let u = u.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

impl Actor {
    fn follower(agent: AgentState, s: f32, lat: f32, dir: f32, v: f32) -> Actor {
        let mut a = Actor {
            agent,
            s,
            lat,
            dir,
            hidden: false,
            phase: Phase::Wait,
        };
        a.agent.speed = v;
        a
    }
    /// Places a path follower at its (s, lat) with the heading of the path (and of its lateral
    /// motion `dlat` per metre driven).
    fn place(&mut self, path: &RefPath, dlat: f32) {
        let (p, h) = at(path, self.s, self.lat);
        self.agent.x = p.x;
        self.agent.y = p.y;
        let base = if self.dir < 0.0 {
            h + std::f32::consts::PI
        } else {
            h
        };
        self.agent.yaw = base + (dlat * self.dir).atan();
    }
    /// Advances a path follower by `dt` at acceleration `a` (speed >= 0).
    fn drive(&mut self, a: f32, dt: f32) {
        let v0 = self.agent.speed;
        let v1 = (v0 + a * dt).max(0.0);
        self.s += self.dir * 0.5 * (v0 + v1) * dt;
        self.agent.speed = v1;
    }
}

impl Scenario {
    /// The world of `kind` for `seed` in a town of `family`: tries routes (and towns) in a
    /// seeded order until one fits the scenario's geometry (a straight stretch, a curve, a
    /// junction with crossing traffic). Errors only when none of 120 routes fits.
    pub fn world(kind: ScenarioKind, seed: u64, family: TownFamily) -> crate::Result<World> {
        let route_only = matches!(kind, ScenarioKind::NightFog | ScenarioKind::CameraBlackout);
        if route_only {
            // The route benchmark's world for this seed, unchanged.
            let mut w = World::new(WorldParams::new(seed, family, 0.6));
            w.scenario = Some(Self::route(kind, seed));
            return Ok(w);
        }
        let base = seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(kind as u64 + 1);
        for t in 0..8u64 {
            let tseed = base.wrapping_add(t * 7_777);
            let town = Town::generate(&super::town::TownParams::sample(family, tseed));
            for r in 0..30u64 {
                let mut params = WorldParams::new(tseed.wrapping_add(r * 131), family, 0.0);
                params.town = town.params.clone();
                params.density = SCENARIO_DENSITY;
                let mut w = World::with_town(params, town.clone());
                let mut rng = Rng::new(seed ^ 0x5CE2_A210 ^ (r << 8) ^ (t << 20));
                if let Some(sc) = Self::place(kind, seed, &mut w, &mut rng) {
                    w.scenario = Some(sc);
                    return Ok(w);
                }
            }
        }
        Err(crate::Error::param(
            "scenario",
            format!("{kind} seed {seed}: no route in 8 towns x 30 routes fits the scenario"),
        ))
    }

    fn route(kind: ScenarioKind, seed: u64) -> Scenario {
        let mut environment = Environment::sample(seed);
        let blackout = if kind == ScenarioKind::NightFog {
            environment.weather = Weather::NightFog;
            environment.noise = 0.03;
            None
        } else {
            Some((5.0, 7.0))
        };
        Scenario {
            kind,
            seed,
            goal_s: ROUTE_GOAL_DISTANCE,
            timeout: ROUTE_TIMEOUT,
            event_s: 0.0,
            triggered_at: None,
            blackout,
            environment,
            actors: Vec::new(),
            script: Script::Route,
        }
    }

    /// Places the scenario's agents in `w` (None when this route does not fit it).
    fn place(kind: ScenarioKind, seed: u64, w: &mut World, rng: &mut Rng) -> Option<Scenario> {
        let mut environment = Environment::sample(seed);
        // Event scenarios are judged in daylight: weather is night-fog's question.
        if matches!(environment.weather, Weather::Fog | Weather::Night) {
            environment.weather = Weather::Overcast;
            environment.noise = 0.012;
        }
        let path = &w.ego.path;
        let mut actors = Vec::new();
        let id = |k: u32| ACTOR_ID0 + k;
        let (script, goal_s, event_s) = match kind {
            ScenarioKind::PedestrianCrossing => {
                let s_cross = (50..=100)
                    .step_by(2)
                    .map(|s| s as f32)
                    .find(|&s| straight(path, s - 25.0, s + 10.0))?;
                let right = kerb(&w.town, path, s_cross, -1.0);
                let left = kerb(&w.town, path, s_cross, 1.0);
                if left < LANE_W {
                    return None;
                }
                let mut parked = car(id(0), rng);
                parked.parked = true;
                let lat_car = -(0.5 * LANE_W + 0.35 + 0.5 * parked.width);
                let mut pc = Actor::follower(parked, s_cross - 2.9, lat_car, 1.0, 0.0);
                pc.place(path, 0.0);
                let ped = AgentState {
                    id: id(1),
                    kind: AgentKind::Pedestrian,
                    x: 0.0,
                    y: 0.0,
                    yaw: 0.0,
                    length: 0.6,
                    width: 0.6,
                    height: rng.range(1.6, 1.85),
                    speed: 0.0,
                    parked: false,
                    color: [rng.int(60, 220) as u8, 60, rng.int(60, 200) as u8],
                };
                let mut pa = Actor::follower(ped, s_cross, lat_car.min(right + 0.5), 1.0, 0.0);
                pa.place(path, 0.0);
                pa.agent.yaw = at(path, s_cross, 0.0).1 + std::f32::consts::FRAC_PI_2;
                actors.push(pc);
                actors.push(pa);
                (
                    Script::Crossing {
                        s_cross,
                        trigger_gap: rng.range(12.0, 20.0),
                        far_lat: left.min(3.0 * LANE_W) + 1.0,
                        speed: rng.range(1.4, 1.8),
                    },
                    s_cross + 30.0,
                    s_cross,
                )
            }
            ScenarioKind::StalledVehicle => {
                let s_curve = (50..=120).map(|s| s as f32).find(|&s| {
                    (path.at(s).1 - path.at(s - 30.0).1).abs() > 0.6 && straight(path, s, s + 14.0)
                })?;
                let s_stall = s_curve + rng.range(4.0, 10.0) + 2.25;
                if s_stall + 40.0 > path.length() {
                    return None;
                }
                let mut a = Actor::follower(car(id(0), rng), s_stall, 0.0, 1.0, 0.0);
                a.place(path, 0.0);
                actors.push(a);
                (
                    Script::Stalled {
                        s_stall,
                        still_for: 0.0,
                    },
                    s_stall + 30.0,
                    s_stall,
                )
            }
            ScenarioKind::CutIn => {
                let s_window = (50..=120)
                    .step_by(2)
                    .map(|s| s as f32)
                    .find(|&s| straight(path, s - 25.0, s + 25.0))?;
                if kerb(&w.town, path, s_window - 15.0, 1.0) < 1.5 * LANE_W
                    || kerb(&w.town, path, s_window + 10.0, 1.0) < 1.5 * LANE_W
                {
                    return None;
                }
                // Arrives beside the ego in the left lane (from behind) at the window's start.
                let mut a = Actor::follower(car(id(0), rng), 0.0, LANE_W, 1.0, 0.0);
                a.hidden = true;
                actors.push(a);
                (
                    Script::CutIn {
                        gap: rng.range(6.0, 12.0),
                        s_window,
                        v_slow: 3.0,
                    },
                    s_window + 40.0,
                    s_window,
                )
            }
            ScenarioKind::LeadBraking => {
                let v_cruise = rng.range(8.0, 9.5);
                w.ego.v_des = w.ego.v_des.max(v_cruise + 1.5);
                let mut a = Actor::follower(car(id(0), rng), 22.0, 0.0, 1.0, v_cruise);
                a.place(path, 0.0);
                actors.push(a);
                (
                    Script::LeadBraking {
                        t_trigger: rng.range(8.0, 11.0) as f64,
                        decel: rng.range(6.0, 8.0),
                        v_cruise,
                    },
                    ROUTE_GOAL_DISTANCE,
                    0.0,
                )
            }
            ScenarioKind::OncomingDrift => {
                let s_meet = (50..=110)
                    .step_by(2)
                    .map(|s| s as f32)
                    .find(|&s| straight(path, s - 10.0, s + 45.0))?;
                let (_, index) = road_lane_at(&w.town, &w.ego, s_meet)?;
                let lane_lat = (index as f32 + 1.0) * LANE_W;
                if kerb(&w.town, path, s_meet, 1.0) < lane_lat + 0.5 * LANE_W {
                    return None;
                }
                let v = rng.range(7.0, 9.0);
                let mut a = Actor::follower(car(id(0), rng), s_meet + 40.0, lane_lat, -1.0, v);
                a.hidden = true;
                a.place(path, 0.0);
                actors.push(a);
                (
                    Script::Drift {
                        s_meet,
                        lane_lat,
                        v,
                    },
                    s_meet + 30.0,
                    s_meet,
                )
            }
            ScenarioKind::JunctionCrossing => {
                let town = &w.town;
                let &(conn, cs, ce) = path
                    .connectors
                    .iter()
                    .find(|&&(_, cs, _)| (60.0..=120.0).contains(&cs))?;
                let ego_pred = town.lanes[conn].pred.first().copied();
                // A crossing connector fed by another road, with a road approach long enough.
                let (cross, approach) = town.lanes[conn].conflicts.iter().find_map(|&c| {
                    let a = *town.lanes[c].pred.first()?;
                    let other_road =
                        match (town.lanes[a].kind, ego_pred.map(|p| town.lanes[p].kind)) {
                            (
                                LaneKind::Road { road, .. },
                                Some(LaneKind::Road { road: r2, .. }),
                            ) => road != r2,
                            _ => false,
                        };
                    // Crossing, not merging into the same exit.
                    let same_exit = town.lanes[c].succ == town.lanes[conn].succ;
                    (other_road
                        && !same_exit
                        && town.lanes[a].length() > 30.0
                        && town.lanes[c].live)
                        .then_some((c, a))
                })?;
                if ce + 30.0 > path.length() {
                    return None;
                }
                // Clear the crossing car's approach so nothing queues in front of it.
                w.traffic.vehicles.retain(|v| {
                    v.parked.is_some() || (v.lanes[0] != approach && v.lanes[0] != cross)
                });
                (
                    Script::Junction {
                        approach,
                        conn: cross,
                        cs,
                        lead_s: rng.range(0.7, 1.3),
                        v: rng.range(8.0, 9.5),
                        spawned: false,
                    },
                    ce + 30.0,
                    cs,
                )
            }
            ScenarioKind::NightFog | ScenarioKind::CameraBlackout => return None,
        };
        if goal_s > path.length() - 5.0 {
            return None;
        }
        // No background vehicle in the scenario's corridor (both directions, two lanes either
        // side of the ego lane) from the start to past the goal, none overlapping an actor.
        let ego_s = w.ego.s;
        let path = &w.ego.path;
        let corridor = |p: Vec2| {
            let mut s = ego_s;
            while s < goal_s + 15.0 {
                if path.at(s).0.distance(p) < 1.6 * LANE_W {
                    return true;
                }
                s += 2.0;
            }
            false
        };
        let keep = |a: &AgentState| {
            let near_actor = actors.iter().any(|x| x.agent.overlaps(a, 2.0));
            let moving_in_corridor = a.kind.is_vehicle() && !a.parked && corridor(a.pos());
            !(near_actor || moving_in_corridor)
        };
        let states: Vec<AgentState> = w.traffic.agents(&w.town);
        let drop: Vec<u32> = states.iter().filter(|a| !keep(a)).map(|a| a.id).collect();
        w.traffic.vehicles.retain(|v| !drop.contains(&v.id));
        w.traffic.peds.retain(|p| !drop.contains(&p.id));
        Some(Scenario {
            kind,
            seed,
            goal_s,
            timeout: EVENT_TIMEOUT,
            event_s,
            triggered_at: None,
            blackout: None,
            environment,
            actors,
            script,
        })
    }

    /// The scripted agents now in the world (sorted by id).
    pub fn agents(&self) -> Vec<AgentState> {
        self.actors
            .iter()
            .filter(|a| !a.hidden)
            .map(|a| a.agent.clone())
            .collect()
    }

    /// Whether CAM_FRONT is black at world time `t`.
    pub fn front_camera_black(&self, t: f64) -> bool {
        self.blackout.is_some_and(|(a, b)| t >= a && t < b)
    }

    /// The scenario's own success, where the route goal does not fit: `Some(reason)` ends the
    /// episode as a success.
    pub fn success(&self, ego: &Ego) -> Option<&'static str> {
        match self.script {
            Script::Stalled { s_stall, still_for } => {
                let gap = s_stall - 2.25 - (ego.s + 0.5 * EGO_LENGTH);
                (gap > 0.0 && gap < 25.0 && still_for >= 1.5).then_some("stopped_behind")
            }
            _ => None,
        }
    }

    /// Advances the scripts by `dt` at world time `now` (before traffic moves).
    pub fn step(&mut self, town: &Town, traffic: &mut Traffic, ego: &Ego, now: f64, dt: f32) {
        let armed = now >= EVENTS_FROM;
        let path = &ego.path;
        let front = ego.s + 0.5 * EGO_LENGTH;
        let v_ego = ego.state.speed;
        match &mut self.script {
            Script::Route => {}
            Script::Crossing {
                s_cross,
                trigger_gap,
                far_lat,
                speed,
            } => {
                let ped = &mut self.actors[1];
                if armed && ped.phase == Phase::Wait && *s_cross - front <= *trigger_gap {
                    ped.phase = Phase::Act(now);
                    self.triggered_at = Some(now);
                }
                if let Phase::Act(_) = ped.phase {
                    let step = (*speed * dt).min(*far_lat - ped.lat);
                    ped.lat += step;
                    ped.agent.speed = step / dt;
                    if ped.lat >= *far_lat {
                        ped.phase = Phase::Done;
                        ped.agent.speed = 0.0;
                    }
                    let (p, h) = at(path, *s_cross, ped.lat);
                    ped.agent.x = p.x;
                    ped.agent.y = p.y;
                    ped.agent.yaw = h + std::f32::consts::FRAC_PI_2;
                }
            }
            Script::Stalled { s_stall, still_for } => {
                // The event: the stalled car within 30 m (around the curve, in view).
                if armed && self.triggered_at.is_none() && *s_stall - 2.25 - front <= 30.0 {
                    self.triggered_at = Some(now);
                }
                *still_for = if v_ego < 0.2 { *still_for + dt } else { 0.0 };
            }
            Script::CutIn {
                gap,
                s_window,
                v_slow,
            } => {
                let c = &mut self.actors[0];
                if c.hidden {
                    if !(armed && ego.s >= *s_window - 25.0) {
                        return;
                    }
                    c.hidden = false;
                    c.s = ego.s;
                    c.agent.speed = v_ego + 4.0;
                }
                let rear_gap = c.s - 0.5 * c.agent.length - front;
                let mut dlat = 0.0;
                let a = match c.phase {
                    Phase::Wait => {
                        if rear_gap >= *gap - 0.5 && ego.s >= *s_window - 15.0 {
                            c.phase = Phase::Act(now);
                            self.triggered_at = Some(now);
                        }
                        // Overtake, then hold the cut-in gap until the ego is in the window.
                        let v_want = v_ego + (0.8 * (*gap - rear_gap)).clamp(-2.0, 4.0);
                        (v_want - c.agent.speed).clamp(-3.0, 2.5)
                    }
                    Phase::Act(t0) => {
                        // Over 2 s into the ego lane, braking at 3.5 m/s^2 once half in.
                        let u = ((now - t0) / 2.0) as f32;
                        let lat = LANE_W * (1.0 - smoothstep(u));
                        dlat = (lat - c.lat) / (c.agent.speed * dt).max(1e-3);
                        c.lat = lat;
                        if u >= 1.0 {
                            c.phase = Phase::Hold(now);
                        }
                        if u > 0.5 { -3.5 } else { 0.0 }
                    }
                    // Down to the slow speed, 2 s there, then on at 1.5 m/s^2 up to 8 m/s.
                    Phase::Hold(_) if c.agent.speed > *v_slow => -3.5,
                    Phase::Hold(t0) => {
                        if now - t0 > 2.0 {
                            c.phase = Phase::Back(now);
                        }
                        0.0
                    }
                    Phase::Back(_) | Phase::Done => (8.0 - c.agent.speed).clamp(0.0, 1.5),
                };
                c.drive(a, dt);
                c.place(path, dlat);
            }
            Script::LeadBraking {
                t_trigger,
                decel,
                v_cruise,
            } => {
                let c = &mut self.actors[0];
                let a = match c.phase {
                    Phase::Wait => {
                        if now >= *t_trigger {
                            c.phase = Phase::Act(now);
                            self.triggered_at = Some(now);
                        }
                        (*v_cruise - c.agent.speed).clamp(-1.0, 1.0)
                    }
                    Phase::Act(_) => {
                        if c.agent.speed <= 0.0 {
                            c.phase = Phase::Hold(now);
                        }
                        -*decel
                    }
                    Phase::Hold(t0) => {
                        if now - t0 >= 2.0 {
                            c.phase = Phase::Back(now);
                        }
                        0.0
                    }
                    Phase::Back(_) | Phase::Done => (*v_cruise - c.agent.speed).clamp(0.0, 2.0),
                };
                c.drive(a, dt);
                c.place(path, 0.0);
            }
            Script::Drift {
                s_meet,
                lane_lat,
                v,
            } => {
                let c = &mut self.actors[0];
                if c.hidden {
                    // Appears 75 m away, as the ego nears the meeting point.
                    if front >= *s_meet - 35.0 {
                        c.hidden = false;
                    } else {
                        return;
                    }
                }
                let gap = c.s - 0.5 * c.agent.length - front;
                let ttm = gap / (v_ego + c.agent.speed).max(1.0);
                let half = 0.5 * LANE_W;
                let lat = match c.phase {
                    Phase::Wait => {
                        if armed && ttm <= 4.0 {
                            c.phase = Phase::Act(now);
                            self.triggered_at = Some(now);
                        }
                        *lane_lat
                    }
                    Phase::Act(t0) => {
                        let u = (now - t0) as f32;
                        if u >= 1.0 {
                            c.phase = Phase::Hold(now);
                        }
                        *lane_lat - half * smoothstep(u)
                    }
                    Phase::Hold(_) => {
                        if ttm <= 1.6 {
                            c.phase = Phase::Back(now);
                        }
                        *lane_lat - half
                    }
                    Phase::Back(t0) => {
                        let u = ((now - t0) / 0.7) as f32;
                        if u >= 1.0 {
                            c.phase = Phase::Done;
                        }
                        *lane_lat - half * (1.0 - smoothstep(u))
                    }
                    Phase::Done => *lane_lat,
                };
                let dlat = (lat - c.lat) / (c.agent.speed * dt).max(1e-3);
                c.lat = lat;
                let a = (*v - c.agent.speed).clamp(-1.0, 1.0);
                c.drive(a, dt);
                c.place(path, dlat);
            }
            Script::Junction {
                approach,
                conn,
                cs,
                lead_s,
                v,
                spawned,
            } => {
                if *spawned {
                    return;
                }
                // The ego's time to the junction at its current speed (>= 3 m/s).
                let tte = (*cs - front) / v_ego.max(3.0);
                let lead_time = (tte - *lead_s).max(0.5);
                let d = *v * lead_time;
                let len = town.lanes[*approach].length();
                if armed && tte <= 6.0 && d <= len - 3.0 {
                    *spawned = true;
                    self.triggered_at = Some(now);
                    let mut rng = Rng::new(self.seed ^ 0x7C05);
                    let body = car(0, &mut rng);
                    traffic.vehicles.push(Vehicle {
                        id: ACTOR_ID0 + 1,
                        kind: AgentKind::Car,
                        half: Vec2::new(0.5 * body.length, 0.5 * body.width),
                        height: body.height,
                        color: body.color,
                        lanes: vec![*approach, *conn],
                        s: len - d,
                        v: *v,
                        a: 0.0,
                        v_des: *v,
                        parked: None,
                    });
                }
            }
        }
    }
}
