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
/// Largest view-grid dataset file, in bytes. A dataset is read whole into memory the process
/// owns (not mapped: a file truncated or rewritten under a map would kill the reader with
/// SIGBUS): the simulator's largest render (8 GiB of views) and 1 GiB for its header, labels
/// and visibility. The 64 x 64 pixel render of all 2,024 INFOMR meshes is 250 MB.
pub const MAX_DATASET_BYTES: u64 = 9 << 30;
/// Largest encoded frame read from a file, in bytes.
pub const MAX_ENCODED_FRAME_BYTES: u64 = 256 << 20;
/// Largest frame of a stream of encoded frames (stdin), in bytes.
pub const MAX_STREAM_FRAME_BYTES: u64 = 64 << 20;
/// Longest line of the rig protocol (greeting, `FRAME`, `ERROR`), in bytes with its newline.
pub const MAX_RIG_LINE_BYTES: usize = 4096;
/// Largest frame a rig driver may announce, in bytes.
pub const MAX_RIG_FRAME_BYTES: u64 = 64 << 20;

/// Why a bounded read refused a file. The messages are about the file; the caller names it.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The I/O error is kept whole (its kind and message), not chained as a source: the message
    /// already holds it, and an error chain printed with `{:#}` would say it twice.
    #[error("cannot read: {0}")]
    Io(std::io::Error),
    #[error("not a regular file")]
    NotRegular,
    #[error("{found} bytes is above the limit of {limit}")]
    TooLarge { found: u64, limit: u64 },
    #[error("grew past the limit of {limit} bytes while being read")]
    Grew { limit: u64 },
}

impl From<std::io::Error> for ReadError {
    fn from(e: std::io::Error) -> ReadError {
        ReadError::Io(e)
    }
}

impl ReadError {
    /// The error's `io::ErrorKind`: the I/O error's own, `InvalidInput` for a file that is not
    /// a regular one, `InvalidData` for one over the limit.
    pub fn kind(&self) -> std::io::ErrorKind {
        match self {
            ReadError::Io(e) => e.kind(),
            ReadError::NotRegular => std::io::ErrorKind::InvalidInput,
            ReadError::TooLarge { .. } | ReadError::Grew { .. } => std::io::ErrorKind::InvalidData,
        }
    }
}

impl From<ReadError> for std::io::Error {
    /// An I/O error of the same [`ReadError::kind`] whose message is the read error's and whose
    /// inner error (`get_ref`) is the read error itself, the original I/O error inside.
    fn from(e: ReadError) -> std::io::Error {
        std::io::Error::new(e.kind(), e)
    }
}

/// The length of the regular file at `path` if it is at most `limit` bytes, checked without
/// opening it (so a FIFO cannot block the caller).
pub fn check_regular_file(path: &Path, limit: u64) -> Result<u64, ReadError> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(ReadError::NotRegular);
    }
    if meta.len() > limit {
        return Err(ReadError::TooLarge { found: meta.len(), limit });
    }
    Ok(meta.len())
}

/// Reads the regular file at `path`, of at most `limit` bytes. A FIFO, a device or a folder is
/// refused: it is opened without blocking (a FIFO with no writer cannot hang the reader) and
/// checked on the open file, so nothing can be swapped in between the check and the read. A
/// file that grows past the limit while being read is refused too. Errors are about `path`
/// (the caller names it).
pub fn read_limited(path: &Path, limit: u64) -> Result<Vec<u8>, ReadError> {
    let (file, len) = open_limited(path, limit)?;
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(limit + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(ReadError::Grew { limit });
    }
    Ok(bytes)
}

/// The regular file at `path` opened as [`read_limited`] opens it, with its length.
fn open_limited(path: &Path, limit: u64) -> Result<(std::fs::File, u64), ReadError> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(ReadError::NotRegular);
    }
    if meta.len() > limit {
        return Err(ReadError::TooLarge { found: meta.len(), limit });
    }
    Ok((file, meta.len()))
}

