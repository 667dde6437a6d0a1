//! The stage-2 estimator: one detection (class, box, 2-D long-axis direction) + the depth image + the
//! camera -> the object's 6DoF pose up to its symmetry.
//!
//! Steps, per object:
//! 1. the box centre `c` (continuous pixels) must lie on the image;
//! 2. the depth pixels whose centres lie within the sampling radius of `c` are back-projected (camera
//!    frame, mm); a radius in millimetres is turned into pixels with the median depth near `c`;
//! 3. a plane is fitted to them by SVD (robustly by default, see [`RobustFit`]) and its normal `n` is
//!    oriented towards the camera;
//! 4. the rays through `c` and through `c + step * d` (d the unit 2-D direction) are intersected with the
//!    plane at `S` and `S2`; the long axis is `a = (S2 - S) / |S2 - S|`, which lies in the plane and keeps
//!    the 2-D direction's sign (base to neck for bottles);
//! 5. rotation, object -> OpenCV camera, columns `[x, y, z] = [n, a x n, a]`: z the long axis as docs/design.md's
//!    object frame, x the outward normal of the visible surface (towards the camera), y completing a
//!    right-handed frame;
//! 6. translation (metres): the object frame origin (its bounding-box centre, docs/design.md) lies `h` behind
//!    the visible surface along the normal — a cylinder's axis is `r` behind every tangent plane, a box's
//!    centre half its thickness behind its face — and on the viewing ray through its projection, so `t`
//!    is where that ray meets the fitted plane moved by `-h n` (not `S - h n`, which for an axis tilted
//!    in depth slides along the axis by `h tan(tilt)`). The projection is the box centre, except for a
//!    class with a narrower tip (bottles): its box is lopsided, and the origin's pixel is the box centre
//!    moved towards the tip by `(h - r_tip) (|sin θ|, |cos θ|) / 2` (θ the 2-D direction's angle). The
//!    rule for `h`: cylinders (bottle body, can) their radius, a box half its shortest side, assuming it lies on
//!    its largest face; a detection may carry its own `h` (from true dimensions), else for cans it is
//!    measured from the box (`Pose3dConfig::thickness_from_box`), else the class's typical value from
//!    [`ClassPrior`] is used; `h = 0` (unknown class) leaves `t` on the surface.
//!
//! What the returned rotation means ([`PoseSymmetry`]): bottles and cans are surfaces of revolution about
//! z, so any roll about z is as good (this R is the one whose x faces the camera); cans and boxes may have z
//! negated (`flip`); for a box x is the normal of the visible face, which may be the object's own x or y.

use std::path::Path;

use detr_pose_dataset::classes::{BUILTIN_CLASSES, CategoryIds};
use detr_pose_dataset::coco::Symmetry;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, box_centre_px};
use crate::depth::DepthImage;
use crate::plane::{FitFailure, RobustFit, fit_plane_robust, median};

/// One object to lift to 6DoF: what stage 1 (the network, or ground truth) gives. Stage 2 reads its
/// `category_id`, `bbox` (pixels of the full-size image; COCO counts whole pixels, so the centre is at
/// `(x + w/2 - 0.5, y + h/2 - 0.5)` in the camera's pixel coordinates, see [`box_centre_px`]) and
/// `rotation` (the long axis in the image, any non-zero length); score and visibility are carried
/// through.
pub use detr_pose_dataset::Detection;

/// Shape family of a class, which decides its rotational freedom.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    /// A surface of revolution about z (bottle, can): the roll about z is free.
    Revolution,
    /// A cuboid (box).
    Cuboid,
}

/// What a class's estimated pose is unique up to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PoseSymmetry {
    /// z and -z describe the same object (docs/design.md `flip`).
    pub axis_sign_ambiguous: bool,
    /// Any rotation about z describes the same object (surfaces of revolution).
    pub roll_free: bool,
}

/// What stage 2 knows about a class.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassPrior {
    /// COCO category id.
    pub category_id: u64,
    /// Category name, for reports.
    pub name: String,
    /// docs/design.md symmetry of the direction: `true` for "flip".
    pub flip: bool,
    /// Shape family.
    pub shape: ShapeKind,
    /// Typical half-thickness along the visible normal, metres (see the module's translation rule).
    pub half_thickness_m: f64,
    /// Half-width of the far end (the +z end: a bottle's cap) when narrower than the body, metres: the
    /// box is then lopsided and its centre lies off the object's origin, towards the base (corrected
    /// in the translation rule).
    pub tip_half_width_m: Option<f64>,
}

impl ClassPrior {
    /// The symmetry of this class's estimated pose.
    pub fn symmetry(&self) -> PoseSymmetry {
        PoseSymmetry {
            axis_sign_ambiguous: self.flip,
            roll_free: self.shape == ShapeKind::Revolution,
        }
    }

