//! One training step and validation: a window (5 frames x 6 cameras) -> forward -> the
//! variant's loss (teacher: l_M L_M + l_P L_P; student: + l_D (l_DM L_DM + l_DP L_DP +
//! l_DF L_DF); S-ND: no L_D; IL: l_M L_M + l_IL L1) -> AdamW step; plus validation IoU per
//! class and trajectory L2.

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use ivmp::geometry::rig::Rig;
use ivmp::model::arch::{Arch, Variant};
use ivmp::model::config::{CAMERAS, CLASSES, FUTURE_MAPS, ModelConfig, PAST_FRAMES};
use ivmp::plan::cost::CostConfig;
use ivmp::plan::sampler::SamplerConfig;
use ivmp::plan::{State, Trajectory};
use serde::{Deserialize, Serialize};

use crate::data::{Chunk, Load, Window};
use crate::lift::LiftIndex;
use crate::loss::{self, Lambdas, PlanSet};
use crate::model::{self, ChunkOutput, IvmpNet};
use crate::optim::AdamW;
use crate::peer::Peer;
use crate::tcache::{self, TeacherCache};
use crate::util::{self, host};

/// Hyper-parameters (committed as `weights/train.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    pub lambdas: Lambdas,
    /// AdamW learning rate (the paper's Adam uses 1e-4 for days of GPU time; 1e-3 suits the
    /// CPU budget of a few thousand steps).
    pub lr: f64,
    pub weight_decay: f32,
    pub steps: usize,
    /// Seed of the initial weights and of the sample order.
    pub seed: u64,
    /// Trajectories sampled per window for L_P (the runtime samples 4096).
    pub plan_samples: usize,
    /// Reference speed of the data's routes (m/s).
    pub route_speed: f32,
    pub val_every: usize,
    pub val_samples: usize,
    pub checkpoint_minutes: f64,
    /// Positive-class weights of L_M per class (drivable, lane divider, vehicle, pedestrian);
    /// files without it mean all ones (eq. 3 as printed). L_DM is never weighted.
    #[serde(default = "unit_weights")]
    pub class_pos_weight: [f32; 4],
    /// Early stop after this many validations without a better mean IoU (0: never).
    #[serde(default)]
    pub patience: usize,
    /// Precise BN: training windows whose batch statistics are averaged into the BatchNorm
    /// running statistics before each validation and before the final export (0: keep the
    /// running averages of training).
    #[serde(default)]
    pub precise_bn_windows: usize,
    /// Windows per chunk: K consecutive samples of a sequence share their K + 4 frames, so
    /// each frame goes through the backbone and the lift once (1 = one window per chunk).
    #[serde(default = "one")]
    pub chunk: usize,
    /// Chunks per step, each on its own thread; their gradients are averaged.
    #[serde(default = "one")]
    pub workers: usize,
    /// How the learning rate moves over the run's `steps` (files without it: constant).
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// The learning rate the cosine schedule ends at (files without it: 0).
    #[serde(default)]
    pub lr_min: f64,
    /// How the backbone's BatchNorms normalise, in training and in the exported weights
    /// (files without it: running statistics, runs 1-14).
    #[serde(default)]
    pub backbone_norm: NormMode,
    /// FIERY's top-k cross entropy in L_M (labels only, not L_DM): the fraction of each map's
    /// and class's cells, the hardest, that the loss averages (files without it: 1, all
    /// cells, eq. 3). See [`loss::map_ce_fiery`].
    #[serde(default = "unit")]
    pub map_top_k: f32,
    /// FIERY's future discount in L_M: map t weighs `future_discount^t` (files without it:
    /// 1, every map alike).
    #[serde(default = "unit")]
    pub future_discount: f32,
    /// Whether L_P and L_DP reach the maps (the paper: the planning loss trains the network
    /// end to end). `false`: they read the maps as constants and train the planner's cost
    /// weights only, so the maps learn from L_M (and L_DM) alone (files without it: true).
    #[serde(default = "yes")]
    pub plan_loss_through_maps: bool,
}

