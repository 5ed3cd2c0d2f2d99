//! Augmented renders in the simulated world: copies of a mesh seen slightly otherwise, so that a
//! recogniser trained on them cannot learn the exact pixels of the few training meshes.
//!
//! A [`Jitter`] turns the prepared mesh about the vertical axis by an angle off the grid's
//! azimuth lattice, tilts it a little about the horizontal axis, scales it down a little,
//! mirrors it or not, and lights it with another ambient level. Every copy keeps its mesh's class
//! (the label never changes), and is named `<mesh name>~aug<k>`
//! ([`metaview_runtime::data::dataset::AUGMENTED_COPY_MARK`]), so that tasks treat every rendering of
//! one mesh as one object ([`metaview_runtime::data::episode::Groups`]).

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mesh::Mesh;
use crate::render::RenderOptions;

/// Largest tilt about the horizontal axis, degrees.
pub const MAX_TILT_DEG: f32 = 10.0;
/// Scales drawn from `[MIN_SCALE, 1]` (down only, so the unit sphere still frames the mesh).
pub const MIN_SCALE: f32 = 0.85;
/// Ambient light levels drawn from this range (the renderer's default is 0.2).
pub const AMBIENT: (f32, f32) = (0.1, 0.3);
/// Most augmented copies per mesh a render may ask for.
pub const MAX_COPIES: u32 = 16;

/// One augmented copy's transform and light.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jitter {
    /// Turn about the vertical (y) axis, in `[0, azimuth step)` degrees.
    pub yaw_deg: f32,
    /// Tilt about the x axis, in `[-MAX_TILT_DEG, MAX_TILT_DEG]` degrees.
    pub tilt_deg: f32,
    /// Uniform scale in `[MIN_SCALE, 1]`.
    pub scale: f32,
    /// Mirror in x (a left-right flip).
    pub mirror: bool,
    /// The render's ambient light level.
    pub ambient: f32,
}

impl Jitter {
    /// Copy `copy` (from 1) of catalog entry `object`, drawn from the stream `(seed, object)`, for
    /// a grid whose azimuths are `azimuth_step_deg` apart.
    pub fn draw(seed: u64, object: usize, copy: u32, azimuth_step_deg: f32) -> Jitter {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x61_7567_6d65_6e74);
        rng.set_stream(((object as u64) << 8) | copy as u64);
        Jitter {
            yaw_deg: rng.random_range(0.0..azimuth_step_deg),
            tilt_deg: rng.random_range(-MAX_TILT_DEG..=MAX_TILT_DEG),
            scale: rng.random_range(MIN_SCALE..=1.0),
            mirror: rng.random_bool(0.5),
            ambient: rng.random_range(AMBIENT.0..=AMBIENT.1),
        }
    }

    /// Applies the transform to a prepared mesh (in the unit sphere, centred): it stays in it.
    pub fn apply(&self, mesh: &mut Mesh) {
        let yaw = Rotation3::from_axis_angle(&Vector3::y_axis(), (self.yaw_deg as f64).to_radians());
        let tilt = Rotation3::from_axis_angle(&Vector3::x_axis(), (self.tilt_deg as f64).to_radians());
        let mirror = Matrix3::from_diagonal(&Vector3::new(if self.mirror { -1.0 } else { 1.0 }, 1.0, 1.0));
        let transform: Matrix3<f64> = tilt.matrix() * yaw.matrix() * mirror * self.scale as f64;
        mesh.rotate(&transform);
    }

    /// The render options of this copy: `base` with its ambient level.
    pub fn options(&self, base: &RenderOptions) -> RenderOptions {
        RenderOptions { ambient: self.ambient, ..*base }
    }

    /// How the copy was made, for its object record's `source`.
    pub fn describe(&self) -> String {
        format!(
            "augmented: yaw {:.1} deg, tilt {:.1} deg, scale {:.3}, mirror {}, ambient {:.2}",
            self.yaw_deg, self.tilt_deg, self.scale, self.mirror, self.ambient
        )
    }
}

/// Which meshes get augmented copies, and how many.
#[derive(Clone, Debug)]
pub struct Augmentation {
    /// Copies per mesh (1 to [`MAX_COPIES`]).
    pub copies: u32,
    pub seed: u64,
    /// Per catalog class: whether its meshes are augmented (the meta-training classes only, so
    /// that validation and test stay the plain renders).
    pub classes: Vec<bool>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitters_are_reproducible_in_range_and_keep_the_mesh_in_the_unit_sphere() {
        let a = Jitter::draw(3, 7, 1, 60.0);
        assert_eq!(a, Jitter::draw(3, 7, 1, 60.0));
        assert_ne!(a, Jitter::draw(3, 7, 2, 60.0));
        assert_ne!(a, Jitter::draw(3, 8, 1, 60.0));
        for object in 0..50 {
            let j = Jitter::draw(1, object, 1 + object as u32 % 4, 60.0);
            assert!((0.0..60.0).contains(&j.yaw_deg), "{j:?}");
            assert!(j.tilt_deg.abs() <= MAX_TILT_DEG && (MIN_SCALE..=1.0).contains(&j.scale), "{j:?}");
            assert!((AMBIENT.0..=AMBIENT.1).contains(&j.ambient), "{j:?}");
            let mut mesh = crate::procedural::procedural_object(object % 5, 0);
            mesh.prepare(crate::mesh::Alignment::None).unwrap();
            j.apply(&mut mesh);
            let radius =
                mesh.positions.iter().map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()).fold(0f32, f32::max);
            assert!(radius <= 1.0 + 1e-4, "{j:?}: radius {radius}");
        }
    }
}
