//! An occluding board beside the object, as a shelf wall, a tabletop or a neighbouring box would
//! be, facing the object from a direction drawn per object uniformly over the sphere. From the
//! cap of the view sphere behind it the camera sees the board instead of the object, so views
//! differ in what they reveal and where the camera looks next matters: an agent can tell that it
//! is behind the board (a flat surface fills the view, shaded by the angle it is seen at), and
//! from elsewhere the board shows as background beside the object.
//!
//! Geometry in the renderer's frame (unit-sphere object at the origin, y up): a thin rectangle
//! whose inner face lies at [`Occluder::distance`] from the centre, perpendicular to its
//! direction, centred on it, turned about it by a random angle.

use nalgebra::{Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mesh::Mesh;
use crate::procedural::box_mesh;
use crate::render::{Camera, RenderOptions};

/// The board's size and distance, in object radii.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Occluder {
    /// Distance of the inner face from the object's centre (must exceed 1).
    pub distance: f32,
    /// The rectangle's sides.
    pub width: f32,
    pub height: f32,
    /// Thickness along its direction.
    pub thickness: f32,
}

impl Default for Occluder {
    /// A board that hides the object from the views within about 50 degrees of its direction
    /// (about a fifth of the view sphere) at the default camera distance.
    fn default() -> Self {
        Occluder { distance: 1.1, width: 3.6, height: 3.6, thickness: 0.05 }
    }
}

/// Why a board does not fit the scene.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OccluderError {
    #[error("occluder distance {0} must be finite and exceed the object's radius 1")]
    TouchesObject(f32),
    #[error("occluder width, height and thickness must be positive and finite (got {width} x {height} x {thickness})")]
    Degenerate { width: f32, height: f32, thickness: f32 },
    #[error("no placement of the occluder within {0} draws leaves every camera outside it; make it smaller")]
    EnclosesCameras(usize),
    #[error("{0} boards per object: must be 1 to {MAX_BOARDS}")]
    BoardCount(usize),
}

/// The most boards beside one object.
pub const MAX_BOARDS: usize = 8;

/// Draws per object before a board that encloses a camera in every one is an error.
const PLACEMENT_DRAWS: usize = 64;

impl Occluder {
    /// Checks the board's size: it must clear the object.
    pub fn validate(&self) -> Result<(), OccluderError> {
        // Comparisons that a NaN fails; an infinite size is no board either.
        let clears_object = self.distance > 1.0 && self.distance.is_finite();
        let has_extent = [self.width, self.height, self.thickness].iter().all(|&x| x > 0.0 && x.is_finite());
        if !clears_object {
            return Err(OccluderError::TouchesObject(self.distance));
        }
        if !has_extent {
            return Err(OccluderError::Degenerate {
                width: self.width,
                height: self.height,
                thickness: self.thickness,
            });
        }
        Ok(())
    }

    /// The board placed by `turn`: made facing the object from +z, then turned.
    pub fn mesh(&self, turn: &Rotation3<f32>) -> Mesh {
        let mut board =
            box_mesh([0.0, 0.0, self.distance + self.thickness / 2.0], [self.width, self.height, self.thickness]);
        for p in &mut board.positions {
            *p = (turn * Vector3::from(*p)).into();
        }
        board
    }

    /// Whether the board placed by `turn` holds the world point `p`.
    fn encloses(&self, turn: &Rotation3<f32>, p: Vector3<f32>) -> bool {
        let local = turn.inverse() * p;
        local.x.abs() <= self.width / 2.0
            && local.y.abs() <= self.height / 2.0
            && (self.distance..=self.distance + self.thickness).contains(&local.z)
    }
}

/// Where each object's boards stand: each a direction uniform on the sphere and a turn about it,
/// drawn from a seed with the object's index and the board's as the stream (so a render is
/// reproducible, objects differ, and a second board leaves the first where it was), and drawn
/// again while the board would enclose one of `cameras`. Boards may cross one another.
#[derive(Clone, Debug, PartialEq)]
pub struct OccluderLayout {
    pub board: Occluder,
    /// Boards beside every object, 1 to [`MAX_BOARDS`].
    pub boards: usize,
    pub seed: u64,
    /// Eye positions the board must leave free (the grid's views).
    pub cameras: Vec<Vector3<f32>>,
}