/// [`ivmp::model::weights::BackboneNorm`] as the training config spells it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormMode {
    /// Batch statistics of the chunk in training, running statistics at inference.
    #[default]
    Running,
    /// Each frame's statistics (six images) in training and at inference.
    Frame,
}

impl NormMode {
    /// The runtime's name for this mode.
    pub fn runtime(self) -> ivmp::model::weights::BackboneNorm {
        match self {
            NormMode::Running => ivmp::model::weights::BackboneNorm::Running,
            NormMode::Frame => ivmp::model::weights::BackboneNorm::Frame,
        }
    }
}

/// Learning-rate schedule over a run's `steps`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `lr` at every step (runs 1-12).
    #[default]
    Constant,
    /// Half a cosine from `lr` at step 0 to `lr_min` after the last step (SGDR without
    /// restarts): the late, small steps settle the weights that a constant rate keeps
    /// shaking (validation IoU of the constant-rate runs swings by +-0.02 from one
    /// validation to the next).
    Cosine,
}

impl TrainConfig {
    /// The learning rate of the update made at 0-based `step` (a pure function of the step,
    /// so a resumed run continues the same schedule).
    pub fn lr_at(&self, step: usize) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let t = (step as f64 / self.steps.max(1) as f64).min(1.0);
                self.lr_min
                    + 0.5 * (self.lr - self.lr_min) * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

fn one() -> usize {
    1
}

fn yes() -> bool {
    true
}

fn unit() -> f32 {
    1.0
}

fn unit_weights() -> [f32; 4] {
    [1.0; 4]
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            lambdas: Lambdas::default(),
            lr: 1e-3,
            weight_decay: 1e-4,
            steps: 1800,
            seed: 1,
            plan_samples: 256,
            route_speed: 10.0,
            val_every: 300,
            val_samples: 16,
            checkpoint_minutes: 5.0,
            class_pos_weight: [1.0; 4],
            patience: 0,
            precise_bn_windows: 0,
            chunk: 1,
            workers: 1,
            lr_schedule: LrSchedule::Constant,
            lr_min: 0.0,
            backbone_norm: NormMode::Frame,
            map_top_k: 1.0,
            future_discount: 1.0,
            plan_loss_through_maps: true,
        }
    }
}

/// Everything fixed during a run.
pub struct Setup {
    pub arch: Arch,
    pub variant: Variant,
    pub cfg: ModelConfig,
    pub tc: TrainConfig,
    pub lift: Arc<LiftIndex>,
    /// The same index on the inference device.
    pub ilift: Arc<LiftIndex>,
    pub sampler: SamplerConfig,
    pub cost: CostConfig,
    /// The autodiff device (training) and its inner device (inference: teacher, validation).
    pub dev: Device,
    pub idev: Device,
    /// The rig's per-camera back-projection (`ivmp::geometry::rig_matrices`): the semantic
    /// loss's targets.
    pub rig_mats: Vec<f32>,
}

impl Setup {
    pub fn new(cfg: &ModelConfig, variant: Variant, rig: &Rig, tc: TrainConfig) -> Result<Setup> {
        let idev = Device::flex();
        let dev = Device::flex().autodiff();
        let frames = PAST_FRAMES + tc.chunk.max(1) - 1;
        let lift = Arc::new(LiftIndex::with_frames(rig, cfg, frames, &dev)?);
        let ilift = Arc::new(LiftIndex::with_frames(rig, cfg, frames, &idev)?);
        let sampler = SamplerConfig {
            n: tc.plan_samples,
            ..SamplerConfig::default()
        };
        sampler.validate().context("plan_samples")?;
        if !(tc.map_top_k > 0.0 && tc.map_top_k <= 1.0) {
            bail!(
                "map_top_k {}: expected a fraction of the cells in (0, 1]",
                tc.map_top_k
            );
        }
        if !(tc.future_discount > 0.0 && tc.future_discount <= 1.0) {
            bail!(
                "future_discount {}: expected a weight ratio in (0, 1]",
                tc.future_discount
            );
        }
        let cost = CostConfig {
            grid: cfg.output,
            ..CostConfig::default()
        };
        Ok(Setup {
            arch: Arch::new(cfg),
            variant,
            cfg: cfg.clone(),
            tc,
            lift,
            ilift,
            sampler,
            cost,
            dev,
            idev,
            rig_mats: ivmp::geometry::rig_matrices(rig),
        })
    }