/// Streams the regular file at `path` (checked as [`read_limited`] checks it) through `chunk`,
/// 64 KiB at a time, keeping none of it: for files that are only hashed. Returns the bytes read.
pub fn read_limited_chunks(path: &Path, limit: u64, mut chunk: impl FnMut(&[u8])) -> Result<u64, ReadError> {
    let (mut file, _) = open_limited(path, limit)?;
    let mut buffer = [0u8; 64 << 10];
    let mut total = 0u64;
    loop {
        let n = match file.read(&mut buffer) {
            Ok(0) => return Ok(total),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e.into()),
        };
        total += n as u64;
        if total > limit {
            return Err(ReadError::Grew { limit });
        }
        chunk(&buffer[..n]);
    }
}

/// Reads the regular file at `path` (checked as [`read_limited`] checks it) straight into 32-bit
/// little-endian words, with no byte copy beside them: the words and the file's length in bytes
/// (a length that is not a multiple of 4 leaves the last word's high bytes zero; the caller
/// refuses it). `bytes` sees the file's bytes as read, before they become words (to hash them).
pub fn read_limited_words(path: &Path, limit: u64, bytes: impl FnOnce(&[u8])) -> Result<(Vec<f32>, usize), ReadError> {
    let (mut file, len) = open_limited(path, limit)?;
    let mut words = vec![0f32; (len as usize).div_ceil(4)];
    // SAFETY: the byte view covers exactly the words' memory, u8 has no alignment, and every bit
    // pattern is a valid f32, so writing any bytes through it is sound.
    let view = unsafe { std::slice::from_raw_parts_mut(words.as_mut_ptr().cast::<u8>(), words.len() * 4) };
    let mut filled = 0;
    while filled < len as usize {
        match file.read(&mut view[filled..len as usize]) {
            Ok(0) => break, // it shrank: the checksum will say so
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
    if filled == len as usize && file.read(&mut [0u8; 1])? != 0 {
        return Err(ReadError::Grew { limit: len });
    }
    bytes(&view[..filled]);
    for w in words.iter_mut() {
        *w = f32::from_bits(u32::from_le(w.to_bits()));
    }
    Ok((words, filled))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_and_chunks_read_what_the_bytes_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w");
        let bytes: Vec<u8> = (0..200_003u32).map(|i| (i * 7 % 251) as u8).collect();
        std::fs::write(&path, &bytes).unwrap();
        let mut seen = Vec::new();
        let (words, len) = read_limited_words(&path, 1 << 20, |b| seen = b.to_vec()).unwrap();
        assert_eq!((len, seen.as_slice()), (bytes.len(), bytes.as_slice()));
        let mut padded = bytes.clone();
        padded.resize(words.len() * 4, 0);
        let want: Vec<u32> = padded.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        assert_eq!(words.iter().map(|w| w.to_bits()).collect::<Vec<_>>(), want);
        let mut streamed = Vec::new();
        assert_eq!(read_limited_chunks(&path, 1 << 20, |c| streamed.extend_from_slice(c)).unwrap(), bytes.len() as u64);
        assert_eq!(streamed, bytes);
        assert!(read_limited_words(&path, 1000, |_| {}).unwrap_err().to_string().contains("above the limit"));
        assert!(read_limited_chunks(dir.path(), 1000, |_| {}).unwrap_err().to_string().contains("not a regular file"));
    }

    #[test]
    fn reads_small_regular_files_and_refuses_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        std::fs::write(&path, b"12345").unwrap();
        assert_eq!(read_limited(&path, 5).unwrap(), b"12345");
        assert!(read_limited(&path, 4).unwrap_err().to_string().contains("above the limit of 4"));
        assert!(read_limited(dir.path(), 5).unwrap_err().to_string().contains("not a regular file"));
        assert!(read_limited(&dir.path().join("missing"), 5).unwrap_err().to_string().contains("cannot read"));
        #[cfg(unix)]
        {
            let fifo = dir.path().join("fifo");
            let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
            // SAFETY: mkfifo(3) on a NUL-terminated path; it touches no memory of ours.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            assert!(read_limited(&fifo, 5).unwrap_err().to_string().contains("not a regular file"));
            assert!(read_limited(Path::new("/dev/zero"), 5).unwrap_err().to_string().contains("not a regular file"));
        }
    }
}
