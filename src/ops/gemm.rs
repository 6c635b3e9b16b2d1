//! 1x1 convolution as a GEMM over pixels: x `[n, h, w, cin]` (view) x W `[cin, cout]` + b ->
//! y `[n, h, w, cout]` (view). Two kernels: a register-tiled one for CPU adapters and a
//! workgroup-memory tiled one for GPUs; `Conv2d` layers with k = 1, stride 1, no padding and one
//! group are routed here. [`add_gated`] also scales x per (image, channel) by an SE gate
//! `[n, cin]` as it loads it (the backbone's project convs on CPU adapters);
//! [`add_with_partials`] also writes a frame norm's block partials of y (`[tiles][cout]`
//! (mean, M2) pairs) so that the norm needs no pass over y for its statistics.

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId, groups};
use crate::ops::conv2d::{Conv2d, ConvParams, Tile, check_io};
use crate::ops::norm::ProducerPartials;
use crate::ops::{View, vec4_constant};

/// Which GEMM kernel to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmVariant {
    /// `tm` rows x `tc4` vec4 columns per invocation, no workgroup memory.
    Register {
        /// Pixel rows per invocation (`TM`).
        tm: usize,
        /// Vec4 output-channel columns per invocation (`TC4`: 1, 2 or 4).
        tc4: usize,
    },
    /// 64x64 workgroup tile staged in workgroup memory.
    Workgroup,
}

impl GemmVariant {
    /// The default for an adapter: register tiles on CPU adapters (measured), workgroup tiles
    /// on GPUs.
    pub fn for_adapter(cout: usize, software: bool) -> Self {
        if software {
            GemmVariant::Register {
                tm: 16,
                tc4: match cout.div_ceil(4) {
                    1 => 1,
                    2 => 2,
                    _ => 4,
                },
            }
        } else {
            GemmVariant::Workgroup
        }
    }
}

/// True when `c` is a plain 1x1 convolution that the GEMM kernels compute.
pub fn is_pointwise(c: &Conv2d) -> bool {
    c.kh == 1 && c.kw == 1 && c.stride == 1 && c.pad_x == 0 && c.pad_y == 0 && c.groups == 1
}

/// Adds a pointwise convolution as a GEMM node; weights OIHW `[cout, cin, 1, 1]`.
#[allow(clippy::too_many_arguments)]
pub fn add(
    c: &Conv2d,
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    w_oihw: &[f32],
    bias: &[f32],
    y: View,
    res: Option<View>,
    variant: GemmVariant,
) -> Result<NodeId> {
    add_impl(c, g, name, x, w_oihw, bias, y, res, variant, None, None)
}

/// Whether [`add_with_partials`] applies: the register kernel with 16-row tiles, a plain GEMM
/// (no activation), whole vec4 outputs, and every group of `groups` (frames) whole tiles.
pub fn writes_partials(c: &Conv2d, y: View, groups: usize, variant: GemmVariant) -> bool {
    match variant {
        GemmVariant::Register { tm, .. } => {
            tm == 16
                && is_pointwise(c)
                && c.act == crate::ops::Act::None
                && vec4_constant(&[y], c.cout) == 1.0
                && groups > 0
                && y.n.is_multiple_of(groups)
                && (y.n / groups * y.h * y.w).is_multiple_of(tm)
        }
        GemmVariant::Workgroup => false,
    }
}

/// [`add`] (no residual) that also writes the frame norm's block partials of `y` into
/// `pp` (`norm::producer_partials` with blocks of the tile's 16 rows): the norm's statistics
/// then skip the pass that reads `y` again (`norm::Partials::Producer`). The partials have the
/// bits a `norm_partial` node over the same blocks computes. Requires [`writes_partials`].
#[allow(clippy::too_many_arguments)]
pub fn add_with_partials(
    c: &Conv2d,
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    w_oihw: &[f32],
    bias: &[f32],
    y: View,
    variant: GemmVariant,
    pp: ProducerPartials,
) -> Result<NodeId> {
    add_impl(
        c,
        g,
        name,
        x,
        w_oihw,
        bias,
        y,
        None,
        variant,
        None,
        Some(pp),
    )
}

