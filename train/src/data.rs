//! Training windows from the world's datasets: one sample = 5 frames x 6 cameras RGB8 (+ GT
//! optical flow per frame for the teacher), world poses, the ego state, the expert's ten future
//! states `[10, 6]`, the route and the label maps `[11 steps][4 classes][X][Y]` bits; turned into
//! burn inputs (`[30, 3, H, W]` normalised exactly as the runtime's preprocess) or into the
//! runtime's `FrameInput`s.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use ivmp::data::{Dataset, Sample};
use ivmp::gpu::TensorId;
use ivmp::model::config::{CAMERAS, CLASSES, FUTURE_MAPS, ModelConfig, PAST_FRAMES};
use ivmp::model::net::FrameInput;
use ivmp::ops::View;
use ivmp::ops::preprocess::{self, Crop, PreprocessParams};
use ivmp::ops::warp::Se2;
use ivmp::sim::labels::LabelMaps;

use crate::model::Input;

/// One training sample with everything on the host.
#[derive(Clone)]
pub struct Window {
    /// `[5][6]` RGB8 images at network size, oldest frame first.
    pub images: Vec<Vec<Vec<u8>>>,
    /// Per frame, `[6, H, W, 2]` flow t-1 -> t (invalid pixels 0); empty unless loaded.
    pub flows: Vec<Vec<f32>>,
    pub width: usize,
    pub height: usize,
    pub poses: Vec<Se2>,
    /// Ego state at t0 in its own frame: [0, 0, 0, curvature, speed, accel].
    pub ego: [f32; 6],
    /// Expert states t0+1 .. t0+10 in the t0 ego frame.
    pub future: Vec<[f32; 6]>,
    pub route: Vec<[f32; 2]>,
    pub labels: LabelMaps,
    /// Where it came from (sequence, sample) for logs.
    pub origin: (usize, usize),
}

impl Window {
    fn from_sample(s: Sample, flows: Vec<Vec<f32>>, origin: (usize, usize)) -> Window {
        Window {
            ego: [0.0, 0.0, 0.0, s.ego.curvature, s.ego.speed, s.ego.accel],
            images: s.images,
            flows,
            width: s.width as usize,
            height: s.height as usize,
            poses: s.past_poses,
            future: s.future,
            route: s.route,
            labels: s.labels,
            origin,
        }
    }

    /// The runtime's inputs for this window.
    pub fn frames(&self) -> [FrameInput<'_>; PAST_FRAMES] {
        std::array::from_fn(|k| FrameInput {
            images: std::array::from_fn(|c| self.images[k][c].as_slice()),
            width: self.width,
            height: self.height,
            pose: self.poses[k],
            flow: self.flows.get(k).map(|f| f.as_slice()),
        })
    }

    /// Burn inputs: images `[30, 3, H, W]`, flow `[30, 2, H, W]` when loaded, ego `[1, 6]`.
    pub fn input(&self, cfg: &ModelConfig, dev: &Device) -> Result<Input> {
        let (h, w) = (cfg.image_h, cfg.image_w);
        if (self.width, self.height) != (w, h) {
            bail!(
                "images are {}x{}, the network takes {w}x{h} (generate the data at network size)",
                self.width,
                self.height
            );
        }
        let probe = View {
            t: TensorId(0),
            n: 1,
            h,
            w,
            c_total: 3,
            c_off: 0,
            c: 3,
        };
        let crop = Crop {
            x: 0.0,
            y: 0.0,
            w: w as f32,
            h: h as f32,
        };
        let p = PreprocessParams::new(w, h, 0, 0, crop, probe);
        let n = PAST_FRAMES * CAMERAS;
        let mut data = vec![0f32; n * 3 * h * w];
        for (k, frame) in self.images.iter().enumerate() {
            for (c, img) in frame.iter().enumerate() {
                // The runtime's own CPU reference of preprocessing, then HWC -> CHW.
                let t = preprocess::cpu(img, &p);
                let base = (k * CAMERAS + c) * 3 * h * w;
                for i in 0..h * w {
                    for ch in 0..3 {
                        data[base + ch * h * w + i] = t.data[i * 3 + ch];
                    }
                }
            }
        }
        let images = Tensor::from_data(TensorData::new(data, [n, 3, h, w]), dev);
        let flow = if self.flows.len() == PAST_FRAMES {
            let mut f = vec![0f32; n * 2 * h * w];
            for (k, fl) in self.flows.iter().enumerate() {
                for c in 0..CAMERAS {
                    let base = (k * CAMERAS + c) * 2 * h * w;
                    for i in 0..h * w {
                        for ch in 0..2 {
                            f[base + ch * h * w + i] = fl[(c * h * w + i) * 2 + ch];
                        }
                    }
                }
            }
            Some(Tensor::from_data(TensorData::new(f, [n, 2, h, w]), dev))
        } else {
            None
        };
        Ok(Input {
            images,
            flow,
            ego: Tensor::from_data(TensorData::new(self.ego.to_vec(), [1, 6]), dev),
        })
    }

    /// Ground truth `[11, 4, X, Y]` (1 = class present).
    pub fn label_tensor(&self, dev: &Device) -> Tensor<4> {
        let l = &self.labels;
        let mut v = vec![0f32; FUTURE_MAPS * CLASSES * l.rows * l.cols];
        for t in 0..FUTURE_MAPS {
            for c in 0..CLASSES {
                for r in 0..l.rows {
                    for q in 0..l.cols {
                        if l.get(t, c, r, q) {
                            v[((t * CLASSES + c) * l.rows + r) * l.cols + q] = 1.0;
                        }
                    }
                }
            }
        }
        Tensor::from_data(
            TensorData::new(v, [FUTURE_MAPS, CLASSES, l.rows, l.cols]),
            dev,
        )
    }
}

/// A dataset opened for training with its list of (sequence, sample) pairs.
pub struct TrainData {
    pub ds: Dataset,
    pub items: Vec<(usize, usize)>,
}

impl TrainData {
    pub fn open(dir: &Path) -> Result<TrainData> {
        let ds =
            Dataset::open(dir).with_context(|| format!("opening dataset {}", dir.display()))?;
        let mut items = Vec::new();
        for s in 0..ds.num_sequences() {
            for j in 0..ds.meta.sequences[s].samples {
                items.push((s, j));
            }
        }
        if items.is_empty() {
            bail!("dataset {} has no samples", dir.display());
        }
        Ok(TrainData { ds, items })
    }

    /// Loads item `i`; `flow` also reads the optical flow of all five frames (teacher).
    pub fn window(&self, i: usize, flow: bool) -> Result<Window> {
        let (s, j) = self.items[i];
        let seq = self.ds.sequence(s)?;
        let sample = seq.sample(j)?;
        let mut flows = Vec::new();
        if flow {
            let t0 = seq.meta.samples[j];
            for f in t0 + 1 - PAST_FRAMES..=t0 {
                let mut v = Vec::with_capacity(
                    CAMERAS * sample.width as usize * sample.height as usize * 2,
                );
                for c in 0..CAMERAS {
                    let (fl, ok) = seq.flow(f, c)?;
                    for (p, valid) in fl.iter().zip(ok) {
                        let p = if valid { *p } else { [0.0, 0.0] };
                        v.extend_from_slice(&p);
                    }
                }
                flows.push(v);
            }
        }
        Ok(Window::from_sample(sample, flows, (s, j)))
    }
}
