//! The runtime's side of the rig line protocol: what a driver prints on its stdout.
//!
//! Input: `[reader] driver output...`: `source::read_rig_line` (the greeting), then
//! `source::read_rig_answer` in a loop until an error or the end, exactly as the `RigSource`
//! reader thread does, over the bytes read whole (`Cursor`) or through a small `BufReader` over
//! fuzz-sized chunks and `Interrupted` reads (`reader` odd; see `common::reader`). Each frame's
//! pose is looked up on the paper grid and its bytes converted to a 32 x 32 view (the first 4
//! frames), as the recognizer does.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use metaview_runtime::limits::{MAX_RIG_FRAME_BYTES, MAX_RIG_LINE_BYTES};
use metaview_runtime::source::{read_rig_answer, read_rig_line};
use metaview_runtime::view::{frame_to_view, Frame};
use metaview_core::GridSpec;

fuzz_target!(|data: &[u8]| {
    let Some((&how, output)) = data.split_first() else { return };
    let sizes: Vec<u8> = output.iter().rev().take(6).copied().collect();
    let mut reader = common::reader(output, how, &sizes);
    match read_rig_line(&mut reader) {
        Ok(Some(greeting)) => {
            assert!(greeting.len() < MAX_RIG_LINE_BYTES);
            assert!(!greeting.contains('\n'));
        }
        Ok(None) | Err(_) => return,
    }
    let grid = GridSpec::PAPER;
    let mut frames = 0;
    // Every answer consumes at least one byte, so this ends.
    loop {
        match read_rig_answer(&mut reader) {
            Ok((e, a, bytes)) => {
                assert!(!bytes.is_empty() && bytes.len() as u64 <= MAX_RIG_FRAME_BYTES);
                let _ = grid.pose(e, a);
                if frames < 4 {
                    let _ = frame_to_view(&Frame::Encoded(bytes), 32);
                }
                frames += 1;
            }
            Err(_) => break,
        }
    }
});
