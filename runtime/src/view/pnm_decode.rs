//! PNM frames (PBM, PGM, PPM, binary and ASCII, and PAM), parsed here rather than by the image
//! crate, which accepts samples above the header's maxval: every sample is checked against it,
//! then scaled to the full 8 or 16 bits by the maxval exactly as the image crate scales them
//! (`round(v * (255 or 65535) / maxval)` in `f32`), and made gray as the image crate does. A frame
//! whose raster is shorter than its header claims is refused before anything is sized by the
//! claim; rows become gray as they are read (the square's pixels and a row are all it takes).

use super::{check_dimensions, gray_row16, gray_row8, FrameError, GraySquare};

fn corrupt(detail: impl Into<String>) -> FrameError {
    FrameError::Corrupt { format: "PNM", detail: detail.into() }
}

fn truncated(detail: String) -> FrameError {
    FrameError::Truncated { format: "PNM", detail }
}

/// A PNM header.
struct Header {
    width: u32,
    height: u32,
    channels: usize,
    maxval: u32,
    ascii: bool,
    /// PBM: one bit a pixel, 1 black.
    bitmap: bool,
    /// Where the raster starts.
    start: usize,
}

fn is_space(b: u8) -> bool {
    matches!(b, b' ' | b'\t' | b'\n' | b'\r' | b'\x0b' | b'\x0c')
}

/// A header number of P1 to P6, after whitespace and comments; `pos` moves past it.
fn header_number(bytes: &[u8], pos: &mut usize) -> Result<u32, FrameError> {
    loop {
        match bytes.get(*pos) {
            None => return Err(truncated("the data ends inside the header".into())),
            Some(b'#') => {
                while bytes.get(*pos).is_some_and(|&b| b != b'\n' && b != b'\r') {
                    *pos += 1;
                }
            }
            Some(&b) if is_space(b) => *pos += 1,
            Some(b'0'..=b'9') => break,
            Some(_) => return Err(corrupt("a header field that is not a number")),
        }
    }
    let mut v = 0u32;
    while let Some(&b @ b'0'..=b'9') = bytes.get(*pos) {
        v = v
            .checked_mul(10)
            .and_then(|v| v.checked_add((b - b'0') as u32))
            .ok_or_else(|| corrupt("a header number above 2^32"))?;
        *pos += 1;
    }
    Ok(v)
}

fn parse_header(bytes: &[u8]) -> Result<Header, FrameError> {
    let kind = match bytes {
        [b'P', k @ b'1'..=b'7', ..] => *k,
        _ => return Err(corrupt("no PNM magic number")),
    };
    if kind == b'7' {
        return parse_pam(bytes);
    }
    let mut pos = 2;
    let width = header_number(bytes, &mut pos)?;
    let height = header_number(bytes, &mut pos)?;
    let bitmap = matches!(kind, b'1' | b'4');
    let maxval = if bitmap { 1 } else { header_number(bytes, &mut pos)? };
    // One whitespace byte ends the header.
    match bytes.get(pos) {
        Some(&b) if is_space(b) => pos += 1,
        None if matches!(kind, b'1' | b'2' | b'3') => {}
        None => return Err(truncated("the data ends after the header".into())),
        Some(_) => return Err(corrupt("no whitespace after the header")),
    }
    let channels = if matches!(kind, b'3' | b'6') { 3 } else { 1 };
    Ok(Header { width, height, channels, maxval, ascii: matches!(kind, b'1' | b'2' | b'3'), bitmap, start: pos })
}

fn parse_pam(bytes: &[u8]) -> Result<Header, FrameError> {
    let (mut width, mut height, mut depth, mut maxval) = (None, None, None, None);
    let mut pos = 2;
    loop {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|i| pos + i)
            .ok_or_else(|| truncated("the data ends inside the PAM header".into()))?;
        let line = std::str::from_utf8(&bytes[pos..end]).map_err(|_| corrupt("a PAM header line that is not text"))?;
        pos = end + 1;
        let mut words = line.split_ascii_whitespace();
        let key = words.next().unwrap_or("");
        let value = || -> Result<u32, FrameError> {
            line.split_ascii_whitespace()
                .nth(1)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| corrupt(format!("a PAM {key} line without a number")))
        };
        match key {
            "" => {}
            k if k.starts_with('#') => {}
            "ENDHDR" => break,
            "WIDTH" => width = Some(value()?),
            "HEIGHT" => height = Some(value()?),
            "DEPTH" => depth = Some(value()?),
            "MAXVAL" => maxval = Some(value()?),
            "TUPLTYPE" => {}
            _ => return Err(corrupt(format!("an unknown PAM header line `{}`", line.escape_debug()))),
        }
    }
    let (Some(width), Some(height), Some(depth), Some(maxval)) = (width, height, depth, maxval) else {
        return Err(corrupt("a PAM header without WIDTH, HEIGHT, DEPTH and MAXVAL"));
    };
    if !(1..=4).contains(&depth) {
        return Err(FrameError::Decode(format!("PAM frames of depth {depth} are not supported (1 to 4 are)")));
    }
    Ok(Header { width, height, channels: depth as usize, maxval, ascii: false, bitmap: false, start: pos })
}

