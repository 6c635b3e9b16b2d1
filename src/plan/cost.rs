//! The learned cost f = f_m + f_o (paper eqs. 4-5) of trajectories `[N, 10, 6]` against the
//! eleven maps `[11, H, W, 8]` (pairs (p_class, p_not) for drivable, lane divider, vehicle,
//! pedestrian): per-term costs `[N, 12]` and order-preserving keys `[N]`. Every term is its
//! learned weight times a feature, so the cost is linear in the weights (what the max-margin
//! trainer needs). GPU kernels: `plan_cost` (plan_cost.wgsl) on the packed maps
//! (`ops::map_pack`), which the network's fused softmax writes or, for maps from anywhere else,
//! `plan_maps` (plan_maps.wgsl, [`add_prep`]); [`evaluate`] is the CPU reference, a pure
//! function of (trajectory, route, maps, weights, config).

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::BevGrid;
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::ops::map_pack::{self, Calibration, PackShape, PackedMaps};
use crate::plan::route::{ROUTE_DS, ROUTE_POINTS, ROUTE_S0, RouteFrame, mix};
use crate::plan::sampler::Limits;
use crate::plan::{MAP_CHANNELS, MAP_STEPS, STATE_FLOATS, STEPS, Trajectory};

/// Floats per trajectory in the costs tensor: total, 9 weighted terms, max obstacle
/// probability, feasible (1/0).
pub const COST_STRIDE: usize = 12;

/// The resampled route's points (x, y, heading, curvature) as the cost params carry them
/// (`CostParams::route`): a uniform-buffer read with a per-lane index is a cheap gather on
/// llvmpipe, a storage read a loop over the lanes.
#[repr(transparent)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RoutePoints(pub [[f32; 4]; ROUTE_POINTS]);

impl Default for RoutePoints {
    fn default() -> Self {
        RoutePoints([[0.0; 4]; ROUTE_POINTS])
    }
}

gpu_params! {
    /// Mirrors `CostParams` in plan_cost.wgsl.
    pub struct CostParams {
        /// Trajectories to score (one invocation each).
        pub n: u32,
        /// Maps per plan, [`MAP_STEPS`] (not read by the shader: state k reads map k + 1).
        pub t_maps: u32,
        /// Grid rows (along x).
        pub rows: u32,
        /// Grid columns (along y).
        pub cols: u32,
        /// Points of the resampled route in the ctx tensor ([`ROUTE_POINTS`]).
        pub route_n: u32,
        /// Padding, 0.
        pub pad_u0: u32,
        /// Padding, 0.
        pub pad_u1: u32,
        /// Padding, 0.
        pub pad_u2: u32,
        /// [`BevGrid::x_max`]: ego x (m) of the grid's top edge.
        pub x_max: f32,
        /// [`BevGrid::y_max`]: ego y (m) of the grid's left edge.
        pub y_max: f32,
        /// Cell size (m).
        pub cell: f32,
        /// Footprint length (m).
        pub fp_len: f32,
        /// Footprint width (m).
        pub fp_wid: f32,
        /// Footprint centre ahead of the trajectory point (m).
        pub fp_off: f32,
        /// Arc length of the first route point ([`ROUTE_S0`], m).
        pub route_s0: f32,
        /// Route point spacing ([`ROUTE_DS`], m).
        pub route_ds: f32,
        /// Route goal x (m, ego frame of t0), set per plan.
        pub goal_x: f32,
        /// Route goal y (m), set per plan.
        pub goal_y: f32,
        /// Lane width (m) that lane changes are counted in, set per plan.
        pub lane_width: f32,
        /// The ego's lateral offset from the route (m, left positive): the starting lane, set per
        /// plan.
        pub d0: f32,
        /// Weight of the vehicle term (`w_map[0]`).
        pub w_veh: f32,
        /// Weight of the pedestrian term (`w_map[1]`).
        pub w_ped: f32,
        /// Weight of the non-drivable term (`w_map[2]`).
        pub w_nd: f32,
        /// Weight per metre from the end point to the goal.
        pub w_route: f32,
        /// Weight per lane change.
        pub w_lane: f32,
        /// Weight of longitudinal acceleration above its threshold (`w_comfort[0]`).
        pub w_lon: f32,
        /// Weight of lateral acceleration above its threshold (`w_comfort[1]`).
        pub w_lat: f32,
        /// Weight of jerk above its threshold (`w_comfort[2]`).
        pub w_jerk: f32,
        /// Weight of curvature above its threshold (`w_comfort[3]`).
        pub w_curv: f32,
        /// Longitudinal acceleration threshold (m/s^2).
        pub thr_lon: f32,
        /// Lateral acceleration threshold (m/s^2).
        pub thr_lat: f32,
        /// Jerk threshold (m/s^3).
        pub thr_jerk: f32,
        /// Curvature threshold (1/m).
        pub thr_curv: f32,
        /// The ego's acceleration at t0 (m/s^2), the first jerk step's start, set per plan.
        pub a0: f32,
        /// Feasibility: curvature limit (1/m).
        pub kappa_max: f32,
        /// Feasibility: braking limit (m/s^2).
        pub a_min: f32,
        /// Feasibility: throttle limit (m/s^2).
        pub a_max: f32,
        /// Feasibility: speed limit (m/s).
        pub v_max: f32,
        /// Blocking probability (read by `plan_select` from its own params, not by `plan_cost`).
        pub p_block: f32,
        /// Ego x (m) where the first route projection starts, set per plan.
        pub ego_x: f32,
        /// Ego y (m), set per plan.
        pub ego_y: f32,
        /// Padding, 0.
        pub pad0: f32,
        /// Padding, 0.
        pub pad1: f32,
        /// Padding, 0.
        pub pad2: f32,
        /// The route points, the same as the ctx tensor's first 512 floats, set per plan; read
        /// instead of the ctx on software adapters (`ROUTE_UNIFORM`).
        pub route: RoutePoints,
    }
}

