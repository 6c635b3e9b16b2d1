//! CPU ray-cast renderer: per pixel, a ray against the ground (town raster: road, paint,
//! sidewalk, grass), boxes/cylinders (vehicles, pedestrians, scenery) and the sky, with sun +
//! ambient light, weather/time of day, headlights at night and sensor noise. Per camera it gives
//! `CameraFrame`: RGB8 `[h][w][3]`, metric depth f32 `[h][w]` (camera z, 0 = sky) and the ground-truth
//! optical flow `[h][w][2]` (pixels): pixel p of this frame came from p - flow in the previous one.
//! Multi-threaded by image rows (std::thread::scope); results do not depend on the thread count.

use glam::{Mat3, Vec2, Vec3};
use serde::{Deserialize, Serialize};

use super::agents::{AgentKind, AgentState, Snapshot};
use super::town::{
    BUILDING, GRASS, JUNCTION, PAINT_WHITE, PAINT_YELLOW, ROAD, SHOULDER, SIDEWALK, Solid, Town,
};
use crate::geometry::Rig;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weather {
    Clear,
    Overcast,
    Fog,
    Dusk,
    Night,
    /// Night with fog (the `night-fog` scenario; not sampled for data sets).
    NightFog,
}

impl Weather {
    pub const ALL: [Weather; 5] = [
        Weather::Clear,
        Weather::Overcast,
        Weather::Fog,
        Weather::Dusk,
        Weather::Night,
    ];
}

/// Lighting and sensor conditions of a drive.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Environment {
    pub weather: Weather,
    /// Sun azimuth (rad, world frame) and elevation (rad).
    pub sun_azimuth: f32,
    pub sun_elevation: f32,
    /// Standard deviation of the sensor noise (0..1 intensity units).
    pub noise: f32,
    /// Seeds the sensor noise; vary it per frame.
    pub noise_seed: u64,
}

