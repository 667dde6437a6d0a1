//! Symmetry-aware pose errors and their summaries, as `detr-pose pose3d-eval` reports them.
//!
//! Angles are radians here (degrees only in reports). The true normal an estimate is compared with is
//! the one the plane fit should find: for a surface of revolution, the radial direction from the axis
//! towards the camera, `normalize(-t - ((-t) . z) z)` (the side the viewing ray through the object's centre
//! meets); for a cuboid, the face normal among +-x, +-y that faces the camera most squarely (the long axis
//! z lies in the fitted plane by construction, so end faces are never the fitted face).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::estimate::{ClassPrior, PoseFit, PoseStatus, RigidPose, ShapeKind};

/// Angle between two directions, radians in [0, pi]; `flip` treats `b` and `-b` alike (result in
/// [0, pi/2]).
pub fn axis_error_rad(estimated: &Vector3<f64>, truth: &Vector3<f64>, flip: bool) -> f64 {
    let cos = (estimated.dot(truth) / (estimated.norm() * truth.norm())).clamp(-1.0, 1.0);
    let angle = cos.acos();
    if flip {
        angle.min(std::f64::consts::PI - angle)
    } else {
        angle
    }
}

/// The surface normal the estimator should find for an object with true rotation `rotation` (object ->
/// camera) and true translation `translation` (camera frame, any unit), see the module doc.
pub fn true_normal(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    shape: ShapeKind,
) -> Vector3<f64> {
    let towards_camera = -translation.normalize();
    match shape {
        ShapeKind::Revolution => {
            let axis = rotation.column(2).into_owned();
            let radial = towards_camera - axis * towards_camera.dot(&axis);
            // An axis pointing at the camera leaves no radial direction: any normal is as good as the axis.
            if radial.norm() < 1e-9 {
                return towards_camera;
            }
            radial.normalize()
        }
        ShapeKind::Cuboid => {
            let x = rotation.column(0).into_owned();
            let y = rotation.column(1).into_owned();
            [x, -x, y, -y]
                .into_iter()
                .max_by(|a, b| a.dot(&towards_camera).total_cmp(&b.dot(&towards_camera)))
                .expect("four candidates")
        }
    }
}

/// Median, mean and 90th percentile of a set of errors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Median (the upper middle value for an even count).
    pub median: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// 90th percentile, nearest rank: the `ceil(0.9 n)`-th smallest value.
    pub p90: f64,
}

impl Summary {
    /// Summarises `values`; `None` when there are none (or any is not finite).
    pub fn of(values: &[f64]) -> Option<Summary> {
        if values.is_empty() || values.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len();
        let rank = ((0.9 * n as f64).ceil() as usize).clamp(1, n);
        Some(Summary {
            median: sorted[n / 2],
            mean: sorted.iter().sum::<f64>() / n as f64,
            p90: sorted[rank - 1],
        })
    }

    /// Applies `f` to every figure (unit conversion).
    pub fn map(self, f: impl Fn(f64) -> f64) -> Summary {
        Summary {
            median: f(self.median),
            mean: f(self.mean),
            p90: f(self.p90),
        }
    }
}

/// Errors of one successful estimate against the true pose.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectErrors {
    /// Long-axis angle, radians ([`axis_error_rad`], flip-aware for flip classes).
    pub axis_rad: f64,
    /// Surface-normal angle against [`true_normal`], radians.
    pub normal_rad: f64,
    /// Distance between estimated and true translations, millimetres.
    pub translation_mm: f64,
}

/// Compares `fit` with the true pose (object -> camera, metres); `prior` gives the class's flip symmetry
/// and shape (an unknown class counts as signed and a surface of revolution).
pub fn object_errors(fit: &PoseFit, truth: &RigidPose, prior: Option<&ClassPrior>) -> ObjectErrors {
    let flip = prior.is_some_and(|p| p.flip);
    let shape = prior.map_or(ShapeKind::Revolution, |p| p.shape);
    let rotation = truth.rotation();
    let translation = truth.translation_m();
    let axis = Vector3::from(fit.axis);
    let normal = Vector3::from(fit.normal);
    ObjectErrors {
        axis_rad: axis_error_rad(&axis, &rotation.column(2).into_owned(), flip),
        normal_rad: axis_error_rad(&normal, &true_normal(&rotation, &translation, shape), false),
        translation_mm: (fit.camera_from_object.translation_m() - translation).norm() * 1000.0,
    }
}

/// One evaluated object: its status, errors when it succeeded, and the time its estimate took.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// COCO category id.
    pub category_id: u32,
    /// True visibility in [0, 1], when known.
    pub visibility: Option<f64>,
    /// True length of the projected long axis, pixels, when known (near 0: the axis points at the
    /// camera, the 2-D direction is undefined and so is the lifted axis).
    pub axis_px: Option<f64>,
    /// The estimator's status.
    pub status: PoseStatus,
    /// Errors (`status` Ok only).
    pub errors: Option<ObjectErrors>,
    /// Wall time of the estimate, milliseconds.
    pub ms: f64,
}

