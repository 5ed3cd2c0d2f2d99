//! `gallery_file::load_gallery` on fuzzed gallery files.
//!
//! Input: `[mode] ...`
//! - even `mode`: `[dim] file bytes...`: the bytes are the gallery file; `dim` picks the
//!   embedding size the caller expects (see `DIMS`); model id `fuzz-model`, one step size 0.1.
//! - odd `mode`: the rest is `arbitrary` data for [`Built`]: a safetensors file assembled from
//!   fuzz-chosen tensors, shapes, dtypes, labels and metadata whose `sha256` is computed the way
//!   the loader checks it (unless overridden), so that malformed-but-checksummed galleries reach
//!   the code after the checksum.
//!
//! A gallery that loads is used: every object classified, saved with `save_gallery` and loaded
//! again (which must succeed with the same objects), and a label removed and the head adapted.
#![no_main]

mod common;

use std::collections::HashMap;

use arbitrary::{Arbitrary, Unstructured};
use digest::checksum;
use libfuzzer_sys::fuzz_target;
use metaview_core::gallery::{Embedding, Head};
use metaview_runtime::gallery_file::{load_gallery, save_gallery};
use safetensors::tensor::TensorView;
use safetensors::Dtype;

const MODEL: &str = "fuzz-model";
const DIMS: [usize; 10] = [0, 1, 2, 3, 4, 7, 16, 256, 512, 513];

/// The loader's checksum: SHA-256 of the embeddings bytes, then the classes bytes. (Computed
/// through `sha256_hex` of the concatenation, which is the same digest.)
mod digest {
    pub fn checksum(embeddings: &[u8], classes: &[u8]) -> String {
        let mut all = Vec::with_capacity(embeddings.len() + classes.len());
        all.extend_from_slice(embeddings);
        all.extend_from_slice(classes);
        metaview_runtime::model_folder::sha256_hex(&all)
    }
}

#[derive(Arbitrary, Debug)]
enum Value {
    Small(i8),
    Special(u8),
    Any(f32),
}

impl Value {
    fn get(&self) -> f32 {
        match *self {
            Value::Small(v) => v as f32 / 16.0,
            Value::Special(k) => [
                0.0,
                -0.0,
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::MAX,
                f32::MIN,
                f32::MIN_POSITIVE,
                1e30,
                -1e30,
            ][k as usize % 10],
            Value::Any(v) => v,
        }
    }
}

#[derive(Arbitrary, Debug)]
enum Labels {
    /// A JSON list of these strings.
    List(Vec<String>),
    /// Any text as the `labels` entry.
    Text(String),
    /// `n` labels `c0`, `c1`, ...
    Numbered(u8),
}

#[derive(Arbitrary, Debug)]
struct Tensor {
    /// `None`: the right shape for the data.
    shape: Option<Vec<u16>>,
    /// `None`: the right dtype.
    dtype: Option<u8>,
    present: bool,
}

#[derive(Arbitrary, Debug)]
struct Built {
    objects: u16,
    dim_file: u8,
    /// `None`: the caller expects the file's width.
    dim_arg: Option<u8>,
    values: Vec<Value>,
    classes: Vec<u8>,
    /// Large class indices now and then.
    class_extra: Option<u32>,
    labels: Labels,
    embeddings: Tensor,
    class_tensor: Tensor,
    format: Option<String>,
    version: Option<String>,
    model: Option<String>,
    sha256: Option<String>,
    drop_entry: Option<u8>,
    step_sizes: Vec<Value>,
}

fn dtype(code: u8) -> Dtype {
    [Dtype::F32, Dtype::U32, Dtype::U8, Dtype::I32, Dtype::F16, Dtype::F64, Dtype::BOOL, Dtype::I64][code as usize % 8]
}

fn byte_len(shape: &[usize], dtype: Dtype) -> Option<usize> {
    shape.iter().try_fold(dtype.bitsize() / 8, |a, &d| a.checked_mul(d)).filter(|&n| n <= 4 << 20)
}

/// Data of exactly `len` bytes: `bytes` cut or zero-padded.
fn fit(bytes: &[u8], len: usize) -> Vec<u8> {
    let mut v = bytes[..bytes.len().min(len)].to_vec();
    v.resize(len, 0);
    v
}

