//! PNG frames, decoded row by row with the `png` crate into the gray centre square.
//!
//! What a frame may take is bounded by its declared pixels, not by its metadata: text and ICC
//! chunks are skipped unread (a compressed ICC profile or zTXt chunk is never inflated), the
//! decoder's own allocations are capped by [`png::Limits`] at a few rows plus the file's length
//! (what the chunks it keeps, such as PLTE or eXIf, can hold), rows become gray as they arrive
//! (one byte a pixel of the centre square, the whole frame's only for interlaced frames), and image
//! data past the last row is never inflated. Palette indices are checked against the palette; a
//! truncated or corrupt frame (a short IDAT, a bad CRC, a bad filter) is refused.

use std::io::Cursor;

use super::{check_dimensions, gray_row16, gray_row8, luma, FrameError, GraySquare, Window};

fn png_error(e: ::png::DecodingError) -> FrameError {
    use ::png::DecodingError as E;
    match e {
        E::IoError(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
            FrameError::Truncated { format: "PNG", detail: "the data ends before the last row".into() }
        }
        E::IoError(e) => FrameError::Decode(e.to_string()),
        E::Format(e) => FrameError::Corrupt { format: "PNG", detail: e.to_string() },
        E::LimitsExceeded => FrameError::Corrupt {
            format: "PNG",
            detail: "its chunks need more memory than its pixels and length allow".into(),
        },
        other => FrameError::Decode(other.to_string()),
    }
}

/// The PNG decoder's allocation cap for a frame of `row_bytes` a decoded row and `file` bytes.
pub(super) fn png_budget(row_bytes: usize, file: usize) -> usize {
    row_bytes.saturating_mul(4).saturating_add(file).saturating_add(1 << 20)
}

pub(super) fn png_to_view(bytes: &[u8], size: u32) -> Result<Vec<u8>, FrameError> {
    let mut decoder = ::png::Decoder::new_with_limits(Cursor::new(bytes), ::png::Limits { bytes: 1 << 20 });
    decoder.set_ignore_text_chunk(true);
    decoder.set_ignore_iccp_chunk(true);
    let info = decoder.read_header_info().map_err(png_error)?;
    let (width, height) = (info.width, info.height);
    check_dimensions(width, height)?;
    let indexed = info.color_type == ::png::ColorType::Indexed;
    // 8 bytes a pixel at most (RGBA, 16 bits), checked dimensions: no overflow.
    let row_bytes = width as usize * 8 + 1;
    decoder.set_limits(::png::Limits { bytes: png_budget(row_bytes, bytes.len()) });
    // Palette frames are read as indices, checked here; the rest expanded to 8 or 16 bits as
    // the image crate reads them.
    decoder.set_transformations(if indexed {
        ::png::Transformations::IDENTITY
    } else {
        ::png::Transformations::EXPAND
    });
    let mut reader = decoder.read_info().map_err(png_error)?;
    let interlaced = reader.info().interlaced;
    let (color, depth) = reader.output_color_type();
    let channels = color.samples();
    // The gray level of each palette entry, and how many there are.
    let (palette, entries) = match (indexed, reader.info().palette.as_deref()) {
        (false, _) => ([0u8; 256], 0),
        (true, None) => {
            return Err(FrameError::Corrupt { format: "PNG", detail: "a palette frame without a PLTE chunk".into() })
        }
        (true, Some(plte)) => {
            let mut gray = [0u8; 256];
            for (g, p) in gray.iter_mut().zip(plte.chunks_exact(3)) {
                *g = luma(p[0], p[1], p[2]);
            }
            (gray, (plte.len() / 3).min(256))
        }
    };
    let bits = depth as usize;
    let (w, h) = (width as usize, height as usize);
    let mut square = GraySquare::new(width, height, size);
    // Interlaced frames are assembled in a whole-frame gray buffer (one byte a pixel).
    let mut whole = if interlaced { vec![0u8; w * h] } else { Vec::new() };
    let mut gray = Vec::with_capacity(w);
    let mut samples16 = Vec::new();
    // The pixels of each row: the frame's width, or each Adam7 pass row's.
    let widths = if interlaced { adam7_widths(width, height) } else { Vec::new() };
    let rows = if interlaced { widths.len() } else { h };
    for y in 0..rows {
        let row = reader.next_interlaced_row().map_err(png_error)?.ok_or_else(|| FrameError::Truncated {
            format: "PNG",
            detail: format!("the image data ends after {y} of {rows} rows"),
        })?;
        let data = row.data();
        let pass_info = match row.interlace() {
            ::png::InterlaceInfo::Adam7(info) => Some(info),
            ::png::InterlaceInfo::Null(_) => None,
        };
        // The row's pixels (an interlaced pass row has fewer than the frame's width).
        let pixels = if interlaced { widths[y] } else { w };
        if data.len() < (pixels * channels * bits).div_ceil(8) {
            return Err(FrameError::Decode("the PNG decoder returned a short row".into()));
        }
        let (from, to) = if interlaced { (0, pixels) } else { (square.columns().start, square.columns().end) };
        // Rows outside the square are skipped; a palette frame's are still checked.
        let wanted = interlaced || square.wants(y);
        if !wanted && !indexed {
            continue;
        }
        gray.clear();
        if indexed {
            let per_byte = 8 / bits;
            let mask = ((1u16 << bits) - 1) as u8;
            for x in 0..pixels {
                let index = (data[x / per_byte] >> (8 - bits - (x % per_byte) * bits)) & mask;
                if index as usize >= entries {
                    return Err(FrameError::PaletteIndex { index, entries });
                }
                if wanted && (from..to).contains(&x) {
                    gray.push(palette[index as usize]);
                }
            }
            if !wanted {
                continue;
            }
        } else if bits == 16 {
            samples16.clear();
            samples16.extend(
                data[from * channels * 2..to * channels * 2].chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])),
            );
            gray_row16(channels, &samples16, &mut gray)?;
        } else {
            gray_row8(channels, &data[from * channels..to * channels], &mut gray)?;
        }
        match pass_info {
            Some(info) => ::png::expand_interlaced_row(&mut whole, w, &gray, info, 8),
            None => square.push(y, &gray),
        }
    }
    // The rest of the image data (and anything after it) is left unread.
    if interlaced {
        let (x0, y0, side) = (square.x0, square.y0, square.side);
        let window = Window { x0: x0 as f32, y0: y0 as f32, side: side as f32 };
        return Ok(super::resample(&whole, w, h, window, size as usize));
    }
    square.into_view()
}

/// The pixel count of each row of the seven Adam7 passes of a `width x height` frame, in the
/// order they are stored (empty passes have no rows).
fn adam7_widths(width: u32, height: u32) -> Vec<usize> {
    const PASSES: [(u32, u32, u32, u32); 7] =
        [(0, 8, 0, 8), (4, 8, 0, 8), (0, 4, 4, 8), (2, 4, 0, 4), (0, 2, 2, 4), (1, 2, 0, 2), (0, 1, 1, 2)];
    let mut widths = Vec::new();
    for (x0, dx, y0, dy) in PASSES {
        let cols = width.saturating_sub(x0).div_ceil(dx) as usize;
        let rows = height.saturating_sub(y0).div_ceil(dy) as usize;
        if cols > 0 {
            widths.extend(std::iter::repeat_n(cols, rows));
        }
    }
    widths
}
