//! Incremental, resumable runs (`detect --state DIR`): what a later run can reuse.
//!
//! ```text
//! DIR/lock            flock'ed for the whole run: a second run on DIR refuses
//! DIR/manifest.json   version, parameters, grid, every source file's fingerprint and window,
//!                     and what was last published (output fingerprint, run key)
//! DIR/tiles/tile-N.bin  each processing tile's first pass, prefixed by its input key
//! DIR/mosaic-dsm.json   a folder mosaic's VRT and its files' fingerprints (`io::vrt_cache`)
//! DIR/classes.tif       the last run's class raster, and DIR/classes.json what it holds
//!                       (`commands::kept_classes`)
//! ```
//! A tile's *input key* hashes the tool version, the parameters, the grid and the fingerprints
//! of the source files its padded window touches, so a tile is reused exactly when nothing it
//! was computed from changed; a tile file that is torn or corrupt fails its checksum and is
//! recomputed. The tiles are an `engine::DirScratch` with keys: written to a temporary name and
//! renamed, so a killed run leaves only whole tiles behind, and the next run resumes from them.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use crate::algo::grid::{Rect, TileGrid};
use crate::error::{Error, Result};

pub use crate::io::fingerprint::Fingerprint;

/// A source file of one model and the pixels of the run's grid it covers `[x0, y0, x1, y1)`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Source {
    pub path: PathBuf,
    pub fingerprint: Fingerprint,
    pub window: [usize; 4],
    /// Whether the file lies on the run's pixel grid (same cell size, whole-pixel offset):
    /// then its pixels are read value for value in any window (see [`rims_apply`]). `None` in
    /// a manifest written before it was recorded.
    #[serde(default)]
    pub aligned: Option<bool>,
}

#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Published {
    pub out: PathBuf,
    /// Every file the run published but the summary (the COG and its side files, the zones
    /// file, the preview and its side files) as it left them, the outputs also under the names
    /// given (a symlink pointed elsewhere since is a change): a rerun with nothing to do is up
    /// to date only while each is still there unchanged. `None` in states written before it
    /// was recorded (such a state's next run publishes again).
    #[serde(default)]
    pub outputs: Option<Vec<(PathBuf, Option<Fingerprint>)>>,
    pub run_key: u64,
    /// The summary JSON of the run that published, re-emitted when a rerun has nothing to do.
    pub summary: Option<serde_json::Value>,
}

#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    pub version: String,
    /// Hash of version, parameters, grid and cell size: tiles made under another base are void.
    pub base_key: u64,
    pub sources: Vec<Source>,
    pub published: Option<Published>,
}

pub use crate::io::fnv;

/// An open, locked state directory.
pub struct State {
    dir: PathBuf,
    _lock: File,
    pub previous: Option<Manifest>,
    /// The kept class raster's size and XXH3, read on a thread from the moment the state is
    /// opened (`kept_classes`): the run resolves its inputs meanwhile.
    kept_digest: std::sync::Mutex<Option<super::kept_classes::Digesting>>,
}

impl State {
    /// Opens (creating) `dir` and takes its lock; refuses when another run holds it.
    pub fn open(dir: &Path) -> Result<State> {
        std::fs::create_dir_all(dir.join("tiles")).map_err(|e| {
            Error::Input(format!(
                "cannot create the state directory {}: {e}",
                dir.display()
            ))
        })?;
        let lock_path = dir.join("lock");
        let lock = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| Error::io(format!("opening {}", lock_path.display()), e))?;
        // An exclusive lock (flock on Linux): the kernel releases it when the process ends,
        // however it ends (SIGKILL included), so a crash never leaves the state locked.
        if lock.try_lock().is_err() {
            return Err(Error::Runtime(format!(
                "another landing-sites run is using the state directory {} (its lock {} is held); wait for it to finish",
                dir.display(),
                lock_path.display()
            )));
        }
        let previous = std::fs::read(dir.join("manifest.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        Ok(State {
            dir: dir.to_path_buf(),
            _lock: lock,
            previous,
            kept_digest: std::sync::Mutex::new(super::kept_classes::start_digest(dir)),
        })
    }

    /// The size and XXH3 of the kept class raster as it was when the state was opened (once).
    pub fn kept_digest(&self) -> Option<(u64, u64)> {
        let digesting = self.kept_digest.lock().ok()?.take()?;
        digesting.join().ok()?.ok()
    }

    /// The state folder itself (folder mosaics' VRTs are kept in it: `io::vrt_cache`).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn tiles_dir(&self) -> PathBuf {
        self.dir.join("tiles")
    }

    /// Where each tile's zones are kept (`--zones`), see [`ZoneFiles`].
    pub fn zones_dir(&self) -> PathBuf {
        self.dir.join("zones")
    }

    /// Removes every tile and every kept zone (the parameters, grid or version changed).
    pub fn clear_tiles(&self) -> Result<()> {
        for d in [self.tiles_dir(), self.zones_dir()] {
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d)
                .map_err(|e| Error::io(format!("recreating {}", d.display()), e))?;
        }
        Ok(())
    }

    /// Writes the manifest atomically.
    pub fn save(&self, m: &Manifest) -> Result<()> {
        let bytes = serde_json::to_vec_pretty(m).expect("manifest serialises");
        crate::engine::atomic::write(&self.dir.join("manifest.json"), &bytes)
    }
}

