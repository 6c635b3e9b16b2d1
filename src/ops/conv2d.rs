//! 2-D convolution (kernel 1..7, stride 1/2, any padding, dilation 1..4, groups incl.
//! depthwise) with fused bias, activation and residual: x `[n, ih, iw, cin]` (a channel view),
//! weight OIHW `[cout, cin/groups, kh, kw]`, bias `[cout]` -> y `[n, oh, ow, cout]` (a view).

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId, TensorId, groups};
use crate::gpu_params;
use crate::ops::norm::FrameStats;
use crate::ops::{Act, HostTensor, View};

gpu_params! {
    /// Mirrors `ConvParams` in conv2d.wgsl and gemm.wgsl.
    pub struct ConvParams {
        /// Batch.
        pub n: u32,
        /// Input height.
        pub ih: u32,
        /// Input width.
        pub iw: u32,
        /// Channel stride of the input view (its tensor's channels).
        pub in_cs: u32,
        /// First channel of the input view.
        pub in_co: u32,
        /// Output height.
        pub oh: u32,
        /// Output width.
        pub ow: u32,
        /// Channel stride of the output view.
        pub out_cs: u32,
        /// First channel of the output view.
        pub out_co: u32,
        /// Channel stride of the residual view (the output view's without a residual).
        pub res_cs: u32,
        /// First channel of the residual view.
        pub res_co: u32,
        /// Input channels per group.
        pub cin_g: u32,
        /// Output channels per group.
        pub cout_g: u32,
        /// Vec4 output channels per group after padding to a multiple of `TC4` (depthwise: of all
        /// channels); the repacked weights' row length in vec4s.
        pub cout_g4: u32,
        /// Groups (1 for the GEMM).
        pub groups: u32,
        /// Zero padding at the top and bottom (rows).
        pub pad_y: u32,
        /// Zero padding at the left and right (columns).
        pub pad_x: u32,
        /// Pixel tiles of `TP` per output row (GEMM register kernel: tiles of `TM` pixels over all
        /// `n * h * w` pixels).
        pub tiles_w: u32,
        /// Vec4 channel blocks of `TC4` per group (`cout_g4 / TC4`).
        pub cblocks: u32,
        /// Row tiles per image (`conv2d_slide`); 0 for the other kernels.
        pub tiles_h: u32,
        /// Dilation (`conv2d_slide`, which reads it here rather than as the `DIL` constant so
        /// that all dilations share one pipeline: each costs llvmpipe ~10 s to compile); 0 for
        /// the other kernels.
        pub dil: u32,
    }
}

/// Output rows per invocation of the depthwise sliding window on CPU adapters.
pub const DW_ROWS: usize = 4;

/// Register tile of one invocation: `tp` output pixels x `tc4` vec4 output channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tile {
    /// Output pixels per invocation (`TP`: 4, 8 or 16).
    pub tp: usize,
    /// Vec4 output channels per invocation (`TC4`: 1, 2 or 4).
    pub tc4: usize,
    /// Invocations per workgroup (`WG`).
    pub wg: usize,
    /// Output rows per invocation (`ROWS`, 1 ..= 4): depthwise sliding-window path only
    /// ([`Conv2d::dw_slides`]); 1 everywhere else.
    pub rows: usize,
}

/// Register tile of the sliding-window kernel `conv2d_slide` (dense 3x3, stride 1, vec4
/// input): `tp` output pixels of each of `rows` output rows x `tc4` vec4 output channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SlideTile {
    /// Output pixels per row (`TP`: 8 or 16).
    pub tp: usize,
    /// Output rows (`ROWS`: 1 ..= 4, `dil` apart); the rows share the loads of each tap's
    /// weights.
    pub rows: usize,
    /// Vec4 output channels per invocation (`TC4`: 1, 2 or 4).
    pub tc4: usize,
    /// Invocations per workgroup (`WG`).
    pub wg: usize,
}

impl SlideTile {
    /// The plain tile with the same channel block, for [`Conv2d::repack`] (the weight layout is
    /// the same as `conv2d`'s).
    pub fn tile(self) -> Tile {
        Tile {
            tp: self.tp,
            tc4: self.tc4,
            wg: self.wg,
            rows: 1,
        }
    }
}

