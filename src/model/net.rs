//! The IVMP networks as frame graphs (see `arch.rs` for the data flow). Streaming mode lifts
//! only the six new images per frame and keeps the four older BEV maps in a ring buffer; full
//! mode recomputes all five frames (30 images) every call. Both produce S (logits) and M
//! `[11, X, Y, 8]`, and the IL variant also the trajectory `[10, 6]`.

use crate::error::{Error, Result};
use crate::geometry::Se2;
use crate::geometry::frustum::PillarIndex;
use crate::geometry::rig::Rig;
use crate::gpu::{BuildOptions, DType, Gpu, Graph, GraphBuilder, NodeId, TensorId};
use crate::model::arch::{Arch, PLAN_STEPS, S_CHANNELS, STATE, Variant};
use crate::model::config::{CAMERAS, CLASSES, FUTURE_MAPS, PAST_FRAMES};
use crate::model::temporal::Temporal;
use crate::model::weights::{ConvNorm, Weights};
use crate::ops::conv2d::Conv2d;
use crate::ops::gemm::{self, GemmVariant};
use crate::ops::map_pack::{PackShape, PackedMaps};
use crate::ops::norm;
use crate::ops::preprocess::{self, Crop, PreprocessParams};
use crate::ops::resample::Resample;
use crate::ops::se::{self, SeWeights};
use crate::ops::softmax::{self, SoftmaxParams};
use crate::ops::splat::{self, FeatLayout, SplatHandles, SplatMode};
use crate::ops::warp::{self, WarpParams};
use crate::ops::{Act, View, upconv};

/// How the network gets the five frames it fuses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Six new images per frame; older BEV maps from the ring buffer.
    Streaming,
    /// All five frames recomputed per call.
    Full,
}

/// Where the teacher's optical flow comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FlowSource {
    /// `FrameInput::flow` from the host (ground truth in the synthetic world, or any estimator).
    Host,
    /// The WGSL coarse-to-fine Lucas-Kanade estimator between the previous and the current
    /// frame's preprocessed images (streaming only; the first frame after a reset compares
    /// against the previous sequence's last images, or zeros).
    Estimator(crate::ops::flow::FlowEstimator),
}

impl FlowSource {
    /// What the deployed engine gives `variant`: the teacher its WGSL estimator's flow; the
    /// other variants take no flow (`Host` is then never read).
    pub fn deployed(variant: Variant) -> FlowSource {
        if variant.has_flow() {
            FlowSource::Estimator(crate::ops::flow::FlowEstimator::default())
        } else {
            FlowSource::Host
        }
    }
}

/// One frame of camera input: six RGB8 images of `width x height` (camera order of the rig).
pub struct FrameInput<'a> {
    /// The six RGB8 images (`width * height * 3` bytes each), rig camera order.
    pub images: [&'a [u8]; CAMERAS],
    /// Image width (pixels): the source size the graph was built for.
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// Ego pose in the world (SE(2)) at this frame.
    pub pose: Se2,
    /// Teacher only: optical flow t-1 -> t per camera, `[6, H, W, 2]` at network resolution.
    pub flow: Option<&'a [f32]>,
}

/// Adds convolution layers with weights looked up by schema name.
struct Builder<'a> {
    g: &'a mut GraphBuilder,
    w: &'a Weights,
}

