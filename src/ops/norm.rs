//! BatchNorm by the statistics of the tensor it normalises: x `[n, h, w, c]` (view, e.g. one
//! frame's six images after a backbone conv, or five frames' 30 as `groups` = 5) -> per group
//! of n / groups images and channel the mean and biased variance over its pixels ->
//! y = act(gamma (x - mean) / sqrt(var + eps) + beta) [+ res] (view). What
//! training computes for a batch, so a streaming engine normalises each frame as the network
//! was trained (docs/training.md, "BatchNorm at deployment"); BN with running statistics stays
//! folded into its conv (`Weights::conv_bn`). The block statistics come from a partial node
//! that reads x, or from x's producer ([`Partials::Producer`]: the register GEMM writes them as
//! it stores x, `gemm::add_with_partials`).

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId};
use crate::gpu_params;
use crate::ops::{Act, View, vec4_constant};

gpu_params! {
    /// Mirrors `NormParams` in norm.wgsl.
    pub struct NormParams {
        /// Pixels (rows) of one group: n h w / groups.
        pub m: u32,
        /// Channels.
        pub c: u32,
        /// Channel stride of the input view.
        pub in_cs: u32,
        /// First channel of the input view.
        pub in_co: u32,
        /// Channel stride of the output view.
        pub out_cs: u32,
        /// First channel of the output view.
        pub out_co: u32,
        /// Channel stride of the residual view.
        pub res_cs: u32,
        /// First channel of the residual view.
        pub res_co: u32,
        /// BatchNorm's epsilon.
        pub eps: f32,
        /// Row blocks of one group's statistics (`ceil(m / BLOCK)`).
        pub blocks: u32,
        /// Groups of rows normalised separately (frames).
        pub groups: u32,
        /// Padding (the uniform struct is a multiple of 16 bytes).
        pub pad0: u32,
    }
}

/// BatchNorm's epsilon in PyTorch and burn.
pub const EPS: f32 = 1e-5;

/// Rows per block of the statistics (`NORM_BLOCK` in norm.wgsl): blocks are reduced in
/// parallel, then combined in order.
pub const BLOCK: usize = 256;

/// A frame's BatchNorm statistics as `norm_final` leaves them in the stats tensor, for a
/// consumer that applies `act(x * scale + shift)` itself as it loads x ([`add_stats`]; the
/// depthwise conv, `Conv2d::add_prenormed`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameStats {
    /// The `{name}.stats` tensor.
    pub stats: TensorId,
    /// Channels.
    pub c: usize,
    /// Groups (frames), each normalised by its own statistics.
    pub groups: usize,
    /// Images per group.
    pub images: usize,
    /// f32 index of group 0's scale `[groups][c]`; the shifts `[groups][c]` follow.
    pub scale_at: usize,
    /// The activation after the normalisation.
    pub act: Act,
}

impl FrameStats {
    /// f32 index of group 0's shift.
    pub fn shift_at(&self) -> usize {
        self.scale_at + self.groups * self.c
    }
}

/// A frame norm's statistics tensor allocated before the node that produces `x`, for a producer
/// that writes the block partials itself (the register GEMM's `STATS` epilogue,
/// `gemm::add_with_partials`): per group of `m` rows, `m / block` blocks of `block` rows each,
/// `(mean, M2)` pairs at `[group][block][c]` (the layout `norm_partial` writes). [`add_with`]
/// and [`add_stats_with`] then add only the final (and apply) nodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ProducerPartials {
    /// The `{name}.stats` tensor.
    pub stats: TensorId,
    /// Rows per block.
    pub block: usize,
    /// Groups of rows normalised separately.
    pub groups: usize,
    /// Rows per group (a multiple of `block`).
    pub m: usize,
    /// Channels.
    pub c: usize,
}

impl ProducerPartials {
    /// Blocks per group.
    pub fn blocks(&self) -> usize {
        self.m / self.block
    }
}

/// Where a frame norm's block partials come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Partials {
    /// A `{name}.partial` node that reads x, over blocks of this many rows ([`BLOCK`] in
    /// [`add`] and [`add_stats`]).
    Node {
        /// Rows per block.
        block: usize,
    },
    /// x's producer writes them ([`producer_partials`]).
    Producer(ProducerPartials),
}

/// Allocates `{name}.stats` for a producer of `x` that writes the partials over blocks of
/// `block` rows ([`ProducerPartials`]); every group's rows must be whole blocks.
pub fn producer_partials(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    groups: usize,
    block: usize,
) -> Result<ProducerPartials> {
    let (m, c) = norm_rows(name, x, groups)?;
    if block == 0 || !m.is_multiple_of(block) {
        return Err(Error::node(
            name,
            format!("{m} rows per group are not whole blocks of {block}"),
        ));
    }
    let stats = stats_tensor(g, name, groups, m / block, c)?;
    Ok(ProducerPartials {
        stats,
        block,
        groups,
        m,
        c,
    })
}

