//! Procedural object meshes made in code, so that the demo and tests run on a fresh clone with no
//! data: a few everyday classes (mugs, bottles, chairs, lamps, tables), each with seeded
//! instances whose proportions vary. Every shape is y-up, with outward winding.

use std::f32::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mesh::Mesh;

/// The procedural classes, in label order.
pub const PROCEDURAL_CLASSES: [&str; 5] = ["bottle", "chair", "lamp", "mug", "table"];

/// Segments around every surface of revolution.
const SEGMENTS: usize = 24;

impl Mesh {
    /// Appends another mesh's triangles to this one.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.triangles.extend(other.triangles.iter().map(|t| t.map(|i| i + base)));
    }
}

/// An axis-aligned box with the given centre and full edge lengths.
pub fn box_mesh(centre: [f32; 3], size: [f32; 3]) -> Mesh {
    let h = size.map(|s| s / 2.0);
    let positions = (0..8)
        .map(|i| {
            let sign = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
            [centre[0] + sign(1) * h[0], centre[1] + sign(2) * h[1], centre[2] + sign(4) * h[2]]
        })
        .collect();
    // Corner index bits: 1 = +x, 2 = +y, 4 = +z. Each face wound counter-clockwise from outside.
    let quads = [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]];
    let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
    Mesh { positions, triangles }
}

/// A closed surface of revolution about the y axis through `(x, z) = centre`: `profile` lists
/// `(radius, height)` from bottom to top; the ends are capped with fans.
pub fn lathe(centre: [f32; 2], profile: &[(f32, f32)]) -> Mesh {
    let mut positions = Vec::new();
    for &(r, y) in profile {
        for s in 0..SEGMENTS {
            let a = TAU * s as f32 / SEGMENTS as f32;
            positions.push([centre[0] + r * a.cos(), y, centre[1] - r * a.sin()]);
        }
    }
    let ring = |k: usize, s: usize| (k * SEGMENTS + s % SEGMENTS) as u32;
    let mut triangles = Vec::new();
    for k in 0..profile.len() - 1 {
        for s in 0..SEGMENTS {
            triangles.push([ring(k, s), ring(k, s + 1), ring(k + 1, s + 1)]);
            triangles.push([ring(k, s), ring(k + 1, s + 1), ring(k + 1, s)]);
        }
    }
    let bottom = positions.len() as u32;
    positions.push([centre[0], profile[0].1, centre[1]]);
    let top = positions.len() as u32;
    positions.push([centre[0], profile[profile.len() - 1].1, centre[1]]);
    let last = profile.len() - 1;
    for s in 0..SEGMENTS {
        triangles.push([bottom, ring(0, s + 1), ring(0, s)]);
        triangles.push([top, ring(last, s), ring(last, s + 1)]);
    }
    Mesh { positions, triangles }
}

/// A vertical cylinder standing on height `bottom`.
pub fn cylinder(centre: [f32; 2], radius: f32, bottom: f32, height: f32) -> Mesh {
    lathe(centre, &[(radius, bottom), (radius, bottom + height)])
}

/// A torus in the x-y plane (a mug handle), centred at `centre`.
pub fn torus(centre: [f32; 3], major: f32, minor: f32) -> Mesh {
    const TUBE: usize = 12;
    let mut positions = Vec::new();
    for s in 0..SEGMENTS {
        let a = TAU * s as f32 / SEGMENTS as f32;
        for t in 0..TUBE {
            let b = TAU * t as f32 / TUBE as f32;
            let r = major + minor * b.cos();
            positions.push([centre[0] + r * a.cos(), centre[1] + r * a.sin(), centre[2] + minor * b.sin()]);
        }
    }
    let at = |s: usize, t: usize| ((s % SEGMENTS) * TUBE + t % TUBE) as u32;
    let mut triangles = Vec::new();
    for s in 0..SEGMENTS {
        for t in 0..TUBE {
            triangles.push([at(s, t), at(s + 1, t), at(s + 1, t + 1)]);
            triangles.push([at(s, t), at(s + 1, t + 1), at(s, t + 1)]);
        }
    }
    Mesh { positions, triangles }
}

