//! Per-object annotations from a render: boxes, masks, visibility, rotation, axis length, pose.
//!
//! For every object of the scene (in [`Scene::objects`] order):
//! - the visible mask: pixels whose pixel-centre ray hits the object first (the render's instance
//!   ids), as COCO RLE counts; `area` is its pixel count;
//! - the silhouette alone ([`render_alone`]): the same rays against this object only, on an
//!   extended canvas, so neither other objects, the bin nor the image border hide anything.
//!   `bbox` (COCO, amodal) is its tight box clipped to the image, `bbox_obj` (BOP) unclipped;
//! - `visibility` = visible pixels / silhouette pixels on the extended canvas (BOP `visib_fract`):
//!   occlusion and truncation by the image border both lower it. A visible pixel is always a
//!   silhouette pixel (same ray, same object), so it lies in [0, 1];
//! - `rotation` and `axis_px`: the object's long axis from base (z = -L/2) to top (z = +L/2),
//!   object frame, projected through the pinhole; `rotation` is the unit image vector from the
//!   projected base to the projected top (bottles: base -> neck), `axis_px` the projected length;
//! - `pose`: object -> OpenCV camera, rotation row-major and translation in metres.
//!
//! Policy for hidden objects: every object is annotated here and kept in BOP's `scene_gt` with its
//! `visib_fract` (as BOP does); the COCO file keeps every object with at least
//! [`MIN_VISIBLE_PIXELS`] visible pixels, however small its visibility, because the visibility head
//! is trained to predict exactly that fraction and an evaluation can threshold it; an object with
//! no visible pixel has no mask and no image evidence, so COCO leaves it out.

use parry3d::math::{Mat3, Rotation, Vector};

use crate::render::{
    AloneMask, BACKGROUND_ID, BIN_ID, Render, SceneGeometry, project_camera_point, render_alone,
};
use crate::scene::{ObjectClass, Scene};
use crate::shapes;

/// Objects with fewer visible pixels than this are not written to annotations.json (see the module
/// documentation for why).
pub const MIN_VISIBLE_PIXELS: u64 = 1;

/// Everything known about one object of a rendered scene.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectAnnotation {
    /// Index in [`Scene::objects`] (the instance id of the render).
    pub index: usize,
    /// Class.
    pub class: ObjectClass,
    /// Amodal box `[x, y, w, h]`, pixels: the whole silhouette's tight box clipped to the image;
    /// `None` if the silhouette lies entirely outside the image.
    pub bbox: Option<[u32; 4]>,
    /// Tight box `[x, y, w, h]` of the whole silhouette, image pixels, not clipped (BOP `bbox_obj`).
    pub bbox_obj: Option<[i32; 4]>,
    /// Tight box of the visible pixels (BOP `bbox_visib`).
    pub bbox_visib: Option<[u32; 4]>,
    /// COCO RLE counts of the visible mask (column-major, starting with unset pixels).
    pub visible_counts: Vec<u32>,
    /// Visible pixel count.
    pub px_count_visib: u64,
    /// Silhouette pixel count on the extended canvas (BOP `px_count_all`).
    pub px_count_all: u64,
    /// Silhouette pixel count inside the image.
    pub px_count_in_image: u64,
    /// `px_count_visib / px_count_all` in [0, 1] (0 if the silhouette is empty).
    pub visibility: f32,
    /// Unit image direction `[dx, dy]` (x right, y down) of the projected long axis, base -> top;
    /// `[1, 0]` when the axis projects to a point (`axis_px` 0).
    pub rotation: [f32; 2],
    /// Length of the projected full axis, pixels.
    pub axis_px: f32,
    /// Rotation object -> OpenCV camera, row-major.
    pub camera_r_object: [f32; 9],
    /// Translation object -> OpenCV camera (the object origin in the camera frame), metres.
    pub camera_t_object_m: [f32; 3],
    /// The silhouette alone (for BOP's `mask/`).
    pub alone: AloneMask,
}

impl ObjectAnnotation {
    /// Whether annotations.json lists this object.
    pub fn in_coco(&self) -> bool {
        self.px_count_visib >= MIN_VISIBLE_PIXELS && self.bbox.is_some()
    }
}

