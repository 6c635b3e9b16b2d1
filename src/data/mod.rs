//! The on-disk data set (format in docs/dataset.md): each drive is stored once as a sequence of
//! frames (six RGB8 PNGs, u16 depth PNGs, KITTI flow PNGs per frame; poses/agents/route in
//! JSON) and a sample is a window into it: 5 past frames + 10 future steps, with 11 label maps
//! `[11][rows][cols]` (bit c = class c) in one PNG per sample. `generate` writes it, `Dataset` /
//! `Sequence` read it lazily (one sequence, one frame at a time) and `check` validates all files.
//! `nuscenes` imports nuScenes recordings into this format and exports it in nuScenes' schema.

pub mod flow_est;
pub mod nuscenes;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::{BevGrid, Se2};
use crate::geometry::{CAMERA_NAMES, NUM_CAMERAS, Rig};
use crate::sim::{
    AgentState, CLASSES, CameraFrame, EgoState, Environment, FRAME_DT, LabelMaps, Snapshot,
    TownFamily, World, WorldParams, labels,
};

pub const FORMAT: &str = "ivmp-dataset";
pub const VERSION: u32 = 1;
pub const PAST_FRAMES: usize = 5;
pub const FUTURE_STEPS: usize = 10;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn parse(s: &str) -> Option<Split> {
        match s {
            "train" => Some(Split::Train),
            "val" => Some(Split::Val),
            "test" => Some(Split::Test),
            _ => None,
        }
    }
    /// Drive seeds live in disjoint ranges per split: the split id sits in the top byte.
    pub fn drive_seed(self, seed: u64, drive: u64) -> u64 {
        let id = match self {
            Split::Train => 1u64,
            Split::Val => 2,
            Split::Test => 3,
        };
        (id << 56) | ((seed & 0xF_FFFF_FFFF) << 20) | (drive & 0xF_FFFF)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceEntry {
    pub name: String,
    pub frames: usize,
    pub samples: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format: String,
    pub version: u32,
    pub split: Split,
    pub seed: u64,
    pub grid: BevGrid,
    pub classes: Vec<String>,
    pub cameras: Vec<String>,
    pub image_width: u32,
    pub image_height: u32,
    pub frame_dt: f32,
    pub past_frames: usize,
    pub future_steps: usize,
    pub samples: usize,
    pub sequences: Vec<SequenceEntry>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub index: usize,
    pub time: f64,
    pub ego: EgoState,
    pub agents: Vec<AgentState>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceMeta {
    pub name: String,
    /// The world that made this drive (its town regenerates from it); absent for recordings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world: Option<WorldParams>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub environment: Option<Environment>,
    pub frames: Vec<FrameMeta>,
    /// The route (world frame), a point every metre.
    pub route: Vec<[f32; 2]>,
    /// Frame index of t0 for each sample.
    pub samples: Vec<usize>,
    /// Where an imported drive came from; absent for generated ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<SourceInfo>,
}

/// The recording an imported sequence was read from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SourceInfo {
    /// "nuscenes".
    pub dataset: String,
    /// e.g. "v1.0-mini".
    pub version: String,
    pub scene_token: String,
    pub scene_name: String,
    pub location: String,
    /// The nuScenes sample token of each frame.
    pub sample_tokens: Vec<String>,
}

/// Options of `generate`.
#[derive(Clone, Debug)]
pub struct GenOptions {
    pub width: u32,
    pub height: u32,
    pub grid: BevGrid,
    /// Most samples taken from one drive (a drive of n samples has n + 14 frames).
    pub samples_per_drive: usize,
    pub threads: usize,
}

impl Default for GenOptions {
    fn default() -> Self {
        GenOptions {
            width: 176,
            height: 64,
            grid: labels::DEFAULT_GRID,
            samples_per_drive: 50,
            threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
        }
    }
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn file_err(path: &Path, reason: impl Into<String>) -> Error {
    Error::File {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

pub(crate) fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let s = serde_json::to_string(v).map_err(|e| file_err(path, e.to_string()))?;
    std::fs::write(path, s).map_err(io(path))
}

pub(crate) fn save_png(
    path: &Path,
    w: u32,
    h: u32,
    data: &[u8],
    color: image::ExtendedColorType,
) -> Result<()> {
    image::save_buffer_with_format(path, data, w, h, color, image::ImageFormat::Png)
        .map_err(|e| file_err(path, e.to_string()))
}

/// Writes one camera's RGB, depth (u16 centimetres, 0 = sky) and flow (KITTI: u16 RGB,
/// u = (R - 2^15) / 64, v = (G - 2^15) / 64, B = valid) as `{name}.png`, `{name}_depth.png`
/// and `{name}_flow.png` in `dir`.
///
/// The 16-bit samples are handed over in native byte order: `image`'s encoder takes `&[u8]`
/// as native-endian u16 and writes PNG's big-endian itself (pre-swapped bytes come out
/// swapped twice).
pub fn write_camera(dir: &Path, name: &str, f: &CameraFrame) -> Result<()> {
    let (w, h) = (f.width as u32, f.height as u32);
    save_png(
        &dir.join(format!("{name}.png")),
        w,
        h,
        &f.rgb,
        image::ExtendedColorType::Rgb8,
    )?;
    let depth: Vec<u8> = f
        .depth
        .iter()
        .flat_map(|d| ((d * 100.0).round().clamp(0.0, 65535.0) as u16).to_ne_bytes())
        .collect();
    save_png(
        &dir.join(format!("{name}_depth.png")),
        w,
        h,
        &depth,
        image::ExtendedColorType::L16,
    )?;
    save_png(
        &dir.join(format!("{name}_flow.png")),
        w,
        h,
        &encode_flow(&f.flow, &f.flow_valid),
        image::ExtendedColorType::Rgb16,
    )
}

/// KITTI flow samples (u16 RGB: u = (R - 2^15) / 64, v = (G - 2^15) / 64, B = valid) in the
/// native byte order `image`'s encoder takes; invalid pixels store zero flow.
pub fn encode_flow(flow: &[[f32; 2]], valid: &[bool]) -> Vec<u8> {
    let enc = |x: f32| ((x * 64.0 + 32768.0).round().clamp(0.0, 65535.0) as u16).to_ne_bytes();
    let mut out = Vec::with_capacity(flow.len() * 6);
    for (fl, ok) in flow.iter().zip(valid) {
        out.extend_from_slice(&enc(if *ok { fl[0] } else { 0.0 }));
        out.extend_from_slice(&enc(if *ok { fl[1] } else { 0.0 }));
        out.extend_from_slice(&(*ok as u16).to_ne_bytes());
    }
    out
}

/// Index of the route point where the route ahead of frame `t0`'s ego starts: the closest
/// point among those the ego can have reached by then. The nearest point alone is wrong where
/// the path crosses itself or closes a loop (an intersection driven twice: the later pass
/// points the other way, and at a loop's end only one point is left), so the search stops
/// at the arc length of frame 0's point plus the distance driven since, plus 20 m. Leaves
/// at least two points ahead (`route` has two or more: `Sequence::open` checks).
pub(crate) fn route_start(route: &[[f32; 2]], frames: &[FrameMeta], t0: usize) -> usize {
    let mut cum = Vec::with_capacity(route.len());
    let mut acc = 0f32;
    for (i, p) in route.iter().enumerate() {
        if i > 0 {
            acc += (p[0] - route[i - 1][0]).hypot(p[1] - route[i - 1][1]);
        }
        cum.push(acc);
    }
    let nearest = |e: &EgoState, upto: f32| {
        let d2 = |p: &[f32; 2]| (p[0] - e.x).powi(2) + (p[1] - e.y).powi(2);
        (0..route.len())
            .take_while(|&i| i == 0 || cum[i] <= upto)
            .min_by(|&a, &b| d2(&route[a]).total_cmp(&d2(&route[b])))
            .unwrap_or(0)
    };
    // Frame 0 starts within the first stretch of its path (measured: <= 27 m from its start).
    let first = nearest(&frames[0].ego, 60.0);
    let driven: f32 = frames[1..=t0]
        .iter()
        .zip(&frames[..t0])
        .map(|(b, a)| (b.ego.x - a.ego.x).hypot(b.ego.y - a.ego.y))
        .sum();
    nearest(&frames[t0].ego, cum[first] + driven + 20.0).min(route.len().saturating_sub(2))
}

pub(crate) fn to_ego(t0: &Se2, p: [f32; 2]) -> [f32; 2] {
    t0.inverse().apply(p)
}

pub(crate) fn wrap(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}

/// Generates `samples` samples of `split` into `out`; `progress(n)` is told each finished sample.
pub fn generate(
    out: &Path,
    split: Split,
    samples: usize,
    seed: u64,
    opt: &GenOptions,
    mut progress: impl FnMut(usize),
) -> Result<DatasetMeta> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let rig = Rig::nuscenes_like(opt.width, opt.height);
    rig.save(&out.join("rig.json"))?;
    let mut meta = DatasetMeta {
        format: FORMAT.into(),
        version: VERSION,
        split,
        seed,
        grid: opt.grid,
        classes: CLASSES.iter().map(|s| s.to_string()).collect(),
        cameras: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
        image_width: opt.width,
        image_height: opt.height,
        frame_dt: FRAME_DT,
        past_frames: PAST_FRAMES,
        future_steps: FUTURE_STEPS,
        samples: 0,
        sequences: vec![],
    };
    let mut done = 0;
    let mut drive = 0u64;
    while done < samples {
        let n = (samples - done).min(opt.samples_per_drive.max(1));
        let name = format!("seq_{drive:05}");
        let ds = split.drive_seed(seed, drive);
        let fam = TownFamily::SEEN[(ds % 3) as usize];
        let mut r = crate::util::Rng::new(ds);
        let mut wp = WorldParams::new(ds, fam, r.range(0.3, 1.2));
        wp.route_length = (n + 20) as f32 * FRAME_DT * 12.0 + 100.0;
        let env = Environment::sample(ds);
        let seq = write_drive(&out.join(&name), &name, wp, env, &rig, opt, n, &mut |_| {
            done += 1;
            progress(done);
        })?;
        meta.sequences.push(SequenceEntry {
            name,
            frames: seq.frames.len(),
            samples: seq.samples.len(),
        });
        drive += 1;
    }
    meta.samples = done;
    write_json(&out.join("dataset.json"), &meta)?;
    Ok(meta)
}

#[allow(clippy::too_many_arguments)]
fn write_drive(
    dir: &Path,
    name: &str,
    wp: WorldParams,
    env: Environment,
    rig: &Rig,
    opt: &GenOptions,
    n_samples: usize,
    progress: &mut dyn FnMut(usize),
) -> Result<SequenceMeta> {
    let n_frames = n_samples + PAST_FRAMES - 1 + FUTURE_STEPS;
    std::fs::create_dir_all(dir.join("labels")).map_err(io(dir))?;
    let mut world = World::new(wp.clone());
    // Let traffic settle before recording.
    world.step(3.0, None);
    let mut prev = world.snapshot();
    world.step(FRAME_DT, None);
    let mut snaps: Vec<Snapshot> = Vec::with_capacity(n_frames);
    for f in 0..n_frames {
        let now = world.snapshot();
        let mut e = env.clone();
        e.noise_seed = env.noise_seed.wrapping_mul(31).wrapping_add(f as u64);
        let frames = world.render(rig, Some(&prev), &e, opt.threads);
        let fdir = dir.join("frames").join(format!("{f:06}"));
        std::fs::create_dir_all(&fdir).map_err(io(&fdir))?;
        // PNG encoding is a good share of the time: spread the cameras over threads.
        let res: Vec<Result<()>> = std::thread::scope(|sc| {
            let hs: Vec<_> = frames
                .iter()
                .enumerate()
                .map(|(c, fr)| {
                    let fdir = &fdir;
                    sc.spawn(move || write_camera(fdir, CAMERA_NAMES[c], fr))
                })
                .collect();
            hs.into_iter()
                .map(|h| h.join().expect("png thread"))
                .collect()
        });
        res.into_iter().collect::<Result<Vec<()>>>()?;
        prev = now.clone();
        snaps.push(now);
        if f + 1 < n_frames {
            world.step(FRAME_DT, None);
        }
    }
    let mut samples = Vec::new();
    for t0 in PAST_FRAMES - 1..PAST_FRAMES - 1 + n_samples {
        let refs: Vec<&Snapshot> = snaps[t0..=t0 + FUTURE_STEPS].iter().collect();
        let lm = labels::sample_labels(&world.town, &opt.grid, &snaps[t0].ego.pose(), &refs);
        save_labels(&dir.join("labels").join(format!("{t0:06}.png")), &lm)?;
        samples.push(t0);
        progress(samples.len());
    }
    let route: Vec<[f32; 2]> = world
        .ego
        .path
        .pts
        .iter()
        .step_by(2)
        .map(|p| [p.x, p.y])
        .collect();
    let meta = SequenceMeta {
        name: name.to_string(),
        world: Some(wp),
        environment: Some(env),
        frames: snaps
            .into_iter()
            .enumerate()
            .map(|(i, s)| FrameMeta {
                index: i,
                time: s.time,
                ego: s.ego,
                agents: s.agents,
            })
            .collect(),
        route,
        samples,
        source: None,
    };
    write_json(&dir.join("sequence.json"), &meta)?;
    Ok(meta)
}

/// A data set opened for reading; sequences load on demand.
pub struct Dataset {
    pub dir: PathBuf,
    pub meta: DatasetMeta,
    pub rig: Rig,
}

/// One drive: its JSON is in memory, images are read when asked for.
pub struct Sequence {
    pub dir: PathBuf,
    pub meta: SequenceMeta,
    pub grid: BevGrid,
    pub width: u32,
    pub height: u32,
}

/// Everything a trainer needs for one sample.
#[derive(Clone, Debug)]
pub struct Sample {
    /// [PAST_FRAMES][NUM_CAMERAS] RGB8 images, oldest frame first, cameras in rig order.
    pub images: Vec<Vec<Vec<u8>>>,
    pub width: u32,
    pub height: u32,
    /// World poses of the 5 past frames, oldest first (the last is t0).
    pub past_poses: Vec<Se2>,
    /// Ego state at t0 (world frame).
    pub ego: EgoState,
    /// The expert's states t0+1 .. t0+10 in the ego frame of t0: [x, y, heading, curvature,
    /// speed, accel].
    pub future: Vec<[f32; 6]>,
    /// Route ahead in the ego frame of t0 (a point every metre, up to 80 m).
    pub route: Vec<[f32; 2]>,
    pub labels: LabelMaps,
    /// Per camera, GT flow t0-1 -> t0 at the pixels of t0 (and validity), for the teacher.
    pub flow: Vec<Vec<[f32; 2]>>,
    pub flow_valid: Vec<Vec<bool>>,
    /// Per camera, metric depth at t0 (0 = sky).
    pub depth: Vec<Vec<f32>>,
}

/// Writes label maps as the label PNG that `decode_labels` reads.
pub(crate) fn save_labels(path: &Path, lm: &LabelMaps) -> Result<()> {
    save_png(
        path,
        lm.cols as u32,
        (lm.rows * lm.steps) as u32,
        &lm.bits,
        image::ExtendedColorType::L8,
    )
}

/// Label maps from the bytes of a label PNG (`cols` wide, `11 * rows` high, 8-bit grey, bits
/// 0..3 = the four classes).
pub fn decode_labels(bytes: &[u8], grid: &BevGrid, path: &Path) -> Result<LabelMaps> {
    let steps = FUTURE_STEPS + 1;
    let want = (grid.cols, grid.rows * steps);
    // Check the header's size before decoding, so a hostile file cannot ask for a huge buffer.
    let reader =
        image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| file_err(path, format!("cannot read PNG: {e}")))?;
    if (w as usize, h as usize) != want {
        return Err(file_err(
            path,
            format!("{w}x{h} label image, expected {}x{}", want.0, want.1),
        ));
    }
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| file_err(path, format!("cannot read PNG: {e}")))?;
    match img {
        image::DynamicImage::ImageLuma8(b) => {
            let bits = b.into_raw();
            if bits.iter().any(|v| *v > 15) {
                return Err(file_err(path, "label values use bits beyond the 4 classes"));
            }
            Ok(LabelMaps {
                steps,
                rows: grid.rows,
                cols: grid.cols,
                bits,
            })
        }
        _ => Err(file_err(path, "expected an 8-bit grey PNG")),
    }
}

