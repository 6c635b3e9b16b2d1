//! `ivmp report`: runs the open-loop evaluation and the closed-loop benchmark for the given
//! weights and writes a markdown report (tables shaped like the paper's Tables I and II) and a
//! plot of L2 against the horizon.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::eval::drive::{self, DriveReport, Driver, Policy};
use crate::eval::latency::{self, EngineReport};
use crate::eval::open_loop::{self, EvalReport};
use crate::gpu::Gpu;
use crate::model::config::ModelConfig;
use crate::model::weights::Weights;

pub struct ReportOptions<'a> {
    pub data: &'a Path,
    pub weights: Vec<&'a Path>,
    pub samples: usize,
    pub episodes: usize,
    pub seed: u64,
    /// Precomputed `ivmp eval --json` outputs: used instead of running the evaluation.
    pub eval_json: Vec<std::path::PathBuf>,
    /// Precomputed (merged) `ivmp drive --json` outputs: used instead of driving.
    pub drive_json: Vec<std::path::PathBuf>,
    /// A precomputed `ivmp bench engine --json` output: the deployed latency of the variants,
    /// interleaved in one run. Without it the report measures it when S and T weights are given.
    pub engine_json: Option<std::path::PathBuf>,
    /// Timed frames per variant when the report measures the latency itself.
    pub latency_frames: usize,
}

fn read_json<T: for<'de> serde::Deserialize<'de>>(p: &Path) -> Result<T> {
    let s = std::fs::read_to_string(p).map_err(|e| Error::Io {
        path: p.to_path_buf(),
        source: e,
    })?;
    serde_json::from_str(&s).map_err(|e| Error::File {
        path: p.to_path_buf(),
        reason: format!("not the expected JSON report: {e}"),
    })
}

#[derive(serde::Deserialize)]
struct EvalFile {
    adapter: String,
    reports: Vec<EvalReport>,
    #[serde(default)]
    prior: Option<crate::eval::prior::PriorReport>,
}

/// One of the paper's claims checked on the measured numbers.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Claim {
    pub claim: String,
    /// `None`: a variant it needs was not measured.
    pub holds: Option<bool>,
    pub detail: String,
}

fn by_variant<'a>(rs: &'a [EvalReport], v: &str) -> Option<&'a EvalReport> {
    // Rows of a teacher fed the exact flow are upper bounds, not the deployed variant.
    rs.iter()
        .find(|r| r.variant == v && r.flow != Some(crate::data::flow_est::FlowInput::Exact))
}

/// Test samples per deployed variant for the report's header: the smallest count over the rows
/// that are not exact-flow reference rows (those may be shorter; the table gives each count).
fn deployed_samples(rs: &[EvalReport]) -> usize {
    rs.iter()
        .filter(|r| r.flow != Some(crate::data::flow_est::FlowInput::Exact))
        .map(|r| r.samples)
        .min()
        .unwrap_or(0)
}

/// How the teacher's eval row got its flow, for the report's prose.
fn flow_phrase(t: Option<&EvalReport>) -> &'static str {
    match t.and_then(|r| r.flow) {
        Some(crate::data::flow_est::FlowInput::Exact) => {
            "fed the data set's exact optical flow, so its times exclude flow estimation"
        }
        Some(crate::data::flow_est::FlowInput::Estimator) => {
            "running the engine's WGSL flow estimator in its graph, as deployed"
        }
        None => "not evaluated",
    }
}

fn mean_iou(r: &EvalReport) -> f64 {
    r.iou_all_steps.last().map_or(f64::NAN, |x| x.1)
}

fn mean_l2(r: &EvalReport) -> f64 {
    r.l2_upto.iter().sum::<f64>() / r.l2_upto.len() as f64
}