/// Adds the statistics and apply nodes (`{name}.partial`, `{name}.final`, `{name}.apply`);
/// the images of `x` are `groups` runs of `x.n / groups`, each normalised by its own
/// statistics. `gamma`, `beta` `[c]` (BN's weight and bias) become the persistent `{name}.gb`,
/// the block partials and the per-group, per-channel scale and shift the transient
/// `{name}.stats`. `y` may be `x` (in place).
#[allow(clippy::too_many_arguments)]
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
    y: View,
    res: Option<View>,
) -> Result<NodeId> {
    add_with(
        g,
        name,
        x,
        groups,
        gamma,
        beta,
        act,
        y,
        res,
        Partials::Node { block: BLOCK },
    )
}

/// [`add`] with the partials from `partials`: a node over blocks of its size, or x's producer.
#[allow(clippy::too_many_arguments)]
pub fn add_with(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
    y: View,
    res: Option<View>,
    partials: Partials,
) -> Result<NodeId> {
    let c = x.c;
    for (what, v) in std::iter::once(("output", y)).chain(res.map(|r| ("residual", r))) {
        if (v.n, v.h, v.w, v.c) != (x.n, x.h, x.w, x.c) {
            return Err(Error::node(
                name,
                format!(
                    "{what} view {}x{}x{}x{} differs from the input's {}x{}x{}x{}",
                    v.n, v.h, v.w, v.c, x.n, x.h, x.w, x.c
                ),
            ));
        }
    }
    let (p, stats, gb, v4) = stats_nodes(g, name, x, groups, gamma, beta, y, res, partials)?;
    let lanes = if v4 == 1.0 { 4 } else { 1 };
    let r = res.unwrap_or(y);
    g.node(
        NodeDesc::new(
            format!("{name}.apply"),
            Kernel::NormApply,
            &p,
            vec![x.t, gb, stats, y.t, r.t],
            Kernel::NormApply.flat_dispatch(groups * p.m as usize * c / lanes)?,
        )
        .with_constants(&[
            ("ACT", act.code()),
            ("RES", if res.is_some() { 1.0 } else { 0.0 }),
            ("V4", v4),
        ]),
    )
}

/// Adds only the statistics nodes (`{name}.partial`, `{name}.final`) of [`add`] on `x`, for a
/// consumer that normalises as it loads ([`FrameStats`]): `x` stays as it is.
pub fn add_stats(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
) -> Result<FrameStats> {
    add_stats_with(
        g,
        name,
        x,
        groups,
        gamma,
        beta,
        act,
        Partials::Node { block: BLOCK },
    )
}

/// [`add_stats`] with the partials from `partials`.
#[allow(clippy::too_many_arguments)]
pub fn add_stats_with(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
    partials: Partials,
) -> Result<FrameStats> {
    let (p, stats, _, _) = stats_nodes(g, name, x, groups, gamma, beta, x, None, partials)?;
    Ok(FrameStats {
        stats,
        c: x.c,
        groups,
        images: x.n / groups,
        scale_at: 2 * groups * p.blocks as usize * x.c,
        act,
    })
}

/// Rows per group and channels of a frame norm on `x`, checked.
fn norm_rows(name: &str, x: View, groups: usize) -> Result<(usize, usize)> {
    if groups == 0 || !x.n.is_multiple_of(groups) {
        return Err(Error::node(
            name,
            format!("{} images do not split into {groups} groups", x.n),
        ));
    }
    let m = x.n / groups * x.h * x.w;
    if m == 0 || x.c == 0 {
        return Err(Error::node(name, "normalising an empty view"));
    }
    Ok((m, x.c))
}

/// `{name}.stats`: the partials `[groups][blocks][c]` (pairs), then scale and shift
/// `[groups][c]` each; read as vec4s, so a whole number of them.
fn stats_tensor(
    g: &mut GraphBuilder,
    name: &str,
    groups: usize,
    blocks: usize,
    c: usize,
) -> Result<TensorId> {
    g.transient(
        &format!("{name}.stats"),
        &[(2 * groups * (blocks * c + c)).next_multiple_of(4)],
    )
}

