//! The advisory lock on an output directory: one writer at a time, and a second one told
//! which process holds it.
//!
//! The lock is an exclusive `flock` on `DIR/.swslam.lock`, a file that holds the holder's
//! PID. The kernel releases the lock when its holder exits, however it exits, so a killed
//! run never leaves the directory locked. The file is removed when the lock is released,
//! so a finished run leaves nothing behind; since another process may have opened the file
//! just before it was removed, a process that wins the lock checks that the path still
//! names the file it locked, and starts over if not.

use crate::error::{Error, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read as _, Seek as _, Write as _};
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};

/// The name of the lock file inside an output directory.
pub const LOCK_FILE: &str = ".swslam.lock";

/// An exclusive hold on an output directory, released (and its file removed) on drop.
#[derive(Debug)]
pub struct DirLock {
    file: File,
    path: PathBuf,
}

impl DirLock {
    /// Takes the lock on `dir` (which must exist) without waiting: if another process
    /// holds it, [`Error::Busy`] names that process.
    pub fn acquire(dir: &Path) -> Result<Self> {
        let path = dir.join(LOCK_FILE);
        let err = |source| Error::Write {
            path: path.clone(),
            source,
        };
        loop {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(err)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    return Err(Error::Busy {
                        dir: dir.to_path_buf(),
                        holder: holder(&mut file),
                    })
                }
                Err(TryLockError::Error(source)) => return Err(err(source)),
            }
            // The holder before us may have removed the file after we opened it: then we
            // locked a file no one else can find, and must lock the one at `path`.
            let ours = file.metadata().map_err(err)?;
            match std::fs::metadata(&path) {
                Ok(now) if now.dev() == ours.dev() && now.ino() == ours.ino() => {}
                _ => continue,
            }
            let lock = Self { file, path };
            // On failure (a full disk), dropping `lock` removes the file again.
            let mut file = &lock.file;
            file.set_len(0)
                .and_then(|()| file.write_all(std::process::id().to_string().as_bytes()))
                .and_then(|()| file.flush())
                .map_err(|source| Error::Write {
                    path: lock.path.clone(),
                    source,
                })?;
            return Ok(lock);
        }
    }

    /// The lock file, for cleanup on a signal.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for DirLock {
    /// Removes the lock file while still holding the lock, then releases it.
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

/// "PID N" from a lock file held by another process. The holder writes its PID just after
/// taking the lock, so an empty file is read again a few times before giving up.
fn holder(file: &mut File) -> String {
    for attempt in 0..20 {
        let mut text = String::new();
        if file.rewind().is_ok() && file.read_to_string(&mut text).is_ok() {
            if let Ok(pid) = text.trim().parse::<u32>() {
                return format!("PID {pid}");
            }
        }
        if attempt + 1 < 20 {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }
    "another process (its PID is not recorded)".into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_with_the_holders_pid_and_released_without_a_trace() {
        let dir = tempfile::tempdir().unwrap();
        let first = DirLock::acquire(dir.path()).unwrap();
        // flock locks belong to open files: a second open in this process conflicts too.
        match DirLock::acquire(dir.path()) {
            Err(Error::Busy { holder, .. }) => {
                assert_eq!(holder, format!("PID {}", std::process::id()))
            }
            other => panic!("expected Busy, got {other:?}"),
        }
        drop(first);
        assert!(!dir.path().join(LOCK_FILE).exists());
        let again = DirLock::acquire(dir.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(again.path()).unwrap(),
            std::process::id().to_string()
        );
    }

    #[test]
    fn a_stale_lock_file_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        // Left by a killed run: the file exists, but no process holds its lock.
        std::fs::write(dir.path().join(LOCK_FILE), "4194304").unwrap();
        let lock = DirLock::acquire(dir.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(lock.path()).unwrap(),
            std::process::id().to_string()
        );
    }
}
