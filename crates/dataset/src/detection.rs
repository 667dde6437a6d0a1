//! [`Detection`]: one detected object, the type every stage passes on. The network's post-processing
//! makes it, a prediction file stores it, evaluation scores it and stage 2 lifts it to 6DoF.
//!
//! In a prediction file a detection is one entry of the COCO results format with extra keys:
//!
//! ```json
//! {"image_id": 1, "category_id": 2, "bbox": [x, y, w, h], "score": 0.97,
//!  "rotation": [dx, dy], "visibility": 0.81, "polarity": 0.93, "probs": [p0, p1, p2, p3, p_no_object],
//!  "query": 17}
//! ```
//!
//! so pycocotools and hotcoco read such a file as it is. Units: pixels of the original image, x right,
//! y down; `bbox` counts whole pixels (COCO), so its centre in continuous pixel coordinates is
//! `(x + w/2, y + h/2)`.

use serde::{Deserialize, Serialize};

/// One detection: a query of the model, an output of a baseline, or a ground-truth object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// The image it belongs to (0 for an image outside a dataset).
    #[serde(default)]
    pub image_id: u64,
    /// Category id (= the model's class index).
    pub category_id: u64,
    /// `[x, y, w, h]`: top-left corner and size, pixels of the original image.
    pub bbox: [f64; 4],
    /// Confidence in [0, 1] (for a DETR query the probability of `category_id`).
    pub score: f64,
    /// Long-axis vector `[dx, dy]` (image axes); `None` from a model without a rotation head. The
    /// network's raw vector in a prediction file (any non-zero length; only its direction is
    /// scored), unit length in a pick list.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<[f64; 2]>,
    /// Predicted visible fraction in [0, 1], when the method estimates it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visibility: Option<f64>,
    /// Confidence that `rotation` points from the object's base to its head (a bottle's neck), in
    /// [0, 1] (0.5: either way), from a model with the polarity head; meaningful for classes with a
    /// direction only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polarity: Option<f64>,
    /// Full class distribution `[num_classes + 1]` indexed by category id, last = no object, when
    /// available.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probs: Option<Vec<f64>>,
    /// The model query (0-based) it came from, when it came from a model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub query: Option<usize>,
}

impl Detection {
    /// The box centre `(cx, cy)` in pixels.
    pub fn center_px(&self) -> [f64; 2] {
        [
            self.bbox[0] + self.bbox[2] / 2.0,
            self.bbox[1] + self.bbox[3] / 2.0,
        ]
    }

    /// The box as `[x0, y0, x1, y1]` pixels.
    pub fn bbox_xyxy(&self) -> [f64; 4] {
        let [x, y, w, h] = self.bbox;
        [x, y, x + w, y + h]
    }

    /// The long-axis vector, `[0, 0]` (no direction) when there is none.
    pub fn direction(&self) -> [f64; 2] {
        self.rotation.unwrap_or([0.0, 0.0])
    }

    /// `atan2(dy, dx)` in degrees, (-180, 180]: 0 = pointing right, 90 = pointing down (y down).
    pub fn angle_deg(&self) -> Option<f64> {
        self.rotation.map(|[dx, dy]| dy.atan2(dx).to_degrees())
    }

    /// The confidence, in [0.5, 1], that `rotation` points the object's way (a bottle's base -> neck)
    /// rather than the opposite: `polarity` when the detection carries one (the polarity head's, or
    /// the one `postprocess` writes into a pick list), otherwise [`heading_confidence_of_length`] of
    /// the raw vector (a prediction file's; a unit vector gives 1). `None` without a direction.
    pub fn heading_confidence(&self) -> Option<f64> {
        if let Some(polarity) = self.polarity {
            return Some(polarity);
        }
        let [dx, dy] = self.rotation?;
        Some(heading_confidence_of_length(dx.hypot(dy)))
    }

    /// The pick priority, highest picked first: the score times the predicted visibility times the
    /// heading confidence ([`Detection::heading_confidence`]; each factor 1 where the detection has
    /// none). The score is the chance that the detection is a real object, the visibility how much
    /// of it is exposed and the heading confidence the chance that it points the way it says, so the
    /// first pick is an object that is surely there, free to grasp and surely oriented: ranked by
    /// visibility alone, a confident-looking ghost or a duplicate query came first in one image in
    /// five of the validation set; without the heading factor the first three picks held 14 reversed
    /// bottles in its 200 pick lists, with it 4 (docs/training.md, "Pick order"). NaN ranks last.
    pub fn pick_priority(&self) -> f64 {
        let heading = self.heading_confidence().unwrap_or(1.0);
        let priority = self.score * self.visibility.unwrap_or(1.0) * heading;
        if priority.is_nan() {
            f64::NEG_INFINITY
        } else {
            priority
        }
    }

    /// The class distribution `[num_classes + 1]`: `probs`, or one built from `score` and `category_id`
    /// (`1 - score` for no object, 0 for the other classes).
    pub fn class_probs(&self, num_classes: usize) -> Vec<f64> {
        if let Some(probs) = &self.probs {
            return probs.clone();
        }
        let mut probs = vec![0.0; num_classes + 1];
        if let Some(p) = probs.get_mut(self.category_id as usize) {
            *p = self.score;
        }
        probs[num_classes] = 1.0 - self.score;
        probs
    }
}