    fn ego(win: &Window) -> State {
        State::from_slice(&win.ego)
    }

    /// The sampled trajectories + human for one window on `dev`.
    pub fn plan_set(&self, win: &Window, dev: &Device) -> Result<PlanSet> {
        let route = loss::route_of(&win.route, self.tc.route_speed);
        PlanSet::new(
            &Self::ego(win),
            &route,
            &win.future,
            &self.sampler,
            &self.cost,
            dev,
        )
    }
}

/// A frozen teacher on the inference device.
pub struct Teacher {
    pub net: IvmpNet,
    pub arch: Arch,
    /// Its outputs per window on disk (`--teacher-cache`); `None`: computed every time.
    pub cache: Option<TeacherCache>,
}

impl Teacher {
    /// What a student reads of chunk (sequence `s`, samples `j .. j + n`): `load` without
    /// the flow (the teacher's input only) when every window of it is cached.
    pub fn chunk_load(t: Option<&Teacher>, load: Load, s: usize, j: usize, n: usize) -> Load {
        let cached = t
            .and_then(|t| t.cache.as_ref())
            .is_some_and(|c| (j..j + n).all(|jj| c.has((s, jj))));
        Load {
            flow: load.flow && !cached,
            ..load
        }
    }

    /// The teacher's outputs of `ch`'s windows (inference device): from its cache where it
    /// has one and every window is there, else its forward (written to the cache).
    pub fn outputs(&self, s: &Setup, ch: &Chunk) -> Result<Vec<model::Output>> {
        let fresh = || -> Result<Vec<model::Output>> {
            let tin = ch.input(&s.cfg, &s.idev)?;
            let tplan = s.ilift.plan_chunk(&ch.poses, ch.len(), &s.idev);
            Ok(self.net.forward_chunk(&self.arch, &tin, &tplan)?.wins)
        };
        match &self.cache {
            None => fresh(),
            Some(c) => {
                let origins: Vec<_> = ch.wins.iter().map(|w| w.origin).collect();
                tcache::outputs(c, &origins, &s.idev, fresh)
            }
        }
    }
}

/// Per-term loss values of one step.
pub type Parts = BTreeMap<&'static str, f32>;

fn scalar(t: &Tensor<1>) -> f32 {
    t.to_data().convert::<f32>().as_slice::<f32>().expect("f32")[0]
}

/// Moves a constant to `dev` (through the host: teacher outputs carry no graph).
fn to_dev<const D: usize>(t: Tensor<D>, dev: &Device) -> Tensor<D> {
    Tensor::from_data(t.into_data(), dev)
}

/// The variant's loss on one window (autodiff device).
pub fn loss(
    s: &Setup,
    net: &IvmpNet,
    teacher: Option<&Teacher>,
    win: &Window,
) -> Result<(Tensor<1>, Parts)> {
    loss_chunk(s, net, teacher, &Chunk::of(win))
}

