//! An exported model folder: `manifest.json`, `perception.onnx`, `adaptation.safetensors` and,
//! from format version 2, `perception.weights` (the native engine's weights, see
//! [`metaview_core::native::format`]).
//!
//! The manifest (format `metaview-model`, version [`MODEL_FORMAT_VERSION`]) records everything the
//! runtime needs besides the network: the view grid and move set, T, how a camera frame becomes a
//! view, the hidden size, the adaptation rule, the "unknown" threshold, what produced the model,
//! the export's own verification figures, and the SHA-256 of every other file (checked on load).
//!
//! `perception.onnx` is one glimpse: inputs `view [1, 1, S, S]` (pixels scaled by
//! `image.scale`), `previous_move [1, M]` (one-hot), `state [1, H]`; outputs `next_state [1, H]`,
//! `policy_logits [1, M]`. `adaptation.safetensors` holds `adapt.step_sizes [k]`; for a
//! normalised head (`adaptation.embedding = "normalised"`, format version 5),
//! `adapt.embedding_scale [1]`; and for a centred head (`adaptation.centred`, format version 8),
//! `adapt.embedding_centre [H]`, the mean state subtracted before the head sees a state.
//!
//! From format version 4 a folder may also hold `perception.int8.weights` (the `int8` section):
//! the native engine's weights with int8 dense layers, calibrated at export
//! ([`metaview_core::native::Precision::Int8Dense`]).
//!
//! Version 1 folders (no `native` section, no weights file) still load; the runtime serves them
//! with tract.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::gallery_file::MAX_EMBEDDING;
use crate::limits::{
    read_limited, read_limited_chunks, read_limited_words, MAX_ADAPTATION_STEPS, MAX_MANIFEST_BYTES, MAX_MODEL_FILES,
    MAX_MODEL_FILE_BYTES, MAX_VIEW_SIDE,
};
use metaview_core::gallery::{
    check_step_sizes, Embedding, GalleryError, Head, OpenSetScore, UnknownRule, MAX_CENTRE, MAX_STEP_SIZE,
};
use metaview_core::geometry::{GridError, GridSpec, MoveSet};
use metaview_core::native::{NativeModel, Precision, WeightsError};
use metaview_core::selection::MovePolicy;
use metaview_core::walk::MAX_GLIMPSES;

/// The model format version this build writes (3: the `unknown_calibration` section; 4: the
/// `int8` section; 5: `adaptation.embedding`; 6: `unknown_score`; 7: `policy`; 8:
/// `adaptation.centred`).
pub const MODEL_FORMAT_VERSION: u32 = 8;
/// The oldest model format version this build reads.
pub const MODEL_FORMAT_OLDEST: u32 = 1;
/// The manifest's `format` value.
pub const MODEL_FORMAT: &str = "metaview-model";
pub const MANIFEST_FILE: &str = "manifest.json";
pub const PERCEPTION_FILE: &str = "perception.onnx";
pub const ADAPTATION_FILE: &str = "adaptation.safetensors";
pub const WEIGHTS_FILE: &str = "perception.weights";
pub const INT8_WEIGHTS_FILE: &str = "perception.int8.weights";
/// Names of the perception graph's inputs and outputs.
pub const INPUT_VIEW: &str = "view";
pub const INPUT_PREVIOUS_MOVE: &str = "previous_move";
pub const INPUT_STATE: &str = "state";
pub const OUTPUT_STATE: &str = "next_state";
pub const OUTPUT_POLICY: &str = "policy_logits";
/// The adaptation file's tensor.
pub const STEP_SIZES_TENSOR: &str = "adapt.step_sizes";
/// The adaptation file's scale of a normalised head.
pub const EMBEDDING_SCALE_TENSOR: &str = "adapt.embedding_scale";
/// The adaptation file's centre of a centred head.
pub const EMBEDDING_CENTRE_TENSOR: &str = "adapt.embedding_centre";
/// `adaptation.embedding` values.
pub const EMBEDDING_STATE: &str = "state";
pub const EMBEDDING_NORMALISED: &str = "normalised";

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
    /// What the head sees of a state ([`metaview_core::gallery::Embedding`]): `state` (the state itself;
    /// every folder before format version 5) or `normalised` (scaled to the length
    /// `adapt.embedding_scale`).
    #[serde(default = "state_embedding")]
    pub embedding: String,
    /// Whether the mean meta-training state (`adapt.embedding_centre`) is subtracted from every
    /// state before the head sees it (format version 8; absent is false and is not written).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub centred: bool,
}

fn state_embedding() -> String {
    EMBEDDING_STATE.into()
}

/// The `adaptation.embedding` value of a rule.
pub fn embedding_name(embedding: Embedding) -> &'static str {
    match embedding {
        Embedding::State => EMBEDDING_STATE,
        Embedding::Normalised { .. } => EMBEDDING_NORMALISED,
    }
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

