//! An object rendered alone for its visibility: its silhouette with no other object, no bin and no
//! image border ([`render_alone`] -> [`AloneMask`]), and the tight box of a pixel set
//! ([`bbox_of`]).

use super::camera::{CameraRays, project_camera_point};
use super::geometry::SceneGeometry;
use crate::scene::Scene;

/// An object rendered alone (no other object, no bin, no image border): its silhouette on a crop
/// of the extended image plane, pixel-centre rays with the scene's intrinsics.
#[derive(Clone, Debug, PartialEq)]
pub struct AloneMask {
    /// Image x of the crop's first column (may be negative or beyond the image).
    pub x0: i32,
    /// Image y of the crop's first row.
    pub y0: i32,
    /// Crop width, pixels.
    pub width: u32,
    /// Crop height, pixels.
    pub height: u32,
    /// Row-major `[height, width]` silhouette.
    pub mask: Vec<bool>,
}

impl AloneMask {
    /// Silhouette pixel count on the whole extended canvas.
    pub fn count(&self) -> u64 {
        self.mask.iter().filter(|&&m| m).count() as u64
    }

    /// Whether image pixel `(x, y)` is in the silhouette.
    pub fn contains(&self, x: i32, y: i32) -> bool {
        let (cx, cy) = (x - self.x0, y - self.y0);
        cx >= 0
            && cy >= 0
            && (cx as u32) < self.width
            && (cy as u32) < self.height
            && self.mask[cy as usize * self.width as usize + cx as usize]
    }

    /// Silhouette pixels inside the `width x height` image.
    pub fn count_in_image(&self, width: u32, height: u32) -> u64 {
        self.pixels()
            .filter(|&(x, y)| x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height)
            .count() as u64
    }

    /// Tight box `[x, y, w, h]` (image pixels, unclipped) of the whole silhouette.
    pub fn bbox(&self) -> Option<[i32; 4]> {
        bbox_of(self.pixels())
    }

    /// Tight box `[x, y, w, h]` of the silhouette's part inside the `width x height` image.
    pub fn bbox_in_image(&self, width: u32, height: u32) -> Option<[i32; 4]> {
        bbox_of(
            self.pixels()
                .filter(|&(x, y)| x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height),
        )
    }

    /// Image coordinates of the silhouette's pixels.
    pub fn pixels(&self) -> impl Iterator<Item = (i32, i32)> + '_ {
        self.mask
            .iter()
            .enumerate()
            .filter(|(_, m)| **m)
            .map(|(i, _)| {
                let w = self.width as usize;
                (self.x0 + (i % w) as i32, self.y0 + (i / w) as i32)
            })
    }
}

/// Tight `[x, y, w, h]` of a set of pixels.
pub fn bbox_of(pixels: impl Iterator<Item = (i32, i32)>) -> Option<[i32; 4]> {
    let mut b: Option<[i32; 4]> = None;
    for (x, y) in pixels {
        b = Some(match b {
            None => [x, y, x, y],
            Some([x0, y0, x1, y1]) => [x0.min(x), y0.min(y), x1.max(x), y1.max(y)],
        });
    }
    b.map(|[x0, y0, x1, y1]| [x0, y0, x1 - x0 + 1, y1 - y0 + 1])
}

/// Renders object `index` alone. The crop is the projection of the object's bounding box, limited
/// to the extended canvas `[-width, 2 width) x [-height, 2 height)` (three image sizes each way:
/// an object resting in the bin in front of the camera always fits; one reaching behind the camera
/// is cut there).
pub fn render_alone(scene: &Scene, geometry: &SceneGeometry, index: usize) -> AloneMask {
    let intrinsics = &scene.camera.intrinsics;
    let (w, h) = (intrinsics.width as i32, intrinsics.height as i32);
    let camera_from_world = scene.camera.world_from_camera.inverse();
    let aabb = geometry.object_aabb(index);
    let mut rect = [i32::MAX, i32::MAX, i32::MIN, i32::MIN];
    let mut behind = false;
    for corner in aabb.vertices() {
        let p = camera_from_world.transform_point(corner);
        if p.z <= 1e-3 {
            behind = true;
            break;
        }
        let [u, v] = project_camera_point(intrinsics, p);
        rect = [
            rect[0].min(u.floor() as i32),
            rect[1].min(v.floor() as i32),
            rect[2].max(u.ceil() as i32 + 1),
            rect[3].max(v.ceil() as i32 + 1),
        ];
    }
    if behind {
        rect = [-w, -h, 2 * w, 2 * h];
    }
    let x0 = rect[0].clamp(-w, 2 * w);
    let y0 = rect[1].clamp(-h, 2 * h);
    let x1 = rect[2].clamp(-w, 2 * w).max(x0);
    let y1 = rect[3].clamp(-h, 2 * h).max(y0);
    let (cw, ch) = ((x1 - x0) as u32, (y1 - y0) as u32);
    let rays = CameraRays::new(&scene.camera);
    let object = geometry.object_from(index, rays.origin);
    let mut mask = vec![false; (cw * ch) as usize];
    for j in 0..ch {
        for i in 0..cw {
            let u = (x0 + i as i32) as f32;
            let v = (y0 + j as i32) as f32;
            let dir = rays.dir(intrinsics, u, v);
            mask[(j * cw + i) as usize] = object.hit_by(geometry, dir);
        }
    }
    AloneMask {
        x0,
        y0,
        width: cw,
        height: ch,
        mask,
    }
}

#[cfg(test)]
mod tests {
    use parry3d::math::{Pose, Rotation, Vector};

    use super::*;
    use crate::render::test_scenes::*;

    #[test]
    fn alone_mask_ignores_occluders_and_the_border() {
        let mut scene = empty_scene(40, 30, 40.0, 1.0);
        // A box straddling the right border.
        scene.objects.push(cuboid(
            Vector::new(0.1, 0.05, 0.2),
            Pose::from_parts(
                Vector::new(0.5, 0.0, 0.05),
                Rotation::from_rotation_y(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let geometry = SceneGeometry::new(&scene);
        let alone = render_alone(&scene, &geometry, 0);
        let inside = alone.count_in_image(40, 30);
        assert!(inside > 0 && inside < alone.count());
        let [x, _, w, _] = alone.bbox().expect("non-empty");
        assert!(x + w > 40, "the silhouette continues past the border");
        assert!(alone.x0 + alone.width as i32 >= x + w);
    }
}
