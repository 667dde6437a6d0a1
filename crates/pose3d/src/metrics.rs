//! Symmetry-aware pose errors and their summaries, as `detr-pose pose3d-eval` reports them.
//!
//! Angles are radians here (degrees only in reports). The true normal an estimate is compared with is
//! the one the plane fit should find: for a surface of revolution, the radial direction from the axis
//! towards the camera, `normalize(-t - ((-t) . z) z)` (the side the viewing ray through the object's centre
//! meets); for a cuboid, the face normal among +-x, +-y that faces the camera most squarely (the long axis
//! z lies in the fitted plane by construction, so end faces are never the fitted face).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::estimate::ShapeKind;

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
}
