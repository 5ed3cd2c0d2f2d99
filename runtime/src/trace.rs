//! Pictures of walks over the view grid: a panel per object (rows = elevations, highest on top;
//! columns = azimuths), the views on the walk bright and numbered in order, other known views
//! dimmed, unknown cells dark. The runtime's `--trace` draws one panel of the views it saw; the
//! trainer's `trajectories` figure puts many side by side.

use std::path::Path;

use image::{GrayImage, Luma};

use crate::atomic::write_atomically;
use crate::recognizer::Observation;
use metaview_core::geometry::{GridSpec, Pose};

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

fn fill(canvas: &mut GrayImage, x0: u32, y0: u32, w: u32, h: u32, value: u8) {
    for y in y0..(y0 + h).min(canvas.height()) {
        for x in x0..(x0 + w).min(canvas.width()) {
            canvas.put_pixel(x, y, Luma([value]));
        }
    }
}

/// Draws `number` in white on black at `(x0, y0)`, each font pixel `scale` pixels.
pub fn draw_number(canvas: &mut GrayImage, x0: u32, y0: u32, number: usize, scale: u32) {
    for (i, ch) in number.to_string().bytes().enumerate() {
        let glyph = DIGITS[(ch - b'0') as usize];
        let gx = x0 + i as u32 * 4 * scale;
        fill(canvas, gx, y0, 5 * scale, 7 * scale, 0);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (4 >> col) != 0 {
                    fill(canvas, gx + (col + 1) * scale, y0 + (row as u32 + 1) * scale, scale, scale, 255);
                }
            }
        }
    }
}

/// One object's walk: `view_of(pose)` gives the `size x size` view at a pose when known; `path`
/// the poses visited, in order.
pub fn walk_panel<'a>(
    grid: &GridSpec,
    size: u32,
    view_of: impl Fn(Pose) -> Option<&'a [u8]>,
    path: &[Pose],
) -> GrayImage {
    let zoom = (96 / size).max(1);
    let cell = size * zoom + 4;
    let (rows, cols) = (grid.elevation_count() as u32, grid.azimuth_count() as u32);
    let mut canvas = GrayImage::from_pixel(cols * cell + 4, rows * cell + 4, Luma([25]));
    for pose in grid.poses() {
        let (x0, y0) = (4 + pose.azimuth as u32 * cell, 4 + (rows - 1 - pose.elevation as u32) * cell);
        let on_path = path.contains(&pose);
        match view_of(pose) {
            Some(view) => {
                for y in 0..size * zoom {
                    for x in 0..size * zoom {
                        let v = view[((y / zoom) * size + x / zoom) as usize];
                        let v = if on_path { v } else { (v as u32 * 35 / 100 + 30) as u8 };
                        canvas.put_pixel(x0 + x, y0 + y, Luma([v]));
                    }
                }
            }
            None => fill(&mut canvas, x0, y0, size * zoom, size * zoom, 55),
        }
    }
    for (step, pose) in path.iter().enumerate() {
        let (x0, y0) =
            (4 + pose.azimuth as u32 * cell, 4 + (grid.elevation_count() as u32 - 1 - pose.elevation as u32) * cell);
        draw_number(
            &mut canvas,
            x0 + 2 + 12 * (path[..step].iter().filter(|p| *p == pose).count() as u32),
            y0 + 2,
            step + 1,
            2,
        );
    }
    canvas
}

/// Panels in rows (every panel the same size), separated by white gaps.
pub fn compose(rows: &[Vec<GrayImage>]) -> GrayImage {
    let (pw, ph) = rows.first().and_then(|r| r.first()).map_or((1, 1), |p| p.dimensions());
    let gap = 12;
    let cols = rows.iter().map(Vec::len).max().unwrap_or(1) as u32;
    let mut canvas = GrayImage::from_pixel(cols * (pw + gap) + gap, rows.len() as u32 * (ph + gap) + gap, Luma([255]));
    for (r, row) in rows.iter().enumerate() {
        for (c, panel) in row.iter().enumerate() {
            image::imageops::overlay(
                &mut canvas,
                panel,
                (gap + c as u32 * (pw + gap)) as i64,
                (gap + r as u32 * (ph + gap)) as i64,
            );
        }
    }
    canvas
}

/// `image` encoded as PNG.
pub fn png_bytes(image: &GrayImage) -> std::io::Result<Vec<u8>> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageLuma8(image.clone())
        .write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(std::io::Error::other)?;
    Ok(bytes.into_inner())
}

/// Writes `image` as PNG to `path` atomically.
pub fn save_png(image: &GrayImage, path: &Path) -> std::io::Result<()> {
    write_atomically(path, &png_bytes(image)?)
}

/// The `--trace` picture of one recognition: the views seen, numbered.
fn trace_image(grid: &GridSpec, seen: &Observation) -> GrayImage {
    let size = seen.views.first().map_or(32, |v| (v.len() as f64).sqrt() as u32);
    let poses: Vec<Pose> = seen.glimpses.iter().map(|g| Pose { elevation: g.pose.0, azimuth: g.pose.1 }).collect();
    let view_of = |p: Pose| poses.iter().position(|&q| q == p).map(|i| seen.views[i].as_slice());
    walk_panel(grid, size, view_of, &poses)
}

/// The `--trace` picture as PNG bytes (for `--trace -`).
pub fn trace_png(grid: &GridSpec, seen: &Observation) -> std::io::Result<Vec<u8>> {
    png_bytes(&trace_image(grid, seen))
}

/// Writes the `--trace` picture to `path` atomically.
pub fn draw_trace(grid: &GridSpec, seen: &Observation, path: &Path) -> std::io::Result<()> {
    save_png(&trace_image(grid, seen), path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walk_views_are_bright_and_others_dimmed() {
        let grid = GridSpec::PAPER;
        let view = vec![200u8; 16 * 16];
        let path = [grid.pose(2, 0).unwrap(), grid.pose(1, 4).unwrap()];
        let panel = walk_panel(&grid, 16, |_| Some(view.as_slice()), &path);
        let cell = 16 * 6 + 4;
        assert_eq!(panel.dimensions(), (6 * cell + 4, 5 * cell + 4));
        let centre = |e: u32, a: u32| panel.get_pixel(4 + a * cell + 60, 4 + (4 - e) * cell + 60)[0];
        assert_eq!(centre(2, 0), 200, "on the walk");
        assert_eq!(centre(1, 4), 200);
        assert_eq!(centre(3, 3), (200 * 35 / 100 + 30) as u8, "dimmed");
        assert_eq!(panel.get_pixel(4 + 2 + 4, 4 + 2 * cell + 2 + 2)[0], 255, "the number 1 is drawn");
        let sheet = compose(&[vec![panel.clone(), panel.clone()], vec![panel]]);
        assert_eq!(sheet.dimensions(), (2 * (6 * cell + 4 + 12) + 12, 2 * (5 * cell + 4 + 12) + 12));
    }
}
