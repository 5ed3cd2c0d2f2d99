//! Camera frames from stdin: the encoded-frame splitter and the frame-to-view conversion.
//!
//! Input: `[mode] [reader] ...`
//! - `mode % 2 == 0`: an encoded stream: `source::read_encoded_frame` in a loop (PNG, JPEG, PNM
//!   back to back) until the end or an error, at most 16 frames, each through
//!   `view::frame_to_view` as `Frame::Encoded`. `reader` picks how the stream is read: whole
//!   (`Cursor`), or through a small `BufReader` over a reader returning fuzz-sized chunks and
//!   `Interrupted` (see `common::reader`).
//! - `mode % 2 == 1`: the raw path, `[w] [h] moves...`: `FrameStreamSource::raw` with a
//!   `w x h` (1..=64 each) gray stream, `start` then up to 4 `step`s (moves from the input),
//!   each frame through `frame_to_view`; the stream is what follows the first 8 bytes.
//! - `mode >> 1 & 3` picks the view size: 32 (the model's), 1, 17 or 64.
//! - `mode & 8` (encoded streams): the stream starts with a PNM or PAM header written from
//!   binary fields, `[kind] [width u64 LE] [height u64 LE] [maxval u16 LE]`, so that the
//!   splitter's size arithmetic sees any numbers (libFuzzer rarely grows ASCII numbers far);
//!   the rest of the input follows the header.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use metaview_runtime::source::{read_encoded_frame, FrameStreamSource, ViewSource};
use metaview_runtime::view::{check_dimensions, frame_to_view, Frame};
use metaview_core::{GridSpec, Move};

/// A PNM (`P1`..`P6`) or PAM (`P7`) header from binary fields, then `body`.
fn pnm_header(fields: &[u8], body: &[u8]) -> Vec<u8> {
    let kind = b'1' + fields[0] % 7;
    let number = |at: usize| {
        let v = u64::from_le_bytes(fields[at..at + 8].try_into().unwrap());
        // Mostly small, sometimes anything.
        if v >> 63 == 1 {
            v << 1 >> 1
        } else {
            v % 4096
        }
    };
    let (w, h) = (number(1), number(9));
    let maxval = u16::from_le_bytes([fields[17], fields[18]]);
    let mut out = if kind == b'7' {
        format!("P7\nWIDTH {w}\nHEIGHT {h}\nDEPTH {}\nMAXVAL {maxval}\nENDHDR\n", 1 + fields[0] % 4).into_bytes()
    } else if kind == b'1' || kind == b'4' {
        format!("P{} {w} {h}\n", kind as char).into_bytes()
    } else {
        format!("P{}\n{w} {h}\n{maxval}\n", kind as char).into_bytes()
    };
    out.extend_from_slice(body);
    out
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 2 {
        return;
    }
    let (mode, how) = (data[0], data[1]);
    let size = [32u32, 1, 17, 64][(mode as usize >> 1) & 3];
    if mode % 2 == 0 {
        let header;
        let stream = if mode & 8 != 0 {
            let Some(fields) = data.get(2..21) else { return };
            header = pnm_header(fields, &data[21..]);
            &header[..]
        } else {
            &data[2..]
        };
        let sizes: Vec<u8> = stream.iter().rev().take(6).copied().collect();
        let mut reader = common::reader(stream, how, &sizes);
        for _ in 0..16 {
            match read_encoded_frame(&mut *reader) {
                Ok(Some(frame)) => {
                    assert!(!frame.is_empty());
                    if let Ok(view) = frame_to_view(&Frame::Encoded(frame), size) {
                        assert_eq!(view.len(), (size * size) as usize);
                    }
                }
                Ok(None) | Err(_) => break,
            }
        }
    } else {
        if data.len() < 8 {
            return;
        }
        let (w, h) = (u32::from(data[1] % 64) + 1, u32::from(data[2] % 64) + 1);
        if check_dimensions(w, h).is_err() {
            return;
        }
        let moves = &data[3..8];
        let stream = data[8..].to_vec();
        let grid = GridSpec::PAPER;
        let start = grid.pose(moves[0] as usize % 5, moves[1] as usize % 6).unwrap();
        let mut source = FrameStreamSource::raw("fuzz", Box::new(std::io::Cursor::new(stream)), grid, start, w, h);
        let mut next = source.start();
        for k in 0..5 {
            let Ok((pose, frame)) = next else { break };
            assert!(grid.contains(pose));
            let view = frame_to_view(&frame, size).expect("a raw frame of checked dimensions converts");
            assert_eq!(view.len(), (size * size) as usize);
            if k == 4 {
                break;
            }
            let m = moves[k + 1];
            next = source.step(Move::new((m as i8 >> 4) % 3, (m as i8 % 16) % 3));
        }
        let _ = (source.name(), source.frame_name());
    }
});
