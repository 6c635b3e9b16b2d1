//! Procedural towns: a jittered street grid with curved roads, T and four-way junctions, one
//! to three lanes per direction, shoulders for parking, sidewalks and scenery; a lane graph
//! (road lanes + junction connectors, centrelines sampled every metre) with a Dijkstra route
//! planner; and a world raster (surface class + paint, 1/8 m texels) that the renderer and the
//! BEV labels both read, so pictures and labels cannot disagree.

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::util::Rng;

pub const LANE_W: f32 = 3.5;
pub const SHOULDER_W: f32 = 2.4;
pub const SIDEWALK_W: f32 = 3.0;
/// Texels per metre of the world raster.
pub const TEXELS_PER_M: f32 = 8.0;

/// Surface classes in the raster.
pub const GRASS: u8 = 0;
pub const SIDEWALK: u8 = 1;
pub const ROAD: u8 = 2;
pub const SHOULDER: u8 = 3;
pub const JUNCTION: u8 = 4;
pub const BUILDING: u8 = 5;

/// Paint bits in the raster.
pub const PAINT_WHITE: u8 = 1;
pub const PAINT_YELLOW: u8 = 2;
/// Not paint: the lane-divider label band (continuous, ~0.6 m wide, like a map polyline).
pub const DIVIDER_LABEL: u8 = 0x80;

/// Layout families. Train/val/test use the first three; `Unseen` (rotated grids with strong
/// curves and wide arterials, parameters no other family reaches) is held out for closed-loop
/// evaluation in towns the model never saw.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TownFamily {
    Grid,
    Suburb,
    Downtown,
    Unseen,
}

impl TownFamily {
    pub const SEEN: [TownFamily; 3] = [TownFamily::Grid, TownFamily::Suburb, TownFamily::Downtown];
    pub fn parse(s: &str) -> Option<TownFamily> {
        match s {
            "grid" => Some(TownFamily::Grid),
            "suburb" => Some(TownFamily::Suburb),
            "downtown" => Some(TownFamily::Downtown),
            "unseen" => Some(TownFamily::Unseen),
            _ => None,
        }
    }
}

/// Generator parameters; `TownParams::sample` draws them for a family.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TownParams {
    pub family: TownFamily,
    pub seed: u64,
    /// Junctions along x and y.
    pub nx: usize,
    pub ny: usize,
    /// Junction spacing (m).
    pub block: f32,
    /// Junction position jitter (m).
    pub jitter: f32,
    /// Share of roads that bend, and the largest bend (control-point offset / length).
    pub curved_share: f32,
    pub max_bend: f32,
    /// Share of grid edges dropped (makes T junctions and corners).
    pub remove_share: f32,
    /// Lanes per direction on major and minor streets (1..=3).
    pub lanes_major: u8,
    pub lanes_minor: u8,
    pub major_share: f32,
    /// Share of streets with a parking shoulder on both sides.
    pub shoulder_share: f32,
    /// Rotation of the whole grid (radians).
    pub rotation: f32,
    /// Scenery per hectare of off-road ground.
    pub buildings_per_ha: f32,
    pub trees_per_ha: f32,
}

impl TownParams {
    pub fn sample(family: TownFamily, seed: u64) -> TownParams {
        let mut r = Rng::new(seed ^ 0x7017_u64.wrapping_mul(0x9E37));
        let mut p = TownParams {
            family,
            seed,
            nx: 3 + r.int(0, 1),
            ny: 3 + r.int(0, 1),
            block: r.range(75.0, 100.0),
            jitter: r.range(2.0, 7.0),
            curved_share: r.range(0.2, 0.5),
            max_bend: 0.18,
            remove_share: r.range(0.1, 0.3),
            lanes_major: 2,
            lanes_minor: 1,
            major_share: 0.4,
            shoulder_share: 0.4,
            rotation: 0.0,
            buildings_per_ha: r.range(3.0, 6.0),
            trees_per_ha: r.range(6.0, 14.0),
        };
        match family {
            TownFamily::Grid => {
                p.lanes_major = 1 + r.int(1, 2) as u8;
                p.lanes_minor = 1;
            }
            TownFamily::Suburb => {
                p.block = r.range(90.0, 115.0);
                p.curved_share = r.range(0.5, 0.8);
                p.max_bend = 0.22;
                p.lanes_major = 1 + r.int(0, 1) as u8;
                p.lanes_minor = 1;
                p.buildings_per_ha = r.range(1.5, 3.0);
                p.trees_per_ha = r.range(15.0, 25.0);
                p.shoulder_share = 0.6;
            }
            TownFamily::Downtown => {
                p.block = r.range(65.0, 80.0);
                p.nx = 4;
                p.ny = 3 + r.int(0, 1);
                p.curved_share = r.range(0.0, 0.2);
                p.lanes_major = 2 + r.int(0, 1) as u8;
                p.lanes_minor = 1 + r.int(0, 1) as u8;
                p.major_share = 0.6;
                p.buildings_per_ha = r.range(8.0, 12.0);
                p.trees_per_ha = r.range(2.0, 5.0);
            }
            TownFamily::Unseen => {
                p.block = r.range(80.0, 100.0);
                p.curved_share = r.range(0.6, 0.9);
                p.max_bend = 0.28;
                p.rotation = r.range(0.35, 0.7);
                p.lanes_major = 3;
                p.lanes_minor = 1;
                p.remove_share = r.range(0.3, 0.4);
            }
        }
        p
    }
}

#[derive(Clone, Debug)]
pub struct Node {
    pub pos: Vec2,
    /// Radius of the junction plaza (m).
    pub radius: f32,
    pub roads: Vec<usize>,
}

#[derive(Clone, Debug)]
pub struct Road {
    pub a: usize,
    pub b: usize,
    /// Centreline a -> b, trimmed at both plazas, one point per metre.
    pub center: Vec<Vec2>,
    pub lanes: u8,
    pub shoulder: bool,
    /// Lane ids a -> b and b -> a, innermost (next to the centre line) first.
    pub fwd: Vec<usize>,
    pub bwd: Vec<usize>,
}

