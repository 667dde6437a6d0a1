//! Fault injection: `generate` and `train` killed with SIGKILL at seeded random moments, then run
//! again until they finish, end with the same files as a run that was never interrupted (the
//! dataset byte for byte; the training's last and best weights byte for byte and its per-epoch
//! losses), and leave no temporary files behind. A kill can land anywhere: mid-image, mid-write, mid-epoch, in
//! the checkpoint commit. 12 kills of `generate` and 10 of `train`, bounded in time (the small
//! images and the `tiny` model take about a second per uninterrupted run).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;
use common::{detr_pose, small_datasets, small_generate_args, strs, tiny_train};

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

/// How many kills, at which delays (milliseconds after the start), drawn from which schedule.
struct Kills {
    count: usize,
    delay_ms: (u64, u64),
    schedule: Schedule,
}

/// Runs `args(resuming)` in `dir` and kills it `kills.count` times, each after a delay drawn from
/// the schedule, then lets it finish. `resuming()` says whether the folder holds work to resume
/// (it picks the arguments and is counted: at least 4 kills must hit a resumed run, or the schedule
/// tests little). A run that finishes before its kill is checked with `same_as_whole`, its folder
/// removed, and the count goes on from scratch; the last run must succeed and pass it too.
fn kill_and_resume(
    dir: &Path,
    folder: &Path,
    mut kills: Kills,
    args: impl Fn(bool) -> Vec<String>,
    resuming: impl Fn() -> bool,
    same_as_whole: impl Fn(),
) {
    let (mut done, mut into_a_resume) = (0, 0);
    while done < kills.count {
        let (lo, hi) = kills.delay_ms;
        let ms = kills.schedule.delay_ms(lo, hi);
        let resume = resuming();
        into_a_resume += usize::from(resume);
        if run_and_kill(&strs(&args(resume)), dir, ms) {
            // It finished before the kill: check what the kills so far led to, and start over.
            same_as_whole();
            std::fs::remove_dir_all(folder).expect("removed");
            continue;
        }
        done += 1;
    }
    assert!(
        into_a_resume >= 4,
        "only {into_a_resume} kills hit a resumed run"
    );
    let last = detr_pose(&strs(&args(resuming())), dir);
    assert!(last.status.success(), "{last:?}");
    same_as_whole();
}

#[test]
fn generate_killed_twelve_times_gives_the_uninterrupted_dataset() {
    let dir = tempfile::tempdir().expect("tempdir");
    let whole = detr_pose(&small_generate_args("whole"), dir.path());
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
    let args = |_resuming: bool| {
        small_generate_args("killed")
            .into_iter()
            .map(String::from)
            .collect()
    };
    let resuming = || killed.join("records").is_dir();
    let kills = Kills {
        count: 12,
        delay_ms: (15, 250),
        schedule: Schedule(0x5eed_0001),
    };
    kill_and_resume(dir.path(), &killed, kills, args, resuming, same_as_whole);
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
    small_datasets(dir.path(), &["--threads", "1"]);
    let train = |out: &str, resume: bool| {
        let mut a = tiny_train("train", "val", out, &["--epochs", "10", "--seed", "4"]);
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
    let kills = Kills {
        count: 10,
        delay_ms: (40, 900),
        schedule: Schedule(0x5eed_0002),
    };
    kill_and_resume(
        dir.path(),
        &killed,
        kills,
        |resume| train("killed", resume),
        started,
        same_as_whole,
    );
}
