//! One server per database: `nursebot serve` holds an exclusive lock on `<database>.lock` (an OS
//! file lock, released by the kernel when the process ends, however it ends) for its whole
//! lifetime, with its PID written inside. A second server on the same database finds the lock
//! taken and refuses to start, naming the first one's PID and the path: two servers on one
//! database would each believe they drive the robot, and the second would mark the first one's
//! live transfer interrupted at its start-up recovery.
//!
//! The file itself stays after the server stops (removing it would race with a server that has
//! just opened it); only the lock counts, so a stale PID in it after a crash is harmless.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Why the database lock could not be taken.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DbLockError {
    /// Another process holds the lock: another server runs on this database.
    #[error(
        "the database {db} is in use by another nursebot server ({holder}; lock file {lock}): \
         stop that server first, or give this one its own --db"
    )]
    Held {
        /// The database, absolute.
        db: PathBuf,
        /// The lock file, absolute.
        lock: PathBuf,
        /// The holder's PID as written in the lock file, if it could be read.
        pid: Option<u32>,
        /// `PID n`, or why the PID is unknown, for the message.
        holder: String,
    },
    /// The lock file could not be created, locked or written.
    #[error("the database lock file {path}: {source}")]
    Io {
        /// The lock file, absolute.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// The held lock; dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct DbLock {
    _file: File,
    path: PathBuf,
}

/// The lock file of a database: the database's path with `.lock` appended.
pub fn lock_path(db: &Path) -> PathBuf {
    let mut name = db.as_os_str().to_owned();
    name.push(".lock");
    PathBuf::from(name)
}

impl DbLock {
    /// Takes the lock of the database at `db` (absolute), creating the lock file if needed, and
    /// writes this process's PID into it. Refuses without waiting when another process holds it.
    pub fn acquire(db: &Path) -> Result<Self, DbLockError> {
        let path = lock_path(db);
        let io = |source| DbLockError::Io {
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
                let mut text = String::new();
                let pid = file
                    .read_to_string(&mut text)
                    .ok()
                    .and_then(|_| text.trim().parse::<u32>().ok());
                return Err(DbLockError::Held {
                    db: db.to_path_buf(),
                    lock: path.clone(),
                    pid,
                    holder: pid.map_or_else(
                        || "its PID is not yet written".to_string(),
                        |p| format!("PID {p}"),
                    ),
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        file.sync_all().map_err(io)?;
        Ok(Self { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_the_same_database_is_refused_with_the_pid_and_the_path() {
        let dir = std::env::temp_dir().join(format!("nursebot-dblock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("x.db");
        let first = DbLock::acquire(&db).unwrap();
        assert_eq!(
            std::fs::read_to_string(first.path()).unwrap().trim(),
            std::process::id().to_string()
        );
        let err = DbLock::acquire(&db).unwrap_err();
        let message = err.to_string();
        assert!(
            matches!(err, DbLockError::Held { pid: Some(p), .. } if p == std::process::id()),
            "{err:?}"
        );
        assert!(message.contains(&format!("PID {}", std::process::id())));
        assert!(message.contains(&db.display().to_string()), "{message}");
        drop(first);
        let again = DbLock::acquire(&db);
        assert!(again.is_ok(), "released on drop: {again:?}");
        drop(again);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
