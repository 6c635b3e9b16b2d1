//! `ivmp demo`: a built-in scene (seeded synthetic town with traffic) driven for a few seconds
//! by a network + planner + controller through the public `Engine` API. Writes the six-camera
//! mosaic, a strip per planning frame (ground truth t0, predicted maps t0 / +1 / +2 / +3 / +5 s
//! with the chosen trajectory and the runners-up), an animated GIF of the strips, and the cost
//! breakdown of every plan as JSON; returns a short summary.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use serde::Serialize;

use crate::engine::StepOutput;
use crate::error::{Error, Result};
use crate::eval::drive::{Driver, Policy};
use crate::eval::picture;
use crate::geometry::Se2;
use crate::model::weights::Weights;
use crate::sim::town::TownFamily;
use crate::sim::{World, WorldParams, mosaic};

pub struct DemoOptions {
    pub out: PathBuf,
    pub seed: u64,
    /// Closed-loop seconds after the 2 s history.
    pub seconds: f32,
    pub weights: Weights,
}

#[derive(Clone, Debug, Serialize)]
pub struct PlanRecord {
    pub time: f64,
    pub fallback: Option<String>,
    pub chosen: crate::plan::cost::CostTerms,
    pub runners_up: Vec<crate::plan::cost::CostTerms>,
    pub plan_end: [f32; 2],
    pub frame_ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct DemoSummary {
    pub variant: String,
    pub weights_trained: String,
    pub plans: usize,
    pub fallbacks: usize,
    /// Planning periods with a collision / an off-road moment.
    pub collisions: usize,
    pub off_road_ticks: usize,
    pub distance_m: f32,
    pub median_frame_ms: f64,
    pub files: Vec<String>,
    pub records: Vec<PlanRecord>,
}

fn to_ego(pose: &Se2, pts: &[glam::Vec2]) -> Vec<[f32; 2]> {
    let inv = pose.inverse();
    pts.iter().map(|p| inv.apply([p.x, p.y])).collect()
}

fn strip(
    out: &StepOutput,
    gt: &RgbImage,
    grid: &crate::geometry::BevGrid,
    route: &[[f32; 2]],
) -> RgbImage {
    let mut imgs = vec![gt.clone()];
    let chosen: Vec<[f32; 2]> = std::iter::once([0.0, 0.0])
        .chain(out.plan.states.iter().map(|s| [s.x, s.y]))
        .collect();
    for t in [0usize, 2, 4, 6, 10] {
        let mut m = picture::maps_image(&out.maps, grid, t);
        picture::draw_path(&mut m, grid, route, [80, 200, 80]);
        for c in &out.top_k {
            let p: Vec<[f32; 2]> = std::iter::once([0.0, 0.0])
                .chain(c.trajectory.states.iter().map(|s| [s.x, s.y]))
                .collect();
            picture::draw_path(&mut m, grid, &p, [255, 160, 40]);
        }
        picture::draw_path(&mut m, grid, &chosen, [255, 255, 255]);
        // The ego box at the origin.
        let c = grid.to_cell([0.0, 0.0]);
        for dy in -4i32..=4 {
            for dx in -2i32..=2 {
                let (x, y) = (c[0] as i32 + dx, c[1] as i32 + dy);
                if x >= 0 && y >= 0 && (x as u32) < m.width() && (y as u32) < m.height() {
                    m.put_pixel(x as u32, y as u32, Rgb([255, 0, 255]));
                }
            }
        }
        imgs.push(m);
    }
    picture::hstack(&imgs)
}

/// The picture of a scenario's critical moment: CAM_FRONT as the network got it, then the
/// ground truth and the predicted maps (t0, +1, +2, +3, +5 s) with the plan and runners-up.
pub fn critical_strip(c: &crate::eval::drive::CriticalMoment) -> RgbImage {
    let gt = picture::labels_image(&c.labels, &c.grid, 0);
    let maps = strip(&c.out, &gt, &c.grid, &c.route_ego);
    let (w, h, rgb) = &c.front;
    let cam = RgbImage::from_raw(*w as u32, *h as u32, rgb.clone())
        .unwrap_or_else(|| RgbImage::new(1, 1));
    let scale = maps.height() as f32 / cam.height().max(1) as f32;
    let cam = image::imageops::resize(
        &cam,
        ((cam.width() as f32 * scale).round() as u32).max(1),
        maps.height().max(1),
        image::imageops::FilterType::Triangle,
    );
    picture::hstack(&[cam, maps])
}

/// Writes `critical_strip(c)` to `path` as PNG.
pub fn save_critical(c: &crate::eval::drive::CriticalMoment, path: &Path) -> Result<()> {
    critical_strip(c).save(path).map_err(|e| Error::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

fn save(img: &RgbImage, p: &Path, files: &mut Vec<String>) -> Result<()> {
    img.save(p).map_err(|e| Error::File {
        path: p.to_path_buf(),
        reason: e.to_string(),
    })?;
    files.push(p.display().to_string());
    Ok(())
}

pub fn run(opts: DemoOptions) -> Result<DemoSummary> {
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::Io {
        path: opts.out.clone(),
        source: e,
    })?;
    let cfg = opts.weights.config.clone();
    let variant = opts.weights.variant.name().to_string();
    let trained = opts
        .weights
        .metadata
        .get("trained")
        .cloned()
        .unwrap_or_else(|| "yes".into());
    let engine = Driver::engine(opts.weights)?;
    let mut driver = Driver::new(Policy::Net(Box::new(engine)), &cfg, opts.seed)?;
    let grid = cfg.output;
    let mut world = World::new(WorldParams::new(opts.seed, TownFamily::Grid, 0.7));
    world.step(1.0, None);
    let mut files = Vec::new();
    let mut records = Vec::new();
    let mut strips = Vec::new();
    let (mut collisions, mut off_road, mut fallbacks) = (0, 0, 0);
    let start = world.ego_pose();
    let history = 4;
    let total = history + (opts.seconds / 0.5).ceil() as usize;
    let mut last_frames = Vec::new();
    let mut times = Vec::new();
    for k in 0..total {
        let labels_now = world.labels(&grid);
        let t = driver.tick(&mut world, k < history)?;
        let out = t.out.expect("a network policy returns its output");
        times.push(out.wall_ms);
        last_frames = t.frames;
        if k < history {
            continue;
        }
        fallbacks += out.fallback.is_some() as usize;
        collisions += t.collided as usize;
        off_road += t.off_road as usize;
        let gt = picture::labels_image(&labels_now.bits, &grid, 0);
        let s = strip(&out, &gt, &grid, &t.route_ego);
        save(
            &s,
            &opts.out.join(format!("plan_{:02}.png", k - history)),
            &mut files,
        )?;
        strips.push(s);
        records.push(PlanRecord {
            time: world.time,
            fallback: out.fallback.map(|r| format!("{r:?}")),
            chosen: out.explanation,
            runners_up: out.top_k.iter().map(|c| c.costs).collect(),
            plan_end: [out.plan.states[9].x, out.plan.states[9].y],
            frame_ms: out.wall_ms,
        });
    }
    let end = world.ego_pose();
    // Camera mosaic of the last frame with the current labels and the route.
    let lm = world.labels(&crate::sim::labels::DEFAULT_GRID);
    let route_now = to_ego(&end, &world.route_ahead(1.0, 40.0));
    let m = mosaic::mosaic(
        &last_frames,
        &lm,
        &crate::sim::labels::DEFAULT_GRID,
        &route_now,
    );
    save(&m, &opts.out.join("cameras.png"), &mut files)?;
    // Animated GIF of the strips.
    let gif_path = opts.out.join("plans.gif");
    {
        let f = std::fs::File::create(&gif_path).map_err(|e| Error::Io {
            path: gif_path.clone(),
            source: e,
        })?;
        let mut enc = image::codecs::gif::GifEncoder::new_with_speed(f, 10);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite)
            .map_err(|e| Error::File {
                path: gif_path.clone(),
                reason: e.to_string(),
            })?;
        for s in &strips {
            let rgba = image::DynamicImage::ImageRgb8(s.clone()).to_rgba8();
            let frame =
                image::Frame::from_parts(rgba, 0, 0, image::Delay::from_numer_denom_ms(500, 1));
            enc.encode_frame(frame).map_err(|e| Error::File {
                path: gif_path.clone(),
                reason: e.to_string(),
            })?;
        }
    }
    files.push(gif_path.display().to_string());
    let summary = DemoSummary {
        variant,
        weights_trained: trained,
        plans: records.len(),
        fallbacks,
        collisions,
        off_road_ticks: off_road,
        distance_m: ((end.x - start.x).powi(2) + (end.y - start.y).powi(2)).sqrt(),
        median_frame_ms: crate::util::median(&times),
        files,
        records,
    };
    let js =
        serde_json::to_string_pretty(&summary).map_err(|e| Error::param("json", e.to_string()))?;
    let p = opts.out.join("costs.json");
    std::fs::write(&p, js).map_err(|e| Error::Io { path: p, source: e })?;
    Ok(summary)
}

/// One paragraph a person can read: what the car saw and why it chose its plans.
pub fn describe(s: &DemoSummary) -> String {
    let mut why = [0f32; 5];
    for r in &s.records {
        let c = &r.chosen;
        why[0] += c.vehicle + c.pedestrian;
        why[1] += c.non_drivable;
        why[2] += c.route;
        why[3] += c.lane_change;
        why[4] += c.comfort_lon + c.comfort_lat + c.comfort_jerk + c.comfort_curvature;
    }
    let names = [
        "obstacles",
        "off-road",
        "route distance",
        "lane changes",
        "comfort",
    ];
    let top = (0..5)
        .max_by(|&a, &b| why[a].total_cmp(&why[b]))
        .unwrap_or(0);
    format!(
        "{} ({}) drove {:.1} m in {} plans ({} safe-stop fallbacks), {} collision ticks, {} off-road ticks; \
         median frame {:.0} ms. The largest share of the chosen plans' cost was {}: the planner \
         traded it against the other terms (per-plan breakdown in costs.json).",
        s.variant,
        s.weights_trained,
        s.distance_m,
        s.plans,
        s.fallbacks,
        s.collisions,
        s.off_road_ticks,
        s.median_frame_ms,
        names[top]
    )
}
