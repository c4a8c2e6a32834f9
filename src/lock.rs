//! Advisory locks on output folders and databases, so that two runs never write the same files.
//!
//! A lock is an OS file lock (`flock`) on a small file beside what it guards: `OUT/.endosfm-lock`
//! for an output folder, `DB.endosfm-lock` for a database. The kernel releases it when the process
//! ends, however it ends (a kill included), so a stale lock cannot block a later run; the file
//! itself stays, holding the process id of its last owner for the message a second run prints.
//! Writers take the lock exclusively and fail at once when it is held; readers (`map` reading a
//! database) share it with other readers. A separate file rather than the database itself,
//! because SQLite's own POSIX locks on that file must not be disturbed (on NFS, `flock` is
//! emulated with POSIX locks).

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// A held lock; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct Lock {
    _file: File,
}

/// How a lock is held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Writers: nobody else may hold the lock.
    Exclusive,
    /// Readers: other readers may hold it too, writers may not.
    Shared,
}

/// The lock file of an output folder.
pub fn folder_lock_path(dir: &Path) -> PathBuf {
    dir.join(".endosfm-lock")
}

/// The lock file of a database (or any other file).
pub fn file_lock_path(file: &Path) -> PathBuf {
    let mut name = file.as_os_str().to_owned();
    name.push(".endosfm-lock");
    PathBuf::from(name)
}

/// The owner a second run is in conflict with (the pid is best-effort: the file may be empty
/// while its owner is writing it).
#[derive(Debug, thiserror::Error)]
#[error("{} is in use by {}; wait for it to finish or use another output", what.display(), owner.as_deref().map_or("another process".to_string(), |pid| format!("process {pid}")))]
pub struct InUse {
    /// The guarded folder or file.
    pub what: PathBuf,
    /// The owner's process id, as it wrote it.
    pub owner: Option<String>,
}

impl Lock {
    /// Takes the lock guarding `what` (its lock file is `lock_file`), without waiting.
    pub fn acquire(what: &Path, lock_file: &Path, access: Access) -> anyhow::Result<Lock> {
        use anyhow::Context;
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(lock_file)
            .with_context(|| format!("opening the lock file {}", lock_file.display()))?;
        let taken = match access {
            Access::Exclusive => file.try_lock(),
            Access::Shared => file.try_lock_shared(),
        };
        match taken {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let owner = text.split_whitespace().next().map(str::to_string);
                return Err(InUse {
                    what: what.to_path_buf(),
                    owner,
                }
                .into());
            }
            Err(TryLockError::Error(e)) => {
                return Err(
                    anyhow::Error::new(e).context(format!("locking {}", lock_file.display()))
                );
            }
        }
        if access == Access::Exclusive {
            // Who holds it, for the message of a run that finds it taken.
            let _ = file.set_len(0);
            let _ = file.rewind();
            let _ = writeln!(file, "{}", std::process::id());
        }
        Ok(Lock { _file: file })
    }

    /// Locks an output folder (created when missing) for writing.
    pub fn folder(dir: &Path) -> anyhow::Result<Lock> {
        use anyhow::Context;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        Self::acquire(dir, &folder_lock_path(dir), Access::Exclusive)
    }

    /// Locks a database for writing or reading. Its folder must exist.
    pub fn database(db: &Path, access: Access) -> anyhow::Result<Lock> {
        Self::acquire(db, &file_lock_path(db), access)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_exclusive_lock_fails_and_names_the_owner() {
        let dir = tempfile::tempdir().unwrap();
        let first = Lock::folder(dir.path()).unwrap();
        let err = Lock::folder(dir.path()).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains(&format!("process {}", std::process::id())),
            "{msg}"
        );
        drop(first);
        Lock::folder(dir.path()).expect("free again once dropped");
    }

    #[test]
    fn readers_share_and_exclude_writers() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("database.db");
        let a = Lock::database(&db, Access::Shared).unwrap();
        let b = Lock::database(&db, Access::Shared).unwrap();
        assert!(Lock::database(&db, Access::Exclusive).is_err());
        drop((a, b));
        let w = Lock::database(&db, Access::Exclusive).unwrap();
        assert!(Lock::database(&db, Access::Shared).is_err());
        drop(w);
    }
}
