//! `ivmp run` (one sample's five-frame window through a network and the planner: maps as PNG
//! and as `maps.safetensors`, the plan and a summary in `run.json`) and the
//! model part of `ivmp info` (configs, variants, parameters, FLOPs per frame).

use std::path::Path;

use anyhow::{Context, Result};
use serde_json::json;

use crate::data::Dataset;
use crate::eval::picture;
use crate::gpu::Gpu;
use crate::model::arch::{Arch, PLAN_STEPS, STATE, Variant};
use crate::model::config::{CAMERAS, CLASS_NAMES, FUTURE_MAPS, ModelConfig, PAST_FRAMES};
use crate::model::net::{FrameInput, Mode, Net, NetOptions};
use crate::model::weights::Weights;
use crate::pipeline::Pipeline;
use crate::plan::PlannerConfig;
use crate::plan::route::Route;

/// Configs and variants with parameter counts and FLOPs per frame.
pub fn model_summary() -> Result<serde_json::Value> {
    let mut out = Vec::new();
    for cfg in [
        ModelConfig::small(),
        ModelConfig::small4(),
        ModelConfig::small4u(),
        ModelConfig::paper(),
    ] {
        let arch = Arch::new(&cfg);
        let rig = crate::geometry::rig::Rig::nuscenes_like(cfg.image_w as u32, cfg.image_h as u32);
        let mut variants = Vec::new();
        for v in Variant::ALL {
            let w = Weights::random(&cfg, v, 0);
            variants.push(json!({
                "variant": v.name(),
                "parameters": arch.parameter_count(v),
                "gflop_per_frame_streaming": Net::flops(&w, &rig, Mode::Streaming)? as f64 / 1e9,
                "gflop_per_frame_full": Net::flops(&w, &rig, Mode::Full)? as f64 / 1e9,
            }));
        }
        out.push(json!({ "config": cfg, "variants": variants }));
    }
    Ok(json!(out))
}

pub fn print_model_summary(v: &serde_json::Value) {
    println!("models:");
    for c in v.as_array().into_iter().flatten() {
        let cfg = &c["config"];
        println!(
            "  {}: {}x{} input, stride {}, C={}, {} depth bins, {}x{} pillars, {}x{} output",
            cfg["name"].as_str().unwrap_or("?"),
            cfg["image_w"],
            cfg["image_h"],
            cfg["stride"],
            cfg["channels"],
            cfg["depth_bins"],
            cfg["pillars"]["rows"],
            cfg["pillars"]["cols"],
            cfg["output"]["rows"],
            cfg["output"]["cols"]
        );
        for v in c["variants"].as_array().into_iter().flatten() {
            println!(
                "    {:<10} {:>9} parameters, {:.3} GFLOP/frame streaming, {:.3} full",
                v["variant"].as_str().unwrap_or("?"),
                v["parameters"],
                v["gflop_per_frame_streaming"].as_f64().unwrap_or(0.0),
                v["gflop_per_frame_full"].as_f64().unwrap_or(0.0)
            );
        }
    }
}

