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
mod tests;