impl Environment {
    pub fn sample(seed: u64) -> Environment {
        let mut r = crate::util::Rng::new(seed ^ 0xE4F1);
        let weather = match r.f32() {
            x if x < 0.45 => Weather::Clear,
            x if x < 0.65 => Weather::Overcast,
            x if x < 0.75 => Weather::Fog,
            x if x < 0.88 => Weather::Dusk,
            _ => Weather::Night,
        };
        Environment {
            weather,
            sun_azimuth: r.range(0.0, std::f32::consts::TAU),
            sun_elevation: if weather == Weather::Dusk {
                r.range(0.03, 0.12)
            } else {
                r.range(0.4, 1.1)
            },
            noise: if weather == Weather::Night {
                0.03
            } else {
                0.012
            },
            noise_seed: seed,
        }
    }
    pub fn clear() -> Environment {
        Environment {
            weather: Weather::Clear,
            sun_azimuth: 0.8,
            sun_elevation: 0.8,
            noise: 0.0,
            noise_seed: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct CameraFrame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub flow: Vec<[f32; 2]>,
    pub flow_valid: Vec<bool>,
}

/// A primitive in the world frame; `agent` links it to an agent id for flow.
#[derive(Clone, Copy, Debug)]
struct Prim {
    solid: Solid,
    color: Vec3,
    material: u8,
    agent: Option<u32>,
}

fn hash(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    x ^ (x >> 33)
}

fn hash2(ix: i64, iy: i64, salt: u64) -> f32 {
    (hash((ix as u64).wrapping_mul(0x9E37_79B9) ^ (iy as u64).wrapping_mul(0x85EB_CA6B) ^ salt)
        >> 40) as f32
        / (1u64 << 24) as f32
}

/// Smooth value noise in [0, 1): world-anchored, so textures stay put as the camera moves.
fn vnoise(p: Vec2, scale: f32, salt: u64) -> f32 {
    let q = p / scale;
    let (fx, fy) = (q.x.floor(), q.y.floor());
    let (tx, ty) = (q.x - fx, q.y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (ix, iy) = (fx as i64, fy as i64);
    let a = hash2(ix, iy, salt);
    let b = hash2(ix + 1, iy, salt);
    let c = hash2(ix, iy + 1, salt);
    let d = hash2(ix + 1, iy + 1, salt);
    (a + (b - a) * sx) + ((c + (d - c) * sx) - (a + (b - a) * sx)) * sy
}

fn ground_albedo(town: &Town, p: Vec2) -> Vec3 {
    let ras = &town.raster;
    let (s, paint) = match ras.index(p) {
        Some(i) => (ras.surface[i], ras.paint[i]),
        None => (GRASS, 0),
    };
    let n = vnoise(p, 2.0, 1) * 0.6 + vnoise(p, 0.7, 2) * 0.4;
    match s {
        ROAD | SHOULDER | JUNCTION => {
            if paint & PAINT_WHITE != 0 {
                Vec3::splat(0.85)
            } else if paint & PAINT_YELLOW != 0 {
                Vec3::new(0.85, 0.7, 0.2)
            } else {
                let base = if s == SHOULDER { 0.3 } else { 0.24 };
                Vec3::splat(base + 0.06 * n)
            }
        }
        SIDEWALK => {
            let tile = ((p.x * 1.0).rem_euclid(1.0) < 0.05) || ((p.y * 1.0).rem_euclid(1.0) < 0.05);
            Vec3::splat(if tile { 0.42 } else { 0.55 + 0.05 * n })
        }
        BUILDING => Vec3::splat(0.35),
        _ => Vec3::new(0.20, 0.36, 0.12) * (0.75 + 0.5 * n),
    }
}

/// Ray (origin o, direction d) against a primitive: (t, normal, local hit point for flow).
fn intersect(pr: &Prim, o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, Vec3)> {
    match pr.solid {
        Solid::Box {
            c,
            yaw,
            half,
            z0,
            z1,
        } => {
            let (s, co) = yaw.sin_cos();
            // Into box-local axes.
            let rel = Vec3::new(o.x - c.x, o.y - c.y, o.z);
            let lo = Vec3::new(co * rel.x + s * rel.y, -s * rel.x + co * rel.y, rel.z);
            let ld = Vec3::new(co * d.x + s * d.y, -s * d.x + co * d.y, d.z);
            let bmin = Vec3::new(-half.x, -half.y, z0);
            let bmax = Vec3::new(half.x, half.y, z1);
            let inv = ld.recip();
            let t1 = (bmin - lo) * inv;
            let t2 = (bmax - lo) * inv;
            let tn = t1.min(t2);
            let tf = t1.max(t2);
            let t_near = tn.max_element();
            let t_far = tf.min_element();
            if t_near > t_far || t_far < 1e-3 || t_near > t_max || t_near < 1e-3 {
                return None;
            }
            let ln = if t_near == tn.x {
                Vec3::new(-ld.x.signum(), 0.0, 0.0)
            } else if t_near == tn.y {
                Vec3::new(0.0, -ld.y.signum(), 0.0)
            } else {
                Vec3::new(0.0, 0.0, -ld.z.signum())
            };
            let n = Vec3::new(co * ln.x - s * ln.y, s * ln.x + co * ln.y, ln.z);
            Some((t_near, n))
        }
        Solid::Cyl { c, r, z0, z1 } => {
            let (ox, oy) = (o.x - c.x, o.y - c.y);
            let a = d.x * d.x + d.y * d.y;
            let mut best: Option<(f32, Vec3)> = None;
            if a > 1e-9 {
                let b = ox * d.x + oy * d.y;
                let cc = ox * ox + oy * oy - r * r;
                let disc = b * b - a * cc;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let z = o.z + t * d.z;
                    if t > 1e-3 && t < t_max && z >= z0 && z <= z1 {
                        best = Some((t, Vec3::new(ox + t * d.x, oy + t * d.y, 0.0) / r));
                    }
                }
            }
            if d.z.abs() > 1e-9 {
                let tz = (z1 - o.z) / d.z;
                let (hx, hy) = (ox + tz * d.x, oy + tz * d.y);
                if tz > 1e-3
                    && tz < t_max
                    && hx * hx + hy * hy <= r * r
                    && best.is_none_or(|b| tz < b.0)
                {
                    best = Some((tz, Vec3::Z));
                }
            }
            best
        }
    }
}

fn agent_prims(a: &AgentState, out: &mut Vec<Prim>) {
    let col = Vec3::new(a.color[0] as f32, a.color[1] as f32, a.color[2] as f32) / 255.0;
    let c = a.pos();
    if a.kind == AgentKind::Pedestrian {
        let r = a.width * 0.5;
        out.push(Prim {
            solid: Solid::Cyl {
                c,
                r: r * 0.8,
                z0: 0.0,
                z1: a.height * 0.82,
            },
            color: col,
            material: 0,
            agent: Some(a.id),
        });
        out.push(Prim {
            solid: Solid::Cyl {
                c,
                r: r * 0.45,
                z0: a.height * 0.82,
                z1: a.height,
            },
            color: Vec3::new(0.85, 0.65, 0.5),
            material: 0,
            agent: Some(a.id),
        });
        return;
    }
    let half = a.half();
    let body = if a.kind == AgentKind::Car { 0.55 } else { 0.8 };
    out.push(Prim {
        solid: Solid::Box {
            c,
            yaw: a.yaw,
            half,
            z0: 0.25,
            z1: a.height * body,
        },
        color: col,
        material: 3,
        agent: Some(a.id),
    });
    let cab_len = if a.kind == AgentKind::Truck {
        0.25
    } else {
        0.55
    };
    let shift = if a.kind == AgentKind::Car {
        -0.1
    } else {
        0.5 - cab_len * 0.5
    };
    out.push(Prim {
        solid: Solid::Box {
            c: c + a.dir() * (half.x * 2.0 * shift),
            yaw: a.yaw,
            half: Vec2::new(half.x * cab_len, half.y * 0.9),
            z0: a.height * body,
            z1: a.height,
        },
        color: if a.kind == AgentKind::Truck {
            col
        } else {
            Vec3::new(0.12, 0.14, 0.18)
        },
        material: 4,
        agent: Some(a.id),
    });
    if a.kind == AgentKind::Truck {
        // Cargo box behind the cab.
        out.push(Prim {
            solid: Solid::Box {
                c: c - a.dir() * (half.x * 0.28),
                yaw: a.yaw,
                half: Vec2::new(half.x * 0.7, half.y),
                z0: a.height * body,
                z1: a.height,
            },
            color: Vec3::splat(0.8),
            material: 0,
            agent: Some(a.id),
        });
    }
}

fn solid_corners(s: &Solid) -> [Vec3; 8] {
    let (c, half, yaw, z0, z1) = match *s {
        Solid::Box {
            c,
            yaw,
            half,
            z0,
            z1,
        } => (c, half, yaw, z0, z1),
        Solid::Cyl { c, r, z0, z1 } => (c, Vec2::splat(r), 0.0, z0, z1),
    };
    let (d, n) = (Vec2::from_angle(yaw), Vec2::from_angle(yaw).perp());
    let mut out = [Vec3::ZERO; 8];
    let mut i = 0;
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            for z in [z0, z1] {
                let p = c + d * half.x * sx + n * half.y * sy;
                out[i] = Vec3::new(p.x, p.y, z);
                i += 1;
            }
        }
    }
    out
}

