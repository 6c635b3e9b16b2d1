//! Pictures of BEV maps: predicted probabilities `[11, X, Y, 8]` or label bits, one RGB image
//! per step (forward is up), classes blended by probability, trajectories drawn on top.

use image::{Rgb, RgbImage};

use crate::geometry::BevGrid;
use crate::model::config::CLASSES;

/// Class colours: drivable, lane divider, vehicle, pedestrian.
pub const COLORS: [[f32; 3]; CLASSES] = [
    [150.0, 150.0, 160.0],
    [255.0, 230.0, 90.0],
    [40.0, 110.0, 255.0],
    [240.0, 50.0, 50.0],
];
const BACKGROUND: [f32; 3] = [20.0, 60.0, 25.0];

/// Step `t` of predicted maps as an image (`rows x cols` pixels).
pub fn maps_image(maps: &[f32], grid: &BevGrid, t: usize) -> RgbImage {
    let (rows, cols) = (grid.rows, grid.cols);
    let mut img = RgbImage::new(cols as u32, rows as u32);
    for r in 0..rows {
        for q in 0..cols {
            let base = ((t * rows + r) * cols + q) * 2 * CLASSES;
            let mut c = BACKGROUND;
            for (k, col) in COLORS.iter().enumerate() {
                let p = maps[base + 2 * k].clamp(0.0, 1.0);
                for i in 0..3 {
                    c[i] = c[i] * (1.0 - p) + col[i] * p;
                }
            }
            img.put_pixel(
                q as u32,
                r as u32,
                Rgb([c[0] as u8, c[1] as u8, c[2] as u8]),
            );
        }
    }
    img
}

/// Step `t` of label bits `[steps][rows][cols]` (bit c = class c).
pub fn labels_image(bits: &[u8], grid: &BevGrid, t: usize) -> RgbImage {
    let (rows, cols) = (grid.rows, grid.cols);
    let mut img = RgbImage::new(cols as u32, rows as u32);
    for r in 0..rows {
        for q in 0..cols {
            let b = bits[(t * rows + r) * cols + q];
            let mut c = BACKGROUND;
            for (k, col) in COLORS.iter().enumerate() {
                if b & (1 << k) != 0 {
                    c = *col;
                }
            }
            img.put_pixel(
                q as u32,
                r as u32,
                Rgb([c[0] as u8, c[1] as u8, c[2] as u8]),
            );
        }
    }
    img
}

/// Draws a polyline of ego-frame points.
pub fn draw_path(img: &mut RgbImage, grid: &BevGrid, pts: &[[f32; 2]], color: [u8; 3]) {
    let mut prev: Option<[f32; 2]> = None;
    for p in pts {
        let c = grid.to_cell(*p);
        if let Some(a) = prev {
            let steps = ((c[0] - a[0]).abs().max((c[1] - a[1]).abs()) * 2.0)
                .ceil()
                .max(1.0) as usize;
            for s in 0..=steps {
                let f = s as f32 / steps as f32;
                let (x, y) = (a[0] + (c[0] - a[0]) * f, a[1] + (c[1] - a[1]) * f);
                if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
                    img.put_pixel(x as u32, y as u32, Rgb(color));
                }
            }
        }
        prev = Some(c);
    }
}

/// Side-by-side strip of images of equal height.
pub fn hstack(imgs: &[RgbImage]) -> RgbImage {
    let h = imgs.iter().map(|i| i.height()).max().unwrap_or(0);
    let w: u32 = imgs.iter().map(|i| i.width() + 2).sum();
    let mut out = RgbImage::from_pixel(w.max(1), h.max(1), Rgb([0, 0, 0]));
    let mut x0 = 0;
    for i in imgs {
        image::imageops::overlay(&mut out, i, x0 as i64, 0);
        x0 += i.width() + 2;
    }
    out
}