impl Builder<'_> {
    fn tensor(&mut self, name: &str, shape: [usize; 4]) -> Result<View> {
        let t = self.g.transient(name, &shape)?;
        View::of(self.g, t)
    }

    /// Conv named `name` in the schema (node `node`) finished as `norm` says; a frame norm
    /// normalises each six images of `y` by their statistics (`{node}.bn`).
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &mut self,
        node: &str,
        name: &str,
        spec: Conv2d,
        norm: ConvNorm,
        x: View,
        y: View,
        res: Option<View>,
    ) -> Result<()> {
        let cw = self.w.conv_for(name, norm)?;
        match cw.frame_bn {
            None => {
                spec.add(self.g, node, x, &cw.w, &cw.b, y, res)?;
                Ok(())
            }
            Some((gamma, beta)) => {
                let partials = self.conv_normed(node, spec.act(Act::None), x, &cw.w, &cw.b, y)?;
                self.frame_norm(node, y, &gamma, &beta, spec.act, res, partials)
            }
        }
    }

    /// The conv of a layer with a frame norm, `spec` without activation: a pointwise one on a
    /// CPU adapter as the register GEMM that writes the norm's block partials too (no
    /// `{node}.bn.partial` pass reading `y` again); otherwise the conv alone, the partials
    /// left to the norm's own node.
    fn conv_normed(
        &mut self,
        node: &str,
        spec: Conv2d,
        x: View,
        w: &[f32],
        b: &[f32],
        y: View,
    ) -> Result<norm::Partials> {
        let groups = self.frames_of(node, y)?;
        let variant = GemmVariant::for_adapter(spec.cout, self.g.software);
        if self.g.software && gemm::writes_partials(&spec, y, groups, variant) {
            let pp = norm::producer_partials(self.g, &format!("{node}.bn"), y, groups, 16)?;
            gemm::add_with_partials(&spec, self.g, node, x, w, b, y, variant, pp)?;
            return Ok(norm::Partials::Producer(pp));
        }
        spec.add(self.g, node, x, w, b, y, None)?;
        Ok(norm::Partials::Node { block: norm::BLOCK })
    }

    /// [`Builder::conv`] without the frame norm's apply: where `name` has a frame BN, its
    /// statistics of `y` for a consumer that normalises on load (`Conv2d::add_prenormed`);
    /// otherwise the conv finished as [`Builder::conv`] does, and `None`.
    fn conv_stats(
        &mut self,
        node: &str,
        spec: Conv2d,
        norm: ConvNorm,
        x: View,
        y: View,
    ) -> Result<Option<norm::FrameStats>> {
        let cw = self.w.conv_for(node, norm)?;
        let Some((gamma, beta)) = cw.frame_bn else {
            spec.add(self.g, node, x, &cw.w, &cw.b, y, None)?;
            return Ok(None);
        };
        let partials = self.conv_normed(node, spec.act(Act::None), x, &cw.w, &cw.b, y)?;
        let groups = self.frames_of(node, y)?;
        let st = norm::add_stats_with(
            self.g,
            &format!("{node}.bn"),
            y,
            groups,
            &gamma,
            &beta,
            spec.act,
            partials,
        )?;
        Ok(Some(st))
    }

    /// [`Builder::conv`] of a depthwise layer whose input `x` is normalised on load with `pre`.
    fn conv_prenormed(
        &mut self,
        node: &str,
        spec: Conv2d,
        norm: ConvNorm,
        x: View,
        pre: norm::FrameStats,
        y: View,
    ) -> Result<()> {
        let cw = self.w.conv_for(node, norm)?;
        match cw.frame_bn {
            None => {
                spec.add_prenormed(self.g, node, x, pre, &cw.w, &cw.b, y)?;
                Ok(())
            }
            Some((gamma, beta)) => {
                spec.act(Act::None)
                    .add_prenormed(self.g, node, x, pre, &cw.w, &cw.b, y)?;
                let partials = norm::Partials::Node { block: norm::BLOCK };
                self.frame_norm(node, y, &gamma, &beta, spec.act, None, partials)
            }
        }
    }

    /// Frames of six images in `y` (the frame norm's groups).
    fn frames_of(&self, node: &str, y: View) -> Result<usize> {
        if !y.n.is_multiple_of(CAMERAS) {
            return Err(Error::node(
                node,
                format!("{} images are not whole frames of {CAMERAS}", y.n),
            ));
        }
        Ok(y.n / CAMERAS)
    }

    /// `y = act(BN_frame(y)) [+ res]` in place, each frame's six images by their statistics,
    /// the block partials from `partials`.
    #[allow(clippy::too_many_arguments)]
    fn frame_norm(
        &mut self,
        node: &str,
        y: View,
        gamma: &[f32],
        beta: &[f32],
        act: Act,
        res: Option<View>,
        partials: norm::Partials,
    ) -> Result<()> {
        let groups = self.frames_of(node, y)?;
        let name = format!("{node}.bn");
        norm::add_with(self.g, &name, y, groups, gamma, beta, act, y, res, partials)?;
        Ok(())
    }

    /// The image backbone on `x` `[n, H, W, 3]`; the head writes channels [0, D + C) of `feat`.
    fn backbone(&mut self, arch: &Arch, x: View, feat: View) -> Result<()> {
        let n = x.n;
        let bn = self.w.backbone_conv_norm();
        let stem = Conv2d::new(3, arch.stem, 3).stride(2).act(Act::Silu);
        let (mut h, mut w) = stem.out_hw(x.h, x.w)?;
        let mut cur = self.tensor("bb.stem", [n, h, w, arch.stem])?;
        self.conv("backbone.stem", "backbone.stem", stem, bn, x, cur, None)?;
        let skip = arch.skip_from();
        let mut skip_src = None;
        for (i, b) in arch.blocks.iter().enumerate() {
            let p = format!("backbone.blocks.{i}");
            let input = cur;
            let dw = Conv2d::new(b.mid(), b.mid(), b.k)
                .stride(b.stride)
                .groups(b.mid())
                .act(Act::Silu);
            // The expand's frame norm is applied by the depthwise conv as it loads, where the
            // adapter's depthwise kernel can (CPU adapters): no normalised tensor in between.
            let mut pre = None;
            let e = if b.expand != 1 {
                let e = self.tensor(&format!("bb.{i}.expand"), [n, h, w, b.mid()])?;
                let spec = Conv2d::new(b.cin, b.mid(), 1).act(Act::Silu);
                let node = format!("{p}.expand");
                if dw.takes_prenormed(e, self.g.software) {
                    pre = self.conv_stats(&node, spec, bn, input, e)?;
                } else {
                    self.conv(&node, &node, spec, bn, input, e, None)?;
                }
                e
            } else {
                input
            };
            let (oh, ow) = dw.out_hw(h, w)?;
            let d = self.tensor(&format!("bb.{i}.dw"), [n, oh, ow, b.mid()])?;
            let node = format!("{p}.dw");
            match pre {
                Some(st) => self.conv_prenormed(&node, dw, bn, e, st, d)?,
                None => self.conv(&node, &node, dw, bn, e, d, None)?,
            }
            let (w1, b1) = self.w.conv_b(&format!("{p}.se.fc1"))?;
            let (w2, b2) = self.w.conv_b(&format!("{p}.se.fc2"))?;
            let sw = SeWeights {
                w1: &w1,
                b1: &b1,
                w2: &w2,
                b2: &b2,
            };
            let out = self.tensor(&format!("bb.{i}.out"), [n, oh, ow, b.cout])?;
            let proj = Conv2d::new(b.mid(), b.cout, 1);
            let res = b.residual().then_some(input);
            let variant = GemmVariant::for_adapter(b.cout, self.g.software);
            if gemm::gate_applies(&proj, d, variant) {
                // SE's gate applied as the project GEMM loads its input (no scale node).
                let name = format!("{p}.project");
                let cw = self.w.conv_for(&name, bn)?;
                let (se_name, hidden) = (format!("{p}.se"), b.se_hidden);
                let pp = match cw.frame_bn {
                    Some(_) => {
                        let groups = self.frames_of(&name, out)?;
                        if gemm::writes_partials(&proj, out, groups, variant) {
                            let bn = format!("{name}.bn");
                            Some(norm::producer_partials(self.g, &bn, out, groups, 16)?)
                        } else {
                            None
                        }
                    }
                    None => None,
                };
                gemm::add_gated(
                    &proj,
                    self.g,
                    &name,
                    d,
                    &cw.w,
                    &cw.b,
                    out,
                    if cw.frame_bn.is_some() { None } else { res },
                    variant,
                    Box::new(move |g, s| {
                        se::add_squeeze(g, &se_name, d, hidden, &sw, s).map(|_| ())
                    }),
                    pp,
                )?;
                if let Some((gamma, beta)) = &cw.frame_bn {
                    let partials = pp.map_or(norm::Partials::Node { block: norm::BLOCK }, |pp| {
                        norm::Partials::Producer(pp)
                    });
                    self.frame_norm(&name, out, gamma, beta, Act::None, res, partials)?;
                }
            } else {
                se::add(self.g, &format!("{p}.se"), d, b.se_hidden, &sw, d)?;
                self.conv(
                    &format!("{p}.project"),
                    &format!("{p}.project"),
                    proj,
                    bn,
                    d,
                    out,
                    res,
                )?;
            }
            cur = out;
            (h, w) = (oh, ow);
            if skip.is_some_and(|(s, _)| s == i) {
                skip_src = Some(out);
            }
        }
        let head = Conv2d::new(arch.last_channels(), arch.head_out(), 1);
        let dst = feat.slice(0, arch.head_out())?;
        // head_up: the 1x1 head at the trunk's stride, bilinearly 2x up (they commute, so this
        // is the head of the upsampled trunk at a quarter of the cost), plus the skip's 1x1.
        let coarse = match skip {
            Some(_) => self.tensor("bb.head", [n, h, w, arch.head_out()])?,
            None => dst,
        };
        self.conv(
            "backbone.head",
            "backbone.head",
            head,
            ConvNorm::Bias,
            cur,
            coarse,
            None,
        )?;
        let Some((_, cin)) = skip else {
            return Ok(());
        };
        let skip_src = skip_src.ok_or_else(|| Error::node("backbone.skip", "no skip source"))?;
        let up = self.tensor("bb.head.up", [n, 2 * h, 2 * w, arch.head_out()])?;
        Resample::Up2x.add(self.g, "backbone.head.up", coarse, up)?;
        self.conv(
            "backbone.skip",
            "backbone.skip",
            Conv2d::new(cin, arch.head_out(), 1),
            ConvNorm::Bias,
            skip_src,
            dst,
            Some(up),
        )
    }

    /// Teacher: flow backbone on `flow` `[n, H, W, 2]` into feat's flow channels, then `mix`.
    fn flow_branch(&mut self, arch: &Arch, flow: View, feat: View) -> Result<()> {
        let n = flow.n;
        let bn = self.w.backbone_conv_norm();
        let (mut h, mut w) = (flow.h, flow.w);
        let mut cur = flow;
        let last = arch.flow.len() - 1;
        let mut cin = 2;
        for (i, &co) in arch.flow.iter().enumerate() {
            let spec = Conv2d::new(cin, co, 3)
                .stride(arch.flow_stride(i))
                .act(Act::Silu);
            (h, w) = spec.out_hw(h, w)?;
            let out = if i == last && !arch.cfg.head_up {
                feat.slice(arch.head_out(), co)?
            } else {
                self.tensor(&format!("flow.{i}"), [n, h, w, co])?
            };
            let name = format!("flow.conv{}", i + 1);
            self.conv(&name, &name, spec, bn, cur, out, None)?;
            cur = out;
            cin = co;
        }
        if arch.cfg.head_up {
            // The flow features at the trunk's stride, 2x up to the lift's as the head's are.
            let dst = feat.slice(arch.head_out(), cin)?;
            Resample::Up2x.add(self.g, "flow.up", cur, dst)?;
        }
        let c = arch.cfg.channels;
        let mix = Conv2d::new(c + cin, c, 1);
        let src = feat.slice(arch.cfg.depth_bins, c + cin)?;
        let dst = feat.slice(arch.ctx_offset(Variant::Teacher), c)?;
        self.conv("flow.mix", "flow.mix", mix, ConvNorm::Bias, src, dst, None)
    }

    /// F_b -> F_f -> S_t0 .. S_t10 (batch slices of `s`) -> M (and, with `pack`, the planner's
    /// packed maps from the same softmax); returns (S, M, packed maps).
    fn bev(
        &mut self,
        arch: &Arch,
        fb: View,
        pack: bool,
    ) -> Result<(TensorId, TensorId, Option<PackedMaps>)> {
        let grid = arch.cfg.pillars;
        let out = arch.cfg.output;
        let (ff, hid) = (arch.ff(), arch.hidden);
        let cat = self.tensor("bev.cat", [1, grid.rows, grid.cols, ff + S_CHANNELS])?;
        let d1 = Conv2d::new(arch.fb(), arch.fusion, 3).act(Act::Relu);
        let d2 = Conv2d::new(arch.fb(), arch.fusion, 3)
            .dilation(2)
            .act(Act::Relu);
        self.conv(
            "bev.fusion.d1",
            "bev.fusion.d1",
            d1,
            ConvNorm::Folded,
            fb,
            cat.slice(0, arch.fusion)?,
            None,
        )?;
        self.conv(
            "bev.fusion.d2",
            "bev.fusion.d2",
            d2,
            ConvNorm::Folded,
            fb,
            cat.slice(arch.fusion, arch.fusion)?,
            None,
        )?;
        let f_f = cat.slice(0, ff)?;

        let per = out.rows * out.cols * S_CHANNELS;
        let s = self
            .g
            .transient("S", &[FUTURE_MAPS, out.rows, out.cols, S_CHANNELS])?;
        self.g.output(s);
        let mut st = Vec::with_capacity(FUTURE_MAPS);
        for t in 0..FUTURE_MAPS {
            let a = self.g.alias(
                &format!("S.{t}"),
                s,
                t * per,
                &[1, out.rows, out.cols, S_CHANNELS],
            )?;
            st.push(View::of(self.g, a)?);
        }
        // Init: conv (BN, ReLU) at pillar resolution, then U's tail.
        let h0 = self.tensor("bev.init.h", [1, grid.rows, grid.cols, hid])?;
        self.conv(
            "bev.init.conv",
            "bev.init.conv",
            Conv2d::new(ff, hid, 3).act(Act::Relu),
            ConvNorm::Folded,
            f_f,
            h0,
            None,
        )?;
        // A fused tail also writes its output's 2x2 mean into `down` for the next step.
        let mut down_written = self.u_tail(
            "bev.init",
            "bev.init",
            arch,
            h0,
            st[0],
            None,
            Some(cat.slice(ff, S_CHANNELS)?),
        )?;
        // U's reduce is a 1x1 conv over [F_f | down(S_{t-1})]: its F_f part (and the bias) is
        // the same at every step, so it runs once (`bev.u.base`) and each step adds the part
        // of its own 8 channels to it (the residual input): 10 GEMMs over 40 channels become
        // one over 32 and ten over 8.
        let (w, b) = self.w.conv_b("bev.u.reduce")?;
        let k = ff + S_CHANNELS;
        let split = |from: usize, to: usize| -> Vec<f32> {
            (0..hid)
                .flat_map(|o| w[o * k + from..o * k + to].to_vec())
                .collect()
        };
        let (w_f, w_s) = (split(0, ff), split(ff, k));
        let base = self.tensor("bev.u.base", [1, grid.rows, grid.cols, hid])?;
        Conv2d::new(ff, hid, 1).add(self.g, "bev.u.base", f_f, &w_f, &b, base, None)?;
        let zero = vec![0f32; hid];
        for t in 1..FUTURE_MAPS {
            let (prev, cur) = (st[t - 1], st[t]);
            let down = cat.slice(ff, S_CHANNELS)?;
            if !down_written {
                Resample::Down2x.add(self.g, &format!("bev.step{t}.down"), prev, down)?;
            }
            let r = self.tensor(
                &format!("bev.step{t}.reduce"),
                [1, grid.rows, grid.cols, hid],
            )?;
            Conv2d::new(S_CHANNELS, hid, 1).add(
                self.g,
                &format!("bev.step{t}.reduce"),
                down,
                &w_s,
                &zero,
                r,
                Some(base),
            )?;
            let next_down = (t + 1 < FUTURE_MAPS).then_some(down);
            down_written = self.u_tail(
                &format!("bev.step{t}"),
                "bev.u",
                arch,
                r,
                cur,
                Some(prev),
                next_down,
            )?;
        }
        let m = self
            .g
            .transient("M", &[FUTURE_MAPS, out.rows, out.cols, S_CHANNELS])?;
        self.g.output(m);
        let sv = View::of(self.g, s)?;
        let p = SoftmaxParams::class_pairs(sv, CLASSES);
        if !pack {
            softmax::add(self.g, "M.softmax", s, m, p)?;
            return Ok((s, m, None));
        }
        let shape = PackShape {
            n: FUTURE_MAPS,
            rows: out.rows,
            cols: out.cols,
        };
        let pm = PackedMaps::declare(self.g, "M.packed", "M.flags", shape, self.w.calibration)?;
        softmax::add_maps(self.g, "M.softmax", s, m, p, &pm)?;
        Ok((s, m, Some(pm)))
    }

    /// up2x -> conv1 3x3 (ReLU) -> conv2 1x1 [+ residual] into `y`; where the tail is one
    /// node that can (CPU adapters), also y's 2x2 mean into `down`: true when it did.
    #[allow(clippy::too_many_arguments)]
    fn u_tail(
        &mut self,
        node: &str,
        name: &str,
        arch: &Arch,
        x: View,
        y: View,
        res: Option<View>,
        down: Option<View>,
    ) -> Result<bool> {
        let out = arch.cfg.output;
        let hid = arch.hidden;
        let c1 = Conv2d::new(hid, S_CHANNELS, 3).act(Act::Relu);
        let c2 = Conv2d::new(S_CHANNELS, S_CHANNELS, 1);
        if self.g.software && upconv::applies_tail(&c1, &c2) {
            // The mean only where the tail's tiles cover y whole (not at the paper's 200 x 200).
            let down = down.filter(|&d| upconv::down_applies(y, res, d));
            // CPU adapters: one node forms the upsampled rows in registers and applies conv2
            // to the tile before the store (ops::upconv).
            let (w, b) = self.w.conv_b(&format!("{name}.conv1"))?;
            let (w2, b2) = self.w.conv_b(&format!("{name}.conv2"))?;
            upconv::add_tail(
                &c1,
                &c2,
                self.g,
                &format!("{node}.tail"),
                x,
                (&w, &b),
                (&w2, &b2),
                y,
                res,
                down,
            )?;
            return Ok(down.is_some());
        }
        let t1 = self.tensor(
            &format!("{node}.conv1"),
            [1, out.rows, out.cols, S_CHANNELS],
        )?;
        if self.g.software && upconv::applies(&c1) {
            // CPU adapters: one node forms the upsampled rows in registers (ops::upconv).
            let (w, b) = self.w.conv_b(&format!("{name}.conv1"))?;
            upconv::add(&c1, self.g, &format!("{node}.conv1"), x, &w, &b, t1, None)?;
        } else {
            let up = self.tensor(&format!("{node}.up"), [1, out.rows, out.cols, hid])?;
            Resample::Up2x.add(self.g, &format!("{node}.up"), x, up)?;
            self.conv(
                &format!("{node}.conv1"),
                &format!("{name}.conv1"),
                c1,
                ConvNorm::Bias,
                up,
                t1,
                None,
            )?;
        }
        self.conv(
            &format!("{node}.conv2"),
            &format!("{name}.conv2"),
            c2,
            ConvNorm::Bias,
            t1,
            y,
            res,
        )?;
        Ok(false)
    }

    /// IL head on M; returns (input tensor whose last 6 values the host fills with the ego
    /// state, trajectory output `[1, 1, 1, 60]`).
    fn il(&mut self, arch: &Arch, m: TensorId) -> Result<(TensorId, TensorId)> {
        let out = arch.cfg.output;
        let c = arch.il_conv;
        let mut cur = View::of(self.g, m)?;
        let (mut h, mut w) = (out.rows, out.cols);
        let mut cin = S_CHANNELS;
        for i in 1..=3 {
            let spec = Conv2d::new(cin, c, 3).stride(2).act(Act::Relu);
            (h, w) = spec.out_hw(h, w)?;
            let y = self.tensor(&format!("il.{i}"), [FUTURE_MAPS, h, w, c])?;
            let name = format!("il.conv{i}");
            self.conv(&name, &name, spec, ConvNorm::Bias, cur, y, None)?;
            cur = y;
            cin = c;
        }
        let il_in = self
            .g
            .input("il.in", &[1, 1, 1, arch.il_in()], DType::F32)?;
        let pooled = self
            .g
            .alias("il.pooled", il_in, 0, &[FUTURE_MAPS, 1, 1, c])?;
        let pv = View::of(self.g, pooled)?;
        se::add_pool(self.g, "il.pool", cur, pv)?;
        let hid = self.tensor("il.hidden", [1, 1, 1, arch.il_hidden])?;
        let fc1 = Conv2d::new(arch.il_in(), arch.il_hidden, 1).act(Act::Relu);
        let inv = View::of(self.g, il_in)?;
        self.conv("il.fc1", "il.fc1", fc1, ConvNorm::Bias, inv, hid, None)?;
        let traj = self.tensor("il.traj", [1, 1, 1, PLAN_STEPS * STATE])?;
        self.g.output(traj.t);
        self.conv(
            "il.fc2",
            "il.fc2",
            Conv2d::new(arch.il_hidden, PLAN_STEPS * STATE, 1),
            ConvNorm::Bias,
            hid,
            traj,
            None,
        )?;
        Ok((il_in, traj.t))
    }
}

