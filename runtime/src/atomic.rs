//! Atomic file writes: a temporary file in the destination's folder, synced, then renamed over the
//! destination, so a reader sees either the old file or the whole new one, never a torn write.
//!
//! The temporary file of `DIR/NAME` is `DIR/.NAME.<random>.tmp`. A process killed mid-write
//! leaves it behind; a writer that holds the destination's lock (the gallery's, say) removes
//! such leftovers with [`remove_stale_temporaries`].

use std::io::Write;
use std::path::{Path, PathBuf};

fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// The prefix of `path`'s temporary files: `.NAME.`.
fn temporary_prefix(path: &Path) -> String {
    format!(".{}.", path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default())
}

/// Writes `bytes` to `path` atomically. On error the destination is left as it was.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = folder_of(path);
    let mut tmp = tempfile::Builder::new()
        .prefix(&temporary_prefix(path))
        .rand_bytes(RANDOM_LETTERS)
        .suffix(".tmp")
        .tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    // Temporary files are private (0600); the result is an ordinary file, readable by all.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file().set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// Letters of the random part of a temporary file's name (tempfile's default).
const RANDOM_LETTERS: usize = 6;

/// Removes the temporary files that writes of `path` left behind when their process died, and
/// returns them: `.NAME.` then exactly the random letters then `.tmp`, so the temporaries of
/// another file whose name starts like this one's (`NAME.old`) are never touched. Only for a
/// caller that excludes every other writer of `path` (holds its lock): otherwise it could
/// remove a write in progress.
pub fn remove_stale_temporaries(path: &Path) -> std::io::Result<Vec<PathBuf>> {
    let prefix = temporary_prefix(path);
    let ours = |name: &str| {
        name.strip_prefix(&prefix)
            .and_then(|rest| rest.strip_suffix(".tmp"))
            .is_some_and(|random| random.len() == RANDOM_LETTERS && random.bytes().all(|b| b.is_ascii_alphanumeric()))
    };
    let mut removed = Vec::new();
    for entry in std::fs::read_dir(folder_of(path))? {
        let entry = entry?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if ours(&name) && entry.file_type()?.is_file() {
            std::fs::remove_file(entry.path())?;
            removed.push(entry.path());
        }
    }
    Ok(removed)
}

/// An exclusive advisory lock on a lock file (`flock` on Linux), held while the value lives and
/// released when it is dropped or its process dies. The lock file is created if missing and
/// stays. The gallery's writers ([`crate::gallery_file::GalleryLock`]) and the trainer's run
/// folders take theirs with it.
#[derive(Debug)]
pub struct FileLock {
    _file: std::fs::File,
}

impl FileLock {
    /// Takes the lock of the file at `path` without waiting: `Ok(None)` while another holder has
    /// it.
    pub fn try_acquire(path: &Path) -> std::io::Result<Option<FileLock>> {
        let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(path)?;
        match file.try_lock() {
            Ok(()) => Ok(Some(FileLock { _file: file })),
            Err(std::fs::TryLockError::WouldBlock) => Ok(None),
            Err(std::fs::TryLockError::Error(e)) => Err(e),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_temporaries_of_one_file_are_removed_and_no_others() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.gallery");
        write_atomically(&path, b"kept").unwrap();
        for stale in [".g.gallery.abc123.tmp", ".g.gallery.XyZ789.tmp"] {
            std::fs::write(dir.path().join(stale), b"torn").unwrap();
        }
        // Another file's temporaries (`g.gallery.old`'s too), the lock, and look-alikes stay.
        for other in [".other.gallery.abc123.tmp", ".g.gallery.old.abc123.tmp", "g.gallery.lock", ".g.gallery.abc"] {
            std::fs::write(dir.path().join(other), b"").unwrap();
        }
        assert_eq!(remove_stale_temporaries(&path).unwrap().len(), 2);
        let mut left: Vec<String> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        left.sort();
        assert_eq!(
            left,
            [".g.gallery.abc", ".g.gallery.old.abc123.tmp", ".other.gallery.abc123.tmp", "g.gallery", "g.gallery.lock"]
        );
    }

    #[test]
    fn a_file_lock_has_one_holder_at_a_time() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.lock");
        let held = FileLock::try_acquire(&path).unwrap().expect("free");
        assert!(FileLock::try_acquire(&path).unwrap().is_none(), "held by the first");
        drop(held);
        assert!(FileLock::try_acquire(&path).unwrap().is_some(), "released on drop");
    }

    #[test]
    fn replaces_the_whole_file_and_leaves_no_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        write_atomically(&path, b"first version, longer").unwrap();
        write_atomically(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        write_atomically(&path, b"kept").unwrap();
        // The destination's folder does not exist: the write fails before touching anything.
        assert!(write_atomically(&dir.path().join("missing").join("x"), b"lost").is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"kept");
    }
}
