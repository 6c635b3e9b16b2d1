//! The temporal part: a ring buffer of the last five BEV feature maps
//! `[1, rows, cols, 5 * C]` (slot k = channels k*C..), each kept in its own frame's ego
//! coordinates. Every frame the newest map is lifted into the next slot and all five are warped
//! by their relative SE(2) pose into the current ego frame, straight into F_b
//! `[1, rows, cols, 5 * C]` (oldest first, the current frame last). Warp params are updated per
//! frame; the graph never changes.
//! After a reset, slots without a frame yet repeat the oldest frame seen (with its true relative
//! pose), as if the car had been there since: training always sees five real frames, and a
//! replicated frame is closer to that than zeros.

use crate::error::{Error, Result};
use crate::geometry::{BevGrid, Se2};
use crate::gpu::{Graph, GraphBuilder, NodeId, TensorId};
use crate::model::config::PAST_FRAMES;
use crate::ops::View;
use crate::ops::warp::{self, WarpParams};

/// The BEV ring buffer and its five warp nodes inside a frame graph, plus the poses of the
/// frames it holds.
pub struct Temporal {
    name: String,
    /// `{name}.ring` `[1, rows, cols, 5 * C]` (persistent): slot k holds channels
    /// `k * C..(k + 1) * C`.
    pub ring: TensorId,
    /// Channels C of one frame's BEV map.
    pub c: usize,
    grid: BevGrid,
    warps: Vec<(NodeId, WarpParams)>,
    /// World pose of the frame held in each slot.
    poses: [Option<Se2>; PAST_FRAMES],
    /// Slot of the newest frame.
    newest: usize,
}

impl Temporal {
    /// Adds the ring (persistent, zeroed). Add the lift next (into [`Temporal::slot_view`]),
    /// then [`Temporal::add_warps`], so the warps see this frame's map.
    pub fn add(g: &mut GraphBuilder, name: &str, grid: BevGrid, c: usize) -> Result<Self> {
        let ring = g.persistent(
            &format!("{name}.ring"),
            &[1, grid.rows, grid.cols, PAST_FRAMES * c],
            None,
        )?;
        Ok(Temporal {
            name: name.to_string(),
            ring,
            c,
            grid,
            warps: Vec::new(),
            poses: [None; PAST_FRAMES],
            newest: PAST_FRAMES - 1,
        })
    }

    /// Adds the five warp nodes from the ring into `fb` (`[1, rows, cols, 5 * C]`).
    pub fn add_warps(&mut self, g: &mut GraphBuilder, fb: View) -> Result<()> {
        let (grid, c) = (self.grid, self.c);
        if fb.c != PAST_FRAMES * c || (fb.n, fb.h, fb.w) != (1, grid.rows, grid.cols) {
            return Err(Error::node(
                &self.name,
                format!(
                    "F_b view must be [1, {}, {}, {}]",
                    grid.rows,
                    grid.cols,
                    PAST_FRAMES * c
                ),
            ));
        }
        let rv = View::of(g, self.ring)?;
        let id = crate::geometry::warp_matrix(&grid, &Se2::IDENTITY);
        for k in 0..PAST_FRAMES {
            let src = rv.slice(k * c, c)?;
            let dst = fb.slice(k * c, c)?;
            let node = warp::add(g, &format!("{}.warp{k}", self.name), src, dst, id)?;
            self.warps.push((node, WarpParams::new(src, dst, id)));
        }
        Ok(())
    }

    /// View of ring slot `slot` (where the lift writes).
    pub fn slot_view(&self, g: &GraphBuilder, slot: usize) -> Result<View> {
        View::of(g, self.ring)?.slice(slot * self.c, self.c)
    }

    /// Forgets every stored frame (scene cut, relocalisation).
    pub fn reset(&mut self) {
        self.poses = [None; PAST_FRAMES];
        self.newest = PAST_FRAMES - 1;
    }

    /// Starts a frame at world pose `pose`: returns the slot the lift must write, and points
    /// the five warps (F_b block k = frame t - (4 - k)) at their slots with their motions.
    pub fn begin_frame(&mut self, graph: &Graph, pose: Se2) -> Result<usize> {
        if self.warps.len() != PAST_FRAMES {
            return Err(Error::node(&self.name, "add_warps was not called"));
        }
        let slot = (self.newest + 1) % PAST_FRAMES;
        self.newest = slot;
        self.poses[slot] = Some(pose);
        for k in 0..PAST_FRAMES {
            // Frame t - age lives in slot (newest - age); missing ones repeat the oldest seen.
            let age = PAST_FRAMES - 1 - k;
            let mut s = (slot + PAST_FRAMES - age) % PAST_FRAMES;
            let mut a = age;
            while self.poses[s].is_none() {
                a -= 1;
                s = (slot + PAST_FRAMES - a) % PAST_FRAMES;
            }
            let Some(src_pose) = self.poses[s] else {
                return Err(Error::param("temporal", "ring slot without a pose"));
            };
            // Cell of the current frame -> point in the current ego frame -> world -> slot frame.
            let prev_from_cur = src_pose.inverse().compose(&pose);
            let m = crate::geometry::warp_matrix(&self.grid, &prev_from_cur);
            let (node, mut p) = self.warps[k];
            p.in_co = (s * self.c) as u32;
            [p.m00, p.m01, p.m02, p.m10, p.m11, p.m12] = m;
            graph.set_params(node, &p)?;
        }
        Ok(slot)
    }
}
