//! Importing real turntable photographs laid out like COIL-20: `obj<N>__<p>.png` is object `N` at
//! turntable pose `p`, azimuth `5 p` degrees, one elevation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use metaview_core::GridSpec;
use metaview_runtime::data::dataset::{DatasetBuilder, ObjectRecord};
use metaview_runtime::view::to_view;
use rayon::prelude::*;

/// Degrees between two COIL turntable poses.
pub const COIL_POSE_STEP_DEG: u32 = 5;
/// Turntable poses per object (360 / 5).
pub const COIL_POSES: u32 = 72;

/// A COIL-style folder that cannot be imported.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: no files named obj<N>__<pose>.png", path.display())]
    Empty { path: PathBuf },
    #[error("{}: cannot decode image: {message}", path.display())]
    Image { path: PathBuf, message: String },
    #[error("{}: pose {pose} is out of range (COIL poses are 0..{COIL_POSES})", path.display())]
    PoseOutOfRange { path: PathBuf, pose: u32 },
    #[error("grid {grid}: turntable photos have one elevation; use a 1xA grid")]
    NeedsOneElevation { grid: String },
    #[error("grid {grid}: its azimuth step is not a multiple of the photos' {COIL_POSE_STEP_DEG} degrees")]
    AzimuthsNotOnTurntable { grid: String },
    #[error("{}: object {object} has no photo for pose {pose} ({degrees} degrees)", dir.display())]
    MissingPose { dir: PathBuf, object: u32, pose: u32, degrees: u32 },
}

/// The turntable pose index that each grid azimuth maps to: azimuth `j` is `j * (72 / A)`.
pub fn coil_poses_for_grid(grid: &GridSpec) -> Result<Vec<u32>, ImportError> {
    if grid.elevation_count() != 1 {
        return Err(ImportError::NeedsOneElevation { grid: grid.to_string() });
    }
    let a = grid.azimuth_count() as u32;
    if COIL_POSES % a != 0 {
        return Err(ImportError::AzimuthsNotOnTurntable { grid: grid.to_string() });
    }
    Ok((0..a).map(|j| j * (COIL_POSES / a)).collect())
}

/// Parses `obj<N>__<pose>.png` into `(N, pose)`.
fn parse_name(name: &str) -> Option<(u32, u32)> {
    let stem = name.strip_prefix("obj")?.strip_suffix(".png")?;
    let (object, pose) = stem.split_once("__")?;
    Some((object.parse().ok()?, pose.parse().ok()?))
}

