//! AdamW (decoupled weight decay) with its state on the host, and the training checkpoint
//! that holds it: per float parameter of the net (in the visit order of burn's
//! `Module::map`, which is the field order), the first and second moments `m`, `v` as plain
//! f32 vectors of the parameter's length. Kept out of burn's optimizer so that a checkpoint
//! stores the exact state and a resumed run continues bit for bit.
//!
//! Checkpoint file: one safetensors file with the net's runtime tensors under their schema
//! names (BatchNorm running statistics as the training run has them), `adamw.m.NNN` /
//! `adamw.v.NNN` per parameter, and metadata `ckpt_step` (steps done), `adamw_t` (updates
//! done), plus the weights' own metadata (config, variant, seed, data, ...).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::module::{Module, ModuleMapper, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use ivmp::model::weights::Weights;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::model::{IvmpNet, values};
use crate::peer::Peer;

/// AdamW with bias correction, PyTorch's defaults (beta1 0.9, beta2 0.999, eps 1e-8).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamW {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    /// Updates done.
    pub t: u64,
    /// Per parameter (visit order): (m, v); empty until the parameter first gets a gradient.
    pub state: Vec<(Vec<f32>, Vec<f32>)>,
}

impl AdamW {
    pub fn new(weight_decay: f32) -> AdamW {
        AdamW {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            t: 0,
            state: Vec::new(),
        }
    }

    /// One update of every parameter with a gradient, the mean of `grads` (summed in order).
    pub fn step(&mut self, lr: f32, net: IvmpNet, grads: &[GradientsParams]) -> IvmpNet {
        self.step_shared(lr, net, grads, None)
            .ok()
            .flatten()
            .expect("a step without a peer does not fail")
    }

    /// [`AdamW::step`] with the gradients of a peer process added (`peer`: each parameter's
    /// local sum is exchanged, the leader-first sum divided by both sides' chunk count), so
    /// both processes make the same update. `Ok(None)`: the peer closed the connection before
    /// the step began (nothing is updated). After an `Err` the optimizer is mid-step: the run
    /// ends (the last checkpoint holds the state to resume from).
    pub fn step_shared(
        &mut self,
        lr: f32,
        net: IvmpNet,
        grads: &[GradientsParams],
        peer: Option<&mut Peer>,
    ) -> Result<Option<IvmpNet>> {
        let n = grads.len() * if peer.is_some() { 2 } else { 1 };
        self.t += 1;
        let t = self.t as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        let mut m = Mapper {
            opt: self,
            grads,
            lr,
            bc1,
            bc2,
            k: 0,
            peer,
            n,
            err: None,
            closed: false,
        };
        let net = net.map(&mut m);
        let (err, closed) = (m.err.take(), m.closed);
        if closed {
            // Closed at the first parameter: no moment was touched, only the update count.
            self.t -= 1;
        }
        if let Some(e) = err {
            return Err(e);
        }
        Ok((!closed).then_some(net))
    }
}

struct Mapper<'a> {
    opt: &'a mut AdamW,
    grads: &'a [GradientsParams],
    lr: f32,
    bc1: f32,
    bc2: f32,
    k: usize,
    peer: Option<&'a mut Peer>,
    /// Chunks behind the summed gradient (both sides').
    n: usize,
    err: Option<anyhow::Error>,
    closed: bool,
}

impl ModuleMapper for Mapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let k = self.k;
        self.k += 1;
        if self.opt.state.len() <= k {
            self.opt.state.resize(k + 1, (Vec::new(), Vec::new()));
        }
        let mut g: Option<Vec<f32>> = None;
        for gp in self.grads {
            if let Some(t) = gp.get::<D>(param.id) {
                let t = values(&t);
                match &mut g {
                    Some(acc) => acc.iter_mut().zip(&t).for_each(|(a, b)| *a += b),
                    None => g = Some(t),
                }
            }
        }
        if self.err.is_some() || self.closed {
            return param;
        }
        if let Some(peer) = self.peer.as_deref_mut() {
            let theirs = match peer.exchange(g.as_deref()) {
                Ok(Some(t)) => t,
                Ok(None) if k == 0 => {
                    self.closed = true;
                    return param;
                }
                Ok(None) => {
                    self.err = Some(anyhow::anyhow!(
                        "the peer closed the connection in the middle of a step (parameter {k})"
                    ));
                    return param;
                }
                Err(e) => {
                    self.err = Some(e);
                    return param;
                }
            };
            match peer.combine(g, theirs) {
                Ok(c) => g = c,
                Err(e) => {
                    self.err = Some(e);
                    return param;
                }
            }
        }
        let Some(mut g) = g else {
            return param;
        };
        if self.n > 1 {
            let n = self.n as f32;
            g.iter_mut().for_each(|v| *v /= n);
        }
        let (b1, b2, eps, wd) = (
            self.opt.beta1,
            self.opt.beta2,
            self.opt.eps,
            self.opt.weight_decay,
        );
        let (lr, bc1, bc2) = (self.lr, self.bc1, self.bc2);
        let (m, v) = &mut self.opt.state[k];
        if m.is_empty() {
            *m = vec![0.0; g.len()];
            *v = vec![0.0; g.len()];
        }
        param.map(|p| {
            let dev = p.device();
            let shape = p.dims();
            let mut x = values(&p);
            assert_eq!(x.len(), g.len(), "gradient length of parameter {k}");
            for i in 0..x.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let step = (m[i] / bc1) / ((v[i] / bc2).sqrt() + eps);
                x[i] -= lr * (step + wd * x[i]);
            }
            Tensor::<D>::from_data(TensorData::new(x, shape), &dev).require_grad()
        })
    }
}

