//! `detr-pose export` as the real binary: an f32 export runs like its source, an f16 export whose
//! outputs move beyond `--max-diff` is refused and removed, and a bound that is not a number >= 0 is
//! refused before anything is written.

use std::path::{Path, PathBuf};

mod common;
use common::detr_pose;

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/lite/detr-pose-lite.safetensors")
}

/// One generated 160x120 image in `dir`, its path relative to `dir`.
fn an_image(dir: &Path) -> String {
    let made = detr_pose(
        &[
            "generate",
            "--out",
            "data",
            "--images",
            "1",
            "--objects",
            "5",
            "--width",
            "160",
            "--height",
            "120",
            "--seed",
            "3",
            "--threads",
            "1",
        ],
        dir,
    );
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let images = std::fs::read_dir(dir.join("data/images")).expect("images");
    let name = images
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .find(|n| n.ends_with(".png"))
        .expect("a png");
    format!("data/images/{name}")
}

#[test]
fn exports_are_checked_against_their_source() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image = an_image(dir.path());
    let weights = shipped();
    let weights = weights.to_str().expect("utf-8 path");
    let same = detr_pose(
        &[
            "export",
            "--weights",
            weights,
            "--out",
            "f32.safetensors",
            "--image",
            &image,
            "--max-diff",
            "0",
        ],
        dir.path(),
    );
    assert!(
        same.status.success(),
        "{}",
        String::from_utf8_lossy(&same.stderr)
    );
    assert!(String::from_utf8_lossy(&same.stdout).contains("class probabilities 0.00e0"));
    assert!(dir.path().join("f32.safetensors").exists());
    // f16 storage changes which tokens query selection keeps (docs/training.md): refused at 1e-3.
    let half = detr_pose(
        &[
            "export",
            "--weights",
            weights,
            "--out",
            "f16.safetensors",
            "--f16",
            "--image",
            &image,
            "--max-diff",
            "1e-3",
        ],
        dir.path(),
    );
    assert!(!half.status.success());
    let stderr = String::from_utf8_lossy(&half.stderr);
    assert!(
        stderr.contains("--max-diff") && stderr.contains("removed the export"),
        "{stderr}"
    );
    assert!(!dir.path().join("f16.safetensors").exists());
}

#[test]
fn a_bound_that_is_not_a_number_at_least_zero_is_refused_before_writing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let image = an_image(dir.path());
    let weights = shipped();
    let weights = weights.to_str().expect("utf-8 path");
    for bound in ["NaN", "-1", "inf"] {
        let flag = format!("--max-diff={bound}");
        let out = detr_pose(
            &[
                "export",
                "--weights",
                weights,
                "--out",
                "x.safetensors",
                "--image",
                &image,
                &flag,
            ],
            dir.path(),
        );
        assert!(!out.status.success(), "--max-diff {bound} accepted");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(&format!("--max-diff {bound}")), "{stderr}");
        assert!(!dir.path().join("x.safetensors").exists());
    }
}
