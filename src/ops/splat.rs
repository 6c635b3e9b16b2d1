//! Fused lift + splat: camera features `[cams, fh, fw, cs]` holding depth probabilities pi
//! (channels `depth_off..+D`, already softmaxed) and context f (`ctx_off..+C`) -> BEV pillars
//! `[1, rows, cols, C]` (a view), each pillar the sum over its points of pi_d * f.
//! Three paths: gather over a precomputed [`PillarIndex`] (static rigs: deterministic, no
//! atomics), and scatter-add for rigs that change per frame, with f32 atomics where the adapter
//! has them or i32 fixed point (scale 2^16) with an enforced overflow bound.

use crate::error::{Error, Result};
use crate::geometry::frustum::{LiftConfig, PillarIndex, unpack_point};
use crate::geometry::rig::point_ego;
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::ops::View;

gpu_params! {
    /// Mirrors `SplatParams` in splat.wgsl and splat_atomic.wgsl.
    pub struct SplatParams {
        /// Pillars: grid rows x cols.
        pub pillars: u32,
        /// Context channels C splatted (the BEV view's channels).
        pub c: u32,
        /// Depth bins D.
        pub bins: u32,
        /// Channel stride of the feature tensor.
        pub feat_cs: u32,
        /// First depth-probability channel of the features.
        pub depth_off: u32,
        /// First context channel of the features.
        pub ctx_off: u32,
        /// Channel stride of the BEV output view.
        pub out_cs: u32,
        /// First channel of the BEV output view (moved per frame by [`SplatHandles::retarget`]).
        pub out_co: u32,
        /// Cameras (scatter paths).
        pub cams: u32,
        /// Feature-map height (scatter paths).
        pub fh: u32,
        /// Feature-map width (scatter paths).
        pub fw: u32,
        /// Feature stride (pixels): feature pixel (i, j) is image point ((j + 0.5) s, (i + 0.5) s).
        pub stride: u32,
        /// Grid rows (along x).
        pub rows: u32,
        /// Grid columns (along y).
        pub cols: u32,
        /// Fixed-point path: the most points one pillar may receive (0 otherwise).
        pub max_per_pillar: u32,
        /// Words the `splat_clear` node zeroes.
        pub clear_words: u32,
        /// First depth bin centre (m).
        pub depth_start: f32,
        /// Depth bin spacing (m).
        pub depth_step: f32,
        /// [`BevGrid::x_max`](crate::geometry::BevGrid::x_max) (m).
        pub x_max: f32,
        /// [`BevGrid::y_max`](crate::geometry::BevGrid::y_max) (m).
        pub y_max: f32,
        /// Cell size (m).
        pub cell: f32,
        /// Lowest ego z (m) of a kept point (inclusive).
        pub z_min: f32,
        /// Highest ego z (m) of a kept point (exclusive).
        pub z_max: f32,
        /// Fixed-point scale, [`FIXED_SCALE`].
        pub scale: f32,
        /// Fixed-point path: the largest |pi * f| accepted, `2^31 / (scale * max_per_pillar)`.
        pub max_abs: f32,
        /// Padding, 0.
        pub pad0: u32,
        /// Padding, 0.
        pub pad1: u32,
        /// Padding, 0.
        pub pad2: u32,
    }
}

/// Fixed-point scale of the i32 scatter path: resolution 2^-16 ~ 1.5e-5 per added value.
pub const FIXED_SCALE: f32 = 65536.0;

/// Overflow flags of the fixed-point scatter (read back after each frame): set when a
/// `pi * f` value exceeded `max_abs`.
pub const FLAG_VALUE_BOUND: u32 = 1;
/// Set when a pillar received more than `max_per_pillar` points.
pub const FLAG_PILLAR_COUNT: u32 = 2;

/// How the lift reaches the BEV grid, with what each path needs (so that a gather without an
/// index or a fixed-point scatter without its bound cannot be written).
#[derive(Clone, Copy, Debug)]
pub enum SplatMode<'a> {
    /// Precomputed pillar index, gathered per pillar: deterministic.
    Gather(&'a PillarIndex),
    /// Per-point scatter with f32 atomics (needs SHADER_FLOAT32_ATOMIC).
    ScatterF32,
    /// Per-point scatter with i32 fixed-point atomics: deterministic, bounded. Values above
    /// `2^31 / (scale * max_per_pillar)` set an overflow flag ([`check_flag`]).
    ScatterFixed {
        /// The most points one pillar may receive (0 is taken as 1); more set the
        /// [`FLAG_PILLAR_COUNT`] flag.
        max_per_pillar: usize,
    },
}

