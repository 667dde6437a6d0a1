//! The user's own objects through the real binary: `generate --objects-spec` on the example meshes
//! (examples/objects/: a mug, an angle bracket and a pipe tee from OBJ, STL and PLY files), a few
//! steps of `train` on them and `eval` of the result, which names the spec's classes; and a bad spec
//! refused in one line naming the file.

use std::path::{Path, PathBuf};

use serde_json::Value;

mod common;
use common::{detr_pose, tiny_train};

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).expect("readable")).expect("json")
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `images` 160x120 bins of `objects` objects from `spec` (seed `seed`, 2 workers) into `out`.
fn generate_from(
    dir: &Path,
    out: &str,
    images: &str,
    seed: &str,
    objects: &str,
    spec: &str,
) -> std::process::Output {
    detr_pose(
        &[
            "generate",
            "--out",
            out,
            "--images",
            images,
            "--seed",
            seed,
            "--width",
            "160",
            "--height",
            "120",
            "--objects",
            objects,
            "--threads",
            "2",
            "--objects-spec",
            spec,
        ],
        dir,
    )
}

fn spec_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/objects/objects.toml")
}

#[test]
fn mesh_classes_generate_train_and_evaluate() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let d = dir.path();
    let spec = spec_path().display().to_string();
    for (name, images, seed) in [("train", "6", "1"), ("val", "3", "2")] {
        let out = generate_from(d, name, images, seed, "4,8", &spec);
        assert!(out.status.success(), "{}", stderr(&out));
        // Each mesh class is described once: its file, size and collision parts.
        let log = stderr(&out);
        assert!(
            log.contains("class mug (id 1)")
                && log.contains("mug.obj")
                && log.contains("convex part"),
            "{log}"
        );
    }
    // The contact sheet of the first two images: two 160x120 images side by side, 4 px apart.
    let out = detr_pose(
        &[
            "sheet",
            "--data",
            "train",
            "--out",
            "sheet.png",
            "--images",
            "2",
        ],
        d,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let sheet = image::open(d.join("sheet.png")).expect("a PNG");
    assert_eq!((sheet.width(), sheet.height()), (324, 120));
    let job = read_json(&d.join("train/generate.json"));
    assert_eq!(job["classes"], serde_json::json!(["mug", "bracket", "tee"]));
    assert!(job["objects_spec"]["crc32"].as_u64().is_some(), "{job}");

    let out = detr_pose(
        &tiny_train(
            "train",
            "val",
            "run",
            &[
                "--epochs",
                "1",
                "--batch-size",
                "2",
                "--short-side",
                "64",
                "--lr",
                "1e-3",
            ],
        ),
        d,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let categories: Vec<(u64, String)> =
        read_json(&d.join("run/config.json"))["model"]["categories"]
            .as_array()
            .expect("categories")
            .iter()
            .map(|c| {
                (
                    c["id"].as_u64().expect("id"),
                    c["name"].as_str().expect("name").to_string(),
                )
            })
            .collect();
    assert_eq!(
        categories,
        [
            (1, "mug".to_string()),
            (2, "bracket".to_string()),
            (3, "tee".to_string())
        ]
    );
    let out = detr_pose(
        &[
            "eval",
            "--weights",
            "run/last.safetensors",
            "--data",
            "val",
            "--out",
            "report",
        ],
        d,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let report = std::fs::read_to_string(d.join("report/report.md")).expect("report written");
    for name in ["mug", "bracket", "tee"] {
        assert!(report.contains(name), "the report names {name}");
    }
    let metrics = read_json(&d.join("report/metrics.json"));
    let ap = metrics["coco"]["AP"].as_f64().expect("COCO AP");
    assert!((0.0..=1.0).contains(&ap), "{ap}");

    // More ids than the preset's head holds (a mug numbered 5): a fresh own head grows to hold them.
    let text = std::fs::read_to_string(spec_path()).expect("spec");
    let mug = &text[text.find("[[class]]\nname = \"mug\"").expect("mug")
        ..text.find("[[class]]\nname = \"bracket\"").expect("bracket")];
    let mug = mug
        .replace(
            "mug.obj",
            &spec_path().with_file_name("mug.obj").display().to_string(),
        )
        .replace("id = 1", "id = 5");
    std::fs::write(d.join("mug5.toml"), mug).expect("write");
    for (name, seed) in [("mug5", "3"), ("mug5-val", "4")] {
        let out = generate_from(d, name, "2", seed, "3", "mug5.toml");
        assert!(out.status.success(), "{}", stderr(&out));
    }
    let out = detr_pose(
        &tiny_train(
            "mug5",
            "mug5-val",
            "run5",
            &["--epochs", "1", "--batch-size", "2", "--short-side", "64"],
        ),
        d,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(
        read_json(&d.join("run5/config.json"))["model"]["num_classes"],
        6
    );

    // A spec and --classes together are refused by the parser; a spec naming a missing mesh in one
    // line naming the mesh file and the class, before anything is written.
    let out = detr_pose(
        &[
            "generate",
            "--out",
            "both",
            "--classes",
            "can",
            "--objects-spec",
            &spec,
        ],
        d,
    );
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--objects-spec"), "{}", stderr(&out));
    std::fs::write(
        d.join("bad.toml"),
        "[[class]]\nname = \"widget\"\nmesh = \"widget.stl\"\n",
    )
    .expect("write");
    let out = detr_pose(
        &["generate", "--out", "bad", "--objects-spec", "bad.toml"],
        d,
    );
    assert!(!out.status.success());
    let message = stderr(&out);
    assert!(
        message.contains("widget.stl") && message.contains("[[class]] widget"),
        "{message}"
    );
    assert_eq!(message.trim().lines().count(), 1, "{message}");
    assert!(!d.join("bad").exists(), "nothing written");
}
