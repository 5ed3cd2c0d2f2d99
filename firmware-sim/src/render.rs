//! A software renderer for grayscale object views.
//!
//! The camera sits on a sphere of radius [`RenderOptions::camera_distance`] around the origin
//! (where [`Mesh::prepare`] puts the object's centre), looking at it, y up. Elevation `e` and
//! azimuth `a` put the eye at `d * (cos e sin a, sin e, cos e cos a)`: azimuth 0 looks down -z,
//! positive elevation looks from above. The perspective field of view is the one that just frames
//! the unit sphere, times [`RenderOptions::margin`].
//!
//! Rasterisation: per-pixel z-buffer (interpolating 1/z), triangles clipped at a near plane just
//! in front of the eye, flat Lambert + ambient shading with a point light at the eye, and
//! supersampling (each output pixel averages `supersample^2` samples).
//! Faces are lit two-sided: real meshes (INFOMR, ModelNet) have inconsistent winding and holes, so
//! a face seen from behind is shaded with its normal flipped instead of culled; the z-buffer alone
//! decides visibility. The background is 0; lit surfaces are at least `ambient * 255`.

use nalgebra::Vector3;

use crate::mesh::Mesh;

/// Renderer settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Output side in pixels.
    pub size: u32,
    /// Samples per pixel along each axis.
    pub supersample: u32,
    /// Eye distance from the object's centre, in unit-sphere radii (must exceed 1).
    pub camera_distance: f32,
    /// Field of view scale over the one that exactly frames the unit sphere.
    pub margin: f32,
    /// Brightness of a surface facing away from the light, in [0, 1].
    pub ambient: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { size: 32, supersample: 4, camera_distance: 2.5, margin: 1.05, ambient: 0.2 }
    }
}

/// A pinhole camera looking at the origin.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    eye: Vector3<f32>,
    right: Vector3<f32>,
    up: Vector3<f32>,
    forward: Vector3<f32>,
    /// Projection scale: normalised image coordinate = focal * x / z.
    focal: f32,
}

impl Camera {
    /// The camera at elevation and azimuth (degrees) on the sphere of radius `distance`.
    pub fn orbit(elevation_deg: f32, azimuth_deg: f32, options: &RenderOptions) -> Camera {
        let (e, a) = (elevation_deg.to_radians(), azimuth_deg.to_radians());
        let d = options.camera_distance;
        let eye = Vector3::new(e.cos() * a.sin(), e.sin(), e.cos() * a.cos()) * d;
        let forward = -eye.normalize();
        // At the poles the world up is parallel to the view: use the azimuth's horizontal direction.
        let world_up =
            if e.cos().abs() < 1e-4 { Vector3::new(-a.sin(), 0.0, -a.cos()) * e.sin().signum() } else { Vector3::y() };
        let right = forward.cross(&world_up).normalize();
        let up = right.cross(&forward);
        let half_fov_tan = options.margin / (d * d - 1.0).sqrt();
        Camera { eye, right, up, forward, focal: 1.0 / half_fov_tan }
    }

    /// World point to camera coordinates (x right, y up, z depth along the view).
    fn to_camera(&self, p: Vector3<f32>) -> Vector3<f32> {
        let v = p - self.eye;
        Vector3::new(v.dot(&self.right), v.dot(&self.up), v.dot(&self.forward))
    }

    pub fn eye(&self) -> Vector3<f32> {
        self.eye
    }
}

/// Renders `mesh` (already in the unit sphere) from `camera` as a `size x size` grayscale image,
/// row-major, top row first.
pub fn render(mesh: &Mesh, camera: &Camera, options: &RenderOptions) -> Vec<u8> {
    let lambert = |_: usize, cosine: f32| options.ambient + (1.0 - options.ambient) * cosine;
    downsample(
        &shade_samples(mesh, camera, options, lambert),
        options.size as usize,
        options.supersample.max(1) as usize,
    )
}

/// The fraction of the object's own silhouette that shows from `camera` when it stands in
/// `scene`: the samples where the object alone is the nearest surface over those where it is
/// the nearest surface in `scene`, whose first triangles must be `object`'s (as
/// [`crate::occluder::OccluderLayout::place`] builds it). 1 when nothing hides it, 0 when
/// something hides all of it, and 1 for an object outside the view.
pub fn visible_fraction(object: &Mesh, scene: &Mesh, camera: &Camera, options: &RenderOptions) -> f32 {
    let own = object.triangles.len();
    let is_object = |triangle: usize, _: f32| if triangle < own { 1.0 } else { 0.0 };
    let alone: f32 = shade_samples(object, camera, options, is_object).iter().sum();
    let shown: f32 = shade_samples(scene, camera, options, is_object).iter().sum();
    if alone > 0.0 {
        (shown / alone).min(1.0)
    } else {
        1.0
    }
}