/// Which path, without what it needs: what [`SplatPath::select`] decides for a rig.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplatPath {
    /// Gather over a precomputed pillar index (static rig): deterministic.
    Gather,
    /// Scatter-add with f32 atomics (dynamic rig, adapter with SHADER_FLOAT32_ATOMIC): the
    /// summation order varies from run to run.
    ScatterF32,
    /// Scatter-add in i32 fixed point (dynamic rig, no f32 atomics): deterministic, bounded.
    ScatterFixed,
}

impl SplatPath {
    /// The path for a rig: gather when the rig is static, else f32 atomics when available.
    pub fn select(dynamic_rig: bool, f32_atomics: bool) -> SplatPath {
        match (dynamic_rig, f32_atomics) {
            (false, _) => SplatPath::Gather,
            (true, true) => SplatPath::ScatterF32,
            (true, false) => SplatPath::ScatterFixed,
        }
    }
}

impl SplatMode<'_> {
    /// The path this mode takes.
    pub fn path(&self) -> SplatPath {
        match self {
            SplatMode::Gather(_) => SplatPath::Gather,
            SplatMode::ScatterF32 => SplatPath::ScatterF32,
            SplatMode::ScatterFixed { .. } => SplatPath::ScatterFixed,
        }
    }
}

/// Where the camera features sit in their tensor.
#[derive(Clone, Copy, Debug)]
pub struct FeatLayout {
    /// The feature tensor, `[cams, fh, fw, cs]`.
    pub t: TensorId,
    /// Channels per feature pixel.
    pub cs: usize,
    /// First of the D depth-probability channels (softmaxed).
    pub depth_off: usize,
    /// First of the C context channels.
    pub ctx_off: usize,
    /// Context channels C (the BEV channels).
    pub c: usize,
}

/// Tensors the host touches per frame (the rig matrices of the scatter paths, the overflow
/// flag) and the nodes that write the BEV view, so it can be moved per frame (ring buffer slot).
#[derive(Clone, Debug)]
pub struct SplatHandles {
    /// The scatter paths' rig matrices input `{name}.rig` `[cams * 16]`
    /// ([`rig_matrices`](crate::geometry::rig_matrices) layout), written by the host per frame;
    /// `None` for the gather.
    pub rig: Option<TensorId>,
    /// The fixed-point path's overflow flag output `{name}.flag` `[4]`, for [`check_flag`] after a
    /// run; `None` on the other paths.
    pub flag: Option<TensorId>,
    /// The nodes that write the BEV view, with the params they were built with.
    pub out_nodes: Vec<(NodeId, SplatParams)>,
}

impl SplatHandles {
    /// Points the output at channel offset `out_co` of the same tensor (same channel count).
    pub fn retarget(&self, graph: &crate::gpu::Graph, out_co: usize) -> Result<()> {
        for (node, p) in &self.out_nodes {
            let mut q = *p;
            q.out_co = out_co as u32;
            graph.set_params(*node, &q)?;
        }
        Ok(())
    }
}

fn base_params(cfg: &LiftConfig, cams: usize, f: FeatLayout, out: View) -> SplatParams {
    SplatParams {
        pillars: (cfg.grid.rows * cfg.grid.cols) as u32,
        c: f.c as u32,
        bins: cfg.bins as u32,
        feat_cs: f.cs as u32,
        depth_off: f.depth_off as u32,
        ctx_off: f.ctx_off as u32,
        out_cs: out.c_total as u32,
        out_co: out.c_off as u32,
        cams: cams as u32,
        fh: cfg.feat_h() as u32,
        fw: cfg.feat_w() as u32,
        stride: cfg.stride as u32,
        rows: cfg.grid.rows as u32,
        cols: cfg.grid.cols as u32,
        depth_start: cfg.depth_start,
        depth_step: cfg.depth_step,
        x_max: cfg.grid.x_max,
        y_max: cfg.grid.y_max,
        cell: cfg.grid.cell,
        z_min: cfg.z_min,
        z_max: cfg.z_max,
        scale: FIXED_SCALE,
        ..Default::default()
    }
}

