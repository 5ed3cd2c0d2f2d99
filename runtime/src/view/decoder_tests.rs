//! The decoders against crafted frames: valid frames of every kind decode to the views they gave
//! before (the image crate's decoding and [`to_view`], and the JPEG path as it was), and
//! truncated, corrupt or out-of-range frames are refused with the error that says why.

use super::*;
use image::{ImageFormat, Luma, LumaA, Rgb, Rgba};

#[path = "../../tests/common/png_file.rs"]
pub(crate) mod png_file;
use png_file::{chunk, png_file, zlib_stored};

/// The decoding as it was before the decoders checked what they read: JPEG by jpeg-decoder with
/// DCT scaling, everything else by the image crate and [`to_view`].
fn before(bytes: &[u8], size: u32) -> Vec<u8> {
    if bytes.starts_with(&[0xFF, 0xD8]) {
        let mut decoder = jpeg_decoder::Decoder::new(bytes);
        decoder.read_info().unwrap();
        let info = decoder.info().unwrap();
        let (width, height) = (info.width as u32, info.height as u32);
        let side = width.min(height);
        let want = |full: u32| ((full as u64 * size as u64).div_ceil(side as u64)).min(u16::MAX as u64) as u16;
        let (sw, sh) = decoder.scale(want(width), want(height)).unwrap();
        let pixels = decoder.decode().unwrap();
        let gray: Vec<u8> = match decoder.info().unwrap().pixel_format {
            jpeg_decoder::PixelFormat::L8 => pixels,
            jpeg_decoder::PixelFormat::RGB24 => pixels.chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect(),
            other => panic!("{other:?}"),
        };
        let scale = sw as f32 / width as f32;
        let window = Window {
            x0: ((width - side) / 2) as f32 * scale,
            y0: ((height - side) / 2) as f32 * scale,
            side: side as f32 * scale,
        };
        return resample(&gray, sw as usize, sh as usize, window, size as usize);
    }
    to_view(&image::load_from_memory(bytes).unwrap(), size)
}

fn encode(image: &DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    image.write_to(&mut bytes, format).unwrap();
    bytes.into_inner()
}

fn pattern(x: u32, y: u32, k: u32) -> u32 {
    (x * 7 + y * 13 + k * 101 + (x ^ y) * 3) % 65536
}

