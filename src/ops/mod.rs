//! One module per shader family: shapes, params, graph-node builders and a plain CPU reference.
//! Activations are channels-last `[n, h, w, c]` f32; weights arrive in PyTorch layouts and are
//! repacked here.

pub mod conv2d;
pub mod flow;
pub mod gemm;
pub mod map_pack;
pub mod norm;
pub mod preprocess;
pub mod resample;
pub mod roofline;
pub mod se;
pub mod softmax;
pub mod splat;
pub mod upconv;
pub mod warp;

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, TensorId};

/// Fused activation applied after bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Act {
    /// Identity.
    #[default]
    None,
    /// max(v, 0).
    Relu,
    /// v * sigmoid(v) (swish).
    Silu,
    /// 1 / (1 + exp(-v)).
    Sigmoid,
}

impl Act {
    /// The value of the kernels' `ACT` override constant (as `act.wgsl` reads it).
    pub fn code(self) -> f64 {
        match self {
            Act::None => 0.0,
            Act::Relu => 1.0,
            Act::Silu => 2.0,
            Act::Sigmoid => 3.0,
        }
    }
    /// CPU reference, same formula as `act.wgsl`.
    pub fn apply(self, v: f32) -> f32 {
        match self {
            Act::None => v,
            Act::Relu => v.max(0.0),
            Act::Silu => v / (1.0 + (-v).exp()),
            Act::Sigmoid => 1.0 / (1.0 + (-v).exp()),
        }
    }
}

/// A channel slice `[c_off, c_off + c)` of an NHWC tensor `[n, h, w, c_total]`: how concat
/// works without a copy kernel (producers write at offsets, consumers read a slice).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct View {
    /// The tensor viewed.
    pub t: TensorId,
    /// Batch.
    pub n: usize,
    /// Height (rows).
    pub h: usize,
    /// Width (columns).
    pub w: usize,
    /// Channels per pixel of the tensor: the view's pixel stride.
    pub c_total: usize,
    /// First channel of the view.
    pub c_off: usize,
    /// Channels in the view.
    pub c: usize,
}

impl View {
    /// The whole tensor; it must be 4-D NHWC.
    pub fn of(g: &GraphBuilder, t: TensorId) -> Result<View> {
        let info = g.info(t);
        let [n, h, w, c] = info.shape[..] else {
            return Err(Error::Tensor {
                tensor: info.name.clone(),
                reason: format!(
                    "expected an NHWC (4-D) tensor, found shape {:?}",
                    info.shape
                ),
            });
        };
        Ok(View {
            t,
            n,
            h,
            w,
            c_total: c,
            c_off: 0,
            c,
        })
    }

    /// Whether every pixel's first channel of this view starts a whole vec4 of its tensor
    /// (stride and offset multiples of 4): the kernels that bind it as `array<vec4<f32>>` may
    /// then read four channels per load.
    pub fn vec4_aligned(&self) -> bool {
        self.c_total.is_multiple_of(4) && self.c_off.is_multiple_of(4)
    }

    /// Channels `[off, off + c)` of this view.
    pub fn slice(self, off: usize, c: usize) -> Result<View> {
        if off + c > self.c {
            return Err(Error::param(
                "view",
                format!(
                    "channel slice {off}..{} outside {} channels",
                    off + c,
                    self.c
                ),
            ));
        }
        Ok(View {
            c_off: self.c_off + off,
            c,
            ..self
        })
    }
}

/// The value of a kernel's vec4-path override constant (`XV4`, `YV4`, `V4`): 1 when every
/// view is [`View::vec4_aligned`] and the channels a loop runs over are a multiple of 4.
pub(crate) fn vec4_constant(views: &[View], channels: usize) -> f64 {
    if views.iter().all(View::vec4_aligned) && channels.is_multiple_of(4) {
        1.0
    } else {
        0.0
    }
}

/// Host-side NHWC tensor used by the CPU references.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    /// Batch.
    pub n: usize,
    /// Height (rows).
    pub h: usize,
    /// Width (columns).
    pub w: usize,
    /// Channels.
    pub c: usize,
    /// `n * h * w * c` values, channels-last.
    pub data: Vec<f32>,
}

impl HostTensor {
    /// A zero tensor `[n, h, w, c]`.
    pub fn zeros(n: usize, h: usize, w: usize, c: usize) -> Self {
        HostTensor {
            n,
            h,
            w,
            c,
            data: vec![0.0; n * h * w * c],
        }
    }
    /// Wraps `data` as `[n, h, w, c]`; panics when its length is not `n * h * w * c`.
    pub fn from_vec(n: usize, h: usize, w: usize, c: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), n * h * w * c, "host tensor size");
        HostTensor { n, h, w, c, data }
    }
    /// Flat index of element (n, y, x, c).
    #[inline]
    pub fn idx(&self, n: usize, y: usize, x: usize, c: usize) -> usize {
        ((n * self.h + y) * self.w + x) * self.c + c
    }
    /// Element (n, y, x, c).
    #[inline]
    pub fn at(&self, n: usize, y: usize, x: usize, c: usize) -> f32 {
        self.data[self.idx(n, y, x, c)]
    }
    /// Channels `[off, off + c)` as a new tensor.
    pub fn channels(&self, off: usize, c: usize) -> HostTensor {
        let mut o = HostTensor::zeros(self.n, self.h, self.w, c);
        for p in 0..self.n * self.h * self.w {
            o.data[p * c..(p + 1) * c]
                .copy_from_slice(&self.data[p * self.c + off..p * self.c + off + c]);
        }
        o
    }
}

/// Largest |a - b| and whether every element satisfies |a - b| <= atol + rtol * |b|.
pub fn compare(a: &[f32], b: &[f32], atol: f32, rtol: f32) -> (f32, bool) {
    assert_eq!(a.len(), b.len(), "compare: lengths differ");
    let mut max = 0f32;
    let mut ok = true;
    for (&x, &y) in a.iter().zip(b) {
        let d = (x - y).abs();
        // NaN differences fail too.
        if d.is_nan() || d > atol + rtol * y.abs() {
            ok = false;
        }
        if d > max || d.is_nan() {
            max = if d.is_nan() { f32::INFINITY } else { d };
        }
    }
    (max, ok)
}
