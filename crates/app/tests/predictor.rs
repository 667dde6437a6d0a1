//! The Predictor on the shipped model and a generated bin: the pick list agrees with the every-query
//! path eval scores, is in pick order with unit directions, survives its file schema, and lifts to
//! 6DoF with the generator's camera and depth.

use detr_pose_app::schema::{PICK_LIST_SCHEMA, PickList};
use detr_pose_app::{AppError, Predictor, PredictorConfig};
use detr_pose_dataset::coco::load_dataset;
use detr_pose_dataset::image::load_rgb;
use detr_pose_model::infer::postprocess::PostProcessConfig;
use detr_pose_pose3d::{Camera, DepthImage, PoseStatus};
use detr_pose_synth::generate::{GenerateConfig, generate};
use detr_pose_synth::sample::SceneConfig;

#[test]
fn out_of_range_settings_are_refused_before_loading() {
    for (threshold, iou, setting) in [
        (1.5, Some(0.7), "score threshold"),
        (0.5, Some(0.0), "duplicate IoU"),
    ] {
        let config = PredictorConfig {
            postprocess: PostProcessConfig {
                score_threshold: threshold,
                duplicate_iou: iou,
                min_visibility: None,
                min_heading: None,
            },
            ..PredictorConfig::default()
        };
        let Err(AppError::Setting { setting: got, .. }) = Predictor::new(config) else {
            panic!("{setting} out of range accepted");
        };
        assert_eq!(got, setting);
    }
}

#[test]
fn pick_list_agrees_with_every_query_and_lifts() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    let config = GenerateConfig {
        scene: SceneConfig {
            object_counts: vec![12],
            ..SceneConfig::default()
        },
        seed: 77,
        images: 1,
        ..GenerateConfig::default()
    };
    generate(&config, &data, |_, _| {}).expect("generate");
    let dataset = load_dataset(&data).expect("dataset");
    let info = &dataset.images()[0];
    let rgb = load_rgb(&dataset.image_path(info)).expect("image");

    let predictor = Predictor::new(PredictorConfig::default()).expect("shipped model");
    let picks = predictor.detect(&rgb).expect("detect");
    assert!(
        !picks.is_empty(),
        "the shipped model finds objects in a bin of 12"
    );
    // Pick order: score times visibility times heading confidence, highest first; every direction
    // unit length; scores above the threshold the shipped checkpoint carries (calibrate's).
    let threshold = predictor.config().postprocess.score_threshold;
    assert_eq!(Some(threshold), predictor.model_config().score_threshold);
    for pair in picks.windows(2) {
        assert!(pair[0].pick_priority() >= pair[1].pick_priority());
    }
    for pick in &picks {
        let [dx, dy] = pick.rotation.expect("rotation head");
        assert!((dx.hypot(dy) - 1.0).abs() < 1e-6);
        assert!(pick.score > f64::from(threshold));
    }
    // The same queries through eval's path: same boxes, scores and visibilities.
    let ids: Vec<u64> = dataset.categories().iter().map(|c| c.id).collect();
    let every = predictor
        .every_query(&rgb, info.id, &ids)
        .expect("every query");
    assert_eq!(every.len(), predictor.model_config().queries);
    for pick in &picks {
        let query = pick.query.expect("query");
        let same = &every[query];
        assert_eq!(same.query, Some(query));
        assert_eq!(same.category_id, pick.category_id);
        assert!((same.score - pick.score).abs() < 1e-5, "{same:?} {pick:?}");
        for (a, b) in same.bbox.iter().zip(pick.bbox) {
            assert!((a - b).abs() < 1e-2, "{:?} {:?}", same.bbox, pick.bbox);
        }
        assert!((same.visibility.unwrap() - pick.visibility.unwrap()).abs() < 1e-6);
    }
    // The file schema keeps what a robot needs.
    let list = predictor.pick_list("bin.png".into(), [640, 480], &picks);
    let text = serde_json::to_string(&list).expect("serialise");
    assert!(text.contains(&format!("\"schema\":\"{PICK_LIST_SCHEMA}\"")));
    let back: PickList = serde_json::from_str(&text).expect("parse");
    for (entry, pick) in back.detections.iter().zip(&picks) {
        assert_eq!(&entry.detection(0), pick);
        assert_eq!(entry.category, predictor.class_name(pick.category_id));
    }
    // Stage 2 on the generator's depth and camera: most fully seen objects get a pose.
    let camera = Camera::load_json(&data.join("camera.json")).expect("camera");
    let depth_file = info.depth_file.as_ref().expect("depth");
    let depth = DepthImage::load_png(&data.join(depth_file), camera.depth_scale).expect("depth");
    let posed = predictor.lift(&picks, &depth, &camera);
    assert_eq!(posed.len(), picks.len());
    let ok = posed
        .iter()
        .filter(|p| p.pose.status == PoseStatus::Ok)
        .count();
    assert!(ok * 2 >= posed.len(), "{ok} of {} posed", posed.len());
}