/// ASCII samples, whitespace-separated (PBM: one digit each, whitespace optional).
struct Ascii<'a> {
    bytes: &'a [u8],
    pos: usize,
    bitmap: bool,
}

impl Ascii<'_> {
    fn next(&mut self) -> Result<u32, FrameError> {
        while self.bytes.get(self.pos).is_some_and(|&b| is_space(b)) {
            self.pos += 1;
        }
        let start = self.pos;
        let mut v = 0u32;
        while let Some(&b @ b'0'..=b'9') = self.bytes.get(self.pos) {
            v = v.saturating_mul(10).saturating_add((b - b'0') as u32);
            self.pos += 1;
            if self.bitmap {
                break;
            }
        }
        if self.pos == start {
            return Err(match self.bytes.get(self.pos) {
                None => truncated("the ASCII raster ends before the last sample".into()),
                Some(_) => corrupt("a raster byte that is not a digit or whitespace"),
            });
        }
        Ok(v)
    }
}

pub(super) fn pnm_to_view(bytes: &[u8], size: u32) -> Result<Vec<u8>, FrameError> {
    let header = parse_header(bytes)?;
    let (width, height, maxval) = (header.width, header.height, header.maxval);
    check_dimensions(width, height)?;
    if maxval == 0 {
        return Err(corrupt("a maxval of 0"));
    }
    if maxval > 65535 {
        return Err(FrameError::Decode(format!("PNM maxval {maxval} is above 65535")));
    }
    let (w, h, channels) = (width as usize, height as usize, header.channels);
    let sixteen = maxval > 255;
    let bytes_per_sample = if sixteen { 2 } else { 1 };
    // A binary raster's length, from checked dimensions: no overflow.
    let row_bytes = if header.bitmap { w.div_ceil(8) } else { w * channels * bytes_per_sample };
    let raster = &bytes[header.start..];
    if !header.ascii && raster.len() < row_bytes * h {
        return Err(truncated(format!("the raster ends after {} of {} bytes", raster.len(), row_bytes * h)));
    }
    // The image crate's scaling to the full range of 8 or 16 bits.
    let target = if sixteen { 65535u32 } else { 255 };
    let factor = target as f32 / maxval as f32;
    let mut ascii = Ascii { bytes: raster, pos: 0, bitmap: header.bitmap };
    let mut square = GraySquare::new(width, height, size);
    let columns = square.columns();
    let mut samples = vec![0u32; w * channels];
    let (mut row8, mut row16, mut gray) = (Vec::new(), Vec::new(), Vec::with_capacity(w));
    for y in 0..h {
        // The row's samples, as read.
        if header.ascii {
            for s in samples.iter_mut() {
                *s = ascii.next()?;
            }
            if header.bitmap {
                // ASCII PBM: 1 is black.
                for s in samples.iter_mut() {
                    if *s > 1 {
                        return Err(FrameError::AboveMaxval { sample: *s, maxval: 1 });
                    }
                    *s = 1 - *s;
                }
            }
        } else {
            let row = &raster[y * row_bytes..(y + 1) * row_bytes];
            if header.bitmap {
                for (x, s) in samples.iter_mut().enumerate() {
                    *s = 1 - ((row[x / 8] >> (7 - x % 8)) & 1) as u32;
                }
            } else if sixteen {
                for (s, b) in samples.iter_mut().zip(row.chunks_exact(2)) {
                    *s = u16::from_be_bytes([b[0], b[1]]) as u32;
                }
            } else {
                for (s, &b) in samples.iter_mut().zip(row) {
                    *s = b as u32;
                }
            }
        }
        if let Some(&sample) = samples.iter().find(|&&s| s > maxval) {
            return Err(FrameError::AboveMaxval { sample, maxval });
        }
        if !square.wants(y) {
            continue;
        }
        let part = &samples[columns.start * channels..columns.end * channels];
        gray.clear();
        if sixteen {
            row16.clear();
            row16.extend(
                part.iter().map(|&v| if maxval == target { v as u16 } else { (v as f32 * factor).round() as u16 }),
            );
            gray_row16(channels, &row16, &mut gray)?;
        } else {
            row8.clear();
            row8.extend(
                part.iter().map(|&v| if maxval == target { v as u8 } else { (v as f32 * factor).round() as u8 }),
            );
            gray_row8(channels, &row8, &mut gray)?;
        }
        square.push(y, &gray);
    }
    square.into_view()
}