/// Imports every object of a COIL-style folder onto `grid` (1 x A, A dividing 72) at `size` pixels.
/// Objects are named `obj<N>`, in numeric order. Each is its own class, or with `one_class` all
/// are instances of that one class (for intra-instance tasks).
pub fn import_coil(
    dir: &Path,
    grid: &GridSpec,
    size: u32,
    one_class: Option<&str>,
) -> Result<DatasetBuilder, ImportError> {
    let poses = coil_poses_for_grid(grid)?;
    let io = |source| ImportError::Io { path: dir.to_path_buf(), source };
    let mut photos: BTreeMap<u32, BTreeMap<u32, PathBuf>> = BTreeMap::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let Some((object, pose)) = path.file_name().and_then(|n| n.to_str()).and_then(parse_name) else { continue };
        if pose >= COIL_POSES {
            return Err(ImportError::PoseOutOfRange { path, pose });
        }
        photos.entry(object).or_default().insert(pose, path);
    }
    if photos.is_empty() {
        return Err(ImportError::Empty { path: dir.to_path_buf() });
    }
    let mut jobs = Vec::new();
    for (&object, by_pose) in &photos {
        for &pose in &poses {
            let path = by_pose.get(&pose).ok_or(ImportError::MissingPose {
                dir: dir.to_path_buf(),
                object,
                pose,
                degrees: pose * COIL_POSE_STEP_DEG,
            })?;
            jobs.push(path.clone());
        }
    }
    let views: Vec<Vec<u8>> = jobs
        .par_iter()
        .map(|path| {
            let image =
                image::open(path).map_err(|e| ImportError::Image { path: path.clone(), message: e.to_string() })?;
            Ok(to_view(&image, size))
        })
        .collect::<Result<_, ImportError>>()?;
    let names: Vec<String> = photos.keys().map(|n| format!("obj{n}")).collect();
    let classes = match one_class {
        Some(class) => vec![class.to_string()],
        None => names.clone(),
    };
    let mut dataset = DatasetBuilder::new(*grid, size as usize, classes);
    for (index, (name, object_views)) in names.iter().zip(views.chunks(poses.len())).enumerate() {
        let record = ObjectRecord {
            name: name.clone(),
            class: if one_class.is_some() { 0 } else { index as u32 },
            source: format!("{}/{name}__<pose>.png", dir.display()),
        };
        dataset.push(record, &object_views.concat()).expect("views sized by the grid, classes unique");
    }
    dataset.provenance("photos", format!("COIL layout, turntable poses {poses:?} (x{COIL_POSE_STEP_DEG} degrees)"));
    Ok(dataset)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_azimuths_map_to_turntable_poses() {
        assert_eq!(coil_poses_for_grid(&GridSpec::TURNTABLE).unwrap(), (0..12).map(|j| 6 * j).collect::<Vec<_>>());
        assert_eq!(coil_poses_for_grid(&GridSpec::uniform(1, 72).unwrap()).unwrap().len(), 72);
        assert!(matches!(
            coil_poses_for_grid(&GridSpec::uniform(1, 7).unwrap()),
            Err(ImportError::AzimuthsNotOnTurntable { .. })
        ));
        assert!(matches!(coil_poses_for_grid(&GridSpec::PAPER), Err(ImportError::NeedsOneElevation { .. })));
        assert_eq!(parse_name("obj12__71.png"), Some((12, 71)));
        assert_eq!(parse_name("obj12_71.png"), None);
    }

    /// Synthetic photos whose brightness encodes the pose: the import must put pose 6 j at azimuth j.
    #[test]
    fn import_puts_each_photo_at_its_azimuth() {
        let dir = tempfile::tempdir().unwrap();
        for object in [2u32, 10] {
            for pose in 0..COIL_POSES {
                let value = (pose * 3 + object) as u8;
                image::GrayImage::from_pixel(16, 16, image::Luma([value]))
                    .save(dir.path().join(format!("obj{object}__{pose}.png")))
                    .unwrap();
            }
        }
        let built = import_coil(dir.path(), &GridSpec::TURNTABLE, 8, None).unwrap();
        let path = dir.path().join("coil.safetensors");
        built.write(&path).unwrap();
        let d = metaview_runtime::data::dataset::ViewGridDataset::open(&path).unwrap();
        assert_eq!(d.classes(), &["obj2".to_string(), "obj10".to_string()]);
        let single = import_coil(dir.path(), &GridSpec::TURNTABLE, 8, Some("coil")).unwrap();
        assert_eq!(single.len(), 2);
        for (o, object) in [2u32, 10].into_iter().enumerate() {
            for j in 0..12 {
                let view = d.view(o, d.grid().pose(0, j).unwrap());
                assert!(view.iter().all(|&p| p == (6 * j as u32 * 3 + object) as u8), "object {object} azimuth {j}");
            }
        }
        std::fs::remove_file(dir.path().join("obj2__30.png")).unwrap();
        let e = import_coil(dir.path(), &GridSpec::TURNTABLE, 8, None).unwrap_err();
        assert!(matches!(e, ImportError::MissingPose { object: 2, pose: 30, .. }), "{e}");
        std::fs::write(dir.path().join("obj2__30.png"), b"not a png").unwrap();
        let e = import_coil(dir.path(), &GridSpec::TURNTABLE, 8, None).unwrap_err();
        assert!(e.to_string().contains("obj2__30.png"), "{e}");
    }
}
