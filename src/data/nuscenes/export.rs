//! Export of a world-generated data set (docs/dataset.md) in the nuScenes v1.0 schema and
//! folder layout: `OUT/v1.0-NAME/` with the 13 tables, `OUT/samples/CAM_*/` (the PNGs as they
//! are, `fileformat` "png"), `OUT/samples/LIDAR_TOP/` (empty point clouds: the world has no
//! lidar, but tools take the sample's ego pose from it), `OUT/maps/expansion/LOCATION.json`
//! (the town regenerated from the sequence's seeds: drivable areas as polygons, road/lane
//! dividers as lines, lanes with arcline centre lines) and `OUT/maps/TOKEN.png` (the drivable
//! semantic prior at 10 px/m). One sequence = one log = one scene = one map; every frame is a
//! key frame. Everything is written to a hidden sibling directory and renamed at the end.

use std::collections::BTreeMap;
use std::path::Path;

use glam::Vec2;

use super::schema::*;
use super::{
    ATTRIBUTES, CATEGORIES, LIDAR, REAR_AXLE_TO_CENTER, Staging, VISIBILITY, file_err, io, nusc,
    token, yaw_quat,
};
use crate::data::{Dataset, FrameMeta, write_json};
use crate::error::Result;
use crate::geometry::{CAMERA_NAMES, Rig};
use crate::sim::town::{LANE_W, TEXELS_PER_M, Town};
use crate::sim::{AgentKind, AgentState};

/// Options of `export`.
#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// The version folder is `v1.0-{name}`.
    pub name: String,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            name: "ivmp".into(),
        }
    }
}

/// What `export` wrote.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ExportSummary {
    pub version: String,
    pub scenes: usize,
    pub samples: usize,
    pub sample_data: usize,
    pub sample_annotations: usize,
    pub instances: usize,
    pub maps: usize,
}

/// Global timestamp (us) of the first drive: 2020-09-13; drives are one hour apart.
const BASE_US: i64 = 1_600_000_000_000_000;
const DRIVE_US: i64 = 3_600_000_000;
/// Resolution of the semantic prior PNG (m per pixel), as nuScenes' map masks.
const MASK_RES: f32 = 0.1;
/// Geometry is simplified (Douglas-Peucker) to this tolerance (m): far below a label cell.
const SIMPLIFY: f32 = 0.01;

/// A lidar mounted as nuScenes' LIDAR_TOP (ego frame, rear-axle origin): x right, y forward.
const LIDAR_T: [f64; 3] = [0.943713, 0.0, 1.84023];