#[test]
fn valid_frames_of_every_kind_decode_as_before() {
    let (w, h) = (45u32, 31u32);
    let mut frames: Vec<(String, Vec<u8>)> = Vec::new();
    let l8 = image::GrayImage::from_fn(w, h, |x, y| Luma([pattern(x, y, 0) as u8]));
    let rgb8 = image::RgbImage::from_fn(w, h, |x, y| Rgb([0, 1, 2].map(|k| pattern(x, y, k) as u8)));
    let images = [
        DynamicImage::ImageLuma8(l8.clone()),
        DynamicImage::ImageRgb8(rgb8.clone()),
        DynamicImage::ImageRgba8(image::RgbaImage::from_fn(w, h, |x, y| {
            Rgba([0, 1, 2, 3].map(|k| pattern(x, y, k) as u8))
        })),
        DynamicImage::ImageLumaA8(image::GrayAlphaImage::from_fn(w, h, |x, y| {
            LumaA([0, 1].map(|k| pattern(x, y, k) as u8))
        })),
        DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(w, h, |x, y| Luma([(pattern(x, y, 0) * 41) as u16]))),
        DynamicImage::ImageLumaA16(image::ImageBuffer::from_fn(w, h, |x, y| {
            LumaA([0, 1].map(|k| (pattern(x, y, k) * 37) as u16))
        })),
        DynamicImage::ImageRgb16(image::ImageBuffer::from_fn(w, h, |x, y| {
            Rgb([0, 1, 2].map(|k| (pattern(x, y, k) * 59) as u16))
        })),
        DynamicImage::ImageRgba16(image::ImageBuffer::from_fn(w, h, |x, y| {
            Rgba([0, 1, 2, 3].map(|k| (pattern(x, y, k) * 61) as u16))
        })),
    ];
    for image in &images {
        frames.push((format!("PNG {:?}", image.color()), encode(image, ImageFormat::Png)));
    }
    // PNM as the image crate writes it: PGM, PPM (8-bit), 16-bit PGM and PPM (maxval 65535).
    for image in &images[..2] {
        frames.push((format!("PNM {:?}", image.color()), encode(image, ImageFormat::Pnm)));
    }
    for image in [&images[4], &images[6]] {
        frames.push((format!("PNM {:?}", image.color()), encode(image, ImageFormat::Pnm)));
    }
    // PNM of other maxvals, ASCII, PBM and PAM, written here.
    let header = |magic: &str, maxval: Option<u32>| match maxval {
        Some(m) => format!("{magic}\n# a comment\n{w} {h}\n{m}\n").into_bytes(),
        None => format!("{magic}\n{w} {h}\n").into_bytes(),
    };
    let mut p5_100 = header("P5", Some(100));
    p5_100.extend((0..w * h).map(|i| (pattern(i % w, i / w, 0) % 101) as u8));
    frames.push(("P5 maxval 100".into(), p5_100));
    let mut p5_1000 = header("P5", Some(1000));
    p5_1000.extend((0..w * h).flat_map(|i| ((pattern(i % w, i / w, 0) % 1001) as u16).to_be_bytes()));
    frames.push(("P5 maxval 1000".into(), p5_1000));
    let mut p6_4095 = header("P6", Some(4095));
    p6_4095.extend((0..w * h * 3).flat_map(|i| ((pattern(i / 3 % w, i / 3 / w, i % 3) % 4096) as u16).to_be_bytes()));
    frames.push(("P6 maxval 4095".into(), p6_4095));
    let mut p2 = header("P2", Some(200));
    p2.extend((0..w * h).flat_map(|i| format!("{} ", pattern(i % w, i / w, 0) % 201).into_bytes()));
    frames.push(("P2 maxval 200".into(), p2));
    let mut p3 = header("P3", Some(255));
    p3.extend((0..w * h * 3).flat_map(|i| format!("{}\n", pattern(i / 3 % w, i / 3 / w, i % 3) % 256).into_bytes()));
    frames.push(("P3".into(), p3));
    let mut p1 = header("P1", None);
    p1.extend((0..w * h).map(|i| if pattern(i % w, i / w, 0) % 3 == 0 { b'1' } else { b'0' }));
    frames.push(("P1".into(), p1));
    let mut p4 = header("P4", None);
    for y in 0..h {
        p4.extend((0..w.div_ceil(8)).map(|b| (pattern(b, y, 5) % 256) as u8));
    }
    frames.push(("P4".into(), p4));
    let mut p7 =
        format!("P7\nWIDTH {w}\nHEIGHT {h}\nDEPTH 2\nMAXVAL 255\nTUPLTYPE GRAYSCALE_ALPHA\nENDHDR\n").into_bytes();
    p7.extend((0..w * h * 2).map(|i| pattern(i / 2 % w, i / 2 / w, i % 2) as u8));
    frames.push(("P7 gray alpha".into(), p7));
    // Palette PNGs (8 and 2 bits), a 1-bit gray PNG and an interlaced RGB PNG, written here.
    let palette: Vec<u8> = (0..256u32).flat_map(|i| [i as u8, (i * 7) as u8, (255 - i) as u8]).collect();
    let rows8: Vec<u8> =
        (0..h).flat_map(|y| std::iter::once(0).chain((0..w).map(move |x| pattern(x, y, 0) as u8))).collect();
    frames.push(("PNG palette 8".into(), png_file(w, h, 8, 3, 0, &[chunk(b"PLTE", &palette)], &zlib_stored(&rows8))));
    let packed = |bits: u32, max: u32| -> Vec<u8> {
        (0..h)
            .flat_map(|y| {
                let mut row = vec![0u8; (w * bits).div_ceil(8) as usize];
                for x in 0..w {
                    let v = (pattern(x, y, 1) % (max + 1)) as u8;
                    let at = (x * bits) as usize;
                    row[at / 8] |= v << (8 - bits as usize - at % 8);
                }
                std::iter::once(0).chain(row)
            })
            .collect()
    };
    frames.push((
        "PNG palette 2".into(),
        png_file(w, h, 2, 3, 0, &[chunk(b"PLTE", &palette[..12])], &zlib_stored(&packed(2, 3))),
    ));
    frames.push(("PNG gray 1".into(), png_file(w, h, 1, 0, 0, &[], &zlib_stored(&packed(1, 1)))));
    frames.push(("PNG interlaced RGB".into(), png_file(w, h, 8, 2, 1, &[], &zlib_stored(&adam7_rows(&rgb8)))));
    // JPEG, gray and colour, as the image crate writes it (baseline).
    frames.push(("JPEG gray".into(), encode(&images[0], ImageFormat::Jpeg)));
    frames.push(("JPEG RGB".into(), encode(&images[1], ImageFormat::Jpeg)));
    let big = DynamicImage::ImageRgb8(image::RgbImage::from_fn(640, 480, |x, y| {
        Rgb([0, 1, 2].map(|k| pattern(x, y, k) as u8))
    }));
    frames.push(("JPEG RGB 640x480".into(), encode(&big, ImageFormat::Jpeg)));
    frames.push(("PNG RGB 640x480".into(), encode(&big, ImageFormat::Png)));
    for (name, bytes) in &frames {
        for size in [8u32, 17, 32, 64] {
            let now = decode_to_view(bytes, size).unwrap_or_else(|e| panic!("{name} at {size}: {e}"));
            let was = before(bytes, size);
            // 16-bit colour: the image crate (0.25) takes luma in f32, through its colour-space
            // cast; the decoders take it in integers with the 8-bit weights, then round to 8
            // bits. The two may differ by one gray level, never more.
            if ["Rgb16", "Rgba16", "P6 maxval 4095"].iter().any(|k| name.contains(k)) {
                assert_eq!(now.len(), was.len(), "{name} at {size}");
                let worst = now.iter().zip(&was).map(|(&a, &b)| a.abs_diff(b)).max().unwrap_or(0);
                assert!(worst <= 1, "{name} at {size}: {worst} gray levels from the image crate's");
            } else {
                assert_eq!(now, was, "{name} at {size}");
            }
        }
    }
    // Known pixels: a 16-bit gray PNG and a maxval-65535 PGM scale by (v + 128) / 257.
    let known = DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(4, 4, |x, _| {
        Luma([[0, 32768, 32767, 65535][x as usize]])
    }));
    for format in [ImageFormat::Png, ImageFormat::Pnm] {
        assert_eq!(decode_to_view(&encode(&known, format), 4).unwrap()[..4], [0, 128, 127, 255], "{format:?}");
    }
}

