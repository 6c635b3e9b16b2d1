//! Import of nuScenes v1.0 (`ROOT/v1.0-*/` tables, `ROOT/samples/CAM_*` key-frame images,
//! `ROOT/maps/expansion/LOCATION.json`) into the project's data set (docs/dataset.md): one
//! scene = one sequence whose frames are the scene's key frames (2 Hz); a sample is every key
//! frame with five past and ten future key frames (the others are skipped and counted). Per
//! frame: six RGB8 images resized to the project's size (intrinsics scaled to match), the ego
//! state (pose from ego_pose moved to the box centre; curvature, speed, acceleration by finite
//! differences over the scene's ego poses), the vehicle.* and human.pedestrian.* boxes. Per
//! sample: 11 label maps `[11][rows][cols]` in the ego frame of t0 (drivable area and dividers
//! rasterised from the map expansion, boxes drawn by `sim::labels::draw_agents`). The route is
//! the ego's own path through the scene, a point every metre.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use glam::Vec2;
use serde::Deserialize;

use super::schema::*;
use super::{LIDAR, REAR_AXLE_TO_CENTER, Staging, file_err, io, load_tables, nusc, quat_yaw};
use crate::data::{
    DatasetMeta, FORMAT, FUTURE_STEPS, FrameMeta, PAST_FRAMES, SequenceEntry, SequenceMeta,
    SourceInfo, Split, VERSION, save_png, write_json,
};
use crate::error::{Error, Result};
use crate::geometry::{BevGrid, Se2};
use crate::geometry::{CAMERA_NAMES, Camera, Extrinsics, Intrinsics, NUM_CAMERAS, Rig};
use crate::sim::labels::{self, DRIVABLE, LANE_DIVIDER, LabelMaps};
use crate::sim::{AgentKind, AgentState, CLASSES, EgoState, FRAME_DT};

/// Options of `import`.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Version folder under the root, e.g. "v1.0-mini".
    pub version: String,
    /// Image size of the written data set (the model's input size).
    pub width: u32,
    pub height: u32,
    pub grid: BevGrid,
    /// Split recorded in dataset.json.
    pub split: Split,
    /// Scene names to import (e.g. one list of an LSS-style split file); None = all scenes.
    pub scenes: Option<Vec<String>>,
    pub threads: usize,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            version: "v1.0-mini".into(),
            width: 176,
            height: 64,
            grid: labels::DEFAULT_GRID,
            split: Split::Train,
            scenes: None,
            threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
        }
    }
}

/// What `import` did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ImportSummary {
    /// Scenes selected and read.
    pub scenes: usize,
    /// Scenes written (those with at least one sample).
    pub sequences: usize,
    /// Samples written (key frames with 5 past and 10 future key frames).
    pub samples: usize,
    /// Key frames of the selected scenes that are not samples (too near a scene's ends).
    pub skipped_samples: usize,
    /// Key frames written (every frame of a written scene, samples or not).
    pub frames: usize,
    /// Scene names asked for that the version does not hold.
    pub missing_scenes: Vec<String>,
    /// Whether images were resized / cropped to the project's size.
    pub resized: bool,
    /// Largest difference of any later scene's camera calibration from the rig written
    /// (the data set has one rig): translation (m) and rotation (deg).
    pub rig_spread_m: f64,
    pub rig_spread_deg: f64,
}

/// The parts of the map expansion used for labels.
#[derive(Deserialize)]
struct MapIn {
    #[serde(default)]
    node: Vec<MapNode>,
    #[serde(default)]
    line: Vec<MapLine>,
    #[serde(default)]
    polygon: Vec<MapPolygon>,
    #[serde(default)]
    drivable_area: Vec<DrivableArea>,
    #[serde(default)]
    road_divider: Vec<DividerIn>,
    #[serde(default)]
    lane_divider: Vec<DividerIn>,
}

#[derive(Deserialize)]
struct DividerIn {
    token: String,
    line_token: String,
}

/// A polygon as rings of global points (exterior first, then holes).
pub type Rings = Vec<Vec<[f64; 2]>>;

/// A map's label geometry in global coordinates, each shape with its bounding box
/// [x_min, y_min, x_max, y_max].
pub struct MapLayers {
    /// Drivable polygons.
    pub drivable: Vec<(Rings, [f64; 4])>,
    /// Road and lane dividers as polylines.
    pub dividers: Vec<(Vec<[f64; 2]>, [f64; 4])>,
}

fn bbox<'a>(pts: impl Iterator<Item = &'a [f64; 2]>) -> [f64; 4] {
    let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    for p in pts {
        b = [
            b[0].min(p[0]),
            b[1].min(p[1]),
            b[2].max(p[0]),
            b[3].max(p[1]),
        ];
    }
    b
}

impl MapLayers {
    /// Reads `path` (a map expansion JSON); a dangling token is an error naming it.
    pub fn load(path: &Path) -> Result<MapLayers> {
        if !path.is_file() {
            return Err(file_err(path, "map expansion file missing"));
        }
        let s = std::fs::read(path).map_err(io(path))?;
        Self::parse(&s, path)
    }

