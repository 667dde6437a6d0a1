//! One writer per run folder: an advisory lock on `RUN/lock` (the operating system's file lock, so a
//! killed holder never leaves a stale one) held for the whole of a `train` call, fresh or resumed. A
//! second writer is refused with the holder's process id, which the holder writes into the file.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

use crate::error::TrainError;

/// Name of the lock file in the run folder.
pub const LOCK: &str = "lock";

/// The held lock; released when dropped (or when the process ends, however it ends).
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

impl RunLock {
    /// Takes the lock of the run folder `run` (which must exist), or names who holds it.
    ///
    /// # Errors
    /// [`TrainError::RunLocked`] when another process holds it; [`TrainError::Io`] when the file
    /// cannot be opened, locked or written.
    pub fn acquire(run: &Path) -> Result<Self, TrainError> {
        let path = run.join(LOCK);
        let io = |source| TrainError::Io {
            path: path.clone(),
            source,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                return Err(TrainError::RunLocked {
                    path: run.to_path_buf(),
                    holder: holder.trim().to_string(),
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_until_the_first_lets_go() {
        let dir = tempfile::tempdir().expect("tempdir");
        let first = RunLock::acquire(dir.path()).expect("the first writer locks");
        let holder = std::fs::read_to_string(dir.path().join(LOCK)).expect("lock file");
        assert_eq!(holder.trim(), std::process::id().to_string());
        // A second open file description conflicts like another process would.
        match RunLock::acquire(dir.path()) {
            Err(TrainError::RunLocked { holder, .. }) => {
                assert_eq!(holder, std::process::id().to_string());
            }
            other => panic!("a second writer got {other:?}"),
        }
        drop(first);
        RunLock::acquire(dir.path()).expect("free again once the first is dropped");
    }
}
