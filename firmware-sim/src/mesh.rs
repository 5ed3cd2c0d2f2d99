//! Triangle meshes: loading OBJ, OFF and STL files, validation, centring and scaling into the unit
//! sphere, and the optional principal-axes pose normalisation.

use std::io::BufRead;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// An indexed triangle mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// A mesh file that could not be loaded, naming the file and, where it applies, the line.
#[derive(Debug, thiserror::Error)]
pub struct MeshError {
    pub path: PathBuf,
    pub line: Option<usize>,
    pub problem: String,
}

impl std::fmt::Display for MeshError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(line) => write!(f, "{}:{line}: {}", self.path.display(), self.problem),
            None => write!(f, "{}: {}", self.path.display(), self.problem),
        }
    }
}

/// What is structurally wrong with a mesh.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidMesh {
    #[error("mesh has no faces")]
    NoFaces,
    #[error("vertex {vertex} has a non-finite coordinate")]
    NonFinite { vertex: usize },
    #[error("triangle {triangle} refers to vertex {index}, but there are only {vertices} vertices")]
    IndexOutOfRange { triangle: usize, index: u32, vertices: usize },
    #[error("mesh is degenerate: all vertices coincide or all faces have zero area")]
    Degenerate,
}

/// How to orient a mesh before rendering.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Alignment {
    /// Keep the file's orientation.
    #[default]
    None,
    /// Rotate the principal axes of the surface onto x, y, z (largest spread first), with signs
    /// fixed by the third moment (the heavier tail points to +), right-handed.
    Pca,
}

