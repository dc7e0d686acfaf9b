//! One writer per output folder: a run that writes a folder (`reconstruct`, `infer`, `fuse`) holds a lock on
//! `FOLDER/.msder.lock`. Processes that share a folder by design (`--views` shards, a cluster's depth tasks) hold it
//! shared and never write the same file; everything else holds it exclusively, so a second run on a folder
//! another is writing is refused with a message saying who holds it. The lock is the operating system's (flock),
//! which ends with the process: a crashed or killed run leaves nothing stuck.

use crate::error::{Error, Result};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// A held lock; dropping it releases it.
#[derive(Debug)]
pub struct FolderLock {
    _file: std::fs::File,
    pub path: PathBuf,
}

/// How a run shares its folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Alone: refused while any other run holds the folder.
    Exclusive,
    /// With other shards: refused only while an exclusive run holds it.
    Shared,
}

impl Access {
    /// Shared for a shard (a `--views` part of a run), exclusive otherwise.
    pub fn for_shard(shard: bool) -> Self {
        if shard {
            Access::Shared
        } else {
            Access::Exclusive
        }
    }
}

const NAME: &str = ".msder.lock";

/// Takes the lock of `dir` (created if needed) for `what` (a short description of this run, shown to a refused one).
/// None where the folder cannot be written at all (a read-only run folder that `fuse` only reads): then no other
/// msder run can write it either.
pub fn lock_folder(dir: &Path, access: Access, what: &str) -> Result<Option<FolderLock>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let path = dir.join(NAME);
    let opened = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path);
    let mut file = match opened {
        Ok(f) => f,
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem
            ) =>
        {
            log::debug!("{}: read-only, not locked", dir.display());
            return Ok(None);
        }
        Err(e) => return Err(Error::io(&path, e)),
    };
    let taken = match access {
        Access::Exclusive => file.try_lock(),
        Access::Shared => file.try_lock_shared(),
    };
    match taken {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            return Err(Error::Other(format!(
                "{} is being written by another msder run ({}): wait for it to end or write elsewhere; {}",
                dir.display(),
                if holder.is_empty() {
                    "shards of one scene (--views)".to_string()
                } else {
                    holder.to_string()
                },
                match access {
                    Access::Exclusive => "only --views shards may share a folder",
                    Access::Shared => "a shard cannot join a run that writes the whole folder",
                }
            )));
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(Error::io(&path, e)),
    }
    // Who holds it, for the message a refused run prints (shards leave it empty: there may be several).
    let _ = file.set_len(0);
    if access == Access::Exclusive {
        let _ = file.rewind();
        let _ = write!(file, "pid {}: {what}", std::process::id());
        let _ = file.flush();
    }
    Ok(Some(FolderLock { _file: file, path }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exclusive_refuses_everyone_and_shared_only_exclusive() {
        let d = tempfile::tempdir().unwrap();
        let a = lock_folder(d.path(), Access::Exclusive, "msder reconstruct A")
            .unwrap()
            .unwrap();
        let err = lock_folder(d.path(), Access::Exclusive, "B")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("another msder run") && err.contains("msder reconstruct A"),
            "{err}"
        );
        assert!(lock_folder(d.path(), Access::Shared, "C").is_err());
        drop(a);
        let s1 = lock_folder(d.path(), Access::Shared, "shard 1")
            .unwrap()
            .unwrap();
        let _s2 = lock_folder(d.path(), Access::Shared, "shard 2")
            .unwrap()
            .unwrap();
        let err = lock_folder(d.path(), Access::Exclusive, "D")
            .unwrap_err()
            .to_string();
        assert!(err.contains("--views"), "{err}");
        drop(s1);
        drop(_s2);
        assert!(lock_folder(d.path(), Access::Exclusive, "E")
            .unwrap()
            .is_some());
    }
}