/// The scanlines (filter 0) of the seven Adam7 passes of an RGB image.
fn adam7_rows(image: &image::RgbImage) -> Vec<u8> {
    let (w, h) = image.dimensions();
    let mut out = Vec::new();
    for (x0, dx, y0, dy) in
        [(0, 8, 0, 8), (4, 8, 0, 8), (0, 4, 4, 8), (2, 4, 0, 4), (0, 2, 2, 4), (1, 2, 0, 2), (0, 1, 1, 2)]
    {
        if x0 >= w {
            continue;
        }
        for y in (y0..h).step_by(dy) {
            out.push(0);
            for x in (x0..w).step_by(dx) {
                out.extend_from_slice(&image.get_pixel(x, y).0);
            }
        }
    }
    out
}

fn photo() -> DynamicImage {
    DynamicImage::ImageRgb8(image::RgbImage::from_fn(640, 480, |x, y| {
        Rgb([((x * 3 + y) % 256) as u8, ((x * y) % 251) as u8, (((x / 8) ^ (y / 8)) * 9 % 256) as u8])
    }))
}

/// Where a baseline JPEG's first scan data starts (after the SOS segment).
fn scan_start(jpeg: &[u8]) -> usize {
    let sos = jpeg.windows(2).position(|m| m == [0xFF, 0xDA]).unwrap();
    sos + 2 + u16::from_be_bytes([jpeg[sos + 2], jpeg[sos + 3]]) as usize
}

#[test]
fn jpegs_cut_mid_scan_are_refused() {
    for image in [photo(), DynamicImage::ImageLuma8(photo().to_luma8())] {
        let jpeg = encode(&image, ImageFormat::Jpeg);
        assert!(decode_to_view(&jpeg, 32).is_ok());
        let start = scan_start(&jpeg);
        let middle = start + (jpeg.len() - start) / 2;
        // Cut mid-scan; cut and closed with EOI (jpeg-decoder fills both with zero bits); cut just
        // before EOI by one data byte.
        let cut = jpeg[..middle].to_vec();
        let closed = [&jpeg[..middle], &[0xFF, 0xD9][..]].concat();
        let short = [&jpeg[..jpeg.len() - 4], &[0xFF, 0xD9][..]].concat();
        for (name, bytes) in [("cut", &cut), ("closed", &closed), ("short", &short)] {
            let e = decode_to_view(bytes, 32).unwrap_err();
            assert!(matches!(e, FrameError::Truncated { format: "JPEG", .. }), "{name}: {e}");
            assert!(e.to_string().contains("truncated JPEG"), "{name}: {e}");
        }
        assert!(decode_to_view(&jpeg[..jpeg.len() - 2], 32).unwrap_err().to_string().contains("without an EOI"));
        // A header claiming 8192 x 8192 over the 640 x 480 data.
        let mut claims = jpeg.clone();
        let sof = claims.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        claims[sof + 5..sof + 9].copy_from_slice(&[0x20, 0x00, 0x20, 0x00]);
        let e = decode_to_view(&claims, 32).unwrap_err();
        assert!(matches!(e, FrameError::Truncated { .. }), "{e}");
        assert!(e.to_string().contains("MCU"), "{e}");
    }
    // Garbage inside the scan: a byte run no Huffman table decodes, or a marker mid-scan.
    let jpeg = encode(&photo(), ImageFormat::Jpeg);
    let start = scan_start(&jpeg);
    let mut bad = jpeg.clone();
    bad[start + 100..start + 108].copy_from_slice(&[0xFF, 0xD4, 0, 0, 0, 0, 0, 0]);
    let e = decode_to_view(&bad, 32).unwrap_err();
    assert!(matches!(e, FrameError::Truncated { .. } | FrameError::Corrupt { .. }), "{e}");
}

