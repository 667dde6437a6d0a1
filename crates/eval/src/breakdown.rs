//! metrics.json's `breakdown`: where the objects a model misses are, and what a robot's pick list
//! would hold besides real objects.
//!
//! Every figure reads the greedy matching at IoU 0.5 without an angle condition that `localised`
//! and `pick` read ([`crate::greedy`]), so they add up with those:
//! - **by visibility** (true visible fraction in `[0, 0.3)`, `[0.3, 0.7)`, `[0.7, 1]`) and **by
//!   object count** (objects in the object's image): objects, the share found, the mean angle error
//!   of the found ones with a defined angle, and for directed classes (a bottle) the share of those
//!   pointing the wrong way (over 90 degrees off);
//! - **by visible ends**, the objects of directed classes (a bottle) with a defined angle, a pose
//!   and a visible mask grouped by which of their two ends show ([`crate::visible_ends`]): whether
//!   the model could see the neck or the base it had to tell apart;
//! - **recall of the objects at least half visible**, the ones a robot can grasp;
//! - **duplicates**: of the detections with score at least `score_min` (predict's default
//!   threshold, 0.7), the share whose box overlaps a higher-scored one's by more than
//!   `duplicate_iou` (0.7), whatever their classes, before any suppression;
//! - **pick lists**: per image, the detections with score at least the pick threshold ranked by
//!   predicted visibility (as `pick`); the share of images whose first 1 and first 3 hold a ghost (a
//!   detection that claims no object) or a duplicate (a box overlapping a higher-ranked entry's by
//!   more than `duplicate_iou`).

use std::collections::BTreeMap;

use detr_pose_dataset::coco::{Dataset, Symmetry};
use serde::{Deserialize, Serialize};

use crate::greedy::{iou_xywh, pick_order, ranked_by_image};
use crate::paper::{angle_error_deg, mean, reversed_share, share};
use crate::predictions::Detection;
use crate::visible_ends::{Mask, VisibleEnds, visible_ends};

/// The visibility buckets' upper bounds (the last includes 1).
const VISIBILITY_EDGES: [(f64, f64, &str); 3] = [
    (0.0, 0.3, "0-0.3"),
    (0.3, 0.7, "0.3-0.7"),
    (0.7, 1.0, "0.7-1"),
];

/// Settings of [`breakdown`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BreakdownSettings {
    /// Detections at least this score count for the duplicate share (predict's default 0.7).
    pub score_min: f64,
    /// Candidates of a pick list score at least this (the `pick` metric's, default 0.5).
    pub pick_score_min: f64,
    /// Boxes overlapping more than this are duplicates (predict's default `--duplicate-iou` 0.7).
    pub duplicate_iou: f64,
    /// Objects with a shorter projected axis have no angle.
    pub axis_px_min: f64,
}

/// One group of objects.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Bucket {
    /// What the group holds (`"0-0.3"`, or an object count).
    pub label: String,
    /// Objects in the group.
    pub objects: usize,
    /// Objects claimed by a detection at IoU 0.5.
    pub found: usize,
    /// `found / objects`; `None` without objects.
    pub recall: Option<f64>,
    /// Mean angle error (degrees) of the found objects with a defined angle.
    pub angle_error_deg: Option<f64>,
    /// Share of the found objects of directed classes (with a defined angle) over 90 degrees off.
    pub reversed: Option<f64>,
}

/// Duplicates among the confident detections.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Duplicates {
    /// Detections with score at least the threshold.
    pub detections: usize,
    /// Those overlapping a higher-scored one above the IoU.
    pub duplicates: usize,
    /// `duplicates / detections`; `None` without detections.
    pub share: Option<f64>,
}

/// Pick lists holding something that is not a distinct real object.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PickContamination {
    /// Images with at least one candidate.
    pub images: usize,
    /// Share of those whose first pick is a ghost or a duplicate.
    pub top1: Option<f64>,
    /// Share of those whose first three picks hold a ghost or a duplicate.
    pub top3: Option<f64>,
}

/// metrics.json's `breakdown` (see the module doc).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Breakdown {
    /// By true visibility.
    pub by_visibility: Vec<Bucket>,
    /// By objects in the image, rising.
    pub by_object_count: Vec<Bucket>,
    /// Directed objects by which of their ends are visible (empty without poses, cameras or
    /// masks: a dataset not made by `generate`).
    #[serde(default)]
    pub by_visible_ends: Vec<Bucket>,
    /// Recall of the objects with visibility at least 0.5.
    pub recall_visible_half: Option<f64>,
    /// Duplicates among the detections above the score threshold.
    pub duplicates: Duplicates,
    /// Pick lists with a ghost or a duplicate.
    pub pick_lists: PickContamination,
}

