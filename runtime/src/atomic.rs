//! The output module: every file this project writes goes through [`write_atomically`], and
//! every command checks its outputs with [`check_writable`] before it does the slow part (a
//! camera walk, an evaluation).
//!
//! A write is atomic: a temporary file in the destination's folder, synced, then renamed over
//! the destination, so a reader sees either the old file or the whole new one, never a torn
//! write. The destination is resolved first ([`resolve`]):
//! - a symlink is followed, and its target is replaced, in the target's own folder; the link
//!   stays a link;
//! - an existing target that is not a regular file (a directory, a device such as `/dev/null`, a
//!   FIFO, a socket) is refused, and nothing is written;
//! - the target's permissions (a 0600 gallery stays 0600) and, where the process may, its owner
//!   are kept; a new file is 0644.
//!
//! Every failure, EFBIG (a file-size limit: the binaries ignore SIGXFSZ, see
//! [`crate::process`]) and ENOSPC included, is an error with no temporary file left.
//!
//! The temporary file of `DIR/NAME` is `DIR/.NAME.<random>.tmp`. A process killed mid-write
//! leaves it behind (a signal that we catch does not: the temporary is registered with
//! [`crate::process::guard_temporary`]); a writer that holds the destination's lock (the
//! gallery's, say) removes such leftovers with [`remove_stale_temporaries`].

use std::io::{Error, ErrorKind, Write};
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

/// Symlinks followed before a destination is refused as a loop.
const MAX_LINKS: usize = 40;

/// Where a write of a path lands.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Destination {
    /// The file that is replaced or created: the path itself, or where its symlinks lead.
    pub file: PathBuf,
    /// The existing file's permission bits and owner, kept by the write; `None` for a new file.
    pub existing: Option<(u32, u32, u32)>,
}

/// Resolves `path` for writing: follows symlinks (a dangling one names the file to create), and
/// refuses an existing target that is not a regular file.
pub fn resolve(path: &Path) -> std::io::Result<Destination> {
    let mut file = path.to_path_buf();
    for _ in 0..MAX_LINKS {
        let meta = match std::fs::symlink_metadata(&file) {
            Ok(m) => m,
            Err(e) if e.kind() == ErrorKind::NotFound => return Ok(Destination { file, existing: None }),
            Err(e) => return Err(e),
        };
        let kind = meta.file_type();
        if kind.is_symlink() {
            let target = std::fs::read_link(&file)?;
            file = folder_of(&file).join(target);
            continue;
        }
        if !kind.is_file() {
            let what = describe(&kind);
            let whose =
                if file == path { String::new() } else { format!(" (where the link leads, {})", file.display()) };
            return Err(Error::new(
                ErrorKind::InvalidInput,
                format!("is {what}{whose}, not a regular file; refusing to replace it"),
            ));
        }
        use std::os::unix::fs::MetadataExt;
        return Ok(Destination { file, existing: Some((meta.mode() & 0o7777, meta.uid(), meta.gid())) });
    }
    Err(Error::new(ErrorKind::InvalidInput, format!("more than {MAX_LINKS} symlinks deep (a loop?)")))
}

fn describe(kind: &std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if kind.is_dir() {
        "a directory"
    } else if kind.is_char_device() {
        "a character device"
    } else if kind.is_block_device() {
        "a block device"
    } else if kind.is_fifo() {
        "a FIFO"
    } else if kind.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// A write error in words a user acts on (EFBIG and ENOSPC spelled out), with the step that
/// failed where it is not the write itself.
fn failed(doing: Option<&str>, folder: &Path, e: Error) -> Error {
    let reason = match e.kind() {
        ErrorKind::FileTooLarge => "the file would exceed the process's file-size limit (ulimit -f)".to_string(),
        ErrorKind::StorageFull => "no space left on the device".to_string(),
        // tempfile appends ` at path "<the temporary>"` to the system's error: the temporary
        // is an implementation detail, the folder is named instead.
        _ => {
            let text = e.to_string();
            text.split(" at path \"").next().unwrap_or(&text).to_string()
        }
    };
    match doing {
        Some(doing) => Error::new(e.kind(), format!("{doing} in {}: {reason}", folder.display())),
        None => Error::new(e.kind(), reason),
    }
}

/// Checks, before the slow part of a command, that `path` can be written: it resolves
/// ([`resolve`]) and its folder takes a new file (exists, is writable, is not full of inodes).
pub fn check_writable(path: &Path) -> std::io::Result<()> {
    let dest = resolve(path)?;
    let dir = folder_of(&dest.file);
    // The probe is made without the destination's lock, so a writer that holds it may already
    // have removed it as a stale temporary: the folder took the file, which is all this checks.
    match temporary_beside(&dest.file)?.close() {
        Err(e) if e.kind() != ErrorKind::NotFound => Err(failed(Some("cannot remove a test file"), dir, e)),
        _ => Ok(()),
    }
}

/// A new temporary file `.NAME.<random>.tmp` beside `file`, removed when dropped.
fn temporary_beside(file: &Path) -> std::io::Result<tempfile::NamedTempFile> {
    let dir = folder_of(file);
    tempfile::Builder::new()
        .prefix(&temporary_prefix(file))
        .rand_bytes(RANDOM_LETTERS)
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| failed(Some("cannot create a file"), dir, e))
}

