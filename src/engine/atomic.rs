//! Files that appear whole or not at all: written under a temporary name in the same
//! directory, then renamed (atomic on POSIX filesystems), so a reader or a crash never sees a
//! torn file.

use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

use crate::error::{Error, Result};

/// Writes `bytes` to `path` atomically, readable like any other output (0644).
pub fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let prefix = format!("{}{}-", super::workdir::TEMP_PREFIX, std::process::id());
    let mut tmp = tempfile::Builder::new()
        .prefix(&prefix)
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| Error::io(format!("writing in {}", dir.display()), e))?;
    tmp.write_all(bytes)
        .map_err(|e| Error::io(format!("writing {}", path.display()), e))?;
    // NamedTempFile is private (0600); an output is not.
    let _ = std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o644));
    tmp.persist(path)
        .map_err(|e| Error::io(format!("moving {} into place", path.display()), e.error))?;
    Ok(())
}

/// Starts putting a finished file's data on disk, on a thread of its own that nothing waits
/// for: [`Staged::commit`]'s `fdatasync` of it then has less or nothing left to wait for. Errors
/// are the commit's to report.
pub fn flush_soon(path: &Path) {
    let path = path.to_path_buf();
    std::thread::spawn(move || {
        if let Ok(f) = std::fs::File::open(&path) {
            let _ = f.sync_data();
        }
    });
}

/// Puts a file on disk as it is written, on a thread of its own, until dropped: each time it
/// has grown by [`FLUSH_STEP`] it is synced, so [`Staged::commit`]'s `fdatasync` waits for its
/// last bytes only, not for all of it. (A nightly rerun's 31 MB GeoPackage, written in 0.6 s:
/// 74–155 ms to commit after it, 53–62 ms with this; `-v` timestamps on a slow disk.)
pub struct FlushWhileWritten {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

/// How much a file written under [`FlushWhileWritten`] grows between two syncs.
pub const FLUSH_STEP: u64 = 4 << 20;

impl FlushWhileWritten {
    /// Starts syncing `path` (which may not exist yet) as it grows.
    pub fn start(path: &Path) -> FlushWhileWritten {
        use std::sync::atomic::Ordering;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (path, done) = (path.to_path_buf(), stop.clone());
        std::thread::spawn(move || {
            let (mut file, mut synced) = (None, 0);
            while !done.load(Ordering::Relaxed) {
                std::thread::sleep(std::time::Duration::from_millis(20));
                if file.is_none() {
                    file = std::fs::File::open(&path).ok();
                }
                let Some(f) = &file else { continue };
                let len = f.metadata().map_or(0, |m| m.len());
                if len >= synced + FLUSH_STEP {
                    // Errors are the commit's to report.
                    let _ = f.sync_data();
                    synced = len;
                }
            }
        });
        FlushWhileWritten { stop }
    }
}

impl Drop for FlushWhileWritten {
    /// Stops the syncing (the thread ends within its next sleep; nothing waits for it).
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Outputs made complete on disk first and renamed into place together at the end, so a
/// failure before [`Staged::commit`] leaves every previous output untouched: each file is
/// staged under a temporary name beside its target (a rename never crosses filesystems), and
/// staged files not committed are removed when this is dropped.
#[derive(Default)]
pub struct Staged {
    files: Vec<(tempfile::TempPath, std::path::PathBuf)>,
}

impl Staged {
    fn temp_beside(target: &Path) -> Result<tempfile::NamedTempFile> {
        let dir = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let prefix = format!("{}{}-", super::workdir::TEMP_PREFIX, std::process::id());
        tempfile::Builder::new()
            .prefix(&prefix)
            .suffix(".tmp")
            .tempfile_in(dir)
            .map_err(|e| Error::io(format!("writing in {}", dir.display()), e))
    }

    /// Stages `bytes` as the future content of `target`.
    pub fn bytes(&mut self, target: &Path, bytes: &[u8]) -> Result<()> {
        let mut tmp = Self::temp_beside(target)?;
        tmp.write_all(bytes)
            .and_then(|_| tmp.as_file().sync_data())
            .map_err(|e| Error::io(format!("writing {}", target.display()), e))?;
        self.push(tmp, target);
        Ok(())
    }

