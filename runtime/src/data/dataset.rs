//! The packed view-grid dataset: every view of every object, one file, memory-mapped.
//!
//! # File format (version 2)
//! A [safetensors](https://huggingface.co/docs/safetensors) file with two tensors and an optional
//! third:
//! - `views`: `U8 [objects, elevations, azimuths, size, size]`, row-major; pixel `(y, x)` of the
//!   view of object `o` at pose `(e, a)` is `views[o, e, a, y, x]`, 0 = black background.
//! - `labels`: `U32 [objects]`, the class index of each object.
//! - `visibility` (optional, version 2): `U8 [objects, elevations, azimuths]`, how much of the
//!   object shows in each view, in 255ths of its own silhouette (255: nothing hides it), for
//!   renders with scenery that can hide it (`metaview-sim render --occluder-seed`). Ground
//!   truth for analysis only: nothing that recognizes objects reads it.
//!
//! and these metadata entries (all strings, JSON where structured):
//! - `format` = `metaview.view-grid-dataset`, `format_version` = `2` (version 1, the same without
//!   `visibility`, is read too)
//! - `grid_elevations_deg`: JSON array of the grid's elevations; `grid_azimuths`: the azimuth count
//! - `image_size`: the side of every view in pixels
//! - `classes`: JSON array of class names (label `i` is `classes[i]`)
//! - `objects`: JSON array of `{"name", "class", "source"}`, one per object, in tensor order
//! - `provenance`: JSON object of free-form strings (producing command, renderer settings)
//! - `sha256`: hex SHA-256 of the `views` bytes followed by the `labels` bytes (and the
//!   `visibility` bytes, when present)
//!
//! [`ViewGridDataset::open`] maps the file, checks all of the above and the checksum, and then
//! hands out borrowed views without copying.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::atomic::write_atomically;
use metaview_core::geometry::{GridSpec, Pose};

/// Value of the `format` metadata entry.
pub const DATASET_FORMAT: &str = "metaview.view-grid-dataset";
/// The format version this build writes (it reads this one and version 1).
pub const DATASET_FORMAT_VERSION: u32 = 2;
/// A view is hidden when less than this share of its object shows in it
/// ([`ViewGridDataset::hidden`]).
pub const HIDDEN_BELOW: f32 = 0.5;
/// The oldest format version this build reads.
pub const OLDEST_DATASET_FORMAT_VERSION: u32 = 1;

/// One object of a dataset.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectRecord {
    /// Instance name, unique within the dataset (e.g. `Mug/m123`).
    pub name: String,
    /// Index into the dataset's class list.
    pub class: u32,
    /// Where the object came from (mesh path, photo pattern, procedural recipe).
    pub source: String,
}

/// What an augmented copy's name adds to its mesh's (`Mug/m123~aug2` is copy 2 of `Mug/m123`):
/// tasks treat every rendering of one mesh as one object ([`crate::data::episode::Groups`]).
pub const AUGMENTED_COPY_MARK: &str = "~aug";

/// The name of the mesh an object renders: its own name, or an augmented copy's original's.
pub fn original_name(name: &str) -> &str {
    name.split_once(AUGMENTED_COPY_MARK).map_or(name, |(mesh, _)| mesh)
}

/// A dataset file that could not be read or written, naming the file.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct DatasetError {
    pub path: PathBuf,
    pub kind: DatasetErrorKind,
}