/// How a network's nodes are built: mode, source image size, profiling, the teacher's flow.
#[derive(Clone, Debug)]
pub struct NetOptions {
    /// Streaming (one new frame per call) or full recompute (five frames per call).
    pub mode: Mode,
    /// Source image width (pixels); the preprocess nodes resize to the network input.
    pub src_w: usize,
    /// Source image height (pixels).
    pub src_h: usize,
    /// GPU timestamps per node (`Graph::timings`).
    pub profile: bool,
    /// Where the teacher's optical flow comes from (ignored by the other variants).
    pub flow: FlowSource,
    /// The lift's pillar index for this rig and config, when the caller keeps one (the engine
    /// does, across `recover`); `None` builds it.
    pub index: Option<std::sync::Arc<PillarIndex>>,
    /// Also write the maps in the planner's packed layout (`ops::map_pack`, [`NetNodes::packed`])
    /// from the maps' softmax itself, for a planner appended to the same graph (the pipeline
    /// sets it): the planner then needs no pass of its own over M.
    pub pack_maps: bool,
}

impl NetOptions {
    /// `mode` on `src_w x src_h` images, no profiling, host flow.
    pub fn new(mode: Mode, src_w: usize, src_h: usize) -> NetOptions {
        NetOptions {
            mode,
            src_w,
            src_h,
            profile: false,
            flow: FlowSource::Host,
            index: None,
            pack_maps: false,
        }
    }
    /// `mode` on images of the network's own input size.
    pub fn native(weights: &Weights, mode: Mode) -> NetOptions {
        Self::new(mode, weights.config.image_w, weights.config.image_h)
    }
    /// Sets per-node GPU timestamps.
    pub fn profile(mut self, on: bool) -> NetOptions {
        self.profile = on;
        self
    }
    /// Sets where the teacher's optical flow comes from.
    pub fn flow(mut self, flow: FlowSource) -> NetOptions {
        self.flow = flow;
        self
    }
    /// Reuse this pillar index (it must be the one of the rig and config built for).
    pub fn index(mut self, index: std::sync::Arc<PillarIndex>) -> NetOptions {
        self.index = Some(index);
        self
    }
    /// Sets whether the maps' softmax also writes the planner's packed maps.
    pub fn pack_maps(mut self, on: bool) -> NetOptions {
        self.pack_maps = on;
        self
    }
}