fn parse_json<T: for<'de> Deserialize<'de>>(bytes: &[u8], path: &Path) -> Result<T> {
    serde_json::from_slice(bytes).map_err(|e| file_err(path, format!("invalid JSON: {e}")))
}

impl DatasetMeta {
    /// `dataset.json` from its bytes, checked: format and version, 5 past / 10 future frames, a
    /// sane grid and image size, sequence names that stay inside the data set's folder.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<DatasetMeta> {
        let meta: DatasetMeta = parse_json(bytes, path)?;
        if meta.format != FORMAT || meta.version != VERSION {
            return Err(file_err(
                path,
                format!(
                    "format {} v{} is not {FORMAT} v{VERSION}",
                    meta.format, meta.version
                ),
            ));
        }
        if meta.past_frames != PAST_FRAMES || meta.future_steps != FUTURE_STEPS {
            return Err(file_err(path, "past_frames/future_steps differ from 5/10"));
        }
        let g = &meta.grid;
        if !(g.cell.is_finite() && g.cell > 0.0 && g.x_max.is_finite() && g.y_max.is_finite())
            || g.rows == 0
            || g.cols == 0
            || g.rows > 4096
            || g.cols > 4096
        {
            return Err(file_err(
                path,
                format!("grid {g:?} is not a usable BEV grid"),
            ));
        }
        let (w, h) = (meta.image_width, meta.image_height);
        if w == 0 || h == 0 || w > 8192 || h > 8192 {
            return Err(file_err(
                path,
                format!("image size {w}x{h} is out of range"),
            ));
        }
        for e in &meta.sequences {
            let plain = !e.name.is_empty()
                && e.name != ".."
                && e.name != "."
                && !e.name.contains(['/', '\\', '\0']);
            if !plain {
                return Err(file_err(
                    path,
                    format!("sequence name {:?} is not a plain folder name", e.name),
                ));
            }
        }
        Ok(meta)
    }
}

