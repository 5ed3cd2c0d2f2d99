//! `ModelBundle::load` on a model folder with one file replaced by the input.
//!
//! Input: `[which] [flags] payload...`
//! - `which & 3`: 0 = `manifest.json`, 1 = `adaptation.safetensors`, 2 = `perception.weights`
//!   (whole file), 3 = `perception.weights` patched: payload = `offset (u32 LE)` then bytes
//!   written over the base weights at `offset % (len + 1)`.
//! - `which & 4`: base folder: 0 = `models/default` (the real 2 MB weights), 4 = a tiny model of
//!   the same manifest (8 x 8 views, 1 filter, state 1: fast to check and hash).
//! - `flags & 1`: rewrite the manifest's SHA-256 of the replaced file so that the bytes reach
//!   their parser (manifest mode: re-hash every listed file of the folder);
//!   `flags & 2`: fix the weights file's CRC-32 (last word); `flags & 4`: patch mode truncates
//!   the file after the patched bytes.
//!
//! `perception.onnx` is a tiny stand-in (the loader only hashes it); any manifest that names the
//! real graph's SHA-256 gets the stand-in's instead (a same-length byte substitution, so the
//! manifest bytes are otherwise untouched). On success the bundle is used: pixels normalised,
//! and the native engine built from its weights and run for one glimpse.
#![no_main]

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use metaview_core::native::format::{crc32_words, header_words};
use metaview_core::native::Precision;
use metaview_core::native::{Architecture, BlockForm, Kernels, NativeEngine, NativeModel};
use metaview_core::perception::PerceptionEngine;
use metaview_runtime::model_folder::{
    check_weights, sha256_hex, Manifest, ModelBundle, ADAPTATION_FILE, INT8_WEIGHTS_FILE, MANIFEST_FILE,
    PERCEPTION_FILE, WEIGHTS_FILE,
};

const STAND_IN: &[u8] = b"fuzz stand-in for perception.onnx (ModelBundle::load only hashes it)";

struct Base {
    dir: PathBuf,
    manifest_text: Vec<u8>,
    manifest: Manifest,
    weights: Vec<u8>,
    moves: usize,
}

struct Setup {
    bases: [Base; 2],
    /// The real graph's SHA-256, as the default manifest lists it.
    real_onnx: String,
    stand_in: String,
    work: PathBuf,
}

fn write_base(dir: &Path, manifest: &[u8], adaptation: &[u8], weights: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(MANIFEST_FILE), manifest).unwrap();
    std::fs::write(dir.join(ADAPTATION_FILE), adaptation).unwrap();
    std::fs::write(dir.join(WEIGHTS_FILE), weights).unwrap();
    std::fs::write(dir.join(PERCEPTION_FILE), STAND_IN).unwrap();
}

fn tiny_weights(arch: &Architecture) -> Vec<u8> {
    let mut words: Vec<f32> = header_words(arch).unwrap().iter().map(|&w| f32::from_bits(w)).collect();
    let payload = arch.layout().unwrap().payload;
    words.extend((0..payload).map(|i| ((i % 7) as f32 - 3.0) * 0.05));
    words.push(f32::from_bits(crc32_words(&words)));
    words.iter().flat_map(|w| w.to_bits().to_le_bytes()).collect()
}

