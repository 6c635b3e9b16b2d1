//! The IVMP networks (S, T, IL) as burn modules, built by walking `ivmp::model::arch::Arch`
//! with the runtime schema's tensor names: images `[30, 3, H, W]` (5 frames x 6 cameras,
//! NCHW) (+ flow `[30, 2, H, W]`) -> F_b `[1, 5C, X', Y']` -> logits S `[11, 8, X, Y]` ->
//! maps M `[11, 8, X, Y]` (+ IL trajectory `[1, 60]`). Import from / export to
//! `ivmp::model::weights::Weights` (OIHW convs, BN as weight/bias/running_mean/running_var).
//! Mirrors `ivmp::model::cpu::forward` layer by layer.

use std::collections::BTreeMap;

use anyhow::{Context, Result, anyhow, bail};
use burn::module::{Module, Param, RunningState};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid, silu, softmax};
use burn::tensor::module::{avg_pool2d, interpolate};
use burn::tensor::ops::{AvgPoolOptions, InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
use ivmp::model::arch::{Arch, MbBlock, PLAN_STEPS, S_CHANNELS, STATE};
use ivmp::model::config::{CAMERAS, CLASSES, FUTURE_MAPS};
use ivmp::model::weights::{BackboneNorm, Weights};
use ivmp::ops::map_pack::Calibration;

use crate::lift::LiftPlan;

/// Reads tensor `name` of `w` as a burn tensor of rank `D` with its schema shape.
fn tensor<const D: usize>(w: &Weights, name: &str, dev: &Device) -> Result<Tensor<D>> {
    let (shape, data) = w
        .tensors
        .get(name)
        .ok_or_else(|| anyhow!("weights lack tensor {name:?}"))?;
    if shape.len() != D {
        bail!(
            "tensor {name:?} has rank {} where {D} is needed",
            shape.len()
        );
    }
    Ok(Tensor::from_data(
        TensorData::new(data.clone(), shape.clone()),
        dev,
    ))
}

/// A tensor's values on the host, row-major.
pub(crate) fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .expect("f32 tensor")
        .to_vec()
}

/// Collects (name -> shape, data) when exporting.
type Sink = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

fn put<const D: usize>(out: &mut Sink, name: &str, t: &Tensor<D>) {
    out.insert(name.to_string(), (t.dims().to_vec(), values(t)));
}

/// Whether dense convs run as matrix products (`crate::conv`); `IVMP_TRAIN_CONV=burn` keeps
/// burn's own conv kernels everywhere (the reference the profile compares against).
pub fn matmul_convs() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("IVMP_TRAIN_CONV").map_or(true, |v| v != "burn"))
}

/// One conv of the training graph: dense ones (groups 1) as matrix products, depthwise ones
/// with burn's kernel, whose depthwise path beats shifted taps (`examples/convbench`).
fn conv(c: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    if c.groups == 1 && matmul_convs() {
        crate::conv::conv2d(
            x,
            c.weight.val(),
            c.bias.as_ref().map(|b| b.val()),
            crate::conv::ConvGeom {
                k: c.kernel_size[0],
                stride: c.stride[0],
                dil: c.dilation[0],
                groups: 1,
            },
        )
    } else {
        c.forward(x)
    }
}

/// Bilinear 2x up (align_corners = false, as the runtime): `crate::resample`, or burn's own
/// `interpolate` under `IVMP_TRAIN_CONV=burn` (the trainer before issue 15).
fn up2x(x: Tensor<4>) -> Tensor<4> {
    if matmul_convs() {
        crate::resample::up2x(x)
    } else {
        interpolate(
            x,
            // burn's default is align_corners = true; the runtime (and PyTorch) use false.
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(false)
                .with_scale_factor([2.0, 2.0]),
        )
    }
}

/// 2x2 mean: `crate::resample`, or burn's `avg_pool2d` under `IVMP_TRAIN_CONV=burn`.
fn down2x(x: Tensor<4>) -> Tensor<4> {
    if matmul_convs() {
        crate::resample::down2x(x)
    } else {
        avg_pool2d(x, AvgPoolOptions::new([2, 2]).with_stride([2, 2]))
    }
}

/// Geometry of one conv: "same" padding `dil * (k - 1) / 2`, as the runtime's `Conv2d::new`.
#[derive(Clone, Copy)]
struct Spec {
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    dil: usize,
    groups: usize,
}

