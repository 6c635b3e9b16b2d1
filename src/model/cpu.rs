//! CPU reference forward of the networks, composed of the ops' CPU references with the same
//! folded weights: five frames `[5][6]` RGB8 images + poses (+ flow) -> S, M `[11, X, Y, 8]`
//! (+ IL trajectory `[60]`). Used to test the GPU graphs; slow, plain loops.

use crate::error::Result;
use crate::geometry::frustum::PillarIndex;
use crate::geometry::rig::Rig;
use crate::model::arch::{Arch, PLAN_STEPS, S_CHANNELS, STATE, Variant};
use crate::model::config::{CAMERAS, CLASSES, FUTURE_MAPS, PAST_FRAMES};
use crate::model::net::FrameInput;
use crate::model::weights::{ConvNorm, Weights};
use crate::ops::conv2d::Conv2d;
use crate::ops::norm;
use crate::ops::preprocess::{self, PreprocessParams};
use crate::ops::resample::Resample;
use crate::ops::se::{self, SeWeights};
use crate::ops::softmax::{self, SoftmaxParams};
use crate::ops::splat::{self, FeatLayout};
use crate::ops::{Act, HostTensor, View, warp};

/// What [`forward`] returns.
pub struct CpuOutput {
    /// S: logits `[11, X, Y, 8]` on the output grid, channels-last.
    pub logits: Vec<f32>,
    /// M: the per-class two-way softmax of S, `[11, X, Y, 8]` (channel 2c = class c,
    /// 2c + 1 = not c).
    pub maps: Vec<f32>,
    /// IL variant only: the regressed trajectory `[10 * 6]` (ego frame of the last frame).
    pub il: Option<Vec<f32>>,
}

fn set_channels(dst: &mut HostTensor, off: usize, src: &HostTensor) {
    for p in 0..dst.n * dst.h * dst.w {
        dst.data[p * dst.c + off..p * dst.c + off + src.c]
            .copy_from_slice(&src.data[p * src.c..(p + 1) * src.c]);
    }
}

fn conv(
    w: &Weights,
    name: &str,
    spec: Conv2d,
    norm: ConvNorm,
    x: &HostTensor,
    res: Option<&HostTensor>,
) -> Result<HostTensor> {
    let cw = w.conv_for(name, norm)?;
    let Some((gamma, beta)) = cw.frame_bn else {
        return Ok(spec.cpu(x, &cw.w, &cw.b, res));
    };
    let raw = spec.act(Act::None).cpu(x, &cw.w, &cw.b, None);
    let data = norm::cpu(
        &raw.data,
        raw.c,
        raw.n / CAMERAS,
        &gamma,
        &beta,
        spec.act,
        res.map(|r| &r.data[..]),
    );
    Ok(HostTensor::from_vec(raw.n, raw.h, raw.w, raw.c, data))
}

fn batch(ts: &[HostTensor]) -> HostTensor {
    let (h, w, c) = (ts[0].h, ts[0].w, ts[0].c);
    let n: usize = ts.iter().map(|t| t.n).sum();
    HostTensor::from_vec(
        n,
        h,
        w,
        c,
        ts.iter().flat_map(|t| t.data.iter().copied()).collect(),
    )
}

fn slice_batch(t: &HostTensor, start: usize, n: usize) -> HostTensor {
    let per = t.h * t.w * t.c;
    HostTensor::from_vec(
        n,
        t.h,
        t.w,
        t.c,
        t.data[start * per..(start + n) * per].to_vec(),
    )
}

