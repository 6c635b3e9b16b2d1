//! Trajectory sampler: ego state + route -> `[N, 10, 6]` states (x, y, heading, curvature,
//! speed, accel; 0.5 s apart, ego frame of t0). Sample 0 is the safe stop; then the
//! route-relative lattice (lateral end offset x end time x longitudinal profile, the exact grid
//! first, jittered copies after it); the last `clothoid_share` of N are clothoid +
//! constant-acceleration samples (as NMP / ST-P3 sample) that ignore the route. GPU kernel
//! `plan_sample` in plan_sample.wgsl; [`sample_cpu`] is its reference, fed the same params and
//! ctx floats.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::plan::route::{ROUTE_DS, ROUTE_POINTS, ROUTE_S0, RouteFrame, mix};
use crate::plan::{CTX_LEN, CTX_LON, CTX_OFFS, CTX_TE, STATE_FLOATS, State};

gpu_params! {
    /// Mirrors `SampleParams` in plan_sample.wgsl.
    pub struct SampleParams {
        /// Samples N (one invocation each).
        pub n: u32,
        /// Seed of the lattice jitter and the clothoid draws ([`rand01`]).
        pub seed: u32,
        /// Samples `0..n_lattice` are the safe stop and the route lattice, the rest clothoids.
        pub n_lattice: u32,
        /// Lateral end offsets in the ctx table (<= 8).
        pub n_off: u32,
        /// End times in the ctx table (1 ..= 4).
        pub n_te: u32,
        /// Longitudinal profiles in the ctx table.
        pub n_lon: u32,
        /// Route points in the ctx tensor ([`ROUTE_POINTS`]).
        pub route_n: u32,
        /// Padding, 0.
        pub pad0: u32,
        /// Arc length of the first route point ([`ROUTE_S0`], m).
        pub route_s0: f32,
        /// Route point spacing ([`ROUTE_DS`], m).
        pub route_ds: f32,
        /// The ego's lateral offset from the route (m, left positive): where the lateral quintics
        /// start.
        pub d0: f32,
        /// Ego heading minus route heading (rad); the quintics use it clamped to +-0.5.
        pub dpsi: f32,
        /// Start speed (m/s): the ego's, clamped to [0, v_max].
        pub v0: f32,
        /// Start acceleration (m/s^2): the ego's, clamped to [a_min, a_max].
        pub a0: f32,
        /// The ego's curvature (1/m), where the clothoids' curvature ramps start.
        pub k0: f32,
        /// [`Limits::v_max`] (m/s).
        pub v_max: f32,
        /// [`Limits::a_min`] (m/s^2).
        pub a_min: f32,
        /// [`Limits::a_max`] (m/s^2).
        pub a_max: f32,
        /// [`Limits::j_max`] (m/s^3).
        pub j_max: f32,
        /// [`Limits::kappa_max`] (1/m).
        pub kappa_max: f32,
        /// [`SamplerConfig::clothoid_a_lat`] (m/s^2): clothoid end curvatures stay within
        /// `a_lat_max / max(v0^2, 1)`.
        pub a_lat_max: f32,
        /// [`SamplerConfig::stop_decel`] (m/s^2).
        pub stop_decel: f32,
        /// [`SamplerConfig::lat_kappa`] (1/m).
        pub lat_kappa: f32,
        /// [`SamplerConfig::kv_gain`] (1/s).
        pub kv_gain: f32,
        /// Start x of the clothoids (m): the ego's, 0 in its own frame.
        pub ego_x: f32,
        /// Start y of the clothoids (m).
        pub ego_y: f32,
        /// Start heading of the clothoids (rad).
        pub ego_h: f32,
        /// Lowest clothoid acceleration (m/s^2).
        pub clo_a_min: f32,
        /// Highest clothoid acceleration (m/s^2).
        pub clo_a_max: f32,
        /// Shortest clothoid curvature ramp (s).
        pub clo_t_min: f32,
        /// Longest clothoid curvature ramp (s).
        pub clo_t_max: f32,
        /// Lane width (m): scales the lateral jitter of the lattice copies (+-0.3 lane widths).
        pub lane_width: f32,
    }
}

