//! Work directories that a killed run cannot leave behind for long: each holds a `lock` file
//! locked for the life of its run (the kernel drops the lock when the process ends, however it
//! ends), and every run sweeps its output folders first, removing the work directories whose
//! lock it can take — never a live run's — and the staged temporary files of processes that
//! no longer exist.

use std::fs::File;
use std::path::Path;

use crate::error::{Error, Result};

/// The prefix of every temporary file a run stages beside an output (`atomic`), followed by
/// the process id.
pub const TEMP_PREFIX: &str = ".landing-sites-";

/// A run's hidden work directory, locked while it lives, removed when dropped.
pub struct WorkDir {
    // Field order: the lock is released only after the directory is gone.
    dir: tempfile::TempDir,
    _lock: File,
}

impl WorkDir {
    /// A new work directory in `parent`, named `PREFIX…`, locked.
    pub fn create(parent: &Path, prefix: &str) -> Result<WorkDir> {
        let dir = tempfile::Builder::new()
            .prefix(prefix)
            .tempdir_in(parent)
            .map_err(|e| {
                Error::Input(format!(
                    "cannot write in the output directory {}: {e}",
                    parent.display()
                ))
            })?;
        let lock = File::create(dir.path().join("lock"))
            .map_err(|e| Error::io(format!("creating a lock in {}", dir.path().display()), e))?;
        lock.try_lock()
            .map_err(|e| Error::io(format!("locking {}", dir.path().display()), e.into()))?;
        Ok(WorkDir { dir, _lock: lock })
    }

    pub fn path(&self) -> &Path {
        self.dir.path()
    }
}

/// Whether process `pid` still exists (Linux: `/proc/PID`).
fn alive(pid: u32) -> bool {
    Path::new("/proc").join(pid.to_string()).exists() || !Path::new("/proc/self").exists()
}

/// Removes from `dir` what killed runs left: work directories (hidden, `.landing-sites-` in
/// their name) whose lock can be taken, and staged files `.landing-sites-PID-….tmp` of
/// processes that are gone. Anything it cannot decide about is left.
pub fn sweep(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let path = e.path();
        if !name.starts_with('.') || !name.contains(TEMP_PREFIX) {
            continue;
        }
        if path.is_dir() {
            let Ok(lock) = File::open(path.join("lock")) else {
                continue; // No lock: not ours to judge.
            };
            if lock.try_lock().is_ok() {
                let _ = std::fs::remove_dir_all(&path);
            }
        } else if let Some(rest) = name.strip_prefix(TEMP_PREFIX) {
            let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
            if name.ends_with(".tmp") && pid.is_some_and(|p| !alive(p)) {
                let _ = std::fs::remove_file(&path);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sweeps_dead_runs_and_keeps_live_ones() {
        let d = tempfile::tempdir().unwrap();
        let live = WorkDir::create(d.path(), ".o.tif.landing-sites-").unwrap();
        // A killed run's work directory: its lock file is there, nobody holds it.
        let dead = d.path().join(".o.tif.landing-sites-dead");
        std::fs::create_dir(&dead).unwrap();
        std::fs::write(dead.join("lock"), "").unwrap();
        // Staged files: one of a process that cannot exist, one of this process.
        let gone = d.path().join(format!("{TEMP_PREFIX}4294967295-abc.tmp"));
        let mine = d
            .path()
            .join(format!("{TEMP_PREFIX}{}-abc.tmp", std::process::id()));
        std::fs::write(&gone, "").unwrap();
        std::fs::write(&mine, "").unwrap();
        let other = d.path().join("keep.tif");
        std::fs::write(&other, "").unwrap();
        sweep(d.path());
        assert!(live.path().exists(), "a live run's work directory stays");
        assert!(!dead.exists());
        assert!(!gone.exists());
        assert!(mine.exists() && other.exists());
        let p = live.path().to_path_buf();
        drop(live);
        assert!(!p.exists());
    }
}