fn spec(cin: usize, cout: usize, k: usize) -> Spec {
    Spec {
        cin,
        cout,
        k,
        stride: 1,
        dil: 1,
        groups: 1,
    }
}

impl Spec {
    fn stride(mut self, s: usize) -> Self {
        self.stride = s;
        self
    }
    fn dil(mut self, d: usize) -> Self {
        self.dil = d;
        self
    }
    fn groups(mut self, g: usize) -> Self {
        self.groups = g;
        self
    }
    fn conv(self, w: &Weights, wname: &str, bname: Option<&str>, dev: &Device) -> Result<Conv2d> {
        let p = self.dil * (self.k - 1) / 2;
        let mut c = Conv2dConfig::new([self.cin, self.cout], [self.k, self.k])
            .with_stride([self.stride, self.stride])
            .with_dilation([self.dil, self.dil])
            .with_groups(self.groups)
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_bias(bname.is_some())
            .init(dev);
        c.weight = Param::from_tensor(tensor::<4>(w, wname, dev)?);
        if let Some(b) = bname {
            c.bias = Some(Param::from_tensor(tensor::<1>(w, b, dev)?));
        }
        Ok(c)
    }
}

/// A conv with its own bias (`{name}.weight`, `{name}.bias`).
fn conv_b(w: &Weights, name: &str, s: Spec, dev: &Device) -> Result<Conv2d> {
    s.conv(
        w,
        &format!("{name}.weight"),
        Some(&format!("{name}.bias")),
        dev,
    )
}

fn put_conv_b(out: &mut Sink, name: &str, c: &Conv2d) {
    put(out, &format!("{name}.weight"), &c.weight.val());
    if let Some(b) = &c.bias {
        put(out, &format!("{name}.bias"), &b.val());
    }
}

/// conv (no bias) + BatchNorm: `{name}.conv.weight`, `{name}.bn.{weight,bias,running_*}`.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: BatchNorm,
    /// Normalise by each frame's statistics in training and inference alike (a backbone BN
    /// of a `backbone_norm = frame` net; [`frame_bn`]); otherwise burn's BatchNorm.
    #[module(skip)]
    pub frame: bool,
}

/// BatchNorm by each frame's own statistics: `[6F, C, H, W]`, every run of six images
/// normalised by its mean and biased variance per channel, then gamma and beta (what
/// `ops::norm` computes in the engine). The running statistics are neither read nor updated.
pub fn frame_bn(y: Tensor<4>, bn: &BatchNorm) -> Tensor<4> {
    let [n, c, h, w] = y.dims();
    let g = y.reshape([n / CAMERAS, CAMERAS, c, h * w]);
    let mean = g.clone().mean_dims(&[1, 3]);
    let d = g - mean;
    let var = d.clone().powi_scalar(2).mean_dims(&[1, 3]);
    let x = d / (var + bn.epsilon).sqrt();
    let gamma = bn.gamma.val().reshape([1, 1, c, 1]);
    let beta = bn.beta.val().reshape([1, 1, c, 1]);
    (x * gamma + beta).reshape([n, c, h, w])
}

impl ConvBn {
    fn load(w: &Weights, name: &str, s: Spec, frame: bool, dev: &Device) -> Result<ConvBn> {
        let conv = s.conv(w, &format!("{name}.conv.weight"), None, dev)?;
        let mut bn = BatchNormConfig::new(s.cout)
            .with_epsilon(ivmp::model::arch::BN_EPS as f64)
            .init(dev);
        // burn calls the affine parameters gamma/beta; the runtime schema uses PyTorch's names.
        bn.gamma = Param::from_tensor(tensor::<1>(w, &format!("{name}.bn.weight"), dev)?);
        bn.beta = Param::from_tensor(tensor::<1>(w, &format!("{name}.bn.bias"), dev)?);
        bn.running_mean =
            RunningState::new(tensor::<1>(w, &format!("{name}.bn.running_mean"), dev)?);
        bn.running_var = RunningState::new(tensor::<1>(w, &format!("{name}.bn.running_var"), dev)?);
        Ok(ConvBn { conv, bn, frame })
    }
    fn export(&self, out: &mut Sink, name: &str) {
        put(out, &format!("{name}.conv.weight"), &self.conv.weight.val());
        put(out, &format!("{name}.bn.weight"), &self.bn.gamma.val());
        put(out, &format!("{name}.bn.bias"), &self.bn.beta.val());
        put(
            out,
            &format!("{name}.bn.running_mean"),
            // `value()` may lag one update behind; a checkpoint needs the latest.
            &self.bn.running_mean.value_sync(),
        );
        put(
            out,
            &format!("{name}.bn.running_var"),
            &self.bn.running_var.value_sync(),
        );
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = conv(&self.conv, x);
        if self.frame {
            frame_bn(y, &self.bn)
        } else {
            self.bn.forward(y)
        }
    }
}