    /// A map expansion JSON from its bytes (`path` names it in errors).
    pub fn parse(bytes: &[u8], path: &Path) -> Result<MapLayers> {
        let m: MapIn = serde_json::from_slice(bytes)
            .map_err(|e| file_err(path, format!("not a nuScenes map expansion: {e}")))?;
        let nodes: HashMap<&str, [f64; 2]> = m
            .node
            .iter()
            .map(|n| (n.token.as_str(), [n.x, n.y]))
            .collect();
        let fk = |table: &str, record: &str, field: &str, tok: &str, target: &str| {
            Error::NuscenesForeignKey {
                table: format!("{} {table}", path.display()),
                record: record.into(),
                field: field.into(),
                token: tok.into(),
                target: target.into(),
            }
        };
        let ring = |table: &str, rec: &str, field: &str, toks: &[String]| {
            toks.iter()
                .map(|t| {
                    nodes
                        .get(t.as_str())
                        .copied()
                        .ok_or_else(|| fk(table, rec, field, t, "node"))
                })
                .collect::<Result<Vec<_>>>()
        };
        let polys: HashMap<&str, &MapPolygon> =
            m.polygon.iter().map(|p| (p.token.as_str(), p)).collect();
        let lines: HashMap<&str, &MapLine> = m.line.iter().map(|l| (l.token.as_str(), l)).collect();
        let mut drivable = Vec::new();
        for da in &m.drivable_area {
            for pt in &da.polygon_tokens {
                let p = polys.get(pt.as_str()).ok_or_else(|| {
                    fk("drivable_area", &da.token, "polygon_tokens", pt, "polygon")
                })?;
                let mut rings = vec![ring(
                    "polygon",
                    &p.token,
                    "exterior_node_tokens",
                    &p.exterior_node_tokens,
                )?];
                for h in &p.holes {
                    rings.push(ring("polygon", &p.token, "holes", &h.node_tokens)?);
                }
                let b = bbox(rings[0].iter());
                drivable.push((rings, b));
            }
        }
        let mut dividers = Vec::new();
        for (table, list) in [
            ("road_divider", &m.road_divider),
            ("lane_divider", &m.lane_divider),
        ] {
            for d in list {
                let l = lines
                    .get(d.line_token.as_str())
                    .ok_or_else(|| fk(table, &d.token, "line_token", &d.line_token, "line"))?;
                let pts = ring("line", &l.token, "node_tokens", &l.node_tokens)?;
                let b = bbox(pts.iter());
                dividers.push((pts, b));
            }
        }
        Ok(MapLayers { drivable, dividers })
    }

