//! A run folder's checkpoint set — weights, optimiser state and run state — committed as one unit.
//!
//! Each file is atomic on its own, but a kill or a full disk between the three used to leave weights
//! one epoch ahead of the state, and `--resume` went on from the mixture. Now a checkpoint is written
//! whole into its own folder, flushed to disk, and only then made current by one atomic rename:
//!
//! 1. `RUN/checkpoints/step-NNNNNNNN/` gets `last.safetensors`, `last.optim` and `state.json` (a
//!    leftover folder of the same step, from an attempt that died, is removed first); every file and
//!    the folder are fsynced;
//! 2. `RUN/commit.json` ([`Commit`]: the folder, the step and the epochs done) is written through a
//!    temporary name, fsynced and renamed into place: the commit point;
//! 3. the run folder's own `last.safetensors`, `last.optim` and `state.json` are replaced by hard
//!    links to the committed files (what users and scripts open), and older step folders are removed.
//!
//! A crash before 2 leaves the previous commit current (the new folder is ignored and later
//! removed); a crash during 3 leaves top-level names that may lag, which nothing reads back: resume
//! loads the set `commit.json` names ([`committed`]). Runs written before this layout have no
//! `commit.json` and resume from their top-level files.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// The commit pointer, in the run folder.
pub const COMMIT: &str = "commit.json";

/// The folder of the step folders, in the run folder.
pub const CHECKPOINTS: &str = "checkpoints";

/// The files of a checkpoint set, each in its step folder and linked at the top of the run folder.
pub const SET: [&str; 3] = [
    crate::trainer::files::LAST,
    crate::trainer::files::OPTIMIZER,
    crate::trainer::files::STATE,
];

/// What `commit.json` holds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Commit {
    /// The committed set's folder, relative to the run folder (`checkpoints/step-NNNNNNNN`).
    pub folder: String,
    /// Optimiser steps done at the commit.
    pub global_step: usize,
    /// Epochs fully done at the commit.
    pub epochs_done: usize,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Flushes a file or a folder (its entries) to disk.
