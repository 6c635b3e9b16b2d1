//! Motion planner (paper "Motion Planning Module", eqs. 4-6): ego state s_t0,
//! route and eleven maps `[11, H, W, 8]` -> the chosen trajectory `[10, 6]` (x, y, heading,
//! curvature, speed, accel; 0.5 s apart, ego frame of t0), its per-term costs (the
//! explanation), the top-k runners-up and the fallback reason when the safe stop was returned.
//! On the GPU: sample -> cost -> select on packed maps (`ops::map_pack`, written by the
//! network's fused softmax, or by the planner's own packing node for maps from anywhere else),
//! nodes of one frame graph, one submit and one small readback per plan. Independent of the
//! network: any maps will do.

pub mod controller;
pub mod cost;
pub mod fallback;
pub mod route;
pub mod sampler;
pub mod select;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gpu::{BuildOptions, DType, Gpu, Graph, GraphBuilder, NodeId, TensorId};
use crate::ops::map_pack::{self, PackedMaps};
use cost::{COST_STRIDE, CostConfig, CostContext, CostParams, CostTerms, CostWeights};
use fallback::{FallbackConfig, FallbackReason, SelectionStats};
use route::{Route, RouteFrame};
use sampler::{SampleKind, SampleParams, SamplerConfig};
use select::{HEADER, MAX_TOP_K, SLOT, SelectParams};

/// States per trajectory.
pub const STEPS: usize = 10;
/// Time between states (s).
pub const DT: f32 = 0.5;
/// Floats per trajectory (10 states x 6).
pub const STATE_FLOATS: usize = STEPS * 6;
/// Maps per plan: t0 and the ten future steps (step k is scored against map k).
pub const MAP_STEPS: usize = 11;
/// Channels per map cell: (p, 1 - p) for drivable, lane divider, vehicle, pedestrian.
pub const MAP_CHANNELS: usize = 8;
/// Layout of the ctx tensor: route (x, y, heading, curvature) x 128, lateral end offsets `[8]`,
/// end times `[4]`, longitudinal profiles (target speed, accel magnitude) x 16.
pub const CTX_OFFS: usize = 4 * route::ROUTE_POINTS;
/// Offset in the ctx tensor of the lateral transition end times (s): 4 floats, unused ones 0.
pub const CTX_TE: usize = CTX_OFFS + 8;
/// Offset in the ctx tensor of the longitudinal profiles: 16 (target speed m/s, accel magnitude
/// m/s^2) pairs; the sampler fills the first 9, the rest are 0.
pub const CTX_LON: usize = CTX_TE + 4;
/// Floats in the ctx tensor `plan.ctx` (556).
pub const CTX_LEN: usize = CTX_LON + 32;

/// One vehicle state; also the ego state s_t0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Forward position (m), ego frame of t0; 0 for the ego state s_t0 itself.
    pub x: f32,
    /// Leftward position (m), ego frame of t0.
    pub y: f32,
    /// Heading (rad) from the +x axis, counter-clockwise (left) positive.
    pub heading: f32,
    /// Path curvature (1/m, d heading / d arc length), left turns positive.
    pub curvature: f32,
    /// Speed along the heading (m/s); planned states stay in [0, v_max] (no reversing).
    pub speed: f32,
    /// Longitudinal acceleration (m/s^2).
    pub accel: f32,
}

/// The ego's state: the same six values (the world keeps it in world coordinates; the planner
/// takes it in the ego's own frame, see [`State::in_own_frame`]).
pub type EgoState = State;

impl State {
    /// The pose part (x, y, heading) as a rigid transform.
    pub fn pose(&self) -> crate::geometry::Se2 {
        crate::geometry::Se2 {
            x: self.x,
            y: self.y,
            yaw: self.heading,
        }
    }
    /// The position (x, y) in metres.
    pub fn pos(&self) -> glam::Vec2 {
        glam::Vec2::new(self.x, self.y)
    }
    /// The same dynamics (curvature, speed, accel) at the origin of its own frame: s_t0.
    pub fn in_own_frame(&self) -> State {
        State {
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            ..*self
        }
    }
    /// The ego at the origin of its own frame, moving along +x.
    pub fn at_speed(speed: f32) -> State {
        State {
            speed,
            ..State::default()
        }
    }
    /// Reads `[x, y, heading, curvature, speed, accel]` from the first six floats of `v` (panics
    /// when `v` is shorter).
    pub fn from_slice(v: &[f32]) -> State {
        State {
            x: v[0],
            y: v[1],
            heading: v[2],
            curvature: v[3],
            speed: v[4],
            accel: v[5],
        }
    }
    /// The six floats `[x, y, heading, curvature, speed, accel]`: the layout of a state on the GPU.
    pub fn to_array(&self) -> [f32; 6] {
        [
            self.x,
            self.y,
            self.heading,
            self.curvature,
            self.speed,
            self.accel,
        ]
    }
    /// Whether all six values are finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// Ten future states, 0.5 s apart.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// The states at t0 + 0.5 s .. t0 + 5 s: `states[k]` is (k + 1) * [`DT`] after t0.
    pub states: [State; STEPS],
}