/// What is wrong with a dataset file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetErrorKind {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("not a readable safetensors file (truncated or corrupt?): {0}")]
    Container(String),
    #[error("not a MetaView view-grid dataset: {0}")]
    NotADataset(String),
    #[error("format version {found} is not supported (this build reads versions {OLDEST_DATASET_FORMAT_VERSION} to {DATASET_FORMAT_VERSION})")]
    UnsupportedVersion { found: String },
    #[error("metadata entry `{key}` is invalid: {message}")]
    BadMetadata { key: &'static str, message: String },
    #[error("tensor `{name}` should be {expected}, found {found}")]
    BadTensor { name: &'static str, expected: String, found: String },
    #[error("checksum mismatch: metadata says {expected}, contents hash to {actual} (file corrupt?)")]
    Checksum { expected: String, actual: String },
}

/// An object that cannot be added to a [`DatasetBuilder`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BuildError {
    #[error("object `{name}`: {got} view bytes, expected {expected} (elevations x azimuths x size x size)")]
    WrongViewBytes { name: String, got: usize, expected: usize },
    #[error("object `{name}`: class index {class} but the dataset has {classes} classes")]
    UnknownClass { name: String, class: u32, classes: usize },
    #[error("object name `{0}` appears twice")]
    DuplicateName(String),
    #[error("object `{name}`: {got} visibility values, expected {expected} (elevations x azimuths)")]
    WrongVisibilityCount { name: String, got: usize, expected: usize },
    #[error("object `{name}`: every object of a dataset carries visibility, or none does")]
    MixedVisibility { name: String },
}

/// Collects objects in memory and writes them as one dataset file.
#[derive(Debug, Clone)]
pub struct DatasetBuilder {
    grid: GridSpec,
    image_size: usize,
    classes: Vec<String>,
    objects: Vec<ObjectRecord>,
    names: std::collections::HashSet<String>,
    views: Vec<u8>,
    /// `Some` once the first object came with visibility.
    visibility: Option<Vec<u8>>,
    provenance: BTreeMap<String, String>,
}

impl DatasetBuilder {
    /// An empty dataset of `grid` views, each `image_size` x `image_size` pixels.
    pub fn new(grid: GridSpec, image_size: usize, classes: Vec<String>) -> DatasetBuilder {
        DatasetBuilder {
            grid,
            image_size,
            classes,
            objects: Vec::new(),
            names: Default::default(),
            views: Vec::new(),
            visibility: None,
            provenance: BTreeMap::new(),
        }
    }

    /// Bytes of one object's views: `elevations * azimuths * size * size`.
    pub fn object_bytes(&self) -> usize {
        self.grid.view_count() * self.image_size * self.image_size
    }

    /// Adds an object; `views` is `[elevations, azimuths, size, size]` row-major.
    pub fn push(&mut self, object: ObjectRecord, views: &[u8]) -> Result<(), BuildError> {
        if self.visibility.is_some() {
            return Err(BuildError::MixedVisibility { name: object.name });
        }
        self.push_checked(object, views)
    }

    /// Adds an object with how much of it shows in each view: `visibility` is
    /// `[elevations, azimuths]` row-major, in 255ths of its own silhouette. Every object of the
    /// dataset must then come with it.
    pub fn push_with_visibility(
        &mut self,
        object: ObjectRecord,
        views: &[u8],
        visibility: &[u8],
    ) -> Result<(), BuildError> {
        if visibility.len() != self.grid.view_count() {
            return Err(BuildError::WrongVisibilityCount {
                name: object.name,
                got: visibility.len(),
                expected: self.grid.view_count(),
            });
        }
        if self.visibility.is_none() && !self.objects.is_empty() {
            return Err(BuildError::MixedVisibility { name: object.name });
        }
        self.push_checked(object, views)?;
        self.visibility.get_or_insert_with(Vec::new).extend_from_slice(visibility);
        Ok(())
    }

    fn push_checked(&mut self, object: ObjectRecord, views: &[u8]) -> Result<(), BuildError> {
        if views.len() != self.object_bytes() {
            return Err(BuildError::WrongViewBytes {
                name: object.name,
                got: views.len(),
                expected: self.object_bytes(),
            });
        }
        if object.class as usize >= self.classes.len() {
            return Err(BuildError::UnknownClass {
                name: object.name,
                class: object.class,
                classes: self.classes.len(),
            });
        }
        if !self.names.insert(object.name.clone()) {
            return Err(BuildError::DuplicateName(object.name));
        }
        self.objects.push(object);
        self.views.extend_from_slice(views);
        Ok(())
    }

    /// Records a provenance entry (e.g. `command`, `renderer`), stored in the file's metadata.
    pub fn provenance(&mut self, key: impl Into<String>, value: impl Into<String>) {
        self.provenance.insert(key.into(), value.into());
    }

