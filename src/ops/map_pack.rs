//! The planner's packed maps: maps `[n, H, W, 8]` (pairs (p, 1 - p) per class: drivable, lane
//! divider, vehicle, pedestrian) -> packed words `[n * H * W * 6]` u32 and non-finite counts
//! `[invocations]` (map_pack.wgsl has the layout: per cell, everything one bilinear read there
//! needs, 16-bit unorm). Written by the network's last softmax when a planner follows it
//! ([`softmax::add_maps`](crate::ops::softmax::add_maps)) or by the planner's own packing node
//! for maps from anywhere else; read by the planner's cost kernel. It lives in `ops` because
//! both the network's softmax and the planner write it. [`pack`] is the CPU reference of both
//! producers, word for word.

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
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PackedMaps {
    /// The packed words `[shape.words()]` (u32 bits in an f32 tensor).
    pub packed: TensorId,
    /// Non-finite values of the maps per producer invocation `[shape.invocations()]`.
    pub flags: TensorId,
    /// Their geometry.
    pub shape: PackShape,
}

impl PackedMaps {
    /// Declares the two transients (`packed`, `flags` are their names).
    pub fn declare(
        g: &mut GraphBuilder,
        packed: &str,
        flags: &str,
        shape: PackShape,
    ) -> Result<PackedMaps> {
        shape.validate(packed)?;
        Ok(PackedMaps {
            packed: g.transient(packed, &[shape.words()])?,
            flags: g.transient(flags, &[shape.invocations()])?,
            shape,
        })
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

/// CPU reference of the packing (softmax_maps and plan_maps write the same words): maps
/// `[n, rows, cols, 8]` -> (packed words `[n * rows * cols * 6]`, non-finite count per
/// producer invocation `[shape.invocations()]`).
pub fn pack(maps: &[f32], shape: PackShape) -> (Vec<u32>, Vec<f32>) {
    let (rows, cols) = (shape.rows, shape.cols);
    let vp = |cell: usize| {
        let m = &maps[cell * CHANNELS..(cell + 1) * CHANNELS];
        pack2x16(m[4], m[6])
    };
    let nd = |cell: usize| 1.0 - maps[cell * CHANNELS];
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
