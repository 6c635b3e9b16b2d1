//! `ivmp dataset generate|check` and `ivmp sim render`: write a data set with a progress bar,
//! validate one (text or JSON with keys samples, cameras, past_frames, future_steps,
//! class_shares), and render one frame of the world as a mosaic PNG.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Subcommand;

use crate::data::{self, GenOptions, Split};
use crate::geometry::Rig;
use crate::sim::{Environment, FRAME_DT, TownFamily, Weather, World, WorldParams, labels, mosaic};

#[derive(Subcommand)]
pub enum DatasetCmd {
    /// Generate a split: drives in seeded synthetic towns, sharded one directory per drive.
    Generate {
        #[arg(long)]
        out: PathBuf,
        /// train, val or test (disjoint seed ranges).
        #[arg(long, default_value = "train")]
        split: String,
        #[arg(long, default_value_t = 100)]
        samples: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 176)]
        width: u32,
        #[arg(long, default_value_t = 64)]
        height: u32,
        /// Label grid cells per side (cell size 0.5 m by default).
        #[arg(long, default_value_t = 128)]
        cells: usize,
        #[arg(long, default_value_t = 0.5)]
        cell: f32,
        #[arg(long, default_value_t = 50)]
        samples_per_drive: usize,
    },
    /// Validate every file and print counts.
    Check {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum SimCmd {
    /// Render one frame as a mosaic: cameras, depth, flow, BEV labels + expert trajectory.
    Render {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 352)]
        width: u32,
        #[arg(long, default_value_t = 128)]
        height: u32,
        /// grid, suburb, downtown or unseen.
        #[arg(long, default_value = "grid")]
        family: String,
        /// clear, overcast, fog, dusk or night (default: drawn from the seed).
        #[arg(long)]
        weather: Option<String>,
        #[arg(long, default_value_t = 0.8)]
        density: f32,
    },
}

pub fn run_dataset(cmd: DatasetCmd) -> Result<()> {
    match cmd {
        DatasetCmd::Generate {
            out,
            split,
            samples,
            seed,
            width,
            height,
            cells,
            cell,
            samples_per_drive,
        } => {
            let split = Split::parse(&split)
                .with_context(|| format!("--split {split:?}: use train, val or test"))?;
            if samples == 0 || width < 8 || height < 8 || cells == 0 || cell <= 0.0 {
                bail!("--samples, --width/--height (>= 8), --cells and --cell must be positive");
            }
            let half = cells as f32 * cell * 0.5;
            let opt = GenOptions {
                width,
                height,
                grid: crate::ops::warp::BevGrid {
                    x_max: half,
                    y_max: half,
                    cell,
                    rows: cells,
                    cols: cells,
                },
                samples_per_drive,
                ..GenOptions::default()
            };
            let bar = indicatif::ProgressBar::new(samples as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} samples, {per_sec}, eta {eta}",
                )
                .expect("progress template"),
            );
            let t = std::time::Instant::now();
            let meta = data::generate(&out, split, samples, seed, &opt, |n| {
                bar.set_position(n as u64)
            })
            .with_context(|| format!("generating {}", out.display()))?;
            bar.finish_and_clear();
            let secs = t.elapsed().as_secs_f64();
            println!(
                "wrote {} samples in {} sequences to {} in {:.1} s ({:.2} samples/s)",
                meta.samples,
                meta.sequences.len(),
                out.display(),
                secs,
                meta.samples as f64 / secs
            );
        }
        DatasetCmd::Check { dir, json } => {
            let r = data::check(&dir).with_context(|| format!("checking {}", dir.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "ok: {} samples, {} sequences, {} frames, {} cameras, {} past frames, {} future steps, {} files",
                    r.samples,
                    r.sequences,
                    r.frames,
                    r.cameras,
                    r.past_frames,
                    r.future_steps,
                    r.files
                );
                for (c, s) in &r.class_shares {
                    println!("  {c:<13} {:.2}% of cells", s * 100.0);
                }
            }
        }
    }
    Ok(())
}

pub fn run_sim(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Render {
            seed,
            out,
            width,
            height,
            family,
            weather,
            density,
        } => {
            let fam = TownFamily::parse(&family).with_context(|| {
                format!("--family {family:?}: use grid, suburb, downtown or unseen")
            })?;
            let mut env = Environment::sample(seed);
            if let Some(w) = weather {
                env.weather = match w.as_str() {
                    "clear" => Weather::Clear,
                    "overcast" => Weather::Overcast,
                    "fog" => Weather::Fog,
                    "dusk" => Weather::Dusk,
                    "night" => Weather::Night,
                    _ => bail!("--weather {w:?}: use clear, overcast, fog, dusk or night"),
                };
                if env.weather == Weather::Dusk {
                    env.sun_elevation = 0.08;
                }
            }
            let mut world = World::new(WorldParams::new(seed, fam, density));
            world.step(4.0, None);
            let prev = world.snapshot();
            world.step(FRAME_DT, None);
            let now = world.snapshot();
            let rig = Rig::nuscenes_like(width, height);
            let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
            let frames = world.render(&rig, Some(&prev), &env, threads);
            // Future: run the world on to get the 10 future steps for labels and trajectory.
            let mut snaps = vec![now.clone()];
            for _ in 0..10 {
                world.step(FRAME_DT, None);
                snaps.push(world.snapshot());
            }
            let grid = labels::DEFAULT_GRID;
            let refs: Vec<_> = snaps.iter().collect();
            let pose = now.ego.pose();
            let lm = labels::sample_labels(&world.town, &grid, &pose, &refs);
            let inv = pose.inverse();
            let traj: Vec<[f32; 2]> = snaps[1..]
                .iter()
                .map(|s| inv.apply([s.ego.x, s.ego.y]))
                .collect();
            let img = mosaic::mosaic(&frames, &lm, &grid, &traj);
            img.save(&out)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "wrote {} ({}x{}, {:?})",
                out.display(),
                img.width(),
                img.height(),
                env.weather
            );
        }
    }
    Ok(())
}
