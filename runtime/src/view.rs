//! Turning a camera frame of any size and colour into a model view: the one image conversion of
//! the project (runtime sources, the simulator's photo import, the benchmark).
//!
//! The conversion, as the manifest's `image` section says: grayscale (sRGB luma, `(2126 R +
//! 7152 G + 722 B) / 10000`), the largest centred square, resized to `size x size` with a
//! triangle filter (bilinear, anti-aliased when shrinking: the filter widens with the ratio, as
//! the image crate's `Triangle`), one byte per pixel, row-major.
//!
//! It is done in that order of cost: the square is cut before anything is converted, only its
//! pixels become gray, and the resampler reads the frame in place. A JPEG is decoded with
//! DCT-domain downscaling (1/2, 1/4 or 1/8, by [`jpeg_decoder`]) to the smallest size whose
//! square still covers the view; the square's (then fractional) window is resampled from there.
//! Against the full-resolution conversion the result differs by the box pre-filter the DCT
//! scaling adds: on real photographs at most [`JPEG_SCALED_TOLERANCE`] grey levels (see the
//! tests), nothing on frames that need no scaling.
//!
//! Every frame's dimensions are checked before it is decoded: zero-sized frames and frames above
//! [`MAX_FRAME_SIDE`] or [`MAX_FRAME_PIXELS`] are refused.

use image::DynamicImage;

mod jpeg_check;
mod png_decode;
mod pnm_decode;

/// Largest frame side accepted, in pixels.
pub const MAX_FRAME_SIDE: u32 = 16_384;
/// Largest frame accepted, in pixels (a 64-megapixel sensor).
pub const MAX_FRAME_PIXELS: u64 = 64 << 20;
/// Largest difference, in grey levels, of a DCT-scaled JPEG's view from its full-resolution
/// conversion on the real photographs of the tests (COIL-20 photographs as 640 x 480 JPEG
/// frames: 9 at most, 0.8 on average).
pub const JPEG_SCALED_TOLERANCE: u8 = 10;

/// A frame as a camera or rig delivers it.
#[derive(Clone, Debug)]
pub enum Frame {
    /// Encoded bytes: PNG, JPEG or PNM.
    Encoded(Vec<u8>),
    /// A decoded image.
    Image(DynamicImage),
    /// Raw 8-bit gray pixels, row-major (`width * height` bytes).
    Gray { width: u32, height: u32, pixels: Vec<u8> },
}

