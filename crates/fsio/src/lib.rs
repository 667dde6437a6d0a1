//! Atomic file writes: every file detr-pose leaves behind (datasets, checkpoints, run state, reports,
//! detections) is written to a hidden sibling `.NAME.tmp` and renamed into place, so a reader, or a
//! job resumed after a crash, sees the old file or the new one and never a partial one. The file is
//! flushed to the disk before the rename and the folder after it, so a write that returned has
//! survived a power cut as well.
#![warn(missing_docs)]

use std::ffi::OsString;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// A failed atomic write: the file the failing operation touched and the operating system's error.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct WriteError {
    /// The temporary file (creating or writing it failed) or the destination (the rename failed).
    pub path: PathBuf,
    /// The error.
    #[source]
    pub source: io::Error,
}

/// Longest file name, bytes, that common file systems take (ext4, XFS, btrfs, APFS, NTFS: 255).
pub const NAME_MAX: usize = 255;

/// The temporary sibling [`write_atomic`] writes `path` through: `.NAME.tmp` in the same folder (a
/// rename is atomic within one file system only); for a name too long for that to fit in
/// [`NAME_MAX`] bytes, `.detr-pose-HASH.tmp`, HASH the 64-bit FNV-1a of the name in hex.
pub fn temporary_path(path: &Path) -> PathBuf {
    let file_name = path.file_name().unwrap_or_default();
    let mut name = OsString::from(".");
    if file_name.len() + ".".len() + ".tmp".len() <= NAME_MAX {
        name.push(file_name);
    } else {
        let hash = file_name
            .as_encoded_bytes()
            .iter()
            .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
                (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
            });
        name.push(format!("detr-pose-{hash:016x}"));
    }
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes `bytes` to `path` through [`temporary_path`] and a rename, creating the folder if needed.
/// On failure the temporary file is removed and `path` is as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let fail = |path: &Path| {
        let path = path.to_path_buf();
        move |source| WriteError { path, source }
    };
    if path.file_name().is_none() {
        return Err(WriteError {
            path: path.to_path_buf(),
            source: io::Error::new(io::ErrorKind::InvalidInput, "not a file path"),
        });
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(fail(parent))?;
    }
    let tmp = temporary_path(path);
    let written = fs::File::create(&tmp).and_then(|mut file| {
        file.write_all(bytes)?;
        file.sync_all()
    });
    if let Err(source) = written {
        let _ = fs::remove_file(&tmp);
        return Err(WriteError { path: tmp, source });
    }
    fs::rename(&tmp, path).map_err(|source| {
        let _ = fs::remove_file(&tmp);
        WriteError {
            path: path.to_path_buf(),
            source,
        }
    })?;
    sync_folder(path)
}

/// Flushes the folder holding `path` to the disk, so that a rename or a new entry in it survives a
/// power cut. Where the platform cannot open a folder for this (Windows), nothing is done.
pub fn sync_folder(path: &Path) -> Result<(), WriteError> {
    let parent = match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(parent) => parent,
        None => Path::new("."),
    };
    if cfg!(unix) {
        fs::File::open(parent)
            .and_then(|folder| folder.sync_all())
            .map_err(|source| WriteError {
                path: parent.to_path_buf(),
                source,
            })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("sub/out.json");
        write_atomic(&path, b"first").expect("written");
        write_atomic(&path, b"second").expect("rewritten");
        assert_eq!(fs::read(&path).expect("read"), b"second");
        assert_eq!(temporary_path(&path), dir.path().join("sub/.out.json.tmp"));
        assert!(!temporary_path(&path).exists());
    }

    #[test]
    fn a_name_of_251_bytes_is_written_through_a_short_temporary() {
        let dir = tempfile::tempdir().expect("tempdir");
        for length in [250, 251, NAME_MAX] {
            let path = dir.path().join("n".repeat(length));
            let tmp = temporary_path(&path);
            let tmp_name = tmp.file_name().expect("name").len();
            assert!(
                tmp_name <= NAME_MAX,
                "{length}: temporary of {tmp_name} bytes"
            );
            assert_eq!(tmp.parent(), path.parent());
            write_atomic(&path, b"kept").expect("a legal name is written");
            assert_eq!(fs::read(&path).expect("read"), b"kept");
            assert!(!tmp.exists());
        }
        // Up to 250 bytes the temporary keeps the readable `.NAME.tmp` form; two long names get two
        // temporaries.
        let short = dir.path().join("s".repeat(250));
        assert_eq!(temporary_path(&short).file_name().expect("name").len(), 255);
        let a = temporary_path(&dir.path().join("a".repeat(252)));
        let b = temporary_path(&dir.path().join("b".repeat(252)));
        assert_ne!(a, b);
    }

    #[test]
    fn a_failed_rename_keeps_the_old_state_and_names_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        // A folder where the file should go: the rename fails.
        let path = dir.path().join("taken");
        fs::create_dir_all(path.join("inside")).expect("folder");
        let err = write_atomic(&path, b"bytes").expect_err("cannot replace a folder");
        assert_eq!(err.path, path);
        assert!(err.to_string().starts_with(&path.display().to_string()));
        assert!(path.join("inside").is_dir());
        assert!(!temporary_path(&path).exists());
        assert!(write_atomic(Path::new("/"), b"x").is_err());
    }
}
