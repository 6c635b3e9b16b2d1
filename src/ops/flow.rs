//! Dense optical flow for the teacher: images t-1 and t `[n, h, w, c]` (NHWC views, c >= 1,
//! channels averaged to grey) -> flow `[n, h, w, 2]` in pixels (dx, dy) at the pixels of frame t,
//! with the world's convention `I_t(p) ~ I_{t-1}(p - flow(p))`. Coarse-to-fine iterative
//! Lucas-Kanade on a binomial pyramid; the algorithm is described in docs/flow.md.

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, NodeId};
use crate::gpu_params;
use crate::ops::{HostTensor, View};

gpu_params! {
    /// Mirrors `FlowParams` in flow.wgsl; one struct for every kernel of the family (fields a
    /// kernel does not use are zero).
    pub struct FlowParams {
        /// Cameras (images per frame).
        pub n: u32,
        /// Level (or image) height.
        pub h: u32,
        /// Level (or image) width.
        pub w: u32,
        /// flow_grey: channels averaged.
        pub c: u32,
        /// flow_grey: input view channel stride.
        pub in_cs: u32,
        /// flow_grey: input view first channel.
        pub in_co: u32,
        /// flow_grey: first pyramid image written (0 for frame t-1, n for frame t).
        pub img_off: u32,
        /// Window radius of the box sums (window 2r+1).
        pub radius: u32,
        /// Flow view channel stride.
        pub f_cs: u32,
        /// Flow view first channel (dx, then dy).
        pub f_co: u32,
        /// flow_upsample: coarse level height.
        pub ch: u32,
        /// flow_upsample: coarse level width.
        pub cw: u32,
        /// flow_upsample: coarse flow view channel stride.
        pub c_cs: u32,
        /// flow_upsample: coarse flow view first channel.
        pub c_co: u32,
        /// flow_upsample: write zeros (coarsest level).
        pub zero: u32,
        /// Padding, 0.
        pub pad0: u32,
        /// Tikhonov weight per window pixel, in grey units squared.
        pub lambda: f32,
        /// Longest step of one iteration, in level pixels.
        pub max_step: f32,
        /// Padding, 0.
        pub pad1: f32,
        /// Padding, 0.
        pub pad2: f32,
    }
}

/// Builder and CPU reference of the estimator; the fields are the algorithm's parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FlowEstimator {
    /// Pyramid levels at most (fewer when a level would fall under `MIN_SIDE` pixels).
    pub levels: usize,
    /// Warping iterations per level.
    pub iterations: usize,
    /// Window radius (the window is (2r+1)^2 pixels of its level).
    pub radius: usize,
    /// Tikhonov regularisation per window pixel (grey units squared).
    pub lambda: f32,
    /// Step clamp per iteration (level pixels).
    pub max_step: f32,
}

impl Default for FlowEstimator {
    fn default() -> Self {
        FlowEstimator {
            levels: 4,
            iterations: 5,
            radius: 3,
            lambda: 1e-5,
            max_step: 1.0,
        }
    }
}

/// Largest window radius the box kernels take.
pub const MAX_RADIUS: usize = 12;

/// Smallest side of a pyramid level.
pub const MIN_SIDE: usize = 6;

/// Products per pixel (G = g g^T as xx, xy, yy; b = g r + G f as x, y).
const NP: usize = 5;
/// Pixels per invocation of `flow_box_h` (along a row) and `flow_solve` (down a column):
/// `FLOW_PX` in flow.wgsl.
const BOX_PX: usize = 8;

impl FlowEstimator {
    fn validate(&self, name: &str) -> Result<()> {
        let bad = |m: String| Err(Error::param(name, m));
        if self.levels == 0 || self.iterations == 0 {
            return bad(format!(
                "levels ({}) and iterations ({}) must be >= 1",
                self.levels, self.iterations
            ));
        }
        if self.radius > MAX_RADIUS {
            return bad(format!(
                "radius {} is above {MAX_RADIUS} (the box kernels unroll over the window)",
                self.radius
            ));
        }
        if !(self.lambda.is_finite() && self.lambda > 0.0) {
            return bad(format!(
                "lambda must be finite and > 0, got {}",
                self.lambda
            ));
        }
        if !(self.max_step.is_finite() && self.max_step > 0.0) {
            return bad(format!(
                "max_step must be finite and > 0, got {}",
                self.max_step
            ));
        }
        Ok(())
    }

