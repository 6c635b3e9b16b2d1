//! The synthetic driving world (our nuScenes + Carla): a `World` built from (seed, town
//! parameters, traffic density) that steps by dt (internally 0.1 s) with the expert or an
//! external `EgoControl` driving the ego, and answers ego state, agents, `Snapshot`s, BEV labels
//! on a grid around the ego, and six-camera renders (RGB, depth, flow). Deterministic by seed.
//! Depends only on `geometry` and `util` outside itself.

pub mod agents;
pub mod expert;
pub mod labels;
pub mod mosaic;
pub mod render;
pub mod scenario;
pub mod town;
pub mod traffic;

use glam::Vec2;
use serde::{Deserialize, Serialize};

pub use agents::{AgentKind, AgentState, EGO_LENGTH, EGO_WIDTH, EgoState, Snapshot};
pub use expert::{Ego, EgoControl};
pub use labels::{CLASSES, DEFAULT_GRID, LabelMaps};
pub use render::{CameraFrame, Environment, Weather};
pub use scenario::{Scenario, ScenarioKind};
pub use town::{Town, TownFamily, TownParams};
pub use traffic::Traffic;

use crate::geometry::Rig;
use crate::geometry::{BevGrid, Se2};
use crate::util::Rng;

/// Internal simulation step (s).
pub const SIM_DT: f32 = 0.1;
/// Time between recorded frames (s).
pub const FRAME_DT: f32 = 0.5;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldParams {
    pub seed: u64,
    pub town: TownParams,
    /// Traffic density: ~1 is a busy town, 0 is empty.
    pub density: f32,
    /// Route length the ego gets (m).
    pub route_length: f32,
}

impl WorldParams {
    pub fn new(seed: u64, family: TownFamily, density: f32) -> Self {
        WorldParams {
            seed,
            town: TownParams::sample(family, seed),
            density,
            route_length: 500.0,
        }
    }
}

pub struct World {
    pub params: WorldParams,
    pub town: Town,
    pub traffic: Traffic,
    pub ego: Ego,
    pub time: f64,
    /// The scripted scenario this world runs (`Scenario::world`), if any.
    pub scenario: Option<Scenario>,
}

impl World {
    pub fn new(params: WorldParams) -> World {
        let town = Town::generate(&params.town);
        Self::with_town(params, town)
    }

    /// Builds the world in an already generated town (towns are the slow part to make).
    pub fn with_town(params: WorldParams, town: Town) -> World {
        let mut rng = Rng::new(params.seed ^ 0xE60);
        let live = town.live_road_lanes();
        assert!(!live.is_empty(), "town has no drivable lanes");
        let start = live[rng.int(0, live.len() - 1)];
        let s0 = rng.range(5.0, 15.0f32.min(town.lanes[start].length() - 25.0).max(5.5));
        let mut lanes = vec![start];
        let mut length = town.lanes[start].length() - s0;
        let mut from = start;
        let mut tries = 0;
        while length < params.route_length && tries < 50 {
            tries += 1;
            let goal = live[rng.int(0, live.len() - 1)];
            if goal == from {
                continue;
            }
            let sf = if lanes.len() == 1 { s0 } else { 0.0 };
            if let Some(r) = town.route(from, sf, goal) {
                for &l in &r.lanes[1..] {
                    length += town.lanes[l].length();
                    lanes.push(l);
                }
                from = goal;
            }
        }
        let route = town::Route { lanes };
        let v_des = rng.range(8.0, 11.0);
        let v0 = rng.range(0.0, 6.0);
        let ego = Ego::new(&town, route, s0, v0, v_des);
        let traffic = Traffic::spawn(&town, params.density, params.seed, &[ego.agent()]);
        World {
            params,
            town,
            traffic,
            ego,
            time: 0.0,
            scenario: None,
        }
    }

    /// Advances by `dt` in steps of at most `SIM_DT`; `control` replaces the expert.
    pub fn step(&mut self, dt: f32, control: Option<EgoControl>) {
        let n = (dt / SIM_DT).round().max(1.0) as usize;
        let h = dt / n as f32;
        for _ in 0..n {
            if let Some(sc) = self.scenario.as_mut() {
                sc.step(&self.town, &mut self.traffic, &self.ego, self.time, h);
            }
            let others = self.agents();
            let now = self.time as f32;
            self.ego.step(
                &self.town,
                h,
                control,
                &others,
                &mut self.traffic.reservations,
                now,
            );
            // Traffic yields to the ego and to the scenario's scripted agents.
            let mut fixed = vec![self.ego.agent()];
            if let Some(sc) = &self.scenario {
                fixed.extend(sc.agents());
            }
            self.traffic.step(&self.town, h, now, &fixed);
            self.time += h as f64;
        }
    }

    pub fn ego_state(&self) -> EgoState {
        self.ego.state
    }
    pub fn ego_pose(&self) -> Se2 {
        self.ego.state.pose()
    }
    /// Every agent but the ego (traffic and the scenario's scripted agents), sorted by id.
    pub fn agents(&self) -> Vec<AgentState> {
        let mut v = self.traffic.agents(&self.town);
        if let Some(sc) = &self.scenario {
            v.extend(sc.agents());
            v.sort_by_key(|a| a.id);
        }
        v
    }
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            time: self.time,
            ego: self.ego.state,
            agents: self.agents(),
        }
    }

    /// The route ahead of the ego as world points every `step` metres, up to `max_len` metres.
    pub fn route_ahead(&self, step: f32, max_len: f32) -> Vec<Vec2> {
        let mut v = Vec::new();
        let mut d = 0.0;
        while d <= max_len.min(self.ego.remaining()) {
            v.push(self.ego.path.at(self.ego.s + d).0);
            d += step;
        }
        v
    }

    /// The whole route polyline (world), points every 0.5 m.
    pub fn route_polyline(&self) -> &[Vec2] {
        &self.ego.path.pts
    }

    /// Labels at the current instant on `grid` around the ego (one step).
    pub fn labels(&self, grid: &BevGrid) -> LabelMaps {
        let s = self.snapshot();
        labels::sample_labels(&self.town, grid, &self.ego_pose(), &[&s])
    }

    /// Renders all cameras; `prev` (the snapshot one frame earlier) gives the flow.
    pub fn render(
        &self,
        rig: &Rig,
        prev: Option<&Snapshot>,
        env: &Environment,
        threads: usize,
    ) -> Vec<CameraFrame> {
        render::render(&self.town, rig, &self.snapshot(), prev, env, threads)
    }

    /// Id of an agent whose footprint overlaps the ego's, if any.
    pub fn ego_collision(&self) -> Option<u32> {
        let me = self.ego.agent();
        self.agents()
            .iter()
            .find(|a| a.overlaps(&me, 0.0))
            .map(|a| a.id)
    }

    /// Whether any corner of the ego footprint is off the drivable area.
    pub fn ego_off_road(&self) -> bool {
        self.ego
            .agent()
            .corners()
            .iter()
            .any(|c| !self.town.raster.drivable(*c))
    }

    /// Whether the ego has reached the end of its route.
    pub fn goal_reached(&self) -> bool {
        self.ego.remaining() < 3.0
    }
}
