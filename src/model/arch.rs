//! The IVMP network architecture as data: layer hyper-parameters and the weight schema (PyTorch
//! names and layouts) per config and variant. The runtime graph (`net.rs`), the CPU reference
//! (`cpu.rs`), the weight loader and the trainer all walk this one description.
//!
//! Student (per frame): 6 images `[6, H, W, 3]` -> EfficientNet-style backbone (stem, MBConv
//! blocks with depthwise convs, SE, SiLU) -> head 1x1 -> `[6, fh, fw, D + C]` (depth logits,
//! context; with `head_up` the head's output at the trunk's stride is 2x upsampled and
//! `backbone.skip`, a 1x1 of the last block at the lift's stride, is added) -> softmax over
//! depth -> lift + splat -> BEV `[1, X', Y', C]`; five frames (ring + SE(2) warps) -> F_b
//! `[1, X', Y', 5C]` -> fusion (two parallel 3x3 convs, dilation 1 and 2) -> F_f
//! `[1, X', Y', Cf]` -> init (3x3 conv, U) -> S_t0; ten recurrent steps
//! S_t = S_{t-1} + U(concat(F_f, down(S_{t-1}))) -> S `[11, X, Y, 8]` -> per-class two-way
//! softmax -> M `[11, X, Y, 8]` (channel 2c = class c, 2c + 1 = not class c).
//! U(z) = conv1x1(relu(conv3x3(up2x(reduce1x1(z))))): the linear 1x1 `reduce` runs before the
//! bilinear 2x (they commute exactly: both are linear and bilinear weights sum to one), which
//! keeps the high-resolution convs narrow.
//! Teacher: plus a flow backbone on `[6, H, W, 2]` optical flow -> f' `[6, fh, fw, C]`, and a
//! 1x1 `mix` of concat(f, f') -> f before the lift.
//! IL: plus a head on M: per-map 3 strided 3x3 convs, global mean, concat the ego state, two
//! linear layers -> ten future states `[10, 6]`.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::config::{CLASSES, FUTURE_MAPS, ModelConfig, PAST_FRAMES};

/// The planner's learned cost weights as the weights file holds them, with the values a fresh
/// model starts from (`Weights::random`, a training from scratch): the planner's defaults,
/// `plan::cost::CostWeights::DEFAULT` in the same order (asserted in `lib.rs`).
pub const PLANNER_INIT: [(&str, &[f32]); 4] = [
    ("planner.w_map", &[20.0, 40.0, 10.0]),
    ("planner.w_route", &[1.0]),
    ("planner.w_lane", &[2.0]),
    ("planner.w_comfort", &[2.0, 2.0, 1.0, 20.0]),
];
/// Which network a weights file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Variant {
    /// IVMP-S, distilled from the teacher.
    Student,
    /// IVMP-T, with optical flow.
    Teacher,
    /// IVMP-S-ND: the student graph trained without distillation.
    StudentNd,
    /// Imitation baseline: regresses the trajectory from M.
    Il,
}

impl Variant {
    /// Every variant.
    pub const ALL: [Variant; 4] = [
        Variant::Student,
        Variant::Teacher,
        Variant::StudentNd,
        Variant::Il,
    ];
    /// The variant's name, as weights files store it in their metadata (`ivmp-s`, `ivmp-t`,
    /// `ivmp-s-nd`, `ivmp-il`).
    pub fn name(self) -> &'static str {
        match self {
            Variant::Student => "ivmp-s",
            Variant::Teacher => "ivmp-t",
            Variant::StudentNd => "ivmp-s-nd",
            Variant::Il => "ivmp-il",
        }
    }
    /// Parses a variant name or its short forms (`student`/`s`, `teacher`/`t`, `student-nd`/`s-nd`,
    /// `il`); an unknown name is an `Error::Param`.
    pub fn parse(s: &str) -> Result<Variant> {
        match s {
            "ivmp-s" | "student" | "s" => Ok(Variant::Student),
            "ivmp-t" | "teacher" | "t" => Ok(Variant::Teacher),
            "ivmp-s-nd" | "student-nd" | "s-nd" => Ok(Variant::StudentNd),
            "ivmp-il" | "il" => Ok(Variant::Il),
            _ => Err(Error::param(
                "variant",
                format!("unknown variant {s:?} (ivmp-s, ivmp-t, ivmp-s-nd, ivmp-il)"),
            )),
        }
    }
    /// Whether the network has the optical-flow branch (the teacher).
    pub fn has_flow(self) -> bool {
        self == Variant::Teacher
    }
    /// Whether the network has the imitation-learning head.
    pub fn has_il(self) -> bool {
        self == Variant::Il
    }
}

