//! Training windows from the world's datasets: one sample = 5 frames x 6 cameras RGB8 (+ GT
//! optical flow per frame for the teacher), world poses, the ego state, the expert's ten future
//! states `[10, 6]`, the route and the label maps `[11 steps][4 classes][X][Y]` bits; turned into
//! burn inputs (`[30, 3, H, W]` normalised exactly as the runtime's preprocess) or into the
//! runtime's `FrameInput`s.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use ivmp::data::flow_est::FlowInput;
use ivmp::data::{Dataset, Sample};
use ivmp::geometry::{BevGrid, Se2, point_ego};
use ivmp::model::config::{CAMERAS, CLASSES, FUTURE_MAPS, ModelConfig, PAST_FRAMES};
use ivmp::model::net::FrameInput;
use ivmp::ops::preprocess::{self, PreprocessParams};
use ivmp::sim::labels::LabelMaps;

use crate::model::Input;

/// One training sample with everything on the host.
#[derive(Clone)]
pub struct Window {
    /// `[5][6]` RGB8 images at network size, oldest frame first.
    pub images: Vec<Vec<Vec<u8>>>,
    /// Per frame, `[6, H, W, 2]` flow t-1 -> t (invalid pixels 0); empty unless loaded.
    pub flows: Vec<Vec<f32>>,
    /// Per frame, `[6, H, W]` ground-truth depth along the optical axis (m, 0 = sky); empty
    /// unless loaded (depth supervision).
    pub depths: Vec<Vec<f32>>,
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
    fn from_sample(
        s: Sample,
        flows: Vec<Vec<f32>>,
        depths: Vec<Vec<f32>>,
        origin: (usize, usize),
    ) -> Window {
        Window {
            depths,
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
        net_input(
            &self.images,
            &self.flows,
            &[self.ego],
            (self.width, self.height),
            cfg,
            dev,
        )
    }

    /// Depth-bin targets of the feature pixels (BEVDepth-style): per camera image and feature
    /// pixel, the nearest surface in its `stride x stride` patch (min of the positive depths),
    /// as a one-hot over the lift's bins `[30, D, fh, fw]` (frame-major, as the images), and
    /// the number of pixels with a target. Pixels whose patch is all sky or whose depth falls
    /// outside the bins (further than half a bin beyond the first or last centre) get none.
    /// `None` when the depths were not loaded.
    pub fn depth_target(&self, cfg: &ModelConfig, dev: &Device) -> Option<(Tensor<4>, usize)> {
        (self.depths.len() == PAST_FRAMES)
            .then(|| depth_tensor(&self.depths, self.width, self.height, cfg, dev))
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

/// Burn inputs of F frames (`images[frame][camera]` RGB8 at network size, `flows[frame]`
/// `[6, H, W, 2]` or none) and K ego states: images `[6F, 3, H, W]` normalised by the
/// runtime's own CPU preprocess, flow `[6F, 2, H, W]`, ego `[K, 6]`.
fn net_input(
    images: &[Vec<Vec<u8>>],
    flows: &[Vec<f32>],
    egos: &[[f32; 6]],
    (width, height): (usize, usize),
    cfg: &ModelConfig,
    dev: &Device,
) -> Result<Input> {
    let (h, w) = (cfg.image_h, cfg.image_w);
    if (width, height) != (w, h) {
        bail!(
            "images are {width}x{height}, the network takes {w}x{h} (generate the data at network size)"
        );
    }
    let p = PreprocessParams::full(w, h, w, h);
    let frames = images.len();
    let n = frames * CAMERAS;
    let mut data = vec![0f32; n * 3 * h * w];
    for (k, frame) in images.iter().enumerate() {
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
    let flow = if !flows.is_empty() {
        if flows.len() != frames {
            bail!("{} flow frames for {frames} image frames", flows.len());
        }
        let mut f = vec![0f32; n * 2 * h * w];
        for (k, fl) in flows.iter().enumerate() {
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
    let k = egos.len();
    Ok(Input {
        images,
        flow,
        ego: Tensor::from_data(
            TensorData::new(egos.iter().flatten().copied().collect::<Vec<_>>(), [k, 6]),
            dev,
        ),
    })
}

/// K consecutive windows of one sequence that share their frames: F = K + 4 frames of images
/// (and flow, depth when loaded), the world poses of the F frames, and per window its targets
/// (a [`Window`] whose images, flows and depths are empty).
#[derive(Clone)]
pub struct Chunk {
    pub images: Vec<Vec<Vec<u8>>>,
    pub flows: Vec<Vec<f32>>,
    pub depths: Vec<Vec<f32>>,
    pub width: usize,
    pub height: usize,
    pub poses: Vec<Se2>,
    pub wins: Vec<Window>,
}

impl Chunk {
    /// The chunk of one window (K = 1).
    pub fn of(win: &Window) -> Chunk {
        Chunk {
            images: win.images.clone(),
            flows: win.flows.clone(),
            depths: win.depths.clone(),
            width: win.width,
            height: win.height,
            poses: win.poses.clone(),
            wins: vec![Window {
                images: Vec::new(),
                flows: Vec::new(),
                depths: Vec::new(),
                ..win.clone()
            }],
        }
    }

    pub fn len(&self) -> usize {
        self.wins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.wins.is_empty()
    }

    /// Burn inputs: images `[6F, 3, H, W]`, flow `[6F, 2, H, W]` when loaded, ego `[K, 6]`.
    pub fn input(&self, cfg: &ModelConfig, dev: &Device) -> Result<Input> {
        let egos: Vec<[f32; 6]> = self.wins.iter().map(|w| w.ego).collect();
        net_input(
            &self.images,
            &self.flows,
            &egos,
            (self.width, self.height),
            cfg,
            dev,
        )
    }

    /// Depth targets of all F frames `[6F, D, fh, fw]` (see [`Window::depth_target`]).
    pub fn depth_target(&self, cfg: &ModelConfig, dev: &Device) -> Option<(Tensor<4>, usize)> {
        (self.depths.len() == self.images.len())
            .then(|| depth_tensor(&self.depths, self.width, self.height, cfg, dev))
    }

    /// The auxiliary semantic loss's targets of each window's t0 frame ([`sem_targets`]):
    /// target `[6K, 4, fh, fw]`, mask `[6K, 1, fh, fw]` and the count of pixels with a
    /// target; `None` when the depths were not loaded.
    pub fn sem_target(
        &self,
        cfg: &ModelConfig,
        mats: &[f32],
        dev: &Device,
    ) -> Option<(Tensor<4>, Tensor<4>, usize)> {
        if self.depths.len() != self.images.len() {
            return None;
        }
        let lift = cfg.lift();
        let (fh, fw) = (lift.feat_h(), lift.feat_w());
        let (mut t, mut m, mut n) = (Vec::new(), Vec::new(), 0);
        for (i, w) in self.wins.iter().enumerate() {
            let cells = w.labels.rows * w.labels.cols;
            let (ti, mi, ni) = sem_targets(
                &self.depths[PAST_FRAMES - 1 + i],
                (self.width, self.height),
                mats,
                &w.labels.bits[..cells],
                &cfg.output,
                cfg,
            );
            t.extend(ti);
            m.extend(mi);
            n += ni;
        }
        let k = self.wins.len() * CAMERAS;
        Some((
            Tensor::from_data(TensorData::new(t, [k, CLASSES, fh, fw]), dev),
            Tensor::from_data(TensorData::new(m, [k, 1, fh, fw]), dev),
            n,
        ))
    }

    /// Ground truth `[11 K, 4, X, Y]`, t-major like the network's logits.
    pub fn label_tensor(&self, dev: &Device) -> Tensor<4> {
        let k = self.wins.len();
        let parts: Vec<Tensor<4>> = self.wins.iter().map(|w| w.label_tensor(dev)).collect();
        if k == 1 {
            return parts.into_iter().next().expect("one window");
        }
        let [n, c, h, w] = parts[0].dims();
        Tensor::stack::<5>(parts, 1).reshape([n * k, c, h, w])
    }
}

/// [`depth_onehot`] as a tensor `[6F, D, fh, fw]` on `dev`, with its count of targets.
fn depth_tensor(
    depths: &[Vec<f32>],
    width: usize,
    height: usize,
    cfg: &ModelConfig,
    dev: &Device,
) -> (Tensor<4>, usize) {
    let (t, n) = depth_onehot(depths, width, height, cfg);
    let lift = cfg.lift();
    let shape = [
        depths.len() * CAMERAS,
        cfg.depth_bins,
        lift.feat_h(),
        lift.feat_w(),
    ];
    (Tensor::from_data(TensorData::new(t, shape), dev), n)
}

/// The one-hot depth-bin targets of [`Window::depth_target`] on the host: `depths[frame]` is
/// `[6, H, W]`; returns `[frames * 6, D, fh, fw]` and the count of pixels with a target.
pub fn depth_onehot(
    depths: &[Vec<f32>],
    width: usize,
    height: usize,
    cfg: &ModelConfig,
) -> (Vec<f32>, usize) {
    let lift = cfg.lift();
    let (fh, fw, s, d) = (lift.feat_h(), lift.feat_w(), lift.stride, lift.bins);
    let mut out = vec![0f32; depths.len() * CAMERAS * d * fh * fw];
    let mut n = 0;
    for (k, frame) in depths.iter().enumerate() {
        for c in 0..CAMERAS {
            let img = &frame[c * width * height..(c + 1) * width * height];
            let base = (k * CAMERAS + c) * d * fh * fw;
            for fy in 0..fh {
                for fx in 0..fw {
                    let mut near = f32::INFINITY;
                    for y in fy * s..((fy + 1) * s).min(height) {
                        for x in fx * s..((fx + 1) * s).min(width) {
                            let v = img[y * width + x];
                            if v > 0.0 && v < near {
                                near = v;
                            }
                        }
                    }
                    let bin = ((near - lift.depth_start) / lift.depth_step).round();
                    if near.is_finite() && bin >= 0.0 && (bin as usize) < d {
                        out[base + (bin as usize * fh + fy) * fw + fx] = 1.0;
                        n += 1;
                    }
                }
            }
        }
    }
    (out, n)
}

/// The auxiliary semantic loss's targets of one frame (its six images, `depth` `[6, H, W]`,
/// the t0 label map `bits` `[rows * cols]` of the same frame): per feature pixel, the patch's
/// nearest surface (the pixel of the minimum positive depth in its `stride x stride` patch,
/// as the depth target takes it) back-projected through the rig (`mats`:
/// `ivmp::geometry::rig_matrices`) into the ego frame, and the classes of the BEV cell it
/// falls in as 0/1 `[6, 4, fh, fw]`; the mask `[6, 1, fh, fw]` is 1 where the patch has a
/// surface inside the grid. A renderer keeps no per-pixel class; for the ground and for
/// agents' boxes the cell's classes are the surface's. Returns (target, mask, count).
pub fn sem_targets(
    depth: &[f32],
    (width, height): (usize, usize),
    mats: &[f32],
    bits: &[u8],
    grid: &BevGrid,
    cfg: &ModelConfig,
) -> (Vec<f32>, Vec<f32>, usize) {
    let lift = cfg.lift();
    let (fh, fw, s) = (lift.feat_h(), lift.feat_w(), lift.stride);
    let mut target = vec![0f32; CAMERAS * CLASSES * fh * fw];
    let mut mask = vec![0f32; CAMERAS * fh * fw];
    let mut n = 0;
    for c in 0..CAMERAS {
        let img = &depth[c * width * height..(c + 1) * width * height];
        let m = &mats[c * 16..c * 16 + 16];
        for fy in 0..fh {
            for fx in 0..fw {
                let mut near = (f32::INFINITY, 0, 0);
                for y in fy * s..((fy + 1) * s).min(height) {
                    for x in fx * s..((fx + 1) * s).min(width) {
                        let v = img[y * width + x];
                        if v > 0.0 && v < near.0 {
                            near = (v, x, y);
                        }
                    }
                }
                let (d, x, y) = near;
                if !d.is_finite() {
                    continue;
                }
                let p = point_ego(m, x as f32 + 0.5, y as f32 + 0.5, d);
                let [col, row] = grid.to_cell([p.x, p.y]);
                if !(col >= 0.0 && row >= 0.0)
                    || col as usize >= grid.cols
                    || row as usize >= grid.rows
                {
                    continue;
                }
                let b = bits[row as usize * grid.cols + col as usize];
                for k in 0..CLASSES {
                    if b & (1 << k) != 0 {
                        target[((c * CLASSES + k) * fh + fy) * fw + fx] = 1.0;
                    }
                }
                mask[(c * fh + fy) * fw + fx] = 1.0;
                n += 1;
            }
        }
    }
    (target, mask, n)
}

/// What [`TrainData::load`] reads besides the images, labels and states.
#[derive(Clone, Copy, Debug, Default)]
pub struct Load {
    /// The optical flow of every frame (teacher, and the student's frozen teacher), from
    /// the source [`TrainData::flow_input`] names.
    pub flow: bool,
    /// The ground-truth depth of all five frames (depth supervision, the semantic loss).
    pub depth: bool,
}

/// A dataset opened for training with its list of (sequence, sample) pairs.
pub struct TrainData {
    pub ds: Dataset,
    pub items: Vec<(usize, usize)>,
    /// Which flow [`Load::flow`] reads: the exact flow unless the caller asks for the
    /// estimator's (`ivmp-train` does, after checking the data set holds it).
    pub flow_input: FlowInput,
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
        Ok(TrainData {
            ds,
            items,
            flow_input: FlowInput::Exact,
        })
    }

    /// Loads item `i`; `flow` also reads the optical flow of all five frames (teacher).
    pub fn window(&self, i: usize, flow: bool) -> Result<Window> {
        self.load(i, Load { flow, depth: false })
    }

    /// Loads item `i` with what `what` asks for.
    pub fn load(&self, i: usize, what: Load) -> Result<Window> {
        let (s, j) = self.items[i];
        let c = self.chunk(s, j, 1, what)?;
        let win = c.wins.into_iter().next().expect("one window");
        Ok(Window {
            images: c.images,
            flows: c.flows,
            depths: c.depths,
            ..win
        })
    }

    /// The chunks of up to `k` consecutive samples: (sequence, first sample, length), every
    /// sample in exactly one chunk, in dataset order.
    pub fn chunks(&self, k: usize) -> Vec<(usize, usize, usize)> {
        let mut out = Vec::new();
        for s in 0..self.ds.num_sequences() {
            let n = self.ds.meta.sequences[s].samples;
            let mut j = 0;
            while j < n {
                let len = k.max(1).min(n - j);
                out.push((s, j, len));
                j += len;
            }
        }
        out
    }

    /// Loads samples `j0 .. j0 + len` of sequence `s` as one chunk (their t0 must be
    /// consecutive frames, as `dataset generate` writes them).
    pub fn chunk(&self, s: usize, j0: usize, len: usize, what: Load) -> Result<Chunk> {
        let seq = self.ds.sequence(s)?;
        let metas = (j0..j0 + len)
            .map(|j| seq.sample_meta(j))
            .collect::<ivmp::Result<Vec<_>>>()?;
        let t0 = seq.meta.samples[j0];
        for (i, j) in (j0..j0 + len).enumerate() {
            if seq.meta.samples[j] != t0 + i {
                bail!(
                    "sequence {s}: samples {j0}..{} do not have consecutive t0 frames",
                    j0 + len
                );
            }
        }
        let frames: Vec<usize> = (t0 + 1 - PAST_FRAMES..=t0 + len - 1).collect();
        let images = frames
            .iter()
            .map(|&f| {
                (0..CAMERAS)
                    .map(|c| seq.image(f, c))
                    .collect::<ivmp::Result<Vec<_>>>()
            })
            .collect::<ivmp::Result<Vec<_>>>()?;
        let (width, height) = (metas[0].width as usize, metas[0].height as usize);
        let mut flows = Vec::new();
        if what.flow {
            for &f in &frames {
                let mut v = Vec::with_capacity(CAMERAS * width * height * 2);
                for c in 0..CAMERAS {
                    let (fl, ok) = seq.flow_of(self.flow_input, f, c)?;
                    for (p, valid) in fl.iter().zip(ok) {
                        let p = if valid { *p } else { [0.0, 0.0] };
                        v.extend_from_slice(&p);
                    }
                }
                flows.push(v);
            }
        }
        let mut depths = Vec::new();
        if what.depth {
            for &f in &frames {
                let mut v = Vec::with_capacity(CAMERAS * width * height);
                for c in 0..CAMERAS {
                    v.extend(seq.depth(f, c)?);
                }
                depths.push(v);
            }
        }
        let fr = &seq.meta.frames;
        let poses = frames.iter().map(|&f| fr[f].ego.pose()).collect();
        let wins = metas
            .into_iter()
            .zip(j0..)
            .map(|(m, j)| Window::from_sample(m, Vec::new(), Vec::new(), (s, j)))
            .collect();
        Ok(Chunk {
            images,
            flows,
            depths,
            width,
            height,
            poses,
            wins,
        })
    }
}