/// Adds the squeeze node that writes SE's gate `[n, cin]` into the given tensor ([`add_gated`]).
pub type Squeeze<'a> = Box<dyn FnOnce(&mut GraphBuilder, TensorId) -> Result<()> + 'a>;

/// Whether [`add_gated`] can fuse an SE gate into this GEMM: the register kernel, vec4 input
/// loads (`cin` and the view's stride and offset multiples of 4) and images of whole tiles.
pub fn gate_applies(c: &Conv2d, x: View, variant: GemmVariant) -> bool {
    match variant {
        GemmVariant::Register { tm, .. } => {
            is_pointwise(c) && vec4_constant(&[x], c.cin) == 1.0 && (x.h * x.w).is_multiple_of(tm)
        }
        GemmVariant::Workgroup => false,
    }
}

/// `y = W (x * s) + b [+ res]` with SE's per-(image, channel) gate `s` applied as x is loaded:
/// SE's scale node and its output tensor disappear. `squeeze` adds the node that writes `s`
/// `[x.n, cin]` into the tensor it is given (a slice of this node's bias buffer), before this
/// node. Requires [`gate_applies`]; with `partials` (and no `res`), also [`writes_partials`], as
/// [`add_with_partials`].
#[allow(clippy::too_many_arguments)]
pub fn add_gated(
    c: &Conv2d,
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    w_oihw: &[f32],
    bias: &[f32],
    y: View,
    res: Option<View>,
    variant: GemmVariant,
    squeeze: Squeeze<'_>,
    partials: Option<ProducerPartials>,
) -> Result<NodeId> {
    if !gate_applies(c, x, variant) {
        return Err(Error::node(
            name,
            format!(
                "an SE gate fuses only into the register GEMM with vec4 input loads and images of whole tiles ({c:?}, {}x{}, {variant:?})",
                x.h, x.w
            ),
        ));
    }
    add_impl(
        c,
        g,
        name,
        x,
        w_oihw,
        bias,
        y,
        res,
        variant,
        Some(squeeze),
        partials,
    )
}