    /// (h, w) of every pyramid level, finest first.
    pub fn level_sizes(&self, h: usize, w: usize) -> Vec<(usize, usize)> {
        let mut v = vec![(h, w)];
        while v.len() < self.levels {
            let Some(&(lh, lw)) = v.last() else { break };
            if lh / 2 < MIN_SIDE || lw / 2 < MIN_SIDE {
                break;
            }
            v.push((lh / 2, lw / 2));
        }
        v
    }

    /// Dispatches the graph runs per frame.
    pub fn dispatches(&self, h: usize, w: usize) -> usize {
        let l = self.level_sizes(h, w).len();
        2 + (l - 1) + l * (1 + 3 * self.iterations)
    }

    /// (flops, bytes moved) of one frame for `n` images of `h x w x c`, counted per kernel
    /// (bilinear sample ~10 flops and 4 loads; box taps 2 flops and 1 load per product).
    pub fn cost(&self, n: usize, h: usize, w: usize, c: usize) -> (f64, f64) {
        let win = (2 * self.radius + 1) as f64;
        let it = self.iterations as f64;
        let mut flops = 2.0 * (n * h * w * c) as f64;
        let mut bytes = 4.0 * (2 * n * h * w * (c + 1)) as f64;
        for (l, &(lh, lw)) in self.level_sizes(h, w).iter().enumerate() {
            let p = (n * lh * lw) as f64;
            if l > 0 {
                flops += 2.0 * p * 4.0;
                bytes += 4.0 * 2.0 * p * 5.0;
            }
            flops += p * 2.0 * 10.0;
            bytes += 4.0 * p * (8.0 + 2.0);
            // products (5 bilinear samples + gradients), box_h, solve.
            flops += it * p * (5.0 * 10.0 + 30.0 + 2.0 * 2.0 * win * NP as f64 + 25.0);
            bytes += it * 4.0 * p * ((20.0 + 7.0 + NP as f64) + 2.0 * win * NP as f64 + 9.0);
        }
        (flops, bytes)
    }

