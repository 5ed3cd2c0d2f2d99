//! The simulated world on the real data sets: genuine ModelNet OFF files, COIL-20 photographs and
//! INFOMR meshes with the canonical class split.

use metaview_core::GridSpec;
use metaview_firmware_sim::catalog::{render_catalog, BulkRender, Catalog};
use metaview_firmware_sim::coil::import_coil;
use metaview_firmware_sim::mesh::{load_mesh, Alignment};
use metaview_firmware_sim::render::RenderOptions;
use metaview_runtime::data::dataset::ViewGridDataset;
use metaview_runtime::data::split::{ClassSplit, SplitPart};
use metaview_tests::shared_data;

#[test]
fn every_modelnet_sample_parses_and_renders() {
    let Some(data) = shared_data() else { return };
    let catalog = Catalog::scan(&data.join("modelnet-samples")).unwrap();
    assert_eq!(catalog.entries.len(), 20);
    assert_eq!(catalog.classes.len(), 10);
    let mut glued = 0;
    for entry in &catalog.entries {
        let metaview_firmware_sim::catalog::MeshSource::File(path) = &entry.source else { unreachable!() };
        let header = std::fs::read_to_string(path).unwrap();
        if header.starts_with("OFF") && !header.starts_with("OFF\n") && !header.starts_with("OFF\r") {
            glued += 1;
        }
        let mut mesh = load_mesh(path).unwrap_or_else(|e| panic!("{e}"));
        let declared: Vec<usize> = header
            .lines()
            .map(|l| l.trim_start_matches("OFF").trim())
            .find(|l| !l.is_empty())
            .unwrap()
            .split_whitespace()
            .take(2)
            .map(|t| t.parse().unwrap())
            .collect();
        assert_eq!(mesh.positions.len(), declared[0], "{}", path.display());
        assert!(mesh.triangles.len() >= declared[1], "{}", path.display());
        mesh.prepare(Alignment::Pca).unwrap();
    }
    assert!(glued > 0, "the samples include the glued `OFF<counts>` header quirk");
    let settings = BulkRender {
        grid: GridSpec::PAPER,
        options: RenderOptions::default(),
        alignment: Alignment::None,
        skip_invalid: false,
        occluder: None,
        augment: None,
    };
    let rendered = render_catalog(&catalog, &settings, &|| {}).unwrap();
    assert_eq!(rendered.dataset.len(), 20);
}

#[test]
fn coil_photos_import_onto_the_turntable_grid() {
    let Some(data) = shared_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("coil.safetensors");
    import_coil(&data.join("coil-20"), &GridSpec::TURNTABLE, 32, None).unwrap().write(&path).unwrap();
    let d = ViewGridDataset::open(&path).unwrap();
    assert_eq!((d.len(), d.classes().len(), d.grid().view_count()), (20, 20, 12));
    assert_eq!(d.classes()[0], "obj1");
    assert_eq!(d.classes()[19], "obj20");
    // Azimuth j of object 1 is photo obj1__<6j>.png, resized to 32 x 32.
    for j in [0usize, 5, 11] {
        let photo = image::open(data.join(format!("coil-20/obj1__{}.png", 6 * j))).unwrap();
        let want = metaview_runtime::view::to_view(&photo, 32);
        assert_eq!(d.view(0, d.grid().pose(0, j).unwrap()), want.as_slice(), "azimuth {j}");
    }
    // Turning the table changes the picture.
    assert_ne!(d.view(0, d.grid().pose(0, 0).unwrap()), d.view(0, d.grid().pose(0, 3).unwrap()));
}

