//! Command-line interface: `ivmp info`, `ivmp bench kernels`, `ivmp demo`, `ivmp dataset`, `ivmp sim`.

mod dataset;
pub mod model;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use crate::gpu::{Gpu, GpuOptions};

#[derive(Parser)]
#[command(
    name = "ivmp",
    version,
    about = "Interpretable vision-based motion planning on wgpu"
)]
struct Cli {
    /// Pick the adapter whose name contains this (case-insensitive); default IVMP_ADAPTER, else
    /// the fastest kind available (discrete > integrated > CPU).
    #[arg(long, global = true)]
    adapter: Option<String>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Adapter, backend, limits and features in use.
    Info(InfoArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Data sets: generate, check, import-nuscenes, export-nuscenes.
    Dataset {
        #[command(subcommand)]
        what: dataset::DatasetCmd,
    },
    /// The synthetic world: render a mosaic.
    Sim {
        #[command(subcommand)]
        what: dataset::SimCmd,
    },
    /// Open-loop evaluation on a data set split: IoU per class, L2, collisions, latency.
    Eval(EvalArgs),
    /// Closed-loop driving benchmark in the synthetic world (`drive merge` combines shards).
    #[command(args_conflicts_with_subcommands = true)]
    Drive(DriveArgs),
    /// Open-loop evaluation + closed-loop benchmark of the given weights into a markdown report.
    Report(ReportArgs),
    /// Print the weight schema as markdown (weights/SCHEMA.md).
    WeightsDoc,
    /// Run one sample's five-frame window: the eleven maps as PNG plus JSON.
    Run(RunArgs),
    /// Drive a built-in scene with the shipped student and write pictures.
    Demo(DemoArgs),
}

/// Arguments of `ivmp info`.
#[derive(Args)]
struct InfoArgs {
    #[arg(long)]
    json: bool,
}

/// Arguments of `ivmp eval`.
#[derive(Args)]
struct EvalArgs {
    #[arg(long)]
    data: std::path::PathBuf,
    /// Comma-separated weights files.
    #[arg(long, default_value = "")]
    weights: String,
    #[arg(long, default_value_t = usize::MAX)]
    samples: usize,
    /// A training split: adds the image-free baseline (its per-cell class frequency,
    /// thresholds fitted on that split) as a row.
    #[arg(long)]
    prior: Option<std::path::PathBuf>,
    /// Adds the lift's ceiling: ground-truth depth and classes through the frustum of
    /// `--model` (IoU per class at t0; `src/eval/oracle.rs`).
    #[arg(long)]
    lift_oracle: bool,
    /// Model config of the lift oracle.
    #[arg(long, default_value = "small")]
    model: String,
    /// The teacher's optical flow: estimator (the engine's WGSL estimator, as deployed)
    /// or exact (the world's, an upper bound).
    #[arg(long, default_value = "estimator")]
    flow: String,
    #[arg(long)]
    json: bool,
}

/// Arguments of `ivmp drive` (or its `merge` subcommand).
#[derive(Args)]
struct DriveArgs {
    #[command(subcommand)]
    merge: Option<DriveCmd>,
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// seen or unseen town families.
    #[arg(long, default_value = "seen")]
    towns: String,
    /// A weights file, `constant-velocity`, or `expert` (the world's privileged driver).
    #[arg(long, default_value = "constant-velocity")]
    variant: String,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Run episodes i, i+n, i+2n, ... as `i/n` (array jobs).
    #[arg(long, default_value = "0/1")]
    shard: String,
    #[arg(long)]
    json: bool,
    /// A scripted scenario (see `--list-scenarios`) or `all`; `--episodes` seeds each.
    #[arg(long)]
    scenario: Option<String>,
    /// Print the scenarios with what each tests and its success rule, and exit.
    #[arg(long)]
    list_scenarios: bool,
    /// With `--scenario` and a weights file: write `<DIR>/<scenario>.png`, the network's maps
    /// and plan at the most critical moment of the shard's first episode.
    #[arg(long)]
    pictures: Option<std::path::PathBuf>,
}

/// Arguments of `ivmp report`.
#[derive(Args)]
struct ReportArgs {
    #[arg(long)]
    data: std::path::PathBuf,
    /// Comma-separated weights files.
    #[arg(long, default_value = "")]
    weights: String,
    #[arg(long, default_value_t = 500)]
    samples: usize,
    /// Episodes per variant (half seen, half unseen towns).
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    #[arg(long, default_value = "report")]
    out: std::path::PathBuf,
    /// Comma-separated `ivmp eval --json` files to use instead of evaluating.
    #[arg(long)]
    eval_json: Option<String>,
    /// Comma-separated (merged) `ivmp drive --json` files to use instead of driving.
    #[arg(long)]
    drive_json: Option<String>,
    /// An `ivmp bench engine --json` file to use instead of measuring the deployed latency.
    #[arg(long)]
    engine_json: Option<std::path::PathBuf>,
    /// Timed frames per variant when the report measures the latency (0: skip).
    #[arg(long, default_value_t = 40)]
    latency_frames: usize,
}

/// Arguments of `ivmp run`.
#[derive(Args)]
struct RunArgs {
    #[arg(long)]
    weights: std::path::PathBuf,
    #[arg(long)]
    data: std::path::PathBuf,
    #[arg(long, default_value_t = 0)]
    index: usize,
    #[arg(long)]
    out: std::path::PathBuf,
    #[arg(long)]
    json: bool,
    /// Model config to read a weights file without ivmp metadata as (e.g. one saved from a
    /// PyTorch state_dict); needs --variant.
    #[arg(long, requires = "variant")]
    config: Option<String>,
    /// Variant to read such a file as: ivmp-t, ivmp-s, ivmp-s-nd or ivmp-il; needs --config.
    #[arg(long, requires = "config")]
    variant: Option<String>,
}

/// Arguments of `ivmp demo`.
#[derive(Args)]
struct DemoArgs {
    #[arg(long, default_value = "demo-out")]
    out: std::path::PathBuf,
    /// Weights file (default: the student embedded in the binary).
    #[arg(long)]
    weights: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Closed-loop seconds after the 2 s history.
    #[arg(long, default_value_t = 6.0)]
    seconds: f32,
}

#[derive(Subcommand)]
enum DriveCmd {
    /// Combine `ivmp drive --json` shard outputs (files) into one report.
    Merge { files: Vec<std::path::PathBuf> },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Roofline, then every kernel at the models' shapes.
    Kernels(KernelsArgs),
    /// Lift + splat (gather vs scatter vs CPU) at the small and paper configs.
    Splat(SplatArgs),
    /// Per-frame latency of S and T, streaming and full, small and paper configs.
    Frame(FrameArgs),
    /// Deployed latency: `Engine::step` of several weights (default: seeded S and T of the small
    /// config) on the same world frames, interleaved in one run; the teacher's includes its
    /// GPU optical flow.
    Engine(EngineArgs),
    /// Planner: sampling, cost + argmin on the GPU and the CPU reference, N = 1024/4096/16384.
    Planner(PlannerArgs),
    /// Soak: drive the world for N frames through the whole pipeline; frame times, resident
    /// memory, GPU bytes, errors and per-frame output hashes.
    Soak(SoakArgs),
}

/// Arguments of `ivmp bench kernels`.
#[derive(Args)]
struct KernelsArgs {
    #[arg(long)]
    json: bool,
    /// FMA/kernel sample pairs per kernel (>= 10).
    #[arg(long, default_value_t = 15)]
    samples: usize,
}

/// Arguments of `ivmp bench splat`.
#[derive(Args)]
struct SplatArgs {
    #[arg(long)]
    json: bool,
    #[arg(long, default_value_t = 15)]
    samples: usize,
}

/// Arguments of `ivmp bench frame`.
#[derive(Args)]
struct FrameArgs {
    #[arg(long)]
    json: bool,
    #[arg(long, default_value_t = 5)]
    samples: usize,
    /// Comma-separated configs.
    #[arg(long, default_value = "small,paper")]
    configs: String,
    /// Also profile `Engine::step` of S and T per config (streaming, world frames): GPU
    /// time per node and kernel, host phases (upload, submit, GPU, readback, planner
    /// decode and output copies), medians over `--samples` x 4 frames.
    #[arg(long)]
    profile: bool,
}

/// Arguments of `ivmp bench engine`.
#[derive(Args)]
struct EngineArgs {
    #[arg(long)]
    json: bool,
    /// Timed frames per variant.
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Comma-separated weights files of one config.
    #[arg(long)]
    weights: Option<String>,
    #[arg(long, default_value_t = 7000)]
    seed: u64,
    /// GPU time per node and host phases per variant (one compute pass per node, so the
    /// step times are those of the profiled engines).
    #[arg(long)]
    profile: bool,
}

/// Arguments of `ivmp bench planner`.
#[derive(Args)]
struct PlannerArgs {
    #[arg(long)]
    json: bool,
    /// Timed repetitions per N (median, >= 5).
    #[arg(long, default_value_t = 15)]
    samples: usize,
}

/// Arguments of `ivmp bench soak`.
#[derive(Args)]
struct SoakArgs {
    #[arg(long, default_value_t = 10000)]
    frames: usize,
    #[arg(long)]
    json: bool,
    /// Weights file (default: the embedded student).
    #[arg(long)]
    weights: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 7000)]
    seed: u64,
    /// Write `frame hash` per line here (determinism checks across processes).
    #[arg(long)]
    hashes: Option<std::path::PathBuf>,
    /// Do not hand free heap pages back at the two episode-boundary samples (no trimmed
    /// figures; the per-frame resident memory then follows no trim).
    #[arg(long)]
    no_trim: bool,
}

