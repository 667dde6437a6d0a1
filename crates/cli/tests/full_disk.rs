//! A full disk, for real: `generate` and `train` write into a small tmpfs until it is full. Each
//! must stop with one clear error naming the file and the cause (exit non-zero), and leave a
//! folder that, once there is room again, finishes into exactly what an uninterrupted run makes.
//! Mounting needs root (CAP_SYS_ADMIN); elsewhere the tests say so and pass without checking.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::{detr_pose, small_datasets, small_generate_args, tiny_train};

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

fn same_files(a: &Path, b: &Path, names: &[&str]) {
    for name in names {
        assert!(
            std::fs::read(a.join(name)).expect("file")
                == std::fs::read(b.join(name)).expect("file"),
            "{name} differs"
        );
    }
}

#[test]
fn generate_on_a_full_disk_fails_clearly_and_resumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let disk = dir.path().join("disk");
    // The dataset takes about 1.8 MB.
    let Some(tmpfs) = Tmpfs::mount(&disk, "600k") else {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    };
    let whole = dir.path().join("whole");
    let (whole_str, data) = (whole.display().to_string(), disk.join("data"));
    let data_str = data.display().to_string();
    assert!(
        detr_pose(&small_generate_args(&whole_str), dir.path())
            .status
            .success()
    );
    let line = error_line(&detr_pose(&small_generate_args(&data_str), dir.path()));
    assert!(
        line.contains("No space left on device") && line.contains(&disk.display().to_string()),
        "{line}"
    );
    tmpfs.grow("8m");
    let resumed = detr_pose(&small_generate_args(&data_str), dir.path());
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
    small_datasets(dir.path(), &["--threads", "1"]);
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
        let mut a = tiny_train("train", "val", out, &["--epochs", "3", "--seed", "4"]);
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
