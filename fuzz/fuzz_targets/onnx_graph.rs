//! The tract engine's loader (`TractEngine::new`, behind its allow-list) on a `perception.onnx`
//! made from the input, in the shipped model's bundle.
//!
//! Input: `[mode] payload...`
//! - `mode & 1 == 0`: the payload is the whole graph file;
//! - `mode & 1 == 1`: the payload is `offset (u32 LE)` then bytes written over the shipped graph
//!   at `offset % (len + 1)` (mutations of a real graph: dims, attributes, op names).
//!
//! On success the engine runs one glimpse. Whatever the graph, the loader returns an error or
//! an engine; an abort (a huge allocation) or a panic is a finding.
#![no_main]

mod common;

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use metaview_runtime::engine::{PerceptionEngine, TractEngine};
use metaview_runtime::model_folder::ModelBundle;

fn shipped() -> &'static ModelBundle {
    static BUNDLE: OnceLock<ModelBundle> = OnceLock::new();
    BUNDLE.get_or_init(|| ModelBundle::load(&common::workspace_root().join("models/default")).expect("models/default"))
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, payload)) = data.split_first() else { return };
    let base = shipped();
    let graph = if mode & 1 == 0 {
        payload.to_vec()
    } else {
        let Some((offset, patch)) = payload.split_first_chunk::<4>() else { return };
        let mut graph = base.perception.clone();
        let at = u32::from_le_bytes(*offset) as usize % (graph.len() + 1);
        let end = (at + patch.len()).min(graph.len());
        graph[at..end].copy_from_slice(&patch[..end - at]);
        graph
    };
    let mut bundle = base.clone();
    bundle.perception = graph;
    if let Ok(mut engine) = TractEngine::new(&bundle) {
        let s = bundle.manifest.image.size;
        let (h, m) = (bundle.manifest.hidden, bundle.moves.len());
        let (mut state, mut logits) = (vec![0.0f32; h], vec![0.0f32; m]);
        let _ = engine.step(&vec![0.5; s * s], 0, &mut state, &mut logits);
    }
});