/// One MBConv block (EfficientNet): optional 1x1 expand, depthwise kxk (stride), SE, 1x1
/// project; residual when stride 1 and cin == cout. BN after every conv, SiLU after expand/dw.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MbBlock {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Expansion ratio of the 1x1 expand conv (1: no expand conv).
    pub expand: usize,
    /// Depthwise kernel size.
    pub k: usize,
    /// Depthwise stride (1 or 2).
    pub stride: usize,
    /// Hidden units of the SE block (cin / 4, at least 1).
    pub se_hidden: usize,
}

impl MbBlock {
    /// Channels inside the block (`cin * expand`).
    pub fn mid(&self) -> usize {
        self.cin * self.expand
    }
    /// Whether the block adds its input (stride 1 and cin == cout).
    pub fn residual(&self) -> bool {
        self.stride == 1 && self.cin == self.cout
    }
}

/// The layer hyper-parameters of one config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Arch {
    /// The config the architecture is for.
    pub cfg: ModelConfig,
    /// Stem (3x3, stride 2) output channels.
    pub stem: usize,
    /// The MBConv blocks, in order.
    pub blocks: Vec<MbBlock>,
    /// Fusion: channels of each of the two parallel branches (F_f has twice as many).
    pub fusion: usize,
    /// Hidden channels of the init conv and of U.
    pub hidden: usize,
    /// Flow backbone channels: one stride-2 3x3 conv each (log2(stride) of them).
    pub flow: Vec<usize>,
    /// IL head: channels of its three convs.
    pub il_conv: usize,
    /// IL head: hidden units of `il.fc1`.
    pub il_hidden: usize,
}

/// Logit channels of S and M: two per class.
pub const S_CHANNELS: usize = 2 * CLASSES;
/// Floats per trajectory state: x, y, heading, curvature, speed, accel.
pub const STATE: usize = 6;
/// States per planned trajectory (0.5 s apart).
pub const PLAN_STEPS: usize = 10;
/// PyTorch's BatchNorm eps.
pub const BN_EPS: f32 = 1e-5;

fn mb(cin: usize, cout: usize, expand: usize, k: usize, stride: usize) -> MbBlock {
    MbBlock {
        cin,
        cout,
        expand,
        k,
        stride,
        se_hidden: (cin / 4).max(1),
    }
}

