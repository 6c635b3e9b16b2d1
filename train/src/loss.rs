//! The paper's losses on burn tensors: L_M (eq. 3, per-class two-way cross entropy of S
//! `[11, 8, X, Y]` against labels `[11, 4, X, Y]` or teacher maps), L_P (eq. 6, max-margin
//! over the sampled trajectories with the learned cost f of `ivmp::plan::cost::evaluate`),
//! L_DP (eq. 9), L_DF (L1 between F_b `[1, 5C, X', Y']`) and the IL regression L1 `[1, 60]`.
//! Means replace the paper's sums (they only rescale the lambdas).

use std::sync::OnceLock;

use anyhow::{Context, Result};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};
use ivmp::geometry::BevGrid;
use ivmp::model::config::{CLASSES, FUTURE_MAPS};
use ivmp::ops::map_pack::Calibration;
use ivmp::plan::cost::{self, CostConfig, CostContext, CostWeights, HostMaps};
use ivmp::plan::route::{Route, RouteFrame};
use ivmp::plan::sampler::{self, SamplerConfig};
use ivmp::plan::{CTX_LEN, CTX_OFFS, STEPS, State, Trajectory};

use crate::model::PlannerW;

/// Per-cell, per-class log-probabilities `(log p, log (1 - p))` of S: `[11, 4, X, Y]` each.
fn pair_log_probs(logits: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
    let [n, _, h, w] = logits.dims();
    let lp = log_softmax(logits.reshape([n, CLASSES, 2, h, w]), 2);
    let pos = lp.clone().narrow(2, 0, 1).reshape([n, CLASSES, h, w]);
    let neg = lp.narrow(2, 1, 1).reshape([n, CLASSES, h, w]);
    (pos, neg)
}

/// L_M: mean over maps, classes and cells of -[a_c y log p + (1 - y) log(1 - p)]; `target`
/// `[11, 4, X, Y]` holds probabilities (0/1 labels, or the teacher's p for L_DM). `pos_weight`
/// a_c (one per class) counters the rarity of vehicles, pedestrians and dividers (FIERY weights
/// its vehicle class the same way); all ones is the paper's plain eq. 3.
pub fn map_ce(logits: Tensor<4>, target: Tensor<4>, pos_weight: [f32; CLASSES]) -> Tensor<1> {
    map_ce_cells(logits, target, pos_weight).mean()
}

/// The per-cell terms of [`map_ce`], `[11, 4, X, Y]`, each >= 0.
fn map_ce_cells(logits: Tensor<4>, target: Tensor<4>, pos_weight: [f32; CLASSES]) -> Tensor<4> {
    let (pos, neg) = pair_log_probs(logits);
    let one = target.ones_like();
    let a = Tensor::<4>::from_data(
        TensorData::new(pos_weight.to_vec(), [1, CLASSES, 1, 1]),
        &target.device(),
    );
    (target.clone() * pos * a + (one - target) * neg).neg()
}