/// The rig as the network sees it: `rig` describes the source images (`src_w x src_h`), which
/// the preprocess nodes resize (whole image, no crop) to the network input, so the intrinsics
/// scale with them. Errors when the rig's own image size is not the source size.
pub fn network_rig(rig: &Rig, weights: &Weights, src_w: usize, src_h: usize) -> Result<Rig> {
    let (rw, rh) = rig.image_size();
    if (rw as usize, rh as usize) != (src_w, src_h) {
        return Err(Error::param(
            "rig",
            format!("the rig is for {rw}x{rh} images, the source images are {src_w}x{src_h}"),
        ));
    }
    let (w, h) = (weights.config.image_w, weights.config.image_h);
    if (src_w, src_h) == (w, h) {
        return Ok(rig.clone());
    }
    let (sx, sy) = (w as f32 / src_w as f32, h as f32 / src_h as f32);
    Ok(rig.crop_resize(sx, sy, 0.0, 0.0, w as u32, h as u32))
}

/// The network's nodes in a graph under construction, and what the host needs of them per
/// frame once the graph is built ([`Net::new`]). `maps` is the handle later stages (the
/// planner) read on the GPU.
pub struct NetNodes {
    /// The mode the nodes were built for.
    pub mode: Mode,
    /// The variant of the weights.
    pub variant: Variant,
    /// The architecture of the weights' config.
    pub arch: Arch,
    images: TensorId,
    src: (usize, usize),
    flow: Option<TensorId>,
    temporal: Option<Temporal>,
    splats: Vec<SplatHandles>,
    full_warps: Vec<(NodeId, WarpParams)>,
    /// S `[11, X, Y, 8]`: the logits.
    pub logits: TensorId,
    /// M `[11, X, Y, 8]`: per-class two-way probabilities (channel 2c = class c, 2c + 1 = not c),
    /// the tensor the planner reads.
    pub maps: TensorId,
    /// With [`NetOptions::pack_maps`]: M in the planner's packed layout `[11 * X * Y * 6]` and
    /// its non-finite counts, written by the same softmax node as M.
    pub packed: Option<PackedMaps>,
    /// IL only: (the input whose last 6 values are the ego state, the trajectory `[1, 1, 1, 60]`).
    pub il: Option<(TensorId, TensorId)>,
    /// Multiply-add FLOPs (2 per MAC) of one call of these nodes.
    pub flops: u64,
}

