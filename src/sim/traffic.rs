//! Traffic: lane-following vehicles (car/van/truck) with IDM car following and junction
//! reservations, parked vehicles on shoulders, and pedestrians that walk sidewalks and cross
//! (at crosswalks, sometimes mid-block). State lives in `Traffic`; `step(dt)` advances it and
//! `agents()` gives `AgentState`s (world frame) sorted by id.

use glam::Vec2;

use super::agents::{AgentKind, AgentState, PathAhead, idm, obstacle_ahead};
use super::town::{SIDEWALK_W, Town};
use crate::util::Rng;

#[derive(Clone, Debug)]
pub struct Vehicle {
    pub id: u32,
    pub kind: AgentKind,
    pub half: Vec2,
    pub height: f32,
    pub color: [u8; 3],
    /// Current lane first, then the lanes it has chosen next.
    pub lanes: Vec<usize>,
    pub s: f32,
    pub v: f32,
    pub a: f32,
    pub v_des: f32,
    /// Parked vehicles keep this pose forever.
    pub parked: Option<(Vec2, f32)>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum PedMode {
    Walk,
    /// Waiting at the kerb to cross; `since` is when it started waiting.
    Wait {
        since: f32,
    },
    Cross {
        from: Vec2,
        to: Vec2,
    },
}

#[derive(Clone, Debug)]
pub struct Pedestrian {
    pub id: u32,
    pub pos: Vec2,
    pub yaw: f32,
    pub v: f32,
    pub v_des: f32,
    pub radius: f32,
    pub height: f32,
    pub color: [u8; 3],
    road: usize,
    /// +1: left of the road's a -> b centreline, -1: right.
    side: f32,
    /// Offset across the sidewalk from its middle.
    lat: f32,
    /// +1 walking towards b, -1 towards a.
    dir: f32,
    /// Position along the road centreline (m, = point index).
    s: f32,
    mode: PedMode,
    blocked: f32,
    /// Whether it wants to cross at the crosswalk it is walking to.
    cross_at_end: bool,
}

/// Which connector each holder (agent id) has reserved, and who is waiting for which.
#[derive(Clone, Debug, Default)]
pub struct Reservations {
    pub held: Vec<(usize, u32)>,
    pub waiting: Vec<(usize, u32, f32)>,
}

impl Reservations {
    /// Grants `conn` to `id` when no conflicting connector is held by someone else and nobody
    /// who waits longer wants a conflicting one (first come, first served; no cycles).
    pub fn request(&mut self, town: &Town, conn: usize, id: u32, now: f32) -> bool {
        if self.held.iter().any(|&(c, h)| c == conn && h == id) {
            return true;
        }
        let conflicts = &town.lanes[conn].conflicts;
        let since = match self.waiting.iter().find(|w| w.1 == id) {
            Some(w) => w.2,
            None => now,
        };
        let blocked_held = self
            .held
            .iter()
            .any(|&(c, h)| h != id && conflicts.contains(&c));
        let blocked_wait = self
            .waiting
            .iter()
            .any(|&(c, h, t)| h != id && conflicts.contains(&c) && (t, h) < (since, id));
        if blocked_held || blocked_wait {
            if !self.waiting.iter().any(|w| w.1 == id) {
                self.waiting.push((conn, id, now));
            }
            false
        } else {
            self.waiting.retain(|w| w.1 != id);
            self.held.push((conn, id));
            true
        }
    }
    pub fn release_all(&mut self, id: u32, except: Option<usize>) {
        self.held.retain(|&(c, h)| h != id || Some(c) == except);
    }
    pub fn holds(&self, id: u32, conn: usize) -> bool {
        self.held.iter().any(|&(c, h)| c == conn && h == id)
    }
}

#[derive(Clone, Debug)]
pub struct Traffic {
    pub vehicles: Vec<Vehicle>,
    pub peds: Vec<Pedestrian>,
    pub reservations: Reservations,
    rng: Rng,
}

const VEHICLE_TYPES: [(AgentKind, f32, f32, f32); 3] = [
    (AgentKind::Car, 4.5, 1.9, 1.55),
    (AgentKind::Van, 5.3, 2.05, 2.1),
    (AgentKind::Truck, 8.5, 2.5, 3.2),
];

fn vehicle_color(rng: &mut Rng) -> [u8; 3] {
    const P: [[u8; 3]; 8] = [
        [200, 30, 30],
        [30, 60, 160],
        [230, 230, 230],
        [25, 25, 28],
        [120, 120, 125],
        [30, 110, 60],
        [220, 180, 40],
        [150, 80, 30],
    ];
    P[rng.int(0, P.len() - 1)]
}

impl Traffic {
    /// Spawns `density`-scaled traffic that keeps clear of `keep_out` (the ego footprint).
    pub fn spawn(town: &Town, density: f32, seed: u64, keep_out: &[AgentState]) -> Traffic {
        let mut rng = Rng::new(seed ^ 0x007A_FF1C);
        let mut t = Traffic {
            vehicles: vec![],
            peds: vec![],
            reservations: Reservations::default(),
            rng: Rng::new(seed ^ 0x5EED),
        };
        let live = town.live_road_lanes();
        let lane_len: f32 = live.iter().map(|&l| town.lanes[l].length()).sum();
        let n_moving = (density * lane_len / 45.0) as usize;
        let mut placed: Vec<AgentState> = keep_out.to_vec();
        let mut next_id = 1u32;
        let clear = |placed: &[AgentState], a: &AgentState, m: f32| {
            !placed.iter().any(|p| p.overlaps(a, m))
        };
        for _ in 0..n_moving * 3 {
            if t.vehicles.len() >= n_moving || live.is_empty() {
                break;
            }
            let lane = live[rng.int(0, live.len() - 1)];
            let l = &town.lanes[lane];
            let ty = VEHICLE_TYPES[match rng.f32() {
                x if x < 0.7 => 0,
                x if x < 0.9 => 1,
                _ => 2,
            }];
            let s = rng.range(6.0, l.length() - 12.0);
            let (p, d) = l.at(s);
            let mut v = Vehicle {
                id: next_id,
                kind: ty.0,
                half: Vec2::new(ty.1 * 0.5, ty.2 * 0.5),
                height: ty.3,
                color: vehicle_color(&mut rng),
                lanes: vec![lane],
                s,
                v: 0.0,
                a: 0.0,
                v_des: rng.range(7.0, 11.0) * if ty.0 == AgentKind::Truck { 0.8 } else { 1.0 },
                parked: None,
            };
            v.v = v.v_des * rng.range(0.3, 0.8);
            let st = vstate(&v, p, d.to_angle());
            // Generous spacing so that nobody starts inside another's braking distance.
            if !clear(&placed, &st, 8.0) {
                continue;
            }
            placed.push(st);
            t.vehicles.push(v);
            next_id += 1;
        }
        // Parked cars on shoulders.
        for (ri, r) in town.roads.iter().enumerate() {
            if !r.shoulder {
                continue;
            }
            let off = r.lanes as f32 * super::town::LANE_W + super::town::SHOULDER_W * 0.5;
            for side in [-1.0f32, 1.0] {
                let mut s = rng.range(10.0, 20.0);
                while s < r.length() - 12.0 {
                    if rng.f32() < density * 0.5 {
                        let k = s as usize;
                        let c = r.center[k] + r.normal(k) * off * side;
                        let t_dir = (r.center[(k + 1).min(r.center.len() - 1)]
                            - r.center[k.saturating_sub(1)])
                        .normalize();
                        // Parked in the direction of travel of that side.
                        let yaw = if side < 0.0 {
                            t_dir.to_angle()
                        } else {
                            (-t_dir).to_angle()
                        };
                        let ty = VEHICLE_TYPES[if rng.f32() < 0.8 { 0 } else { 1 }];
                        let v = Vehicle {
                            id: next_id,
                            kind: ty.0,
                            half: Vec2::new(ty.1 * 0.5, ty.2 * 0.5 - 0.05),
                            height: ty.3,
                            color: vehicle_color(&mut rng),
                            lanes: vec![],
                            s: ri as f32,
                            v: 0.0,
                            a: 0.0,
                            v_des: 0.0,
                            parked: Some((c, yaw)),
                        };
                        let st = vstate(&v, c, yaw);
                        if clear(&placed, &st, 0.5) {
                            placed.push(st);
                            t.vehicles.push(v);
                            next_id += 1;
                        }
                    }
                    s += rng.range(7.0, 16.0);
                }
            }
        }
        // Pedestrians on sidewalks.
        let walk_len: f32 = town.roads.iter().map(|r| 2.0 * r.length()).sum();
        let n_peds = (density * walk_len / 35.0) as usize;
        for _ in 0..n_peds * 3 {
            if t.peds.len() >= n_peds {
                break;
            }
            let road = rng.int(0, town.roads.len() - 1);
            let r = &town.roads[road];
            if r.length() < 12.0 {
                continue;
            }
            let mut p = Pedestrian {
                id: next_id,
                pos: Vec2::ZERO,
                yaw: 0.0,
                v: 0.0,
                v_des: rng.range(0.9, 1.6),
                radius: 0.3,
                height: rng.range(1.55, 1.9),
                color: [
                    rng.int(40, 220) as u8,
                    rng.int(40, 200) as u8,
                    rng.int(40, 200) as u8,
                ],
                road,
                side: if rng.f32() < 0.5 { -1.0 } else { 1.0 },
                lat: rng.range(-1.0, 1.0),
                dir: if rng.f32() < 0.5 { -1.0 } else { 1.0 },
                s: rng.range(1.0, r.length() - 1.0),
                mode: PedMode::Walk,
                blocked: 0.0,
                cross_at_end: rng.f32() < 0.6,
            };
            p.pos = sidewalk_point(town, road, p.side, p.lat, p.s);
            p.yaw = sidewalk_dir(town, road, p.s, p.dir).to_angle();
            let st = pstate(&p);
            if clear(&placed, &st, 0.3) {
                placed.push(st);
                t.peds.push(p);
                next_id += 1;
            }
        }
        t
    }

