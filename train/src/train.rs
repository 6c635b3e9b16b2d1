//! One training step and validation: a window (5 frames x 6 cameras) -> forward -> the
//! variant's loss (teacher: l_M L_M + l_P L_P; student: + l_D (l_DM L_DM + l_DP L_DP +
//! l_DF L_DF); S-ND: no L_D; IL: l_M L_M + l_IL L1) -> AdamW step; plus validation IoU per
//! class and trajectory L2.

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::{Context, Result};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use ivmp::geometry::rig::Rig;
use ivmp::model::arch::{Arch, Variant};
use ivmp::model::config::{CLASSES, FUTURE_MAPS, ModelConfig};
use ivmp::plan::cost::CostConfig;
use ivmp::plan::sampler::SamplerConfig;
use ivmp::plan::{State, Trajectory};
use serde::{Deserialize, Serialize};

use crate::data::Window;
use crate::lift::LiftIndex;
use crate::loss::{self, Lambdas, PlanSet};
use crate::model::{self, IvmpNet, Output};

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
}

impl Setup {
    pub fn new(cfg: &ModelConfig, variant: Variant, rig: &Rig, tc: TrainConfig) -> Result<Setup> {
        let idev = Device::flex();
        let dev = Device::flex().autodiff();
        let lift = Arc::new(LiftIndex::new(rig, cfg, &dev)?);
        let ilift = Arc::new(LiftIndex::new(rig, cfg, &idev)?);
        let sampler = SamplerConfig {
            n: tc.plan_samples,
            ..SamplerConfig::default()
        };
        sampler.validate().context("plan_samples")?;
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
}

/// Per-term loss values of one step.
pub type Parts = BTreeMap<&'static str, f32>;

fn scalar(t: &Tensor<1>) -> f32 {
    t.to_data().convert::<f32>().as_slice::<f32>().expect("f32")[0]
}

fn host(t: &Tensor<1>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .expect("f32")
        .to_vec()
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
    let dev = &s.dev;
    let l = &s.tc.lambdas;
    let input = win.input(&s.cfg, dev)?;
    let plan = s.lift.plan(&win.poses, dev);
    let out: Output = net.forward(&s.arch, &input, &plan)?;
    let mut parts = Parts::new();
    let labels = win.label_tensor(dev);
    let lm = loss::map_ce(out.logits.clone(), labels, s.tc.class_pos_weight);
    parts.insert("L_M", scalar(&lm));
    let mut total = lm.mul_scalar(l.m);
    if s.variant == Variant::Il {
        let il = loss::il_l1(out.il.clone().context("IL head output")?, &win.future, dev);
        parts.insert("L_IL", scalar(&il));
        total = total + il.mul_scalar(l.il);
        parts.insert("total", scalar(&total));
        return Ok((total, parts));
    }
    let ps = s.plan_set(win, dev)?;
    let maps = model::maps(out.logits.clone());
    let costs = ps.costs(maps, &net.planner);
    let lp = ps.max_margin(costs.clone(), ps.human_row());
    parts.insert("L_P", scalar(&lp));
    total = total + lp.mul_scalar(l.p);
    if s.variant == Variant::Student {
        let t = teacher.context("the student needs --teacher weights")?;
        let tin = win.input(&s.cfg, &s.idev)?;
        let tplan = s.ilift.plan(&win.poses, &s.idev);
        let tout = t.net.forward(&t.arch, &tin, &tplan)?;
        let tprobs = to_dev(loss::class_probs(tout.logits.clone()), dev);
        // Unweighted: the teacher's probabilities already carry the class weighting it was
        // trained with; weighting its soft targets again inflates the student's rare classes.
        let ldm = loss::map_ce(out.logits.clone(), tprobs, [1.0; 4]);
        let ldf = loss::feature_l1(out.fb.clone(), to_dev(tout.fb, dev));
        // L_DP: only when the teacher's plan is closer to the human's than the student's.
        let tmaps = to_dev(model::maps(tout.logits), dev);
        let tw = to_dev(t.net.planner.vector(), dev);
        let tcost = host(
            &ps.features(tmaps)
                .matmul(tw.reshape([loss::FEATURES, 1]))
                .reshape([ps.trajs.len()]),
        );
        let scost = host(&costs);
        let human = ps.trajs[ps.human_row()];
        let ldp = match (ps.argmin(&scost), ps.argmin(&tcost)) {
            (Some(si), Some(ti)) if loss::dp_applies(&human, &ps.trajs[si], &ps.trajs[ti]) => {
                ps.max_margin(costs, ti)
            }
            _ => Tensor::<1>::zeros([1], dev),
        };
        parts.insert("L_DM", scalar(&ldm));
        parts.insert("L_DP", scalar(&ldp));
        parts.insert("L_DF", scalar(&ldf));
        let ld = ldm.mul_scalar(l.dm) + ldp.mul_scalar(l.dp) + ldf.mul_scalar(l.df);
        total = total + ld.mul_scalar(l.d);
    }
    parts.insert("total", scalar(&total));
    Ok((total, parts))
}

/// The optimiser (AdamW, decoupled weight decay).
pub fn optimizer(tc: &TrainConfig) -> ModuleOptimizer {
    AdamWConfig::new().with_weight_decay(tc.weight_decay).init()
}

/// One step: forward, backward, AdamW update. Returns the updated net and the loss parts.
pub fn step(
    s: &Setup,
    net: IvmpNet,
    optim: &mut ModuleOptimizer,
    teacher: Option<&Teacher>,
    win: &Window,
) -> Result<(IvmpNet, Parts)> {
    let (total, parts) = loss(s, &net, teacher, win)?;
    let grads = total.backward();
    let grads = GradientsParams::from_grads(grads, &net);
    let net = optim.step(s.tc.lr, net, grads);
    Ok((net, parts))
}

/// Validation metrics over some windows: IoU per class (p > 0.5, all eleven maps) and the
/// mean position error (m) of the chosen (or, IL, regressed) trajectory.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ValReport {
    pub iou: [f32; CLASSES],
    pub l2: f32,
    pub windows: usize,
    /// The learned cost weights w (vehicle, pedestrian, non-drivable, route, lane, lon, lat,
    /// jerk, curvature).
    pub w: Vec<f32>,
}

pub fn validate(s: &Setup, net: &IvmpNet, wins: &[Window]) -> Result<ValReport> {
    // An inference snapshot: no autodiff, BN on running statistics.
    let net = net.valid();
    let dev = &s.idev;
    let (mut inter, mut union) = ([0f64; CLASSES], [0f64; CLASSES]);
    let mut l2 = 0f64;
    for win in wins {
        let input = win.input(&s.cfg, dev)?;
        let plan = s.ilift.plan(&win.poses, dev);
        let out = net.forward(&s.arch, &input, &plan)?;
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
    Ok(ValReport {
        iou: std::array::from_fn(|c| {
            if union[c] > 0.0 {
                (inter[c] / union[c]) as f32
            } else {
                f32::NAN
            }
        }),
        l2: (l2 / n) as f32,
        windows: wins.len(),
        w: host(&net.planner.vector()),
    })
}