/// Exports the data set at `data` to `out` (which must not exist or be empty);
/// `progress(done, total)` is told each finished sequence.
pub fn export(
    data: &Path,
    out: &Path,
    opt: &ExportOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<ExportSummary> {
    let ds = Dataset::open(data)?;
    let stage = Staging::new(out)?;
    let root = stage.path.clone();
    let version = format!("v1.0-{}", opt.name);
    let mut t = Tables::default();
    for (name, desc) in CATEGORIES {
        t.category.push(Category {
            token: token(&format!("category/{name}")),
            name: name.into(),
            description: desc.into(),
        });
    }
    for (name, desc) in ATTRIBUTES {
        t.attribute.push(Attribute {
            token: token(&format!("attribute/{name}")),
            name: name.into(),
            description: desc.into(),
        });
    }
    for (tok, level, desc) in VISIBILITY {
        t.visibility.push(Visibility {
            token: tok.into(),
            level: level.into(),
            description: desc.into(),
        });
    }
    let channels: Vec<&str> = CAMERA_NAMES.iter().copied().chain([LIDAR]).collect();
    for ch in &channels {
        t.sensor.push(Sensor {
            token: token(&format!("sensor/{ch}")),
            channel: ch.to_string(),
            modality: if *ch == LIDAR { "lidar" } else { "camera" }.into(),
        });
        std::fs::create_dir_all(root.join("samples").join(ch)).map_err(io(&root))?;
    }
    std::fs::create_dir_all(root.join("maps").join("expansion")).map_err(io(&root))?;
    let (w, h) = ds.rig.image_size();
    let n = ds.num_sequences();
    let mut sum = ExportSummary {
        version: version.clone(),
        ..ExportSummary::default()
    };
    for i in 0..n {
        let seq = ds.sequence(i)?;
        let wp = seq.meta.world.as_ref().ok_or_else(|| {
            nusc(format!(
                "sequence {} has no world parameters (an imported recording?): its town cannot be regenerated for the map",
                seq.meta.name
            ))
        })?;
        let town = Town::generate(&wp.town);
        // Scene names (and so every token) carry the split and seed, so that exports of
        // different splits can be merged into one version folder without collisions.
        let scene = format!(
            "{}-{}-{}",
            format!("{:?}", ds.meta.split).to_lowercase(),
            ds.meta.seed,
            seq.meta.name
        );
        let location = format!(
            "ivmp-{}-{:016x}",
            format!("{:?}", wp.town.family).to_lowercase(),
            wp.town.seed
        );
        let logfile = format!("ivmp-{scene}");
        let log_token = token(&format!("log/{scene}"));
        t.log.push(Log {
            token: log_token.clone(),
            logfile: logfile.clone(),
            vehicle: "ivmp-ego".into(),
            date_captured: "2020-09-13".into(),
            location: location.clone(),
        });
        // Map: expansion JSON + the semantic prior PNG.
        let map_token = token(&format!("map/{scene}"));
        let exp = map_expansion(&town, &location);
        write_json(
            &root
                .join("maps")
                .join("expansion")
                .join(format!("{location}.json")),
            &exp,
        )?;
        let mask_name = format!("maps/{map_token}.png");
        write_mask(&town, &root.join(&mask_name))?;
        t.map.push(Map {
            token: map_token,
            log_tokens: vec![log_token.clone()],
            category: "semantic_prior".into(),
            filename: mask_name,
        });
        sum.maps += 1;
        // Calibration, one record per sensor per scene (nuScenes calibrates per log).
        let calib: Vec<String> = channels
            .iter()
            .map(|ch| token(&format!("calibrated_sensor/{scene}/{ch}")))
            .collect();
        for (c, ch) in channels.iter().enumerate() {
            t.calibrated_sensor
                .push(calibrated_sensor(&ds.rig, c, ch, &calib[c]));
        }
        let scene_token = token(&format!("scene/{scene}"));
        let frames = &seq.meta.frames;
        let ts = |f: &FrameMeta| BASE_US + i as i64 * DRIVE_US + (f.time * 1e6).round() as i64;
        let sample_tok = |k: usize| token(&format!("sample/{scene}/{k}"));
        let sd_tok = |k: usize, ch: &str| token(&format!("sample_data/{scene}/{k}/{ch}"));
        let at = |k: usize, v: String| if k < frames.len() { v } else { String::new() };
        for (k, f) in frames.iter().enumerate() {
            let stamp = ts(f);
            t.sample.push(Sample {
                token: sample_tok(k),
                timestamp: stamp,
                prev: if k == 0 {
                    String::new()
                } else {
                    sample_tok(k - 1)
                },
                next: at(k + 1, sample_tok(k + 1)),
                scene_token: scene_token.clone(),
            });
            // nuScenes' ego origin is the rear axle, ours the box centre.
            let (hs, hc) = (f.ego.heading as f64).sin_cos();
            let rear = [
                f.ego.x as f64 - REAR_AXLE_TO_CENTER * hc,
                f.ego.y as f64 - REAR_AXLE_TO_CENTER * hs,
                0.0,
            ];
            for (c, ch) in channels.iter().enumerate() {
                let ego_token = token(&format!("ego_pose/{scene}/{k}/{ch}"));
                t.ego_pose.push(EgoPose {
                    token: ego_token.clone(),
                    translation: rear,
                    rotation: yaw_quat(f.ego.heading as f64),
                    timestamp: stamp,
                });
                let (filename, fileformat, width, height) = if *ch == LIDAR {
                    let name = format!("samples/{ch}/{logfile}__{ch}__{stamp}.pcd.bin");
                    let p = root.join(&name);
                    std::fs::write(&p, []).map_err(io(&p))?;
                    (name, "pcd", 0, 0)
                } else {
                    let name = format!("samples/{ch}/{logfile}__{ch}__{stamp}.png");
                    let src = seq
                        .dir
                        .join("frames")
                        .join(format!("{k:06}"))
                        .join(format!("{ch}.png"));
                    let dst = root.join(&name);
                    std::fs::copy(&src, &dst).map_err(io(&src))?;
                    (name, "png", w, h)
                };
                t.sample_data.push(SampleData {
                    token: sd_tok(k, ch),
                    sample_token: sample_tok(k),
                    ego_pose_token: ego_token,
                    calibrated_sensor_token: calib[c].clone(),
                    timestamp: stamp,
                    fileformat: fileformat.into(),
                    is_key_frame: true,
                    height,
                    width,
                    filename,
                    prev: if k == 0 {
                        String::new()
                    } else {
                        sd_tok(k - 1, ch)
                    },
                    next: at(k + 1, sd_tok(k + 1, ch)),
                });
                sum.sample_data += 1;
            }
        }
        // Annotations: the agents that can reach a label map. Frame f is a future step of the
        // samples whose t0 is f-10 .. f, so keep agents near the ego at any of those frames.
        let g = ds.meta.grid;
        let reach = (g.x_max.abs().max((g.x_max - g.rows as f32 * g.cell).abs()))
            .hypot(g.y_max.abs().max((g.y_max - g.cols as f32 * g.cell).abs()))
            + 12.0;
        let mut tracks: BTreeMap<u32, Vec<(usize, &AgentState)>> = BTreeMap::new();
        for (k, f) in frames.iter().enumerate() {
            let lo = k.saturating_sub(crate::data::FUTURE_STEPS);
            for a in &f.agents {
                let near = frames[lo..=k]
                    .iter()
                    .any(|o| Vec2::new(o.ego.x, o.ego.y).distance(a.pos()) <= reach);
                if near {
                    tracks.entry(a.id).or_default().push((k, a));
                }
            }
        }
        for (id, tr) in &tracks {
            let inst = token(&format!("instance/{scene}/{id}"));
            let ann = |k: usize| token(&format!("sample_annotation/{scene}/{k}/{id}"));
            let cat = match tr[0].1.kind {
                AgentKind::Car | AgentKind::Van => "vehicle.car",
                AgentKind::Truck => "vehicle.truck",
                AgentKind::Pedestrian => "human.pedestrian.adult",
            };
            t.instance.push(Instance {
                token: inst.clone(),
                category_token: token(&format!("category/{cat}")),
                nbr_annotations: tr.len() as u32,
                first_annotation_token: ann(tr[0].0),
                last_annotation_token: ann(tr[tr.len() - 1].0),
            });
            for (j, (k, a)) in tr.iter().enumerate() {
                let attr = match (a.kind, a.parked, a.speed.abs() > 0.2) {
                    (AgentKind::Pedestrian, _, true) => "pedestrian.moving",
                    (AgentKind::Pedestrian, _, false) => "pedestrian.standing",
                    (_, true, _) => "vehicle.parked",
                    (_, false, true) => "vehicle.moving",
                    (_, false, false) => "vehicle.stopped",
                };
                t.sample_annotation.push(SampleAnnotation {
                    token: ann(*k),
                    sample_token: sample_tok(*k),
                    instance_token: inst.clone(),
                    visibility_token: "4".into(),
                    attribute_tokens: vec![token(&format!("attribute/{attr}"))],
                    translation: [a.x as f64, a.y as f64, 0.5 * a.height as f64],
                    size: [a.width as f64, a.length as f64, a.height as f64],
                    rotation: yaw_quat(a.yaw as f64),
                    prev: if j == 0 {
                        String::new()
                    } else {
                        ann(tr[j - 1].0)
                    },
                    next: tr.get(j + 1).map_or(String::new(), |(k1, _)| ann(*k1)),
                    num_lidar_pts: 0,
                    num_radar_pts: 0,
                });
            }
        }
        sum.instances += tracks.len();
        let env = seq.meta.environment.as_ref();
        t.scene.push(Scene {
            token: scene_token,
            log_token,
            nbr_samples: frames.len() as u32,
            first_sample_token: sample_tok(0),
            last_sample_token: sample_tok(frames.len().saturating_sub(1)),
            name: scene.clone(),
            description: format!(
                "ivmp world drive {scene}: {:?} town (seed {:#x}), traffic density {:.2}{}",
                wp.town.family,
                wp.town.seed,
                wp.density,
                env.map_or(String::new(), |e| format!(", {:?}", e.weather)
                    .to_lowercase())
            ),
        });
        sum.scenes += 1;
        sum.samples += frames.len();
        progress(i + 1, n);
    }
    sum.sample_annotations = t.sample_annotation.len();
    super::check_foreign_keys(&t)?;
    write_tables(&root.join(&version), &t)?;
    stage.commit()?;
    Ok(sum)
}

/// Writes the 13 tables as `dir/NAME.json`.
pub fn write_tables(dir: &Path, t: &Tables) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let j = |name: &str| dir.join(format!("{name}.json"));
    write_json(&j("attribute"), &t.attribute)?;
    write_json(&j("calibrated_sensor"), &t.calibrated_sensor)?;
    write_json(&j("category"), &t.category)?;
    write_json(&j("ego_pose"), &t.ego_pose)?;
    write_json(&j("instance"), &t.instance)?;
    write_json(&j("log"), &t.log)?;
    write_json(&j("map"), &t.map)?;
    write_json(&j("sample"), &t.sample)?;
    write_json(&j("sample_annotation"), &t.sample_annotation)?;
    write_json(&j("sample_data"), &t.sample_data)?;
    write_json(&j("scene"), &t.scene)?;
    write_json(&j("sensor"), &t.sensor)?;
    write_json(&j("visibility"), &t.visibility)
}