    /// All agents, sorted by id.
    pub fn agents(&self, town: &Town) -> Vec<AgentState> {
        let mut v: Vec<AgentState> = self
            .vehicles
            .iter()
            .map(|v| vehicle_state(town, v))
            .collect();
        v.extend(self.peds.iter().map(pstate));
        v.sort_by_key(|a| a.id);
        v
    }

    /// Advances by `dt`; `fixed` are the agents traffic does not move (the ego, scripted
    /// agents): vehicles follow and yield to them, pedestrians keep clear of them.
    pub fn step(&mut self, town: &Town, dt: f32, now: f32, fixed: &[AgentState]) {
        let mut all = self.agents(town);
        all.extend_from_slice(fixed);
        // Vehicles, in id order (deterministic; each sees the others' start-of-step state).
        for vi in 0..self.vehicles.len() {
            if self.vehicles[vi].parked.is_some() {
                continue;
            }
            self.plan_ahead(town, vi);
            let (path, stop) = self.path_and_stopline(town, vi, now);
            let v = &self.vehicles[vi];
            let lead = obstacle_ahead(&path, v.id, v.half, 0.35, &all, 1.0);
            let mut v0 = v.v_des;
            // Slow for turns ahead: a lateral acceleration of ~2 m/s^2 at most.
            let mut d = 0.0;
            for (k, l) in v.lanes.iter().enumerate() {
                let lane = &town.lanes[*l];
                for (i, kap) in lane.kappa.iter().enumerate() {
                    let ds = lane.s[i] - if k == 0 { v.s } else { 0.0 } + d;
                    if !(0.0..=35.0).contains(&ds) {
                        continue;
                    }
                    let vc = (2.0 / kap.max(1e-3)).sqrt();
                    v0 = v0.min((vc * vc + 2.0 * 1.5 * ds).sqrt());
                }
                d += lane.length() - if k == 0 { v.s } else { 0.0 };
            }
            let mut a = idm(
                v.v,
                v0,
                lead.map(|(g, vl, p)| (g - if p { 2.0 } else { 0.0 }, vl)),
                1.4,
                2.0,
                1.5,
                2.0,
            );
            if let Some(gap) = stop {
                a = a.min(idm(v.v, v0, Some((gap, 0.0)), 1.4, 2.0, 1.0, 0.8));
            }
            let a = a.clamp(-8.0, 2.0);
            let v = &mut self.vehicles[vi];
            let nv = (v.v + a * dt).max(0.0);
            v.s += 0.5 * (v.v + nv) * dt;
            v.a = if nv == 0.0 && a < 0.0 { 0.0 } else { a };
            v.v = nv;
            while v.lanes.len() > 1 && v.s > town.lanes[v.lanes[0]].length() {
                v.s -= town.lanes[v.lanes[0]].length();
                v.lanes.remove(0);
            }
            // Release reservations once the rear is clear of the connector.
            let id = v.id;
            let cur = v.lanes[0];
            let keep = if town.lanes[cur].is_connector() {
                Some(cur)
            } else if v.s < v.half.x + 1.0 {
                town.lanes[cur].pred.first().copied()
            } else {
                None
            };
            let next_conn = v
                .lanes
                .get(1)
                .copied()
                .filter(|&l| town.lanes[l].is_connector());
            let held_next = next_conn.filter(|&c| self.reservations.holds(id, c));
            self.reservations
                .held
                .retain(|&(c, h)| h != id || Some(c) == keep || Some(c) == held_next);
        }
        self.step_peds(town, dt, now, &all);
    }

