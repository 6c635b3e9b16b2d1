//! Agent state shared by traffic, the ego, labels and the renderer: `AgentState` (one vehicle
//! or pedestrian at one instant, world frame, metres/radians), `EgoState` (the ego's
//! [x, y, heading, curvature, speed, accel]) and `Snapshot` (everything at one instant).
//! Also the geometric car-following query ("what is ahead of me along my path").

use glam::Vec2;
use serde::{Deserialize, Serialize};

use super::town::boxes_overlap;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    Car,
    Van,
    Truck,
    Pedestrian,
}

impl AgentKind {
    pub fn is_vehicle(self) -> bool {
        self != AgentKind::Pedestrian
    }
}

/// One agent at one instant. Vehicles are boxes (length along yaw, width across); pedestrians
/// are vertical cylinders of diameter `width`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    pub id: u32,
    pub kind: AgentKind,
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub speed: f32,
    pub parked: bool,
    pub color: [u8; 3],
}

impl AgentState {
    pub fn pos(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }
    pub fn dir(&self) -> Vec2 {
        Vec2::from_angle(self.yaw)
    }
    pub fn half(&self) -> Vec2 {
        Vec2::new(self.length * 0.5, self.width * 0.5)
    }
    pub fn vel(&self) -> Vec2 {
        self.dir() * self.speed
    }
    /// Footprint corners (pedestrians: the square around the circle).
    pub fn corners(&self) -> [Vec2; 4] {
        let (d, h) = (self.dir(), self.half());
        let (a, b) = (d * h.x, d.perp() * h.y);
        let c = self.pos();
        [c + a + b, c + a - b, c - a - b, c - a + b]
    }
    /// Footprints overlap (boxes exactly; pedestrian circles as their bounding squares only
    /// against boxes, as circles against each other).
    pub fn overlaps(&self, o: &AgentState, margin: f32) -> bool {
        if self.kind == AgentKind::Pedestrian && o.kind == AgentKind::Pedestrian {
            return self.pos().distance(o.pos()) < 0.5 * (self.width + o.width) + margin;
        }
        boxes_overlap(
            self.pos(),
            self.dir(),
            self.half() + margin * 0.5,
            o.pos(),
            o.dir(),
            o.half() + margin * 0.5,
        )
    }
}

/// The ego state [x, y, heading, curvature, speed, accel]: the planner's state type, so the
/// world, the data set and the engine speak one state.
pub use crate::plan::EgoState;

/// Ego box size (m): a mid-size car; the ego origin is the box centre on the ground.
pub const EGO_LENGTH: f32 = 4.6;
pub const EGO_WIDTH: f32 = 1.9;
pub const EGO_HEIGHT: f32 = 1.6;
/// Agent id reserved for the ego in reservations and snapshots.
pub const EGO_ID: u32 = 0;

/// Everything that moves, at one instant (world frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub time: f64,
    pub ego: EgoState,
    /// Sorted by id.
    pub agents: Vec<AgentState>,
}

impl Snapshot {
    pub fn ego_agent(&self) -> AgentState {
        AgentState {
            id: EGO_ID,
            kind: AgentKind::Car,
            x: self.ego.x,
            y: self.ego.y,
            yaw: self.ego.heading,
            length: EGO_LENGTH,
            width: EGO_WIDTH,
            height: EGO_HEIGHT,
            speed: self.ego.speed,
            parked: false,
            color: [200, 200, 205],
        }
    }
    pub fn find(&self, id: u32) -> Option<&AgentState> {
        self.agents
            .binary_search_by_key(&id, |a| a.id)
            .ok()
            .map(|i| &self.agents[i])
    }
}

/// A path ahead of a vehicle (from its centre), for "what is in front of me" queries.
pub struct PathAhead {
    pub pts: Vec<Vec2>,
    pub cum: Vec<f32>,
}

impl PathAhead {
    pub fn new(pts: Vec<Vec2>) -> Self {
        let cum = super::town::cumulative(&pts);
        PathAhead { pts, cum }
    }
    pub fn length(&self) -> f32 {
        *self.cum.last().unwrap_or(&0.0)
    }
    /// (arc length, lateral distance) of the closest point of the path to `p`; None if it is
    /// behind the start.
    pub fn project(&self, p: Vec2) -> Option<(f32, f32)> {
        let mut best: Option<(f32, f32)> = None;
        for k in 0..self.pts.len().saturating_sub(1) {
            let (a, b) = (self.pts[k], self.pts[k + 1]);
            let ab = b - a;
            let l2 = ab.length_squared();
            if l2 < 1e-9 {
                continue;
            }
            let t = (p - a).dot(ab) / l2;
            if k == 0 && t < 0.0 {
                continue;
            }
            let t = t.clamp(0.0, 1.0);
            let d = p.distance(a + ab * t);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((self.cum[k] + t * l2.sqrt(), d));
            }
        }
        best
    }
}