/// L_M against labels with FIERY's two refinements of its segmentation loss (training-only
/// additions to the paper; `top_k` 1 and `discount` 1 give [`map_ce`] exactly):
/// - top-k: per map and class only the `ceil(top_k * cells)` cells with the largest loss
///   count (the kept set is chosen on the loss's values and then held fixed, so the gradient
///   is that of a masked mean). A vehicle covers 0.4-0.8 % of the cells, so in a plain mean
///   the easy empty cells outvote it; in the top quarter every vehicle cell the net gets
///   wrong competes only with the hardest negatives.
/// - discount: map t (0 = the present) weighs `discount^t`, the weights scaled to mean 1
///   (the far future is the least predictable and otherwise takes 10 of 11 shares).
pub fn map_ce_fiery(
    logits: Tensor<4>,
    target: Tensor<4>,
    pos_weight: [f32; CLASSES],
    top_k: f32,
    discount: f32,
) -> Tensor<1> {
    if top_k >= 1.0 && discount == 1.0 {
        return map_ce(logits, target, pos_weight);
    }
    let cells = map_ce_cells(logits, target, pos_weight);
    let [n, c, h, w] = cells.dims();
    let dev = cells.device();
    let per_row = h * w;
    let keep = ((top_k.clamp(0.0, 1.0) * per_row as f32).ceil() as usize).clamp(1, per_row);
    let tw: Vec<f32> = (0..n).map(|t| discount.powi(t as i32)).collect();
    let tsum: f32 = tw.iter().sum();
    let mut mask = vec![0f32; n * c * per_row];
    if keep == per_row {
        mask.fill(1.0);
    } else {
        let vals = cells.clone().detach().into_data().convert::<f32>();
        let vals = vals.as_slice::<f32>().expect("f32 loss");
        let mut row = vec![0f32; per_row];
        for (v, m) in vals
            .chunks_exact(per_row)
            .zip(mask.chunks_exact_mut(per_row))
        {
            row.copy_from_slice(v);
            // The keep-th largest value; ties at it are all kept (a few cells more than keep).
            let (_, kth, _) = row.select_nth_unstable_by(per_row - keep, |a, b| a.total_cmp(b));
            let thr = *kth;
            for (mi, &vi) in m.iter_mut().zip(v) {
                *mi = if vi >= thr { 1.0 } else { 0.0 };
            }
        }
    }
    // Each row's kept cells averaged, rows weighted by their map's discount.
    for (r, m) in mask.chunks_exact_mut(per_row).enumerate() {
        let kept = m.iter().filter(|&&x| x > 0.0).count().max(1) as f32;
        let wt = tw[r / c] * n as f32 / tsum / (kept * (n * c) as f32);
        m.iter_mut().for_each(|x| *x *= wt);
    }
    let mask = Tensor::<4>::from_data(TensorData::new(mask, [n, c, h, w]), &dev);
    (cells * mask).sum()
}

/// Depth supervision (training-only, after BEVDepth): mean over the feature pixels with a
/// target of -log pi(target bin); `depth` `[30, D, fh, fw]` is the softmax distribution of
/// the lift, `onehot` the same shape (all zeros where a pixel has no target), `n` the count
/// of pixels with a target.
pub fn depth_ce(depth: Tensor<4>, onehot: Tensor<4>, n: usize) -> Tensor<1> {
    // The softmax is already taken; the floor keeps log finite where a bin underflows.
    (depth.clamp_min(1e-7).log() * onehot)
        .sum()
        .div_scalar(n.max(1) as f32)
        .neg()
}

/// Class probabilities p `[11, 4, X, Y]` of S (the teacher's soft targets for L_DM).
pub fn class_probs(logits: Tensor<4>) -> Tensor<4> {
    pair_log_probs(logits).0.exp()
}

/// L_DF: mean absolute difference of the two F_b.
pub fn feature_l1(student: Tensor<4>, teacher: Tensor<4>) -> Tensor<1> {
    (student - teacher).abs().mean()
}

/// IL: mean absolute error of the regressed trajectory `[1, 60]` to the expert's.
pub fn il_l1(pred: Tensor<2>, human: &[[f32; 6]], dev: &Device) -> Tensor<1> {
    let h: Vec<f32> = human.iter().flatten().copied().collect();
    let t = Tensor::<2>::from_data(TensorData::new(h, [1, STEPS * 6]), dev);
    (pred - t).abs().mean()
}

/// Sum over the ten states of the L1 norm of the state difference (eq. 6's task term).
pub fn traj_l1(a: &Trajectory, b: &Trajectory) -> f32 {
    a.states
        .iter()
        .zip(&b.states)
        .map(|(x, y)| {
            x.to_array()
                .iter()
                .zip(y.to_array())
                .map(|(p, q)| (p - q).abs())
                .sum::<f32>()
        })
        .sum()
}

/// Sum over the ten states of the position error (m) — the reported L2 metric per step is this
/// divided by ten.
pub fn traj_l2(a: &Trajectory, b: &Trajectory) -> f32 {
    a.states
        .iter()
        .zip(&b.states)
        .map(|(x, y)| (x.x - y.x).hypot(x.y - y.y))
        .sum()
}

/// Number of cost features: vehicle, pedestrian, non-drivable, route, lane, lon, lat, jerk,
/// curvature (the order of [`PlannerW::vector`]).
pub const FEATURES: usize = 9;

