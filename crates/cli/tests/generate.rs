//! `detr-pose generate` and `merge` run as the real binary in a fresh temporary folder: a small
//! dataset is written and readable, and bad arguments end with one clear line, a non-zero exit and
//! no output.

mod common;
use common::detr_pose;

const SMALL: [&str; 8] = [
    "--images",
    "3",
    "--objects",
    "3,5",
    "--width",
    "160",
    "--height",
    "120",
];

#[test]
fn generate_writes_a_coco_and_bop_dataset() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut args = vec![
        "generate",
        "--out",
        "data",
        "--format",
        "coco,bop",
        "--depth-noise",
        "--threads",
        "2",
    ];
    args.extend(SMALL);
    let output = detr_pose(&args, dir.path());
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let data = dir.path().join("data");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("annotations.json")).expect("written"))
            .expect("json");
    assert_eq!(json["images"].as_array().expect("images").len(), 3);
    assert!(
        !json["annotations"]
            .as_array()
            .expect("annotations")
            .is_empty()
    );
    assert_eq!(
        json["images"][1]["num_objects"].as_u64().map(|n| n <= 5),
        Some(true)
    );
    for name in [
        "camera.json",
        "images/000002.png",
        "depth/000002.png",
        "bop/camera.json",
        "bop/train/000000/scene_gt_info.json",
    ] {
        assert!(data.join(name).is_file(), "{name} missing");
    }
    let camera: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("camera.json")).expect("camera"))
            .expect("json");
    assert_eq!(camera["width"], 160);
    assert_eq!(camera["depth_scale"], 0.1);
}

#[test]
fn shards_merge_like_one_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let base = [
        "--objects",
        "3",
        "--width",
        "96",
        "--height",
        "72",
        "--seed",
        "4",
    ];
    let run = |extra: &[&str]| {
        let mut args = vec!["generate"];
        args.extend(extra);
        args.extend(base);
        let output = detr_pose(&args, dir.path());
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
    };
    run(&["--out", "whole", "--images", "3"]);
    run(&["--out", "a", "--images", "2"]);
    run(&["--out", "b", "--images", "1", "--start-index", "2"]);
    let output = detr_pose(&["merge", "--out", "merged", "b", "a"], dir.path());
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // The same with --shard K/N doing the index arithmetic: shard 0 of 2 is image 0, shard 1 images
    // 1 and 2.
    run(&["--out", "s0", "--images", "3", "--shard", "0/2"]);
    run(&["--out", "s1", "--images", "3", "--shard", "1/2"]);
    let count = |name: &str| {
        let json: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.path().join(name).join("annotations.json")).expect("written"),
        )
        .expect("json");
        json["images"].as_array().map(Vec::len)
    };
    assert_eq!((count("s0"), count("s1")), (Some(1), Some(2)));
    let output = detr_pose(&["merge", "--out", "sharded", "s1", "s0"], dir.path());
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    for name in [
        "annotations.json",
        "images/000002.png",
        "depth/000000.png",
        "records/000001.json",
        "generate.json",
    ] {
        let one = std::fs::read(dir.path().join("whole").join(name)).expect("one run");
        for other in ["merged", "sharded"] {
            let merged = std::fs::read(dir.path().join(other).join(name)).expect("merged");
            assert!(one == merged, "{name} differs in {other}");
        }
    }
}

/// Runs a generate that must fail: one line on stderr naming `expected`, non-zero exit, no output.
fn assert_refused(extra: &[&str], out: &str, expected: &str) {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut args = vec!["generate", "--out", out];
    // The small defaults, minus the flag under test.
    for pair in SMALL.chunks(2) {
        if !extra.contains(&pair[0]) {
            args.extend(pair);
        }
    }
    args.extend(extra);
    let output = detr_pose(&args, dir.path());
    assert!(!output.status.success(), "{extra:?} must fail");
    let stderr = String::from_utf8_lossy(&output.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one clear line, got: {stderr}");
    assert!(
        lines[0].contains(expected),
        "`{}` should mention {expected}",
        lines[0]
    );
    assert!(
        !dir.path().join("data").exists(),
        "nothing written for {extra:?}"
    );
}

#[test]
fn bad_arguments_fail_with_one_line_and_write_nothing() {
    assert_refused(&["--objects", "0"], "data", "--objects");
    assert_refused(&["--classes", "bottle,spoon"], "data", "spoon");
    assert_refused(&["--width", "0"], "data", "--width");
    assert_refused(&["--format", "coco,png"], "data", "--format");
    assert_refused(&["--images", "0"], "data", "--images");
    assert_refused(&["--shard", "2/2"], "data", "--shard 2/2");
    assert_refused(
        &["--blur-px", "20"],
        "data",
        "invalid --blur-px: 20; expected 0 to 10",
    );
    assert_refused(&["--shard", "1/5"], "data", "5 shards of 3 images");
    assert_refused(&["--shard", "one/two"], "data", "expected K/N");
    // Refused before anything is allocated for the job (it once reserved 8 GB up front).
    assert_refused(&["--images", "999999999"], "data", "at most 1000000");
}

#[test]
fn unwritable_folder_fails_with_one_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("file"), b"not a folder").expect("file");
    let mut args = vec!["generate", "--out", "file/data"];
    args.extend(SMALL);
    let output = detr_pose(&args, dir.path());
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("file/data") || stderr.contains("file"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(dir.path().join("file")).expect("kept"),
        b"not a folder"
    );
}

#[test]
fn splits_come_from_distinct_seeds_and_equal_plain_runs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "generate",
            "--objects",
            "3",
            "--width",
            "96",
            "--height",
            "72",
            "--threads",
            "2",
        ];
        args.extend(extra);
        detr_pose(&args, dir.path())
    };
    let splits = ["--out", "sets", "--splits", "2,1,1", "--seed", "1"];
    let output = run(&splits);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let read = |path: &str| std::fs::read(dir.path().join(path)).expect(path);
    let record: serde_json::Value =
        serde_json::from_slice(&read("sets/splits.json")).expect("json");
    for (name, images, seed) in [("train", 2, 1), ("val", 1, 2), ("test", 1, 3)] {
        assert_eq!(record[name]["images"], images, "{record}");
        assert_eq!(record[name]["seed"], seed, "{record}");
    }
    // The test split is the plain run of its seed, byte for byte; the splits' scenes differ.
    let output = run(&["--out", "plain-test", "--images", "1", "--seed", "3"]);
    assert!(output.status.success());
    assert!(read("sets/test/annotations.json") == read("plain-test/annotations.json"));
    assert!(read("sets/test/images/000000.png") == read("plain-test/images/000000.png"));
    assert!(read("sets/train/images/000000.png") != read("sets/val/images/000000.png"));
    // A second call resumes every split (nothing rendered again).
    let again = run(&splits);
    let stdout = String::from_utf8_lossy(&again.stdout);
    assert_eq!(stdout.matches("(0 images rendered").count(), 3, "{stdout}");
    // Two counts, or a zero, are one clear line and nothing written.
    for bad in ["2,1", "2,0,1"] {
        let output = run(&["--out", "bad", "--splits", bad]);
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains("--splits"), "{stderr}");
        assert!(!dir.path().join("bad").exists());
    }
}