    /// Drivable area and dividers `[rows][cols]` (bits DRIVABLE, LANE_DIVIDER) on `grid` around
    /// the world pose `pose`: a cell is drivable when its centre is inside a polygon (even-odd
    /// over its rings), a divider when its centre is within 0.3 m of a divider line (the
    /// world's ~0.6 m bands).
    pub fn static_layer(&self, grid: &BevGrid, pose: &Se2) -> Vec<u8> {
        let (rows, cols) = (grid.rows, grid.cols);
        let mut out = vec![0u8; rows * cols];
        let (s, c) = (pose.yaw as f64).sin_cos();
        let (px, py) = (pose.x as f64, pose.y as f64);
        // World -> ego -> continuous (col, row) cell coordinates.
        let to_cell = |p: &[f64; 2]| {
            let (dx, dy) = (p[0] - px, p[1] - py);
            let (ex, ey) = (c * dx + s * dy, -s * dx + c * dy);
            [
                (grid.y_max as f64 - ey) / grid.cell as f64,
                (grid.x_max as f64 - ex) / grid.cell as f64,
            ]
        };
        // The grid's world bounding box, with a margin for the divider bands.
        let corners: Vec<[f64; 2]> = [
            [0.0, 0.0],
            [cols as f32, 0.0],
            [0.0, rows as f32],
            [cols as f32, rows as f32],
        ]
        .iter()
        .map(|cr| {
            let e = grid.to_ego(*cr);
            let w = pose.apply(e);
            [w[0] as f64, w[1] as f64]
        })
        .collect();
        let gb = bbox(corners.iter());
        let hit = |b: &[f64; 4], m: f64| {
            b[0] <= gb[2] + m && b[2] >= gb[0] - m && b[1] <= gb[3] + m && b[3] >= gb[1] - m
        };
        let mut xs: Vec<f64> = Vec::new();
        for (rings, b) in &self.drivable {
            if !hit(b, 0.0) {
                continue;
            }
            let rings: Rings = rings
                .iter()
                .map(|r| r.iter().map(to_cell).collect())
                .collect();
            let (mut rlo, mut rhi) = (f64::MAX, f64::MIN);
            for p in &rings[0] {
                rlo = rlo.min(p[1]);
                rhi = rhi.max(p[1]);
            }
            let r0 = (rlo - 0.5).ceil().max(0.0) as usize;
            let r1 = ((rhi - 0.5).floor() + 1.0).clamp(0.0, rows as f64) as usize;
            for r in r0..r1 {
                // Scanline through the row's cell centres: even-odd over all rings' crossings.
                let y = r as f64 + 0.5;
                xs.clear();
                for ring in &rings {
                    let n = ring.len();
                    for i in 0..n {
                        let (a, b) = (ring[i], ring[(i + 1) % n]);
                        if (a[1] <= y) != (b[1] <= y) {
                            xs.push(a[0] + (y - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
                        }
                    }
                }
                xs.sort_by(f64::total_cmp);
                for pair in xs.chunks_exact(2) {
                    let q0 = (pair[0] - 0.5).ceil().max(0.0) as usize;
                    let q1 = ((pair[1] - 0.5).floor() + 1.0).clamp(0.0, cols as f64) as usize;
                    for q in q0..q1 {
                        out[r * cols + q] |= DRIVABLE;
                    }
                }
            }
        }
        let band = 0.3 / grid.cell as f64;
        for (pts, b) in &self.dividers {
            if !hit(b, 0.3) {
                continue;
            }
            let pts: Vec<[f64; 2]> = pts.iter().map(to_cell).collect();
            for w in pts.windows(2) {
                let (a, bb) = (w[0], w[1]);
                let q0 = (a[0].min(bb[0]) - band - 0.5).floor().max(0.0) as usize;
                let q1 = ((a[0].max(bb[0]) + band + 0.5).ceil().max(0.0) as usize).min(cols);
                let r0 = (a[1].min(bb[1]) - band - 0.5).floor().max(0.0) as usize;
                let r1 = ((a[1].max(bb[1]) + band + 0.5).ceil().max(0.0) as usize).min(rows);
                let d = [bb[0] - a[0], bb[1] - a[1]];
                let l2 = d[0] * d[0] + d[1] * d[1];
                for r in r0..r1 {
                    for q in q0..q1 {
                        let p = [q as f64 + 0.5 - a[0], r as f64 + 0.5 - a[1]];
                        let t = if l2 > 0.0 {
                            ((p[0] * d[0] + p[1] * d[1]) / l2).clamp(0.0, 1.0)
                        } else {
                            0.0
                        };
                        let (ex, ey) = (p[0] - t * d[0], p[1] - t * d[1]);
                        if ex * ex + ey * ey < band * band {
                            out[r * cols + q] |= LANE_DIVIDER;
                        }
                    }
                }
            }
        }
        out
    }
}

fn wrap64(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// One ego pose of a scene's track: time (s), box-centre position, heading.
#[derive(Clone, Copy, Debug)]
struct TrackPose {
    t: f64,
    x: f64,
    y: f64,
    yaw: f64,
}

/// nuScenes' ego_pose (rear axle) as the project's box-centre pose.
fn centre_pose(e: &EgoPose) -> TrackPose {
    let yaw = quat_yaw(e.rotation);
    TrackPose {
        t: e.timestamp as f64 * 1e-6,
        x: e.translation[0] + REAR_AXLE_TO_CENTER * yaw.cos(),
        y: e.translation[1] + REAR_AXLE_TO_CENTER * yaw.sin(),
        yaw,
    }
}

/// Speed (signed along the heading), curvature and acceleration at every pose of a track by
/// central differences over neighbours at least `H` seconds away (one-sided at the ends).
fn kinematics(tr: &[TrackPose]) -> Vec<[f64; 3]> {
    const H: f64 = 0.25;
    let n = tr.len();
    let window = |i: usize| {
        let mut j0 = i;
        while j0 > 0 && tr[i].t - tr[j0].t < H {
            j0 -= 1;
        }
        let mut j1 = i;
        while j1 + 1 < n && tr[j1].t - tr[i].t < H {
            j1 += 1;
        }
        (j0, j1)
    };
    let speed: Vec<(f64, f64)> = (0..n)
        .map(|i| {
            let (j0, j1) = window(i);
            let dt = tr[j1].t - tr[j0].t;
            if j0 == j1 || dt <= 0.0 {
                return (0.0, 0.0);
            }
            let (dx, dy) = (tr[j1].x - tr[j0].x, tr[j1].y - tr[j0].y);
            let ds = dx.hypot(dy);
            let sign = if dx * tr[i].yaw.cos() + dy * tr[i].yaw.sin() < 0.0 {
                -1.0
            } else {
                1.0
            };
            let k = if ds > 0.1 {
                wrap64(tr[j1].yaw - tr[j0].yaw) / (sign * ds)
            } else {
                0.0
            };
            (sign * ds / dt, k)
        })
        .collect();
    (0..n)
        .map(|i| {
            let (j0, j1) = window(i);
            let dt = tr[j1].t - tr[j0].t;
            let a = if j0 == j1 || dt <= 0.0 {
                0.0
            } else {
                (speed[j1].0 - speed[j0].0) / dt
            };
            [speed[i].0, speed[i].1, a]
        })
        .collect()
}

/// The ego's path through the track as points every metre: cubic Hermite pieces between
/// consecutive poses with tangents along their headings (exact for the arcs a car drives
/// between 2 Hz key frames, where straight chords would cut corners).
fn route_of(tr: &[TrackPose]) -> Vec<[f32; 2]> {
    let mut pts: Vec<Vec2> = Vec::new();
    let mut last: Option<TrackPose> = None;
    for p in tr {
        let Some(q) = last else {
            pts.push(Vec2::new(p.x as f32, p.y as f32));
            last = Some(*p);
            continue;
        };
        let chord = (p.x - q.x).hypot(p.y - q.y);
        if chord < 0.01 {
            continue;
        }
        let (p0, p1) = ([q.x, q.y], [p.x, p.y]);
        let (t0, t1) = (
            [q.yaw.cos() * chord, q.yaw.sin() * chord],
            [p.yaw.cos() * chord, p.yaw.sin() * chord],
        );
        let m = (chord / 0.25).ceil().max(1.0) as usize;
        for i in 1..=m {
            let u = i as f64 / m as f64;
            let (u2, u3) = (u * u, u * u * u);
            let (h00, h10, h01, h11) = (
                2.0 * u3 - 3.0 * u2 + 1.0,
                u3 - 2.0 * u2 + u,
                -2.0 * u3 + 3.0 * u2,
                u3 - u2,
            );
            let x = h00 * p0[0] + h10 * t0[0] + h01 * p1[0] + h11 * t1[0];
            let y = h00 * p0[1] + h10 * t0[1] + h01 * p1[1] + h11 * t1[1];
            pts.push(Vec2::new(x as f32, y as f32));
        }
        last = Some(*p);
    }
    if pts.len() < 2 {
        // An ego that never moves (waiting at a light for the whole scene): the route is the
        // metre ahead of it, as the format wants at least two points.
        let Some(p) = tr.first() else {
            return vec![];
        };
        let (s, c) = p.yaw.sin_cos();
        return vec![
            [p.x as f32, p.y as f32],
            [(p.x + c) as f32, (p.y + s) as f32],
        ];
    }
    crate::sim::town::resample(&pts, 1.0)
        .iter()
        .map(|p| [p.x, p.y])
        .collect()
}

/// Maps a nuScenes category to the project's agent kinds (None: not labelled).
pub fn agent_kind(category: &str) -> Option<AgentKind> {
    if category.starts_with("human.pedestrian.") {
        return Some(AgentKind::Pedestrian);
    }
    let rest = category.strip_prefix("vehicle.")?;
    Some(match rest.split('.').next().unwrap_or("") {
        "truck" | "bus" | "trailer" | "construction" => AgentKind::Truck,
        "emergency" => AgentKind::Van,
        // car, bicycle, motorcycle: all are boxes of the vehicle class.
        _ => AgentKind::Car,
    })
}

/// Camera `c` of a calibrated_sensor in the project's convention (box-centre ego origin,
/// pixel centres at +0.5), before resizing.
fn camera_of(name: &str, cs: &CalibratedSensor, w: u32, h: u32) -> Result<Camera> {
    let k = &cs.camera_intrinsic;
    if k.len() != 3 || k.iter().any(|r| r.len() != 3) {
        return Err(nusc(format!(
            "calibrated_sensor {} of {name}: camera_intrinsic is not 3x3",
            cs.token
        )));
    }
    Ok(Camera {
        name: name.into(),
        intrinsics: Intrinsics {
            fx: k[0][0] as f32,
            fy: k[1][1] as f32,
            cx: (k[0][2] + 0.5) as f32,
            cy: (k[1][2] + 0.5) as f32,
            width: w,
            height: h,
        },
        extrinsics: Extrinsics {
            rotation: cs.rotation.map(|v| v as f32),
            translation: [
                (cs.translation[0] - REAR_AXLE_TO_CENTER) as f32,
                cs.translation[1] as f32,
                cs.translation[2] as f32,
            ],
        },
    })
}

/// How an image of (w, h) becomes (W, H): scale to the width, crop from the top (keep the
/// road, as Lift-Splat does), or pad top and bottom equally when too short.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Fit {
    sx: f32,
    sy: f32,
    rh: u32,
    top: i64,
}

fn fit(w: u32, h: u32, ow: u32, oh: u32) -> Fit {
    let sx = ow as f32 / w as f32;
    let rh = ((h as f32 * sx).round() as u32).max(1);
    let top = if rh >= oh {
        (rh - oh) as i64
    } else {
        -(((oh - rh) / 2) as i64)
    };
    Fit {
        sx,
        sy: rh as f32 / h as f32,
        rh,
        top,
    }
}

fn apply_fit(img: image::RgbImage, f: Fit, ow: u32, oh: u32) -> image::RgbImage {
    if (img.width(), img.height()) == (ow, oh) {
        return img;
    }
    let r = image::imageops::resize(&img, ow, f.rh, image::imageops::FilterType::Triangle);
    let mut out = image::RgbImage::new(ow, oh);
    for y in 0..oh {
        let sy = y as i64 + f.top;
        if sy < 0 || sy >= f.rh as i64 {
            continue;
        }
        for x in 0..ow {
            out.put_pixel(x, y, *r.get_pixel(x, sy as u32));
        }
    }
    out
}

fn read_rgb(path: &Path) -> Result<image::RgbImage> {
    if !path.is_file() {
        return Err(Error::NuscenesMissingImage {
            path: path.to_path_buf(),
        });
    }
    let img = image::ImageReader::open(path)
        .map_err(io(path))?
        .with_guessed_format()
        .map_err(io(path))?
        .decode()
        .map_err(|e| file_err(path, format!("cannot decode image: {e}")))?;
    Ok(img.into_rgb8())
}

fn encode_png(w: u32, h: u32, data: &[u8], color: image::ExtendedColorType) -> Vec<u8> {
    let mut buf = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut buf),
        data,
        w,
        h,
        color,
    )
    .expect("encoding an in-memory PNG");
    buf
}