/// Computes the [`Breakdown`]; `claims` is [`crate::greedy::greedy_match`] without the angle
/// condition (the detection's claimed object's index in `dataset.file.annotations`).
pub fn breakdown(
    dataset: &Dataset,
    detections: &[Detection],
    claims: &[Option<usize>],
    settings: &BreakdownSettings,
) -> Breakdown {
    let annotations = &dataset.file.annotations;
    let directed: BTreeMap<u64, bool> = dataset
        .categories()
        .iter()
        .map(|c| (c.id, c.symmetry != Symmetry::Flip))
        .collect();
    // The detection that found each object, if any.
    let mut finder: Vec<Option<usize>> = vec![None; annotations.len()];
    for (d, claim) in claims.iter().enumerate() {
        if let Some(a) = claim {
            finder[*a] = Some(d);
        }
    }
    let mut per_image: BTreeMap<u64, usize> = BTreeMap::new();
    for a in annotations {
        *per_image.entry(a.image_id).or_default() += 1;
    }
    let bucket = |label: String, members: &[usize]| -> Bucket {
        let found: Vec<usize> = members
            .iter()
            .copied()
            .filter(|&a| finder[a].is_some())
            .collect();
        let angles: Vec<(usize, f64)> = found
            .iter()
            .filter_map(|&a| {
                let d = finder[a].expect("found");
                angle_error_deg(
                    dataset,
                    &detections[d],
                    &annotations[a],
                    settings.axis_px_min,
                )
                .map(|e| (a, e))
            })
            .collect();
        let directed_errors: Vec<f64> = angles
            .iter()
            .filter(|(a, _)| directed.get(&annotations[*a].category_id) == Some(&true))
            .map(|&(_, e)| e)
            .collect();
        Bucket {
            label,
            objects: members.len(),
            found: found.len(),
            recall: share(found.len(), members.len()),
            angle_error_deg: mean(angles.iter().map(|&(_, e)| e)),
            reversed: reversed_share(&directed_errors),
        }
    };
    let by_visibility = VISIBILITY_EDGES
        .iter()
        .enumerate()
        .map(|(i, &(low, high, label))| {
            let last = i + 1 == VISIBILITY_EDGES.len();
            let members: Vec<usize> = (0..annotations.len())
                .filter(|&a| {
                    let v = annotations[a].visibility;
                    v >= low && (v < high || (last && v <= high))
                })
                .collect();
            bucket(label.to_string(), &members)
        })
        .collect();
    let mut counts: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (a, ann) in annotations.iter().enumerate() {
        counts.entry(per_image[&ann.image_id]).or_default().push(a);
    }
    let by_object_count = counts
        .iter()
        .map(|(count, members)| bucket(count.to_string(), members))
        .collect();
    let mut ends: BTreeMap<VisibleEnds, Vec<usize>> = BTreeMap::new();
    for (a, ann) in annotations.iter().enumerate() {
        if directed.get(&ann.category_id) != Some(&true) || ann.axis_px < settings.axis_px_min {
            continue;
        }
        let camera = dataset.image(ann.image_id).and_then(|image| image.camera);
        let mask = ann.segmentation.as_ref().and_then(Mask::decode);
        if let Some(group) = camera
            .zip(mask)
            .and_then(|(camera, mask)| visible_ends(ann, &camera, &mask))
        {
            ends.entry(group).or_default().push(a);
        }
    }
    let by_visible_ends = if ends.is_empty() {
        Vec::new()
    } else {
        VisibleEnds::ALL
            .iter()
            .map(|group| {
                bucket(
                    group.label().to_string(),
                    ends.get(group).map_or(&[], |m| m),
                )
            })
            .collect()
    };
    let visible: Vec<usize> = (0..annotations.len())
        .filter(|&a| annotations[a].visibility >= 0.5)
        .collect();
    let recall_visible_half = share(
        visible.iter().filter(|&&a| finder[a].is_some()).count(),
        visible.len(),
    );
    Breakdown {
        by_visibility,
        by_object_count,
        by_visible_ends,
        recall_visible_half,
        duplicates: duplicates(detections, settings),
        pick_lists: pick_lists(detections, claims, settings),
    }
}