/// The sampled trajectories of one window plus the human one, with the map reads as fixed
/// gathers (the cost is linear in w and in M, so L_P is differentiable in both).
pub struct PlanSet {
    /// Rows 0..n are samples, row n is the human trajectory.
    pub trajs: Vec<Trajectory>,
    pub feasible: Vec<bool>,
    /// Non-map features `[n + 1, 6]` (route, lane, 4 comfort) from `cost::evaluate`.
    fixed: Tensor<2>,
    /// Footprint bilinear taps into M flattened to `[11 * X * Y, 8]`, per trajectory 10
    /// steps x points x 4 taps, weight / points.
    map_idx: Tensor<1, Int>,
    map_w: Tensor<2>,
    taps_per: usize,
}

fn empty_maps(grid: BevGrid) -> &'static HostMaps {
    static M: OnceLock<HostMaps> = OnceLock::new();
    M.get_or_init(|| HostMaps::empty_road(grid))
}

/// Maps M `[11, 8, X, Y]` as the planner reads them (`ops::map_pack::Calibration`, the same
/// arithmetic): p -> p / (p + w (1 - p)) on channels 0, 4, 6 (drivable, vehicle, pedestrian,
/// the three the cost reads); the other channels unchanged.
pub fn calibrated(maps: Tensor<4>, cal: &Calibration) -> Tensor<4> {
    if cal.is_identity() {
        return maps;
    }
    let ch = maps.dims()[1];
    let mut chans: Vec<Tensor<4>> = (0..ch).map(|c| maps.clone().narrow(1, c, 1)).collect();
    for (class, c) in [(0, 0), (2, 4), (3, 6)] {
        let w = cal.pos_weight[class];
        if w != 1.0 {
            let p = chans[c].clone();
            chans[c] = p.clone() / (p.clone() + p.neg().add_scalar(1.0).mul_scalar(w));
        }
    }
    Tensor::cat(chans, 1)
}

/// Route of a data sample: the lane centre ahead, one lane, `speed` reference.
pub fn route_of(points: &[[f32; 2]], speed: f32) -> Route {
    Route {
        centre: points.to_vec(),
        lane_width: 3.5,
        lanes_left: 0,
        lanes_right: 0,
        speed,
    }
}