/// A built network: one frame graph plus the per-frame bookkeeping.
pub struct Net {
    /// The frame graph holding the network (and whatever later stages added).
    pub graph: Graph,
    /// The network's handles in it: mode, variant, architecture, S, M, the IL tensors, FLOPs.
    pub nodes: NetNodes,
    frames_seen: usize,
    /// Host ms of the last call's uploads (images written, packing included; the ego state).
    upload_ms: f64,
    /// One camera's packed RGBA8 words, reused from frame to frame.
    packed: Vec<u32>,
}

impl Net {
    /// Builds a graph holding the network alone.
    pub fn build(gpu: &Gpu, weights: &Weights, rig: &Rig, opts: &NetOptions) -> Result<Net> {
        let mut g = GraphBuilder::for_gpu(gpu);
        let nodes = Self::add(&mut g, weights, rig, opts)?;
        let graph = g.build(
            gpu,
            BuildOptions {
                profile: opts.profile,
            },
        )?;
        Ok(Net::new(graph, nodes))
    }

    /// FLOPs of one call of this network (no GPU needed).
    pub fn flops(weights: &Weights, rig: &Rig, mode: Mode) -> Result<u64> {
        let mut g = GraphBuilder::new();
        Ok(Self::add(&mut g, weights, rig, &NetOptions::native(weights, mode))?.flops)
    }

