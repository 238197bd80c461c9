//! Work directories that a killed run cannot leave behind for long. While a run lives, its work
//! directory holds a `lock` file locked by it (the kernel drops the lock when the process
//! ends, however it ends); while the directory is being made or unmade — the moments it holds
//! no locked lock — it carries the staging name `.landing-sites-PID-….tmp` instead. Every run
//! sweeps its output folders first, removing the work directories whose lock it can take —
//! never a live run's — and whatever bears the staging name of a process that no longer
//! exists.

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The prefix of every temporary file a run stages beside an output (`atomic`), followed by
/// the process id.
pub const TEMP_PREFIX: &str = ".landing-sites-";

/// Free space under which a failure while writing is told together with the free space of
/// the disks written to ([`with_free_space`]).
pub const LOW_SPACE_BYTES: u64 = 64 << 20;

/// `e`, a failure while running (exit 1), with the free space of whichever of `dirs` has less
/// than [`LOW_SPACE_BYTES`] left: GDAL says a full disk as `Write error at scanline 0`, which
/// names neither the disk nor the cause. Other errors, and runs with room, are `e` unchanged.
/// (Measured now, while the run's files still hold their space.)
pub fn with_free_space(e: Error, dirs: &[&Path]) -> Error {
    if e.exit_code() != 1 {
        return e;
    }
    let free = |d: &Path| {
        rustix::fs::statvfs(d)
            .ok()
            .map(|s| s.f_bavail.saturating_mul(s.f_frsize))
    };
    match dirs
        .iter()
        .find_map(|d| free(d).filter(|&b| b < LOW_SPACE_BYTES).map(|b| (d, b)))
    {
        Some((d, b)) => Error::Runtime(format!(
            "{e} — the disk holding {} has {} KiB free: make room, or write elsewhere (--out, --state)",
            d.display(),
            b / 1024
        )),
        None => e,
    }
}

/// A run's hidden work directory, locked while it lives, removed when dropped.
pub struct WorkDir {
    path: PathBuf,
    // Dropped after `drop` has removed the directory: the lock is released last.
    _lock: File,
}

/// `parent/.landing-sites-PID-NAME.tmp`: what a work directory is called while it holds no
/// locked lock, so that a run killed then is known by its process id.
fn staging_name(parent: &Path, name: &str) -> PathBuf {
    parent.join(format!("{TEMP_PREFIX}{}-{name}.tmp", std::process::id()))
}