impl Road {
    /// Half width of the drivable strip (lanes + shoulder).
    pub fn half_width(&self) -> f32 {
        self.lanes as f32 * LANE_W + if self.shoulder { SHOULDER_W } else { 0.0 }
    }
    /// Left normal of the centreline a -> b at point k.
    pub fn normal(&self, k: usize) -> Vec2 {
        let n = self.center.len();
        let t = (self.center[(k + 1).min(n - 1)] - self.center[k.saturating_sub(1)])
            .normalize_or_zero();
        t.perp()
    }
    pub fn length(&self) -> f32 {
        (self.center.len() - 1) as f32
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LaneKind {
    /// On road `road`, direction `fwd` (a -> b), `index` 0 = innermost.
    Road { road: usize, fwd: bool, index: u8 },
    /// Inside junction `node`.
    Connector { node: usize },
}

#[derive(Clone, Debug)]
pub struct Lane {
    pub kind: LaneKind,
    pub pts: Vec<Vec2>,
    /// Cumulative arc length at each point.
    pub s: Vec<f32>,
    pub succ: Vec<usize>,
    pub pred: Vec<usize>,
    /// Same-direction neighbours (towards the centre line / the kerb).
    pub left: Option<usize>,
    pub right: Option<usize>,
    /// Connectors whose swept area overlaps this one (connectors only).
    pub conflicts: Vec<usize>,
    /// Whether a vehicle can keep driving forever from here without lane changes.
    pub live: bool,
    /// Unsigned curvature (1/m) at each point, for speed limits in turns.
    pub kappa: Vec<f32>,
}

impl Lane {
    pub fn length(&self) -> f32 {
        *self.s.last().unwrap()
    }
    /// Position and unit tangent at arc length `s` (clamped).
    pub fn at(&self, s: f32) -> (Vec2, Vec2) {
        polyline_at(&self.pts, &self.s, s)
    }
    pub fn is_connector(&self) -> bool {
        matches!(self.kind, LaneKind::Connector { .. })
    }
}

/// Position and unit tangent at arc length `s` along a polyline with cumulative lengths `cum`.
pub fn polyline_at(pts: &[Vec2], cum: &[f32], s: f32) -> (Vec2, Vec2) {
    let n = pts.len();
    if n == 1 {
        return (pts[0], Vec2::X);
    }
    let s = s.clamp(0.0, cum[n - 1]);
    let i = match cum.binary_search_by(|v| v.total_cmp(&s)) {
        Ok(i) => i.min(n - 2),
        Err(i) => i.saturating_sub(1).min(n - 2),
    };
    let seg = cum[i + 1] - cum[i];
    let t = if seg > 0.0 { (s - cum[i]) / seg } else { 0.0 };
    let d = (pts[i + 1] - pts[i]).normalize_or(Vec2::X);
    (pts[i].lerp(pts[i + 1], t), d)
}

/// Signed curvature (1/m, left positive) at each point of a polyline, from the turning of
/// its neighbouring segments.
pub fn curvature(pts: &[Vec2]) -> Vec<f32> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            if n < 3 {
                return 0.0;
            }
            let (a, b, c) = (
                pts[i.saturating_sub(1).min(n - 3)],
                pts[i.clamp(1, n - 2)],
                pts[(i + 1).clamp(2, n - 1)],
            );
            let (u, v) = (b - a, c - b);
            let ang = u.perp_dot(v).atan2(u.dot(v));
            ang / (0.5 * (u.length() + v.length())).max(1e-3)
        })
        .collect()
}

pub fn cumulative(pts: &[Vec2]) -> Vec<f32> {
    let mut s = Vec::with_capacity(pts.len());
    let mut acc = 0.0;
    for (i, p) in pts.iter().enumerate() {
        if i > 0 {
            acc += p.distance(pts[i - 1]);
        }
        s.push(acc);
    }
    s
}

/// Resamples a polyline at `step` metre spacing (endpoints kept).
pub fn resample(pts: &[Vec2], step: f32) -> Vec<Vec2> {
    let cum = cumulative(pts);
    let len = *cum.last().unwrap();
    let n = ((len / step).round() as usize).max(1);
    (0..=n)
        .map(|i| polyline_at(pts, &cum, len * i as f32 / n as f32).0)
        .collect()
}

/// Scenery and agents are drawn from these two solids.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Solid {
    /// Box with footprint centre, yaw, half extents (along, across), and z range.
    Box {
        c: Vec2,
        yaw: f32,
        half: Vec2,
        z0: f32,
        z1: f32,
    },
    /// Vertical cylinder.
    Cyl { c: Vec2, r: f32, z0: f32, z1: f32 },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prop {
    pub solid: Solid,
    pub color: [f32; 3],
    /// 0 plain, 1 building (windows), 2 foliage.
    pub material: u8,
}

/// The world raster: surface class and paint per texel, row-major from (x0, y0).
#[derive(Clone, Debug)]
pub struct Raster {
    pub x0: f32,
    pub y0: f32,
    pub w: usize,
    pub h: usize,
    pub surface: Vec<u8>,
    pub paint: Vec<u8>,
}