impl OccluderLayout {
    /// The layout of `boards` boards per object that leaves every view of `grid` free.
    pub fn for_grid(
        board: Occluder,
        boards: usize,
        seed: u64,
        grid: &metaview_core::GridSpec,
        options: &RenderOptions,
    ) -> Result<OccluderLayout, OccluderError> {
        board.validate()?;
        if !(1..=MAX_BOARDS).contains(&boards) {
            return Err(OccluderError::BoardCount(boards));
        }
        let cameras = grid
            .poses()
            .map(|pose| {
                let (e, a) = grid.angles_deg(pose);
                Camera::orbit(e, a, options).eye()
            })
            .collect();
        Ok(OccluderLayout { board, boards, seed, cameras })
    }

    /// The placement of object `index`'s first board.
    pub fn turn(&self, index: usize) -> Result<Rotation3<f32>, OccluderError> {
        self.board_turn(index, 0)
    }

    /// The placement of object `index`'s board `board`.
    pub fn board_turn(&self, index: usize, board: usize) -> Result<Rotation3<f32>, OccluderError> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(index as u64 | (board as u64) << 32);
        for _ in 0..PLACEMENT_DRAWS {
            let (z, spin): (f32, f32) = (rng.random_range(-1.0..1.0), rng.random_range(0.0..std::f32::consts::TAU));
            let azimuth = rng.random_range(0.0..std::f32::consts::TAU);
            let r = (1.0 - z * z).sqrt();
            let direction = Vector3::new(r * azimuth.sin(), z, r * azimuth.cos());
            let face = Rotation3::rotation_between(&Vector3::z(), &direction)
                .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), std::f32::consts::PI));
            let turn = face * Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::z()), spin);
            if !self.cameras.iter().any(|&eye| self.board.encloses(&turn, eye)) {
                return Ok(turn);
            }
        }
        Err(OccluderError::EnclosesCameras(PLACEMENT_DRAWS))
    }

    /// `object` (prepared, in the unit sphere) with object `index`'s boards beside it, the
    /// object's triangles first.
    pub fn place(&self, object: &Mesh, index: usize) -> Result<Mesh, OccluderError> {
        let mut scene = object.clone();
        for board in 0..self.boards {
            scene.append(&self.board.mesh(&self.board_turn(index, board)?));
        }
        Ok(scene)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Alignment;
    use crate::procedural::procedural_object;
    use crate::render::render;

    fn object() -> Mesh {
        let mut m = procedural_object(3, 0);
        m.prepare(Alignment::None).unwrap();
        m
    }

    fn layout(seed: u64, board: Occluder) -> OccluderLayout {
        OccluderLayout::for_grid(board, 1, seed, &metaview_core::GridSpec::PAPER, &RenderOptions::default()).unwrap()
    }

    /// Elevation and azimuth (degrees) of a direction.
    fn angles(d: Vector3<f32>) -> (f32, f32) {
        (d.y.asin().to_degrees(), d.x.atan2(d.z).to_degrees())
    }

    #[test]
    fn the_board_hides_the_object_from_behind_it_and_not_from_the_far_side() {
        // One sample per pixel, so that a pixel is either the object's or not.
        let options = RenderOptions { supersample: 1, ..Default::default() };
        let layout = layout(1, Occluder::default());
        let plain = object();
        for index in 0..4 {
            let scene = layout.place(&plain, index).unwrap();
            let direction = layout.turn(index).unwrap() * Vector3::z();
            let view = |mesh: &Mesh, d: Vector3<f32>| {
                let (e, a) = angles(d);
                render(mesh, &Camera::orbit(e, a, &options), &options)
            };
            // Behind the board: every pixel is the board, whatever the object.
            let behind = view(&scene, direction);
            assert!(behind.iter().all(|&p| p > 100), "object {index}: the board fills the view from behind it");
            assert_ne!(behind, view(&plain, direction));
            // Opposite the board the object is in front of it: its pixels are unchanged, and the
            // board only fills in the background.
            let (far, far_plain) = (view(&scene, -direction), view(&plain, -direction));
            for (&with, &without) in far.iter().zip(&far_plain) {
                assert!(without == 0 || with == without, "object {index}: an object pixel changed on the far side");
            }
            assert!(far.iter().zip(&far_plain).any(|(&w, &p)| p == 0 && w > 0), "the board shows around the object");
        }
    }

    #[test]
    fn placements_are_reproducible_spread_and_leave_the_cameras_free() {
        let layout = layout(7, Occluder::default());
        let directions: Vec<Vector3<f32>> = (0..400).map(|i| layout.turn(i).unwrap() * Vector3::z()).collect();
        assert_eq!(directions, (0..400).map(|i| layout.turn(i).unwrap() * Vector3::z()).collect::<Vec<_>>());
        for axis in 0..3 {
            let mean = directions.iter().map(|d| d[axis]).sum::<f32>() / 400.0;
            assert!(mean.abs() < 0.1, "axis {axis}: mean direction component {mean}");
        }
        let upper = directions.iter().filter(|d| d.y > 0.0).count();
        assert!((160..=240).contains(&upper), "{upper} of 400 boards above the centre");
        for i in 0..400 {
            let turn = layout.turn(i).unwrap();
            assert!(layout.cameras.iter().all(|&eye| !layout.board.encloses(&turn, eye)));
        }
        let other = OccluderLayout { seed: 8, ..layout.clone() };
        assert_ne!(other.turn(0).unwrap(), layout.turn(0).unwrap());
    }

    #[test]
    fn boards_that_do_not_fit_are_named() {
        let grid = metaview_core::GridSpec::PAPER;
        let fits = |board: Occluder| {
            OccluderLayout::for_grid(board, 1, 1, &grid, &RenderOptions::default()).and_then(|l| l.turn(0)).map(|_| ())
        };
        assert_eq!(fits(Occluder { distance: 0.9, ..Default::default() }), Err(OccluderError::TouchesObject(0.9)));
        assert!(matches!(fits(Occluder { width: 0.0, ..Default::default() }), Err(OccluderError::Degenerate { .. })));
        // A slab reaching through the camera sphere in every direction encloses some camera.
        let slab = Occluder { thickness: 3.0, width: 8.0, height: 8.0, ..Default::default() };
        assert_eq!(fits(slab), Err(OccluderError::EnclosesCameras(PLACEMENT_DRAWS)));
        for boards in [0, MAX_BOARDS + 1] {
            let layout = OccluderLayout::for_grid(Occluder::default(), boards, 1, &grid, &RenderOptions::default());
            assert_eq!(layout, Err(OccluderError::BoardCount(boards)));
        }
    }

    #[test]
    fn more_boards_keep_the_first_where_it_was_and_hide_more() {
        let options = RenderOptions { supersample: 1, size: 16, ..Default::default() };
        let grid = metaview_core::GridSpec::PAPER;
        let with = |boards| OccluderLayout::for_grid(Occluder::default(), boards, 5, &grid, &options).unwrap();
        let (one, three) = (with(1), with(3));
        let plain = object();
        let mut hidden = [0usize; 2];
        for index in 0..6 {
            assert_eq!(one.turn(index).unwrap(), three.turn(index).unwrap());
            let turns: Vec<_> = (0..3).map(|b| three.board_turn(index, b).unwrap()).collect();
            assert!(turns[1] != turns[0] && turns[2] != turns[1], "object {index}: boards drawn apart");
            for (count, layout) in hidden.iter_mut().zip([&one, &three]) {
                let scene = layout.place(&plain, index).unwrap();
                assert_eq!(
                    scene.triangles[..plain.triangles.len()],
                    plain.triangles[..],
                    "the object's triangles first"
                );
                *count += grid
                    .poses()
                    .filter(|&pose| {
                        let (e, a) = grid.angles_deg(pose);
                        crate::render::visible_fraction(&plain, &scene, &Camera::orbit(e, a, &options), &options) < 0.5
                    })
                    .count();
            }
        }
        assert!(hidden[1] > hidden[0], "three boards hide more views than one: {hidden:?}");
    }
}
