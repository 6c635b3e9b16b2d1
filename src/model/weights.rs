//! Weights files: safetensors with PyTorch names and layouts (conv OIHW; BN weight, bias,
//! running_mean, running_var), the config JSON and variant name in the metadata. Loading checks
//! the file against the architecture's schema and reports every missing, unexpected,
//! mis-shaped, non-f32 or non-finite tensor in one error. The metadata's `backbone_norm` says
//! how the backbone's BatchNorms normalise ([`BackboneNorm`]; files without it are schema 1,
//! running statistics). `map_pos_weight` (schema 3) holds the positive weights the maps' loss
//! was trained with, which the planner undoes when it reads the maps
//! ([`Calibration`]; absent = all 1). BN on running statistics is folded into the preceding conv here
//! (w' = w * g / sqrt(var + eps), b' = beta - mean * g / sqrt(var + eps)).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{Error, Result};
use crate::model::arch::{Arch, BN_EPS, PLANNER_INIT, Variant};
use crate::model::config::ModelConfig;
use crate::ops::map_pack::Calibration;
use crate::util::Rng;

/// The default student weights (`weights/ivmp-s.safetensors`), embedded in the binary.
pub const EMBEDDED_STUDENT: Option<&[u8]> =
    Some(include_bytes!("../../weights/ivmp-s.safetensors"));

/// How the image backbone's BatchNorms (stem, MBConv expand / dw / project, the teacher's flow
/// convs) normalise at inference; the BEV part always uses its running statistics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackboneNorm {
    /// Running statistics, folded into the convs (schema 1: files without `backbone_norm`).
    Running,
    /// Each frame's own statistics over its six images, as training normalises a batch
    /// (schema 2, metadata `backbone_norm` = `frame`); the running statistics are not read.
    Frame,
}

impl BackboneNorm {
    /// The metadata value.
    pub fn name(self) -> &'static str {
        match self {
            BackboneNorm::Running => "running",
            BackboneNorm::Frame => "frame",
        }
    }

    /// Parses a metadata value.
    pub fn parse(s: &str) -> Result<BackboneNorm> {
        match s {
            "running" => Ok(BackboneNorm::Running),
            "frame" => Ok(BackboneNorm::Frame),
            _ => Err(Error::param(
                "backbone_norm",
                format!("{s:?} is neither \"running\" nor \"frame\""),
            )),
        }
    }
}

/// How one conv's output is finished (the graphs and the CPU reference share this).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvNorm {
    /// The conv's own bias (`{name}.weight`, `{name}.bias`).
    Bias,
    /// BN on running statistics folded into the conv ([`Weights::conv_bn`]).
    Folded,
    /// The conv without bias, then BN by each frame's statistics (`ops::norm`).
    Frame,
}

/// A conv's weights as [`Weights::conv_for`] gives them.
pub struct ConvWeights {
    /// OIHW weight (BN folded in for [`ConvNorm::Folded`]).
    pub w: Vec<f32>,
    /// Bias `[O]` (zero for [`ConvNorm::Frame`]).
    pub b: Vec<f32>,
    /// [`ConvNorm::Frame`]: BN's gamma and beta, applied after the conv by the frame's
    /// statistics (with the activation and any residual).
    pub frame_bn: Option<(Vec<f32>, Vec<f32>)>,
}

/// One network's parameters, keyed by schema name.
#[derive(Clone, Debug)]
pub struct Weights {
    /// The model config the tensors are shaped for (metadata `config`).
    pub config: ModelConfig,
    /// Which network the file holds (metadata `variant`).
    pub variant: Variant,
    /// How the backbone's BatchNorms normalise (metadata `backbone_norm`).
    pub backbone_norm: BackboneNorm,
    /// The positive weights of the maps' training loss, which the planner undoes (metadata
    /// `map_pos_weight`, a JSON array of four numbers; absent = identity).
    pub calibration: Calibration,
    /// Every tensor by schema name: (PyTorch shape, f32 data), unfolded (BN kept separate).
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// Everything else the file's metadata said (training seeds, data, steps).
    pub metadata: BTreeMap<String, String>,
}

