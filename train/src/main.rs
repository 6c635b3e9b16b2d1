//! ivmp-train: trains one IVMP variant on a dataset directory and writes runtime weights
//! (safetensors with config, variant, seeds and steps in the metadata); checkpoints
//! atomically every few minutes, resumes, logs a CSV and draws the loss curve as a PNG.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use ivmp::data::flow_est::{self, FlowInput};
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp::ops::map_pack::Calibration;
use ivmp_train::data::{Load, TrainData};
use ivmp_train::model::IvmpNet;
use ivmp_train::optim::Checkpoint;
use ivmp_train::peer::Peer;
use ivmp_train::tcache::TeacherCache;
use ivmp_train::train::{self, Setup, Teacher, TrainConfig};
use ivmp_train::util;

#[derive(Parser, Debug)]
#[command(about = "Train an IVMP network (ivmp-t, ivmp-s, ivmp-s-nd, ivmp-il) on the CPU")]
struct Args {
    /// ivmp-t, ivmp-s, ivmp-s-nd or ivmp-il.
    variant: String,
    /// Training dataset directory (`ivmp dataset generate`).
    #[arg(long)]
    data: PathBuf,
    /// Where the final weights go (e.g. weights/ivmp-t.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Frozen teacher weights (required by ivmp-s).
    #[arg(long)]
    teacher: Option<PathBuf>,
    /// Keep the frozen teacher's outputs per window in this folder (f16, ~4 MB per window
    /// at the small config) and read them back instead of running the teacher again: later
    /// epochs and later runs with the same teacher, flow and data skip its forward. The
    /// student then reads every teacher output rounded to f16, cached or fresh.
    #[arg(long, requires = "teacher")]
    teacher_cache: Option<PathBuf>,
    /// Steps to train (overrides the config file).
    #[arg(long)]
    steps: Option<usize>,
    /// Continue a run from its checkpoint (`<stem>.ckpt.safetensors`: weights, AdamW state,
    /// steps done); the run goes on exactly as if it had not stopped.
    #[arg(long, conflicts_with = "init")]
    resume: Option<PathBuf>,
    /// Start from these weights (fresh optimizer, step 0) instead of the seeded random ones. For
    /// ivmp-t, student-graph weights (ivmp-s, ivmp-s-nd) are accepted too: the teacher then
    /// starts as exactly that network, its flow branch seeded and mixed in with weight zero; ivmp-s
    /// and ivmp-s-nd take each other's weights (one graph).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Validation dataset (IoU and L2 every `val_every` steps).
    #[arg(long)]
    val: Option<PathBuf>,
    /// Hyper-parameters (JSON, see weights/train.json); defaults when absent.
    #[arg(long, default_value = "weights/train.json")]
    config: PathBuf,
    /// Checkpoints, CSV log and loss curve go here (default: next to --out).
    #[arg(long)]
    log_dir: Option<PathBuf>,
    /// Model config name.
    #[arg(long, default_value = "small")]
    model: String,
    /// Seed of the initial weights and sample order (overrides the config file).
    #[arg(long)]
    seed: Option<u64>,
    /// The teacher's optical flow (ivmp-t, and ivmp-s's frozen teacher): estimator (the
    /// engine's, precomputed by `ivmp dataset flow`) or exact (the world's, an upper bound).
    #[arg(long, default_value = "estimator")]
    flow: String,
    /// Data parallelism over two processes (both cores, where burn-autodiff's lock keeps
    /// threads from it): the Unix socket path both are given. Each computes half of a step's
    /// `workers` chunks and the two average their gradients; start the same command twice,
    /// with `--rank 0` (the leader: writes the log, checkpoints and weights) and `--rank 1`.
    #[arg(long, requires = "rank")]
    peer_socket: Option<PathBuf>,
    /// This process's rank with `--peer-socket`: 0 (leader) or 1 (follower).
    #[arg(long, requires = "peer_socket")]
    rank: Option<usize>,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let variant = Variant::parse(&a.variant)?;
    let mut tc: TrainConfig = if a.config.exists() {
        serde_json::from_str(
            &std::fs::read_to_string(&a.config)
                .with_context(|| format!("reading {}", a.config.display()))?,
        )
        .with_context(|| format!("{} is not a training config", a.config.display()))?
    } else {
        eprintln!("{} not found: default hyper-parameters", a.config.display());
        TrainConfig::default()
    };
    if let Some(s) = a.steps {
        tc.steps = s;
    }
    if let Some(s) = a.seed {
        tc.seed = s;
    }
    let cfg = ModelConfig::by_name(&a.model)?;
    let flow_input = FlowInput::parse(&a.flow)
        .with_context(|| format!("--flow {:?}: expected estimator or exact", a.flow))?;
    let mut data = TrainData::open(&a.data)?;
    let mut val = a.val.as_deref().map(TrainData::open).transpose()?;
    // The student reads flow too: its frozen teacher needs it.
    let need_flow = variant.has_flow() || a.teacher.is_some();
    if need_flow && flow_input == FlowInput::Estimator {
        let est = ivmp::ops::flow::FlowEstimator::default();
        flow_est::require(&a.data, &est)?;
        if let Some(v) = &a.val {
            flow_est::require(v, &est)?;
        }
    }
    data.flow_input = flow_input;
    if let Some(v) = val.as_mut() {
        v.flow_input = flow_input;
    }
    let setup = Setup::new(&cfg, variant, &data.ds.rig, tc.clone())?;
    let teacher = match (&a.teacher, variant) {
        (Some(p), Variant::Student) => {
            let w = Weights::load(p)?;
            if w.variant != Variant::Teacher {
                bail!(
                    "{} holds {} weights, not ivmp-t",
                    p.display(),
                    w.variant.name()
                );
            }
            let cache = a
                .teacher_cache
                .as_deref()
                .map(|root| TeacherCache::open(root, &w, flow_input, &data))
                .transpose()?;
            Some(Teacher {
                arch: w.arch(),
                net: IvmpNet::from_weights(&w, &setup.idev)?,
                cache,
            })
        }
        (None, Variant::Student) => {
            bail!("ivmp-s is distilled: pass --teacher weights/ivmp-t.safetensors")
        }
        _ => None,
    };
    let log_dir = a
        .log_dir
        .clone()
        .unwrap_or_else(|| a.out.parent().unwrap_or(Path::new(".")).to_path_buf());
    // Only the leader of a two-process run writes (`--rank 1` computes and exchanges).
    let leader = a.rank.is_none_or(|r| r == 0);
    if leader {
        std::fs::create_dir_all(&log_dir)
            .with_context(|| format!("creating {}", log_dir.display()))?;
    }
    let stem = a
        .out
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("run")
        .to_string();
    let ckpt = log_dir.join(format!("{stem}.ckpt.safetensors"));
    let csv_path = log_dir.join(format!("{stem}.csv"));
    let png_path = log_dir.join(format!("{stem}.loss.png"));