/// The rig's camera `c` (or the lidar) as a calibrated_sensor record: translations move to
/// nuScenes' rear-axle origin, intrinsics to pixel centres at integers (ours are at +0.5).
fn calibrated_sensor(rig: &Rig, c: usize, ch: &str, tok: &str) -> CalibratedSensor {
    let sensor_token = token(&format!("sensor/{ch}"));
    if ch == LIDAR {
        return CalibratedSensor {
            token: tok.into(),
            sensor_token,
            translation: LIDAR_T,
            rotation: yaw_quat(-std::f64::consts::FRAC_PI_2),
            camera_intrinsic: vec![],
        };
    }
    let cam = &rig.cameras[c];
    let e = cam.extrinsics;
    let k = cam.intrinsics;
    CalibratedSensor {
        token: tok.into(),
        sensor_token,
        translation: [
            e.translation[0] as f64 + REAR_AXLE_TO_CENTER,
            e.translation[1] as f64,
            e.translation[2] as f64,
        ],
        rotation: e.rotation.map(|v| v as f64),
        camera_intrinsic: vec![
            vec![k.fx as f64, 0.0, k.cx as f64 - 0.5],
            vec![0.0, k.fy as f64, k.cy as f64 - 0.5],
            vec![0.0, 0.0, 1.0],
        ],
    }
}

