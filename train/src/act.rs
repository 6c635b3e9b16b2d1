//! SiLU for training with a hand-written gradient: x `[..]` -> x * sigmoid(x), any shape.
//!
//! Why: burn 0.22's sigmoid calls the scalar `expf` per element in the forward and again in
//! its backward (it recomputes the sigmoid), about 8 % of a training step's samples in
//! `perf`. Here one loop over the values computes y = x s and dy/dx = s (1 + x (1 - s)) with a
//! vectorisable exp, and the autodiff graph only sees y = y0 + (x - stop(x)) * dy/dx: the
//! value is y0 exactly (the bracket is 0) and the gradient is dy/dx, through one multiply.
//! Tensors outside a graph (inference) get y alone, computed in place. (`is_tracked`, not
//! `is_require_grad`: the latter is true for leaves only, and a version that tested it
//! handed every intermediate activation on as a constant, cutting the backbone's gradients.)

use burn::tensor::{Tensor, TensorData};

/// e^x for finite x (clamped to the f32 range of the result): Cephes' expf polynomial after
/// reduction by ln 2, relative error ~2 ulp, written without branches or float->int casts so
/// that the loops calling it vectorise.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // n sits in t's low mantissa bits; 2^n as bits is (n + 127) << 23.
    let k = t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127);
    y * f32::from_bits(k << 23)
}

/// (x * sigmoid(x), its derivative) per element.
fn silu_and_grad(x: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let mut y = vec![0f32; x.len()];
    let mut d = vec![0f32; x.len()];
    for ((v, y), d) in x.iter().zip(y.iter_mut()).zip(d.iter_mut()) {
        let s = 1.0 / (1.0 + exp(-v));
        *y = v * s;
        *d = s * (1.0 + v * (1.0 - s));
    }
    (y, d)
}

/// x * sigmoid(x), any shape; the value and gradient are exact up to the exp's rounding.
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !x.is_tracked() {
        // No graph (inference: the frozen teacher, validation, precise BN): y alone, in place
        // in the buffer the backend handed out.
        let dev = x.device();
        let mut data = x.into_data().convert::<f32>();
        for v in data.as_mut_slice::<f32>().expect("f32 values") {
            *v *= 1.0 / (1.0 + exp(-*v));
        }
        return Tensor::from_data(data, &dev);
    }
    let dev = x.device();
    let shape = x.dims();
    let v = x.clone().detach().into_data().convert::<f32>();
    let v = v.as_slice::<f32>().expect("f32 values");
    let (y, d) = silu_and_grad(v);
    let y0 = Tensor::<D>::from_data(TensorData::new(y, shape), &dev);
    let d = Tensor::<D>::from_data(TensorData::new(d, shape), &dev);
    // burn's `detach` keeps `require_grad`: the copy would be a second leaf of the graph with
    // a gradient of its own. A constant it must be.
    let stop = x.clone().detach().set_require_grad(false);
    y0 + (x - stop) * d
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The polynomial against std's exp over the range the sigmoid uses, and at the clamps.
    #[test]
    fn exp_is_within_a_few_ulp_of_std() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let (a, b) = (exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert!(exp(-200.0) > 0.0 && exp(-200.0) < 1e-37);
        assert!(exp(200.0).is_finite());
    }
}
