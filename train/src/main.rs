//! ivmp-train: trains one IVMP variant on a dataset directory and writes runtime weights
//! (safetensors with config, variant, seeds and steps in the metadata); checkpoints
//! atomically every few minutes, resumes, logs a CSV and draws the loss curve as a PNG.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp_train::data::TrainData;
use ivmp_train::model::IvmpNet;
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
    /// Steps to train (overrides the config file).
    #[arg(long)]
    steps: Option<usize>,
    /// Continue from a checkpoint written by an earlier run.
    #[arg(long)]
    resume: Option<PathBuf>,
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
    let data = TrainData::open(&a.data)?;
    let val = a.val.as_deref().map(TrainData::open).transpose()?;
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
            Some(Teacher {
                arch: w.arch(),
                net: IvmpNet::from_weights(&w, &setup.idev)?,
            })
        }
        (None, Variant::Student) => {
            bail!("ivmp-s is distilled: pass --teacher weights/ivmp-t.safetensors")
        }
        _ => None,
    };
    // The student reads flow too: its frozen teacher needs it.
    let need_flow = variant.has_flow() || teacher.is_some();
    let log_dir = a
        .log_dir
        .clone()
        .unwrap_or_else(|| a.out.parent().unwrap_or(Path::new(".")).to_path_buf());
    std::fs::create_dir_all(&log_dir).with_context(|| format!("creating {}", log_dir.display()))?;
    let stem = a
        .out
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("run")
        .to_string();
    let ckpt = log_dir.join(format!("{stem}.ckpt.safetensors"));
    let csv_path = log_dir.join(format!("{stem}.csv"));
    let png_path = log_dir.join(format!("{stem}.loss.png"));

    let (init, start) = match &a.resume {
        Some(p) => {
            let w = Weights::load(p)?;
            if w.variant != variant {
                bail!(
                    "{} holds {} weights, not {}",
                    p.display(),
                    w.variant.name(),
                    variant.name()
                );
            }
            let s: usize = w
                .metadata
                .get("steps")
                .and_then(|v| v.parse().ok())
                .unwrap_or(0);
            (w, s)
        }
        None => (Weights::random(&cfg, variant, tc.seed), 0),
    };
    let mut meta = init.metadata.clone();
    meta.insert("trained".into(), "true (ivmp-train)".into());
    meta.insert("seed".into(), tc.seed.to_string());
    meta.insert("train_data".into(), a.data.display().to_string());
    meta.insert("train_data_seed".into(), data.ds.meta.seed.to_string());
    meta.insert("train_samples".into(), data.items.len().to_string());
    meta.insert("train_config".into(), serde_json::to_string(&tc)?);
    if let Some(t) = &a.teacher {
        meta.insert("teacher".into(), t.display().to_string());
    }
    let like = Weights {
        metadata: meta,
        ..init.clone()
    };
    let mut net = IvmpNet::from_weights(&init, &setup.dev)?;
    let mut optim = train::optimizer(&tc);
    let order = util::order(data.items.len(), tc.seed, tc.steps.max(start + 1));
    let val_wins = match &val {
        Some(v) => (0..v.items.len().min(tc.val_samples))
            .map(|i| {
                v.window(
                    i * v.items.len() / tc.val_samples.min(v.items.len()),
                    variant.has_flow(),
                )
            })
            .collect::<Result<Vec<_>>>()?,
        None => Vec::new(),
    };
    if start >= tc.steps {
        // Nothing left to train: evaluate the given weights (e.g. `--resume W --steps 0`).
        if val_wins.is_empty() {
            bail!(
                "{} already has {start} of {} steps and no --val was given",
                a.out.display(),
                tc.steps
            );
        }
        let r = train::validate(&setup, &net, &val_wins)?;
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    let new_csv = start == 0 || !csv_path.exists();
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
            "step,seconds,total,L_M,L_P,L_DM,L_DP,L_DF,L_IL,val_iou_drivable,val_iou_lane,val_iou_vehicle,val_iou_pedestrian,val_l2"
        )?;
    }
    let bar = ProgressBar::new(tc.steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}")
            .expect("template"),
    );
    bar.set_position(start as u64);
    let mut last_ckpt = Instant::now();
    // Early stop: the validation score is the mean IoU over the four classes; the run keeps
    // the weights of its best validation (`<stem>.best.safetensors`) and ships those.
    let best_path = log_dir.join(format!("{stem}.best.safetensors"));
    let mut best: Option<(f32, usize)> = None;
    let mut stale = 0usize;
    let mut last_step = tc.steps;
    let save = |net: &IvmpNet, steps: usize, path: &Path| -> Result<()> {
        let mut w = net.valid_weights(&like)?;
        w.metadata.insert("steps".into(), steps.to_string());
        w.save(path)
            .with_context(|| format!("saving {}", path.display()))
    };
    for (step, &item) in order.iter().enumerate().take(tc.steps).skip(start) {
        let t0 = Instant::now();
        let win = data.window(item, need_flow)?;
        let (n, parts) = train::step(&setup, net, &mut optim, teacher.as_ref(), &win)?;
        net = n;
        let dt = t0.elapsed().as_secs_f64();
        let mut vals = String::new();
        if !val_wins.is_empty() && ((step + 1) % tc.val_every == 0 || step + 1 == tc.steps) {
            let r = train::validate(&setup, &net, &val_wins)?;
            vals = format!(
                "{:.4},{:.4},{:.4},{:.4},{:.3}",
                r.iou[0], r.iou[1], r.iou[2], r.iou[3], r.l2
            );
            let msg = format!(
                "step {}: val IoU d/l/v/p {:.3}/{:.3}/{:.3}/{:.3}, L2 {:.2} m, w {:?}",
                step + 1,
                r.iou[0],
                r.iou[1],
                r.iou[2],
                r.iou[3],
                r.l2,
                r.w
            );
            if bar.is_hidden() {
                eprintln!("{msg}");
            } else {
                bar.println(msg);
            }
            let score = r.iou.iter().sum::<f32>() / r.iou.len() as f32;
            if best.is_none_or(|(b, _)| score > b) {
                best = Some((score, step + 1));
                stale = 0;
                save(&net, step + 1, &best_path)?;
            } else {
                stale += 1;
            }
            if tc.patience > 0 && stale >= tc.patience {
                last_step = step + 1;
                eprintln!("early stop at step {last_step}: no better validation in {stale} checks");
            }
        } else {
            vals.push_str(",,,,");
        }
        let g = |k: &str| parts.get(k).map(|v| format!("{v:.5}")).unwrap_or_default();
        writeln!(
            csv,
            "{},{dt:.3},{},{},{},{},{},{},{},{vals}",
            step + 1,
            g("total"),
            g("L_M"),
            g("L_P"),
            g("L_DM"),
            g("L_DP"),
            g("L_DF"),
            g("L_IL")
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
            save(&net, step + 1, &ckpt)?;
            util::loss_png(&csv_path, &png_path)?;
            last_ckpt = Instant::now();
        }
    }
    bar.finish();
    save(&net, last_step, &ckpt)?;
    match best {
        Some((score, at)) => {
            let mut w = Weights::load(&best_path)?;
            w.metadata
                .insert("trained_steps".into(), last_step.to_string());
            w.metadata
                .insert("val_mean_iou".into(), format!("{score:.4}"));
            w.save(&a.out)
                .with_context(|| format!("saving {}", a.out.display()))?;
            eprintln!("best validation (mean IoU {score:.4}) at step {at} of {last_step}");
        }
        None => save(&net, last_step, &a.out)?,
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