/// The variant's loss on a chunk of K windows that share their frames (autodiff device):
/// L_M, L_DM, L_DF and depth over the whole chunk, L_P, L_DP and L_IL per window, averaged.
pub fn loss_chunk(
    s: &Setup,
    net: &IvmpNet,
    teacher: Option<&Teacher>,
    ch: &Chunk,
) -> Result<(Tensor<1>, Parts)> {
    let dev = &s.dev;
    let l = &s.tc.lambdas;
    let k = ch.len();
    let kf = k as f32;
    let (input, plan) = util::phase("inputs and lift plan", || {
        Ok::<_, anyhow::Error>((ch.input(&s.cfg, dev)?, s.lift.plan_chunk(&ch.poses, k, dev)))
    })?;
    let out: ChunkOutput = net.forward_chunk(&s.arch, &input, &plan)?;
    let mut parts = Parts::new();
    let mean = |v: Vec<Tensor<1>>| -> Tensor<1> {
        v.into_iter()
            .reduce(|a, b| a + b)
            .expect("a window")
            .div_scalar(kf)
    };
    let lm = util::phase("losses: maps", || {
        mean(
            ch.wins
                .iter()
                .zip(&out.wins)
                .map(|(w, o)| {
                    loss::map_ce_fiery(
                        o.logits.clone(),
                        w.label_tensor(dev),
                        s.tc.class_pos_weight,
                        s.tc.map_top_k,
                        s.tc.future_discount,
                    )
                })
                .collect(),
        )
    });
    parts.insert("L_M", scalar(&lm));
    let mut total = lm.mul_scalar(l.m);
    if l.depth > 0.0 {
        let (onehot, n) = ch
            .depth_target(&s.cfg, dev)
            .context("depth supervision is on (lambdas.depth > 0) but the window has no depth")?;
        let ld = util::phase("losses: depth", || {
            loss::depth_ce(out.depth.clone(), onehot, n)
        });
        parts.insert("L_depth", scalar(&ld));
        total = total + ld.mul_scalar(l.depth);
    }
    if l.sem > 0.0 {
        let (target, mask, n) = ch.sem_target(&s.cfg, &s.rig_mats, dev).context(
            "the semantic loss is on (lambdas.sem > 0) but the window has no depth to place its pixels",
        )?;
        let ls = util::phase("losses: semantic", || {
            // Each window's t0 images: frames K-1+i of the chunk's F = K + 4.
            let logits = Tensor::cat(
                (0..k)
                    .map(|i| {
                        out.ctx
                            .clone()
                            .narrow(0, (PAST_FRAMES - 1 + i) * CAMERAS, CAMERAS)
                            .narrow(1, 0, CLASSES)
                    })
                    .collect(),
                0,
            );
            loss::sem_bce(logits, target, mask, n, s.tc.class_pos_weight)
        });
        parts.insert("L_sem", scalar(&ls));
        total = total + ls.mul_scalar(l.sem);
    }
    if s.variant == Variant::Il {
        let il = mean(
            ch.wins
                .iter()
                .zip(&out.wins)
                .map(|(w, o)| {
                    Ok(loss::il_l1(
                        o.il.clone().context("IL head output")?,
                        &w.future,
                        dev,
                    ))
                })
                .collect::<Result<Vec<_>>>()?,
        );
        parts.insert("L_IL", scalar(&il));
        total = total + il.mul_scalar(l.il);
        parts.insert("total", scalar(&total));
        return Ok((total, parts));
    }
    let tout = match s.variant {
        Variant::Student => {
            let t = teacher.context("the student needs --teacher weights")?;
            let tout = util::phase("teacher forward", || t.outputs(s, ch))?;
            Some((t, tout))
        }
        _ => None,
    };
    let (mut lp, mut ldp, mut ldm, mut ldf) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, (win, o)) in ch.wins.iter().zip(&out.wins).enumerate() {
        let ps = util::phase("losses: plan samples", || s.plan_set(win, dev))?;
        let costs = util::phase("losses: plan costs", || {
            let logits = if s.tc.plan_loss_through_maps {
                o.logits.clone()
            } else {
                o.logits.clone().detach()
            };
            ps.costs(model::maps(logits), &net.planner)
        });
        lp.push(util::phase("losses: plan margin", || {
            ps.max_margin(costs.clone(), ps.human_row())
        }));
        if let Some((t, tout)) = &tout {
            let to = &tout[i];
            let tprobs = to_dev(loss::class_probs(to.logits.clone()), dev);
            // Unweighted: the teacher's probabilities already carry the class weighting it was
            // trained with; weighting its soft targets again inflates the student's rare classes.
            ldm.push(loss::map_ce(o.logits.clone(), tprobs, [1.0; 4]));
            ldf.push(loss::feature_l1(o.fb.clone(), to_dev(to.fb.clone(), dev)));
            // L_DP: only when the teacher's plan is closer to the human's than the student's.
            let tmaps = to_dev(model::maps(to.logits.clone()), dev);
            let tw = to_dev(t.net.planner.vector(), dev);
            let tcost = host(
                &ps.features(tmaps, &t.net.planner.calibration)
                    .matmul(tw.reshape([loss::FEATURES, 1]))
                    .reshape([ps.trajs.len()]),
            );
            let scost = host(&costs);
            let human = ps.trajs[ps.human_row()];
            ldp.push(match (ps.argmin(&scost), ps.argmin(&tcost)) {
                (Some(si), Some(ti)) if loss::dp_applies(&human, &ps.trajs[si], &ps.trajs[ti]) => {
                    ps.max_margin(costs, ti)
                }
                _ => Tensor::<1>::zeros([1], dev),
            });
        }
    }
    let lp = mean(lp);
    parts.insert("L_P", scalar(&lp));
    total = total + lp.mul_scalar(l.p);
    if tout.is_some() {
        let (ldm, ldp, ldf) = (mean(ldm), mean(ldp), mean(ldf));
        parts.insert("L_DM", scalar(&ldm));
        parts.insert("L_DP", scalar(&ldp));
        parts.insert("L_DF", scalar(&ldf));
        let ld = ldm.mul_scalar(l.dm) + ldp.mul_scalar(l.dp) + ldf.mul_scalar(l.df);
        total = total + ld.mul_scalar(l.d);
    }
    parts.insert("total", scalar(&total));
    Ok((total, parts))
}