gpu_params! {
    /// Mirrors `MapsParams` in plan_maps.wgsl.
    pub struct MapsParams {
        /// Runs of `PACK_RUN` cells in all maps ([`PackShape::runs`]).
        pub n_runs: u32,
        /// Invocations ([`PackShape::invocations`]): each packs `RUNS_PER` runs strided by this
        /// count.
        pub n_inv: u32,
        /// Padding, 0.
        pub pad0: u32,
        /// Padding, 0.
        pub pad1: u32,
    }
}

/// The planner's learned parameters w (weights file tensors `planner.*`) and how it reads the
/// maps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CostWeights {
    /// `planner.w_map`: vehicle, pedestrian, non-drivable (per step of mean footprint
    /// probability).
    pub w_map: [f32; 3],
    /// `planner.w_route`: per metre between the end point and the route goal.
    pub w_route: f32,
    /// `planner.w_lane`: per lane change.
    pub w_lane: f32,
    /// `planner.w_comfort`: longitudinal acceleration, lateral acceleration, jerk, curvature
    /// (per unit above the threshold, summed over the ten steps).
    pub w_comfort: [f32; 4],
    /// Not learned: how the maps' probabilities are read (the positive weights their
    /// network's map loss was trained with, weights file metadata `map_pos_weight`; identity
    /// for maps from anywhere else). Fixed when a planner is built.
    #[serde(default)]
    pub calibration: Calibration,
}

