//! The gallery file: enrolled support embeddings, saved atomically, versioned and checksummed.
//!
//! A safetensors file with tensors `embeddings F32 [n, H]` and `classes U32 [n]` (index into
//! `labels`), and metadata `format = metaview-gallery`, `format_version` ([`GALLERY_FORMAT_VERSION`]),
//! `model` (the id of the model that made the embeddings: a gallery only works with it),
//! `labels` (JSON list), `sha256` (of the embeddings bytes, then the classes bytes). The adapted
//! head is rebuilt on load with the model's adaptation step.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use sha2::{Digest, Sha256};

use crate::atomic::{remove_stale_temporaries, write_atomically, FileLock};
use crate::limits::{read_limited, MAX_GALLERY_BYTES};
use metaview_core::gallery::{Gallery, GalleryError, Head};

pub const GALLERY_FORMAT_VERSION: u32 = 1;
const GALLERY_FORMAT: &str = "metaview-gallery";

/// Longest embedding the host gallery holds (and so the largest `hidden` a manifest may have).
pub const MAX_EMBEDDING: usize = 512;

/// The host runtime's gallery capacities: 256 support objects, embeddings up to
/// [`MAX_EMBEDDING`] values, 64 labels.
pub type HostGallery = Gallery<256, MAX_EMBEDDING, 64>;

/// An empty [`HostGallery`] of `dim`-value embeddings, built in place on the heap. The gallery is
/// about 770 KB: `Box::new(HostGallery::new(dim))` builds it on the stack first, and that stack
/// stays resident for the life of the process.
pub fn new_gallery(dim: usize) -> Box<HostGallery> {
    let mut slot = Box::<HostGallery>::new_uninit();
    slot.write(HostGallery::new(dim));
    // SAFETY: the slot was written just above.
    unsafe { slot.assume_init() }
}

/// A gallery file that cannot be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct GalleryFileError {
    pub path: PathBuf,
    pub message: String,
}

fn checksum(embeddings: &[u8], classes: &[u8]) -> String {
    let mut h = Sha256::new();
    h.update(embeddings);
    h.update(classes);
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The advisory lock of a gallery's writers: an exclusive `flock` on `<gallery>.lock` beside it
/// (the gallery itself is replaced by each write, so it cannot carry the lock). A writer takes
/// it before it reads the gallery and holds it until the new one is in place, so overlapping
/// `enroll --add` and `gallery remove` runs are serialised and none of their changes is lost.
/// Readers need no lock: they see the old file or the new one. Taking the lock also removes the
/// temporary files that writers killed mid-write left beside the gallery. The lock file stays.
#[derive(Debug)]
pub struct GalleryLock {
    _lock: FileLock,
}

impl GalleryLock {
    /// Takes the lock of the gallery at `path`, waiting up to `wait` for another writer to finish
    /// (saying so on stderr once); after that, an error that names the lock file.
    pub fn acquire(path: &Path, wait: std::time::Duration) -> Result<GalleryLock, GalleryFileError> {
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(".lock");
        let lock_path = path.with_file_name(name);
        let fail = |message: String| GalleryFileError { path: lock_path.clone(), message };
        let started = std::time::Instant::now();
        let mut said = false;
        let lock = loop {
            let taken = FileLock::try_acquire(&lock_path).map_err(|e| fail(format!("cannot lock: {e}")))?;
            if let Some(lock) = taken {
                break lock;
            }
            if started.elapsed() >= wait {
                return Err(fail(format!(
                    "another process has been writing the gallery for over {wait:?}; try again when it is done"
                )));
            }
            if !said {
                eprintln!("waiting for another process writing {}", path.display());
                said = true;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        };
        remove_stale_temporaries(path).map_err(|e| GalleryFileError {
            path: path.to_path_buf(),
            message: format!("cannot remove the temporary files of an interrupted write: {e}"),
        })?;
        Ok(GalleryLock { _lock: lock })
    }
}

/// Why the just-written safetensors header could not be put in key order.
#[derive(Debug, thiserror::Error)]
enum HeaderError {
    #[error("no header")]
    Missing,
    #[error("a short header")]
    Short,
    #[error("{0}")]
    Json(serde_json::Error),
    #[error("the sorted header takes {sorted} bytes, not {end}")]
    Size { sorted: usize, end: usize },
}

/// Rewrites a safetensors header that `safetensors::serialize` just wrote with its keys in sorted
/// order (the metadata map comes out in hash order, which differs from run to run), so the same
/// gallery is always the same bytes. The same keys and values take the same bytes in any order,
/// so the header's length and every offset stay as they are.
fn sort_header(bytes: &mut [u8]) -> Result<(), HeaderError> {
    type Header = BTreeMap<String, serde_json::Value>;
    let n =
        bytes.get(..8).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes).ok_or(HeaderError::Missing)? as usize;
    let header = bytes.get(8..8usize.saturating_add(n)).ok_or(HeaderError::Short)?;
    let end = header.iter().rposition(|&b| b != b' ').map_or(0, |i| i + 1);
    let mut value: Header = serde_json::from_slice(&header[..end]).map_err(HeaderError::Json)?;
    if let Some(meta) = value.remove("__metadata__") {
        let meta: BTreeMap<String, String> = serde_json::from_value(meta).map_err(HeaderError::Json)?;
        value.insert("__metadata__".into(), serde_json::to_value(meta).map_err(HeaderError::Json)?);
    }
    let sorted = serde_json::to_vec(&value).map_err(HeaderError::Json)?;
    if sorted.len() != end {
        return Err(HeaderError::Size { sorted: sorted.len(), end });
    }
    bytes[8..8 + end].copy_from_slice(&sorted);
    Ok(())
}

/// Writes `gallery` (made with model `model_id`) to `path`, atomically: the same gallery gives
/// the same bytes.
pub fn save_gallery(gallery: &HostGallery, model_id: &str, path: &Path) -> Result<(), GalleryFileError> {
    let d = gallery.dim();
    let embeddings: Vec<u8> =
        gallery.objects().iter().flat_map(|o| o.embedding[..d].iter().flat_map(|v| v.to_le_bytes())).collect();
    let classes: Vec<u8> = gallery.objects().iter().flat_map(|o| (o.class as u32).to_le_bytes()).collect();
    let n = gallery.len();
    let labels: Vec<&str> = gallery.labels().iter().map(|l| l.as_str()).collect();
    let metadata = HashMap::from([
        ("format".to_string(), GALLERY_FORMAT.to_string()),
        ("format_version".to_string(), GALLERY_FORMAT_VERSION.to_string()),
        ("model".to_string(), model_id.to_string()),
        ("labels".to_string(), serde_json::to_string(&labels).expect("strings serialise")),
        ("sha256".to_string(), checksum(&embeddings, &classes)),
    ]);
    let views = [
        ("classes", TensorView::new(Dtype::U32, vec![n], &classes).expect("shape matches")),
        ("embeddings", TensorView::new(Dtype::F32, vec![n, d], &embeddings).expect("shape matches")),
    ];
    let mut bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| GalleryFileError { path: path.into(), message: e.to_string() })?;
    sort_header(&mut bytes).map_err(|e| GalleryFileError { path: path.into(), message: e.to_string() })?;
    write_atomically(path, &bytes)
        .map_err(|e| GalleryFileError { path: path.into(), message: format!("cannot write: {e}") })
}

