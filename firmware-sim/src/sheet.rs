//! Contact sheets: every view of one or more objects as a picture a person can check, one block
//! per object (rows = elevations, highest on top; columns = azimuths from 0 degrees), upscaled with nearest
//! neighbour, on a mid-grey background so the black view backgrounds stand out.

use image::{GrayImage, Luma};
use metaview_runtime::data::dataset::ViewGridDataset;

/// Gap between tiles, in output pixels.
const GAP: u32 = 2;
/// Extra gap between object blocks.
const BLOCK_GAP: u32 = 8;
const BACKGROUND: u8 = 128;

/// A contact sheet of `objects` (dataset indices, each `< dataset.len()`), each view scaled by
/// `scale`.
pub fn contact_sheet(dataset: &ViewGridDataset, objects: &[usize], scale: u32) -> GrayImage {
    let scale = scale.max(1);
    let grid = dataset.grid();
    let tile = dataset.image_size() as u32 * scale;
    let (rows, cols) = (grid.elevation_count() as u32, grid.azimuth_count() as u32);
    let block_h = rows * (tile + GAP) + BLOCK_GAP;
    let width = cols * (tile + GAP) + GAP;
    let height = objects.len() as u32 * block_h + GAP;
    let mut sheet = GrayImage::from_pixel(width, height, Luma([BACKGROUND]));
    let size = dataset.image_size() as u32;
    for (b, &object) in objects.iter().enumerate() {
        for pose in grid.poses() {
            let view = dataset.view(object, pose);
            // Highest elevation on top, as a person looks at the object from above.
            let row = rows - 1 - pose.elevation as u32;
            let x0 = GAP + pose.azimuth as u32 * (tile + GAP);
            let y0 = GAP + b as u32 * block_h + row * (tile + GAP);
            for y in 0..tile {
                for x in 0..tile {
                    let p = view[((y / scale) * size + x / scale) as usize];
                    sheet.put_pixel(x0 + x, y0 + y, Luma([p]));
                }
            }
        }
    }
    sheet
}