/// `ivmp run`: sample `index` of the data set through the network (full recompute) and the
/// planner; `assumed` names the config and variant of a file without ivmp metadata.
pub fn run(
    gpu: &Gpu,
    weights: &Path,
    data: &Path,
    index: usize,
    out: &Path,
    json_out: bool,
    assumed: Option<(ModelConfig, Variant)>,
) -> Result<()> {
    let w = Weights::load_as(weights, assumed.as_ref().map(|(c, v)| (c, *v)))?;
    let ds = Dataset::open(data)?;
    let (mut seq_i, mut j) = (0, index);
    while seq_i < ds.num_sequences() && j >= ds.meta.sequences[seq_i].samples {
        j -= ds.meta.sequences[seq_i].samples;
        seq_i += 1;
    }
    anyhow::ensure!(
        seq_i < ds.num_sequences(),
        "sample {index} is past the {} samples of {}",
        ds.meta.samples,
        data.display()
    );
    let seq = ds.sequence(seq_i)?;
    let s = seq.sample(j)?;
    let cfg = &w.config;
    anyhow::ensure!(
        (s.width as usize, s.height as usize) == (cfg.image_w, cfg.image_h),
        "data set images are {}x{}, the {} config takes {}x{}",
        s.width,
        s.height,
        cfg.name,
        cfg.image_w,
        cfg.image_h
    );
    let flows: Vec<Vec<f32>> = (0..PAST_FRAMES)
        .map(|_| vec![0.0; CAMERAS * cfg.image_w * cfg.image_h * 2])
        .collect();
    let mut newest_flow: Vec<f32> = Vec::new();
    for cam in &s.flow {
        for f in cam {
            newest_flow.extend_from_slice(f);
        }
    }
    let frames: Vec<FrameInput> = (0..PAST_FRAMES)
        .map(|k| FrameInput {
            images: std::array::from_fn(|c| s.images[k][c].as_slice()),
            width: s.width as usize,
            height: s.height as usize,
            pose: s.past_poses[k],
            flow: w.variant.has_flow().then(|| {
                if k == PAST_FRAMES - 1 && !newest_flow.is_empty() {
                    newest_flow.as_slice()
                } else {
                    flows[k].as_slice()
                }
            }),
        })
        .collect();
    let opts = NetOptions::new(Mode::Full, s.width as usize, s.height as usize);
    let mut planner = PlannerConfig::default();
    planner.cost.grid = w.config.output;
    let mut pipe = Pipeline::build(gpu, &w, &ds.rig, &opts, &planner)?;
    // The same route the open-loop evaluation plans along: the expert's, 3.5 m lanes.
    let route = Route {
        centre: s.route.clone(),
        lane_width: 3.5,
        lanes_left: 0,
        lanes_right: 0,
        speed: 8.0,
    };
    let plan = pipe.step(&frames, &s.ego.in_own_frame(), &route)?;
    let net = &pipe.net;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let maps = net.maps()?;
    let maps_file = out.join("maps.safetensors");
    write_maps(&maps_file, maps, &w.config.output)?;
    let grid = cfg.output;
    let mut files = Vec::new();
    for t in 0..FUTURE_MAPS {
        let p = out.join(format!("map_t{t:02}.png"));
        picture::maps_image(maps, &grid, t)
            .save(&p)
            .with_context(|| format!("writing {}", p.display()))?;
        files.push(p.display().to_string());
    }
    let il = net
        .il_trajectory()?
        .map(|t| t[..PLAN_STEPS * STATE].to_vec());
    let cell_share: Vec<f64> = (0..CLASS_NAMES.len())
        .map(|c| {
            let n = grid.rows * grid.cols;
            (0..n).map(|i| maps[i * 8 + 2 * c] as f64).sum::<f64>() / n as f64
        })
        .collect();
    let summary = json!({
        "weights": weights.display().to_string(),
        "variant": w.variant.name(),
        "sample": index,
        "maps": files,
        "mean_probability_t0": CLASS_NAMES.iter().zip(&cell_share).map(|(n, v)| (n.to_string(), *v)).collect::<std::collections::BTreeMap<_, _>>(),
        "il_trajectory": il,
        "maps_safetensors": maps_file.display().to_string(),
        "plan": {
            "states": plan.chosen.trajectory.states.iter().map(|st| st.to_array()).collect::<Vec<_>>(),
            "state_order": ["x", "y", "heading", "curvature", "speed", "accel"],
            "costs": plan.chosen.costs,
            "fallback": plan.fallback.map(|r| format!("{r:?}")),
        },
        "expert_future": s.future,
    });
    let js = serde_json::to_string_pretty(&summary)?;
    std::fs::write(out.join("run.json"), &js)?;
    if json_out {
        println!("{js}");
    } else {
        println!(
            "wrote {} maps, maps.safetensors and run.json to {}",
            FUTURE_MAPS,
            out.display()
        );
    }
    Ok(())
}

/// Writes the maps `[11, X, Y, 8]` (f32 probabilities; channel 2c = class c of drivable, lane
/// divider, vehicle, pedestrian, 2c + 1 = not class c; row r at ego x = x_max - (r + 0.5) cell,
/// column q at y = y_max - (q + 0.5) cell) as one safetensors tensor `maps`, the grid in the
/// metadata. Written under a temporary name and renamed: no partial file on failure.
pub fn write_maps(path: &Path, maps: &[f32], grid: &crate::geometry::BevGrid) -> Result<()> {
    use safetensors::tensor::{Dtype, TensorView};
    let shape = vec![FUTURE_MAPS, grid.rows, grid.cols, 8];
    anyhow::ensure!(
        maps.len() == shape.iter().product::<usize>(),
        "maps hold {} floats, expected {shape:?}",
        maps.len()
    );
    let bytes: &[u8] = bytemuck::cast_slice(maps);
    let view = TensorView::new(Dtype::F32, shape, bytes)?;
    let mut md = std::collections::HashMap::new();
    md.insert("format".to_string(), "ivmp-maps".to_string());
    md.insert("layout".to_string(), "[step, row, col, channel]; channel 2c = p(class c), 2c+1 = 1 - p; classes drivable, lane_divider, vehicle, pedestrian; step k at t0 + 0.5 k s".to_string());
    md.insert("grid".to_string(), serde_json::to_string(grid)?);
    let data =
        crate::util::canonical_safetensors(safetensors::serialize([("maps", view)], Some(md))?);
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, data).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}