/// The paper's ordering claims on this benchmark: T >= S > S-ND > IL on mean IoU (over classes
/// and steps) and on L2 (mean of the 1..5 s "mean up to the step" values, lower is better);
/// S faster than T (the deployed `Engine::step`, interleaved in one run, where `engine` is
/// given; else the eval medians); IVMP's closed-loop SR and RL above IL and constant velocity.
pub fn claims(
    evals: &[EvalReport],
    drives: &[DriveReport],
    engine: Option<&EngineReport>,
) -> Vec<Claim> {
    let order = ["ivmp-t", "ivmp-s", "ivmp-s-nd", "ivmp-il"];
    let mut out = Vec::new();
    let chain = |name: &str, f: &dyn Fn(&EvalReport) -> f64, higher: bool| -> Claim {
        let vals: Vec<Option<f64>> = order.iter().map(|v| by_variant(evals, v).map(f)).collect();
        let detail = order
            .iter()
            .zip(&vals)
            .map(|(v, x)| match x {
                Some(x) => format!("{v} {x:.3}"),
                None => format!("{v} -"),
            })
            .collect::<Vec<_>>()
            .join(", ");
        let holds = if vals.iter().all(|v| v.is_some()) {
            let v: Vec<f64> = vals.iter().map(|v| v.unwrap()).collect();
            let better = |a: f64, b: f64, strict: bool| {
                if higher {
                    if strict { a > b } else { a >= b }
                } else if strict {
                    a < b
                } else {
                    a <= b
                }
            };
            Some(better(v[0], v[1], false) && better(v[1], v[2], true) && better(v[2], v[3], true))
        } else {
            None
        };
        Claim {
            claim: format!("T >= S > S-ND > IL on {name}"),
            holds,
            detail,
        }
    };
    out.push(chain("mean IoU", &mean_iou, true));
    out.push(chain("L2", &mean_l2, false));
    let deployed = engine.and_then(|e| e.row("ivmp-s").zip(e.row("ivmp-t")).map(|st| (e, st)));
    out.push(match deployed {
        Some((e, (s, t))) => Claim {
            claim: "S is faster than T (streaming frame)".into(),
            holds: Some(s.median_ms < t.median_ms),
            detail: format!(
                "S {:.0} ms, T {:.0} ms, T/S {:.2} (`Engine::step` medians over {} frames each, interleaved in one run; T includes its optical flow)",
                s.median_ms,
                t.median_ms,
                t.median_ms / s.median_ms,
                e.frames
            ),
        },
        None => {
            let (s, t) = (by_variant(evals, "ivmp-s"), by_variant(evals, "ivmp-t"));
            Claim {
                claim: "S is faster than T (streaming frame)".into(),
                holds: s
                    .zip(t)
                    .map(|(s, t)| s.median_ms_streaming < t.median_ms_streaming),
                detail: format!(
                    "S {:.0} ms, T {:.0} ms (medians of separate eval runs, T {}; a same-run ratio is `ivmp bench engine`)",
                    s.map_or(f64::NAN, |r| r.median_ms_streaming),
                    t.map_or(f64::NAN, |r| r.median_ms_streaming),
                    flow_phrase(t)
                ),
            }
        }
    });
    // Closed loop: episodes pooled over seen and unseen towns per variant.
    let pooled = |v: &str| pooled(drives, v).map(|p| (p.1, p.2));
    for (i, metric) in ["success rate", "right-lane rate"].iter().enumerate() {
        let get = |v: &str| pooled(v).map(|p| if i == 0 { p.0 } else { p.1 });
        let ivmp = get("ivmp-s");
        let others = [get("ivmp-il"), get("constant-velocity")];
        out.push(Claim {
            claim: format!("IVMP (S) closed-loop {metric} above IL and constant velocity"),
            holds: match (ivmp, others) {
                (Some(a), [Some(b), Some(c)]) => Some(a > b && a > c),
                _ => None,
            },
            detail: format!(
                "S {}, IL {}, CV {}",
                ivmp.map_or("-".into(), |v| format!("{v:.3}")),
                others[0].map_or("-".into(), |v| format!("{v:.3}")),
                others[1].map_or("-".into(), |v| format!("{v:.3}"))
            ),
        });
    }
    out
}

/// A paired difference `a - b` of one metric with its bootstrap 95 % interval over test
/// sequences (the same resampled sequences for both variants).
#[derive(Clone, Debug, serde::Serialize)]
pub struct PairedDiff {
    pub a: String,
    pub b: String,
    pub metric: String,
    pub diff: f64,
    pub lo: f64,
    pub hi: f64,
    pub sequences: usize,
}

/// A metric of a resample of sequences (indices with repeats).
type SeqMetric = fn(&[open_loop::SeqStats], &[usize]) -> f64;

/// Mean over classes of the pooled IoU (all steps) of the sequences `idx` (with repeats).
fn seq_iou(st: &[open_loop::SeqStats], idx: &[usize]) -> f64 {
    let classes = st.first().map_or(0, |s| s.inter.len());
    let mut total = 0.0;
    for c in 0..classes {
        let i: u64 = idx.iter().map(|&k| st[k].inter[c]).sum();
        let u: u64 = idx.iter().map(|&k| st[k].union[c]).sum();
        total += i as f64 / u.max(1) as f64;
    }
    total / classes.max(1) as f64
}

/// Mean L2 (mean of the 1..5 s "mean up to" values) over the samples of the sequences `idx`.
fn seq_l2(st: &[open_loop::SeqStats], idx: &[usize]) -> f64 {
    let s: f64 = idx.iter().map(|&k| st[k].l2_sum).sum();
    let n: usize = idx.iter().map(|&k| st[k].samples).sum();
    s / n.max(1) as f64
}

