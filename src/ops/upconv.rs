//! Bilinear 2x upsampling fused into the 3x3 convolution after it: x `[n, h, w, cin]` (a
//! view) -> `conv(up2x(x))` = y `[n, 2h, 2w, cout]` (a view), weight OIHW `[cout, cin, 3, 3]`,
//! bias `[cout]`, stride 1, padding 1, one group, fused activation and residual
//! (`conv2d_up` in conv2d_up.wgsl; the upsampling is [`Resample::Up2x`]'s).
//!
//! U's tail (`model::net`) runs an upsampling and then a 3x3 conv at the output resolution; on
//! CPU adapters this kernel replaces the pair: the upsampled tensor is formed in registers and
//! never stored (measured, benches/RESULTS.md). [`add_tail`] also applies the 1x1 8 -> 8 conv
//! that ends the tail to the tile in registers (y `[n, 2h, 2w, 8]`, post weight `[8, 8, 1, 1]`),
//! and with `down` also writes y's 2x2 means (`[n, h, w, 8]`, [`Resample::Down2x`]'s bits) for
//! the next BEV step.

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, groups};
use crate::ops::conv2d::{Conv2d, ConvParams, Tile, check_io};
use crate::ops::resample::Resample;
use crate::ops::{Act, HostTensor, View, vec4_constant};

/// Output pixels per invocation along a row (the kernel's `TP`; conv2d_slide.wgsl's tile code).
const TP: usize = 16;
/// Output rows per invocation (fixed in the kernel).
const ROWS: usize = 4;
/// Invocations per workgroup (as `conv2d_slide`).
const WG: usize = 16;

/// Whether `conv2d_up` computes `conv(up2x(x))` for this layer: a dense 3x3 conv, stride 1,
/// padding 1, dilation 1, one group.
pub fn applies(c: &Conv2d) -> bool {
    c.kh == 3
        && c.kw == 3
        && c.stride == 1
        && c.dil == 1
        && c.pad_y == 1
        && c.pad_x == 1
        && c.groups == 1
}

/// The register tile: 16 pixels x `tc4` vec4 output channels, as the conv's own CPU tile.
fn tile(c: &Conv2d) -> Tile {
    Tile {
        tp: TP,
        tc4: c.tile(usize::MAX, true).tc4,
        wg: WG,
        rows: 1,
    }
}

/// Adds `y = act(conv(up2x(x)) + b) [+ res]` as one node, weights as persistent tensors
/// `{name}.weight` / `{name}.bias` (OIHW in, repacked as [`Conv2d::repack`]). `y` (and `res`)
/// must be `[x.n, 2 x.h, 2 x.w, c.cout]`.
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
) -> Result<NodeId> {
    add_impl(c, g, name, x, w_oihw, bias, None, y, res, None)
}

/// The output channels [`add_tail`] takes (the BEV maps' `S_CHANNELS`).
pub const TAIL_CHANNELS: usize = 8;

/// Whether [`add_tail`] fuses this pair: `c` as [`applies`] with [`TAIL_CHANNELS`] outputs,
/// then a 1x1 conv [`TAIL_CHANNELS`] -> [`TAIL_CHANNELS`] without activation.
pub fn applies_tail(c: &Conv2d, post: &Conv2d) -> bool {
    applies(c)
        && c.cout == TAIL_CHANNELS
        && crate::ops::gemm::is_pointwise(post)
        && post.cin == TAIL_CHANNELS
        && post.cout == TAIL_CHANNELS
        && post.act == Act::None
}

/// Whether [`add_tail`] can also write y's 2x2 mean into `down`: `down` is `[y.n, y.h / 2,
/// y.w / 2, 8]` of whole vec4s, and y is whole 16 x 4 tiles of whole vec4s (the paper
/// config's 200 x 200 maps are not: their means stay a `Resample::Down2x` node).
pub fn down_applies(y: View, res: Option<View>, down: View) -> bool {
    (down.n, 2 * down.h, 2 * down.w, down.c) == (y.n, y.h, y.w, TAIL_CHANNELS)
        && vec4_constant(&[down], TAIL_CHANNELS) == 1.0
        && vec4_constant(&std::iter::once(y).chain(res).collect::<Vec<_>>(), y.c) == 1.0
        && y.w.is_multiple_of(TP)
        && y.h.is_multiple_of(ROWS)
}