impl Default for CostWeights {
    /// Untrained priors (docs/planner.md): a full-footprint vehicle overlap for one step costs
    /// as much as ending 20 m from the goal.
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl CostWeights {
    /// The hand-set weights a planner without learned ones uses (and a model starts from).
    pub const DEFAULT: CostWeights = CostWeights {
        w_map: [20.0, 40.0, 10.0],
        w_route: 1.0,
        w_lane: 2.0,
        w_comfort: [2.0, 2.0, 1.0, 20.0],
        calibration: Calibration::IDENTITY,
    };

    /// Tensor names in the weights file.
    pub const NAMES: [&'static str; 4] = [
        "planner.w_map",
        "planner.w_route",
        "planner.w_lane",
        "planner.w_comfort",
    ];

    /// Reads `planner.*` tensors; an absent tensor keeps its default, a wrong length or a
    /// non-finite value is an error naming the tensor.
    pub fn from_tensors(t: &HashMap<String, Vec<f32>>) -> Result<CostWeights> {
        let mut w = CostWeights::default();
        let get = |name: &str, dst: &mut [f32]| -> Result<()> {
            if let Some(v) = t.get(name) {
                if v.len() != dst.len() {
                    return Err(Error::Shape {
                        tensor: name.into(),
                        expected: vec![dst.len()],
                        found: vec![v.len()],
                    });
                }
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(Error::Tensor {
                        tensor: name.into(),
                        reason: "holds a non-finite value".into(),
                    });
                }
                dst.copy_from_slice(v);
            }
            Ok(())
        };
        get(Self::NAMES[0], &mut w.w_map)?;
        get(Self::NAMES[1], std::slice::from_mut(&mut w.w_route))?;
        get(Self::NAMES[2], std::slice::from_mut(&mut w.w_lane))?;
        get(Self::NAMES[3], &mut w.w_comfort)?;
        Ok(w)
    }

    /// The weights as `planner.*` tensors (the inverse of [`CostWeights::from_tensors`]).
    pub fn to_tensors(&self) -> HashMap<String, Vec<f32>> {
        HashMap::from([
            (Self::NAMES[0].to_string(), self.w_map.to_vec()),
            (Self::NAMES[1].to_string(), vec![self.w_route]),
            (Self::NAMES[2].to_string(), vec![self.w_lane]),
            (Self::NAMES[3].to_string(), self.w_comfort.to_vec()),
        ])
    }
}

/// The ego box and where the map is read on it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Footprint {
    /// Box length (m).
    pub length: f32,
    /// Box width (m).
    pub width: f32,
    /// Box centre ahead of the trajectory point (the rear axle), metres.
    pub offset: f32,
    /// Read points along the box: the points are the centres of an `n_long x n_lat` grid of
    /// cells over the box (1 ..= 64 points in all).
    pub n_long: u32,
    /// Read points across the box.
    pub n_lat: u32,
}

impl Default for Footprint {
    fn default() -> Self {
        Footprint {
            length: 4.6,
            width: 1.9,
            offset: 1.4,
            n_long: 3,
            n_lat: 2,
        }
    }
}

impl Footprint {
    /// Read points in the vehicle frame (x forward, y left of the trajectory point).
    pub fn points(&self) -> Vec<[f32; 2]> {
        let mut v = Vec::new();
        for il in 0..self.n_long {
            let lx = self.offset + ((il as f32 + 0.5) / self.n_long as f32 - 0.5) * self.length;
            for iw in 0..self.n_lat {
                v.push([
                    lx,
                    ((iw as f32 + 0.5) / self.n_lat as f32 - 0.5) * self.width,
                ]);
            }
        }
        v
    }
}

/// Comfort thresholds: only the part of a value above its threshold costs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Thresholds {
    /// |longitudinal acceleration| (m/s^2).
    pub lon_accel: f32,
    /// |v^2 kappa| (m/s^2).
    pub lat_accel: f32,
    /// |da/dt| over each 0.5 s step (m/s^3), the first step against the ego's acceleration.
    pub jerk: f32,
    /// |kappa| (1/m).
    pub curvature: f32,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            lon_accel: 2.5,
            lat_accel: 2.5,
            jerk: 3.0,
            curvature: 0.1,
        }
    }
}

