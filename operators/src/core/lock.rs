//! Advisory locks on the directories a run writes (an output dataset, a training run): a second
//! writer fails at once with "in use by pid N" instead of deleting the first one's staging or
//! interleaving checkpoints with it.
//!
//! The lock is an exclusive `flock` on the file `DIR.lock` beside the directory, holding the
//! owner's pid; the operating system releases it when the owner exits, however it exits, so a
//! killed run leaves a lock file that the next run simply takes. The owner removes the file
//! when it is done.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use crate::core::error::{Error, Result};

/// An exclusive lock on a directory, held until dropped.
#[derive(Debug)]
pub struct DirLock {
    path: PathBuf,
    _file: File,
}

impl DirLock {
    /// Locks `dir` (which need not exist yet); `what` names it in the error (`output`,
    /// `training run`).
    pub fn acquire(dir: &Path, what: &str) -> Result<Self> {
        let path = lock_path(dir);
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        // A lock file removed by its owner between our open and our lock is not the lock any
        // more: take it again until the locked file is the one at the path.
        for _ in 0..8 {
            let mut file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(|e| Error::io(&path, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    let mut pid = String::new();
                    let _ = file.read_to_string(&mut pid);
                    let pid = if pid.trim().is_empty() { "?".to_string() } else { pid.trim().to_string() };
                    return Err(Error::Busy { dir: dir.to_path_buf(), what: what.to_string(), pid, lock: path });
                }
                Err(TryLockError::Error(e)) => return Err(Error::io(&path, e)),
            }
            let same = match (file.metadata(), std::fs::metadata(&path)) {
                (Ok(held), Ok(at_path)) => held.ino() == at_path.ino() && held.dev() == at_path.dev(),
                _ => false,
            };
            if !same {
                continue;
            }
            file.set_len(0).and_then(|()| write!(file, "{}", std::process::id())).and_then(|()| file.flush()).map_err(|e| Error::io(&path, e))?;
            return Ok(Self { path, _file: file });
        }
        Err(Error::Config(format!("{}: could not take the lock {} (it keeps being replaced)", dir.display(), path.display())))
    }
}

impl Drop for DirLock {
    fn drop(&mut self) {
        // Still locked here: a run that opens the file now finds it gone or fails to lock it.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// `DIR.lock`, beside `dir`.
pub fn lock_path(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_else(|| ".".into());
    name.push(".lock");
    dir.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_fails_with_the_owner_pid_and_the_released_lock_is_taken_again() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("nested/out");
        let first = DirLock::acquire(&out, "output").unwrap();
        let err = DirLock::acquire(&out, "output").unwrap_err();
        assert!(matches!(err, Error::Busy { .. }), "{err}");
        let err = err.to_string();
        assert!(err.contains(&format!("in use by pid {}", std::process::id())) && err.contains("out.lock"), "{err}");
        drop(first);
        assert!(!lock_path(&out).exists());
        let _again = DirLock::acquire(&out, "output").unwrap();
        // A lock file a killed owner left behind is no obstacle.
        let other = dir.path().join("left");
        std::fs::write(lock_path(&other), "12345").unwrap();
        let _taken = DirLock::acquire(&other, "output").unwrap();
        assert_eq!(std::fs::read_to_string(lock_path(&other)).unwrap(), std::process::id().to_string());
    }
}