#[test]
fn infomr_slice_renders_and_fits_the_canonical_split() {
    let Some(data) = shared_data() else { return };
    let split = ClassSplit::load(&data.join("infomr-split.json")).unwrap();
    assert_eq!((split.meta_train.len(), split.meta_val.len(), split.meta_test.len()), (39, 6, 10));
    let mut catalog = Catalog::scan(&data.join("infomr")).unwrap();
    assert_eq!(catalog.classes.len(), 55);
    assert_eq!(catalog.entries.len(), 2024);
    // Every split class is a class of the data set.
    for part in SplitPart::ALL {
        for class in split.part(part) {
            assert!(catalog.classes.contains(class), "{class}");
        }
    }
    // Render one small class of each part, then map the split onto the dataset.
    let keep: Vec<String> = ["Cup", "Glasses", "Hat"].map(String::from).to_vec();
    catalog.retain_classes(&keep);
    let settings = BulkRender {
        grid: GridSpec::PAPER,
        options: RenderOptions::default(),
        alignment: Alignment::Pca,
        skip_invalid: false,
        occluder: None,
        augment: None,
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("slice.safetensors");
    let rendered = render_catalog(&catalog, &settings, &|| {}).unwrap();
    rendered.dataset.write(&path).unwrap();
    let d = ViewGridDataset::open(&path).unwrap();
    assert_eq!(d.classes(), keep.as_slice());
    let sub = ClassSplit {
        meta_train: vec!["Cup".into()],
        meta_val: vec!["Glasses".into()],
        meta_test: vec!["Hat".into()],
        seed: None,
    };
    assert_eq!(sub.class_indices(&d, SplitPart::MetaTest).unwrap(), vec![2]);
    assert!(split.class_indices(&d, SplitPart::MetaTrain).is_err(), "the full split names classes this slice lacks");
    // Every object shows up in every view, and its views are not all the same.
    for o in 0..d.len() {
        let views = d.object_views(o);
        let per = d.image_size() * d.image_size();
        for v in views.chunks(per) {
            assert!(v.iter().any(|&p| p > 0), "object {} has an empty view", d.objects()[o].name);
        }
        assert!(
            views.chunks(per).any(|v| v != &views[..per]),
            "object {} looks the same from everywhere",
            d.objects()[o].name
        );
    }
}

/// The conversion as it was before frames were cropped first and JPEG was DCT-scaled: the image
/// crate's full decode, whole-frame gray, crop, triangle resize.
fn old_conversion(bytes: &[u8], size: u32) -> Vec<u8> {
    let gray = image::load_from_memory(bytes).unwrap().to_luma8();
    let (w, h) = gray.dimensions();
    let side = w.min(h);
    let square = image::imageops::crop_imm(&gray, (w - side) / 2, (h - side) / 2, side, side).to_image();
    image::imageops::resize(&square, size, size, image::imageops::FilterType::Triangle).into_raw()
}

#[test]
fn coil_photographs_as_camera_frames_convert_as_before_within_the_stated_tolerance() {
    use metaview_runtime::view::{decode_to_view, JPEG_SCALED_TOLERANCE};
    let Some(data) = shared_data() else { return };
    let mut worst = 0u8;
    let mut total = 0f64;
    let mut count = 0usize;
    for object in [1, 4, 5, 9, 13, 17, 20] {
        for pose in [0, 18, 40] {
            let path = data.join(format!("coil-20/obj{object}__{pose}.png"));
            let photo = image::open(&path).unwrap().to_rgb8();
            // The photograph filling the middle of a 640 x 480 camera frame, as JPEG and PNG.
            let big = image::imageops::resize(&photo, 480, 480, image::imageops::FilterType::Triangle);
            let mut frame = image::RgbImage::from_pixel(640, 480, image::Rgb([40, 40, 40]));
            image::imageops::overlay(&mut frame, &big, 80, 0);
            for format in [image::ImageFormat::Jpeg, image::ImageFormat::Png] {
                let mut bytes = std::io::Cursor::new(Vec::new());
                image::DynamicImage::ImageRgb8(frame.clone()).write_to(&mut bytes, format).unwrap();
                let bytes = bytes.into_inner();
                let new = decode_to_view(&bytes, 32).unwrap();
                let old = old_conversion(&bytes, 32);
                let diffs: Vec<u8> = new.iter().zip(&old).map(|(a, b)| a.abs_diff(*b)).collect();
                let max = *diffs.iter().max().unwrap();
                if format == image::ImageFormat::Png {
                    assert!(max <= 1, "{}: PNG frames convert as before to one level, got {max}", path.display());
                } else {
                    worst = worst.max(max);
                    total += diffs.iter().map(|&d| d as f64).sum::<f64>();
                    count += diffs.len();
                }
            }
        }
    }
    let mean = total / count as f64;
    eprintln!("DCT-scaled JPEG against the full decode: max {worst} levels, mean {mean:.2}");
    assert!(worst <= JPEG_SCALED_TOLERANCE, "max {worst} levels above the stated {JPEG_SCALED_TOLERANCE}");
    assert!(mean <= 1.5, "mean {mean:.2} levels");
}