impl SequenceMeta {
    /// `sequence.json` from its bytes, checked: finite ego states, a route of >= 2 finite points,
    /// and every sample's t0 with five past and ten future frames inside the sequence.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<SequenceMeta> {
        let meta: SequenceMeta = parse_json(bytes, path)?;
        for (i, f) in meta.frames.iter().enumerate() {
            if !(f.ego.to_array().iter().all(|v| v.is_finite()) && f.time.is_finite()) {
                return Err(file_err(
                    path,
                    format!("frame {i}: non-finite ego state or time"),
                ));
            }
        }
        if meta.route.len() < 2 || meta.route.iter().flatten().any(|v| !v.is_finite()) {
            return Err(file_err(path, "route needs at least two finite points"));
        }
        for (j, &t0) in meta.samples.iter().enumerate() {
            if t0 + 1 < PAST_FRAMES || t0 + FUTURE_STEPS >= meta.frames.len() {
                return Err(file_err(
                    path,
                    format!(
                        "sample {j}: t0 = {t0} needs frames {}..={} of {}",
                        (t0 + 1).saturating_sub(PAST_FRAMES),
                        t0 + FUTURE_STEPS,
                        meta.frames.len()
                    ),
                ));
            }
        }
        Ok(meta)
    }
}

fn load_png(path: &Path) -> Result<image::DynamicImage> {
    image::open(path).map_err(|e| file_err(path, format!("cannot read PNG: {e}")))
}