/// The native engine's int8 weights file (`metaview-export --add-int8`) and how it was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Int8Spec {
    /// The weights file (listed in `files`; element type 1, int8 dense layers, or 2, int8
    /// convolutions and dense layers: `metaview-export --add-int8 --int8-convolutions`).
    pub file: String,
    pub weights_bytes: usize,
    /// What is quantised, in words: the weights' and the activations' schemes.
    pub weights: String,
    pub activations: String,
    /// The activation scales (fusion input, GRU input, state), as in the file.
    pub activation_scales: [f32; 3],
    /// The calibration: dataset file name, split part, views (random views of the part's
    /// objects, each with a random previous move), seed, and the largest input of each dense
    /// layer seen on them.
    pub calibration_dataset: String,
    pub calibration_part: String,
    pub calibration_views: usize,
    pub calibration_seed: u64,
    pub calibration_ranges: [f32; 3],
    /// Element type 2 only: the int8 activation scale of each block (its input; the view for
    /// block 0), as in the file, and the largest input of each seen in calibration.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub conv_activation_scales: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub conv_calibration_ranges: Vec<f32>,
    /// Glimpse steps compared against the f32 native engine (real views, random states and
    /// moves), and the largest absolute difference of any output.
    pub samples: usize,
    pub max_abs_diff_f32: f32,
}

fn is_confidence(score: &OpenSetScore) -> bool {
    *score == OpenSetScore::Confidence
}

/// `unknown_score` in the manifest: the core's [`OpenSetScore`] by its name.
mod score_name {
    use metaview_core::gallery::OpenSetScore;

    pub fn serialize<S: serde::Serializer>(score: &OpenSetScore, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(score.name())
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<OpenSetScore, D::Error> {
        let name = <String as serde::Deserialize>::deserialize(d)?;
        OpenSetScore::from_name(&name)
            .ok_or_else(|| serde::de::Error::unknown_variant(&name, &["confidence", "support-cosine"]))
    }
}

fn is_greedy(policy: &MovePolicy) -> bool {
    *policy == MovePolicy::Greedy
}

fn greedy() -> MovePolicy {
    MovePolicy::Greedy
}

/// `policy` in the manifest, by the runtime's names (`metaview` for the learned policy, greedy;
/// `random`, `largest`, `one-view`); the trainer's sampling is no model's own.
mod policy_name {
    use metaview_core::selection::MovePolicy;

    pub fn serialize<S: serde::Serializer>(policy: &MovePolicy, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(match policy {
            MovePolicy::Greedy | MovePolicy::Sample => "metaview",
            other => other.name(),
        })
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<MovePolicy, D::Error> {
        let name = <String as serde::Deserialize>::deserialize(d)?;
        match name.parse::<MovePolicy>() {
            Ok(p) if p != MovePolicy::Sample && (p != MovePolicy::Greedy || name == "metaview") => Ok(p),
            _ => Err(serde::de::Error::unknown_variant(&name, &["metaview", "random", "largest", "one-view"])),
        }
    }
}

/// How `unknown_below` was calibrated (`metaview-export --calibrate-unknown RATE`): open-set tasks
/// of a split part ([`crate::open_set`]), and what the threshold gave on them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnknownCalibration {
    /// The false-accept rate asked for.
    pub target_false_accept_rate: f64,
    /// The tasks: dataset file name, split part, count, seed, shape, unknown classes per task.
    pub dataset: String,
    pub part: String,
    pub tasks: u64,
    pub seed: u64,
    pub way: usize,
    pub shot: usize,
    pub query: usize,
    pub unknown_classes: usize,
    /// Measured on those tasks at the threshold: the false-accept rate and the known accuracy;
    /// and with no threshold: the known accuracy; and the AUROC.
    pub false_accept_rate: f64,
    pub known_accuracy: f64,
    pub closed_accuracy: f64,
    pub auroc: f64,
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
    /// A decision whose `unknown_score` is below this is reported as unknown.
    pub unknown_below: f32,
    /// The open-set score `unknown_below` applies to: `confidence` (absent: before format
    /// version 6) or `support-cosine`.
    #[serde(default, skip_serializing_if = "is_confidence", with = "score_name")]
    pub unknown_score: OpenSetScore,
    /// The moves the recognizer was trained with, and so the default of `--policy`: `metaview`
    /// (absent: the learned policy, greedy), or from format version 7 `random`, `largest` or
    /// `one-view` (a recognizer trained on those walks, its policy head never trained; a
    /// contrastive run's is `random`).
    #[serde(default = "greedy", skip_serializing_if = "is_greedy", with = "policy_name")]
    pub policy: MovePolicy,
    /// How `unknown_below` was chosen (format version 3; absent when it was set by hand).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unknown_calibration: Option<UnknownCalibration>,
    /// ONNX opset and IR version of `perception.onnx`.
    pub onnx_opset: i64,
    pub onnx_ir_version: i64,
    pub producer: Producer,
    pub verification: Verification,
    /// The native engine's weights (format version 2; absent in version 1 folders).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub native: Option<NativeSpec>,
    /// The native engine's int8 weights (format version 4; optional).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub int8: Option<Int8Spec>,
    /// SHA-256 (hex) of every other file of the folder.
    pub files: BTreeMap<String, String>,
}

impl Manifest {
    /// Checks every number and name of the manifest against its range: glimpses, view size,
    /// hidden size, adaptation steps, the image conversion (only the one this build implements),
    /// a finite threshold in [0, 1], and the listed files (at most [`MAX_MODEL_FILES`], each a
    /// plain name inside the folder).
    pub fn check_ranges(&self) -> Result<(), ManifestError> {
        for (field, value, limit) in [
            ("glimpses", self.glimpses, MAX_GLIMPSES),
            ("image.size", self.image.size, MAX_VIEW_SIDE),
            ("hidden", self.hidden, MAX_EMBEDDING),
            ("adaptation.steps", self.adaptation.steps, MAX_ADAPTATION_STEPS),
        ] {
            if value > limit {
                return Err(ManifestError::AboveLimit { field, value, limit });
            }
        }
        for (field, value, only) in [
            ("image.color", &self.image.color, "grayscale"),
            ("image.crop", &self.image.crop, "centre-square"),
            ("image.resize", &self.image.resize, "triangle"),
        ] {
            if value != only {
                return Err(ManifestError::Unsupported { field, value: value.clone(), only });
            }
        }
        if !(self.image.scale.is_finite() && self.image.scale != 0.0 && self.image.offset.is_finite()) {
            return Err(ManifestError::ImageScale);
        }
        let (low, high) = self.unknown_score.range();
        if !(low..=high).contains(&self.unknown_below) {
            return Err(ManifestError::UnknownBelow {
                score: self.unknown_score.name(),
                value: self.unknown_below,
                low,
                high,
            });
        }
        if self.files.len() > MAX_MODEL_FILES {
            return Err(ManifestError::TooManyFiles(self.files.len()));
        }
        for name in self.files.keys() {
            let plain = Path::new(name).file_name().is_some_and(|f| f == name.as_str()) && name != MANIFEST_FILE;
            if !plain {
                return Err(ManifestError::NotPlainName(name.escape_debug().to_string()));
            }
        }
        Ok(())
    }

