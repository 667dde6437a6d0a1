//! Fault injection: `generate` and `train` killed with SIGKILL at seeded random moments, then run
//! again until they finish, end with the same files as a run that was never interrupted (the
//! dataset byte for byte; the training's last and best weights byte for byte and its per-epoch
//! losses), and
//! leave no temporary files behind. A kill can land anywhere: mid-image, mid-write, mid-epoch, in
//! the checkpoint commit. 12 kills of `generate` and 10 of `train`, bounded in time (the small
//! images and the `tiny` model take about a second per uninterrupted run).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

fn detr_pose(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the binary runs")
}

/// A small deterministic generator for the kill schedule (xorshift64*).
struct Schedule(u64);

impl Schedule {
    /// A delay in `lo..hi` milliseconds.
    fn delay_ms(&mut self, lo: u64, hi: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        lo + self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) % (hi - lo)
    }
}

/// Starts `args` in `dir`, kills it with SIGKILL after `ms` milliseconds (if it is still running)
/// and reaps it. Returns whether it had finished on its own.
fn run_and_kill(args: &[&str], dir: &Path, ms: u64) -> bool {
    let mut child = Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the binary starts");
    std::thread::sleep(Duration::from_millis(ms));
    let finished = child.try_wait().expect("status").is_some();
    if !finished {
        child.kill().expect("SIGKILL");
    }
    child.wait().expect("reaped");
    finished
}

/// Every file under `root` (hidden ones included) by relative path, with its bytes.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).expect("readable") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let bytes = std::fs::read(&path).expect("readable");
                files.insert(
                    path.strip_prefix(root).expect("inside").to_path_buf(),
                    bytes,
                );
            }
        }
    }
    files
}

fn temporaries(files: &BTreeMap<PathBuf, Vec<u8>>) -> Vec<&PathBuf> {
    files
        .keys()
        .filter(|p| p.to_string_lossy().ends_with(".tmp"))
        .collect()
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

/// `generate`'s arguments writing to `out`.
fn generate_args(out: &str) -> Vec<&str> {
    let mut args = GENERATE.to_vec();
    args.extend(["2", "--out", out]);
    args
}

/// `args` as `&str`s.
fn strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

#[test]
fn generate_killed_twelve_times_gives_the_uninterrupted_dataset() {
    let dir = tempfile::tempdir().expect("tempdir");
    let whole = detr_pose(&generate_args("whole"), dir.path());
    assert!(whole.status.success(), "{whole:?}");
    let a = tree(&dir.path().join("whole"));
    let killed = dir.path().join("killed");
    let same_as_whole = || {
        let b = tree(&killed);
        assert!(
            temporaries(&b).is_empty(),
            "left behind: {:?}",
            temporaries(&b)
        );
        assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
        for (path, bytes) in &a {
            assert!(
                bytes == &b[path],
                "{} differs after the kills",
                path.display()
            );
        }
    };
    let mut schedule = Schedule(0x5eed_0001);
    let (mut kills, mut into_a_resume) = (0, 0);
    while kills < 12 {
        let ms = schedule.delay_ms(15, 250);
        into_a_resume += usize::from(killed.join("records").is_dir());
        if run_and_kill(&generate_args("killed"), dir.path(), ms) {
            // It finished before the kill: check what the kills so far led to, and start over.
            same_as_whole();
            std::fs::remove_dir_all(&killed).expect("removed");
            continue;
        }
        kills += 1;
    }
    // Some kills must hit a run that was itself resuming, or the schedule tests little.
    assert!(
        into_a_resume >= 4,
        "only {into_a_resume} kills hit a resumed run"
    );
    let last = detr_pose(&generate_args("killed"), dir.path());
    assert!(last.status.success(), "{last:?}");
    same_as_whole();
}

/// Each epoch's loss terms from metrics.jsonl (the timing fields left out).
fn losses(run: &Path) -> Vec<BTreeMap<String, f64>> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|line| {
            let value: serde_json::Value = serde_json::from_str(line).expect("a whole line");
            value
                .as_object()
                .expect("object")
                .iter()
                .filter(|(k, _)| k.contains("loss") || k.as_str() == "epoch")
                .map(|(k, v)| (k.clone(), v.as_f64().expect("number")))
                .collect()
        })
        .collect()
}

#[test]
fn train_killed_ten_times_resumes_to_the_uninterrupted_weights() {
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
            "10",
            "--seed",
            "4",
            "--out",
            out,
        ];
        if resume {
            a.push("--resume");
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let whole = detr_pose(&strs(&train("whole", false)), dir.path());
    assert!(whole.status.success(), "{whole:?}");
    let killed = dir.path().join("killed");
    // Resume once a set has been committed; before that, start again.
    let started = || killed.join("state.json").exists() || killed.join("commit.json").exists();
    let whole = dir.path().join("whole");
    let same_as_whole = || {
        // The weights byte for byte: a resume that restored the optimizer's moments or the data
        // order wrongly would change them. (last.optim and state.json name the parameters by
        // burn's per-process random ids, so their bytes differ between any two processes.)
        for file in ["last.safetensors", "best.safetensors"] {
            let (a, b) = (whole.join(file), killed.join(file));
            assert!(
                std::fs::read(a).expect("file") == std::fs::read(b).expect("file"),
                "{file} differs after the kills"
            );
        }
        assert_eq!(losses(&whole), losses(&killed), "metrics.jsonl");
        let files = tree(&killed);
        assert!(
            temporaries(&files).is_empty(),
            "left behind: {:?}",
            temporaries(&files)
        );
    };
    let mut schedule = Schedule(0x5eed_0002);
    let (mut kills, mut into_a_resume) = (0, 0);
    while kills < 10 {
        let ms = schedule.delay_ms(40, 900);
        let resume = started();
        into_a_resume += usize::from(resume);
        if run_and_kill(&strs(&train("killed", resume)), dir.path(), ms) {
            same_as_whole();
            std::fs::remove_dir_all(&killed).expect("removed");
            continue;
        }
        kills += 1;
    }
    assert!(
        into_a_resume >= 4,
        "only {into_a_resume} kills hit a resumed run"
    );
    let last = detr_pose(&strs(&train("killed", started())), dir.path());
    assert!(last.status.success(), "{last:?}");
    same_as_whole();
}
