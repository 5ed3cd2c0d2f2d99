//! The packed view-grid dataset: every view of every object, one file, memory-mapped.
//!
//! # File format (version 1)
//! A [safetensors](https://huggingface.co/docs/safetensors) file with two tensors:
//! - `views`: `U8 [objects, elevations, azimuths, size, size]`, row-major; pixel `(y, x)` of the
//!   view of object `o` at pose `(e, a)` is `views[o, e, a, y, x]`, 0 = black background.
//! - `labels`: `U32 [objects]`, the class index of each object.
//!
//! and these metadata entries (all strings, JSON where structured):
//! - `format` = `metaview.view-grid-dataset`, `format_version` = `1`
//! - `grid_elevations_deg`: JSON array of the grid's elevations; `grid_azimuths`: the azimuth count
//! - `image_size`: the side of every view in pixels
//! - `classes`: JSON array of class names (label `i` is `classes[i]`)
//! - `objects`: JSON array of `{"name", "class", "source"}`, one per object, in tensor order
//! - `provenance`: JSON object of free-form strings (producing command, renderer settings)
//! - `sha256`: hex SHA-256 of the `views` bytes followed by the `labels` bytes
//!
//! [`ViewGridDataset::open`] maps the file, checks all of the above and the checksum, and then
//! hands out borrowed views without copying.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::atomic::write_atomically;
use crate::geometry::{GridSpec, Pose};

/// Value of the `format` metadata entry.
pub const DATASET_FORMAT: &str = "metaview.view-grid-dataset";
/// The format version this build reads and writes.
pub const DATASET_FORMAT_VERSION: u32 = 1;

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
    #[error("format version {found} is not supported (this build reads version {DATASET_FORMAT_VERSION})")]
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
            provenance: BTreeMap::new(),
        }
    }

    /// Bytes of one object's views: `elevations * azimuths * size * size`.
    pub fn object_bytes(&self) -> usize {
        self.grid.view_count() * self.image_size * self.image_size
    }

    /// Adds an object; `views` is `[elevations, azimuths, size, size]` row-major.
    pub fn push(&mut self, object: ObjectRecord, views: &[u8]) -> Result<(), BuildError> {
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
        let metadata: std::collections::HashMap<String, String> = [
            ("format", DATASET_FORMAT.to_string()),
            ("format_version", DATASET_FORMAT_VERSION.to_string()),
            ("grid_elevations_deg", json(self.grid.elevations_deg())),
            ("grid_azimuths", self.grid.azimuth_count().to_string()),
            ("image_size", self.image_size.to_string()),
            ("classes", json(&self.classes)),
            ("objects", json(&self.objects)),
            ("provenance", json(&self.provenance)),
            ("sha256", content_sha256(&self.views, &labels)),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let bytes = safetensors::serialize([("views", views), ("labels", label_view)], Some(metadata))
            .map_err(|x| err(DatasetErrorKind::Container(x.to_string())))?;
        write_atomically(path, &bytes).map_err(|x| err(DatasetErrorKind::Io(x)))
    }
}

/// Encodes a metadata value; these are lists and maps of strings and numbers, which always encode.
fn json<T: Serialize + ?Sized>(value: &T) -> String {
    serde_json::to_string(value).expect("plain data always encodes as JSON")
}

fn content_sha256(views: &[u8], labels: &[u8]) -> String {
    let mut hasher = Sha256::new();
    hasher.update(views);
    hasher.update(labels);
    hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// A dataset file, memory-mapped and checked.
#[derive(Debug)]
pub struct ViewGridDataset {
    path: PathBuf,
    map: memmap2::Mmap,
    views_offset: usize,
    grid: GridSpec,
    image_size: usize,
    classes: Vec<String>,
    objects: Vec<ObjectRecord>,
    labels: Vec<u32>,
    objects_by_class: Vec<Vec<usize>>,
    provenance: BTreeMap<String, String>,
}

impl ViewGridDataset {
    /// Maps and validates the dataset at `path`: container, format and version, shapes, metadata,
    /// labels and checksum. Any problem is an error naming the file.
    pub fn open(path: &Path) -> Result<ViewGridDataset, DatasetError> {
        let err = |kind| DatasetError { path: path.to_path_buf(), kind };
        let file = std::fs::File::open(path).map_err(|e| err(DatasetErrorKind::Io(e)))?;
        // SAFETY: the map is read-only; a file truncated or rewritten under us by another process
        // is outside this crate's contract (datasets are replaced by rename, never in place).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| err(DatasetErrorKind::Io(e)))?;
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
        let n = self.grid.view_count() * self.view_bytes();
        let start = self.views_offset + object * n;
        assert!(object < self.len(), "object {object} out of range ({} objects)", self.len());
        &self.map[start..start + n]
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
        if version.parse::<u32>().ok() != Some(DATASET_FORMAT_VERSION) {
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
        let expected = entry("sha256")?;
        let actual = content_sha256(views.data(), labels_view.data());
        if *expected != actual {
            return Err(DatasetErrorKind::Checksum { expected: expected.clone(), actual });
        }
        let views_offset = views.data().as_ptr() as usize - bytes.as_ptr() as usize;
        Ok(Parsed { views_offset, grid, image_size, classes, objects, labels, provenance })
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
