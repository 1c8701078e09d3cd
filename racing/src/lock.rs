//! One trainer per run folder: an exclusive OS file lock on `<run>/.lock`.
//!
//! [`RunLock::acquire`] opens (or creates) `<run>/.lock`, takes an exclusive advisory lock on it
//! without waiting (`flock` on Unix, `LockFileEx` on Windows, through `std::fs::File::try_lock`)
//! and writes its process id into it. A second trainer on the same folder finds the lock taken
//! and gets [`RacingError::Locked`] naming the holder's pid. The OS drops the lock when its
//! process exits, however it exits (a `kill -9` included), so a stale `.lock` file left by a
//! killed trainer holds no lock and the next trainer simply takes it over. The file itself is
//! never deleted: deleting it while another process waits on the same inode would let two
//! processes each hold "the" lock.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::RacingError;

/// Name of the lock file inside a run folder.
pub const LOCK_FILE: &str = ".lock";

/// An exclusive lock on a run folder, held until dropped (or the process ends).
#[derive(Debug)]
pub struct RunLock {
    file: File,
    path: PathBuf,
}

impl RunLock {
    /// Takes the lock of run folder `dir` (which must exist), or errors with
    /// [`RacingError::Locked`] if another process holds it.
    pub fn acquire(dir: &Path) -> Result<Self, RacingError> {
        let path = dir.join(LOCK_FILE);
        let io = |e: std::io::Error| RacingError::Io {
            path: path.clone(),
            message: e.to_string(),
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
                return Err(RacingError::Locked {
                    dir: dir.to_path_buf(),
                    holder: holder.trim().to_string(),
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        writeln!(file, "pid {}", std::process::id()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Closing the file releases the lock too; unlocking first makes it explicit.
        let _ = self.file.unlock();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two trainers on one `--out` interleaved their updates in `metrics.jsonl` and overwrote
    /// each other's `train.toml`: the second one must be refused while the first holds the lock,
    /// and the folder must be free again once the first is gone.
    #[test]
    fn second_trainer_on_a_run_folder_is_refused() {
        let dir = tempfile::tempdir().expect("temp dir");
        let first = RunLock::acquire(dir.path()).expect("first lock");
        let err = RunLock::acquire(dir.path()).expect_err("second lock must fail");
        let msg = err.to_string();
        assert!(
            msg.contains("in use") && msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        drop(first);
        let again = RunLock::acquire(dir.path()).expect("lock after release");
        assert!(again.path().exists());
    }
}