/// Opens the GPU (the `--adapter` pick, if any) for a subcommand that needs one.
fn gpu(adapter: &Option<String>) -> Result<Gpu> {
    Gpu::new(&GpuOptions {
        adapter: adapter.clone(),
    })
    .context("opening the GPU")
}

/// Whether [`ensure_lp_threads`] set `LP_NUM_THREADS` (shown by `ivmp info`).
static LP_SET: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// lavapipe renders on one thread unless `LP_NUM_THREADS` is set before the first Vulkan
/// instance; the CLI sets it to the core count when unset (the library never touches the
/// environment). Also silences the Vulkan loader's warning about a missing XDG_RUNTIME_DIR.
pub fn ensure_lp_threads() {
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: called first thing in `main`, before any other thread or wgpu instance
        // exists; the driver reads the variable only when an instance is created.
        unsafe { std::env::set_var("LP_NUM_THREADS", n.to_string()) };
        LP_SET.store(true, std::sync::atomic::Ordering::SeqCst);
    }
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: as above.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir()) };
    }
}

/// Parses the command line and runs the subcommand.
pub fn main() -> Result<()> {
    ensure_lp_threads();
    let cli = Cli::parse();
    let adapter = &cli.adapter;
    match cli.cmd {
        Cmd::Info(a) => cmd_info(adapter, a),
        Cmd::Eval(a) => cmd_eval(adapter, a),
        Cmd::Drive(DriveArgs {
            merge: Some(DriveCmd::Merge { files }),
            ..
        }) => cmd_drive_merge(&files),
        Cmd::Drive(a) => cmd_drive(a),
        Cmd::Report(a) => cmd_report(adapter, a),
        Cmd::WeightsDoc => cmd_weights_doc(),
        Cmd::Run(a) => cmd_run(adapter, a),
        Cmd::Bench { what } => cmd_bench(adapter, what),
        Cmd::Dataset { what } => dataset::run_dataset(what),
        Cmd::Sim { what } => dataset::run_sim(what),
        Cmd::Demo(a) => cmd_demo(a),
    }
}

