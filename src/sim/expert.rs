//! The ego vehicle: either the expert driver (follows a lane-level route from the global
//! planner along a smooth reference path, lane changes blended in, IDM speed with curve and
//! stop anticipation, yields at junctions, brakes for vehicles and pedestrians) or an external
//! controller giving (accel, curvature) to a kinematic model. State: `EgoState`.

use glam::Vec2;

use super::agents::{
    AgentState, EGO_ID, EGO_LENGTH, EGO_WIDTH, EgoState, PathAhead, idm, obstacle_ahead,
};
use super::town::{LANE_W, LaneKind, Route, Town, cumulative, curvature, resample};
use super::traffic::Reservations;

/// External command for a planner driving the ego instead of the expert.
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct EgoControl {
    /// Longitudinal acceleration (m/s^2).
    pub accel: f32,
    /// Path curvature (1/m, left positive).
    pub curvature: f32,
}

/// The reference path the route becomes: points every 0.5 m with heading and curvature.
#[derive(Clone, Debug)]
pub struct RefPath {
    pub pts: Vec<Vec2>,
    pub s: Vec<f32>,
    pub heading: Vec<f32>,
    pub kappa: Vec<f32>,
    /// (connector lane, s where it starts, s where it ends).
    pub connectors: Vec<(usize, f32, f32)>,
}

impl RefPath {
    pub fn length(&self) -> f32 {
        *self.s.last().unwrap()
    }
    /// (position, heading, curvature) at arc length s.
    pub fn at(&self, s: f32) -> (Vec2, f32, f32) {
        let s = s.clamp(0.0, self.length());
        let i = match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i,
            Err(i) => i.saturating_sub(1),
        }
        .min(self.pts.len() - 2);
        let t = ((s - self.s[i]) / (self.s[i + 1] - self.s[i]).max(1e-6)).clamp(0.0, 1.0);
        let p = self.pts[i].lerp(self.pts[i + 1], t);
        let mut dh = self.heading[i + 1] - self.heading[i];
        dh = (dh + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
        (
            p,
            self.heading[i] + dh * t,
            self.kappa[i] + (self.kappa[i + 1] - self.kappa[i]) * t,
        )
    }