/// U's tail as one node: `y = W2 act(conv(up2x(x)) + b) + b2 [+ res]`, the 1x1 conv `post`
/// (weight `[8, 8, 1, 1]`, bias `[8]`) applied in registers, so the conv's output is never
/// stored. Shapes as [`add`] with `c.cout` = 8. With `down` (`[n, h, w, 8]`, whole vec4s;
/// y whole tiles: 2w a multiple of 16, 2h of 4, whole vec4s) the node also writes
/// `Resample::Down2x` of y there, bit for bit, so no pass reads y back for it.
#[allow(clippy::too_many_arguments)]
pub fn add_tail(
    c: &Conv2d,
    post: &Conv2d,
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    (w_oihw, bias): (&[f32], &[f32]),
    (w2, b2): (&[f32], &[f32]),
    y: View,
    res: Option<View>,
    down: Option<View>,
) -> Result<NodeId> {
    if !applies_tail(c, post) {
        return Err(Error::node(
            name,
            format!(
                "fused tail needs a 3x3 conv to 8 channels and a 1x1 8 -> 8 conv without activation: {c:?}, {post:?}"
            ),
        ));
    }
    let n = TAIL_CHANNELS;
    if w2.len() != n * n || b2.len() != n {
        return Err(Error::Shape {
            tensor: format!("{name}.post.weight"),
            expected: post.weight_shape().to_vec(),
            found: vec![w2.len()],
        });
    }
    add_impl(c, g, name, x, w_oihw, bias, Some((w2, b2)), y, res, down)
}

/// The post conv's parameters after the conv's 2 bias vec4s (conv2d_up.wgsl's `load_post`):
/// vec4 2 + 2k + h = W2[4h .. 4h + 4][k], then b2.
fn pack_post(w2: &[f32], b2: &[f32]) -> Vec<f32> {
    let n = TAIL_CHANNELS;
    let mut v = Vec::with_capacity(n * n + n);
    for k in 0..n {
        for o in 0..n {
            v.push(w2[o * n + k]);
        }
    }
    v.extend_from_slice(b2);
    v
}