impl PlanSet {
    /// Samples `sampler.n` trajectories for `ego` (t0 frame) and `route`, appends the human
    /// one and precomputes every feature that does not depend on the network.
    pub fn new(
        ego: &State,
        route: &Route,
        human: &[[f32; 6]],
        sampler_cfg: &SamplerConfig,
        cost_cfg: &CostConfig,
        dev: &Device,
    ) -> Result<PlanSet> {
        let rf = RouteFrame::new(route, ego).context("route of the sample")?;
        let mut ctx = vec![0f32; CTX_LEN];
        for (d, s) in ctx[..CTX_OFFS].iter_mut().zip(rf.ctx()) {
            *d = s;
        }
        let sp = sampler_cfg.params(ego, &rf, &mut ctx);
        let flat = sampler::sample_cpu(&sp, &ctx, 1);
        let mut trajs: Vec<Trajectory> =
            flat.chunks_exact(60).map(Trajectory::from_slice).collect();
        let hv: Vec<f32> = human.iter().flatten().copied().collect();
        trajs.push(Trajectory::from_slice(&hv));
        let cctx = CostContext {
            route: &rf,
            a0: sp.a0,
        };
        let unit = CostWeights {
            w_map: [0.0; 3],
            w_route: 1.0,
            w_lane: 1.0,
            w_comfort: [1.0; 4],
            calibration: Calibration::IDENTITY,
        };
        let maps = empty_maps(cost_cfg.grid);
        let mut fixed = Vec::with_capacity(trajs.len() * 6);
        let mut feasible = Vec::with_capacity(trajs.len());
        for t in &trajs {
            let c = cost::evaluate(t, &cctx, maps, &unit, cost_cfg);
            fixed.extend_from_slice(&[
                c.route,
                c.lane_change,
                c.comfort_lon,
                c.comfort_lat,
                c.comfort_jerk,
                c.comfort_curvature,
            ]);
            feasible.push(c.feasible && c.total.is_finite());
        }
        // Map reads: the footprint points and clamped bilinear taps of `HostMaps::sample`.
        let g = cost_cfg.grid;
        let pts = cost_cfg.footprint.points();
        let inv = 1.0 / pts.len() as f32;
        let taps_per = STEPS * pts.len() * 4;
        let mut idx = Vec::with_capacity(trajs.len() * taps_per);
        let mut wts = Vec::with_capacity(trajs.len() * taps_per);
        for t in &trajs {
            for (k, s) in t.states.iter().enumerate() {
                let (ch, sh) = (s.heading.cos(), s.heading.sin());
                for p in &pts {
                    let q = [s.x + ch * p[0] - sh * p[1], s.y + sh * p[0] + ch * p[1]];
                    let cc = ((g.y_max - q[1]) / g.cell - 0.5).clamp(0.0, (g.cols - 1) as f32);
                    let rr = ((g.x_max - q[0]) / g.cell - 0.5).clamp(0.0, (g.rows - 1) as f32);
                    let (cc, rr) = if cc.is_finite() && rr.is_finite() {
                        (cc, rr)
                    } else {
                        (0.0, 0.0)
                    };
                    let (fc, fr) = (cc.floor(), rr.floor());
                    let (tc, tr) = (cc - fc, rr - fr);
                    let (c0, r0) = (fc as usize, fr as usize);
                    let (c1, r1) = ((c0 + 1).min(g.cols - 1), (r0 + 1).min(g.rows - 1));
                    let base = (k + 1) * g.rows * g.cols;
                    for (r, c, wgt) in [
                        (r0, c0, (1.0 - tr) * (1.0 - tc)),
                        (r0, c1, (1.0 - tr) * tc),
                        (r1, c0, tr * (1.0 - tc)),
                        (r1, c1, tr * tc),
                    ] {
                        idx.push((base + r * g.cols + c) as i64);
                        wts.push(wgt * inv);
                    }
                }
            }
        }
        let n = trajs.len();
        let nt = idx.len();
        Ok(PlanSet {
            trajs,
            feasible,
            fixed: Tensor::from_data(TensorData::new(fixed, [n, 6]), dev),
            map_idx: Tensor::from_data(TensorData::new(idx, [nt]), dev),
            map_w: Tensor::from_data(TensorData::new(wts, [nt, 1]), dev),
            taps_per,
        })
    }

    pub fn samples(&self) -> usize {
        self.trajs.len() - 1
    }
    pub fn human_row(&self) -> usize {
        self.trajs.len() - 1
    }

    /// Cost features `[n + 1, 9]` on maps M `[11, 8, X, Y]` (probabilities) read through
    /// `cal` as the runtime's packing reads them ([`calibrated`]).
    pub fn features(&self, maps: Tensor<4>, cal: &Calibration) -> Tensor<2> {
        let maps = calibrated(maps, cal);
        let [t, ch, h, w] = maps.dims();
        let flat = maps.permute([0, 2, 3, 1]).reshape([t * h * w, ch]);
        let n = self.trajs.len();
        let taps = flat.select(0, self.map_idx.clone()) * self.map_w.clone();
        let m = taps
            .reshape([n, self.taps_per, ch])
            .sum_dim(1)
            .reshape([n, ch]);
        // Every point's taps sum to one and there are 10 steps: sum of (1 - p_drivable) is
        // 10 - sum of p_drivable.
        let nd = m.clone().narrow(1, 0, 1).neg().add_scalar(STEPS as f32);
        Tensor::cat(
            vec![
                m.clone().narrow(1, 4, 1),
                m.narrow(1, 6, 1),
                nd,
                self.fixed.clone(),
            ],
            1,
        )
    }

    /// Costs f `[n + 1]` of every row with the learned weights.
    pub fn costs(&self, maps: Tensor<4>, w: &PlannerW) -> Tensor<1> {
        let n = self.trajs.len();
        self.features(maps, &w.calibration)
            .matmul(w.vector().reshape([FEATURES, 1]))
            .reshape([n])
    }

    /// Index of the selectable sample with the lowest cost (the planner's argmin), given
    /// host costs.
    pub fn argmin(&self, costs: &[f32]) -> Option<usize> {
        (0..self.samples())
            .filter(|&i| self.feasible[i] && costs[i].is_finite())
            .min_by(|&a, &b| costs[a].total_cmp(&costs[b]).then(a.cmp(&b)))
    }