/// The optimiser (AdamW, decoupled weight decay; host state, see `optim`).
pub fn optimizer(tc: &TrainConfig) -> AdamW {
    AdamW::new(tc.weight_decay)
}

/// One step on one window: forward, backward, AdamW update. Returns the updated net and
/// the loss parts.
pub fn step(
    s: &Setup,
    net: IvmpNet,
    optim: &mut AdamW,
    teacher: Option<&Teacher>,
    win: &Window,
) -> Result<(IvmpNet, Parts)> {
    step_chunks(s, net, optim, teacher, &[Chunk::of(win)], s.tc.lr, None)?
        .context("a step without a peer always completes")
}

/// One step on several chunks: each chunk's forward and backward on its own thread (burn's
/// CPU kernels use about one core each), the gradients averaged in chunk order, one AdamW
/// update at learning rate `lr` ([`TrainConfig::lr_at`] of the step). The loss parts are
/// averaged over the chunks. With a `peer` these chunks are this process's share of a step
/// whose other share the peer process computes ([`Peer`]): gradients and loss parts are
/// exchanged and both sides make the same update. `Ok(None)`: the peer (the leader) closed
/// the connection, the run is over; without a peer the result is always `Some`.
pub fn step_chunks(
    s: &Setup,
    net: IvmpNet,
    optim: &mut AdamW,
    teacher: Option<&Teacher>,
    chunks: &[Chunk],
    lr: f64,
    mut peer: Option<&mut Peer>,
) -> Result<Option<(IvmpNet, Parts)>> {
    let run = |ch: &Chunk| -> Result<(GradientsParams, Parts)> {
        let (total, parts) =
            util::phase("forward and losses", || loss_chunk(s, &net, teacher, ch))?;
        let grads = util::phase("backward", || {
            GradientsParams::from_grads(total.backward(), &net)
        });
        Ok((grads, parts))
    };
    let results: Vec<Result<(GradientsParams, Parts)>> = if chunks.len() == 1 {
        vec![run(&chunks[0])]
    } else {
        std::thread::scope(|sc| {
            let hs: Vec<_> = chunks.iter().map(|c| sc.spawn(move || run(c))).collect();
            hs.into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("a training thread panicked")))
                })
                .collect()
        })
    };
    let mut grads = Vec::with_capacity(results.len());
    let mut parts = Parts::new();
    let n = (results.len() * if peer.is_some() { 2 } else { 1 }) as f32;
    for r in results {
        let (g, p) = r?;
        grads.push(g);
        for (k, v) in p {
            *parts.entry(k).or_insert(0.0) += v / n;
        }
    }
    let Some(net) = util::phase("AdamW (and the peer exchange)", || {
        optim.step_shared(lr as f32, net, &grads, peer.as_deref_mut())
    })?
    else {
        return Ok(None);
    };
    if let Some(peer) = peer {
        // Both sides log the same loss parts: the leader-first sum of the two shares.
        let mine: Vec<f32> = parts.values().copied().collect();
        let theirs = peer
            .exchange(Some(&mine))?
            .context("the peer closed the connection in the middle of a step")?;
        let sum = peer
            .combine(Some(mine), theirs)?
            .context("the peer sent no loss parts")?;
        if sum.len() != parts.len() {
            bail!(
                "the peer logged {} loss parts, this side {}",
                sum.len(),
                parts.len()
            );
        }
        parts.values_mut().zip(sum).for_each(|(p, v)| *p = v);
    }
    Ok(Some((net, parts)))
}