    /// The moves a walk takes: `asked` (a `--policy`), or the model's own. A policy head that
    /// was never trained (`policy` = random) is refused.
    pub fn walk_policy(&self, asked: Option<MovePolicy>) -> Result<MovePolicy, ManifestError> {
        match asked {
            None => Ok(self.policy),
            Some(p) if p.uses_policy_head() && !self.policy.uses_policy_head() => {
                Err(ManifestError::UntrainedPolicy(self.policy.name()))
            }
            Some(p) => Ok(p),
        }
    }

    /// When a decision is known: `unknown_score` at least `unknown_below`.
    pub fn unknown_rule(&self) -> UnknownRule {
        UnknownRule { score: self.unknown_score, below: self.unknown_below }
    }

    pub fn grid(&self) -> Result<GridSpec, ManifestError> {
        GridSpec::new(&self.elevations_deg, self.azimuths).map_err(ManifestError::Grid)
    }

    pub fn move_set(&self) -> Result<MoveSet, ManifestError> {
        let set = MoveSet::new(self.move_radius[0], self.move_radius[1]).map_err(ManifestError::Grid)?;
        let listed: Vec<[i8; 2]> = set.iter().map(|m| [m.d_elevation, m.d_azimuth]).collect();
        if listed != self.moves {
            return Err(ManifestError::Moves);
        }
        Ok(set)
    }
}

/// A manifest whose values are out of range or not supported by this build.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ManifestError {
    #[error("{field} {value} is above the limit of {limit}")]
    AboveLimit { field: &'static str, value: usize, limit: usize },
    #[error("{field} `{value}` is not supported (this build converts frames with `{only}`)")]
    Unsupported { field: &'static str, value: String, only: &'static str },
    #[error("image.scale must be finite and non-zero, image.offset finite")]
    ImageScale,
    #[error("unknown_below {value} is not in [{low}, {high}], the range of its score ({score})")]
    UnknownBelow { score: &'static str, value: f32, low: f32, high: f32 },
    #[error("`files` lists {0} files, above the limit of {MAX_MODEL_FILES}")]
    TooManyFiles(usize),
    /// The name, escaped.
    #[error("`files` entry `{0}` is not a plain file name of the folder")]
    NotPlainName(String),
    #[error("{0}")]
    Grid(GridError),
    #[error("`moves` does not list the move set of `move_radius` in index order")]
    Moves,
    #[error(
        "the model's policy head was never trained (its manifest's `policy` is {0}): use --policy random, largest or one-view"
    )]
    UntrainedPolicy(&'static str),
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
    /// Missing, not a regular file, too large, or unreadable.
    #[error("{0}")]
    Unreadable(crate::limits::ReadError),
    #[error("not a MetaView model manifest: {0}")]
    NotAManifest(String),
    #[error("format version {found} is not supported (this build reads versions {MODEL_FORMAT_OLDEST} to {MODEL_FORMAT_VERSION})")]
    UnsupportedVersion { found: u32 },
    #[error("invalid manifest: {0}")]
    Invalid(String),
    #[error("invalid manifest: {0}")]
    Range(ManifestError),
    #[error("checksum mismatch: the manifest says {expected}, the file hashes to {actual} (corrupt or replaced?)")]
    Checksum { expected: String, actual: String },
    #[error("not a readable adaptation file: {0}")]
    Adaptation(AdaptationFileError),
    #[error("not a usable weights file: {0}")]
    Weights(WeightsFileError),
}

/// Hex SHA-256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// Lower-case hex of a digest.
fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// A weights file's words, checked, shared by the bundle and the engines that run them (an engine
/// takes a handle, not a copy).
#[derive(Clone, Debug)]
pub struct Words(std::sync::Arc<Vec<f32>>);

impl From<Vec<f32>> for Words {
    fn from(words: Vec<f32>) -> Words {
        Words(std::sync::Arc::new(words))
    }
}

impl AsRef<[f32]> for Words {
    fn as_ref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::Deref for Words {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

/// Which weights files [`ModelBundle::load_keeping`] keeps as words. Every file is hashed against
/// the manifest either way; a weights file that is not kept is not checked further and its
/// `ModelBundle` field is `None`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeepWeights {
    /// Both (the f32 and the int8 file, where the folder has them).
    All,
    /// The file of this precision only: what one native engine needs.
    Only(Precision),
    /// Neither (a gallery edit, or the tract engine).
    Neither,
}

/// A loaded, checked model folder (the ONNX graph is loaded by an engine).
#[derive(Clone, Debug)]
pub struct ModelBundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub grid: GridSpec,
    pub moves: MoveSet,
    /// The head's recipe (`adaptation.safetensors`: step sizes, embedding rule, centre).
    pub adaptation: Adaptation,
    /// The ONNX graph's bytes (with feature `tract`; without it the graph is hashed against the
    /// manifest as it is read, and not kept).
    #[cfg(feature = "tract")]
    pub perception: Vec<u8>,
    /// The native weights file as words (checked: header, length, CRC-32, and that it is the
    /// manifest's architecture), when the folder has one.
    pub weights: Option<Words>,
    /// The int8 weights file as words, checked the same way, when the folder has one.
    pub int8_weights: Option<Words>,
    /// SHA-256 of the manifest: identifies the model (galleries record it).
    pub id: String,
}

impl ModelBundle {
    /// Reads and checks `dir`: format and version, checksums, sizes, and both weights files.
    pub fn load(dir: &Path) -> Result<ModelBundle, ModelError> {
        Self::load_keeping(dir, KeepWeights::All)
    }