/// World pose of a camera: rotation (camera -> world) and centre.
fn camera_world(rig: &Rig, cam: usize, ego: &super::agents::EgoState) -> (Mat3, Vec3) {
    let e = &rig.cameras[cam].extrinsics;
    let yaw = Mat3::from_rotation_z(ego.heading);
    let r = yaw * e.rot();
    let t = yaw * e.t() + Vec3::new(ego.x, ego.y, 0.0);
    (r, t)
}

struct Light {
    sun: Vec3,
    sun_col: Vec3,
    ambient: Vec3,
    sky_top: Vec3,
    sky_hor: Vec3,
    fog: f32,
    fog_col: Vec3,
    headlights: bool,
}

fn light(env: &Environment) -> Light {
    let (ce, se) = (env.sun_elevation.cos(), env.sun_elevation.sin());
    let sun = Vec3::new(ce * env.sun_azimuth.cos(), ce * env.sun_azimuth.sin(), se);
    match env.weather {
        Weather::Clear => Light {
            sun,
            sun_col: Vec3::new(1.0, 0.97, 0.9) * 0.85,
            ambient: Vec3::new(0.45, 0.5, 0.6),
            sky_top: Vec3::new(0.3, 0.5, 0.85),
            sky_hor: Vec3::new(0.7, 0.8, 0.92),
            fog: 0.002,
            fog_col: Vec3::new(0.7, 0.78, 0.88),
            headlights: false,
        },
        Weather::Overcast => Light {
            sun,
            sun_col: Vec3::splat(0.25),
            ambient: Vec3::splat(0.75),
            sky_top: Vec3::splat(0.62),
            sky_hor: Vec3::splat(0.75),
            fog: 0.006,
            fog_col: Vec3::splat(0.72),
            headlights: false,
        },
        Weather::Fog => Light {
            sun,
            sun_col: Vec3::splat(0.15),
            ambient: Vec3::splat(0.8),
            sky_top: Vec3::splat(0.78),
            sky_hor: Vec3::splat(0.8),
            fog: 0.035,
            fog_col: Vec3::splat(0.8),
            headlights: false,
        },
        Weather::Dusk => Light {
            sun,
            sun_col: Vec3::new(1.0, 0.55, 0.3) * 0.8,
            ambient: Vec3::new(0.35, 0.3, 0.38),
            sky_top: Vec3::new(0.25, 0.25, 0.45),
            sky_hor: Vec3::new(0.95, 0.55, 0.35),
            fog: 0.004,
            fog_col: Vec3::new(0.7, 0.5, 0.45),
            headlights: true,
        },
        Weather::NightFog => Light {
            sun: Vec3::Z,
            sun_col: Vec3::ZERO,
            ambient: Vec3::new(0.08, 0.085, 0.11),
            sky_top: Vec3::new(0.05, 0.05, 0.06),
            sky_hor: Vec3::new(0.08, 0.08, 0.09),
            fog: 0.03,
            fog_col: Vec3::new(0.07, 0.07, 0.08),
            headlights: true,
        },
        Weather::Night => Light {
            sun: Vec3::Z,
            sun_col: Vec3::ZERO,
            ambient: Vec3::new(0.07, 0.08, 0.12),
            sky_top: Vec3::new(0.01, 0.01, 0.03),
            sky_hor: Vec3::new(0.05, 0.05, 0.08),
            fog: 0.004,
            fog_col: Vec3::new(0.03, 0.03, 0.05),
            headlights: true,
        },
    }
}

