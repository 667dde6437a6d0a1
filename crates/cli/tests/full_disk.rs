//! A full disk, for real: `generate` and `train` write into a small tmpfs until it is full. Each
//! must stop with one clear error naming the file and the cause (exit non-zero), and leave a
//! folder that, once there is room again, finishes into exactly what an uninterrupted run makes.
//! Mounting needs root (CAP_SYS_ADMIN); elsewhere the tests say so and pass without checking.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn detr_pose(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the binary runs")
}

/// A tmpfs mounted on a folder, unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    /// Mounts `size` (as `mount -o size=`, e.g. `800k`) on `at`; `None` where mounting is not
    /// allowed.
    fn mount(at: &Path, size: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(at).expect("mount point");
        let status = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .ok()?;
        status.status.success().then(|| Tmpfs(at.to_path_buf()))
    }

    /// Gives the file system `size` (the files stay).
    fn grow(&self, size: &str) {
        let out = Command::new("mount")
            .args(["-o", &format!("remount,size={size}")])
            .arg(&self.0)
            .output()
            .expect("mount runs");
        assert!(out.status.success(), "{out:?}");
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).output();
    }
}

/// The last line of stderr, which must be the error.
fn error_line(output: &Output) -> String {
    assert!(!output.status.success(), "expected a failure: {output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    let line = stderr.trim().lines().last().unwrap_or_default().to_string();
    assert!(line.starts_with("error: "), "{stderr}");
    line
}

/// `args` as `&str`s.
fn strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

fn same_files(a: &Path, b: &Path, names: &[&str]) {
    for name in names {
        assert!(
            std::fs::read(a.join(name)).expect("file")
                == std::fs::read(b.join(name)).expect("file"),
            "{name} differs"
        );
    }
}

const GENERATE: [&str; 12] = [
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
];

#[test]
fn generate_on_a_full_disk_fails_clearly_and_resumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let disk = dir.path().join("disk");
    // The dataset takes about 1.8 MB.
    let Some(tmpfs) = Tmpfs::mount(&disk, "600k") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    };
    let args = |out: &Path| {
        let mut a: Vec<String> = GENERATE.iter().map(|s| s.to_string()).collect();
        a.extend(["2".into(), "--out".into(), out.display().to_string()]);
        a
    };
    let whole = dir.path().join("whole");
    assert!(detr_pose(&strs(&args(&whole)), dir.path()).status.success());
    let data = disk.join("data");
    let line = error_line(&detr_pose(&strs(&args(&data)), dir.path()));
    assert!(
        line.contains("No space left on device") && line.contains(&disk.display().to_string()),
        "{line}"
    );
    tmpfs.grow("8m");
    let resumed = detr_pose(&strs(&args(&data)), dir.path());
    assert!(resumed.status.success(), "{resumed:?}");
    let stdout = String::from_utf8_lossy(&resumed.stdout);
    assert!(
        !stdout.contains(" 0 resumed"),
        "the first run's images are kept: {stdout}"
    );
    same_files(
        &whole,
        &data,
        &[
            "annotations.json",
            "images/000000.png",
            "images/000023.png",
            "depth/000023.png",
        ],
    );
}

#[test]
fn train_on_a_full_disk_fails_clearly_and_resumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (name, images, seed) in [("train", "8", "1"), ("val", "4", "2")] {
        let out = detr_pose(
            &[
                "generate",
                "--out",
                name,
                "--images",
                images,
                "--width",
                "160",
                "--height",
                "120",
                "--seed",
                seed,
                "--threads",
                "1",
            ],
            dir.path(),
        );
        assert!(out.status.success(), "{out:?}");
    }
    let disk = dir.path().join("disk");
    // A committed set of the tiny model takes about 4.1 MB, the best weights 1.4 MB: the first
    // epoch commits, the second cannot.
    let Some(tmpfs) = Tmpfs::mount(&disk, "7m") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    };
    let run = disk.join("run");
    let run_str = run.display().to_string();
    let train = |out: &str, resume: bool| {
        let mut a = vec![
            "train",
            "--train",
            "train",
            "--val",
            "val",
            "--model",
            "tiny",
            "--workers",
            "1",
            "--epochs",
            "3",
            "--seed",
            "4",
            "--out",
            out,
        ];
        if resume {
            a.push("--resume");
        }
        detr_pose(&a, dir.path())
    };
    assert!(train("whole", false).status.success());
    let line = error_line(&train(&run_str, false));
    assert!(
        line.contains("No space left on device") && line.contains(&run_str),
        "{line}"
    );
    assert!(
        run.join("commit.json").exists(),
        "the first epoch was committed"
    );
    tmpfs.grow("64m");
    let resumed = train(&run_str, true);
    assert!(resumed.status.success(), "{resumed:?}");
    same_files(
        &dir.path().join("whole"),
        &run,
        &["last.safetensors", "best.safetensors"],
    );
}