    let check_variant = |w: &Weights, p: &Path| -> Result<()> {
        if w.variant != variant {
            bail!(
                "{} holds {} weights, not {}",
                p.display(),
                w.variant.name(),
                variant.name()
            );
        }
        Ok(())
    };
    let (init, start, resumed) = match (&a.resume, &a.init) {
        (Some(p), _) => {
            let c = Checkpoint::load(p)?;
            check_variant(&c.weights, p)?;
            (c.weights.clone(), c.step, Some(c))
        }
        (None, Some(p)) => {
            let mut w = Weights::load(p)?;
            if w.config != cfg {
                // `--model` names another config of the same schema (small -> small4).
                w = w
                    .reconfigure(&cfg)
                    .with_context(|| format!("--init {} at --model {}", p.display(), cfg.name))?;
            }
            if variant.has_flow() && !w.variant.has_flow() {
                // A teacher on from student-graph weights: function-preserving warm start.
                w = w
                    .teacher_from_student(tc.seed)
                    .with_context(|| format!("warm-starting the teacher from {}", p.display()))?;
            } else if matches!(
                (variant, w.variant),
                (Variant::Student, Variant::StudentNd) | (Variant::StudentNd, Variant::Student)
            ) {
                // One graph: the student may go on from S-ND's weights and vice versa.
                w = w.relabel(variant)?;
            }
            check_variant(&w, p)?;
            (w, 0, None)
        }
        (None, None) => (Weights::random(&cfg, variant, tc.seed), 0, None),
    };
    // The config says how the backbone normalises (weights trained on running statistics
    // go on normalised per frame when it says `frame`).
    // The planner reads the maps undoing the positive weights this run trains them with.
    let init = Weights {
        backbone_norm: tc.backbone_norm.runtime(),
        calibration: Calibration::new(tc.class_pos_weight, "class_pos_weight")?,
        ..init
    };
    let mut meta = init.metadata.clone();
    if let (Some(p), None) = (&a.init, &a.resume) {
        // A run on from other weights: their run's results are not this run's.
        for k in [
            "trained_steps",
            "val_mean_iou",
            "val_mean_iou_t0",
            "teacher",
            "teacher_flow",
            "early_stop",
        ] {
            meta.remove(k);
        }
        meta.insert("init".into(), p.display().to_string());
        if let Some(s) = init.metadata.get("steps") {
            meta.insert("init_steps".into(), s.clone());
        }
    }
    meta.insert("trained".into(), "true (ivmp-train)".into());
    meta.insert("seed".into(), tc.seed.to_string());
    meta.insert("train_data".into(), a.data.display().to_string());
    meta.insert("train_data_seed".into(), data.ds.meta.seed.to_string());
    meta.insert("train_samples".into(), data.items.len().to_string());
    meta.insert("train_config".into(), serde_json::to_string(&tc)?);
    if let Some(t) = &a.teacher {
        meta.insert("teacher".into(), t.display().to_string());
    }
    if need_flow {
        meta.insert("teacher_flow".into(), flow_input.name().into());
    }
    let like = Weights {
        metadata: meta,
        ..init.clone()
    };
    let mut net = IvmpNet::from_weights(&init, &setup.dev)?;
    if tc.precise_bn_windows > 0 {
        // The exports recompute the statistics (precise BN), so training leaves the running
        // ones alone: their update order across worker threads is not deterministic.
        for bn in net.batch_norms_mut() {
            bn.momentum = 0.0;
        }
    }
    let load = Load {
        flow: need_flow,
        // The semantic loss places each pixel by its depth.
        depth: tc.lambdas.depth > 0.0 || tc.lambdas.sem > 0.0,
    };
    let mut optim = match &resumed {
        Some(c) => c.optim.clone(),
        None => train::optimizer(&tc),
    };
    // Chunks of `chunk` consecutive windows; a step draws `workers` of them. The draw order is
    // a seeded sequence of epochs, so a step index is the whole data position.
    let chunks = data.chunks(tc.chunk);
    let workers = tc.workers.max(1);
    let mut peer = match (&a.peer_socket, a.rank) {
        (Some(p), Some(r)) => {
            if !workers.is_multiple_of(2) {
                bail!(
                    "--peer-socket splits a step's chunks over two processes: `workers` in {} must be even (it is {workers})",
                    a.config.display()
                );
            }
            Some(Peer::connect(p, r)?)
        }
        _ => None,
    };
    // This process's share of a step's chunks.
    let (share, share_at) = match &peer {
        Some(p) => (workers / 2, p.rank * workers / 2),
        None => (workers, 0),
    };
    let order = util::order(chunks.len(), tc.seed, tc.steps.max(start + 1) * workers);
    let load_chunk = |i: usize| {
        let (s, j, n) = chunks[i];
        let what = Teacher::chunk_load(teacher.as_ref(), load, s, j, n);
        data.chunk(s, j, n, what)
    };
    // This process's chunks of step `step` (all of them without a peer).
    let batch_of = |step: usize| -> Result<Vec<ivmp_train::data::Chunk>> {
        let at = step * workers + share_at;
        order[at..at + share]
            .iter()
            .map(|&i| load_chunk(i))
            .collect()
    };
    // Precise BN: a fixed, seeded set of training chunks (the leader exports, so only it).
    let bn_windows = if leader { tc.precise_bn_windows } else { 0 };
    let bn_chunks = util::order(
        chunks.len(),
        tc.seed ^ 0xb4,
        bn_windows.div_ceil(tc.chunk.max(1)),
    )
    .into_iter()
    .map(load_chunk)
    .collect::<Result<Vec<_>>>()?;
    let val_wins = match val.as_ref().filter(|_| leader) {
        Some(v) => (0..v.items.len().min(tc.val_samples))
            .map(|i| {
                v.load(
                    i * v.items.len() / tc.val_samples.min(v.items.len()),
                    Load {
                        flow: variant.has_flow(),
                        depth: true,
                    },
                )
            })
            .collect::<Result<Vec<_>>>()?,
        None => Vec::new(),
    };
    if start >= tc.steps && !leader {
        return Ok(());
    }
    if start >= tc.steps {
        // Nothing left to train: evaluate the given weights (e.g. `--resume W --steps 0`).
        if val_wins.is_empty() {
            bail!(
                "{} already has {start} of {} steps and no --val was given",
                a.out.display(),
                tc.steps
            );
        }
        // With precise BN the file's running statistics are not the trained ones.
        let net = if bn_chunks.is_empty() {
            net
        } else {
            train::precise_bn(&setup, &net, &like, &bn_chunks)?
        };
        let r = train::validate(&setup, &net, &val_wins)?;
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    if !leader {
        return follow(
            &setup,
            net,
            optim,
            teacher.as_ref(),
            start,
            &tc,
            &batch_of,
            peer.as_mut(),
        );
    }
    let new_csv = start == 0 || !csv_path.exists();
    if !new_csv {
        // Rows after the checkpoint are redone: drop them so the log has each step once.
        let text = std::fs::read_to_string(&csv_path)
            .with_context(|| format!("reading {}", csv_path.display()))?;
        let keep: Vec<&str> = text
            .lines()
            .enumerate()
            .filter(|(i, l)| {
                *i == 0
                    || l.split(',')
                        .next()
                        .and_then(|s| s.parse::<usize>().ok())
                        .is_some_and(|s| s <= start)
            })
            .map(|(_, l)| l)
            .collect();
        std::fs::write(&csv_path, keep.join("\n") + "\n")
            .with_context(|| format!("rewriting {}", csv_path.display()))?;
    }
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(!new_csv)
        .write(true)
        .truncate(new_csv)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if new_csv {
        writeln!(
            csv,
            "step,seconds,total,L_M,L_P,L_DM,L_DP,L_DF,L_IL,L_depth,val_iou_drivable,val_iou_lane,val_iou_vehicle,val_iou_pedestrian,val_l2,val_depth_acc,val_t0_drivable,val_t0_lane,val_t0_vehicle,val_t0_pedestrian,L_sem"
        )?;
    }
    let bar = ProgressBar::new(tc.steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}")
            .expect("template"),
    );
    bar.set_position(start as u64);
    let mut last_ckpt = Instant::now();
    // Early stop: the validation score is the mean IoU at t0 over the four classes; the run keeps
    // the weights of its best validation (`<stem>.best.safetensors`) and ships those.
    let best_path = log_dir.join(format!("{stem}.best.safetensors"));
    // The early-stop state travels in the checkpoint's metadata ("score,step,stale").
    let (mut best, mut stale): (Option<(f32, usize)>, usize) = resumed
        .as_ref()
        .and_then(|c| c.weights.metadata.get("early_stop"))
        .and_then(|v| {
            let f: Vec<&str> = v.split(',').collect();
            Some((
                Some((f.first()?.parse().ok()?, f.get(1)?.parse().ok()?)),
                f.get(2)?.parse().ok()?,
            ))
        })
        .unwrap_or((None, 0));
    let mut last_step = tc.steps;
    // An inference export with precise BN statistics when the config asks for them.
    let export = |net: &IvmpNet, steps: usize| -> Result<(IvmpNet, Weights)> {
        let net = if bn_chunks.is_empty() {
            IvmpNet::from_weights(&net.to_weights(&like)?, &setup.dev)?
        } else {
            train::precise_bn(&setup, net, &like, &bn_chunks)?
        };
        let mut w = net.valid_weights(&like)?;
        w.metadata.insert("steps".into(), steps.to_string());
        if !bn_chunks.is_empty() {
            let n: usize = bn_chunks.iter().map(|c| c.len()).sum();
            w.metadata
                .insert("precise_bn_windows".into(), n.to_string());
        }
        Ok((net, w))
    };
    let checkpoint = |net: &IvmpNet,
                      optim: &ivmp_train::optim::AdamW,
                      steps: usize,
                      best: Option<(f32, usize)>,
                      stale: usize|
     -> Result<()> {
        let mut w = net.to_weights(&like)?;
        w.metadata.insert("steps".into(), steps.to_string());
        if let Some((b, at)) = best {
            w.metadata
                .insert("early_stop".into(), format!("{b},{at},{stale}"));
        }
        Checkpoint {
            weights: w,
            optim: optim.clone(),
            step: steps,
        }
        .save(&ckpt)
    };
    for step in start..tc.steps {
        let t0 = Instant::now();
        let batch = batch_of(step)?;
        let (n, parts) = train::step_chunks(
            &setup,
            net,
            &mut optim,
            teacher.as_ref(),
            &batch,
            tc.lr_at(step),
            peer.as_mut(),
        )?
        .context("the follower closed the connection")?;
        net = n;
        let dt = t0.elapsed().as_secs_f64();
        let mut vals = String::new();
        if !val_wins.is_empty() && ((step + 1) % tc.val_every == 0 || step + 1 == tc.steps) {
            let (vnet, vw) = export(&net, step + 1)?;
            let r = train::validate(&setup, &vnet, &val_wins)?;
            let [t0d, t0l, t0v, t0p] = r.iou_t0;
            vals = format!(
                "{:.4},{:.4},{:.4},{:.4},{:.3},{:.4},{t0d:.4},{t0l:.4},{t0v:.4},{t0p:.4}",
                r.iou[0], r.iou[1], r.iou[2], r.iou[3], r.l2, r.depth_acc
            );
            let msg = format!(
                "step {}: val IoU t0 d/l/v/p {t0d:.3}/{t0l:.3}/{t0v:.3}/{t0p:.3} (all maps {:.3}/{:.3}/{:.3}/{:.3}), L2 {:.2} m, depth acc {:.3}, w {:?}",
                step + 1,
                r.iou[0],
                r.iou[1],
                r.iou[2],
                r.iou[3],
                r.l2,
                r.depth_acc,
                r.w
            );
            if bar.is_hidden() {
                eprintln!("{msg}");
            } else {
                bar.println(msg);
            }
            // The present map's mean IoU: the maps a plan is made on and the metric
            // (runs up to 19 chose on all 11 maps, `val_mean_iou`).
            let score = r.iou_t0.iter().sum::<f32>() / r.iou_t0.len() as f32;
            if best.is_none_or(|(b, _)| score > b) {
                best = Some((score, step + 1));
                stale = 0;
                let mut vw = vw;
                vw.metadata
                    .insert("trained_steps".into(), (step + 1).to_string());
                vw.metadata
                    .insert("val_mean_iou_t0".into(), format!("{score:.4}"));
                vw.save(&best_path)
                    .with_context(|| format!("saving {}", best_path.display()))?;
            } else {
                stale += 1;
            }
            if tc.patience > 0 && stale >= tc.patience {
                last_step = step + 1;
                eprintln!("early stop at step {last_step}: no better validation in {stale} checks");
            }
        } else {
            vals.push_str(",,,,,,,,,");
        }
        let g = |k: &str| parts.get(k).map(|v| format!("{v:.5}")).unwrap_or_default();
        writeln!(
            csv,
            "{},{dt:.3},{},{},{},{},{},{},{},{},{vals},{}",
            step + 1,
            g("total"),
            g("L_M"),
            g("L_P"),
            g("L_DM"),
            g("L_DP"),
            g("L_DF"),
            g("L_IL"),
            g("L_depth"),
            g("L_sem")
        )?;
        bar.set_message(format!("loss {} ({dt:.2} s/step)", g("total")));
        bar.inc(1);
        if bar.is_hidden() && (step + 1) % 50 == 0 {
            eprintln!(
                "step {}/{}: loss {} ({dt:.2} s/step)",
                step + 1,
                tc.steps,
                g("total")
            );
        }
        if last_step != tc.steps {
            break;
        }
        if last_ckpt.elapsed().as_secs_f64() > tc.checkpoint_minutes * 60.0 {
            csv.flush()?;
            checkpoint(&net, &optim, step + 1, best, stale)?;
            util::loss_png(&csv_path, &png_path)?;
            last_ckpt = Instant::now();
        }
    }
    bar.finish();
    csv.flush()?;
    checkpoint(&net, &optim, last_step, best, stale)?;
    match best {
        Some((score, at)) => {
            let mut w = Weights::load(&best_path)?;
            w.metadata
                .insert("trained_steps".into(), last_step.to_string());
            w.metadata
                .insert("val_mean_iou_t0".into(), format!("{score:.4}"));
            w.save(&a.out)
                .with_context(|| format!("saving {}", a.out.display()))?;
            eprintln!("best validation (mean IoU at t0 {score:.4}) at step {at} of {last_step}");
        }
        None => export(&net, last_step)?
            .1
            .save(&a.out)
            .with_context(|| format!("saving {}", a.out.display()))?,
    }
    util::loss_png(&csv_path, &png_path)?;
    eprintln!(
        "wrote {} ({} steps), log {}, curve {}",
        a.out.display(),
        last_step,
        csv_path.display(),
        png_path.display()
    );
    Ok(())
}

/// The follower's loop (`--rank 1`): its share of every step (`batch_of`), the gradients
/// exchanged with the leader, nothing written. Ends when the leader closes the connection
/// (its last step, or an early stop).
#[allow(clippy::too_many_arguments)]
fn follow(
    setup: &Setup,
    mut net: IvmpNet,
    mut optim: ivmp_train::optim::AdamW,
    teacher: Option<&Teacher>,
    start: usize,
    tc: &TrainConfig,
    batch_of: &dyn Fn(usize) -> Result<Vec<ivmp_train::data::Chunk>>,
    mut peer: Option<&mut Peer>,
) -> Result<()> {
    for step in start..tc.steps {
        let batch = batch_of(step)?;
        match train::step_chunks(
            setup,
            net,
            &mut optim,
            teacher,
            &batch,
            tc.lr_at(step),
            peer.as_deref_mut(),
        )? {
            Some((n, _)) => net = n,
            None => {
                eprintln!("follower: the leader ended the run after step {step}");
                return Ok(());
            }
        }
    }
    eprintln!("follower: {} steps done", tc.steps);
    Ok(())
}
