//! What several of the command-line test binaries share: running the real binary, and the small
//! datasets they generate. Each binary uses part of it.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

/// `detr-pose ARGS...` run in `dir`, waited for.
pub fn detr_pose(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the binary runs")
}

/// `args` as `&str`s.
pub fn strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

/// Generates the training (8 images, seed 1) and validation (4, seed 2) sets `train/` and `val/` of
/// 160x120 under `dir`, with `extra` generate flags (objects, threads).
pub fn small_datasets(dir: &Path, extra: &[&str]) {
    for (name, images, seed) in [("train", "8", "1"), ("val", "4", "2")] {
        let mut args = vec![
            "generate", "--out", name, "--images", images, "--width", "160", "--height", "120",
            "--seed", seed,
        ];
        args.extend(extra);
        let out = detr_pose(&args, dir);
        assert!(out.status.success(), "{out:?}");
    }
}

/// `detr-pose train` of the tiny preset from `train` to `val` into `out` with one loader thread,
/// then `extra` flags (the tests' epochs, seed, batch and input size).
pub fn tiny_train<'a>(
    train: &'a str,
    val: &'a str,
    out: &'a str,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut args = vec![
        "train",
        "--train",
        train,
        "--val",
        val,
        "--out",
        out,
        "--model",
        "tiny",
        "--workers",
        "1",
    ];
    args.extend(extra);
    args
}

/// A 24-image dataset of 160x120 bins of 5 and 10 objects (seed 8, 2 threads), written to `out`:
/// about 1.8 MB, a second or so.
pub fn small_generate_args(out: &str) -> Vec<&str> {
    vec![
        "generate",
        "--images",
        "24",
        "--width",
        "160",
        "--height",
        "120",
        "--objects",
        "5,10",
        "--seed",
        "8",
        "--threads",
        "2",
        "--out",
        out,
    ]
}