    /// Stages the finished file `src` (moved, or copied when on another filesystem) as the
    /// future content of `target`.
    pub fn file(&mut self, target: &Path, src: &Path) -> Result<()> {
        let tmp = Self::temp_beside(target)?;
        if std::fs::rename(src, tmp.path()).is_err() {
            std::fs::copy(src, tmp.path())
                .map_err(|e| Error::io(format!("writing {}", target.display()), e))?;
        }
        self.push(tmp, target);
        Ok(())
    }

    /// The targets staged so far, in the order staged.
    pub fn targets(&self) -> Vec<std::path::PathBuf> {
        self.files.iter().map(|(_, t)| t.clone()).collect()
    }

    fn push(&mut self, tmp: tempfile::NamedTempFile, target: &Path) {
        // NamedTempFile is private (0600); an output is not.
        let _ = std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o644));
        self.files
            .push((tmp.into_temp_path(), target.to_path_buf()));
    }

    /// Renames every staged file into place, in the order staged. Each file's data is on
    /// disk first (`fdatasync`, all at once on their own threads), and their folders are
    /// synced after the renames: after a power loss an output is the previous one or the new
    /// one, never a file of the right name and size whose blocks never reached the disk (which
    /// `--state` would then take for the published map). On ext4 this costs little: a rename
    /// over a file flushes the renamed one anyway (`auto_da_alloc`; 23 ms of a 31 MB
    /// GeoPackage by `strace -tt`, against 21–25 ms to `fdatasync` it).
    pub fn commit(self) -> Result<()> {
        std::thread::scope(|s| {
            let syncs: Vec<_> = self
                .files
                .iter()
                .map(|(tmp, target)| {
                    s.spawn(move || {
                        std::fs::File::open(tmp)
                            .and_then(|f| f.sync_data())
                            .map_err(|e| Error::io(format!("writing {}", target.display()), e))
                    })
                })
                .collect();
            syncs.into_iter().try_for_each(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(Error::Internal("syncing an output panicked".into())))
            })
        })?;
        let mut dirs: Vec<std::path::PathBuf> = Vec::new();
        for (tmp, target) in self.files {
            tmp.persist(&target).map_err(|e| {
                Error::io(format!("moving {} into place", target.display()), e.error)
            })?;
            let dir = match target.parent() {
                Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
                _ => std::path::PathBuf::from("."),
            };
            if !dirs.contains(&dir) {
                dirs.push(dir);
            }
        }
        // The renames themselves on disk; the outputs are in place already, so a folder that
        // cannot be synced (some network filesystems) is not a failure of the run.
        for d in dirs {
            if let Err(e) = std::fs::File::open(&d).and_then(|f| f.sync_all()) {
                log::warn!("syncing the folder {}: {e}", d.display());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_flushed_while_written_is_the_file_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("zones.gpkg");
        // Started before the file exists, as for GDAL's outputs.
        let flushing = FlushWhileWritten::start(&path);
        let bytes: Vec<u8> = (0..3 * FLUSH_STEP).map(|i| (i * 7 % 251) as u8).collect();
        let mut f = std::fs::File::create(&path).unwrap();
        for chunk in bytes.chunks(1 << 20) {
            f.write_all(chunk).unwrap();
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        drop(f);
        drop(flushing);
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
    }

    #[test]
    fn staged_outputs_appear_together_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.json"), dir.path().join("b.tif"));
        std::fs::write(&a, "old a").unwrap();
        let src = dir.path().join("work-b");
        std::fs::write(&src, "new b").unwrap();
        {
            let mut st = Staged::default();
            st.bytes(&a, b"new a").unwrap();
            st.file(&b, &src).unwrap();
            // Dropped without commit: the old output stays, nothing new appears, no temp left.
        }
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "old a");
        assert!(!b.exists());
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "only a.json remains");
        std::fs::write(&src, "new b").unwrap();
        let mut st = Staged::default();
        st.bytes(&a, b"new a").unwrap();
        st.file(&b, &src).unwrap();
        st.commit().unwrap();
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "new a");
        assert_eq!(std::fs::read_to_string(&b).unwrap(), "new b");
    }
}
