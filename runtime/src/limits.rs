//! The limits every input is checked against before anything is allocated for it, and the one
//! bounded file read that enforces them. docs/RELIABILITY.md lists these with the limits of the
//! other crates (meshes, renders, flags).
//!
//! A claimed size (a header's dimensions, a byte count, a file's length) is compared, with
//! checked arithmetic, against its limit first; a failure is an error naming the input.

use std::io::Read;
use std::path::Path;

/// Largest `manifest.json`, in bytes.
pub const MAX_MANIFEST_BYTES: u64 = 1 << 20;
/// Largest file of a model folder (the ONNX graph, the weights), in bytes.
pub const MAX_MODEL_FILE_BYTES: u64 = 256 << 20;
/// Most files a manifest may list.
pub const MAX_MODEL_FILES: usize = 16;
/// Largest view side a manifest may ask for, in pixels.
pub const MAX_VIEW_SIDE: usize = 1024;
/// Most closed-form adaptation steps a manifest may ask for.
pub const MAX_ADAPTATION_STEPS: usize = 64;
/// Largest gallery file, in bytes: well above the host gallery's 256 objects x 512 values.
pub const MAX_GALLERY_BYTES: u64 = 16 << 20;
/// Largest class split or instance split file, in bytes.
pub const MAX_SPLIT_BYTES: u64 = 16 << 20;
/// Largest encoded frame read from a file, in bytes.
pub const MAX_ENCODED_FRAME_BYTES: u64 = 256 << 20;
/// Largest frame of a stream of encoded frames (stdin), in bytes.
pub const MAX_STREAM_FRAME_BYTES: u64 = 64 << 20;
/// Longest line of the rig protocol (greeting, `FRAME`, `ERROR`), in bytes with its newline.
pub const MAX_RIG_LINE_BYTES: usize = 4096;
/// Largest frame a rig driver may announce, in bytes.
pub const MAX_RIG_FRAME_BYTES: u64 = 64 << 20;

/// The length of the regular file at `path` if it is at most `limit` bytes, checked without
/// opening it (so a FIFO cannot block the caller); errors are messages about `path`.
pub fn check_regular_file(path: &Path, limit: u64) -> Result<u64, String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("cannot read: {e}"))?;
    if !meta.is_file() {
        return Err("not a regular file".into());
    }
    if meta.len() > limit {
        return Err(format!("{} bytes is above the limit of {limit}", meta.len()));
    }
    Ok(meta.len())
}

/// Reads the regular file at `path`, of at most `limit` bytes. A FIFO, a device or a folder is
/// refused before it is opened (so a FIFO cannot block the reader), and a file that grows past
/// the limit while being read is refused too. Errors are messages about `path` (the caller
/// names it).
pub fn read_limited(path: &Path, limit: u64) -> Result<Vec<u8>, String> {
    let len = check_regular_file(path, limit)?;
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(limit + 1).read_to_end(&mut bytes).map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 > limit {
        return Err(format!("grew past the limit of {limit} bytes while being read"));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_small_regular_files_and_refuses_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        std::fs::write(&path, b"12345").unwrap();
        assert_eq!(read_limited(&path, 5).unwrap(), b"12345");
        assert!(read_limited(&path, 4).unwrap_err().contains("above the limit of 4"));
        assert!(read_limited(dir.path(), 5).unwrap_err().contains("not a regular file"));
        assert!(read_limited(&dir.path().join("missing"), 5).unwrap_err().contains("cannot read"));
        #[cfg(unix)]
        {
            let fifo = dir.path().join("fifo");
            let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
            // SAFETY: mkfifo(3) on a NUL-terminated path; it touches no memory of ours.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            assert!(read_limited(&fifo, 5).unwrap_err().contains("not a regular file"));
            assert!(read_limited(Path::new("/dev/zero"), 5).unwrap_err().contains("not a regular file"));
        }
    }
}
