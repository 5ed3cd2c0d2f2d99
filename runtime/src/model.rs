//! An exported model folder: `manifest.json`, `perception.onnx`, `adaptation.safetensors` and,
//! from format version 2, `perception.weights` (the native engine's weights, see
//! [`crate::device::native::format`]).
//!
//! The manifest (format `metaview-model`, version [`MODEL_FORMAT_VERSION`]) records everything the
//! runtime needs besides the network: the view grid and move set, T, how a camera frame becomes a
//! view, the hidden size, the adaptation rule, the "unknown" threshold, what produced the model,
//! the export's own verification figures, and the SHA-256 of every other file (checked on load).
//!
//! `perception.onnx` is one glimpse: inputs `view [1, 1, S, S]` (pixels scaled by
//! `image.scale`), `previous_move [1, M]` (one-hot), `state [1, H]`; outputs `next_state [1, H]`,
//! `policy_logits [1, M]`. `adaptation.safetensors` holds `adapt.step_sizes [k]`.
//!
//! Version 1 folders (no `native` section, no weights file) still load; the runtime serves them
//! with tract.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::device::native::NativeModel;
use crate::device::walk::MAX_GLIMPSES;
use crate::geometry::{GridSpec, MoveSet};

/// The model format version this build writes.
pub const MODEL_FORMAT_VERSION: u32 = 2;
/// The oldest model format version this build reads.
pub const MODEL_FORMAT_OLDEST: u32 = 1;
/// The manifest's `format` value.
pub const MODEL_FORMAT: &str = "metaview-model";
pub const MANIFEST_FILE: &str = "manifest.json";
pub const PERCEPTION_FILE: &str = "perception.onnx";
pub const ADAPTATION_FILE: &str = "adaptation.safetensors";
pub const WEIGHTS_FILE: &str = "perception.weights";
/// Names of the perception graph's inputs and outputs.
pub const INPUT_VIEW: &str = "view";
pub const INPUT_PREVIOUS_MOVE: &str = "previous_move";
pub const INPUT_STATE: &str = "state";
pub const OUTPUT_STATE: &str = "next_state";
pub const OUTPUT_POLICY: &str = "policy_logits";
/// The adaptation file's tensor.
pub const STEP_SIZES_TENSOR: &str = "adapt.step_sizes";

/// How a camera frame becomes the network's view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// Side S of the square view.
    pub size: usize,
    /// Always `grayscale` (luma of sRGB).
    pub color: String,
    /// Always `centre-square`: the largest centred square of the frame.
    pub crop: String,
    /// Always `triangle`: bilinear, anti-aliased when shrinking.
    pub resize: String,
    /// Input value = pixel (0..=255) * scale + offset.
    pub scale: f32,
    pub offset: f32,
}

/// The head and its adaptation on the support set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptationSpec {
    /// Always `prototype`: row c = 2 mean_c, bias -|mean_c|^2.
    pub head_init: String,
    /// Closed-form gradient steps on the support cross-entropy (the length of
    /// `adapt.step_sizes`).
    pub steps: usize,
}

/// What made the model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Producer {
    /// The export command line.
    pub command: String,
    /// Source revision (`git describe`) of the exporting build, or `unknown`.
    pub revision: String,
    /// The trainer's run folder and its resolved config.
    pub run: String,
    pub training_config: String,
}

/// The export's check of the ONNX graph against the trainer's candle network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Verification {
    /// Glimpse steps compared (real views, random states and moves).
    pub samples: usize,
    /// Largest absolute difference of any output value: tract vs candle, candle-onnx vs candle.
    pub max_abs_diff_tract: f32,
    pub max_abs_diff_candle_onnx: f32,
    /// The export fails above this.
    pub tolerance: f32,
}

/// The native engine's weights file and what the export measured of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NativeSpec {
    /// The weights file (listed in `files` with its SHA-256; it carries its own CRC-32 too).
    pub file: String,
    /// Its size, and the activation arena the engine needs for it, in bytes.
    pub weights_bytes: usize,
    pub arena_bytes: usize,
    /// Glimpse steps compared against tract on real views with random states and moves, the
    /// largest absolute difference of any output, and the tolerance the export enforced.
    pub samples: usize,
    pub max_abs_diff_tract: f32,
    pub tolerance: f32,
}