/// One MBConv block (expand 1x1, depthwise kxk, SE, project 1x1; residual when the shape
/// is kept).
#[derive(Module, Debug)]
pub struct MbConv {
    pub expand: Option<ConvBn>,
    pub dw: ConvBn,
    pub se_fc1: Conv2d,
    pub se_fc2: Conv2d,
    pub project: ConvBn,
}

impl MbConv {
    fn load(w: &Weights, p: &str, b: &MbBlock, dev: &Device) -> Result<MbConv> {
        let frame = w.backbone_norm == BackboneNorm::Frame;
        let m = b.mid();
        Ok(MbConv {
            expand: if b.expand != 1 {
                Some(ConvBn::load(
                    w,
                    &format!("{p}.expand"),
                    spec(b.cin, m, 1),
                    frame,
                    dev,
                )?)
            } else {
                None
            },
            dw: ConvBn::load(
                w,
                &format!("{p}.dw"),
                spec(m, m, b.k).stride(b.stride).groups(m),
                frame,
                dev,
            )?,
            se_fc1: conv_b(w, &format!("{p}.se.fc1"), spec(m, b.se_hidden, 1), dev)?,
            se_fc2: conv_b(w, &format!("{p}.se.fc2"), spec(b.se_hidden, m, 1), dev)?,
            project: ConvBn::load(w, &format!("{p}.project"), spec(m, b.cout, 1), frame, dev)?,
        })
    }
    fn export(&self, out: &mut Sink, p: &str) {
        if let Some(e) = &self.expand {
            e.export(out, &format!("{p}.expand"));
        }
        self.dw.export(out, &format!("{p}.dw"));
        put_conv_b(out, &format!("{p}.se.fc1"), &self.se_fc1);
        put_conv_b(out, &format!("{p}.se.fc2"), &self.se_fc2);
        self.project.export(out, &format!("{p}.project"));
    }
    fn forward(&self, x: Tensor<4>, residual: bool) -> Tensor<4> {
        let e = match &self.expand {
            Some(c) => silu(c.forward(x.clone())),
            None => x.clone(),
        };
        let d = silu(self.dw.forward(e));
        // SE: spatial mean -> 1x1 -> SiLU -> 1x1 -> sigmoid gate per channel.
        let s = d.clone().mean_dims(&[2, 3]);
        let s = sigmoid(conv(&self.se_fc2, silu(conv(&self.se_fc1, s))));
        let y = self.project.forward(d * s);
        if residual { y + x } else { y }
    }
}

/// The IL head's linear layers, PyTorch layout `[out, in]`.
#[derive(Module, Debug)]
pub struct Linear {
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl Linear {
    fn load(w: &Weights, name: &str, dev: &Device) -> Result<Linear> {
        Ok(Linear {
            weight: Param::from_tensor(tensor::<2>(w, &format!("{name}.weight"), dev)?),
            bias: Param::from_tensor(tensor::<1>(w, &format!("{name}.bias"), dev)?),
        })
    }
    fn export(&self, out: &mut Sink, name: &str) {
        put(out, &format!("{name}.weight"), &self.weight.val());
        put(out, &format!("{name}.bias"), &self.bias.val());
    }
    /// `[n, in]` -> `[n, out]`.
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight.val().transpose()) + self.bias.val().unsqueeze_dim(0)
    }
}

#[derive(Module, Debug)]
pub struct IlHead {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
    pub conv3: Conv2d,
    pub fc1: Linear,
    pub fc2: Linear,
}

/// The planner's learned cost weights w (`planner.*`) and how it reads the maps (the
/// weights' `map_pos_weight`, not learned).
#[derive(Module, Debug)]
pub struct PlannerW {
    pub w_map: Param<Tensor<1>>,
    pub w_route: Param<Tensor<1>>,
    pub w_lane: Param<Tensor<1>>,
    pub w_comfort: Param<Tensor<1>>,
    #[module(skip)]
    pub calibration: Calibration,
}

