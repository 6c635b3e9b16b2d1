//! The frozen teacher's outputs per training window, kept on disk so that a student's later
//! epochs, and later student runs with the same teacher, flow and data, skip the teacher's
//! forward: one safetensors file per window holding F_b `[1, 5C, X', Y']` (`fb`) and S
//! `[11, 8, X, Y]` (`logits`), both f16.
//!
//! With a cache every teacher output the student reads is rounded to f16 (round to nearest
//! even), the fresh ones too, so a run reads the same targets whether a window was cached
//! or not: a run with a cold cache, the same run with a warm one, and a resumed run give the
//! same bits. Without a cache the student reads the teacher's f32 outputs as before.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use half::f16;
use ivmp::data::flow_est::FlowInput;
use ivmp::model::weights::Weights;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

use crate::data::TrainData;
use crate::model::Output;
use crate::util::host;

/// One folder of cached teacher outputs: `<root>/<teacher hash>-<flow>-<dataset hash>/`,
/// one file `s<sequence>_<sample>.safetensors` per window.
pub struct TeacherCache {
    pub dir: PathBuf,
    teacher_hash: String,
}

/// The two tensors of a window's file, in the order they are written.
const NAMES: [&str; 2] = ["fb", "logits"];

impl TeacherCache {
    /// The cache of `teacher` (its [`Weights::hash`]) reading `flow` on `data` (its
    /// `dataset.json`, hashed) under `root`; the folder is created if missing.
    pub fn open(
        root: &Path,
        teacher: &Weights,
        flow: FlowInput,
        data: &TrainData,
    ) -> Result<TeacherCache> {
        let meta = data.ds.dir.join("dataset.json");
        let bytes = std::fs::read(&meta).with_context(|| format!("reading {}", meta.display()))?;
        let mut h = ivmp::util::Fnv::default();
        h.write(&bytes);
        let teacher_hash = format!("{:016x}", teacher.hash());
        let dir = root.join(format!("{teacher_hash}-{}-{:016x}", flow.name(), h.0));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("creating the teacher cache {}", dir.display()))?;
        Ok(TeacherCache { dir, teacher_hash })
    }

    /// The file of window `origin` (sequence, sample).
    pub fn path(&self, origin: (usize, usize)) -> PathBuf {
        self.dir
            .join(format!("s{:05}_{:05}.safetensors", origin.0, origin.1))
    }

    /// Whether window `origin` is cached.
    pub fn has(&self, origin: (usize, usize)) -> bool {
        self.path(origin).is_file()
    }

    /// The cached outputs of window `origin` on `dev` (`il` and `depth` unset), or `None`
    /// when it is not cached; a file that does not read as one this cache wrote is an
    /// error naming it.
    pub fn get(&self, origin: (usize, usize), dev: &Device) -> Result<Option<Output>> {
        let path = self.path(origin);
        if !path.is_file() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let bad = |what: String| {
            anyhow::anyhow!(
                "teacher cache file {}: {what} (delete it to have it recomputed)",
                path.display()
            )
        };
        let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let md = meta.metadata().clone().unwrap_or_default();
        if md.get("teacher") != Some(&self.teacher_hash) {
            return Err(bad(format!(
                "written for teacher {:?}, this cache is teacher {}",
                md.get("teacher"),
                self.teacher_hash
            )));
        }
        let mut t = NAMES.iter().map(|&n| {
            let v = st.tensor(n).map_err(|e| bad(format!("tensor {n}: {e}")))?;
            let shape: [usize; 4] = v.shape().try_into().map_err(|_| {
                bad(format!(
                    "tensor {n} has shape {:?}, expected 4 axes",
                    v.shape()
                ))
            })?;
            if v.dtype() != Dtype::F16 {
                return Err(bad(format!("tensor {n} is {:?}, expected F16", v.dtype())));
            }
            let vals: Vec<f32> = v
                .data()
                .chunks_exact(2)
                .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect();
            Ok(Tensor::<4>::from_data(TensorData::new(vals, shape), dev))
        });
        let fb = t.next().expect("fb")?;
        let logits = t.next().expect("logits")?;
        Ok(Some(Output {
            fb,
            logits,
            il: None,
            depth: None,
        }))
    }

    /// Writes window `origin`'s outputs (rounded to f16) atomically: a file appears whole or
    /// not at all, so a run killed mid-write leaves no torn file, and two processes writing
    /// the same window leave one of two equal files.
    pub fn put(&self, origin: (usize, usize), out: &Output) -> Result<()> {
        let path = self.path(origin);
        let owned: Vec<(&str, Vec<usize>, Vec<u8>)> = [&out.fb, &out.logits]
            .into_iter()
            .zip(NAMES)
            .map(|(t, n)| {
                let bytes: Vec<u8> = host(t)
                    .into_iter()
                    .flat_map(|x| f16::from_f32(x).to_le_bytes())
                    .collect();
                (n, t.dims().to_vec(), bytes)
            })
            .collect();
        let views = owned
            .iter()
            .map(|(n, s, b)| Ok((n.to_string(), TensorView::new(Dtype::F16, s.clone(), b)?)))
            .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
        let md = HashMap::from([
            ("format".to_string(), "ivmp-teacher-cache".to_string()),
            ("teacher".to_string(), self.teacher_hash.clone()),
            ("window".to_string(), format!("{},{}", origin.0, origin.1)),
        ]);
        let bytes = ivmp::util::canonical_safetensors(safetensors::serialize(views, Some(md))?);
        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("renaming to {}", path.display()))
    }
}

/// `t` with every value rounded to f16 and back, what [`TeacherCache::get`] returns for it.
pub fn round_f16(t: Tensor<4>, dev: &Device) -> Tensor<4> {
    let shape: [usize; 4] = t.dims();
    let v: Vec<f32> = host(&t)
        .into_iter()
        .map(|x| f16::from_f32(x).to_f32())
        .collect();
    Tensor::from_data(TensorData::new(v, shape), dev)
}

/// The teacher's outputs of chunk windows `origins` (`fresh` computes all of them when any
/// is missing): from the cache when every window is there, else fresh, rounded to f16 and
/// written for the windows the cache lacks.
pub fn outputs(
    cache: &TeacherCache,
    origins: &[(usize, usize)],
    dev: &Device,
    fresh: impl FnOnce() -> Result<Vec<Output>>,
) -> Result<Vec<Output>> {
    if origins.iter().all(|&o| cache.has(o)) {
        let got = origins
            .iter()
            .map(|&o| cache.get(o, dev))
            .collect::<Result<Vec<_>>>()?;
        if got.iter().all(Option::is_some) {
            return Ok(got.into_iter().map(|o| o.expect("cached")).collect());
        }
    }
    let outs = fresh()?;
    if outs.len() != origins.len() {
        bail!(
            "the teacher gave {} window outputs for a chunk of {}",
            outs.len(),
            origins.len()
        );
    }
    let mut rounded = Vec::with_capacity(outs.len());
    for (o, &origin) in outs.into_iter().zip(origins) {
        let r = Output {
            fb: round_f16(o.fb, dev),
            logits: round_f16(o.logits, dev),
            il: None,
            depth: None,
        };
        if !cache.has(origin) {
            cache.put(origin, &r)?;
        }
        rounded.push(r);
    }
    Ok(rounded)
}