/// Douglas-Peucker simplification of an open polyline (endpoints kept).
fn simplify(pts: &[Vec2], tol: f32) -> Vec<Vec2> {
    if pts.len() < 3 {
        return pts.to_vec();
    }
    let mut keep = vec![false; pts.len()];
    keep[0] = true;
    keep[pts.len() - 1] = true;
    let mut stack = vec![(0, pts.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        let (pa, pb) = (pts[a], pts[b]);
        let d = pb - pa;
        let len = d.length();
        let (mut best, mut at) = (0.0f32, 0);
        for (i, p) in pts.iter().enumerate().take(b).skip(a + 1) {
            let dist = if len < 1e-6 {
                p.distance(pa)
            } else {
                (d.perp_dot(*p - pa) / len).abs()
            };
            if dist > best {
                best = dist;
                at = i;
            }
        }
        if best > tol {
            keep[at] = true;
            stack.push((a, at));
            stack.push((at, b));
        }
    }
    pts.iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(p, _)| *p)
        .collect()
}

/// Offsets a polyline sideways (left positive) by averaged segment normals.
fn offset(pts: &[Vec2], d: f32) -> Vec<Vec2> {
    let n = pts.len();
    (0..n)
        .map(|k| {
            let t = (pts[(k + 1).min(n - 1)] - pts[k.saturating_sub(1)]).normalize_or_zero();
            pts[k] + t.perp() * d
        })
        .collect()
}

/// Accumulates the geometric layers with tokens namespaced by the map's location.
struct MapBuilder {
    loc: String,
    m: MapExpansion,
}

