//! The BOP dataset layout writer (`--format coco,bop`).
//!
//! Layout under `DIR/bop/`: `camera.json` (the first image's intrinsics; each image's own `cam_K`
//! is in `scene_camera.json`, as BOP allows), and one scene folder `train/000000/` holding every
//! image with `im_id` = dataset index: `scene_camera.json`, `scene_gt.json`, `scene_gt_info.json`,
//! `rgb/{im_id:06}.png`, `depth/{im_id:06}.png` (uint16, millimetres = value * depth_scale),
//! `mask/{im_id:06}_{gt_id:06}.png` (the object's silhouette alone, in the image) and
//! `mask_visib/{im_id:06}_{gt_id:06}.png` (its visible pixels), 255 = set. Poses are model ->
//! OpenCV camera in millimetres (BOP's `cam_R_m2c`, `cam_t_m2c`); `gt_id` follows the scene's
//! object order and lists every object, hidden ones included with `visib_fract` 0.
//! `px_count_all`, `bbox_obj` and `visib_fract` use the extended canvas, as the BOP toolkit's
//! `calc_gt_info` does; `px_count_valid` counts silhouette pixels with a non-zero depth value.

use detr_pose_dataset::classes::CategoryIds;
use serde::{Deserialize, Serialize};

use crate::annotate::ObjectAnnotation;
use crate::coco::DEPTH_SCALE;
use crate::scene::Scene;

/// One image's entry of `scene_camera.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct BopCamera {
    /// Intrinsics `[fx, 0, cx, 0, fy, cy, 0, 0, 1]`, row-major.
    pub cam_K: [f32; 9],
    /// Millimetres = depth value * depth_scale.
    pub depth_scale: f32,
    /// World -> camera rotation, row-major.
    pub cam_R_w2c: [f32; 9],
    /// World -> camera translation, millimetres.
    pub cam_t_w2c: [f32; 3],
}

/// One object's entry of `scene_gt.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct BopGt {
    /// Model -> camera rotation, row-major.
    pub cam_R_m2c: [f32; 9],
    /// Model -> camera translation, millimetres.
    pub cam_t_m2c: [f32; 3],
    /// Object (category) id.
    pub obj_id: u32,
}

/// One object's entry of `scene_gt_info.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BopGtInfo {
    /// Box `[x, y, w, h]` of the whole silhouette (extended canvas, unclipped); -1s if empty.
    pub bbox_obj: [i32; 4],
    /// Box of the visible pixels; -1s if none.
    pub bbox_visib: [i32; 4],
    /// Silhouette pixels on the extended canvas.
    pub px_count_all: u64,
    /// Silhouette pixels in the image with a valid (non-zero) depth value.
    pub px_count_valid: u64,
    /// Visible pixels.
    pub px_count_visib: u64,
    /// `px_count_visib / px_count_all`.
    pub visib_fract: f32,
}

/// Everything BOP needs of one image (kept in the per-image record).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BopImage {
    /// `scene_camera.json` entry.
    pub camera: BopCamera,
    /// `scene_gt.json` entries, one per object.
    pub gt: Vec<BopGt>,
    /// `scene_gt_info.json` entries, one per object.
    pub gt_info: Vec<BopGtInfo>,
}

/// Folder of the one BOP scene, relative to the dataset folder.
pub const SCENE_DIR: &str = "bop/train/000000";

/// RGB file of image `index`, relative to the dataset folder.
pub fn rgb_file(index: u64) -> String {
    format!("{SCENE_DIR}/rgb/{index:06}.png")
}

/// Depth file of image `index`, relative to the dataset folder.
pub fn depth_file(index: u64) -> String {
    format!("{SCENE_DIR}/depth/{index:06}.png")
}

/// Silhouette mask file of object `gt_id` of image `index`.
pub fn mask_file(index: u64, gt_id: usize) -> String {
    format!("{SCENE_DIR}/mask/{index:06}_{gt_id:06}.png")
}

/// Visible mask file of object `gt_id` of image `index`.
pub fn mask_visib_file(index: u64, gt_id: usize) -> String {
    format!("{SCENE_DIR}/mask_visib/{index:06}_{gt_id:06}.png")
}

/// The BOP entries of one image. `depth_raw` is the written depth image (row-major, 0 = invalid).
/// Object ids follow `ids` (the dataset's category numbering).
pub fn bop_image(
    scene: &Scene,
    objects: &[ObjectAnnotation],
    depth_raw: &[u16],
    ids: CategoryIds,
) -> BopImage {
    let k = &scene.camera.intrinsics;
    let camera_from_world = scene.camera.world_from_camera.inverse();
    let (width, height) = (k.width, k.height);
    let gt = objects
        .iter()
        .map(|o| BopGt {
            cam_R_m2c: o.camera_r_object,
            cam_t_m2c: o.camera_t_object_m.map(|v| v * 1000.0),
            obj_id: o.class.category_id_in(ids),
        })
        .collect();
    let gt_info = objects
        .iter()
        .map(|o| {
            let px_count_valid = o
                .alone
                .pixels()
                .filter(|&(x, y)| x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height)
                .filter(|&(x, y)| depth_raw[y as usize * width as usize + x as usize] > 0)
                .count() as u64;
            BopGtInfo {
                bbox_obj: o.bbox_obj.unwrap_or([-1; 4]),
                bbox_visib: o.bbox_visib.map_or([-1; 4], |b| b.map(|v| v as i32)),
                px_count_all: o.px_count_all,
                px_count_valid,
                px_count_visib: o.px_count_visib,
                visib_fract: o.visibility,
            }
        })
        .collect();
    BopImage {
        camera: BopCamera {
            cam_K: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            depth_scale: DEPTH_SCALE,
            cam_R_w2c: crate::annotate::row_major(camera_from_world.rotation),
            cam_t_w2c: (camera_from_world.translation * 1000.0).to_array(),
        },
        gt,
        gt_info,
    }
}