    /// The dataset's three classes with typical half-thicknesses, the means of the generator's ranges
    /// (crates/synth/src/sample.rs): bottle body radius U(25, 45) mm -> 35 mm; can radius U(26, 45) mm
    /// -> 35.5 mm; box shortest side: long U(60, 200), middle U(30, long), short U(30, middle) mm, mean
    /// short side about 55 mm -> 27.5 mm; names and symmetries from the class table
    /// ([`BUILTIN_CLASSES`]), each under our id and under its COCO id (datasets made with
    /// `--category-ids coco`). A known half-thickness ([`estimate_pose_sized`]) wins.
    pub fn dataset_defaults() -> Vec<ClassPrior> {
        [CategoryIds::Own, CategoryIds::Coco]
            .into_iter()
            .flat_map(|ids| {
                BUILTIN_CLASSES
                    .iter()
                    .map(move |class| (ids.id(class), class))
            })
            .map(|(category_id, class)| {
                let (shape, half_thickness_m, tip_half_width_m) = match class.name {
                    // Neck radius U(10, 14) mm, cap 1-3 mm wider.
                    "bottle" => (ShapeKind::Revolution, 0.035, Some(0.014)),
                    "can" => (ShapeKind::Revolution, 0.0355, None),
                    _ => (ShapeKind::Cuboid, 0.0275, None),
                };
                ClassPrior {
                    category_id,
                    name: class.name.into(),
                    flip: class.symmetry == Symmetry::Flip,
                    shape,
                    half_thickness_m,
                    tip_half_width_m,
                }
            })
            .collect()
    }
}

/// How far around the box centre depth pixels are taken.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleRadius {
    /// A fixed radius in pixels.
    Pixels(f64),
    /// A radius on the object in millimetres, converted with the median depth near the centre:
    /// `r_px = r_mm * fx / z_mm`.
    Millimetres(f64),
}

/// Settings of the estimator. `Default`: a 15 mm radius (at most half the box's shorter half-side), at
/// most 400 points, RANSAC with 64 hypotheses and a 5 mm band; chosen on generated data (20 images,
/// seed 11) against 10/20 mm and 3/8 mm bands and the trimmed refit: the best balance of clean and
/// `--depth-noise` axis errors (docs/testing.md, "Stage 2").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose3dConfig {
    /// Sampling radius around the box centre.
    pub radius: SampleRadius,
    /// Upper bound of the radius as a fraction of half the box's shorter side (0 = no bound), so small
    /// or distant objects do not sample their neighbours.
    pub max_radius_box_fraction: f64,
    /// At most this many pixels are back-projected (a regular stride thins larger discs).
    pub max_points: usize,
    /// Fewer valid depth pixels than this is [`PoseStatus::NoValidDepth`].
    pub min_points: usize,
    /// Fewer plane inliers than this is [`PoseStatus::TooFewInliers`].
    pub min_inliers: usize,
    /// Collinearity guard: second / first singular value of the centred points must reach this.
    pub min_spread_ratio: f64,
    /// Robust fitting method (thresholds in millimetres).
    pub robust: RobustFit,
    /// Distance along the 2-D direction of the second lifted point, pixels.
    pub direction_step_px: f64,
    /// Smallest |cos| between a viewing ray and the plane normal for the ray to be intersected.
    pub min_ray_cos: f64,
    /// Smallest |cos| between the plane normal and the line of sight through the centre: planes seen
    /// closer to edge-on (default 80 degrees, where the generator's sensor model drops surfaces) are
    /// rejected as RANSAC hypotheses and, as a final fit, are [`PoseStatus::DegeneratePoints`].
    pub min_view_cos: f64,
    /// For surfaces of revolution of uniform width (no `tip_half_width_m`: cans) without a
    /// detection-given size, measure the radius from the box and the 2-D direction (the box of a
    /// cylinder of image length L and width 2r at angle θ is `L |cos θ| + 2r |sin θ|` by
    /// `L |sin θ| + 2r |cos θ|`) when that is well-conditioned and within half to twice the class's
    /// typical value; else the typical value.
    pub thickness_from_box: bool,
    /// Class priors by category id.
    pub classes: Vec<ClassPrior>,
}

impl Default for Pose3dConfig {
    fn default() -> Self {
        Pose3dConfig {
            radius: SampleRadius::Millimetres(15.0),
            max_radius_box_fraction: 0.5,
            max_points: 400,
            min_points: 12,
            min_inliers: 12,
            min_spread_ratio: 0.05,
            robust: RobustFit::Ransac {
                iterations: 64,
                inlier_threshold: 5.0,
                seed: 0,
            },
            direction_step_px: 10.0,
            min_ray_cos: 0.02,
            min_view_cos: 0.17,
            thickness_from_box: true,
            classes: ClassPrior::dataset_defaults(),
        }
    }
}