/// Everything the cost is built with besides the learned weights.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CostConfig {
    /// The grid of the maps the cost reads (the model's output grid in a pipeline).
    pub grid: BevGrid,
    /// The ego box the maps are read over.
    pub footprint: Footprint,
    /// Where the comfort terms start to cost.
    pub thresholds: Thresholds,
    /// A footprint read at or above this vehicle/pedestrian probability is a collision (the
    /// "all samples blocked" fallback).
    pub p_block: f32,
    /// Feasibility limits re-checked per state (small tolerances for the integrators).
    pub limits: Limits,
}

impl Default for CostConfig {
    fn default() -> Self {
        CostConfig {
            grid: BevGrid {
                x_max: 32.0,
                y_max: 32.0,
                cell: 0.5,
                rows: 128,
                cols: 128,
            },
            footprint: Footprint::default(),
            thresholds: Thresholds::default(),
            p_block: 0.5,
            limits: Limits::default(),
        }
    }
}

/// The explanation of one trajectory: each weighted term of its cost.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CostTerms {
    /// Sum of the nine weighted terms below.
    pub total: f32,
    /// Vehicle term: `w_map[0]` x the footprint's mean vehicle probability, summed over the ten
    /// steps.
    pub vehicle: f32,
    /// Pedestrian term: `w_map[1]` x mean pedestrian probability, summed over the steps.
    pub pedestrian: f32,
    /// Non-drivable term: `w_map[2]` x mean (1 - p_drivable), summed over the steps.
    pub non_drivable: f32,
    /// Route term: `w_route` x the distance (m) from the end point to the route goal.
    pub route: f32,
    /// Lane-change term: `w_lane` x the lanes crossed (changes of round(route offset / lane
    /// width) from step to step, starting from the ego's own offset).
    pub lane_change: f32,
    /// `w_comfort[0]` x longitudinal acceleration above its threshold, summed over the steps.
    pub comfort_lon: f32,
    /// `w_comfort[1]` x lateral acceleration (|v^2 kappa|) above its threshold, summed.
    pub comfort_lat: f32,
    /// `w_comfort[2]` x jerk above its threshold, summed.
    pub comfort_jerk: f32,
    /// `w_comfort[3]` x curvature above its threshold, summed.
    pub comfort_curvature: f32,
    /// Highest vehicle/pedestrian probability read on the footprint (not a cost).
    pub max_obstacle_p: f32,
    /// Within the vehicle limits and finite; an infeasible sample is never selected.
    pub feasible: bool,
}

impl CostTerms {
    /// Reads one row of the costs tensor (`[COST_STRIDE]`, the order of the fields; feasible is
    /// 1/0); panics when `v` is shorter.
    pub fn from_slice(v: &[f32]) -> CostTerms {
        CostTerms {
            total: v[0],
            vehicle: v[1],
            pedestrian: v[2],
            non_drivable: v[3],
            route: v[4],
            lane_change: v[5],
            comfort_lon: v[6],
            comfort_lat: v[7],
            comfort_jerk: v[8],
            comfort_curvature: v[9],
            max_obstacle_p: v[10],
            feasible: v[11] != 0.0,
        }
    }
    /// The row of the costs tensor (`[COST_STRIDE]`, the order of the fields; feasible as 1/0).
    pub fn to_array(&self) -> [f32; COST_STRIDE] {
        [
            self.total,
            self.vehicle,
            self.pedestrian,
            self.non_drivable,
            self.route,
            self.lane_change,
            self.comfort_lon,
            self.comfort_lat,
            self.comfort_jerk,
            self.comfort_curvature,
            self.max_obstacle_p,
            if self.feasible { 1.0 } else { 0.0 },
        ]
    }
    /// Whether argmin may pick it: feasible with a finite total.
    pub fn selectable(&self) -> bool {
        self.feasible && self.total.is_finite()
    }
}

/// Maps on the host, `[11, H, W, 8]` channels-last, for the CPU reference and tests.
#[derive(Clone, Debug, PartialEq)]
pub struct HostMaps {
    /// The grid the maps are on.
    pub grid: BevGrid,
    /// `[11, rows, cols, 8]` floats, channels-last (pairs (p, 1 - p) per class).
    pub data: Vec<f32>,
}

