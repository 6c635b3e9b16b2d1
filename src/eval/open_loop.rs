//! `ivmp eval`: open-loop evaluation of a network + planner on a data set split: BEV IoU per
//! class at t0 and per future step, L2 to the expert at 1..5 s (at-step and mean-up-to),
//! collision rate of the plan against ground-truth future occupancy (ego box rotated by heading;
//! steps where the expert itself collides excluded), off-drivable rate, per-frame latency.

use serde::Serialize;

use crate::data::Dataset;
use crate::data::flow_est::FlowInput;
use crate::error::Result;
use crate::eval::metrics::{self, IouAcc, SWEEP, SweepAcc};
use crate::gpu::Gpu;
use crate::model::arch::{PLAN_STEPS, STATE};
use crate::model::config::{CAMERAS, CLASS_NAMES, CLASSES, FUTURE_MAPS, PAST_FRAMES};
use crate::model::net::{FlowSource, FrameInput, Mode, NetOptions};
use crate::model::weights::Weights;
use crate::pipeline::Pipeline;
use crate::plan::PlannerConfig;
use crate::plan::route::Route;

/// Ego box used for collision / off-road checks (the world's ego: 4.6 x 1.9 m).
pub const EGO_LENGTH: f32 = 4.6;
pub const EGO_WIDTH: f32 = 1.9;

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct EvalReport {
    pub variant: String,
    pub weights: String,
    pub samples: usize,
    /// Per class (drivable, lane_divider, vehicle, pedestrian) and mean, at t0.
    pub iou_t0: Vec<(String, f64)>,
    /// `[step][class]` IoU, steps t0 .. t0 + 5 s.
    pub iou_per_step: Vec<Vec<f64>>,
    pub iou_all_steps: Vec<(String, f64)>,
    /// L2 (m) at 1..5 s, "at the step" convention.
    pub l2_at: [f64; 5],
    /// L2 (m) at 1..5 s, "mean up to the step" convention.
    pub l2_upto: [f64; 5],
    /// Share of (sample, step) pairs where the plan's box overlaps a GT vehicle/pedestrian.
    pub collision_rate: f64,
    pub off_drivable_rate: f64,
    pub fallback_rate: f64,
    /// Fallbacks by reason (the `FallbackReason` variant's name).
    #[serde(default)]
    pub fallback_reasons: std::collections::BTreeMap<String, usize>,
    pub median_ms_streaming: f64,
    /// The teacher's flow input ("estimator": the engine's, "exact": the world's); absent for
    /// variants without flow.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow: Option<FlowInput>,
    /// Per test sequence, what the pooled metrics are sums of (for bootstrap intervals over
    /// sequences).
    #[serde(default)]
    pub per_sequence: Vec<SeqStats>,
    /// IoU at t0 per class (and mean) at the probability thresholds `metrics::SWEEP`: where
    /// each class's best threshold lies (the reported IoU is at 0.5).
    #[serde(default)]
    pub iou_t0_by_threshold: Vec<ThresholdRow>,
}

/// One threshold of [`EvalReport::iou_t0_by_threshold`].
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ThresholdRow {
    /// `p_class >= threshold` counts as predicted.
    pub threshold: f64,
    /// Per class and mean, at t0.
    pub iou: Vec<(String, f64)>,
}

impl EvalReport {
    /// The variant's name, marked when a teacher was given the exact flow (an upper bound).
    pub fn label(&self) -> String {
        match self.flow {
            Some(FlowInput::Exact) => format!("{} (exact flow)", self.variant),
            _ => self.variant.clone(),
        }
    }
}

/// One sequence's share of an evaluation: IoU counts per class over all eleven steps, and
/// the sum over its samples of the L2 "mean up to the step" averaged over 1..5 s.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct SeqStats {
    pub name: String,
    pub samples: usize,
    pub inter: [u64; CLASSES],
    pub union: [u64; CLASSES],
    pub l2_sum: f64,
}

fn mean(v: &[f64]) -> f64 {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        f64::NAN
    } else {
        f.iter().sum::<f64>() / f.len() as f64
    }
}