/// Folder of the object models, relative to the dataset folder.
pub const MODELS_DIR: &str = "bop/models";

/// `models_info.json`'s entry of one model (millimetres, as BOP's models).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BopModelInfo {
    /// Largest distance between two vertices.
    pub diameter: f32,
    /// Bounding box: lowest x.
    pub min_x: f32,
    /// Bounding box: lowest y.
    pub min_y: f32,
    /// Bounding box: lowest z.
    pub min_z: f32,
    /// Bounding box: size along x.
    pub size_x: f32,
    /// Bounding box: size along y.
    pub size_y: f32,
    /// Bounding box: size along z.
    pub size_z: f32,
    /// Continuous symmetries: about the long axis (object z) through the origin, when the class
    /// has one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_continuous: Vec<serde_json::Value>,
    /// Discrete symmetries as row-major 4x4 transforms: a flip-symmetric class's half turn about x.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_discrete: Vec<[f32; 16]>,
}

/// The files of `bop/models/` for the mesh classes among `classes` (ids under `ids`): each mesh in
/// the object frame as `obj_{id:06}.ply` in millimetres, and `models_info.json`. Empty without a
/// mesh class (the built-in classes have no one model: each object has its own dimensions).
pub fn model_files(
    classes: &[crate::scene::ObjectClass],
    ids: CategoryIds,
) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    let mut info = std::collections::BTreeMap::new();
    for class in classes {
        let crate::scene::ObjectClass::Mesh(mesh) = class else {
            continue;
        };
        let id = class.category_id_in(ids);
        let model = &mesh.model;
        let vertices: Vec<[f32; 3]> = model.vertices().iter().map(|v| v.to_array()).collect();
        files.push((
            format!("{MODELS_DIR}/obj_{id:06}.ply"),
            crate::objects::mesh_file::ply_text(&vertices, model.triangles(), 1000.0).into_bytes(),
        ));
        let (hull, _) = parry3d::transformation::convex_hull(model.vertices());
        let mut diameter = 0.0f32;
        for (i, a) in hull.iter().enumerate() {
            for b in &hull[i + 1..] {
                diameter = diameter.max(a.distance(*b));
            }
        }
        let [hx, hy, hz] = model.half_extents;
        let flip = [
            1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        info.insert(
            id,
            BopModelInfo {
                diameter: diameter * 1000.0,
                min_x: -hx * 1000.0,
                min_y: -hy * 1000.0,
                min_z: -hz * 1000.0,
                size_x: 2.0 * hx * 1000.0,
                size_y: 2.0 * hy * 1000.0,
                size_z: 2.0 * hz * 1000.0,
                symmetries_continuous: if mesh.continuous {
                    vec![serde_json::json!({"axis": [0, 0, 1], "offset": [0, 0, 0]})]
                } else {
                    Vec::new()
                },
                symmetries_discrete: if mesh.symmetry == crate::scene::Symmetry::Flip {
                    vec![flip]
                } else {
                    Vec::new()
                },
            },
        );
    }
    if !files.is_empty() {
        let entries: Vec<(u64, BopModelInfo)> =
            info.into_iter().map(|(id, i)| (u64::from(id), i)).collect();
        files.push((
            format!("{MODELS_DIR}/models_info.json"),
            numbered_json(&entries).into_bytes(),
        ));
    }
    files
}

/// `bop/camera.json`: BOP's keys for the dataset camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BopCameraFile {
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Millimetres = depth value * depth_scale.
    pub depth_scale: f32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Image height, pixels.
    pub height: u32,
    /// Image width, pixels.
    pub width: u32,
}

/// A JSON object keyed by image id in numeric order (`{"0": .., "1": .., "10": ..}`), as BOP
/// writes its scene files.
pub fn numbered_json<T: Serialize>(entries: &[(u64, T)]) -> String {
    let mut out = String::from("{");
    for (i, (id, value)) in entries.iter().enumerate() {
        if i > 0 {
            out.push_str(",\n ");
        }
        let value = serde_json::to_string(value).expect("BOP entries serialise");
        out.push_str(&format!("\"{id}\": {value}"));
    }
    out.push_str("}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbered_json_keeps_numeric_order_and_parses() {
        let s = numbered_json(&[(2, vec![1]), (10, vec![2, 3])]);
        assert_eq!(s, "{\"2\": [1],\n \"10\": [2,3]}\n");
        let v: serde_json::Value = serde_json::from_str(&s).expect("valid JSON");
        assert_eq!(v["10"][1], 3);
    }

    #[test]
    fn file_names_follow_bop() {
        assert_eq!(mask_file(3, 12), "bop/train/000000/mask/000003_000012.png");
        assert_eq!(rgb_file(7), "bop/train/000000/rgb/000007.png");
    }
}