/// Vehicle limits every sample respects (the cost kernel re-checks them and never selects a
/// sample that breaks one).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    /// Speed range is [0, v_max] (m/s); no reversing.
    pub v_max: f32,
    /// Braking limit (m/s^2, negative).
    pub a_min: f32,
    /// Throttle limit (m/s^2).
    pub a_max: f32,
    /// Jerk limit of the generated profiles (m/s^3).
    pub j_max: f32,
    /// Curvature limit (1/m): tan(35 deg) / 2.8 m wheelbase = 0.25.
    pub kappa_max: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            v_max: 20.0,
            a_min: -6.0,
            a_max: 3.0,
            j_max: 4.0,
            kappa_max: 0.25,
        }
    }
}

/// Sampler settings; defaults documented in docs/planner.md.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    /// Samples N per plan (64 ..= 1048576); 4096 by default.
    pub n: usize,
    /// Seed of the jittered lattice copies and the clothoid draws: each draw is a pure function
    /// of (seed, sample index), the same on every run and on GPU and CPU.
    pub seed: u32,
    /// Share of N given to clothoid samples (the rest is the route lattice).
    pub clothoid_share: f32,
    /// Vehicle limits every sample respects.
    pub limits: Limits,
    /// Lateral transition end times (s), at most 4; the first is also the safe stop's.
    pub end_times: Vec<f32>,
    /// Lateral nudges (m) sampled besides 0 and the lane-change offsets (+- one and two lane
    /// widths toward lanes that exist), at most 8 offsets in all.
    pub nudges: Vec<f32>,
    /// Deceleration of the safe stop (m/s^2, positive).
    pub stop_decel: f32,
    /// Peak curvature a lateral quintic may add (1/m): sets its minimum length.
    pub lat_kappa: f32,
    /// Speed-tracking gain of the longitudinal profiles (1/s).
    pub kv_gain: f32,
    /// Lateral acceleration that bounds clothoid curvature at the current speed (m/s^2).
    pub clothoid_a_lat: f32,
    /// Clothoid constant-acceleration range (m/s^2).
    pub clothoid_accel: [f32; 2],
    /// Clothoid curvature ramp-time range (s): the time to reach the end curvature.
    pub clothoid_ramp: [f32; 2],
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            n: 4096,
            seed: 0x1f0a,
            clothoid_share: 0.25,
            limits: Limits::default(),
            end_times: vec![3.0, 4.5, 2.0],
            nudges: vec![0.5, -0.5],
            stop_decel: 2.0,
            lat_kappa: 0.15,
            kv_gain: 1.5,
            clothoid_a_lat: 4.0,
            clothoid_accel: [-4.0, 2.0],
            clothoid_ramp: [0.5, 4.0],
        }
    }
}

/// Which family a sample index belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum SampleKind {
    /// Sample 0: back to the lane centre over the first end time while braking at
    /// `stop_decel` to standstill.
    SafeStop,
    /// A route-relative lattice sample (lateral offset x end time x longitudinal profile).
    Lattice,
    /// A clothoid with constant acceleration, independent of the route.
    Clothoid,
}

impl SamplerConfig {
    /// Checks N, the end times (1 to 4), the nudges (at most 3) and `clothoid_share` (0 ..= 0.9);
    /// errors name the field.
    pub fn validate(&self) -> Result<()> {
        if !(64..=1 << 20).contains(&self.n) {
            return Err(Error::param(
                "sampler.n",
                format!("{} (64 ..= 1048576)", self.n),
            ));
        }
        if self.end_times.is_empty() || self.end_times.len() > 4 {
            return Err(Error::param("sampler.end_times", "1 to 4 values"));
        }
        if self.nudges.len() > 3 {
            return Err(Error::param("sampler.nudges", "at most 3 values"));
        }
        if !(0.0..=0.9).contains(&self.clothoid_share) {
            return Err(Error::param("sampler.clothoid_share", "0 ..= 0.9"));
        }
        Ok(())
    }