/// Precise BatchNorm statistics: replaces every BN's running mean and variance by the
/// cumulative average, over `chunks`, of the batch statistics each has in training mode
/// (the momentum of window k is 1 / (k + 1), as fvcore's `update_bn_stats`), so that
/// inference normalises as training did instead of by an exponential average that lags the
/// weights. Returns an independent net; `net` is left as it is. No gradient is taken.
pub fn precise_bn(
    s: &Setup,
    net: &IvmpNet,
    like: &ivmp::model::weights::Weights,
    chunks: &[Chunk],
) -> Result<IvmpNet> {
    // Untracked parameters: the forward then builds no autodiff graph (a graph that no
    // backward consumes is never freed), while BN still takes its training path.
    let mut fresh = IvmpNet::from_weights(&net.to_weights(like)?, &s.dev)?.no_grad();
    let saved: Vec<f64> = fresh.batch_norms_mut().iter().map(|b| b.momentum).collect();
    for (k, ch) in chunks.iter().enumerate() {
        for bn in fresh.batch_norms_mut() {
            bn.momentum = 1.0 / (k as f64 + 1.0);
        }
        let input = ch.input(&s.cfg, &s.dev)?;
        let plan = s.lift.plan_chunk(&ch.poses, ch.len(), &s.dev);
        // Forward only: the BN layers update their running statistics as a side effect.
        let _ = fresh.forward_chunk(&s.arch, &input, &plan)?;
    }
    for (bn, m) in fresh.batch_norms_mut().into_iter().zip(saved) {
        bn.momentum = m;
    }
    IvmpNet::from_weights(&fresh.to_weights(like)?, &s.dev)
}

/// Validation metrics over some windows: IoU per class (p > 0.5, all eleven maps) and the
/// mean position error (m) of the chosen (or, IL, regressed) trajectory.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ValReport {
    /// IoU per class over all 11 maps.
    pub iou: [f32; CLASSES],
    /// IoU per class of the present map (t0), what `ivmp eval`'s `iou_t0` and the issue's
    /// targets measure; the trainer keeps the weights whose t0 mean is best.
    pub iou_t0: [f32; CLASSES],
    pub l2: f32,
    pub windows: usize,
    /// Share of the feature pixels with a depth target whose most likely bin is the target
    /// (NaN when the windows carry no depth).
    pub depth_acc: f32,
    /// The learned cost weights w (vehicle, pedestrian, non-drivable, route, lane, lon, lat,
    /// jerk, curvature).
    pub w: Vec<f32>,
}