impl Dataset {
    pub fn open(dir: &Path) -> Result<Dataset> {
        let p = dir.join("dataset.json");
        let meta = DatasetMeta::parse(&std::fs::read(&p).map_err(io(&p))?, &p)?;
        let rig = Rig::load(&dir.join("rig.json"))?;
        if rig.image_size() != (meta.image_width, meta.image_height) {
            return Err(file_err(
                &dir.join("rig.json"),
                "image size differs from dataset.json",
            ));
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            meta,
            rig,
        })
    }
    pub fn num_sequences(&self) -> usize {
        self.meta.sequences.len()
    }
    pub fn sequence(&self, i: usize) -> Result<Sequence> {
        let e = &self.meta.sequences[i];
        let dir = self.dir.join(&e.name);
        let p = dir.join("sequence.json");
        let meta = SequenceMeta::parse(&std::fs::read(&p).map_err(io(&p))?, &p)?;
        Ok(Sequence {
            dir,
            meta,
            grid: self.meta.grid,
            width: self.meta.image_width,
            height: self.meta.image_height,
        })
    }
}

impl Sequence {
    pub fn num_samples(&self) -> usize {
        self.meta.samples.len()
    }
    fn cam_path(&self, frame: usize, cam: usize, suffix: &str) -> PathBuf {
        self.dir
            .join("frames")
            .join(format!("{frame:06}"))
            .join(format!("{}{suffix}.png", CAMERA_NAMES[cam]))
    }
    fn check_size(&self, path: &Path, img: &image::DynamicImage) -> Result<()> {
        if (img.width(), img.height()) != (self.width, self.height) {
            return Err(file_err(
                path,
                format!(
                    "{}x{} image, expected {}x{}",
                    img.width(),
                    img.height(),
                    self.width,
                    self.height
                ),
            ));
        }
        Ok(())
    }
    /// RGB8 `[h][w][3]` of one camera at one frame.
    pub fn image(&self, frame: usize, cam: usize) -> Result<Vec<u8>> {
        let p = self.cam_path(frame, cam, "");
        let img = load_png(&p)?;
        self.check_size(&p, &img)?;
        match img {
            image::DynamicImage::ImageRgb8(b) => Ok(b.into_raw()),
            _ => Err(file_err(&p, "expected an 8-bit RGB PNG")),
        }
    }
    /// Metric depth (m, 0 = sky) `[h][w]`.
    pub fn depth(&self, frame: usize, cam: usize) -> Result<Vec<f32>> {
        let p = self.cam_path(frame, cam, "_depth");
        let img = load_png(&p)?;
        self.check_size(&p, &img)?;
        match img {
            image::DynamicImage::ImageLuma16(b) => {
                Ok(b.into_raw().iter().map(|v| *v as f32 / 100.0).collect())
            }
            _ => Err(file_err(&p, "expected a 16-bit grey PNG")),
        }
    }
    /// Flow (pixels) and validity `[h][w]` of one camera at one frame.
    pub fn flow(&self, frame: usize, cam: usize) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        self.read_flow(&self.cam_path(frame, cam, "_flow"))
    }
    /// The teacher's deployed flow estimator on frames `frame - 1 -> frame` of one camera, as
    /// `ivmp dataset flow` stored it (see [`flow_est`]); every pixel is valid.
    pub fn flow_est(&self, frame: usize, cam: usize) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        self.read_flow(&self.cam_path(frame, cam, flow_est::SUFFIX))
    }
    /// Exact (`FlowInput::Exact`) or estimated flow of one camera at one frame.
    pub fn flow_of(
        &self,
        input: flow_est::FlowInput,
        frame: usize,
        cam: usize,
    ) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        match input {
            flow_est::FlowInput::Exact => self.flow(frame, cam),
            flow_est::FlowInput::Estimator => self.flow_est(frame, cam),
        }
    }
    fn read_flow(&self, p: &Path) -> Result<(Vec<[f32; 2]>, Vec<bool>)> {
        let img = load_png(p)?;
        self.check_size(p, &img)?;
        match img {
            image::DynamicImage::ImageRgb16(b) => {
                let raw = b.into_raw();
                let mut f = Vec::with_capacity(raw.len() / 3);
                let mut v = Vec::with_capacity(raw.len() / 3);
                for px in raw.chunks_exact(3) {
                    f.push([
                        (px[0] as f32 - 32768.0) / 64.0,
                        (px[1] as f32 - 32768.0) / 64.0,
                    ]);
                    v.push(px[2] != 0);
                }
                Ok((f, v))
            }
            _ => Err(file_err(p, "expected a 16-bit RGB PNG (KITTI flow)")),
        }
    }
    /// Label maps of the sample whose t0 is frame `t0`.
    pub fn labels(&self, t0: usize) -> Result<LabelMaps> {
        let p = self.dir.join("labels").join(format!("{t0:06}.png"));
        decode_labels(&std::fs::read(&p).map_err(io(&p))?, &self.grid, &p)
    }

    /// Sample `j` of this sequence (reads 30 images, 6 flows, 6 depths, 1 label PNG).
    pub fn sample(&self, j: usize) -> Result<Sample> {
        let t0 = self.meta.samples[j];
        let mut s = self.sample_meta(j)?;
        for f in t0 + 1 - PAST_FRAMES..=t0 {
            s.images.push(
                (0..NUM_CAMERAS)
                    .map(|c| self.image(f, c))
                    .collect::<Result<Vec<_>>>()?,
            );
        }
        for c in 0..NUM_CAMERAS {
            let (f, v) = self.flow(t0, c)?;
            s.flow.push(f);
            s.flow_valid.push(v);
            s.depth.push(self.depth(t0, c)?);
        }
        Ok(s)
    }

    /// Sample `j` without its pixels (images, flow and depth empty): poses, ego state, expert
    /// future, route and labels, for readers that stream the frames themselves.
    pub fn sample_meta(&self, j: usize) -> Result<Sample> {
        let t0 = *self.meta.samples.get(j).ok_or_else(|| {
            file_err(
                &self.dir,
                format!("sample {j} of {} does not exist", self.meta.samples.len()),
            )
        })?;
        self.sample_with_labels(j, self.labels(t0)?)
    }

    /// `sample_meta` with the labels given (the parsers' fuzz entry point).
    pub fn sample_with_labels(&self, j: usize, labels: LabelMaps) -> Result<Sample> {
        let t0 = *self.meta.samples.get(j).ok_or_else(|| {
            file_err(
                &self.dir,
                format!("sample {j} of {} does not exist", self.meta.samples.len()),
            )
        })?;
        let fr = &self.meta.frames;
        let pose0 = fr[t0].ego.pose();
        let future = (t0 + 1..=t0 + FUTURE_STEPS)
            .map(|k| {
                let e = fr[k].ego;
                let [x, y] = to_ego(&pose0, [e.x, e.y]);
                [
                    x,
                    y,
                    wrap(e.heading - pose0.yaw),
                    e.curvature,
                    e.speed,
                    e.accel,
                ]
            })
            .collect();
        // Route ahead from the closest route point the ego can have reached.
        let start = route_start(&self.meta.route, fr, t0);
        let route = self.meta.route[start..]
            .iter()
            .take(81)
            .map(|p| to_ego(&pose0, *p))
            .collect();
        Ok(Sample {
            images: Vec::new(),
            width: self.width,
            height: self.height,
            past_poses: (t0 + 1 - PAST_FRAMES..=t0)
                .map(|k| fr[k].ego.pose())
                .collect(),
            ego: fr[t0].ego,
            future,
            route,
            labels,
            flow: Vec::new(),
            flow_valid: Vec::new(),
            depth: Vec::new(),
        })
    }
}

