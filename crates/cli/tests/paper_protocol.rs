//! scripts/paper_protocol.sh at toy scale, as CI runs it so that the script cannot rot: sharded and
//! merged splits from distinct seeds with the paper's data choices, five fine-tunes from an
//! official-layout DETR file (the committed fixture), each scored with its own matcher, one Table 1
//! of all five; a second call resumes everything; bad options are one line and exit 2.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/paper_protocol.sh")
}

fn protocol(args: &[&str]) -> Output {
    Command::new("bash")
        .arg(script())
        .args(["--bin", env!("CARGO_BIN_EXE_detr-pose")])
        .args(args)
        .output()
        .expect("bash runs")
}

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(
        &std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .expect("json")
}

#[test]
fn toy_protocol_runs_every_step_and_resumes() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let out = dir.path().join("protocol");
    let out_str = out.to_str().expect("utf-8");
    let toy = ["--scale", "toy", "--out", out_str, "--shards", "2"];
    let first = protocol(&toy);
    let log = String::from_utf8_lossy(&first.stdout).into_owned();
    assert!(
        first.status.success(),
        "{log}\n{}",
        String::from_utf8_lossy(&first.stderr)
    );
    // The splits: their own seeds, the sizes asked for, COCO's ids, modal boxes, merged shards.
    for (name, images, seed) in [("train", 8, 1), ("val", 4, 2), ("test", 4, 3)] {
        let folder = out.join("data").join(name);
        let job = read_json(&folder.join("generate.json"));
        assert_eq!(
            (job["seed"].as_u64(), job["images"].as_u64()),
            (Some(seed), Some(images))
        );
        assert_eq!(job["category_ids"], "coco", "{job}");
        assert_eq!(job["bbox"], "modal", "{job}");
        let data = read_json(&folder.join("annotations.json"));
        assert_eq!(
            data["images"].as_array().map(Vec::len),
            Some(images as usize)
        );
        assert!(
            out.join(format!("data/shards/{name}-1")).is_dir(),
            "{name} was sharded"
        );
    }
    // Five runs, each trained with its scenario and the paper's heads, scored with its matcher.
    for scenario in ["s1", "s2", "s3", "s4", "s5"] {
        let run = out.join("runs").join(scenario);
        let config = read_json(&run.join("config.json"));
        assert_eq!(config["model"]["num_classes"], 91);
        assert_eq!(config["model"]["visibility_activation"], "none");
        let settings = &read_json(&run.join("eval-test/metrics.json"))["settings"];
        assert_eq!(settings["matcher"], scenario, "{settings}");
        assert_eq!(settings["matcher_from"], "run", "{settings}");
    }
    let report = std::fs::read_to_string(out.join("table1/report.md")).expect("report.md");
    let table = report
        .split("## Table 1")
        .nth(1)
        .and_then(|rest| rest.split("\n## ").next())
        .expect("Table 1");
    for scenario in ["s1", "s2", "s3", "s4", "s5"] {
        // A row in Table 1 and one in the paper's units.
        assert_eq!(
            table.matches(&format!("| {scenario} |")).count(),
            2,
            "{table}"
        );
    }
    assert!(out.join("protocol.md").is_file());
    assert!(log.contains("| s5 |"), "the table is printed: {log}");

    // A second call keeps the data, finds every run finished and writes the same table.
    let again = protocol(&toy);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let log = String::from_utf8_lossy(&again.stdout);
    assert_eq!(log.matches(": kept (").count(), 3, "{log}");
    let rewritten = std::fs::read_to_string(out.join("table1/report.md")).expect("report.md");
    assert_eq!(rewritten, report);

    // Bad options: one line, exit 2, nothing run.
    for (args, expected) in [
        (vec!["--scale", "huge"], "--scale is full or toy"),
        (vec!["--scale", "full"], "--detr-checkpoint PTH is required"),
        (
            vec!["--scale", "toy", "--detr-checkpoint", "/nonexistent.pth"],
            "/nonexistent.pth: no such file",
        ),
        (vec!["--scale", "toy", "--shards", "0"], "--shards"),
    ] {
        let output = protocol(&args);
        assert_eq!(output.status.code(), Some(2), "{args:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(expected), "{stderr}");
    }
}