    /// Eq. 6 with row `target` as the expert: max over feasible samples of
    /// [f(target) - f(sample) + sum_t |target_t - sample_t|_1]_+.
    pub fn max_margin(&self, costs: Tensor<1>, target: usize) -> Tensor<1> {
        let tt = self.trajs[target];
        let l1 = (0..self.samples())
            .map(|i| traj_l1(&tt, &self.trajs[i]))
            .collect();
        max_margin(costs, target, l1, &self.feasible[..self.samples()])
    }
}

/// Eq. 6 on costs `[>= n]` (rows 0..n samples): max over feasible i of
/// `[f(target) - f(i) + l1[i]]_+`.
pub fn max_margin(costs: Tensor<1>, target: usize, l1: Vec<f32>, feasible: &[bool]) -> Tensor<1> {
    let dev = costs.device();
    let n = l1.len();
    // Infeasible samples are never selected, so they need no margin.
    let mask: Vec<f32> = feasible
        .iter()
        .map(|&f| if f { 0.0 } else { -1e9 })
        .collect();
    let l1 = Tensor::<1>::from_data(TensorData::new(l1, [n]), &dev);
    let mask = Tensor::<1>::from_data(TensorData::new(mask, [n]), &dev);
    let ft = costs.clone().narrow(0, target, 1);
    let fs = costs.narrow(0, 0, n);
    let margins = (fs.neg() + l1 + mask).add(ft.expand([n]));
    burn::tensor::activation::relu(margins.max())
}

/// Eq. 9's gate: L_DP applies when the student's chosen plan is farther (L1) from the
/// human's than the teacher's.
pub fn dp_applies(human: &Trajectory, student: &Trajectory, teacher: &Trajectory) -> bool {
    traj_l1(human, student) > traj_l1(human, teacher)
}

/// Loss weights (the lambdas of eqs. 7-11), read from the committed `weights/train.json`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Lambdas {
    pub m: f32,
    pub p: f32,
    pub d: f32,
    pub dm: f32,
    pub dp: f32,
    pub df: f32,
    /// IL: weight of the trajectory L1 (the maps keep `m`).
    pub il: f32,
    /// Depth supervision (an addition to the paper, every variant): weight of the depth-bin
    /// cross entropy; 0 (the default of files without it) turns it off.
    #[serde(default)]
    pub depth: f32,
    /// The auxiliary per-pixel semantic loss (an addition to the paper, every variant): weight
    /// of [`sem_bce`] on the first four context channels of each window's t0 images; 0 (the
    /// default of files without it) turns it off.
    #[serde(default)]
    pub sem: f32,
}

impl Default for Lambdas {
    fn default() -> Self {
        Lambdas {
            m: 1.0,
            p: 0.001,
            d: 1.0,
            dm: 1.0,
            dp: 0.001,
            df: 1.0,
            il: 0.1,
            depth: 0.0,
            sem: 0.0,
        }
    }
}

/// The auxiliary per-pixel semantic loss: binary cross entropy with logits of `logits`
/// `[n, 4, fh, fw]` (the first four context channels of the lift's images) against `target`
/// (same shape, 1 = the class of the BEV cell the pixel's nearest surface lies in), counted
/// where `mask` `[n, 1, fh, fw]` is 1; positives of class c weigh `pos_weight[c]` as in L_M.
/// The mean over the `n_px` masked pixels and the four classes.
pub fn sem_bce(
    logits: Tensor<4>,
    target: Tensor<4>,
    mask: Tensor<4>,
    n_px: usize,
    pos_weight: [f32; CLASSES],
) -> Tensor<1> {
    let dev = logits.device();
    let pw = Tensor::<1>::from_data(TensorData::new(pos_weight.to_vec(), [CLASSES]), &dev)
        .reshape([1, CLASSES, 1, 1]);
    // Stable form: max(x, 0) - x t + log(1 + exp(-|x|)).
    let bce = logits.clone().clamp_min(0.0) - logits.clone() * target.clone()
        + logits.abs().neg().exp().add_scalar(1.0).log();
    // Weight pos_weight on positives, 1 on negatives: 1 + (pw - 1) t.
    let w = (pw.sub_scalar(1.0) * target).add_scalar(1.0);
    (bce * w * mask)
        .sum()
        .div_scalar((n_px.max(1) * CLASSES) as f32)
}

