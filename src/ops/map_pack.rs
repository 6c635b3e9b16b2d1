//! The planner's packed maps: maps `[n, H, W, 8]` (pairs (p, 1 - p) per class: drivable, lane
//! divider, vehicle, pedestrian) -> packed words `[n * H * W * 6]` u32 and non-finite counts
//! `[invocations]` (map_pack.wgsl has the layout: per cell, everything one bilinear read there
//! needs, 16-bit unorm). Written by the network's last softmax when a planner follows it
//! ([`softmax::add_maps`](crate::ops::softmax::add_maps)) or by the planner's own packing node
//! for maps from anywhere else; read by the planner's cost kernel. It lives in `ops` because
//! both the network's softmax and the planner write it. [`pack`] is the CPU reference of both
//! producers, word for word (with a non-identity [`Calibration`] to one 16-bit step: the
//! shaders' division may differ from the host's by an ulp).

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, TensorId};

/// Channels per map cell: (p, 1 - p) of drivable, lane divider, vehicle, pedestrian.
pub const CHANNELS: usize = 8;
/// u32 words per packed entry: four taps' (p_vehicle, p_pedestrian), two rows'
/// (1 - p_drivable) pairs.
pub const WORDS: usize = 6;
/// Runs of cells per producer invocation (`RUNS_PER` in map_pack.wgsl): one non-finite count
/// per invocation.
pub const RUNS_PER: usize = 8;

/// How the packing reads a producer's probabilities. A map loss with positive weight w on
/// class c (`-(w y log p + (1 - y) log(1 - p))`, the trainer's `class_pos_weight`) drives p
/// towards w q / (w q + 1 - q) for a true frequency q: the odds times w. The packing undoes it,
/// `q = p / (p + w (1 - p))`, so the planner scores probabilities (w = 1: p as it is). Only the
/// classes the planner reads matter: drivable, vehicle, pedestrian (the lane divider's weight
/// is kept for the record).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    /// Positive weight per class: drivable, lane divider, vehicle, pedestrian (> 0, finite).
    pub pos_weight: [f32; 4],
}

impl Default for Calibration {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Calibration {
    /// Probabilities read as they are (maps trained without positive weights, or not trained).
    pub const IDENTITY: Calibration = Calibration {
        pos_weight: [1.0; 4],
    };

    /// Checks every weight is finite and > 0 (`what` names the setting in the error).
    pub fn new(pos_weight: [f32; 4], what: &str) -> Result<Calibration> {
        if pos_weight.iter().any(|w| !w.is_finite() || *w <= 0.0) {
            return Err(Error::param(
                what,
                format!("{pos_weight:?}: every positive weight must be finite and > 0"),
            ));
        }
        Ok(Calibration { pos_weight })
    }

    /// Whether every weight is 1 (the packing reads p unchanged).
    pub fn is_identity(&self) -> bool {
        self.pos_weight == [1.0; 4]
    }

    /// 16-bit steps a GPU packing may lie from [`pack`]'s: none without calibration, one with
    /// it (the shaders' division may round an ulp differently from the host's).
    pub fn pack_steps(&self) -> u32 {
        if self.is_identity() { 0 } else { 1 }
    }

    /// Class `c`'s probability `p` as the planner reads it (`calib` in map_pack.wgsl).
    pub fn read(&self, c: usize, p: f32) -> f32 {
        let w = self.pos_weight[c];
        if w == 1.0 { p } else { p / (p + w * (1.0 - p)) }
    }

    /// The override constants of map_pack.wgsl.
    pub fn constants(&self) -> [(&'static str, f64); 3] {
        [
            ("POS_W_DRIVABLE", self.pos_weight[0] as f64),
            ("POS_W_VEHICLE", self.pos_weight[2] as f64),
            ("POS_W_PEDESTRIAN", self.pos_weight[3] as f64),
        ]
    }
}

/// The geometry of `n` packed maps of `rows x cols` cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PackShape {
    /// Maps (the eleven of a plan).
    pub n: usize,
    /// Grid rows.
    pub rows: usize,
    /// Grid columns.
    pub cols: usize,
}

impl PackShape {
    /// Cells in all maps.
    pub fn cells(&self) -> usize {
        self.n * self.rows * self.cols
    }
    /// u32 words of the packed tensor.
    pub fn words(&self) -> usize {
        self.cells() * WORDS
    }
    /// Cells per run along a row (`PACK_RUN`): 4, 2 or 1, whichever first divides the columns.
    pub fn run(&self) -> usize {
        [4, 2, 1]
            .into_iter()
            .find(|r| self.cols.is_multiple_of(*r))
            .unwrap_or(1)
    }
    /// Runs in all maps.
    pub fn runs(&self) -> usize {
        self.cells() / self.run()
    }
    /// Producer invocations = entries of the non-finite count tensor.
    pub fn invocations(&self) -> usize {
        self.runs().div_ceil(RUNS_PER)
    }
    /// The override constants of map_pack.wgsl for this shape.
    pub fn constants(&self) -> [(&'static str, f64); 3] {
        [
            ("MAP_ROWS", self.rows as f64),
            ("MAP_COLS", self.cols as f64),
            ("PACK_RUN", self.run() as f64),
        ]
    }
    /// Errors unless the grid has at least 2 x 2 cells and the words fit u32 indices.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.n == 0 || self.rows < 2 || self.cols < 2 || self.words() > u32::MAX as usize {
            return Err(Error::param(what, format!("packed maps of shape {self:?}")));
        }
        Ok(())
    }
}