impl PlannerW {
    /// The nine weights in feature order: vehicle, pedestrian, non-drivable, route, lane,
    /// lon, lat, jerk, curvature (`[9]`).
    pub fn vector(&self) -> Tensor<1> {
        Tensor::cat(
            vec![
                self.w_map.val(),
                self.w_route.val(),
                self.w_lane.val(),
                self.w_comfort.val(),
            ],
            0,
        )
    }
}

/// Every trainable tensor of one variant.
#[derive(Module, Debug)]
pub struct IvmpNet {
    pub stem: ConvBn,
    pub blocks: Vec<MbConv>,
    pub head: Conv2d,
    /// `backbone.skip` (configs with `head_up`).
    pub skip: Option<Conv2d>,
    pub flow: Vec<ConvBn>,
    pub flow_mix: Option<Conv2d>,
    pub fusion_d1: ConvBn,
    pub fusion_d2: ConvBn,
    pub init_conv: ConvBn,
    pub init_conv1: Conv2d,
    pub init_conv2: Conv2d,
    pub u_reduce: Conv2d,
    pub u_conv1: Conv2d,
    pub u_conv2: Conv2d,
    pub il: Option<IlHead>,
    pub planner: PlannerW,
}

/// What the forward of one window produces.
pub struct Output {
    /// F_b `[1, 5C, X', Y']`.
    pub fb: Tensor<4>,
    /// S `[11, 8, X, Y]`.
    pub logits: Tensor<4>,
    /// IL trajectory `[1, 60]`.
    pub il: Option<Tensor<2>>,
    /// The lift's depth distribution pi `[30, D, fh, fw]` (set by `forward`; a chunk's is
    /// in [`ChunkOutput`]).
    pub depth: Option<Tensor<4>>,
}

/// What the forward of a chunk produces.
pub struct ChunkOutput {
    /// The lift's depth distribution pi `[6F, D, fh, fw]` (depth supervision).
    pub depth: Tensor<4>,
    /// The context the lift splats `[6F, C, fh, fw]` (the auxiliary semantic loss reads
    /// its first four channels).
    pub ctx: Tensor<4>,
    /// Per window, oldest first.
    pub wins: Vec<Output>,
}

/// One chunk's network inputs on the device (F frames, K = F - 4 windows).
pub struct Input {
    /// `[6F, 3, H, W]`, normalised as the runtime's preprocess.
    pub images: Tensor<4>,
    /// `[6F, 2, H, W]` optical flow (teacher only).
    pub flow: Option<Tensor<4>>,
    /// Ego state at each window's t0 in its own frame `[K, 6]` (IL head input).
    pub ego: Tensor<2>,
}

impl IvmpNet {
    /// Every BatchNorm of the net, in a fixed order (precise BN sets their momentum).
    pub fn batch_norms_mut(&mut self) -> Vec<&mut BatchNorm> {
        let mut v: Vec<&mut BatchNorm> = vec![&mut self.stem.bn];
        for b in &mut self.blocks {
            if let Some(e) = &mut b.expand {
                v.push(&mut e.bn);
            }
            v.push(&mut b.dw.bn);
            v.push(&mut b.project.bn);
        }
        for f in &mut self.flow {
            v.push(&mut f.bn);
        }
        v.push(&mut self.fusion_d1.bn);
        v.push(&mut self.fusion_d2.bn);
        v.push(&mut self.init_conv.bn);
        v
    }