/// A lossless (SOF3) gray JPEG of `precision` bits, predictor 1, one Huffman table whose 17
/// difference categories have 5-bit codes.
fn lossless_jpeg(width: u16, height: u16, precision: u8, samples: &[u16]) -> Vec<u8> {
    let mut out = vec![0xFF, 0xD8];
    out.extend_from_slice(&[0xFF, 0xC3, 0, 11, precision]);
    out.extend_from_slice(&height.to_be_bytes());
    out.extend_from_slice(&width.to_be_bytes());
    out.extend_from_slice(&[1, 1, 0x11, 0]);
    let mut dht = vec![0xFF, 0xC4, 0, 2 + 17 + 17, 0x00];
    let mut counts = [0u8; 16];
    counts[4] = 17;
    dht.extend_from_slice(&counts);
    dht.extend(0..17u8);
    out.extend(dht);
    out.extend_from_slice(&[0xFF, 0xDA, 0, 8, 1, 1, 0x00, 1, 0, 0]);
    struct Writer {
        acc: u64,
        n: u32,
        data: Vec<u8>,
    }
    impl Writer {
        fn put(&mut self, v: u32, bits: u32) {
            self.acc = (self.acc << bits) | v as u64;
            self.n += bits;
            while self.n >= 8 {
                let b = (self.acc >> (self.n - 8)) as u8;
                self.data.push(b);
                if b == 0xFF {
                    self.data.push(0);
                }
                self.n -= 8;
            }
        }
    }
    let mut out_bits = Writer { acc: 0, n: 0, data: Vec::new() };
    let (w, modulus) = (width as usize, 1i32 << 16);
    for (i, &x) in samples.iter().enumerate() {
        let (row, col) = (i / w, i % w);
        let pred = match (row, col) {
            (0, 0) => 1i32 << (precision - 1),
            (0, _) => samples[i - 1] as i32,
            (_, 0) => samples[i - w] as i32,
            _ => samples[i - 1] as i32,
        };
        let mut diff = (x as i32 - pred).rem_euclid(modulus);
        if diff >= 32768 {
            diff -= modulus;
        }
        let s = if diff == 0 { 0 } else { 32 - diff.unsigned_abs().leading_zeros() };
        out_bits.put(s, 5);
        if s > 0 && s < 16 {
            let v = if diff < 0 { (diff - 1) as u32 & ((1 << s) - 1) } else { diff as u32 };
            out_bits.put(v, s);
        }
    }
    if out_bits.n > 0 {
        let pad = 8 - out_bits.n;
        out_bits.put((1 << pad) - 1, pad);
    }
    out.extend(out_bits.data);
    out.extend_from_slice(&[0xFF, 0xD9]);
    out
}

#[test]
fn lossless_jpeg_samples_are_scaled_by_their_precision() {
    // 16 bits: the high byte's weight, not the low byte's (which is what `p[0]` kept).
    let samples16 = [0u16, 0x0101, 0x8080, 0xFFFF, 0x00FF, 0xFF00, 1000, 50000];
    let rows: Vec<u16> = (0..8).flat_map(|_| samples16).collect();
    let view = decode_to_view(&lossless_jpeg(8, 8, 16, &rows), 8).unwrap();
    let want: Vec<u8> = samples16.iter().map(|&v| ((v as u32 + 128) / 257) as u8).collect();
    assert_eq!(view[..8], want[..]);
    // 12 bits: scaled by 4095.
    let samples12 = [0u16, 4095, 2048, 16, 1000, 3000, 4094, 7];
    let rows: Vec<u16> = (0..8).flat_map(|_| samples12).collect();
    let view = decode_to_view(&lossless_jpeg(8, 8, 12, &rows), 8).unwrap();
    let want: Vec<u8> = samples12.iter().map(|&v| ((v as u32 * 255 + 2047) / 4095) as u8).collect();
    assert_eq!(view[..8], want[..]);
    // A lossless frame cut mid-scan is refused as the DCT ones are.
    let jpeg = lossless_jpeg(8, 8, 12, &rows);
    let cut = [&jpeg[..jpeg.len() - 12], &[0xFF, 0xD9][..]].concat();
    assert!(matches!(decode_to_view(&cut, 8), Err(FrameError::Truncated { .. })));
}