/// A frame that cannot become a view.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("a {0}x{1} frame has no pixels")]
    Empty(u32, u32),
    #[error("a {width}x{height} frame is above the limit ({MAX_FRAME_SIDE} px a side, {MAX_FRAME_PIXELS} pixels)")]
    TooLarge { width: u32, height: u32 },
    #[error("{found} bytes for a {width}x{height} gray frame, expected {}", *width as u64 * *height as u64)]
    RawSize { width: u32, height: u32, found: usize },
    #[error("cannot decode: {0}")]
    Decode(String),
    /// Encoded data that ends before the frame does: a short PNG image data stream, a JPEG scan
    /// with fewer MCUs than its header claims or without its EOI, a short PNM raster.
    #[error("a truncated {format} frame: {detail}")]
    Truncated { format: &'static str, detail: String },
    /// Encoded data that breaks its format (a bad CRC or filter, a Huffman code its table lacks).
    #[error("a corrupt {format} frame: {detail}")]
    Corrupt { format: &'static str, detail: String },
    #[error("a corrupt PNG frame: palette index {index} outside its palette of {entries} entries")]
    PaletteIndex { index: u8, entries: usize },
    #[error("a corrupt PNM frame: sample {sample} above its maxval {maxval}")]
    AboveMaxval { sample: u32, maxval: u32 },
    #[error("{precision}-bit JPEG samples are not supported ({supported})")]
    Precision { precision: u8, supported: &'static str },
}

/// Checks a frame's claimed dimensions against the limits.
pub fn check_dimensions(width: u32, height: u32) -> Result<(), FrameError> {
    if width == 0 || height == 0 {
        return Err(FrameError::Empty(width, height));
    }
    if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE || width as u64 * height as u64 > MAX_FRAME_PIXELS {
        return Err(FrameError::TooLarge { width, height });
    }
    Ok(())
}

/// Converts any frame to a `size x size` view.
pub fn frame_to_view(frame: &Frame, size: u32) -> Result<Vec<u8>, FrameError> {
    match frame {
        Frame::Encoded(bytes) => decode_to_view(bytes, size),
        Frame::Image(image) => {
            check_dimensions(image.width(), image.height())?;
            Ok(to_view(image, size))
        }
        Frame::Gray { width, height, pixels } => {
            check_dimensions(*width, *height)?;
            if pixels.len() as u64 != *width as u64 * *height as u64 {
                return Err(FrameError::RawSize { width: *width, height: *height, found: pixels.len() });
            }
            Ok(gray_to_view(pixels, *width, *height, size))
        }
    }
}

/// Decodes an encoded frame (PNG, JPEG, PNM) straight to a view; JPEG with DCT scaling.
///
/// A frame is refused, with the [`FrameError`] that says why, when its data is truncated or
/// corrupt (a JPEG is walked scan by scan first: see `view/jpeg_check.rs`), a palette index lies
/// outside the palette, or a PNM sample above the maxval. Samples of more than 8 bits are scaled
/// to 8 bits by their precision (16-bit PNG, lossless JPEG of 2 to 16 bits) or maxval (PNM).
/// What decoding takes is bounded by the frame's declared pixels: rows become gray as they are
/// decoded and only the centre square is kept; PNG metadata (ICC, text) is never inflated.
pub fn decode_to_view(bytes: &[u8], size: u32) -> Result<Vec<u8>, FrameError> {
    match bytes {
        [0xFF, 0xD8, ..] => jpeg_to_view(bytes, size),
        [0x89, b'P', b'N', b'G', ..] => png_decode::png_to_view(bytes, size),
        [b'P', b'1'..=b'7', ..] => pnm_decode::pnm_to_view(bytes, size),
        _ => Err(FrameError::Decode("not a PNG, JPEG or PNM frame".into())),
    }
}

fn jpeg_to_view(bytes: &[u8], size: u32) -> Result<Vec<u8>, FrameError> {
    // The whole structure and every scan's data first: jpeg-decoder would fill a short scan.
    let frame = jpeg_check::check_jpeg(bytes)?;
    let lossless = frame.process == jpeg_check::Process::Lossless;
    match (lossless, frame.precision) {
        (true, 2..=16) | (false, 8) => {}
        (true, p) => return Err(FrameError::Precision { precision: p, supported: "lossless frames take 2 to 16" }),
        (false, p) => return Err(FrameError::Precision { precision: p, supported: "DCT frames take 8" }),
    }
    let decode = |e: jpeg_decoder::Error| FrameError::Decode(e.to_string());
    let mut decoder = jpeg_decoder::Decoder::new(bytes);
    decoder.read_info().map_err(decode)?;
    let info = decoder.info().ok_or_else(|| FrameError::Decode("no JPEG frame header".into()))?;
    let (width, height) = (info.width as u32, info.height as u32);
    check_dimensions(width, height)?;
    if (width, height) != (frame.width, frame.height) {
        return Err(FrameError::Decode("the decoder read other dimensions than the frame header's".into()));
    }
    decoder.set_max_decoding_buffer_size((MAX_FRAME_PIXELS * 4) as usize);
    // The smallest DCT scale whose centre square still has `size` pixels a side (lossless frames
    // have no DCT and are decoded whole).
    let side = width.min(height);
    let want = |full: u32| ((full as u64 * size as u64).div_ceil(side as u64)).min(u16::MAX as u64) as u16;
    let (sw, sh) = if lossless {
        (width as u16, height as u16)
    } else {
        decoder.scale(want(width), want(height)).map_err(decode)?
    };
    let pixels = decoder.decode().map_err(decode)?;
    let info = decoder.info().ok_or_else(|| FrameError::Decode("no JPEG frame header".into()))?;
    let (sw, sh) = (sw as u32, sh as u32);
    // Lossless samples of `precision` bits (16-bit native-endian words above 8 bits, bytes at or
    // below), scaled to 8 bits: round(v * 255 / (2^precision - 1)).
    let max = (1u32 << frame.precision) - 1;
    let scale = |v: u32| ((v.min(max) * 255 + max / 2) / max) as u8;
    let samples: Vec<u8> = if !lossless || frame.precision == 8 {
        pixels
    } else if frame.precision > 8 {
        pixels.chunks_exact(2).map(|b| scale(u16::from_ne_bytes([b[0], b[1]]) as u32)).collect()
    } else {
        pixels.iter().map(|&v| scale(v as u32)).collect()
    };
    let gray: Vec<u8> = match (info.pixel_format, frame.components) {
        (jpeg_decoder::PixelFormat::L8 | jpeg_decoder::PixelFormat::L16, 1) => samples,
        (jpeg_decoder::PixelFormat::RGB24, 3) => samples.chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect(),
        (jpeg_decoder::PixelFormat::CMYK32, _) => {
            return Err(FrameError::Decode("CMYK JPEG frames are not supported".into()));
        }
        (format, n) => return Err(FrameError::Decode(format!("{n}-component JPEG frames decoded as {format:?}"))),
    };
    if gray.len() as u64 != sw as u64 * sh as u64 {
        return Err(FrameError::Decode("the decoder returned a frame of another size".into()));
    }
    // The full-resolution square's window, in the scaled frame's pixels.
    let scale = sw as f32 / width as f32;
    let window = Window {
        x0: ((width - side) / 2) as f32 * scale,
        y0: ((height - side) / 2) as f32 * scale,
        side: side as f32 * scale,
    };
    Ok(resample(&gray, sw as usize, sh as usize, window, size as usize))
}

/// The gray of each pixel of a row of 8-bit samples with `channels` values a pixel (gray, gray and
/// alpha, RGB, RGBA), appended to `out`, as the image crate's `to_luma8` converts whole images
/// for [`to_view`]: gray as is (alpha dropped), RGB(A) by [`luma`]. Nothing is allocated beyond
/// `out`'s growth.
fn gray_row8(channels: usize, row: &[u8], out: &mut Vec<u8>) -> Result<(), FrameError> {
    if !(1..=4).contains(&channels) || row.len() % channels != 0 {
        return Err(ragged());
    }
    match channels {
        1 => out.extend_from_slice(row),
        2 => out.extend(row.chunks_exact(2).map(|p| p[0])),
        _ => out.extend(row.chunks_exact(channels).map(|p| luma(p[0], p[1], p[2]))),
    }
    Ok(())
}

/// A row whose samples do not make whole pixels.
fn ragged() -> FrameError {
    FrameError::Decode("a row of samples that are not whole pixels".into())
}

/// The gray of each pixel of a row of 16-bit samples (gray, gray and alpha, RGB, RGBA), appended
/// to `out`: luma in 16 bits with [`luma`]'s integer weights, then `(v + 128) / 257`. Gray is
/// exactly the image crate's `to_luma8`; for colour the image crate (0.25) takes luma in f32, so
/// the two may differ by one gray level. Nothing is allocated beyond `out`'s growth.
fn gray_row16(channels: usize, row: &[u16], out: &mut Vec<u8>) -> Result<(), FrameError> {
    if !(1..=4).contains(&channels) || row.len() % channels != 0 {
        return Err(ragged());
    }
    let to8 = |v: u32| ((v + 128) / 257) as u8;
    match channels {
        1 | 2 => out.extend(row.chunks_exact(channels).map(|p| to8(p[0] as u32))),
        _ => out.extend(
            row.chunks_exact(channels)
                .map(|p| to8((2126 * p[0] as u32 + 7152 * p[1] as u32 + 722 * p[2] as u32) / 10000)),
        ),
    }
    Ok(())
}

/// The gray centre square of a frame, resampled as a decoder delivers rows: a frame decoded this
/// way takes a row and the resampler's vertical pass (`side` floats per view row), never the
/// square's pixels nor the whole decoded frame.
struct GraySquare {
    x0: usize,
    y0: usize,
    side: usize,
    rows: Resampler,
}

impl GraySquare {
    fn new(width: u32, height: u32, size: u32) -> GraySquare {
        let (x0, y0, side) = centre_square(width, height);
        let window = Window { x0: 0.0, y0: 0.0, side: side as f32 };
        let rows = Resampler::new(side as usize, side as usize, window, size as usize);
        GraySquare { x0: x0 as usize, y0: y0 as usize, side: side as usize, rows }
    }

    /// Whether row `y` is in the square.
    fn wants(&self, y: usize) -> bool {
        (self.y0..self.y0 + self.side).contains(&y)
    }

    /// The pixel columns of the square.
    fn columns(&self) -> std::ops::Range<usize> {
        self.x0..self.x0 + self.side
    }

    /// The square's part of row `y`, given as the gray of the square's columns.
    fn push(&mut self, y: usize, gray: &[u8]) {
        if self.wants(y) {
            self.rows.push_row(&gray[..self.side]);
        }
    }

    fn into_view(self) -> Result<Vec<u8>, FrameError> {
        self.rows
            .finish()
            .ok_or_else(|| FrameError::Decode("the decoder delivered fewer rows than the frame has".into()))
    }
}

/// sRGB luma of one pixel, as the image crate's `to_luma8`.
#[inline]
fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((2126 * r as u32 + 7152 * g as u32 + 722 * b as u32) / 10000) as u8
}

/// A square window of a frame, in (possibly fractional) pixels.
#[derive(Clone, Copy, Debug)]
struct Window {
    x0: f32,
    y0: f32,
    side: f32,
}

/// The centre square of a `width x height` frame.
fn centre_square(width: u32, height: u32) -> (u32, u32, u32) {
    let side = width.min(height);
    ((width - side) / 2, (height - side) / 2, side)
}

/// Converts `image` to a `size x size` grayscale view, row-major, one byte per pixel.
pub fn to_view(image: &DynamicImage, size: u32) -> Vec<u8> {
    let (w, h) = (image.width(), image.height());
    if w == 0 || h == 0 {
        return vec![0; (size * size) as usize];
    }
    let (x0, y0, side) = centre_square(w, h);
    // Only the square's pixels become gray.
    let gray: Vec<u8> = match image {
        DynamicImage::ImageLuma8(g) => return gray_to_view(g.as_raw(), w, h, size),
        DynamicImage::ImageRgb8(rgb) => square_luma(rgb.as_raw(), w, 3, (x0, y0, side)),
        DynamicImage::ImageRgba8(rgba) => square_luma(rgba.as_raw(), w, 4, (x0, y0, side)),
        other => other.crop_imm(x0, y0, side, side).to_luma8().into_raw(),
    };
    let window = Window { x0: 0.0, y0: 0.0, side: side as f32 };
    resample(&gray, side as usize, side as usize, window, size as usize)
}

/// The luma of the `(x0, y0, side)` square of interleaved 8-bit pixels with `channels` values
/// each (RGB or RGBA; alpha ignored).
fn square_luma(pixels: &[u8], width: u32, channels: usize, (x0, y0, side): (u32, u32, u32)) -> Vec<u8> {
    let (w, side) = (width as usize, side as usize);
    let mut out = Vec::with_capacity(side * side);
    for y in y0 as usize..y0 as usize + side {
        let row = &pixels[(y * w + x0 as usize) * channels..][..side * channels];
        out.extend(row.chunks_exact(channels).map(|p| luma(p[0], p[1], p[2])));
    }
    out
}

/// Converts raw 8-bit gray pixels (`width * height`, row-major) to a view, reading the centre
/// square in place.
pub fn gray_to_view(pixels: &[u8], width: u32, height: u32, size: u32) -> Vec<u8> {
    let (x0, y0, side) = centre_square(width, height);
    let window = Window { x0: x0 as f32, y0: y0 as f32, side: side as f32 };
    resample(pixels, width as usize, height as usize, window, size as usize)
}

/// The image crate's triangle weights for one output sample: the input range `[left, right)`
/// within `[lo, hi)` and the normalized weights, for output `o` of `n` over `[start, start +
/// len)`.
fn taps(o: usize, n: usize, start: f32, len: f32, lo: usize, hi: usize, weights: &mut Vec<f32>) -> usize {
    let ratio = len / n as f32;
    let sratio = ratio.max(1.0);
    let support = sratio;
    let centre = start + (o as f32 + 0.5) * ratio;
    let left = ((centre - support).floor() as i64).clamp(lo as i64, hi as i64 - 1) as usize;
    let right = ((centre + support).ceil() as i64).clamp(left as i64 + 1, hi as i64) as usize;
    let centre = centre - 0.5;
    weights.clear();
    let mut sum = 0.0;
    for i in left..right {
        let x = ((i as f32 - centre) / sratio).abs();
        let w = if x < 1.0 { 1.0 - x } else { 0.0 };
        weights.push(w);
        sum += w;
    }
    for w in weights.iter_mut() {
        *w /= sum;
    }
    left
}

/// Resamples the `window` of a gray frame (`stride` pixels a row, `rows` rows) to `size x size`
/// with the triangle filter: vertical pass into floats over the window's columns, then the
/// horizontal pass, rounded to the nearest level. Samples never leave the window's pixels (as
/// when the square is cut out first).
fn resample(pixels: &[u8], stride: usize, rows: usize, window: Window, size: usize) -> Vec<u8> {
    let mut resampler = Resampler::new(stride, rows, window, size);
    let (x_lo, cols) = (resampler.x_lo, resampler.cols);
    for y in resampler.y_lo..resampler.y_hi {
        resampler.push_row(&pixels[y * stride + x_lo..][..cols]);
    }
    resampler.finish().expect("every row of the window was pushed")
}

/// The triangle resample of [`resample`], fed one row of the window at a time (rows `y_lo` to
/// `y_hi`, each the window's columns `x_lo..x_lo + cols`): every row is added into the view rows
/// whose taps cover it as it arrives, in the order [`resample`] adds them, so the view is the
/// same to the bit. It holds `cols` floats per view row and the vertical taps, not the rows. The
/// row loop is compiled for AVX2 as well, used where the CPU has it.
struct Resampler {
    size: usize,
    window: Window,
    x_lo: usize,
    x_hi: usize,
    cols: usize,
    y_lo: usize,
    y_hi: usize,
    /// The next row's index.
    next: usize,
    /// Per view row: its first input row and where its weights start in `weights` (one more
    /// entry ends the last).
    top: Vec<usize>,
    start: Vec<usize>,
    weights: Vec<f32>,
    /// The first view row whose taps have not all arrived.
    open: usize,
    /// `cols` floats per view row; or the view itself when the window is the view (`copy`).
    column: Vec<f32>,
    copy: Option<Vec<u8>>,
    /// Whether the AVX2 + FMA row kernels run (x86-64 only; elsewhere never read).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    avx2: bool,
}

impl Resampler {
    fn new(stride: usize, rows: usize, window: Window, size: usize) -> Resampler {
        let x_lo = (window.x0.floor() as usize).min(stride - 1);
        let x_hi = ((window.x0 + window.side).ceil() as usize).clamp(x_lo + 1, stride);
        let y_lo = (window.y0.floor() as usize).min(rows - 1);
        let y_hi = ((window.y0 + window.side).ceil() as usize).clamp(y_lo + 1, rows);
        let cols = x_hi - x_lo;
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        let mut r = Resampler {
            size,
            window,
            x_lo,
            x_hi,
            cols,
            y_lo,
            y_hi,
            next: y_lo,
            top: Vec::new(),
            start: Vec::new(),
            weights: Vec::new(),
            open: 0,
            column: Vec::new(),
            copy: None,
            avx2,
        };
        if window.side == size as f32 && window.x0.fract() == 0.0 && window.y0.fract() == 0.0 {
            // Nothing to resample: the square itself.
            r.y_hi = y_lo + size;
            r.copy = Some(Vec::with_capacity(size * size));
            return r;
        }
        let mut w = Vec::new();
        for oy in 0..size {
            r.top.push(taps(oy, size, window.y0, window.side, y_lo, y_hi, &mut w));
            r.start.push(r.weights.len());
            r.weights.extend_from_slice(&w);
        }
        r.start.push(r.weights.len());
        r.column = vec![0f32; cols * size];
        r
    }

    /// The next row of the window: its `cols` pixels.
    fn push_row(&mut self, row: &[u8]) {
        let y = self.next;
        if y >= self.y_hi {
            return;
        }
        self.next += 1;
        if let Some(out) = &mut self.copy {
            out.extend_from_slice(&row[..self.size]);
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU has AVX2 and FMA; the body is safe code.
            return unsafe { self.add_row_avx2(y, row) };
        }
        self.add_row(y, row)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn add_row_avx2(&mut self, y: usize, row: &[u8]) {
        self.add_row(y, row)
    }

    #[inline(always)]
    fn add_row(&mut self, y: usize, row: &[u8]) {
        let cols = self.cols;
        let row = &row[..cols];
        while self.open < self.size && self.top[self.open] + (self.start[self.open + 1] - self.start[self.open]) <= y {
            self.open += 1;
        }
        for oy in self.open..self.size {
            let top = self.top[oy];
            if top > y {
                break;
            }
            let Some(&w) = self.weights[self.start[oy]..self.start[oy + 1]].get(y - top) else { continue };
            let acc = &mut self.column[oy * cols..(oy + 1) * cols];
            for (a, &p) in acc.iter_mut().zip(row) {
                *a += w * p as f32;
            }
        }
    }

    /// The view, once every row of the window has been pushed (`None` before).
    fn finish(self) -> Option<Vec<u8>> {
        if self.next != self.y_hi {
            return None;
        }
        if let Some(out) = self.copy {
            return Some(out);
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU has AVX2 and FMA; the body is safe code.
            return Some(unsafe { self.horizontal_avx2() });
        }
        Some(self.horizontal())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn horizontal_avx2(&self) -> Vec<u8> {
        self.horizontal()
    }

    /// The horizontal pass over the vertical pass's rows, rounded to the nearest level.
    #[inline(always)]
    fn horizontal(&self) -> Vec<u8> {
        let (size, cols) = (self.size, self.cols);
        let mut weights = Vec::new();
        let mut out = vec![0u8; size * size];
        for ox in 0..size {
            let left = taps(ox, size, self.window.x0, self.window.side, self.x_lo, self.x_hi, &mut weights) - self.x_lo;
            for oy in 0..size {
                let row = &self.column[oy * cols + left..][..weights.len()];
                let v: f32 = row.iter().zip(&weights).map(|(p, w)| p * w).sum();
                out[oy * size + ox] = v.clamp(0.0, 255.0).round() as u8;
            }
        }
        out
    }
}

#[cfg(test)]
mod decoder_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::FilterType;
    use image::{Rgb, RgbImage};

    /// The conversion as it was done before this module cut the square first: the image crate's
    /// whole-frame gray, crop, triangle resize.
    fn reference(image: &DynamicImage, size: u32) -> Vec<u8> {
        let gray = image.to_luma8();
        let (w, h) = gray.dimensions();
        let side = w.min(h);
        let square = image::imageops::crop_imm(&gray, (w - side) / 2, (h - side) / 2, side, side).to_image();
        if side == size {
            return square.into_raw();
        }
        image::imageops::resize(&square, size, size, FilterType::Triangle).into_raw()
    }

    fn max_diff(a: &[u8], b: &[u8]) -> u8 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0)
    }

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

    /// The row-fed resample that the decoders use is the whole-frame one to the bit: up- and
    /// down-scaling, the identity, landscape and portrait frames, and a square fed past its end.
    #[test]
    fn rows_fed_one_at_a_time_give_the_whole_frame_view() {
        for (w, h, size) in [(640u32, 480u32, 32u32), (481, 300, 48), (32, 32, 32), (33, 70, 64), (5, 9, 3)] {
            let pixels: Vec<u8> = (0..w * h).map(|i| ((i * 37 + i / w * 11) % 256) as u8).collect();
            let whole = gray_to_view(&pixels, w, h, size);
            let mut square = GraySquare::new(w, h, size);
            let columns = square.columns();
            for y in 0..h as usize {
                let row = &pixels[y * w as usize..][..w as usize];
                square.push(y, &row[columns.clone()]);
            }
            assert_eq!(square.into_view().unwrap(), whole, "{w} x {h} to {size}");
            // A square short of its last row is refused.
            let mut short = GraySquare::new(w, h, size);
            for y in 0..short.y0 + short.side - 1 {
                short.push(y, &pixels[y * w as usize..][..w as usize][columns.clone()]);
            }
            assert!(short.into_view().is_err(), "{w} x {h} to {size}, one row short");
        }
    }

    #[test]
    fn equals_the_image_crate_conversion_within_one_level() {
        // Colour, gray, odd sizes, up- and down-scaling.
        for (w, h, size) in [(640u32, 480u32, 32u32), (101, 77, 32), (20, 31, 32), (333, 333, 17), (64, 48, 48)] {
            let rgb = RgbImage::from_fn(w, h, |x, y| {
                Rgb([((x * 7 + y * 3) % 256) as u8, ((x * x + y) % 251) as u8, ((x ^ y) % 256) as u8])
            });
            for image in [
                DynamicImage::ImageRgb8(rgb.clone()),
                DynamicImage::ImageLuma8(DynamicImage::ImageRgb8(rgb).to_luma8()),
            ] {
                let d = max_diff(&to_view(&image, size), &reference(&image, size));
                assert!(d <= 1, "{w}x{h} -> {size}: {d} levels");
            }
        }
    }

    #[test]
    fn raw_gray_frames_convert_as_images_do() {
        let g = image::GrayImage::from_fn(640, 480, |x, y| image::Luma([((x * 5 + y * 11) % 256) as u8]));
        let frame = Frame::Gray { width: 640, height: 480, pixels: g.as_raw().clone() };
        let view = frame_to_view(&frame, 32).unwrap();
        assert!(max_diff(&view, &reference(&DynamicImage::ImageLuma8(g), 32)) <= 1);
        let short = Frame::Gray { width: 640, height: 480, pixels: vec![0; 10] };
        assert!(matches!(frame_to_view(&short, 32), Err(FrameError::RawSize { .. })));
        let empty = Frame::Gray { width: 0, height: 0, pixels: vec![] };
        assert!(matches!(frame_to_view(&empty, 32), Err(FrameError::Empty(0, 0))));
    }

    #[test]
    fn declared_huge_frames_are_refused_before_decoding() {
        assert!(matches!(check_dimensions(20_000, 20_000), Err(FrameError::TooLarge { .. })));
        assert!(check_dimensions(8_000, 8_000).is_ok());
        assert!(matches!(check_dimensions(9_000, 9_000), Err(FrameError::TooLarge { .. })));
        // A PNG header claiming 20000 x 20000.
        let mut png = Vec::new();
        DynamicImage::ImageLuma8(image::GrayImage::new(4, 4))
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        png[16..20].copy_from_slice(&20_000u32.to_be_bytes());
        png[20..24].copy_from_slice(&20_000u32.to_be_bytes());
        // Its CRC unfixed, it is corrupt; fixed, too large.
        let e = decode_to_view(&png, 32).unwrap_err();
        assert!(matches!(e, FrameError::Corrupt { .. }), "{e}");
        let crc = super::decoder_tests::png_file::crc32(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = decode_to_view(&png, 32).unwrap_err();
        assert!(matches!(e, FrameError::TooLarge { .. }), "{e}");
    }
}