    /// [`ModelBundle::load`], keeping only the weights `keep` names (a device holds one copy of
    /// the weights its engine runs, and nothing else of the folder).
    pub fn load_keeping(dir: &Path, keep: KeepWeights) -> Result<ModelBundle, ModelError> {
        let manifest_path = dir.join(MANIFEST_FILE);
        let err = |path: &Path, kind: ModelErrorKind| ModelError { path: path.to_path_buf(), kind };
        let text = read_limited(&manifest_path, MAX_MANIFEST_BYTES)
            .map_err(|m| err(&manifest_path, ModelErrorKind::Unreadable(m)))?;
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
        let range = |e| err(&manifest_path, ModelErrorKind::Range(e));
        let grid = manifest.grid().map_err(range)?;
        let moves = manifest.move_set().map_err(range)?;
        if manifest.glimpses == 0 || manifest.hidden == 0 || manifest.image.size == 0 {
            return Err(invalid("glimpses, hidden and image.size must be positive".into()));
        }
        manifest.check_ranges().map_err(range)?;
        if found < 2 && manifest.native.is_some() {
            return Err(invalid("a version 1 manifest has no `native` section".into()));
        }
        if found < 3 && manifest.unknown_calibration.is_some() {
            return Err(invalid(format!("a version {found} manifest has no `unknown_calibration` section")));
        }
        if found < 4 && manifest.int8.is_some() {
            return Err(invalid(format!("a version {found} manifest has no `int8` section")));
        }
        if manifest.int8.is_some() && manifest.native.is_none() {
            return Err(invalid("an `int8` section needs the `native` section".into()));
        }
        let weight_files = manifest.native.iter().map(|n| &n.file).chain(manifest.int8.iter().map(|q| &q.file));
        for file in weight_files {
            if !manifest.files.contains_key(file) {
                return Err(invalid(format!("`files` lacks the weights file {file}")));
            }
        }
        if manifest.adaptation.head_init != "prototype" {
            return Err(invalid(format!("unknown head_init `{}`", manifest.adaptation.head_init)));
        }
        let normalised = match manifest.adaptation.embedding.as_str() {
            EMBEDDING_STATE => false,
            EMBEDDING_NORMALISED if found >= 5 => true,
            EMBEDDING_NORMALISED => return Err(invalid(format!("a version {found} manifest has no normalised head"))),
            other => {
                return Err(invalid(format!(
                    "unknown adaptation.embedding `{other}` (expected `{EMBEDDING_STATE}` or `{EMBEDDING_NORMALISED}`)"
                )))
            }
        };
        if found < 8 && manifest.adaptation.centred {
            return Err(invalid(format!("a version {found} manifest has no centred head")));
        }
        for name in [PERCEPTION_FILE, ADAPTATION_FILE] {
            if !manifest.files.contains_key(name) {
                return Err(invalid(format!("`files` lacks {name}")));
            }
        }
        // Every file is hashed against the manifest as it is read. Weights files are read straight
        // into words, and without tract the graph is not kept: a device holds one copy of its
        // weights and nothing else of the folder.
        let kept = |precision: Precision| keep == KeepWeights::All || keep == KeepWeights::Only(precision);
        let f32_file = manifest.native.as_ref().map(|n| n.file.as_str()).filter(|_| kept(Precision::F32));
        let int8_file = manifest.int8.as_ref().map(|q| q.file.as_str()).filter(|_| kept(Precision::Int8Dense));
        let weight_file = |name: &str| f32_file == Some(name) || int8_file == Some(name);
        let unkept_weights =
            |name: &str| manifest.native.iter().any(|n| n.file == name) || manifest.int8.iter().any(|q| q.file == name);
        let mut contents = BTreeMap::new();
        let mut words = BTreeMap::new();
        for (name, expected) in &manifest.files {
            let path = dir.join(name);
            let unreadable = |m| err(&path, ModelErrorKind::Unreadable(m));
            let mut hasher = Sha256::new();
            if weight_file(name) {
                let read = read_limited_words(&path, MAX_MODEL_FILE_BYTES, |b| hasher.update(b)).map_err(unreadable)?;
                words.insert(name.clone(), read);
            } else if unkept_weights(name) || (name == PERCEPTION_FILE && !cfg!(feature = "tract")) {
                read_limited_chunks(&path, MAX_MODEL_FILE_BYTES, |b| hasher.update(b)).map_err(unreadable)?;
            } else {
                let bytes = read_limited(&path, MAX_MODEL_FILE_BYTES).map_err(unreadable)?;
                hasher.update(&bytes);
                contents.insert(name.clone(), bytes);
            }
            let actual = hex(&hasher.finalize());
            if &actual != expected {
                return Err(err(&path, ModelErrorKind::Checksum { expected: expected.clone(), actual }));
            }
        }
        let adaptation_path = dir.join(ADAPTATION_FILE);
        let centre_len = manifest.adaptation.centred.then_some(manifest.hidden);
        let adaptation = read_adaptation(&contents[ADAPTATION_FILE], normalised, centre_len)
            .map_err(|m| err(&adaptation_path, ModelErrorKind::Adaptation(m)))?;
        if adaptation.step_sizes.len() != manifest.adaptation.steps {
            return Err(err(
                &adaptation_path,
                ModelErrorKind::Adaptation(AdaptationFileError::Steps {
                    found: adaptation.step_sizes.len(),
                    steps: manifest.adaptation.steps,
                }),
            ));
        }
        let mut load_weights = |file: &str, precision: Precision| -> Result<Words, ModelError> {
            let path = dir.join(file);
            // Each weights file is read once: one file named for both precisions is refused.
            let (w, len) =
                words.remove(file).ok_or_else(|| invalid(format!("the f32 and the int8 weights are both `{file}`")))?;
            check_words(w, len, &manifest, moves.len(), precision)
                .map(Words::from)
                .map_err(|m| err(&path, ModelErrorKind::Weights(m)))
        };
        let weights = f32_file.map(|f| load_weights(f, Precision::F32)).transpose()?;
        let int8_weights = int8_file.map(|f| load_weights(f, Precision::Int8Dense)).transpose()?;
        #[cfg(feature = "tract")]
        let perception = contents.remove(PERCEPTION_FILE).expect("checked above");
        Ok(ModelBundle {
            dir: dir.to_path_buf(),
            id: sha256_hex(&text),
            manifest,
            grid,
            moves,
            adaptation,
            #[cfg(feature = "tract")]
            perception,
            weights,
            int8_weights,
        })
    }