/// Bootstrap (2000 resamples of the test sequences with replacement, seeded) of the paired
/// differences T - S, S - S-ND and S-ND - IL on mean IoU and on L2; `None` for a pair when a
/// variant or its per-sequence counts are missing, or the two evaluations saw different
/// sequences.
pub fn ordering_intervals(evals: &[EvalReport]) -> Vec<PairedDiff> {
    let pairs = [
        ("ivmp-t", "ivmp-s"),
        ("ivmp-s", "ivmp-s-nd"),
        ("ivmp-s-nd", "ivmp-il"),
    ];
    let mut out = Vec::new();
    for (a, b) in pairs {
        let (Some(ra), Some(rb)) = (by_variant(evals, a), by_variant(evals, b)) else {
            continue;
        };
        let (sa, sb) = (&ra.per_sequence, &rb.per_sequence);
        let same = !sa.is_empty()
            && sa.len() == sb.len()
            && sa
                .iter()
                .zip(sb)
                .all(|(x, y)| x.name == y.name && x.samples == y.samples);
        if !same {
            continue;
        }
        let n = sa.len();
        let all: Vec<usize> = (0..n).collect();
        let metrics: [(&str, SeqMetric); 2] = [("mean IoU", seq_iou), ("L2", seq_l2)];
        for (name, f) in metrics {
            let mut rng = crate::util::Rng::new(0xb007);
            let mut diffs: Vec<f64> = (0..2000)
                .map(|_| {
                    let idx: Vec<usize> = (0..n).map(|_| rng.int(0, n - 1)).collect();
                    f(sa, &idx) - f(sb, &idx)
                })
                .collect();
            diffs.sort_by(f64::total_cmp);
            out.push(PairedDiff {
                a: a.into(),
                b: b.into(),
                metric: name.into(),
                diff: f(sa, &all) - f(sb, &all),
                lo: diffs[49],
                hi: diffs[1949],
                sequences: n,
            });
        }
    }
    out
}

/// The intervals as a markdown table, with what each says about the paper's ordering.
pub fn ordering_table(d: &[PairedDiff]) -> String {
    let mut s = String::from(
        "| pair | metric | difference | 95 % interval (bootstrap over sequences) | paper's order |\n|---|---|---|---|---|\n",
    );
    for p in d {
        // IoU: higher is better; L2: lower is better.
        let sign = if p.metric == "L2" { -1.0 } else { 1.0 };
        let (lo, hi) = (p.lo * sign, p.hi * sign);
        let (lo, hi) = (lo.min(hi), lo.max(hi));
        let verdict = if lo > 0.0 {
            "holds (interval above 0)"
        } else if hi < 0.0 {
            "reversed (interval below 0)"
        } else {
            "not established (interval spans 0)"
        };
        s += &format!(
            "| {} vs {} | {} | {:+.4} | [{:+.4}, {:+.4}] ({} sequences) | {verdict} |\n",
            p.a, p.b, p.metric, p.diff, p.lo, p.hi, p.sequences
        );
    }
    s
}

/// (episodes, success rate, right-lane rate) of one variant over all its reports (seen and
/// unseen towns), weighted by episodes; `None` if it was not driven.
fn pooled(drives: &[DriveReport], variant: &str) -> Option<(usize, f64, f64)> {
    let ds: Vec<&DriveReport> = drives.iter().filter(|d| d.variant == variant).collect();
    let n: usize = ds.iter().map(|d| d.episodes).sum();
    let weighted = |f: &dyn Fn(&DriveReport) -> f32| {
        ds.iter()
            .map(|d| f(d) as f64 * d.episodes as f64)
            .sum::<f64>()
            / n as f64
    };
    (n > 0).then(|| {
        (
            n,
            weighted(&|d| d.success_rate),
            weighted(&|d| d.right_lane_rate),
        )
    })
}

/// L2 (mean up to the step) against the horizon, one line per variant.
fn l2_plot(rs: &[EvalReport]) -> RgbImage {
    let (w, h, m) = (480u32, 320u32, 40u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let ymax = rs.iter().flat_map(|r| r.l2_upto).fold(1.0f64, f64::max);
    let colors = [
        [200, 30, 30],
        [30, 90, 200],
        [30, 160, 60],
        [150, 60, 170],
        [230, 140, 20],
    ];
    for x in m..w - m {
        img.put_pixel(x, h - m, Rgb([0, 0, 0]));
    }
    for y in m..h - m {
        img.put_pixel(m, y, Rgb([0, 0, 0]));
    }
    for (i, r) in rs.iter().enumerate() {
        let pts: Vec<(f64, f64)> = (0..5)
            .map(|s| {
                let x = m as f64 + (s as f64 + 1.0) / 5.0 * (w - 2 * m) as f64;
                let y = (h - m) as f64 - r.l2_upto[s] / ymax * (h - 2 * m) as f64;
                (x, y)
            })
            .collect();
        for win in pts.windows(2) {
            for k in 0..=100 {
                let f = k as f64 / 100.0;
                let (x, y) = (
                    win[0].0 + (win[1].0 - win[0].0) * f,
                    win[0].1 + (win[1].1 - win[0].1) * f,
                );
                if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                    img.put_pixel(x as u32, y as u32, Rgb(colors[i % colors.len()]));
                }
            }
        }
    }
    img
}

