//! `dataset::ViewGridDataset::open` on fuzzed dataset files, then every accessor on what opens.
//!
//! Input: `[mode] ...`
//! - even `mode`: the rest is the file.
//! - odd `mode`: the rest is `arbitrary` data for [`Built`]: a view-grid dataset assembled from
//!   fuzz-chosen grid, sizes, classes, objects, tensors and metadata, its `sha256` computed as
//!   the reader checks it (unless overridden), so that checksummed-but-inconsistent files get
//!   past the checksum.
//!
//! What opens is read in full: every object's views, every view at every pose of the grid,
//! visibility and `hidden`, the per-class object lists (and one past the end), name look-ups.
#![no_main]

mod common;

use std::collections::HashMap;

use arbitrary::{Arbitrary, Unstructured};
use libfuzzer_sys::fuzz_target;
use metaview_runtime::data::dataset::ViewGridDataset;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

#[derive(Arbitrary, Debug)]
struct Object {
    name: String,
    class: u8,
    source: String,
}

#[derive(Arbitrary, Debug)]
struct Tensor {
    shape: Option<Vec<u16>>,
    dtype: Option<u8>,
    absent: bool,
}

#[derive(Arbitrary, Debug)]
struct Built {
    /// `Some`: these elevations; `None`: `elevation_count` evenly spaced.
    elevations: Option<Vec<f32>>,
    elevation_count: u8,
    azimuths: u8,
    image_size: u8,
    classes: Vec<String>,
    objects: Vec<Object>,
    /// Tensor labels differing from the objects' classes now and then.
    label_override: Option<(u8, u32)>,
    views: Tensor,
    labels: Tensor,
    visibility: Option<Tensor>,
    pixels: Vec<u8>,
    version: Option<String>,
    /// Metadata entries replaced by fuzzed text (key index, text).
    replace: Vec<(u8, String)>,
    drop_entry: Option<u8>,
    sha256: Option<String>,
}

const KEYS: [&str; 10] = [
    "format",
    "format_version",
    "grid_elevations_deg",
    "grid_azimuths",
    "image_size",
    "classes",
    "objects",
    "provenance",
    "sha256",
    "extra",
];

fn dtype(code: u8) -> Dtype {
    [Dtype::U8, Dtype::U32, Dtype::F32, Dtype::I8, Dtype::U16, Dtype::BOOL, Dtype::F64][code as usize % 7]
}

fn byte_len(shape: &[usize], dtype: Dtype) -> Option<usize> {
    shape.iter().try_fold(dtype.bitsize() / 8, |a, &d| a.checked_mul(d)).filter(|&n| n <= 4 << 20)
}

fn fill(pattern: &[u8], len: usize) -> Vec<u8> {
    if pattern.is_empty() {
        return (0..len).map(|i| (i * 37 % 251) as u8).collect();
    }
    (0..len).map(|i| pattern[i % pattern.len()]).collect()
}

fn sha(parts: &[&[u8]]) -> String {
    metaview_runtime::model_folder::sha256_hex(&parts.concat())
}