impl HostMaps {
    /// Empty road: drivable everywhere, no vehicles or pedestrians.
    pub fn empty_road(grid: BevGrid) -> HostMaps {
        let mut data = vec![0f32; MAP_STEPS * grid.rows * grid.cols * MAP_CHANNELS];
        for cell in data.chunks_mut(MAP_CHANNELS) {
            // (p, 1 - p) pairs: drivable 1, lane divider 0, vehicle 0, pedestrian 0.
            cell.copy_from_slice(&[1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0]);
        }
        HostMaps { grid, data }
    }

    /// Floats of the maps on `grid`: 11 * rows * cols * 8.
    pub fn len(grid: &BevGrid) -> usize {
        MAP_STEPS * grid.rows * grid.cols * MAP_CHANNELS
    }

    /// Index of the first channel of cell (row `r`, col `q`) of map `t` in `data`.
    pub fn index(&self, t: usize, r: usize, q: usize) -> usize {
        ((t * self.grid.rows + r) * self.grid.cols + q) * MAP_CHANNELS
    }

    /// Sets class `c` (0 drivable, 1 lane divider, 2 vehicle, 3 pedestrian) of one cell to `p`.
    pub fn set(&mut self, t: usize, r: usize, q: usize, c: usize, p: f32) {
        let i = self.index(t, r, q) + 2 * c;
        self.data[i] = p;
        self.data[i + 1] = 1.0 - p;
    }

    /// Sets class `c` to `p` in every map over the cells whose centres lie in the ego-frame
    /// rectangle [x0, x1] x [y0, y1].
    pub fn fill_rect(&mut self, c: usize, x: [f32; 2], y: [f32; 2], p: f32) {
        let g = self.grid;
        for t in 0..MAP_STEPS {
            for r in 0..g.rows {
                for q in 0..g.cols {
                    let [ex, ey] = g.to_ego([q as f32 + 0.5, r as f32 + 0.5]);
                    if ex >= x[0] && ex <= x[1] && ey >= y[0] && ey <= y[1] {
                        self.set(t, r, q, c, p);
                    }
                }
            }
        }
    }

    /// (p_vehicle, p_pedestrian, 1 - p_drivable) of one cell as the packed maps hold them
    /// (`ops::map_pack`): read through `cal`, 16-bit unorm (step 1/65535, clamped to [0, 1]).
    fn packed(&self, t: usize, r: usize, q: usize, cal: &Calibration) -> [f32; 3] {
        let b = self.index(t, r, q);
        [
            unorm16(cal.read(2, self.data[b + 4])),
            unorm16(cal.read(3, self.data[b + 6])),
            unorm16(1.0 - cal.read(0, self.data[b])),
        ]
    }

    /// Bilinear read at an ego point, clamped to the edge cells (same as `map_at` in WGSL: at
    /// the clamp the edge tap's neighbour has weight 0, so the 0 the packed maps hold past the
    /// edge and the edge value read here give the same result).
    pub fn sample(&self, t: usize, p: [f32; 2], cal: &Calibration) -> [f32; 3] {
        let g = &self.grid;
        let cc = ((g.y_max - p[1]) / g.cell - 0.5).clamp(0.0, (g.cols - 1) as f32);
        let rr = ((g.x_max - p[0]) / g.cell - 0.5).clamp(0.0, (g.rows - 1) as f32);
        let (fc, fr) = (cc.floor(), rr.floor());
        let (tc, tr) = (cc - fc, rr - fr);
        let (c0, r0) = (fc as usize, fr as usize);
        let (c1, r1) = ((c0 + 1).min(g.cols - 1), (r0 + 1).min(g.rows - 1));
        let (m00, m01) = (self.packed(t, r0, c0, cal), self.packed(t, r0, c1, cal));
        let (m10, m11) = (self.packed(t, r1, c0, cal), self.packed(t, r1, c1, cal));
        std::array::from_fn(|j| mix(mix(m00[j], m01[j], tc), mix(m10[j], m11[j], tc), tr))
    }