    /// Keeps at least two lanes of plan ahead, choosing live successors at random.
    fn plan_ahead(&mut self, town: &Town, vi: usize) {
        while self.vehicles[vi].lanes.len() < 3 {
            let last = *self.vehicles[vi].lanes.last().unwrap();
            let succ: Vec<usize> = town.lanes[last]
                .succ
                .iter()
                .copied()
                .filter(|&s| town.lanes[s].live)
                .collect();
            if succ.is_empty() {
                break;
            }
            let pick = succ[self.rng.int(0, succ.len() - 1)];
            self.vehicles[vi].lanes.push(pick);
        }
    }

    /// The path ahead (40 m) and, when the next junction is not granted, the gap to its stop line.
    fn path_and_stopline(&mut self, town: &Town, vi: usize, now: f32) -> (PathAhead, Option<f32>) {
        let v = &self.vehicles[vi];
        let mut pts = Vec::new();
        let mut remaining = 40.0f32;
        let mut stop = None;
        let mut dist_to_lane_end = 0.0;
        for (k, &l) in v.lanes.iter().enumerate() {
            let lane = &town.lanes[l];
            let s0 = if k == 0 { v.s } else { 0.0 };
            if k == 0 {
                pts.push(lane.at(s0).0);
            }
            for i in 0..lane.pts.len() {
                if lane.s[i] > s0 && lane.s[i] - s0 <= remaining {
                    pts.push(lane.pts[i]);
                }
            }
            let used = lane.length() - s0;
            if k > 0 && lane.is_connector() && stop.is_none() {
                // Ask for the junction early enough to stop comfortably if refused.
                let need = v.v * v.v / (2.0 * 2.5) + 8.0;
                if dist_to_lane_end < need {
                    let id = v.id;
                    if !self.reservations.request(town, l, id, now) {
                        stop = Some(dist_to_lane_end - v.half.x - 0.5);
                    }
                }
                break;
            }
            dist_to_lane_end += used;
            remaining -= used;
            if remaining <= 0.0 {
                break;
            }
        }
        if pts.len() < 2 {
            let (p, d) = town.lanes[v.lanes[0]].at(v.s);
            pts = vec![p, p + d * 0.5];
        }
        (PathAhead::new(pts), stop)
    }