    /// The head's recipe for [`metaview_core::gallery::Gallery::adapt`].
    pub fn head(&self) -> Head<'_> {
        self.adaptation.head()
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

/// A weights file that is not one, or not the manifest's.
#[derive(Debug, thiserror::Error)]
pub enum WeightsFileError {
    #[error("{0} bytes is not a whole number of 32-bit words")]
    NotWords(usize),
    #[error("{0}")]
    Format(WeightsError),
    #[error("its dense layers are {found}, expected {expected}")]
    Precision { found: &'static str, expected: &'static str },
    /// View side, state size and move count: the file's and the manifest's.
    #[error(
        "its architecture ({0}x{0} views, state {1}, {2} moves) is not the manifest's ({3}x{3}, {4}, {5})",
        .found[0], .found[1], .found[2], .manifest[0], .manifest[1], .manifest[2]
    )]
    Architecture { found: [usize; 3], manifest: [usize; 3] },
}

/// An adaptation file that is not one, or not the manifest's head's.
#[derive(Debug, thiserror::Error)]
pub enum AdaptationFileError {
    #[error("{0}")]
    Container(safetensors::SafeTensorError),
    #[error("lacks `{0}`")]
    Lacks(&'static str),
    #[error("`{STEP_SIZES_TENSOR}` must be F32 [k], found {dtype:?} {shape:?}")]
    StepSizesShape { dtype: safetensors::Dtype, shape: Vec<usize> },
    #[error("step size {index} is {value}: every step size must be finite and in [-{MAX_STEP_SIZE}, {MAX_STEP_SIZE}]")]
    StepSize { index: usize, value: f32 },
    #[error("has `{EMBEDDING_SCALE_TENSOR}`, but the manifest's head sees the state itself")]
    UnexpectedScale,
    #[error("lacks `{EMBEDDING_SCALE_TENSOR}`, which a normalised head needs")]
    MissingScale,
    #[error("`{EMBEDDING_SCALE_TENSOR}` must be F32 [1], found {dtype:?} {shape:?}")]
    ScaleShape { dtype: safetensors::Dtype, shape: Vec<usize> },
    #[error("`{EMBEDDING_SCALE_TENSOR}` holds {0} bytes, not 4")]
    ScaleBytes(usize),
    #[error("the embedding scale is {0}: it must be finite and positive")]
    Scale(f32),
    #[error("{found} step sizes, the manifest says {steps} steps")]
    Steps { found: usize, steps: usize },
    #[error("has `{EMBEDDING_CENTRE_TENSOR}`, but the manifest's head is not centred")]
    UnexpectedCentre,
    #[error("lacks `{EMBEDDING_CENTRE_TENSOR}`, which a centred head needs")]
    MissingCentre,
    #[error("`{EMBEDDING_CENTRE_TENSOR}` must be F32 [{hidden}] (the state's size), found {dtype:?} {shape:?}")]
    CentreShape { dtype: safetensors::Dtype, shape: Vec<usize>, hidden: usize },
    #[error("centre value {index} is {value}: every value must be finite and at most {MAX_CENTRE} in magnitude")]
    CentreValue { index: usize, value: f32 },
}

/// A weights file's bytes as words, checked, and checked against the manifest's shapes and the
/// expected precision.
pub fn check_weights(
    bytes: &[u8],
    manifest: &Manifest,
    moves: usize,
    precision: Precision,
) -> Result<Vec<f32>, WeightsFileError> {
    let words: Vec<f32> = bytes
        .chunks(4)
        .map(|c| {
            let mut w = [0u8; 4];
            w[..c.len()].copy_from_slice(c);
            f32::from_le_bytes(w)
        })
        .collect();
    check_words(words, bytes.len(), manifest, moves, precision)
}

/// [`check_weights`] of a file already read as words ([`read_limited_words`]) of `len` bytes.
fn check_words(
    words: Vec<f32>,
    len: usize,
    manifest: &Manifest,
    moves: usize,
    precision: Precision,
) -> Result<Vec<f32>, WeightsFileError> {
    if len % 4 != 0 {
        return Err(WeightsFileError::NotWords(len));
    }
    let model = NativeModel::new(words.as_slice()).map_err(WeightsFileError::Format)?;
    // The int8 slot takes either int8 form (dense layers only, or convolutions too).
    let fits = model.precision() == precision || (precision.int8_dense() && model.precision().int8_dense());
    if !fits {
        return Err(WeightsFileError::Precision { found: model.precision().name(), expected: precision.name() });
    }
    let arch = model.architecture();
    if arch.image != manifest.image.size || arch.hidden != manifest.hidden || arch.moves != moves {
        return Err(WeightsFileError::Architecture {
            found: [arch.image, arch.hidden, arch.moves],
            manifest: [manifest.image.size, manifest.hidden, moves],
        });
    }
    Ok(words)
}

/// What an adaptation file holds: the head's recipe, owned.
#[derive(Clone, Debug, PartialEq)]
pub struct Adaptation {
    /// `[k]` meta-learned step sizes.
    pub step_sizes: Vec<f32>,
    /// The embedding rule, with its scale.
    pub embedding: Embedding,
    /// The centre `[H]`, empty for none.
    pub centre: Vec<f32>,
}

impl Adaptation {
    /// An uncentred head.
    pub fn new(step_sizes: &[f32], embedding: Embedding) -> Adaptation {
        Adaptation { step_sizes: step_sizes.to_vec(), embedding, centre: Vec::new() }
    }

