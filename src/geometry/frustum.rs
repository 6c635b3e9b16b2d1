//! Lift geometry (Lift-Splat eq. 1): every feature-map pixel (stride s) of every camera and
//! every depth bin d_k = depth_start + k * depth_step is a 3-D point in the ego frame; points in
//! the x/y/z bounds fall into one BEV pillar. The point -> pillar map depends only on the rig and
//! the config, so it is precomputed once as a [`PillarIndex`] (per pillar, the ordered list of
//! points: offsets `[pillars + 1]` + entries `[points kept]`, BEVPoolv2-style) and cached.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::bev::BevGrid;
use crate::geometry::rig::Rig;

/// How the camera features are lifted and splatted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LiftConfig {
    /// Network input width (pixels).
    pub image_w: usize,
    /// Network input height (pixels).
    pub image_h: usize,
    /// Feature stride: the feature map is `image_h / stride` x `image_w / stride`.
    pub stride: usize,
    /// First depth bin centre (m along the optical axis, camera z): bin k is at
    /// `depth_start + k * depth_step`, k < bins.
    pub depth_start: f32,
    /// Spacing of the depth bins (m).
    pub depth_step: f32,
    /// Number of depth bins D (1 ..= 255: a point packs its bin in 8 bits).
    pub bins: usize,
    /// The pillar grid (same cell convention as every BEV map in the crate).
    pub grid: BevGrid,
    /// Lowest ego z (m, up) of a kept point (inclusive).
    pub z_min: f32,
    /// Highest ego z (m) of a kept point (exclusive).
    pub z_max: f32,
}

impl LiftConfig {
    /// Feature-map height (rows).
    pub fn feat_h(&self) -> usize {
        self.image_h / self.stride
    }
    /// Feature-map width (columns).
    pub fn feat_w(&self) -> usize {
        self.image_w / self.stride
    }
    /// Centre of depth bin `k` (m along the optical axis).
    pub fn depth(&self, k: usize) -> f32 {
        self.depth_start + k as f32 * self.depth_step
    }
    /// Points per camera (feature pixels x depth bins).
    pub fn points_per_camera(&self) -> usize {
        self.feat_h() * self.feat_w() * self.bins
    }
    /// Image coordinates of the centre of feature pixel (i, j).
    pub fn pixel_uv(&self, i: usize, j: usize) -> (f32, f32) {
        (
            (j as f32 + 0.5) * self.stride as f32,
            (i as f32 + 0.5) * self.stride as f32,
        )
    }
    /// The pillar (row-major over `grid`) of an ego point, or `None` outside the bounds.
    pub fn pillar_of(&self, p: Vec3) -> Option<usize> {
        if !(p.z >= self.z_min && p.z < self.z_max) {
            return None;
        }
        let [c, r] = self.grid.to_cell([p.x, p.y]);
        if !(c >= 0.0 && r >= 0.0) {
            return None;
        }
        let (c, r) = (c.floor() as usize, r.floor() as usize);
        (c < self.grid.cols && r < self.grid.rows).then_some(r * self.grid.cols + c)
    }
    /// Checks the stride, bins and grid (`Error::Param` named `lift config`).
    pub fn validate(&self) -> Result<()> {
        let bad = |r: &str| Err(Error::param("lift config", r));
        if self.stride == 0 || self.feat_h() == 0 || self.feat_w() == 0 {
            return bad("image smaller than one feature pixel");
        }
        if self.bins == 0 || self.bins > 255 {
            return bad("depth bins must be in 1..=255");
        }
        if !(self.depth_start > 0.0 && self.depth_step > 0.0) {
            return bad("depth bins must be positive and increasing");
        }
        if self.grid.rows * self.grid.cols == 0 || self.grid.cell <= 0.0 {
            return bad("empty pillar grid");
        }
        Ok(())
    }
}