/// Number of elements of the map loss (to report).
pub fn map_cells(grid: &BevGrid) -> usize {
    FUTURE_MAPS * CLASSES * grid.rows * grid.cols
}

#[cfg(test)]
mod tests {
    use super::*;
    use ivmp::util::Rng;

    fn dev() -> Device {
        Device::flex()
    }
    fn v1(t: Tensor<1>) -> Vec<f32> {
        t.to_data()
            .convert::<f32>()
            .as_slice::<f32>()
            .unwrap()
            .to_vec()
    }
    fn close(a: f32, b: f32, tol: f32) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    #[test]
    fn map_ce_matches_hand_computed_two_way_cross_entropy() {
        let d = dev();
        // One map, one cell; class pairs (ln 3, 0) -> p = 3/4, (0, 0) -> 1/2, (0, ln 3) -> 1/4,
        // (2, 2) -> 1/2.
        let l3 = 3f32.ln();
        let logits = Tensor::<4>::from_data(
            TensorData::new(vec![l3, 0.0, 0.0, 0.0, 0.0, l3, 2.0, 2.0], [1, 8, 1, 1]),
            &d,
        );
        let y = Tensor::<4>::from_data(TensorData::new(vec![1.0, 0.0, 1.0, 0.3], [1, 4, 1, 1]), &d);
        let want = (-(0.75f32.ln()) - 0.5f32.ln() - 0.25f32.ln() - 0.5f32.ln()) / 4.0;
        close(
            v1(map_ce(logits.clone(), y.clone(), [1.0; 4]))[0],
            want,
            1e-6,
        );
        // Positive weights scale only the y log p terms.
        let want_w = (-2.0 * 0.75f32.ln()
            - 0.5f32.ln()
            - 3.0 * 0.25f32.ln()
            - (0.3 * 5.0 * 0.5f32.ln() + 0.7 * 0.5f32.ln()))
            / 4.0;
        close(
            v1(map_ce(logits.clone(), y, [2.0, 7.0, 3.0, 5.0]))[0],
            want_w,
            1e-6,
        );
        let p = class_probs(logits).to_data().convert::<f32>();
        let p = p.as_slice::<f32>().unwrap();
        for (a, b) in p.iter().zip([0.75, 0.5, 0.25, 0.5]) {
            close(*a, b, 1e-6);
        }
    }

