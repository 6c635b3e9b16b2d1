//! Squeeze-excitation: x `[n, h, w, c]` (view) -> s = sigmoid(W2 silu(W1 mean(x) + b1) + b2)
//! `[n, c]` -> y = x * s (view, in place allowed). W1 `[hidden, c, 1, 1]`, W2 `[c, hidden, 1, 1]`
//! as in PyTorch's SE blocks (reduce / expand 1x1 convs).

use crate::error::{Error, Result};
use crate::gpu::{GraphBuilder, Kernel, NodeDesc, TensorId};
use crate::gpu_params;
use crate::ops::{HostTensor, View};

gpu_params! {
    /// Mirrors `SeParams` in se.wgsl.
    pub struct SeParams {
        /// Batch (one squeeze workgroup per image).
        pub n: u32,
        /// Pixels per image (h * w).
        pub hw: u32,
        /// Channels of the views.
        pub c: u32,
        /// Hidden units of the excitation (0 for the pool).
        pub hidden: u32,
        /// Channel stride of the input view.
        pub in_cs: u32,
        /// First channel of the input view.
        pub in_co: u32,
        /// Channel stride of the output view.
        pub out_cs: u32,
        /// First channel of the output view.
        pub out_co: u32,
    }
}

/// Most channels of an SE block (the squeeze kernel holds the channel means in workgroup
/// memory; the pool has no limit).
pub const MAX_CHANNELS: usize = 2048;
/// Most hidden units of an SE block.
pub const MAX_HIDDEN: usize = 512;

/// Weights of one SE block (PyTorch layouts, flattened).
pub struct SeWeights<'a> {
    /// `fc1.weight` `[hidden, c, 1, 1]` (squeeze: mean -> hidden).
    pub w1: &'a [f32],
    /// `fc1.bias` `[hidden]`.
    pub b1: &'a [f32],
    /// `fc2.weight` `[c, hidden, 1, 1]` (excite: hidden -> channel scales).
    pub w2: &'a [f32],
    /// `fc2.bias` `[c]`.
    pub b2: &'a [f32],
}

/// Adds squeeze + scale nodes. `s` scratch `[n, c]` is a transient named `{name}.s`.
pub fn add(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    hidden: usize,
    w: &SeWeights,
    y: View,
) -> Result<TensorId> {
    if (y.n, y.h, y.w, y.c) != (x.n, x.h, x.w, x.c) {
        return Err(Error::node(name, "SE output view must match its input"));
    }
    let s = g.transient(&format!("{name}.s"), &[x.n, x.c])?;
    let p = add_squeeze(g, name, x, hidden, w, s)?;
    let p = SeParams {
        out_cs: y.c_total as u32,
        out_co: y.c_off as u32,
        ..p
    };
    g.node(NodeDesc::new(
        format!("{name}.scale"),
        Kernel::SeScale,
        &p,
        vec![x.t, s, y.t],
        Kernel::SeScale.dispatch([x.h * x.w, x.n, 1])?,
    ))?;
    Ok(s)
}