/// Per-camera features `[n, fh, fw, cs]` (depth already softmaxed) for `n` images.
fn features(
    w: &Weights,
    arch: &Arch,
    x: &HostTensor,
    flow: Option<&HostTensor>,
) -> Result<HostTensor> {
    let bn = w.backbone_conv_norm();
    let stem = Conv2d::new(3, arch.stem, 3).stride(2).act(Act::Silu);
    let mut cur = conv(w, "backbone.stem", stem, bn, x, None)?;
    let skip = arch.skip_from();
    let mut skip_src = None;
    for (i, b) in arch.blocks.iter().enumerate() {
        let p = format!("backbone.blocks.{i}");
        let input = cur.clone();
        let e = if b.expand != 1 {
            conv(
                w,
                &format!("{p}.expand"),
                Conv2d::new(b.cin, b.mid(), 1).act(Act::Silu),
                bn,
                &input,
                None,
            )?
        } else {
            input.clone()
        };
        let dw = Conv2d::new(b.mid(), b.mid(), b.k)
            .stride(b.stride)
            .groups(b.mid())
            .act(Act::Silu);
        let d = conv(w, &format!("{p}.dw"), dw, bn, &e, None)?;
        let (w1, b1) = w.conv_b(&format!("{p}.se.fc1"))?;
        let (w2, b2) = w.conv_b(&format!("{p}.se.fc2"))?;
        let (d, _) = se::cpu(
            &d,
            b.se_hidden,
            &SeWeights {
                w1: &w1,
                b1: &b1,
                w2: &w2,
                b2: &b2,
            },
        );
        let res = b.residual().then_some(&input);
        cur = conv(
            w,
            &format!("{p}.project"),
            Conv2d::new(b.mid(), b.cout, 1),
            bn,
            &d,
            res,
        )?;
        if skip.is_some_and(|(s, _)| s == i) {
            skip_src = Some(cur.clone());
        }
    }
    let mut head = conv(
        w,
        "backbone.head",
        Conv2d::new(arch.last_channels(), arch.head_out(), 1),
        ConvNorm::Bias,
        &cur,
        None,
    )?;
    if let (Some((_, cin)), Some(src)) = (skip, &skip_src) {
        // The head at the trunk's stride, 2x up, plus the skip of the stride-`stride` block.
        let up = Resample::Up2x.cpu(&head);
        head = conv(
            w,
            "backbone.skip",
            Conv2d::new(cin, arch.head_out(), 1),
            ConvNorm::Bias,
            src,
            Some(&up),
        )?;
    }
    let variant = w.variant;
    let mut feat = HostTensor::zeros(head.n, head.h, head.w, arch.feat_channels(variant));
    set_channels(&mut feat, 0, &head);
    if let Some(fl) = flow {
        let mut f = fl.clone();
        let mut cin = 2;
        for (i, &co) in arch.flow.iter().enumerate() {
            let name = format!("flow.conv{}", i + 1);
            f = conv(
                w,
                &name,
                Conv2d::new(cin, co, 3)
                    .stride(arch.flow_stride(i))
                    .act(Act::Silu),
                bn,
                &f,
                None,
            )?;
            cin = co;
        }
        if arch.cfg.head_up {
            f = Resample::Up2x.cpu(&f);
        }
        set_channels(&mut feat, arch.head_out(), &f);
        let c = arch.cfg.channels;
        let src = feat.channels(arch.cfg.depth_bins, c + cin);
        let mixed = conv(
            w,
            "flow.mix",
            Conv2d::new(c + cin, c, 1),
            ConvNorm::Bias,
            &src,
            None,
        )?;
        set_channels(&mut feat, arch.ctx_offset(Variant::Teacher), &mixed);
    }
    let v = View {
        t: crate::gpu::TensorId(0),
        n: feat.n,
        h: feat.h,
        w: feat.w,
        c_total: feat.c,
        c_off: 0,
        c: arch.cfg.depth_bins,
    };
    let p = SoftmaxParams::over_channels(v);
    let mut src = feat.data.clone();
    softmax::cpu(&mut src, &p, &mut feat.data);
    Ok(feat)
}