    /// Samples 0 .. n_lattice are the safe stop and the lattice.
    pub fn n_lattice(&self) -> usize {
        self.n - (self.n as f32 * self.clothoid_share) as usize
    }

    /// The family of sample `i`.
    pub fn kind(&self, i: usize) -> SampleKind {
        match i {
            0 => SampleKind::SafeStop,
            i if i < self.n_lattice() => SampleKind::Lattice,
            _ => SampleKind::Clothoid,
        }
    }

    /// Per-plan params and tables: writes the ctx floats after the route.
    pub fn params(&self, ego: &State, route: &RouteFrame, ctx: &mut [f32]) -> SampleParams {
        let w = route.lane_width;
        let mut offs = vec![0.0];
        offs.extend(self.nudges.iter().copied());
        for k in 1..=2u32 {
            if route.lanes_left >= k {
                offs.push(k as f32 * w);
            }
            if route.lanes_right >= k {
                offs.push(-(k as f32) * w);
            }
        }
        offs.truncate(8);
        let l = &self.limits;
        let v0 = ego.speed.clamp(0.0, l.v_max);
        let vr = route.speed.min(l.v_max);
        // (target speed, accel magnitude): route following first, then keep, stops, speed
        // changes.
        let lon: [(f32, f32); 9] = [
            (vr, 1.5),
            (v0, 1.5),
            (0.0, self.stop_decel),
            (0.0, 4.0),
            (v0 + 2.0, 1.0),
            (v0 - 2.0, 1.5),
            (v0 + 4.0, 2.0),
            (v0 - 4.0, 2.5),
            (vr, 3.0),
        ];
        ctx[CTX_OFFS..CTX_OFFS + 8].fill(0.0);
        ctx[CTX_OFFS..CTX_OFFS + offs.len()].copy_from_slice(&offs);
        ctx[CTX_TE..CTX_TE + 4].fill(0.0);
        ctx[CTX_TE..CTX_TE + self.end_times.len()].copy_from_slice(&self.end_times);
        ctx[CTX_LON..CTX_LEN].fill(0.0);
        for (j, (v, a)) in lon.iter().enumerate() {
            ctx[CTX_LON + 2 * j] = v.clamp(0.0, l.v_max);
            ctx[CTX_LON + 2 * j + 1] = *a;
        }
        SampleParams {
            n: self.n as u32,
            seed: self.seed,
            n_lattice: self.n_lattice() as u32,
            n_off: offs.len() as u32,
            n_te: self.end_times.len() as u32,
            n_lon: lon.len() as u32,
            route_n: ROUTE_POINTS as u32,
            pad0: 0,
            route_s0: ROUTE_S0,
            route_ds: ROUTE_DS,
            d0: route.d0,
            dpsi: route.dpsi,
            v0,
            a0: ego.accel.clamp(l.a_min, l.a_max),
            k0: ego.curvature,
            v_max: l.v_max,
            a_min: l.a_min,
            a_max: l.a_max,
            j_max: l.j_max,
            kappa_max: l.kappa_max,
            a_lat_max: self.clothoid_a_lat,
            stop_decel: self.stop_decel,
            lat_kappa: self.lat_kappa,
            kv_gain: self.kv_gain,
            ego_x: ego.x,
            ego_y: ego.y,
            ego_h: ego.heading,
            clo_a_min: self.clothoid_accel[0],
            clo_a_max: self.clothoid_accel[1],
            clo_t_min: self.clothoid_ramp[0],
            clo_t_max: self.clothoid_ramp[1],
            lane_width: route.lane_width,
        }
    }
}

/// Adds the sampler node: ctx `[CTX_LEN]` -> traj `[N * 60]`.
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    p: &SampleParams,
    ctx: TensorId,
    traj: TensorId,
) -> Result<NodeId> {
    g.expect_shape(name, ctx, &[CTX_LEN])?;
    g.expect_shape(name, traj, &[p.n as usize * STATE_FLOATS])?;
    g.node(NodeDesc::new(
        name,
        Kernel::PlanSample,
        p,
        vec![ctx, traj],
        Kernel::PlanSample.flat_dispatch(p.n as usize)?,
    ))
}

