//! What identifies a file's content without reading it (`--state` keys its reuse on it).

use std::os::unix::fs::MetadataExt;
use std::path::Path;

use crate::error::{Error, Result};

/// What identifies a file's content without reading it: size, modification and change times
/// (the change time moves on every write and cannot be set back by `touch`), inode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Fingerprint {
    pub len: u64,
    pub mtime_ns: i128,
    pub ctime_ns: i128,
    pub ino: u64,
}

impl Fingerprint {
    pub fn of(path: &Path) -> Result<Fingerprint> {
        if path.to_string_lossy().starts_with("/vsi") {
            return Self::of_vsi(path);
        }
        let m = std::fs::metadata(path)
            .map_err(|e| Error::io(format!("reading the metadata of {}", path.display()), e))?;
        Ok(Fingerprint {
            len: m.len(),
            mtime_ns: m.mtime() as i128 * 1_000_000_000 + m.mtime_nsec() as i128,
            ctime_ns: m.ctime() as i128 * 1_000_000_000 + m.ctime_nsec() as i128,
            ino: m.ino(),
        })
    }
}

impl Fingerprint {
    /// For GDAL virtual files (`/vsicurl/`, `/vsis3/`, …): size and modification time as the
    /// server reports them (HTTP Content-Length and Last-Modified).
    fn of_vsi(path: &Path) -> Result<Fingerprint> {
        let c = std::ffi::CString::new(path.to_string_lossy().as_bytes()).expect("no NUL");
        // SAFETY: VSIStatBufL is the platform's `struct stat64` (opaque in the bindings), which
        // libc describes and for which all zeroes is a valid value; VSIStatL fills it; the path
        // and the buffer live across the call.
        let (found, st) = unsafe {
            let mut st: libc::stat64 = std::mem::zeroed();
            let r = gdal_sys::VSIStatL(
                c.as_ptr(),
                &mut st as *mut libc::stat64 as *mut gdal_sys::VSIStatBufL,
            );
            (r == 0, st)
        };
        if !found {
            return Err(Error::Input(format!("cannot stat {}", path.display())));
        }
        Ok(Fingerprint {
            len: st.st_size as u64,
            mtime_ns: st.st_mtime as i128 * 1_000_000_000,
            ctime_ns: 0,
            ino: 0,
        })
    }
}