/// The hyper-parameters of one convolution layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2d {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel height (1 ..= 7).
    pub kh: usize,
    /// Kernel width (1 ..= 7).
    pub kw: usize,
    /// Stride along both axes (1 ..= 4).
    pub stride: usize,
    /// Zero padding at the top and bottom (rows).
    pub pad_y: usize,
    /// Zero padding at the left and right (columns).
    pub pad_x: usize,
    /// Dilation along both axes (1 ..= 4).
    pub dil: usize,
    /// Groups; must divide `cin` and `cout` (`cin == cout == groups` is depthwise).
    pub groups: usize,
    /// Activation after the bias (before the residual add).
    pub act: Act,
}

impl Conv2d {
    /// A square `k x k` convolution with "same" padding for stride 1 (`dil * (k - 1) / 2`).
    pub fn new(cin: usize, cout: usize, k: usize) -> Self {
        Conv2d {
            cin,
            cout,
            kh: k,
            kw: k,
            stride: 1,
            pad_y: k / 2,
            pad_x: k / 2,
            dil: 1,
            groups: 1,
            act: Act::None,
        }
    }
    /// Sets the stride.
    pub fn stride(mut self, s: usize) -> Self {
        self.stride = s;
        self
    }
    /// Sets the dilation and the matching "same" padding `d * (k - 1) / 2` (overrides an earlier
    /// `padding`).
    pub fn dilation(mut self, d: usize) -> Self {
        self.dil = d;
        self.pad_y = d * (self.kh - 1) / 2;
        self.pad_x = d * (self.kw - 1) / 2;
        self
    }
    /// Sets the padding (rows, columns).
    pub fn padding(mut self, py: usize, px: usize) -> Self {
        self.pad_y = py;
        self.pad_x = px;
        self
    }
    /// Sets the groups.
    pub fn groups(mut self, g: usize) -> Self {
        self.groups = g;
        self
    }
    /// Sets the fused activation.
    pub fn act(mut self, a: Act) -> Self {
        self.act = a;
        self
    }

    /// Whether every group has one input and one output channel (groups == cin == cout > 1).
    pub fn is_depthwise(&self) -> bool {
        self.groups > 1 && self.groups == self.cin && self.groups == self.cout
    }

    /// Input channels per group.
    pub fn cin_g(&self) -> usize {
        self.cin / self.groups
    }
    /// Output channels per group.
    pub fn cout_g(&self) -> usize {
        self.cout / self.groups
    }

    /// OIHW weight shape.
    pub fn weight_shape(&self) -> [usize; 4] {
        [self.cout, self.cin_g(), self.kh, self.kw]
    }

    /// Checks groups, kernel size (1 ..= 7), stride and dilation (1 ..= 4); `Error::Param` named
    /// `conv2d`.
    pub fn validate(&self) -> Result<()> {
        let bad = |r: String| Err(Error::param("conv2d", r));
        if self.groups == 0
            || !self.cin.is_multiple_of(self.groups)
            || !self.cout.is_multiple_of(self.groups)
        {
            return bad(format!(
                "groups {} must divide cin {} and cout {}",
                self.groups, self.cin, self.cout
            ));
        }
        if !(1..=7).contains(&self.kh) || !(1..=7).contains(&self.kw) {
            return bad(format!("kernel {}x{} outside 1..7", self.kh, self.kw));
        }
        if !(1..=4).contains(&self.stride) || !(1..=4).contains(&self.dil) {
            return bad(format!(
                "stride {} / dilation {} outside 1..4",
                self.stride, self.dil
            ));
        }
        Ok(())
    }

    /// Output (height, width) on an `ih x iw` input; an error when the input is smaller than the
    /// dilated kernel plus padding.
    pub fn out_hw(&self, ih: usize, iw: usize) -> Result<(usize, usize)> {
        let ek_y = self.dil * (self.kh - 1) + 1;
        let ek_x = self.dil * (self.kw - 1) + 1;
        if ih + 2 * self.pad_y < ek_y || iw + 2 * self.pad_x < ek_x {
            return Err(Error::param(
                "conv2d",
                format!("input {ih}x{iw} smaller than the dilated kernel {ek_y}x{ek_x}"),
            ));
        }
        Ok((
            (ih + 2 * self.pad_y - ek_y) / self.stride + 1,
            (iw + 2 * self.pad_x - ek_x) / self.stride + 1,
        ))
    }