    /// Adds every node (grey, pyramid, per level: upsample and `iterations` x (products,
    /// box_h, solve)). `prev` is frame t-1, `cur` frame t, both `[n, h, w, c]`; `out` is the
    /// 2-channel flow view `[n, h, w, 2]` (it also holds the finest level's iterate).
    pub fn add(
        &self,
        g: &mut GraphBuilder,
        name: &str,
        prev: View,
        cur: View,
        out: View,
    ) -> Result<Vec<NodeId>> {
        self.validate(name)?;
        if (prev.n, prev.h, prev.w, prev.c) != (cur.n, cur.h, cur.w, cur.c) {
            return Err(Error::node(
                name,
                format!(
                    "frames differ: [{}, {}, {}, {}] vs [{}, {}, {}, {}]",
                    prev.n, prev.h, prev.w, prev.c, cur.n, cur.h, cur.w, cur.c
                ),
            ));
        }
        let (n, h, w) = (cur.n, cur.h, cur.w);
        if (out.n, out.h, out.w, out.c) != (n, h, w, 2) {
            return Err(Error::node(
                name,
                format!(
                    "flow view [{}, {}, {}, {}], expected [{n}, {h}, {w}, 2]",
                    out.n, out.h, out.w, out.c
                ),
            ));
        }
        if h < 2 || w < 2 {
            return Err(Error::node(
                name,
                format!("images of {h}x{w} are too small"),
            ));
        }
        let sizes = self.level_sizes(h, w);
        let mut ids = Vec::new();
        let mut pyr = Vec::new();
        for (l, &(lh, lw)) in sizes.iter().enumerate() {
            let t = g.transient(&format!("{name}.pyr{l}"), &[2 * n, lh, lw, 1])?;
            pyr.push(View::of(g, t)?);
        }
        for (img_off, x, tag) in [(0, prev, "prev"), (n, cur, "cur")] {
            let p = FlowParams {
                n: n as u32,
                h: h as u32,
                w: w as u32,
                c: x.c as u32,
                in_cs: x.c_total as u32,
                in_co: x.c_off as u32,
                img_off: img_off as u32,
                ..Default::default()
            };
            ids.push(g.node(NodeDesc::new(
                format!("{name}.grey_{tag}"),
                Kernel::FlowGrey,
                &p,
                vec![x.t, pyr[0].t],
                Kernel::FlowGrey.dispatch([w, h, n])?,
            ))?);
        }
        for l in 1..sizes.len() {
            let ((fh, fw), (lh, lw)) = (sizes[l - 1], sizes[l]);
            let p = FlowParams {
                n: n as u32,
                h: lh as u32,
                w: lw as u32,
                ch: fh as u32,
                cw: fw as u32,
                ..Default::default()
            };
            ids.push(g.node(NodeDesc::new(
                format!("{name}.down{l}"),
                Kernel::FlowDown,
                &p,
                vec![pyr[l - 1].t, pyr[l].t],
                Kernel::FlowDown.dispatch([lw, lh, 2 * n])?,
            ))?);
        }
        // The box kernels unroll their tap loops over this constant.
        let radius = [("FLOW_R", self.radius as f64)];
        let mut coarse: Option<(View, usize, usize)> = None;
        for l in (0..sizes.len()).rev() {
            let (lh, lw) = sizes[l];
            let f = if l == 0 {
                out
            } else {
                let t = g.transient(&format!("{name}.flow{l}"), &[n, lh, lw, 2])?;
                View::of(g, t)?
            };
            let base = FlowParams {
                n: n as u32,
                h: lh as u32,
                w: lw as u32,
                radius: self.radius as u32,
                f_cs: f.c_total as u32,
                f_co: f.c_off as u32,
                lambda: self.lambda,
                max_step: self.max_step,
                ..Default::default()
            };
            // The coarsest level binds its own pyramid level as a never-read coarse input.
            let (cv, ch, cw) = coarse.unwrap_or((pyr[l], 0, 0));
            let up = FlowParams {
                ch: ch as u32,
                cw: cw as u32,
                c_cs: cv.c_total as u32,
                c_co: cv.c_off as u32,
                zero: coarse.is_none() as u32,
                ..base
            };
            ids.push(g.node(NodeDesc::new(
                format!("{name}.up{l}"),
                Kernel::FlowUpsample,
                &up,
                vec![cv.t, f.t],
                Kernel::FlowUpsample.dispatch([lw, lh, n])?,
            ))?);
            let prod = g.transient(&format!("{name}.prod{l}"), &[n, lh, lw, NP])?;
            let sum = g.transient(&format!("{name}.sum{l}"), &[n, lh, lw, NP])?;
            for i in 0..self.iterations {
                ids.push(g.node(NodeDesc::new(
                    format!("{name}.l{l}.it{i}.products"),
                    Kernel::FlowProducts,
                    &base,
                    vec![pyr[l].t, f.t, prod],
                    Kernel::FlowProducts.dispatch([lw, lh, n])?,
                ))?);
                ids.push(
                    g.node(
                        NodeDesc::new(
                            format!("{name}.l{l}.it{i}.box_h"),
                            Kernel::FlowBoxH,
                            &base,
                            vec![prod, sum],
                            Kernel::FlowBoxH.dispatch([lw.div_ceil(BOX_PX), lh, n])?,
                        )
                        .with_constants(&radius),
                    )?,
                );
                ids.push(
                    g.node(
                        NodeDesc::new(
                            format!("{name}.l{l}.it{i}.solve"),
                            Kernel::FlowSolve,
                            &base,
                            vec![sum, f.t],
                            Kernel::FlowSolve.dispatch([lw, lh.div_ceil(BOX_PX), n])?,
                        )
                        .with_constants(&radius),
                    )?,
                );
            }
            coarse = Some((f, lh, lw));
        }
        Ok(ids)
    }

    /// CPU reference: the same steps as the kernels, in f32 and the same operation order.
    pub fn cpu(&self, prev: &HostTensor, cur: &HostTensor) -> Result<HostTensor> {
        self.validate("flow cpu")?;
        if (prev.n, prev.h, prev.w, prev.c) != (cur.n, cur.h, cur.w, cur.c) {
            return Err(Error::param("flow cpu", "frames differ in shape"));
        }
        let (n, h, w) = (cur.n, cur.h, cur.w);
        let sizes = self.level_sizes(h, w);
        let mut level = HostTensor::zeros(2 * n, h, w, 1);
        for (off, x) in [(0, prev), (n, cur)] {
            for i in 0..n {
                for y in 0..h {
                    for xx in 0..w {
                        let mut s = 0f32;
                        for k in 0..x.c {
                            s += x.at(i, y, xx, k);
                        }
                        let o = level.idx(i + off, y, xx, 0);
                        level.data[o] = s / x.c as f32;
                    }
                }
            }
        }
        let mut pyr = Vec::with_capacity(sizes.len());
        let mut cur = level;
        for _ in 1..sizes.len() {
            let next = down_cpu(&cur);
            pyr.push(std::mem::replace(&mut cur, next));
        }
        pyr.push(cur);
        let mut flow: Option<HostTensor> = None;
        for l in (0..sizes.len()).rev() {
            let (lh, lw) = sizes[l];
            let mut f = match &flow {
                None => HostTensor::zeros(n, lh, lw, 2),
                Some(c) => upsample_cpu(c, lh, lw),
            };
            for _ in 0..self.iterations {
                let prod = products_cpu(&pyr[l], &f);
                let sum = box_h_cpu(&prod, self.radius);
                solve_cpu(&sum, &mut f, self.radius, self.lambda, self.max_step);
            }
            flow = Some(f);
        }
        flow.ok_or_else(|| Error::param("flow", "no pyramid level"))
    }
}