    /// The FIERY form against a direct host computation: per map and class the mean of the
    /// `ceil(k * cells)` largest per-cell terms, maps weighted `d^t` scaled to mean 1; and its
    /// gradient reaches only the kept cells.
    #[test]
    fn fiery_top_k_and_discount_match_a_host_computation() {
        let d = dev();
        let (n, h, w) = (3usize, 4usize, 5usize);
        let mut rng = Rng::new(41);
        let lg: Vec<f32> = (0..n * 8 * h * w).map(|_| rng.range(-4.0, 4.0)).collect();
        let y: Vec<f32> = (0..n * 4 * h * w)
            .map(|_| if rng.f32() < 0.3 { 1.0 } else { 0.0 })
            .collect();
        let pw = [1.0, 4.0, 4.0, 8.0];
        let logits = Tensor::<4>::from_data(TensorData::new(lg.clone(), [n, 8, h, w]), &d);
        let target = Tensor::<4>::from_data(TensorData::new(y.clone(), [n, 4, h, w]), &d);
        // Plain settings are eq. 3's mean, bit for bit.
        assert_eq!(
            v1(map_ce_fiery(logits.clone(), target.clone(), pw, 1.0, 1.0)),
            v1(map_ce(logits.clone(), target.clone(), pw))
        );
        let (k, disc) = (0.25f32, 0.5f32);
        let cells = h * w;
        let keep = (k * cells as f32).ceil() as usize;
        let tw: Vec<f32> = (0..n).map(|t| disc.powi(t as i32)).collect();
        let tsum: f32 = tw.iter().sum();
        let mut want = 0f64;
        for t in 0..n {
            for c in 0..4 {
                let mut row: Vec<f64> = (0..cells)
                    .map(|i| {
                        let (a, b) = (
                            lg[((t * 8 + 2 * c) * cells) + i] as f64,
                            lg[((t * 8 + 2 * c + 1) * cells) + i] as f64,
                        );
                        let m = a.max(b);
                        let lse = m + ((a - m).exp() + (b - m).exp()).ln();
                        let yy = y[(t * 4 + c) * cells + i] as f64;
                        -(pw[c] as f64 * yy * (a - lse) + (1.0 - yy) * (b - lse))
                    })
                    .collect();
                row.sort_by(|a, b| b.total_cmp(a));
                let mean = row[..keep].iter().sum::<f64>() / keep as f64;
                want += mean * (tw[t] * n as f32 / tsum) as f64 / (n * 4) as f64;
            }
        }
        let got = v1(map_ce_fiery(logits.clone(), target.clone(), pw, k, disc))[0] as f64;
        assert!(
            (got - want).abs() <= 1e-5 + 1e-5 * want.abs(),
            "{got} vs {want}"
        );
        // Gradient: zero on every dropped cell (both logits of its class pair), non-zero on
        // the kept ones.
        let ad = Device::flex().autodiff();
        let lt =
            Tensor::<4>::from_data(TensorData::new(lg.clone(), [n, 8, h, w]), &ad).require_grad();
        let tt = Tensor::<4>::from_data(TensorData::new(y, [n, 4, h, w]), &ad);
        let g = map_ce_fiery(lt.clone(), tt, pw, k, disc).backward();
        let gr = lt.grad(&g).unwrap().into_data().convert::<f32>();
        let gr = gr.as_slice::<f32>().unwrap();
        let nonzero = gr.iter().filter(|v| **v != 0.0).count();
        assert_eq!(nonzero, 2 * keep * n * 4, "two logits per kept cell");
    }

    #[test]
    fn max_margin_is_the_largest_hinge_over_feasible_samples() {
        let d = dev();
        // Samples 0..3, human row 3 with f = 2.
        let costs = Tensor::<1>::from_data(TensorData::new(vec![1.0, 3.0, -5.0, 2.0], [4]), &d);
        // 2 - 1 + 0.5 = 1.5; 2 - 3 + 4 = 3; sample 2 would give 7.5 + 1 but is infeasible.
        let l = max_margin(costs.clone(), 3, vec![0.5, 4.0, 1.0], &[true, true, false]);
        close(v1(l)[0], 3.0, 1e-6);
        // Every hinge negative: zero.
        let l = max_margin(costs, 3, vec![0.0, 0.5, 0.0], &[false, true, false]);
        close(v1(l)[0], 0.0, 0.0);
    }

    #[test]
    fn max_margin_gradient_flows_to_the_violating_sample_and_the_target() {
        let d = Device::flex().autodiff();
        let costs =
            Tensor::<1>::from_data(TensorData::new(vec![1.0, 3.0, 2.0], [3]), &d).require_grad();
        let l = max_margin(costs.clone(), 2, vec![0.5, 4.0], &[true, true]);
        let g = l.backward();
        let gr = costs.grad(&g).unwrap();
        assert_eq!(v1(gr), vec![0.0, -1.0, 1.0]);
    }

    #[test]
    fn dp_gate_compares_l1_distances_to_the_human() {
        let mk = |x: f32| Trajectory::from_slice(&[x; 60]);
        let (h, near, far) = (mk(0.0), mk(0.1), mk(1.0));
        assert!(dp_applies(&h, &far, &near));
        assert!(!dp_applies(&h, &near, &far));
        assert!(!dp_applies(&h, &near, &near));
        close(traj_l1(&h, &near), 6.0, 1e-4);
    }