pub fn evaluate(
    gpu: &Gpu,
    w: &Weights,
    ds: &Dataset,
    max_samples: usize,
    name: &str,
    flow_input: FlowInput,
) -> Result<EvalReport> {
    let cfg = w.config.clone();
    let (iw, ih) = (ds.meta.image_width as usize, ds.meta.image_height as usize);
    let mut pc = PlannerConfig::default();
    pc.cost.grid = cfg.output;
    // Streaming, as a vehicle runs it: the samples of one sequence are consecutive frames, so
    // each frame goes through the backbone once and every sample t0 is scored when its frame
    // arrives (streaming equals full recompute; tests/model.rs).
    // The teacher's flow: the engine's own WGSL estimator inside the graph (what a vehicle
    // runs), or the world's exact flow from the files (an upper bound).
    let host_flow = w.variant.has_flow() && flow_input == FlowInput::Exact;
    let source = if host_flow {
        FlowSource::Host
    } else {
        FlowSource::deployed(w.variant)
    };
    let opts = NetOptions::new(Mode::Streaming, iw, ih).flow(source);
    let mut pipe = Pipeline::build(gpu, w, &ds.rig, &opts, &pc)?;
    let grid = cfg.output;
    let cells = grid.rows * grid.cols;
    let mut iou = IouAcc::new();
    let mut sweep = SweepAcc::default();
    let (mut l2a, mut l2u) = ([0f64; 5], [0f64; 5]);
    let (mut n, mut coll, mut coll_n, mut off, mut fallbacks) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    let mut times = Vec::new();
    let mut reasons = std::collections::BTreeMap::new();
    let mut per_sequence: Vec<SeqStats> = Vec::new();
    'outer: for si in 0..ds.num_sequences() {
        let seq = ds.sequence(si)?;
        let Some(&first) = seq.meta.samples.first() else {
            continue;
        };
        per_sequence.push(SeqStats {
            name: seq.meta.name.clone(),
            ..SeqStats::default()
        });
        pipe.reset();
        let mut next = 0usize;
        for f in first + 1 - PAST_FRAMES..=*seq.meta.samples.last().unwrap_or(&first) {
            if n >= max_samples {
                break 'outer;
            }
            let images = (0..CAMERAS)
                .map(|c| seq.image(f, c))
                .collect::<Result<Vec<_>>>()?;
            let flow: Option<Vec<f32>> = if host_flow {
                let mut v = Vec::with_capacity(CAMERAS * iw * ih * 2);
                for c in 0..CAMERAS {
                    let (fl, ok) = seq.flow(f, c)?;
                    for (p, o) in fl.iter().zip(&ok) {
                        v.extend_from_slice(if *o { p } else { &[0.0, 0.0] });
                    }
                }
                Some(v)
            } else {
                None
            };
            let input = FrameInput {
                images: std::array::from_fn(|c| images[c].as_slice()),
                width: iw,
                height: ih,
                pose: seq.meta.frames[f].ego.pose(),
                flow: flow.as_deref(),
            };
            if seq.meta.samples.get(next) != Some(&f) {
                // Warm-up frame of the ring buffer (no sample ends here).
                let e = seq.meta.frames[f].ego;
                pipe.net
                    .run(&[input], [0.0, 0.0, 0.0, e.curvature, e.speed, e.accel])?;
                continue;
            }
            let s = seq.sample_meta(next)?;
            next += 1;
            let ego = s.ego.in_own_frame();
            let route = Route {
                centre: s.route.clone(),
                lane_width: 3.5,
                lanes_left: 0,
                lanes_right: 0,
                speed: 8.0,
            };
            let t = std::time::Instant::now();
            let plan = pipe.step(&[input], &ego, &route)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            if let Some(r) = &plan.fallback {
                fallbacks += 1;
                let name = format!("{r:?}");
                let name = name.split([' ', '{']).next().unwrap_or("").to_string();
                *reasons.entry(name).or_insert(0usize) += 1;
            }
            let mut one = IouAcc::new();
            let maps = pipe.net.maps()?;
            one.add(maps, &s.labels.bits, cells);
            sweep.add(maps, &s.labels.bits, cells);
            iou.merge(&one);
            let st = per_sequence.last_mut().expect("this sequence's stats");
            for c in 0..CLASSES {
                st.inter[c] += one.inter.iter().map(|v| v[c]).sum::<u64>();
                st.union[c] += one.union.iter().map(|v| v[c]).sum::<u64>();
            }
            // IL: its own regressed trajectory is what it drives.
            let traj: Vec<[f32; 3]> = match pipe.net.il_trajectory()? {
                Some(t) => (0..PLAN_STEPS)
                    .map(|k| [t[k * STATE], t[k * STATE + 1], t[k * STATE + 2]])
                    .collect(),
                None => plan
                    .chosen
                    .trajectory
                    .states
                    .iter()
                    .map(|s| [s.x, s.y, s.heading])
                    .collect(),
            };
            let xy: Vec<[f32; 2]> = traj.iter().map(|s| [s[0], s[1]]).collect();
            let exp: Vec<[f32; 2]> = s.future.iter().map(|f| [f[0], f[1]]).collect();
            let (a, u) = metrics::l2_at_seconds(&metrics::l2_per_step(&xy, &exp));
            for i in 0..5 {
                l2a[i] += a[i] as f64;
                l2u[i] += u[i] as f64;
            }
            let st = per_sequence.last_mut().expect("this sequence's stats");
            st.samples += 1;
            st.l2_sum += u.iter().map(|&v| v as f64).sum::<f64>() / 5.0;
            let expert3: Vec<[f32; 3]> = s.future.iter().map(|f| [f[0], f[1], f[2]]).collect();
            for class in [2usize, 3] {
                let ph = metrics::hits(&grid, &s.labels.bits, &traj, class, EGO_LENGTH, EGO_WIDTH);
                let eh = metrics::hits(
                    &grid,
                    &s.labels.bits,
                    &expert3,
                    class,
                    EGO_LENGTH,
                    EGO_WIDTH,
                );
                for (p, e) in ph.iter().zip(&eh) {
                    if !e {
                        coll_n += 1;
                        coll += *p as usize;
                    }
                }
            }
            off += metrics::off_drivable(&grid, &s.labels.bits, &traj, EGO_LENGTH, EGO_WIDTH)
                .iter()
                .filter(|&&b| b)
                .count();
            n += 1;
        }
    }
    let nf = n.max(1) as f64;
    let mut iou_t0: Vec<(String, f64)> = (0..CLASSES)
        .map(|c| (CLASS_NAMES[c].to_string(), iou.iou(0, c)))
        .collect();
    let m0 = mean(&iou_t0.iter().map(|x| x.1).collect::<Vec<_>>());
    iou_t0.push(("mean".into(), m0));
    let mut iou_all: Vec<(String, f64)> = (0..CLASSES)
        .map(|c| (CLASS_NAMES[c].to_string(), iou.iou_all(c)))
        .collect();
    let ma = mean(&iou_all.iter().map(|x| x.1).collect::<Vec<_>>());
    iou_all.push(("mean".into(), ma));
    Ok(EvalReport {
        variant: w.variant.name().into(),
        weights: name.into(),
        samples: n,
        iou_t0,
        iou_per_step: (0..FUTURE_MAPS)
            .map(|t| (0..CLASSES).map(|c| iou.iou(t, c)).collect())
            .collect(),
        iou_all_steps: iou_all,
        l2_at: l2a.map(|v| v / nf),
        l2_upto: l2u.map(|v| v / nf),
        collision_rate: coll as f64 / coll_n.max(1) as f64,
        off_drivable_rate: off as f64 / (nf * PLAN_STEPS as f64),
        fallback_rate: fallbacks as f64 / nf,
        fallback_reasons: reasons,
        median_ms_streaming: crate::util::median(&times),
        flow: w.variant.has_flow().then_some(flow_input),
        per_sequence: per_sequence.into_iter().filter(|s| s.samples > 0).collect(),
        iou_t0_by_threshold: SWEEP
            .iter()
            .enumerate()
            .map(|(k, &threshold)| {
                let mut iou: Vec<(String, f64)> = (0..CLASSES)
                    .map(|c| (CLASS_NAMES[c].to_string(), sweep.iou(k, c)))
                    .collect();
                let m = mean(&iou.iter().map(|x| x.1).collect::<Vec<_>>());
                iou.push(("mean".into(), m));
                // The f32 threshold as its decimal (0.1, not 0.10000000149).
                let threshold = (f64::from(threshold) * 1e6).round() / 1e6;
                ThresholdRow { threshold, iou }
            })
            .collect(),
    })
}