fn build(b: &Built) -> Option<Vec<u8>> {
    let elevations: Vec<f32> = match &b.elevations {
        Some(list) => list.iter().take(17).copied().collect(),
        None => {
            let k = (b.elevation_count % 6) as usize;
            (0..k).map(|i| if k == 1 { 0.0 } else { -60.0 + 120.0 / (k - 1) as f32 * i as f32 }).collect()
        }
    };
    let (e, a, s) = (elevations.len(), (b.azimuths % 13) as usize, (b.image_size % 9) as usize);
    let objects: Vec<&Object> = b.objects.iter().take(6).collect();
    let n = objects.len();
    let mut labels: Vec<u32> = objects.iter().map(|o| u32::from(o.class % 8)).collect();
    if let Some((i, v)) = b.label_override {
        if n > 0 {
            labels[i as usize % n] = v;
        }
    }
    let shape = |t: &Tensor, default: Vec<usize>| -> Vec<usize> {
        t.shape.as_ref().map_or(default, |s| s.iter().take(6).map(|&x| x as usize).collect())
    };
    let v_shape = shape(&b.views, vec![n, e, a, s, s]);
    let v_dtype = b.views.dtype.map_or(Dtype::U8, dtype);
    let views = fill(&b.pixels, byte_len(&v_shape, v_dtype)?);
    let l_shape = shape(&b.labels, vec![n]);
    let l_dtype = b.labels.dtype.map_or(Dtype::U32, dtype);
    let mut label_bytes: Vec<u8> = labels.iter().flat_map(|l| l.to_le_bytes()).collect();
    label_bytes.resize(byte_len(&l_shape, l_dtype)?, 0);
    let visibility = match &b.visibility {
        None => None,
        Some(t) => {
            let vs = shape(t, vec![n, e, a]);
            let vd = t.dtype.map_or(Dtype::U8, dtype);
            let bytes = fill(&b.pixels.iter().rev().copied().collect::<Vec<_>>(), byte_len(&vs, vd)?);
            Some((vs, vd, bytes, t.absent))
        }
    };
    let records: Vec<serde_json::Value> =
        objects.iter().map(|o| serde_json::json!({"name": o.name, "class": o.class % 8, "source": o.source})).collect();
    let classes: Vec<&String> = b.classes.iter().take(10).collect();
    let checksum = match &visibility {
        Some((_, _, bytes, false)) => sha(&[&views, &label_bytes, bytes]),
        _ => sha(&[&views, &label_bytes]),
    };
    let mut metadata: HashMap<String, String> = HashMap::from([
        ("format".into(), "metaview.view-grid-dataset".into()),
        ("format_version".into(), b.version.clone().unwrap_or_else(|| "2".into())),
        ("grid_elevations_deg".into(), serde_json::to_string(&elevations).unwrap_or_else(|_| "[]".into())),
        ("grid_azimuths".into(), a.to_string()),
        ("image_size".into(), s.to_string()),
        ("classes".into(), serde_json::to_string(&classes).unwrap()),
        ("objects".into(), serde_json::to_string(&records).unwrap()),
        ("provenance".into(), r#"{"command":"fuzz"}"#.into()),
        ("sha256".into(), b.sha256.clone().unwrap_or(checksum)),
    ]);
    for (k, text) in b.replace.iter().take(3) {
        metadata.insert(KEYS[*k as usize % KEYS.len()].into(), text.clone());
    }
    if let Some(k) = b.drop_entry {
        metadata.remove(KEYS[k as usize % KEYS.len()]);
    }
    let mut tensors = Vec::new();
    if !b.views.absent {
        tensors.push(("views", TensorView::new(v_dtype, v_shape, &views).ok()?));
    }
    if !b.labels.absent {
        tensors.push(("labels", TensorView::new(l_dtype, l_shape, &label_bytes).ok()?));
    }
    if let Some((vs, vd, bytes, false)) = &visibility {
        tensors.push(("visibility", TensorView::new(*vd, vs.clone(), bytes).ok()?));
    }
    safetensors::serialize(tensors, Some(metadata)).ok()
}

fn touch(d: &ViewGridDataset) {
    let grid = *d.grid();
    let size = d.image_size();
    assert_eq!(d.labels().len(), d.len());
    assert_eq!(d.objects().len(), d.len());
    let _ = (d.path(), d.provenance().len(), d.is_empty(), d.has_visibility());
    let mut total = 0usize;
    for o in 0..d.len() {
        let all = d.object_views(o);
        assert_eq!(all.len(), grid.view_count() * size * size);
        for pose in grid.poses() {
            let view = d.view(o, pose);
            assert_eq!(view.len(), size * size);
            total = total.wrapping_add(view.iter().map(|&p| p as usize).sum::<usize>());
            if let Some(v) = d.visibility(o, pose) {
                assert!((0.0..=1.0).contains(&v));
            }
            let _ = d.hidden(o, pose);
        }
        let name = &d.objects()[o].name;
        assert!(d.find_object(name).is_some());
    }
    for c in 0..=d.classes().len() {
        for &o in d.objects_of_class(c) {
            assert!(o < d.len());
        }
    }
    for name in d.classes() {
        assert!(d.class_index(name).is_some());
    }
    std::hint::black_box(total);
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let file = if mode % 2 == 0 {
        rest.to_vec()
    } else {
        let Ok(built) = Built::arbitrary(&mut Unstructured::new(rest)) else { return };
        match build(&built) {
            Some(f) => f,
            None => return,
        }
    };
    let path = common::write_scratch("fuzz.safetensors", &file);
    if let Ok(dataset) = ViewGridDataset::open(&path) {
        touch(&dataset);
    }
});