/// PCG hash, bit-identical to `pcg_hash` in plan_sample.wgsl.
pub fn pcg_hash(v: u32) -> u32 {
    let s = v.wrapping_mul(747796405).wrapping_add(2891336453);
    let w = ((s >> ((s >> 28) + 4)) ^ s).wrapping_mul(277803737);
    (w >> 22) ^ w
}

/// Uniform in [0, 1) for (seed, sample, draw).
pub fn rand01(seed: u32, i: u32, k: u32) -> f32 {
    (pcg_hash(seed ^ pcg_hash(i.wrapping_mul(16).wrapping_add(k))) >> 8) as f32 / 16777216.0
}

const SUBSTEPS: u32 = 50;
const SUB_DT: f32 = 0.1;

fn lon_step(p: &SampleParams, v: f32, a: f32, v_t: f32, a_m: f32) -> (f32, f32) {
    let a_des = (p.kv_gain * (v_t - v)).clamp((-a_m).max(p.a_min), a_m.min(p.a_max));
    let jd = p.j_max * SUB_DT;
    let a1 = a + (a_des - a).clamp(-jd, jd);
    let vn = (v + a1 * SUB_DT).clamp(0.0, p.v_max);
    (vn, (vn - v) / SUB_DT)
}

fn lattice(p: &SampleParams, ctx: &[f32], i: u32, out: &mut [f32]) {
    let mut d_t = 0.0;
    let mut t_e = ctx[CTX_TE];
    let mut v_t = 0.0;
    let mut a_m = p.stop_decel;
    if i > 0 {
        let j = i - 1;
        let n_combo = p.n_off * p.n_te * p.n_lon;
        let c = j % n_combo;
        let rep = j / n_combo;
        let il = c % p.n_lon;
        let io = (c / p.n_lon) % p.n_off;
        let it = c / (p.n_lon * p.n_off);
        d_t = ctx[CTX_OFFS + io as usize];
        t_e = ctx[CTX_TE + it as usize];
        v_t = ctx[CTX_LON + 2 * il as usize];
        a_m = ctx[CTX_LON + 2 * il as usize + 1];
        if rep > 0 {
            d_t += (rand01(p.seed, i, 0) - 0.5) * 0.6 * p.lane_width;
            t_e *= 0.75 + 0.5 * rand01(p.seed, i, 1);
            v_t += (rand01(p.seed, i, 2) - 0.5) * 3.0;
            a_m *= 0.75 + 0.5 * rand01(p.seed, i, 3);
        }
        v_t = v_t.clamp(0.0, p.v_max);
    }
    let dd = (d_t - p.d0).abs();
    let l_e = (p.v0.max(2.0) * t_e).max((5.7735 * dd / p.lat_kappa).sqrt());
    let q1 = p.dpsi.clamp(-0.5, 0.5).tan() * l_e;
    let qa = d_t - p.d0 - q1;
    let qb = -q1;
    let q3 = 10.0 * qa - 4.0 * qb;
    let q4 = -15.0 * qa + 7.0 * qb;
    let q5 = 6.0 * qa - 3.0 * qb;
    let (mut v, mut a, mut s) = (p.v0, p.a0, 0f32);
    for st in 1..=SUBSTEPS {
        let (vn, an) = lon_step(p, v, a, v_t, a_m);
        s += 0.5 * (v + vn) * SUB_DT;
        v = vn;
        a = an;
        if st % 5 == 0 {
            let u = (s / l_e).min(1.0);
            let u2 = u * u;
            let d = p.d0 + q1 * u + q3 * u2 * u + q4 * u2 * u2 + q5 * u2 * u2 * u;
            let d1 = (q1 + 3.0 * q3 * u2 + 4.0 * q4 * u2 * u + 5.0 * q5 * u2 * u2) / l_e;
            let d2 = (6.0 * q3 * u + 12.0 * q4 * u2 + 20.0 * q5 * u2 * u) / (l_e * l_e);
            let rs = (s - p.route_s0) / p.route_ds;
            let idx = rs.floor().clamp(0.0, (p.route_n - 2) as f32) as usize;
            let f = rs - idx as f32;
            let fc = f.clamp(0.0, 1.0);
            let b0 = 4 * idx;
            let px = mix(ctx[b0], ctx[b0 + 4], f);
            let py = mix(ctx[b0 + 1], ctx[b0 + 5], f);
            let th = mix(ctx[b0 + 2], ctx[b0 + 6], fc);
            let kr = mix(ctx[b0 + 3], ctx[b0 + 7], fc);
            let g = 1.0 + d1 * d1;
            let k = (st / 5 - 1) as usize * 6;
            out[k..k + 6].copy_from_slice(&[
                px - d * th.sin(),
                py + d * th.cos(),
                th + d1.atan(),
                kr + d2 / (g * g.sqrt()),
                v,
                a,
            ]);
        }
    }
}