fn mix(a: f32, b: f32, t: f32) -> f32 {
    a * (1.0 - t) + b * t
}

/// `lerp_axis_clamp` of lerp.wgsl.
fn lerp_clamp(s_in: f32, n: usize) -> (usize, usize, f32) {
    let s = s_in.max(0.0);
    let i0 = (s.floor() as usize).min(n - 1);
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, s - i0 as f32)
}

/// `flow_down`: [1 3 3 1]/8 separable blur over fine rows/cols 2i-1..2i+2 (clamped), 2x
/// decimation.
fn down_cpu(x: &HostTensor) -> HostTensor {
    const WT: [f32; 4] = [0.125, 0.375, 0.375, 0.125];
    let (h, w) = (x.h / 2, x.w / 2);
    let mut y = HostTensor::zeros(x.n, h, w, 1);
    let cl = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    for i in 0..x.n {
        for oy in 0..h {
            for ox in 0..w {
                let mut acc = 0f32;
                for (j, wj) in WT.iter().enumerate() {
                    let yi = cl(2 * oy as i64 + j as i64 - 1, x.h);
                    let mut row = 0f32;
                    for (k, wk) in WT.iter().enumerate() {
                        row += wk * x.at(i, yi, cl(2 * ox as i64 + k as i64 - 1, x.w), 0);
                    }
                    acc += wj * row;
                }
                let o = y.idx(i, oy, ox, 0);
                y.data[o] = acc;
            }
        }
    }
    y
}

fn upsample_cpu(c: &HostTensor, h: usize, w: usize) -> HostTensor {
    let mut f = HostTensor::zeros(c.n, h, w, 2);
    for i in 0..c.n {
        for y in 0..h {
            let (y0, y1, ty) = lerp_clamp((y as f32 + 0.5) * 0.5 - 0.5, c.h);
            for x in 0..w {
                let (x0, x1, tx) = lerp_clamp((x as f32 + 0.5) * 0.5 - 0.5, c.w);
                for k in 0..2 {
                    let top = mix(c.at(i, y0, x0, k), c.at(i, y0, x1, k), tx);
                    let bot = mix(c.at(i, y1, x0, k), c.at(i, y1, x1, k), tx);
                    let o = f.idx(i, y, x, k);
                    f.data[o] = 2.0 * mix(top, bot, ty);
                }
            }
        }
    }
    f
}

/// `flow_sample` of flow.wgsl: bilinear, clamped to the edge.
fn sample(p: &HostTensor, img: usize, sx: f32, sy: f32) -> f32 {
    let x = sx.clamp(0.0, (p.w - 1) as f32);
    let y = sy.clamp(0.0, (p.h - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(p.w - 1), (y0 + 1).min(p.h - 1));
    let (tx, ty) = (x - x0 as f32, y - y0 as f32);
    let top = mix(p.at(img, y0, x0, 0), p.at(img, y0, x1, 0), tx);
    let bot = mix(p.at(img, y1, x0, 0), p.at(img, y1, x1, 0), tx);
    mix(top, bot, ty)
}

fn products_cpu(pyr: &HostTensor, f: &HostTensor) -> HostTensor {
    let (n, h, w) = (f.n, f.h, f.w);
    let mut p = HostTensor::zeros(n, h, w, NP);
    for i in 0..n {
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (f.at(i, y, x, 0), f.at(i, y, x, 1));
                let sx = x as f32 - fx;
                let sy = y as f32 - fy;
                let wv = sample(pyr, i, sx, sy);
                let gx0 = 0.5 * (sample(pyr, i, sx + 1.0, sy) - sample(pyr, i, sx - 1.0, sy));
                let gy0 = 0.5 * (sample(pyr, i, sx, sy + 1.0) - sample(pyr, i, sx, sy - 1.0));
                let b = i + n;
                let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
                let cur = pyr.at(b, y, x, 0);
                let gx1 = 0.5 * (pyr.at(b, y, xr, 0) - pyr.at(b, y, xl, 0));
                let gy1 = 0.5 * (pyr.at(b, yd, x, 0) - pyr.at(b, yu, x, 0));
                let gx = 0.5 * (gx0 + gx1);
                let gy = 0.5 * (gy0 + gy1);
                let inside = sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f32 && sy <= (h - 1) as f32;
                let m = if inside { 1.0 } else { 0.0 };
                let r = (wv - cur) * m;
                let (gxx, gxy, gyy) = (gx * gx * m, gx * gy * m, gy * gy * m);
                let o = p.idx(i, y, x, 0);
                p.data[o..o + NP].copy_from_slice(&[
                    gxx,
                    gxy,
                    gyy,
                    gx * r + gxx * fx + gxy * fy,
                    gy * r + gxy * fx + gyy * fy,
                ]);
            }
        }
    }
    p
}