/// Annotates every object of `scene` from its render.
pub fn annotate(scene: &Scene, geometry: &SceneGeometry, render: &Render) -> Vec<ObjectAnnotation> {
    let (width, height) = (render.width, render.height);
    let all_counts = visible_counts(
        &render.instance,
        width as usize,
        height as usize,
        scene.objects.len(),
    );
    let visible_boxes = visible_boxes(&render.instance, width as usize, scene.objects.len());
    let camera_from_world = scene.camera.world_from_camera.inverse();
    let intrinsics = &scene.camera.intrinsics;
    scene
        .objects
        .iter()
        .enumerate()
        .zip(all_counts)
        .map(|((index, object), visible_counts)| {
            let alone = render_alone(scene, geometry, index);
            let px_count_visib: u64 = visible_counts
                .iter()
                .skip(1)
                .step_by(2)
                .map(|&c| u64::from(c))
                .sum();
            let px_count_all = alone.count();
            let visibility = if px_count_all == 0 {
                0.0
            } else {
                (px_count_visib as f64 / px_count_all as f64) as f32
            };
            let camera_from_object = camera_from_world * object.world_from_object;
            let half = shapes::half_length(&object.shape);
            let base = camera_from_object.transform_point(Vector::new(0.0, 0.0, -half));
            let top = camera_from_object.transform_point(Vector::new(0.0, 0.0, half));
            let [bu, bv] = project_camera_point(intrinsics, base);
            let [tu, tv] = project_camera_point(intrinsics, top);
            let (dx, dy) = (tu - bu, tv - bv);
            let axis_px = dx.hypot(dy);
            let rotation = if axis_px > 0.0 {
                [dx / axis_px, dy / axis_px]
            } else {
                [1.0, 0.0]
            };
            let camera_r_object = row_major(camera_from_object.rotation);
            let t = camera_from_object.translation;
            ObjectAnnotation {
                index,
                class: object.class,
                bbox: alone
                    .bbox_in_image(width, height)
                    .map(|b| b.map(|v| v as u32)),
                bbox_obj: alone.bbox(),
                bbox_visib: visible_boxes[index],
                visible_counts,
                px_count_visib,
                px_count_all,
                px_count_in_image: alone.count_in_image(width, height),
                visibility,
                rotation,
                axis_px,
                camera_r_object,
                camera_t_object_m: [t.x, t.y, t.z],
                alone,
            }
        })
        .collect()
}

/// A rotation's matrix, row-major.
pub fn row_major(rotation: Rotation) -> [f32; 9] {
    let m = Mat3::from_quat(rotation);
    [
        m.x_axis.x, m.y_axis.x, m.z_axis.x, m.x_axis.y, m.y_axis.y, m.z_axis.y, m.x_axis.z,
        m.y_axis.z, m.z_axis.z,
    ]
}

/// COCO RLE counts of every object's visible mask in one column-major pass over the instance ids
/// (row-major `[height, width]`): the same counts as [`crate::rle::counts`] of each object's mask.
pub fn visible_counts(
    instance: &[u16],
    width: usize,
    height: usize,
    num_objects: usize,
) -> Vec<Vec<u32>> {
    let n = width * height;
    let mut counts = vec![Vec::new(); num_objects];
    // Column-major position of each object's last run change.
    let mut last = vec![0usize; num_objects];
    let is_object = |id: u16| id != BIN_ID && id != BACKGROUND_ID && (id as usize) < num_objects;
    let mut previous = BACKGROUND_ID;
    let mut k = 0usize;
    for x in 0..width {
        for y in 0..height {
            let id = instance[y * width + x];
            if id != previous {
                if is_object(previous) {
                    let o = previous as usize;
                    counts[o].push((k - last[o]) as u32);
                    last[o] = k;
                }
                if is_object(id) {
                    let o = id as usize;
                    counts[o].push((k - last[o]) as u32);
                    last[o] = k;
                }
                previous = id;
            }
            k += 1;
        }
    }
    for (o, c) in counts.iter_mut().enumerate() {
        c.push((n - last[o]) as u32);
    }
    counts
}

