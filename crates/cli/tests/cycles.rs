//! `generate --renderer cycles` through the real binary and Blender (scripts/setup_blender.sh): the
//! same scenes as the ray caster's, so the same annotations byte for byte, with path-traced pixels;
//! a missing Blender and a denoiser the build lacks are one-line errors that write nothing.

use std::path::Path;
use std::process::Command;

mod common;
use common::detr_pose;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Two 160x120 bins of 6 objects (seed 4) into `out` on `threads` workers, then `extra`.
fn generate(dir: &Path, out: &str, threads: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "generate",
        "--out",
        out,
        "--images",
        "2",
        "--width",
        "160",
        "--height",
        "120",
        "--objects",
        "6",
        "--seed",
        "4",
        "--threads",
        threads,
    ];
    args.extend(extra);
    detr_pose(&args, dir)
}

#[test]
fn cycles_renders_the_ray_casters_scenes_with_its_labels() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let d = dir.path();
    let out = generate(d, "raycast", "2", &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = generate(
        d,
        "cycles",
        "2",
        &["--renderer", "cycles", "--cycles-samples", "4"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let log = String::from_utf8_lossy(&out.stdout);
    assert!(log.contains("cycles"), "the stage times name Cycles: {log}");
    let read = |p: &str| std::fs::read(d.join(p)).expect("written");
    assert_eq!(
        read("raycast/annotations.json"),
        read("cycles/annotations.json"),
        "labels come from the ray caster on the same scenes"
    );
    assert_eq!(
        read("raycast/depth/000001.png"),
        read("cycles/depth/000001.png")
    );
    let ours = image::open(d.join("raycast/images/000001.png"))
        .expect("png")
        .to_rgb8();
    let theirs = image::open(d.join("cycles/images/000001.png"))
        .expect("png")
        .to_rgb8();
    assert_eq!(ours.dimensions(), theirs.dimensions());
    assert_ne!(ours.as_raw(), theirs.as_raw(), "the pixels are Cycles'");
    let job: serde_json::Value =
        serde_json::from_slice(&read("cycles/generate.json")).expect("json");
    assert_eq!(job["renderer"]["cycles"]["samples"], 4, "{job}");
    // Both renders of the same scenes side by side: a row per dataset.
    let out = detr_pose(
        &[
            "sheet", "--data", "raycast", "--data", "cycles", "--images", "2", "--plain", "--out",
            "both.png",
        ],
        d,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let sheet = image::open(d.join("both.png")).expect("png").to_rgb8();
    assert_eq!(sheet.dimensions(), (2 * 160 + 4, 2 * 120 + 4));
    assert_eq!(
        sheet.get_pixel(170, 130),
        theirs.get_pixel(6, 6),
        "the second row's second image is Cycles' second image"
    );
    assert!(
        job["renderer"]["cycles"].get("threads").is_none(),
        "threads are the machine's"
    );
    // Resuming on fewer workers (another thread count per Blender) finds every image done.
    let out = generate(
        d,
        "cycles",
        "1",
        &["--renderer", "cycles", "--cycles-samples", "4"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("0 images rendered"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // Resuming with the ray caster's settings is refused for the Cycles folder.
    let out = generate(d, "cycles", "2", &[]);
    assert!(!out.status.success());

    // No Blender: one line naming the package, nothing written.
    let out = Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args([
            "generate",
            "--out",
            "none",
            "--images",
            "1",
            "--renderer",
            "cycles",
        ])
        .env("DETR_POSE_BLENDER", "/nonexistent/blender")
        .current_dir(d)
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let message = stderr(&out);
    assert!(
        message.contains("apt-get install blender") && message.contains("--renderer"),
        "{message}"
    );
    assert_eq!(message.trim().lines().count(), 1, "{message}");
    assert!(!d.join("none").exists());
    // A Blender that fails while rendering: its reason in one line, the job left to resume.
    let fake = d.join("fake-blender");
    std::fs::write(
        &fake,
        "#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'Blender 9.9'; exit 0; fi\necho 'DETR_POSE_ERROR: out of memory'\nexit 2\n",
    )
    .expect("write");
    std::fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755))
        .expect("chmod");
    let out = Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args([
            "generate",
            "--out",
            "failing",
            "--images",
            "1",
            "--width",
            "64",
            "--height",
            "48",
            "--renderer",
            "cycles",
        ])
        .env("DETR_POSE_BLENDER", &fake)
        .current_dir(d)
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let message = stderr(&out);
    assert!(message.contains("cycles: out of memory"), "{message}");
    assert_eq!(message.trim().lines().count(), 1, "{message}");
    assert!(!d.join("failing/annotations.json").exists());
    // Debian's Blender has no OpenImageDenoise: refused with the reason.
    let out = generate(
        d,
        "denoised",
        "2",
        &[
            "--renderer",
            "cycles",
            "--cycles-samples",
            "2",
            "--cycles-denoise",
        ],
    );
    if !out.status.success() {
        let message = stderr(&out);
        assert!(
            message.contains("OpenImageDenoise") && message.contains("--cycles-denoise"),
            "{message}"
        );
        assert!(
            !d.join("denoised").exists(),
            "refused before anything is written"
        );
    }
}
