//! Property tests of the two readers every scoring command goes through: the dataset reader
//! (`load_dataset`, annotations.json and the image headers) and the prediction-file reader
//! (`read_predictions` then `evaluate`'s checks). A valid file is mutated at random (a value
//! anywhere in its JSON replaced by a hostile one, a key deleted, the text cut short, a byte
//! changed): the readers never panic, a refusal names the file, and whatever they accept scores
//! without a panic.

use std::path::{Path, PathBuf};

use detr_pose_dataset::coco::load_dataset;
use detr_pose_eval::{EvalSettings, evaluate, read_predictions};
use proptest::prelude::*;
use serde_json::{Value, json};

/// A valid two-image dataset (64x48 PNGs, a bottle and a can each) in `dir`.
fn write_dataset(dir: &Path) -> Value {
    std::fs::create_dir_all(dir.join("images")).expect("folder");
    for i in 0..2 {
        image::RgbImage::new(64, 48)
            .save(dir.join(format!("images/{i:06}.png")))
            .expect("image");
    }
    let object = |id: u64, image: u64, category: u64, x: f64| {
        json!({
            "id": id, "image_id": image, "category_id": category,
            "bbox": [x, 8.0, 20.0, 12.0], "area": 200.0, "iscrowd": 0,
            "rotation": [0.8, 0.6], "axis_px": 18.0, "visibility": 0.9
        })
    };
    let doc = json!({
        "images": [
            {"id": 0, "file_name": "images/000000.png", "width": 64, "height": 48},
            {"id": 1, "file_name": "images/000001.png", "width": 64, "height": 48}
        ],
        "annotations": [
            object(1, 0, 1, 4.0), object(2, 0, 2, 30.0),
            object(3, 1, 1, 10.0), object(4, 1, 2, 36.0)
        ],
        "categories": [
            {"id": 1, "name": "bottle", "symmetry": "none"},
            {"id": 2, "name": "can", "symmetry": "flip"}
        ]
    });
    std::fs::write(dir.join("annotations.json"), doc.to_string()).expect("annotations");
    doc
}

/// Valid predictions for [`write_dataset`]: each object found, one ghost.
fn predictions() -> Value {
    let detection = |image: u64, category: u64, x: f64, score: f64| {
        json!({
            "image_id": image, "category_id": category, "bbox": [x, 8.5, 19.0, 12.0],
            "score": score, "rotation": [0.7, 0.7], "visibility": 0.8,
            "probs": [0.0, score * 0.9, score * 0.1, 0.0, 1.0 - score]
        })
    };
    json!([
        detection(0, 1, 4.5, 0.9),
        detection(0, 2, 30.0, 0.8),
        detection(1, 1, 10.0, 0.95),
        detection(1, 2, 36.5, 0.7),
        detection(1, 1, 50.0, 0.3)
    ])
}

/// Values a hostile or broken writer could put anywhere.
fn hostile_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        Just(json!(true)),
        Just(json!(-1)),
        Just(json!(0)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(u64::MAX)),
        Just(json!(i64::MIN)),
        Just(json!(0.5)),
        Just(json!(99)),
        Just(json!("")),
        Just(json!("images/../../etc/passwd")),
        Just(json!([])),
        Just(json!({})),
        Just(json!([1, 2, 3])),
        Just(json!([0.0, 0.0])),
        Just(json!([f64::MAX, 1.0, -5.0, 0.0])),
    ]
}

/// One change to a JSON document.
#[derive(Clone, Debug)]
enum Mutation {
    /// Replace the value at the n-th position (in document order, modulo the count).
    Replace(usize, Value),
    /// Remove the n-th object key.
    Delete(usize),
    /// Keep the first n bytes of the text.
    Truncate(usize),
    /// Set byte n of the text.
    Byte(usize, u8),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<usize>(), hostile_value()).prop_map(|(n, v)| Mutation::Replace(n, v)),
        2 => any::<usize>().prop_map(Mutation::Delete),
        1 => any::<usize>().prop_map(Mutation::Truncate),
        1 => (any::<usize>(), any::<u8>()).prop_map(|(n, b)| Mutation::Byte(n, b)),
    ]
}

/// Values in `doc`, the root included.
fn count_values(doc: &Value) -> usize {
    1 + match doc {
        Value::Array(items) => items.iter().map(count_values).sum(),
        Value::Object(map) => map.values().map(count_values).sum(),
        _ => 0,
    }
}

/// Keys of every object in `doc`.
fn count_keys(doc: &Value) -> usize {
    match doc {
        Value::Array(items) => items.iter().map(count_keys).sum(),
        Value::Object(map) => map.len() + map.values().map(count_keys).sum::<usize>(),
        _ => 0,
    }
}