/// `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    /// Elevations of the view grid, degrees, and the number of azimuths (evenly spaced, from 0).
    pub elevations_deg: Vec<f32>,
    pub azimuths: usize,
    /// The move set: every `(d_elevation, d_azimuth)` within these radii, in index order
    /// (`moves`, for reading; checked against the radii on load).
    pub move_radius: [u8; 2],
    pub moves: Vec<[i8; 2]>,
    /// Glimpses T per object.
    pub glimpses: usize,
    pub image: ImageSpec,
    /// Size H of the state, which is the embedding.
    pub hidden: usize,
    pub adaptation: AdaptationSpec,
    /// A decision with softmax confidence below this is reported as unknown.
    pub unknown_below: f32,
    /// ONNX opset and IR version of `perception.onnx`.
    pub onnx_opset: i64,
    pub onnx_ir_version: i64,
    pub producer: Producer,
    pub verification: Verification,
    /// The native engine's weights (format version 2; absent in version 1 folders).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub native: Option<NativeSpec>,
    /// SHA-256 (hex) of every other file of the folder.
    pub files: BTreeMap<String, String>,
}

impl Manifest {
    pub fn grid(&self) -> Result<GridSpec, String> {
        GridSpec::new(&self.elevations_deg, self.azimuths).map_err(|e| e.to_string())
    }

    pub fn move_set(&self) -> Result<MoveSet, String> {
        let set = MoveSet::new(self.move_radius[0], self.move_radius[1]).map_err(|e| e.to_string())?;
        let listed: Vec<[i8; 2]> = set.iter().map(|m| [m.d_elevation, m.d_azimuth]).collect();
        if listed != self.moves {
            return Err("`moves` does not list the move set of `move_radius` in index order".into());
        }
        Ok(set)
    }
}

/// A model folder that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct ModelError {
    pub path: PathBuf,
    pub kind: ModelErrorKind,
}

#[derive(Debug, thiserror::Error)]
pub enum ModelErrorKind {
    #[error("cannot read: {0}")]
    Io(#[from] std::io::Error),
    #[error("not a MetaView model manifest: {0}")]
    NotAManifest(String),
    #[error("format version {found} is not supported (this build reads versions {MODEL_FORMAT_OLDEST} to {MODEL_FORMAT_VERSION})")]
    UnsupportedVersion { found: u32 },
    #[error("invalid manifest: {0}")]
    Invalid(String),
    #[error("checksum mismatch: the manifest says {expected}, the file hashes to {actual} (corrupt or replaced?)")]
    Checksum { expected: String, actual: String },
    #[error("not a readable adaptation file: {0}")]
    Adaptation(String),
    #[error("not a usable weights file: {0}")]
    Weights(String),
}

/// Hex SHA-256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// A loaded, checked model folder (the ONNX graph is loaded by an engine).
#[derive(Clone, Debug)]
pub struct ModelBundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub grid: GridSpec,
    pub moves: MoveSet,
    /// `[k]` meta-learned step sizes.
    pub step_sizes: Vec<f32>,
    /// The ONNX graph's bytes.
    pub perception: Vec<u8>,
    /// The native weights file as words (checked: header, length, CRC-32, and that it is the
    /// manifest's architecture), when the folder has one.
    pub weights: Option<Vec<f32>>,
    /// SHA-256 of the manifest: identifies the model (galleries record it).
    pub id: String,
}