/// The heading confidence of a single-vector rotation head from the length of its raw vector:
/// `(1 + min(length, 1)) / 2`. The head regresses a vector onto the unit target, so where the
/// network gives the object's way probability `c` and the opposite `1 - c` the squared-error optimum
/// is `(2c - 1)` times the unit vector: its length is `2c - 1`. Measured on the validation split
/// (docs/training.md, "How sure the heading is"), bottles found at IoU 0.5 point the right way about
/// as often as this says.
pub fn heading_confidence_of_length(length: f64) -> f64 {
    (1.0 + length.clamp(0.0, 1.0)) / 2.0
}

/// The heading confidence of the polarity head from its logit's magnitude `|l|`: `sigmoid(|l|)`,
/// in [0.5, 1] (crates/model/src/nn/polarity.rs).
pub fn heading_confidence_of_logit(abs_logit: f64) -> f64 {
    1.0 / (1.0 + (-abs_logit).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detection() -> Detection {
        Detection {
            image_id: 4,
            category_id: 2,
            bbox: [10.0, 20.0, 30.0, 40.0],
            score: 0.8,
            rotation: Some([0.0, 1.0]),
            visibility: None,
            polarity: None,
            probs: None,
            query: None,
        }
    }

    #[test]
    fn box_forms_and_angle() {
        let d = detection();
        assert_eq!(d.center_px(), [25.0, 40.0]);
        assert_eq!(d.bbox_xyxy(), [10.0, 20.0, 40.0, 60.0]);
        assert!((d.angle_deg().expect("rotation") - 90.0).abs() < 1e-12);
        let none = Detection {
            rotation: None,
            ..detection()
        };
        assert_eq!((none.angle_deg(), none.direction()), (None, [0.0, 0.0]));
    }

    #[test]
    fn class_probs_from_the_score() {
        let probs = detection().class_probs(3);
        assert_eq!(probs, vec![0.0, 0.0, 0.8, 1.0 - 0.8]);
    }

    #[test]
    fn reads_coco_results_with_and_without_the_extras() {
        let d: Detection = serde_json::from_str(
            r#"{"image_id": 1, "category_id": 2, "bbox": [1, 2, 3, 4], "score": 0.5}"#,
        )
        .expect("parses");
        assert_eq!((d.rotation, d.visibility, d.query), (None, None, None));
        let text = serde_json::to_string(&detection()).expect("serialises");
        assert_eq!(
            text,
            r#"{"image_id":4,"category_id":2,"bbox":[10.0,20.0,30.0,40.0],"score":0.8,"rotation":[0.0,1.0]}"#
        );
    }

    #[test]
    fn heading_confidence_from_polarity_or_the_vector_length() {
        // A unit vector is sure of its way; half a unit, 3 in 4; none, either way.
        let d = detection();
        assert_eq!(d.heading_confidence(), Some(1.0));
        let half = Detection {
            rotation: Some([0.3, -0.4]),
            ..detection()
        };
        assert!((half.heading_confidence().expect("a direction") - 0.75).abs() < 1e-12);
        let long = Detection {
            rotation: Some([3.0, 4.0]),
            ..detection()
        };
        assert_eq!(long.heading_confidence(), Some(1.0));
        assert_eq!(heading_confidence_of_length(0.0), 0.5);
        assert_eq!(heading_confidence_of_logit(0.0), 0.5);
        assert!((heading_confidence_of_logit(2.0) - 0.880_797).abs() < 1e-6);
        // The polarity head's confidence wins over the length.
        let polar = Detection {
            rotation: Some([0.3, -0.4]),
            polarity: Some(0.9),
            ..detection()
        };
        assert_eq!(polar.heading_confidence(), Some(0.9));
        let none = Detection {
            rotation: None,
            ..detection()
        };
        assert_eq!(none.heading_confidence(), None);
    }

    #[test]
    fn pick_priority_is_score_visibility_and_heading() {
        let sure = Detection {
            visibility: Some(0.5),
            ..detection()
        };
        assert!((sure.pick_priority() - 0.8 * 0.5).abs() < 1e-12);
        // Half a unit: heading confidence 0.75.
        let unsure = Detection {
            rotation: Some([0.5, 0.0]),
            visibility: Some(1.0),
            ..detection()
        };
        assert!((unsure.pick_priority() - 0.8 * 0.75).abs() < 1e-12);
        // No direction at all: even odds.
        let no_direction = Detection {
            rotation: Some([0.0, 0.0]),
            ..detection()
        };
        assert!((no_direction.pick_priority() - 0.8 * 0.5).abs() < 1e-12);
        let nan = Detection {
            score: f64::NAN,
            ..detection()
        };
        assert_eq!(nan.pick_priority(), f64::NEG_INFINITY);
        let without = Detection {
            rotation: None,
            ..detection()
        };
        assert!((without.pick_priority() - 0.8).abs() < 1e-12);
    }
}