/// Instance `instance` of procedural class `class` (an index into [`PROCEDURAL_CLASSES`]); the
/// same arguments always give the same mesh. Not yet normalised into the unit sphere.
pub fn procedural_object(class: usize, instance: u32) -> Mesh {
    let mut rng = ChaCha8Rng::seed_from_u64(((class as u64) << 32) | instance as u64);
    let mut u = |lo: f32, hi: f32| rng.random_range(lo..hi);
    match PROCEDURAL_CLASSES[class % PROCEDURAL_CLASSES.len()] {
        "bottle" => {
            let (r, h, neck) = (u(0.25, 0.4), u(1.2, 1.8), u(0.08, 0.14));
            let shoulder = h * u(0.55, 0.75);
            lathe(
                [0.0, 0.0],
                &[(r * 0.9, 0.0), (r, 0.05), (r, shoulder), (neck, shoulder + 0.25), (neck, h), (neck * 1.2, h + 0.02)],
            )
        }
        "mug" => {
            let (r, h) = (u(0.35, 0.5), u(0.6, 1.0));
            let mut m = lathe([0.0, 0.0], &[(r * 0.95, 0.0), (r, 0.04), (r * u(1.0, 1.15), h)]);
            let handle = u(0.18, 0.3);
            m.append(&torus([r + handle * 0.6, h / 2.0, 0.0], handle, u(0.04, 0.07)));
            m
        }
        "chair" => {
            let (w, d, seat_h, back_h, leg) = (u(0.8, 1.1), u(0.8, 1.1), u(0.8, 1.0), u(0.7, 1.2), u(0.06, 0.1));
            let mut m = box_mesh([0.0, seat_h, 0.0], [w, 0.08, d]);
            for (x, z) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                m.append(&box_mesh([x * (w - leg) / 2.0, seat_h / 2.0, z * (d - leg) / 2.0], [leg, seat_h, leg]));
            }
            m.append(&box_mesh([0.0, seat_h + back_h / 2.0, -(d - 0.06) / 2.0], [w, back_h, 0.06]));
            m
        }
        "lamp" => {
            let (base, pole_h, shade) = (u(0.25, 0.4), u(1.0, 1.6), u(0.3, 0.5));
            let mut m = cylinder([0.0, 0.0], base, 0.0, 0.06);
            let arm = u(0.0, 0.35);
            m.append(&cylinder([0.0, 0.0], 0.03, 0.06, pole_h));
            m.append(&box_mesh([arm / 2.0, pole_h, 0.0], [arm + 0.06, 0.05, 0.05]));
            m.append(&lathe([arm, 0.0], &[(shade, pole_h - 0.3), (shade * u(0.4, 0.7), pole_h + 0.05)]));
            m
        }
        _ => {
            let (w, d, h, top) = (u(1.2, 2.0), u(0.7, 1.2), u(0.6, 0.9), u(0.05, 0.1));
            let round = u(0.0, 1.0) < 0.3;
            let mut m = if round {
                cylinder([0.0, 0.0], d / 1.6, h, top)
            } else {
                box_mesh([0.0, h + top / 2.0, 0.0], [w, top, d])
            };
            let (lx, lz) = if round { (d / 3.5, d / 3.5) } else { (w / 2.0 - 0.1, d / 2.0 - 0.1) };
            for (x, z) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                m.append(&box_mesh([x * lx, h / 2.0, z * lz], [0.07, h, 0.07]));
            }
            m
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_objects_are_valid_deterministic_and_varied() {
        for class in 0..PROCEDURAL_CLASSES.len() {
            let a = procedural_object(class, 0);
            a.validate().unwrap();
            assert_eq!(a, procedural_object(class, 0));
            assert_ne!(a, procedural_object(class, 1), "instances of {} must differ", PROCEDURAL_CLASSES[class]);
        }
    }

    #[test]
    fn box_has_outward_winding() {
        let m = box_mesh([0.0, 0.0, 0.0], [2.0, 2.0, 2.0]);
        assert!((m.surface_area() - 24.0).abs() < 1e-9);
        for t in &m.triangles {
            let [a, b, c] = t.map(|i| nalgebra::Vector3::from(m.positions[i as usize]));
            let normal = (b - a).cross(&(c - a));
            assert!(normal.dot(&((a + b + c) / 3.0)) > 0.0, "inward face {t:?}");
        }
    }
}