/// The files GDAL reads for `path` (a VRT lists its sources), minus `exclude` (a mosaic VRT
/// built by this run, whose sources are listed instead).
pub fn gdal_file_list(path: &Path) -> Result<Vec<PathBuf>> {
    let ds = gdal::Dataset::open(path)
        .map_err(|e| Error::gdal(format!("opening {}", path.display()), e))?;
    let mut out = Vec::new();
    // SAFETY: GDALGetFileList returns a NULL-terminated list of NUL-terminated strings (or
    // NULL) that the caller owns: read up to the terminating NULL, then freed once.
    unsafe {
        let list = gdal_sys::GDALGetFileList(ds.c_dataset());
        if !list.is_null() {
            let mut i = 0;
            while !(*list.add(i)).is_null() {
                let name = std::ffi::CStr::from_ptr(*list.add(i)).to_string_lossy();
                out.push(PathBuf::from(name.into_owned()));
                i += 1;
            }
            gdal_sys::CSLDestroy(list);
        }
    }
    Ok(out)
}

/// The window of the run's grid (geotransform `gt`, `w × h`) covered by raster `path`.
fn window_of(path: &Path, gt: &[f64; 6], w: usize, h: usize) -> ([usize; 4], bool) {
    let whole = ([0, 0, w, h], false);
    let Ok(ds) = gdal::Dataset::open(path) else {
        return whole;
    };
    let Ok(sgt) = ds.geo_transform() else {
        return whole;
    };
    let (sw, sh) = ds.raster_size();
    let px = |x: f64| (x - gt[0]) / gt[1];
    let py = |y: f64| (y - gt[3]) / gt[5];
    let (xa, xb) = (px(sgt[0]), px(sgt[0] + sw as f64 * sgt[1]));
    let (ya, yb) = (py(sgt[3]), py(sgt[3] + sh as f64 * sgt[5]));
    let clamp = |v: f64, hi: usize| v.max(0.0).min(hi as f64) as usize;
    let whole_px = |v: f64| (v - v.round()).abs() < 1e-6;
    let same = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs();
    let aligned = whole_px(xa)
        && whole_px(ya)
        && same(sgt[1], gt[1])
        && same(sgt[5], gt[5])
        && sgt[2] == 0.0
        && sgt[4] == 0.0
        && gt[2] == 0.0
        && gt[4] == 0.0;
    (
        [
            clamp(xa.min(xb).floor(), w),
            clamp(ya.min(yb).floor(), h),
            clamp(xa.max(xb).ceil(), w),
            clamp(ya.max(yb).ceil(), h),
        ],
        aligned,
    )
}

