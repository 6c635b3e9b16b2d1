//! Training throughput (small config): median seconds per step and per window of
//! `train::step_chunks` with K windows per chunk and W chunks (threads) per step, after one
//! warm-up step, on full chunks of DATA_DIR. `IVMP_TRAIN_CONV=burn` runs burn's own conv
//! kernels instead of the matrix-product ones (the trainer before issue 15 was burn convs,
//! K = 1, W = 1).
//! `cargo run --release -p ivmp-train --example profile -- DATA_DIR [variant] [K] [W] [steps]`
//! With `IVMP_PEER_SOCKET=PATH` and `IVMP_PEER_RANK=0|1` two such processes (started at the
//! same time, one per rank) train as one with their gradients exchanged (`ivmp_train::peer`,
//! the trainer's `--peer-socket`): W chunks each, 2 W per step; per-window times count both.
//! With `IVMP_TEACHER_CACHE=DIR` the student's random teacher keeps its outputs there (the
//! trainer's `--teacher-cache`): a second run with the same arguments reads them all.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use ivmp::model::arch::Variant;
use ivmp::model::config::ModelConfig;
use ivmp::model::weights::Weights;
use ivmp_train::data::{Load, TrainData};
use ivmp_train::model::IvmpNet;
use ivmp_train::tcache::TeacherCache;
use ivmp_train::train::{self, Setup, Teacher, TrainConfig};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .context("usage: profile DATA_DIR [variant] [K] [W] [steps]")?,
    );
    let variant = Variant::parse(&args.next().unwrap_or_else(|| "ivmp-s-nd".into()))?;
    let k: usize = args.next().map_or(Ok(1), |s| s.parse())?;
    let w: usize = args.next().map_or(Ok(1), |s| s.parse())?;
    let steps: usize = args.next().map_or(Ok(4), |s| s.parse())?;
    let cfg = ModelConfig::small();
    let data = TrainData::open(&dir)?;
    let tc = TrainConfig {
        chunk: k,
        workers: w,
        lambdas: ivmp_train::loss::Lambdas {
            depth: 1.0,
            ..Default::default()
        },
        ..TrainConfig::default()
    };
    let s = Setup::new(&cfg, variant, &data.ds.rig, tc.clone())?;
    let teacher = if variant == Variant::Student {
        let tw = Weights::random(&cfg, Variant::Teacher, 2);
        let cache = std::env::var_os("IVMP_TEACHER_CACHE")
            .map(|root| TeacherCache::open(root.as_ref(), &tw, data.flow_input, &data))
            .transpose()?;
        Some(Teacher {
            arch: tw.arch(),
            net: IvmpNet::from_weights(&tw, &s.idev)?,
            cache,
        })
    } else {
        None
    };
    let init = Weights::random(&cfg, variant, 1);
    let mut net = IvmpNet::from_weights(&init, &s.dev)?;
    let mut optim = train::optimizer(&tc);
    let load = Load {
        flow: variant.has_flow() || teacher.is_some(),
        depth: true,
    };
    let full: Vec<_> = data.chunks(k).into_iter().filter(|c| c.2 == k).collect();
    let mut peer = match (
        std::env::var_os("IVMP_PEER_SOCKET"),
        std::env::var("IVMP_PEER_RANK"),
    ) {
        (Some(p), Ok(r)) => Some(ivmp_train::peer::Peer::connect(p.as_ref(), r.parse()?)?),
        _ => None,
    };
    let (procs, rank) = peer.as_ref().map_or((1, 0), |p| (2, p.rank));
    let mut times = Vec::new();
    let mut phase_sums: Vec<(&str, f64)> = Vec::new();
    for step in 0..=steps {
        let t = Instant::now();
        let batch = (0..w)
            .map(|i| {
                let (sq, j, n) = full[((step * procs + rank) * w + i) % full.len()];
                let what = Teacher::chunk_load(teacher.as_ref(), load, sq, j, n);
                data.chunk(sq, j, n, what)
            })
            .collect::<Result<Vec<_>>>()?;
        let t_load = t.elapsed().as_secs_f64();
        let (n, _) = train::step_chunks(
            &s,
            net,
            &mut optim,
            teacher.as_ref(),
            &batch,
            s.tc.lr,
            peer.as_mut(),
        )?
        .context("the peer closed the connection")?;
        net = n;
        let dt = t.elapsed().as_secs_f64();
        println!("step {step}: {dt:.3} s (load {t_load:.3} s)");
        let phases = ivmp_train::util::take_phases();
        if step > 0 {
            times.push(dt);
            for (name, t) in phases {
                match phase_sums.iter_mut().find(|(n, _)| *n == name) {
                    Some((_, sum)) => *sum += t,
                    None => phase_sums.push((name, t)),
                }
            }
        }
    }
    // Seconds per window of each phase, summed over the timed steps (threads' phases add up).
    let windows = (steps * k * w) as f64;
    for (name, t) in &phase_sums {
        println!("  {name}: {:.3} s/window", t / windows);
    }
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    println!(
        "{} K={k} W={w} P={procs} convs={}: median {med:.3} s/step, {:.3} s/window, {:.0} windows/hour",
        variant.name(),
        if ivmp_train::model::matmul_convs() {
            "matmul"
        } else {
            "burn"
        },
        med / (k * w * procs) as f64,
        3600.0 * (k * w * procs) as f64 / med
    );
    Ok(())
}