impl MapBuilder {
    fn node(&mut self, p: Vec2) -> String {
        let tok = token(&format!("node/{}/{}", self.loc, self.m.node.len()));
        self.m.node.push(MapNode {
            token: tok.clone(),
            x: p.x as f64,
            y: p.y as f64,
        });
        tok
    }
    fn line(&mut self, pts: &[Vec2]) -> String {
        let node_tokens = pts.iter().map(|p| self.node(*p)).collect();
        let tok = token(&format!("line/{}/{}", self.loc, self.m.line.len()));
        self.m.line.push(MapLine {
            token: tok.clone(),
            node_tokens,
        });
        tok
    }
    fn polygon(&mut self, ring: &[Vec2]) -> String {
        let exterior_node_tokens = ring.iter().map(|p| self.node(*p)).collect();
        let tok = token(&format!("polygon/{}/{}", self.loc, self.m.polygon.len()));
        self.m.polygon.push(MapPolygon {
            token: tok.clone(),
            exterior_node_tokens,
            holes: vec![],
        });
        tok
    }
    /// The strip of half width `hw` around a polyline as one ring (left side, then right back).
    fn strip(&mut self, pts: &[Vec2], hw: f32) -> String {
        let mut ring = simplify(&offset(pts, hw), SIMPLIFY);
        let mut right = simplify(&offset(pts, -hw), SIMPLIFY);
        right.reverse();
        ring.extend(right);
        self.polygon(&ring)
    }
}

/// The town as a nuScenes map expansion. The drivable polygons are the shapes the world's
/// raster is painted from (road strips, junction plazas, road mouths, turning sweeps), the
/// dividers the bands it labels (centre line = road_divider, lane lines = lane_divider, none
/// within 4 m of a junction), so rasterising the map gives back the world's labels.
pub fn map_expansion(town: &Town, location: &str) -> MapExpansion {
    let mut b = MapBuilder {
        loc: location.to_string(),
        m: MapExpansion {
            version: "1.3".into(),
            ..MapExpansion::default()
        },
    };
    let ras = &town.raster;
    b.m.canvas_edge = [
        (ras.x0 + ras.w as f32 / TEXELS_PER_M).max(0.0) as f64,
        (ras.y0 + ras.h as f32 / TEXELS_PER_M).max(0.0) as f64,
    ];
    for (ri, r) in town.roads.iter().enumerate() {
        let poly = b.strip(&r.center, r.half_width());
        b.m.drivable_area.push(DrivableArea {
            token: token(&format!("drivable_area/{location}/road/{ri}")),
            polygon_tokens: vec![poly],
        });
        // Dividers: the world labels the band |d| < 0.3 m around the centre line and each
        // line between same-direction lanes, from 4 m after the plaza to 4 m before the next.
        let n = r.center.len();
        if n < 10 {
            continue;
        }
        let mid = &r.center[4..=n - 5];
        let line = b.line(&simplify(mid, SIMPLIFY));
        b.m.road_divider.push(Divider {
            token: token(&format!("road_divider/{location}/{ri}")),
            line_token: line,
            road_segment_token: None,
            lane_divider_segments: None,
        });
        for j in 1..r.lanes {
            for side in [1.0f32, -1.0] {
                let d = j as f32 * LANE_W * side;
                // Same normals as the raster (centre-line normals per point).
                let pts: Vec<Vec2> = (4..=n - 5).map(|k| r.center[k] + r.normal(k) * d).collect();
                let pts = simplify(&pts, SIMPLIFY);
                let line = b.line(&pts);
                let segs = b.m.line.last().unwrap().node_tokens.clone();
                b.m.lane_divider.push(Divider {
                    token: token(&format!("lane_divider/{location}/{ri}/{j}/{side}")),
                    line_token: line,
                    road_segment_token: None,
                    lane_divider_segments: Some(
                        segs.into_iter()
                            .map(|node_token| DividerSegment {
                                node_token,
                                segment_type: "DOUBLE_DASHED_WHITE".into(),
                            })
                            .collect(),
                    ),
                });
            }
        }
    }
    // Junctions: the plaza disc, the road mouths and the turning sweeps.
    for (ni, node) in town.nodes.iter().enumerate() {
        let mut polys = Vec::new();
        let k = 96;
        let disc: Vec<Vec2> = (0..k)
            .map(|i| {
                node.pos
                    + Vec2::from_angle(i as f32 / k as f32 * std::f32::consts::TAU) * node.radius
            })
            .collect();
        polys.push(b.polygon(&disc));
        for &ri in &node.roads {
            let r = &town.roads[ri];
            let n = r.center.len();
            let hw = r.half_width();
            let (kc, kin) = if r.a == ni { (0, 1) } else { (n - 1, n - 2) };
            let c = r.center[kc];
            let nn = r.normal(kc) * hw;
            let into = (r.center[kin] - c).normalize() * 0.5;
            polys.push(b.polygon(&[node.pos, c - nn + into, c + nn + into]));
        }
        b.m.drivable_area.push(DrivableArea {
            token: token(&format!("drivable_area/{location}/junction/{ni}")),
            polygon_tokens: polys,
        });
    }
    let mut sweeps: BTreeMap<usize, Vec<String>> = BTreeMap::new();
    for l in town.lanes.iter().filter(|l| l.is_connector()) {
        let crate::sim::town::LaneKind::Connector { node } = l.kind else {
            continue;
        };
        // The raster paves each segment +-2.2 m wide, 0.3 m beyond both ends.
        let mut pts = l.pts.clone();
        let m = pts.len();
        if m >= 2 {
            let d0 = (pts[1] - pts[0]).normalize_or_zero();
            let d1 = (pts[m - 1] - pts[m - 2]).normalize_or_zero();
            pts[0] -= d0 * 0.3;
            pts[m - 1] += d1 * 0.3;
            let p = b.strip(&pts, 2.2);
            sweeps.entry(node).or_default().push(p);
        }
    }
    for (node, polys) in sweeps {
        b.m.drivable_area.push(DrivableArea {
            token: token(&format!("drivable_area/{location}/sweep/{node}")),
            polygon_tokens: polys,
        });
    }
    // Lanes and lane connectors with their centre lines (straight arcline pieces).
    let lane_tok = |i: usize| token(&format!("lane/{location}/{i}"));
    for (i, l) in town.lanes.iter().enumerate() {
        let poly = b.strip(&l.pts, 0.5 * LANE_W);
        let tok = lane_tok(i);
        let pts = simplify(&l.pts, SIMPLIFY);
        let mut arcs = Vec::new();
        for w in pts.windows(2) {
            let yaw = (w[1] - w[0]).to_angle() as f64;
            let len = w[0].distance(w[1]) as f64;
            arcs.push(ArclinePath {
                start_pose: [w[0].x as f64, w[0].y as f64, yaw],
                end_pose: [w[1].x as f64, w[1].y as f64, yaw],
                shape: "LSR".into(),
                radius: 999.999,
                segment_length: [0.0, len, 0.0],
            });
        }
        b.m.arcline_path_3.insert(tok.clone(), arcs);
        b.m.connectivity.insert(
            tok.clone(),
            Connectivity {
                incoming: l.pred.iter().map(|&p| lane_tok(p)).collect(),
                outgoing: l.succ.iter().map(|&s| lane_tok(s)).collect(),
            },
        );
        if l.is_connector() {
            b.m.lane_connector.push(LaneConnector {
                token: tok,
                polygon_token: poly,
            });
        } else {
            let n = l.pts.len();
            let across = |k: usize| {
                let t =
                    (l.pts[(k + 1).min(n - 1)] - l.pts[k.saturating_sub(1)]).normalize_or_zero();
                let h = t.perp() * (0.5 * LANE_W);
                [l.pts[k] + h, l.pts[k] - h]
            };
            let from = b.line(&across(0));
            let to = b.line(&across(n - 1));
            b.m.lane.push(Lane {
                token: tok,
                polygon_token: poly,
                lane_type: "CAR".into(),
                from_edge_line_token: from,
                to_edge_line_token: to,
                left_lane_divider_segments: vec![],
                right_lane_divider_segments: vec![],
            });
        }
    }
    b.m
}