impl Raster {
    #[inline]
    pub fn index(&self, p: Vec2) -> Option<usize> {
        let tx = ((p.x - self.x0) * TEXELS_PER_M).floor();
        let ty = ((p.y - self.y0) * TEXELS_PER_M).floor();
        (tx >= 0.0 && ty >= 0.0 && (tx as usize) < self.w && (ty as usize) < self.h)
            .then(|| ty as usize * self.w + tx as usize)
    }
    #[inline]
    pub fn surface_at(&self, p: Vec2) -> u8 {
        self.index(p).map_or(GRASS, |i| self.surface[i])
    }
    #[inline]
    pub fn paint_at(&self, p: Vec2) -> u8 {
        self.index(p).map_or(0, |i| self.paint[i])
    }
    #[inline]
    pub fn drivable(&self, p: Vec2) -> bool {
        matches!(self.surface_at(p), ROAD | SHOULDER | JUNCTION)
    }
    fn texel_center(&self, tx: usize, ty: usize) -> Vec2 {
        Vec2::new(
            self.x0 + (tx as f32 + 0.5) / TEXELS_PER_M,
            self.y0 + (ty as f32 + 0.5) / TEXELS_PER_M,
        )
    }
    /// Calls `f(index, centre)` for texels whose centres lie in the convex polygon `poly`.
    fn fill_convex(&mut self, poly: &[Vec2], mut f: impl FnMut(&mut Raster, usize, Vec2)) {
        let (mut lo, mut hi) = (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN));
        for p in poly {
            lo = lo.min(*p);
            hi = hi.max(*p);
        }
        let tx0 = (((lo.x - self.x0) * TEXELS_PER_M).floor().max(0.0)) as usize;
        let ty0 = (((lo.y - self.y0) * TEXELS_PER_M).floor().max(0.0)) as usize;
        let tx1 = ((((hi.x - self.x0) * TEXELS_PER_M).ceil()).max(0.0) as usize).min(self.w);
        let ty1 = ((((hi.y - self.y0) * TEXELS_PER_M).ceil()).max(0.0) as usize).min(self.h);
        // Orientation-agnostic inside test: all edge cross products share a sign.
        let n = poly.len();
        for ty in ty0..ty1 {
            for tx in tx0..tx1 {
                let c = self.texel_center(tx, ty);
                let (mut pos, mut neg) = (false, false);
                for i in 0..n {
                    let e = poly[(i + 1) % n] - poly[i];
                    let cr = e.perp_dot(c - poly[i]);
                    pos |= cr > 0.0;
                    neg |= cr < 0.0;
                }
                if !(pos && neg) {
                    f(self, ty * self.w + tx, c);
                }
            }
        }
    }
}

/// A route: lanes in order, consecutive ones linked by a successor or a lane change.
#[derive(Clone, Debug, PartialEq)]
pub struct Route {
    pub lanes: Vec<usize>,
}

#[derive(Clone, Debug)]
pub struct Town {
    pub params: TownParams,
    pub nodes: Vec<Node>,
    pub roads: Vec<Road>,
    pub lanes: Vec<Lane>,
    pub raster: Raster,
    pub props: Vec<Prop>,
}

fn hermite(p0: Vec2, t0: Vec2, p1: Vec2, t1: Vec2, n: usize) -> Vec<Vec2> {
    (0..=n)
        .map(|i| {
            let u = i as f32 / n as f32;
            let (u2, u3) = (u * u, u * u * u);
            p0 * (2.0 * u3 - 3.0 * u2 + 1.0)
                + t0 * (u3 - 2.0 * u2 + u)
                + p1 * (-2.0 * u3 + 3.0 * u2)
                + t1 * (u3 - u2)
        })
        .collect()
}

fn wrap_angle(a: f32) -> f32 {
    let mut a = a % std::f32::consts::TAU;
    if a > std::f32::consts::PI {
        a -= std::f32::consts::TAU;
    } else if a < -std::f32::consts::PI {
        a += std::f32::consts::TAU;
    }
    a
}

/// Separating-axis overlap of two rotated rectangles (centre, unit heading, half extents).
pub fn boxes_overlap(c1: Vec2, d1: Vec2, h1: Vec2, c2: Vec2, d2: Vec2, h2: Vec2) -> bool {
    let axes = [d1, d1.perp(), d2, d2.perp()];
    let t = c2 - c1;
    for a in axes {
        let r1 = h1.x * d1.dot(a).abs() + h1.y * d1.perp().dot(a).abs();
        let r2 = h2.x * d2.dot(a).abs() + h2.y * d2.perp().dot(a).abs();
        if t.dot(a).abs() > r1 + r2 {
            return false;
        }
    }
    true
}

/// A street of the junction grid before it becomes a road: (a, b, lanes per direction,
/// shoulder).
type Edge = (usize, usize, u8, bool);

impl Town {
    /// Builds a town from its parameters: junction grid, streets, roads, lanes, connectors,
    /// raster, scenery. One seeded RNG is drawn from in this order, so a seed gives one town.
    pub fn generate(params: &TownParams) -> Town {
        let mut rng = Rng::new(params.seed.wrapping_mul(0xA24B_AED4_963E_E407) ^ 0x51);
        let (nx, ny) = (params.nx.max(2), params.ny.max(2));
        let mut nodes = Self::place_junctions(params, &mut rng, nx, ny);
        let edges = Self::grid_streets(params, &mut rng, nx, ny);
        let edges = Self::drop_streets(params, &mut rng, edges, nodes.len());
        Self::size_plazas(&mut nodes, &edges);
        let mut roads = Self::lay_roads(params, &mut rng, &mut nodes, &edges);
        let mut lanes = Self::road_lanes(&mut roads);
        for (ni, node) in nodes.iter().enumerate() {
            let first_conn = lanes.len();
            Self::connect_junction(ni, node, &roads, &mut lanes);
            Self::mark_conflicts(&mut lanes, first_conn);
        }
        Self::mark_live(&mut lanes);
        Self::lane_curvatures(&mut lanes);
        let raster = Self::rasterize(&nodes, &roads, &lanes);
        let mut town = Town {
            params: params.clone(),
            nodes,
            roads,
            lanes,
            raster,
            props: vec![],
        };
        town.place_scenery(&mut rng);
        town
    }