/// `ivmp info`: the adapter, the model configs and the embedded weights, as text or JSON.
fn cmd_info(adapter: &Option<String>, InfoArgs { json }: InfoArgs) -> Result<()> {
    let g = gpu(adapter)?;
    let mut s = g.summary();
    s.lp_num_threads.set_by_ivmp = LP_SET.load(std::sync::atomic::Ordering::SeqCst);
    let models = model::model_summary()?;
    let embedded = crate::engine::embedded_weights().ok().map(|w| {
        serde_json::json!({
            "variant": w.variant.name(),
            "hash": format!("{:016x}", w.hash()),
            "backbone_norm": w.backbone_norm.name(),
            "map_pos_weight": w.calibration.pos_weight,
        })
    });
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "adapter": s,
                "models": models,
                "embedded_weights": embedded,
            }))?
        );
    } else {
        println!("adapter:  {} ({}, {})", s.name, s.device_type, s.backend);
        println!("driver:   {} {}", s.driver, s.driver_info);
        println!(
            "LP_NUM_THREADS: {}{}",
            s.lp_num_threads.value.as_deref().unwrap_or("unset"),
            if s.lp_num_threads.set_by_ivmp {
                " (set by ivmp to the core count)"
            } else {
                ""
            }
        );
        println!("features: {}", s.features_in_use.join(", "));
        println!(
            "limits:   storage binding {} MiB, buffer {} MiB, workgroup memory {} KiB, {} invocations/workgroup",
            s.max_storage_buffer_binding_size >> 20,
            s.max_buffer_size >> 20,
            s.max_compute_workgroup_storage_size >> 10,
            s.max_compute_invocations_per_workgroup
        );
        model::print_model_summary(&models);
        match &embedded {
            Some(e) => println!(
                "embedded weights: {} (hash {}, backbone_norm {}, map_pos_weight {})",
                e["variant"], e["hash"], e["backbone_norm"], e["map_pos_weight"]
            ),
            None => println!("embedded weights: none (not trained yet)"),
        }
    }
    Ok(())
}

