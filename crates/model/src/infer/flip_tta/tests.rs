use super::*;
use crate::config::DetrPoseConfig;

/// Cans (2) and boxes (3) have no sign, bottles (1) do.
fn flip(class: usize) -> bool {
    class >= 2
}

const LR: Mirror = Mirror {
    left_right: true,
    top_bottom: false,
};
const TB: Mirror = Mirror {
    left_right: false,
    top_bottom: true,
};

/// A deterministic image with no symmetry, values in [-1, 1).
fn test_image(height: usize, width: usize) -> NormalizedImage {
    NormalizedImage {
        pixels: (0..3 * height * width)
            .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
            .collect(),
        height,
        width,
    }
}

fn raw(
    logits: Vec<f32>,
    boxes: Vec<f32>,
    rotation: Vec<f32>,
    visibility: Vec<f32>,
) -> RawPredictions {
    RawPredictions {
        queries: visibility.len(),
        classes_with_no_object: 4,
        logits,
        boxes,
        rotation: Some(rotation),
        polarity: None,
        visibility: Some(visibility),
    }
}

#[test]
fn mirror_back_reflects_boxes_and_directions() {
    let a = raw(
        vec![0.0; 4],
        vec![0.2, 0.3, 0.1, 0.2],
        vec![0.6, -0.8],
        vec![0.5],
    );
    let b = mirror_back(&a, LR);
    assert_eq!(b.boxes, vec![0.8, 0.3, 0.1, 0.2]);
    assert_eq!(b.rotation.as_deref(), Some(&[-0.6, -0.8][..]));
    let back = mirror_back(&b, LR);
    assert!((back.boxes[0] - 0.2).abs() < 1e-6 && back.rotation == a.rotation);
    let c = mirror_back(&a, TB);
    assert!((c.boxes[1] - 0.7).abs() < 1e-6 && c.boxes[0] == 0.2);
    assert_eq!(c.rotation.as_deref(), Some(&[0.6, 0.8][..]));
    let image = NormalizedImage {
        pixels: (0..12).map(|v| v as f32).collect(),
        height: 2,
        width: 2,
    };
    assert_eq!(
        mirror_image(&image, LR).pixels,
        vec![1., 0., 3., 2., 5., 4., 7., 6., 9., 8., 11., 10.]
    );
    let tall = NormalizedImage {
        pixels: (0..9).map(|v| v as f32).collect(),
        height: 3,
        width: 1,
    };
    assert_eq!(
        mirror_image(&tall, TB).pixels,
        vec![2., 1., 0., 5., 4., 3., 8., 7., 6.]
    );
    let both = Mirror {
        left_right: true,
        top_bottom: true,
    };
    // Both mirrors: the image turned 180 degrees (the planes read backwards).
    assert_eq!(
        mirror_image(&image, both).pixels,
        vec![3., 2., 1., 0., 7., 6., 5., 4., 11., 10., 9., 8.]
    );
}

#[test]
fn pairs_are_averaged_and_strangers_kept() {
    // Query 0: a bottle at the same place in both views (listed second in the mirror's);
    // query 1: a can whose views point opposite ways; query 2: a bottle the mirror calls empty
    // somewhere else (not one object).
    let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
    let plain = raw(
        [
            ln([0.05, 0.9, 0.03, 0.02]),
            ln([0.05, 0.05, 0.8, 0.1]),
            ln([0.1, 0.7, 0.1, 0.1]),
        ]
        .concat(),
        vec![0.3, 0.3, 0.2, 0.2, 0.7, 0.7, 0.2, 0.1, 0.1, 0.9, 0.1, 0.1],
        vec![1.0, 0.0, 0.0, 0.8, 0.5, 0.5],
        vec![0.9, 0.6, 0.4],
    );
    let mirrored = raw(
        [
            ln([0.05, 0.05, 0.7, 0.2]),
            ln([0.05, 0.7, 0.05, 0.2]),
            ln([0.01, 0.01, 0.01, 0.97]),
        ]
        .concat(),
        vec![0.7, 0.7, 0.2, 0.1, 0.32, 0.3, 0.2, 0.2, 0.9, 0.1, 0.1, 0.1],
        vec![0.0, -0.4, 0.8, 0.2, 9.0, 9.0],
        vec![0.8, 0.7, 0.1],
    );
    let merged = merge_views(&[plain.clone(), mirrored.clone()], &flip);
    let p = probabilities(&merged.logits, 4);
    let close = |a: f64, b: f64| (a - b).abs() < 1e-5;
    assert!(close(p[0][1], 0.8) && close(p[0][3], 0.11), "{:?}", p[0]);
    assert!(close(merged.boxes[0] as f64, 0.31));
    let r = merged.rotation.as_ref().unwrap();
    assert!(close(r[0] as f64, 0.9) && close(r[1] as f64, 0.1), "{r:?}");
    assert!(close(merged.visibility.as_ref().unwrap()[0] as f64, 0.8));
    // The can: (0, 0.8) and (0, -0.4) point apart; the shorter one is turned: (0, 0.6).
    assert!(close(p[1][2], 0.75));
    assert!(close(r[2] as f64, 0.0) && close(r[3] as f64, 0.6), "{r:?}");
    // Query 2 had no counterpart: its own values, the mirror's far box not used.
    assert_eq!(merged.boxes[8..12], plain.boxes[8..12]);
    assert_eq!(r[4..6], [0.5, 0.5]);
    assert_eq!(merged.logits[8..12], plain.logits[8..12]);
}