impl Trajectory {
    /// Reads ten states from the first 60 floats of `v` (`[10, 6]`, the layout of `plan.traj`);
    /// panics when `v` is shorter.
    pub fn from_slice(v: &[f32]) -> Trajectory {
        Trajectory {
            states: std::array::from_fn(|k| State::from_slice(&v[6 * k..6 * k + 6])),
        }
    }
    /// The 60 floats `[10, 6]`, in state order.
    pub fn to_vec(&self) -> Vec<f32> {
        self.states.iter().flat_map(|s| s.to_array()).collect()
    }
}

/// Everything the planner is built with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerConfig {
    /// Sample count, vehicle limits and the lattice tables.
    pub sampler: SamplerConfig,
    /// Footprint, thresholds, blocking probability and the maps' grid (which must be the grid of
    /// the maps the planner reads).
    pub cost: CostConfig,
    /// When the safe stop replaces the argmin.
    pub fallback: FallbackConfig,
    /// Runners-up returned besides the winner (<= 15).
    pub top_k: usize,
    /// Also read back every trajectory and cost (tests, debugging; ~1 MB per plan at N=4096).
    pub read_all: bool,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            sampler: SamplerConfig::default(),
            cost: CostConfig::default(),
            fallback: FallbackConfig::default(),
            top_k: 5,
            read_all: false,
        }
    }
}

/// One scored sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Sample index in `0..N`; 0 is the safe stop.
    pub index: usize,
    /// The family the index belongs to (safe stop, route lattice, clothoid).
    pub kind: SampleKind,
    /// The sampled trajectory, ego frame of t0.
    pub trajectory: Trajectory,
    /// Its weighted cost terms (the explanation).
    pub costs: CostTerms,
}

/// The planner's answer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// What to drive: the argmin, or the safe stop when `fallback` is set.
    pub chosen: Candidate,
    /// The ranked samples after the winner (when `fallback` is set: the argmin's ranking
    /// itself, starting with the sample that would have won).
    pub runners_up: Vec<Candidate>,
    /// Why the safe stop was chosen; `None` when `chosen` is the argmin.
    pub fallback: Option<FallbackReason>,
    /// The counts selection made, on which the fallback policy decided.
    pub stats: SelectionStats,
    /// Sample 0, the safe stop, scored like every other sample (what a fallback drives).
    pub safe_stop: Candidate,
}

impl Plan {
    /// Drive the safe stop for a reason found outside the planner (e.g. a camera that stopped
    /// delivering frames); the argmin moves to the head of the runners-up.
    pub fn force_fallback(&mut self, reason: FallbackReason) {
        if self.fallback.is_none() {
            self.runners_up.insert(0, self.chosen);
        }
        self.chosen = self.safe_stop;
        self.fallback = Some(reason);
    }

    /// The trajectory to drive.
    pub fn trajectory(&self) -> &Trajectory {
        &self.chosen.trajectory
    }
    /// The cost terms of the trajectory to drive.
    pub fn costs(&self) -> &CostTerms {
        &self.chosen.costs
    }
}

/// Where `plan` finds the maps.
#[derive(Clone, Copy, Debug)]
pub enum Maps<'a> {
    /// `[11, H, W, 8]` floats from the host: uploaded before the plan.
    Host(&'a [f32]),
    /// Already in the planner's maps tensor on the GPU (written by a producer in the same
    /// graph, or by an earlier `write_maps`).
    Resident,
}

