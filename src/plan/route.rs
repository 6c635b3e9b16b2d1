//! The route in the planner's own form: the lane-centre polyline (ego frame of t0) resampled at
//! `ROUTE_DS` spacing from `ROUTE_S0` metres behind the ego's projection, as `ROUTE_POINTS`
//! points (x, y, heading, curvature), plus the ego's lateral offset and heading error to it
//! and the goal point the route term measures against. Shared by the GPU kernels (as the
//! first `4 * ROUTE_POINTS` floats of the ctx tensor) and the CPU references.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::plan::State;

/// Points of the resampled route (covers `ROUTE_S0 .. ROUTE_S0 + 127 * ROUTE_DS` metres).
pub const ROUTE_POINTS: usize = 128;
/// Spacing of the resampled route (m).
pub const ROUTE_DS: f32 = 1.0;
/// Arc length of the first resampled point relative to the ego's projection (m).
pub const ROUTE_S0: f32 = -8.0;
/// Acceleration magnitude of the reference speed profile that places the goal (m/s^2).
pub const GOAL_ACCEL: f32 = 1.0;
/// Planning horizon (s): ten states 0.5 s apart.
pub const HORIZON: f32 = 5.0;

/// What the global planner hands the motion planner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Route {
    /// Lane centre to follow, ego frame of t0, in driving order (>= 2 distinct points; a
    /// smooth polyline with spacing <= 2 m gives smooth headings and curvatures).
    pub centre: Vec<[f32; 2]>,
    /// Lane width (m).
    pub lane_width: f32,
    /// Same-direction lanes to the left of the route lane (lane-change targets; the sampler
    /// offers changes of up to two lanes either way).
    pub lanes_left: u32,
    /// Same-direction lanes to the right of the route lane.
    pub lanes_right: u32,
    /// Reference speed along the route (m/s): the goal point is where a car starting at the
    /// ego's speed and moving toward this speed at `GOAL_ACCEL` is after `HORIZON` seconds.
    pub speed: f32,
}

impl Route {
    /// A straight lane along +x through the ego, `lanes_left` / `lanes_right` neighbours.
    pub fn straight(lane_width: f32, lanes_left: u32, lanes_right: u32, speed: f32) -> Route {
        Route {
            centre: vec![[-10.0, 0.0], [150.0, 0.0]],
            lane_width,
            lanes_left,
            lanes_right,
            speed,
        }
    }

    /// An arc of signed `curvature` (1/m, left positive) starting at the ego heading along +x.
    pub fn arc(curvature: f32, lane_width: f32, speed: f32) -> Route {
        let mut centre = vec![[-10.0, 0.0]];
        for i in 0..=150 {
            let s = i as f32;
            if curvature.abs() < 1e-6 {
                centre.push([s, 0.0]);
            } else {
                let th = curvature * s;
                centre.push([th.sin() / curvature, (1.0 - th.cos()) / curvature]);
            }
        }
        Route {
            centre,
            lane_width,
            lanes_left: 0,
            lanes_right: 0,
            speed,
        }
    }
}

/// The resampled route and the ego's relation to it.
#[derive(Clone, Debug, PartialEq)]
pub struct RouteFrame {
    /// (x, y, heading, curvature) at arc length `ROUTE_S0 + j * ROUTE_DS`.
    pub pts: Vec<[f32; 4]>,
    /// Signed lateral offset of the ego from the lane centre (left positive).
    pub d0: f32,
    /// Ego heading minus route heading at the projection (rad, wrapped).
    pub dpsi: f32,
    /// [`Route::lane_width`] (m).
    pub lane_width: f32,
    /// [`Route::lanes_left`].
    pub lanes_left: u32,
    /// [`Route::lanes_right`].
    pub lanes_right: u32,
    /// Where the route term measures the end point against (see [`Route::speed`]).
    pub goal: [f32; 2],
    /// [`Route::speed`] (m/s).
    pub speed: f32,
    /// The ego position the frame was built for (where the first projection starts).
    pub ego: [f32; 2],
}

