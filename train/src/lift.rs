//! Lift-splat and the SE(2) warps as fixed sparse gathers (differentiable in the features),
//! for a chunk of K consecutive windows that share their frames (F = K + 4 frames):
//! depth `[6F, D, fh, fw]` x context `[6F, C, fh, fw]` -> per-frame pillars `[F * P, C]`
//! (pillar sum of pi_d * f, the runtime's `PillarIndex`; each frame splatted once) -> per
//! window, its five frames warped into its current ego frame by bilinear 4-tap gathers with
//! precomputed weights (`ops::warp::cpu`, zero outside) -> F_b `[K, 5C, X', Y']` (block k =
//! frame k of the window, oldest first). One window is the chunk K = 1.

use std::sync::Arc;

use anyhow::Result;
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};
use ivmp::geometry::frustum::PillarIndex;
use ivmp::geometry::rig::Rig;
use ivmp::geometry::{BevGrid, Se2};
use ivmp::model::config::{CAMERAS, ModelConfig, PAST_FRAMES};

/// The rig-dependent part (the pillar index as flat gather/scatter indices for up to
/// `max_frames` frames, frame-major, so the first `F * points` entries serve F frames).
pub struct LiftIndex {
    /// Per point: index into the flattened depth `[6F * fh * fw * D]`.
    depth_idx: Tensor<1, Int>,
    /// Per point: pixel row of the flattened context `[6F * fh * fw, C]`.
    pix_idx: Tensor<1, Int>,
    /// Per point: destination pillar row in `[F * P, C]`.
    pillar_idx: Tensor<1, Int>,
    /// Points of one frame (all six cameras).
    pub points: usize,
    pub max_frames: usize,
    grid: BevGrid,
    bins: usize,
    channels: usize,
}

fn ints(v: Vec<i64>, dev: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), dev)
}

impl LiftIndex {
    /// The index for one window (five frames).
    pub fn new(rig: &Rig, cfg: &ModelConfig, dev: &Device) -> Result<LiftIndex> {
        Self::with_frames(rig, cfg, PAST_FRAMES, dev)
    }

    /// The index for chunks of up to `max_frames` frames.
    pub fn with_frames(
        rig: &Rig,
        cfg: &ModelConfig,
        max_frames: usize,
        dev: &Device,
    ) -> Result<LiftIndex> {
        let lift = cfg.lift();
        let index: Arc<PillarIndex> = PillarIndex::cached(rig, &lift)?;
        let per_frame = CAMERAS * lift.feat_h() * lift.feat_w();
        let d = cfg.depth_bins;
        let mut depth_idx = Vec::new();
        let mut pix_idx = Vec::new();
        let mut pillar_idx = Vec::new();
        for k in 0..max_frames {
            for p in 0..index.pillars {
                let (e0, e1) = (index.offsets[p] as usize, index.offsets[p + 1] as usize);
                for &e in &index.entries[e0..e1] {
                    // Same packing as `ivmp::geometry::frustum` (pixel << 8 | bin).
                    let (pix, bin) = ((e >> 8) as usize, (e & 0xff) as usize);
                    let g = k * per_frame + pix;
                    depth_idx.push((g * d + bin) as i64);
                    pix_idx.push(g as i64);
                    pillar_idx.push((k * index.pillars + p) as i64);
                }
            }
        }
        Ok(LiftIndex {
            points: depth_idx.len() / max_frames,
            max_frames,
            depth_idx: ints(depth_idx, dev),
            pix_idx: ints(pix_idx, dev),
            pillar_idx: ints(pillar_idx, dev),
            grid: lift.grid,
            bins: d,
            channels: cfg.channels,
        })
    }

    /// Adds the warps of one window (world poses, oldest first).
    pub fn plan(self: &Arc<Self>, poses: &[Se2], dev: &Device) -> LiftPlan {
        self.plan_chunk(poses, 1, dev)
    }