/// The planner's nodes inside a frame graph (so that a model graph can append them after the
/// nodes producing the maps, keeping one submit per frame).
pub struct PlannerNodes {
    /// The configuration the nodes were built with.
    pub cfg: PlannerConfig,
    weights: CostWeights,
    /// `plan.ctx` `[CTX_LEN]`, an input: the resampled route and the sampler's tables, written by
    /// `prepare`.
    pub ctx: TensorId,
    /// `plan.traj` `[N * 60]`: every sampled trajectory (read back only with `read_all`).
    pub traj: TensorId,
    /// `plan.costs` `[N * COST_STRIDE]`: each sample's cost terms (read back only with `read_all`).
    pub costs: TensorId,
    /// `plan.out` `[HEADER + (top_k + 2) * SLOT]`: counts, ranked samples and the safe stop, read
    /// back after every run and turned into a [`Plan`] by `decode`.
    pub out: TensorId,
    sample: NodeId,
    cost: NodeId,
    cost_base: CostParams,
    ctx_host: Vec<f32>,
    last_sample: SampleParams,
    last_cost: CostParams,
}

impl PlannerNodes {
    /// Appends the planner to `g`, reading the maps from `maps` (`[11, H, W, 8]` on
    /// `cfg.cost.grid`): its own packing node `plan.maps` first, then [`PlannerNodes::add_packed`].
    pub fn add(
        g: &mut GraphBuilder,
        maps: TensorId,
        cfg: &PlannerConfig,
        weights: &CostWeights,
    ) -> Result<PlannerNodes> {
        let pm = PackedMaps::declare(
            g,
            "plan.maps_packed",
            "plan.map_flags",
            cost::pack_shape(&cfg.cost.grid),
            weights.calibration,
        )?;
        cost::add_prep(g, "plan.maps", maps, &pm)?;
        Self::add_packed(g, &pm, cfg, weights)
    }

    /// Appends the planner to `g` on maps already packed by their producer (the network's
    /// fused softmax, `ops::softmax::add_maps`, on `cfg.cost.grid`): sample, cost and select,
    /// no pass of its own over the maps.
    pub fn add_packed(
        g: &mut GraphBuilder,
        pm: &PackedMaps,
        cfg: &PlannerConfig,
        weights: &CostWeights,
    ) -> Result<PlannerNodes> {
        cfg.sampler.validate()?;
        if pm.calib != weights.calibration {
            return Err(Error::param(
                "planner.calibration",
                format!(
                    "the maps are packed with {:?}, the cost weights read them with {:?}",
                    pm.calib, weights.calibration
                ),
            ));
        }
        if cfg.top_k > MAX_TOP_K {
            return Err(Error::param(
                "planner.top_k",
                format!("{} (<= {MAX_TOP_K})", cfg.top_k),
            ));
        }
        let n = cfg.sampler.n;
        let ctx = g.input("plan.ctx", &[CTX_LEN], DType::F32)?;
        let traj = g.transient("plan.traj", &[n * STATE_FLOATS])?;
        let costs = g.transient("plan.costs", &[n * COST_STRIDE])?;
        let keys = g.transient("plan.keys", &[n])?;
        let out = g.transient("plan.out", &[HEADER + (cfg.top_k + 2) * SLOT])?;
        g.output(out);
        if cfg.read_all {
            g.output(traj);
            g.output(costs);
        }
        // Placeholder per-plan params; `prepare` sets the real ones before every run.
        let mut ctx_host = vec![0f32; CTX_LEN];
        let ego = State::default();
        let rf = RouteFrame::new(&Route::straight(3.5, 0, 0, 0.0), &ego)?;
        ctx_host[..CTX_OFFS].copy_from_slice(&rf.ctx().collect::<Vec<_>>());
        let sp = cfg.sampler.params(&ego, &rf, &mut ctx_host);
        let cost_base = CostParams::new(n, &cfg.cost, weights)?;
        let sample = sampler::add(g, "plan.sample", &sp, ctx, traj)?;
        let fp = cfg.cost.footprint;
        let cost = cost::add_cost(g, "plan.cost", &cost_base, &fp, pm, traj, ctx, costs, keys)?;
        let selp = SelectParams {
            n: n as u32,
            k_total: cfg.top_k as u32 + 1,
            n_flags: pm.shape.invocations() as u32,
            p_block: cfg.cost.p_block,
            ..Default::default()
        };
        select::add(g, "plan.select", &selp, keys, costs, traj, pm.flags, out)?;
        Ok(PlannerNodes {
            cfg: cfg.clone(),
            weights: *weights,
            ctx,
            traj,
            costs,
            out,
            sample,
            cost,
            cost_base,
            ctx_host,
            last_sample: sp,
            last_cost: cost_base,
        })
    }