pub fn validate(s: &Setup, net: &IvmpNet, wins: &[Window]) -> Result<ValReport> {
    // An inference snapshot: no autodiff, BN on running statistics.
    let net = net.valid();
    let dev = &s.idev;
    let (mut inter, mut union) = ([0f64; CLASSES], [0f64; CLASSES]);
    let (mut inter0, mut union0) = ([0f64; CLASSES], [0f64; CLASSES]);
    let mut l2 = 0f64;
    let (mut d_hit, mut d_n) = (0usize, 0usize);
    for win in wins {
        let input = win.input(&s.cfg, dev)?;
        let plan = s.ilift.plan(&win.poses, dev);
        let out = net.forward(&s.arch, &input, &plan)?;
        if let (Some((onehot, n)), Some(depth)) = (win.depth_target(&s.cfg, dev), &out.depth) {
            let hit = (depth
                .clone()
                .argmax(1)
                .equal(onehot.clone().argmax(1))
                .float()
                * onehot.sum_dim(1))
            .sum();
            d_hit += hit.into_scalar::<f32>() as usize;
            d_n += n;
        }
        let p = loss::class_probs(out.logits.clone());
        let pv = p.to_data().convert::<f32>();
        let pv = pv.as_slice::<f32>().expect("f32");
        let lab = &win.labels;
        let cells = lab.rows * lab.cols;
        for t in 0..FUTURE_MAPS {
            for c in 0..CLASSES {
                for i in 0..cells {
                    let pred = pv[(t * CLASSES + c) * cells + i] > 0.5;
                    let gt = lab.get(t, c, i / lab.cols, i % lab.cols);
                    inter[c] += (pred && gt) as u8 as f64;
                    union[c] += (pred || gt) as u8 as f64;
                    if t == 0 {
                        inter0[c] += (pred && gt) as u8 as f64;
                        union0[c] += (pred || gt) as u8 as f64;
                    }
                }
            }
        }
        let human =
            Trajectory::from_slice(&win.future.iter().flatten().copied().collect::<Vec<_>>());
        let chosen = if let Some(il) = out.il {
            Some(Trajectory::from_slice(&host(&il.reshape([60]))))
        } else {
            let ps = s.plan_set(win, dev)?;
            let costs = host(&ps.costs(model::maps(out.logits), &net.planner));
            ps.argmin(&costs).map(|i| ps.trajs[i])
        };
        if let Some(c) = chosen {
            l2 += (loss::traj_l2(&human, &c) / 10.0) as f64;
        }
    }
    let n = wins.len().max(1) as f64;
    let ratio = |i: &[f64; CLASSES], u: &[f64; CLASSES]| -> [f32; CLASSES] {
        std::array::from_fn(|c| {
            if u[c] > 0.0 {
                (i[c] / u[c]) as f32
            } else {
                f32::NAN
            }
        })
    };
    Ok(ValReport {
        iou: ratio(&inter, &union),
        iou_t0: ratio(&inter0, &union0),
        l2: (l2 / n) as f32,
        windows: wins.len(),
        depth_acc: if d_n > 0 {
            d_hit as f32 / d_n as f32
        } else {
            f32::NAN
        },
        w: host(&net.planner.vector()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_runs_from_lr_to_lr_min_and_old_configs_stay_constant() {
        let mut tc = TrainConfig {
            lr: 1e-3,
            lr_min: 1e-5,
            steps: 100,
            ..TrainConfig::default()
        };
        assert_eq!(tc.lr_at(0), 1e-3);
        assert_eq!(tc.lr_at(99), 1e-3, "constant is the default");
        tc.lr_schedule = LrSchedule::Cosine;
        assert!((tc.lr_at(0) - 1e-3).abs() < 1e-15);
        assert!((tc.lr_at(50) - (1e-3 + 1e-5) / 2.0).abs() < 1e-12);
        assert!((tc.lr_at(100) - 1e-5).abs() < 1e-15);
        assert!((0..100).all(|i| tc.lr_at(i + 1) < tc.lr_at(i)));
        // A config file written before the schedule existed reads as constant.
        let mut v = serde_json::to_value(TrainConfig::default()).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("lr_schedule");
        o.remove("lr_min");
        let old: TrainConfig = serde_json::from_value(v).unwrap();
        assert_eq!(old.lr_schedule, LrSchedule::Constant);
        let t: TrainConfig = serde_json::from_str(&serde_json::to_string(&tc).unwrap()).unwrap();
        assert_eq!(t.lr_schedule, LrSchedule::Cosine);
        assert_eq!(t.lr_at(37), tc.lr_at(37));
    }
}