/// What `check` found.
#[derive(Clone, Debug, Serialize)]
pub struct CheckReport {
    pub samples: usize,
    pub cameras: usize,
    pub past_frames: usize,
    pub future_steps: usize,
    pub class_shares: BTreeMap<String, f64>,
    pub sequences: usize,
    pub frames: usize,
    pub files: usize,
}

/// Reads and validates every file of the data set.
pub fn check(dir: &Path) -> Result<CheckReport> {
    let ds = Dataset::open(dir)?;
    let mut samples = 0;
    let mut frames = 0;
    let mut files = 2;
    let mut shares = [0f64; 4];
    for i in 0..ds.num_sequences() {
        let seq = ds.sequence(i)?;
        files += 1;
        let sj = seq.dir.join("sequence.json");
        let entry = &ds.meta.sequences[i];
        if seq.meta.frames.len() != entry.frames || seq.meta.samples.len() != entry.samples {
            return Err(file_err(
                &sj,
                "frame/sample counts differ from dataset.json",
            ));
        }
        for (k, f) in seq.meta.frames.iter().enumerate() {
            if f.index != k || !f.ego.to_array().iter().all(|v| v.is_finite()) {
                return Err(file_err(
                    &sj,
                    format!("frame {k}: bad index or non-finite ego state"),
                ));
            }
            for c in 0..NUM_CAMERAS {
                seq.image(k, c)?;
                seq.depth(k, c)?;
                seq.flow(k, c)?;
                files += 3;
            }
        }
        for &t0 in &seq.meta.samples {
            if t0 + 1 < PAST_FRAMES || t0 + FUTURE_STEPS >= seq.meta.frames.len() {
                return Err(file_err(
                    &sj,
                    format!("sample t0 = {t0} has no 5 past / 10 future frames"),
                ));
            }
            let lm = seq.labels(t0)?;
            files += 1;
            for (s, v) in shares.iter_mut().zip(lm.class_shares()) {
                *s += v;
            }
        }
        samples += seq.meta.samples.len();
        frames += seq.meta.frames.len();
    }
    if samples != ds.meta.samples {
        return Err(file_err(
            &dir.join("dataset.json"),
            format!("says {} samples, found {samples}", ds.meta.samples),
        ));
    }
    let class_shares = CLASSES
        .iter()
        .zip(shares)
        .map(|(c, s)| (c.to_string(), s / samples.max(1) as f64))
        .collect();
    Ok(CheckReport {
        samples,
        cameras: ds.rig.len(),
        past_frames: PAST_FRAMES,
        future_steps: FUTURE_STEPS,
        class_shares,
        sequences: ds.num_sequences(),
        frames,
        files,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(index: usize, x: f32, y: f32) -> FrameMeta {
        FrameMeta {
            index,
            time: index as f64 * FRAME_DT as f64,
            ego: EgoState {
                x,
                y,
                ..EgoState::default()
            },
            agents: vec![],
        }
    }

    /// A path east along y = 0 from x = -10, then north, west and south round a 40 m block,
    /// then south through the first leg's crossing, 0.3 m east of it: the crossing near
    /// (20, 0) is passed twice, 1 m between points.
    fn crossing_route() -> Vec<[f32; 2]> {
        let mut r: Vec<[f32; 2]> = (-10..=40).map(|x| [x as f32, 0.0]).collect();
        r.extend((1..=40).map(|y| [40.0, y as f32]));
        r.extend((1..=20).map(|x| [40.0 - x as f32, 40.0]));
        r.extend((1..=60).map(|y| [20.3, 40.0 - y as f32]));
        r
    }

    #[test]
    fn route_ahead_starts_at_the_pass_the_ego_is_on_not_a_later_one() {
        let route = crossing_route();
        // The ego drives east from x = -5 in 2.52 m steps and is at (20.2, 0) at frame 10:
        // nearer the later southbound pass's (20.3, 0) than its own pass's (20, 0).
        let frames: Vec<FrameMeta> = (0..=10)
            .map(|k| frame(k, -5.0 + 2.52 * k as f32, 0.0))
            .collect();
        let later = route.iter().position(|p| *p == [20.3, 0.0]).unwrap();
        assert!(later >= 150, "the fixture's second pass is at {later}");
        let s = route_start(&route, &frames, 10);
        assert_eq!(route[s], [20.0, 0.0], "start {s}");
        assert!(s < 40, "picked the later pass at {s}");
        // Off the crossing the nearest point is the answer, as before.
        assert_eq!(route[route_start(&route, &frames, 4)], [5.0, 0.0]);
    }

    #[test]
    fn route_ahead_keeps_two_points_at_the_end_of_the_path() {
        let route = crossing_route();
        let n = route.len();
        let end = route[n - 1];
        let frames: Vec<FrameMeta> = (0..=200)
            .map(|k| {
                let p = route[(k + 10).min(n - 1)];
                frame(k, p[0], p[1])
            })
            .collect();
        let s = route_start(&route, &frames, 200);
        assert_eq!(s, n - 2, "ego at {end:?}");
    }
}