    /// Validates the ego state and route, writes the ctx tensor and the per-plan params.
    pub fn prepare(&mut self, graph: &Graph, ego: &State, route: &Route) -> Result<RouteFrame> {
        if !ego.is_finite() {
            return Err(Error::param("ego_state", format!("non-finite: {ego:?}")));
        }
        let rf = RouteFrame::new(route, ego)?;
        for (d, s) in self.ctx_host[..CTX_OFFS].iter_mut().zip(rf.ctx()) {
            *d = s;
        }
        let sp = self.cfg.sampler.params(ego, &rf, &mut self.ctx_host);
        let a0 = sp.a0;
        let cp = self.cost_base.with_context(&CostContext { route: &rf, a0 });
        graph.write(self.ctx, &self.ctx_host)?;
        graph.set_params(self.sample, &sp)?;
        graph.set_params(self.cost, &cp)?;
        self.last_sample = sp;
        self.last_cost = cp;
        Ok(rf)
    }

    /// Reads the plan out of the graph's output after a run.
    pub fn decode(&self, graph: &Graph) -> Result<Plan> {
        let out = graph.read(self.out)?;
        let k_total = self.cfg.top_k + 1;
        let stats = SelectionStats {
            non_finite_map_values: out[0] as u32,
            n_selectable: out[1] as u32,
            n_clear: out[2] as u32,
        };
        let slot = |s: usize| -> Option<Candidate> {
            let v = &out[HEADER + s * SLOT..HEADER + (s + 1) * SLOT];
            if v[0] < 0.0 {
                return None;
            }
            let index = v[0] as usize;
            Some(Candidate {
                index,
                kind: self.cfg.sampler.kind(index),
                costs: CostTerms::from_slice(&v[1..1 + COST_STRIDE]),
                trajectory: Trajectory::from_slice(&v[1 + COST_STRIDE..1 + COST_STRIDE + 60]),
            })
        };
        let ranked: Vec<Candidate> = (0..k_total).filter_map(slot).collect();
        let safe = slot(k_total)
            .ok_or_else(|| Error::gpu("plan.select", "the safe stop slot is empty"))?;
        let fb = fallback::decide(
            &stats,
            ranked.first().map(|c| c.costs.total),
            self.cfg.cost.p_block,
            &self.cfg.fallback,
        );
        Ok(match fb {
            Some(_) => Plan {
                chosen: safe,
                runners_up: ranked,
                fallback: fb,
                stats,
                safe_stop: safe,
            },
            None => Plan {
                chosen: ranked[0],
                runners_up: ranked[1..].to_vec(),
                fallback: None,
                stats,
                safe_stop: safe,
            },
        })
    }

    /// The cost weights the planner scores with.
    pub fn weights(&self) -> &CostWeights {
        &self.weights
    }

    /// Changes the learned weights (takes effect at the next `prepare`); the calibration is
    /// fixed when the nodes are built (it specialises the packing), another one is an error.
    pub fn set_weights(&mut self, w: &CostWeights) -> Result<()> {
        if w.calibration != self.weights.calibration {
            return Err(Error::param(
                "planner.calibration",
                format!(
                    "{:?}: the planner was built with {:?}; build a new one",
                    w.calibration, self.weights.calibration
                ),
            ));
        }
        self.cost_base = CostParams::new(self.cfg.sampler.n, &self.cfg.cost, w)?;
        self.weights = *w;
        Ok(())
    }

    /// Sampler params and ctx floats of the last `prepare` (for the CPU reference).
    pub fn last_inputs(&self) -> (&SampleParams, &[f32]) {
        (&self.last_sample, &self.ctx_host)
    }
}

/// A planner with its own graph: built once, no allocation or compilation per plan.
pub struct Planner {
    graph: Graph,
    nodes: PlannerNodes,
    maps: TensorId,
}

impl Planner {
    /// Builds a planner with its own graph on `gpu` (maps input `plan.maps_in` `[11, H, W, 8]` on
    /// `cfg.cost.grid`), without profiling. Errors name the invalid setting (sampler, `top_k` above
    /// 15, footprint, grid) or the GPU step that failed.
    pub fn new(gpu: &Gpu, cfg: &PlannerConfig, weights: &CostWeights) -> Result<Planner> {
        Self::with_options(gpu, cfg, weights, BuildOptions::default())
    }