impl Mesh {
    /// Checks faces, indices and coordinates.
    pub fn validate(&self) -> Result<(), InvalidMesh> {
        if self.triangles.is_empty() {
            return Err(InvalidMesh::NoFaces);
        }
        if let Some(vertex) = self.positions.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
            return Err(InvalidMesh::NonFinite { vertex });
        }
        let vertices = self.positions.len();
        for (triangle, t) in self.triangles.iter().enumerate() {
            if let Some(&index) = t.iter().find(|&&i| i as usize >= vertices) {
                return Err(InvalidMesh::IndexOutOfRange { triangle, index, vertices });
            }
        }
        if self.surface_area() <= 0.0 {
            return Err(InvalidMesh::Degenerate);
        }
        Ok(())
    }

    fn vertex(&self, i: u32) -> Vector3<f64> {
        let p = self.positions[i as usize];
        Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    }

    fn corners(&self, t: &[u32; 3]) -> [Vector3<f64>; 3] {
        [self.vertex(t[0]), self.vertex(t[1]), self.vertex(t[2])]
    }

    /// Total area of the triangles.
    pub fn surface_area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = self.corners(t);
                (b - a).cross(&(c - a)).norm() / 2.0
            })
            .sum()
    }

    /// Moves the bounding-box centre to the origin and scales so that the farthest vertex is at
    /// distance 1. Vertices not used by any face are dropped first so they cannot skew the frame.
    pub fn normalize_into_unit_sphere(&mut self) -> Result<(), InvalidMesh> {
        self.drop_unused_vertices();
        // In f64: coordinates near f32::MAX would overflow f32 in `lo + hi` and in the squares.
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f64);
                hi[k] = hi[k].max(p[k] as f64);
            }
        }
        let centre: [f64; 3] = std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0);
        let radius = self
            .positions
            .iter()
            .map(|p| (0..3).map(|k| (p[k] as f64 - centre[k]).powi(2)).sum::<f64>().sqrt())
            .fold(0.0f64, f64::max);
        if !(radius > 0.0 && radius.is_finite()) {
            return Err(InvalidMesh::Degenerate);
        }
        for p in &mut self.positions {
            for k in 0..3 {
                p[k] = ((p[k] as f64 - centre[k]) / radius) as f32;
            }
        }
        Ok(())
    }

    fn drop_unused_vertices(&mut self) {
        let mut remap = vec![u32::MAX; self.positions.len()];
        let mut kept = Vec::with_capacity(self.positions.len());
        for t in &mut self.triangles {
            for i in t.iter_mut() {
                if remap[*i as usize] == u32::MAX {
                    remap[*i as usize] = kept.len() as u32;
                    kept.push(self.positions[*i as usize]);
                }
                *i = remap[*i as usize];
            }
        }
        self.positions = kept;
    }

    /// The rotation (rows = new x, y, z axes in old coordinates) that [`Alignment::Pca`] applies,
    /// computed from the exact area-weighted second moments of the surface.
    pub fn principal_axes(&self) -> Result<Matrix3<f64>, InvalidMesh> {
        let mut area = 0.0;
        let mut first = Vector3::zeros();
        let mut second = Matrix3::zeros();
        for t in &self.triangles {
            let [a, b, c] = self.corners(t);
            let w = (b - a).cross(&(c - a)).norm() / 2.0;
            let s = a + b + c;
            area += w;
            first += s * (w / 3.0);
            // Exact integral of x x^T over a triangle: A/12 (a a^T + b b^T + c c^T + s s^T).
            second += (a * a.transpose() + b * b.transpose() + c * c.transpose() + s * s.transpose()) * (w / 12.0);
        }
        if !(area > 0.0) {
            return Err(InvalidMesh::Degenerate);
        }
        let mean = first / area;
        let covariance = second / area - mean * mean.transpose();
        let eigen = SymmetricEigen::new(covariance);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&i, &j| eigen.eigenvalues[j].total_cmp(&eigen.eigenvalues[i]));
        let mut axes: [Vector3<f64>; 3] = order.map(|i| eigen.eigenvectors.column(i).into_owned());
        for axis in axes.iter_mut().take(2) {
            let skew: f64 = self
                .triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = self.corners(t);
                    let w = (b - a).cross(&(c - a)).norm() / 2.0;
                    w * ((a + b + c) / 3.0 - mean).dot(axis).powi(3)
                })
                .sum();
            let tie_break = axis.iter().copied().fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m });
            if skew < -1e-12 || (skew.abs() <= 1e-12 && tie_break < 0.0) {
                *axis = -*axis;
            }
        }
        axes[2] = axes[0].cross(&axes[1]);
        Ok(Matrix3::from_rows(&[axes[0].transpose(), axes[1].transpose(), axes[2].transpose()]))
    }

    /// Rotates every vertex by `rotation` (about the origin).
    pub fn rotate(&mut self, rotation: &Matrix3<f64>) {
        for p in &mut self.positions {
            let v = rotation * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            *p = [v.x as f32, v.y as f32, v.z as f32];
        }
    }

    /// Validates, optionally aligns, and normalises into the unit sphere: the form every
    /// renderer input takes.
    pub fn prepare(&mut self, alignment: Alignment) -> Result<(), InvalidMesh> {
        self.validate()?;
        self.normalize_into_unit_sphere()?;
        if alignment == Alignment::Pca {
            let r = self.principal_axes()?;
            self.rotate(&r);
            self.normalize_into_unit_sphere()?;
        }
        Ok(())
    }
}

/// Mesh file extensions [`load_mesh`] reads (lower case).
pub const MESH_EXTENSIONS: [&str; 3] = ["obj", "off", "stl"];

/// Largest mesh file read, in bytes (a line, a vertex list, a face list: nothing read from a
/// file is larger than the file).
pub const MAX_MESH_FILE_BYTES: u64 = 1 << 30;
/// Most vertices, and most faces, an OFF header may claim (checked before anything is reserved).
pub const MAX_MESH_VERTICES: usize = 1 << 24;
pub const MAX_MESH_FACES: usize = 1 << 24;