    #[test]
    fn feature_and_il_l1_are_mean_absolute_differences() {
        let d = dev();
        let a =
            Tensor::<4>::from_data(TensorData::new(vec![1.0, -2.0, 3.0, 0.0], [1, 4, 1, 1]), &d);
        let b = Tensor::<4>::from_data(TensorData::new(vec![0.0, 0.0, 1.0, 0.0], [1, 4, 1, 1]), &d);
        close(v1(feature_l1(a, b))[0], (1.0 + 2.0 + 2.0) / 4.0, 1e-6);
        let pred = Tensor::<2>::from_data(TensorData::new(vec![1.0f32; 60], [1, 60]), &d);
        let human = vec![[0.0f32, 0.0, 0.0, 0.0, 0.0, 4.0]; 10];
        // |1 - 0| on 50 values, |1 - 4| on 10: (50 + 30) / 60.
        close(v1(il_l1(pred, &human, &d))[0], 80.0 / 60.0, 1e-6);
    }

    #[test]
    fn plan_costs_equal_the_runtime_cost_function() {
        // L_P's differentiable cost must be `ivmp::plan::cost::evaluate` with the same w.
        let d = dev();
        let cost_cfg = CostConfig::default();
        let g = cost_cfg.grid;
        let mut rng = Rng::new(3);
        let mut hm = HostMaps::empty_road(g);
        for cell in hm.data.chunks_mut(2) {
            let p = rng.range(0.0, 1.0);
            cell.copy_from_slice(&[p, 1.0 - p]);
        }
        let ego = State {
            speed: 8.0,
            accel: 0.3,
            curvature: 0.01,
            ..State::default()
        };
        let route = Route::arc(0.01, 3.5, 10.0);
        let human: Vec<[f32; 6]> = (1..=10)
            .map(|k| [8.0 * 0.5 * k as f32, 0.1, 0.0, 0.0, 8.0, 0.0])
            .collect();
        let sc = SamplerConfig {
            n: 128,
            ..SamplerConfig::default()
        };
        let ps = PlanSet::new(&ego, &route, &human, &sc, &cost_cfg, &d).unwrap();
        let mut totals = Vec::new();
        for calibration in [
            Calibration::IDENTITY,
            Calibration::new([1.5, 4.0, 4.0, 8.0], "test").unwrap(),
        ] {
            let w = CostWeights {
                calibration,
                ..CostWeights::default()
            };
            let pw = crate::model::PlannerW {
                w_map: burn::module::Param::from_tensor(Tensor::from_data(
                    TensorData::new(w.w_map.to_vec(), [3]),
                    &d,
                )),
                w_route: burn::module::Param::from_tensor(Tensor::from_data(
                    TensorData::new(vec![w.w_route], [1]),
                    &d,
                )),
                w_lane: burn::module::Param::from_tensor(Tensor::from_data(
                    TensorData::new(vec![w.w_lane], [1]),
                    &d,
                )),
                w_comfort: burn::module::Param::from_tensor(Tensor::from_data(
                    TensorData::new(w.w_comfort.to_vec(), [4]),
                    &d,
                )),
                calibration,
            };
            // HostMaps [11, H, W, 8] -> burn [11, 8, H, W].
            let m = Tensor::<4>::from_data(
                TensorData::new(hm.data.clone(), [11, g.rows, g.cols, 8]),
                &d,
            )
            .permute([0, 3, 1, 2]);
            let costs = v1(ps.costs(m, &pw));
            totals.push(costs.clone());
            let rf = RouteFrame::new(&route, &ego).unwrap();
            let mut ctx = vec![0f32; CTX_LEN];
            let a0 = sc.params(&ego, &rf, &mut ctx).a0;
            let cctx = CostContext { route: &rf, a0 };
            for (i, t) in ps.trajs.iter().enumerate() {
                let want = cost::evaluate(t, &cctx, &hm, &w, &cost_cfg).total;
                // The runtime reads maps as 16-bit unorm: ~1e-5 per read times w <= 40.
                assert!(
                    (costs[i] - want).abs() <= 2e-3 + 1e-4 * want.abs(),
                    "{calibration:?} trajectory {i}: {} vs {want}",
                    costs[i]
                );
            }
        }
        // The calibration changes the map terms (the comparison above holds either way).
        let moved = totals[0]
            .iter()
            .zip(&totals[1])
            .filter(|(a, b)| (*a - *b).abs() > 1.0);
        assert!(moved.count() > totals[0].len() / 2);
    }
}