    /// Register tile for this layer: big tiles on CPU adapters (FMAs per load), small on GPUs.
    pub fn tile(&self, ow: usize, software: bool) -> Tile {
        let c4 = self.cout_g().div_ceil(4);
        // The kernels take TP in {4, 8, 16} and TC4 in {1, 2, 4}; depthwise uses TC4 = 1.
        let tc4 = if self.is_depthwise() {
            1
        } else {
            match c4 {
                1 => 1,
                2 => 2,
                _ => 4,
            }
        };
        if software {
            // 16 invocations per workgroup measured best on llvmpipe (8: 46 %, 16: 52 %, 32:
            // 48 % of the FMA peak for the 3x3 160 -> 64 conv, examples/tile_sweep.rs).
            // Depthwise takes 8 pixels: its sliding-window path (conv2d.wgsl) is written for 8.
            let tp = if self.is_depthwise() && ow > 4 {
                8
            } else if ow > 8 {
                16
            } else if ow > 4 {
                8
            } else {
                4
            };
            // Depthwise on its sliding window: 4 output rows share their overlapping input rows
            // and the weight loads (`ivmp bench kernels`, benches/RESULTS.md).
            let rows = if self.dw_slides(tp) { DW_ROWS } else { 1 };
            Tile {
                tp,
                tc4,
                wg: 16,
                rows,
            }
        } else {
            Tile {
                tp: 4,
                tc4: tc4.min(2),
                wg: 64,
                rows: 1,
            }
        }
    }

    /// Whether the depthwise sliding-window path (`conv2d_dw_slide`) computes this layer with
    /// `tp` pixels per row: depthwise, no dilation, KW 3 or 5, KH <= 5, stride <= 2, 8 pixels.
    /// Only this path takes [`Tile::rows`] > 1.
    pub fn dw_slides(&self, tp: usize) -> bool {
        self.is_depthwise()
            && self.dil == 1
            && (self.kw == 3 || self.kw == 5)
            && self.kh <= 5
            && self.stride <= 2
            && tp == 8
    }

    /// Whether `conv2d_slide` computes this layer: dense (not depthwise) 3x3, stride 1 (any
    /// dilation, padding, groups and view alignment).
    pub fn slides(&self) -> bool {
        self.kh == 3 && self.kw == 3 && self.stride == 1 && !self.is_depthwise()
    }

    /// The sliding-window tile for this layer on CPU adapters (measured, benches/RESULTS.md).
    pub fn slide_tile(&self) -> SlideTile {
        let t = self.tile(usize::MAX, true);
        SlideTile {
            tp: 16,
            rows: 4,
            tc4: t.tc4,
            wg: 16,
        }
    }

    /// Vec4 channel count per group after padding to a multiple of the tile.
    fn cout_g4(&self, tile: Tile) -> usize {
        let c = if self.is_depthwise() {
            self.cout
        } else {
            self.cout_g()
        };
        c.div_ceil(4).div_ceil(tile.tc4) * tile.tc4
    }