/// Loads an OBJ, OFF or STL file (by extension, case-insensitive) and validates it. Anything
/// but a regular file of at most [`MAX_MESH_FILE_BYTES`] is refused before it is opened.
pub fn load_mesh(path: &Path) -> Result<Mesh, MeshError> {
    let refuse = |problem: String| MeshError { path: path.into(), line: None, problem };
    metaview_runtime::limits::check_regular_file(path, MAX_MESH_FILE_BYTES).map_err(|e| refuse(e.to_string()))?;
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let mesh = match ext.as_deref() {
        Some("obj") => load_obj(path)?,
        Some("off") => {
            let file = std::fs::File::open(path).map_err(|e| io_error(path, e))?;
            parse_off(std::io::BufReader::new(file)).map_err(|(line, problem)| MeshError {
                path: path.into(),
                line,
                problem,
            })?
        }
        Some("stl") => load_stl(path)?,
        _ => {
            return Err(MeshError {
                path: path.into(),
                line: None,
                problem: format!("unknown mesh extension (expected one of {})", MESH_EXTENSIONS.join(", ")),
            })
        }
    };
    mesh.validate().map_err(|e| MeshError { path: path.into(), line: None, problem: e.to_string() })?;
    Ok(mesh)
}

fn io_error(path: &Path, e: std::io::Error) -> MeshError {
    MeshError { path: path.into(), line: None, problem: e.to_string() }
}

