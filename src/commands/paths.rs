//! Output paths against inputs and against each other, before any work: no output may
//! overwrite an input (mosaic members included) or another output — compared by canonical
//! path and by inode, so `./o.tif`, a symlink or a hard link to the same file are caught —
//! and no output may be a special file (a device, a pipe) that a rename would replace.
//! A symlink to a regular file is written through: the file it points to is replaced.

use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Where an output will land: the file a rename must replace, and its inode when it exists.
#[derive(Debug, Clone)]
pub struct Target {
    /// The option that names it, for messages.
    pub what: &'static str,
    pub given: PathBuf,
    /// The canonical path of the file itself (through symlinks) or of its parent folder
    /// joined with its name.
    pub path: PathBuf,
    pub inode: Option<(u64, u64)>,
}

fn inode(p: &Path) -> Option<(u64, u64)> {
    std::fs::metadata(p).ok().map(|m| (m.dev(), m.ino()))
}

/// The canonical form of `p`, existing or not (its parent must exist): where a rename must
/// land so that a symlinked output is written through.
pub fn canonical(p: &Path) -> PathBuf {
    if let Ok(c) = std::fs::canonicalize(p) {
        return c;
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let base = std::fs::canonicalize(parent).unwrap_or_else(|_| parent.to_path_buf());
    match p.file_name() {
        Some(n) => base.join(n),
        None => base,
    }
}

impl Target {
    /// The output `given` for option `what`: refused when it exists and is not a regular file
    /// (after following symlinks).
    pub fn new(what: &'static str, given: &Path) -> Result<Target> {
        if let Ok(m) = std::fs::metadata(given) {
            if !m.is_file() {
                let hint = if what == "--summary" {
                    " (`--summary -` prints the JSON on standard output)"
                } else {
                    ""
                };
                return Err(Error::Input(format!(
                    "{what} {} exists and is not a regular file: it would be replaced{hint}",
                    given.display()
                )));
            }
        }
        Ok(Target {
            what,
            given: given.to_path_buf(),
            path: canonical(given),
            inode: inode(given),
        })
    }

    fn same_file(&self, path: &Path, ino: Option<(u64, u64)>) -> bool {
        self.path == path || (self.inode.is_some() && self.inode == ino)
    }
}

/// Refuses two outputs that are one file.
pub fn distinct(targets: &[Target]) -> Result<()> {
    for (i, a) in targets.iter().enumerate() {
        for b in &targets[i + 1..] {
            if a.same_file(&b.path, b.inode) {
                return Err(Error::Input(format!(
                    "{} {} and {} {} are the same file",
                    a.what,
                    a.given.display(),
                    b.what,
                    b.given.display()
                )));
            }
        }
    }
    Ok(())
}

/// Refuses an output that is one of `inputs` (files GDAL reads: each model's file, its
/// mosaic members, the exclusion layers' files) or that lies inside an input folder (the next
/// run would take it for a tile).
pub fn not_inputs(targets: &[Target], inputs: &[PathBuf], folders: &[PathBuf]) -> Result<()> {
    for input in inputs {
        let (path, ino) = (canonical(input), inode(input));
        if let Some(t) = targets.iter().find(|t| t.same_file(&path, ino)) {
            return Err(Error::Input(format!(
                "{} {} would overwrite the input {}",
                t.what,
                t.given.display(),
                input.display()
            )));
        }
    }
    for folder in folders {
        let f = canonical(folder);
        if let Some(t) = targets.iter().find(|t| t.path.starts_with(&f)) {
            return Err(Error::Input(format!(
                "{} {} is inside the input folder {}: the next run would read it as a tile",
                t.what,
                t.given.display(),
                folder.display()
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_files_by_path_link_and_inode_are_caught() {
        let d = tempfile::tempdir().unwrap();
        let a = d.path().join("a.tif");
        std::fs::write(&a, "x").unwrap();
        let dotted = d.path().join(".").join("a.tif");
        let link = d.path().join("l.tif");
        std::os::unix::fs::symlink(&a, &link).unwrap();
        let hard = d.path().join("h.tif");
        std::fs::hard_link(&a, &hard).unwrap();
        for other in [&dotted, &link, &hard] {
            let t = [
                Target::new("--out", &a).unwrap(),
                Target::new("--summary", other).unwrap(),
            ];
            assert!(distinct(&t).is_err(), "{}", other.display());
            let t = [Target::new("--out", other).unwrap()];
            assert!(not_inputs(&t, std::slice::from_ref(&a), &[]).is_err());
        }
        let fresh = [Target::new("--out", &d.path().join("new.tif")).unwrap()];
        assert!(not_inputs(&fresh, std::slice::from_ref(&a), &[]).is_ok());
        assert!(not_inputs(&fresh, &[], &[d.path().to_path_buf()]).is_err());
        assert!(Target::new("--summary", Path::new("/dev/null")).is_err());
        assert!(Target::new("--out", d.path()).is_err());
    }
}