    /// Adds the warps of a chunk: `poses` are the world poses of its F frames (oldest first);
    /// window i (of `windows` = F - 4) takes frames i .. i + 5 and its current frame i + 4.
    pub fn plan_chunk(self: &Arc<Self>, poses: &[Se2], windows: usize, dev: &Device) -> LiftPlan {
        let frames = windows + PAST_FRAMES - 1;
        assert_eq!(
            poses.len(),
            frames,
            "a chunk of {windows} windows has {frames} frames"
        );
        assert!(
            frames <= self.max_frames,
            "a chunk of {frames} frames, the lift index holds {}",
            self.max_frames
        );
        let g = self.grid;
        let p = g.rows * g.cols;
        let per_win = PAST_FRAMES * p * 4;
        let mut idx = vec![0i64; windows * per_win];
        let mut wts = vec![0f32; windows * per_win];
        for w in 0..windows {
            let cur = poses[w + PAST_FRAMES - 1];
            for k in 0..PAST_FRAMES {
                let f = w + k;
                let m = ivmp::geometry::warp_matrix(&g, &poses[f].inverse().compose(&cur));
                for oy in 0..g.rows {
                    for ox in 0..g.cols {
                        // The arithmetic of `ops::warp::cpu`, tap by tap.
                        let (cx, cy) = (ox as f32 + 0.5, oy as f32 + 0.5);
                        let sx = m[0] * cx + m[1] * cy + m[2] - 0.5;
                        let sy = m[3] * cx + m[4] * cy + m[5] - 0.5;
                        let (fx, fy) = (sx.floor(), sy.floor());
                        let (tx, ty) = (sx - fx, sy - fy);
                        let (x0, y0) = (fx as i64, fy as i64);
                        let o = w * per_win + (k * p + oy * g.cols + ox) * 4;
                        let mut t = 0;
                        for (yy, wy) in [(y0, 1.0 - ty), (y0 + 1, ty)] {
                            for (xx, wx) in [(x0, 1.0 - tx), (x0 + 1, tx)] {
                                let inside = yy >= 0
                                    && (yy as usize) < g.rows
                                    && xx >= 0
                                    && (xx as usize) < g.cols;
                                if inside && wx * wy != 0.0 {
                                    idx[o + t] = (f * p) as i64 + yy * g.cols as i64 + xx;
                                    wts[o + t] = wx * wy;
                                }
                                t += 1;
                            }
                        }
                    }
                }
            }
        }
        let n = wts.len();
        LiftPlan {
            index: self.clone(),
            frames,
            windows,
            warp_idx: ints(idx, dev),
            warp_w: Tensor::from_data(TensorData::new(wts, [n, 1]), dev),
        }
    }
}

/// One chunk's lift + warps.
pub struct LiftPlan {
    index: Arc<LiftIndex>,
    pub frames: usize,
    pub windows: usize,
    warp_idx: Tensor<1, Int>,
    /// `[K * 5 * P * 4, 1]` bilinear weights (0 for taps outside the grid).
    warp_w: Tensor<2>,
}

impl LiftPlan {
    /// depth `[6F, D, fh, fw]`, ctx `[6F, C, fh, fw]` -> per window F_b `[1, 5C, X', Y']`.
    /// The frames are splatted once; each window gathers its own warp taps, so the backward
    /// of a window touches the chunk's pillars, not a copy of every window's F_b.
    pub fn apply_windows(&self, depth: Tensor<4>, ctx: Tensor<4>) -> Vec<Tensor<4>> {
        let ix = &self.index;
        let [n, d, fh, fw] = depth.dims();
        assert_eq!(
            n,
            self.frames * CAMERAS,
            "images of a {}-frame chunk",
            self.frames
        );
        let c = ix.channels;
        debug_assert_eq!(d, ix.bins);
        let dev = depth.device();
        let depth = depth.permute([0, 2, 3, 1]).reshape([n * fh * fw * d]);
        let ctx = ctx.permute([0, 2, 3, 1]).reshape([n * fh * fw, c]);
        let pts_n = self.frames * ix.points;
        let cut = |t: &Tensor<1, Int>| {
            if self.frames == ix.max_frames {
                t.clone()
            } else {
                t.clone().narrow(0, 0, pts_n)
            }
        };
        let pi = depth.select(0, cut(&ix.depth_idx));
        let f = ctx.select(0, cut(&ix.pix_idx));
        let pts = f * pi.unsqueeze_dim::<2>(1);
        let g = ix.grid;
        let p = g.rows * g.cols;
        let bev = Tensor::<2>::zeros([self.frames * p, c], &dev).select_assign(
            0,
            cut(&ix.pillar_idx),
            pts,
            IndexingUpdateOp::Add,
        );
        let per_win = PAST_FRAMES * p * 4;
        (0..self.windows)
            .map(|w| {
                let (idx, wts) = if self.windows == 1 {
                    (self.warp_idx.clone(), self.warp_w.clone())
                } else {
                    (
                        self.warp_idx.clone().narrow(0, w * per_win, per_win),
                        self.warp_w.clone().narrow(0, w * per_win, per_win),
                    )
                };
                let taps = bev.clone().select(0, idx) * wts;
                taps.reshape([PAST_FRAMES * p, 4, c])
                    .sum_dim(1)
                    .reshape([PAST_FRAMES, g.rows, g.cols, c])
                    .permute([0, 3, 1, 2])
                    .reshape([1, PAST_FRAMES * c, g.rows, g.cols])
            })
            .collect()
    }

    /// One window: depth `[30, D, fh, fw]`, ctx `[30, C, fh, fw]` -> F_b `[1, 5C, X', Y']`.
    pub fn apply(&self, depth: Tensor<4>, ctx: Tensor<4>) -> Tensor<4> {
        assert_eq!(
            self.windows, 1,
            "apply is for one window; use apply_windows"
        );
        self.apply_windows(depth, ctx).pop().expect("one window")
    }
}
