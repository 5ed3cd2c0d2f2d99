//! Turning a photograph of any size and colour into a model view: grayscale, centre crop to a
//! square, resize to `size x size` with a triangle (bilinear, anti-aliased when shrinking) filter.

use image::imageops::FilterType;
use image::DynamicImage;

/// Converts `image` to a `size x size` grayscale view, row-major, one byte per pixel.
pub fn to_view(image: &DynamicImage, size: u32) -> Vec<u8> {
    let gray = image.to_luma8();
    let (w, h) = gray.dimensions();
    let side = w.min(h);
    let square = image::imageops::crop_imm(&gray, (w - side) / 2, (h - side) / 2, side, side).to_image();
    if side == size {
        return square.into_raw();
    }
    image::imageops::resize(&square, size, size, FilterType::Triangle).into_raw()
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    #[test]
    fn crops_the_centre_and_resizes() {
        // 60 x 20 colour image: left and right thirds red, centre third white.
        let img =
            RgbImage::from_fn(
                60,
                20,
                |x, _| if (20..40).contains(&x) { Rgb([255, 255, 255]) } else { Rgb([255, 0, 0]) },
            );
        let view = to_view(&DynamicImage::ImageRgb8(img), 10);
        assert_eq!(view.len(), 100);
        assert!(view.iter().all(|&p| p == 255), "only the white centre square survives");
    }

    #[test]
    fn keeps_an_already_sized_image() {
        let img = image::GrayImage::from_fn(8, 8, |x, y| image::Luma([(x * 8 + y) as u8]));
        assert_eq!(to_view(&DynamicImage::ImageLuma8(img.clone()), 8), img.into_raw());
    }
}