fn build(b: &Built) -> Option<(Vec<u8>, usize, Vec<f32>)> {
    let n = (b.objects % 300) as usize;
    let d = DIMS[b.dim_file as usize % DIMS.len()].min(64);
    let dim_arg = b.dim_arg.map_or(d, |k| DIMS[k as usize % DIMS.len()]);
    let values: Vec<f32> = (0..n * d)
        .map(|i| if b.values.is_empty() { (i % 5) as f32 * 0.25 } else { b.values[i % b.values.len()].get() })
        .collect();
    let classes: Vec<u32> = (0..n)
        .map(|i| {
            let c = if b.classes.is_empty() { i as u32 } else { u32::from(b.classes[i % b.classes.len()]) };
            match b.class_extra {
                Some(x) if i == n / 2 => x,
                _ => c,
            }
        })
        .collect();
    let e_bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let c_bytes: Vec<u8> = classes.iter().flat_map(|v| v.to_le_bytes()).collect();
    let shape = |t: &Tensor, default: Vec<usize>| -> Vec<usize> {
        t.shape.as_ref().map_or(default, |s| s.iter().take(4).map(|&x| x as usize).collect())
    };
    let e_dtype = b.embeddings.dtype.map_or(Dtype::F32, dtype);
    let c_dtype = b.class_tensor.dtype.map_or(Dtype::U32, dtype);
    let e_shape = shape(&b.embeddings, vec![n, d]);
    let c_shape = shape(&b.class_tensor, vec![n]);
    let e_data = fit(&e_bytes, byte_len(&e_shape, e_dtype)?);
    let c_data = fit(&c_bytes, byte_len(&c_shape, c_dtype)?);
    let labels = match &b.labels {
        Labels::List(list) => serde_json::to_string(list).unwrap(),
        Labels::Text(t) => t.clone(),
        Labels::Numbered(k) => serde_json::to_string(&(0..*k).map(|i| format!("c{i}")).collect::<Vec<_>>()).unwrap(),
    };
    let mut metadata = HashMap::from([
        ("format".to_string(), b.format.clone().unwrap_or_else(|| "metaview-gallery".into())),
        ("format_version".to_string(), b.version.clone().unwrap_or_else(|| "1".into())),
        ("model".to_string(), b.model.clone().unwrap_or_else(|| MODEL.into())),
        ("labels".to_string(), labels),
        ("sha256".to_string(), b.sha256.clone().unwrap_or_else(|| checksum(&e_data, &c_data))),
    ]);
    if let Some(k) = b.drop_entry {
        let key = ["format", "format_version", "model", "labels", "sha256"][k as usize % 5];
        metadata.remove(key);
    }
    let mut views = Vec::new();
    if b.class_tensor.present || b.class_tensor.shape.is_none() {
        views.push(("classes", TensorView::new(c_dtype, c_shape, &c_data).ok()?));
    }
    if b.embeddings.present || b.embeddings.shape.is_none() {
        views.push(("embeddings", TensorView::new(e_dtype, e_shape, &e_data).ok()?));
    }
    let bytes = safetensors::serialize(views, Some(metadata)).ok()?;
    let steps: Vec<f32> = b.step_sizes.iter().take(4).map(Value::get).collect();
    Some((bytes, dim_arg, steps))
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let (file, dim, steps) = if mode % 2 == 0 {
        let Some((&d, bytes)) = rest.split_first() else { return };
        (bytes.to_vec(), DIMS[d as usize % DIMS.len()], vec![0.1f32])
    } else {
        let Ok(built) = Built::arbitrary(&mut Unstructured::new(rest)) else { return };
        match build(&built) {
            Some(b) => b,
            None => return,
        }
    };
    // Bit 1 of the mode: the normalised head instead of the state's.
    let head = if mode & 2 == 0 {
        Head::on_states(&steps)
    } else {
        Head::new(&steps, Embedding::Normalised { scale: 3.0 })
    };
    let path = common::write_scratch("fuzz.gallery", &file);
    let Ok(mut gallery) = load_gallery(&path, MODEL, dim, head) else { return };

    // A loaded gallery is usable.
    let classes = gallery.labels().len();
    let mut scores = vec![0f32; classes];
    if !gallery.is_empty() {
        for o in gallery.objects().to_vec() {
            let _ = gallery.classify(&o.embedding[..dim], metaview_core::gallery::UnknownRule::confidence(0.5), &mut scores);
        }
    }
    // Saving and loading again gives the same objects.
    let again = common::scratch().join("again.gallery");
    save_gallery(&gallery, MODEL, &again).expect("a loaded gallery saves");
    let reloaded = load_gallery(&again, MODEL, dim, head).expect("a saved gallery loads");
    assert_eq!(reloaded.len(), gallery.len());
    assert_eq!(reloaded.labels(), gallery.labels());
    // Removing a label and adapting again.
    if let Some(first) = gallery.labels().first().cloned() {
        gallery.remove(first.as_str());
        if !gallery.is_empty() {
            let _ = gallery.adapt(head);
        }
    }
});
