//! The teacher's deployed optical flow, precomputed into a data set: per frame and camera, the
//! WGSL estimator's algorithm ([`FlowEstimator::cpu`], the reference its kernels are tested
//! against) on the network's preprocessed images of frames f-1 and f `[6, H, W, 3]` ->
//! `[6, H, W, 2]` pixels, stored beside the world's exact flow as `{camera}_flow_est.png`
//! (KITTI format, every pixel valid), and `flow_est.json`, written last, naming the estimator.
//! The trainer and `ivmp eval` feed the teacher this flow, as the engine does at run time; the
//! exact flow stays an upper-bound input.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use super::{CAMERA_NAMES, Dataset, NUM_CAMERAS, encode_flow, file_err, io, save_png, write_json};
use crate::error::Result;
use crate::ops::HostTensor;
use crate::ops::flow::FlowEstimator;
use crate::ops::preprocess::{self, PreprocessParams};

/// File name suffix of the estimated flow PNG (`CAM_FRONT_flow_est.png`).
pub const SUFFIX: &str = "_flow_est";
/// The data set's record of a finished precompute.
pub const MARKER: &str = "flow_est.json";
pub const FORMAT: &str = "ivmp-flow-est";
pub const VERSION: u32 = 1;

/// Which optical flow the teacher is given.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlowInput {
    /// The WGSL estimator's flow, what the deployed engine computes (precomputed for data sets).
    #[default]
    Estimator,
    /// The world's exact flow (an upper bound: no deployed system has it).
    Exact,
}

impl FlowInput {
    pub fn parse(s: &str) -> Option<FlowInput> {
        match s {
            "estimator" => Some(FlowInput::Estimator),
            "exact" => Some(FlowInput::Exact),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            FlowInput::Estimator => "estimator",
            FlowInput::Exact => "exact",
        }
    }
}

/// Contents of `flow_est.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowEstMeta {
    pub format: String,
    pub version: u32,
    pub estimator: FlowEstimator,
    /// Frames estimated (summed over sequences).
    pub frames: usize,
    pub width: u32,
    pub height: u32,
}

/// Frames of a sequence that get an estimate: every frame an input window can hold
/// (0 ..= the last sample's t0); the future frames only carry labels.
pub fn frames_needed(seq: &super::Sequence) -> usize {
    seq.meta.samples.last().map_or(0, |&t| t + 1)
}

/// The network input of one frame, as the engine's preprocessing computes it when the source
/// images already have the network's size: `[6, h, w, 3]`.
pub fn network_images(rgb: &[Vec<u8>], w: usize, h: usize) -> HostTensor {
    let p = PreprocessParams::full(w, h, w, h);
    let mut data = Vec::with_capacity(NUM_CAMERAS * w * h * 3);
    for img in rgb {
        data.extend(preprocess::cpu(img, &p).data);
    }
    HostTensor::from_vec(rgb.len(), h, w, 3, data)
}

/// Writes the estimated flow of every frame of the data set at `dir` (sequences spread over
/// `threads` threads; `progress` gets the frames done so far), then `flow_est.json`. The marker
/// is removed first, so an interrupted run never reads as complete; each PNG is written to a
/// temporary name and renamed. The first frame of a sequence has no predecessor and is
/// compared with itself (zero flow up to rounding).
pub fn precompute(
    dir: &Path,
    est: &FlowEstimator,
    threads: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<FlowEstMeta> {
    let ds = Dataset::open(dir)?;
    let marker = dir.join(MARKER);
    if marker.exists() {
        std::fs::remove_file(&marker).map_err(io(&marker))?;
    }
    let (w, h) = (ds.meta.image_width as usize, ds.meta.image_height as usize);
    let done = AtomicUsize::new(0);
    let threads = threads.clamp(1, ds.num_sequences().max(1));
    let results: Vec<Result<()>> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (ds, done) = (&ds, &done);
                sc.spawn(move || -> Result<()> {
                    for si in (t..ds.num_sequences()).step_by(threads) {
                        let seq = ds.sequence(si)?;
                        let mut prev: Option<HostTensor> = None;
                        for f in 0..frames_needed(&seq) {
                            let rgb = (0..NUM_CAMERAS)
                                .map(|c| seq.image(f, c))
                                .collect::<Result<Vec<_>>>()?;
                            let cur = network_images(&rgb, w, h);
                            let flow = est.cpu(prev.as_ref().unwrap_or(&cur), &cur)?;
                            write_frame(&seq, f, &flow)?;
                            prev = Some(cur);
                            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                        }
                    }
                    Ok(())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("flow thread"))
            .collect()
    });
    results.into_iter().collect::<Result<Vec<()>>>()?;
    let meta = FlowEstMeta {
        format: FORMAT.into(),
        version: VERSION,
        estimator: *est,
        frames: done.into_inner(),
        width: w as u32,
        height: h as u32,
    };
    write_json(&marker, &meta)?;
    Ok(meta)
}

fn write_frame(seq: &super::Sequence, f: usize, flow: &HostTensor) -> Result<()> {
    let (w, h) = (flow.w, flow.h);
    let fdir = seq.dir.join("frames").join(format!("{f:06}"));
    for (c, name) in CAMERA_NAMES.iter().enumerate() {
        let px: Vec<[f32; 2]> = flow.data[c * h * w * 2..(c + 1) * h * w * 2]
            .chunks_exact(2)
            .map(|v| [v[0], v[1]])
            .collect();
        let bytes = encode_flow(&px, &vec![true; px.len()]);
        let path = fdir.join(format!("{name}{SUFFIX}.png"));
        let tmp = fdir.join(format!("{name}{SUFFIX}.png.tmp"));
        save_png(
            &tmp,
            w as u32,
            h as u32,
            &bytes,
            image::ExtendedColorType::Rgb16,
        )?;
        std::fs::rename(&tmp, &path).map_err(io(&path))?;
    }
    Ok(())
}

/// Checks that `dir` holds a finished precompute made with `est`; the error says what to run.
pub fn require(dir: &Path, est: &FlowEstimator) -> Result<FlowEstMeta> {
    let marker = dir.join(MARKER);
    let hint = format!(
        "the teacher's estimated flow is missing: run `ivmp dataset flow --data {}` \
         (or give the teacher the exact flow with `--flow exact`)",
        dir.display()
    );
    let bytes = std::fs::read(&marker).map_err(|_| file_err(&marker, hint))?;
    let meta: FlowEstMeta =
        serde_json::from_slice(&bytes).map_err(|e| file_err(&marker, e.to_string()))?;
    if meta.format != FORMAT || meta.version != VERSION {
        return Err(file_err(
            &marker,
            format!(
                "format {:?} version {}, expected {FORMAT:?} version {VERSION}",
                meta.format, meta.version
            ),
        ));
    }
    if meta.estimator != *est {
        return Err(file_err(
            &marker,
            format!(
                "estimated with {:?}, the engine runs {:?}: run `ivmp dataset flow` again",
                meta.estimator, est
            ),
        ));
    }
    Ok(meta)
}