impl Pose3dConfig {
    /// The prior of `category_id`, if the class is known.
    pub fn class(&self, category_id: u64) -> Option<&ClassPrior> {
        self.classes.iter().find(|c| c.category_id == category_id)
    }
}

/// Outcome of one object.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseStatus {
    /// A pose was estimated.
    Ok,
    /// The box centre is outside the image (or not finite).
    CentreOffImage,
    /// Fewer than `min_points` valid depth pixels around the centre.
    NoValidDepth,
    /// The valid points are collinear or coincident (or not finite): no plane orientation; or the plane
    /// is seen nearly edge-on (`min_view_cos`).
    DegeneratePoints,
    /// The robust fit kept fewer than `min_inliers` points.
    TooFewInliers,
    /// The 2-D direction is zero or not finite, or the plane is seen edge-on so a viewing ray does not
    /// meet it in front of the camera.
    DegenerateDirection,
}

/// A rigid transform object -> OpenCV camera frame, as docs/design.md's `pose` annotation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigidPose {
    /// Rotation, 9 numbers row-major; its columns are the object's x, y, z axes in the camera frame.
    #[serde(rename = "R")]
    pub rotation_row_major: [f64; 9],
    /// Translation, metres: the object frame origin in the camera frame.
    #[serde(rename = "t")]
    pub translation_m: [f64; 3],
}

impl RigidPose {
    /// Builds it from a rotation matrix and a translation in metres.
    pub fn new(rotation: &Matrix3<f64>, translation_m: &Vector3<f64>) -> RigidPose {
        let mut rotation_row_major = [0.0; 9];
        for row in 0..3 {
            for col in 0..3 {
                rotation_row_major[row * 3 + col] = rotation[(row, col)];
            }
        }
        RigidPose {
            rotation_row_major,
            translation_m: [translation_m.x, translation_m.y, translation_m.z],
        }
    }

    /// The rotation as a matrix.
    pub fn rotation(&self) -> Matrix3<f64> {
        Matrix3::from_row_slice(&self.rotation_row_major)
    }

    /// The translation, metres.
    pub fn translation_m(&self) -> Vector3<f64> {
        Vector3::from(self.translation_m)
    }
}

/// The geometry behind a successful estimate, camera frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseFit {
    /// Object -> camera pose (metres), unique up to `symmetry`.
    pub camera_from_object: RigidPose,
    /// Unit long axis (the rotation's z column).
    pub axis: [f64; 3],
    /// Unit normal of the fitted plane, towards the camera (the rotation's x column).
    pub normal: [f64; 3],
    /// Where the ray through the box centre meets the plane, metres.
    pub surface_point_m: [f64; 3],
    /// Half-thickness used for the translation, metres.
    pub half_thickness_m: f64,
    /// RMS distance of the inliers from the plane, millimetres.
    pub residual_mm: f64,
}

/// Result for one detection: the status, the fit when it succeeded, and the counts behind it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectPose {
    /// Ok or why not.
    pub status: PoseStatus,
    /// The pose and its geometry when `status` is Ok.
    pub fit: Option<PoseFit>,
    /// What the pose is unique up to (from the class prior; none for unknown classes).
    pub symmetry: PoseSymmetry,
    /// Sampling radius used, pixels (0 when it was never computed).
    pub radius_px: f64,
    /// Valid depth points back-projected.
    pub points: usize,
    /// Points the plane fit kept.
    pub inliers: usize,
}

impl ObjectPose {
    fn failed(status: PoseStatus, symmetry: PoseSymmetry, radius_px: f64, points: usize) -> Self {
        ObjectPose {
            status,
            fit: None,
            symmetry,
            radius_px,
            points,
            inliers: 0,
        }
    }
}

/// Estimates every detection's pose in one depth image (see the module's steps); never fails as a whole.
pub fn estimate_poses(
    detections: &[Detection],
    depth: &DepthImage,
    camera: &Camera,
    config: &Pose3dConfig,
) -> Vec<ObjectPose> {
    detections
        .iter()
        .map(|detection| estimate_pose(detection, depth, camera, config))
        .collect()
}

/// Checks a depth image against the camera, so that [`estimate_pose`] may index it by the camera's size.
pub fn check_inputs(
    depth: &DepthImage,
    camera: &Camera,
    depth_path: &Path,
) -> Result<(), crate::Pose3dError> {
    depth.check_size(camera.width, camera.height, depth_path)
}

/// Estimates one detection's pose (see the module's steps), at its class's typical half-thickness.
pub fn estimate_pose(
    detection: &Detection,
    depth: &DepthImage,
    camera: &Camera,
    config: &Pose3dConfig,
) -> ObjectPose {
    estimate_pose_sized(detection, None, depth, camera, config)
}