/// The full five-frame forward on the CPU (oldest frame first).
pub fn forward(
    w: &Weights,
    rig: &Rig,
    frames: &[FrameInput; PAST_FRAMES],
    ego_state: [f32; STATE],
) -> Result<CpuOutput> {
    let arch = w.arch();
    let cfg = &arch.cfg;
    let lift = cfg.lift();
    let index = PillarIndex::cached(rig, &lift)?;
    let (ih, iw) = (cfg.image_h, cfg.image_w);
    let mut imgs = Vec::new();
    let mut flows = Vec::new();
    for f in frames {
        for img in f.images {
            let p = PreprocessParams::full(f.width, f.height, iw, ih);
            imgs.push(preprocess::cpu(img, &p));
        }
        if let Some(fl) = f.flow {
            flows.push(HostTensor::from_vec(CAMERAS, ih, iw, 2, fl.to_vec()));
        }
    }
    let x = batch(&imgs);
    let flow = (!flows.is_empty()).then(|| batch(&flows));
    let feat = features(w, &arch, &x, flow.as_ref())?;
    let c = cfg.channels;
    let cs = feat.c;
    let grid = lift.grid;
    let mut fb = HostTensor::zeros(1, grid.rows, grid.cols, arch.fb());
    let cur = frames[PAST_FRAMES - 1].pose;
    for (k, frame) in frames.iter().enumerate() {
        let fk = slice_batch(&feat, k * CAMERAS, CAMERAS);
        let layout = FeatLayout {
            t: crate::gpu::TensorId(0),
            cs,
            depth_off: 0,
            ctx_off: arch.ctx_offset(w.variant),
            c,
        };
        let bev = HostTensor::from_vec(
            1,
            grid.rows,
            grid.cols,
            c,
            splat::cpu_gather(&fk.data, layout, &index),
        );
        let m = crate::geometry::warp_matrix(&grid, &frame.pose.inverse().compose(&cur));
        set_channels(&mut fb, k * c, &warp::cpu(&bev, m));
    }
    // BEV exploitation.
    let (ff, hid) = (arch.ff(), arch.hidden);
    let d1 = conv(
        w,
        "bev.fusion.d1",
        Conv2d::new(arch.fb(), arch.fusion, 3).act(Act::Relu),
        ConvNorm::Folded,
        &fb,
        None,
    )?;
    let d2 = conv(
        w,
        "bev.fusion.d2",
        Conv2d::new(arch.fb(), arch.fusion, 3)
            .dilation(2)
            .act(Act::Relu),
        ConvNorm::Folded,
        &fb,
        None,
    )?;
    let mut cat = HostTensor::zeros(1, grid.rows, grid.cols, ff + S_CHANNELS);
    set_channels(&mut cat, 0, &d1);
    set_channels(&mut cat, arch.fusion, &d2);
    let u_tail = |name: &str, x: &HostTensor, res: Option<&HostTensor>| -> Result<HostTensor> {
        let up = Resample::Up2x.cpu(x);
        let t1 = conv(
            w,
            &format!("{name}.conv1"),
            Conv2d::new(hid, S_CHANNELS, 3).act(Act::Relu),
            ConvNorm::Bias,
            &up,
            None,
        )?;
        conv(
            w,
            &format!("{name}.conv2"),
            Conv2d::new(S_CHANNELS, S_CHANNELS, 1),
            ConvNorm::Bias,
            &t1,
            res,
        )
    };
    let h0 = conv(
        w,
        "bev.init.conv",
        Conv2d::new(ff, hid, 3).act(Act::Relu),
        ConvNorm::Folded,
        &cat.channels(0, ff),
        None,
    )?;
    let mut s = vec![u_tail("bev.init", &h0, None)?];
    for t in 1..FUTURE_MAPS {
        let down = Resample::Down2x.cpu(&s[t - 1]);
        set_channels(&mut cat, ff, &down);
        let r = conv(
            w,
            "bev.u.reduce",
            Conv2d::new(ff + S_CHANNELS, hid, 1),
            ConvNorm::Bias,
            &cat,
            None,
        )?;
        let next = u_tail("bev.u", &r, Some(&s[t - 1]))?;
        s.push(next);
    }
    let logits = batch(&s);
    let mut maps = vec![0f32; logits.data.len()];
    let v = View {
        t: crate::gpu::TensorId(0),
        n: FUTURE_MAPS,
        h: logits.h,
        w: logits.w,
        c_total: S_CHANNELS,
        c_off: 0,
        c: S_CHANNELS,
    };
    softmax::cpu(
        &mut logits.data.clone(),
        &SoftmaxParams::class_pairs(v, CLASSES),
        &mut maps,
    );
    let il = if w.variant.has_il() {
        let mut cur =
            HostTensor::from_vec(FUTURE_MAPS, logits.h, logits.w, S_CHANNELS, maps.clone());
        let mut cin = S_CHANNELS;
        for i in 1..=3 {
            cur = conv(
                w,
                &format!("il.conv{i}"),
                Conv2d::new(cin, arch.il_conv, 3).stride(2).act(Act::Relu),
                ConvNorm::Bias,
                &cur,
                None,
            )?;
            cin = arch.il_conv;
        }
        let pooled = se::cpu_pool(&cur);
        let mut inp = pooled.data.clone();
        inp.extend_from_slice(&ego_state);
        let x = HostTensor::from_vec(1, 1, 1, arch.il_in(), inp);
        let h = conv(
            w,
            "il.fc1",
            Conv2d::new(arch.il_in(), arch.il_hidden, 1).act(Act::Relu),
            ConvNorm::Bias,
            &x,
            None,
        )?;
        let t = conv(
            w,
            "il.fc2",
            Conv2d::new(arch.il_hidden, PLAN_STEPS * STATE, 1),
            ConvNorm::Bias,
            &h,
            None,
        )?;
        Some(t.data)
    } else {
        None
    };
    Ok(CpuOutput {
        logits: logits.data,
        maps,
        il,
    })
}