impl Weights {
    /// Seeded random weights for tests and benchmarks (NOT trained): He-scaled convs, BN
    /// statistics near identity, the backbone normalised per frame.
    pub fn random(cfg: &ModelConfig, variant: Variant, seed: u64) -> Weights {
        let arch = Arch::new(cfg);
        let mut rng = Rng::new(seed);
        let mut tensors = BTreeMap::new();
        for (name, shape) in arch.schema(variant) {
            let n: usize = shape.iter().product();
            let data = if name.ends_with("running_var") {
                rng.vec(n, 0.5, 1.5)
            } else if name.ends_with("bn.weight") {
                rng.vec(n, 0.7, 1.3)
            } else if name.ends_with("bias") || name.ends_with("running_mean") {
                rng.vec(n, -0.1, 0.1)
            } else if let Some((_, init)) = PLANNER_INIT.iter().find(|(n, _)| *n == name) {
                init.to_vec()
            } else {
                let fan_in: usize = shape[1..].iter().product::<usize>().max(1);
                let a = (3.0 / fan_in as f32).sqrt();
                rng.vec(n, -a, a)
            };
            tensors.insert(name, (shape, data));
        }
        let mut metadata = BTreeMap::new();
        metadata.insert("trained".into(), "false (seeded random weights)".into());
        metadata.insert("seed".into(), seed.to_string());
        Weights {
            config: cfg.clone(),
            variant,
            backbone_norm: BackboneNorm::Frame,
            calibration: Calibration::IDENTITY,
            tensors,
            metadata,
        }
    }

    /// The same tensors as another variant of the same graph (IVMP-S <-> IVMP-S-ND: one schema,
    /// different training); `Error::Param` when the schemas differ.
    pub fn relabel(mut self, variant: Variant) -> Result<Weights> {
        let arch = self.arch();
        if arch.schema(variant) != arch.schema(self.variant) {
            return Err(Error::param(
                "init",
                format!(
                    "{} weights do not fit {} (another schema)",
                    self.variant.name(),
                    variant.name()
                ),
            ));
        }
        self.metadata
            .insert("relabelled_from".into(), self.variant.name().into());
        self.variant = variant;
        Ok(self)
    }

    /// The same tensors under another model config whose schema is the same (e.g. `small`
    /// weights at `small4`, which differs in strides only), or the same plus `backbone.skip`
    /// (`small` -> `small4u`, whose skip starts at zero, so the lift reads the upsampled head of
    /// these weights): to go on training at the other config. The metadata says
    /// `reconfigured_from`. `Error::Param` when any other tensor differs.
    pub fn reconfigure(mut self, cfg: &ModelConfig) -> Result<Weights> {
        let to = Arch::new(cfg).schema(self.variant);
        let from = self.arch().schema(self.variant);
        let added: Vec<_> = to.iter().filter(|t| !from.contains(t)).cloned().collect();
        let fits = from.iter().all(|t| to.contains(t))
            && added.iter().all(|(n, _)| n.starts_with("backbone.skip."));
        if !fits {
            return Err(Error::param(
                "init",
                format!(
                    "{:?} weights do not fit config {:?} (another schema)",
                    self.config.name, cfg.name
                ),
            ));
        }
        for (name, shape) in added {
            let len = shape.iter().product();
            self.tensors.insert(name, (shape, vec![0.0; len]));
        }
        self.metadata
            .insert("reconfigured_from".into(), self.config.name.clone());
        self.config = cfg.clone();
        Ok(self)
    }

