//! The 2-D long-axis direction: flip symmetry, the angle error used by evaluation, and the vector
//! distances used by the matcher's rotation cost.
//!
//! Vectors are (dx, dy) in image axes (x right, y down). The ground truth is a unit vector; a
//! prediction is the rotation head's raw output (any length). A class with [`Symmetry::Flip`] (cans,
//! boxes) has no preferred sign, so v and -v describe the same object and every comparison takes the
//! better of the two; a bottle ([`Symmetry::None`]) points from base to neck.

use std::f32::consts::{FRAC_PI_2, PI};
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// How a class's long-axis vector may be compared (docs/design.md: category `symmetry`); the dataset
/// reader's type, re-exported so there is one definition. The functions here take `flip: bool`
/// (`symmetry == Symmetry::Flip`).
pub use detr_pose_dataset::coco::Symmetry;

/// Which distance the matcher's rotation cost uses between the predicted and the true vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RotNorm {
    /// Manhattan: |dx| + |dy| (the paper's scenario 3).
    L1,
    /// Euclidean: sqrt(dx^2 + dy^2) (the paper's scenarios 2, 4 and 5).
    #[default]
    L2,
}

/// A string that names no [`RotNorm`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown rotation norm `{0}` (expected l1 or l2)")]
pub struct UnknownRotNorm(pub String);

impl FromStr for RotNorm {
    type Err = UnknownRotNorm;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "l1" | "manhattan" => Ok(RotNorm::L1),
            "l2" | "euclidean" => Ok(RotNorm::L2),
            _ => Err(UnknownRotNorm(s.to_string())),
        }
    }
}

impl fmt::Display for RotNorm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RotNorm::L1 => "l1",
            RotNorm::L2 => "l2",
        })
    }
}

/// Angle in radians between a predicted and a true direction, symmetry-aware (paper Eq. 4-7).
///
/// Both vectors are normalised first, so only directions count. Without `flip` the result is in
/// [0, pi] (a bottle predicted as -v is pi off); with `flip` it is min(angle(p, t), angle(-p, t)) in
/// [0, pi/2] (a can predicted as -v is 0 off). A zero-length vector has no direction and scores
/// the worst case: pi, or pi/2 with `flip`.
pub fn angle_error_rad(pred: [f32; 2], truth: [f32; 2], flip: bool) -> f32 {
    let worst = if flip { FRAC_PI_2 } else { PI };
    let pred_len = pred[0].hypot(pred[1]);
    let truth_len = truth[0].hypot(truth[1]);
    if !(pred_len > 0.0 && truth_len > 0.0 && pred_len.is_finite() && truth_len.is_finite()) {
        return worst;
    }
    // atan2(|p x t|, p . t) is accurate near 0 and pi, unlike acos of the dot product.
    let dot = pred[0] * truth[0] + pred[1] * truth[1];
    let cross = pred[0] * truth[1] - pred[1] * truth[0];
    let angle = cross.abs().atan2(dot); // [0, pi]
    if flip { angle.min(PI - angle) } else { angle }
}

/// Distance between two vectors under `norm`, not symmetry-aware.
pub fn vector_distance(a: [f32; 2], b: [f32; 2], norm: RotNorm) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    match norm {
        RotNorm::L1 => dx.abs() + dy.abs(),
        RotNorm::L2 => dx.hypot(dy),
    }
}

/// The matcher's rotation distance between a raw predicted vector and the true unit vector:
/// `dist(pred, truth)`, or with `flip` `min(dist(pred, truth), dist(pred, -truth))`.
///
/// The prediction is not normalised, as in the Huber rotation loss, so the cost and the loss agree
/// on which query is closest.
pub fn rotation_distance(pred: [f32; 2], truth: [f32; 2], norm: RotNorm, flip: bool) -> f32 {
    let direct = vector_distance(pred, truth, norm);
    if flip {
        direct.min(vector_distance(pred, [-truth[0], -truth[1]], norm))
    } else {
        direct
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(deg: f32) -> [f32; 2] {
        let r = deg.to_radians();
        [r.cos(), r.sin()]
    }

    #[test]
    fn can_as_minus_v_is_zero_and_bottle_is_pi() {
        let v = [0.6, -0.8];
        let minus = [-0.6, 0.8];
        assert!(angle_error_rad(minus, v, true).abs() < 1e-6);
        assert!((angle_error_rad(minus, v, false) - PI).abs() < 1e-6);
        assert!(angle_error_rad(v, v, false).abs() < 1e-6);
    }

    #[test]
    fn angle_error_ignores_length_and_folds_for_flip() {
        let t = unit(10.0);
        let p = unit(40.0);
        let scaled = [p[0] * 3.5, p[1] * 3.5];
        assert!((angle_error_rad(scaled, t, false) - 30f32.to_radians()).abs() < 1e-5);
        // 150 degrees apart: 150 without symmetry, 30 with flip.
        let q = unit(160.0);
        assert!((angle_error_rad(q, t, false) - 150f32.to_radians()).abs() < 1e-5);
        assert!((angle_error_rad(q, t, true) - 30f32.to_radians()).abs() < 1e-5);
        // Sign of the angle does not matter.
        let r = unit(-20.0);
        assert!((angle_error_rad(r, t, false) - 30f32.to_radians()).abs() < 1e-5);
    }

    #[test]
    fn zero_prediction_is_the_worst_case() {
        assert_eq!(angle_error_rad([0.0, 0.0], [1.0, 0.0], false), PI);
        assert_eq!(angle_error_rad([0.0, 0.0], [1.0, 0.0], true), FRAC_PI_2);
        assert_eq!(angle_error_rad([f32::NAN, 0.0], [1.0, 0.0], false), PI);
    }

    #[test]
    fn distances_by_norm_and_symmetry() {
        let t = [1.0, 0.0];
        let p = [-0.8, 0.3];
        // Direct: (-1.8, 0.3); flipped target (-1, 0): (0.2, 0.3).
        assert!((rotation_distance(p, t, RotNorm::L1, false) - 2.1).abs() < 1e-6);
        assert!((rotation_distance(p, t, RotNorm::L1, true) - 0.5).abs() < 1e-6);
        let l2 = (1.8f32 * 1.8 + 0.09).sqrt();
        assert!((rotation_distance(p, t, RotNorm::L2, false) - l2).abs() < 1e-6);
        assert!((rotation_distance(p, t, RotNorm::L2, true) - 0.13f32.sqrt()).abs() < 1e-6);
    }

    #[test]
    fn parse_and_serde() {
        assert_eq!("l1".parse::<RotNorm>(), Ok(RotNorm::L1));
        assert_eq!("L2".parse::<RotNorm>(), Ok(RotNorm::L2));
        assert!("l3".parse::<RotNorm>().is_err());
        assert_eq!(
            serde_json::to_string(&Symmetry::Flip).expect("json"),
            "\"flip\""
        );
        let s: Symmetry = serde_json::from_str("\"none\"").expect("json");
        assert_eq!(s, Symmetry::None);
        assert_eq!(RotNorm::L1.to_string(), "l1");
    }
}
