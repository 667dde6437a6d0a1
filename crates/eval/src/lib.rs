//! Evaluation of DETR-POSE-2D predictions: the paper's Table 1 metrics and Fig. 5/6, COCO AP,
//! orientation-aware AP, the PCA baseline, figures and the report.
//!
//! Detections (the prediction file of [`predictions`]) and a dataset (`detr_pose_dataset::coco`) go in;
//! [`evaluate`] returns a [`Metrics`] (metrics.json), [`write_report`] writes a report folder
//! (detections.json, metrics.json, report.md, Fig. 5/6 as PNG and SVG). The pieces:
//! [`paper`] (Hungarian-matched pairs: angle, centre, class and visibility errors, Fig. 5/6 data),
//! [`coco_ap`](mod@coco_ap) (hotcoco), [`greedy`] (COCO-style greedy matching, orientation AP, pick),
//! [`breakdown`] (recall and angle by visibility and object count, duplicates, spoiled pick lists),
//! [`plot`] (figures with an embedded font), [`baseline`] (direction by PCA of image edges), and
//! [`stage2`] (the 6DoF poses of stage 2 scored against the generator's ground truth).
#![warn(missing_docs)]

pub mod baseline;
pub mod breakdown;
pub mod coco_ap;
pub mod error;
pub mod greedy;
pub mod paper;
pub mod plot;
pub mod predictions;
pub mod report;
pub mod stage2;
pub mod threshold;
pub mod training_curve;
pub mod visible_ends;

pub use coco_ap::{CocoMetrics, coco_ap};
pub use error::EvalError;
pub use predictions::{
    Detection, RawOutputs, detections_from_raw, read_predictions, write_predictions,
};
pub use report::{
    EvalSettings, MatcherSource, Metrics, ReportFiles, evaluate, evaluate_to_report, read_metrics,
    write_report,
};
pub use threshold::{OperatingPoint, OperatingPoints, operating_points};