    /// Builds the path of `route` starting at arc length `s0` of its first lane.
    pub fn from_route(town: &Town, route: &Route, s0: f32) -> RefPath {
        let mut raw: Vec<Vec2> = Vec::new();
        let mut connectors = Vec::new();
        let mut i = 0;
        let lanes = &route.lanes;
        let push = |raw: &mut Vec<Vec2>, p: Vec2| {
            if raw.last().is_none_or(|q: &Vec2| q.distance(p) > 0.05) {
                raw.push(p);
            }
        };
        while i < lanes.len() {
            let l = &town.lanes[lanes[i]];
            match l.kind {
                LaneKind::Connector { .. } => {
                    let start = cumulative(&raw).last().copied().unwrap_or(0.0);
                    for p in &l.pts {
                        push(&mut raw, *p);
                    }
                    connectors.push((lanes[i], start, start + l.length()));
                    i += 1;
                }
                LaneKind::Road { road, fwd, .. } => {
                    // A run of lanes on one road joined by lane changes.
                    let mut run = vec![lanes[i]];
                    while i + run.len() < lanes.len() {
                        let nxt = lanes[i + run.len()];
                        let same_road = matches!(town.lanes[nxt].kind,
                            LaneKind::Road { road: r2, fwd: f2, .. } if r2 == road && f2 == fwd);
                        if same_road {
                            run.push(nxt);
                        } else {
                            break;
                        }
                    }
                    let offs: Vec<f32> = run
                        .iter()
                        .map(|&li| match town.lanes[li].kind {
                            LaneKind::Road { index, .. } => (index as f32 + 0.5) * LANE_W,
                            _ => 0.0,
                        })
                        .collect();
                    let r = &town.roads[road];
                    let n = r.center.len();
                    let k0 = if i == 0 {
                        (s0.round() as usize).min(n - 2)
                    } else {
                        0
                    };
                    let k1 = n - 1;
                    let m = run.len() - 1;
                    let span = (k1 - k0) as f32;
                    let width = (span / (m as f32 + 1.0) - 6.0).clamp(8.0, 30.0);
                    let off_at = |k: usize| {
                        let mut o = offs[0];
                        for j in 0..m {
                            let centre =
                                k0 as f32 + span * (j as f32 + 1.0) / (m as f32 + 1.0) - 3.0;
                            let u = ((k as f32 - (centre - width * 0.5)) / width).clamp(0.0, 1.0);
                            let sm = u * u * (3.0 - 2.0 * u);
                            o += (offs[j + 1] - offs[j]) * sm;
                        }
                        o
                    };
                    for k in k0..=k1 {
                        let kk = if fwd { k } else { n - 1 - k };
                        let left = if fwd { r.normal(kk) } else { -r.normal(kk) };
                        push(&mut raw, r.center[kk] - left * off_at(k));
                    }
                    i += run.len();
                }
            }
        }
        let pts = resample(&raw, 0.5);
        let s = cumulative(&pts);
        let n = pts.len();
        let heading: Vec<f32> = (0..n)
            .map(|k| (pts[(k + 1).min(n - 1)] - pts[k.saturating_sub(1)]).to_angle())
            .collect();
        let mut heading = heading;
        // Unwrap so interpolation never jumps by 2 pi.
        for k in 1..n {
            let mut d = heading[k] - heading[k - 1];
            d = (d + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
            heading[k] = heading[k - 1] + d;
        }
        let raw_k = curvature(&pts);
        // Smooth the curvature over ~3 m: finite differences on a polyline are noisy.
        let kappa: Vec<f32> = (0..n)
            .map(|k| {
                let (a, b) = (k.saturating_sub(3), (k + 3).min(n - 1));
                raw_k[a..=b].iter().sum::<f32>() / (b - a + 1) as f32
            })
            .collect();
        RefPath {
            pts,
            s,
            heading,
            kappa,
            connectors,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Ego {
    pub state: EgoState,
    pub route: Route,
    pub path: RefPath,
    /// Arc length of the ego along `path` (expert mode), or of its projection.
    pub s: f32,
    pub v_des: f32,
    /// True once an external controller has driven it.
    pub external: bool,
}

impl Ego {
    pub fn new(town: &Town, route: Route, s0: f32, v0: f32, v_des: f32) -> Ego {
        let path = RefPath::from_route(town, &route, s0);
        let (p, h, k) = path.at(0.0);
        Ego {
            state: EgoState {
                x: p.x,
                y: p.y,
                heading: h,
                curvature: k,
                speed: v0,
                accel: 0.0,
            },
            route,
            path,
            s: 0.0,
            v_des,
            external: false,
        }
    }

    pub fn agent(&self) -> AgentState {
        AgentState {
            id: EGO_ID,
            kind: super::agents::AgentKind::Car,
            x: self.state.x,
            y: self.state.y,
            yaw: self.state.heading,
            length: EGO_LENGTH,
            width: EGO_WIDTH,
            height: super::agents::EGO_HEIGHT,
            speed: self.state.speed,
            parked: false,
            color: [200, 200, 205],
        }
    }

    /// Remaining route length (m).
    pub fn remaining(&self) -> f32 {
        (self.path.length() - self.s).max(0.0)
    }

    /// The expert's acceleration command for this step, given the others.
    fn expert_accel(
        &self,
        town: &Town,
        others: &[AgentState],
        res: &mut Reservations,
        now: f32,
    ) -> f32 {
        let half = Vec2::new(EGO_LENGTH * 0.5, EGO_WIDTH * 0.5);
        let v = self.state.speed;
        let look = (v * 4.0 + 25.0).min(self.remaining());
        let mut pts = Vec::new();
        let mut d = 0.0;
        while d <= look {
            pts.push(self.path.at(self.s + d).0);
            d += 1.0;
        }
        pts.push(self.path.at(self.s + look).0);
        let ahead = PathAhead::new(pts);
        let lead = obstacle_ahead(&ahead, EGO_ID, half, 0.5, others, 1.5);
        // Speed limit from curvature ahead and from the end of the route.
        let mut v0 = self.v_des;
        let mut dd = 0.0;
        while dd < 60.0 {
            let (_, _, k) = self.path.at(self.s + dd);
            let vc = (2.0 / k.abs().max(1e-3)).sqrt();
            v0 = v0.min((vc * vc + 2.0 * 1.5 * (dd - 2.0).max(0.0)).sqrt());
            dd += 2.0;
        }
        let mut a = idm(
            v,
            v0,
            lead.map(|(g, vl, ped)| (g - if ped { 2.5 } else { 0.5 }, vl)),
            1.5,
            2.0,
            1.5,
            2.5,
        );
        let to_end = self.remaining() - half.x;
        a = a.min(idm(v, v0, Some((to_end, 0.0)), 1.5, 2.0, 1.0, 1.0));
        // Junctions: ask early; stop at the line when refused.
        for &(conn, cs, ce) in &self.path.connectors {
            if ce < self.s - half.x - 1.0 {
                continue;
            }
            let gap = cs - self.s - half.x - 0.5;
            let need = v * v / (2.0 * 2.5) + 8.0;
            if gap < need && !res.request(town, conn, EGO_ID, now) && gap > -1.0 {
                a = a.min(idm(v, v0, Some((gap.max(0.05), 0.0)), 1.5, 2.0, 1.0, 0.5));
            }
            break;
        }
        a
    }

    /// One step of `dt`: the expert, or the external control when given.
    pub fn step(
        &mut self,
        town: &Town,
        dt: f32,
        control: Option<EgoControl>,
        others: &[AgentState],
        res: &mut Reservations,
        now: f32,
    ) {
        if let Some(c) = control {
            self.external = true;
            let st = &mut self.state;
            let a = c.accel.clamp(-10.0, 5.0);
            let nv = (st.speed + a * dt).max(0.0);
            let vm = 0.5 * (st.speed + nv);
            let k = c.curvature.clamp(-0.5, 0.5);
            st.heading += vm * k * dt;
            st.x += vm * st.heading.cos() * dt;
            st.y += vm * st.heading.sin() * dt;
            st.accel = if nv == 0.0 && a < 0.0 { 0.0 } else { a };
            st.speed = nv;
            st.curvature = k;
            // Progress: project onto the route near the previous progress.
            let mut best = (f32::MAX, self.s);
            let mut s = (self.s - 5.0).max(0.0);
            while s < (self.s + 20.0).min(self.path.length()) {
                let d = self.path.at(s).0.distance(st.pos());
                if d < best.0 {
                    best = (d, s);
                }
                s += 0.25;
            }
            self.s = best.1;
            self.hold_junction(town, res);
            return;
        }
        let a_cmd = self.expert_accel(town, others, res, now);
        let st = &mut self.state;
        // Comfort: limited jerk, except when braking hard is needed.
        let a = if a_cmd < -2.5 {
            a_cmd
        } else {
            a_cmd.clamp(st.accel - 4.0 * dt, st.accel + 2.0 * dt)
        }
        .clamp(-8.0, 2.0);
        let nv = (st.speed + a * dt).max(0.0);
        self.s = (self.s + 0.5 * (st.speed + nv) * dt).min(self.path.length());
        st.accel = if nv == 0.0 && a < 0.0 { 0.0 } else { a };
        st.speed = nv;
        let (p, h, k) = self.path.at(self.s);
        st.x = p.x;
        st.y = p.y;
        st.heading = h;
        st.curvature = k;
        // Release connectors left behind.
        let s = self.s;
        let keep: Vec<usize> = self
            .path
            .connectors
            .iter()
            .filter(|&&(_, cs, ce)| ce > s - EGO_LENGTH * 0.5 - 1.0 && cs < s + 40.0)
            .map(|c| c.0)
            .collect();
        res.held.retain(|&(c, h)| h != EGO_ID || keep.contains(&c));
    }

    /// Under external control the ego holds every connector it is close to, so traffic
    /// yields to it as it would to the expert.
    fn hold_junction(&self, town: &Town, res: &mut Reservations) {
        res.held.retain(|&(_, h)| h != EGO_ID);
        let p = self.state.pos();
        for (li, l) in town.lanes.iter().enumerate() {
            if let LaneKind::Connector { node } = l.kind
                && town.nodes[node].pos.distance(p) < town.nodes[node].radius + 8.0
                && l.pts.iter().any(|q| q.distance(p) < 3.0)
            {
                res.held.push((li, EGO_ID));
            }
        }
    }
}