impl ModelBundle {
    /// Reads and checks `dir`: format and version, checksums, sizes.
    pub fn load(dir: &Path) -> Result<ModelBundle, ModelError> {
        let manifest_path = dir.join(MANIFEST_FILE);
        let err = |path: &Path, kind: ModelErrorKind| ModelError { path: path.to_path_buf(), kind };
        let text = std::fs::read(&manifest_path).map_err(|e| err(&manifest_path, e.into()))?;
        let value: serde_json::Value = serde_json::from_slice(&text)
            .map_err(|e| err(&manifest_path, ModelErrorKind::NotAManifest(e.to_string())))?;
        if value.get("format").and_then(|f| f.as_str()) != Some(MODEL_FORMAT) {
            return Err(err(&manifest_path, ModelErrorKind::NotAManifest(format!("`format` is not `{MODEL_FORMAT}`"))));
        }
        let found = value.get("format_version").and_then(|v| v.as_u64()).unwrap_or(0).min(u32::MAX as u64) as u32;
        if !(MODEL_FORMAT_OLDEST..=MODEL_FORMAT_VERSION).contains(&found) {
            return Err(err(&manifest_path, ModelErrorKind::UnsupportedVersion { found }));
        }
        let manifest: Manifest =
            serde_json::from_value(value).map_err(|e| err(&manifest_path, ModelErrorKind::Invalid(e.to_string())))?;
        let invalid = |m: String| err(&manifest_path, ModelErrorKind::Invalid(m));
        let grid = manifest.grid().map_err(invalid)?;
        let moves = manifest.move_set().map_err(invalid)?;
        if manifest.glimpses == 0 || manifest.hidden == 0 || manifest.image.size == 0 {
            return Err(invalid("glimpses, hidden and image.size must be positive".into()));
        }
        if manifest.glimpses > MAX_GLIMPSES {
            return Err(invalid(format!("glimpses {} is above the limit of {MAX_GLIMPSES}", manifest.glimpses)));
        }
        if found < 2 && manifest.native.is_some() {
            return Err(invalid("a version 1 manifest has no `native` section".into()));
        }
        if let Some(native) = &manifest.native {
            if !manifest.files.contains_key(&native.file) {
                return Err(invalid(format!("`files` lacks the weights file {}", native.file)));
            }
        }
        if manifest.adaptation.head_init != "prototype" {
            return Err(invalid(format!("unknown head_init `{}`", manifest.adaptation.head_init)));
        }
        for name in [PERCEPTION_FILE, ADAPTATION_FILE] {
            if !manifest.files.contains_key(name) {
                return Err(invalid(format!("`files` lacks {name}")));
            }
        }
        let mut contents = BTreeMap::new();
        for (name, expected) in &manifest.files {
            let path = dir.join(name);
            let bytes = std::fs::read(&path).map_err(|e| err(&path, e.into()))?;
            let actual = sha256_hex(&bytes);
            if &actual != expected {
                return Err(err(&path, ModelErrorKind::Checksum { expected: expected.clone(), actual }));
            }
            contents.insert(name.clone(), bytes);
        }
        let adaptation_path = dir.join(ADAPTATION_FILE);
        let step_sizes = read_step_sizes(&contents[ADAPTATION_FILE])
            .map_err(|m| err(&adaptation_path, ModelErrorKind::Adaptation(m)))?;
        if step_sizes.len() != manifest.adaptation.steps {
            return Err(err(
                &adaptation_path,
                ModelErrorKind::Adaptation(format!(
                    "{} step sizes, the manifest says {} steps",
                    step_sizes.len(),
                    manifest.adaptation.steps
                )),
            ));
        }
        let weights = match &manifest.native {
            None => None,
            Some(native) => {
                let path = dir.join(&native.file);
                let words = check_weights(&contents[&native.file], &manifest, moves.len())
                    .map_err(|m| err(&path, ModelErrorKind::Weights(m)))?;
                Some(words)
            }
        };
        let perception = contents.remove(PERCEPTION_FILE).expect("checked above");
        Ok(ModelBundle {
            dir: dir.to_path_buf(),
            id: sha256_hex(&text),
            manifest,
            grid,
            moves,
            step_sizes,
            perception,
            weights,
        })
    }

    /// A frame's pixels (`size x size` bytes) as network input values.
    pub fn normalize(&self, pixels: &[u8]) -> Vec<f32> {
        let mut values = vec![0f32; pixels.len()];
        self.normalize_into(pixels, &mut values);
        values
    }

    /// [`ModelBundle::normalize`] into a caller's buffer (of the same length as `pixels`).
    pub fn normalize_into(&self, pixels: &[u8], values: &mut [f32]) {
        let ImageSpec { scale, offset, .. } = self.manifest.image;
        for (v, &p) in values.iter_mut().zip(pixels) {
            *v = p as f32 * scale + offset;
        }
    }
}

/// A weights file's bytes as words, checked, and checked against the manifest's shapes.
pub fn check_weights(bytes: &[u8], manifest: &Manifest, moves: usize) -> Result<Vec<f32>, String> {
    if bytes.len() % 4 != 0 {
        return Err(format!("{} bytes is not a whole number of 32-bit words", bytes.len()));
    }
    let words: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let model = NativeModel::new(words.as_slice()).map_err(|e| e.to_string())?;
    let arch = model.architecture();
    if arch.image != manifest.image.size || arch.hidden != manifest.hidden || arch.moves != moves {
        return Err(format!(
            "its architecture ({}x{} views, state {}, {} moves) is not the manifest's ({}x{}, {}, {})",
            arch.image,
            arch.image,
            arch.hidden,
            arch.moves,
            manifest.image.size,
            manifest.image.size,
            manifest.hidden,
            moves
        ));
    }
    Ok(words)
}

fn read_step_sizes(bytes: &[u8]) -> Result<Vec<f32>, String> {
    let tensors = safetensors::SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let t = tensors.tensor(STEP_SIZES_TENSOR).map_err(|_| format!("lacks `{STEP_SIZES_TENSOR}`"))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape().len() != 1 {
        return Err(format!("`{STEP_SIZES_TENSOR}` must be F32 [k], found {:?} {:?}", t.dtype(), t.shape()));
    }
    Ok(t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Serialises step sizes as the adaptation file.
pub fn adaptation_file(step_sizes: &[f32]) -> Vec<u8> {
    let bytes: Vec<u8> = step_sizes.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![step_sizes.len()], &bytes)
        .expect("shape matches the data");
    let metadata = Some(std::collections::HashMap::from([("format".to_string(), "metaview-adaptation".to_string())]));
    safetensors::serialize([(STEP_SIZES_TENSOR, view)], metadata).expect("serialising in memory cannot fail")
}