    /// Builds the variant's modules from `w` (checked against the schema first).
    pub fn from_weights(w: &Weights, dev: &Device) -> Result<IvmpNet> {
        // Validate names and shapes the same way the runtime does.
        let bytes = w.to_bytes().context("serialising weights")?;
        Weights::from_bytes(&bytes, std::path::Path::new("<import>"))
            .context("weights do not match the schema")?;
        let arch = w.arch();
        let c = arch.cfg.channels;
        let frame = w.backbone_norm == BackboneNorm::Frame;
        let blocks = arch
            .blocks
            .iter()
            .enumerate()
            .map(|(i, b)| MbConv::load(w, &format!("backbone.blocks.{i}"), b, dev))
            .collect::<Result<Vec<_>>>()?;
        let (mut flow, mut flow_mix) = (Vec::new(), None);
        if w.variant.has_flow() {
            let mut cin = 2;
            for (i, &co) in arch.flow.iter().enumerate() {
                flow.push(ConvBn::load(
                    w,
                    &format!("flow.conv{}", i + 1),
                    spec(cin, co, 3).stride(arch.flow_stride(i)),
                    frame,
                    dev,
                )?);
                cin = co;
            }
            flow_mix = Some(conv_b(w, "flow.mix", spec(c + cin, c, 1), dev)?);
        }
        let (ff, hid) = (arch.ff(), arch.hidden);
        let il = if w.variant.has_il() {
            let ic = arch.il_conv;
            Some(IlHead {
                conv1: conv_b(w, "il.conv1", spec(S_CHANNELS, ic, 3).stride(2), dev)?,
                conv2: conv_b(w, "il.conv2", spec(ic, ic, 3).stride(2), dev)?,
                conv3: conv_b(w, "il.conv3", spec(ic, ic, 3).stride(2), dev)?,
                fc1: Linear::load(w, "il.fc1", dev)?,
                fc2: Linear::load(w, "il.fc2", dev)?,
            })
        } else {
            None
        };
        Ok(IvmpNet {
            stem: ConvBn::load(
                w,
                "backbone.stem",
                spec(3, arch.stem, 3).stride(2),
                frame,
                dev,
            )?,
            blocks,
            head: conv_b(
                w,
                "backbone.head",
                spec(arch.last_channels(), arch.head_out(), 1),
                dev,
            )?,
            skip: match arch.skip_from() {
                Some((_, cin)) => Some(conv_b(
                    w,
                    "backbone.skip",
                    spec(cin, arch.head_out(), 1),
                    dev,
                )?),
                None => None,
            },
            flow,
            flow_mix,
            fusion_d1: ConvBn::load(
                w,
                "bev.fusion.d1",
                spec(arch.fb(), arch.fusion, 3),
                false,
                dev,
            )?,
            fusion_d2: ConvBn::load(
                w,
                "bev.fusion.d2",
                spec(arch.fb(), arch.fusion, 3).dil(2),
                false,
                dev,
            )?,
            init_conv: ConvBn::load(w, "bev.init.conv", spec(ff, hid, 3), false, dev)?,
            init_conv1: conv_b(w, "bev.init.conv1", spec(hid, S_CHANNELS, 3), dev)?,
            init_conv2: conv_b(w, "bev.init.conv2", spec(S_CHANNELS, S_CHANNELS, 1), dev)?,
            u_reduce: conv_b(w, "bev.u.reduce", spec(ff + S_CHANNELS, hid, 1), dev)?,
            u_conv1: conv_b(w, "bev.u.conv1", spec(hid, S_CHANNELS, 3), dev)?,
            u_conv2: conv_b(w, "bev.u.conv2", spec(S_CHANNELS, S_CHANNELS, 1), dev)?,
            il,
            planner: PlannerW {
                w_map: Param::from_tensor(tensor::<1>(w, "planner.w_map", dev)?),
                w_route: Param::from_tensor(tensor::<1>(w, "planner.w_route", dev)?),
                w_lane: Param::from_tensor(tensor::<1>(w, "planner.w_lane", dev)?),
                w_comfort: Param::from_tensor(tensor::<1>(w, "planner.w_comfort", dev)?),
                calibration: w.calibration,
            },
        })
    }

