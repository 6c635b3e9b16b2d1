//! Closed-loop tracking of a planned trajectory: pure pursuit for steering and PID (with the
//! plan's acceleration as feed-forward) for speed, commanding a kinematic bicycle (rear-axle
//! reference point, the same point the planner's trajectories describe). Run it at
//! `ControllerConfig::rate_hz` (>= 10 Hz) between plans.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::plan::{DT, State, Trajectory};

/// Kinematic bicycle limits.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bicycle {
    /// Wheelbase (m).
    pub wheelbase: f32,
    /// Front-wheel steering limit (rad), either side.
    pub max_steer: f32,
    /// Steering rate limit of the front wheels (rad/s).
    pub max_steer_rate: f32,
    /// Braking limit of the acceleration command (m/s^2, negative).
    pub a_min: f32,
    /// Throttle limit of the acceleration command (m/s^2).
    pub a_max: f32,
}

impl Default for Bicycle {
    fn default() -> Self {
        Bicycle {
            wheelbase: 2.8,
            max_steer: 0.61,
            max_steer_rate: 1.0,
            a_min: -6.0,
            a_max: 3.0,
        }
    }
}

/// The simulated vehicle: rear-axle pose, speed, front-wheel angle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    /// Rear-axle x (m), in the frame the reference is given in.
    pub x: f32,
    /// Rear-axle y (m), same frame.
    pub y: f32,
    /// Heading (rad), counter-clockwise from +x.
    pub heading: f32,
    /// Speed (m/s, >= 0: the bicycle does not reverse).
    pub speed: f32,
    /// Current front-wheel angle (rad, left positive), within the bicycle's limits.
    pub steer: f32,
}

/// One control command; [`Bicycle::step`] clamps it to the limits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Command {
    /// Acceleration (m/s^2).
    pub accel: f32,
    /// Target front-wheel angle (rad, left positive); reached at the steering rate limit.
    pub steer: f32,
}

impl Bicycle {
    /// Advances `v` by `dt` under `cmd` (clamped to the limits), in 10 sub-steps.
    pub fn step(&self, v: &mut Vehicle, cmd: Command, dt: f32) {
        let a = cmd.accel.clamp(self.a_min, self.a_max);
        let target = cmd.steer.clamp(-self.max_steer, self.max_steer);
        let h = dt / 10.0;
        for _ in 0..10 {
            let ds = (target - v.steer).clamp(-self.max_steer_rate * h, self.max_steer_rate * h);
            v.steer += ds;
            let vn = (v.speed + a * h).max(0.0);
            let vm = 0.5 * (v.speed + vn);
            let yaw = vm * v.steer.tan() / self.wheelbase;
            let hm = v.heading + 0.5 * yaw * h;
            v.x += vm * hm.cos() * h;
            v.y += vm * hm.sin() * h;
            v.heading += yaw * h;
            v.speed = vn;
        }
    }
}

/// Gains and rate; documented in docs/planner.md with the tracking error they reach.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControllerConfig {
    /// Control rate (Hz, >= 10): the controller steps the vehicle every 1 / rate_hz seconds.
    pub rate_hz: f32,
    /// Pure-pursuit lookahead = clamp(lookahead_time * speed, lookahead_min, lookahead_max);
    /// this is the time (s).
    pub lookahead_time: f32,
    /// Shortest lookahead (m).
    pub lookahead_min: f32,
    /// Longest lookahead (m).
    pub lookahead_max: f32,
    /// Speed PID on (v_ref - v), added to the reference acceleration: the proportional gain
    /// (m/s^2 per m/s of speed error).
    pub kp: f32,
    /// Integral gain, on the speed error integrated over time (bounded by `i_max`).
    pub ki: f32,
    /// Derivative gain, on the speed error's rate of change.
    pub kd: f32,
    /// Anti-windup bound of the integral (m/s * s).
    pub i_max: f32,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            rate_hz: 20.0,
            lookahead_time: 0.8,
            lookahead_min: 3.0,
            lookahead_max: 20.0,
            kp: 1.2,
            ki: 0.3,
            kd: 0.05,
            i_max: 2.0,
        }
    }
}

/// A time-stamped reference path (rear-axle points) to track.
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    /// (t, x, y, speed, accel), increasing t.
    pub pts: Vec<[f32; 5]>,
}

impl Reference {
    /// The ego state at t = 0 followed by the plan's ten states at 0.5 s steps.
    pub fn from_plan(start: &State, traj: &Trajectory) -> Reference {
        let mut pts = vec![[0.0, start.x, start.y, start.speed, start.accel]];
        for (k, s) in traj.states.iter().enumerate() {
            pts.push([(k + 1) as f32 * DT, s.x, s.y, s.speed, s.accel]);
        }
        Reference { pts }
    }

    /// Speed and acceleration at time `t` (linear, held past the ends).
    pub fn speed_at(&self, t: f32) -> (f32, f32) {
        let p = &self.pts;
        if t <= p[0][0] {
            return (p[0][3], p[0][4]);
        }
        for w in p.windows(2) {
            if t <= w[1][0] {
                let u = (t - w[0][0]) / (w[1][0] - w[0][0]).max(1e-6);
                return (
                    w[0][3] + (w[1][3] - w[0][3]) * u,
                    w[0][4] + (w[1][4] - w[0][4]) * u,
                );
            }
        }
        let l = p[p.len() - 1];
        (l[3], l[4])
    }

