//! Forward + backward time of every convolution shape of the small network: burn's `Conv2d`
//! against `ivmp_train::conv::conv2d` (im2col / matmul / depthwise taps), with the largest
//! difference of outputs and gradients. Medians of `reps` runs.
//! `cargo run --release -p ivmp-train --example convbench [reps]`

use std::time::Instant;

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::tensor::{Device, Distribution, Tensor};
use ivmp_train::conv::{ConvGeom, conv2d};

fn vals<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .unwrap()
        .to_vec()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// (name, n, cin, cout, h, w, k, stride, dil, groups, times per step)
type Shape = (
    &'static str,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
);

fn main() {
    let reps: usize = std::env::args().nth(1).map_or(5, |s| s.parse().unwrap());
    let dev = Device::flex().autodiff();
    // (name, n, cin, cout, h, w, k, stride, dil, groups, times per step)
    let shapes: &[Shape] = &[
        ("stem 3->16 s2", 30, 3, 16, 64, 176, 3, 2, 1, 1, 1),
        ("b0 dw16", 30, 16, 16, 32, 88, 3, 1, 1, 16, 1),
        ("b1 expand 16->64", 30, 16, 64, 32, 88, 1, 1, 1, 1, 1),
        ("b1 dw64 s2", 30, 64, 64, 32, 88, 3, 2, 1, 64, 1),
        ("b1 project 64->24", 30, 64, 24, 16, 44, 1, 1, 1, 1, 1),
        ("b2 dw96 s2", 30, 96, 96, 16, 44, 3, 2, 1, 96, 1),
        ("b3 dw160", 30, 160, 160, 8, 22, 3, 1, 1, 160, 1),
        ("b3 expand 40->160", 30, 40, 160, 8, 22, 1, 1, 1, 1, 1),
        ("fusion 160->16", 1, 160, 16, 64, 64, 3, 1, 1, 1, 1),
        ("fusion 160->16 d2", 1, 160, 16, 64, 64, 3, 1, 2, 1, 1),
        ("init 32->16", 1, 32, 16, 64, 64, 3, 1, 1, 1, 1),
        ("u_reduce 40->16", 1, 40, 16, 64, 64, 1, 1, 1, 1, 10),
        ("u_conv1 16->8", 1, 16, 8, 128, 128, 3, 1, 1, 1, 11),
        ("u_conv2 8->8", 1, 8, 8, 128, 128, 1, 1, 1, 1, 11),
    ];
    let (mut tb, mut tm) = (0.0, 0.0);
    println!("shape | burn fwd+bwd ms | matmul fwd+bwd ms | speed-up | max diff y / dx / dw");
    for &(name, n, ci, co, h, w, k, s, d, g, times) in shapes {
        let x = Tensor::<4>::random([n, ci, h, w], Distribution::Normal(0.0, 1.0), &dev);
        let p = d * (k - 1) / 2;
        let conv = Conv2dConfig::new([ci, co], [k, k])
            .with_stride([s, s])
            .with_dilation([d, d])
            .with_groups(g)
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .init(&dev);
        let geom = ConvGeom {
            k,
            stride: s,
            dil: d,
            groups: g,
        };
        let run_burn = || {
            let xr = x.clone().detach().require_grad();
            let y = conv.forward(xr.clone());
            let grads = (y.clone() * y.clone()).sum().backward();
            (
                vals(&y),
                vals(&xr.grad(&grads).unwrap()),
                vals(&conv.weight.val().grad(&grads).unwrap()),
            )
        };
        let wv = conv.weight.val().detach().require_grad();
        let bv = conv.bias.as_ref().unwrap().val().detach().require_grad();
        let run_mm = || {
            let xr = x.clone().detach().require_grad();
            let y = conv2d(xr.clone(), wv.clone(), Some(bv.clone()), geom);
            let grads = (y.clone() * y.clone()).sum().backward();
            (
                vals(&y),
                vals(&xr.grad(&grads).unwrap()),
                vals(&wv.grad(&grads).unwrap()),
            )
        };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let (mut ra, mut rb) = (None, None);
        for _ in 0..reps {
            let t = Instant::now();
            ra = Some(run_burn());
            a.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            rb = Some(run_mm());
            b.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let (ra, rb) = (ra.unwrap(), rb.unwrap());
        let (ma, mb) = (median(a), median(b));
        tb += ma * times as f64;
        tm += mb * times as f64;
        println!(
            "{name} x{times} | {ma:.1} | {mb:.1} | {:.2}x | {:.1e} / {:.1e} / {:.1e}",
            ma / mb,
            max_diff(&ra.0, &rb.0),
            max_diff(&ra.1, &rb.1),
            max_diff(&ra.2, &rb.2) / ra.2.iter().fold(1e-9f32, |m, v| m.max(v.abs())),
        );
    }
    println!("per step (weighted by use): burn {tb:.0} ms, matmul {tm:.0} ms");
}