    /// A teacher that computes exactly what these student-graph weights compute (IVMP-S or
    /// IVMP-S-ND): every shared tensor copied, the flow backbone seeded random, and the `flow.mix`
    /// 1x1 set to pass the context through (`[I | 0]`, bias 0), so the flow features start with
    /// no effect and training grows them in (a function-preserving warm start; the flow convs get
    /// gradients once the mix's flow columns move off zero). `Error::Param` for any other
    /// variant.
    pub fn teacher_from_student(&self, seed: u64) -> Result<Weights> {
        if self.variant.has_flow() || self.variant.has_il() {
            return Err(Error::param(
                "init",
                format!(
                    "a teacher warm start needs student-graph weights (ivmp-s, ivmp-s-nd), not {}",
                    self.variant.name()
                ),
            ));
        }
        let mut t = Weights::random(&self.config, Variant::Teacher, seed);
        for (name, (shape, data)) in &self.tensors {
            match t.tensors.get_mut(name) {
                Some(slot) if slot.0 == *shape => slot.1.clone_from(data),
                _ => {
                    return Err(Error::Tensor {
                        tensor: name.clone(),
                        reason: format!("{shape:?} has no same-shaped teacher tensor"),
                    });
                }
            }
        }
        let arch = self.arch();
        let (c, cin) = (arch.cfg.channels, arch.flow_out());
        let missing = |n: &str| Error::Tensor {
            tensor: n.into(),
            reason: "not in the teacher schema".into(),
        };
        let (_, w) = t
            .tensors
            .get_mut("flow.mix.weight")
            .ok_or_else(|| missing("flow.mix.weight"))?;
        // OIHW [c, c + cin, 1, 1]: output o reads input channel o (the context comes first).
        w.fill(0.0);
        for o in 0..c {
            w[o * (c + cin) + o] = 1.0;
        }
        t.tensors
            .get_mut("flow.mix.bias")
            .ok_or_else(|| missing("flow.mix.bias"))?
            .1
            .fill(0.0);
        t.metadata = self.metadata.clone();
        t.metadata.insert(
            "warm_start".into(),
            format!(
                "teacher from {} weights: flow.mix = [I | 0], flow convs seed {seed}",
                self.variant.name()
            ),
        );
        Ok(t)
    }

    /// How the backbone's conv + BN layers are computed ([`Weights::backbone_norm`]).
    pub fn backbone_conv_norm(&self) -> ConvNorm {
        match self.backbone_norm {
            BackboneNorm::Running => ConvNorm::Folded,
            BackboneNorm::Frame => ConvNorm::Frame,
        }
    }

    /// The architecture of [`Weights::config`].
    pub fn arch(&self) -> Arch {
        Arch::new(&self.config)
    }

    /// Reads and validates a weights file.
    pub fn load(path: &Path) -> Result<Weights> {
        Self::load_as(path, None)
    }