/// Adds the squeeze node alone: the gate `s = sigmoid(W2 silu(W1 mean(x) + b1) + b2)` into
/// `s` (`[n, c]` elements, e.g. a fused consumer's slice: `gemm::add_gated`). Returns the
/// node's params.
pub fn add_squeeze(
    g: &mut GraphBuilder,
    name: &str,
    x: View,
    hidden: usize,
    w: &SeWeights,
    s: TensorId,
) -> Result<SeParams> {
    let c = x.c;
    if c > MAX_CHANNELS || hidden > MAX_HIDDEN || hidden == 0 {
        return Err(Error::node(
            name,
            format!("SE with {c} channels / {hidden} hidden exceeds {MAX_CHANNELS} / {MAX_HIDDEN}"),
        ));
    }
    for (t, len, shape) in [
        ("fc1.weight", w.w1.len(), vec![hidden, c, 1, 1]),
        ("fc1.bias", w.b1.len(), vec![hidden]),
        ("fc2.weight", w.w2.len(), vec![c, hidden, 1, 1]),
        ("fc2.bias", w.b2.len(), vec![c]),
    ] {
        if len != shape.iter().product::<usize>() {
            return Err(Error::Shape {
                tensor: format!("{name}.{t}"),
                expected: shape,
                found: vec![len],
            });
        }
    }
    if crate::gpu::groups(x.h * x.w, 64) > 65535 || x.n > 65535 {
        return Err(Error::node(
            name,
            format!(
                "{} images of {}x{} pixels exceed one dispatch dimension",
                x.n, x.h, x.w
            ),
        ));
    }
    let w1 = g.persistent(&format!("{name}.fc1.weight"), &[hidden * c], Some(w.w1))?;
    let b1 = g.persistent(&format!("{name}.fc1.bias"), &[hidden], Some(w.b1))?;
    let w2 = g.persistent(&format!("{name}.fc2.weight"), &[c * hidden], Some(w.w2))?;
    let b2 = g.persistent(&format!("{name}.fc2.bias"), &[c], Some(w.b2))?;
    let p = SeParams {
        n: x.n as u32,
        hw: (x.h * x.w) as u32,
        c: c as u32,
        hidden: hidden as u32,
        in_cs: x.c_total as u32,
        in_co: x.c_off as u32,
        out_cs: 0,
        out_co: 0,
    };
    g.node(NodeDesc::new(
        format!("{name}.squeeze"),
        Kernel::SeSqueeze,
        &p,
        vec![x.t, w1, b1, w2, b2, s],
        [x.n as u32, 1, 1],
    ))?;
    Ok(p)
}

/// Adds a global mean pool: x `[n, h, w, c]` (view) -> y `[n, 1, 1, c]` (view).
pub fn add_pool(g: &mut GraphBuilder, name: &str, x: View, y: View) -> Result<()> {
    if (y.n, y.h, y.w, y.c) != (x.n, 1, 1, x.c) {
        return Err(Error::node(
            name,
            format!("pool output must be [{}, 1, 1, {}]", x.n, x.c),
        ));
    }
    let p = SeParams {
        n: x.n as u32,
        hw: (x.h * x.w) as u32,
        c: x.c as u32,
        hidden: 0,
        in_cs: x.c_total as u32,
        in_co: x.c_off as u32,
        out_cs: y.c_total as u32,
        out_co: y.c_off as u32,
    };
    g.node(NodeDesc::new(
        name,
        Kernel::SePool,
        &p,
        vec![x.t, y.t],
        Kernel::SePool.dispatch([x.n * x.c, 1, 1])?,
    ))?;
    Ok(())
}

/// CPU reference of the pool: `[n, 1, 1, c]`.
pub fn cpu_pool(x: &HostTensor) -> HostTensor {
    let hw = x.h * x.w;
    let mut y = HostTensor::zeros(x.n, 1, 1, x.c);
    for n in 0..x.n {
        for c in 0..x.c {
            let s: f32 = (0..hw).map(|i| x.data[(n * hw + i) * x.c + c]).sum();
            y.data[n * x.c + c] = s / hw as f32;
        }
    }
    y
}

/// CPU reference: returns (scaled x, s).
pub fn cpu(x: &HostTensor, hidden: usize, w: &SeWeights) -> (HostTensor, Vec<f32>) {
    let c = x.c;
    let hw = x.h * x.w;
    let mut s = vec![0f32; x.n * c];
    for n in 0..x.n {
        let mean: Vec<f64> = (0..c)
            .map(|ci| {
                (0..hw)
                    .map(|i| x.data[(n * hw + i) * c + ci] as f64)
                    .sum::<f64>()
                    / hw as f64
            })
            .collect();
        let h: Vec<f32> = (0..hidden)
            .map(|r| {
                let v = w.b1[r] as f64
                    + (0..c)
                        .map(|ci| w.w1[r * c + ci] as f64 * mean[ci])
                        .sum::<f64>();
                crate::ops::Act::Silu.apply(v as f32)
            })
            .collect();
        for ci in 0..c {
            let v = w.b2[ci] as f64
                + (0..hidden)
                    .map(|r| w.w2[ci * hidden + r] as f64 * h[r] as f64)
                    .sum::<f64>();
            s[n * c + ci] = crate::ops::Act::Sigmoid.apply(v as f32);
        }
    }
    let mut y = x.clone();
    for (i, v) in y.data.iter_mut().enumerate() {
        let ci = i % c;
        let n = i / (hw * c);
        *v *= s[n * c + ci];
    }
    (y, s)
}