#[test]
fn corrupt_and_truncated_pngs_are_refused() {
    let png = encode(&photo(), ImageFormat::Png);
    assert!(decode_to_view(&png, 32).is_ok());
    let idat = png.windows(4).position(|m| m == b"IDAT").unwrap();
    let cut = &png[..idat + (png.len() - idat) / 2];
    let e = decode_to_view(cut, 32).unwrap_err();
    assert!(matches!(e, FrameError::Truncated { format: "PNG", .. }), "{e}");
    // A flipped image data byte: the chunk's CRC no longer matches.
    let mut flipped = png.clone();
    flipped[idat + 200] ^= 0x40;
    let e = decode_to_view(&flipped, 32).unwrap_err();
    assert!(matches!(e, FrameError::Corrupt { format: "PNG", .. }), "{e}");
    // Rows of an unknown filter type.
    let rows: Vec<u8> = (0..4).flat_map(|_| [9u8, 1, 2, 3, 4]).collect();
    let e = decode_to_view(&png_file(4, 4, 8, 0, 0, &[], &zlib_stored(&rows)), 4).unwrap_err();
    assert!(matches!(e, FrameError::Corrupt { .. }), "{e}");
}

#[test]
fn palette_indices_outside_the_palette_are_refused() {
    let palette = [0u8, 0, 0, 80, 80, 80, 160, 160, 160, 255, 255, 255];
    let rows = |bad: u8| -> Vec<u8> { (0..4u8).flat_map(|y| [0, y % 4, 1, 2, if y == 3 { bad } else { 3 }]).collect() };
    let good = png_file(4, 4, 8, 3, 0, &[chunk(b"PLTE", &palette)], &zlib_stored(&rows(3)));
    assert_eq!(decode_to_view(&good, 4).unwrap()[..4], [0, 80, 160, 255]);
    let bad = png_file(4, 4, 8, 3, 0, &[chunk(b"PLTE", &palette)], &zlib_stored(&rows(5)));
    let e = decode_to_view(&bad, 4).unwrap_err();
    assert!(matches!(e, FrameError::PaletteIndex { index: 5, entries: 4 }), "{e}");
    assert!(e.to_string().contains("palette index 5 outside its palette of 4 entries"), "{e}");
    // Outside the centre square (a wide frame's left edge) too.
    let wide_rows: Vec<u8> = (0..2u8).flat_map(|y| [0, if y == 1 { 7 } else { 0 }, 1, 1, 1]).collect();
    let wide = png_file(4, 2, 8, 3, 0, &[chunk(b"PLTE", &palette)], &zlib_stored(&wide_rows));
    assert!(matches!(decode_to_view(&wide, 2), Err(FrameError::PaletteIndex { index: 7, .. })));
}

#[test]
fn pnm_samples_above_maxval_are_refused() {
    let mut p5 = b"P5 4 4 100\n".to_vec();
    p5.extend([10u8; 15]);
    p5.push(101);
    let e = decode_to_view(&p5, 4).unwrap_err();
    assert!(matches!(e, FrameError::AboveMaxval { sample: 101, maxval: 100 }), "{e}");
    assert!(e.to_string().contains("sample 101 above its maxval 100"), "{e}");
    let mut p6 = b"P6 2 2 1000\n".to_vec();
    p6.extend((0..12).flat_map(|i| if i == 7 { 5000u16 } else { 999 }.to_be_bytes()));
    assert!(matches!(decode_to_view(&p6, 2), Err(FrameError::AboveMaxval { sample: 5000, maxval: 1000 })));
    let p2 = b"P2 2 2 15\n1 2 3 16\n";
    assert!(matches!(decode_to_view(p2, 2), Err(FrameError::AboveMaxval { sample: 16, maxval: 15 })));
    // Short rasters are refused before anything is sized by the header's claim.
    assert!(matches!(decode_to_view(b"P5 8000 8000 65535\n\0\0", 4), Err(FrameError::Truncated { .. })));
    assert!(matches!(decode_to_view(b"P2 8000 8000 65535\n1 2 3", 4), Err(FrameError::Truncated { .. })));
    assert!(matches!(decode_to_view(b"P5 4 4 0\n0000000000000000", 4), Err(FrameError::Corrupt { .. })));
}