/// The scenario table: per scenario and variant the success rate over the seeds and the median
/// of the episodes' minimum time to collision; then the student's picture of each scenario's
/// critical moment where `out/scenarios/<name>.png` exists (`ivmp drive --pictures`).
pub fn scenario_table(reports: &[DriveReport]) -> String {
    let mut variants: Vec<&str> = Vec::new();
    for r in reports {
        if !variants.contains(&r.variant.as_str()) {
            variants.push(&r.variant);
        }
    }
    // Baselines last, in a fixed order.
    variants.sort_by_key(|v| match *v {
        "constant-velocity" => 1,
        "expert" => 2,
        _ => 0,
    });
    let mut md = String::from("| scenario |");
    for v in &variants {
        md += &format!(" {v} |");
    }
    md += "\n|---|";
    md += &"---|".repeat(variants.len());
    md += "\n";
    for k in crate::sim::ScenarioKind::ALL {
        let rows: Vec<Option<&DriveReport>> = variants
            .iter()
            .map(|v| {
                reports
                    .iter()
                    .find(|r| r.scenario == k.name() && r.variant == *v)
            })
            .collect();
        if rows.iter().all(Option::is_none) {
            continue;
        }
        md += &format!("| {} |", k.name());
        for r in rows {
            md += &match r {
                Some(r) => format!(
                    " {:.2} ({} seeds), {} |",
                    r.success_rate,
                    r.episodes,
                    r.median_min_ttc.map_or("-".into(), |t| format!("{t:.1} s"))
                ),
                None => " - |".into(),
            };
        }
        md += "\n";
    }
    md
}

/// `util::median` (as the scenario table's TTC median), None for no samples.
fn median(v: Vec<f32>) -> Option<f32> {
    let v: Vec<f64> = v.into_iter().map(f64::from).collect();
    (!v.is_empty()).then(|| crate::util::median(&v) as f32)
}

/// The largest weighted term of a plan's cost (name, value).
fn largest_term(t: &crate::plan::cost::CostTerms) -> (&'static str, f32) {
    [
        ("vehicle", t.vehicle),
        ("pedestrian", t.pedestrian),
        ("non-drivable", t.non_drivable),
        ("route", t.route),
        ("lane change", t.lane_change),
        (
            "comfort",
            t.comfort_lon + t.comfort_lat + t.comfort_jerk + t.comfort_curvature,
        ),
    ]
    .into_iter()
    .fold(
        ("-", f32::NEG_INFINITY),
        |a, b| if b.1 > a.1 { b } else { a },
    )
}

/// Per scenario and network variant, what the episodes' most critical planning periods held
/// (`EpisodeResult::critical`): the median predicted probability on the cells where vehicles
/// and pedestrians were, the median share of the obstacle terms in the chosen plan's cost, the
/// term that was most often the largest, and how many of those moments drove the safe stop.
/// Empty when no report carries critical moments.
pub fn critical_table(reports: &[DriveReport]) -> String {
    let mut md = String::new();
    for k in crate::sim::ScenarioKind::ALL {
        for r in reports.iter().filter(|r| r.scenario == k.name()) {
            let cs: Vec<&drive::CriticalSummary> = r
                .results
                .iter()
                .filter_map(|e| e.critical.as_ref())
                .collect();
            if cs.is_empty() {
                continue;
            }
            let f = |v: Option<f32>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
            let seen_v = median(cs.iter().filter_map(|c| c.seen_vehicle).collect());
            let seen_p = median(cs.iter().filter_map(|c| c.seen_pedestrian).collect());
            let share = median(
                cs.iter()
                    .filter(|c| c.terms.total > 0.0)
                    .map(|c| (c.terms.vehicle + c.terms.pedestrian) / c.terms.total)
                    .collect(),
            );
            let mut counts: Vec<(&str, usize)> = Vec::new();
            for c in &cs {
                let name = largest_term(&c.terms).0;
                match counts.iter_mut().find(|(n, _)| *n == name) {
                    Some(e) => e.1 += 1,
                    None => counts.push((name, 1)),
                }
            }
            let top = counts
                .iter()
                .max_by_key(|(_, n)| *n)
                .map_or("-".to_string(), |(n, c)| {
                    format!("{n} ({c} of {})", cs.len())
                });
            let stops = cs.iter().filter(|c| c.fallback.is_some()).count();
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} of {} |\n",
                k.name(),
                r.variant,
                f(seen_v),
                f(seen_p),
                f(share),
                top,
                stops,
                cs.len()
            );
        }
    }
    if md.is_empty() {
        return md;
    }
    format!(
        "| scenario | variant | p(vehicle) on vehicle cells | p(pedestrian) on pedestrian cells | obstacle share of the plan's cost | largest term | safe stop |\n|---|---|---|---|---|---|---|\n{md}"
    )
}