/// The figures `pose3d-eval` writes to metrics.json (angles in degrees).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalMetrics {
    /// Long-axis error, degrees, symmetry-aware; `None` without successes.
    pub axis_error_deg: Option<Summary>,
    /// Surface-normal error, degrees.
    pub normal_error_deg: Option<Summary>,
    /// Translation error, millimetres.
    pub translation_error_mm: Option<Summary>,
    /// Mean estimate time per object, milliseconds (failures included).
    pub ms_per_object: f64,
    /// Objects evaluated.
    pub n: usize,
    /// Objects whose status is not Ok.
    pub n_failed: usize,
}

impl EvalMetrics {
    /// Aggregates the records that `keep` accepts.
    pub fn of(records: &[EvalRecord], keep: impl Fn(&EvalRecord) -> bool) -> EvalMetrics {
        let kept: Vec<&EvalRecord> = records.iter().filter(|r| keep(r)).collect();
        let errors: Vec<ObjectErrors> = kept.iter().filter_map(|r| r.errors).collect();
        let degrees = |f: fn(&ObjectErrors) -> f64| {
            Summary::of(&errors.iter().map(f).collect::<Vec<_>>()).map(|s| s.map(f64::to_degrees))
        };
        EvalMetrics {
            axis_error_deg: degrees(|e| e.axis_rad),
            normal_error_deg: degrees(|e| e.normal_rad),
            translation_error_mm: Summary::of(
                &errors.iter().map(|e| e.translation_mm).collect::<Vec<_>>(),
            ),
            ms_per_object: if kept.is_empty() {
                0.0
            } else {
                kept.iter().map(|r| r.ms).sum::<f64>() / kept.len() as f64
            },
            n: kept.len(),
            n_failed: kept.iter().filter(|r| r.status != PoseStatus::Ok).count(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flip_symmetry_folds_the_axis_error() {
        let z = Vector3::new(0.0, 0.0, 1.0);
        let tilted = Vector3::new(0.0, 10f64.to_radians().sin(), -10f64.to_radians().cos());
        assert!((axis_error_rad(&tilted, &z, false).to_degrees() - 170.0).abs() < 1e-9);
        assert!((axis_error_rad(&tilted, &z, true).to_degrees() - 10.0).abs() < 1e-9);
        assert!((axis_error_rad(&(z * 3.0), &z, false)).abs() < 1e-9);
    }

    #[test]
    fn true_normal_of_a_cylinder_faces_the_camera_across_the_axis() {
        // Axis along camera x at 1 m straight ahead: the visible side's normal is -z (towards the camera).
        let rotation = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0);
        let normal = true_normal(
            &rotation,
            &Vector3::new(0.0, 0.0, 1.0),
            ShapeKind::Revolution,
        );
        assert!((normal - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        // Off to the side, the normal is perpendicular to the axis and tilted towards the camera.
        let normal = true_normal(
            &rotation,
            &Vector3::new(0.0, 0.5, 1.0),
            ShapeKind::Revolution,
        );
        assert!(normal.dot(&Vector3::new(1.0, 0.0, 0.0)).abs() < 1e-12);
        assert!((normal - Vector3::new(0.0, -0.5, -1.0).normalize()).norm() < 1e-12);
    }

    #[test]
    fn true_normal_of_a_cuboid_is_its_most_camera_facing_side() {
        // Object y points away from the camera (+z), so -y faces it.
        let rotation = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let normal = true_normal(&rotation, &Vector3::new(0.0, 0.0, 0.9), ShapeKind::Cuboid);
        assert!((normal - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn summary_figures() {
        let values: Vec<f64> = (1..=10).map(f64::from).collect();
        let summary = Summary::of(&values).expect("values");
        assert_eq!(summary.median, 6.0);
        assert_eq!(summary.mean, 5.5);
        assert_eq!(summary.p90, 9.0);
        let one = Summary::of(&[4.0]).expect("one value");
        assert_eq!((one.median, one.mean, one.p90), (4.0, 4.0, 4.0));
        assert!(Summary::of(&[]).is_none());
        assert!(Summary::of(&[1.0, f64::NAN]).is_none());
        assert_eq!(summary.map(|v| v * 2.0).p90, 18.0);
    }

    #[test]
    fn metrics_aggregate_successes_and_count_failures() {
        let ok = |axis_deg: f64, translation_mm: f64| EvalRecord {
            category_id: 1,
            visibility: Some(1.0),
            axis_px: Some(50.0),
            status: PoseStatus::Ok,
            errors: Some(ObjectErrors {
                axis_rad: axis_deg.to_radians(),
                normal_rad: 0.0,
                translation_mm,
            }),
            ms: 0.1,
        };
        let failed = EvalRecord {
            category_id: 2,
            visibility: Some(0.1),
            axis_px: None,
            status: PoseStatus::NoValidDepth,
            errors: None,
            ms: 0.3,
        };
        let records = vec![ok(1.0, 2.0), ok(3.0, 4.0), ok(2.0, 9.0), failed];
        let all = EvalMetrics::of(&records, |_| true);
        assert_eq!((all.n, all.n_failed), (4, 1));
        assert!((all.axis_error_deg.expect("successes").median - 2.0).abs() < 1e-9);
        assert!((all.translation_error_mm.expect("successes").mean - 5.0).abs() < 1e-9);
        assert!((all.ms_per_object - 0.15).abs() < 1e-9);
        let cans = EvalMetrics::of(&records, |r| r.category_id == 2);
        assert_eq!((cans.n, cans.n_failed), (1, 1));
        assert!(cans.axis_error_deg.is_none());
    }
}