    /// Repacks OIHW weights and bias into the kernel's layout (dense: `[g][ky][kx][ci][cout_g4*4]`,
    /// depthwise: `[ky][kx][c4*4]`), zero-padded.
    pub fn repack(&self, w_oihw: &[f32], bias: &[f32], tile: Tile) -> (Vec<f32>, Vec<f32>) {
        let c4 = self.cout_g4(tile);
        let (kh, kw) = (self.kh, self.kw);
        if self.is_depthwise() {
            let mut w = vec![0f32; kh * kw * c4 * 4];
            for c in 0..self.cout {
                for ky in 0..kh {
                    for kx in 0..kw {
                        w[(ky * kw + kx) * c4 * 4 + c] = w_oihw[(c * kh + ky) * kw + kx];
                    }
                }
            }
            let mut b = vec![0f32; c4 * 4];
            b[..self.cout].copy_from_slice(bias);
            return (w, b);
        }
        let (cig, cog, g) = (self.cin_g(), self.cout_g(), self.groups);
        let mut w = vec![0f32; g * kh * kw * cig * c4 * 4];
        for gi in 0..g {
            for co in 0..cog {
                for ci in 0..cig {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let src = (((gi * cog + co) * cig + ci) * kh + ky) * kw + kx;
                            let dst = (((gi * kh + ky) * kw + kx) * cig + ci) * c4 * 4 + co;
                            w[dst] = w_oihw[src];
                        }
                    }
                }
            }
        }
        let mut b = vec![0f32; g * c4 * 4];
        for gi in 0..g {
            b[gi * c4 * 4..gi * c4 * 4 + cog].copy_from_slice(&bias[gi * cog..(gi + 1) * cog]);
        }
        (w, b)
    }

    /// Adds the layer to a graph with its weights as persistent tensors `{name}.weight` /
    /// `{name}.bias` (OIHW in, repacked here). Returns the node.
    #[allow(clippy::too_many_arguments)]
    pub fn add(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        x: View,
        w_oihw: &[f32],
        bias: &[f32],
        y: View,
        res: Option<View>,
    ) -> Result<NodeId> {
        self.check_weights(name, w_oihw, bias)?;
        if crate::ops::gemm::is_pointwise(self) {
            let v = crate::ops::gemm::GemmVariant::for_adapter(self.cout, g.software);
            return crate::ops::gemm::add(self, g, name, x, w_oihw, bias, y, res, v);
        }
        let (oh, ow) = self
            .out_hw(x.h, x.w)
            .map_err(|e| Error::node(name, e.to_string()))?;
        check_io(name, x, y, res, self.cin, self.cout, oh, ow)?;
        if g.software && self.slides() {
            let st = self.slide_tile();
            let (wt, bt) = self.persist_packed(g, name, w_oihw, bias, st.tile())?;
            return self.add_slide_packed(g, name, x, wt, bt, y, res, st);
        }
        let tile = self.tile(ow, g.software);
        let (wt, bt) = self.persist_packed(g, name, w_oihw, bias, tile)?;
        self.add_packed(g, name, x, wt, bt, y, res, tile)
    }

    /// The weights and bias repacked for `tile` as the persistent `{name}.weight` and
    /// `{name}.bias`.
    fn persist_packed(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        w_oihw: &[f32],
        bias: &[f32],
        tile: Tile,
    ) -> Result<(TensorId, TensorId)> {
        let (wp, bp) = self.repack(w_oihw, bias, tile);
        let wt = g.persistent(&format!("{name}.weight"), &[wp.len()], Some(&wp))?;
        let bt = g.persistent(&format!("{name}.bias"), &[bp.len()], Some(&bp))?;
        Ok((wt, bt))
    }

    /// The layer's own checks and its weight and bias lengths (OIHW).
    fn check_weights(&self, name: &str, w_oihw: &[f32], bias: &[f32]) -> Result<()> {
        self.validate()
            .map_err(|e| Error::node(name, e.to_string()))?;
        let ws = self.weight_shape();
        if w_oihw.len() != ws.iter().product::<usize>() {
            return Err(Error::Shape {
                tensor: format!("{name}.weight"),
                expected: ws.to_vec(),
                found: vec![w_oihw.len()],
            });
        }
        if bias.len() != self.cout {
            return Err(Error::Shape {
                tensor: format!("{name}.bias"),
                expected: vec![self.cout],
                found: vec![bias.len()],
            });
        }
        Ok(())
    }

    /// Whether [`Conv2d::add_prenormed`] takes this layer on `x`: a depthwise layer on the
    /// sliding window of CPU adapters, channels and the input view in whole vec4s.
    pub fn takes_prenormed(&self, x: View, software: bool) -> bool {
        let Ok((_, ow)) = self.out_hw(x.h, x.w) else {
            return false;
        };
        software
            && self.is_depthwise()
            && self.dw_slides(self.tile(ow, software).tp)
            && self.cout.is_multiple_of(4)
            && crate::ops::vec4_constant(&[x], self.cout) == 1.0
    }

    /// Like [`Conv2d::add`] for a depthwise layer whose input `x` is a conv's raw output with
    /// its per-frame BatchNorm still to apply: the kernel applies `act(x * scale + shift)` with
    /// `pre`'s statistics as it loads each value (padding stays zero), the expression of
    /// `norm_apply`, so the result has the bits of `ops::norm::add` then [`Conv2d::add`]
    /// without the normalised tensor's write and read. Requires [`Conv2d::takes_prenormed`].
    #[allow(clippy::too_many_arguments)]
    pub fn add_prenormed(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        x: View,
        pre: FrameStats,
        w_oihw: &[f32],
        bias: &[f32],
        y: View,
    ) -> Result<NodeId> {
        self.check_weights(name, w_oihw, bias)?;
        if !self.takes_prenormed(x, g.software) {
            return Err(Error::node(
                name,
                format!(
                    "cannot normalise its input on load: {self:?} on a {}x{}x{}x{} view needs \
                     the depthwise sliding window of a CPU adapter and whole vec4s of channels",
                    x.n, x.h, x.w, x.c
                ),
            ));
        }
        if (pre.c, pre.groups * pre.images) != (x.c, x.n) {
            return Err(Error::node(
                name,
                format!(
                    "statistics of {} channels x {} groups of {} images for a {}x{}x{}x{} input",
                    pre.c, pre.groups, pre.images, x.n, x.h, x.w, x.c
                ),
            ));
        }
        let (_, ow) = self
            .out_hw(x.h, x.w)
            .map_err(|e| Error::node(name, e.to_string()))?;
        let tile = self.tile(ow, g.software);
        let (wt, bt) = self.persist_packed(g, name, w_oihw, bias, tile)?;
        self.add_packed_impl(g, name, x, wt, bt, y, None, tile, Some(pre))
    }

    /// Adds the layer on the sliding-window kernel `conv2d_slide` with weights repacked for
    /// `tile.tile()`; the layer must [`Conv2d::slides`].
    #[allow(clippy::too_many_arguments)]
    pub fn add_slide_packed(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        x: View,
        wt: TensorId,
        bt: TensorId,
        y: View,
        res: Option<View>,
        tile: SlideTile,
    ) -> Result<NodeId> {
        if !self.slides() {
            return Err(Error::node(
                name,
                "conv2d_slide needs a dense 3x3 stride-1 conv",
            ));
        }
        if !matches!(tile.tp, 8 | 16)
            || !(1..=4).contains(&tile.rows)
            || !matches!(tile.tc4, 1 | 2 | 4)
        {
            return Err(Error::node(
                name,
                format!("unsupported slide tile {tile:?}"),
            ));
        }
        let (oh, ow) = self
            .out_hw(x.h, x.w)
            .map_err(|e| Error::node(name, e.to_string()))?;
        check_io(name, x, y, res, self.cin, self.cout, oh, ow)?;
        let c4 = self.cout_g4(tile.tile());
        let d = self.dil;
        // Groups of `tp * d` columns (`rows * d` rows), each split into d tiles of pixels d apart.
        let tiles_w = ow.div_ceil(tile.tp * d) * d;
        let tiles_h = oh.div_ceil(tile.rows * d) * d;
        let cblocks = c4 / tile.tc4;
        let r = res.unwrap_or(y);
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
            cin_g: self.cin_g() as u32,
            cout_g: self.cout_g() as u32,
            cout_g4: c4 as u32,
            groups: self.groups as u32,
            pad_y: self.pad_y as u32,
            pad_x: self.pad_x as u32,
            tiles_w: tiles_w as u32,
            cblocks: cblocks as u32,
            tiles_h: tiles_h as u32,
            dil: d as u32,
        };
        g.flops += 2 * self.macs(x.n, x.h, x.w);
        let node = NodeDesc::new(
            name,
            Kernel::Conv2dSlide,
            &p,
            vec![x.t, wt, bt, y.t, r.t],
            [
                groups(x.n * tiles_h * tiles_w, tile.wg),
                1,
                (self.groups * cblocks) as u32,
            ],
        )
        .with_constants(&[
            ("TP", tile.tp as f64),
            ("ROWS", tile.rows as f64),
            ("TC4", tile.tc4 as f64),
            ("KH", 3.0),
            ("ACT", self.act.code()),
            ("RES", if res.is_some() { 1.0 } else { 0.0 }),
            ("WG", tile.wg as f64),
            ("XV4", crate::ops::vec4_constant(&[x], self.cin_g())),
            (
                "YV4",
                crate::ops::vec4_constant(
                    &std::iter::once(y).chain(res).collect::<Vec<_>>(),
                    self.cout_g(),
                ),
            ),
        ]);
        g.node(node)
    }

    /// Like [`Conv2d::add`] with weights already repacked for `tile`.
    #[allow(clippy::too_many_arguments)]
    pub fn add_packed(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        x: View,
        wt: TensorId,
        bt: TensorId,
        y: View,
        res: Option<View>,
        tile: Tile,
    ) -> Result<NodeId> {
        self.add_packed_impl(g, name, x, wt, bt, y, res, tile, None)
    }

    /// [`Conv2d::add_packed`], with the input normalised on load when `pre` is given
    /// ([`Conv2d::add_prenormed`]: its stats tensor takes the residual's binding).
    #[allow(clippy::too_many_arguments)]
    fn add_packed_impl(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        x: View,
        wt: TensorId,
        bt: TensorId,
        y: View,
        res: Option<View>,
        tile: Tile,
        pre: Option<FrameStats>,
    ) -> Result<NodeId> {
        let (oh, ow) = self
            .out_hw(x.h, x.w)
            .map_err(|e| Error::node(name, e.to_string()))?;
        let c4 = self.cout_g4(tile);
        let tiles_w = ow.div_ceil(tile.tp);
        let cblocks = c4 / tile.tc4;
        let dw = self.is_depthwise();
        if tile.rows != 1 && !(self.dw_slides(tile.tp) && tile.rows <= 4) {
            return Err(Error::node(
                name,
                format!(
                    "tile rows {} need the depthwise sliding window (depthwise, dilation 1, KW 3 \
                     or 5, KH <= 5, stride <= 2, 8 pixels; rows 1 ..= 4), got {self:?} with {tile:?}",
                    tile.rows
                ),
            ));
        }
        // Row tiles per image: the depthwise kernel walks ROWS rows per invocation.
        let tiles_h = oh.div_ceil(tile.rows);
        let r = res.unwrap_or(y);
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
            cin_g: self.cin_g() as u32,
            cout_g: self.cout_g() as u32,
            cout_g4: c4 as u32,
            groups: self.groups as u32,
            pad_y: self.pad_y as u32,
            pad_x: self.pad_x as u32,
            tiles_w: tiles_w as u32,
            cblocks: cblocks as u32,
            tiles_h: if dw { tiles_h as u32 } else { 0 },
            dil: 0,
        };
        let zgroups = if dw { cblocks } else { self.groups * cblocks };
        g.flops += 2 * self.macs(x.n, x.h, x.w);
        let kernel = if dw {
            Kernel::Conv2dDepthwise
        } else {
            Kernel::Conv2d
        };
        let mut node = NodeDesc::new(
            name,
            kernel,
            &p,
            vec![x.t, wt, bt, y.t, pre.map_or(r.t, |s| s.stats)],
            [
                groups(x.n * if dw { tiles_h } else { oh } * tiles_w, tile.wg),
                1,
                zgroups as u32,
            ],
        )
        .with_constants(&[
            ("TP", tile.tp as f64),
            ("TC4", tile.tc4 as f64),
            ("KH", self.kh as f64),
            ("KW", self.kw as f64),
            ("STRIDE", self.stride as f64),
            ("DIL", self.dil as f64),
            ("ACT", self.act.code()),
            ("RES", if res.is_some() { 1.0 } else { 0.0 }),
            ("WG", tile.wg as f64),
            (
                "XV4",
                // Dense: taps start at whole vec4s when the per-group channels do too; depthwise:
                // every 4-channel block of the view is a whole vec4.
                crate::ops::vec4_constant(&[x], if dw { self.cout } else { self.cin_g() }),
            ),
            (
                "YV4",
                // Depthwise stores per 4-channel block of all `cout` channels.
                crate::ops::vec4_constant(
                    &std::iter::once(y).chain(res).collect::<Vec<_>>(),
                    if dw { self.cout } else { self.cout_g() },
                ),
            ),
        ]);
        if dw {
            // Only depthwise nodes carry it: the dense kernels' pipeline keys stay as they were.
            node.constants.push(("ROWS", tile.rows as f64));
        }
        if let Some(s) = pre {
            // Only prenormed nodes carry these: every other pipeline key stays as it was.
            node.constants.extend([
                ("PRE", 1.0),
                ("PRE_ACT", s.act.code()),
                ("PRE_SC", (s.scale_at / 4) as f64),
                ("PRE_SH", (s.shift_at() / 4) as f64),
                ("PRE_GS", (s.c / 4) as f64),
                ("PRE_IMGS", s.images as f64),
            ]);
        }
        g.node(node)
    }

    /// CPU reference: `act(conv(x, w) + b) + res`, weights OIHW, f64 accumulation.
    pub fn cpu(
        &self,
        x: &HostTensor,
        w_oihw: &[f32],
        bias: &[f32],
        res: Option<&HostTensor>,
    ) -> HostTensor {
        // A shape the GPU path refuses gives an empty reference (compared, it fails).
        let (oh, ow) = self.out_hw(x.h, x.w).unwrap_or((0, 0));
        let mut y = HostTensor::zeros(x.n, oh, ow, self.cout);
        let (cig, cog) = (self.cin_g(), self.cout_g());
        for n in 0..x.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    for co in 0..self.cout {
                        let gi = co / cog;
                        let mut s = bias[co] as f64;
                        for ky in 0..self.kh {
                            let iy =
                                (oy * self.stride + ky * self.dil) as isize - self.pad_y as isize;
                            if iy < 0 || iy >= x.h as isize {
                                continue;
                            }
                            for kx in 0..self.kw {
                                let ix = (ox * self.stride + kx * self.dil) as isize
                                    - self.pad_x as isize;
                                if ix < 0 || ix >= x.w as isize {
                                    continue;
                                }
                                for ci in 0..cig {
                                    let wv =
                                        w_oihw[((co * cig + ci) * self.kh + ky) * self.kw + kx];
                                    s += wv as f64
                                        * x.at(n, iy as usize, ix as usize, gi * cig + ci) as f64;
                                }
                            }
                        }
                        let mut v = self.act.apply(s as f32);
                        if let Some(r) = res {
                            v += r.at(n, oy, ox, co);
                        }
                        let i = y.idx(n, oy, ox, co);
                        y.data[i] = v;
                    }
                }
            }
        }
        y
    }

    /// Multiply-adds of one application on an `ih x iw` input of batch `n`.
    pub fn macs(&self, n: usize, ih: usize, iw: usize) -> u64 {
        let (oh, ow) = self.out_hw(ih, iw).unwrap_or((0, 0));
        (n * oh * ow * self.cout * self.cin_g() * self.kh * self.kw) as u64
    }
}

/// Checks the input/output/residual views of a conv-like node against its channels and size.
#[allow(clippy::too_many_arguments)]
pub(crate) fn check_io(
    name: &str,
    x: View,
    y: View,
    res: Option<View>,
    cin: usize,
    cout: usize,
    oh: usize,
    ow: usize,
) -> Result<()> {
    if x.c != cin {
        return Err(Error::node(
            name,
            format!("input has {} channels, layer takes {cin}", x.c),
        ));
    }
    for (what, v) in [("output", Some(y)), ("residual", res)] {
        let Some(v) = v else { continue };
        if (v.n, v.h, v.w, v.c) != (x.n, oh, ow, cout) {
            return Err(Error::node(
                name,
                format!(
                    "{what} view is [{}, {}, {}, {}], expected [{}, {oh}, {ow}, {cout}]",
                    v.n, v.h, v.w, v.c, x.n
                ),
            ));
        }
    }
    Ok(())
}
