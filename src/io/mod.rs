//! The GDAL layer: every read and write of a raster or vector file goes through here.

mod inputs;
pub use inputs::*;

/// Decoded source blocks, their cache, and the TIFF floating-point predictor.
pub(crate) mod blocks;
/// Checks for wrong-but-plausible inputs (one-sided CRS, overlapping tiles, names, swaps).
pub mod checks;
/// The class raster, the Cloud-Optimised GeoTIFF, atomic publication.
pub mod cog;
/// A CRS read once through PROJ, carried as `EPSG:n` when it is one, and kept in the state.
pub mod crs;
/// Exclusion layers (`--exclude`): vectors and raster masks burnt onto each tile.
pub mod exclude;
/// Size, times and inode: what says a file changed, without reading it.
pub mod fingerprint;
/// A new GeoPackage's R-trees written whole after its features, not box by box by SQLite.
pub(crate) mod gpkg_index;
/// A digest of what a TIFF's directories say, block tables aside (the kept VRT's check).
pub(crate) mod header;
/// The first image directory of a TIFF, read from its own bytes (for the direct reader).
pub(crate) mod ifd;
/// VRT mosaics of plain GeoTIFFs read as painted pieces over one block cache.
pub(crate) mod mosaic;
/// `nearest`: the k nearest touchdown points through a layer's spatial index.
pub mod nearest;
/// The zones in PostGIS: tables, indexes, and the nightly update in one transaction.
pub mod postgis;
/// A downsampled PNG preview in the class colours.
pub(crate) mod preview;
/// The thread that does a run's PROJ work, started before the inputs are read.
pub mod proj;
/// Direct block reads of plain Float32 GeoTIFFs (offsets, VSI bytes, GDAL's zlib).
pub(crate) mod tiff;
/// OGR output of the zones as polygons with their attributes.
pub(crate) mod vector;
/// A folder mosaic's VRT kept in the `--state` folder, reused while GDAL would build it again.
pub(crate) mod vrt_cache;

pub use crate::algo::tile::fnv;

thread_local! {
    /// GDAL messages gathered on this thread while [`capturing`] runs.
    static CAPTURED: std::cell::RefCell<Option<Vec<String>>> = const { std::cell::RefCell::new(None) };
}

/// Runs `f`, gathering the messages GDAL reports on this thread meanwhile (through the error
/// handler `commands::detect::configure_gdal` installs), e.g. why the VRT builder skipped a file.
/// Inside another `capturing`, the inner one's messages are its own and the outer one goes on
/// gathering after it.
pub fn capturing<T>(f: impl FnOnce() -> T) -> (T, Vec<String>) {
    let outer = CAPTURED.with(|c| c.borrow_mut().replace(Vec::new()));
    let out = f();
    let messages = CAPTURED.with(|c| std::mem::replace(&mut *c.borrow_mut(), outer));
    (out, messages.unwrap_or_default())
}

/// Runs `f` with GDAL's configuration option `key` set to `value` on this thread alone
/// (cleared after, also when `f` panics).
pub(crate) fn with_thread_option<T>(key: &str, value: &str, f: impl FnOnce() -> T) -> T {
    struct Cleared<'a>(&'a str);
    impl Drop for Cleared<'_> {
        fn drop(&mut self) {
            let _ = gdal::config::clear_thread_local_config_option(self.0);
        }
    }
    let _cleared = Cleared(key);
    let _ = gdal::config::set_thread_local_config_option(key, value);
    f()
}

/// Runs `f`, a creation with options this tool made (or `-co` options already checked by
/// `cog::check_cog_options`), without GDAL checking them again: GDAL's check first builds the
/// driver's list of options, and the GeoPackage's and the COG's lists parse every tiling scheme
/// GDAL ships (`/usr/share/gdal/tms_*.json`), about 5 ms a driver on the path of every run.
pub(crate) fn unchecked_options<T>(f: impl FnOnce() -> T) -> T {
    with_thread_option("GDAL_VALIDATE_CREATION_OPTIONS", "NO", f)
}

/// Hands a GDAL message to [`capturing`]; false when nothing is capturing on this thread.
pub fn captured(msg: &str) -> bool {
    CAPTURED.with(|c| match c.borrow_mut().as_mut() {
        Some(v) => {
            v.push(msg.to_string());
            true
        }
        None => false,
    })
}

impl crate::Error {
    /// A GDAL call failed while running (exit 1).
    pub fn gdal(context: impl Into<String>, source: gdal::errors::GdalError) -> Self {
        crate::Error::Library {
            context: context.into(),
            source: Box::new(source),
        }
    }
}

/// Lowers the calling thread's scheduling priority to nice 10, which the threads it starts
/// inherit (GDAL's compression workers are started by the first copy that needs them): they
/// then run on what the rest of the run leaves idle. Lowering one's own priority needs no
/// privilege; a failure only leaves the priority as it was.
pub fn background_priority() {
    // SAFETY: setpriority takes plain integers; on Linux, PRIO_PROCESS with 0 names the calling
    // thread (the nice value is per thread there).
    let _ = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 10) };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_capture_inside_another_keeps_its_own_messages_and_the_outer_goes_on() {
        assert!(!captured("nobody listens"));
        let (inner, outer) = capturing(|| {
            captured("a");
            let (_, inner) = capturing(|| captured("b"));
            captured("c");
            inner
        });
        assert_eq!(inner, ["b"]);
        assert_eq!(outer, ["a", "c"]);
        assert!(!captured("after both"));
    }
}