    /// Closest point on the polyline: (segment, fraction, signed cross-track distance, left
    /// positive).
    pub fn closest(&self, x: f32, y: f32) -> (usize, f32, f32) {
        let mut best = (0usize, 0f32, f32::INFINITY, 0f32);
        for (i, w) in self.pts.windows(2).enumerate() {
            let (ax, ay, bx, by) = (w[0][1], w[0][2], w[1][1], w[1][2]);
            let (dx, dy) = (bx - ax, by - ay);
            let len2 = dx * dx + dy * dy;
            if len2 < 1e-10 {
                continue;
            }
            let u = (((x - ax) * dx + (y - ay) * dy) / len2).clamp(0.0, 1.0);
            let (px, py) = (ax + dx * u, ay + dy * u);
            let dist = (x - px).hypot(y - py);
            if dist < best.2 {
                let side = (dx * (y - ay) - dy * (x - ax)).signum();
                best = (i, u, dist, side * dist);
            }
        }
        (best.0, best.1, best.3)
    }

    /// The point `dist` metres ahead of (segment, fraction) along the path, extended straight
    /// past its end.
    pub fn ahead(&self, seg: usize, frac: f32, dist: f32) -> [f32; 2] {
        let p = &self.pts;
        let mut left = dist;
        let (mut i, mut u) = (seg, frac);
        loop {
            let (ax, ay, bx, by) = (p[i][1], p[i][2], p[i + 1][1], p[i + 1][2]);
            let len = (bx - ax).hypot(by - ay);
            let rest = (1.0 - u) * len;
            if left <= rest || i + 2 >= p.len() {
                let t = if len > 1e-6 { u + left / len } else { 0.0 };
                return [ax + (bx - ax) * t, ay + (by - ay) * t];
            }
            left -= rest;
            i += 1;
            u = 0.0;
        }
    }
}

/// Pure pursuit + PID.
#[derive(Clone, Debug)]
pub struct Controller {
    /// Gains and rate.
    pub cfg: ControllerConfig,
    /// The vehicle model it commands (its wheelbase sets the pure-pursuit steering).
    pub vehicle: Bicycle,
    integral: f32,
    prev_err: Option<f32>,
}

impl Controller {
    /// A controller with a cleared PID state; `cfg.rate_hz` below 10 Hz (or NaN) is an error.
    pub fn new(cfg: ControllerConfig, vehicle: Bicycle) -> Result<Controller> {
        if cfg.rate_hz.is_nan() || cfg.rate_hz < 10.0 {
            return Err(Error::param(
                "controller.rate_hz",
                format!("{} (>= 10)", cfg.rate_hz),
            ));
        }
        Ok(Controller {
            cfg,
            vehicle,
            integral: 0.0,
            prev_err: None,
        })
    }

    /// Control period (s): 1 / `rate_hz`.
    pub fn dt(&self) -> f32 {
        1.0 / self.cfg.rate_hz
    }

    /// Clears the PID state (a new reference that does not continue the old one).
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.prev_err = None;
    }

    /// The command for `v` tracking `r` at time `t` since the reference began.
    pub fn command(&mut self, v: &Vehicle, r: &Reference, t: f32) -> Command {
        let c = &self.cfg;
        let (seg, frac, _) = r.closest(v.x, v.y);
        let ld = (c.lookahead_time * v.speed).clamp(c.lookahead_min, c.lookahead_max);
        let [tx, ty] = r.ahead(seg, frac, ld);
        let (dx, dy) = (tx - v.x, ty - v.y);
        let alpha = dy.atan2(dx) - v.heading;
        let l = dx.hypot(dy).max(1e-3);
        let steer = (2.0 * self.vehicle.wheelbase * alpha.sin()).atan2(l);
        let (v_ref, a_ref) = r.speed_at(t);
        let dt = self.dt();
        let err = v_ref - v.speed;
        self.integral = (self.integral + err * dt).clamp(-c.i_max, c.i_max);
        let deriv = self.prev_err.map_or(0.0, |p| (err - p) / dt);
        self.prev_err = Some(err);
        // Hold the brake at standstill when the reference stops, not a creeping integral.
        let mut accel = a_ref + c.kp * err + c.ki * self.integral + c.kd * deriv;
        if v_ref <= 0.05 && v.speed <= 0.05 {
            accel = accel.min(0.0);
            self.integral = self.integral.min(0.0);
        }
        Command { accel, steer }
    }

    /// Drives `v` along `r` for `duration` s; returns (max |cross-track error|, RMS), skipping
    /// the first `settle` seconds.
    pub fn track(
        &mut self,
        v: &mut Vehicle,
        r: &Reference,
        duration: f32,
        settle: f32,
    ) -> (f32, f32) {
        let dt = self.dt();
        let steps = (duration / dt).round() as usize;
        let (mut max_e, mut sum2, mut n) = (0f32, 0f32, 0usize);
        for i in 0..steps {
            let t = i as f32 * dt;
            let cmd = self.command(v, r, t);
            let vehicle = self.vehicle;
            vehicle.step(v, cmd, dt);
            if t + dt >= settle {
                let e = r.closest(v.x, v.y).2.abs();
                max_e = max_e.max(e);
                sum2 += e * e;
                n += 1;
            }
        }
        (max_e, (sum2 / n.max(1) as f32).sqrt())
    }
}