fn clothoid(p: &SampleParams, i: u32, out: &mut [f32]) {
    let k_lim = p.kappa_max.min(p.a_lat_max / (p.v0 * p.v0).max(1.0));
    let k0 = p.k0.clamp(-p.kappa_max, p.kappa_max);
    let k_t = (2.0 * rand01(p.seed, i, 0) - 1.0) * k_lim;
    let t_r = mix(p.clo_t_min, p.clo_t_max, rand01(p.seed, i, 1));
    let a_c = mix(p.clo_a_min, p.clo_a_max, rand01(p.seed, i, 2));
    let (mut x, mut y, mut h, mut v, mut a) = (p.ego_x, p.ego_y, p.ego_h, p.v0, p.a0);
    for st in 1..=SUBSTEPS {
        let t = st as f32 * SUB_DT;
        let km = k0 + (k_t - k0) * ((t - 0.5 * SUB_DT) / t_r).min(1.0);
        let jd = p.j_max * SUB_DT;
        let a1 = a + (a_c - a).clamp(-jd, jd);
        let vn = (v + a1 * SUB_DT).clamp(0.0, p.v_max);
        let vm = 0.5 * (v + vn);
        let hm = h + 0.5 * vm * km * SUB_DT;
        x += vm * hm.cos() * SUB_DT;
        y += vm * hm.sin() * SUB_DT;
        h += vm * km * SUB_DT;
        a = (vn - v) / SUB_DT;
        v = vn;
        if st % 5 == 0 {
            let kt = k0 + (k_t - k0) * (t / t_r).min(1.0);
            let k = (st / 5 - 1) as usize * 6;
            out[k..k + 6].copy_from_slice(&[x, y, h, kt, v, a]);
        }
    }
}

/// CPU reference of `plan_sample` for samples `range` into `out` (`range.len() * 60` floats).
pub fn sample_range(p: &SampleParams, ctx: &[f32], range: std::ops::Range<usize>, out: &mut [f32]) {
    for (j, i) in range.enumerate() {
        let o = &mut out[j * STATE_FLOATS..(j + 1) * STATE_FLOATS];
        if (i as u32) < p.n_lattice {
            lattice(p, ctx, i as u32, o);
        } else {
            clothoid(p, i as u32, o);
        }
    }
}

/// CPU reference of `plan_sample`: all N trajectories, `[N * 60]`, on `threads` threads.
pub fn sample_cpu(p: &SampleParams, ctx: &[f32], threads: usize) -> Vec<f32> {
    let n = p.n as usize;
    let mut out = vec![0f32; n * STATE_FLOATS];
    let per = n.div_ceil(threads.max(1));
    std::thread::scope(|sc| {
        for (c, chunk) in out.chunks_mut(per * STATE_FLOATS).enumerate() {
            let lo = c * per;
            let hi = lo + chunk.len() / STATE_FLOATS;
            sc.spawn(move || sample_range(p, ctx, lo..hi, chunk));
        }
    });
    out
}