    /// The network around a graph built from a builder that [`Net::add`] filled (and that
    /// later stages may have added nodes to).
    pub fn new(graph: Graph, nodes: NetNodes) -> Net {
        Net {
            graph,
            nodes,
            frames_seen: 0,
            upload_ms: 0.0,
            packed: Vec::new(),
        }
    }

    /// Adds the network's nodes to `g`: images in, S and M (and the IL trajectory) out.
    pub fn add(
        g: &mut GraphBuilder,
        weights: &Weights,
        rig: &Rig,
        opts: &NetOptions,
    ) -> Result<NetNodes> {
        let NetOptions {
            mode,
            src_w,
            src_h,
            flow: flow_source,
            ..
        } = *opts;
        let flops0 = g.flops;
        let arch = weights.arch();
        let cfg = arch.cfg.clone();
        let variant = weights.variant;
        let frames = if mode == Mode::Full { PAST_FRAMES } else { 1 };
        let n = frames * CAMERAS;
        let lift = cfg.lift();
        let net_rig = network_rig(rig, weights, src_w, src_h)?;
        let rig = &net_rig;
        let index = match &opts.index {
            Some(ix) => ix.clone(),
            None => std::sync::Arc::new(PillarIndex::build(rig, &lift)?),
        };
        if rig.len() != CAMERAS {
            return Err(Error::param(
                "rig",
                format!("{} cameras, the model takes {CAMERAS}", rig.len()),
            ));
        }
        let mut b = Builder { g, w: weights };
        let images = b.g.input("images", &[n * src_w * src_h], DType::U32)?;
        let x = b.tensor("x", [n, cfg.image_h, cfg.image_w, 3])?;
        for i in 0..n {
            let crop = Crop {
                x: 0.0,
                y: 0.0,
                w: src_w as f32,
                h: src_h as f32,
            };
            let p = PreprocessParams::new(src_w, src_h, i * src_w * src_h, i, crop, x);
            preprocess::add(b.g, &format!("pre.{i}"), images, p, x)?;
        }
        let (fh, fw) = (lift.feat_h(), lift.feat_w());
        let cs = arch.feat_channels(variant);
        let feat = b.tensor("feat", [n, fh, fw, cs])?;
        b.backbone(&arch, x, feat)?;
        let flow = match (variant.has_flow(), flow_source) {
            (false, _) => None,
            (true, FlowSource::Host) => {
                let f =
                    b.g.input("flow", &[n, cfg.image_h, cfg.image_w, 2], DType::F32)?;
                let fv = View::of(b.g, f)?;
                b.flow_branch(&arch, fv, feat)?;
                Some(f)
            }
            (true, FlowSource::Estimator(est)) => {
                if mode != Mode::Streaming {
                    return Err(Error::param(
                        "flow source",
                        "the WGSL flow estimator needs the previous frame: streaming mode only",
                    ));
                }
                // The previous frame's preprocessed images stay on the GPU; the estimator
                // compares them with this frame's, then this frame's are kept for the next.
                let len = n * cfg.image_h * cfg.image_w * 3;
                let prev =
                    b.g.persistent("x.prev", &[n, cfg.image_h, cfg.image_w, 3], None)?;
                let pv = View::of(b.g, prev)?;
                let f = b.tensor("flow", [n, cfg.image_h, cfg.image_w, 2])?;
                est.add(b.g, "flow.est", pv, x, f)?;
                if !len.is_multiple_of(4) {
                    return Err(Error::param(
                        "flow source",
                        "image tensor not a multiple of 4 floats",
                    ));
                }
                crate::ops::roofline::add_copy(b.g, "x.keep", x.t, prev, len / 4)?;
                b.flow_branch(&arch, f, feat)?;
                None
            }
        };
        softmax::add(
            b.g,
            "depth.softmax",
            feat.t,
            feat.t,
            SoftmaxParams::over_channels(feat.slice(0, cfg.depth_bins)?),
        )?;
        let c = cfg.channels;
        let fb = b.tensor("F_b", [1, lift.grid.rows, lift.grid.cols, arch.fb()])?;
        let mut splats = Vec::new();
        let mut full_warps = Vec::new();
        let mut temporal = None;
        let per_frame = CAMERAS * fh * fw * cs;
        match mode {
            Mode::Streaming => {
                let mut tmp = Temporal::add(b.g, "bev", lift.grid, c)?;
                let slot = tmp.slot_view(b.g, 0)?;
                let layout = FeatLayout {
                    t: feat.t,
                    cs,
                    depth_off: 0,
                    ctx_off: arch.ctx_offset(variant),
                    c,
                };
                splats.push(splat::add(
                    b.g,
                    "lift",
                    &lift,
                    CAMERAS,
                    SplatMode::Gather(&index),
                    layout,
                    slot,
                )?);
                tmp.add_warps(b.g, fb)?;
                temporal = Some(tmp);
            }
            Mode::Full => {
                let ring =
                    b.tensor("bev.frames", [1, lift.grid.rows, lift.grid.cols, arch.fb()])?;
                for k in 0..PAST_FRAMES {
                    let fk = b.g.alias(
                        &format!("feat.{k}"),
                        feat.t,
                        k * per_frame,
                        &[CAMERAS, fh, fw, cs],
                    )?;
                    let layout = FeatLayout {
                        t: fk,
                        cs,
                        depth_off: 0,
                        ctx_off: arch.ctx_offset(variant),
                        c,
                    };
                    splats.push(splat::add(
                        b.g,
                        &format!("lift.{k}"),
                        &lift,
                        CAMERAS,
                        SplatMode::Gather(&index),
                        layout,
                        ring.slice(k * c, c)?,
                    )?);
                }
                let id = crate::geometry::warp_matrix(&lift.grid, &Se2::IDENTITY);
                for k in 0..PAST_FRAMES {
                    let (src, dst) = (ring.slice(k * c, c)?, fb.slice(k * c, c)?);
                    let node = warp::add(b.g, &format!("bev.warp{k}"), src, dst, id)?;
                    full_warps.push((node, WarpParams::new(src, dst, id)));
                }
            }
        }
        let (logits, maps, packed) = b.bev(&arch, fb, opts.pack_maps)?;
        let il = if variant.has_il() {
            Some(b.il(&arch, maps)?)
        } else {
            None
        };
        Ok(NetNodes {
            mode,
            variant,
            arch,
            images,
            src: (src_w, src_h),
            flow,
            temporal,
            splats,
            full_warps,
            logits,
            maps,
            packed,
            il,
            flops: b.g.flops - flops0,
        })
    }