fn scenario_section(reports: &[DriveReport], out: &Path) -> String {
    if reports.is_empty() {
        return String::new();
    }
    let mut md = format!(
        "\n## Scenarios\n\n`ivmp drive --scenario all`: scripted events placed relative to the ego's route (traffic density {} besides), seeds {}+i. Each cell: the success rate over the seeds, then the median over the episodes of the minimum time to collision (both keeping their velocity, horizon {} s; an episode that never came within it counts as {} s).\n\n",
        crate::sim::scenario::SCENARIO_DENSITY,
        reports
            .iter()
            .flat_map(|r| r.results.first())
            .map(|e| e.seed)
            .min()
            .unwrap_or(0),
        drive::TTC_HORIZON,
        drive::TTC_HORIZON
    );
    md += &scenario_table(reports);
    md += "\n";
    let crit = critical_table(reports);
    if !crit.is_empty() {
        md += "At each network episode's most critical planning period (smallest time to collision): the median over the episodes of the predicted t0 probability on the cells where the ground truth has a vehicle / pedestrian, of the obstacle terms' share of the chosen plan's cost, the cost term most often the largest, and the periods that drove the safe stop.\n\n";
        md += &crit;
        md += "\n";
    }
    for k in crate::sim::ScenarioKind::ALL {
        if reports.iter().any(|r| r.scenario == k.name()) {
            md += &format!("- `{}`: {}.\n", k.name(), k.description());
        }
    }
    let mut pics = String::new();
    for k in crate::sim::ScenarioKind::ALL {
        let rel = format!("scenarios/{}.png", k.name());
        if out.join(&rel).exists() {
            pics += &format!("**{}**\n\n![{}]({rel})\n\n", k.name(), k.name());
        }
    }
    if !pics.is_empty() {
        md += "\nThe student at the most critical moment of each scenario's first seed (smallest time to collision): CAM_FRONT as the network got it, the ground truth, and the predicted maps at t0, +1, +2, +3 and +5 s with the chosen plan (white), the runners-up (orange) and the route (green).\n\n";
        md += &pics;
    }
    md
}