#[test]
fn a_bottle_whose_views_disagree_gets_a_short_vector() {
    let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
    let plain = raw(
        ln([0.1, 0.8, 0.05, 0.05]),
        vec![0.5, 0.5, 0.2, 0.2],
        vec![0.0, 1.0],
        vec![0.9],
    );
    let mirrored = raw(
        ln([0.1, 0.8, 0.05, 0.05]),
        vec![0.5, 0.5, 0.2, 0.2],
        vec![0.1, -0.8],
        vec![0.9],
    );
    let r = merge_views(&[plain.clone(), mirrored.clone()], &flip)
        .rotation
        .unwrap();
    assert!(
        (r[0] - 0.05).abs() < 1e-6 && (r[1] - 0.1).abs() < 1e-6,
        "{r:?}"
    );
}

#[test]
fn groups_of_several_views_average_and_a_lone_query_keeps_its_best_candidate() {
    let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
    let can = ln([0.1, 0.1, 0.7, 0.1]);
    let at = |cx: f32| vec![cx, 0.5, 0.2, 0.2];
    // Query 0: a can seen in all three views, the third's vector the longest and pointing the
    // other way; query 1: empty in the plain view, a confident bottle far away in view 1 and
    // an unsure guess far away in view 2 (a lone query).
    let plain = raw(
        [can.clone(), ln([0.1, 0.1, 0.1, 0.7])].concat(),
        [at(0.2), at(0.8)].concat(),
        vec![0.0, 0.3, 1.0, 1.0],
        vec![0.9, 0.1],
    );
    let view1 = raw(
        [can.clone(), ln([0.02, 0.95, 0.02, 0.01])].concat(),
        [at(0.21), vec![0.5, 0.05, 0.05, 0.05]].concat(),
        vec![0.0, 0.6, 0.7, 0.0],
        vec![0.6, 0.8],
    );
    let view2 = raw(
        [can, ln([0.2, 0.2, 0.2, 0.4])].concat(),
        [at(0.23), vec![0.5, 0.95, 0.05, 0.05]].concat(),
        vec![0.0, -0.9, -1.0, 1.0],
        vec![0.3, 0.2],
    );
    let merged = merge_views(&[plain, view1.clone(), view2], &flip);
    assert!((merged.boxes[0] - (0.2 + 0.21 + 0.23) / 3.0).abs() < 1e-6);
    let r = merged.rotation.as_ref().unwrap();
    // Turned to the side of (0, -0.9): (0, -0.3), (0, -0.6), (0, -0.9) -> (0, -0.6).
    assert!(r[0].abs() < 1e-6 && (r[1] + 0.6).abs() < 1e-6, "{r:?}");
    assert!((merged.visibility.as_ref().unwrap()[0] - 0.6).abs() < 1e-6);
    // Query 1 joined no group: view 1's bottle, the highest score among its candidates, as is.
    assert_eq!(merged.boxes[4..8], view1.boxes[4..8]);
    assert_eq!(r[2..4], [0.7, 0.0]);
    assert_eq!(merged.logits[4..8], view1.logits[4..8]);
}

