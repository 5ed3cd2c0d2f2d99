//! The simulator's mesh loaders: `mesh::load_mesh` on OBJ, OFF and STL files, then everything a
//! loaded mesh goes through before rendering.
//!
//! Input: `[format] file bytes...`: `format & 3` picks the extension (0 and 3 = `.obj`,
//! 1 = `.off`, 2 = `.stl`); `format & 4` writes it in upper case, which `load_mesh` must accept
//! too. OFF bytes also go through `parse_off` directly, read as `common::reader(format >> 3)`
//! says (whole, or in fuzz-sized chunks).
//!
//! A mesh that loads must validate, and then: surface area, `prepare` with and without PCA
//! alignment (errors allowed: degenerate meshes are refused there; a prepared mesh must be finite
//! with its farthest vertex at distance 1, as documented), principal axes, and a tiny
//! render (16 x 16, no supersampling) from two poses of each prepared mesh.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use metaview_firmware_sim::mesh::{load_mesh, parse_off, Alignment, Mesh};
use metaview_firmware_sim::render::{render, Camera, RenderOptions};

fn render_a_little(mesh: &Mesh) {
    let options = RenderOptions { size: 16, supersample: 1, ..RenderOptions::default() };
    for (e, a) in [(30.0, 60.0), (-90.0, 0.0)] {
        let image = render(mesh, &Camera::orbit(e, a, &options), &options);
        assert_eq!(image.len(), 16 * 16);
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&format, bytes)) = data.split_first() else { return };
    let ext = ["obj", "off", "stl", "obj"][format as usize & 3];
    let ext = if format & 4 != 0 { ext.to_ascii_uppercase() } else { ext.to_string() };
    if ext.eq_ignore_ascii_case("off") {
        let sizes: Vec<u8> = bytes.iter().rev().take(8).copied().collect();
        if let Ok(mesh) = parse_off(common::reader(bytes, format >> 3, &sizes)) {
            let _ = mesh.validate();
        }
    }
    let path = common::write_scratch(&format!("fuzz.{ext}"), bytes);
    let Ok(mesh) = load_mesh(&path) else { return };
    mesh.validate().expect("load_mesh validates");
    let area = mesh.surface_area();
    assert!(area > 0.0, "a valid mesh has positive area, got {area}");
    for alignment in [Alignment::None, Alignment::Pca] {
        let mut m = mesh.clone();
        if m.prepare(alignment).is_ok() {
            for p in &m.positions {
                assert!(p.iter().all(|c| c.is_finite()), "{alignment:?}: non-finite vertex {p:?} after prepare");
            }
            // `normalize_into_unit_sphere`: "the farthest vertex is at distance 1".
            let farthest = m.positions.iter().map(|p| p.iter().map(|c| c * c).sum::<f32>().sqrt()).fold(0.0, f32::max);
            assert!((farthest - 1.0).abs() < 1e-3, "{alignment:?}: farthest vertex at {farthest} after prepare");
            if alignment == Alignment::None {
                let _ = m.principal_axes();
            }
            render_a_little(&m);
        }
    }
});
