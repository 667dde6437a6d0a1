//! `detr-pose train`'s run folder under stress, as the real binary: SIGTERM (systemd, docker,
//! `timeout`) and SIGINT (Ctrl-C) mid-run write a checkpoint and exit 143 / 130, never 0, and the
//! run resumes to the end; a second writer in a folder in use is refused with the holder's pid.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Output, Stdio};

mod common;
use common::{detr_pose, small_datasets, tiny_train};

fn assert_success(output: &Output) {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// 8 training and 4 validation images of 160x120.
fn datasets(dir: &Path) {
    small_datasets(dir, &["--objects", "3", "--threads", "2"]);
}

/// The tiny run of these tests into `out` (batch 2, short side 64), then `extra`.
fn train_args<'a>(out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = tiny_train(
        "train",
        "val",
        out,
        &["--batch-size", "2", "--short-side", "64"],
    );
    args.extend(extra);
    args
}

/// Starts a long run in `out`, sends `signal` once its first epoch has ended (its progress line on
/// stderr), and returns the exit code and stderr.
fn stopped_by(dir: &Path, out: &str, signal: &str) -> (Option<i32>, String) {
    stopped_by_after(dir, out, signal, |_| {})
}

/// [`stopped_by`], running `meanwhile(pid)` after the first epoch, before the signal.
fn stopped_by_after(
    dir: &Path,
    out: &str,
    signal: &str,
    meanwhile: impl FnOnce(u32),
) -> (Option<i32>, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_detr-pose"))
        .args(train_args(out, &["--epochs", "200"]))
        .current_dir(dir)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("the binary runs");
    let mut stderr = BufReader::new(child.stderr.take().expect("piped"));
    let mut seen = String::new();
    let mut line = String::new();
    while stderr.read_line(&mut line).expect("stderr reads") > 0 {
        seen.push_str(&line);
        if line.starts_with("epoch   1") {
            break;
        }
        line.clear();
    }
    assert!(seen.contains("epoch   1"), "no epoch ended: {seen}");
    meanwhile(child.id());
    let killed = Command::new("kill")
        .args([signal, &child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(killed.success());
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut rest).expect("stderr reads");
    seen.push_str(&rest);
    let status = child.wait().expect("the run ends");
    (status.code(), seen)
}

#[test]
fn sigterm_and_sigint_checkpoint_exit_non_zero_and_resume() {
    let dir = tempfile::tempdir().expect("tempdir");
    datasets(dir.path());
    for (signal, code, name) in [("-TERM", 143, "SIGTERM"), ("-INT", 130, "SIGINT")] {
        let out = format!("run{code}");
        let (status, stderr) = stopped_by(dir.path(), &out, signal);
        assert_eq!(status, Some(code), "{signal}: {stderr}");
        assert!(
            stderr.contains(&format!("stopped by {name}")) && stderr.contains("--resume"),
            "{stderr}"
        );
        let run = dir.path().join(&out);
        let state: serde_json::Value = serde_json::from_slice(
            &std::fs::read(run.join("state.json")).expect("a checkpoint was written"),
        )
        .expect("state.json");
        let done = state["epochs_done"].as_u64().expect("epochs_done");
        assert!(done >= 1, "{state}");
        assert!(run.join("last.safetensors").exists());
        // The run resumes to the end of a shorter schedule: the epochs it still lacks.
        let epochs = (done + 1).to_string();
        let args = train_args(&out, &["--resume", "--epochs", &epochs]);
        let resumed = detr_pose(&args, dir.path());
        assert_success(&resumed);
        let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics");
        assert_eq!(metrics.lines().count() as u64, done + 1, "{metrics}");
    }
}

#[test]
fn a_second_writer_is_refused_while_a_run_trains() {
    let dir = tempfile::tempdir().expect("tempdir");
    datasets(dir.path());
    let (status, stderr) = stopped_by_after(dir.path(), "run", "-TERM", |pid| {
        for extra in [vec!["--resume"], vec!["--seed", "7"]] {
            let mut args = train_args("run", &["--epochs", "3"]);
            args.extend(extra.iter().copied());
            let second = detr_pose(&args, dir.path());
            assert!(!second.status.success(), "a second writer ran");
            let message = String::from_utf8_lossy(&second.stderr);
            assert!(
                message.contains("in use by another training")
                    && message.contains(&pid.to_string()),
                "{message}"
            );
        }
    });
    assert_eq!(status, Some(143), "{stderr}");
    // Once the first has stopped, the folder is free: the run resumes.
    let args = train_args("run", &["--resume", "--epochs", "2"]);
    assert_success(&detr_pose(&args, dir.path()));
}

/// One command starts and resumes a run: `--resume` with the flags the run was started with
/// (`--queries` included) goes on; a `--queries` the run does not have is refused, naming the run's
/// config, before anything is written.
#[test]
fn resume_takes_the_starting_flags_and_refuses_another_query_count() {
    let dir = tempfile::tempdir().expect("tempdir");
    datasets(dir.path());
    let started = detr_pose(
        &train_args("run", &["--epochs", "1", "--queries", "6"]),
        dir.path(),
    );
    assert_success(&started);
    let metrics = dir.path().join("run/metrics.jsonl");
    let lines = || {
        std::fs::read_to_string(&metrics)
            .expect("metrics")
            .lines()
            .count()
    };
    assert_eq!(lines(), 1);
    let other = detr_pose(
        &train_args("run", &["--epochs", "2", "--queries", "7", "--resume"]),
        dir.path(),
    );
    assert!(!other.status.success(), "another query count resumed");
    let message = String::from_utf8_lossy(&other.stderr);
    assert!(
        message.contains("config.json") && message.contains("6 queries"),
        "{message}"
    );
    assert_eq!(lines(), 1, "nothing trained");
    let same = detr_pose(
        &train_args("run", &["--epochs", "2", "--queries", "6", "--resume"]),
        dir.path(),
    );
    assert_success(&same);
    assert_eq!(lines(), 2);
}
