//! Evaluation of DETR-POSE-2D predictions: the paper's Table 1 metrics and Fig. 5/6, COCO AP,
//! orientation-aware AP, the PCA baseline, figures and the report.
#![warn(missing_docs)]