fn load_obj(path: &Path) -> Result<Mesh, MeshError> {
    let options = tobj::LoadOptions { triangulate: true, single_index: true, ..Default::default() };
    let bytes = std::fs::read(path).map_err(|e| io_error(path, e))?;
    check_obj_indices(&bytes).map_err(|(line, problem)| MeshError { path: path.into(), line: Some(line), problem })?;
    // Materials are irrelevant to grayscale shading; never read .mtl files.
    let (models, _) = tobj::load_obj_buf(&mut bytes.as_slice(), &options, |_| Err(tobj::LoadError::OpenFileFailed))
        .map_err(|e| MeshError { path: path.into(), line: None, problem: format!("invalid OBJ: {e}") })?;
    let mut mesh = Mesh { positions: Vec::new(), triangles: Vec::new() };
    for model in models {
        let base = mesh.positions.len() as u32;
        let m = model.mesh;
        mesh.positions.extend(m.positions.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        mesh.triangles.extend(m.indices.chunks_exact(3).map(|c| [base + c[0], base + c[1], base + c[2]]));
    }
    Ok(mesh)
}

/// Every face (`f`) and line (`l`) index of an OBJ refers to an element of its kind (`v`, `vt`
/// or `vn`): a positive index at most the file's count of that kind, a negative (relative) one at
/// most the count before its line. tobj turns any other index, 0 or a relative one past the
/// start included, into a huge `usize` and multiplies it unchecked (found by the `mesh` fuzz
/// target: `f 1/0/1`), so such a file is refused here, with its line (1-based), before tobj
/// sees it.
fn check_obj_indices(bytes: &[u8]) -> Result<(), (usize, String)> {
    // Lines that are not UTF-8, and indices that are not integers, are left to tobj (it refuses them).
    let lines = || bytes.split(|&b| b == b'\n').map(|l| std::str::from_utf8(l).unwrap_or(""));
    let kind_of = |word: Option<&str>| match word {
        Some("v") => Some(0),
        Some("vt") => Some(1),
        Some("vn") => Some(2),
        _ => None,
    };
    let mut totals = [0i64; 3];
    for line in lines() {
        if let Some(kind) = kind_of(line.split_whitespace().next()) {
            totals[kind] += 1;
        }
    }
    let mut before = [0i64; 3];
    for (number, line) in lines().enumerate() {
        let mut words = line.split_whitespace();
        let first = words.next();
        if let Some(kind) = kind_of(first) {
            before[kind] += 1;
            continue;
        }
        if !matches!(first, Some("f") | Some("l")) {
            continue;
        }
        for word in words {
            for (kind, part) in word.split('/').enumerate().filter(|(k, p)| *k < 3 && !p.is_empty()) {
                let Ok(index) = part.parse::<i64>() else { continue };
                let ok = if index > 0 { index <= totals[kind] } else { index < 0 && index >= -before[kind] };
                if !ok {
                    let what = ["vertex", "texture coordinate", "normal"][kind];
                    return Err((
                        number + 1,
                        format!(
                            "invalid OBJ: {what} index {index} refers to none of its {} (at most {} back)",
                            totals[kind], before[kind]
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

fn load_stl(path: &Path) -> Result<Mesh, MeshError> {
    let mut file = std::fs::File::open(path).map_err(|e| io_error(path, e))?;
    let stl = stl_io::read_stl(&mut file).map_err(|e| MeshError {
        path: path.into(),
        line: None,
        problem: format!("invalid STL: {e}"),
    })?;
    Ok(Mesh {
        positions: stl.vertices.iter().map(|v| [v[0], v[1], v[2]]).collect(),
        triangles: stl
            .faces
            .iter()
            .map(|f| [f.vertices[0] as u32, f.vertices[1] as u32, f.vertices[2] as u32])
            .collect(),
    })
}

/// Parses an OFF mesh: `OFF`, then `vertices faces edges`, then the vertices (extra columns such
/// as colours ignored), then the faces `n i1 .. in` (polygons fan-triangulated, trailing colour
/// values ignored). `#` starts a comment. Accepts the ModelNet quirk where the counts follow `OFF`
/// on the same line (`OFF700 664 0`). Errors carry the 1-based line number where one applies.
pub fn parse_off(reader: impl BufRead) -> Result<Mesh, (Option<usize>, String)> {
    let mut lines = reader.lines().enumerate().filter_map(|(i, line)| match line {
        Ok(text) => {
            let content = text.split('#').next().unwrap_or("").trim().to_string();
            (!content.is_empty()).then_some(Ok((i + 1, content)))
        }
        Err(e) => Some(Err((Some(i + 1), e.to_string()))),
    });
    let mut next = |what: &str| -> Result<(usize, String), (Option<usize>, String)> {
        lines.next().unwrap_or_else(|| Err((None, format!("file ends before {what}"))))
    };
    let (header_line, header) = next("the OFF header")?;
    let rest = header
        .strip_prefix("OFF")
        .ok_or((Some(header_line), "first line must start with OFF".to_string()))?
        .trim()
        .to_string();
    let (counts_line, counts) = if rest.is_empty() { next("the vertex and face counts")? } else { (header_line, rest) };
    let numbers: Vec<&str> = counts.split_whitespace().collect();
    let count = |k: usize| -> Result<usize, (Option<usize>, String)> {
        numbers
            .get(k)
            .and_then(|t| t.parse::<usize>().ok())
            .ok_or((Some(counts_line), format!("bad counts line `{counts}`: expected `vertices faces edges`")))
    };
    let (vertex_count, face_count) = (count(0)?, count(1)?);
    if numbers.len() > 3 {
        return Err((Some(counts_line), format!("bad counts line `{counts}`: expected `vertices faces edges`")));
    }
    if vertex_count > MAX_MESH_VERTICES || face_count > MAX_MESH_FACES {
        return Err((
            Some(counts_line),
            format!(
                "{vertex_count} vertices and {face_count} faces: the limits are {MAX_MESH_VERTICES} and {MAX_MESH_FACES}"
            ),
        ));
    }
    // The counts are claims: reserve a little and let the vectors grow with what the file holds.
    let mut positions = Vec::with_capacity(vertex_count.min(1 << 16));
    for v in 0..vertex_count {
        let (line, text) = next(&format!("vertex {v} of {vertex_count}"))?;
        let coords: Vec<f32> = text
            .split_whitespace()
            .take(3)
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|_| (Some(line), format!("vertex {v}: expected three numbers, got `{text}`")))?;
        if coords.len() < 3 {
            return Err((Some(line), format!("vertex {v}: expected three numbers, got `{text}`")));
        }
        if coords.iter().any(|c| !c.is_finite()) {
            return Err((Some(line), format!("vertex {v} has a non-finite coordinate")));
        }
        positions.push([coords[0], coords[1], coords[2]]);
    }
    let mut triangles = Vec::with_capacity(face_count.min(1 << 16));
    for f in 0..face_count {
        let (line, text) = next(&format!("face {f} of {face_count}"))?;
        let bad = || (Some(line), format!("face {f}: expected `n i1 .. in`, got `{text}`"));
        let mut fields = text.split_whitespace();
        let n: usize = fields.next().and_then(|t| t.parse().ok()).ok_or_else(bad)?;
        if n < 3 {
            return Err((Some(line), format!("face {f} has {n} vertices; a face needs at least 3")));
        }
        // `n` comes from the file: reserve no more than the line could hold.
        let mut corners = Vec::with_capacity(n.min(text.len()));
        for _ in 0..n {
            let i: u32 = fields.next().and_then(|t| t.parse().ok()).ok_or_else(bad)?;
            if i as usize >= vertex_count {
                return Err((
                    Some(line),
                    format!("face {f} refers to vertex {i}, but there are only {vertex_count} vertices"),
                ));
            }
            corners.push(i);
        }
        for k in 1..n - 1 {
            triangles.push([corners[0], corners[k], corners[k + 1]]);
        }
    }
    if triangles.is_empty() {
        return Err((None, InvalidMesh::NoFaces.to_string()));
    }
    Ok(Mesh { positions, triangles })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn off(text: &str) -> Result<Mesh, (Option<usize>, String)> {
        parse_off(std::io::Cursor::new(text))
    }

    const SQUARE: &str = "OFF\n# a unit square\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";

    #[test]
    fn obj_indices_that_refer_to_nothing_are_refused_with_their_line() {
        let good = b"f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf -3/-1 -2/1 -1/1\n";
        assert_eq!(check_obj_indices(good), Ok(()), "forward and relative references");
        for (obj, line, needle) in [
            (&b"v 0 0 0\nvt 0 0\nf 1/0/1 1/1 1/1\n"[..], 3, "texture coordinate index 0"),
            (b"v 0 0 0\nf 1 -2 1\n", 2, "vertex index -2"),
            (b"v 0 0 0\nvn 0 0 1\nf 1//9223372036854775807 1//1 1//1\n", 3, "normal index 9223372036854775807"),
            (b"v 0 0 0\nf 2 1 1\n", 2, "vertex index 2"),
        ] {
            let (at, problem) = check_obj_indices(obj).unwrap_err();
            assert_eq!(at, line, "{problem}");
            assert!(problem.contains(needle), "{problem}");
        }
    }

    #[test]
    fn parses_off_with_polygons_and_comments() {
        let m = off(SQUARE).unwrap();
        assert_eq!(m.positions.len(), 4);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert!((m.surface_area() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn parses_the_modelnet_glued_header() {
        let glued = SQUARE.replace("OFF\n# a unit square\n4 1 0\n", "OFF4 1 0\n");
        assert_eq!(off(&glued).unwrap(), off(SQUARE).unwrap());
        // Colour columns after the vertex and face fields are ignored.
        let coloured = "OFF\n3 1 0\n0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n3 0 1 2 10 20 30\n";
        assert_eq!(off(coloured).unwrap().triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn off_errors_name_the_line() {
        let cases = [
            ("PLY\n", Some(1), "start with OFF"),
            ("OFF\n4 x 0\n", Some(2), "bad counts"),
            ("OFF\n4 1 0 9\n", Some(2), "bad counts"),
            ("OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 7\n", Some(7), "only 4 vertices"),
            ("OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", Some(4), "non-finite"),
            ("OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n", Some(4), "three numbers"),
            ("OFF\n4 1 0\n0 0 0\n1 0 0\n", None, "ends before vertex 2"),
            ("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", None, "no faces"),
            ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n", Some(6), "at least 3"),
        ];
        for (text, line, needle) in cases {
            let (got_line, message) = off(text).unwrap_err();
            assert_eq!(got_line, line, "{text:?}: {message}");
            assert!(message.contains(needle), "{text:?}: `{message}` lacks `{needle}`");
        }
    }

    #[test]
    fn an_absurd_face_size_is_an_error_not_an_allocation() {
        // Counts above the limits are refused before anything is reserved.
        let e = parse_off("OFF\n99999999999 1 0\n".as_bytes()).unwrap_err();
        assert!(e.1.contains("the limits are"), "{e:?}");
        let (line, message) = off("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n999999999999999 0 1 2\n").unwrap_err();
        assert_eq!(line, Some(6));
        assert!(message.contains("expected `n i1 .. in`"), "{message}");
    }

    #[test]
    fn validation_catches_bad_meshes() {
        let good = off(SQUARE).unwrap();
        good.validate().unwrap();
        let mut m = good.clone();
        m.triangles[1][2] = 9;
        assert!(matches!(m.validate(), Err(InvalidMesh::IndexOutOfRange { index: 9, .. })));
        let mut m = good.clone();
        m.positions[2][1] = f32::NAN;
        assert_eq!(m.validate(), Err(InvalidMesh::NonFinite { vertex: 2 }));
        let mut m = good.clone();
        m.triangles.clear();
        assert_eq!(m.validate(), Err(InvalidMesh::NoFaces));
        let mut m = good;
        m.positions = vec![[1.0, 1.0, 1.0]; 4];
        assert_eq!(m.validate(), Err(InvalidMesh::Degenerate));
    }

    #[test]
    fn normalisation_fits_the_unit_sphere() {
        let mut m = off(SQUARE).unwrap();
        m.positions.push([100.0, 100.0, 100.0]); // unused by any face: must not count
        for p in &mut m.positions[..4] {
            p[0] = p[0] * 10.0 + 5.0;
        }
        m.normalize_into_unit_sphere().unwrap();
        assert_eq!(m.positions.len(), 4);
        let r: Vec<f32> = m.positions.iter().map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()).collect();
        assert!(r.iter().all(|&r| (r - 1.0).abs() < 1e-5), "{r:?}");
    }

    /// Fuzz regressions (fuzz/regressions/mesh-*.bin): coordinates near f32::MAX used to
    /// overflow the centre (NaN vertices) or the squared distances (every vertex at the origin).
    #[test]
    fn normalisation_survives_coordinates_near_the_f32_limit() {
        for text in [
            "OFF\n3 1 0\n3e38 0 0\n3.4e38 1 0\n3e38 0 1\n3 0 1 2\n",
            "OFF\n3 1 0\n-1e20 0 0\n1e20 0 0\n0 1e20 0\n3 0 1 2\n",
            "OFF\n4 2 0\n0 0 0\n1 0 3.4e38\n0 1 0\n0 0 1\n3 0 1 2\n3 2 0 3\n",
        ] {
            let mut m = off(text).unwrap();
            m.validate().unwrap();
            m.normalize_into_unit_sphere().unwrap();
            let r: Vec<f32> = m.positions.iter().map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()).collect();
            assert!(r.iter().all(|r| r.is_finite()), "{text}: {r:?}");
            let farthest = r.iter().copied().fold(0.0f32, f32::max);
            assert!((farthest - 1.0).abs() < 1e-5, "{text}: farthest vertex at {farthest}");
        }
    }

    /// An L-shaped, asymmetric box union: long along x, medium along y, thin along z.
    fn asymmetric() -> Mesh {
        let mut m = crate::procedural::box_mesh([0.0, 0.0, 0.0], [2.0, 0.6, 0.2]);
        m.append(&crate::procedural::box_mesh([1.5, 0.8, 0.0], [0.4, 0.6, 0.2]));
        m
    }

    #[test]
    fn principal_axes_are_a_proper_rotation_with_a_sign_rule() {
        let m = asymmetric();
        let r = m.principal_axes().unwrap();
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-9);
        // Rotating the mesh first must not change where alignment puts it.
        let mut aligned = m.clone();
        aligned.prepare(Alignment::Pca).unwrap();
        let spin = nalgebra::Rotation3::from_euler_angles(0.7, -1.1, 2.3).into_inner();
        let mut turned = m.clone();
        turned.rotate(&spin);
        turned.prepare(Alignment::Pca).unwrap();
        for (a, b) in aligned.positions.iter().zip(&turned.positions) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-4, "{a:?} vs {b:?}");
            }
        }
        // The longest extent ends up along x.
        let span = |k: usize| {
            let v = aligned.positions.iter().map(|p| p[k]);
            v.clone().fold(f32::MIN, f32::max) - v.fold(f32::MAX, f32::min)
        };
        assert!(span(0) > span(1) && span(1) > span(2));
    }
}