/// `ivmp eval`: open-loop reports of the weights, the prior and the lift oracle on a split.
fn cmd_eval(adapter: &Option<String>, a: EvalArgs) -> Result<()> {
    let EvalArgs {
        data,
        weights,
        samples,
        prior,
        lift_oracle,
        model,
        flow,
        json,
    } = a;
    let flow = crate::data::flow_est::FlowInput::parse(&flow)
        .ok_or_else(|| anyhow::anyhow!("--flow {flow:?}: expected estimator or exact"))?;
    if weights.trim().is_empty() && prior.is_none() && !lift_oracle {
        anyhow::bail!("ivmp eval needs --weights FILES, --prior TRAIN_DIR and/or --lift-oracle");
    }
    let ds = crate::data::Dataset::open(&data)?;
    let oracle = if lift_oracle {
        let cfg = crate::model::config::ModelConfig::by_name(&model)?;
        Some(crate::eval::oracle::lift_oracle(&ds, &cfg, samples)?)
    } else {
        None
    };
    let prior = match &prior {
        Some(p) => Some(
            crate::eval::prior::Prior::fit(&crate::data::Dataset::open(p)?, usize::MAX)?
                .score(&ds, samples)?,
        ),
        None => None,
    };
    let g = gpu(adapter)?;
    let mut reports = Vec::new();
    for p in weights.split(',').filter(|p| !p.trim().is_empty()) {
        let w = crate::model::weights::Weights::load(std::path::Path::new(p.trim()))?;
        reports.push(crate::eval::open_loop::evaluate(
            &g,
            &w,
            &ds,
            samples,
            p.trim(),
            flow,
        )?);
    }
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "adapter": g.info.name, "reports": reports, "prior": prior, "lift_oracle": oracle })
            )?
        );
    } else {
        print!(
            "{}",
            crate::eval::open_loop::table(&reports, prior.as_ref(), &g.info.name)
        );
        let intervals = crate::eval::report::ordering_intervals(&reports);
        if !intervals.is_empty() {
            print!("\n{}", crate::eval::report::ordering_table(&intervals));
        }
        if let Some(o) = &oracle {
            print!("\n{}", o.table());
        }
    }
    Ok(())
}