/// [`estimate_pose`] for an object whose half-thickness along the visible surface's normal is known
/// (`known_half_thickness_m`, metres; it overrides the class's typical value): ground truth, or a
/// part measured once.
pub fn estimate_pose_sized(
    detection: &Detection,
    known_half_thickness_m: Option<f64>,
    depth: &DepthImage,
    camera: &Camera,
    config: &Pose3dConfig,
) -> ObjectPose {
    let prior = config.class(detection.category_id);
    let symmetry = prior.map_or(
        PoseSymmetry {
            axis_sign_ambiguous: false,
            roll_free: false,
        },
        ClassPrior::symmetry,
    );
    let [_, _, w, h] = detection.bbox;
    let (cu, cv) = box_centre_px(&detection.bbox);
    if !(cu.is_finite() && cv.is_finite() && camera.contains(cu, cv)) {
        return ObjectPose::failed(PoseStatus::CentreOffImage, symmetry, 0.0, 0);
    }
    let [dx, dy] = detection.direction();
    let direction_norm = dx.hypot(dy);
    if !(direction_norm.is_finite() && direction_norm > 1e-9) {
        return ObjectPose::failed(PoseStatus::DegenerateDirection, symmetry, 0.0, 0);
    }
    let typical_m = known_half_thickness_m
        .or(prior.map(|p| p.half_thickness_m))
        .unwrap_or(0.0);
    let tip_m = prior.and_then(|p| p.tip_half_width_m);
    // The pixel the object's origin projects to, given its half-thickness and its depth: the box centre,
    // shifted towards the base for a narrower tip. Along x the box spans the base end widened by
    // r_base |sin θ| and the tip end widened by r_tip |sin θ|, so its centre sits
    // (r_base - r_tip) |sin θ| / 2 off the projected origin, towards the base (likewise y with |cos θ|).
    let (ux, uy) = (dx / direction_norm, dy / direction_norm);
    let origin_pixel = |half_thickness_m: f64, depth_mm: f64| match tip_m {
        Some(tip) if half_thickness_m > tip => {
            let px_per_m = 1000.0 * camera.fx / depth_mm;
            let (base, tip) = (half_thickness_m * px_per_m, tip * px_per_m);
            // Image length of the axis from the box side it dominates.
            let [_, _, w, h] = detection.bbox;
            let length = if ux.abs() >= uy.abs() {
                (w - (base + tip) * uy.abs()) / ux.abs()
            } else {
                (h - (base + tip) * ux.abs()) / uy.abs()
            }
            .max(0.0);
            (
                cu - lopsided_offset_px(length, ux, uy.abs(), base, tip),
                cv - lopsided_offset_px(length, uy, ux.abs(), base, tip),
            )
        }
        _ => (cu, cv),
    };
    // Sample around the pixel the object's origin projects to (for a lopsided class it is off the box
    // centre, and on a cylinder a patch off the origin tilts the normal), at the typical size.
    let (su, sv) = match (tip_m, near_depth_mm(cu, cv, 3.0, depth)) {
        (Some(_), Some(z)) => {
            let (u, v) = origin_pixel(typical_m, z + typical_m * 1000.0);
            if camera.contains(u, v) {
                (u, v)
            } else {
                (cu, cv)
            }
        }
        _ => (cu, cv),
    };
    let Some(radius_px) = sampling_radius_px(cu, cv, w.min(h), depth, camera, config) else {
        return ObjectPose::failed(PoseStatus::NoValidDepth, symmetry, 0.0, 0);
    };
    let points = gather_points(su, sv, radius_px, config.max_points, depth, camera);
    if points.len() < config.min_points.max(3) {
        return ObjectPose::failed(PoseStatus::NoValidDepth, symmetry, radius_px, points.len());
    }
    let robust = match fit_plane_robust(
        &points,
        &config.robust,
        config.min_spread_ratio,
        config.min_inliers,
        config.min_view_cos,
    ) {
        Ok(robust) => robust,
        Err(failure) => {
            let status = match failure {
                FitFailure::TooFewPoints => PoseStatus::NoValidDepth,
                FitFailure::Degenerate | FitFailure::NonFinite => PoseStatus::DegeneratePoints,
                FitFailure::TooFewInliers => PoseStatus::TooFewInliers,
            };
            return ObjectPose::failed(status, symmetry, radius_px, points.len());
        }
    };
    let inliers = robust.inlier_count();
    let plane = robust.fit.plane.oriented_towards(&Vector3::zeros());
    let origin = Vector3::zeros();
    let sight = camera.ray(su, sv).normalize();
    if plane.normal.dot(&sight).abs() < config.min_view_cos {
        let mut result = ObjectPose::failed(
            PoseStatus::DegeneratePoints,
            symmetry,
            radius_px,
            points.len(),
        );
        result.inliers = inliers;
        return result;
    }
    let step = config.direction_step_px / direction_norm;
    let surface = plane.intersect_ray(&origin, &camera.ray(su, sv), config.min_ray_cos);
    let along = plane.intersect_ray(
        &origin,
        &camera.ray(su + step * dx, sv + step * dy),
        config.min_ray_cos,
    );
    let (Some(surface_mm), Some(along_mm)) = (surface, along) else {
        let mut result = ObjectPose::failed(
            PoseStatus::DegenerateDirection,
            symmetry,
            radius_px,
            points.len(),
        );
        result.inliers = inliers;
        return result;
    };
    let axis = (along_mm - surface_mm).normalize();
    let normal = plane.normal;
    // Columns [x, y, z] = [n, z x n, a]; a lies in the plane, so the frame is orthonormal.
    let y_axis = axis.cross(&normal);
    let rotation = Matrix3::from_columns(&[normal, y_axis, axis]);
    let centre_behind = |half_thickness_m: f64, pixel: (f64, f64)| {
        let centre_plane = crate::plane::Plane {
            point: plane.point - normal * (half_thickness_m * 1000.0),
            normal,
        };
        centre_plane
            .intersect_ray(&origin, &camera.ray(pixel.0, pixel.1), config.min_ray_cos)
            .unwrap_or(surface_mm - normal * (half_thickness_m * 1000.0))
    };
    let mut half_thickness_m = typical_m;
    let mut centre_mm = centre_behind(typical_m, (su, sv));
    let measured = (config.thickness_from_box
        && known_half_thickness_m.is_none()
        && tip_m.is_none()
        && prior.is_some_and(|p| p.shape == ShapeKind::Revolution))
    .then(|| radius_from_box_m(&detection.bbox, [dx, dy], centre_mm.z, camera))
    .flatten()
    // The box measures the two ends' half-widths together: r_base + r_tip.
    .map(|sum_m| tip_m.map_or(sum_m, |tip| 2.0 * sum_m - tip))
    .filter(|&r| r > 0.5 * typical_m && r < 2.0 * typical_m);
    if let Some(radius_m) = measured {
        half_thickness_m = radius_m;
    }
    if measured.is_some() || tip_m.is_some() {
        centre_mm = centre_behind(
            half_thickness_m,
            origin_pixel(half_thickness_m, centre_mm.z),
        );
    }
    let translation_m = centre_mm / 1000.0;
    ObjectPose {
        status: PoseStatus::Ok,
        fit: Some(PoseFit {
            camera_from_object: RigidPose::new(&rotation, &translation_m),
            axis: axis.into(),
            normal: normal.into(),
            surface_point_m: (surface_mm / 1000.0).into(),
            half_thickness_m,
            residual_mm: robust.fit.rms,
        }),
        symmetry,
        radius_px,
        points: points.len(),
        inliers,
    }
}