    pub fn len(&self) -> usize {
        self.objects.len()
    }

    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }

    /// Writes the dataset to `path` atomically (temporary file, then rename).
    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let err = |kind| DatasetError { path: path.to_path_buf(), kind };
        let labels: Vec<u8> = self.objects.iter().flat_map(|o| o.class.to_le_bytes()).collect();
        let (e, a, s) = (self.grid.elevation_count(), self.grid.azimuth_count(), self.image_size);
        let views = TensorView::new(Dtype::U8, vec![self.objects.len(), e, a, s, s], &self.views)
            .map_err(|x| err(DatasetErrorKind::Container(x.to_string())))?;
        let label_view = TensorView::new(Dtype::U32, vec![self.objects.len()], &labels)
            .map_err(|x| err(DatasetErrorKind::Container(x.to_string())))?;
        let mut tensors = vec![("views", views), ("labels", label_view)];
        if let Some(visibility) = &self.visibility {
            let view = TensorView::new(Dtype::U8, vec![self.objects.len(), e, a], visibility)
                .map_err(|x| err(DatasetErrorKind::Container(x.to_string())))?;
            tensors.push(("visibility", view));
        }
        let metadata: std::collections::HashMap<String, String> = [
            ("format", DATASET_FORMAT.to_string()),
            ("format_version", DATASET_FORMAT_VERSION.to_string()),
            ("grid_elevations_deg", json(self.grid.elevations_deg())),
            ("grid_azimuths", self.grid.azimuth_count().to_string()),
            ("image_size", self.image_size.to_string()),
            ("classes", json(&self.classes)),
            ("objects", json(&self.objects)),
            ("provenance", json(&self.provenance)),
            ("sha256", content_sha256(&self.views, &labels, self.visibility.as_deref())),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let bytes = safetensors::serialize(tensors, Some(metadata))
            .map_err(|x| err(DatasetErrorKind::Container(x.to_string())))?;
        write_atomically(path, &bytes).map_err(|x| err(DatasetErrorKind::Io(x)))
    }
}

/// Encodes a metadata value; these are lists and maps of strings and numbers, which always encode.
fn json<T: Serialize + ?Sized>(value: &T) -> String {
    serde_json::to_string(value).expect("plain data always encodes as JSON")
}