impl Arch {
    /// The architecture of `cfg`: EfficientNet-B0's trunk to stride 16 when `cfg.name` is `paper`,
    /// else a narrow trunk to stride 8.
    pub fn new(cfg: &ModelConfig) -> Arch {
        let (stem, blocks) = if cfg.name == "paper" {
            // EfficientNet-B0 trunk up to stride 16 (stages 1-5).
            (
                32,
                vec![
                    mb(32, 16, 1, 3, 1),
                    mb(16, 24, 6, 3, 2),
                    mb(24, 24, 6, 3, 1),
                    mb(24, 40, 6, 5, 2),
                    mb(40, 40, 6, 5, 1),
                    mb(40, 80, 6, 3, 2),
                    mb(80, 80, 6, 3, 1),
                    mb(80, 80, 6, 3, 1),
                    mb(80, 112, 6, 5, 1),
                    mb(112, 112, 6, 5, 1),
                    mb(112, 112, 6, 5, 1),
                ],
            )
        } else {
            // A narrow EfficientNet-style trunk to stride 8, sized for CPU training. At a
            // smaller config stride the later strided blocks keep their resolution (the same
            // weights: only the depthwise conv's stride differs).
            let mut at = 2;
            let mut s = |down: bool| {
                if down && at < cfg.trunk_stride() {
                    at *= 2;
                    2
                } else {
                    1
                }
            };
            (
                16,
                vec![
                    mb(16, 16, 1, 3, 1),
                    mb(16, 24, 4, 3, s(true)),
                    mb(24, 40, 4, 3, s(true)),
                    mb(40, 40, 4, 3, 1),
                ],
            )
        };
        let paper = cfg.name == "paper";
        Arch {
            cfg: cfg.clone(),
            stem,
            blocks,
            fusion: if paper { 64 } else { 16 },
            hidden: if paper { 32 } else { 16 },
            flow: if paper {
                vec![16, 32, 48, 64]
            } else {
                vec![16, 24, 32]
            },
            il_conv: 16,
            il_hidden: 64,
        }
    }

    /// Channels of the head output: depth logits then context.
    pub fn head_out(&self) -> usize {
        self.cfg.depth_bins + self.cfg.channels
    }
    /// Channels of the per-camera feature tensor: [depth logits | context | (teacher: flow
    /// features | mixed context)], padded to a multiple of 4 so per-frame batch slices stay
    /// aligned to 256-byte storage offsets.
    pub fn feat_channels(&self, variant: Variant) -> usize {
        let mut c = self.head_out();
        if variant.has_flow() {
            c += self.flow_out() + self.cfg.channels;
        }
        c.div_ceil(4) * 4
    }
    /// Channel offset of the context the lift uses.
    pub fn ctx_offset(&self, variant: Variant) -> usize {
        if variant.has_flow() {
            self.head_out() + self.flow_out()
        } else {
            self.cfg.depth_bins
        }
    }
    /// The stride of flow conv `i` (0-based): 2 until the branch reaches the config's
    /// feature stride, then 1 (small4's last flow conv keeps its resolution).
    pub fn flow_stride(&self, i: usize) -> usize {
        if (2usize << i) <= self.cfg.trunk_stride() {
            2
        } else {
            1
        }
    }
    /// With `head_up`: the block whose output `backbone.skip` reads (the last one at the lift's
    /// stride) and its channels; `None` without `head_up` or when no block is at that stride.
    pub fn skip_from(&self) -> Option<(usize, usize)> {
        if !self.cfg.head_up {
            return None;
        }
        let mut at = 2;
        let mut found = None;
        for (i, b) in self.blocks.iter().enumerate() {
            at *= b.stride;
            if at == self.cfg.stride {
                found = Some((i, b.cout));
            }
        }
        found
    }
    /// Channels of the flow backbone's output (its last conv); 0 without one.
    pub fn flow_out(&self) -> usize {
        self.flow.last().copied().unwrap_or(0)
    }
    /// Output channels of the backbone trunk before the head.
    pub fn last_channels(&self) -> usize {
        self.blocks.last().map_or(self.stem, |b| b.cout)
    }
    /// F_f channels.
    pub fn ff(&self) -> usize {
        2 * self.fusion
    }
    /// F_b channels: five frames of C context channels.
    pub fn fb(&self) -> usize {
        PAST_FRAMES * self.cfg.channels
    }
    /// IL input features: per map `il_conv` means, plus the ego state.
    pub fn il_in(&self) -> usize {
        FUTURE_MAPS * self.il_conv + STATE
    }