/// The checks, the `gb` and `stats` tensors and the partial (unless x's producer writes the
/// partials) and final nodes of [`add`]: its params, the stats and gamma-beta tensors and the
/// vec4 constant.
#[allow(clippy::too_many_arguments)]
fn stats_nodes(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    y: View,
    res: Option<View>,
    partials: Partials,
) -> Result<(NormParams, TensorId, TensorId, f64)> {
    let c = x.c;
    for (t, v) in [("weight", gamma), ("bias", beta)] {
        if v.len() != c {
            return Err(Error::Shape {
                tensor: format!("{name}.bn.{t}"),
                expected: vec![c],
                found: vec![v.len()],
            });
        }
    }
    let (m, _) = norm_rows(name, x, groups)?;
    let (block, stats) = match partials {
        Partials::Node { block } => {
            if block == 0 {
                return Err(Error::node(name, "blocks of 0 rows"));
            }
            (block, None)
        }
        Partials::Producer(pp) => {
            if (pp.groups, pp.m, pp.c) != (groups, m, c) {
                return Err(Error::node(
                    name,
                    format!(
                        "the producer's partials cover {} groups of {} rows x {} channels, the norm {groups} of {m} x {c}",
                        pp.groups, pp.m, pp.c
                    ),
                ));
            }
            (pp.block, Some(pp.stats))
        }
    };
    let gb = g.persistent(
        &format!("{name}.gb"),
        &[2 * c],
        Some(&[gamma, beta].concat()),
    )?;
    let blocks = m.div_ceil(block);
    let producer = stats.is_some();
    let stats = match stats {
        Some(s) => s,
        None => stats_tensor(g, name, groups, blocks, c)?,
    };
    let r = res.unwrap_or(y);
    let p = NormParams {
        m: m as u32,
        c: c as u32,
        in_cs: x.c_total as u32,
        in_co: x.c_off as u32,
        out_cs: y.c_total as u32,
        out_co: y.c_off as u32,
        res_cs: r.c_total as u32,
        res_co: r.c_off as u32,
        eps: EPS,
        blocks: blocks as u32,
        groups: groups as u32,
        ..Default::default()
    };
    let views: Vec<View> = [x, y].into_iter().chain(res).collect();
    let v4 = vec4_constant(&views, c);
    let lanes = if v4 == 1.0 { 4 } else { 1 };
    // The default block leaves the constant unset: the same pipelines as before it existed.
    let bk: &[(&str, f64)] = if block == BLOCK {
        &[]
    } else {
        &[("NORM_BLOCK", block as f64)]
    };
    // The final node reads only the stats: four channels per invocation wherever c allows.
    let fl = if c.is_multiple_of(4) { 4 } else { 1 };
    if !producer {
        g.node(
            NodeDesc::new(
                format!("{name}.partial"),
                Kernel::NormPartial,
                &p,
                vec![x.t, gb, stats],
                Kernel::NormPartial.flat_dispatch(groups * blocks * c / lanes)?,
            )
            .with_constants(&[&[("V4", v4)], bk].concat()),
        )?;
    }
    g.node(
        NodeDesc::new(
            format!("{name}.final"),
            Kernel::NormFinal,
            &p,
            vec![x.t, gb, stats],
            Kernel::NormFinal.dispatch([groups * c / fl, 1, 1])?,
        )
        .with_constants(&[&[("V4", if fl == 4 { 1.0 } else { 0.0 })], bk].concat()),
    )?;
    Ok((p, stats, gb, v4))
}

/// CPU reference on dense `[groups * m, c]` rows, each run of m rows normalised by its own
/// statistics: the kernels' blocks, formulas and orders (f32).
pub fn cpu(
    x: &[f32],
    c: usize,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
    res: Option<&[f32]>,
) -> Vec<f32> {
    cpu_blocks(x, c, groups, gamma, beta, act, res, BLOCK)
}

/// [`cpu`] over blocks of `block` rows ([`Partials`]).
#[allow(clippy::too_many_arguments)]
pub fn cpu_blocks(
    x: &[f32],
    c: usize,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
    res: Option<&[f32]>,
    block: usize,
) -> Vec<f32> {
    let rows = x.len() / c;
    let m = rows / groups;
    assert_eq!(
        m * groups,
        rows,
        "{rows} rows do not split into {groups} groups"
    );
    let mut y = vec![0.0; x.len()];
    for g in 0..groups {
        let span = g * m * c..(g + 1) * m * c;
        let out = cpu_group(
            &x[span.clone()],
            c,
            gamma,
            beta,
            act,
            res.map(|r| &r[span.clone()]),
            block,
        );
        y[span].copy_from_slice(&out);
    }
    y
}

/// One group of [`cpu`].
fn cpu_group(
    x: &[f32],
    c: usize,
    gamma: &[f32],
    beta: &[f32],
    act: Act,
    res: Option<&[f32]>,
    block: usize,
) -> Vec<f32> {
    let m = x.len() / c;
    let mut y = vec![0.0; x.len()];
    for ch in 0..c {
        // (rows, mean, M2) per block, combined in block order.
        let mut acc: Option<(f32, f32, f32)> = None;
        for r0 in (0..m).step_by(block) {
            let rows = r0..(r0 + block).min(m);
            let nb = rows.len() as f32;
            let mut s = 0.0f32;
            for r in rows.clone() {
                s += x[r * c + ch];
            }
            let bmean = s / nb;
            let mut bm2 = 0.0f32;
            for r in rows {
                let d = x[r * c + ch] - bmean;
                bm2 = d.mul_add(d, bm2);
            }
            acc = Some(match acc {
                None => (nb, bmean, bm2),
                Some((n, mean, m2)) => {
                    let d = bmean - mean;
                    let nt = n + nb;
                    (
                        nt,
                        d.mul_add(nb / nt, mean),
                        m2 + bm2 + d * d * (n * nb / nt),
                    )
                }
            });
        }
        let (n, mean, m2) = acc.unwrap_or((1.0, 0.0, 0.0));
        let scale = gamma[ch] / (m2 / n + EPS).sqrt();
        let shift = (-mean).mul_add(scale, beta[ch]);
        for r in 0..m {
            let i = r * c + ch;
            let mut o = act.apply(x[i].mul_add(scale, shift));
            if let Some(res) = res {
                o += res[i];
            }
            y[i] = o;
        }
    }
    y
}
