//! One frame's graph composed from its stages: the model adds the network's nodes (images in,
//! S and M `[11, X, Y, 8]` out; its maps softmax also writes the planner's packed maps
//! `[11 * X * Y * 6]` u32 and their non-finite counts, `NetOptions::pack_maps`) and hands back
//! their handles, the planner adds its nodes on the packed maps (read on the GPU, no pass of
//! its own over M: one submit and one readback per frame for maps and plan), then the graph is
//! built. Neither `model` nor `plan` knows the other; this module does, and `ops::map_pack` is
//! the layout both sides share.

use crate::error::{Error, Result};
use crate::geometry::rig::Rig;
use crate::gpu::{BuildOptions, Gpu, GraphBuilder};
use crate::model::net::{FrameInput, Net, NetOptions};
use crate::model::weights::Weights;
use crate::plan::cost::CostWeights;
use crate::plan::route::Route;
use crate::plan::{Plan, PlannerConfig, PlannerNodes, State};

/// The network and the planner in one frame graph.
pub struct Pipeline {
    /// The network's nodes and the built frame graph (its outputs: maps, IL trajectory, timings).
    pub net: Net,
    planner: PlannerNodes,
    /// Host ms of the last step: the planner's inputs written, the plan decoded.
    prepare_ms: f64,
    decode_ms: f64,
}

impl Pipeline {
    /// Builds the network of `weights` for `opts` and the planner `planner` on its maps. The
    /// planner's cost grid must be the model's output grid.
    pub fn build(
        gpu: &Gpu,
        weights: &Weights,
        rig: &Rig,
        opts: &NetOptions,
        planner: &PlannerConfig,
    ) -> Result<Pipeline> {
        if planner.cost.grid != weights.config.output {
            return Err(Error::param(
                "planner.cost.grid",
                "must equal the model's output grid",
            ));
        }
        let mut g = GraphBuilder::for_gpu(gpu);
        let nodes = Net::add(&mut g, weights, rig, &opts.clone().pack_maps(true))?;
        let cost = cost_weights(weights)?;
        let packed = nodes
            .packed
            .ok_or_else(|| Error::param("pipeline", "the network did not pack its maps"))?;
        let planner = PlannerNodes::add_packed(&mut g, &packed, planner, &cost)?;
        let graph = g.build(
            gpu,
            BuildOptions {
                profile: opts.profile,
            },
        )?;
        Ok(Pipeline {
            net: Net::new(graph, nodes),
            planner,
            prepare_ms: 0.0,
            decode_ms: 0.0,
        })
    }

    /// One frame through the network and the planner (one submit): the plan for `ego` along
    /// `route`. The maps stay readable through `self.net` until the next step.
    pub fn step(&mut self, frames: &[FrameInput], ego: &State, route: &Route) -> Result<Plan> {
        let t0 = std::time::Instant::now();
        self.planner.prepare(&self.net.graph, ego, route)?;
        self.prepare_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.net.run(frames, ego.to_array())?;
        let t1 = std::time::Instant::now();
        let plan = self.planner.decode(&self.net.graph);
        self.decode_ms = t1.elapsed().as_secs_f64() * 1e3;
        plan
    }

    /// Host ms of the last step: (uploads, network's and planner's; the plan's decoding). The
    /// graph's own phases are [`Graph::run_times`](crate::gpu::Graph::run_times).
    pub fn host_times(&self) -> (f64, f64) {
        (self.net.upload_ms() + self.prepare_ms, self.decode_ms)
    }

    /// Forgets the temporal history; the next frame starts a new sequence.
    pub fn reset(&mut self) {
        self.net.reset();
    }
}

/// The planner's learned cost weights (`planner.*`) from the model's weights file, reading
/// the network's maps through the file's calibration (`map_pos_weight`).
pub fn cost_weights(weights: &Weights) -> Result<CostWeights> {
    Ok(CostWeights {
        calibration: weights.calibration,
        ..CostWeights::from_tensors(&weights.with_prefix("planner."))?
    })
}
