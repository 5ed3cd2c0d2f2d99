//! Collections of objects to render: a `<Class>/<model>.<ext>` tree of mesh files, or the built-in
//! procedural set; and rendering a collection into a view-grid dataset, in parallel.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use metaview_core::GridSpec;
use metaview_runtime::data::dataset::{DatasetBuilder, ObjectRecord, AUGMENTED_COPY_MARK};
use rayon::prelude::*;

use crate::augment::{Augmentation, Jitter, AMBIENT as AUGMENT_AMBIENT, MAX_TILT_DEG, MIN_SCALE};
use crate::mesh::{load_mesh, Alignment, Mesh, MeshError, MESH_EXTENSIONS};
use crate::occluder::OccluderLayout;
use crate::procedural::{procedural_object, PROCEDURAL_CLASSES};
use crate::render::{render, visible_fraction, Camera, RenderOptions};

/// Where one object's mesh comes from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum MeshSource {
    File(PathBuf),
    Procedural { class: usize, instance: u32 },
}

impl MeshSource {
    /// Loads (and validates) the mesh, not yet normalised.
    pub fn load(&self) -> Result<Mesh, MeshError> {
        match self {
            MeshSource::File(path) => load_mesh(path),
            MeshSource::Procedural { class, instance } => Ok(procedural_object(*class, *instance)),
        }
    }

    /// How the dataset records the source.
    pub fn describe(&self) -> String {
        match self {
            MeshSource::File(path) => path.display().to_string(),
            MeshSource::Procedural { class, instance } => {
                format!("procedural:{}/{instance}", PROCEDURAL_CLASSES[*class])
            }
        }
    }
}

/// One object of a catalog.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CatalogEntry {
    /// Index into [`Catalog::classes`].
    pub class: usize,
    /// Unique name, `<Class>/<model>`.
    pub name: String,
    pub source: MeshSource,
}

/// Objects to render, grouped into classes; classes and objects sorted by name.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Catalog {
    pub classes: Vec<String>,
    pub entries: Vec<CatalogEntry>,
}

/// A mesh tree that cannot be scanned.
#[derive(Debug, thiserror::Error)]
pub enum CatalogError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: no mesh files ({}) in any <Class>/ subfolder", path.display(), MESH_EXTENSIONS.join(", "))]
    Empty { path: PathBuf },
}