/// The supersampled shade buffer (`(size * supersample)^2` samples, row-major, 0 = nothing):
/// per sample the `intensity(triangle index, |cos|)` of the nearest triangle, `|cos|` the
/// cosine between its normal and the direction to the eye.
fn shade_samples(
    mesh: &Mesh,
    camera: &Camera,
    options: &RenderOptions,
    intensity: impl Fn(usize, f32) -> f32,
) -> Vec<f32> {
    let ss = options.supersample.max(1) as usize;
    let side = options.size as usize * ss;
    let half = side as f32 / 2.0;
    let in_camera: Vec<Vector3<f32>> = mesh.positions.iter().map(|&p| camera.to_camera(Vector3::from(p))).collect();
    // Screen position (pixels, y down) and 1/z of a point in front of the eye.
    let project = |c: Vector3<f32>| {
        let inv_z = 1.0 / c.z;
        [half + c.x * inv_z * camera.focal * half, half - c.y * inv_z * camera.focal * half, inv_z]
    };
    let projected: Vec<[f32; 3]> = in_camera.iter().map(|&c| project(c)).collect();
    let mut depth = vec![0.0f32; side * side]; // 1/z; 0 = nothing yet (infinitely far)
    let mut shade = vec![0.0f32; side * side];
    for (index, t) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = t.map(|i| Vector3::from(mesh.positions[i as usize]));
        let normal = (b - a).cross(&(c - a));
        let length = normal.norm();
        if length <= 0.0 {
            continue;
        }
        let to_eye = (camera.eye - (a + b + c) / 3.0).normalize();
        let cosine = (normal.dot(&to_eye) / length).abs();
        let value = intensity(index, cosine);
        let corners = t.map(|i| in_camera[i as usize]);
        if corners.iter().all(|c| c.z > NEAR) {
            rasterize(&mut depth, &mut shade, side, t.map(|i| projected[i as usize]), value);
        } else {
            // Scenery reaching behind the eye (an occluder beside the object): clip at the near plane.
            let polygon = clip_to_near_plane(&corners);
            for k in 1..polygon.len().saturating_sub(1) {
                let fan = [polygon[0], polygon[k], polygon[k + 1]].map(project);
                rasterize(&mut depth, &mut shade, side, fan, value);
            }
        }
    }
    shade
}

/// The depth in front of the eye below which geometry is clipped, in object radii.
const NEAR: f32 = 1e-3;

/// The part of a triangle (camera coordinates) in front of the near plane, as a convex polygon
/// of 0, 3 or 4 corners (one Sutherland-Hodgman pass).
fn clip_to_near_plane(corners: &[Vector3<f32>; 3]) -> Vec<Vector3<f32>> {
    let mut out = Vec::with_capacity(4);
    for i in 0..3 {
        let (p, q) = (corners[i], corners[(i + 1) % 3]);
        let (p_in, q_in) = (p.z > NEAR, q.z > NEAR);
        if p_in {
            out.push(p);
        }
        if p_in != q_in {
            out.push(p + (q - p) * ((NEAR - p.z) / (q.z - p.z)));
        }
    }
    out
}

/// Fills one triangle into the buffers, keeping the nearest surface per sample (sample centres at
/// half-pixel offsets).
fn rasterize(depth: &mut [f32], shade: &mut [f32], side: usize, p: [[f32; 3]; 3], intensity: f32) {
    let edge = |a: [f32; 3], b: [f32; 3], x: f32, y: f32| (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]);
    let area = edge(p[0], p[1], p[2][0], p[2][1]);
    if area.abs() < 1e-12 {
        return;
    }
    let min_x = p.iter().map(|v| v[0]).fold(f32::INFINITY, f32::min).floor().max(0.0) as usize;
    let max_x = p.iter().map(|v| v[0]).fold(f32::NEG_INFINITY, f32::max).ceil().min(side as f32) as usize;
    let min_y = p.iter().map(|v| v[1]).fold(f32::INFINITY, f32::min).floor().max(0.0) as usize;
    let max_y = p.iter().map(|v| v[1]).fold(f32::NEG_INFINITY, f32::max).ceil().min(side as f32) as usize;
    for y in min_y..max_y {
        let sy = y as f32 + 0.5;
        for x in min_x..max_x {
            let sx = x as f32 + 0.5;
            let w0 = edge(p[1], p[2], sx, sy) / area;
            let w1 = edge(p[2], p[0], sx, sy) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let inv_z = w0 * p[0][2] + w1 * p[1][2] + w2 * p[2][2];
            let i = y * side + x;
            if inv_z > depth[i] {
                depth[i] = inv_z;
                shade[i] = intensity;
            }
        }
    }
}