    /// [`Planner::new`] with explicit build options (`profile: true` for per-node timestamps).
    pub fn with_options(
        gpu: &Gpu,
        cfg: &PlannerConfig,
        weights: &CostWeights,
        opts: BuildOptions,
    ) -> Result<Planner> {
        let mut g = GraphBuilder::for_gpu(gpu);
        let grid = cfg.cost.grid;
        // Persistent so that `Maps::Resident` finds them intact after earlier plans.
        let maps = g.persistent(
            "plan.maps_in",
            &[MAP_STEPS, grid.rows, grid.cols, MAP_CHANNELS],
            None,
        )?;
        let nodes = PlannerNodes::add(&mut g, maps, cfg, weights)?;
        let graph = g.build(gpu, opts)?;
        Ok(Planner { graph, nodes, maps })
    }

    /// The configuration the planner was built with.
    pub fn config(&self) -> &PlannerConfig {
        &self.nodes.cfg
    }

    /// Uploads maps `[11, H, W, 8]`.
    pub fn write_maps(&self, maps: &[f32]) -> Result<()> {
        self.graph.write(self.maps, maps)
    }

    /// Changes the learned cost weights (takes effect at the next `plan`). Errors as
    /// [`CostParams::new`].
    pub fn set_weights(&mut self, w: &CostWeights) -> Result<()> {
        self.nodes.set_weights(w)
    }

    /// One plan: one submit, one readback.
    pub fn plan(&mut self, ego: &State, route: &Route, maps: Maps) -> Result<Plan> {
        if let Maps::Host(m) = maps {
            self.write_maps(m)?;
        }
        self.nodes.prepare(&self.graph, ego, route)?;
        self.graph.run()?;
        self.nodes.decode(&self.graph)
    }

    /// Every trajectory `[N * 60]` of the last plan (`read_all` only).
    pub fn trajectories(&self) -> Result<&[f32]> {
        self.graph.read(self.nodes.traj)
    }

    /// Every cost row `[N * 12]` of the last plan (`read_all` only).
    pub fn costs(&self) -> Result<&[f32]> {
        self.graph.read(self.nodes.costs)
    }

    /// The planner's nodes and tensor handles inside its graph.
    pub fn nodes(&self) -> &PlannerNodes {
        &self.nodes
    }

    /// The planner's graph, for timing (`run_repeated`) and its per-node timings.
    pub fn graph_mut(&mut self) -> &mut Graph {
        &mut self.graph
    }
}

/// Where a [`CostEvaluator`] packs the maps it is given.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EvalMaps {
    /// On the GPU, by the planner's own packing node `eval.maps` (what a planner on maps from
    /// anywhere pays).
    Gpu,
    /// On the host, by the CPU reference (`ops::map_pack::pack`), uploaded by `load`: the
    /// graph is cost + selection alone, what a planner behind the network's fused softmax pays.
    Host,
}

/// Cost + selection alone over trajectories from the host (`[n * 60]`): for tests of the cost
/// kernels on hand-made trajectories and for timing cost + argmin without the sampler.
pub struct CostEvaluator {
    graph: Graph,
    maps: Option<TensorId>,
    packed: PackedMaps,
    traj: TensorId,
    ctx: TensorId,
    costs: TensorId,
    out: TensorId,
    cost: NodeId,
    base: CostParams,
    n: usize,
    top_k: usize,
}

impl CostEvaluator {
    /// Builds packing + cost + selection over `n` host trajectories on `cfg.grid`, returning
    /// `top_k` runners-up (<= 15). Its maps, trajectories and ctx are persistent inputs written
    /// by `load`.
    pub fn new(
        gpu: &Gpu,
        n: usize,
        cfg: &CostConfig,
        weights: &CostWeights,
        top_k: usize,
        opts: BuildOptions,
    ) -> Result<CostEvaluator> {
        Self::with_maps(gpu, n, cfg, weights, top_k, opts, EvalMaps::Gpu)
    }

