//! The gallery file: enrolled support embeddings, saved atomically, versioned and checksummed.
//!
//! A safetensors file with tensors `embeddings F32 [n, H]` and `classes U32 [n]` (index into
//! `labels`), and metadata `format = metaview-gallery`, `format_version` ([`GALLERY_FORMAT_VERSION`]),
//! `model` (the id of the model that made the embeddings: a gallery only works with it),
//! `labels` (JSON list), `sha256` (of the embeddings bytes, then the classes bytes). The adapted
//! head is rebuilt on load with the model's adaptation step.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use sha2::{Digest, Sha256};

use crate::atomic::write_atomically;
use crate::gallery::{Gallery, GalleryError};

pub const GALLERY_FORMAT_VERSION: u32 = 1;
const GALLERY_FORMAT: &str = "metaview-gallery";

/// The host runtime's gallery capacities: 256 support objects, embeddings up to 512 values,
/// 64 labels.
pub type HostGallery = Gallery<256, 512, 64>;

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

/// Writes `gallery` (made with model `model_id`) to `path`, atomically.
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
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| GalleryFileError { path: path.into(), message: e.to_string() })?;
    write_atomically(path, &bytes)
        .map_err(|e| GalleryFileError { path: path.into(), message: format!("cannot write: {e}") })
}

/// Reads the gallery at `path`, checking it was made with model `model_id` (embedding size
/// `dim`), and adapts its head with `step_sizes`.
pub fn load_gallery(
    path: &Path,
    model_id: &str,
    dim: usize,
    step_sizes: &[f32],
) -> Result<Box<HostGallery>, GalleryFileError> {
    let fail = |message: String| GalleryFileError { path: path.to_path_buf(), message };
    let bytes = std::fs::read(path).map_err(|e| fail(format!("cannot read: {e}")))?;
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
    let mut gallery = Box::new(HostGallery::new(dim));
    for (i, &c) in class_of.iter().enumerate() {
        let label =
            labels.get(c).ok_or_else(|| fail(format!("object {i} has class {c} of {} labels", labels.len())))?;
        gallery.enroll(label, &values[i * dim..(i + 1) * dim]).map_err(|e| fail(e.to_string()))?;
        // Labels are created in first-enrollment order, which is the saved class order.
        if gallery.objects()[i].class != c {
            return Err(fail(format!("object {i}: classes are not in first-enrollment order")));
        }
    }
    if !gallery.is_empty() {
        gallery.adapt(step_sizes).map_err(|e: GalleryError| fail(e.to_string()))?;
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
    fn checksummed_but_malformed_galleries_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.gallery");
        crafted(&path, &[0.5, 0.25, 1.0, 0.0], vec![2, 2], &[0, 1], vec![2]);
        assert_eq!(load_gallery(&path, "m", 2, &[0.1]).unwrap().len(), 2);
        // `classes` not 1-D: [1, 2] holds two classes for one embedding row, and used to index
        // past the embeddings.
        crafted(&path, &[0.5, 0.25], vec![1, 2], &[0, 1], vec![1, 2]);
        let e = load_gallery(&path, "m", 2, &[0.1]).unwrap_err().to_string();
        assert!(e.contains("`classes` should be U32 [n]"), "{e}");
        // NaN or infinite embeddings, checksummed.
        for bad in [f32::NAN, f32::INFINITY] {
            crafted(&path, &[0.5, bad, 1.0, 0.0], vec![2, 2], &[0, 1], vec![2]);
            let e = load_gallery(&path, "m", 2, &[0.1]).unwrap_err().to_string();
            assert!(e.contains("NaN or infinite"), "{e}");
        }
    }
}