/// Whether the detection at `rank` of `list` overlaps one ranked before it above `iou`.
fn overlaps_earlier(detections: &[Detection], list: &[usize], rank: usize, iou: f64) -> bool {
    let this = detections[list[rank]].bbox;
    list[..rank]
        .iter()
        .any(|&e| iou_xywh(detections[e].bbox, this) > iou)
}

fn duplicates(detections: &[Detection], settings: &BreakdownSettings) -> Duplicates {
    let by_image = ranked_by_image(detections, |d| d.score >= settings.score_min, |d| d.score);
    let total: usize = by_image.values().map(Vec::len).sum();
    let found: usize = by_image
        .values()
        .map(|list| {
            (0..list.len())
                .filter(|&r| overlaps_earlier(detections, list, r, settings.duplicate_iou))
                .count()
        })
        .sum();
    Duplicates {
        detections: total,
        duplicates: found,
        share: share(found, total),
    }
}

fn pick_lists(
    detections: &[Detection],
    claims: &[Option<usize>],
    settings: &BreakdownSettings,
) -> PickContamination {
    let (_, by_image) = pick_order(detections, settings.pick_score_min);
    let spoiled = |list: &[usize], k: usize| {
        (0..list.len().min(k)).any(|r| {
            claims[list[r]].is_none()
                || overlaps_earlier(detections, list, r, settings.duplicate_iou)
        })
    };
    let images = by_image.len();
    let count = |k| by_image.values().filter(|l| spoiled(l, k)).count();
    PickContamination {
        images,
        top1: share(count(1), images),
        top3: share(count(3), images),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::greedy::greedy_match;
    use crate::paper::tests::{ann, dataset_with, perfect};
    use serde_json::json;

    fn settings() -> BreakdownSettings {
        BreakdownSettings {
            score_min: 0.7,
            pick_score_min: 0.5,
            duplicate_iou: 0.7,
            axis_px_min: 10.0,
        }
    }

    #[test]
    fn buckets_count_found_objects_by_visibility_and_image() {
        // One image: a bottle (visibility 0.9, found, pointing backwards), a can (0.2, missed) and
        // a can (0.5, found).
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [60.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.2),
            ann(3, 2, [10.0, 70.0, 20.0, 20.0], [1.0, 0.0], 15.0, 0.5),
        ]));
        let anns = &data.file.annotations;
        let mut bottle = perfect(&anns[0]);
        bottle.rotation = Some([0.0, -1.0]);
        let dets = vec![bottle, perfect(&anns[2])];
        let claims = greedy_match(&data, &dets, None, 10.0);
        let b = breakdown(&data, &dets, &claims, &settings());
        let by_label: BTreeMap<&str, &Bucket> = b
            .by_visibility
            .iter()
            .map(|k| (k.label.as_str(), k))
            .collect();
        assert_eq!((by_label["0-0.3"].objects, by_label["0-0.3"].found), (1, 0));
        assert_eq!(
            (by_label["0.3-0.7"].objects, by_label["0.3-0.7"].found),
            (1, 1)
        );
        let high = by_label["0.7-1"];
        assert_eq!((high.objects, high.found, high.reversed), (1, 1, Some(1.0)));
        assert!((high.angle_error_deg.expect("angle") - 180.0).abs() < 1e-2);
        // Visibility >= 0.5: the bottle and the 0.5 can, both found.
        assert_eq!(b.recall_visible_half, Some(1.0));
        assert_eq!(b.by_object_count.len(), 1);
        let three = &b.by_object_count[0];
        assert_eq!(
            (three.label.as_str(), three.objects, three.found),
            ("3", 3, 2)
        );
    }

    #[test]
    fn directed_objects_are_grouped_by_their_visible_ends() {
        // Two bottles pointing +x, 60 px long, on a camera with f 100 centred on the 100 x 100
        // image: A at (50, 50) with its head half visible, B at (50, 20) with only its middle
        // visible. Both found, B pointing backwards; a can is not directed and stays out.
        let visible = |x: std::ops::Range<usize>, y: std::ops::Range<usize>| {
            let mut mask = vec![0u8; 100 * 100];
            for xx in x {
                for yy in y.clone() {
                    mask[xx * 100 + yy] = 1;
                }
            }
            let runs = hotcoco::mask::encode(&mask, 100, 100).expect("encodes");
            json!({"size": [100, 100], "counts": hotcoco::mask::rle_to_string(&runs)})
        };
        let posed = |id: u64, category: u64, bbox: [f64; 4], ty: f64, mask: serde_json::Value| {
            let mut a = ann(id, category, bbox, [1.0, 0.0], 60.0, 0.5);
            a["pose"] =
                json!({"R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "t": [0.0, ty, 1.0]});
            a["segmentation"] = mask;
            a
        };
        let (dir, _) = dataset_with(json!([
            posed(1, 1, [20.0, 45.0, 60.0, 10.0], 0.0, visible(50..80, 45..55)),
            posed(
                2,
                1,
                [20.0, 15.0, 60.0, 10.0],
                -0.3,
                visible(35..65, 15..25)
            ),
            posed(3, 2, [40.0, 70.0, 20.0, 20.0], 0.2, visible(40..60, 70..90)),
        ]));
        // The same file with the camera on image 1.
        let path = dir.path().join("annotations.json");
        let mut file: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("json");
        file["images"][0]["camera"] = json!({"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 50.0,
            "width": 100, "height": 100, "depth_scale": 0.1});
        std::fs::write(&path, file.to_string()).expect("write");
        let data = detr_pose_dataset::coco::load_dataset(dir.path()).expect("valid dataset");
        let anns = &data.file.annotations;
        let mut backwards = perfect(&anns[1]);
        backwards.rotation = Some([-1.0, 0.0]);
        let dets = vec![perfect(&anns[0]), backwards, perfect(&anns[2])];
        let claims = greedy_match(&data, &dets, None, 10.0);
        let b = breakdown(&data, &dets, &claims, &settings());
        let got: Vec<(&str, usize, usize, Option<f64>)> = b
            .by_visible_ends
            .iter()
            .map(|k| (k.label.as_str(), k.objects, k.found, k.reversed))
            .collect();
        assert_eq!(
            got,
            vec![
                ("both ends", 0, 0, None),
                ("head only", 1, 1, Some(0.0)),
                ("tail only", 0, 0, None),
                ("neither end", 1, 1, Some(1.0)),
            ]
        );
        // Without cameras (the dataset of the other tests) there is no grouping.
        let (_dir, plain) = dataset_with(json!([ann(
            1,
            1,
            [10.0, 10.0, 20.0, 40.0],
            [0.0, 1.0],
            35.0,
            0.9
        )]));
        let dets = vec![perfect(&plain.file.annotations[0])];
        let claims = greedy_match(&plain, &dets, None, 10.0);
        assert!(
            breakdown(&plain, &dets, &claims, &settings())
                .by_visible_ends
                .is_empty()
        );
    }

    #[test]
    fn duplicates_and_ghosts_spoil_pick_lists() {
        let (_dir, data) = dataset_with(json!([
            ann(1, 1, [10.0, 10.0, 20.0, 40.0], [0.0, 1.0], 35.0, 0.9),
            ann(2, 2, [60.0, 10.0, 20.0, 20.0], [0.6, 0.8], 15.0, 0.8),
        ]));
        let anns = &data.file.annotations;
        let mut first = perfect(&anns[0]);
        first.score = 0.95;
        first.visibility = Some(0.9);
        // A near copy of the first box, lower score, most visible by prediction: a duplicate that
        // ranks first in the pick list (0.9 x 0.99 against 0.95 x 0.9).
        let mut copy = first.clone();
        copy.bbox[0] += 1.0;
        copy.score = 0.9;
        copy.visibility = Some(0.99);
        // A ghost far from every object, under predict's threshold but a pick candidate.
        let mut ghost = perfect(&anns[1]);
        ghost.bbox = [150.0, 150.0, 10.0, 10.0];
        ghost.score = 0.6;
        ghost.visibility = Some(0.5);
        let mut can = perfect(&anns[1]);
        can.score = 0.9;
        can.visibility = Some(0.7);
        let dets = vec![first, copy, ghost, can];
        let claims = greedy_match(&data, &dets, None, 10.0);
        let b = breakdown(&data, &dets, &claims, &settings());
        // Above 0.7: first, copy, can; the copy overlaps the first.
        assert_eq!((b.duplicates.detections, b.duplicates.duplicates), (3, 1));
        // One image; its first pick (the copy) claims nothing: both lists spoiled.
        assert_eq!(b.pick_lists.images, 1);
        assert_eq!(b.pick_lists.top1, Some(1.0));
        assert_eq!(b.pick_lists.top3, Some(1.0));
        // Without the copy and the ghost, the list is clean.
        let clean = vec![dets[0].clone(), dets[3].clone()];
        let claims = greedy_match(&data, &clean, None, 10.0);
        let b = breakdown(&data, &clean, &claims, &settings());
        assert_eq!((b.duplicates.duplicates, b.pick_lists.top3), (0, Some(0.0)));
    }
}
