//! A picture of one frame for people: the six cameras (front row FL/F/FR, back row BL/B/BR),
//! the front cameras' depth (near = bright) and flow (colour wheel), and the BEV labels at t0
//! with the future agents and the expert trajectory. Gives an RGB8 image.

use image::{Rgb, RgbImage};

use super::labels::LabelMaps;
use super::render::CameraFrame;
use crate::geometry::BevGrid;

const FRONT: [usize; 3] = [1, 0, 2];
const BACK: [usize; 3] = [4, 3, 5];

fn hsv(h: f32, s: f32, v: f32) -> [u8; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let c = v * s;
    let x = c * (1.0 - (h6 % 2.0 - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [
        ((r + m) * 255.0) as u8,
        ((g + m) * 255.0) as u8,
        ((b + m) * 255.0) as u8,
    ]
}

/// `frames`: the six cameras; `labels`: the sample's maps (step 0 drawn solid, the last step as
/// outlines of where agents will be); `traj`: expert future (x, y) in the ego frame.
pub fn mosaic(
    frames: &[CameraFrame],
    labels: &LabelMaps,
    grid: &BevGrid,
    traj: &[[f32; 2]],
) -> RgbImage {
    let (w, h) = (frames[0].width as u32, frames[0].height as u32);
    let side = 4 * h;
    let mut img = RgbImage::new(3 * w + side, 4 * h);
    // Scale the colour wheel by the 70th percentile so a few near-field pixels do not wash it out.
    let mut mags: Vec<f32> = frames
        .iter()
        .flat_map(|f| {
            f.flow
                .iter()
                .zip(&f.flow_valid)
                .filter(|(_, v)| **v)
                .map(|(f, _)| (f[0] * f[0] + f[1] * f[1]).sqrt())
        })
        .collect();
    mags.sort_by(|a, b| a.total_cmp(b));
    let flow_max = mags
        .get(mags.len() * 95 / 100)
        .copied()
        .unwrap_or(1.0)
        .max(0.5);
    for (row, cams) in [FRONT, BACK].iter().enumerate() {
        for (col, &c) in cams.iter().enumerate() {
            let f = &frames[c];
            for y in 0..h {
                for x in 0..w {
                    let i = (y * w + x) as usize;
                    img.put_pixel(
                        col as u32 * w + x,
                        row as u32 * h + y,
                        Rgb([f.rgb[3 * i], f.rgb[3 * i + 1], f.rgb[3 * i + 2]]),
                    );
                    if row == 0 {
                        let d = f.depth[i];
                        let g = if d <= 0.0 {
                            0.0
                        } else {
                            (1.0 - (d / 60.0).min(1.0)).powf(1.5)
                        };
                        img.put_pixel(
                            col as u32 * w + x,
                            2 * h + y,
                            Rgb(hsv(0.66 - 0.66 * g, 0.9, 0.2 + 0.8 * g)),
                        );
                        let fl = f.flow[i];
                        let px = if f.flow_valid[i] {
                            let mag = (fl[0] * fl[0] + fl[1] * fl[1]).sqrt() / flow_max;
                            hsv(
                                fl[1].atan2(fl[0]) / std::f32::consts::TAU,
                                mag.min(1.0),
                                1.0,
                            )
                        } else {
                            [0, 0, 0]
                        };
                        img.put_pixel(col as u32 * w + x, 3 * h + y, Rgb(px));
                    }
                }
            }
        }
    }
    let x0 = 3 * w;
    let last = labels.steps - 1;
    for py in 0..side {
        for px in 0..side {
            let r = (py as usize * labels.rows) / side as usize;
            let q = (px as usize * labels.cols) / side as usize;
            let mut c = [40u8, 44, 40];
            if labels.get(0, 0, r, q) {
                c = [95, 95, 100];
            }
            if labels.get(last, 2, r, q) {
                c = [70, 90, 150];
            }
            if labels.get(last, 3, r, q) {
                c = [170, 90, 90];
            }
            if labels.get(0, 1, r, q) {
                c = [235, 235, 235];
            }
            if labels.get(0, 2, r, q) {
                c = [40, 110, 255];
            }
            if labels.get(0, 3, r, q) {
                c = [255, 40, 40];
            }
            img.put_pixel(x0 + px, py, Rgb(c));
        }
    }
    let scale = side as f32 / labels.cols as f32;
    let mut dot = |p: [f32; 2], rad: i32, c: [u8; 3]| {
        let [cc, rr] = grid.to_cell(p);
        let (cx, cy) = ((cc * scale) as i32, (rr * scale) as i32);
        for dy in -rad..=rad {
            for dx in -rad..=rad {
                let (x, y) = (cx + dx, cy + dy);
                if x >= 0 && y >= 0 && (x as u32) < side && (y as u32) < side {
                    img.put_pixel(x0 + x as u32, y as u32, Rgb(c));
                }
            }
        }
    };
    // The ego box.
    let mut x = -2.3;
    while x <= 2.3 {
        let mut y = -0.95;
        while y <= 0.95 {
            dot([x, y], 0, [60, 220, 80]);
            y += 0.2;
        }
        x += 0.2;
    }
    for p in traj {
        dot(*p, 2, [255, 160, 0]);
    }
    img
}