/// A scene resolved to key frames: per frame the sample, its six camera sample_data and the
/// sample_data whose ego pose is the frame's (LIDAR_TOP, else CAM_FRONT).
struct SceneFrames<'a> {
    scene: &'a Scene,
    samples: Vec<&'a Sample>,
    cams: Vec<[&'a SampleData; NUM_CAMERAS]>,
    pose_sd: Vec<&'a SampleData>,
}

fn idx(v: Vec<&str>) -> HashMap<&str, usize> {
    v.into_iter().enumerate().map(|(i, k)| (k, i)).collect()
}

/// Imports `opt.version` of the nuScenes root `root` into `out` (which must not exist or be
/// empty); `progress(done, total)` counts key frames written.
pub fn import(
    root: &Path,
    out: &Path,
    opt: &ImportOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<ImportSummary> {
    if opt.width < 8 || opt.height < 8 {
        return Err(Error::param("width/height", "must be at least 8 pixels"));
    }
    let t = load_tables(root, &opt.version)?;
    let sample_ix = idx(t.sample.iter().map(|r| r.token.as_str()).collect());
    let calib_ix = idx(t
        .calibrated_sensor
        .iter()
        .map(|r| r.token.as_str())
        .collect());
    let sensor_ix = idx(t.sensor.iter().map(|r| r.token.as_str()).collect());
    let ego_ix = idx(t.ego_pose.iter().map(|r| r.token.as_str()).collect());
    let inst_ix = idx(t.instance.iter().map(|r| r.token.as_str()).collect());
    let cat_ix = idx(t.category.iter().map(|r| r.token.as_str()).collect());
    let attr_ix = idx(t.attribute.iter().map(|r| r.token.as_str()).collect());
    let log_ix = idx(t.log.iter().map(|r| r.token.as_str()).collect());
    let ann_ix = idx(t
        .sample_annotation
        .iter()
        .map(|r| r.token.as_str())
        .collect());
    // Foreign keys were checked by load_tables: lookups below cannot fail.
    let channel = |sd: &SampleData| -> &str {
        let cs = &t.calibrated_sensor[calib_ix[sd.calibrated_sensor_token.as_str()]];
        &t.sensor[sensor_ix[cs.sensor_token.as_str()]].channel
    };
    let mut key_sd: HashMap<&str, Vec<&SampleData>> = HashMap::new();
    let mut all_sd: HashMap<&str, Vec<&SampleData>> = HashMap::new();
    for sd in &t.sample_data {
        all_sd.entry(sd.sample_token.as_str()).or_default().push(sd);
        if sd.is_key_frame {
            key_sd.entry(sd.sample_token.as_str()).or_default().push(sd);
        }
    }
    let mut anns: HashMap<&str, Vec<&SampleAnnotation>> = HashMap::new();
    for a in &t.sample_annotation {
        anns.entry(a.sample_token.as_str()).or_default().push(a);
    }

    let mut sum = ImportSummary::default();
    let selected: Vec<&Scene> = match &opt.scenes {
        None => t.scene.iter().collect(),
        Some(names) => {
            let by_name: HashMap<&str, &Scene> =
                t.scene.iter().map(|s| (s.name.as_str(), s)).collect();
            let mut v = Vec::new();
            for n in names {
                match by_name.get(n.as_str()) {
                    Some(s) => v.push(*s),
                    None => sum.missing_scenes.push(n.clone()),
                }
            }
            v
        }
    };
    // Resolve every scene first, so a missing camera fails before anything is written.
    let mut scenes = Vec::new();
    for sc in &selected {
        let mut f = SceneFrames {
            scene: sc,
            samples: vec![],
            cams: vec![],
            pose_sd: vec![],
        };
        let mut tok = sc.first_sample_token.as_str();
        loop {
            let s = &t.sample[sample_ix[tok]];
            let kf = key_sd.get(tok).map_or(&[][..], |v| v.as_slice());
            let find = |ch: &str| kf.iter().copied().find(|sd| channel(sd) == ch);
            let mut cams = Vec::with_capacity(NUM_CAMERAS);
            for cam in CAMERA_NAMES {
                cams.push(find(cam).ok_or_else(|| Error::NuscenesMissingCamera {
                    camera: cam.into(),
                    sample: s.token.clone(),
                })?);
            }
            f.pose_sd.push(find(LIDAR).unwrap_or(cams[0]));
            f.cams
                .push(cams.try_into().unwrap_or_else(|_| unreachable!()));
            f.samples.push(s);
            if s.next.is_empty() || f.samples.len() > t.sample.len() {
                break;
            }
            tok = s.next.as_str();
        }
        sum.scenes += 1;
        scenes.push(f);
    }

    let stage = Staging::new(out)?;
    let dir = stage.path.clone();
    let total: usize = scenes
        .iter()
        .filter(|f| f.samples.len() >= PAST_FRAMES + FUTURE_STEPS)
        .map(|f| f.samples.len())
        .sum();
    let (ow, oh) = (opt.width, opt.height);
    let zero_depth = encode_png(
        ow,
        oh,
        &vec![0u8; (ow * oh * 2) as usize],
        image::ExtendedColorType::L16,
    );
    // KITTI flow with every pixel invalid: u = v = 0 (2^15), B = 0; native-endian samples,
    // as `image`'s encoder wants them (see `data::write_camera`).
    let flow_px: Vec<u8> = (0..ow * oh)
        .flat_map(|_| [32768u16, 32768, 0])
        .flat_map(u16::to_ne_bytes)
        .collect();
    let zero_flow = encode_png(ow, oh, &flow_px, image::ExtendedColorType::Rgb16);
    let mut rig: Option<(Rig, Vec<CalibratedSensor>)> = None;
    let mut maps: HashMap<String, MapLayers> = HashMap::new();
    let mut entries = Vec::new();
    let mut done = 0;
    let mut used_names: HashMap<String, usize> = HashMap::new();
    for f in &scenes {
        let n = f.samples.len();
        if n < PAST_FRAMES + FUTURE_STEPS {
            sum.skipped_samples += n;
            continue;
        }
        let n_samples = n + 1 - PAST_FRAMES - FUTURE_STEPS;
        sum.skipped_samples += n - n_samples;
        // Rig: the first written scene's calibration; later scenes are measured against it.
        let calibs: Vec<&CalibratedSensor> = f.cams[0]
            .iter()
            .map(|sd| &t.calibrated_sensor[calib_ix[sd.calibrated_sensor_token.as_str()]])
            .collect();
        match &rig {
            None => {
                let mut cams = Vec::new();
                for (c, sd) in f.cams[0].iter().enumerate() {
                    let mut cam = camera_of(CAMERA_NAMES[c], calibs[c], sd.width, sd.height)?;
                    let ft = fit(sd.width, sd.height, ow, oh);
                    let k = &mut cam.intrinsics;
                    k.fx *= ft.sx;
                    k.fy *= ft.sy;
                    k.cx *= ft.sx;
                    k.cy = k.cy * ft.sy - ft.top as f32;
                    k.width = ow;
                    k.height = oh;
                    sum.resized |= (sd.width, sd.height) != (ow, oh);
                    cams.push(cam);
                }
                let r = Rig { cameras: cams };
                r.validate()?;
                rig = Some((r, calibs.into_iter().cloned().collect()));
            }
            Some((_, first)) => {
                for (a, b) in first.iter().zip(&calibs) {
                    let dt = (0..3)
                        .map(|i| (a.translation[i] - b.translation[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    let dot = (0..4)
                        .map(|i| a.rotation[i] * b.rotation[i])
                        .sum::<f64>()
                        .abs()
                        .min(1.0);
                    sum.rig_spread_m = sum.rig_spread_m.max(dt);
                    sum.rig_spread_deg = sum.rig_spread_deg.max(2.0 * dot.acos().to_degrees());
                }
            }
        }
        // Map of the scene's location.
        let log = &t.log[log_ix[f.scene.log_token.as_str()]];
        if !maps.contains_key(&log.location) {
            let p = root
                .join("maps")
                .join("expansion")
                .join(format!("{}.json", log.location));
            maps.insert(log.location.clone(), MapLayers::load(&p)?);
        }
        let map = &maps[&log.location];
        // The ego track: every ego pose of the scene's sample data, in time order.
        let mut track: Vec<TrackPose> = f
            .samples
            .iter()
            .flat_map(|s| all_sd.get(s.token.as_str()).into_iter().flatten())
            .map(|sd| centre_pose(&t.ego_pose[ego_ix[sd.ego_pose_token.as_str()]]))
            .collect();
        track.sort_by(|a, b| a.t.total_cmp(&b.t));
        track.dedup_by(|a, b| (a.t - b.t).abs() < 1e-7);
        let kin = kinematics(&track);
        let t_first = f.samples[0].timestamp as f64 * 1e-6;
        let mut prev_yaw: Option<f64> = None;
        let mut frames = Vec::with_capacity(n);
        let mut agent_ids: BTreeMap<usize, u32> = BTreeMap::new();
        for (k, s) in f.samples.iter().enumerate() {
            let p = centre_pose(&t.ego_pose[ego_ix[f.pose_sd[k].ego_pose_token.as_str()]]);
            let ti = track
                .binary_search_by(|q| q.t.total_cmp(&p.t))
                .unwrap_or_else(|i| i.min(track.len() - 1));
            let [speed, curvature, accel] = kin[ti];
            // Continuous heading along the scene (the world's headings do not wrap either).
            let yaw = match prev_yaw {
                None => p.yaw,
                Some(py) => py + wrap64(p.yaw - py),
            };
            prev_yaw = Some(yaw);
            let mut agents = Vec::new();
            for a in anns.get(s.token.as_str()).into_iter().flatten() {
                let ii = inst_ix[a.instance_token.as_str()];
                let inst = &t.instance[ii];
                let cat = &t.category[cat_ix[inst.category_token.as_str()]].name;
                let Some(kind) = agent_kind(cat) else {
                    continue;
                };
                let next_id = agent_ids.len() as u32 + 1;
                let id = *agent_ids.entry(ii).or_insert(next_id);
                // Speed from the neighbouring annotations of the same instance.
                let nb = |tok: &str| (!tok.is_empty()).then(|| &t.sample_annotation[ann_ix[tok]]);
                let ts = |a: &SampleAnnotation| {
                    t.sample[sample_ix[a.sample_token.as_str()]].timestamp as f64 * 1e-6
                };
                let (a0, a1) = (nb(&a.prev).unwrap_or(a), nb(&a.next).unwrap_or(a));
                let dt = ts(a1) - ts(a0);
                let speed = if dt > 0.0 {
                    (a1.translation[0] - a0.translation[0])
                        .hypot(a1.translation[1] - a0.translation[1])
                        / dt
                } else {
                    0.0
                };
                let parked = a
                    .attribute_tokens
                    .iter()
                    .any(|at| t.attribute[attr_ix[at.as_str()]].name == "vehicle.parked");
                let ped = kind == AgentKind::Pedestrian;
                // Pedestrians are cylinders of diameter `width` in the project.
                let width = if ped {
                    a.size[0].max(a.size[1])
                } else {
                    a.size[0]
                };
                agents.push(AgentState {
                    id,
                    kind,
                    x: a.translation[0] as f32,
                    y: a.translation[1] as f32,
                    yaw: quat_yaw(a.rotation) as f32,
                    length: if ped { width } else { a.size[1] } as f32,
                    width: width as f32,
                    height: a.size[2] as f32,
                    speed: speed as f32,
                    parked,
                    color: [128, 128, 128],
                });
            }
            agents.sort_by_key(|a| a.id);
            frames.push(FrameMeta {
                index: k,
                time: s.timestamp as f64 * 1e-6 - t_first,
                ego: EgoState {
                    x: p.x as f32,
                    y: p.y as f32,
                    heading: yaw as f32,
                    curvature: curvature as f32,
                    speed: speed as f32,
                    accel: accel as f32,
                },
                agents,
            });
        }
        // Directory name: the scene name, made safe and unique.
        let mut name: String = f
            .scene
            .name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        if name.is_empty() {
            name = "scene".into();
        }
        let count = used_names.entry(name.clone()).or_insert(0);
        *count += 1;
        if *count > 1 {
            name = format!("{name}_{}", *count - 1);
        }
        let sdir = dir.join(&name);
        std::fs::create_dir_all(sdir.join("labels")).map_err(io(&sdir))?;
        // Images: decode, fit, write, cameras spread over threads.
        for k in 0..n {
            let fdir = sdir.join("frames").join(format!("{k:06}"));
            std::fs::create_dir_all(&fdir).map_err(io(&fdir))?;
            let jobs: Vec<(usize, PathBuf)> = f.cams[k]
                .iter()
                .enumerate()
                .map(|(c, sd)| (c, root.join(&sd.filename)))
                .collect();
            let threads = opt.threads.max(1);
            let res: Vec<Result<()>> = std::thread::scope(|sc| {
                let hs: Vec<_> = jobs
                    .chunks(jobs.len().div_ceil(threads))
                    .map(|chunk| {
                        let (fdir, zd, zf) = (&fdir, &zero_depth, &zero_flow);
                        sc.spawn(move || -> Result<()> {
                            for (c, src) in chunk {
                                let img = read_rgb(src)?;
                                let ft = fit(img.width(), img.height(), ow, oh);
                                let img = apply_fit(img, ft, ow, oh);
                                let name = CAMERA_NAMES[*c];
                                save_png(
                                    &fdir.join(format!("{name}.png")),
                                    ow,
                                    oh,
                                    img.as_raw(),
                                    image::ExtendedColorType::Rgb8,
                                )?;
                                for (suffix, bytes) in [("_depth", zd), ("_flow", zf)] {
                                    let p = fdir.join(format!("{name}{suffix}.png"));
                                    std::fs::write(&p, bytes).map_err(io(&p))?;
                                }
                            }
                            Ok(())
                        })
                    })
                    .collect();
                hs.into_iter()
                    .map(|h| h.join().expect("image thread"))
                    .collect()
            });
            res.into_iter().collect::<Result<Vec<()>>>()?;
            done += 1;
            progress(done, total);
        }
        // Labels of every sample.
        let mut samples = Vec::with_capacity(n_samples);
        for t0 in PAST_FRAMES - 1..PAST_FRAMES - 1 + n_samples {
            let pose0 = frames[t0].ego.pose();
            let st = map.static_layer(&opt.grid, &pose0);
            let mut bits = Vec::with_capacity(st.len() * (FUTURE_STEPS + 1));
            for fr in &frames[t0..=t0 + FUTURE_STEPS] {
                let mut m = st.clone();
                labels::draw_agents(&opt.grid, &pose0, &fr.agents, &mut m);
                bits.extend_from_slice(&m);
            }
            let lm = LabelMaps {
                steps: FUTURE_STEPS + 1,
                rows: opt.grid.rows,
                cols: opt.grid.cols,
                bits,
            };
            crate::data::save_labels(&sdir.join("labels").join(format!("{t0:06}.png")), &lm)?;
            samples.push(t0);
        }
        let meta = SequenceMeta {
            name: name.clone(),
            world: None,
            environment: None,
            frames,
            route: route_of(&track),
            samples,
            source: Some(SourceInfo {
                dataset: "nuscenes".into(),
                version: opt.version.clone(),
                scene_token: f.scene.token.clone(),
                scene_name: f.scene.name.clone(),
                location: log.location.clone(),
                sample_tokens: f.samples.iter().map(|s| s.token.clone()).collect(),
            }),
        };
        write_json(&sdir.join("sequence.json"), &meta)?;
        sum.sequences += 1;
        sum.samples += n_samples;
        sum.frames += n;
        entries.push(SequenceEntry {
            name,
            frames: n,
            samples: n_samples,
        });
    }
    let Some((rig, _)) = rig else {
        return Err(nusc(format!(
            "no scene of {} has {} key frames (5 past + 10 future): nothing to import ({} scenes, {} key frames skipped)",
            opt.version,
            PAST_FRAMES + FUTURE_STEPS,
            sum.scenes,
            sum.skipped_samples
        )));
    };
    rig.save(&dir.join("rig.json"))?;
    let meta = DatasetMeta {
        format: FORMAT.into(),
        version: VERSION,
        split: opt.split,
        seed: 0,
        grid: opt.grid,
        classes: CLASSES.iter().map(|s| s.to_string()).collect(),
        cameras: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
        image_width: ow,
        image_height: oh,
        frame_dt: FRAME_DT,
        past_frames: PAST_FRAMES,
        future_steps: FUTURE_STEPS,
        samples: sum.samples,
        sequences: entries,
    };
    write_json(&dir.join("dataset.json"), &meta)?;
    stage.commit()?;
    Ok(sum)
}

/// Reads an LSS-style split file `{"train": [scene names], "val": [...]}`.
pub fn read_splits(path: &Path) -> Result<BTreeMap<String, Vec<String>>> {
    let s = std::fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&s).map_err(|e| {
        file_err(
            path,
            format!("expected {{\"train\": [scene names], \"val\": [...]}}: {e}"),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2 Hz poses on a circle of radius 20 m driven at 10 m/s (left turn).
    fn circle() -> Vec<TrackPose> {
        (0..12)
            .map(|i| {
                let t = i as f64 * 0.5;
                let a = t * 10.0 / 20.0;
                TrackPose {
                    t,
                    x: 20.0 * a.sin(),
                    y: 20.0 * (1.0 - a.cos()),
                    yaw: a,
                }
            })
            .collect()
    }

    #[test]
    fn kinematics_by_finite_differences() {
        let k = kinematics(&circle());
        // Interior poses (the ends are one-sided, and so are their neighbours' accelerations).
        for v in &k[2..10] {
            assert!((v[0] - 10.0).abs() < 0.15, "speed {v:?}");
            assert!((v[1] - 0.05).abs() < 0.002, "curvature {v:?}");
            assert!(v[2].abs() < 0.05, "accel {v:?}");
        }
    }

    #[test]
    fn route_follows_arcs_between_key_frames() {
        let r = route_of(&circle());
        assert!(r.len() > 50);
        for p in &r {
            let d = (p[0] as f64).hypot(p[1] as f64 - 20.0);
            assert!((d - 20.0).abs() < 0.01, "{p:?} is {d} m from the centre");
        }
    }

    #[test]
    fn a_standing_ego_gets_a_two_point_route() {
        let still = vec![
            TrackPose {
                t: 0.0,
                x: 3.0,
                y: 4.0,
                yaw: std::f64::consts::FRAC_PI_2,
            };
            5
        ];
        let r = route_of(&still);
        assert_eq!(r.len(), 2);
        assert!(
            (r[1][0] - 3.0).abs() < 1e-6 && (r[1][1] - 5.0).abs() < 1e-6,
            "{r:?}"
        );
    }

    #[test]
    fn fit_scales_to_the_width_and_crops_the_top() {
        let f = fit(1600, 900, 176, 64);
        assert_eq!((f.rh, f.top), (99, 35));
        assert!((f.sx - 0.11).abs() < 1e-6 && (f.sy - 0.11).abs() < 1e-6);
        // Too short: padded equally above and below.
        assert_eq!(fit(1600, 400, 176, 64).top, -10);
    }

    #[test]
    fn static_layer_fills_polygons_and_divider_bands() {
        let sq = vec![[0.0, -2.0], [10.0, -2.0], [10.0, 2.0], [0.0, 2.0]];
        let m = MapLayers {
            drivable: vec![(vec![sq.clone()], bbox(sq.iter()))],
            dividers: vec![(vec![[0.0, 0.0], [10.0, 0.0]], [0.0, 0.0, 10.0, 0.0])],
        };
        let g = labels::DEFAULT_GRID;
        let st = m.static_layer(&g, &Se2::IDENTITY);
        let at = |x: f32, y: f32| {
            let [q, r] = g.to_cell([x, y]);
            st[r as usize * g.cols + q as usize]
        };
        assert_eq!(at(5.1, 1.6), DRIVABLE);
        assert_eq!(at(5.1, 0.1), DRIVABLE | LANE_DIVIDER);
        assert_eq!(at(-1.0, 0.1), 0);
        assert_eq!(at(5.1, 2.4), 0);
        // 10 m x 4 m at 0.5 m cells: 20 x 8 cells.
        assert_eq!(st.iter().filter(|b| **b & DRIVABLE != 0).count(), 160);
    }
}