/// Tight box `[x, y, w, h]` of each object's visible pixels.
fn visible_boxes(instance: &[u16], width: usize, num_objects: usize) -> Vec<Option<[u32; 4]>> {
    let mut boxes: Vec<Option<[usize; 4]>> = vec![None; num_objects];
    for (i, &id) in instance.iter().enumerate() {
        let o = id as usize;
        if o >= num_objects {
            continue;
        }
        let (x, y) = (i % width, i / width);
        boxes[o] = Some(match boxes[o] {
            None => [x, y, x, y],
            Some([x0, y0, x1, y1]) => [x0.min(x), y0.min(y), x1.max(x), y1.max(y)],
        });
    }
    boxes
        .into_iter()
        .map(|b| {
            b.map(|[x0, y0, x1, y1]| {
                [
                    x0 as u32,
                    y0 as u32,
                    (x1 - x0 + 1) as u32,
                    (y1 - y0 + 1) as u32,
                ]
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::test_scenes::*;
    use crate::render::{RenderOptions, render};
    use parry3d::math::{Pose, Rotation};
    use std::f32::consts::FRAC_PI_2;

    fn annotate_scene(scene: &Scene) -> (Render, Vec<ObjectAnnotation>) {
        let geometry = SceneGeometry::new(scene);
        let r = render(scene, &geometry, &RenderOptions::default());
        let a = annotate(scene, &geometry, &r);
        (r, a)
    }

    /// A flat tile (1 cm thick) of half sizes `hx` (world x) and `hy` (world y) with its centre at
    /// world `(x, y, z)`.
    fn tile(hx: f32, hy: f32, centre: Vector) -> crate::scene::PlacedObject {
        // Object y -> world z: the tile's thin side faces the camera.
        cuboid(
            Vector::new(hx, 0.005, hy),
            Pose::from_parts(centre, Rotation::from_rotation_x(FRAC_PI_2)),
        )
    }

    #[test]
    fn lone_object_fully_in_view_has_visibility_one() {
        let mut scene = empty_scene(160, 120, 200.0, 1.0);
        scene
            .objects
            .push(tile(0.1, 0.08, Vector::new(0.02, -0.03, 0.005)));
        let (r, a) = annotate_scene(&scene);
        let o = &a[0];
        assert!(o.px_count_visib > 1000);
        assert_eq!(o.px_count_visib, o.px_count_all);
        assert_eq!(o.visibility, 1.0);
        assert_eq!(o.bbox, o.bbox_visib);
        assert_eq!(o.bbox.map(|b| b.map(|v| v as i32)), o.bbox_obj);
        assert_eq!(
            o.visible_counts,
            crate::rle::counts(
                &r.instance.iter().map(|&id| id == 0).collect::<Vec<_>>(),
                160,
                120
            )
        );
        assert!(o.in_coco());
    }

    #[test]
    fn object_half_outside_the_image_has_visibility_near_half() {
        let (width, f, camera_height) = (160u32, 160.0f32, 1.0f32);
        let mut scene = empty_scene(width, 120, f, camera_height);
        // Centre projected onto the right border, u = width - 0.5 (OpenCV pixel centres).
        let depth = camera_height - 0.01;
        let x = (width as f32 - 0.5 - 0.5 * width as f32) * depth / f;
        scene
            .objects
            .push(tile(0.08, 0.06, Vector::new(x, 0.0, 0.005)));
        let (_, a) = annotate_scene(&scene);
        let o = &a[0];
        assert!(
            (o.visibility - 0.5).abs() < 0.06,
            "visibility {}",
            o.visibility
        );
        assert_eq!(o.px_count_in_image, o.px_count_visib);
        let [bx, _, bw, _] = o.bbox.expect("in view");
        assert_eq!(bx + bw, width, "amodal box clipped at the border");
        let [ox, _, ow, _] = o.bbox_obj.expect("silhouette");
        assert!(
            ox + ow > width as i32 + 5,
            "unclipped box continues past the border"
        );
    }

    #[test]
    fn object_under_a_known_plate_has_the_expected_fraction() {
        let (f, camera_height) = (400.0f32, 1.0f32);
        let mut scene = empty_scene(160, 120, f, camera_height);
        let (hx, top_a) = (0.1f32, 0.01f32);
        scene
            .objects
            .push(tile(hx, 0.08, Vector::new(0.0, 0.0, 0.5 * top_a)));
        // A plate at 0.2 m covering world x < e (its top face at 0.205 m makes the edge).
        let (e, top_b) = (0.03f32, 0.205f32);
        scene
            .objects
            .push(tile(0.25, 0.3, Vector::new(e - 0.25, 0.0, top_b - 0.005)));
        let (_, a) = annotate_scene(&scene);
        let near = hx / (camera_height - top_a);
        let edge = e / (camera_height - top_b);
        let expected = (near - edge) / (2.0 * near);
        let got = a[0].visibility;
        assert!(
            (got - expected).abs() < 0.02,
            "visibility {got}, expected {expected}"
        );
        assert!(a[1].visibility > 0.0);
    }

    #[test]
    fn bottle_along_camera_x_points_right() {
        let f = 200.0;
        let mut scene = empty_scene(160, 120, f, 1.0);
        // Object z -> world +x = camera +x (the camera looks down with x along world x).
        let radius = 0.035;
        scene.objects.push(bottle(Pose::from_parts(
            Vector::new(0.02, 0.03, radius),
            Rotation::from_rotation_y(FRAC_PI_2),
        )));
        let (_, a) = annotate_scene(&scene);
        let o = &a[0];
        assert!(
            (o.rotation[0] - 1.0).abs() < 1e-5 && o.rotation[1].abs() < 1e-5,
            "{:?}",
            o.rotation
        );
        let expected = f * 0.25 / (1.0 - radius);
        assert!(
            (o.axis_px - expected).abs() < 1e-2,
            "{} vs {expected}",
            o.axis_px
        );
        assert_eq!(o.class, ObjectClass::Bottle);
        // Pose R maps the object's z onto camera +x.
        let r = o.camera_r_object;
        assert!((r[2] - 1.0).abs() < 1e-5 && r[5].abs() < 1e-5 && r[8].abs() < 1e-5);
    }

    #[test]
    fn upright_can_has_axis_px_near_zero() {
        let f = 160.0;
        let mut scene = empty_scene(160, 120, f, 1.0);
        let (x, height) = (0.02f32, 0.12f32);
        scene.objects.push(can(
            0.03,
            height,
            Pose::from_translation(Vector::new(x, 0.0, 0.5 * height)),
        ));
        let (_, a) = annotate_scene(&scene);
        let o = &a[0];
        // Ends at depths 1 and 1 - h: u differs by f x (1 / (1 - h) - 1).
        let expected = f * x * (1.0 / (1.0 - height) - 1.0);
        assert!(o.axis_px < 1.0);
        assert!(
            (o.axis_px - expected).abs() < 1e-3,
            "{} vs {expected}",
            o.axis_px
        );
        // The top is nearer, so it projects farther out along +x.
        assert!((o.rotation[0] - 1.0).abs() < 1e-4);
    }

    #[test]
    fn hidden_object_is_annotated_but_not_in_coco() {
        let mut scene = empty_scene(80, 60, 80.0, 1.0);
        scene
            .objects
            .push(tile(0.02, 0.02, Vector::new(0.0, 0.0, 0.005)));
        scene
            .objects
            .push(tile(0.1, 0.1, Vector::new(0.0, 0.0, 0.1)));
        let (_, a) = annotate_scene(&scene);
        assert_eq!(a[0].px_count_visib, 0);
        assert_eq!(a[0].visibility, 0.0);
        assert!(a[0].px_count_all > 0);
        assert!(!a[0].in_coco());
        assert!(a[1].in_coco());
    }

    #[test]
    fn one_pass_counts_match_per_object_encoding() {
        let (width, height) = (7usize, 5usize);
        let ids: Vec<u16> = (0..width * height)
            .map(|i| match (i * 7 + i / 3) % 5 {
                0 => 0,
                1 => 1,
                2 => BIN_ID,
                3 => 2,
                _ => BACKGROUND_ID,
            })
            .collect();
        let counts = visible_counts(&ids, width, height, 4);
        for (o, c) in counts.iter().enumerate() {
            let mask: Vec<bool> = ids.iter().map(|&id| id == o as u16).collect();
            assert_eq!(c, &crate::rle::counts(&mask, width, height), "object {o}");
        }
        assert_eq!(counts[3], vec![(width * height) as u32]);
    }
}