    /// The recipe for [`metaview_core::gallery::Gallery::adapt`].
    pub fn head(&self) -> Head<'_> {
        Head::new(&self.step_sizes, self.embedding).centred(&self.centre)
    }
}

/// The F32 values of `t`, little-endian.
fn f32_values(t: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// The recipe of an adaptation file: `adapt.step_sizes` (F32 `[k]`, each finite and in
/// `[-MAX_STEP_SIZE, MAX_STEP_SIZE]`, the core's range); when `normalised`,
/// `adapt.embedding_scale` (F32 `[1]`, finite and positive); when `centre` is `Some(H)`,
/// `adapt.embedding_centre` (F32 `[H]`, each value finite and at most [`MAX_CENTRE`] in
/// magnitude, the core's range). A tensor the manifest does not call for is refused.
fn read_adaptation(bytes: &[u8], normalised: bool, centre: Option<usize>) -> Result<Adaptation, AdaptationFileError> {
    let tensors = safetensors::SafeTensors::deserialize(bytes).map_err(AdaptationFileError::Container)?;
    let t = tensors.tensor(STEP_SIZES_TENSOR).map_err(|_| AdaptationFileError::Lacks(STEP_SIZES_TENSOR))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape().len() != 1 {
        return Err(AdaptationFileError::StepSizesShape { dtype: t.dtype(), shape: t.shape().to_vec() });
    }
    let steps = f32_values(&t);
    if let Err(GalleryError::StepSize { index }) = check_step_sizes(&steps) {
        return Err(AdaptationFileError::StepSize { index, value: steps[index] });
    }
    let scale = tensors.tensor(EMBEDDING_SCALE_TENSOR).ok();
    let embedding = match (normalised, scale) {
        (false, None) => Embedding::State,
        (false, Some(_)) => return Err(AdaptationFileError::UnexpectedScale),
        (true, None) => return Err(AdaptationFileError::MissingScale),
        (true, Some(t)) => {
            if t.dtype() != safetensors::Dtype::F32 || t.shape() != [1] {
                return Err(AdaptationFileError::ScaleShape { dtype: t.dtype(), shape: t.shape().to_vec() });
            }
            let scale = match t.data() {
                &[a, b, c, d] => f32::from_le_bytes([a, b, c, d]),
                other => return Err(AdaptationFileError::ScaleBytes(other.len())),
            };
            if !(scale.is_finite() && scale > 0.0) {
                return Err(AdaptationFileError::Scale(scale));
            }
            Embedding::Normalised { scale }
        }
    };
    let centre = match (centre, tensors.tensor(EMBEDDING_CENTRE_TENSOR).ok()) {
        (None, None) => Vec::new(),
        (None, Some(_)) => return Err(AdaptationFileError::UnexpectedCentre),
        (Some(_), None) => return Err(AdaptationFileError::MissingCentre),
        (Some(hidden), Some(t)) => {
            if t.dtype() != safetensors::Dtype::F32 || t.shape() != [hidden] {
                return Err(AdaptationFileError::CentreShape { dtype: t.dtype(), shape: t.shape().to_vec(), hidden });
            }
            let values = f32_values(&t);
            if let Some(index) = values.iter().position(|v| !(v.is_finite() && v.abs() <= MAX_CENTRE)) {
                return Err(AdaptationFileError::CentreValue { index, value: values[index] });
            }
            values
        }
    };
    Ok(Adaptation { step_sizes: steps, embedding, centre })
}

/// Serialises a head's recipe as the adaptation file: the step sizes, a normalised head's
/// scale, a centred head's centre.
pub fn adaptation_file(adaptation: &Adaptation) -> Vec<u8> {
    let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let steps = bytes(&adaptation.step_sizes);
    let scale = match adaptation.embedding {
        Embedding::State => None,
        Embedding::Normalised { scale } => Some(bytes(&[scale])),
    };
    let centre = (!adaptation.centre.is_empty()).then(|| bytes(&adaptation.centre));
    fn view(data: &[u8]) -> safetensors::tensor::TensorView<'_> {
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![data.len() / 4], data)
            .expect("shape matches the data")
    }
    let mut views = vec![(STEP_SIZES_TENSOR, view(&steps))];
    if let Some(b) = &scale {
        views.push((EMBEDDING_SCALE_TENSOR, view(b)));
    }
    if let Some(b) = &centre {
        views.push((EMBEDDING_CENTRE_TENSOR, view(b)));
    }
    let metadata = Some(std::collections::HashMap::from([("format".to_string(), "metaview-adaptation".to_string())]));
    safetensors::serialize(views, metadata).expect("serialising in memory cannot fail")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped_manifest() -> Manifest {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default").join(MANIFEST_FILE);
        serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
    }

    #[test]
    fn non_finite_step_sizes_are_refused() {
        let state = Embedding::State;
        let file = |steps: &[f32], rule| adaptation_file(&Adaptation::new(steps, rule));
        assert_eq!(
            read_adaptation(&file(&[0.1, 0.2], state), false, None).unwrap(),
            Adaptation::new(&[0.1, 0.2], state)
        );
        for bad in [f32::NAN, f32::INFINITY, 1e38, -1e6] {
            let e = read_adaptation(&file(&[0.1, bad], state), false, None).unwrap_err();
            assert!(e.to_string().contains("step size 1") && e.to_string().contains("[-100, 100]"), "{e}");
        }
    }

    #[test]
    fn a_normalised_head_needs_a_positive_scale_and_nothing_else_has_one() {
        let rule = Embedding::Normalised { scale: 3.5 };
        let file = |steps: &[f32], rule| adaptation_file(&Adaptation::new(steps, rule));
        assert_eq!(read_adaptation(&file(&[0.1], rule), true, None).unwrap(), Adaptation::new(&[0.1], rule));
        let e = read_adaptation(&file(&[0.1], Embedding::State), true, None).unwrap_err();
        assert!(e.to_string().contains("lacks `adapt.embedding_scale`"), "{e}");
        let e = read_adaptation(&file(&[0.1], rule), false, None).unwrap_err();
        assert!(e.to_string().contains("sees the state itself"), "{e}");
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let e = read_adaptation(&file(&[0.1], Embedding::Normalised { scale: bad }), true, None).unwrap_err();
            assert!(e.to_string().contains("finite and positive"), "{bad}: {e}");
        }
    }

    /// A centred head's centre: read back as written, of the state's size, finite and in the
    /// core's range, present exactly when the manifest says so.
    #[test]
    fn a_centred_head_needs_a_centre_of_the_state_size_and_nothing_else_has_one() {
        let rule = Embedding::Normalised { scale: 1.0 };
        let centred = |centre: &[f32]| Adaptation { centre: centre.to_vec(), ..Adaptation::new(&[0.1], rule) };
        let good = centred(&[0.5, -0.25, 1.0]);
        assert_eq!(read_adaptation(&adaptation_file(&good), true, Some(3)).unwrap(), good);
        let e = read_adaptation(&adaptation_file(&good), true, None).unwrap_err();
        assert!(e.to_string().contains("is not centred"), "{e}");
        let e = read_adaptation(&adaptation_file(&Adaptation::new(&[0.1], rule)), true, Some(3)).unwrap_err();
        assert!(e.to_string().contains("lacks `adapt.embedding_centre`"), "{e}");
        let e = read_adaptation(&adaptation_file(&good), true, Some(4)).unwrap_err();
        assert!(e.to_string().contains("F32 [4]"), "{e}");
        for bad in [f32::NAN, f32::INFINITY, -2e6] {
            let e = read_adaptation(&adaptation_file(&centred(&[0.5, bad, 1.0])), true, Some(3)).unwrap_err();
            assert!(e.to_string().contains("centre value 1"), "{bad}: {e}");
        }
    }

    /// `policy`: absent is the learned policy (and is not written back); the deployable names
    /// parse; the trainer's `sample`, `greedy` (a config name, not a manifest's) and others are
    /// refused; a policy head the model never trained is refused by `walk_policy`.
    #[test]
    fn the_manifest_policy_is_the_walks_default() {
        let shipped = shipped_manifest();
        assert_eq!(shipped.policy, MovePolicy::Greedy);
        assert!(!serde_json::to_string(&shipped).unwrap().contains("\"policy\""));
        let mut value = serde_json::to_value(&shipped).unwrap();
        for (name, policy) in [
            ("metaview", Some(MovePolicy::Greedy)),
            ("random", Some(MovePolicy::Random)),
            ("largest", Some(MovePolicy::Largest)),
            ("one-view", Some(MovePolicy::OneView)),
            ("sample", None),
            ("greedy", None),
            ("walk", None),
        ] {
            value["policy"] = serde_json::json!(name);
            let parsed = serde_json::from_value::<Manifest>(value.clone());
            assert_eq!(parsed.as_ref().ok().map(|m| m.policy), policy, "{name}");
            if let Ok(m) = parsed {
                let back = serde_json::to_value(&m).unwrap();
                assert_eq!(back.get("policy").is_some(), name != "metaview", "{name}");
                assert_eq!(m.walk_policy(None).unwrap(), m.policy);
                assert_eq!(m.walk_policy(Some(MovePolicy::Random)).unwrap(), MovePolicy::Random);
                let head = m.walk_policy(Some(MovePolicy::Greedy));
                assert_eq!(head.is_ok(), name == "metaview", "{name}");
            }
        }
    }

    #[test]
    fn every_manifest_number_and_name_has_a_range() {
        shipped_manifest().check_ranges().unwrap();
        let cases: [(fn(&mut Manifest), &str); 9] = [
            (|m| m.glimpses = 1_000_000, "glimpses"),
            (|m| m.image.size = 1 << 20, "image.size"),
            (|m| m.hidden = 4096, "hidden"),
            (|m| m.adaptation.steps = 1000, "adaptation.steps"),
            (|m| m.image.color = "rgb".into(), "image.color"),
            (|m| m.image.scale = f32::NAN, "image.scale"),
            (|m| m.unknown_below = f32::NAN, "unknown_below"),
            (|m| _ = m.files.insert("../../etc/passwd".into(), String::new()), "not a plain file name"),
            (|m| _ = m.files.insert("/dev/zero".into(), String::new()), "not a plain file name"),
        ];
        for (damage, needle) in cases {
            let mut m = shipped_manifest();
            damage(&mut m);
            let e = m.check_ranges().unwrap_err();
            assert!(e.to_string().contains(needle), "expected `{needle}` in: {e}");
        }
    }
}