    /// Forgets the temporal history (streaming); the next frame starts a new sequence.
    pub fn reset(&mut self) {
        if let Some(t) = self.nodes.temporal.as_mut() {
            t.reset();
        }
        self.frames_seen = 0;
    }

    fn write_images(&mut self, frames: &[FrameInput]) -> Result<()> {
        let (w, h) = self.nodes.src;
        for (fi, f) in frames.iter().enumerate() {
            if (f.width, f.height) != (w, h) {
                return Err(Error::param(
                    "images",
                    format!(
                        "frame {fi}: images are {}x{}, the graph was built for {w}x{h}",
                        f.width, f.height
                    ),
                ));
            }
            for (cam, img) in f.images.iter().enumerate() {
                if img.len() != w * h * 3 {
                    return Err(Error::param(
                        "images",
                        format!(
                            "frame {fi} camera {}: {} bytes, expected {w}x{h}x3 = {}",
                            crate::geometry::CAMERA_NAMES[cam],
                            img.len(),
                            w * h * 3
                        ),
                    ));
                }
                preprocess::pack_rgb8_into(img, &mut self.packed);
                let off = ((fi * CAMERAS + cam) * w * h * 4) as u64;
                self.graph.write_bytes(
                    self.nodes.images,
                    off,
                    bytemuck::cast_slice(&self.packed),
                )?;
            }
        }
        if let Some(ft) = self.nodes.flow {
            let per = self.nodes.arch.cfg.image_h * self.nodes.arch.cfg.image_w * 2 * CAMERAS;
            for (fi, f) in frames.iter().enumerate() {
                let fl = f.flow.ok_or_else(|| {
                    Error::param("flow", "the teacher needs optical flow for every frame")
                })?;
                if fl.len() != per {
                    return Err(Error::param(
                        "flow",
                        format!("{} values, expected {per}", fl.len()),
                    ));
                }
                self.graph
                    .write_bytes(ft, (fi * per * 4) as u64, bytemuck::cast_slice(fl))?;
            }
        }
        Ok(())
    }