/// Reads the gallery at `path`, checking it was made with model `model_id` (embedding size
/// `dim`), and adapts its head by `head`.
pub fn load_gallery(
    path: &Path,
    model_id: &str,
    dim: usize,
    head: Head<'_>,
) -> Result<Box<HostGallery>, GalleryFileError> {
    let fail = |message: String| GalleryFileError { path: path.to_path_buf(), message };
    let bytes = read_limited(path, MAX_GALLERY_BYTES).map_err(|e| fail(e.to_string()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| fail(format!("not a readable gallery (truncated or corrupt?): {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let entry = |key: &str| meta.get(key).cloned().ok_or_else(|| fail(format!("not a MetaView gallery (no `{key}`)")));
    if entry("format")? != GALLERY_FORMAT {
        return Err(fail("not a MetaView gallery".into()));
    }
    let version = entry("format_version")?;
    if version != GALLERY_FORMAT_VERSION.to_string() {
        return Err(fail(format!(
            "gallery format version {version} is not supported (this build reads {GALLERY_FORMAT_VERSION})"
        )));
    }
    let made_with = entry("model")?;
    if made_with != model_id {
        let short = |id: &str| id.chars().take(12).collect::<String>();
        return Err(fail(format!(
            "made with another model ({}...), not this one ({}...): enroll the objects again",
            short(&made_with),
            short(model_id)
        )));
    }
    let labels: Vec<String> =
        serde_json::from_str(&entry("labels")?).map_err(|e| fail(format!("bad `labels`: {e}")))?;
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| fail(format!("corrupt: {e}")))?;
    let embeddings = tensors.tensor("embeddings").map_err(|_| fail("lacks `embeddings`".into()))?;
    let classes = tensors.tensor("classes").map_err(|_| fail("lacks `classes`".into()))?;
    let expected = entry("sha256")?;
    let actual = checksum(embeddings.data(), classes.data());
    if expected != actual {
        return Err(fail(format!("checksum mismatch: metadata says {expected}, contents hash to {actual} (corrupt?)")));
    }
    let n = classes.shape().first().copied().unwrap_or(0);
    if classes.dtype() != Dtype::U32 || classes.shape() != [n] {
        return Err(fail(format!("`classes` should be U32 [n], found {:?} {:?}", classes.dtype(), classes.shape())));
    }
    if embeddings.dtype() != Dtype::F32 || embeddings.shape() != [n, dim] {
        return Err(fail(format!(
            "`embeddings` should be F32 [{n}, {dim}], found {:?} {:?}",
            embeddings.dtype(),
            embeddings.shape()
        )));
    }
    let values: Vec<f32> =
        embeddings.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let class_of: Vec<usize> =
        classes.data().chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize).collect();
    let mut gallery = new_gallery(dim);
    for (i, &c) in class_of.iter().enumerate() {
        let label =
            labels.get(c).ok_or_else(|| fail(format!("object {i} has class {c} of {} labels", labels.len())))?;
        gallery.enroll(label, &values[i * dim..(i + 1) * dim]).map_err(|e| fail(format!("object {i}: {e}")))?;
        // Labels are created in first-enrollment order, which is the saved class order.
        if gallery.objects()[i].class != c {
            return Err(fail(format!("object {i}: classes are not in first-enrollment order")));
        }
    }
    if !gallery.is_empty() {
        gallery.adapt(head).map_err(|e: GalleryError| fail(e.to_string()))?;
    }
    Ok(gallery)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A gallery file with the given tensors and a valid checksum.
    fn crafted(path: &Path, embeddings: &[f32], dims: Vec<usize>, classes: &[u32], class_dims: Vec<usize>) {
        let e: Vec<u8> = embeddings.iter().flat_map(|v| v.to_le_bytes()).collect();
        let c: Vec<u8> = classes.iter().flat_map(|v| v.to_le_bytes()).collect();
        let metadata = HashMap::from([
            ("format".to_string(), GALLERY_FORMAT.to_string()),
            ("format_version".to_string(), GALLERY_FORMAT_VERSION.to_string()),
            ("model".to_string(), "m".to_string()),
            ("labels".to_string(), "[\"a\",\"b\"]".to_string()),
            ("sha256".to_string(), checksum(&e, &c)),
        ]);
        let views = [
            ("classes", TensorView::new(Dtype::U32, class_dims, &c).unwrap()),
            ("embeddings", TensorView::new(Dtype::F32, dims, &e).unwrap()),
        ];
        std::fs::write(path, safetensors::serialize(views, Some(metadata)).unwrap()).unwrap();
    }

    #[test]
    fn the_same_gallery_is_always_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let mut gallery = HostGallery::new(2);
        gallery.enroll("a", &[0.5, 0.25]).unwrap();
        gallery.enroll("b", &[1.0, 0.0]).unwrap();
        gallery.adapt(Head::on_states(&[0.1])).unwrap();
        let first = dir.path().join("first.gallery");
        save_gallery(&gallery, "m", &first).unwrap();
        for _ in 0..5 {
            let again = dir.path().join("again.gallery");
            save_gallery(&gallery, "m", &again).unwrap();
            assert_eq!(std::fs::read(&first).unwrap(), std::fs::read(&again).unwrap());
        }
        assert_eq!(load_gallery(&first, "m", 2, Head::on_states(&[0.1])).unwrap().labels(), gallery.labels());
    }

    #[test]
    fn writers_of_one_gallery_take_turns_and_clear_what_killed_writers_left() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.gallery");
        let stale = dir.path().join(".g.gallery.abc123.tmp");
        std::fs::write(&stale, b"torn").unwrap();
        let held = GalleryLock::acquire(&path, std::time::Duration::ZERO).unwrap();
        assert!(!stale.exists(), "the lock clears temporaries left by a killed writer");
        let e = GalleryLock::acquire(&path, std::time::Duration::from_millis(50)).unwrap_err().to_string();
        assert!(e.contains("g.gallery.lock") && e.contains("another process"), "{e}");
        drop(held);
        assert!(GalleryLock::acquire(&path, std::time::Duration::ZERO).is_ok());
    }

    #[test]
    fn checksummed_but_malformed_galleries_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.gallery");
        crafted(&path, &[0.5, 0.25, 1.0, 0.0], vec![2, 2], &[0, 1], vec![2]);
        assert_eq!(load_gallery(&path, "m", 2, Head::on_states(&[0.1])).unwrap().len(), 2);
        // `classes` not 1-D: [1, 2] holds two classes for one embedding row, and used to index
        // past the embeddings.
        crafted(&path, &[0.5, 0.25], vec![1, 2], &[0, 1], vec![1, 2]);
        let e = load_gallery(&path, "m", 2, Head::on_states(&[0.1])).unwrap_err().to_string();
        assert!(e.contains("`classes` should be U32 [n]"), "{e}");
        // NaN or infinite embeddings, checksummed.
        for bad in [f32::NAN, f32::INFINITY] {
            crafted(&path, &[0.5, bad, 1.0, 0.0], vec![2, 2], &[0, 1], vec![2]);
            let e = load_gallery(&path, "m", 2, Head::on_states(&[0.1])).unwrap_err().to_string();
            assert!(e.contains("NaN or infinite"), "{e}");
        }
    }
}