/// Writes `bytes` to `path` atomically (see the module's documentation). On error the
/// destination is left as it was and no temporary file is left.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dest = resolve(path)?;
    let dir = folder_of(&dest.file);
    let tmp = temporary_beside(&dest.file)?;
    let _guard = crate::process::guard_temporary(tmp.path());
    // On any error below, dropping `tmp` removes the temporary file.
    let mut tmp = tmp;
    tmp.as_file_mut().write_all(bytes).map_err(|e| failed(None, dir, e))?;
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = dest.existing.map_or(0o644, |(mode, _, _)| mode);
        tmp.as_file().set_permissions(std::fs::Permissions::from_mode(mode)).map_err(|e| failed(None, dir, e))?;
        if let Some((_, uid, gid)) = dest.existing {
            // Only root may give a file away; anyone else keeps owning what they write.
            let _ = std::os::unix::fs::fchown(tmp.as_file(), Some(uid), Some(gid));
        }
    }
    tmp.as_file().sync_all().map_err(|e| failed(None, dir, e))?;
    tmp.persist(&dest.file).map_err(|e| failed(None, dir, e.error))?;
    // The rename is durable once the folder is synced; a folder that cannot be opened for it
    // (some file systems) still has the new file.
    if let Ok(folder) = std::fs::File::open(dir) {
        let _ = folder.sync_all();
    }
    Ok(())
}

/// A new version of the folder `dest` (a model folder), written whole in a temporary folder
/// beside it, checked there by the caller, then swapped in with one rename: a reader, or a
/// process killed at any moment, sees the old folder or the new one, never a mix. Dropped
/// without [`FolderWrite::commit`], it removes the temporary folder and `dest` is as it was.
pub struct FolderWrite {
    tmp: Option<tempfile::TempDir>,
    dest: PathBuf,
    _guard: crate::process::TemporaryGuard,
}

impl FolderWrite {
    /// Begins a new version of `dest` (a symlink is followed; an existing `dest` must be a
    /// folder): the temporary folder starts with a copy of every regular file of `dest` except
    /// those named in `fresh`, which the new version writes anew or leaves out. A subfolder of
    /// `dest` is refused (a model folder has none).
    pub fn begin(dest: &Path, fresh: &[&str]) -> std::io::Result<FolderWrite> {
        let dest = match std::fs::canonicalize(dest) {
            Ok(real) => real,
            Err(e) if e.kind() == ErrorKind::NotFound => dest.to_path_buf(),
            Err(e) => return Err(e),
        };
        let parent = folder_of(&dest);
        let tmp = tempfile::Builder::new()
            .prefix(&temporary_prefix(&dest))
            .rand_bytes(RANDOM_LETTERS)
            .suffix(".tmp")
            .tempdir_in(parent)
            .map_err(|e| failed(Some("cannot create a folder"), parent, e))?;
        let guard = crate::process::guard_temporary(tmp.path());
        match std::fs::symlink_metadata(&dest) {
            Err(e) if e.kind() == ErrorKind::NotFound => {}
            Err(e) => return Err(e),
            Ok(meta) if !meta.is_dir() => {
                return Err(Error::new(ErrorKind::InvalidInput, "exists and is not a folder; refusing to replace it"))
            }
            Ok(_) => {
                for entry in std::fs::read_dir(&dest)? {
                    let entry = entry?;
                    let name = entry.file_name();
                    if fresh.iter().any(|f| std::ffi::OsStr::new(f) == name) {
                        continue;
                    }
                    let kind = entry.file_type()?;
                    if kind.is_dir() {
                        let message =
                            format!("holds a folder, {}; a model folder holds only files", name.to_string_lossy());
                        return Err(Error::new(ErrorKind::InvalidInput, message));
                    }
                    if kind.is_file() {
                        std::fs::copy(entry.path(), tmp.path().join(&name))?;
                    }
                }
            }
        }
        Ok(FolderWrite { tmp: Some(tmp), dest, _guard: guard })
    }