#[allow(clippy::too_many_arguments)]
fn add_impl(
    c: &Conv2d,
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    w_oihw: &[f32],
    bias: &[f32],
    y: View,
    res: Option<View>,
    variant: GemmVariant,
    squeeze: Option<Squeeze<'_>>,
    partials: Option<ProducerPartials>,
) -> Result<NodeId> {
    if !is_pointwise(c) {
        return Err(Error::node(
            name,
            "GEMM path needs a 1x1, stride-1, unpadded, ungrouped conv",
        ));
    }
    if w_oihw.len() != c.cin * c.cout || bias.len() != c.cout {
        return Err(Error::Shape {
            tensor: format!("{name}.weight"),
            expected: vec![c.cout, c.cin, 1, 1],
            found: vec![w_oihw.len()],
        });
    }
    check_io(name, x, y, res, c.cin, c.cout, x.h, x.w)?;
    let tc4 = match variant {
        GemmVariant::Register { tc4, .. } => tc4,
        GemmVariant::Workgroup => 1,
    };
    let tile = Tile {
        tp: 1,
        tc4,
        wg: 8,
        rows: 1,
    };
    if let Some(pp) = partials {
        let fits = res.is_none()
            && writes_partials(c, y, pp.groups, variant)
            && pp.block == 16
            && pp.c == c.cout
            && pp.groups * pp.m == y.n * y.h * y.w;
        if !fits {
            return Err(Error::node(
                name,
                format!(
                    "the frame norm's partials fuse only into a register GEMM of 16-row tiles without activation or residual, whole vec4 outputs and groups of whole tiles matching the partials ({c:?}, output {}x{}x{}x{}, {variant:?}, partials {pp:?}, residual {})",
                    y.n,
                    y.h,
                    y.w,
                    y.c,
                    res.is_some()
                ),
            ));
        }
    }
    let (wp, bp) = c.repack(w_oihw, bias, tile);
    let c4 = wp.len() / 4 / c.cin;
    let wt = g.persistent(&format!("{name}.weight"), &[wp.len()], Some(&wp))?;
    let gated = squeeze.is_some();
    // The gate starts at the first aligned element after the bias (an alias must be aligned).
    let align = if g.storage_align == 0 {
        256
    } else {
        g.storage_align
    } as usize
        / 4;
    let goff = bp.len().div_ceil(align) * align;
    let bt = if let Some(sq) = squeeze {
        let mut data = bp.clone();
        data.resize(goff + x.n * c.cin, 0.0);
        let bt = g.persistent(&format!("{name}.bias"), &[data.len()], Some(&data))?;
        let s = g.alias(&format!("{name}.gate"), bt, goff, &[x.n, c.cin])?;
        sq(g, s)?;
        bt
    } else {
        g.persistent(&format!("{name}.bias"), &[bp.len()], Some(&bp))?
    };
    let r = res.unwrap_or(y);
    let m = x.n * x.h * x.w;
    let mut p = ConvParams {
        n: x.n as u32,
        ih: x.h as u32,
        iw: x.w as u32,
        in_cs: x.c_total as u32,
        in_co: x.c_off as u32,
        oh: x.h as u32,
        ow: x.w as u32,
        out_cs: y.c_total as u32,
        out_co: y.c_off as u32,
        res_cs: r.c_total as u32,
        res_co: r.c_off as u32,
        cin_g: c.cin as u32,
        cout_g: c.cout as u32,
        cout_g4: c4 as u32,
        groups: 1,
        ..Default::default()
    };
    let resc = if res.is_some() { 1.0 } else { 0.0 };
    g.flops += 2 * (m * c.cin * c.cout) as u64;
    let node = match variant {
        GemmVariant::Register { tm, tc4 } => {
            let tiles = m.div_ceil(tm);
            p.tiles_w = tiles as u32;
            p.cblocks = (c4 / tc4) as u32;
            let wg = 16;
            let xv4 = vec4_constant(&[x], c.cin);
            // The input rows from the graph's staging texture where the loads are whole vec4s
            // and the tensor fits the adapter's texture height; the weights' texture marks
            // the slot unused otherwise.
            let xtex = xv4 == 1.0 && g.texture_rows(x.t) <= g.max_texture_rows();
            let xt = if xtex { x.t } else { wt };
            let mut k = vec![
                ("TM", tm as f64),
                ("TC4", tc4 as f64),
                ("ACT", c.act.code()),
                ("RES", resc),
                ("WG", wg as f64),
                ("XV4", xv4),
                ("XTEX", if xtex { 1.0 } else { 0.0 }),
                (
                    "YV4",
                    vec4_constant(&std::iter::once(y).chain(res).collect::<Vec<_>>(), c.cout),
                ),
            ];
            if gated {
                // Ungated nodes leave GATE and GOFF at their defaults: the same pipelines.
                k.extend([("GATE", 1.0), ("GOFF", (goff / 4) as f64)]);
            }
            // Without partials the slot binds y (unread): the same pipelines as before STATS.
            let st = match partials {
                Some(pp) => {
                    k.push(("STATS", 1.0));
                    pp.stats
                }
                None => y.t,
            };
            NodeDesc::new(
                name,
                Kernel::GemmReg,
                &p,
                vec![x.t, wt, bt, y.t, r.t, xt, st],
                [groups(tiles, wg), 1, (c4 / tc4) as u32],
            )
            .with_constants(&k)
        }
        GemmVariant::Workgroup => NodeDesc::new(
            name,
            Kernel::GemmWg,
            &p,
            vec![x.t, wt, bt, y.t, r.t, wt],
            [groups(m, 64), groups(c4, 16), 1],
        )
        .with_constants(&[("ACT", c.act.code()), ("RES", resc)]),
    };
    g.node(node)
}