#[test]
fn merging_works_without_the_pose_heads_and_skips_non_finite_outputs() {
    let ln = |p: [f32; 4]| p.iter().map(|v| v.ln()).collect::<Vec<_>>();
    let bare = |logits: Vec<f32>, boxes: Vec<f32>| RawPredictions {
        queries: 2,
        classes_with_no_object: 4,
        logits,
        boxes,
        rotation: None,
        polarity: None,
        visibility: None,
    };
    let plain = bare(
        [ln([0.1, 0.8, 0.05, 0.05]), vec![f32::NAN; 4]].concat(),
        [vec![0.3, 0.3, 0.2, 0.2], vec![0.7, 0.7, 0.1, 0.1]].concat(),
    );
    let other = bare(
        [ln([0.1, 0.6, 0.2, 0.1]), ln([0.1, 0.1, 0.1, 0.7])].concat(),
        [vec![0.32, 0.3, 0.2, 0.2], vec![0.7, 0.7, 0.1, 0.1]].concat(),
    );
    let merged = merge_views(&[plain.clone(), other], &flip);
    assert!(merged.rotation.is_none() && merged.visibility.is_none());
    assert!((merged.boxes[0] - 0.31).abs() < 1e-6);
    let p = probabilities(&merged.logits, 4);
    assert!((p[0][1] - 0.7).abs() < 1e-6, "{:?}", p[0]);
    // The NaN query (no finite probability, so no score) joined no group; the other view's
    // query, its best candidate, takes its place as it is.
    assert_eq!(merged.logits[4..8], ln([0.1, 0.1, 0.1, 0.7])[..]);
}

/// `flip4`'s one batch of four gives what four separate runs of the mirrored images, mapped
/// back and merged, give.
#[test]
fn flip4_runs_the_four_mirrors_in_one_batch() {
    let _rng = crate::test_rng::lock();
    let device = Device::flex();
    let model = DetrPoseConfig::tiny().init(&device);
    let image = test_image(40, 56);
    let none = TestTimeAugmentation::None;
    let separate: Vec<RawPredictions> = TestTimeAugmentation::Flip4
        .views()
        .into_iter()
        .map(|m| {
            let raw = forward_image(&model, &mirror_image(&image, m), none, &flip, &device);
            mirror_back(&raw.unwrap(), m)
        })
        .collect();
    let expected = merge_views(&separate, &flip);
    let flip4 = TestTimeAugmentation::Flip4;
    let got = forward_image(&model, &image, flip4, &flip, &device).unwrap();
    let largest = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    assert!(largest(&got.boxes, &expected.boxes) < 1e-3);
    assert!(largest(&got.logits, &expected.logits) < 1e-3);
    let rotation = |r: &RawPredictions| r.rotation.clone().unwrap();
    assert!(largest(&rotation(&got), &rotation(&expected)) < 1e-3);
    // And it is not the plain view's alone.
    assert!(largest(&got.boxes, &separate[0].boxes) > 1e-3);
}

/// Each query's values as one row: box, vector, visibility, logits.
fn rows(raw: &RawPredictions) -> Vec<Vec<f32>> {
    let c = raw.classes_with_no_object;
    (0..raw.queries)
        .map(|i| {
            let mut row = raw.boxes[4 * i..4 * i + 4].to_vec();
            row.extend(&raw.rotation.as_ref().unwrap()[2 * i..2 * i + 2]);
            row.push(raw.visibility.as_ref().unwrap()[i]);
            row.extend(&raw.logits[i * c..(i + 1) * c]);
            row
        })
        .collect()
}

/// The largest difference between the queries of `x` and `y` compared as sets: for each query
/// its nearest in the other, both ways round.
fn set_gap(x: &RawPredictions, y: &RawPredictions) -> f32 {
    let one_way = |x: &[Vec<f32>], y: &[Vec<f32>]| {
        x.iter()
            .map(|p| {
                y.iter()
                    .map(|q| {
                        p.iter()
                            .zip(q)
                            .map(|(a, b)| (a - b).abs())
                            .fold(0f32, f32::max)
                    })
                    .fold(f32::INFINITY, f32::min)
            })
            .fold(0f32, f32::max)
    };
    let (x, y) = (rows(x), rows(y));
    one_way(&x, &y).max(one_way(&y, &x))
}

