//! The `--trace` picture: the view grid (rows = elevations, highest on top; columns = azimuths),
//! each view seen drawn in its cell with its glimpse number, unseen cells dark.

use std::path::Path;

use image::{GrayImage, Luma};

use crate::atomic::write_atomically;
use crate::geometry::GridSpec;
use crate::recognizer::Observation;

/// 3 x 5 bitmaps of the digits 0-9, one row per 3 bits.
const DIGITS: [[u8; 5]; 10] = [
    [7, 5, 5, 5, 7],
    [2, 6, 2, 2, 7],
    [7, 1, 7, 4, 7],
    [7, 1, 7, 1, 7],
    [5, 5, 7, 1, 1],
    [7, 4, 7, 1, 7],
    [7, 4, 7, 5, 7],
    [7, 1, 1, 1, 1],
    [7, 5, 7, 5, 7],
    [7, 5, 7, 1, 7],
];

fn draw_number(canvas: &mut GrayImage, x0: u32, y0: u32, number: usize, scale: u32) {
    let text = number.to_string();
    for (i, ch) in text.bytes().enumerate() {
        let glyph = DIGITS[(ch - b'0') as usize];
        let gx = x0 + i as u32 * 4 * scale;
        for y in 0..(7 * scale) {
            for x in 0..(5 * scale) {
                canvas.put_pixel(gx + x, y0 + y, Luma([0]));
            }
        }
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            canvas.put_pixel(
                                gx + (col + 1) * scale + dx,
                                y0 + (row as u32 + 1) * scale + dy,
                                Luma([255]),
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Draws `seen` on `grid` and writes the PNG to `path` atomically.
pub fn draw_trace(grid: &GridSpec, seen: &Observation, path: &Path) -> std::io::Result<()> {
    let size = seen.views.first().map_or(32, |v| (v.len() as f64).sqrt() as u32);
    let zoom = (96 / size).max(1);
    let cell = size * zoom + 4;
    let (rows, cols) = (grid.elevation_count() as u32, grid.azimuth_count() as u32);
    let mut canvas = GrayImage::from_pixel(cols * cell + 4, rows * cell + 4, Luma([25]));
    for r in 0..rows {
        for c in 0..cols {
            for y in 0..size * zoom {
                for x in 0..size * zoom {
                    canvas.put_pixel(4 + c * cell + x, 4 + r * cell + y, Luma([55]));
                }
            }
        }
    }
    for (step, (g, view)) in seen.glimpses.iter().zip(&seen.views).enumerate() {
        let (e, a) = (g.pose.0 as u32, g.pose.1 as u32);
        let (x0, y0) = (4 + a * cell, 4 + (rows - 1 - e) * cell);
        for y in 0..size * zoom {
            for x in 0..size * zoom {
                let v = view[((y / zoom) * size + x / zoom) as usize];
                canvas.put_pixel(x0 + x, y0 + y, Luma([v]));
            }
        }
        draw_number(&mut canvas, x0 + 2, y0 + 2, step + 1, 2);
    }
    let mut bytes = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma8(canvas)
        .write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(std::io::Error::other)?;
    write_atomically(path, bytes.get_ref())
}