    /// [`Weights::load`] for a file that may lack ivmp's metadata (e.g. saved from a PyTorch
    /// `state_dict`): `assumed` gives the model config and variant to read it as. A file whose
    /// metadata names others is refused, naming both.
    pub fn load_as(path: &Path, assumed: Option<(&ModelConfig, Variant)>) -> Result<Weights> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::from_bytes_as(&bytes, path, assumed)
    }

    /// Parses and validates safetensors bytes; `source` names them in errors.
    pub fn from_bytes(bytes: &[u8], source: &Path) -> Result<Weights> {
        Self::from_bytes_as(bytes, source, None)
    }

    /// [`Weights::from_bytes`] with the config and variant to assume where the metadata has
    /// none ([`Weights::load_as`]). BatchNorm's `*.num_batches_tracked` counters (any integer
    /// dtype), which a PyTorch `state_dict` carries and inference does not use, are skipped.
    pub fn from_bytes_as(
        bytes: &[u8],
        source: &Path,
        assumed: Option<(&ModelConfig, Variant)>,
    ) -> Result<Weights> {
        let file_err = |reason: String| Error::File {
            path: source.to_path_buf(),
            reason,
        };
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| file_err(format!("not a valid safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| file_err(format!("not a valid safetensors file: {e}")))?;
        let md: BTreeMap<String, String> = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        let config: ModelConfig = match (md.get("config"), assumed) {
            (Some(c), _) => serde_json::from_str(c)
                .map_err(|e| file_err(format!("metadata `config` is not a model config: {e}")))?,
            (None, Some((c, _))) => c.clone(),
            (None, None) => {
                return Err(file_err(
                    "metadata has no `config` (model config JSON); name the config and \
                     variant to read it as (e.g. --config small --variant ivmp-s)"
                        .into(),
                ));
            }
        };
        let variant = match (md.get("variant"), assumed) {
            (Some(v), _) => Variant::parse(v).map_err(|e| file_err(e.to_string()))?,
            (None, Some((_, v))) => v,
            (None, None) => {
                return Err(file_err(
                    "metadata has no `variant`; name the config and variant to read it as".into(),
                ));
            }
        };
        let backbone_norm = match md.get("backbone_norm") {
            Some(v) => BackboneNorm::parse(v).map_err(|e| file_err(e.to_string()))?,
            None => BackboneNorm::Running,
        };
        let calibration = match md.get("map_pos_weight") {
            Some(v) => {
                let w: [f32; 4] = serde_json::from_str(v).map_err(|e| {
                    file_err(format!(
                        "metadata map_pos_weight {v:?} is not four numbers: {e}"
                    ))
                })?;
                Calibration::new(w, "map_pos_weight").map_err(|e| file_err(e.to_string()))?
            }
            None => Calibration::IDENTITY,
        };
        if let Some((c, v)) = assumed
            && (c.name != config.name || v != variant)
        {
            return Err(file_err(format!(
                "its metadata says config {} variant {}, not {} {}",
                config.name,
                variant.name(),
                c.name,
                v.name()
            )));
        }
        let schema: HashMap<String, Vec<usize>> =
            Arch::new(&config).schema(variant).into_iter().collect();
        let mut problems = Vec::new();
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let counter = matches!(
                view.dtype(),
                Dtype::I64
                    | Dtype::I32
                    | Dtype::I16
                    | Dtype::I8
                    | Dtype::U64
                    | Dtype::U32
                    | Dtype::U16
                    | Dtype::U8
            );
            if name.ends_with(".num_batches_tracked") && counter {
                continue;
            }
            let Some(want) = schema.get(&name) else {
                problems.push(format!("unexpected tensor {name:?} {:?}", view.shape()));
                continue;
            };
            if view.dtype() != Dtype::F32 {
                problems.push(format!(
                    "tensor {name:?} has dtype {:?}, expected F32",
                    view.dtype()
                ));
                continue;
            }
            if view.shape() != want.as_slice() {
                problems.push(format!(
                    "tensor {name:?}: expected shape {want:?}, found {:?}",
                    view.shape()
                ));
                continue;
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                problems.push(format!(
                    "tensor {name:?} holds a non-finite value ({}) at element {i}",
                    data[i]
                ));
                continue;
            }
            tensors.insert(name, (want.clone(), data));
        }
        let mut missing: Vec<&String> = schema
            .keys()
            .filter(|k| !tensors.contains_key(*k))
            .collect();
        missing.sort();
        for m in missing {
            // Do not double-report tensors that were present but invalid.
            if !problems.iter().any(|p| p.contains(&format!("{m:?}"))) {
                problems.push(format!("missing tensor {m:?} {:?}", schema[m]));
            }
        }
        if !problems.is_empty() {
            return Err(file_err(format!(
                "{} problem(s) with {} weights for config {:?}:\n  {}",
                problems.len(),
                variant.name(),
                config.name,
                problems.join("\n  ")
            )));
        }
        Ok(Weights {
            config,
            variant,
            backbone_norm,
            calibration,
            tensors,
            metadata: md,
        })
    }

    /// Serialises to safetensors bytes with config and variant in the metadata.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut md: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        md.insert(
            "config".into(),
            serde_json::to_string(&self.config)
                .map_err(|e| Error::param("config", e.to_string()))?,
        );
        md.insert("variant".into(), self.variant.name().into());
        md.insert("backbone_norm".into(), self.backbone_norm.name().into());
        md.remove("map_pos_weight");
        if !self.calibration.is_identity() {
            md.insert(
                "map_pos_weight".into(),
                serde_json::to_string(&self.calibration.pos_weight)
                    .map_err(|e| Error::param("map_pos_weight", e.to_string()))?,
            );
        }
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(n, (s, d))| (n.clone(), s.clone(), bytemuck::cast_slice(d).to_vec()))
            .collect();
        let views: Vec<(String, TensorView)> = bytes
            .iter()
            .map(|(n, s, b)| {
                TensorView::new(Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| Error::Tensor {
                        tensor: n.clone(),
                        reason: e.to_string(),
                    })
            })
            .collect::<Result<_>>()?;
        safetensors::serialize(views, Some(md))
            .map(crate::util::canonical_safetensors)
            .map_err(|e| Error::param("weights", e.to_string()))
    }

    /// Writes atomically (temporary file, then rename): a failed save leaves no partial file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes()?;
        let tmp = path.with_extension("safetensors.tmp");
        std::fs::write(&tmp, &bytes).map_err(|e| Error::Io {
            path: tmp.clone(),
            source: e,
        })?;
        std::fs::rename(&tmp, path).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })
    }

    /// The data of tensor `name`; `Error::Tensor` when the weights lack it.
    pub fn get(&self, name: &str) -> Result<&[f32]> {
        self.tensors
            .get(name)
            .map(|(_, d)| d.as_slice())
            .ok_or_else(|| Error::Tensor {
                tensor: name.into(),
                reason: "missing from the weights".into(),
            })
    }

    /// A conv followed by BN, folded: (OIHW weight, bias).
    pub fn conv_bn(&self, name: &str) -> Result<(Vec<f32>, Vec<f32>)> {
        let w = self.get(&format!("{name}.conv.weight"))?;
        let g = self.get(&format!("{name}.bn.weight"))?;
        let b = self.get(&format!("{name}.bn.bias"))?;
        let m = self.get(&format!("{name}.bn.running_mean"))?;
        let v = self.get(&format!("{name}.bn.running_var"))?;
        let o = g.len();
        let per = w.len() / o;
        let mut wf = w.to_vec();
        let mut bf = vec![0f32; o];
        for c in 0..o {
            let s = g[c] / (v[c] + BN_EPS).sqrt();
            for x in &mut wf[c * per..(c + 1) * per] {
                *x *= s;
            }
            bf[c] = b[c] - m[c] * s;
        }
        Ok((wf, bf))
    }

    /// The weights of conv `name` finished as `norm` says ([`ConvWeights`]).
    pub fn conv_for(&self, name: &str, norm: ConvNorm) -> Result<ConvWeights> {
        let (w, b, frame_bn) = match norm {
            ConvNorm::Bias => {
                let (w, b) = self.conv_b(name)?;
                (w, b, None)
            }
            ConvNorm::Folded => {
                let (w, b) = self.conv_bn(name)?;
                (w, b, None)
            }
            ConvNorm::Frame => {
                let w = self.get(&format!("{name}.conv.weight"))?.to_vec();
                let g = self.get(&format!("{name}.bn.weight"))?.to_vec();
                let beta = self.get(&format!("{name}.bn.bias"))?.to_vec();
                (w, vec![0.0; g.len()], Some((g, beta)))
            }
        };
        Ok(ConvWeights { w, b, frame_bn })
    }

    /// A conv (or linear layer) with its own bias: (weight, bias).
    pub fn conv_b(&self, name: &str) -> Result<(Vec<f32>, Vec<f32>)> {
        Ok((
            self.get(&format!("{name}.weight"))?.to_vec(),
            self.get(&format!("{name}.bias"))?.to_vec(),
        ))
    }

    /// The tensors whose names start with `prefix` (e.g. the planner's `planner.*`).
    pub fn with_prefix(&self, prefix: &str) -> HashMap<String, Vec<f32>> {
        self.tensors
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(n, (_, d))| (n.clone(), d.clone()))
            .collect()
    }

    /// FNV-1a hash of what the network computes: the tensors in name order (each name's
    /// bytes, then its f32 data), then `backbone_norm=frame` for a per-frame backbone and the
    /// positive weights for a calibrated file (a schema-1 file keeps the hash it had); shapes
    /// and other metadata are not hashed; shown by `ivmp info`.
    pub fn hash(&self) -> u64 {
        let mut h = crate::util::Fnv::default();
        for (n, (_, d)) in &self.tensors {
            h.write(n.as_bytes()).write_f32(d);
        }
        if self.backbone_norm == BackboneNorm::Frame {
            h.write(b"backbone_norm=frame");
        }
        if !self.calibration.is_identity() {
            h.write(b"map_pos_weight=")
                .write_f32(&self.calibration.pos_weight);
        }
        h.0
    }
}
