//! 2x resampling for training out of slices, concatenations and element-wise ops, with
//! gradients through burn's autodiff: bilinear 2x up (align_corners = false, edges clamped)
//! x `[N, C, H, W]` -> `[N, C, 2H, 2W]`, and the 2x2 mean x `[N, C, H, W]` -> `[N, C, H/2, W/2]`.
//!
//! Why: burn 0.22 Flex's `interpolate` backward walks the output one element at a time (with a
//! `floor` per tap) and was ~7 % of a training step's samples in `perf`; the same maps as
//! slices, concatenations and scaled sums backpropagate through copies. Same arithmetic as
//! `burn::tensor::module::{interpolate, avg_pool2d}` up to summation order (tested).

use burn::tensor::Tensor;

/// Bilinear 2x along `dim` (2 or 3): output 2i = 3/4 x_i + 1/4 x_{i-1}, 2i + 1 = 3/4 x_i + 1/4
/// x_{i+1}, the neighbour clamped at both ends (align_corners = false).
fn up2x_dim(x: Tensor<4>, dim: usize) -> Tensor<4> {
    let mut dims = x.dims();
    let n = dims[dim];
    let (prev, next) = if n == 1 {
        (x.clone(), x.clone())
    } else {
        (
            Tensor::cat(
                vec![x.clone().narrow(dim, 0, 1), x.clone().narrow(dim, 0, n - 1)],
                dim,
            ),
            Tensor::cat(
                vec![
                    x.clone().narrow(dim, 1, n - 1),
                    x.clone().narrow(dim, n - 1, 1),
                ],
                dim,
            ),
        )
    };
    let centre = x * 0.75;
    let even = centre.clone() + prev * 0.25;
    let odd = centre + next * 0.25;
    dims[dim] = 2 * n;
    Tensor::stack::<5>(vec![even, odd], dim + 1).reshape(dims)
}

/// Bilinear 2x up, align_corners = false: `[N, C, H, W]` -> `[N, C, 2H, 2W]`.
pub fn up2x(x: Tensor<4>) -> Tensor<4> {
    up2x_dim(up2x_dim(x, 2), 3)
}

/// 2x2 mean, stride 2: `[N, C, H, W]` (H, W even) -> `[N, C, H/2, W/2]`.
pub fn down2x(x: Tensor<4>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    assert!(h % 2 == 0 && w % 2 == 0, "down2x of an odd extent {h}x{w}");
    x.reshape([n, c, h / 2, 2, w / 2, 2])
        .sum_dim(5)
        .sum_dim(3)
        .mul_scalar(0.25)
        .reshape([n, c, h / 2, w / 2])
}
