//! COCO bbox AP/AR by hotcoco (pycocotools-compatible): the ground truth and the detections are handed
//! over in memory, evaluated with COCO's default parameters (IoU 0.50:0.05:0.95, areas all / small /
//! medium / large by the ground truth's `area`, max detections 1 / 10 / 100), without printing.

use detr_pose_dataset::coco::Dataset;
use hotcoco::params::IouType;
use hotcoco::{COCO, COCOeval};

use crate::error::EvalError;
use crate::predictions::Detection;

/// The twelve COCO summary numbers, in [0, 1]; -1 where COCO has nothing to average (no object of
/// that area), as pycocotools reports it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[allow(non_snake_case)]
pub struct CocoMetrics {
    /// AP at IoU 0.50:0.95, all areas, 100 detections.
    pub AP: f64,
    /// AP at IoU 0.50.
    pub AP50: f64,
    /// AP at IoU 0.75.
    pub AP75: f64,
    /// AP of small objects (area < 32^2).
    pub AP_small: f64,
    /// AP of medium objects (32^2 <= area < 96^2).
    pub AP_medium: f64,
    /// AP of large objects (area >= 96^2).
    pub AP_large: f64,
    /// AR with 1 detection per image.
    pub AR1: f64,
    /// AR with 10 detections per image.
    pub AR10: f64,
    /// AR with 100 detections per image.
    pub AR100: f64,
    /// AR of small objects.
    pub AR_small: f64,
    /// AR of medium objects.
    pub AR_medium: f64,
    /// AR of large objects.
    pub AR_large: f64,
}

impl CocoMetrics {
    /// The numbers in pycocotools' `stats` order.
    pub fn to_array(&self) -> [f64; 12] {
        [
            self.AP,
            self.AP50,
            self.AP75,
            self.AP_small,
            self.AP_medium,
            self.AP_large,
            self.AR1,
            self.AR10,
            self.AR100,
            self.AR_small,
            self.AR_medium,
            self.AR_large,
        ]
    }

    fn from_array(s: [f64; 12]) -> Self {
        Self {
            AP: s[0],
            AP50: s[1],
            AP75: s[2],
            AP_small: s[3],
            AP_medium: s[4],
            AP_large: s[5],
            AR1: s[6],
            AR10: s[7],
            AR100: s[8],
            AR_small: s[9],
            AR_medium: s[10],
            AR_large: s[11],
        }
    }
}

/// The dataset as hotcoco's ground truth (boxes, areas and crowd flags; masks are not needed for bbox AP).
fn ground_truth(dataset: &Dataset) -> COCO {
    let images = dataset
        .images()
        .iter()
        .map(|im| hotcoco::Image {
            id: im.id,
            file_name: im.file_name.clone(),
            width: im.width,
            height: im.height,
            ..Default::default()
        })
        .collect();
    let annotations = dataset
        .file
        .annotations
        .iter()
        .map(|a| hotcoco::Annotation {
            id: a.id,
            image_id: a.image_id,
            category_id: a.category_id,
            bbox: Some(a.bbox),
            area: Some(a.area),
            iscrowd: a.iscrowd != 0,
            ..Default::default()
        })
        .collect();
    let categories = dataset
        .categories()
        .iter()
        .map(|c| hotcoco::Category {
            id: c.id,
            name: c.name.clone(),
            supercategory: c.supercategory.clone(),
            ..Default::default()
        })
        .collect();
    COCO::from_dataset(hotcoco::Dataset {
        images,
        annotations,
        categories,
        ..Default::default()
    })
}

/// COCO bbox AP/AR of the detections against the dataset.
///
/// # Errors
/// [`EvalError::Coco`] when hotcoco rejects the inputs.
pub fn coco_ap(dataset: &Dataset, detections: &[Detection]) -> Result<CocoMetrics, EvalError> {
    let gt = ground_truth(dataset);
    let results = detections
        .iter()
        .map(|d| hotcoco::Annotation {
            image_id: d.image_id,
            category_id: d.category_id,
            bbox: Some(d.bbox),
            score: Some(d.score),
            ..Default::default()
        })
        .collect();
    let dt = gt
        .load_res_anns(results)
        .map_err(|e| EvalError::Coco(e.to_string()))?;
    let mut eval = COCOeval::new(gt, dt, IouType::Bbox);
    eval.evaluate()
        .map_err(|e| EvalError::Coco(e.to_string()))?;
    eval.accumulate();
    // summarize_lines computes the stats without printing (summarize would print them).
    let _lines = eval.summarize_lines();
    let stats = eval
        .stats()
        .ok_or_else(|| EvalError::Coco("no statistics after summarising".into()))?;
    let array: [f64; 12] = stats
        .get(..12)
        .and_then(|s| s.try_into().ok())
        .ok_or_else(|| EvalError::Coco(format!("{} statistics, expected 12", stats.len())))?;
    Ok(CocoMetrics::from_array(array))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::tests::{ann, dataset_with, perfect};
    use serde_json::json;

    #[test]
    fn perfect_predictions_give_ap_one() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [50.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.5),
        ]));
        let dets: Vec<Detection> = data.file.annotations.iter().map(perfect).collect();
        let m = coco_ap(&data, &dets).expect("coco");
        for value in [m.AP, m.AP50, m.AP75, m.AR1, m.AR100, m.AP_small] {
            assert!((value - 1.0).abs() < 1e-9, "{m:?}");
        }
        assert_eq!(
            (m.AP_medium, m.AP_large),
            (-1.0, -1.0),
            "only small objects"
        );
    }

    #[test]
    fn missing_detection_halves_recall() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 1, [50.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.5),
        ]));
        let dets = vec![perfect(&data.file.annotations[0])];
        let m = coco_ap(&data, &dets).expect("coco");
        assert!((m.AR100 - 0.5).abs() < 1e-12);
        assert!((m.AP - 51.0 / 101.0).abs() < 1e-9, "{}", m.AP);
    }
}
