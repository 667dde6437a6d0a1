//! COCO bbox AP by hotcoco equals pycocotools 2.0.11 on the committed fixture (tests/data/coco_fixture,
//! made by tests/data/make_coco_fixture.py, which stored pycocotools' numbers in pycocotools.json); with
//! env DETR_POSE_PYTHON naming a Python that has pycocotools, the reference is also recomputed live.
//! The orientation AP at an angle threshold of 180 degrees (no angle condition) must equal AP50.

use std::path::{Path, PathBuf};

use detr_pose_dataset::coco::load_dataset;
use detr_pose_eval::greedy::orientation_ap;
use detr_pose_eval::{coco_ap, read_predictions};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/coco_fixture")
}

/// The fixture's annotations in a fresh folder with black placeholder images of the sizes they give (the
/// reader checks each file's size).
fn dataset_folder() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temporary folder");
    let text =
        std::fs::read_to_string(fixture().join("annotations.json")).expect("fixture annotations");
    std::fs::write(dir.path().join("annotations.json"), &text).expect("copy");
    std::fs::create_dir(dir.path().join("images")).expect("images folder");
    let value: serde_json::Value = serde_json::from_str(&text).expect("json");
    for image in value["images"].as_array().expect("images") {
        let name = image["file_name"].as_str().expect("file_name");
        let size = |key: &str| image[key].as_u64().expect("size") as u32;
        image::RgbImage::new(size("width"), size("height"))
            .save(dir.path().join("images").join(name))
            .expect("placeholder");
    }
    dir
}

fn reference_stats(text: &str) -> Vec<f64> {
    let value: serde_json::Value = serde_json::from_str(text).expect("reference json");
    value["stats"]
        .as_array()
        .expect("stats")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect()
}

#[test]
fn hotcoco_equals_pycocotools_on_the_fixture() {
    let dir = dataset_folder();
    let dataset = load_dataset(dir.path()).expect("fixture dataset");
    let detections =
        read_predictions(&fixture().join("predictions.json")).expect("fixture predictions");
    let ours = coco_ap(&dataset, &detections).expect("coco").to_array();
    let stored = reference_stats(
        &std::fs::read_to_string(fixture().join("pycocotools.json")).expect("stored reference"),
    );
    assert_eq!(stored.len(), 12);
    let mut references = vec![("stored", stored)];
    if let Ok(python) = std::env::var("DETR_POSE_PYTHON") {
        let script = fixture()
            .parent()
            .expect("data folder")
            .join("make_coco_fixture.py");
        let output = std::process::Command::new(python)
            .arg(script)
            .arg("--reference-only")
            .arg(fixture())
            .output()
            .expect("run the reference script");
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        references.push((
            "live",
            reference_stats(&String::from_utf8_lossy(&output.stdout)),
        ));
    }
    for (what, reference) in references {
        for (i, (a, b)) in ours.iter().zip(&reference).enumerate() {
            assert!(
                (a - b).abs() < 1e-9,
                "{what} stat {i}: hotcoco {a} vs pycocotools {b}"
            );
        }
    }
    // the fixture is not trivial: AP well inside (0, 1), every area range present
    assert!(ours[0] > 0.1 && ours[0] < 0.9 && ours[3..6].iter().all(|&v| v > 0.0));
    let ap50_without_angle = orientation_ap(&dataset, &detections, 180.0, 0.0).expect("objects");
    assert!(
        (ap50_without_angle - ours[1]).abs() < 1e-9,
        "{ap50_without_angle} vs AP50 {}",
        ours[1]
    );
}