    /// The runtime weights of this net; `like` gives config, variant and metadata.
    pub fn to_weights(&self, like: &Weights) -> Result<Weights> {
        let mut t = Sink::new();
        self.stem.export(&mut t, "backbone.stem");
        for (i, b) in self.blocks.iter().enumerate() {
            b.export(&mut t, &format!("backbone.blocks.{i}"));
        }
        put_conv_b(&mut t, "backbone.head", &self.head);
        if let Some(sk) = &self.skip {
            put_conv_b(&mut t, "backbone.skip", sk);
        }
        for (i, f) in self.flow.iter().enumerate() {
            f.export(&mut t, &format!("flow.conv{}", i + 1));
        }
        if let Some(m) = &self.flow_mix {
            put_conv_b(&mut t, "flow.mix", m);
        }
        self.fusion_d1.export(&mut t, "bev.fusion.d1");
        self.fusion_d2.export(&mut t, "bev.fusion.d2");
        self.init_conv.export(&mut t, "bev.init.conv");
        put_conv_b(&mut t, "bev.init.conv1", &self.init_conv1);
        put_conv_b(&mut t, "bev.init.conv2", &self.init_conv2);
        put_conv_b(&mut t, "bev.u.reduce", &self.u_reduce);
        put_conv_b(&mut t, "bev.u.conv1", &self.u_conv1);
        put_conv_b(&mut t, "bev.u.conv2", &self.u_conv2);
        if let Some(il) = &self.il {
            put_conv_b(&mut t, "il.conv1", &il.conv1);
            put_conv_b(&mut t, "il.conv2", &il.conv2);
            put_conv_b(&mut t, "il.conv3", &il.conv3);
            il.fc1.export(&mut t, "il.fc1");
            il.fc2.export(&mut t, "il.fc2");
        }
        put(&mut t, "planner.w_map", &self.planner.w_map.val());
        put(&mut t, "planner.w_route", &self.planner.w_route.val());
        put(&mut t, "planner.w_lane", &self.planner.w_lane.val());
        put(&mut t, "planner.w_comfort", &self.planner.w_comfort.val());
        let w = Weights {
            config: like.config.clone(),
            variant: like.variant,
            backbone_norm: if self.stem.frame {
                BackboneNorm::Frame
            } else {
                BackboneNorm::Running
            },
            calibration: self.planner.calibration,
            tensors: t,
            metadata: like.metadata.clone(),
        };
        // The export must be exactly the schema.
        Weights::from_bytes(&w.to_bytes()?, std::path::Path::new("<export>"))
            .context("exported weights do not match the runtime schema")?;
        Ok(w)
    }

    /// Exports an inference snapshot (what a checkpoint holds).
    pub fn valid_weights(&self, like: &Weights) -> Result<Weights> {
        self.valid().to_weights(like)
    }

    /// Per-camera features: `[n, 3, H, W]` (+ flow) -> (depth distribution `[n, D, fh, fw]`,
    /// context `[n, C, fh, fw]`).
    pub fn features(
        &self,
        arch: &Arch,
        x: Tensor<4>,
        flow: Option<Tensor<4>>,
    ) -> Result<(Tensor<4>, Tensor<4>)> {
        let mut cur = silu(self.stem.forward(x));
        let skip_at = arch.skip_from().map(|(i, _)| i);
        let mut skip_src = None;
        for (i, (b, m)) in arch.blocks.iter().zip(&self.blocks).enumerate() {
            cur = m.forward(cur, b.residual());
            if skip_at == Some(i) {
                skip_src = Some(cur.clone());
            }
        }
        let mut head = conv(&self.head, cur);
        if let Some(sk) = &self.skip {
            // head_up: the head at the trunk's stride, 2x up, plus the skip (as the runtime).
            let src = skip_src.ok_or_else(|| anyhow!("backbone.skip has no source block"))?;
            head = up2x(head) + conv(sk, src);
        }
        let (d, c) = (arch.cfg.depth_bins, arch.cfg.channels);
        let depth = softmax(head.clone().narrow(1, 0, d), 1);
        let mut ctx = head.narrow(1, d, c);
        if let Some(mix) = &self.flow_mix {
            let mut f = flow.ok_or_else(|| anyhow!("the teacher needs optical flow input"))?;
            for l in &self.flow {
                f = silu(l.forward(f));
            }
            if arch.cfg.head_up {
                f = up2x(f);
            }
            ctx = conv(mix, Tensor::cat(vec![ctx, f], 1));
        }
        Ok((depth, ctx))
    }

    /// The forward of one window (five frames); `plan` holds its lift and warp gathers.
    pub fn forward(&self, arch: &Arch, input: &Input, plan: &LiftPlan) -> Result<Output> {
        let mut c = self.forward_chunk(arch, input, plan)?;
        anyhow::ensure!(
            c.wins.len() == 1,
            "forward takes one window, the plan has {}",
            c.wins.len()
        );
        let mut o = c.wins.pop().expect("one window");
        o.depth = Some(c.depth);
        Ok(o)
    }

    /// The forward of a chunk of K windows that share their F = K + 4 frames: every frame
    /// goes through the backbone and the lift once; the BEV part runs per window (a batch
    /// of K BEV passes measured slower per window than K single ones on burn's CPU backend,
    /// and per-window BatchNorm statistics are what deployment sees).
    pub fn forward_chunk(
        &self,
        arch: &Arch,
        input: &Input,
        plan: &LiftPlan,
    ) -> Result<ChunkOutput> {
        let (depth, ctx) = crate::util::phase("forward: backbone", || {
            self.features(arch, input.images.clone(), input.flow.clone())
        })?;
        Ok(self.lift_and_bev(arch, input, plan, depth, ctx))
    }