    /// The temporary folder: the new version, to check before [`FolderWrite::commit`].
    pub fn path(&self) -> &Path {
        self.tmp.as_ref().map(|t| t.path()).unwrap_or(&self.dest)
    }

    /// Writes the file `name` of the new version.
    pub fn write(&self, name: &str, bytes: &[u8]) -> std::io::Result<()> {
        let dir = self.path();
        let mut file =
            std::fs::File::create(dir.join(name)).map_err(|e| failed(Some("cannot create a file"), dir, e))?;
        file.write_all(bytes).map_err(|e| failed(None, dir, e))?;
        file.sync_all().map_err(|e| failed(None, dir, e))
    }

    /// Swaps the new version in: one rename where `dest` did not exist, else an atomic exchange
    /// of the two folders (Linux `renameat2(RENAME_EXCHANGE)`), after which the old version is
    /// removed. Where the file system cannot exchange, the old folder is renamed aside first:
    /// a kill between the two renames leaves it beside `dest` as `.NAME.<random>.old`.
    pub fn commit(mut self) -> std::io::Result<()> {
        let tmp = self.tmp.take().ok_or_else(|| Error::other("this new folder version was already committed"))?;
        let parent = folder_of(&self.dest).to_path_buf();
        if let Ok(folder) = std::fs::File::open(tmp.path()) {
            let _ = folder.sync_all();
        }
        let staged = tmp.keep();
        let result = if std::fs::symlink_metadata(&self.dest).is_err() {
            std::fs::rename(&staged, &self.dest)
        } else {
            exchange(&staged, &self.dest).and_then(|()| std::fs::remove_dir_all(&staged))
        };
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&staged);
        }
        if let Ok(folder) = std::fs::File::open(&parent) {
            let _ = folder.sync_all();
        }
        result.map_err(|e| failed(Some("cannot swap the new folder in"), &parent, e))
    }
}

