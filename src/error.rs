//! One error type for the whole pipeline: every user-facing failure names the file (and line) at fault.

use std::path::{Path, PathBuf};

/// Errors from reading, validating and writing pipeline data.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system could not read or write a file.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file was read but its contents are wrong; `line` is 1-based where the format has lines.
    #[error("{}{}: {msg}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    Format {
        path: PathBuf,
        line: Option<usize>,
        msg: String,
    },
    /// A configuration value or command-line argument is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Anything else that stops a stage (already phrased for the user).
    #[error("{0}")]
    Other(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        use std::io::ErrorKind;
        // A full disk (or a quota, or a file-size limit) says so in words, and that nothing finished is lost.
        let source = match source.kind() {
            ErrorKind::StorageFull | ErrorKind::QuotaExceeded | ErrorKind::FileTooLarge => std::io::Error::new(
                source.kind(),
                format!(
                    "the disk is full (or a quota or file-size limit was reached: {source}) while writing this \
                     file; it was not written, and the files finished before it are kept: free some space and \
                     run the same command again"
                ),
            ),
            _ => source,
        };
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            line: None,
            msg: msg.into(),
        }
    }

    pub fn at_line(path: impl AsRef<Path>, line: usize, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            line: Some(line),
            msg: msg.into(),
        }
    }
}

/// The temporary sibling a file is written to before it is renamed over `path` (its directory must exist).
pub fn temp_sibling(path: &Path) -> Result<PathBuf> {
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::Other(format!("{}: not a file path", path.display())))?;
    Ok(path.with_file_name(format!(
        ".{}.tmp{}",
        file_name.to_string_lossy(),
        std::process::id()
    )))
}

/// Temporary files being written by this process: removed by `remove_temporaries_for_exit` when a signal ends the
/// run.
static TEMPORARIES: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Marks `tmp` as being written (or, with `false`, as renamed or removed).
pub fn track_temporary(tmp: &Path, live: bool) {
    let mut t = TEMPORARIES.lock().unwrap_or_else(|e| e.into_inner());
    if live {
        t.push(tmp.to_path_buf());
    } else if let Some(i) = t.iter().position(|p| p == tmp) {
        t.swap_remove(i);
    }
}

/// Removes every temporary file this process is writing (for the Ctrl-C / SIGTERM handler, which then ends the
/// process); returns how many. Other threads go on writing meanwhile, so:
/// - the list stays locked until the process ends: a thread about to start a temporary (`track_temporary` comes
///   before the file is created) waits, and never creates it;
/// - a folder is removed until it is gone (a thread may add a file to a staging folder while `remove_dir_all`
///   empties it, which then fails as not empty; once the folder is gone, nothing can be created in it);
/// - a second pass after a moment takes the files of threads that registered them but had not created them yet.
pub fn remove_temporaries_for_exit() -> usize {
    let t = TEMPORARIES.lock().unwrap_or_else(|e| e.into_inner());
    let remove = |p: &PathBuf| {
        if std::fs::remove_file(p).is_ok() {
            return true;
        }
        for _ in 0..100 {
            match std::fs::remove_dir_all(p) {
                Ok(()) => return true,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => return false,
                Err(_) => std::thread::yield_now(),
            }
        }
        false
    };
    let mut removed = t.iter().filter(|p| remove(p)).count();
    std::thread::sleep(std::time::Duration::from_millis(20));
    removed += t.iter().filter(|p| remove(p)).count();
    // Held until the process ends.
    std::mem::forget(t);
    removed
}

/// Removes temporary files in `dir` left by runs that no longer exist (killed with -9, or a lost machine): such a
/// file is `.NAME.tmpPID`, and its process is gone. They are never read; this only tidies. Returns how many.
pub fn remove_stale_temporaries(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().to_string();
        let Some(pid) = name
            .strip_prefix('.')
            .and_then(|n| n.rsplit_once(".tmp"))
            .and_then(|(_, pid)| pid.parse::<u32>().ok())
        else {
            continue;
        };
        let alive = pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists();
        let gone =
            || std::fs::remove_file(e.path()).is_ok() || std::fs::remove_dir_all(e.path()).is_ok();
        if !alive && gone() {
            removed += 1;
        }
    }
    removed
}

/// Held while staged files are renamed into place; the signal handler takes it before it ends the process.
pub static COMMITTING: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Several files written as one: each is written (atomically) into a hidden staging folder inside the output
/// folder, and `commit` renames them all into place only when every one is whole. A run that fails half-way (a
/// full disk) or is interrupted leaves the earlier files of the output folder as they were, not a mix of old and new.
pub struct StagedFiles {
    dir: PathBuf,
    staging: PathBuf,
}

impl StagedFiles {
    pub fn new(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        remove_stale_temporaries(dir);
        let staging = dir.join(format!(".staging.tmp{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&staging);
        // Tracked before it exists, so that a signal in between does not leave it.
        track_temporary(&staging, true);
        if let Err(e) = std::fs::create_dir(&staging) {
            track_temporary(&staging, false);
            return Err(Error::io(&staging, e));
        }
        Ok(StagedFiles {
            dir: dir.to_path_buf(),
            staging,
        })
    }

    /// Where to write file `name` (it lands at `dir/name` on commit).
    pub fn path(&self, name: &str) -> PathBuf {
        self.staging.join(name)
    }

    /// The staging folder itself, for writers that take a folder.
    pub fn staging_dir(&self) -> &Path {
        &self.staging
    }

    /// An error from writing into the staging folder, naming the file the user asked for instead.
    pub fn named_as_target<T>(&self, r: Result<T>) -> Result<T> {
        r.map_err(|e| match e {
            Error::Io { path, source } => match path.strip_prefix(&self.staging) {
                Ok(rel) => Error::Io {
                    path: self.dir.join(rel),
                    source,
                },
                Err(_) => Error::Io { path, source },
            },
            other => other,
        })
    }

    /// Renames every staged file into the output folder (renames need no space), then removes the staging folder.
    /// A Ctrl-C / SIGTERM waits for the renames to finish (`COMMITTING`), so they land all or none.
    pub fn commit(self) -> Result<()> {
        let _whole = COMMITTING.lock().unwrap_or_else(|e| e.into_inner());
        let entries = std::fs::read_dir(&self.staging).map_err(|e| Error::io(&self.staging, e))?;
        let mut names: Vec<_> = entries
            .filter_map(|e| e.ok())
            .map(|e| e.file_name())
            .collect();
        names.sort();
        for name in names {
            let to = self.dir.join(&name);
            std::fs::rename(self.staging.join(&name), &to).map_err(|e| Error::io(&to, e))?;
        }
        Ok(())
    }
}

impl Drop for StagedFiles {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.staging);
        track_temporary(&self.staging, false);
    }
}

/// Writes a file atomically: the bytes go to a temporary sibling which is renamed over the target,
/// so an interrupted run never leaves a half-written file behind.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    use std::io::Write;
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
    }
    let tmp = temp_sibling(path)?;
    track_temporary(&tmp, true);
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut buf = std::io::BufWriter::new(file);
        write(&mut buf)?;
        buf.flush()?;
        buf.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    track_temporary(&tmp, false);
    result.map_err(|e| Error::io(path, e))
}