/// What a checkpoint restores: the weights (training-state BN statistics), the optimizer and
/// the number of steps done (the data position: the sample order is a function of the seed).
pub struct Checkpoint {
    pub weights: Weights,
    pub optim: AdamW,
    pub step: usize,
}

const PREFIX: &str = "adamw.";

fn f32_le(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

impl Checkpoint {
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let wb = self.weights.to_bytes()?;
        let st = SafeTensors::deserialize(&wb).context("re-reading the weights")?;
        let (_, meta) = SafeTensors::read_metadata(&wb).context("weights metadata")?;
        let mut md: HashMap<String, String> = meta.metadata().clone().unwrap_or_default();
        md.insert("ckpt_step".into(), self.step.to_string());
        md.insert("adamw_t".into(), self.optim.t.to_string());
        md.insert(
            "adamw".into(),
            format!(
                "{{\"beta1\":{},\"beta2\":{},\"eps\":{},\"weight_decay\":{}}}",
                self.optim.beta1, self.optim.beta2, self.optim.eps, self.optim.weight_decay
            ),
        );
        let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(n, v)| (n, v.shape().to_vec(), v.data().to_vec()))
            .collect();
        for (k, (m, v)) in self.optim.state.iter().enumerate() {
            for (which, x) in [("m", m), ("v", v)] {
                owned.push((
                    format!("{PREFIX}{which}.{k:03}"),
                    vec![x.len()],
                    bytemuck::cast_slice(x).to_vec(),
                ));
            }
        }
        let views: Vec<(String, TensorView)> = owned
            .iter()
            .map(|(n, s, b)| Ok((n.clone(), TensorView::new(Dtype::F32, s.clone(), b)?)))
            .collect::<Result<_, safetensors::SafeTensorError>>()?;
        Ok(ivmp::util::canonical_safetensors(safetensors::serialize(
            views,
            Some(md),
        )?))
    }

    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Checkpoint> {
        let ctx = || format!("checkpoint {}", path.display());
        let st = SafeTensors::deserialize(bytes).with_context(ctx)?;
        let (_, meta) = SafeTensors::read_metadata(bytes).with_context(ctx)?;
        let md: HashMap<String, String> = meta.metadata().clone().unwrap_or_default();
        let num = |k: &str| -> Result<u64> {
            md.get(k)
                .with_context(|| format!("{}: metadata has no `{k}`", path.display()))?
                .parse()
                .with_context(|| format!("{}: metadata `{k}` is not a number", path.display()))
        };
        let (step, t) = (num("ckpt_step")? as usize, num("adamw_t")?);
        let mut state: BTreeMap<usize, (Vec<f32>, Vec<f32>)> = BTreeMap::new();
        let mut net: Vec<(String, TensorView)> = Vec::new();
        for (name, view) in st.tensors() {
            let Some(rest) = name.strip_prefix(PREFIX) else {
                net.push((name, view));
                continue;
            };
            let (which, k) = rest
                .split_once('.')
                .and_then(|(w, k)| Some((w, k.parse::<usize>().ok()?)))
                .with_context(|| format!("{}: bad optimizer tensor {name:?}", path.display()))?;
            if view.dtype() != Dtype::F32 || view.shape().len() != 1 {
                bail!(
                    "{}: optimizer tensor {name:?} must be a 1-D F32, found {:?} {:?}",
                    path.display(),
                    view.dtype(),
                    view.shape()
                );
            }
            let e = state.entry(k).or_default();
            match which {
                "m" => e.0 = f32_le(view.data()),
                "v" => e.1 = f32_le(view.data()),
                _ => bail!("{}: bad optimizer tensor {name:?}", path.display()),
            }
        }
        let n = state.keys().next_back().map_or(0, |k| k + 1);
        if state.len() != n || state.values().any(|(m, v)| m.len() != v.len()) {
            bail!(
                "{}: optimizer state is incomplete (parameters {:?})",
                path.display(),
                state.keys().collect::<Vec<_>>()
            );
        }
        let wmd: HashMap<String, String> = md
            .iter()
            .filter(|(k, _)| !["ckpt_step", "adamw_t", "adamw"].contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let wb = safetensors::serialize(net, Some(wmd))?;
        let weights = Weights::from_bytes(&wb, path)?;
        let hp: serde_json::Value =
            serde_json::from_str(md.get("adamw").map_or("{}", |s| s.as_str()))
                .with_context(|| format!("{}: metadata `adamw`", path.display()))?;
        let f = |k: &str, d: f32| hp.get(k).and_then(|v| v.as_f64()).map_or(d, |v| v as f32);
        let optim = AdamW {
            beta1: f("beta1", 0.9),
            beta2: f("beta2", 0.999),
            eps: f("eps", 1e-8),
            weight_decay: f("weight_decay", 0.0),
            t,
            state: state.into_values().collect(),
        };
        Ok(Checkpoint {
            weights,
            optim,
            step,
        })
    }

    /// Writes atomically (temporary file + rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes()?;
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
    }

    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Checkpoint::from_bytes(&bytes, path)
    }
}