/// The shipped model written again with its own score `threshold` (what `detr-pose calibrate`
/// writes), into `dir`.
fn shipped_with_threshold(dir: &std::path::Path, threshold: f32) -> std::path::PathBuf {
    use detr_pose_model::io::checkpoint::{read_checkpoint_bytes, with_config};
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models/lite/detr-pose-lite.safetensors");
    let bytes = std::fs::read(&shipped).expect("the shipped checkpoint");
    let (_, mut config) = read_checkpoint_bytes(&bytes, &shipped).expect("ours");
    config.score_threshold = Some(threshold);
    let path = dir.join(format!("calibrated-{threshold}.safetensors"));
    std::fs::write(
        &path,
        with_config(&bytes, &shipped, &config).expect("rewritten"),
    )
    .expect("write");
    path
}

#[test]
fn a_checkpoint_with_its_own_threshold_sets_the_pick_lists_unless_told_otherwise() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let data = dir.path().join("data");
    let config = GenerateConfig {
        scene: SceneConfig {
            object_counts: vec![20],
            ..SceneConfig::default()
        },
        seed: 78,
        images: 1,
        ..GenerateConfig::default()
    };
    generate(&config, &data, |_, _| {}).expect("generate");
    let dataset = load_dataset(&data).expect("dataset");
    let rgb = load_rgb(&dataset.image_path(&dataset.images()[0])).expect("image");
    let calibrated = shipped_with_threshold(dir.path(), 0.55);
    let with = |model_threshold: bool| {
        Predictor::new(PredictorConfig {
            weights: detr_pose_app::Weights::File(calibrated.clone()),
            model_threshold,
            ..PredictorConfig::default()
        })
        .expect("loads")
    };
    let own = with(true);
    assert_eq!(own.config().postprocess.score_threshold, 0.55);
    let fixed = with(false);
    assert_eq!(fixed.config().postprocess.score_threshold, 0.7);
    let (low, high) = (
        own.detect(&rgb).expect("own"),
        fixed.detect(&rgb).expect("fixed"),
    );
    assert!(low.iter().all(|d| d.score > 0.55));
    assert!(high.iter().all(|d| d.score > 0.7));
    assert!(
        low.iter().any(|d| d.score <= 0.7),
        "some picks score 0.55-0.7"
    );
    assert!(high.len() < low.len());
    // The pick list file says which threshold held.
    let list = own.pick_list("bin.png".into(), [640, 480], &low);
    assert!((list.score_threshold - 0.55).abs() < 1e-6);
    // A checkpoint whose own threshold is out of range is refused, naming the file.
    let broken = shipped_with_threshold(dir.path(), 1.5);
    let Err(AppError::Setting { setting, value, .. }) = Predictor::new(PredictorConfig {
        weights: detr_pose_app::Weights::File(broken.clone()),
        ..PredictorConfig::default()
    }) else {
        panic!("a threshold of 1.5 was accepted");
    };
    assert_eq!(setting, "score threshold");
    assert!(value.contains(&broken.display().to_string()), "{value}");
}