fn wrap(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    a - t * ((a + std::f32::consts::PI) / t).floor()
}

impl RouteFrame {
    /// Resamples `route` around the ego (`ego`'s x, y, heading in the route's frame). Errors name
    /// the field: a lane width that is not finite or not above 0.5 m, a negative or non-finite
    /// speed, a non-finite coordinate, or fewer than two distinct centre points.
    pub fn new(route: &Route, ego: &State) -> Result<RouteFrame> {
        if !(route.lane_width.is_finite() && route.lane_width > 0.5) {
            return Err(Error::param(
                "route.lane_width",
                format!("{} m", route.lane_width),
            ));
        }
        if !(route.speed.is_finite() && route.speed >= 0.0) {
            return Err(Error::param("route.speed", format!("{} m/s", route.speed)));
        }
        if route.centre.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::param(
                "route.centre",
                "holds a non-finite coordinate",
            ));
        }
        // Distinct points and cumulative arc length.
        let mut pts: Vec<[f32; 2]> = Vec::with_capacity(route.centre.len());
        for &p in &route.centre {
            if pts
                .last()
                .is_none_or(|q: &[f32; 2]| (p[0] - q[0]).hypot(p[1] - q[1]) > 1e-4)
            {
                pts.push(p);
            }
        }
        if pts.len() < 2 {
            return Err(Error::param(
                "route.centre",
                "needs at least two distinct points",
            ));
        }
        let mut cum = vec![0f32; pts.len()];
        for i in 1..pts.len() {
            cum[i] = cum[i - 1] + (pts[i][0] - pts[i - 1][0]).hypot(pts[i][1] - pts[i - 1][1]);
        }
        // Ego projection: closest point over all segments.
        let (mut best, mut s_ego, mut d_ego) = (f32::INFINITY, 0f32, 0f32);
        for i in 0..pts.len() - 1 {
            let (a, b) = (pts[i], pts[i + 1]);
            let len = cum[i + 1] - cum[i];
            let (tx, ty) = ((b[0] - a[0]) / len, (b[1] - a[1]) / len);
            let (ex, ey) = (ego.x - a[0], ego.y - a[1]);
            let first = i == 0;
            let last = i == pts.len() - 2;
            let mut u = ex * tx + ey * ty;
            // Extrapolate beyond the ends so an ego before/after the polyline projects onto
            // its extension.
            if !first {
                u = u.max(0.0);
            }
            if !last {
                u = u.min(len);
            }
            let (px, py) = (a[0] + tx * u, a[1] + ty * u);
            let dist = (ego.x - px).hypot(ego.y - py);
            if dist < best {
                best = dist;
                s_ego = cum[i] + u;
                d_ego = tx * (ego.y - a[1]) - ty * (ego.x - a[0]);
            }
        }
        let at = |s: f32| -> [f32; 2] {
            let i = match cum.iter().position(|&c| c > s) {
                Some(0) => 0,
                Some(k) => k - 1,
                None => pts.len() - 2,
            };
            let len = cum[i + 1] - cum[i];
            let u = (s - cum[i]) / len;
            [
                pts[i][0] + (pts[i + 1][0] - pts[i][0]) * u,
                pts[i][1] + (pts[i + 1][1] - pts[i][1]) * u,
            ]
        };
        let xy: Vec<[f32; 2]> = (0..ROUTE_POINTS)
            .map(|j| at(s_ego + ROUTE_S0 + j as f32 * ROUTE_DS))
            .collect();
        // Headings by central differences, unwrapped so that linear interpolation is valid.
        let mut th = vec![0f32; ROUTE_POINTS];
        for j in 0..ROUTE_POINTS {
            let (a, b) = (xy[j.saturating_sub(1)], xy[(j + 1).min(ROUTE_POINTS - 1)]);
            th[j] = (b[1] - a[1]).atan2(b[0] - a[0]);
            if j > 0 {
                th[j] = th[j - 1] + wrap(th[j] - th[j - 1]);
            }
        }
        let mut out = Vec::with_capacity(ROUTE_POINTS);
        for j in 0..ROUTE_POINTS {
            let (a, b) = (j.saturating_sub(1), (j + 1).min(ROUTE_POINTS - 1));
            let k = (th[b] - th[a]) / ((b - a) as f32 * ROUTE_DS);
            out.push([xy[j][0], xy[j][1], th[j], k]);
        }
        let mut f = RouteFrame {
            pts: out,
            d0: d_ego,
            dpsi: 0.0,
            lane_width: route.lane_width,
            lanes_left: route.lanes_left,
            lanes_right: route.lanes_right,
            goal: [0.0, 0.0],
            speed: route.speed,
            ego: [ego.x, ego.y],
        };
        let (_, th0, _) = f.eval(0.0);
        f.dpsi = wrap(ego.heading - th0);
        let (g, _, _) = f.eval(goal_progress(ego.speed.max(0.0), route.speed));
        f.goal = g;
        Ok(f)
    }

    /// Position, heading and curvature at arc length `s` from the ego's projection; linear
    /// interpolation, positions extrapolated past the ends. Same arithmetic as plan_sample.wgsl.
    pub fn eval(&self, s: f32) -> ([f32; 2], f32, f32) {
        let rs = (s - ROUTE_S0) / ROUTE_DS;
        let idx = rs.floor().clamp(0.0, (ROUTE_POINTS - 2) as f32) as usize;
        let f = rs - idx as f32;
        let fc = f.clamp(0.0, 1.0);
        let (a, b) = (self.pts[idx], self.pts[idx + 1]);
        (
            [mix(a[0], b[0], f), mix(a[1], b[1], f)],
            mix(a[2], b[2], fc),
            mix(a[3], b[3], fc),
        )
    }

    /// Arc length and signed lateral offset of `p`: two Newton steps of the projection from
    /// `s` (same arithmetic as `route_project` in plan_cost.wgsl).
    pub fn project(&self, p: [f32; 2], s_in: f32) -> (f32, f32) {
        let mut s = s_in;
        let mut d = 0.0;
        for _ in 0..2 {
            let rs = (s - ROUTE_S0) / ROUTE_DS;
            let idx = rs.floor().clamp(0.0, (ROUTE_POINTS - 2) as f32) as usize;
            let f = rs - idx as f32;
            let (a, b) = (self.pts[idx], self.pts[idx + 1]);
            let tx = (b[0] - a[0]) / ROUTE_DS;
            let ty = (b[1] - a[1]) / ROUTE_DS;
            let ex = p[0] - (a[0] + tx * f * ROUTE_DS);
            let ey = p[1] - (a[1] + ty * f * ROUTE_DS);
            s += ex * tx + ey * ty;
            d = tx * ey - ty * ex;
        }
        (s, d)
    }

    /// The route as ctx floats (x, y, heading, curvature per point).
    pub fn ctx(&self) -> impl Iterator<Item = f32> + '_ {
        self.pts.iter().flatten().copied()
    }
}

/// WGSL `mix`: `a * (1 - t) + b * t`.
pub fn mix(a: f32, b: f32, t: f32) -> f32 {
    a * (1.0 - t) + b * t
}

/// Distance covered in `HORIZON` s starting at `v0` and moving toward `v_ref` at `GOAL_ACCEL`.
pub fn goal_progress(v0: f32, v_ref: f32) -> f32 {
    let dv = v_ref - v0;
    let t_r = (dv.abs() / GOAL_ACCEL).min(HORIZON);
    let a = GOAL_ACCEL * dv.signum();
    let v_r = v0 + a * t_r;
    v0 * t_r + 0.5 * a * t_r * t_r + v_r * (HORIZON - t_r)
}
