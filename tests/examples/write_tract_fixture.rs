//! Writes `runtime/core/tests/fixtures/tract-glimpses.bin`: 256 walks of 4 glimpses of real INFOMR
//! views, each walk from a random state, with random previous moves, through tract on the shipped
//! model (the format is written down in `runtime/core/tests/tract_fixture.rs`). Run it after the
//! shipped model changes, on a 32-pixel view-grid dataset:
//!
//! ```sh
//! cargo run -p metaview-tests --example write_tract_fixture -- runs/infomr-pca.safetensors
//! ```

use metaview_core::perception::PerceptionEngine;
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::engine::TractEngine;
use metaview_runtime::model_folder::ModelBundle;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn main() -> std::process::ExitCode {
    metaview_runtime::process::exit_code(run())
}

fn run() -> anyhow::Result<()> {
    let Some(dataset) = std::env::args_os().nth(1) else {
        anyhow::bail!("usage: write_tract_fixture DATASET (a 32-pixel view-grid dataset)");
    };
    let dataset = ViewGridDataset::open(std::path::Path::new(&dataset))?;
    let model = metaview_tests::shipped_model();
    let bundle = ModelBundle::load(&model)?;
    let mut tract = TractEngine::new(&bundle)?;
    let (h, m, side) = (bundle.manifest.hidden, bundle.moves.len(), bundle.manifest.image.size);
    anyhow::ensure!(dataset.image_size() == side, "the dataset's views are not {side} x {side}");
    let weights = std::fs::read(model.join("perception.weights"))?;
    let words: Vec<f32> = weights.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let mut out = Vec::new();
    let put = |out: &mut Vec<u8>, v: u32| out.extend_from_slice(&v.to_le_bytes());
    out.extend_from_slice(b"MVTG");
    for v in [1, metaview_core::native::format::crc32_words(&words), 256, 4, side as u32, h as u32, m as u32] {
        put(&mut out, v);
    }
    for v in [bundle.manifest.image.scale, bundle.manifest.image.offset] {
        put(&mut out, v.to_bits());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(1024);
    for _ in 0..256 {
        let object = rng.random_range(0..dataset.len());
        let mut state: Vec<f32> = (0..h).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        for v in &state {
            put(&mut out, v.to_bits());
        }
        for _ in 0..4 {
            let index = rng.random_range(0..dataset.grid().view_count());
            let pose = dataset.grid().pose_at(index).ok_or_else(|| anyhow::anyhow!("no view {index} in the grid"))?;
            let pixels = dataset.view(object, pose);
            let previous = rng.random_range(0..m);
            let mut logits = vec![0f32; m];
            tract.step(&bundle.normalize(pixels), previous, &mut state, &mut logits)?;
            out.extend_from_slice(pixels);
            put(&mut out, previous as u32);
            for v in state.iter().chain(&logits) {
                put(&mut out, v.to_bits());
            }
        }
    }
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/core/tests/fixtures/tract-glimpses.bin");
    metaview_runtime::atomic::write_atomically(&path, &out)?;
    eprintln!("{}: {} bytes", path.display(), out.len());
    Ok(())
}
