//! Collections of objects to render: a `<Class>/<model>.<ext>` tree of mesh files, or the built-in
//! procedural set; and rendering a collection into a view-grid dataset, in parallel.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use metaview_runtime::dataset::{DatasetBuilder, ObjectRecord};
use metaview_runtime::GridSpec;
use rayon::prelude::*;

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
    // `None`: not attempted because another mesh already failed (without `skip_invalid`).
    let results: Vec<Option<Result<RenderedObject, MeshError>>> = catalog
        .entries
        .par_iter()
        .enumerate()
        .map(|(index, entry)| {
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
                match &settings.occluder {
                    Some(layout) => {
                        let scene = layout.place(&mesh, index).map_err(|e| MeshError {
                            path: path(),
                            line: None,
                            problem: e.to_string(),
                        })?;
                        let views = render_grid(&scene, &settings.grid, &settings.options);
                        Ok((views, Some(visibility_grid(&mesh, &scene, &settings.grid, &settings.options))))
                    }
                    None => Ok((render_grid(&mesh, &settings.grid, &settings.options), None)),
                }
            });
            if result.is_err() && !settings.skip_invalid {
                failed.store(true, Ordering::Relaxed);
            }
            progress();
            Some(result)
        })
        .collect();
    let mut kept_classes = vec![false; catalog.classes.len()];
    let mut views = Vec::with_capacity(results.len());
    let mut skipped = Vec::new();
    for (entry, result) in catalog.entries.iter().zip(results) {
        match result {
            Some(Ok(v)) => {
                kept_classes[entry.class] = true;
                views.push((entry, v));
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
    for (entry, (v, visibility)) in views {
        let record = ObjectRecord {
            name: entry.name.clone(),
            class: class_map[entry.class].expect("a rendered object's class is kept"),
            source: entry.source.describe(),
        };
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
    use metaview_runtime::dataset::ViewGridDataset;

    fn render_to(dir: &Path, name: &str, occluder: Option<OccluderLayout>) -> ViewGridDataset {
        let grid = GridSpec::PAPER;
        let options = RenderOptions { size: 16, supersample: 1, ..Default::default() };
        let settings = BulkRender { grid, options, alignment: Alignment::None, skip_invalid: false, occluder };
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
}