    /// Number of non-finite values (the NaN/Inf fallback).
    pub fn non_finite(&self) -> usize {
        self.data.iter().filter(|v| !v.is_finite()).count()
    }
}

/// One value packed (`ops::map_pack::unorm16_bits`: NaN -> 0, clamp, round to nearest) and
/// unpacked (WGSL `unpack2x16unorm`).
pub fn unorm16(x: f32) -> f32 {
    map_pack::unorm16_bits(x) as f32 / 65535.0
}

/// The per-plan context of the cost besides maps and weights.
#[derive(Clone, Copy, Debug)]
pub struct CostContext<'a> {
    /// The resampled route (goal, lane width, starting offset).
    pub route: &'a RouteFrame,
    /// The ego's acceleration at t0 (the first jerk step).
    pub a0: f32,
}

/// CPU reference of `plan_cost` for one trajectory: the weighted terms and their total.
pub fn evaluate(
    traj: &Trajectory,
    ctx: &CostContext,
    maps: &HostMaps,
    w: &CostWeights,
    cfg: &CostConfig,
) -> CostTerms {
    let th = &cfg.thresholds;
    let l = &cfg.limits;
    let pts = cfg.footprint.points();
    let inv_pts = 1.0 / pts.len() as f32;
    let lw = ctx.route.lane_width;
    let (mut acc, mut pmax) = ([0f32; 3], 0f32);
    let (mut f_lon, mut f_lat, mut f_jerk, mut f_curv) = (0f32, 0f32, 0f32, 0f32);
    let mut feasible = true;
    let mut a_prev = ctx.a0;
    let mut s_guess = 0.0;
    let mut prev = ctx.route.ego;
    let mut lane_prev = (ctx.route.d0 / lw).round_ties_even();
    let mut lanes = 0f32;
    for (k, s) in traj.states.iter().enumerate() {
        let (ch, sh) = (s.heading.cos(), s.heading.sin());
        let mut m = [0f32; 3];
        for p in &pts {
            let q = [s.x + ch * p[0] - sh * p[1], s.y + sh * p[0] + ch * p[1]];
            let v = maps.sample(k + 1, q, &w.calibration);
            for j in 0..3 {
                m[j] += v[j];
            }
            pmax = pmax.max(v[0].max(v[1]));
        }
        for j in 0..3 {
            acc[j] += m[j] * inv_pts;
        }
        f_lon += (s.accel.abs() - th.lon_accel).max(0.0);
        f_lat += ((s.speed * s.speed * s.curvature).abs() - th.lat_accel).max(0.0);
        f_jerk += ((s.accel - a_prev).abs() * 2.0 - th.jerk).max(0.0);
        f_curv += (s.curvature.abs() - th.curvature).max(0.0);
        a_prev = s.accel;
        let guess = s_guess + (s.x - prev[0]).hypot(s.y - prev[1]);
        let (sp, d) = ctx.route.project([s.x, s.y], guess);
        s_guess = sp;
        prev = [s.x, s.y];
        let lane = (d / lw).round_ties_even();
        lanes += (lane - lane_prev).abs();
        lane_prev = lane;
        feasible &= s.curvature.abs() <= l.kappa_max * 1.02 + 1e-3
            && s.accel >= l.a_min - 0.05
            && s.accel <= l.a_max + 0.05
            && s.speed >= 0.0
            && s.speed <= l.v_max + 0.05
            && s.x.is_finite()
            && s.y.is_finite()
            && s.heading.is_finite();
    }
    let end = traj.states[STEPS - 1];
    let (ex, ey) = (end.x - ctx.route.goal[0], end.y - ctx.route.goal[1]);
    let mut t = CostTerms {
        vehicle: w.w_map[0] * acc[0],
        pedestrian: w.w_map[1] * acc[1],
        non_drivable: w.w_map[2] * acc[2],
        route: w.w_route * (ex * ex + ey * ey).sqrt(),
        lane_change: w.w_lane * lanes,
        comfort_lon: w.w_comfort[0] * f_lon,
        comfort_lat: w.w_comfort[1] * f_lat,
        comfort_jerk: w.w_comfort[2] * f_jerk,
        comfort_curvature: w.w_comfort[3] * f_curv,
        max_obstacle_p: pmax,
        feasible,
        total: 0.0,
    };
    t.total = t.vehicle
        + t.pedestrian
        + t.non_drivable
        + t.route
        + t.lane_change
        + t.comfort_lon
        + t.comfort_lat
        + t.comfort_jerk
        + t.comfort_curvature;
    t
}