/// `ivmp drive merge`: combines `ivmp drive --json` shard files into one report on stdout (a
/// list, one report per scenario, when the shards hold several scenarios).
fn cmd_drive_merge(files: &[std::path::PathBuf]) -> Result<()> {
    use crate::eval::drive::DriveReport;
    let mut parts = Vec::new();
    for f in files {
        parts.extend(crate::eval::drive::read_reports(f)?);
    }
    let mut groups: Vec<(String, Vec<DriveReport>)> = Vec::new();
    for p in parts {
        match groups.iter_mut().find(|g| g.0 == p.scenario) {
            Some(g) => g.1.push(p),
            None => groups.push((p.scenario.clone(), vec![p])),
        }
    }
    let mut merged = groups
        .into_iter()
        .map(|(_, g)| DriveReport::merge(g))
        .collect::<crate::Result<Vec<_>>>()?;
    let text = if merged.len() == 1 {
        serde_json::to_string_pretty(&merged.remove(0))?
    } else {
        serde_json::to_string_pretty(&merged)?
    };
    println!("{text}");
    Ok(())
}

/// `ivmp drive`: the closed-loop benchmark of one policy (baseline or weights) on a shard.
fn cmd_drive(a: DriveArgs) -> Result<()> {
    let DriveArgs {
        merge: _,
        episodes,
        towns,
        variant,
        seed,
        shard,
        json,
        scenario,
        list_scenarios,
        pictures,
    } = a;
    use crate::sim::ScenarioKind;
    if list_scenarios {
        for k in ScenarioKind::ALL {
            println!("{:<20} {}", k.name(), k.description());
        }
        return Ok(());
    }
    let kinds: Option<Vec<ScenarioKind>> = match scenario.as_deref() {
        None => None,
        Some("all") => Some(ScenarioKind::ALL.to_vec()),
        Some(n) => Some(vec![ScenarioKind::parse(n).with_context(|| {
            format!("--scenario {n:?}: not a scenario (`ivmp drive --list-scenarios`, or all)")
        })?]),
    };
    anyhow::ensure!(
        pictures.is_none() || kinds.is_some(),
        "--pictures needs --scenario"
    );
    anyhow::ensure!(
        towns == "seen" || towns == "unseen",
        "--towns {towns:?}: seen or unseen"
    );
    let (i, n) = shard
        .split_once('/')
        .and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)))
        .filter(|(i, n)| *n > 0 && i < n)
        .with_context(|| format!("--shard {shard:?}: expected i/n with i < n"))?;
    use crate::eval::drive::{Driver, Policy};
    let baseline = match variant.as_str() {
        "constant-velocity" => Some(Policy::ConstantVelocity),
        "expert" => Some(Policy::Expert),
        _ => None,
    };
    let (policy, cfg, name) = if let Some(policy) = baseline {
        (
            policy,
            crate::model::config::ModelConfig::small(),
            variant.clone(),
        )
    } else {
        let w = crate::model::weights::Weights::load(std::path::Path::new(&variant))?;
        let cfg = w.config.clone();
        let name = w.variant.name().to_string();
        (Policy::Net(Box::new(Driver::engine(w)?)), cfg, name)
    };
    let mut driver = Driver::new(policy, &cfg, seed)?;
    if let Some(kinds) = kinds {
        return drive_scenarios(
            &mut driver,
            &name,
            &towns,
            &kinds,
            episodes,
            seed,
            (i, n),
            json,
            pictures.as_deref(),
        );
    }
    let r = crate::eval::drive::run(&mut driver, &name, &towns, episodes, seed, (i, n))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} in {} towns: {} episodes, success rate {:.3}, right-lane rate {:.3}, failures {:?}",
            r.variant, r.towns, r.episodes, r.success_rate, r.right_lane_rate, r.failures
        );
    }
    Ok(())
}