/// The merged predictions of a mirrored image are the mirror of those of the image: the merge
/// treats both views alike. The two views' outputs are made up (well apart, so the sets compare
/// unambiguously): 10 objects seen in both, in another order and a little off, some cans
/// pointing the other way, and 6 queries of each view that match nothing. The end-to-end check,
/// through the network, is `predict`'s test.
#[test]
fn merging_two_views_is_mirror_equivariant() {
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let mut uniform = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    let (q, shared) = (16, 10);
    let mut random_query = |raw: &mut RawPredictions| {
        raw.boxes.extend([
            0.1 + 0.8 * uniform(),
            0.1 + 0.8 * uniform(),
            0.05 + 0.15 * uniform(),
            0.05 + 0.15 * uniform(),
        ]);
        raw.logits.extend((0..4).map(|_| 4.0 * uniform() - 2.0));
        let r = raw.rotation.as_mut().unwrap();
        r.extend([2.0 * uniform() - 1.0, 2.0 * uniform() - 1.0]);
        raw.visibility.as_mut().unwrap().push(uniform());
    };
    let empty = || raw(Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut on_image = empty();
    for _ in 0..q {
        random_query(&mut on_image);
    }
    on_image.queries = q;
    // The mirror's queries: the shared objects mirrored, nudged and in reverse order (every
    // third can turned round), then its own.
    let mut on_mirror = empty();
    let seen = mirror_back(&on_image, LR);
    for i in (0..shared).rev() {
        let c = 4;
        let nudge = 0.01 * (i as f32 % 3.0 - 1.0);
        on_mirror
            .boxes
            .extend(seen.boxes[4 * i..4 * i + 4].iter().map(|b| b + nudge));
        on_mirror.logits.extend(
            seen.logits[i * c..(i + 1) * c]
                .iter()
                .map(|l| l + 0.2 * nudge),
        );
        let v = &seen.rotation.as_ref().unwrap()[2 * i..2 * i + 2];
        let turn = if i % 3 == 0 { -1.0 } else { 1.0 };
        on_mirror
            .rotation
            .as_mut()
            .unwrap()
            .extend([turn * v[0] + nudge, turn * v[1]]);
        on_mirror
            .visibility
            .as_mut()
            .unwrap()
            .push(seen.visibility.as_ref().unwrap()[i] + nudge);
    }
    for _ in shared..q {
        random_query(&mut on_mirror);
    }
    on_mirror.queries = q;
    // `--tta flip` on the image: its outputs with the mirror's mapped back; on the mirrored image
    // the same two outputs the other way round, then mapped back to the image's frame.
    let a = merge_views(&[on_image.clone(), mirror_back(&on_mirror, LR)], &flip);
    let b = mirror_back(
        &merge_views(&[on_mirror.clone(), mirror_back(&on_image, LR)], &flip),
        LR,
    );
    let gap = set_gap(&a, &b);
    assert!(gap < 1e-5, "largest gap {gap}");
    // Without the merge the same check fails, and the merge did merge.
    assert!(set_gap(&on_image, &mirror_back(&on_mirror, LR)) > 1e-2);
    assert!(set_gap(&a, &on_image) > 1e-3);
}

/// `--tta flip` runs the image and its mirror as one batch and merges their outputs.
#[test]
fn flip_runs_the_image_and_its_mirror_in_one_batch() {
    let _rng = crate::test_rng::lock();
    let device = Device::flex();
    let model = DetrPoseConfig::tiny().init(&device);
    let image = test_image(48, 64);
    let batch = ImageBatch::from_images(&[image.clone(), mirror_image(&image, LR)]).unwrap();
    let (images, mask) = batch_tensors(&batch, &device);
    let outputs = RawPredictions::from_output(&model.forward(images, mask));
    let expected = merge_views(&[outputs[0].clone(), mirror_back(&outputs[1], LR)], &flip);
    let tta = TestTimeAugmentation::Flip;
    let got = forward_image(&model, &image, tta, &flip, &device).unwrap();
    // Query by query: the same batch through the same model.
    for (x, y) in rows(&got).iter().zip(rows(&expected)) {
        for (p, q) in x.iter().zip(&y) {
            assert!((p - q).abs() < 1e-5, "{x:?} vs {y:?}");
        }
    }
    assert!(
        set_gap(&got, &outputs[0]) > 1e-3,
        "the mirror's view took part"
    );
}