/// The sources of one model with their windows; windows of unchanged files come from the
/// previous manifest, so an unchanged mosaic is not reopened file by file.
pub fn sources(
    files: &[PathBuf],
    gt: &[f64; 6],
    w: usize,
    h: usize,
    previous: Option<&Manifest>,
) -> Result<Vec<Source>> {
    let known: HashMap<&Path, &Source> = previous
        .map(|m| m.sources.iter().map(|s| (s.path.as_path(), s)).collect())
        .unwrap_or_default();
    files
        .iter()
        .map(|f| {
            let path = if f.to_string_lossy().starts_with("/vsi") {
                f.clone()
            } else {
                std::fs::canonicalize(f).unwrap_or_else(|_| f.clone())
            };
            let fingerprint = Fingerprint::of(&path)?;
            let (window, aligned) = match known.get(path.as_path()) {
                Some(Source {
                    fingerprint: f,
                    window,
                    aligned: Some(a),
                    ..
                }) if *f == fingerprint => (*window, *a),
                _ => window_of(&path, gt, w, h),
            };
            Ok(Source {
                path,
                fingerprint,
                window,
                aligned: Some(aligned),
            })
        })
        .collect()
}

/// The sources of both models of a run (a mosaic's files, or what GDAL lists for a file or
/// VRT), with windows on the DSM's grid.
pub fn input_sources(
    dsm: &crate::io::RasterInfo,
    dtm: &crate::io::RasterInfo,
    previous: Option<&Manifest>,
) -> Result<Vec<Source>> {
    let mut all = Vec::new();
    for r in [dsm, dtm] {
        let files = if r.sources.is_empty() {
            gdal_file_list(&r.path)?
        } else {
            r.sources.clone()
        };
        all.extend(sources(
            &files,
            &dsm.geo_transform,
            dsm.width,
            dsm.height,
            previous,
        )?);
    }
    Ok(all)
}

/// What every tile's first pass depends on besides its inputs — version, parameters, grid,
/// georeferencing, cell size, and how pixels are read (each model's nodata and type: a
/// mosaic's, set by its files, changes every tile's values whichever file changed) — as one
/// key; tiles made under another base key are void.
pub fn base_key(
    params: &crate::algo::params::Params,
    grid: &TileGrid,
    (dsm, dtm): (&crate::io::RasterInfo, &crate::io::RasterInfo),
    cell: crate::algo::params::CellSize,
) -> u64 {
    let (gt, wkt) = (dsm.geo_transform, &dsm.wkt);
    let read_as = (dsm.nodata, dtm.nodata, &dsm.data_type, &dtm.data_type);
    let base = serde_json::to_vec(&(crate::VERSION, params, grid, gt, wkt, cell, read_as))
        .expect("serialises");
    fnv(0, &base)
}

/// Each tile's input key: the base key and the fingerprints of the sources its padded window
/// touches.
pub fn tile_keys(grid: &TileGrid, base_key: u64, sources: &[Source]) -> Vec<u64> {
    keys_over(grid, base_key, sources, 1)
}

/// Each tile's core key: the base key and the fingerprints of the sources its core touches.
/// With rims (`algo::rim`) a tile's input key is its core key and the digest of its ring.
pub fn core_keys(grid: &TileGrid, base_key: u64, sources: &[Source]) -> Vec<u64> {
    keys_over(grid, base_key, sources, 0)
}

/// Whether a run's tiles can take their rings from their neighbours' rims: both models are
/// folder mosaics (built here) of files on the run's pixel grid, so a pixel reads the same
/// in a tile's core as in its neighbour's ring. Anything else (a VRT given as such may
/// resample) keys tiles by the files their padded window touches.
pub fn rims_apply(
    dsm: &crate::io::RasterInfo,
    dtm: &crate::io::RasterInfo,
    sources: &[Source],
) -> bool {
    !dsm.sources.is_empty()
        && !dtm.sources.is_empty()
        && sources.iter().all(|s| s.aligned == Some(true))
}