pub fn run(gpu: &Gpu, opts: &ReportOptions, out: &Path) -> Result<String> {
    std::fs::create_dir_all(out).map_err(|e| Error::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    let mut evals = Vec::new();
    let mut drives: Vec<DriveReport> = Vec::new();
    let mut adapter = gpu.info.name.clone();
    let mut prior = None;
    for p in &opts.eval_json {
        let f: EvalFile = read_json(p)?;
        adapter = f.adapter;
        evals.extend(f.reports);
        prior = prior.or(f.prior);
    }
    let mut scenarios: Vec<DriveReport> = Vec::new();
    for p in &opts.drive_json {
        for r in drive::read_reports(p)? {
            if r.scenario.is_empty() {
                drives.push(r);
            } else {
                scenarios.push(r);
            }
        }
    }
    let mut engine = match &opts.engine_json {
        Some(p) => Some(read_json::<EngineReport>(p)?),
        None => None,
    };
    let (run_eval, run_drive) = (opts.eval_json.is_empty(), opts.drive_json.is_empty());
    if engine.is_none() && opts.latency_frames > 0 {
        let ws = opts
            .weights
            .iter()
            .map(|p| Weights::load(p))
            .collect::<Result<Vec<_>>>()?;
        let has = |v: &str| ws.iter().any(|w| w.variant.name() == v);
        if has("ivmp-s") && has("ivmp-t") {
            engine = Some(latency::run(
                Default::default(),
                ws,
                opts.latency_frames,
                opts.seed,
                false,
                |_| {},
            )?);
        }
    }
    let ds = if run_eval {
        Some(Dataset::open(opts.data)?)
    } else {
        None
    };
    for p in opts.weights.iter().filter(|_| run_eval || run_drive) {
        let w = Weights::load(p)?;
        if let Some(ds) = &ds {
            evals.push(open_loop::evaluate(
                gpu,
                &w,
                ds,
                opts.samples,
                &p.display().to_string(),
                crate::data::flow_est::FlowInput::Estimator,
            )?);
        }
        if !run_drive {
            continue;
        }
        for towns in ["seen", "unseen"] {
            let cfg = w.config.clone();
            let mut d = Driver::new(
                Policy::Net(Box::new(Driver::engine(w.clone())?)),
                &cfg,
                opts.seed,
            )?;
            drives.push(drive::run(
                &mut d,
                w.variant.name(),
                towns,
                opts.episodes / 2,
                opts.seed,
                (0, 1),
            )?);
        }
    }
    for towns in ["seen", "unseen"].iter().filter(|_| run_drive) {
        let mut d = Driver::new(Policy::ConstantVelocity, &ModelConfig::small(), opts.seed)?;
        drives.push(drive::run(
            &mut d,
            "constant-velocity",
            towns,
            opts.episodes / 2,
            opts.seed,
            (0, 1),
        )?);
    }
    let plot = out.join("l2_horizon.png");
    l2_plot(&evals).save(&plot).map_err(|e| Error::File {
        path: plot.clone(),
        reason: e.to_string(),
    })?;
    let samples = deployed_samples(&evals);
    let episodes: usize = drives
        .iter()
        .filter(|d| d.variant == "ivmp-s")
        .map(|d| d.episodes)
        .sum();
    let mut md = format!(
        "# ivmp report\n\nAdapter: {adapter}. Open loop: {} ({samples} test samples per variant, never seen in training). Closed loop: {episodes} episodes for the student, half in unseen towns.\n\n## Open loop\n\n```\n{}```\n\n![L2 against horizon](l2_horizon.png)\n\n## Closed loop\n\n",
        opts.data.display(),
        open_loop::table(&evals, prior.as_ref(), &adapter)
    );
    if drives.is_empty() {
        md += "Not run for this report.\n";
    } else {
        md += &format!(
            "An episode succeeds when the ego has driven {} m along its route within {} s (after a 2 s history driven by the expert) with no collision, no off-road and no route deviation above {} m; traffic density 0.6; episode i uses seed {}+i. `expert` is the world's privileged driver (it sees every agent): the benchmark's upper bound. `constant-velocity` keeps its speed and heading.\n\n| variant | towns | episodes | success rate | right-lane rate | failures |\n|---|---|---|---|---|---|\n",
            drive::GOAL_DISTANCE,
            drive::TIMEOUT,
            drive::MAX_DEVIATION,
            opts.seed
        );
    }
    for d in &drives {
        md += &format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:?} |\n",
            d.variant, d.towns, d.episodes, d.success_rate, d.right_lane_rate, d.failures
        );
    }
    let mut variants: Vec<&str> = Vec::new();
    for d in &drives {
        if !variants.contains(&d.variant.as_str()) {
            variants.push(&d.variant);
        }
    }
    if !variants.is_empty() {
        md += "\nSeen and unseen towns pooled:\n\n| variant | episodes | success rate | right-lane rate |\n|---|---|---|---|\n";
    }
    for v in variants {
        if let Some((n, sr, rl)) = pooled(&drives, v) {
            md += &format!("| {v} | {n} | {sr:.3} | {rl:.3} |\n");
        }
    }
    md += &scenario_section(&scenarios, out);
    md += "\n## Deployed latency\n\n";
    match &engine {
        Some(e) => {
            md += &format!(
                "`Engine::step` (preprocess, network, the teacher's WGSL optical flow, planner, readback) on the same world frames, the variants interleaved frame by frame in one run on {}, {} config, {} timed frames each. The ratio holds under the machine's load at that moment; the absolute times only for this adapter.\n\n| variant | median ms | p90 ms | vs S |\n|---|---|---|---|\n",
                e.adapter, e.config, e.frames
            );
            let s_ms = e.row("ivmp-s").map(|r| r.median_ms);
            for r in &e.rows {
                md += &format!(
                    "| {} | {:.1} | {:.1} | {} |\n",
                    r.variant,
                    r.median_ms,
                    r.p90_ms,
                    s_ms.map_or("-".into(), |s| format!("{:.2}x", r.median_ms / s))
                );
            }
        }
        None => md += "Not measured for this report (`ivmp bench engine`).\n",
    }
    md += &format!(
        "\n## The paper's claims on this benchmark\n\nThe open-loop table's frame times come from `ivmp eval` (the teacher {}); the deployed latency above is `Engine::step`. Frame times measured with other work on the machine are upper bounds.\n\n| claim | holds | measured |\n|---|---|---|\n",
        flow_phrase(by_variant(&evals, "ivmp-t"))
    );
    for c in claims(&evals, &drives, engine.as_ref()) {
        let h = match c.holds {
            Some(true) => "yes",
            Some(false) => "no",
            None => "not measured",
        };
        md += &format!("| {} | {h} | {} |\n", c.claim, c.detail);
    }
    let intervals = ordering_intervals(&evals);
    if !intervals.is_empty() {
        md += "\nEach pair of the ordering with its paired bootstrap interval (the same resampled test sequences for both variants; mean IoU higher is better, L2 lower is better):\n\n";
        md += &ordering_table(&intervals);
    }
    let p = out.join("report.md");
    std::fs::write(&p, &md).map_err(|e| Error::Io { path: p, source: e })?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eval(variant: &str, iou: f64, l2: f64, ms: f64) -> EvalReport {
        EvalReport {
            variant: variant.into(),
            weights: String::new(),
            samples: 500,
            iou_t0: vec![("mean".into(), iou)],
            iou_per_step: Vec::new(),
            iou_all_steps: vec![("mean".into(), iou)],
            l2_at: [l2; 5],
            l2_upto: [l2; 5],
            collision_rate: 0.0,
            off_drivable_rate: 0.0,
            fallback_rate: 0.0,
            fallback_reasons: Default::default(),
            median_ms_streaming: ms,
            flow: None,
            per_sequence: Vec::new(),
            iou_t0_by_threshold: Vec::new(),
        }
    }

    #[test]
    fn bootstrap_intervals_separate_a_clear_gap_and_not_noise() {
        let seqs = |iou: &[u64]| -> Vec<open_loop::SeqStats> {
            iou.iter()
                .enumerate()
                .map(|(i, &x)| open_loop::SeqStats {
                    name: format!("seq_{i}"),
                    samples: 10,
                    inter: [x; 4],
                    union: [100; 4],
                    l2_sum: 10.0,
                })
                .collect()
        };
        let mut t = eval("ivmp-t", 0.0, 1.0, 0.0);
        let mut s = eval("ivmp-s", 0.0, 1.0, 0.0);
        let mut nd = eval("ivmp-s-nd", 0.0, 1.0, 0.0);
        // T clearly above S on every sequence; S and S-ND equal on average, noisy per sequence.
        t.per_sequence = seqs(&[60, 62, 58, 61, 59, 60, 63, 57]);
        s.per_sequence = seqs(&[40, 42, 38, 41, 39, 40, 43, 37]);
        nd.per_sequence = seqs(&[30, 50, 45, 35, 40, 44, 36, 40]);
        let d = ordering_intervals(&[t, s, nd]);
        let iou = |a: &str| {
            d.iter()
                .find(|p| p.a == a && p.metric == "mean IoU")
                .unwrap()
        };
        let ts = iou("ivmp-t");
        assert!(
            (ts.diff - 0.2).abs() < 1e-9 && ts.lo > 0.15 && ts.hi < 0.25,
            "{ts:?}"
        );
        let snd = iou("ivmp-s");
        assert!(snd.lo < 0.0 && snd.hi > 0.0, "{snd:?}");
        let table = ordering_table(&d);
        assert!(table.contains("holds (interval above 0)"));
        assert!(table.contains("not established"));
    }

    fn drive(variant: &str, towns: &str, sr: f32, n: usize) -> DriveReport {
        DriveReport {
            variant: variant.into(),
            towns: towns.into(),
            episodes: n,
            success_rate: sr,
            right_lane_rate: sr,
            ..Default::default()
        }
    }

    #[test]
    fn the_scenario_table_has_a_row_per_scenario_and_baselines_last() {
        let mut rows = Vec::new();
        for (v, k, sr, ttc) in [
            ("expert", "cut-in", 1.0, Some(2.5)),
            ("ivmp-s", "cut-in", 0.25, Some(0.5)),
            ("constant-velocity", "pedestrian-crossing", 0.0, None),
            ("ivmp-s", "pedestrian-crossing", 0.5, Some(1.25)),
        ] {
            let mut d = drive(v, "seen", sr, 4);
            d.scenario = k.into();
            d.median_min_ttc = ttc;
            rows.push(d);
        }
        let t = scenario_table(&rows);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(
            lines[0],
            "| scenario | ivmp-s | constant-velocity | expert |"
        );
        // Rows in the suite's order (pedestrian-crossing before cut-in).
        assert_eq!(
            lines[2],
            "| pedestrian-crossing | 0.50 (4 seeds), 1.2 s | 0.00 (4 seeds), - | - |"
        );
        assert_eq!(
            lines[3],
            "| cut-in | 0.25 (4 seeds), 0.5 s | - | 1.00 (4 seeds), 2.5 s |"
        );
        assert_eq!(lines.len(), 4);
    }

    #[test]
    fn the_critical_table_summarises_what_the_maps_held() {
        use crate::plan::cost::CostTerms;
        let crit = |v: Option<f32>, veh: f32, route: f32, stop: bool| drive::CriticalSummary {
            seen_vehicle: v,
            terms: CostTerms {
                total: veh + route,
                vehicle: veh,
                route,
                ..Default::default()
            },
            fallback: stop.then(|| "AllBlocked".to_string()),
            ..Default::default()
        };
        let mut d = drive("ivmp-s", "seen", 0.5, 3);
        d.scenario = "cut-in".into();
        let cs = [
            crit(Some(0.1), 1.0, 3.0, false),
            crit(Some(0.3), 3.0, 1.0, true),
            crit(None, 0.0, 4.0, false),
        ];
        d.results = cs
            .into_iter()
            .map(|c| drive::EpisodeResult {
                critical: Some(c),
                ..Default::default()
            })
            .collect();
        // A baseline without critical moments gives no row.
        let mut cv = drive("constant-velocity", "seen", 0.0, 3);
        cv.scenario = "cut-in".into();
        let t = critical_table(&[d, cv]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 3, "{t}");
        // Medians: vehicle over the two episodes with vehicles (0.1, 0.3 -> 0.2), share over
        // 0.25 / 0.75 / 0.0 -> 0.25; route is the largest term twice.
        assert_eq!(
            lines[2],
            "| cut-in | ivmp-s | 0.200 | - | 0.250 | route (2 of 3) | 1 of 3 |"
        );
        assert!(critical_table(&[]).is_empty());
    }

    #[test]
    fn claims_follow_the_measured_numbers() {
        let evals = vec![
            eval("ivmp-t", 0.5, 1.0, 300.0),
            eval("ivmp-s", 0.4, 1.2, 200.0),
            eval("ivmp-s-nd", 0.3, 1.5, 200.0),
            eval("ivmp-il", 0.2, 2.0, 190.0),
        ];
        let drives = vec![
            drive("ivmp-s", "seen", 0.75, 50),
            drive("ivmp-s", "unseen", 0.25, 50),
            drive("ivmp-il", "seen", 0.5, 50),
            drive("ivmp-il", "unseen", 0.5, 50),
            drive("constant-velocity", "seen", 0.1, 100),
        ];
        let c = claims(&evals, &drives, None);
        assert_eq!(c[0].holds, Some(true), "{:?}", c[0]);
        // A teacher row fed the exact flow is an upper bound, not the deployed teacher.
        let mut bound = evals.clone();
        bound[0].iou_all_steps = vec![("mean".into(), 0.1)];
        bound[0].flow = Some(crate::data::flow_est::FlowInput::Exact);
        bound.push(eval("ivmp-t", 0.5, 1.0, 300.0));
        assert_eq!(claims(&bound, &drives, None)[0].holds, Some(true));
        // The header's sample count ignores a shorter exact-flow row.
        bound[0].samples = 1;
        let full = bound.iter().skip(1).map(|r| r.samples).min().unwrap();
        assert!(full > 1);
        assert_eq!(deployed_samples(&bound), full);
        assert_eq!(c[1].holds, Some(true), "{:?}", c[1]);
        assert_eq!(c[2].holds, Some(true), "{:?}", c[2]);
        // Pooled SR: S 0.5 vs IL 0.5 is not "above".
        assert_eq!(c[3].holds, Some(false), "{:?}", c[3]);
        // S-ND better than S on IoU breaks the chain; a missing variant is "not measured".
        let mut e2 = evals.clone();
        e2[2] = eval("ivmp-s-nd", 0.45, 1.5, 200.0);
        assert_eq!(claims(&e2, &drives, None)[0].holds, Some(false));
        assert_eq!(claims(&evals[..3], &drives, None)[0].holds, None);
        assert_eq!(claims(&evals, &[], None)[3].holds, None);
        // A same-run deployed latency overrides the eval medians: here T is the faster one.
        let row = |v: &str, ms: f64| latency::EngineRow {
            variant: v.into(),
            weights_hash: String::new(),
            median_ms: ms,
            p90_ms: ms,
            profile: None,
        };
        let e = EngineReport {
            adapter: "test".into(),
            config: "small".into(),
            frames: 10,
            rows: vec![row("ivmp-s", 300.0), row("ivmp-t", 250.0)],
        };
        assert_eq!(claims(&evals, &drives, Some(&e))[2].holds, Some(false));
    }
}