fn setup() -> &'static Setup {
    static SETUP: OnceLock<Setup> = OnceLock::new();
    SETUP.get_or_init(|| {
        let models = common::workspace_root().join("models/default");
        let text = std::fs::read(models.join(MANIFEST_FILE)).expect("models/default/manifest.json");
        let adaptation = std::fs::read(models.join(ADAPTATION_FILE)).unwrap();
        let weights = std::fs::read(models.join(WEIGHTS_FILE)).unwrap();
        let mut value: serde_json::Value = serde_json::from_slice(&text).unwrap();
        let real_onnx = value["files"][PERCEPTION_FILE].as_str().unwrap().to_string();
        let stand_in = sha256_hex(STAND_IN);
        value["files"][PERCEPTION_FILE] = stand_in.clone().into();
        // The bases are f32 folders (the int8 file's format is fuzzed by `native_weights`): the
        // shipped manifest's int8 section and file go.
        value.as_object_mut().unwrap().remove("int8");
        value["files"].as_object_mut().unwrap().remove(INT8_WEIGHTS_FILE);
        let default_text = serde_json::to_vec_pretty(&value).unwrap();

        // The tiny model: the default manifest with 8 x 8 views and state 1.
        let arch = Architecture { image: 8, blocks: 1, form: BlockForm::Conv, filters: 1, moves: 25, move_embedding: 1, fusion: 1, hidden: 1 };
        let tiny = tiny_weights(&arch);
        let mut small = value.clone();
        small["hidden"] = 1.into();
        small["image"]["size"] = 8.into();
        small["native"]["weights_bytes"] = tiny.len().into();
        small["native"]["arena_bytes"] = (arch.arena_len() * 4).into();
        small["files"][WEIGHTS_FILE] = sha256_hex(&tiny).into();
        let small_text = serde_json::to_vec_pretty(&small).unwrap();

        let root = common::scratch();
        let mut bases = Vec::new();
        for (name, text, weights) in [("default", default_text, weights), ("tiny", small_text, tiny)] {
            let dir = root.join(name);
            write_base(&dir, &text, &adaptation, &weights);
            let manifest: Manifest = serde_json::from_slice(&text).unwrap();
            let moves = manifest.move_set().unwrap().len();
            // The bases themselves must load: otherwise the target tests nothing.
            ModelBundle::load(&dir).unwrap_or_else(|e| panic!("base {name} does not load: {e}"));
            bases.push(Base { dir, manifest_text: text, manifest, weights, moves });
        }
        let work = root.join("work");
        std::fs::create_dir_all(&work).unwrap();
        let bases: [Base; 2] = bases.try_into().ok().unwrap();
        Setup { bases, real_onnx, stand_in, work }
    })
}

/// Lays out the work folder: every file a link to the base's, except `name`, written as `bytes`.
fn lay_out(setup: &Setup, base: &Base, replaced: &[(&str, &[u8])]) {
    for name in [MANIFEST_FILE, ADAPTATION_FILE, WEIGHTS_FILE, PERCEPTION_FILE] {
        let path = setup.work.join(name);
        let _ = std::fs::remove_file(&path);
        match replaced.iter().find(|(n, _)| *n == name) {
            Some((_, bytes)) => std::fs::write(&path, bytes).unwrap(),
            None => std::os::unix::fs::symlink(base.dir.join(name), &path).unwrap(),
        }
    }
}

/// The base manifest with `files[name]` set to the hash of `bytes`.
fn rehashed_manifest(base: &Base, name: &str, bytes: &[u8]) -> Vec<u8> {
    let mut value: serde_json::Value = serde_json::from_slice(&base.manifest_text).unwrap();
    value["files"][name] = sha256_hex(bytes).into();
    serde_json::to_vec_pretty(&value).unwrap()
}

fn fix_crc(bytes: &mut [u8]) {
    if bytes.len() >= 8 && bytes.len() % 4 == 0 {
        let words: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        let crc = crc32_words(&words[..words.len() - 1]);
        let n = bytes.len();
        bytes[n - 4..].copy_from_slice(&crc.to_le_bytes());
    }
}

/// Replaces the real graph's hash by the stand-in's, byte for byte (both are 64 hex digits).
fn substitute_onnx_hash(setup: &Setup, manifest: &mut [u8]) {
    let (from, to) = (setup.real_onnx.as_bytes(), setup.stand_in.as_bytes());
    let mut i = 0;
    while i + from.len() <= manifest.len() {
        if &manifest[i..i + from.len()] == from {
            manifest[i..i + from.len()].copy_from_slice(to);
            i += from.len();
        } else {
            i += 1;
        }
    }
}

