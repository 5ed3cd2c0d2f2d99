//! Helpers shared by the fuzz targets (each target includes this file as `mod common`).
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A temporary folder for this fuzzing process, created once: `$TMPDIR/metaview-fuzz-<pid>`.
/// libFuzzer ends the process with `exit`, so no destructor removes it: instead each process
/// first removes the folders of processes that are gone (fork mode starts many).
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let tmp = std::env::temp_dir();
        if let Ok(entries) = std::fs::read_dir(&tmp) {
            for entry in entries.flatten() {
                let name = entry.file_name();
                let Some(pid) = name.to_str().and_then(|n| n.strip_prefix("metaview-fuzz-")) else { continue };
                if pid.parse::<u32>().is_ok() && !Path::new("/proc").join(pid).exists() {
                    let _ = std::fs::remove_dir_all(entry.path());
                }
            }
        }
        let dir = tmp.join(format!("metaview-fuzz-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        dir
    })
}

/// Writes `bytes` to `name` inside the scratch folder (replacing it) and returns the path.
pub fn write_scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let path = scratch().join(name);
    std::fs::write(&path, bytes).expect("write scratch file");
    path
}

/// The workspace root (fuzz/..), for the real model folder.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("fuzz/ has a parent").to_path_buf()
}

/// A reader that hands out the input in chunks of fuzz-chosen sizes and now and then fails with
/// `Interrupted`, as pipes do: exercises the loops around `fill_buf` / `read_exact`.
pub struct Chunked<'a> {
    data: &'a [u8],
    at: usize,
    sizes: &'a [u8],
    turn: usize,
    interrupted: bool,
}

impl<'a> Chunked<'a> {
    pub fn new(data: &'a [u8], sizes: &'a [u8]) -> Self {
        Chunked { data, at: 0, sizes, turn: 0, interrupted: false }
    }
}

impl Read for Chunked<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let s = if self.sizes.is_empty() { 255 } else { self.sizes[self.turn % self.sizes.len()] };
        self.turn += 1;
        // Never twice in a row, so every reader makes progress.
        if s == 0 && !self.interrupted {
            self.interrupted = true;
            return Err(std::io::Error::new(std::io::ErrorKind::Interrupted, "fuzz: interrupted"));
        }
        self.interrupted = false;
        let n = (s.max(1) as usize).min(buf.len()).min(self.data.len() - self.at);
        buf[..n].copy_from_slice(&self.data[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
}

/// A buffered reader over `data`: either the data itself (one `fill_buf` returns everything) or,
/// when `mode` is odd, a small `BufReader` (capacity from `mode`) over [`Chunked`] reads.
pub fn reader<'a>(data: &'a [u8], mode: u8, sizes: &'a [u8]) -> Box<dyn BufRead + 'a> {
    if mode % 2 == 0 {
        Box::new(std::io::Cursor::new(data))
    } else {
        let capacity = 1 + (mode as usize >> 1) * 16;
        Box::new(BufReader::with_capacity(capacity, Chunked::new(data, sizes)))
    }
}