/// The nearest obstacle along `path`: (gap from my front to its nearest corner, its speed along
/// my path, whether it is a pedestrian). `half` is my half size; `lat_margin` widens the corridor.
pub fn obstacle_ahead(
    path: &PathAhead,
    me_id: u32,
    half: Vec2,
    lat_margin: f32,
    others: &[AgentState],
    ped_lookahead_s: f32,
) -> Option<(f32, f32, bool)> {
    let start = *path.pts.first()?;
    let reach = path.length() + 8.0;
    let mut best: Option<(f32, f32, bool)> = None;
    for o in others {
        if o.id == me_id || o.pos().distance_squared(start) > reach * reach {
            continue;
        }
        let ped = o.kind == AgentKind::Pedestrian;
        let mut pts: Vec<Vec2> = o.corners().to_vec();
        if ped {
            // A walking pedestrian may step into the path: also test where it will be.
            let fut = o.pos() + o.vel() * ped_lookahead_s;
            pts.push(fut);
            pts.push(o.pos());
        }
        let corridor = half.y + lat_margin + if ped { 0.6 } else { 0.0 };
        let mut smin = f32::INFINITY;
        for p in pts {
            if let Some((s, d)) = path.project(p)
                && d < corridor
                && s > 0.0
            {
                smin = smin.min(s);
            }
        }
        if smin.is_finite() {
            let gap = smin - half.x;
            // Its velocity along my path near where it sits.
            let v_along = if ped {
                0.0
            } else {
                let (_, dir) = super::town::polyline_at(&path.pts, &path.cum, smin);
                o.vel().dot(dir).max(0.0)
            };
            if best.is_none_or(|(g, _, _)| gap < g) {
                best = Some((gap, v_along, ped));
            }
        }
    }
    best
}

/// Intelligent-driver-model acceleration toward `v0` behind a leader at `gap` moving at `vl`.
#[allow(clippy::too_many_arguments)]
pub fn idm(
    v: f32,
    v0: f32,
    gap: Option<(f32, f32)>,
    a_max: f32,
    b: f32,
    t_head: f32,
    s0: f32,
) -> f32 {
    let free = a_max * (1.0 - (v / v0.max(0.1)).powi(4));
    let Some((gap, vl)) = gap else {
        return free;
    };
    let dv = v - vl;
    let s_star = s0 + (v * t_head + v * dv / (2.0 * (a_max * b).sqrt())).max(0.0);
    let g = gap.max(0.05);
    free - a_max * (s_star / g).powi(2)
}

/// Distance (m) between the footprints of `a` and `b` (0 when they overlap). Pedestrians count
/// as their bounding squares, as in `AgentState::overlaps` against boxes.
pub fn footprint_distance(a: &AgentState, b: &AgentState) -> f32 {
    if a.overlaps(b, 0.0) {
        return 0.0;
    }
    fn point_segment(p: Vec2, s0: Vec2, s1: Vec2) -> f32 {
        let d = s1 - s0;
        let t = ((p - s0).dot(d) / d.length_squared().max(1e-12)).clamp(0.0, 1.0);
        p.distance(s0 + d * t)
    }
    let (ca, cb) = (a.corners(), b.corners());
    let mut best = f32::INFINITY;
    for (pts, poly) in [(&ca, &cb), (&cb, &ca)] {
        for &p in pts.iter() {
            for k in 0..4 {
                best = best.min(point_segment(p, poly[k], poly[(k + 1) % 4]));
            }
        }
    }
    best
}

/// Time to collision (s): when the footprints of `a` and `b` would first overlap if both kept
/// their current velocity (straight, at constant speed), checked every `step` seconds up to
/// `horizon`; 0 when they overlap now, None when not within the horizon.
pub fn time_to_collision(a: &AgentState, b: &AgentState, horizon: f32, step: f32) -> Option<f32> {
    let (va, vb) = (a.vel(), b.vel());
    let n = (horizon / step).round() as usize;
    let (mut pa, mut pb) = (a.clone(), b.clone());
    for k in 0..=n {
        let t = k as f32 * step;
        pa.x = a.x + va.x * t;
        pa.y = a.y + va.y * t;
        pb.x = b.x + vb.x * t;
        pb.y = b.y + vb.y * t;
        if pa.overlaps(&pb, 0.0) {
            return Some(t);
        }
    }
    None
}
