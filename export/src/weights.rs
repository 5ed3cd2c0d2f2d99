//! The native engine's weights file, made from the perception graph's initializers (so the ONNX
//! graph and the weights file hold the same numbers by construction), rearranged into the
//! layouts of `metaview_core::native::format` (the convolutions after the first
//! transformed into the Winograd domain).

use std::collections::HashMap;

use metaview_core::native::format::{crc32_words, header_words, winograd_filter, Architecture, BlockForm};
use metaview_core::native::WeightsError;
use tract_onnx::pb::{tensor_proto::DataType, ModelProto, TensorProto};

/// Why the perception graph's initializers do not make a weights file.
#[derive(Debug, thiserror::Error)]
pub enum GraphWeightsError {
    #[error("the ONNX model has no graph")]
    NoGraph,
    #[error("initializer `{0}`: a negative dimension")]
    NegativeDim(String),
    #[error("initializer `{0}`: raw data is not a whole number of floats")]
    RawData(String),
    #[error("perception.onnx has no initializer `{0}`")]
    Missing(String),
    #[error("encoder.0.conv.weight has no dims")]
    NoDims,
    #[error("perception.onnx: move_embedding, fusion and gru.hidden weights must be matrices")]
    NotMatrices,
    #[error("perception.onnx: {0}")]
    Architecture(WeightsError),
    #[error("perception.onnx: `{name}` has shape {found:?}, the architecture implies {shape:?}")]
    Shape { name: String, found: Vec<usize>, shape: Vec<usize> },
    #[error(transparent)]
    Layout(#[from] WeightsError),
    #[error("weights file: {written} words written, the layout has {expected}")]
    Length { written: usize, expected: usize },
}

type Result<T, E = GraphWeightsError> = std::result::Result<T, E>;

/// A float initializer: its dims and values.
type Initializer = (Vec<usize>, Vec<f32>);

/// The graph's float initializers by name.
fn initializers(graph: &ModelProto) -> Result<HashMap<&str, Initializer>> {
    let g = graph.graph.as_ref().ok_or(GraphWeightsError::NoGraph)?;
    let mut out = HashMap::new();
    for t in &g.initializer {
        if t.data_type != DataType::Float as i32 {
            continue;
        }
        let dims: Vec<usize> = t
            .dims
            .iter()
            .map(|&d| usize::try_from(d))
            .collect::<Result<_, _>>()
            .map_err(|_| GraphWeightsError::NegativeDim(t.name.clone()))?;
        out.insert(t.name.as_str(), (dims, float_values(t)?));
    }
    Ok(out)
}

fn float_values(t: &TensorProto) -> Result<Vec<f32>> {
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    if t.raw_data.len() % 4 != 0 {
        return Err(GraphWeightsError::RawData(t.name.clone()));
    }
    Ok(t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Reads the architecture off the initializers' shapes (`image`: the manifest's view side) and
/// checks that they agree with each other.
pub fn architecture(graph: &ModelProto, image: usize) -> Result<Architecture> {
    let init = initializers(graph)?;
    let dims = |name: &str| -> Result<&Vec<usize>> {
        Ok(&init.get(name).ok_or_else(|| GraphWeightsError::Missing(name.to_string()))?.0)
    };
    let blocks = (0..).take_while(|i| init.contains_key(format!("encoder.{i}.conv.weight").as_str())).count();
    let filters = *dims("encoder.0.conv.weight")?.first().ok_or(GraphWeightsError::NoDims)?;
    let embedding = dims("move_embedding.weight")?;
    let (fusion, hidden) = (dims("fusion.weight")?, dims("gru.hidden.weight")?);
    if embedding.len() != 2 || fusion.len() != 2 || hidden.len() != 2 {
        return Err(GraphWeightsError::NotMatrices);
    }
    // A residual block's second convolution has its own initializers (see `crate::onnx`).
    let form = if init.contains_key("encoder.0.conv2.weight") { BlockForm::Residual } else { BlockForm::Conv };
    let arch = Architecture {
        image,
        blocks,
        form,
        filters,
        moves: embedding[1],
        move_embedding: embedding[0],
        fusion: fusion[0],
        hidden: hidden[1],
    };
    arch.validate().map_err(GraphWeightsError::Architecture)?;
    let (f, h, u) = (arch.filters, arch.hidden, arch.fusion);
    let mut expected: Vec<(String, Vec<usize>)> = Vec::new();
    for i in 0..blocks {
        expected.push((format!("encoder.{i}.conv.weight"), vec![f, arch.channels_in(i), 3, 3]));
        expected.push((format!("encoder.{i}.conv.bias"), vec![f]));
        if form == BlockForm::Residual {
            expected.push((format!("encoder.{i}.conv2.weight"), vec![f, f, 3, 3]));
            expected.push((format!("encoder.{i}.conv2.bias"), vec![f]));
        }
    }
    expected.extend([
        ("move_embedding.bias".to_string(), vec![arch.move_embedding]),
        ("fusion.weight".to_string(), vec![u, arch.fusion_input()]),
        ("fusion.bias".to_string(), vec![u]),
        ("gru.input.weight".to_string(), vec![3 * h, u]),
        ("gru.input.bias".to_string(), vec![3 * h]),
        ("gru.hidden.weight".to_string(), vec![3 * h, h]),
        ("gru.hidden.bias".to_string(), vec![3 * h]),
        ("policy.weight".to_string(), vec![arch.moves, h]),
        ("policy.bias".to_string(), vec![arch.moves]),
    ]);
    for (name, shape) in expected {
        let found = dims(&name)?;
        if *found != shape {
            return Err(GraphWeightsError::Shape { name, found: found.clone(), shape });
        }
    }
    Ok(arch)
}

/// The weights file (bytes) of `graph` for `arch` (from [`architecture`]).
pub fn weights_file(graph: &ModelProto, arch: &Architecture) -> Result<Vec<u8>> {
    let init = initializers(graph)?;
    let get = |name: &str| -> &[f32] { &init[name].1 };
    let mut words: Vec<f32> = header_words(arch)?.iter().map(|&w| f32::from_bits(w)).collect();
    let f = arch.filters;
    // ONNX [out][in][ky][kx], `cin` inputs: direct [ky][kx][in][out], or the Winograd domain
    // [16][in][out].
    let filters = |words: &mut Vec<f32>, w: &[f32], cin: usize, winograd: bool| {
        let filter = |o: usize, c: usize| -> [f32; 9] { std::array::from_fn(|k| w[(o * cin + c) * 9 + k]) };
        if !winograd {
            for k in 0..9 {
                for c in 0..cin {
                    words.extend((0..f).map(|o| filter(o, c)[k]));
                }
            }
            return;
        }
        let u: Vec<Vec<[f32; 16]>> =
            (0..cin).map(|c| (0..f).map(|o| winograd_filter(&filter(o, c))).collect()).collect();
        for xi in 0..16 {
            for row in &u {
                words.extend(row.iter().map(|t| t[xi]));
            }
        }
    };
    for i in 0..arch.blocks {
        filters(&mut words, get(&format!("encoder.{i}.conv.weight")), arch.channels_in(i), i > 0);
        words.extend_from_slice(get(&format!("encoder.{i}.conv.bias")));
        if arch.form == BlockForm::Residual {
            filters(&mut words, get(&format!("encoder.{i}.conv2.weight")), f, true);
            words.extend_from_slice(get(&format!("encoder.{i}.conv2.bias")));
        }
    }
    // [E][M] -> [M][E]: the one-hot previous move picks a row.
    let (e, m) = (arch.move_embedding, arch.moves);
    let w = get("move_embedding.weight");
    for mv in 0..m {
        words.extend((0..e).map(|j| w[j * m + mv]));
    }
    words.extend_from_slice(get("move_embedding.bias"));
    // Fusion columns: ONNX flattens the features NCHW (c, y, x); the engine keeps them
    // channels-last (y, x, c). The move embedding's columns follow unchanged.
    let side = arch.side(arch.blocks);
    let (d, features) = (arch.fusion_input(), arch.features());
    let w = get("fusion.weight");
    for u in 0..arch.fusion {
        let row = &w[u * d..(u + 1) * d];
        for y in 0..side {
            for x in 0..side {
                words.extend((0..f).map(|c| row[(c * side + y) * side + x]));
            }
        }
        words.extend_from_slice(&row[features..]);
    }
    for name in ["fusion.bias", "gru.input.weight", "gru.input.bias", "gru.hidden.weight", "gru.hidden.bias"] {
        words.extend_from_slice(get(name));
    }
    words.extend_from_slice(get("policy.weight"));
    words.extend_from_slice(get("policy.bias"));
    let expected = arch.file_words()? - 1;
    if words.len() != expected {
        return Err(GraphWeightsError::Length { written: words.len(), expected });
    }
    let crc = crc32_words(&words);
    words.push(f32::from_bits(crc));
    Ok(words.iter().flat_map(|w| w.to_bits().to_le_bytes()).collect())
}