/// Handles of packed maps in a graph under construction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PackedMaps {
    /// The packed words `[shape.words()]` (u32 bits in an f32 tensor).
    pub packed: TensorId,
    /// Non-finite values of the maps per producer invocation `[shape.invocations()]`.
    pub flags: TensorId,
    /// Their geometry.
    pub shape: PackShape,
    /// How their producer reads the probabilities it packs.
    pub calib: Calibration,
}

impl PackedMaps {
    /// Declares the two transients (`packed`, `flags` are their names); their producer reads
    /// the maps through `calib`.
    pub fn declare(
        g: &mut GraphBuilder,
        packed: &str,
        flags: &str,
        shape: PackShape,
        calib: Calibration,
    ) -> Result<PackedMaps> {
        shape.validate(packed)?;
        Ok(PackedMaps {
            packed: g.transient(packed, &[shape.words()])?,
            flags: g.transient(flags, &[shape.invocations()])?,
            shape,
            calib,
        })
    }

    /// The override constants of a producer: the shape's and the calibration's.
    pub fn constants(&self) -> Vec<(&'static str, f64)> {
        let mut c = self.shape.constants().to_vec();
        c.extend(self.calib.constants());
        c
    }

    /// Errors unless `maps` holds `[n, rows, cols, 8]` floats of this shape.
    pub fn check_maps(&self, g: &GraphBuilder, node: &str, maps: TensorId) -> Result<()> {
        let info = g.info(maps);
        if info.len() != self.shape.cells() * CHANNELS {
            return Err(Error::node(
                node,
                format!(
                    "maps tensor {:?} has shape {:?}, expected [{}, {}, {}, {CHANNELS}]",
                    info.name, info.shape, self.shape.n, self.shape.rows, self.shape.cols
                ),
            ));
        }
        Ok(())
    }
}

/// The 16 bits `pack2x16unorm` stores for `x`: NaN -> 0 (the shaders map it so, the WGSL
/// builtin leaves it open), clamp to [0, 1], round to nearest (ties to even) of x * 65535.
pub fn unorm16_bits(x: f32) -> u32 {
    let x = if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) };
    (x * 65535.0).round_ties_even() as u32
}

/// `pack2x16unorm(a, b)` with [`unorm16_bits`].
pub fn pack2x16(a: f32, b: f32) -> u32 {
    unorm16_bits(a) | (unorm16_bits(b) << 16)
}

/// First word of `got` whose 16-bit halves differ from `want`'s by more than `steps` (the
/// tolerance of a calibrated packing, whose division may round differently on the GPU).
pub fn first_word_apart(got: &[u32], want: &[u32], steps: u32) -> Option<usize> {
    if got.len() != want.len() {
        return Some(got.len().min(want.len()));
    }
    let apart = |a: u32, b: u32| (a as i64 - b as i64).unsigned_abs() > steps as u64;
    got.iter()
        .zip(want)
        .position(|(&a, &b)| apart(a & 0xffff, b & 0xffff) || apart(a >> 16, b >> 16))
}

/// CPU reference of the packing (softmax_maps and plan_maps write the same words): maps
/// `[n, rows, cols, 8]` read through `calib` -> (packed words `[n * rows * cols * 6]`,
/// non-finite count of the maps as given per producer invocation `[shape.invocations()]`).
pub fn pack(maps: &[f32], shape: PackShape, calib: &Calibration) -> (Vec<u32>, Vec<f32>) {
    let (rows, cols) = (shape.rows, shape.cols);
    let vp = |cell: usize| {
        let m = &maps[cell * CHANNELS..(cell + 1) * CHANNELS];
        pack2x16(calib.read(2, m[4]), calib.read(3, m[6]))
    };
    let nd = |cell: usize| 1.0 - calib.read(0, maps[cell * CHANNELS]);
    let mut words = vec![0u32; shape.words()];
    for t in 0..shape.n {
        for r in 0..rows {
            for c in 0..cols {
                let e = (t * rows + r) * cols + c;
                // Taps past the last row or column are 0 (map_pack.wgsl).
                let at = |dr: usize, dc: usize| {
                    (r + dr < rows && c + dc < cols).then_some(e + dr * cols + dc)
                };
                let tap = |dr, dc| at(dr, dc).map_or(0, vp);
                let nd_of = |dr, dc| at(dr, dc).map_or(0.0, nd);
                let w = &mut words[e * WORDS..(e + 1) * WORDS];
                w[0] = tap(0, 0);
                w[1] = tap(0, 1);
                w[2] = tap(1, 0);
                w[3] = tap(1, 1);
                w[4] = if at(0, 0).is_some() {
                    pack2x16(nd_of(0, 0), nd_of(0, 1))
                } else {
                    0
                };
                w[5] = if at(1, 0).is_some() {
                    pack2x16(nd_of(1, 0), nd_of(1, 1))
                } else {
                    0
                };
            }
        }
    }
    let mut flags = vec![0f32; shape.invocations()];
    let (run, n_inv) = (shape.run(), shape.invocations());
    for (cell, m) in maps.chunks(CHANNELS).take(shape.cells()).enumerate() {
        flags[(cell / run) % n_inv] += m.iter().filter(|v| !v.is_finite()).count() as f32;
    }
    (words, flags)
}