/// The open-loop table; `prior` adds the image-free baseline's row to the IoU section.
pub fn table(
    rs: &[EvalReport],
    prior: Option<&crate::eval::prior::PriorReport>,
    adapter: &str,
) -> String {
    let mut s = format!("adapter: {adapter}\n\nIoU at t0 (all 11 steps in brackets)\n");
    s += &format!("{:<17} {:>7} ", "variant", "samples");
    for c in CLASS_NAMES.iter().chain(std::iter::once(&"mean")) {
        s += &format!("{:>16} ", c);
    }
    s += "\n";
    for r in rs {
        s += &format!("{:<17} {:>7} ", r.label(), r.samples);
        for (a, b) in r.iou_t0.iter().zip(&r.iou_all_steps) {
            s += &format!("{:>7.3} ({:>6.3}) ", a.1, b.1);
        }
        s += "\n";
    }
    if let Some(p) = prior {
        s += &p.table_row();
    }
    if rs.iter().any(|r| !r.iou_t0_by_threshold.is_empty()) {
        s += "\nIoU at t0 at each class's best threshold of 0.1 .. 0.9 (the threshold in brackets)\n";
        for r in rs.iter().filter(|r| !r.iou_t0_by_threshold.is_empty()) {
            s += &format!("{:<17} {:>7} ", r.label(), r.samples);
            for c in 0..CLASSES {
                let best = r
                    .iou_t0_by_threshold
                    .iter()
                    .filter_map(|row| row.iou.get(c).map(|x| (row.threshold, x.1)))
                    .filter(|x| !x.1.is_nan())
                    .max_by(|a, b| a.1.total_cmp(&b.1));
                // No threshold is best where every one reads 0.
                let cell = match best {
                    Some((t, v)) if v > 0.0 => format!("{v:.3} ({t:.1})"),
                    Some((_, v)) => format!("{v:.3} (-)"),
                    None => "-".to_string(),
                };
                s += &format!("{cell:>16} ");
            }
            s += "\n";
        }
    }
    s += "\nL2 to the expert (m): at the step | mean up to the step, 1..5 s\n";
    for r in rs {
        s += &format!(
            "{:<17} {} | {}   collisions {:.3}, off-drivable {:.3}, fallbacks {:.3}, {:.0} ms/frame (streaming)\n",
            r.label(),
            r.l2_at
                .iter()
                .map(|v| format!("{v:5.2}"))
                .collect::<Vec<_>>()
                .join(" "),
            r.l2_upto
                .iter()
                .map(|v| format!("{v:5.2}"))
                .collect::<Vec<_>>()
                .join(" "),
            r.collision_rate,
            r.off_drivable_rate,
            r.fallback_rate,
            r.median_ms_streaming
        );
    }
    if rs.iter().any(|r| !r.fallback_reasons.is_empty()) {
        s += "\nFallbacks by reason\n";
        for r in rs {
            s += &format!("{:<17} {:?}\n", r.label(), r.fallback_reasons);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table's best-threshold line names each class's best IoU and its threshold, and a
    /// dash where every threshold reads 0.
    #[test]
    fn the_table_names_each_classes_best_threshold() {
        let row = |threshold: f64, v: [f64; 4]| ThresholdRow {
            threshold,
            iou: CLASS_NAMES
                .iter()
                .zip(v)
                .map(|(c, x)| (c.to_string(), x))
                .collect(),
        };
        let r = EvalReport {
            variant: "ivmp-s".into(),
            weights: String::new(),
            samples: 8,
            iou_t0: vec![("mean".into(), 0.3)],
            iou_per_step: Vec::new(),
            iou_all_steps: vec![("mean".into(), 0.3)],
            l2_at: [1.0; 5],
            l2_upto: [1.0; 5],
            collision_rate: 0.0,
            off_drivable_rate: 0.0,
            fallback_rate: 0.0,
            fallback_reasons: Default::default(),
            median_ms_streaming: 1.0,
            flow: None,
            per_sequence: Vec::new(),
            iou_t0_by_threshold: vec![
                row(0.3, [0.8, 0.25, 0.4, 0.0]),
                row(0.5, [0.9, 0.2, 0.3, 0.0]),
            ],
        };
        let t = table(&[r], None, "test adapter");
        let line = t
            .lines()
            .skip_while(|l| !l.starts_with("IoU at t0 at each class's best"))
            .nth(1)
            .expect("a best-threshold line");
        for want in ["0.900 (0.5)", "0.250 (0.3)", "0.400 (0.3)", "0.000 (-)"] {
            assert!(line.contains(want), "{want} not in {line:?}");
        }
    }
}