#[allow(clippy::too_many_arguments)]
fn add_impl(
    c: &Conv2d,
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    w_oihw: &[f32],
    bias: &[f32],
    post: Option<(&[f32], &[f32])>,
    y: View,
    res: Option<View>,
    down: Option<View>,
) -> Result<NodeId> {
    if !applies(c) {
        return Err(Error::node(
            name,
            format!("upsample + conv needs a 3x3, stride-1, padding-1, one-group conv: {c:?}"),
        ));
    }
    c.validate().map_err(|e| Error::node(name, e.to_string()))?;
    if w_oihw.len() != c.cin * c.cout * 9 || bias.len() != c.cout {
        return Err(Error::Shape {
            tensor: format!("{name}.weight"),
            expected: c.weight_shape().to_vec(),
            found: vec![w_oihw.len()],
        });
    }
    let (oh, ow) = Resample::Up2x.out_hw(x.h, x.w);
    check_io(name, x, y, res, c.cin, c.cout, oh, ow)?;
    let t = tile(c);
    let (wp, mut bp) = c.repack(w_oihw, bias, t);
    if let Some((w2, b2)) = post {
        // One channel block of two vec4s: the post parameters start at vec4 2.
        debug_assert_eq!((bp.len(), t.tc4), (8, 2));
        bp.extend(pack_post(w2, b2));
    }
    let c4 = wp.len() / 4 / (9 * c.cin);
    let wt = g.persistent(&format!("{name}.weight"), &[wp.len()], Some(&wp))?;
    let bt = g.persistent(&format!("{name}.bias"), &[bp.len()], Some(&bp))?;
    let r = res.unwrap_or(y);
    let yv4 = vec4_constant(&std::iter::once(y).chain(res).collect::<Vec<_>>(), c.cout);
    if let Some(d) = down.filter(|&d| !down_applies(y, res, d)) {
        return Err(Error::node(
            name,
            format!(
                "the fused 2x2 mean needs a view [{}, {}, {}, {TAIL_CHANNELS}] of whole vec4s (got {}x{}x{}x{}, channels {} of {}) and outputs of whole 16 x 4 tiles and vec4s ({oh}x{ow})",
                x.n, x.h, x.w, d.n, d.h, d.w, d.c, d.c_off, d.c_total
            ),
        ));
    }
    let (tiles_w, tiles_h) = (ow.div_ceil(TP), oh.div_ceil(ROWS));
    let p = ConvParams {
        n: x.n as u32,
        ih: x.h as u32,
        iw: x.w as u32,
        in_cs: x.c_total as u32,
        in_co: x.c_off as u32,
        oh: oh as u32,
        ow: ow as u32,
        out_cs: y.c_total as u32,
        out_co: y.c_off as u32,
        res_cs: r.c_total as u32,
        res_co: r.c_off as u32,
        cin_g: c.cin as u32,
        cout_g: c.cout as u32,
        cout_g4: c4 as u32,
        groups: 1,
        pad_y: 1,
        pad_x: 1,
        tiles_w: tiles_w as u32,
        cblocks: (c4 / t.tc4) as u32,
        tiles_h: tiles_h as u32,
        dil: 0,
    };
    // The conv's multiply-adds at the output resolution (the upsampling counts none, as
    // `Resample`).
    g.flops += 2 * c.macs(x.n, oh, ow);
    if post.is_some() {
        g.flops += 2 * (x.n * oh * ow * TAIL_CHANNELS * TAIL_CHANNELS) as u64;
    }
    let node = NodeDesc::new(
        name,
        Kernel::Conv2dUp,
        &p,
        // Without `down` the slot binds y (unread).
        vec![x.t, wt, bt, y.t, r.t, down.map_or(y.t, |d| d.t)],
        [groups(x.n * tiles_h * tiles_w, WG), 1, (c4 / t.tc4) as u32],
    )
    .with_constants(&{
        let mut k = vec![
            ("TP", TP as f64),
            ("TC4", t.tc4 as f64),
            ("ACT", c.act.code()),
            ("RES", if res.is_some() { 1.0 } else { 0.0 }),
            ("WG", WG as f64),
            ("POST", if post.is_some() { 1.0 } else { 0.0 }),
            ("XV4", vec4_constant(&[x], c.cin)),
            ("YV4", yv4),
        ];
        if let Some(d) = down {
            k.extend([
                ("DOWN", 1.0),
                ("DN_CS", d.c_total as f64),
                ("DN_CO", d.c_off as f64),
            ]);
        }
        k
    });
    g.node(node)
}

/// CPU reference: the upsampling's reference, then the conv's (f64 accumulation).
pub fn cpu(
    c: &Conv2d,
    x: &HostTensor,
    w_oihw: &[f32],
    bias: &[f32],
    res: Option<&HostTensor>,
) -> HostTensor {
    c.cpu(&Resample::Up2x.cpu(x), w_oihw, bias, res)
}

/// CPU reference of [`add_tail`]: [`cpu`] without the residual, then the 1x1 conv's reference
/// with it.
#[allow(clippy::too_many_arguments)]
pub fn cpu_tail(
    c: &Conv2d,
    post: &Conv2d,
    x: &HostTensor,
    (w_oihw, bias): (&[f32], &[f32]),
    (w2, b2): (&[f32], &[f32]),
    res: Option<&HostTensor>,
) -> HostTensor {
    post.cpu(&cpu(c, x, w_oihw, bias, None), w2, b2, res)
}