fn sync(path: &Path) -> Result<(), TrainError> {
    fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

/// Writes a checkpoint set for `global_step` / `epochs_done`: `write(folder)` must create the files
/// of [`SET`] in `folder`; then the set is flushed, committed and published as the module describes.
pub fn commit_set(
    run: &Path,
    global_step: usize,
    epochs_done: usize,
    write: impl FnOnce(&Path) -> Result<(), TrainError>,
) -> Result<(), TrainError> {
    let relative = format!("{CHECKPOINTS}/step-{global_step:08}");
    let folder = run.join(&relative);
    if folder.exists() {
        fs::remove_dir_all(&folder).map_err(io(&folder))?;
    }
    fs::create_dir_all(&folder).map_err(io(&folder))?;
    write(&folder)?;
    for name in SET {
        let file = folder.join(name);
        if !file.is_file() {
            return Err(TrainError::RunFile {
                path: file,
                problem: "the checkpoint set was written without this file".to_string(),
            });
        }
        sync(&file)?;
    }
    sync(&folder)?;
    sync(&run.join(CHECKPOINTS))?;
    let commit = Commit {
        folder: relative,
        global_step,
        epochs_done,
    };
    let text = serde_json::to_string_pretty(&commit).expect("a commit serialises");
    let pointer = run.join(COMMIT);
    let tmp = detr_pose_fsio::temporary_path(&pointer);
    fs::write(&tmp, text).map_err(io(&tmp))?;
    sync(&tmp)?;
    fs::rename(&tmp, &pointer).map_err(io(&pointer))?;
    sync(run)?;
    publish(run, &folder)?;
    prune(run, &folder)
}

/// Points the run folder's own names at the committed files (hard links, each switched by a rename).
fn publish(run: &Path, folder: &Path) -> Result<(), TrainError> {
    for name in SET {
        let target = run.join(name);
        let tmp = detr_pose_fsio::temporary_path(&target);
        let _ = fs::remove_file(&tmp);
        let source = folder.join(name);
        // A file system without hard links gets a copy.
        fs::hard_link(&source, &tmp)
            .or_else(|_| fs::copy(&source, &tmp).map(|_| ()))
            .map_err(io(&tmp))?;
        fs::rename(&tmp, &target).map_err(io(&target))?;
    }
    Ok(())
}

/// Removes every step folder but `keep`.
fn prune(run: &Path, keep: &Path) -> Result<(), TrainError> {
    let dir = run.join(CHECKPOINTS);
    for entry in fs::read_dir(&dir).map_err(io(&dir))? {
        let path = entry.map_err(io(&dir))?.path();
        if path != keep && path.is_dir() {
            fs::remove_dir_all(&path).map_err(io(&path))?;
        }
    }
    Ok(())
}

/// The committed set: `commit.json` and the folder holding it, every file of [`SET`] present; `None`
/// for a run written before commits existed (no `commit.json`).
///
/// # Errors
/// [`TrainError::RunFile`] when `commit.json` does not parse or names a folder that lacks a file.
pub fn committed(run: &Path) -> Result<Option<(Commit, PathBuf)>, TrainError> {
    let pointer = run.join(COMMIT);
    if !pointer.exists() {
        return Ok(None);
    }
    let text = fs::read_to_string(&pointer).map_err(io(&pointer))?;
    let commit: Commit = serde_json::from_str(&text).map_err(|e| TrainError::RunFile {
        path: pointer.clone(),
        problem: e.to_string(),
    })?;
    let folder = run.join(&commit.folder);
    if let Some(missing) = SET.iter().map(|n| folder.join(n)).find(|f| !f.is_file()) {
        return Err(TrainError::RunFile {
            path: pointer,
            problem: format!("the committed set lacks {}", missing.display()),
        });
    }
    Ok(Some((commit, folder)))
}

/// Keeps the lines of `metrics.jsonl` that a resumed run stands on: whole lines (a torn last line,
/// from a crash while appending, is dropped) of epochs up to `epochs_done` (a line appended for an
/// epoch whose checkpoint never committed is dropped, the epoch being trained again), each epoch
/// once. Rewrites the file atomically when anything was dropped; returns how many lines were.
pub fn repair_metrics(path: &Path, epochs_done: usize) -> Result<usize, TrainError> {
    #[derive(Deserialize)]
    struct Epoch {
        epoch: usize,
    }
    if !path.exists() {
        return Ok(0);
    }
    let text = fs::read_to_string(path).map_err(io(path))?;
    let mut kept = String::new();
    let (mut dropped, mut next) = (0, 1);
    for line in text.split_inclusive('\n') {
        let whole = line.ends_with('\n');
        match serde_json::from_str::<Epoch>(line.trim_end()) {
            Ok(Epoch { epoch }) if whole && epoch == next && epoch <= epochs_done => {
                kept.push_str(line);
                next += 1;
            }
            _ => dropped += 1,
        }
    }
    if dropped > 0 {
        detr_pose_fsio::write_atomic(path, kept.as_bytes()).map_err(|e| io(&e.path)(e.source))?;
    }
    Ok(dropped)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_set(tag: &str) -> impl FnOnce(&Path) -> Result<(), TrainError> + '_ {
        move |folder: &Path| {
            for name in SET {
                fs::write(folder.join(name), format!("{tag} {name}")).expect("write");
            }
            Ok(())
        }
    }

    #[test]
    fn a_commit_publishes_its_set_and_removes_the_older_ones() {
        let dir = tempfile::tempdir().expect("tempdir");
        let run = dir.path();
        commit_set(run, 10, 1, write_set("first")).expect("commit");
        commit_set(run, 20, 2, write_set("second")).expect("commit");
        let (commit, folder) = committed(run).expect("reads").expect("a commit");
        assert_eq!(
            commit,
            Commit {
                folder: "checkpoints/step-00000020".into(),
                global_step: 20,
                epochs_done: 2
            }
        );
        for name in SET {
            let top = fs::read_to_string(run.join(name)).expect("published");
            assert_eq!(top, format!("second {name}"));
            assert_eq!(fs::read_to_string(folder.join(name)).expect("kept"), top);
        }
        let left: Vec<_> = fs::read_dir(run.join(CHECKPOINTS))
            .expect("dir")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(left, vec![std::ffi::OsString::from("step-00000020")]);
        assert!(!detr_pose_fsio::temporary_path(&run.join(COMMIT)).exists());
    }

    #[test]
    fn a_set_that_never_committed_leaves_the_previous_one_current() {
        let dir = tempfile::tempdir().expect("tempdir");
        let run = dir.path();
        commit_set(run, 10, 1, write_set("first")).expect("commit");
        // A write that dies half way: one file of the new set, then an error.
        let failed = commit_set(run, 20, 2, |folder: &Path| {
            fs::write(folder.join(SET[0]), "torn").expect("write");
            Err(TrainError::RunFile {
                path: folder.join(SET[1]),
                problem: "disk full".into(),
            })
        });
        assert!(failed.is_err());
        let (commit, folder) = committed(run).expect("reads").expect("a commit");
        assert_eq!(commit.global_step, 10);
        assert_eq!(
            fs::read_to_string(folder.join(SET[0])).expect("read"),
            format!("first {}", SET[0])
        );
        // The next commit of that step replaces the leftover folder.
        commit_set(run, 20, 2, write_set("again")).expect("commit");
        assert_eq!(
            committed(run)
                .expect("reads")
                .expect("commit")
                .0
                .global_step,
            20
        );
        // A set missing a file is never committed.
        let missing = commit_set(run, 30, 3, |folder: &Path| {
            fs::write(folder.join(SET[0]), "only one").expect("write");
            Ok(())
        });
        assert!(missing.unwrap_err().to_string().contains(SET[1]));
        assert_eq!(
            committed(run)
                .expect("reads")
                .expect("commit")
                .0
                .global_step,
            20
        );
        // A run from before commits: none.
        let old = tempfile::tempdir().expect("tempdir");
        assert_eq!(committed(old.path()).expect("reads"), None);
    }

    #[test]
    fn metrics_keep_whole_committed_epochs_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("metrics.jsonl");
        let line = |e: usize| format!("{{\"epoch\": {e}, \"loss\": 1.0}}\n");
        // Epochs 1, 2, 2 again (appended before a commit that never came, then redone), 3 torn.
        let text = format!(
            "{}{}{}{}{{\"epoch\": 3, \"lo",
            line(1),
            line(2),
            line(2),
            ""
        );
        fs::write(&path, &text).expect("write");
        assert_eq!(repair_metrics(&path, 2).expect("repairs"), 2);
        assert_eq!(
            fs::read_to_string(&path).expect("read"),
            format!("{}{}", line(1), line(2))
        );
        // Nothing to drop: untouched.
        assert_eq!(repair_metrics(&path, 2).expect("repairs"), 0);
        // An epoch past the commit is dropped.
        assert_eq!(repair_metrics(&path, 1).expect("repairs"), 1);
        assert_eq!(fs::read_to_string(&path).expect("read"), line(1));
        assert_eq!(
            repair_metrics(&dir.path().join("none"), 3).expect("no file"),
            0
        );
    }
}