/// Renders every camera of `rig` for the scene `now`; `prev` (one frame earlier) gives flow.
pub fn render(
    town: &Town,
    rig: &Rig,
    now: &Snapshot,
    prev: Option<&Snapshot>,
    env: &Environment,
    threads: usize,
) -> Vec<CameraFrame> {
    let mut prims: Vec<Prim> = town
        .props
        .iter()
        .map(|p| Prim {
            solid: p.solid,
            color: Vec3::from(p.color),
            material: p.material,
            agent: None,
        })
        .collect();
    for a in &now.agents {
        agent_prims(a, &mut prims);
    }
    let lt = light(env);
    let (w, h) = rig.image_size();
    let (w, h) = (w as usize, h as usize);
    let mut frames: Vec<CameraFrame> = (0..rig.len())
        .map(|_| CameraFrame {
            width: w,
            height: h,
            rgb: vec![0; w * h * 3],
            depth: vec![0.0; w * h],
            flow: vec![[0.0; 2]; w * h],
            flow_valid: vec![false; w * h],
        })
        .collect();
    // Work items: (camera, row band); bands are written by exactly one thread.
    let band = 8usize;
    let bands_per_cam = h.div_ceil(band);
    let jobs: Vec<(usize, usize)> = (0..rig.len())
        .flat_map(|c| (0..bands_per_cam).map(move |b| (c, b)))
        .collect();
    // Per camera: the primitives near enough to matter, with their pixel bounding boxes.
    let cams: Vec<CamSetup> = (0..rig.len())
        .map(|c| CamSetup::new(rig, c, now, prev, &prims))
        .collect();
    let threads = threads.max(1).min(jobs.len());
    let mut outputs: Vec<Vec<Band>> = Vec::new();
    std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let jobs = &jobs;
                let cams = &cams;
                let prims = &prims;
                let lt = &lt;
                sc.spawn(move || {
                    let mut out = Vec::new();
                    for (ji, &(c, b)) in jobs.iter().enumerate() {
                        if ji % threads != t {
                            continue;
                        }
                        let (y0, y1) = (b * band, ((b + 1) * band).min(h));
                        let n = (y1 - y0) * w;
                        let mut rgb = vec![0u8; n * 3];
                        let mut dep = vec![0f32; n];
                        let mut flo = vec![[0f32; 2]; n];
                        let mut val = vec![false; n];
                        for y in y0..y1 {
                            for x in 0..w {
                                let i = (y - y0) * w + x;
                                let px = shade_pixel(
                                    town, rig, &cams[c], prims, now, prev, env, lt, x, y,
                                );
                                rgb[i * 3..i * 3 + 3].copy_from_slice(&px.0);
                                dep[i] = px.1;
                                flo[i] = px.2;
                                val[i] = px.3;
                            }
                        }
                        out.push((c, y0, rgb, dep, flo, val));
                    }
                    out
                })
            })
            .collect();
        for hd in handles {
            outputs.push(hd.join().expect("render thread"));
        }
    });
    for out in outputs {
        for (c, y0, rgb, dep, flo, val) in out {
            let f = &mut frames[c];
            let o = y0 * w;
            f.rgb[o * 3..o * 3 + rgb.len()].copy_from_slice(&rgb);
            f.depth[o..o + dep.len()].copy_from_slice(&dep);
            f.flow[o..o + flo.len()].copy_from_slice(&flo);
            f.flow_valid[o..o + val.len()].copy_from_slice(&val);
        }
    }
    frames
}