/// The processing tile for a `--state` run on folder mosaics whose files lie on one grid of
/// `gx × gy`-pixel steps (their offsets and sizes, the raster's last row and column aside):
/// the step itself for square files of 256..=1024 px, else a size in 512..=2048 that divides
/// each step or is a multiple of it, nearest 1024 (the smaller on a tie), so that a changed
/// file covers whole tiles and its neighbours' cores not at all. `None` when the files are on
/// no such grid (then the default tile).
pub fn aligned_tile(sources: &[Source], width: usize, height: usize) -> Option<usize> {
    fn gcd(a: usize, b: usize) -> usize {
        if b == 0 {
            a
        } else {
            gcd(b, a % b)
        }
    }
    if sources.len() < 2 || sources.iter().any(|s| s.aligned != Some(true)) {
        return None;
    }
    let (mut gx, mut gy) = (0, 0);
    for s in sources {
        let [x0, y0, x1, y1] = s.window;
        gx = gcd(gx, x0);
        gy = gcd(gy, y0);
        if x1 < width {
            gx = gcd(gx, x1);
        }
        if y1 < height {
            gy = gcd(gy, y1);
        }
    }
    // A step of 0: one file across the whole raster that way; any tile fits it.
    let fits = |t: usize, g: usize| g == 0 || g.is_multiple_of(t) || t.is_multiple_of(g);
    if gx == 0 && gy == 0 {
        return None;
    }
    // Each file, along each axis, inside one tile or on tile edges (a multiple of the steps
    // is not enough when the files are not a regular grid).
    let covers = |t: usize| {
        sources.iter().all(|s| {
            let [x0, y0, x1, y1] = s.window;
            [(x0, x1, width), (y0, y1, height)]
                .into_iter()
                .all(|(a, b, n)| {
                    let edge = |v: usize| v == n || v.is_multiple_of(t);
                    b <= a || a / t == (b - 1) / t || (edge(a) && edge(b))
                })
        })
    };
    // Square files of 256..=1024 px: one file, one tile (nearest 1024 would put 2 × 2 files
    // of 500 px in a tile, and a changed file would recompute four files' worth).
    let step = gx.max(gy);
    if (gx == gy || gx == 0 || gy == 0) && (256..=1024).contains(&step) && covers(step) {
        return Some(step);
    }
    let mut candidates: Vec<usize> = (512..=2048usize)
        .filter(|&t| fits(t, gx) && fits(t, gy))
        .collect();
    candidates.sort_by_key(|&t| (t.abs_diff(1024), t));
    candidates.into_iter().find(|&t| covers(t))
}

/// Keys over the base key and the fingerprints of the sources meeting each tile's core
/// grown by `pad` pixels.
fn keys_over(grid: &TileGrid, base_key: u64, sources: &[Source], pad: usize) -> Vec<u64> {
    let mut keys = vec![base_key; grid.len()];
    let t = grid.tile_size();
    for s in sources {
        let [x0, y0, x1, y1] = s.window;
        if x1 <= x0 || y1 <= y0 {
            continue;
        }
        // Tiles whose grown core ([core.x - pad, core.x + w + pad)) meets [x0, x1).
        let c0 = x0.saturating_sub(pad) / t;
        let c1 = ((x1 - 1 + pad) / t).min(grid.cols() - 1);
        let r0 = y0.saturating_sub(pad) / t;
        let r1 = ((y1 - 1 + pad) / t).min(grid.rows() - 1);
        let fp = serde_json::to_vec(&(&s.path, &s.fingerprint)).expect("serialises");
        for r in r0..=r1 {
            for c in c0..=c1 {
                let i = grid.index(crate::algo::grid::TileId { row: r, col: c });
                keys[i] = fnv(keys[i], &fp);
            }
        }
    }
    keys
}

/// Each tile's zones in a folder of the state, one file a tile: the class window they were
/// computed from, their key (`engine::zones::ZoneReuse`), and the zones (`algo::zone_codec`).
/// Written atomically; a file that does not read back intact is recomputed.
pub struct ZoneFiles {
    dir: PathBuf,
}

impl ZoneFiles {
    pub fn new(dir: PathBuf) -> Result<ZoneFiles> {
        std::fs::create_dir_all(&dir)
            .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
        Ok(ZoneFiles { dir })
    }
    fn path(&self, tile_index: usize) -> PathBuf {
        self.dir.join(format!("zones-{tile_index:08}.bin"))
    }
}