/// `ivmp drive --scenario`: each scenario's report (a JSON list for several), and the pictures.
#[allow(clippy::too_many_arguments)]
fn drive_scenarios(
    driver: &mut crate::eval::drive::Driver,
    name: &str,
    towns: &str,
    kinds: &[crate::sim::ScenarioKind],
    episodes: usize,
    seed: u64,
    shard: (usize, usize),
    json: bool,
    pictures: Option<&std::path::Path>,
) -> Result<()> {
    let mut reports = Vec::new();
    for &k in kinds {
        let mut critical = None;
        let keep = pictures.is_some().then_some(&mut critical);
        let r =
            crate::eval::drive::run_scenario(driver, name, towns, k, episodes, seed, shard, keep)?;
        if let (Some(dir), Some(c)) = (pictures, &critical) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let p = dir.join(format!("{}.png", k.name()));
            crate::eval::demo::save_critical(c, &p)?;
        }
        if !json {
            println!(
                "{:<20} {} in {} towns: {} episodes, success rate {:.3}, min TTC {}, failures {:?}",
                k.name(),
                r.variant,
                r.towns,
                r.episodes,
                r.success_rate,
                r.min_ttc.map_or("-".into(), |t| format!("{t:.1} s")),
                r.failures
            );
        }
        reports.push(r);
    }
    if json {
        let text = if reports.len() == 1 {
            serde_json::to_string_pretty(&reports[0])?
        } else {
            serde_json::to_string_pretty(&reports)?
        };
        println!("{text}");
    }
    Ok(())
}

/// `ivmp report`: the markdown report (open loop, closed loop, latency) of the weights.
fn cmd_report(adapter: &Option<String>, a: ReportArgs) -> Result<()> {
    let ReportArgs {
        data,
        weights,
        samples,
        episodes,
        seed,
        out,
        eval_json,
        drive_json,
        engine_json,
        latency_frames,
    } = a;
    let g = gpu(adapter)?;
    let ws: Vec<&std::path::Path> = weights
        .split(',')
        .filter(|p| !p.trim().is_empty())
        .map(|p| std::path::Path::new(p.trim()))
        .collect();
    let list = |s: &Option<String>| -> Vec<std::path::PathBuf> {
        s.iter()
            .flat_map(|s| s.split(','))
            .filter(|p| !p.trim().is_empty())
            .map(|p| std::path::PathBuf::from(p.trim()))
            .collect()
    };
    let opts = crate::eval::report::ReportOptions {
        data: &data,
        weights: ws,
        samples,
        episodes,
        seed,
        eval_json: list(&eval_json),
        drive_json: list(&drive_json),
        engine_json,
        latency_frames,
    };
    print!("{}", crate::eval::report::run(&g, &opts, &out)?);
    Ok(())
}

/// `ivmp weights-doc`: the weight schema as markdown.
fn cmd_weights_doc() -> Result<()> {
    print!("{}", crate::model::arch::schema_markdown());
    Ok(())
}

/// `ivmp run`: one sample's window through the weights, maps as PNG plus JSON.
fn cmd_run(adapter: &Option<String>, a: RunArgs) -> Result<()> {
    let RunArgs {
        weights,
        data,
        index,
        out,
        json,
        config,
        variant,
    } = a;
    let assumed = match (config, variant) {
        (Some(c), Some(v)) => Some((
            crate::model::config::ModelConfig::by_name(&c)?,
            crate::model::arch::Variant::parse(&v)?,
        )),
        _ => None,
    };
    let g = gpu(adapter)?;
    model::run(&g, &weights, &data, index, &out, json, assumed)?;
    Ok(())
}