    fn step_peds(&mut self, town: &Town, dt: f32, now: f32, all: &[AgentState]) {
        let vehicles: Vec<AgentState> = all
            .iter()
            .filter(|a| a.kind.is_vehicle())
            .cloned()
            .collect();
        let mut positions: Vec<(u32, Vec2, f32)> =
            self.peds.iter().map(|p| (p.id, p.pos, p.radius)).collect();
        for pi in 0..self.peds.len() {
            let road = &town.roads[self.peds[pi].road];
            let len = road.length();
            let p = &mut self.peds[pi];
            let mut target: Option<Vec2> = None;
            match p.mode {
                PedMode::Walk => {
                    let ns = p.s + p.dir * p.v_des * dt;
                    let cross_s = if p.dir > 0.0 { len - 2.3 } else { 2.3 };
                    let passing = (p.s - cross_s) * (ns - cross_s) <= 0.0;
                    let jaywalk = p.s > 10.0 && p.s < len - 10.0 && self.rng.f32() < dt / 90.0;
                    if (passing && p.cross_at_end) || jaywalk {
                        p.mode = PedMode::Wait { since: now };
                        p.v = 0.0;
                    } else if ns <= 0.3 || ns >= len - 0.3 {
                        p.dir = -p.dir;
                        p.cross_at_end = self.rng.f32() < 0.6;
                    } else {
                        target = Some(sidewalk_point(town, p.road, p.side, p.lat, ns));
                    }
                }
                PedMode::Wait { since } => {
                    let from = p.pos;
                    let to = sidewalk_point(town, p.road, -p.side, self.rng.range(-1.0, 0.2), p.s);
                    let mid = (from + to) * 0.5;
                    let gap_ok = vehicles.iter().all(|v| {
                        let d = v.pos().distance(mid);
                        d > 6.0 + 3.5 * v.speed && !(v.speed < 0.5 && d < 6.0)
                    });
                    // Parked cars block mid-block crossings (and hide the walker).
                    let parked_near = vehicles
                        .iter()
                        .any(|v| v.parked && v.pos().distance(from) < 7.0);
                    if gap_ok && !parked_near {
                        p.mode = PedMode::Cross { from, to };
                    } else if now - since > 15.0 || parked_near {
                        p.mode = PedMode::Walk;
                        p.dir = -p.dir;
                        p.cross_at_end = false;
                    }
                }
                PedMode::Cross { from: _, to } => {
                    if p.pos.distance(to) < 0.15 {
                        p.side = -p.side;
                        p.lat = sidewalk_lat(town, p.road, p.side, p.pos, p.s);
                        p.mode = PedMode::Walk;
                        p.dir = if self.rng.f32() < 0.5 { -1.0 } else { 1.0 };
                        p.cross_at_end = self.rng.f32() < 0.4;
                    } else {
                        let d = to - p.pos;
                        target = Some(p.pos + d.clamp_length_max(p.v_des * dt * 1.15));
                    }
                }
            }
            let Some(tgt) = target else {
                p.v = 0.0;
                continue;
            };
            // Move only where nobody is: pedestrians never walk into anyone, and each one sees
            // the others' current positions, so the no-overlap invariant holds every step.
            let me = p.id;
            let r = p.radius;
            let free_peds = positions
                .iter()
                .all(|&(id, q, rq)| id == me || q.distance(tgt) >= r + rq + 0.08);
            let trial = AgentState {
                id: me,
                kind: AgentKind::Pedestrian,
                x: tgt.x,
                y: tgt.y,
                yaw: 0.0,
                length: 2.0 * r,
                width: 2.0 * r,
                height: 1.7,
                speed: 0.0,
                parked: false,
                color: [0; 3],
            };
            let free_veh = vehicles.iter().all(|v| !v.overlaps(&trial, 0.4));
            if free_peds && free_veh {
                let step = tgt - p.pos;
                if step.length() > 1e-4 {
                    p.yaw = step.to_angle();
                }
                p.v = step.length() / dt;
                p.pos = tgt;
                if let PedMode::Walk = p.mode {
                    p.s = (p.s + p.dir * p.v_des * dt).clamp(0.0, len);
                }
                p.blocked = 0.0;
                positions[pi].1 = tgt;
            } else {
                p.v = 0.0;
                p.blocked += dt;
                if p.blocked > 3.0 {
                    p.blocked = 0.0;
                    match p.mode {
                        PedMode::Walk => p.dir = -p.dir,
                        PedMode::Cross { from, to } => {
                            p.mode = PedMode::Cross { from: to, to: from }
                        }
                        PedMode::Wait { .. } => {}
                    }
                    if let PedMode::Cross { .. } = p.mode {
                        // Walking back: it returns to the side it came from.
                        p.side = -p.side;
                    }
                }
            }
        }
    }
}

fn sidewalk_offset(town: &Town, road: usize, lat: f32) -> f32 {
    town.roads[road].half_width() + SIDEWALK_W * 0.5 + lat
}

fn sidewalk_point(town: &Town, road: usize, side: f32, lat: f32, s: f32) -> Vec2 {
    let r = &town.roads[road];
    let k = (s.max(0.0) as usize).min(r.center.len() - 2);
    let t = (s - k as f32).clamp(0.0, 1.0);
    let c = r.center[k].lerp(r.center[k + 1], t);
    let n = r.normal(k).lerp(r.normal(k + 1), t).normalize();
    c + n * side * sidewalk_offset(town, road, lat)
}

fn sidewalk_lat(town: &Town, road: usize, side: f32, p: Vec2, s: f32) -> f32 {
    let r = &town.roads[road];
    let k = (s.max(0.0) as usize).min(r.center.len() - 1);
    let d = (p - r.center[k]).dot(r.normal(k)) * side;
    (d - r.half_width() - SIDEWALK_W * 0.5).clamp(-1.1, 1.1)
}

fn sidewalk_dir(town: &Town, road: usize, s: f32, dir: f32) -> Vec2 {
    let r = &town.roads[road];
    let k = (s.max(0.0) as usize).min(r.center.len() - 2);
    (r.center[k + 1] - r.center[k]).normalize() * dir
}

fn vstate(v: &Vehicle, p: Vec2, yaw: f32) -> AgentState {
    AgentState {
        id: v.id,
        kind: v.kind,
        x: p.x,
        y: p.y,
        yaw,
        length: v.half.x * 2.0,
        width: v.half.y * 2.0,
        height: v.height,
        speed: v.v,
        parked: v.parked.is_some(),
        color: v.color,
    }
}

pub fn vehicle_state(town: &Town, v: &Vehicle) -> AgentState {
    if let Some((p, yaw)) = v.parked {
        return vstate(v, p, yaw);
    }
    let (p, d) = town.lanes[v.lanes[0]].at(v.s);
    vstate(v, p, d.to_angle())
}

fn pstate(p: &Pedestrian) -> AgentState {
    AgentState {
        id: p.id,
        kind: AgentKind::Pedestrian,
        x: p.pos.x,
        y: p.pos.y,
        yaw: p.yaw,
        length: 2.0 * p.radius,
        width: 2.0 * p.radius,
        height: p.height,
        speed: p.v,
        parked: false,
        color: p.color,
    }
}