impl Catalog {
    /// Scans `root/<Class>/<model>.<ext>` for mesh files (extensions in [`MESH_EXTENSIONS`], any
    /// case; other files ignored). Classes without a mesh file are left out.
    pub fn scan(root: &Path) -> Result<Catalog, CatalogError> {
        let mut catalog = Catalog::default();
        for dir in sorted_entries(root)?.into_iter().filter(|p| p.is_dir()) {
            let files: Vec<PathBuf> = sorted_entries(&dir)?
                .into_iter()
                .filter(|p| {
                    p.is_file()
                        && p.extension()
                            .and_then(|e| e.to_str())
                            .is_some_and(|e| MESH_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
                })
                .collect();
            if files.is_empty() {
                continue;
            }
            let class_name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let class = catalog.classes.len();
            for file in files {
                let model = file.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                catalog.entries.push(CatalogEntry {
                    class,
                    name: format!("{class_name}/{model}"),
                    source: MeshSource::File(file),
                });
            }
            catalog.classes.push(class_name);
        }
        if catalog.entries.is_empty() {
            return Err(CatalogError::Empty { path: root.to_path_buf() });
        }
        Ok(catalog)
    }

    /// The built-in procedural set: every class of [`PROCEDURAL_CLASSES`] with `instances` objects.
    pub fn procedural(instances: u32) -> Catalog {
        let classes: Vec<String> = PROCEDURAL_CLASSES.iter().map(|c| c.to_string()).collect();
        let entries = (0..classes.len())
            .flat_map(|class| {
                (0..instances).map(move |instance| CatalogEntry {
                    class,
                    name: format!("{}/{instance:02}", PROCEDURAL_CLASSES[class]),
                    source: MeshSource::Procedural { class, instance },
                })
            })
            .collect();
        Catalog { classes, entries }
    }

    /// Keeps only the classes named in `keep` (others dropped, labels renumbered).
    pub fn retain_classes(&mut self, keep: &[String]) {
        let kept: Vec<String> = self.classes.iter().filter(|c| keep.contains(c)).cloned().collect();
        let remap: Vec<Option<usize>> = self.classes.iter().map(|c| kept.iter().position(|k| k == c)).collect();
        self.entries.retain_mut(|e| match remap[e.class] {
            Some(new) => {
                e.class = new;
                true
            }
            None => false,
        });
        self.classes = kept;
    }
}

/// The paths in `dir`, sorted.
fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, CatalogError> {
    let io = |source| CatalogError::Io { path: dir.to_path_buf(), source };
    let mut paths =
        std::fs::read_dir(dir).map_err(io)?.map(|e| e.map(|e| e.path()).map_err(io)).collect::<Result<Vec<_>, _>>()?;
    paths.sort();
    Ok(paths)
}

/// Renders every view of `mesh` (prepared: in the unit sphere) on `grid`:
/// `[elevations, azimuths, size, size]` row-major.
pub fn render_grid(mesh: &Mesh, grid: &GridSpec, options: &RenderOptions) -> Vec<u8> {
    let mut out = Vec::with_capacity(grid.view_count() * (options.size * options.size) as usize);
    for pose in grid.poses() {
        let (e, a) = grid.angles_deg(pose);
        out.extend(render(mesh, &Camera::orbit(e, a, options), options));
    }
    out
}

/// How much of `object` (prepared) shows from every view of `grid` when it stands in `scene`
/// (`object` first, then scenery), in 255ths of its own silhouette: `[elevations, azimuths]`.
pub fn visibility_grid(object: &Mesh, scene: &Mesh, grid: &GridSpec, options: &RenderOptions) -> Vec<u8> {
    grid.poses()
        .map(|pose| {
            let (e, a) = grid.angles_deg(pose);
            let fraction = visible_fraction(object, scene, &Camera::orbit(e, a, options), options);
            (fraction * 255.0).round() as u8
        })
        .collect()
}

/// One object's views and, with scenery, how much of it each view shows.
type RenderedObject = (Vec<u8>, Option<Vec<u8>>);

/// Settings of a bulk render.
#[derive(Clone, Debug)]
pub struct BulkRender {
    pub grid: GridSpec,
    pub options: RenderOptions,
    pub alignment: Alignment,
    /// Skip meshes that fail to load instead of stopping at the first.
    pub skip_invalid: bool,
    /// A board beside each object (entry index = the layout's object index), or none.
    pub occluder: Option<OccluderLayout>,
    /// Augmented copies of the meshes of some classes ([`crate::augment`]), or none. Not
    /// combined with an occluder.
    pub augment: Option<Augmentation>,
}

/// The result of [`render_catalog`]: the dataset and the meshes that were skipped.
pub struct Rendered {
    pub dataset: DatasetBuilder,
    pub skipped: Vec<MeshError>,
}

/// Loads, prepares and renders every catalog entry on all cores; `progress` is called once per
/// finished object (from worker threads). Without `skip_invalid` the first bad mesh is the error.
pub fn render_catalog(
    catalog: &Catalog,
    settings: &BulkRender,
    progress: &(dyn Fn() + Sync),
) -> Result<Rendered, MeshError> {
    let failed = AtomicBool::new(false);
    // Every entry (copy 0, no jitter), then, right after it, its augmented copies 1..=n, each
    // with its jitter.
    let azimuth_step = 360.0 / settings.grid.azimuth_count() as f32;
    let jobs: Vec<(usize, u32, Option<Jitter>)> = catalog
        .entries
        .iter()
        .enumerate()
        .flat_map(|(index, entry)| {
            let augment = settings.augment.as_ref().filter(|a| a.classes.get(entry.class).copied().unwrap_or(false));
            let copies = augment.map_or(0, |a| a.copies);
            (0..=copies).map(move |copy| {
                let jitter = augment.filter(|_| copy > 0).map(|a| Jitter::draw(a.seed, index, copy, azimuth_step));
                (index, copy, jitter)
            })
        })
        .collect();
    // `None`: not attempted because another mesh already failed (without `skip_invalid`).
    let results: Vec<Option<Result<RenderedObject, MeshError>>> = jobs
        .par_iter()
        .map(|&(index, copy, jitter)| {
            let entry = &catalog.entries[index];
            if failed.load(Ordering::Relaxed) {
                return None;
            }
            let result = entry.source.load().and_then(|mut mesh| {
                let path = || PathBuf::from(entry.source.describe());
                mesh.prepare(settings.alignment).map_err(|e| MeshError {
                    path: path(),
                    line: None,
                    problem: e.to_string(),
                })?;
                let mut options = settings.options;
                if let Some(jitter) = jitter {
                    jitter.apply(&mut mesh);
                    options = jitter.options(&options);
                }
                match &settings.occluder {
                    Some(layout) => {
                        let scene = layout.place(&mesh, index).map_err(|e| MeshError {
                            path: path(),
                            line: None,
                            problem: e.to_string(),
                        })?;
                        let views = render_grid(&scene, &settings.grid, &options);
                        Ok((views, Some(visibility_grid(&mesh, &scene, &settings.grid, &options))))
                    }
                    None => Ok((render_grid(&mesh, &settings.grid, &options), None)),
                }
            });
            if result.is_err() && !settings.skip_invalid {
                failed.store(true, Ordering::Relaxed);
            }
            if copy == 0 {
                progress();
            }
            Some(result)
        })
        .collect();
    let mut kept_classes = vec![false; catalog.classes.len()];
    let mut views = Vec::with_capacity(results.len());
    let mut skipped = Vec::new();
    for (&(index, copy, jitter), result) in jobs.iter().zip(results) {
        let entry = &catalog.entries[index];
        match result {
            Some(Ok(v)) => {
                kept_classes[entry.class] = true;
                views.push((index, copy, jitter, v));
            }
            Some(Err(e)) if settings.skip_invalid => skipped.push(e),
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    // Classes whose every mesh was skipped are dropped and the labels renumbered.
    let class_map: Vec<Option<u32>> = kept_classes
        .iter()
        .scan(0u32, |next, &kept| {
            Some(kept.then(|| {
                *next += 1;
                *next - 1
            }))
        })
        .collect();
    let classes = catalog.classes.iter().zip(&kept_classes).filter(|(_, &k)| k).map(|(c, _)| c.clone()).collect();
    let mut dataset = DatasetBuilder::new(settings.grid, settings.options.size as usize, classes);
    for (index, copy, jitter, (v, visibility)) in views {
        let entry = &catalog.entries[index];
        let (name, source) = match jitter {
            Some(jitter) => (
                format!("{}{AUGMENTED_COPY_MARK}{copy}", entry.name),
                format!("{} ({})", entry.source.describe(), jitter.describe()),
            ),
            None => (entry.name.clone(), entry.source.describe()),
        };
        let record =
            ObjectRecord { name, class: class_map[entry.class].expect("a rendered object's class is kept"), source };
        let pushed = match visibility {
            Some(visibility) => dataset.push_with_visibility(record, &v, &visibility),
            None => dataset.push(record, &v),
        };
        pushed.map_err(|e| MeshError {
            path: PathBuf::from(entry.source.describe()),
            line: None,
            problem: e.to_string(),
        })?;
    }
    let o = settings.options;
    dataset.provenance(
        "renderer",
        format!(
            "metaview-sim software rasterizer: size {} supersample {} camera_distance {} margin {} ambient {} alignment {:?}",
            o.size, o.supersample, o.camera_distance, o.margin, o.ambient, settings.alignment
        ),
    );
    if let Some(a) = &settings.augment {
        dataset.provenance(
            "augmentation",
            format!(
                "{} augmented copies (`~aug<k>`) of every mesh of {} classes, seed {}: yaw uniform in [0, {azimuth_step}) deg, tilt in [-{MAX_TILT_DEG}, {MAX_TILT_DEG}] deg, scale in [{MIN_SCALE}, 1], mirrored with probability 1/2, ambient in [{}, {}]",
                a.copies,
                a.classes.iter().filter(|&&c| c).count(),
                a.seed,
                AUGMENT_AMBIENT.0,
                AUGMENT_AMBIENT.1
            ),
        );
    }
    if let Some(layout) = &settings.occluder {
        let b = layout.board;
        dataset.provenance(
            "occluder",
            format!(
                "{} board(s) per object, each facing it from a direction uniform on the sphere (seed {}, stream = catalog index + board << 32): distance {} width {} height {} thickness {}",
                layout.boards, layout.seed, b.distance, b.width, b.height, b.thickness
            ),
        );
    }
    Ok(Rendered { dataset, skipped })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::occluder::{Occluder, OccluderLayout};
    use metaview_runtime::data::dataset::ViewGridDataset;

    fn render_to(dir: &Path, name: &str, occluder: Option<OccluderLayout>) -> ViewGridDataset {
        let grid = GridSpec::PAPER;
        let options = RenderOptions { size: 16, supersample: 1, ..Default::default() };
        let settings =
            BulkRender { grid, options, alignment: Alignment::None, skip_invalid: false, occluder, augment: None };
        let path = dir.join(name);
        render_catalog(&Catalog::procedural(2), &settings, &|| {}).unwrap().dataset.write(&path).unwrap();
        ViewGridDataset::open(&path).unwrap()
    }

    #[test]
    fn an_occluded_render_is_reproducible_recorded_and_hides_some_views_of_every_object() {
        let dir = tempfile::tempdir().unwrap();
        let options = RenderOptions { size: 16, supersample: 1, ..Default::default() };
        let layout = || Some(OccluderLayout::for_grid(Occluder::default(), 1, 3, &GridSpec::PAPER, &options).unwrap());
        let plain = render_to(dir.path(), "plain.safetensors", None);
        let occluded = render_to(dir.path(), "board.safetensors", layout());
        let again = render_to(dir.path(), "again.safetensors", layout());
        assert!(occluded.provenance().get("occluder").is_some_and(|p| p.contains("seed 3")));
        assert!(plain.provenance().get("occluder").is_none());
        let views = GridSpec::PAPER.view_count();
        let side = 16 * 16;
        for object in 0..plain.len() {
            assert_eq!(occluded.object_views(object), again.object_views(object), "object {object} reproduces");
            let (with, without) = (occluded.object_views(object), plain.object_views(object));
            // The board shows behind the object in many views; a view is hidden when it covers
            // nearly all of the object (under a tenth of the object's pixels kept).
            let kept_fraction = |v: usize| {
                let (w, p) = (&with[v * side..(v + 1) * side], &without[v * side..(v + 1) * side]);
                let object_pixels = p.iter().filter(|&&x| x > 0).count();
                let kept = w.iter().zip(p).filter(|(&a, &b)| b > 0 && a == b).count();
                kept as f32 / object_pixels.max(1) as f32
            };
            let hidden = (0..views).filter(|&v| kept_fraction(v) < 0.1).count();
            assert!((1..=views / 2).contains(&hidden), "object {object}: {hidden} of {views} views hidden");
            // The recorded visibility is the share of the object's pixels the board leaves (one
            // sample per pixel here), up to shades the board happens to share with the object.
            for (v, pose) in GridSpec::PAPER.poses().enumerate() {
                let recorded = occluded.visibility(object, pose).unwrap();
                let kept = kept_fraction(v);
                assert!(
                    (recorded - kept).abs() < 0.1,
                    "object {object} view {v}: visibility {recorded}, pixels kept {kept}"
                );
            }
        }
        assert!(occluded.has_visibility() && !plain.has_visibility());
    }

    /// Augmentation changes views but never labels: every copy has its mesh's class and other
    /// pixels; only the chosen classes get copies; and no task holds two renderings of one mesh.
    #[test]
    fn augmented_copies_keep_their_class_change_their_views_and_never_share_a_task() {
        use metaview_runtime::data::dataset::original_name;
        use metaview_runtime::data::episode::{TaskMode, TaskPool, TaskShape};
        let dir = tempfile::tempdir().unwrap();
        let catalog = Catalog::procedural(3);
        let augmented: Vec<bool> = (0..catalog.classes.len()).map(|c| c % 2 == 0).collect();
        let options = RenderOptions { size: 16, supersample: 1, ..Default::default() };
        let settings = BulkRender {
            grid: GridSpec::PAPER,
            options,
            alignment: Alignment::None,
            skip_invalid: false,
            occluder: None,
            augment: Some(Augmentation { copies: 2, seed: 5, classes: augmented.clone() }),
        };
        let path = dir.path().join("augmented.safetensors");
        render_catalog(&catalog, &settings, &|| {}).unwrap().dataset.write(&path).unwrap();
        let dataset = ViewGridDataset::open(&path).unwrap();
        let plain = render_to(dir.path(), "plain.safetensors", None);
        let originals = augmented.iter().map(|&a| if a { 3 * 3 } else { 3 }).sum::<usize>();
        assert_eq!(dataset.len(), originals);
        assert!(dataset.provenance().get("augmentation").is_some_and(|p| p.contains("seed 5")));
        let mut copies = 0;
        for (object, record) in dataset.objects().iter().enumerate() {
            let mesh = original_name(&record.name);
            let original = dataset.find_object(mesh).expect("every copy's mesh is in the dataset");
            assert_eq!(record.class, dataset.objects()[original].class, "{}: the label never changes", record.name);
            if mesh != record.name {
                copies += 1;
                assert!(augmented[record.class as usize], "{}: a copy of a class not augmented", record.name);
                assert_ne!(
                    dataset.object_views(object),
                    dataset.object_views(original),
                    "{}: other views",
                    record.name
                );
                assert!(record.source.contains("augmented: yaw"), "{}", record.source);
            }
        }
        assert_eq!(copies, augmented.iter().filter(|&&a| a).count() * 3 * 2);
        // The originals are the plain render's, pixel for pixel (copy 0 is never jittered).
        let first = dataset.find_object(&plain.objects()[0].name).unwrap();
        assert_eq!(dataset.object_views(first), plain.object_views(0));
        let classes: Vec<usize> = (0..dataset.classes().len()).collect();
        let shape = TaskShape { mode: TaskMode::Category, way: 2, shot: 1, query: 2 };
        let pool = TaskPool::new(&dataset, &classes, shape).unwrap();
        let mut saw_copy = false;
        for index in 0..300 {
            let task = pool.sample(1, index);
            let meshes: Vec<&str> = task
                .support
                .iter()
                .chain(&task.query)
                .map(|i| original_name(&dataset.objects()[i.object].name))
                .collect();
            let mut unique = meshes.clone();
            unique.sort();
            unique.dedup();
            assert_eq!(unique.len(), meshes.len(), "task {index} holds two renderings of one mesh: {meshes:?}");
            saw_copy |=
                task.support.iter().chain(&task.query).any(|i| dataset.objects()[i.object].name.contains("~aug"));
        }
        assert!(saw_copy, "tasks do draw augmented copies");
    }
}