/// One rendered row band: (camera, first row, rgb, depth, flow, flow valid).
type Band = (usize, usize, Vec<u8>, Vec<f32>, Vec<[f32; 2]>, Vec<bool>);

struct CamSetup {
    cam: usize,
    rot: Mat3,
    origin: Vec3,
    prev_rot: Mat3,
    prev_origin: Vec3,
    /// (prim index, x0, y0, x1, y1) pixel boxes, inclusive-exclusive.
    boxes: Vec<(usize, i32, i32, i32, i32)>,
}

const FAR: f32 = 160.0;

impl CamSetup {
    fn new(
        rig: &Rig,
        cam: usize,
        now: &Snapshot,
        prev: Option<&Snapshot>,
        prims: &[Prim],
    ) -> CamSetup {
        let (rot, origin) = camera_world(rig, cam, &now.ego);
        let (prev_rot, prev_origin) = camera_world(rig, cam, &prev.unwrap_or(now).ego);
        let k = rig.cameras[cam].intrinsics;
        let inv = rot.transpose();
        let mut boxes = Vec::new();
        for (i, p) in prims.iter().enumerate() {
            let corners = solid_corners(&p.solid);
            let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
            let mut behind = 0;
            let mut near_dist = f32::MAX;
            for q in corners {
                let c = inv * (q - origin);
                near_dist = near_dist.min(c.length());
                if c.z < 0.1 {
                    behind += 1;
                    continue;
                }
                let u = k.fx * c.x / c.z + k.cx;
                let v = k.fy * c.y / c.z + k.cy;
                x0 = x0.min(u);
                x1 = x1.max(u);
                y0 = y0.min(v);
                y1 = y1.max(v);
            }
            if behind == 8 || near_dist > FAR {
                continue;
            }
            let (bx0, by0, bx1, by1) = if behind > 0 {
                (0, 0, k.width as i32, k.height as i32)
            } else {
                (
                    x0.floor() as i32 - 1,
                    y0.floor() as i32 - 1,
                    x1.ceil() as i32 + 1,
                    y1.ceil() as i32 + 1,
                )
            };
            if bx1 < 0 || by1 < 0 || bx0 > k.width as i32 || by0 > k.height as i32 {
                continue;
            }
            boxes.push((i, bx0, by0, bx1, by1));
        }
        CamSetup {
            cam,
            rot,
            origin,
            prev_rot,
            prev_origin,
            boxes,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn shade_pixel(
    town: &Town,
    rig: &Rig,
    cs: &CamSetup,
    prims: &[Prim],
    now: &Snapshot,
    prev: Option<&Snapshot>,
    env: &Environment,
    lt: &Light,
    x: usize,
    y: usize,
) -> ([u8; 3], f32, [f32; 2], bool) {
    let k = rig.cameras[cs.cam].intrinsics;
    let (u, v) = (x as f32 + 0.5, y as f32 + 0.5);
    let dcam = Vec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
    // Not normalised: t is then the depth along the optical axis.
    let d = cs.rot * dcam;
    let o = cs.origin;
    let mut t_hit = if d.z < -1e-6 {
        -o.z / d.z
    } else {
        f32::INFINITY
    };
    let mut hit: Option<(usize, Vec3)> = None;
    let (xi, yi) = (x as i32, y as i32);
    for &(pi, x0, y0, x1, y1) in &cs.boxes {
        if xi < x0 || xi >= x1 || yi < y0 || yi >= y1 {
            continue;
        }
        if let Some((t, n)) = intersect(&prims[pi], o, d, t_hit) {
            t_hit = t;
            hit = Some((pi, n));
        }
    }
    let dist = t_hit * d.length();
    let mut flow = [0.0f32; 2];
    let mut valid = false;
    let color: Vec3;
    let depth;
    if !t_hit.is_finite() || dist > 2000.0 {
        let dn = d.normalize();
        let up = dn.z.max(0.0).powf(0.6);
        let mut c = lt.sky_hor.lerp(lt.sky_top, up);
        let night = matches!(env.weather, Weather::Night | Weather::NightFog);
        if !night {
            let sd = dn.dot(lt.sun).max(0.0);
            c += lt.sun_col * sd.powi(200) * 2.0;
        }
        color = c.lerp(
            lt.fog_col,
            if matches!(env.weather, Weather::Fog | Weather::NightFog) {
                0.7
            } else {
                0.0
            },
        );
        depth = 0.0;
        // Points at infinity move with the camera rotation only.
        let dp = cs.prev_rot.transpose() * d;
        if dp.z > 1e-3 {
            flow = [
                u - (k.fx * dp.x / dp.z + k.cx),
                v - (k.fy * dp.y / dp.z + k.cy),
            ];
            valid = true;
        }
    } else {
        let p = o + d * t_hit;
        depth = t_hit;
        let (albedo, n, agent) = match hit {
            None => (ground_albedo(town, Vec2::new(p.x, p.y)), Vec3::Z, None),
            Some((pi, n)) => {
                let pr = &prims[pi];
                let mut a = pr.color;
                match pr.material {
                    1 if n.z.abs() < 0.5 => {
                        // Facade: rows of windows.
                        let along = Vec2::new(p.x, p.y).dot(Vec2::new(-n.y, n.x));
                        if p.z.rem_euclid(3.2) > 1.2 && along.rem_euclid(3.0) > 1.2 && p.z > 1.0 {
                            a = Vec3::new(0.2, 0.25, 0.32);
                        }
                    }
                    2 => a *= 0.8 + 0.4 * vnoise(Vec2::new(p.x + p.z, p.y - p.z), 0.6, 7),
                    _ => {}
                }
                (a, n, pr.agent)
            }
        };
        let diffuse = n.dot(lt.sun).max(0.0);
        let mut light = lt.ambient * (0.75 + 0.25 * n.z) + lt.sun_col * diffuse;
        if lt.headlights {
            // Ego headlights: a cone ahead of the car, fading with distance.
            let e = &now.ego;
            let rel = Vec2::new(p.x - e.x, p.y - e.y);
            let fwd = Vec2::from_angle(e.heading);
            let ahead = rel.dot(fwd);
            if ahead > 2.0 {
                let lat = rel.perp_dot(fwd).abs();
                let cone = (1.0 - (lat / (0.35 * ahead + 1.5))).clamp(0.0, 1.0);
                let fall = 1.0 / (1.0 + (ahead / 18.0).powi(2));
                light += Vec3::new(1.0, 0.95, 0.85) * 1.6 * cone * fall;
            }
        }
        let mut c = albedo * light;
        if matches!(env.weather, Weather::Night | Weather::NightFog)
            && let Some((pi, _)) = hit
            && prims[pi].material == 3
            && p.z > 0.5
            && p.z < 0.9
            && let Solid::Box { yaw, .. } = prims[pi].solid
            && n.truncate().dot(Vec2::from_angle(yaw)).abs() > 0.9
        {
            // Head/tail lamps of other vehicles.
            c += Vec3::new(0.6, 0.1, 0.05);
        }
        let f = 1.0 - (-lt.fog * dist).exp();
        color = c.lerp(lt.fog_col, f);
        // Flow: where this surface point was one frame earlier, seen from the camera then.
        let prev_point = match (agent, prev) {
            (None, _) => Some(p),
            (Some(id), Some(pv)) => match (now.find(id), pv.find(id)) {
                (Some(a1), Some(a0)) => {
                    let rel = Vec2::new(p.x - a1.x, p.y - a1.y);
                    let local = Vec2::from_angle(-a1.yaw).rotate(rel);
                    let back = Vec2::from_angle(a0.yaw).rotate(local) + Vec2::new(a0.x, a0.y);
                    Some(Vec3::new(back.x, back.y, p.z))
                }
                _ => None,
            },
            (Some(_), None) => Some(p),
        };
        if let Some(q) = prev_point {
            let c0 = cs.prev_rot.transpose() * (q - cs.prev_origin);
            if c0.z > 1e-2 {
                flow = [
                    u - (k.fx * c0.x / c0.z + k.cx),
                    v - (k.fy * c0.y / c0.z + k.cy),
                ];
                valid = true;
            }
        }
    }
    // Sensor: noise deterministic per (frame seed, camera, pixel), then gamma.
    let mut rgb = [0u8; 3];
    for ch in 0..3 {
        let nz = if env.noise > 0.0 {
            let hsh = hash(
                env.noise_seed
                    ^ ((cs.cam as u64) << 48)
                    ^ ((y as u64) << 24)
                    ^ (x as u64)
                    ^ ((ch as u64) << 60),
            );
            let a = (hsh & 0xFFFF) as f32 / 65536.0;
            let b = ((hsh >> 16) & 0xFFFF) as f32 / 65536.0;
            (a + b - 1.0) * env.noise * 2.45
        } else {
            0.0
        };
        let lin = (color[ch] + nz).clamp(0.0, 1.0);
        rgb[ch] = (lin.powf(1.0 / 2.2) * 255.0 + 0.5) as u8;
    }
    (rgb, depth, flow, valid)
}