    /// Host ms of the last call's uploads; the graph's own phases are
    /// [`Graph::run_times`](crate::gpu::Graph::run_times).
    pub fn upload_ms(&self) -> f64 {
        self.upload_ms
    }

    /// Streaming: one new frame. Full: exactly five frames, oldest first.
    pub fn run(&mut self, frames: &[FrameInput], ego_state: [f32; STATE]) -> Result<()> {
        let t0 = std::time::Instant::now();
        match self.nodes.mode {
            Mode::Streaming => {
                if frames.len() != 1 {
                    return Err(Error::param("frames", "streaming takes one frame per call"));
                }
                self.write_images(frames)?;
                let Some(t) = self.nodes.temporal.as_mut() else {
                    return Err(Error::param(
                        "frames",
                        "streaming network without a ring buffer",
                    ));
                };
                let slot = t.begin_frame(&self.graph, frames[0].pose)?;
                self.nodes.splats[0].retarget(&self.graph, slot * self.nodes.arch.cfg.channels)?;
            }
            Mode::Full => {
                if frames.len() != PAST_FRAMES {
                    return Err(Error::param(
                        "frames",
                        format!(
                            "full recompute takes {PAST_FRAMES} frames, got {}",
                            frames.len()
                        ),
                    ));
                }
                self.write_images(frames)?;
                let cur = frames[PAST_FRAMES - 1].pose;
                let grid = self.nodes.arch.cfg.pillars;
                for (k, (node, base)) in self.nodes.full_warps.iter().enumerate() {
                    let m = crate::geometry::warp_matrix(
                        &grid,
                        &frames[k].pose.inverse().compose(&cur),
                    );
                    let mut p = *base;
                    [p.m00, p.m01, p.m02, p.m10, p.m11, p.m12] = m;
                    self.graph.set_params(*node, &p)?;
                }
            }
        }
        if let Some((il_in, _)) = self.nodes.il {
            let off = (FUTURE_MAPS * self.nodes.arch.il_conv * 4) as u64;
            self.graph
                .write_bytes(il_in, off, bytemuck::cast_slice(&ego_state))?;
        }
        self.upload_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.graph.run()?;
        self.frames_seen += 1;
        Ok(())
    }

    /// S `[11, X, Y, 8]` of the last run (logits, channels-last on the output grid).
    pub fn logits(&self) -> Result<&[f32]> {
        self.graph.read(self.nodes.logits)
    }
    /// M `[11, X, Y, 8]` of the last run (probabilities; channel 2c = class c, 2c + 1 = not c).
    pub fn maps(&self) -> Result<&[f32]> {
        self.graph.read(self.nodes.maps)
    }
    /// IL only: the trajectory `[10 * 6]` of the last run; `None` for the other variants.
    pub fn il_trajectory(&self) -> Result<Option<&[f32]>> {
        match self.nodes.il {
            Some((_, t)) => Ok(Some(self.graph.read(t)?)),
            None => Ok(None),
        }
    }
}