impl crate::engine::zones::ZoneStore for ZoneFiles {
    fn get(&self, tile_index: usize) -> Option<(Rect, u64, crate::algo::zones::ZoneTile)> {
        let bytes = std::fs::read(self.path(tile_index)).ok()?;
        let head: Vec<u64> = bytes
            .get(..40)?
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let depends = Rect {
            x: head[0] as usize,
            y: head[1] as usize,
            w: head[2] as usize,
            h: head[3] as usize,
        };
        let zones = crate::algo::zone_codec::decode(&bytes[40..]).ok()?;
        (depends.w > 0 && depends.h > 0).then_some((depends, head[4], zones))
    }
    fn put(
        &self,
        tile_index: usize,
        depends: Rect,
        key: u64,
        zones: &crate::algo::zones::ZoneTile,
    ) -> Result<()> {
        let mut bytes = Vec::new();
        for v in [depends.x, depends.y, depends.w, depends.h] {
            bytes.extend_from_slice(&(v as u64).to_le_bytes());
        }
        bytes.extend_from_slice(&key.to_le_bytes());
        bytes.extend_from_slice(&crate::algo::zone_codec::encode(zones));
        crate::engine::atomic::write(&self.path(tile_index), &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Files of `fw × fh` px tiling a `w × h` raster (the last row and column cut short).
    fn grid_of(fw: usize, fh: usize, w: usize, h: usize) -> Vec<Source> {
        let mut out = Vec::new();
        for y in (0..h).step_by(fh) {
            for x in (0..w).step_by(fw) {
                out.push(Source {
                    path: PathBuf::from(format!("f_{x}_{y}.tif")),
                    fingerprint: Fingerprint {
                        len: 0,
                        mtime_ns: 0,
                        ctime_ns: 0,
                        ino: 0,
                    },
                    window: [x, y, (x + fw).min(w), (y + fh).min(h)],
                    aligned: Some(true),
                });
            }
        }
        out
    }

    #[test]
    fn tiles_follow_the_files_grid_when_there_is_one() {
        // EA 5 km tiles at 1 m, 2 m, 0.5 m; 500 px and 768 px files (one file, one tile);
        // 200 px files; 400 × 300 px files.
        assert_eq!(
            aligned_tile(&grid_of(5000, 5000, 20000, 15000), 20000, 15000),
            Some(1000)
        );
        assert_eq!(
            aligned_tile(&grid_of(2500, 2500, 10000, 9000), 10000, 9000),
            Some(1250)
        );
        assert_eq!(
            aligned_tile(&grid_of(10000, 10000, 30000, 30000), 30000, 30000),
            Some(1000)
        );
        assert_eq!(
            aligned_tile(&grid_of(500, 500, 5200, 3100), 5200, 3100),
            Some(500)
        );
        assert_eq!(
            aligned_tile(&grid_of(768, 768, 5200, 3100), 5200, 3100),
            Some(768)
        );
        assert_eq!(
            aligned_tile(&grid_of(200, 200, 5200, 3100), 5200, 3100),
            Some(1000)
        );
        assert_eq!(
            aligned_tile(&grid_of(400, 300, 4000, 3000), 4000, 3000),
            Some(1200)
        );
        // A file off the pixel grid, a single file: the default.
        let mut off = grid_of(1000, 1000, 4000, 4000);
        off[2].aligned = Some(false);
        assert_eq!(aligned_tile(&off, 4000, 4000), None);
        assert_eq!(
            aligned_tile(&grid_of(4000, 4000, 4000, 4000), 4000, 4000),
            None
        );
        // A file shifted off the others' grid: 1000 no longer fits.
        let mut odd = grid_of(1000, 1000, 4000, 4000);
        odd[5].window[0] += 7;
        odd[5].window[2] += 7;
        assert_ne!(aligned_tile(&odd, 4000, 4000), Some(1000));
        // Whatever tile is chosen, each file lies inside one tile or on tile edges.
        let mut cases: Vec<(Vec<Source>, usize, usize)> =
            [(1000, 1000), (640, 480), (3000, 1500), (768, 768)]
                .into_iter()
                .map(|(fw, fh)| (grid_of(fw, fh, 9000, 7000), 9000, 7000))
                .collect();
        cases.push((odd, 4000, 4000));
        for (files, w, h) in cases {
            if let Some(t) = aligned_tile(&files, w, h) {
                for f in &files {
                    let [x0, y0, x1, y1] = f.window;
                    for (a, b, n) in [(x0, x1, w), (y0, y1, h)] {
                        let whole = |v: usize| v == n || v.is_multiple_of(t);
                        let inside = a / t == (b - 1) / t;
                        assert!((whole(a) && whole(b)) || inside, "{:?}, tile {t}", f.window);
                    }
                }
            }
        }
    }
}