/// Along one image axis, how far the box centre of a lopsided silhouette lies from the projected
/// origin, pixels: the base end (at `-length/2 * along`) widened by `base * across`, the tip end (at
/// `+length/2 * along`) by `tip * across`, where `along` is the signed axis component and `across` the
/// absolute across-axis component on this image axis.
fn lopsided_offset_px(length: f64, along: f64, across: f64, base: f64, tip: f64) -> f64 {
    let base_at = -0.5 * length * along;
    let tip_at = 0.5 * length * along;
    let low = (base_at - base * across).min(tip_at - tip * across);
    let high = (base_at + base * across).max(tip_at + tip * across);
    0.5 * (low + high)
}

/// A surface of revolution's radius from its box: the silhouette of a cylinder of image length `L` and
/// width `2r` whose axis makes angle θ with the image x axis spans `w = L |cos θ| + 2r |sin θ|`,
/// `h = L |sin θ| + 2r |cos θ|`; solved for `2r` (pixels) and scaled by `depth_mm / f` to metres.
/// `None` near θ = 45 degrees (|cos 2θ| < 0.5, ill-conditioned) or for a non-positive solution.
fn radius_from_box_m(
    bbox_xywh_px: &[f64; 4],
    direction: [f64; 2],
    depth_mm: f64,
    camera: &Camera,
) -> Option<f64> {
    let [_, _, w, h] = *bbox_xywh_px;
    let norm = direction[0].hypot(direction[1]);
    let (c, s) = (direction[0].abs() / norm, direction[1].abs() / norm);
    let det = c * c - s * s;
    if det.abs() < 0.5 {
        return None;
    }
    let diameter_px = (c * h - s * w) / det;
    (diameter_px > 0.0)
        .then(|| 0.5 * diameter_px * depth_mm / (0.5 * (camera.fx + camera.fy)) / 1000.0)
}