    /// Every tensor of the variant's weights file, in a stable order, with PyTorch shapes.
    pub fn schema(&self, variant: Variant) -> Vec<(String, Vec<usize>)> {
        let mut s: Vec<(String, Vec<usize>)> = Vec::new();
        let c = self.cfg.channels;
        let conv_bn =
            |s: &mut Vec<(String, Vec<usize>)>, name: &str, o: usize, i: usize, k: usize| {
                s.push((format!("{name}.conv.weight"), vec![o, i, k, k]));
                for p in ["weight", "bias", "running_mean", "running_var"] {
                    s.push((format!("{name}.bn.{p}"), vec![o]));
                }
            };
        let conv_b =
            |s: &mut Vec<(String, Vec<usize>)>, name: &str, o: usize, i: usize, k: usize| {
                s.push((format!("{name}.weight"), vec![o, i, k, k]));
                s.push((format!("{name}.bias"), vec![o]));
            };
        conv_bn(&mut s, "backbone.stem", self.stem, 3, 3);
        for (i, b) in self.blocks.iter().enumerate() {
            let p = format!("backbone.blocks.{i}");
            if b.expand != 1 {
                conv_bn(&mut s, &format!("{p}.expand"), b.mid(), b.cin, 1);
            }
            conv_bn(&mut s, &format!("{p}.dw"), b.mid(), 1, b.k);
            conv_b(&mut s, &format!("{p}.se.fc1"), b.se_hidden, b.mid(), 1);
            conv_b(&mut s, &format!("{p}.se.fc2"), b.mid(), b.se_hidden, 1);
            conv_bn(&mut s, &format!("{p}.project"), b.cout, b.mid(), 1);
        }
        conv_b(
            &mut s,
            "backbone.head",
            self.head_out(),
            self.last_channels(),
            1,
        );
        if let Some((_, cin)) = self.skip_from() {
            conv_b(&mut s, "backbone.skip", self.head_out(), cin, 1);
        }
        if variant.has_flow() {
            let mut cin = 2;
            for (i, &co) in self.flow.iter().enumerate() {
                conv_bn(&mut s, &format!("flow.conv{}", i + 1), co, cin, 3);
                cin = co;
            }
            conv_b(&mut s, "flow.mix", c, c + cin, 1);
        }
        conv_bn(&mut s, "bev.fusion.d1", self.fusion, self.fb(), 3);
        conv_bn(&mut s, "bev.fusion.d2", self.fusion, self.fb(), 3);
        conv_bn(&mut s, "bev.init.conv", self.hidden, self.ff(), 3);
        conv_b(&mut s, "bev.init.conv1", S_CHANNELS, self.hidden, 3);
        conv_b(&mut s, "bev.init.conv2", S_CHANNELS, S_CHANNELS, 1);
        conv_b(
            &mut s,
            "bev.u.reduce",
            self.hidden,
            self.ff() + S_CHANNELS,
            1,
        );
        conv_b(&mut s, "bev.u.conv1", S_CHANNELS, self.hidden, 3);
        conv_b(&mut s, "bev.u.conv2", S_CHANNELS, S_CHANNELS, 1);
        if variant.has_il() {
            conv_b(&mut s, "il.conv1", self.il_conv, S_CHANNELS, 3);
            conv_b(&mut s, "il.conv2", self.il_conv, self.il_conv, 3);
            conv_b(&mut s, "il.conv3", self.il_conv, self.il_conv, 3);
            s.push(("il.fc1.weight".into(), vec![self.il_hidden, self.il_in()]));
            s.push(("il.fc1.bias".into(), vec![self.il_hidden]));
            s.push((
                "il.fc2.weight".into(),
                vec![PLAN_STEPS * STATE, self.il_hidden],
            ));
            s.push(("il.fc2.bias".into(), vec![PLAN_STEPS * STATE]));
        }
        for (name, init) in PLANNER_INIT {
            s.push((name.into(), vec![init.len()]));
        }
        s
    }

    /// Learned parameters of the variant (BN running statistics excluded).
    pub fn parameter_count(&self, variant: Variant) -> usize {
        self.schema(variant)
            .iter()
            .filter(|(n, _)| !n.ends_with("running_mean") && !n.ends_with("running_var"))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }
}