fn content_sha256(views: &[u8], labels: &[u8], visibility: Option<&[u8]>) -> String {
    let mut hasher = Sha256::new();
    hasher.update(views);
    hasher.update(labels);
    if let Some(visibility) = visibility {
        hasher.update(visibility);
    }
    hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// A dataset file, read whole into memory this process owns, and checked.
#[derive(Debug)]
pub struct ViewGridDataset {
    path: PathBuf,
    /// The file's bytes (owned, never mapped: see [`crate::limits::MAX_DATASET_BYTES`]).
    map: Vec<u8>,
    views_offset: usize,
    grid: GridSpec,
    image_size: usize,
    classes: Vec<String>,
    objects: Vec<ObjectRecord>,
    labels: Vec<u32>,
    visibility: Option<Vec<u8>>,
    objects_by_class: Vec<Vec<usize>>,
    provenance: BTreeMap<String, String>,
}

impl ViewGridDataset {
    /// Reads and validates the dataset at `path`: container, format and version, shapes, metadata,
    /// labels and checksum. Any problem is an error naming the file.
    pub fn open(path: &Path) -> Result<ViewGridDataset, DatasetError> {
        let err = |kind| DatasetError { path: path.to_path_buf(), kind };
        // A FIFO or a device would block or never end: only regular files are read. A file
        // truncated or rewritten while it is read gives a short or changed copy, which the
        // checks below refuse; once read, the copy is this process's own.
        let map = crate::limits::read_limited(path, crate::limits::MAX_DATASET_BYTES)
            .map_err(|e| err(DatasetErrorKind::Io(e.into())))?;
        let parsed = Parsed::read(&map).map_err(err)?;
        Ok(ViewGridDataset {
            path: path.to_path_buf(),
            views_offset: parsed.views_offset,
            grid: parsed.grid,
            image_size: parsed.image_size,
            objects_by_class: (0..parsed.classes.len())
                .map(|c| (0..parsed.labels.len()).filter(|&o| parsed.labels[o] as usize == c).collect())
                .collect(),
            classes: parsed.classes,
            objects: parsed.objects,
            labels: parsed.labels,
            visibility: parsed.visibility,
            provenance: parsed.provenance,
            map,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn grid(&self) -> &GridSpec {
        &self.grid
    }

    /// Side of every view in pixels.
    pub fn image_size(&self) -> usize {
        self.image_size
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.objects.len()
    }

    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }

    pub fn classes(&self) -> &[String] {
        &self.classes
    }

    pub fn objects(&self) -> &[ObjectRecord] {
        &self.objects
    }

    /// Class index of each object.
    pub fn labels(&self) -> &[u32] {
        &self.labels
    }

    /// Indices of the objects of class `class`, in file order (empty for an unknown class).
    pub fn objects_of_class(&self, class: usize) -> &[usize] {
        self.objects_by_class.get(class).map_or(&[], Vec::as_slice)
    }

    pub fn class_index(&self, name: &str) -> Option<usize> {
        self.classes.iter().position(|c| c == name)
    }

    /// Index of the object named `name`.
    pub fn find_object(&self, name: &str) -> Option<usize> {
        self.objects.iter().position(|o| o.name == name)
    }

    pub fn provenance(&self) -> &BTreeMap<String, String> {
        &self.provenance
    }

    fn view_bytes(&self) -> usize {
        self.image_size * self.image_size
    }

    /// All views of object `object`: `[elevations, azimuths, size, size]` row-major.
    ///
    /// Panics if `object >= len()`.
    pub fn object_views(&self, object: usize) -> &[u8] {
        assert!(object < self.len(), "object {object} out of range ({} objects)", self.len());
        let n = self.grid.view_count() * self.view_bytes();
        let start = self.views_offset + object * n;
        &self.map[start..start + n]
    }

    /// Whether the file records how much of each object shows in each view.
    pub fn has_visibility(&self) -> bool {
        self.visibility.is_some()
    }

    /// How much of object `object` shows in its view at `pose`, in [0, 1] (1: nothing hides
    /// it), or `None` when the file does not record it.
    ///
    /// Panics if `object >= len()` or `pose` is not on the grid.
    pub fn visibility(&self, object: usize, pose: Pose) -> Option<f32> {
        assert!(self.grid.contains(pose), "{pose:?} is not on the grid {}", self.grid);
        assert!(object < self.len(), "object {object} out of range ({} objects)", self.len());
        let views = self.grid.view_count();
        self.visibility.as_ref().map(|v| f32::from(v[object * views + self.grid.view_index(pose)]) / 255.0)
    }

    /// Whether object `object`'s view at `pose` is hidden: less than [`HIDDEN_BELOW`] of the
    /// object shows in it; `None` when the file does not record visibility.
    ///
    /// Panics if `object >= len()` or `pose` is not on the grid.
    pub fn hidden(&self, object: usize, pose: Pose) -> Option<bool> {
        self.visibility(object, pose).map(|v| v < HIDDEN_BELOW)
    }

    /// The `size x size` view of object `object` at `pose`.
    ///
    /// Panics if `object >= len()` or `pose` is not on the grid.
    pub fn view(&self, object: usize, pose: Pose) -> &[u8] {
        assert!(self.grid.contains(pose), "{pose:?} is not on the grid {}", self.grid);
        let n = self.view_bytes();
        let start = self.grid.view_index(pose) * n;
        &self.object_views(object)[start..start + n]
    }
}

/// The checked contents of a dataset file's header.
struct Parsed {
    views_offset: usize,
    grid: GridSpec,
    image_size: usize,
    classes: Vec<String>,
    objects: Vec<ObjectRecord>,
    labels: Vec<u32>,
    visibility: Option<Vec<u8>>,
    provenance: BTreeMap<String, String>,
}

impl Parsed {
    fn read(bytes: &[u8]) -> Result<Parsed, DatasetErrorKind> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| DatasetErrorKind::Container(e.to_string()))?;
        let tensors = SafeTensors::deserialize(bytes).map_err(|e| DatasetErrorKind::Container(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let entry =
            |key: &'static str| meta.get(key).ok_or(DatasetErrorKind::BadMetadata { key, message: "missing".into() });
        match meta.get("format") {
            Some(f) if f == DATASET_FORMAT => {}
            Some(f) => return Err(DatasetErrorKind::NotADataset(format!("format is `{f}`"))),
            None => return Err(DatasetErrorKind::NotADataset("no `format` metadata".into())),
        }
        let version = entry("format_version")?;
        let readable = OLDEST_DATASET_FORMAT_VERSION..=DATASET_FORMAT_VERSION;
        if !version.parse::<u32>().is_ok_and(|v| readable.contains(&v)) {
            return Err(DatasetErrorKind::UnsupportedVersion { found: version.clone() });
        }
        fn parse_json<T: serde::de::DeserializeOwned>(key: &'static str, text: &str) -> Result<T, DatasetErrorKind> {
            serde_json::from_str(text).map_err(|e| DatasetErrorKind::BadMetadata { key, message: e.to_string() })
        }
        let elevations: Vec<f32> = parse_json("grid_elevations_deg", entry("grid_elevations_deg")?)?;
        let azimuths: usize = parse_json("grid_azimuths", entry("grid_azimuths")?)?;
        let grid = GridSpec::new(&elevations, azimuths)
            .map_err(|e| DatasetErrorKind::BadMetadata { key: "grid_elevations_deg", message: e.to_string() })?;
        let image_size: usize = parse_json("image_size", entry("image_size")?)?;
        if image_size == 0 {
            return Err(DatasetErrorKind::BadMetadata { key: "image_size", message: "must be positive".into() });
        }
        let classes: Vec<String> = parse_json("classes", entry("classes")?)?;
        let objects: Vec<ObjectRecord> = parse_json("objects", entry("objects")?)?;
        let provenance: BTreeMap<String, String> = match meta.get("provenance") {
            Some(text) => parse_json("provenance", text)?,
            None => BTreeMap::new(),
        };

        let n = objects.len();
        let want_shape = vec![n, grid.elevation_count(), grid.azimuth_count(), image_size, image_size];
        let views = tensors.tensor("views").map_err(|_| DatasetErrorKind::NotADataset("no `views` tensor".into()))?;
        if views.dtype() != Dtype::U8 || views.shape() != want_shape.as_slice() {
            return Err(DatasetErrorKind::BadTensor {
                name: "views",
                expected: format!("U8 {want_shape:?}"),
                found: format!("{:?} {:?}", views.dtype(), views.shape()),
            });
        }
        let labels_view =
            tensors.tensor("labels").map_err(|_| DatasetErrorKind::NotADataset("no `labels` tensor".into()))?;
        if labels_view.dtype() != Dtype::U32 || labels_view.shape() != [n] {
            return Err(DatasetErrorKind::BadTensor {
                name: "labels",
                expected: format!("U32 [{n}]"),
                found: format!("{:?} {:?}", labels_view.dtype(), labels_view.shape()),
            });
        }
        let labels: Vec<u32> =
            labels_view.data().chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        for (o, (object, &label)) in objects.iter().zip(&labels).enumerate() {
            if label as usize >= classes.len() || label != object.class {
                return Err(DatasetErrorKind::BadMetadata {
                    key: "objects",
                    message: format!(
                        "object #{o} `{}` has class {} in metadata and label {label} in the tensor ({} classes)",
                        object.name,
                        object.class,
                        classes.len()
                    ),
                });
            }
        }
        let visibility = match tensors.tensor("visibility") {
            Ok(v) => {
                let want = vec![n, grid.elevation_count(), grid.azimuth_count()];
                if v.dtype() != Dtype::U8 || v.shape() != want.as_slice() || version == "1" {
                    return Err(DatasetErrorKind::BadTensor {
                        name: "visibility",
                        expected: format!("U8 {want:?}, in format version 2"),
                        found: format!("{:?} {:?} in format version {version}", v.dtype(), v.shape()),
                    });
                }
                Some(v.data().to_vec())
            }
            Err(_) => None,
        };
        let expected = entry("sha256")?;
        let actual = content_sha256(views.data(), labels_view.data(), visibility.as_deref());
        if *expected != actual {
            return Err(DatasetErrorKind::Checksum { expected: expected.clone(), actual });
        }
        let views_offset = views.data().as_ptr() as usize - bytes.as_ptr() as usize;
        Ok(Parsed { views_offset, grid, image_size, classes, objects, labels, visibility, provenance })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(dir: &Path) -> (PathBuf, DatasetBuilder) {
        let grid = GridSpec::uniform(2, 3).unwrap();
        let mut b = DatasetBuilder::new(grid, 4, vec!["cup".into(), "lamp".into()]);
        for o in 0..3u8 {
            let views: Vec<u8> = (0..b.object_bytes()).map(|i| (i as u8).wrapping_mul(o + 1)).collect();
            let record = ObjectRecord { name: format!("obj{o}"), class: u32::from(o % 2), source: format!("src{o}") };
            b.push(record, &views).unwrap();
        }
        b.provenance("command", "test");
        (dir.join("d.safetensors"), b)
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let (path, b) = sample(dir.path());
        b.write(&path).unwrap();
        let d = ViewGridDataset::open(&path).unwrap();
        assert_eq!(d.len(), 3);
        assert_eq!(d.grid(), &GridSpec::uniform(2, 3).unwrap());
        assert_eq!(d.image_size(), 4);
        assert_eq!(d.classes(), &["cup".to_string(), "lamp".to_string()]);
        assert_eq!(d.labels(), &[0, 1, 0]);
        assert_eq!(d.objects_of_class(0), &[0, 2]);
        assert_eq!(d.find_object("obj2"), Some(2));
        assert_eq!(d.provenance()["command"], "test");
        let pose = d.grid().pose(1, 2).unwrap();
        let start = d.grid().view_index(pose) * 16;
        let want: Vec<u8> = (start..start + 16).map(|i| (i as u8).wrapping_mul(3)).collect();
        assert_eq!(d.view(2, pose), want.as_slice());
    }

    #[test]
    fn builder_rejects_bad_objects() {
        let dir = tempfile::tempdir().unwrap();
        let (_, mut b) = sample(dir.path());
        let ok = vec![0u8; b.object_bytes()];
        let rec = |name: &str, class| ObjectRecord { name: name.into(), class, source: String::new() };
        assert!(matches!(b.push(rec("x", 0), &ok[1..]), Err(BuildError::WrongViewBytes { .. })));
        assert!(matches!(b.push(rec("x", 2), &ok), Err(BuildError::UnknownClass { .. })));
        assert!(matches!(b.push(rec("obj0", 0), &ok), Err(BuildError::DuplicateName(_))));
    }

    #[test]
    fn truncated_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let (path, b) = sample(dir.path());
        b.write(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [0, 7, 100, bytes.len() - 1] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let e = ViewGridDataset::open(&path).unwrap_err();
            assert!(matches!(e.kind, DatasetErrorKind::Container(_)), "cut {cut}: {e}");
            assert!(e.to_string().contains("d.safetensors"), "{e}");
        }
    }

    #[test]
    fn flipped_pixel_fails_the_checksum() {
        let dir = tempfile::tempdir().unwrap();
        let (path, b) = sample(dir.path());
        b.write(&path).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 20;
        bytes[last] ^= 0x55;
        std::fs::write(&path, &bytes).unwrap();
        let e = ViewGridDataset::open(&path).unwrap_err();
        assert!(matches!(e.kind, DatasetErrorKind::Checksum { .. }), "{e}");
    }

    /// Rewrites the file at `path` with its metadata changed by `edit` (tensors kept).
    fn rewrite_metadata(path: &Path, edit: impl FnOnce(&mut std::collections::HashMap<String, String>)) {
        let bytes = std::fs::read(path).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let mut meta = header.metadata().clone().unwrap();
        edit(&mut meta);
        let tensors = SafeTensors::deserialize(&bytes).unwrap();
        let views: Vec<(String, TensorView)> = tensors.tensors();
        std::fs::write(path, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    }

    #[test]
    fn visibility_round_trips_and_is_covered_by_the_checksum() {
        let dir = tempfile::tempdir().unwrap();
        let grid = GridSpec::uniform(2, 3).unwrap();
        let mut b = DatasetBuilder::new(grid, 4, vec!["cup".into()]);
        let views = vec![7u8; b.object_bytes()];
        let rec = |name: &str| ObjectRecord { name: name.into(), class: 0, source: String::new() };
        b.push_with_visibility(rec("a"), &views, &[255, 0, 128, 255, 255, 1]).unwrap();
        b.push_with_visibility(rec("b"), &views, &[0; 6]).unwrap();
        let path = dir.path().join("v.safetensors");
        b.write(&path).unwrap();
        let d = ViewGridDataset::open(&path).unwrap();
        assert!(d.has_visibility());
        assert_eq!(d.visibility(0, grid.pose(0, 0).unwrap()), Some(1.0));
        assert_eq!(d.visibility(0, grid.pose(0, 1).unwrap()), Some(0.0));
        assert_eq!(d.visibility(0, grid.pose(0, 2).unwrap()), Some(128.0 / 255.0));
        assert_eq!(d.hidden(0, grid.pose(0, 2).unwrap()), Some(false));
        assert_eq!(d.hidden(0, grid.pose(0, 1).unwrap()), Some(true));
        assert_eq!(d.visibility(1, grid.pose(1, 2).unwrap()), Some(0.0));
        // The visibility tensor is the last data in the file: flip one of its bytes.
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x01;
        std::fs::write(&path, &bytes).unwrap();
        let e = ViewGridDataset::open(&path).unwrap_err();
        assert!(matches!(e.kind, DatasetErrorKind::Checksum { .. }), "{e}");
    }

    #[test]
    fn visibility_is_for_every_object_or_none() {
        let grid = GridSpec::uniform(2, 3).unwrap();
        let mut b = DatasetBuilder::new(grid, 4, vec!["cup".into()]);
        let views = vec![0u8; b.object_bytes()];
        let rec = |name: &str| ObjectRecord { name: name.into(), class: 0, source: String::new() };
        assert!(matches!(
            b.push_with_visibility(rec("a"), &views, &[255; 5]),
            Err(BuildError::WrongVisibilityCount { got: 5, expected: 6, .. })
        ));
        b.push(rec("a"), &views).unwrap();
        assert!(matches!(b.push_with_visibility(rec("b"), &views, &[255; 6]), Err(BuildError::MixedVisibility { .. })));
        let mut c = DatasetBuilder::new(grid, 4, vec!["cup".into()]);
        c.push_with_visibility(rec("a"), &views, &[255; 6]).unwrap();
        assert!(matches!(c.push(rec("b"), &views), Err(BuildError::MixedVisibility { .. })));
    }

    #[test]
    fn version_1_files_are_read_and_later_versions_named() {
        let dir = tempfile::tempdir().unwrap();
        let (path, b) = sample(dir.path());
        b.write(&path).unwrap();
        // A version 1 file is the same without visibility, with the same checksum.
        rewrite_metadata(&path, |m| {
            m.insert("format_version".into(), "1".into());
        });
        let d = ViewGridDataset::open(&path).unwrap();
        assert!(!d.has_visibility());
        assert_eq!(d.visibility(0, d.grid().pose(0, 0).unwrap()), None);
        rewrite_metadata(&path, |m| {
            m.insert("format_version".into(), "3".into());
        });
        let e = ViewGridDataset::open(&path).unwrap_err();
        assert!(matches!(e.kind, DatasetErrorKind::UnsupportedVersion { .. }), "{e}");
        assert!(e.to_string().contains("versions 1 to 2"), "{e}");
    }

    #[test]
    fn other_safetensors_files_are_not_datasets() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.safetensors");
        let data = [0u8; 8];
        let t = TensorView::new(Dtype::F32, vec![2], &data).unwrap();
        std::fs::write(&path, safetensors::serialize([("w", t)], None).unwrap()).unwrap();
        let e = ViewGridDataset::open(&path).unwrap_err();
        assert!(matches!(e.kind, DatasetErrorKind::NotADataset(_)), "{e}");
        let e = ViewGridDataset::open(&dir.path().join("missing.safetensors")).unwrap_err();
        assert!(matches!(e.kind, DatasetErrorKind::Io(_)), "{e}");
    }
}
