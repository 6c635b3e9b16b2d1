//! 2-D convolution for training as matrix products, with gradients through burn's autodiff:
//! x `[N, C, H, W]`, weight OIHW `[O, C / groups, k, k]`, "same"-style symmetric padding
//! `dil * (k - 1) / 2` -> `[N, O, Ho, Wo]`. Dense convs are im2col (k*k strided slices of the
//! padded input, stacked) times the weight matrix `[O, C*k*k]`; 1x1 convs are one matmul;
//! depthwise convs (groups = C = O) are a sum of k*k shifted slices times per-channel taps.
//!
//! Why: burn 0.22's default conv backward computes the weight gradient as a convolution whose
//! kernel is the whole output-gradient image, once per group for grouped convs; on the CPU
//! that dominates a training step at this network's small channel counts. Matrix products
//! and slices backpropagate through fast GEMMs and copies instead. Same arithmetic as
//! `burn::nn::conv::Conv2d` up to summation order (tested).

use burn::tensor::{Slice, Tensor};

/// Geometry of one conv.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    pub k: usize,
    pub stride: usize,
    pub dil: usize,
    pub groups: usize,
}

impl ConvGeom {
    pub fn pad(&self) -> usize {
        self.dil * (self.k - 1) / 2
    }
    /// Output size of an input extent `n`.
    pub fn out(&self, n: usize) -> usize {
        (n + 2 * self.pad() - self.dil * (self.k - 1) - 1) / self.stride + 1
    }
}

/// `IVMP_TRAIN_CONV_SHIFT=0` turns the output-shift form off (im2col everywhere).
fn shift_outputs() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("IVMP_TRAIN_CONV_SHIFT").map_or(true, |v| v != "0"))
}

/// The k*k taps of the padded input: tap (ky, kx) is `[N, C, Ho, Wo]`.
fn taps(x: Tensor<4>, g: ConvGeom) -> Vec<Tensor<4>> {
    let [n, c, h, w] = x.dims();
    let p = g.pad();
    let (ho, wo) = (g.out(h), g.out(w));
    let xp = if p > 0 {
        x.pad([(p, p), (p, p)], burn::tensor::ops::PadMode::Constant(0.0))
    } else {
        x
    };
    let mut out = Vec::with_capacity(g.k * g.k);
    for ky in 0..g.k {
        for kx in 0..g.k {
            let (y0, x0) = (ky * g.dil, kx * g.dil);
            let sl = |a: usize, len: usize| {
                Slice::new(
                    a as isize,
                    Some((a + (len - 1) * g.stride + 1) as isize),
                    g.stride as isize,
                )
            };
            out.push(xp.clone().slice([
                Slice::from(0..n),
                Slice::from(0..c),
                sl(y0, ho),
                sl(x0, wo),
            ]));
        }
    }
    out
}

/// The convolution; `bias` `[O]`.
pub fn conv2d(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, g: ConvGeom) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let [o, ci, k, _] = weight.dims();
    debug_assert_eq!(k, g.k);
    let (ho, wo) = (g.out(h), g.out(w));
    let y = if g.groups == 1 && k > 1 && g.stride == 1 && o < c && shift_outputs() {
        // Fewer outputs than inputs: multiply first, shift after. Per tap, z_t = W_t x holds
        // the product at every input pixel `[N, O, H, W]`, and the output sums the taps'
        // shifted copies. That moves k*k*O values per pixel where im2col moves k*k*C. One
        // matmul per tap (not one over all taps, split by channel afterwards) because a
        // slice's backward is a zero tensor of its source's whole shape: slicing each tap out
        // of one `[N, k*k*O, ..]` product made k*k zero tensors k*k times larger than the
        // gradient they carry. The shift is a slice of the part that lands inside the output,
        // padded back to the output's size (a pad's backward is a slice: no zeros).
        let wt = weight.permute([2, 3, 0, 1]); // [k, k, O, C]
        let xf = x.reshape([n, c, h * w]);
        // Without a graph (inference: a frozen teacher, validation) no backward follows, and
        // one matmul over all taps beats nine.
        let grad = xf.is_tracked() || wt.is_tracked();
        let whole = (!grad).then(|| {
            wt.clone()
                .reshape([1, k * k * o, c])
                .matmul(xf.clone())
                .reshape([n, k * k * o, h, w])
        });
        let mut acc: Option<Tensor<4>> = None;
        for ky in 0..k {
            for kx in 0..k {
                // Output (yo, xo) reads the product at (yo + dy, xo + dx).
                let dy = (ky * g.dil) as isize - g.pad() as isize;
                let dx = (kx * g.dil) as isize - g.pad() as isize;
                let (sy0, sy1) = (dy.max(0), (ho as isize + dy).min(h as isize));
                let (sx0, sx1) = (dx.max(0), (wo as isize + dx).min(w as isize));
                if sy1 <= sy0 || sx1 <= sx0 {
                    continue; // the whole tap falls in the zero padding
                }
                let z = match &whole {
                    Some(all) => all.clone().narrow(1, (ky * k + kx) * o, o),
                    None => wt
                        .clone()
                        .slice([
                            Slice::from(ky..ky + 1),
                            Slice::from(kx..kx + 1),
                            Slice::from(0..o),
                            Slice::from(0..c),
                        ])
                        .reshape([1, o, c])
                        .matmul(xf.clone())
                        .reshape([n, o, h, w]),
                };
                let (hs, ws) = ((sy1 - sy0) as usize, (sx1 - sx0) as usize);
                let term = if (hs, ws) == (h, w) && (ho, wo) == (h, w) {
                    z
                } else {
                    let (top, left) = ((-dy).max(0) as usize, (-dx).max(0) as usize);
                    z.slice([
                        Slice::from(0..n),
                        Slice::from(0..o),
                        Slice::from(sy0 as usize..sy1 as usize),
                        Slice::from(sx0 as usize..sx1 as usize),
                    ])
                    .pad(
                        [(top, ho - top - hs), (left, wo - left - ws)],
                        burn::tensor::ops::PadMode::Constant(0.0),
                    )
                };
                acc = Some(match acc {
                    Some(a) => a + term,
                    None => term,
                });
            }
        }
        acc.expect("at least one tap")
    } else if g.groups == 1 {
        debug_assert_eq!(ci, c);
        let cols = if k == 1 && g.stride == 1 {
            x.reshape([n, c, h * w])
        } else {
            // [N, C, k*k, Ho, Wo] -> [N, C*k*k, Ho*Wo]: row index c*k*k + ky*k + kx = OIHW.
            Tensor::stack::<5>(taps(x, g), 2).reshape([n, c * k * k, ho * wo])
        };
        let wm = weight.reshape([1, o, c * k * k]);
        wm.matmul(cols).reshape([n, o, ho, wo])
    } else {
        assert!(
            g.groups == c && o == c && ci == 1,
            "only dense and depthwise convolutions (groups {} with {c} -> {o} channels)",
            g.groups
        );
        let wt = weight.reshape([c, k * k]);
        let mut acc: Option<Tensor<4>> = None;
        for (t, tap) in taps(x, g).into_iter().enumerate() {
            let wk = wt.clone().narrow(1, t, 1).reshape([1, c, 1, 1]);
            let term = tap * wk;
            acc = Some(match acc {
                Some(a) => a + term,
                None => term,
            });
        }
        acc.expect("at least one tap")
    };
    match bias {
        Some(b) => y + b.reshape([1, o, 1, 1]),
        None => y,
    }
}