/// The weight schema as markdown (`weights/SCHEMA.md` is this text; a test keeps it current).
pub fn schema_markdown() -> String {
    let mut s = String::from(
        "# Weights schema\n\n\
         Generated by `ivmp::model::arch::schema_markdown()`; `tests/model.rs` fails when this file\n\
         is stale (regenerate with `cargo run --release -- weights-doc > weights/SCHEMA.md`).\n\n\
         Files are safetensors, every tensor f32, PyTorch names and layouts: convolution weights\n\
         OIHW, linear weights [out, in], BatchNorm as `bn.weight`, `bn.bias`, `bn.running_mean`,\n\
         `bn.running_var` (eps 1e-5). The metadata holds `config` (the model config as JSON),\n\
         `variant` (`ivmp-s`, `ivmp-t`, `ivmp-s-nd`, `ivmp-il`), `backbone_norm` and training\n\
         provenance (data seeds, steps). Loading reports every missing, unexpected, mis-shaped,\n\
         non-f32 or non-finite tensor in one error.\n\n\
         `backbone_norm` (schema 2) says how the image backbone's BatchNorms (`backbone.stem`,\n\
         `backbone.blocks.*.{expand,dw,project}`, the teacher's `flow.conv*`) normalise:\n\
         `frame`: by each frame's own statistics over its six images, per channel, as training\n\
         normalises a batch (their running statistics are not read); `running`: by the running\n\
         statistics, folded into the conv at load. Files without the key are schema 1 and read\n\
         as `running`. The BEV part's BatchNorms always use their running statistics (folded).\n\n\
         `map_pos_weight` (schema 3) is a JSON array of four numbers: the positive weights the\n\
         maps' loss gave drivable, lane divider, vehicle and pedestrian in training (the\n\
         trainer's `class_pos_weight`). Such a loss multiplies the odds of class c by its weight,\n\
         so the planner reads p / (p + w (1 - p)) for drivable, vehicle and pedestrian; the maps\n\
         M themselves are left as the network gives them. Absent means all 1 (p as it is).\n\n\
         The feature tensor per camera is `[depth logits (D) | context (C)]`; the teacher appends\n\
         `[flow features | mixed context]`. M channel 2c is class c (drivable, lane divider,\n\
         vehicle, pedestrian), 2c + 1 is not class c.\n\n\
         A config with `head_up` (`small4u`: `small`'s trunk to stride 8, the lift at stride 4)\n\
         adds `backbone.skip.weight` `[D + C, c, 1, 1]` and `backbone.skip.bias` `[D + C]`, a\n\
         1x1 conv of the last block at the lift's stride (c its channels, 24 at `small4u`),\n\
         added to the head's output after its bilinear 2x; the teacher's flow features are\n\
         upsampled 2x the same way. Otherwise its tensors are `small`'s.\n",
    );
    for cfg in [ModelConfig::small(), ModelConfig::paper()] {
        let arch = Arch::new(&cfg);
        s += &format!(
            "\n## Config `{}`\n\n{}x{} input, stride {}, C = {}, {} depth bins from {} m by {} m, {}x{} pillars of {} m, {}x{} output cells of {} m.\n",
            cfg.name,
            cfg.image_w,
            cfg.image_h,
            cfg.stride,
            cfg.channels,
            cfg.depth_bins,
            cfg.depth_start,
            cfg.depth_step,
            cfg.pillars.rows,
            cfg.pillars.cols,
            cfg.pillars.cell,
            cfg.output.rows,
            cfg.output.cols,
            cfg.output.cell
        );
        for v in Variant::ALL {
            s += &format!(
                "\n### `{}` ({} parameters)\n\n| tensor | shape |\n|---|---|\n",
                v.name(),
                arch.parameter_count(v)
            );
            for (n, shape) in arch.schema(v) {
                s += &format!("| `{n}` | {shape:?} |\n");
            }
        }
    }
    s
}