/// `ivmp bench ...`: runs one benchmark.
fn cmd_bench(adapter: &Option<String>, what: BenchCmd) -> Result<()> {
    match what {
        BenchCmd::Kernels(a) => bench_kernels(adapter, a),
        BenchCmd::Splat(a) => bench_splat(adapter, a),
        BenchCmd::Frame(a) => bench_frame(adapter, a),
        BenchCmd::Engine(a) => bench_engine(adapter, a),
        BenchCmd::Planner(a) => bench_planner(adapter, a),
        BenchCmd::Soak(a) => bench_soak(adapter, a),
    }
}

/// `ivmp bench kernels`: the roofline and every kernel at the models' shapes.
fn bench_kernels(
    adapter: &Option<String>,
    KernelsArgs { json, samples }: KernelsArgs,
) -> Result<()> {
    let g = gpu(adapter)?;
    let r = crate::bench::kernels::run(&g, samples, |name| {
        if !json {
            eprintln!("  bench {name}");
        }
    })?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", crate::bench::kernels::table(&r));
    }
    Ok(())
}

/// `ivmp bench splat`: lift + splat variants at the small and paper configs.
fn bench_splat(adapter: &Option<String>, SplatArgs { json, samples }: SplatArgs) -> Result<()> {
    let g = gpu(adapter)?;
    let r = crate::bench::splat::run(&g, samples)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", crate::bench::splat::table(&r));
    }
    Ok(())
}

/// `ivmp bench frame`: per-frame latency of S and T per config, optionally profiled.
fn bench_frame(adapter: &Option<String>, a: FrameArgs) -> Result<()> {
    let FrameArgs {
        json,
        samples,
        configs,
        profile,
    } = a;
    let g = gpu(adapter)?;
    let cfgs = configs
        .split(',')
        .map(|n| crate::model::config::ModelConfig::by_name(n.trim()))
        .collect::<crate::Result<Vec<_>>>()?;
    let mut r = crate::bench::frame::run(&g, &cfgs, samples.max(1), |what| {
        if !json {
            eprintln!("  bench frame {what}");
        }
    })?;
    if profile {
        use crate::model::arch::Variant;
        for cfg in &cfgs {
            if !json {
                eprintln!("  bench frame --profile {}", cfg.name);
            }
            let ws = [Variant::Student, Variant::Teacher]
                .iter()
                .map(|&v| crate::model::weights::Weights::random(cfg, v, 1))
                .collect();
            r.profiles.push(crate::eval::latency::run(
                GpuOptions {
                    adapter: adapter.clone(),
                },
                ws,
                samples.max(1) * 4,
                7000,
                true,
                |_| {},
            )?);
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", crate::bench::frame::table(&r));
    }
    Ok(())
}

/// `ivmp bench engine`: deployed `Engine::step` latency of several weights, interleaved.
fn bench_engine(adapter: &Option<String>, a: EngineArgs) -> Result<()> {
    let EngineArgs {
        json,
        frames,
        weights,
        seed,
        profile,
    } = a;
    use crate::model::weights::Weights;
    let ws = match weights {
        Some(list) => list
            .split(',')
            .map(|p| Weights::load(std::path::Path::new(p.trim())))
            .collect::<crate::Result<Vec<_>>>()?,
        None => {
            let cfg = crate::model::config::ModelConfig::small();
            use crate::model::arch::Variant;
            [Variant::Student, Variant::Teacher]
                .iter()
                .map(|&v| Weights::random(&cfg, v, 1))
                .collect()
        }
    };
    let bar = indicatif::ProgressBar::new(frames as u64);
    let r = crate::eval::latency::run(
        GpuOptions {
            adapter: adapter.clone(),
        },
        ws,
        frames,
        seed,
        profile,
        |n| bar.set_position(n as u64),
    )?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", crate::eval::latency::table(&r));
    }
    Ok(())
}