/// Replaces the `*n`-th value of `doc` in pre-order (the root is 0) by `new`; true once done.
fn replace_nth(doc: &mut Value, n: &mut usize, new: &Value) -> bool {
    if *n == 0 {
        *doc = new.clone();
        return true;
    }
    *n -= 1;
    match doc {
        Value::Array(items) => items.iter_mut().any(|v| replace_nth(v, n, new)),
        Value::Object(map) => map.values_mut().any(|v| replace_nth(v, n, new)),
        _ => false,
    }
}

/// Removes the `*n`-th object key of `doc` in pre-order; true once done.
fn delete_nth_key(doc: &mut Value, n: &mut usize) -> bool {
    match doc {
        Value::Array(items) => items.iter_mut().any(|v| delete_nth_key(v, n)),
        Value::Object(map) => {
            if *n < map.len() {
                let key = map.keys().nth(*n).cloned().expect("a key");
                map.remove(&key);
                return true;
            }
            *n -= map.len();
            map.values_mut().any(|v| delete_nth_key(v, n))
        }
        _ => false,
    }
}

/// `doc` after `mutations`, as text.
fn mutated(mut doc: Value, mutations: &[Mutation]) -> Vec<u8> {
    let mut text_edits = Vec::new();
    for m in mutations {
        match m {
            Mutation::Replace(n, v) => {
                let mut at = n % count_values(&doc);
                replace_nth(&mut doc, &mut at, v);
            }
            Mutation::Delete(n) => {
                let keys = count_keys(&doc);
                if keys > 0 {
                    delete_nth_key(&mut doc, &mut (n % keys));
                }
            }
            other => text_edits.push(other.clone()),
        }
    }
    let mut text = doc.to_string().into_bytes();
    for edit in text_edits {
        match edit {
            Mutation::Truncate(n) => text.truncate(n % (text.len() + 1)),
            Mutation::Byte(n, b) if !text.is_empty() => {
                let at = n % text.len();
                text[at] = b;
            }
            _ => {}
        }
    }
    text
}

fn path_str(path: &Path) -> String {
    path.display().to_string()
}

/// A fresh folder holding the valid dataset and prediction file.
fn fixture() -> (tempfile::TempDir, PathBuf, Value) {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let doc = write_dataset(&data);
    (dir, data, doc)
}

#[test]
fn the_unmutated_files_are_accepted_and_score() {
    let (dir, data, _) = fixture();
    let dataset = load_dataset(&data).expect("valid dataset");
    let file = dir.path().join("predictions.json");
    std::fs::write(&file, predictions().to_string()).expect("written");
    let detections = read_predictions(&file).expect("valid predictions");
    let metrics =
        evaluate(&dataset, &detections, &EvalSettings::default(), "t", &file).expect("scores");
    assert_eq!(metrics.n_objects, 4);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn a_mutated_dataset_is_refused_by_name_or_scores(
        mutations in proptest::collection::vec(mutation(), 1..4)
    ) {
        let (dir, data, doc) = fixture();
        let annotations = data.join("annotations.json");
        std::fs::write(&annotations, mutated(doc, &mutations)).expect("written");
        match load_dataset(&data) {
            Err(err) => {
                let message = err.to_string();
                prop_assert!(message.contains(&path_str(&data)), "{message}");
            }
            Ok(dataset) => {
                // What the reader accepts, the scorer takes without a panic.
                let file = dir.path().join("predictions.json");
                std::fs::write(&file, predictions().to_string()).expect("written");
                let detections = read_predictions(&file).expect("valid predictions");
                let scored = evaluate(&dataset, &detections, &EvalSettings::default(), "t", &file);
                if let Err(err) = scored {
                    prop_assert!(!err.to_string().is_empty());
                }
            }
        }
    }

    #[test]
    fn a_mutated_prediction_file_is_refused_by_name_or_scores(
        mutations in proptest::collection::vec(mutation(), 1..4)
    ) {
        let (dir, data, _) = fixture();
        let dataset = load_dataset(&data).expect("valid dataset");
        let file = dir.path().join("predictions.json");
        std::fs::write(&file, mutated(predictions(), &mutations)).expect("written");
        let outcome = read_predictions(&file)
            .and_then(|detections| {
                evaluate(&dataset, &detections, &EvalSettings::default(), "t", &file)
            });
        if let Err(err) = outcome {
            let message = err.to_string();
            prop_assert!(message.contains(&path_str(&file)), "{message}");
        }
    }
}