/// Median valid depth within `radius` pixels of `(cu, cv)`, millimetres.
fn near_depth_mm(cu: f64, cv: f64, radius: f64, depth: &DepthImage) -> Option<f64> {
    let mut depths: Vec<f64> = disc_pixels(cu, cv, radius, 1)
        .filter_map(|(i, j)| depth.depth_mm(i, j).map(f64::from))
        .collect();
    (!depths.is_empty()).then(|| median(&mut depths))
}

/// The sampling radius in pixels, `None` when a millimetre radius finds no depth to convert with.
fn sampling_radius_px(
    cu: f64,
    cv: f64,
    box_short_side_px: f64,
    depth: &DepthImage,
    camera: &Camera,
    config: &Pose3dConfig,
) -> Option<f64> {
    let cap = if config.max_radius_box_fraction > 0.0 {
        config.max_radius_box_fraction * 0.5 * box_short_side_px
    } else {
        f64::INFINITY
    };
    let radius = match config.radius {
        SampleRadius::Pixels(radius) => radius,
        SampleRadius::Millimetres(radius_mm) => {
            // The depth near the centre: within 3 px, else anywhere within the cap.
            let near = [3.0, cap.min(64.0)]
                .into_iter()
                .find_map(|search| near_depth_mm(cu, cv, search, depth))?;
            radius_mm * camera.fx / near
        }
    };
    // At least the 3x3 neighbourhood, so tiny boxes still get a plane.
    Some(radius.min(cap).max(1.5))
}

/// Back-projects the valid depth pixels whose centres lie within `radius_px` of `(cu, cv)`, thinned
/// by a regular stride to about `max_points`; camera frame, millimetres.
fn gather_points(
    cu: f64,
    cv: f64,
    radius_px: f64,
    max_points: usize,
    depth: &DepthImage,
    camera: &Camera,
) -> Vec<Vector3<f64>> {
    let area = std::f64::consts::PI * radius_px * radius_px;
    let stride = ((area / max_points.max(1) as f64).sqrt().ceil() as i64).max(1);
    disc_pixels(cu, cv, radius_px, stride)
        .filter_map(|(i, j)| {
            let z = f64::from(depth.depth_mm(i, j)?);
            Some(camera.back_project_mm(i as f64, j as f64, z))
        })
        .collect()
}