/// The manifest with every `files` entry naming a file of the folder re-hashed (when it parses).
fn rehash_all(setup: &Setup, base: &Base, manifest: &[u8]) -> Option<Vec<u8>> {
    let mut value: serde_json::Value = serde_json::from_slice(manifest).ok()?;
    let files = value.get_mut("files")?.as_object_mut()?;
    for (name, hash) in files.iter_mut() {
        if name.contains('/') || name.contains('\0') || name == "." || name == ".." || name.is_empty() {
            continue;
        }
        let path = base.dir.join(name);
        if let Ok(bytes) = std::fs::read(path) {
            *hash = sha256_hex(&bytes).into();
        }
    }
    let _ = setup;
    serde_json::to_vec(&value).ok()
}

fn use_bundle(bundle: &ModelBundle) {
    let size = bundle.manifest.image.size;
    let pixels: Vec<u8> = (0..size * size).map(|i| i as u8).collect();
    let values = bundle.normalize(&pixels);
    assert_eq!(values.len(), pixels.len());
    assert_eq!(bundle.adaptation.step_sizes.len(), bundle.manifest.adaptation.steps);
    assert_eq!(bundle.weights.is_some(), bundle.manifest.native.is_some());
    if let Some(words) = &bundle.weights {
        let model = NativeModel::new(&words[..]).expect("load checked the weights");
        let arch = *model.architecture();
        assert_eq!((arch.image, arch.hidden, arch.moves), (size, bundle.manifest.hidden, bundle.moves.len()));
        let mut engine = NativeEngine::with_kernels(model, vec![0f32; arch.arena_len()], Kernels::detect())
            .expect("an arena of arena_len values");
        let mut state = vec![0f32; engine.hidden()];
        let mut logits = vec![0f32; engine.move_count()];
        engine.step(&values, bundle.moves.null_index(), &mut state, &mut logits).expect("consistent buffers");
    }
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 2 {
        return;
    }
    let setup = setup();
    let (which, flags, payload) = (data[0], data[1], &data[2..]);
    let base = &setup.bases[usize::from(which & 4 != 0)];
    let rehash = flags & 1 != 0;
    match which & 3 {
        0 => {
            let mut manifest = payload.to_vec();
            substitute_onnx_hash(setup, &mut manifest);
            if rehash {
                if let Some(m) = rehash_all(setup, base, &manifest) {
                    manifest = m;
                }
            }
            lay_out(setup, base, &[(MANIFEST_FILE, &manifest)]);
        }
        1 => {
            let manifest =
                if rehash { rehashed_manifest(base, ADAPTATION_FILE, payload) } else { base.manifest_text.clone() };
            lay_out(setup, base, &[(MANIFEST_FILE, &manifest), (ADAPTATION_FILE, payload)]);
        }
        mode => {
            let mut weights = if mode == 2 {
                payload.to_vec()
            } else {
                let Some((offset, patch)) = payload.split_first_chunk::<4>() else { return };
                let mut w = base.weights.clone();
                let at = u32::from_le_bytes(*offset) as usize % (w.len() + 1);
                let end = at + patch.len();
                if end > w.len() {
                    w.resize(end, 0);
                }
                w[at..end].copy_from_slice(patch);
                if flags & 4 != 0 {
                    w.truncate(end);
                }
                w
            };
            if flags & 2 != 0 {
                fix_crc(&mut weights);
            }
            // The weights check on its own, against the base manifest.
            let _ = check_weights(&weights, &base.manifest, base.moves, Precision::F32);
            let manifest =
                if rehash { rehashed_manifest(base, WEIGHTS_FILE, &weights) } else { base.manifest_text.clone() };
            lay_out(setup, base, &[(MANIFEST_FILE, &manifest), (WEIGHTS_FILE, &weights)]);
        }
    }
    if let Ok(bundle) = ModelBundle::load(&setup.work) {
        use_bundle(&bundle);
    }
});