/// Adds the lift + splat nodes of `cams` cameras' features `f` into the BEV view `out`.
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    cfg: &LiftConfig,
    cams: usize,
    mode: SplatMode,
    f: FeatLayout,
    out: View,
) -> Result<SplatHandles> {
    cfg.validate()?;
    let pillars = cfg.grid.rows * cfg.grid.cols;
    if (out.n, out.h, out.w, out.c) != (1, cfg.grid.rows, cfg.grid.cols, f.c) {
        return Err(Error::node(
            name,
            format!(
                "BEV output view [{}, {}, {}, {}], expected [1, {}, {}, {}]",
                out.n, out.h, out.w, out.c, cfg.grid.rows, cfg.grid.cols, f.c
            ),
        ));
    }
    let fshape = [cams, cfg.feat_h(), cfg.feat_w(), f.cs];
    g.expect_shape(name, f.t, &fshape)?;
    if f.depth_off + cfg.bins > f.cs || f.ctx_off + f.c > f.cs {
        return Err(Error::node(
            name,
            "depth or context channels outside the feature tensor",
        ));
    }
    let mut p = base_params(cfg, cams, f, out);
    match mode {
        SplatMode::Gather(ix) => {
            if ix.pillars != pillars || ix.points_total != cams * cfg.points_per_camera() {
                return Err(Error::node(
                    name,
                    "pillar index built for another rig or config",
                ));
            }
            let offsets =
                g.persistent_u32(&format!("{name}.offsets"), &[ix.offsets.len()], &ix.offsets)?;
            // An empty entries list still needs a binding of at least one word.
            let entries_data = if ix.entries.is_empty() {
                vec![0u32]
            } else {
                ix.entries.clone()
            };
            let entries = g.persistent_u32(
                &format!("{name}.entries"),
                &[entries_data.len()],
                &entries_data,
            )?;
            const PPW: usize = 8;
            let nwg = pillars.div_ceil(PPW);
            let wg = (nwg.min(65535), nwg.div_ceil(65535));
            let n = g.node(
                NodeDesc::new(
                    format!("{name}.gather"),
                    Kernel::SplatGather,
                    &p,
                    vec![f.t, offsets, entries, out.t],
                    [wg.0 as u32, wg.1 as u32, 1],
                )
                .with_constants(&[
                    ("GATHER_WG", f.c.div_ceil(4) as f64),
                    ("GATHER_PPW", PPW as f64),
                ]),
            )?;
            Ok(SplatHandles {
                rig: None,
                flag: None,
                out_nodes: vec![(n, p)],
            })
        }
        SplatMode::ScatterF32 => {
            if !g.f32_atomics {
                return Err(Error::node(name, "adapter lacks SHADER_FLOAT32_ATOMIC"));
            }
            let (rig, pts) = scatter_inputs(g, name, cfg, cams)?;
            let a = g.node(NodeDesc::new(
                format!("{name}.clear"),
                Kernel::SplatClearView,
                &p,
                vec![f.t, rig, out.t],
                Kernel::SplatClearView.flat_dispatch(pillars)?,
            ))?;
            let b = g.node(NodeDesc::new(
                format!("{name}.scatter"),
                Kernel::SplatScatterF32,
                &p,
                vec![f.t, rig, out.t],
                pts,
            ))?;
            Ok(SplatHandles {
                rig: Some(rig),
                flag: None,
                out_nodes: vec![(a, p), (b, p)],
            })
        }
        SplatMode::ScatterFixed { max_per_pillar } => {
            let (rig, pts) = scatter_inputs(g, name, cfg, cams)?;
            let max_pp = max_per_pillar.max(1);
            p.max_per_pillar = max_pp as u32;
            p.max_abs = (i32::MAX as f64 / (FIXED_SCALE as f64 * max_pp as f64)) as f32;
            let acc = g.transient(&format!("{name}.acc"), &[pillars * f.c])?;
            let counts = g.transient(&format!("{name}.counts"), &[pillars])?;
            let flag = g.transient(&format!("{name}.flag"), &[4])?;
            g.output(flag);
            for (t, words) in [(acc, pillars * f.c), (counts, pillars), (flag, 4)] {
                let mut cp = p;
                cp.clear_words = words as u32;
                let nm = &g.info(t).name.clone();
                g.node(NodeDesc::new(
                    format!("{nm}.clear"),
                    Kernel::SplatClear,
                    &cp,
                    vec![t],
                    Kernel::SplatClear.flat_dispatch(words)?,
                ))?;
            }
            g.node(NodeDesc::new(
                format!("{name}.scatter"),
                Kernel::SplatScatterFixed,
                &p,
                vec![f.t, rig, acc, counts, flag],
                pts,
            ))?;
            let r = g.node(NodeDesc::new(
                format!("{name}.resolve"),
                Kernel::SplatResolveFixed,
                &p,
                vec![acc, out.t],
                Kernel::SplatResolveFixed.flat_dispatch(pillars)?,
            ))?;
            Ok(SplatHandles {
                rig: Some(rig),
                flag: Some(flag),
                out_nodes: vec![(r, p)],
            })
        }
    }
}