/// Integer pixels `(column, row)` whose centres lie within `radius` of `(cu, cv)`, every `stride`-th
/// row and column.
fn disc_pixels(cu: f64, cv: f64, radius: f64, stride: i64) -> impl Iterator<Item = (i64, i64)> {
    let r2 = radius * radius;
    let (i0, i1) = ((cu - radius).floor() as i64, (cu + radius).ceil() as i64);
    let (j0, j1) = ((cv - radius).floor() as i64, (cv + radius).ceil() as i64);
    (j0..=j1).step_by(stride as usize).flat_map(move |j| {
        (i0..=i1).step_by(stride as usize).filter_map(move |i| {
            let du = i as f64 - cu;
            let dv = j as f64 - cv;
            (du * du + dv * dv <= r2).then_some((i, j))
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{axis_error_rad, true_normal};
    use crate::synthetic::{SyntheticObject, SyntheticScene, SyntheticShape};

    fn camera() -> Camera {
        Camera {
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
            depth_scale: 0.1,
        }
    }

    /// A floor 0.8 m ahead facing the camera and one object: the can lying along camera x at 0.75 m.
    fn lone_can(rotation: Matrix3<f64>, translation_m: Vector3<f64>) -> SyntheticScene {
        SyntheticScene {
            camera: camera(),
            floor: Some((Vector3::new(0.0, 0.0, 0.8), Vector3::new(0.0, 0.0, -1.0))),
            objects: vec![SyntheticObject {
                category_id: 2,
                shape: SyntheticShape::Cylinder {
                    radius_m: 0.033,
                    length_m: 0.12,
                },
                rotation,
                translation_m,
            }],
        }
    }

    fn detection(bbox: [f64; 4], direction: [f64; 2]) -> Detection {
        Detection {
            image_id: 0,
            category_id: 2,
            bbox,
            score: 0.9,
            rotation: Some(direction),
            visibility: None,
            polarity: None,
            probs: None,
            query: None,
        }
    }

    #[test]
    fn lone_can_pose_is_recovered() {
        // Axis along camera x tilted 20 degrees away from the camera.
        let a = 20f64.to_radians();
        let axis = Vector3::new(a.cos(), 0.0, a.sin());
        let x = Vector3::new(-a.sin(), 0.0, a.cos());
        let rotation = Matrix3::from_columns(&[x, axis.cross(&x), axis]);
        let scene = lone_can(rotation, Vector3::new(0.02, -0.01, 0.72));
        let render = scene.render();
        let truth = render.truth[0].as_ref().expect("the can is in view");
        let pose = estimate_pose_sized(
            &truth.detection,
            Some(truth.half_thickness_m),
            &render.depth,
            &scene.camera,
            &Pose3dConfig::default(),
        );
        assert_eq!(pose.status, PoseStatus::Ok);
        let fit = pose.fit.expect("a fit");
        let estimated = fit.camera_from_object.rotation();
        let axis_error =
            axis_error_rad(&estimated.column(2).into_owned(), &axis, true).to_degrees();
        assert!(axis_error < 1.0, "axis error {axis_error} deg");
        let normal = true_normal(
            &rotation,
            &scene.objects[0].translation_m,
            ShapeKind::Revolution,
        );
        let normal_error = axis_error_rad(&Vector3::from(fit.normal), &normal, false).to_degrees();
        assert!(normal_error < 3.0, "normal error {normal_error} deg");
        // The rotation is orthonormal and right-handed.
        assert!((estimated.transpose() * estimated - Matrix3::identity()).norm() < 1e-9);
        assert!((estimated.determinant() - 1.0).abs() < 1e-9);
        let translation_error =
            (fit.camera_from_object.translation_m() - scene.objects[0].translation_m).norm()
                * 1000.0;
        assert!(
            translation_error < 5.0,
            "translation error {translation_error} mm"
        );
        assert!(pose.inliers >= 12 && pose.inliers <= pose.points);
        assert!(pose.symmetry.axis_sign_ambiguous && pose.symmetry.roll_free);
    }

    #[test]
    fn the_axis_keeps_the_sign_of_the_2d_direction() {
        let scene = lone_can(
            Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 0.75),
        );
        let render = scene.render();
        let truth = render.truth[0].as_ref().expect("in view");
        let config = Pose3dConfig::default();
        let sized = |detection: &Detection| {
            estimate_pose_sized(
                detection,
                Some(truth.half_thickness_m),
                &render.depth,
                &scene.camera,
                &config,
            )
        };
        let forward = sized(&truth.detection);
        let mut reversed = truth.detection.clone();
        reversed.rotation = reversed.rotation.map(|[x, y]| [-x, -y]);
        let backward = sized(&reversed);
        let (f, b) = (forward.fit.expect("fit"), backward.fit.expect("fit"));
        assert!(
            f.axis[0] > 0.99 && b.axis[0] < -0.99,
            "{:?} {:?}",
            f.axis,
            b.axis
        );
        // The same plane either way, and the same translation.
        assert!((Vector3::from(f.normal) - Vector3::from(b.normal)).norm() < 1e-9);
        assert!(
            (f.camera_from_object.translation_m() - b.camera_from_object.translation_m()).norm()
                < 1e-9
        );
    }

    #[test]
    fn degenerate_inputs_give_a_status_not_a_crash() {
        let config = Pose3dConfig::default();
        let camera = camera();
        let (width, height) = (camera.width, camera.height);
        let flat = |value: f32| {
            DepthImage::from_mm(width, height, vec![value; (width * height) as usize])
                .expect("size")
        };
        let wall = flat(800.0);
        let good = detection([300.0, 220.0, 40.0, 40.0], [1.0, 0.0]);
        assert_eq!(
            estimate_pose(&good, &wall, &camera, &config).status,
            PoseStatus::Ok
        );

        // No valid depth anywhere.
        let empty = flat(0.0);
        assert_eq!(
            estimate_pose(&good, &empty, &camera, &config).status,
            PoseStatus::NoValidDepth
        );

        // Centre off the image, and a non-finite box.
        let off = detection([700.0, 100.0, 40.0, 40.0], [1.0, 0.0]);
        assert_eq!(
            estimate_pose(&off, &wall, &camera, &config).status,
            PoseStatus::CentreOffImage
        );
        let nan = detection([f64::NAN, 100.0, 40.0, 40.0], [1.0, 0.0]);
        assert_eq!(
            estimate_pose(&nan, &wall, &camera, &config).status,
            PoseStatus::CentreOffImage
        );

        // A zero direction.
        let still = detection([300.0, 220.0, 40.0, 40.0], [0.0, 0.0]);
        assert_eq!(
            estimate_pose(&still, &wall, &camera, &config).status,
            PoseStatus::DegenerateDirection
        );

        // Only one row of valid depth around the centre: collinear points.
        let mut line = vec![0.0f32; (width * height) as usize];
        for i in 0..width as usize {
            line[240 * width as usize + i] = 800.0;
        }
        let line = DepthImage::from_mm(width, height, line).expect("size");
        assert_eq!(
            estimate_pose(&good, &line, &camera, &config).status,
            PoseStatus::DegeneratePoints
        );

        // The centre on a depth step between two objects: the best plane holds half the points.
        let mut step = vec![0.0f32; (width * height) as usize];
        for (index, value) in step.iter_mut().enumerate() {
            *value = if index % width as usize >= 320 {
                700.0
            } else {
                900.0
            };
        }
        let step = DepthImage::from_mm(width, height, step).expect("size");
        // An 8 px disc holds about 200 points, half of them on each side.
        let strict = Pose3dConfig {
            radius: SampleRadius::Pixels(8.0),
            min_inliers: 120,
            ..Pose3dConfig::default()
        };
        let on_edge = estimate_pose(&good, &step, &camera, &strict);
        assert_eq!(on_edge.status, PoseStatus::TooFewInliers, "{on_edge:?}");
        assert!(on_edge.points > 100 && on_edge.fit.is_none(), "{on_edge:?}");

        // Every status is serialised by name.
        let json = serde_json::to_string(&estimate_poses(&[good, off], &wall, &camera, &config))
            .expect("json");
        assert!(
            json.contains("\"ok\"") && json.contains("\"centre_off_image\""),
            "{json}"
        );
    }

    #[test]
    fn a_millimetre_radius_scales_with_distance_and_is_capped_by_the_box() {
        let camera = camera();
        let (width, height) = (camera.width, camera.height);
        let at = |mm: f32| {
            DepthImage::from_mm(width, height, vec![mm; (width * height) as usize]).expect("size")
        };
        let config = Pose3dConfig {
            radius: SampleRadius::Millimetres(10.0),
            max_radius_box_fraction: 0.5,
            max_points: 10_000,
            ..Pose3dConfig::default()
        };
        let big = detection([200.0, 200.0, 100.0, 100.0], [0.0, 1.0]);
        let near = estimate_pose(&big, &at(500.0), &camera, &config);
        let far = estimate_pose(&big, &at(1000.0), &camera, &config);
        assert!((near.radius_px - 12.0).abs() < 1e-9 && (far.radius_px - 6.0).abs() < 1e-9);
        assert!(near.points > 3 * far.points);
        let small = detection([300.0, 230.0, 12.0, 12.0], [0.0, 1.0]);
        assert!((estimate_pose(&small, &at(500.0), &camera, &config).radius_px - 3.0).abs() < 1e-9);
    }

    #[test]
    fn lopsided_box_offsets() {
        // Axis along +x, 100 px long, base 30 px wide (half 15), tip half 5: x extent [-65, 55].
        assert!((lopsided_offset_px(100.0, 1.0, 1.0, 15.0, 5.0) - (-5.0)).abs() < 1e-12);
        // Across the axis (y for an axis along x) the widest end decides both sides: centred.
        assert!(lopsided_offset_px(100.0, 0.0, 1.0, 15.0, 5.0).abs() < 1e-12);
        // Equal ends: no offset.
        assert!(lopsided_offset_px(80.0, -0.6, 0.8, 9.0, 9.0).abs() < 1e-12);
    }

    #[test]
    fn the_translation_rule_moves_the_surface_point_by_the_half_thickness() {
        let camera = camera();
        let (width, height) = (camera.width, camera.height);
        let wall = DepthImage::from_mm(width, height, vec![800.0; (width * height) as usize])
            .expect("size");
        // Centre pixel (320, 240), the principal point.
        let centred = detection([300.5, 220.5, 40.0, 40.0], [1.0, 0.0]);
        let config = Pose3dConfig {
            thickness_from_box: false,
            ..Pose3dConfig::default()
        };
        let typical = estimate_pose(&centred, &wall, &camera, &config)
            .fit
            .expect("fit");
        // Measured from the 40 px box (direction along x: 2r = h = 40 px) at the first centre's depth,
        // 835.5 mm: r = 20 px * 835.5 / 600 = 27.85 mm.
        let measured = estimate_pose(&centred, &wall, &camera, &Pose3dConfig::default())
            .fit
            .expect("fit");
        assert!((measured.half_thickness_m - 0.02785).abs() < 1e-9);
        assert!((measured.camera_from_object.translation_m().z - 0.82785).abs() < 1e-9);
        // Can: 35.5 mm behind the wall's surface point at (0, 0, 0.8).
        let t = typical.camera_from_object.translation_m();
        assert!((t - Vector3::new(0.0, 0.0, 0.8355)).norm() < 1e-9, "{t:?}");
        let t = estimate_pose_sized(&centred, Some(0.05), &wall, &camera, &config)
            .fit
            .expect("fit")
            .camera_from_object
            .translation_m();
        assert!((t.z - 0.85).abs() < 1e-9);
        let mut unknown = centred;
        unknown.category_id = 99;
        let t = estimate_pose(&unknown, &wall, &camera, &config)
            .fit
            .expect("fit")
            .camera_from_object
            .translation_m();
        assert!((t.z - 0.8).abs() < 1e-9);
    }
}