    /// [`CostEvaluator::new`] with the maps packed where `maps` says.
    pub fn with_maps(
        gpu: &Gpu,
        n: usize,
        cfg: &CostConfig,
        weights: &CostWeights,
        top_k: usize,
        opts: BuildOptions,
        maps: EvalMaps,
    ) -> Result<CostEvaluator> {
        if top_k > MAX_TOP_K {
            return Err(Error::param("top_k", format!("{top_k} (<= {MAX_TOP_K})")));
        }
        let grid = cfg.grid;
        let shape = cost::pack_shape(&grid);
        let mut g = GraphBuilder::for_gpu(gpu);
        let (maps, packed) = match maps {
            EvalMaps::Gpu => {
                let m = g.persistent(
                    "eval.maps",
                    &[MAP_STEPS, grid.rows, grid.cols, MAP_CHANNELS],
                    None,
                )?;
                let pm = PackedMaps::declare(
                    &mut g,
                    "eval.packed",
                    "eval.flags",
                    shape,
                    weights.calibration,
                )?;
                cost::add_prep(&mut g, "eval.maps", m, &pm)?;
                (Some(m), pm)
            }
            EvalMaps::Host => {
                shape.validate("eval.packed")?;
                let packed =
                    g.persistent_u32("eval.packed", &[shape.words()], &vec![0; shape.words()])?;
                let flags = g.persistent("eval.flags", &[shape.invocations()], None)?;
                (
                    None,
                    PackedMaps {
                        packed,
                        flags,
                        shape,
                        calib: weights.calibration,
                    },
                )
            }
        };
        let traj = g.persistent("eval.traj", &[n * STATE_FLOATS], None)?;
        let ctx = g.persistent("eval.ctx", &[CTX_LEN], None)?;
        let costs = g.transient("eval.costs", &[n * COST_STRIDE])?;
        let keys = g.transient("eval.keys", &[n])?;
        let out = g.transient("eval.out", &[HEADER + (top_k + 2) * SLOT])?;
        g.output(out);
        g.output(costs);
        let base = CostParams::new(n, cfg, weights)?;
        let fp = cfg.footprint;
        let cost = cost::add_cost(
            &mut g,
            "eval.cost",
            &base,
            &fp,
            &packed,
            traj,
            ctx,
            costs,
            keys,
        )?;
        let selp = SelectParams {
            n: n as u32,
            k_total: top_k as u32 + 1,
            n_flags: shape.invocations() as u32,
            p_block: cfg.p_block,
            ..Default::default()
        };
        select::add(
            &mut g,
            "eval.select",
            &selp,
            keys,
            costs,
            traj,
            packed.flags,
            out,
        )?;
        Ok(CostEvaluator {
            graph: g.build(gpu, opts)?,
            maps,
            packed,
            traj,
            ctx,
            costs,
            out,
            cost,
            base,
            n,
            top_k,
        })
    }

    /// Uploads maps (packed on the host first with [`EvalMaps::Host`]), trajectories and the
    /// route context (not timed by `graph_mut` runs).
    pub fn load(&mut self, maps: &[f32], traj: &[f32], ctx: &CostContext) -> Result<()> {
        match self.maps {
            Some(m) => self.graph.write(m, maps)?,
            None => {
                if maps.len() != self.packed.shape.cells() * map_pack::CHANNELS {
                    return Err(Error::Shape {
                        tensor: "eval.maps".into(),
                        expected: vec![self.packed.shape.cells() * map_pack::CHANNELS],
                        found: vec![maps.len()],
                    });
                }
                let (words, flags) = map_pack::pack(maps, self.packed.shape, &self.packed.calib);
                self.graph
                    .write_bytes(self.packed.packed, 0, bytemuck::cast_slice(&words))?;
                self.graph.write(self.packed.flags, &flags)?;
            }
        }
        self.graph.write(self.traj, traj)?;
        let mut c = vec![0f32; CTX_LEN];
        for (d, s) in c.iter_mut().zip(ctx.route.ctx()) {
            *d = s;
        }
        self.graph.write(self.ctx, &c)?;
        let p = self.base.with_context(ctx);
        self.graph.set_params(self.cost, &p)
    }

    /// Runs cost + selection: (every sample's cost terms, the ranked indices of the best
    /// `top_k + 1` selectable samples, the selection counts).
    pub fn run(&mut self) -> Result<(Vec<CostTerms>, Vec<usize>, SelectionStats)> {
        self.graph.run()?;
        let costs = self.graph.read(self.costs)?;
        let rows = costs
            .chunks(COST_STRIDE)
            .map(CostTerms::from_slice)
            .collect();
        let out = self.graph.read(self.out)?;
        let ranked = (0..=self.top_k)
            .map(|s| out[HEADER + s * SLOT])
            .filter(|&v| v >= 0.0)
            .map(|v| v as usize)
            .collect();
        let stats = SelectionStats {
            non_finite_map_values: out[0] as u32,
            n_selectable: out[1] as u32,
            n_clear: out[2] as u32,
        };
        Ok((rows, ranked, stats))
    }

    /// Trajectories per evaluation.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The evaluator's graph, for timing (`run_repeated`) and its per-node timings.
    pub fn graph_mut(&mut self) -> &mut Graph {
        &mut self.graph
    }
}