impl WorkDir {
    /// A new work directory in `parent`, named `PREFIX…`, locked. It is made under its staging
    /// name and renamed once its lock is held, so that under its own name it is never without.
    pub fn create(parent: &Path, prefix: &str) -> Result<WorkDir> {
        let cannot_write = |e: std::io::Error| {
            Error::Input(format!(
                "cannot write in the output directory {}: {e}",
                parent.display()
            ))
        };
        let staging = format!("{TEMP_PREFIX}{}-", std::process::id());
        let staged = tempfile::Builder::new()
            .prefix(&staging)
            .suffix(".tmp")
            .tempdir_in(parent)
            .map_err(cannot_write)?;
        let lock = File::create(staged.path().join("lock"))
            .map_err(|e| Error::io(format!("creating a lock in {}", staged.path().display()), e))?;
        lock.try_lock()
            .map_err(|e| Error::io(format!("locking {}", staged.path().display()), e.into()))?;
        // The random part tempfile chose names the work directory too.
        let file_name = staged
            .path()
            .file_name()
            .unwrap_or_default()
            .to_string_lossy();
        let random = file_name
            .trim_start_matches(&staging)
            .trim_end_matches(".tmp");
        let path = parent.join(format!("{prefix}{random}"));
        if path.exists() {
            return Err(Error::Input(format!(
                "a work directory named {} is already there",
                path.display()
            )));
        }
        std::fs::rename(staged.path(), &path).map_err(cannot_write)?;
        let _ = staged.keep(); // renamed away: nothing left for it to remove
        Ok(WorkDir { path, _lock: lock })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for WorkDir {
    /// Back to its staging name first (one atomic rename), then removed: a run killed while
    /// the directory is emptied leaves it under a name the next sweep knows to remove.
    fn drop(&mut self) {
        let name = self.path.file_name().unwrap_or_default().to_string_lossy();
        let parent = self.path.parent().unwrap_or(Path::new("."));
        let staged = staging_name(parent, &name);
        match std::fs::rename(&self.path, &staged) {
            Ok(()) => {
                let _ = std::fs::remove_dir_all(&staged);
            }
            Err(_) => {
                let _ = std::fs::remove_dir_all(&self.path);
            }
        }
    }
}

/// Whether process `pid` still exists (Linux: `/proc/PID`).
fn alive(pid: u32) -> bool {
    Path::new("/proc").join(pid.to_string()).exists() || !Path::new("/proc/self").exists()
}

/// Removes from `dir` what killed runs left: work directories (hidden, `.landing-sites-` in
/// their name) whose lock can be taken, and files or directories under the staging name
/// `.landing-sites-PID-….tmp` of processes that are gone. Anything it cannot decide about is
/// left.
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
        let staged_by = name
            .strip_prefix(TEMP_PREFIX)
            .filter(|_| name.ends_with(".tmp"))
            .and_then(|rest| rest.split('-').next())
            .and_then(|p| p.parse::<u32>().ok());
        if let Some(pid) = staged_by {
            if !alive(pid) {
                let _ = match path.is_dir() {
                    true => std::fs::remove_dir_all(&path),
                    false => std::fs::remove_file(&path),
                };
            }
        } else if path.is_dir() {
            let Ok(lock) = File::open(path.join("lock")) else {
                continue; // No lock: not ours to judge.
            };
            if lock.try_lock().is_ok() {
                let _ = std::fs::remove_dir_all(&path);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_space_is_told_only_for_failures_while_running_on_a_full_disk() {
        // (A full disk is tested end to end in tests/damaged.rs, on a tmpfs.)
        let d = tempfile::tempdir().unwrap();
        let roomy = [d.path()];
        let said = |e: Error| with_free_space(e, &roomy).to_string();
        assert_eq!(said(Error::Runtime("x".into())), "x", "room enough");
        assert_eq!(said(Error::Input("y".into())), "y", "the user's doing");
        let gone = d.path().join("gone");
        assert_eq!(
            with_free_space(Error::Runtime("z".into()), &[&gone]).to_string(),
            "z",
            "a folder that is not there tells nothing"
        );
    }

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
        // Work directories killed while being made or unmade: no locked lock, a staging name.
        let half_made = d.path().join(format!("{TEMP_PREFIX}4294967295-xyz.tmp"));
        std::fs::create_dir(&half_made).unwrap();
        std::fs::write(half_made.join("scratch"), "").unwrap();
        let being_made = staging_name(d.path(), "xyz");
        std::fs::create_dir(&being_made).unwrap();
        // A directory of someone else's that merely looks like ours: no lock, no staging name.
        let foreign = d.path().join(".o.tif.landing-sites-foreign");
        std::fs::create_dir(&foreign).unwrap();
        sweep(d.path());
        assert!(live.path().exists(), "a live run's work directory stays");
        assert!(live.path().join("lock").exists());
        assert!(!dead.exists());
        assert!(!gone.exists());
        assert!(
            !half_made.exists(),
            "a dead process's staging directory goes"
        );
        assert!(
            being_made.exists(),
            "a live process's staging directory stays"
        );
        assert!(mine.exists() && other.exists() && foreign.exists());
        let p = live.path().to_path_buf();
        drop(live);
        assert!(!p.exists());
        assert!(!staging_name(d.path(), &p.file_name().unwrap().to_string_lossy()).exists());
        // Nothing under a staging name is left by a run that ends normally.
        let left: Vec<_> = std::fs::read_dir(d.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(TEMP_PREFIX))
            .filter(|n| !d.path().join(n).is_file() && d.path().join(n) != being_made)
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }
}