/// Box-filters `ss x ss` blocks of the supersampled shade buffer into bytes.
fn downsample(shade: &[f32], size: usize, ss: usize) -> Vec<u8> {
    let side = size * ss;
    let mut out = vec![0u8; size * size];
    for y in 0..size {
        for x in 0..size {
            let mut sum = 0.0;
            for dy in 0..ss {
                let row = (y * ss + dy) * side + x * ss;
                sum += shade[row..row + ss].iter().sum::<f32>();
            }
            out[y * size + x] = (sum / (ss * ss) as f32 * 255.0).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Alignment;
    use crate::procedural::{box_mesh, procedural_object};

    fn cube() -> Mesh {
        let mut m = box_mesh([0.0; 3], [2.0; 3]);
        m.prepare(Alignment::None).unwrap();
        m
    }

    fn coverage(image: &[u8]) -> f32 {
        image.iter().filter(|&&p| p > 0).count() as f32 / image.len() as f32
    }

    /// Area of the convex hull of 2-D points (monotone chain).
    fn hull_area(mut points: Vec<[f32; 2]>) -> f32 {
        points.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
        let cross =
            |o: [f32; 2], a: [f32; 2], b: [f32; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
        let mut hull: Vec<[f32; 2]> = Vec::new();
        for pass in 0..2 {
            let start = hull.len();
            let ordered: Vec<[f32; 2]> =
                if pass == 0 { points.clone() } else { points.iter().rev().copied().collect() };
            for p in ordered {
                while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                    hull.pop();
                }
                hull.push(p);
            }
            hull.pop();
        }
        let n = hull.len();
        (0..n).map(|i| cross([0.0, 0.0], hull[i], hull[(i + 1) % n])).sum::<f32>() / 2.0
    }

    #[test]
    fn cube_silhouette_matches_the_projection() {
        // With ambient 1 every covered sample is white, so the mean pixel is the covered fraction.
        let flat = RenderOptions { size: 64, ambient: 1.0, ..Default::default() };
        let m = cube();
        for (e, a) in [(0.0, 0.0), (35.26, 45.0), (30.0, 60.0), (-60.0, 120.0), (60.0, 300.0), (90.0, 0.0)] {
            let camera = Camera::orbit(e, a, &flat);
            let image = render(&m, &camera, &flat);
            let measured = image.iter().map(|&p| p as f32).sum::<f32>() / 255.0 / image.len() as f32;
            // A convex body's silhouette is the hull of its projected corners; the image plane is [-1, 1]^2.
            let corners: Vec<[f32; 2]> = m
                .positions
                .iter()
                .map(|&p| {
                    let c = camera.to_camera(Vector3::from(p));
                    [camera.focal * c.x / c.z, camera.focal * c.y / c.z]
                })
                .collect();
            let expected = hull_area(corners) / 4.0;
            assert!((measured - expected).abs() < 0.004, "pose ({e}, {a}): area {measured} vs {expected}");
        }
        // Face-on with default shading, the front face is lit head-on: nearly white.
        let options = RenderOptions { size: 64, ..Default::default() };
        let image = render(&m, &Camera::orbit(0.0, 0.0, &options), &options);
        assert!(image[32 * 64 + 32] > 245, "centre pixel {}", image[32 * 64 + 32]);
        assert_eq!(image[0], 0, "background must stay black");
    }

    #[test]
    fn front_and_back_views_differ_and_neighbours_overlap() {
        let options = RenderOptions::default();
        let mut mug = procedural_object(3, 0);
        mug.prepare(Alignment::None).unwrap();
        let grid = metaview_core::GridSpec::PAPER;
        let views: Vec<Vec<u8>> = grid
            .poses()
            .map(|pose| {
                let (e, a) = grid.angles_deg(pose);
                render(&mug, &Camera::orbit(e, a, &options), &options)
            })
            .collect();
        let distance = |a: &[u8], b: &[u8]| a.iter().zip(b).map(|(&x, &y)| (x as f32 - y as f32).abs()).sum::<f32>();
        // Not all views are identical; all of them show the object.
        for v in &views {
            assert!(coverage(v) > 0.1, "empty view");
        }
        let distinct = views.iter().filter(|v| distance(v, &views[0]) > 0.0).count();
        assert!(distinct >= views.len() - 2, "only {distinct} views differ from the first");
        // At the equator (row 2): the handle side (azimuth 90) and the far side differ, and a view
        // resembles its 60-degree neighbour more than the opposite view.
        let row = 2 * grid.azimuth_count();
        let (front, next, back) = (&views[row], &views[row + 1], &views[row + 3]);
        assert!(distance(front, back) > 0.0);
        assert!(distance(front, next) < distance(front, back), "neighbouring views must overlap");
    }

    #[test]
    fn scenery_reaching_behind_the_eye_is_clipped_not_dropped() {
        // A floor under the object that extends far behind the camera: every floor triangle has
        // a corner behind the eye, so without clipping the floor would vanish.
        let options = RenderOptions { supersample: 1, ..Default::default() };
        let floor = box_mesh([0.0, -1.15, 0.0], [20.0, 0.1, 20.0]);
        let image = render(&floor, &Camera::orbit(0.0, 0.0, &options), &options);
        let side = options.size as usize;
        let row = |y: usize| &image[y * side..(y + 1) * side];
        assert!(row(side - 1).iter().all(|&p| p > 0), "the floor fills the bottom row: {:?}", row(side - 1));
        assert!(row(0).iter().all(|&p| p == 0), "nothing above the horizon");
    }

    #[test]
    fn poles_render_without_degenerate_cameras() {
        let options = RenderOptions::default();
        let m = cube();
        for e in [-90.0, 90.0] {
            let image = render(&m, &Camera::orbit(e, 30.0, &options), &options);
            assert!(coverage(&image) > 0.2, "elevation {e}");
        }
    }
}