/// Packs a point as `pixel << 8 | depth bin`, where `pixel = (cam * fh + i) * fw + j`.
pub fn pack_point(pixel: usize, bin: usize) -> u32 {
    ((pixel as u32) << 8) | bin as u32
}

/// The (pixel, depth bin) of a packed point; the inverse of [`pack_point`].
pub fn unpack_point(e: u32) -> (usize, usize) {
    ((e >> 8) as usize, (e & 0xff) as usize)
}

/// Per pillar, the points that fall in it, in ascending (camera, pixel, bin) order.
#[derive(Clone, Debug, PartialEq)]
pub struct PillarIndex {
    /// Per pillar p, its points are `entries[offsets[p]..offsets[p + 1]]` (`pillars + 1` offsets).
    pub offsets: Vec<u32>,
    /// Packed points ([`pack_point`]) of every non-empty pillar, pillar by pillar.
    pub entries: Vec<u32>,
    /// Pillars: grid rows x cols, row-major.
    pub pillars: usize,
    /// Points lifted in all (cameras x feature pixels x bins), kept or not.
    pub points_total: usize,
    /// Most points in one pillar.
    pub max_per_pillar: usize,
}

impl PillarIndex {
    /// Builds the index for `rig` (images at the network input size) and `cfg`.
    pub fn build(rig: &Rig, cfg: &LiftConfig) -> Result<PillarIndex> {
        cfg.validate()?;
        let (fh, fw) = (cfg.feat_h(), cfg.feat_w());
        let pillars = cfg.grid.rows * cfg.grid.cols;
        let mut per: Vec<Vec<u32>> = vec![Vec::new(); pillars];
        // The same arithmetic as the scatter kernels, so every path puts a point in one pillar.
        let mats = crate::geometry::rig::rig_matrices(rig);
        for cam in 0..rig.len() {
            let m = &mats[cam * 16..cam * 16 + 16];
            for i in 0..fh {
                for j in 0..fw {
                    let (u, v) = cfg.pixel_uv(i, j);
                    let pixel = (cam * fh + i) * fw + j;
                    for k in 0..cfg.bins {
                        let p = crate::geometry::rig::point_ego(m, u, v, cfg.depth(k));
                        if let Some(pi) = cfg.pillar_of(p) {
                            per[pi].push(pack_point(pixel, k));
                        }
                    }
                }
            }
        }
        let mut offsets = Vec::with_capacity(pillars + 1);
        let mut entries = Vec::new();
        offsets.push(0u32);
        let mut max_per_pillar = 0;
        for list in &per {
            max_per_pillar = max_per_pillar.max(list.len());
            entries.extend_from_slice(list);
            offsets.push(entries.len() as u32);
        }
        Ok(PillarIndex {
            offsets,
            entries,
            pillars,
            points_total: rig.len() * fh * fw * cfg.bins,
            max_per_pillar,
        })
    }

    /// The index for (rig, cfg), built once per process and shared.
    pub fn cached(rig: &Rig, cfg: &LiftConfig) -> Result<Arc<PillarIndex>> {
        static CACHE: OnceLock<Mutex<HashMap<String, Arc<PillarIndex>>>> = OnceLock::new();
        let key =
            serde_json::to_string(&(rig, cfg)).map_err(|e| Error::param("rig", e.to_string()))?;
        let cache = CACHE.get_or_init(|| Mutex::new(HashMap::new()));
        if let Some(ix) = cache.lock().unwrap_or_else(|p| p.into_inner()).get(&key) {
            return Ok(ix.clone());
        }
        let ix = Arc::new(PillarIndex::build(rig, cfg)?);
        cache
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(key, ix.clone());
        Ok(ix)
    }

    /// Pillars that hold at least one point.
    pub fn non_empty(&self) -> usize {
        self.offsets.windows(2).filter(|w| w[1] > w[0]).count()
    }

    /// Points that fall inside a pillar (the length of `entries`).
    pub fn points_kept(&self) -> usize {
        self.entries.len()
    }
}