    /// Junctions on a jittered, rotated `nx` x `ny` grid (row-major), plazas not sized yet.
    fn place_junctions(params: &TownParams, rng: &mut Rng, nx: usize, ny: usize) -> Vec<Node> {
        let rot = glam::Mat2::from_angle(params.rotation);
        let mut nodes: Vec<Node> = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let p = Vec2::new(i as f32 * params.block, j as f32 * params.block)
                    + Vec2::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)) * params.jitter;
                nodes.push(Node {
                    pos: rot * p,
                    radius: 0.0,
                    roads: vec![],
                });
            }
        }
        nodes
    }

    /// Every grid edge as a street; each grid row and column is one street with one lane
    /// count and one shoulder choice.
    fn grid_streets(params: &TownParams, rng: &mut Rng, nx: usize, ny: usize) -> Vec<Edge> {
        let row_major: Vec<bool> = (0..ny).map(|_| rng.f32() < params.major_share).collect();
        let col_major: Vec<bool> = (0..nx).map(|_| rng.f32() < params.major_share).collect();
        let row_sh: Vec<bool> = (0..ny).map(|_| rng.f32() < params.shoulder_share).collect();
        let col_sh: Vec<bool> = (0..nx).map(|_| rng.f32() < params.shoulder_share).collect();
        let lanes_of = |major: bool| {
            if major {
                params.lanes_major
            } else {
                params.lanes_minor
            }
            .clamp(1, 3)
        };
        let mut edges: Vec<Edge> = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let id = j * nx + i;
                if i + 1 < nx {
                    edges.push((id, id + 1, lanes_of(row_major[j]), row_sh[j]));
                }
                if j + 1 < ny {
                    edges.push((id, id + nx, lanes_of(col_major[i]), col_sh[i]));
                }
            }
        }
        edges
    }

    /// Drops streets (T junctions and corners) while every junction keeps >= 2 roads and the
    /// graph of `n_nodes` junctions stays connected.
    fn drop_streets(
        params: &TownParams,
        rng: &mut Rng,
        edges: Vec<Edge>,
        n_nodes: usize,
    ) -> Vec<Edge> {
        let mut keep = vec![true; edges.len()];
        let mut order: Vec<usize> = (0..edges.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.int(0, i));
        }
        let degree = |keep: &[bool], n: usize| {
            edges
                .iter()
                .zip(keep)
                .filter(|(e, k)| **k && (e.0 == n || e.1 == n))
                .count()
        };
        let connected = |keep: &[bool]| {
            let mut seen = vec![false; n_nodes];
            let mut stack = vec![0];
            seen[0] = true;
            while let Some(n) = stack.pop() {
                for (e, k) in edges.iter().zip(keep) {
                    if *k && (e.0 == n || e.1 == n) {
                        let o = if e.0 == n { e.1 } else { e.0 };
                        if !seen[o] {
                            seen[o] = true;
                            stack.push(o);
                        }
                    }
                }
            }
            seen.iter().all(|s| *s)
        };
        for &e in &order {
            if rng.f32() >= params.remove_share {
                continue;
            }
            let (a, b, _, _) = edges[e];
            if degree(&keep, a) <= 2 || degree(&keep, b) <= 2 {
                continue;
            }
            keep[e] = false;
            if !connected(&keep) {
                keep[e] = true;
            }
        }
        edges
            .into_iter()
            .zip(keep)
            .filter(|(_, k)| *k)
            .map(|(e, _)| e)
            .collect()
    }

    /// Plaza radius: wide enough for the widest road meeting there plus a turning corner.
    fn size_plazas(nodes: &mut [Node], edges: &[Edge]) {
        for (ni, n) in nodes.iter_mut().enumerate() {
            let hw = edges
                .iter()
                .filter(|e| e.0 == ni || e.1 == ni)
                .map(|e| e.2 as f32 * LANE_W + if e.3 { SHOULDER_W } else { 0.0 })
                .fold(0.0f32, f32::max);
            n.radius = hw + 5.0;
        }
    }

    /// One road per street: a (maybe bent) quadratic centreline trimmed at both plazas and
    /// sampled every metre, registered with both junctions; lanes come later.
    fn lay_roads(
        params: &TownParams,
        rng: &mut Rng,
        nodes: &mut [Node],
        edges: &[Edge],
    ) -> Vec<Road> {
        let mut roads = Vec::new();
        for &(a, b, lanes, shoulder) in edges {
            let (pa, pb) = (nodes[a].pos, nodes[b].pos);
            let len = pa.distance(pb);
            let mid = (pa + pb) * 0.5;
            let normal = (pb - pa).normalize().perp();
            let bend = if rng.f32() < params.curved_share {
                rng.range(0.06, params.max_bend.max(0.061))
                    * if rng.f32() < 0.5 { -1.0 } else { 1.0 }
            } else {
                0.0
            };
            let ctrl = mid + normal * bend * len;
            let n = (len * 2.0) as usize;
            let curve: Vec<Vec2> = (0..=n)
                .map(|i| {
                    let u = i as f32 / n as f32;
                    pa * (1.0 - u) * (1.0 - u) + ctrl * 2.0 * u * (1.0 - u) + pb * u * u
                })
                .filter(|p| p.distance(pa) >= nodes[a].radius && p.distance(pb) >= nodes[b].radius)
                .collect();
            let center = resample(&curve, 1.0);
            let id = roads.len();
            nodes[a].roads.push(id);
            nodes[b].roads.push(id);
            roads.push(Road {
                a,
                b,
                center,
                lanes,
                shoulder,
                fwd: vec![],
                bwd: vec![],
            });
        }
        roads
    }

    /// The road lanes of every road, both directions, with left/right neighbours. They share
    /// the centreline's point indices, which makes lane changes a blend of two offsets at the
    /// same index.
    fn road_lanes(roads: &mut [Road]) -> Vec<Lane> {
        let mut lanes: Vec<Lane> = Vec::new();
        for (ri, r) in roads.iter_mut().enumerate() {
            for fwd in [true, false] {
                for i in 0..r.lanes {
                    let off = (i as f32 + 0.5) * LANE_W;
                    let n = r.center.len();
                    let pts: Vec<Vec2> = (0..n)
                        .map(|k| {
                            let kk = if fwd { k } else { n - 1 - k };
                            let t = (r.center[(kk + 1).min(n - 1)]
                                - r.center[kk.saturating_sub(1)])
                            .normalize();
                            let left = if fwd { t.perp() } else { -t.perp() };
                            r.center[kk] - left * off
                        })
                        .collect();
                    let id = lanes.len();
                    if fwd {
                        r.fwd.push(id)
                    } else {
                        r.bwd.push(id)
                    }
                    lanes.push(Lane {
                        kind: LaneKind::Road {
                            road: ri,
                            fwd,
                            index: i,
                        },
                        s: cumulative(&pts),
                        pts,
                        succ: vec![],
                        pred: vec![],
                        left: None,
                        right: None,
                        conflicts: vec![],
                        live: false,
                        kappa: vec![],
                    });
                }
            }
            for group in [r.fwd.clone(), r.bwd.clone()] {
                for w in group.windows(2) {
                    lanes[w[0]].right = Some(w[1]);
                    lanes[w[1]].left = Some(w[0]);
                }
            }
        }
        lanes
    }

    /// Connector lanes through junction `ni`: for each incoming road, the turns it may take
    /// and which of its lanes feed which lanes of each outgoing road.
    fn connect_junction(ni: usize, node: &Node, roads: &[Road], lanes: &mut Vec<Lane>) {
        let incoming: Vec<(usize, Vec<usize>)> = node
            .roads
            .iter()
            .map(|&r| {
                (
                    r,
                    if roads[r].b == ni {
                        roads[r].fwd.clone()
                    } else {
                        roads[r].bwd.clone()
                    },
                )
            })
            .collect();
        let outgoing: Vec<(usize, Vec<usize>)> = node
            .roads
            .iter()
            .map(|&r| {
                (
                    r,
                    if roads[r].a == ni {
                        roads[r].fwd.clone()
                    } else {
                        roads[r].bwd.clone()
                    },
                )
            })
            .collect();
        for (rin, lin) in &incoming {
            for (from, to) in Self::turn_pairs(lanes, *rin, lin, &outgoing) {
                Self::add_connector(lanes, ni, from, to);
            }
        }
    }

    /// (from lane, to lane) pairs from the incoming lanes `lin` of road `rin` to the other
    /// roads' outgoing lanes: straight on lane by lane, left turns from the inner lanes,
    /// right turns from the kerb-side ones.
    fn turn_pairs(
        lanes: &[Lane],
        rin: usize,
        lin: &[usize],
        outgoing: &[(usize, Vec<usize>)],
    ) -> Vec<(usize, usize)> {
        let l_end = &lanes[lin[0]];
        let n_in = l_end.pts.len();
        let h_in = (l_end.pts[n_in - 1] - l_end.pts[n_in - 2]).to_angle();
        // (turn angle, road, lanes)
        let mut outs: Vec<(f32, usize, &Vec<usize>)> = outgoing
            .iter()
            .filter(|(r, _)| *r != rin)
            .map(|(r, lo)| {
                let l = &lanes[lo[0]];
                (wrap_angle((l.pts[1] - l.pts[0]).to_angle() - h_in), *r, lo)
            })
            .collect();
        outs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let only_one = outs.len() == 1;
        let has_straight = outs.iter().any(|o| o.0.abs() < 0.6);
        let k_in = lin.len();
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        for (ang, _, lo) in &outs {
            let k_out = lo.len();
            let straight = only_one || ang.abs() < 0.6;
            if straight {
                for i in 0..k_in.min(k_out) {
                    pairs.push((lin[i], lo[i]));
                }
            } else if has_straight {
                if *ang > 0.0 {
                    pairs.push((lin[0], lo[0]));
                } else {
                    pairs.push((lin[k_in - 1], lo[k_out - 1]));
                }
            } else if *ang > 0.0 {
                for i in 0..k_in.div_ceil(2).min(k_out) {
                    pairs.push((lin[i], lo[i]));
                }
            } else {
                for j in 0..(k_in - k_in.div_ceil(2)).max(1).min(k_out) {
                    pairs.push((lin[k_in - 1 - j], lo[k_out - 1 - j]));
                }
            }
        }
        pairs
    }

    /// Appends the connector of junction `ni` from lane `from` to lane `to` (a Hermite curve
    /// between their ends) and links it to both.
    fn add_connector(lanes: &mut Vec<Lane>, ni: usize, from: usize, to: usize) {
        let a = &lanes[from];
        let b = &lanes[to];
        let p0 = *a.pts.last().unwrap();
        let t0 = (p0 - a.pts[a.pts.len() - 2]).normalize();
        let p1 = b.pts[0];
        let t1 = (b.pts[1] - p1).normalize();
        let chord = p0.distance(p1);
        let curve = hermite(p0, t0 * chord, p1, t1 * chord, 40);
        let pts = resample(&curve, 1.0);
        let id = lanes.len();
        lanes.push(Lane {
            kind: LaneKind::Connector { node: ni },
            s: cumulative(&pts),
            pts,
            succ: vec![to],
            pred: vec![from],
            left: None,
            right: None,
            conflicts: vec![],
            live: false,
            kappa: vec![],
        });
        lanes[from].succ.push(id);
        lanes[to].pred.push(id);
    }

    /// Conflicts among one junction's connectors (`first_conn..`): the swept boxes of a truck
    /// on the two connectors touch.
    fn mark_conflicts(lanes: &mut [Lane], first_conn: usize) {
        let conns: Vec<usize> = (first_conn..lanes.len()).collect();
        let poses = |l: &Lane| -> Vec<(Vec2, Vec2)> {
            let mut v = Vec::new();
            let mut s = 0.0;
            while s <= l.length() {
                v.push(l.at(s));
                s += 1.5;
            }
            v.push(l.at(l.length()));
            v
        };
        let swept: Vec<Vec<(Vec2, Vec2)>> = conns.iter().map(|&c| poses(&lanes[c])).collect();
        let half = Vec2::new(4.3, 1.55);
        for i in 0..conns.len() {
            for j in i + 1..conns.len() {
                if lanes[conns[i]].pred == lanes[conns[j]].pred {
                    continue; // same start lane: car following handles it
                }
                let hit = swept[i].iter().any(|(c1, d1)| {
                    swept[j].iter().any(|(c2, d2)| {
                        c1.distance_squared(*c2) < 100.0
                            && boxes_overlap(*c1, *d1, half, *c2, *d2, half)
                    })
                });
                if hit {
                    lanes[conns[i]].conflicts.push(conns[j]);
                    lanes[conns[j]].conflicts.push(conns[i]);
                }
            }
        }
    }

    /// Live lanes: greatest fixpoint of "has a live successor" (one can drive on forever).
    fn mark_live(lanes: &mut [Lane]) {
        for l in lanes.iter_mut() {
            l.live = true;
        }
        loop {
            let mut changed = false;
            for i in 0..lanes.len() {
                if lanes[i].live && !lanes[i].succ.iter().any(|&s| lanes[s].live) {
                    lanes[i].live = false;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
    }

    /// Absolute curvature at every lane point, for speed limits in bends.
    fn lane_curvatures(lanes: &mut [Lane]) {
        for l in lanes.iter_mut() {
            l.kappa = curvature(&l.pts).iter().map(|k| k.abs()).collect();
        }
    }

    fn rasterize(nodes: &[Node], roads: &[Road], lanes: &[Lane]) -> Raster {
        let margin = 60.0;
        let (mut lo, mut hi) = (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN));
        for n in nodes {
            lo = lo.min(n.pos);
            hi = hi.max(n.pos);
        }
        for r in roads {
            for p in &r.center {
                lo = lo.min(*p);
                hi = hi.max(*p);
            }
        }
        lo -= Vec2::splat(margin);
        hi += Vec2::splat(margin);
        let w = ((hi.x - lo.x) * TEXELS_PER_M) as usize;
        let h = ((hi.y - lo.y) * TEXELS_PER_M) as usize;
        let mut ras = Raster {
            x0: lo.x,
            y0: lo.y,
            w,
            h,
            surface: vec![GRASS; w * h],
            paint: vec![0; w * h],
        };
        // Calls f(raster, idx, s, d) for texels of a road strip with |d| < dmax, where s is the
        // arc length along the centreline and d the signed offset (left positive).
        fn strip(
            ras: &mut Raster,
            r: &Road,
            dmax: f32,
            f: &mut dyn FnMut(&mut Raster, usize, f32, f32),
        ) {
            let n = r.center.len();
            for k in 0..n - 1 {
                let (p0, p1) = (r.center[k], r.center[k + 1]);
                let (n0, n1) = (r.normal(k), r.normal(k + 1));
                let quad = [
                    p0 - n0 * dmax,
                    p1 - n1 * dmax,
                    p1 + n1 * dmax,
                    p0 + n0 * dmax,
                ];
                let dir = (p1 - p0).normalize();
                let seg = p0.distance(p1);
                ras.fill_convex(&quad, |ras, i, c| {
                    let t = (c - p0).dot(dir).clamp(0.0, seg);
                    let d = dir.perp_dot(c - p0);
                    f(ras, i, k as f32 + t, d);
                });
            }
        }
        for r in roads {
            let hw = r.half_width();
            strip(&mut ras, r, hw + SIDEWALK_W, &mut |ras, i, _, d| {
                if d.abs() >= hw && ras.surface[i] == GRASS {
                    ras.surface[i] = SIDEWALK;
                }
            });
        }
        for n in nodes {
            let r1 = n.radius + SIDEWALK_W;
            ras.fill_disk(n.pos, r1, |ras, i, _| {
                if ras.surface[i] == GRASS {
                    ras.surface[i] = SIDEWALK;
                }
            });
        }
        for n in nodes {
            ras.fill_disk(n.pos, n.radius, |ras, i, _| {
                ras.surface[i] = JUNCTION;
                ras.paint[i] = 0;
            });
        }
        // Road mouths: pave the wedge between the plaza disk and the strip's square end (a
        // fan from the junction centre to the strip's first cross-section).
        for r in roads {
            let hw = r.half_width();
            let n = r.center.len();
            for (node, k, kin) in [(r.a, 0usize, 1usize), (r.b, n - 1, n - 2)] {
                let c = r.center[k];
                let nn = r.normal(k) * hw;
                let into = (r.center[kin] - c).normalize() * 0.5;
                let quad = [nodes[node].pos, c - nn + into, c + nn + into];
                ras.fill_convex(&quad, |ras, i, _| {
                    if ras.surface[i] != ROAD && ras.surface[i] != SHOULDER {
                        ras.surface[i] = JUNCTION;
                        ras.paint[i] = 0;
                    }
                });
            }
        }
        // Turning paths sweep over the plaza corners: pave what a car needs.
        for l in lanes.iter().filter(|l| l.is_connector()) {
            for k in 0..l.pts.len() - 1 {
                let (p0, p1) = (l.pts[k], l.pts[k + 1]);
                let nn = (p1 - p0).normalize().perp() * 2.2;
                let ext = (p1 - p0).normalize() * 0.3;
                let quad = [p0 - nn - ext, p1 - nn + ext, p1 + nn + ext, p0 + nn - ext];
                ras.fill_convex(&quad, |ras, i, _| {
                    if ras.surface[i] != ROAD && ras.surface[i] != SHOULDER {
                        ras.surface[i] = JUNCTION;
                        ras.paint[i] = 0;
                    }
                });
            }
        }
        for r in roads {
            let hw = r.half_width();
            let lw = r.lanes as f32 * LANE_W;
            let len = r.length();
            strip(&mut ras, r, hw, &mut |ras, i, s, d| {
                let ad = d.abs();
                ras.surface[i] = if ad < lw { ROAD } else { SHOULDER };
                let near_end = s < 4.0 || s > len - 4.0;
                let mut paint = 0u8;
                if near_end {
                    let se = if s < 4.0 { s } else { len - s };
                    if (0.8..3.8).contains(&se)
                        && ad < lw - 0.2
                        && (d + 100.25).rem_euclid(1.0) < 0.5
                    {
                        paint |= PAINT_WHITE;
                    }
                } else {
                    if ad < 0.1 {
                        paint |= PAINT_YELLOW;
                    }
                    if ad < 0.3 {
                        paint |= DIVIDER_LABEL;
                    }
                    for j in 1..r.lanes {
                        let off = (ad - j as f32 * LANE_W).abs();
                        if off < 0.08 && s.rem_euclid(9.0) < 3.0 {
                            paint |= PAINT_WHITE;
                        }
                        if off < 0.3 {
                            paint |= DIVIDER_LABEL;
                        }
                    }
                    let edge = if r.shoulder { lw } else { lw - 0.25 };
                    if (ad - edge).abs() < 0.08 {
                        paint |= PAINT_WHITE;
                    }
                }
                ras.paint[i] = paint;
            });
        }
        ras
    }

    fn place_scenery(&mut self, rng: &mut Rng) {
        let ras = &self.raster;
        let area_ha = (ras.w * ras.h) as f32 / (TEXELS_PER_M * TEXELS_PER_M) / 1e4;
        let (x0, y0) = (ras.x0, ras.y0);
        let (x1, y1) = (
            x0 + ras.w as f32 / TEXELS_PER_M,
            y0 + ras.h as f32 / TEXELS_PER_M,
        );
        let clear = |ras: &Raster, c: Vec2, yaw: f32, half: Vec2, margin: f32| {
            let (s, co) = yaw.sin_cos();
            let (ax, ay) = (Vec2::new(co, s), Vec2::new(-s, co));
            let (hx, hy) = (half.x + margin, half.y + margin);
            let mut u = -hx;
            while u <= hx {
                let mut v = -hy;
                while v <= hy {
                    if ras.surface_at(c + ax * u + ay * v) != GRASS {
                        return false;
                    }
                    v += 1.0;
                }
                u += 1.0;
            }
            true
        };
        let mut props = Vec::new();
        let n_build = (self.params.buildings_per_ha * area_ha) as usize;
        let rot = self.params.rotation;
        for _ in 0..n_build * 6 {
            if props.len() >= n_build {
                break;
            }
            let c = Vec2::new(rng.range(x0, x1), rng.range(y0, y1));
            let half = Vec2::new(rng.range(4.0, 11.0), rng.range(4.0, 9.0));
            let yaw =
                rot + if rng.f32() < 0.5 {
                    0.0
                } else {
                    std::f32::consts::FRAC_PI_2
                } + rng.range(-0.1, 0.1);
            if !clear(&self.raster, c, yaw, half, 3.0) {
                continue;
            }
            let height = rng.range(5.0, 22.0);
            let tint = rng.range(0.55, 0.9);
            let hue = rng.int(0, 3);
            let color = match hue {
                0 => [tint, tint * 0.85, tint * 0.7],
                1 => [tint * 0.8, tint * 0.8, tint * 0.85],
                2 => [tint * 0.75, tint * 0.5, tint * 0.4],
                _ => [tint * 0.9, tint * 0.9, tint * 0.88],
            };
            let solid = Solid::Box {
                c,
                yaw,
                half,
                z0: 0.0,
                z1: height,
            };
            // Mark the footprint so later scenery keeps out of it.
            let (s, co) = yaw.sin_cos();
            let (ax, ay) = (Vec2::new(co, s), Vec2::new(-s, co));
            let quad = [
                c - ax * half.x - ay * half.y,
                c + ax * half.x - ay * half.y,
                c + ax * half.x + ay * half.y,
                c - ax * half.x + ay * half.y,
            ];
            self.raster
                .fill_convex(&quad, |ras, i, _| ras.surface[i] = BUILDING);
            props.push(Prop {
                solid,
                color,
                material: 1,
            });
        }
        let n_trees = (self.params.trees_per_ha * area_ha) as usize;
        let mut trees: Vec<Vec2> = Vec::new();
        for _ in 0..n_trees * 4 {
            if trees.len() >= n_trees {
                break;
            }
            let c = Vec2::new(rng.range(x0, x1), rng.range(y0, y1));
            let r = rng.range(1.2, 2.6);
            if !clear(&self.raster, c, 0.0, Vec2::splat(r), 1.0)
                || trees.iter().any(|t| t.distance(c) < r + 2.6)
            {
                continue;
            }
            trees.push(c);
            let trunk = rng.range(1.8, 3.0);
            props.push(Prop {
                solid: Solid::Cyl {
                    c,
                    r: 0.2,
                    z0: 0.0,
                    z1: trunk + 0.3,
                },
                color: [0.35, 0.25, 0.15],
                material: 0,
            });
            let g = rng.range(0.7, 1.0);
            props.push(Prop {
                solid: Solid::Cyl {
                    c,
                    r,
                    z0: trunk,
                    z1: trunk + rng.range(2.5, 5.0),
                },
                color: [0.18 * g, 0.42 * g, 0.15 * g],
                material: 2,
            });
        }
        // Street lights along the kerb-far edge of every sidewalk.
        for r in &self.roads {
            let off = r.half_width() + SIDEWALK_W - 0.35;
            let mut s = rng.range(6.0, 15.0);
            while s < r.length() - 6.0 {
                let k = s as usize;
                for side in [-1.0f32, 1.0] {
                    let c = r.center[k] + r.normal(k) * off * side;
                    props.push(Prop {
                        solid: Solid::Cyl {
                            c,
                            r: 0.12,
                            z0: 0.0,
                            z1: 6.5,
                        },
                        color: [0.45, 0.45, 0.47],
                        material: 0,
                    });
                }
                s += rng.range(25.0, 40.0);
            }
        }
        self.props = props;
    }

    /// Nearest road lane (not connector) to `p` whose direction is within 60 deg of `heading`:
    /// (lane, arc length, distance).
    pub fn locate(&self, p: Vec2, heading: Option<f32>) -> Option<(usize, f32, f32)> {
        let mut best: Option<(usize, f32, f32)> = None;
        for (li, l) in self.lanes.iter().enumerate() {
            for k in 0..l.pts.len() - 1 {
                let (a, b) = (l.pts[k], l.pts[k + 1]);
                let ab = b - a;
                let t = ((p - a).dot(ab) / ab.length_squared()).clamp(0.0, 1.0);
                let d = p.distance(a + ab * t);
                if best.is_some_and(|(_, _, bd)| d >= bd) {
                    continue;
                }
                if let Some(h) = heading
                    && wrap_angle(ab.to_angle() - h).abs() > 1.05
                {
                    continue;
                }
                best = Some((li, l.s[k] + t * (l.s[k + 1] - l.s[k]), d));
            }
        }
        best
    }

    /// Shortest route from lane `from` to lane `to` over successors and lane changes (a lane
    /// change costs `LANE_CHANGE_COST` metres and needs a long enough lane).
    pub fn route(&self, from: usize, s_from: f32, to: usize) -> Option<Route> {
        const LANE_CHANGE_COST: f32 = 25.0;
        let n = self.lanes.len();
        let mut dist = vec![f32::INFINITY; n];
        let mut prev = vec![usize::MAX; n];
        let mut done = vec![false; n];
        dist[from] = 0.0;
        loop {
            // Linear scan: a few hundred lanes, and no heap ordering subtleties.
            let mut u = usize::MAX;
            let mut best = f32::INFINITY;
            for i in 0..n {
                if !done[i] && dist[i] < best {
                    best = dist[i];
                    u = i;
                }
            }
            if u == usize::MAX {
                return None;
            }
            if u == to {
                break;
            }
            done[u] = true;
            let l = &self.lanes[u];
            let relax = |v: usize, c: f32, dist: &mut Vec<f32>, prev: &mut Vec<usize>| {
                if best + c < dist[v] {
                    dist[v] = best + c;
                    prev[v] = u;
                }
            };
            for &s in &l.succ {
                relax(s, self.lanes[s].length(), &mut dist, &mut prev);
            }
            // Lane changes only from lanes entered at their start (not twice on one road),
            // and only on roads long enough to do one.
            let entered_from_pred = u == from || self.lanes[u].pred.contains(&prev[u]);
            let usable = if u == from {
                l.length() - s_from
            } else {
                l.length()
            };
            if usable > 45.0 && entered_from_pred {
                let mut side = l.left;
                let mut hops = 1.0;
                while let Some(v) = side {
                    relax(v, LANE_CHANGE_COST * hops, &mut dist, &mut prev);
                    side = self.lanes[v].left;
                    hops += 1.0;
                }
                let mut side = l.right;
                let mut hops = 1.0;
                while let Some(v) = side {
                    relax(v, LANE_CHANGE_COST * hops, &mut dist, &mut prev);
                    side = self.lanes[v].right;
                    hops += 1.0;
                }
            }
        }
        let mut lanes = vec![to];
        let mut c = to;
        while c != from {
            c = prev[c];
            lanes.push(c);
        }
        lanes.reverse();
        Some(Route { lanes })
    }

    /// Road lanes that traffic and the ego can start on.
    pub fn live_road_lanes(&self) -> Vec<usize> {
        (0..self.lanes.len())
            .filter(|&i| {
                self.lanes[i].live && !self.lanes[i].is_connector() && self.lanes[i].length() > 30.0
            })
            .collect()
    }
}

impl Raster {
    fn fill_disk(&mut self, c: Vec2, r: f32, f: impl FnMut(&mut Raster, usize, Vec2)) {
        let mut f = f;
        let n = 32;
        // The disk as a polygon circumscribing the circle, then an exact distance test.
        let poly: Vec<Vec2> = (0..n)
            .map(|i| {
                c + Vec2::from_angle(i as f32 / n as f32 * std::f32::consts::TAU)
                    * (r / (std::f32::consts::PI / n as f32).cos())
            })
            .collect();
        self.fill_convex(&poly, |ras, i, p| {
            if p.distance(c) <= r {
                f(ras, i, p);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn towns_are_connected_and_routable() {
        for (i, fam) in [
            TownFamily::Grid,
            TownFamily::Suburb,
            TownFamily::Downtown,
            TownFamily::Unseen,
        ]
        .into_iter()
        .enumerate()
        {
            let t = Town::generate(&TownParams::sample(fam, 11 + i as u64));
            let live = t.live_road_lanes();
            assert!(live.len() > 8, "{fam:?}: {} live lanes", live.len());
            let mut rng = Rng::new(5);
            for _ in 0..20 {
                let a = live[rng.int(0, live.len() - 1)];
                let b = live[rng.int(0, live.len() - 1)];
                let r = t
                    .route(a, 0.0, b)
                    .unwrap_or_else(|| panic!("{fam:?}: no route {a} -> {b}"));
                assert_eq!(r.lanes[0], a);
                assert_eq!(*r.lanes.last().unwrap(), b);
            }
            // Every connector centreline lies on drivable ground.
            for l in t.lanes.iter() {
                for p in &l.pts {
                    assert!(t.raster.drivable(*p), "{fam:?}: lane point {p} off road");
                }
            }
            // There are junctions of both kinds and scenery.
            assert!(t.nodes.iter().any(|n| n.roads.len() >= 3));
            assert!(t.props.len() > 20);
        }
    }
}