/// The scatter paths' per-frame rig matrices input and their dispatch (one invocation per
/// feature pixel and depth bin).
fn scatter_inputs(
    g: &mut GraphBuilder,
    name: &str,
    cfg: &LiftConfig,
    cams: usize,
) -> Result<(TensorId, [u32; 3])> {
    let rig = g.input(&format!("{name}.rig"), &[cams * 16], crate::gpu::DType::F32)?;
    // Both scatter kernels have the same workgroup (checked by a test).
    let pts = Kernel::SplatScatterFixed.dispatch([cfg.feat_w() * cfg.bins, cfg.feat_h(), cams])?;
    Ok((rig, pts))
}

/// Turns the fixed-point overflow flag into an error naming the bound that was exceeded.
pub fn check_flag(name: &str, flag: &[f32], max_per_pillar: usize) -> Result<()> {
    let bits = flag.first().map_or(0, |v| v.to_bits());
    if bits & FLAG_VALUE_BOUND != 0 {
        return Err(Error::node(
            name,
            format!(
                "fixed-point splat overflow: a pi*f value exceeded {:.3} (= 2^31 / (2^16 * {max_per_pillar}))",
                i32::MAX as f64 / (FIXED_SCALE as f64 * max_per_pillar as f64)
            ),
        ));
    }
    if bits & FLAG_PILLAR_COUNT != 0 {
        return Err(Error::node(
            name,
            format!(
                "fixed-point splat overflow: a pillar received more than {max_per_pillar} points"
            ),
        ));
    }
    Ok(())
}

/// CPU reference of the gather path: `[pillars * c]`, same per-pillar order as the kernel.
pub fn cpu_gather(feat: &[f32], f: FeatLayout, index: &PillarIndex) -> Vec<f32> {
    let mut out = vec![0f32; index.pillars * f.c];
    for p in 0..index.pillars {
        let (e0, e1) = (index.offsets[p] as usize, index.offsets[p + 1] as usize);
        for &e in &index.entries[e0..e1] {
            let (pix, bin) = unpack_point(e);
            let pi = feat[pix * f.cs + f.depth_off + bin];
            for c in 0..f.c {
                out[p * f.c + c] += pi * feat[pix * f.cs + f.ctx_off + c];
            }
        }
    }
    out
}

/// CPU reference of the scatter paths from the rig matrices (f64 sums).
pub fn cpu_scatter(feat: &[f32], f: FeatLayout, cfg: &LiftConfig, rig_m: &[f32]) -> Vec<f32> {
    let (fh, fw) = (cfg.feat_h(), cfg.feat_w());
    let pillars = cfg.grid.rows * cfg.grid.cols;
    let mut acc = vec![0f64; pillars * f.c];
    for cam in 0..rig_m.len() / 16 {
        let m = &rig_m[cam * 16..cam * 16 + 16];
        for i in 0..fh {
            for j in 0..fw {
                let (u, v) = cfg.pixel_uv(i, j);
                let pix = (cam * fh + i) * fw + j;
                for k in 0..cfg.bins {
                    let Some(pl) = cfg.pillar_of(point_ego(m, u, v, cfg.depth(k))) else {
                        continue;
                    };
                    let pi = feat[pix * f.cs + f.depth_off + k] as f64;
                    for c in 0..f.c {
                        acc[pl * f.c + c] += pi * feat[pix * f.cs + f.ctx_off + c] as f64;
                    }
                }
            }
        }
    }
    acc.into_iter().map(|v| v as f32).collect()
}