/// The drivable semantic prior as an 8-bit PNG (255 = drivable) at 10 px/m, pixel (0, 0) at
/// the top left of [0, canvas_w] x [0, canvas_h] as nuScenes' `MapMask` reads it (it has no
/// origin, so the part of a town at negative coordinates is not in this raster; the vector map
/// has all of it).
fn write_mask(town: &Town, path: &Path) -> Result<()> {
    let ras = &town.raster;
    let x1 = (ras.x0 + ras.w as f32 / TEXELS_PER_M).max(MASK_RES);
    let y1 = (ras.y0 + ras.h as f32 / TEXELS_PER_M).max(MASK_RES);
    let (w, h) = ((x1 / MASK_RES) as u32, (y1 / MASK_RES) as u32);
    let mut px = vec![0u8; (w * h) as usize];
    for py in 0..h {
        let y = (h - py) as f32 * MASK_RES - 0.5 * MASK_RES;
        for qx in 0..w {
            let x = (qx as f32 + 0.5) * MASK_RES;
            if ras.drivable(Vec2::new(x, y)) {
                px[(py * w + qx) as usize] = 255;
            }
        }
    }
    crate::data::save_png(path, w, h, &px, image::ExtendedColorType::L8)
        .map_err(|e| file_err(path, e.to_string()))
}