/// CPU reference over all trajectories `[N * 60]` on `threads` threads.
pub fn evaluate_all(
    traj: &[f32],
    ctx: &CostContext,
    maps: &HostMaps,
    w: &CostWeights,
    cfg: &CostConfig,
    threads: usize,
) -> Vec<CostTerms> {
    let n = traj.len() / STATE_FLOATS;
    let mut out = vec![CostTerms::default(); n];
    let per = n.div_ceil(threads.max(1)).max(1);
    std::thread::scope(|sc| {
        for (c, chunk) in out.chunks_mut(per).enumerate() {
            sc.spawn(move || {
                for (j, o) in chunk.iter_mut().enumerate() {
                    let i = c * per + j;
                    let t = Trajectory::from_slice(&traj[i * STATE_FLOATS..(i + 1) * STATE_FLOATS]);
                    *o = evaluate(&t, ctx, maps, w, cfg);
                }
            });
        }
    });
    out
}

impl CostParams {
    /// The plan-independent params for `n` trajectories; the per-plan fields are placeholders until
    /// [`CostParams::with_context`]. Errors: footprint read points outside 1..=64, a grid under
    /// 2 x 2 or a cell size that is not positive.
    pub fn new(n: usize, cfg: &CostConfig, w: &CostWeights) -> Result<CostParams> {
        let g = &cfg.grid;
        let fp = &cfg.footprint;
        if fp.n_long == 0 || fp.n_lat == 0 || fp.n_long * fp.n_lat > 64 {
            return Err(Error::param(
                "cost.footprint",
                format!("{} x {} read points (1 ..= 64 in all)", fp.n_long, fp.n_lat),
            ));
        }
        if g.rows < 2 || g.cols < 2 || g.cell.is_nan() || g.cell <= 0.0 {
            return Err(Error::param("cost.grid", format!("{g:?}")));
        }
        let th = &cfg.thresholds;
        Ok(CostParams {
            n: n as u32,
            t_maps: MAP_STEPS as u32,
            rows: g.rows as u32,
            cols: g.cols as u32,
            route_n: ROUTE_POINTS as u32,
            pad_u0: 0,
            pad_u1: 0,
            pad_u2: 0,
            x_max: g.x_max,
            y_max: g.y_max,
            cell: g.cell,
            fp_len: fp.length,
            fp_wid: fp.width,
            fp_off: fp.offset,
            route_s0: ROUTE_S0,
            route_ds: ROUTE_DS,
            goal_x: 0.0,
            goal_y: 0.0,
            lane_width: 3.5,
            d0: 0.0,
            w_veh: w.w_map[0],
            w_ped: w.w_map[1],
            w_nd: w.w_map[2],
            w_route: w.w_route,
            w_lane: w.w_lane,
            w_lon: w.w_comfort[0],
            w_lat: w.w_comfort[1],
            w_jerk: w.w_comfort[2],
            w_curv: w.w_comfort[3],
            thr_lon: th.lon_accel,
            thr_lat: th.lat_accel,
            thr_jerk: th.jerk,
            thr_curv: th.curvature,
            a0: 0.0,
            kappa_max: cfg.limits.kappa_max,
            a_min: cfg.limits.a_min,
            a_max: cfg.limits.a_max,
            v_max: cfg.limits.v_max,
            p_block: cfg.p_block,
            ego_x: 0.0,
            ego_y: 0.0,
            pad0: 0.0,
            pad1: 0.0,
            pad2: 0.0,
            route: RoutePoints::default(),
        })
    }