    /// The chunk's windows from the frames' features (`depth`, `ctx`: [`IvmpNet::features`]):
    /// lift, splat and warps, then each window's BEV part.
    pub fn lift_and_bev(
        &self,
        arch: &Arch,
        input: &Input,
        plan: &LiftPlan,
        depth: Tensor<4>,
        ctx: Tensor<4>,
    ) -> ChunkOutput {
        let fbs = crate::util::phase("forward: lift, splat, warps", || {
            plan.apply_windows(depth.clone(), ctx.clone())
        });
        let k = fbs.len();
        let wins = fbs
            .into_iter()
            .enumerate()
            .map(|(i, fb)| {
                let ego = if k == 1 {
                    input.ego.clone()
                } else {
                    input.ego.clone().narrow(0, i, 1)
                };
                crate::util::phase("forward: BEV part", || self.bev(arch, fb, ego))
            })
            .collect();
        ChunkOutput { depth, ctx, wins }
    }

    /// [`IvmpNet::forward_chunk`] with the backbone run on one frame's six images at a time:
    /// in training mode its BatchNorms then normalise by one frame's statistics, as a
    /// streaming engine that normalised by the frame it computes would (`examples/bn_modes`).
    pub fn forward_chunk_framewise(
        &self,
        arch: &Arch,
        input: &Input,
        plan: &LiftPlan,
    ) -> Result<ChunkOutput> {
        let frames = input.images.dims()[0] / CAMERAS;
        let mut depths = Vec::with_capacity(frames);
        let mut ctxs = Vec::with_capacity(frames);
        for f in 0..frames {
            let img = input.images.clone().narrow(0, f * CAMERAS, CAMERAS);
            let flow = input
                .flow
                .clone()
                .map(|x| x.narrow(0, f * CAMERAS, CAMERAS));
            let (d, c) = self.features(arch, img, flow)?;
            depths.push(d);
            ctxs.push(c);
        }
        let (depth, ctx) = (Tensor::cat(depths, 0), Tensor::cat(ctxs, 0));
        Ok(self.lift_and_bev(arch, input, plan, depth, ctx))
    }

    /// The BEV part of one window: F_b `[1, 5C, X', Y']` (+ ego `[1, 6]` for IL) -> logits
    /// (+ IL trajectory).
    fn bev(&self, arch: &Arch, fb: Tensor<4>, ego: Tensor<2>) -> Output {
        let d1 = relu(self.fusion_d1.forward(fb.clone()));
        let d2 = relu(self.fusion_d2.forward(fb.clone()));
        let ff = Tensor::cat(vec![d1, d2], 1);
        let h0 = relu(self.init_conv.forward(ff.clone()));
        let mut s = vec![conv(
            &self.init_conv2,
            relu(conv(&self.init_conv1, up2x(h0))),
        )];
        for _ in 1..FUTURE_MAPS {
            let prev = s.last().expect("S_t0").clone();
            let down = down2x(prev.clone());
            let r = conv(&self.u_reduce, Tensor::cat(vec![ff.clone(), down], 1));
            let next = prev + conv(&self.u_conv2, relu(conv(&self.u_conv1, up2x(r))));
            s.push(next);
        }
        let logits = Tensor::cat(s, 0);
        let il = self.il.as_ref().map(|h| {
            let m = maps(logits.clone());
            let x = relu(conv(&h.conv1, m));
            let x = relu(conv(&h.conv2, x));
            let x = relu(conv(&h.conv3, x));
            let pooled = x
                .mean_dims(&[2, 3])
                .reshape([1, FUTURE_MAPS * arch.il_conv]);
            let inp = Tensor::cat(vec![pooled, ego], 1);
            let t = h.fc2.forward(relu(h.fc1.forward(inp)));
            debug_assert_eq!(t.dims(), [1, PLAN_STEPS * STATE]);
            t
        });
        Output {
            fb,
            logits,
            il,
            depth: None,
        }
    }
}

/// Per-class two-way softmax: S `[11, 8, X, Y]` -> M `[11, 8, X, Y]` (channel 2c = class c).
pub fn maps(logits: Tensor<4>) -> Tensor<4> {
    let [n, ch, h, w] = logits.dims();
    softmax(logits.reshape([n, CLASSES, 2, h, w]), 2).reshape([n, ch, h, w])
}