fn box_h_cpu(p: &HostTensor, radius: usize) -> HostTensor {
    let mut s = HostTensor::zeros(p.n, p.h, p.w, NP);
    let r = radius as i64;
    for i in 0..p.n {
        for y in 0..p.h {
            for x in 0..p.w {
                let mut acc = [0f32; NP];
                for k in -r..=r {
                    let xi = x as i64 + k;
                    if xi < 0 || xi >= p.w as i64 {
                        continue;
                    }
                    let b = p.idx(i, y, xi as usize, 0);
                    for (a, v) in acc.iter_mut().zip(&p.data[b..b + NP]) {
                        *a += v;
                    }
                }
                let o = s.idx(i, y, x, 0);
                s.data[o..o + NP].copy_from_slice(&acc);
            }
        }
    }
    s
}

fn solve_cpu(s: &HostTensor, f: &mut HostTensor, radius: usize, lambda: f32, max_step: f32) {
    let r = radius as i64;
    let win = (2 * r + 1) as f32;
    let lam = lambda * win * win;
    for i in 0..s.n {
        for y in 0..s.h {
            for x in 0..s.w {
                let mut acc = [0f32; NP];
                for k in -r..=r {
                    let yi = y as i64 + k;
                    if yi < 0 || yi >= s.h as i64 {
                        continue;
                    }
                    let b = s.idx(i, yi as usize, x, 0);
                    for (a, v) in acc.iter_mut().zip(&s.data[b..b + NP]) {
                        *a += v;
                    }
                }
                let [s0, s1, s2, s3, s4] = acc;
                let o = f.idx(i, y, x, 0);
                let (fx, fy) = (f.data[o], f.data[o + 1]);
                let (bx, by) = (s3 + lam * fx, s4 + lam * fy);
                let a = s0 + lam;
                let d = s2 + lam;
                let det = a * d - s1 * s1;
                let mut du = [(d * bx - s1 * by) / det - fx, (a * by - s1 * bx) / det - fy];
                let len = (du[0] * du[0] + du[1] * du[1]).sqrt();
                if len > max_step {
                    let k = max_step / len;
                    du = [du[0] * k, du[1] * k];
                }
                f.data[o] = fx + du[0];
                f.data[o + 1] = fy + du[1];
            }
        }
    }
}

/// Mean endpoint error between two flows `[n, h, w, 2]` over the pixels where `mask` is true
/// (all when `None`); returns (mean EPE, pixels counted).
pub fn mean_epe(a: &HostTensor, b: &HostTensor, mask: Option<&[bool]>) -> (f64, usize) {
    assert_eq!(
        (a.n, a.h, a.w, a.c),
        (b.n, b.h, b.w, b.c),
        "mean_epe: shapes differ"
    );
    let mut s = 0f64;
    let mut cnt = 0usize;
    for p in 0..a.n * a.h * a.w {
        if mask.is_some_and(|m| !m[p]) {
            continue;
        }
        let dx = (a.data[2 * p] - b.data[2 * p]) as f64;
        let dy = (a.data[2 * p + 1] - b.data[2 * p + 1]) as f64;
        s += (dx * dx + dy * dy).sqrt();
        cnt += 1;
    }
    (if cnt > 0 { s / cnt as f64 } else { 0.0 }, cnt)
}