    /// The per-plan fields.
    pub fn with_context(mut self, ctx: &CostContext) -> CostParams {
        for (d, s) in self.route.0.iter_mut().zip(&ctx.route.pts) {
            *d = *s;
        }
        self.goal_x = ctx.route.goal[0];
        self.goal_y = ctx.route.goal[1];
        self.lane_width = ctx.route.lane_width;
        self.d0 = ctx.route.d0;
        self.a0 = ctx.a0;
        self.ego_x = ctx.route.ego[0];
        self.ego_y = ctx.route.ego[1];
        self
    }
}

/// The packed maps' geometry for maps on `grid` (the eleven of a plan).
pub fn pack_shape(grid: &BevGrid) -> PackShape {
    PackShape {
        n: MAP_STEPS,
        rows: grid.rows,
        cols: grid.cols,
    }
}

/// Adds `plan_maps`: maps `[11, H, W, 8]` -> `pm` (packed words and non-finite counts), for
/// maps that did not come from the network's fused softmax.
pub fn add_prep(
    g: &mut GraphBuilder,
    name: &str,
    maps: TensorId,
    pm: &PackedMaps,
) -> Result<NodeId> {
    pm.check_maps(g, name, maps)?;
    g.expect_shape(name, pm.packed, &[pm.shape.words()])?;
    g.expect_shape(name, pm.flags, &[pm.shape.invocations()])?;
    let n_inv = pm.shape.invocations();
    let p = MapsParams {
        n_runs: pm.shape.runs() as u32,
        n_inv: n_inv as u32,
        pad0: 0,
        pad1: 0,
    };
    g.node(
        NodeDesc::new(
            name,
            Kernel::PlanMaps,
            &p,
            vec![maps, pm.packed, pm.flags],
            Kernel::PlanMaps.flat_dispatch(n_inv)?,
        )
        .with_constants(&pm.constants()),
    )
}

/// Adds `plan_cost`: packed maps, traj `[N * 60]`, ctx -> costs `[N * 12]`, keys `[N]`. The
/// route comes from the params uniform on software adapters, from ctx on GPUs (plan_cost.wgsl);
/// the loads are 64-bit where the adapter has SHADER_INT64 (`plan_cost_i64`, the same values).
#[allow(clippy::too_many_arguments)]
pub fn add_cost(
    g: &mut GraphBuilder,
    name: &str,
    p: &CostParams,
    fp: &Footprint,
    packed: &PackedMaps,
    traj: TensorId,
    ctx: TensorId,
    costs: TensorId,
    keys: TensorId,
) -> Result<NodeId> {
    let n = p.n as usize;
    if packed.shape
        != (PackShape {
            n: MAP_STEPS,
            rows: p.rows as usize,
            cols: p.cols as usize,
        })
    {
        return Err(Error::node(
            name,
            format!(
                "packed maps {:?} are not the cost grid's {} x {}",
                packed.shape, p.rows, p.cols
            ),
        ));
    }
    g.expect_shape(name, traj, &[n * STATE_FLOATS])?;
    g.expect_shape(name, costs, &[n * COST_STRIDE])?;
    let kernel = if g.int64 {
        Kernel::PlanCostI64
    } else {
        Kernel::PlanCost
    };
    g.expect_shape(name, keys, &[n])?;
    g.node(
        NodeDesc::new(
            name,
            kernel,
            p,
            vec![packed.packed, traj, ctx, costs, keys],
            kernel.flat_dispatch(n)?,
        )
        .with_constants(&[
            ("FP_LONG", fp.n_long as f64),
            ("FP_LAT", fp.n_lat as f64),
            ("ROUTE_UNIFORM", if g.software { 1.0 } else { 0.0 }),
        ]),
    )
}