/// `ivmp bench planner`: GPU and CPU planner timings at three sample counts.
fn bench_planner(
    adapter: &Option<String>,
    PlannerArgs { json, samples }: PlannerArgs,
) -> Result<()> {
    let g = gpu(adapter)?;
    let r = crate::bench::planner::run(&g, samples, |what| {
        if !json {
            eprintln!("  bench planner {what}");
        }
    })?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", crate::bench::planner::table(&r));
    }
    Ok(())
}

/// `ivmp bench soak`: drives the whole pipeline for many frames; fails if any frame failed.
fn bench_soak(adapter: &Option<String>, a: SoakArgs) -> Result<()> {
    let SoakArgs {
        frames,
        json,
        weights,
        seed,
        hashes,
        no_trim,
    } = a;
    let w = match weights {
        Some(p) => crate::model::weights::Weights::load(&p)?,
        None => crate::engine::embedded_weights()?,
    };
    let mut file = match &hashes {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let bar = indicatif::ProgressBar::new(frames as u64);
    let r = crate::bench::soak::run(
        GpuOptions {
            adapter: adapter.clone(),
        },
        w,
        frames,
        seed,
        !no_trim,
        file.as_mut().map(|f| f as &mut dyn std::io::Write),
        |n| {
            bar.set_position(n as u64);
            // A log line every 1000 frames, so a cut soak still shows its trend.
            if n % 1000 == 0 {
                let (rss, peak) = crate::bench::soak::rss_kib();
                bar.suspend(|| eprintln!("soak frame {n}: RSS {rss} KiB (peak {peak} KiB)"));
            }
        },
    )?;
    bar.finish_and_clear();
    if let Some(mut f) = file {
        std::io::Write::flush(&mut f)?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print_soak(&r);
    }
    if r.errors > 0 {
        anyhow::bail!(
            "{} of {} frames failed; first: {}",
            r.errors,
            r.frames,
            r.first_error.unwrap_or_default()
        );
    }
    Ok(())
}

/// The one-line text summary of a soak run.
fn print_soak(r: &crate::bench::soak::SoakReport) {
    println!(
        "{} frames ({} episodes) on {}: {} errors, step median {:.1} ms, p99 {:.1} ms; \
         RSS {} KiB after warm-up, {} KiB final ({:+.2} %), peak {} KiB; between episodes {} -> {} KiB ({:+.2} %), {}; GPU buffers {} B; last hash {}",
        r.frames,
        r.episodes,
        r.adapter,
        r.errors,
        r.median_ms,
        r.p99_ms,
        r.rss_after_warmup_kib,
        r.rss_final_kib,
        r.rss_growth_percent,
        r.rss_peak_kib,
        r.rss_between_episodes_warm_kib,
        r.rss_between_episodes_final_kib,
        r.rss_between_episodes_growth_percent,
        match (
            r.rss_trimmed_between_episodes_warm_kib,
            r.rss_trimmed_between_episodes_final_kib,
            r.rss_trimmed_between_episodes_growth_percent,
        ) {
            (Some(a), Some(b), Some(g)) => format!("trimmed {a} -> {b} KiB ({g:+.2} %)"),
            _ => "not trimmed".into(),
        },
        r.gpu_buffer_bytes,
        r.last_hash
    );
}

/// `ivmp demo`: drives a built-in scene with the weights and writes pictures and costs.
fn cmd_demo(a: DemoArgs) -> Result<()> {
    let DemoArgs {
        out,
        weights,
        seed,
        seconds,
    } = a;
    let w = match weights {
        Some(p) => crate::model::weights::Weights::load(&p)?,
        None => crate::engine::embedded_weights()?,
    };
    let s = crate::eval::demo::run(crate::eval::demo::DemoOptions {
        out: out.clone(),
        seed,
        seconds,
        weights: w,
    })?;
    println!("{}", crate::eval::demo::describe(&s));
    println!("pictures and costs.json in {}", out.display());
    Ok(())
}