/// Exchanges the folders `a` and `b` atomically, or (where the file system cannot) by renaming
/// `b` aside first.
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c =
        |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes()).map_err(|e| Error::new(ErrorKind::InvalidInput, e));
    let (ca, cb) = (c(a)?, c(b)?);
    // SAFETY: both are NUL-terminated paths that live across the call; AT_FDCWD resolves them
    // as open(2) would.
    let done =
        unsafe { libc::renameat2(libc::AT_FDCWD, ca.as_ptr(), libc::AT_FDCWD, cb.as_ptr(), libc::RENAME_EXCHANGE) };
    if done == 0 {
        return Ok(());
    }
    let e = Error::last_os_error();
    if !matches!(e.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP)) {
        return Err(e);
    }
    let aside = folder_of(b).join(format!("{}old", temporary_prefix(b)));
    std::fs::rename(b, &aside)?;
    std::fs::rename(a, b)?;
    std::fs::rename(&aside, a)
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
            // Gone already: another process's probe (`check_writable`), removed by its owner.
            match std::fs::remove_file(entry.path()) {
                Err(e) if e.kind() == ErrorKind::NotFound => continue,
                other => other?,
            }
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
    fn a_symlink_is_written_through_and_stays_a_link() {
        let dir = tempfile::tempdir().unwrap();
        let real = dir.path().join("real").join("g.gallery");
        std::fs::create_dir(real.parent().unwrap()).unwrap();
        std::fs::write(&real, b"old").unwrap();
        let link = dir.path().join("link.gallery");
        std::os::unix::fs::symlink("real/g.gallery", &link).unwrap();
        write_atomically(&link, b"new").unwrap();
        assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
        assert_eq!(std::fs::read(&real).unwrap(), b"new");
        // The temporary was made beside the target, and is gone.
        assert_eq!(std::fs::read_dir(real.parent().unwrap()).unwrap().count(), 1);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
        // A dangling link names the file to create.
        let dangling = dir.path().join("dangling");
        std::os::unix::fs::symlink("real/new.bin", &dangling).unwrap();
        write_atomically(&dangling, b"made").unwrap();
        assert_eq!(std::fs::read(dir.path().join("real/new.bin")).unwrap(), b"made");
        // A loop is refused.
        let a = dir.path().join("a");
        std::os::unix::fs::symlink("b", &a).unwrap();
        std::os::unix::fs::symlink("a", dir.path().join("b")).unwrap();
        assert!(write_atomically(&a, b"x").unwrap_err().to_string().contains("symlinks deep"));
    }

    #[test]
    fn only_regular_files_are_replaced() {
        use std::os::unix::fs::FileTypeExt;
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: mkfifo reads a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        let folder = dir.path().join("folder");
        std::fs::create_dir(&folder).unwrap();
        let link_to_fifo = dir.path().join("to-fifo");
        std::os::unix::fs::symlink(&fifo, &link_to_fifo).unwrap();
        for (path, what) in
            [(&fifo, "is a FIFO"), (&folder, "is a directory"), (&link_to_fifo, "is a FIFO (where the link leads")]
        {
            let e = write_atomically(path, b"x").unwrap_err();
            assert!(e.to_string().starts_with(what), "{e}");
            assert!(check_writable(path).is_err());
        }
        assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
        assert!(std::fs::symlink_metadata(&folder).unwrap().is_dir());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3, "no temporary file is left");
        // A device node is refused by resolution alone (nothing is written to find out).
        assert!(resolve(Path::new("/dev/null")).unwrap_err().to_string().starts_with("is a character device"));
    }

    #[test]
    fn the_mode_is_kept_and_a_new_file_is_0644() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("private.gallery");
        write_atomically(&path, b"one").unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o7777, 0o644);
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        write_atomically(&path, b"two").unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o7777, 0o600);
    }

    #[test]
    fn a_folder_that_cannot_take_a_file_is_found_before_writing() {
        let dir = tempfile::tempdir().unwrap();
        check_writable(&dir.path().join("new.bin")).unwrap();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "the probe leaves nothing");
        let e = check_writable(&dir.path().join("missing").join("x")).unwrap_err();
        assert!(e.to_string().starts_with("cannot create a file in"), "{e}");
        assert!(e.to_string().ends_with("No such file or directory (os error 2)"), "{e}");
    }

    #[test]
    fn a_folder_is_replaced_whole_or_left_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("model");
        // A new folder.
        let w = FolderWrite::begin(&model, &["a", "b"]).unwrap();
        w.write("a", b"a1").unwrap();
        w.write("b", b"b1").unwrap();
        w.commit().unwrap();
        std::fs::write(model.join("README.md"), b"kept").unwrap();
        // An abandoned version (an error before the commit) leaves the folder as it was.
        let w = FolderWrite::begin(&model, &["a", "b"]).unwrap();
        w.write("a", b"a2").unwrap();
        let staged = w.path().to_path_buf();
        drop(w);
        assert!(!staged.exists());
        assert_eq!(std::fs::read(model.join("a")).unwrap(), b"a1");
        // A committed version: `b` (fresh, not written) is gone, the README is kept.
        let w = FolderWrite::begin(&model, &["a", "b"]).unwrap();
        w.write("a", b"a3").unwrap();
        w.commit().unwrap();
        let mut names: Vec<String> =
            std::fs::read_dir(&model).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        names.sort();
        assert_eq!(names, ["README.md", "a"]);
        assert_eq!(std::fs::read(model.join("a")).unwrap(), b"a3");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary or old folder is left");
        // A file where the folder should be is refused, untouched.
        let file = dir.path().join("file");
        std::fs::write(&file, b"x").unwrap();
        assert!(FolderWrite::begin(&file, &[]).is_err());
        assert_eq!(std::fs::read(&file).unwrap(), b"x");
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
