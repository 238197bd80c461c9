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

use std::collections::{HashMap, HashSet};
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
    /// A name beside a file that GDAL may read with it (`.aux.xml`, a world file, a mask…:
    /// `io::header::sidecars`), keyed over that file's window: one added, changed or removed
    /// can change what the file reads as.
    #[serde(default)]
    pub sidecar: bool,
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

/// The files GDAL reads for `path`: what GDAL lists for it (a VRT lists its sources), and for
/// each VRT among them what GDAL lists for that one, and so on (GDAL lists a nested VRT, not
/// its sources: a change to those would go unseen).
pub fn gdal_file_list(path: &Path) -> Result<Vec<PathBuf>> {
    let (mut out, mut seen) = (Vec::new(), HashSet::new());
    list_into(path, 0, &mut out, &mut seen)?;
    Ok(out)
}

/// How deep nested VRTs are followed (as `io::mosaic` flattens them).
const MAX_NESTING: usize = 8;

fn list_into(
    path: &Path,
    depth: usize,
    out: &mut Vec<PathBuf>,
    seen: &mut HashSet<PathBuf>,
) -> Result<()> {
    for (i, name) in gdal_list_one(path)?.into_iter().enumerate() {
        if !seen.insert(name.clone()) {
            continue;
        }
        let nested = i > 0 && is_vrt(&name);
        out.push(name.clone());
        if nested {
            if depth >= MAX_NESTING {
                return Err(Error::Input(format!(
                    "{}: VRTs nested more than {MAX_NESTING} deep",
                    path.display()
                )));
            }
            list_into(&name, depth + 1, out, seen)?;
        }
    }
    Ok(())
}

/// Whether GDAL would read `path` as a VRT: named `.vrt`, or (any name but a GeoTIFF's) a
/// file whose text starts as a VRT's.
fn is_vrt(path: &Path) -> bool {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("vrt") => true,
        Some("tif" | "tiff") => false,
        _ if path.to_string_lossy().starts_with("/vsi") => false,
        _ => {
            use std::io::Read;
            let mut head = [0u8; 64];
            let n = File::open(path)
                .and_then(|mut f| f.read(&mut head))
                .unwrap_or(0);
            String::from_utf8_lossy(&head[..n])
                .trim_start()
                .starts_with("<VRTDataset")
        }
    }
}

/// What GDAL lists for `path` (`GDALGetFileList`).
fn gdal_list_one(path: &Path) -> Result<Vec<PathBuf>> {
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

/// The files GDAL reads for the model `r`: [`gdal_file_list`] of what GDAL opens, under the
/// name of the VRT given when that is this run's copy of it (`RasterInfo::listed`).
pub fn model_files(r: &crate::io::RasterInfo) -> Result<Vec<PathBuf>> {
    let mut files = gdal_file_list(&r.path)?;
    for f in files.iter_mut().filter(|f| **f == r.path) {
        *f = r.listed.clone();
    }
    Ok(files)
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
        .map(|path| {
            let path = path.clone();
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
                sidecar: false,
            })
        })
        .collect()
}

/// A file's name as the state keeps it: canonical (GDAL's virtual files as they are).
fn canonical(f: &Path) -> PathBuf {
    if f.to_string_lossy().starts_with("/vsi") {
        return f.to_path_buf();
    }
    std::fs::canonicalize(f).unwrap_or_else(|_| f.to_path_buf())
}

/// The sources of both models of a run (a mosaic's files, or what GDAL lists for a file or
/// VRT, a nested VRT's included), with windows on the DSM's grid, and the sidecars beside
/// them, each keyed over its file's window. The windows of unchanged files come from
/// `previous` only while every sidecar is as it was (a world file moves its file). A model
/// whose folders cannot be listed has every file keyed over the whole raster.
pub fn input_sources(
    dsm: &crate::io::RasterInfo,
    dtm: &crate::io::RasterInfo,
    previous: Option<&Manifest>,
) -> Result<Vec<Source>> {
    let mut models = Vec::new();
    for r in [dsm, dtm] {
        let files = if r.sources.is_empty() {
            model_files(r)?
        } else {
            r.sources.clone()
        };
        let files: Vec<PathBuf> = files.iter().map(|f| canonical(f)).collect();
        let paths: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
        let beside = crate::io::vrt_cache::sidecars_of_each(&paths);
        models.push((r, files, beside));
    }
    let now: Option<HashSet<(&Path, &Fingerprint)>> = models
        .iter()
        .map(|(_, _, b)| b.as_ref())
        .collect::<Option<Vec<_>>>()
        .map(|b| {
            b.into_iter()
                .flatten()
                .flatten()
                .map(|(p, f)| (p.as_path(), f))
                .collect()
        });
    let trusted = previous.filter(|m| {
        let side = m.sources.iter().filter(|s| s.sidecar);
        let then: HashSet<(&Path, &Fingerprint)> =
            side.map(|s| (s.path.as_path(), &s.fingerprint)).collect();
        now.as_ref() == Some(&then)
    });
    let (gt, (w, h)) = (&dsm.geo_transform, (dsm.width, dsm.height));
    let mut all = Vec::new();
    for (r, files, beside) in models {
        let mut found = sources(&files, gt, w, h, trusted)?;
        match &r.pasted {
            Some(pasted) => placed(&mut found, pasted, &r.listed),
            None if r.sources.is_empty() && is_vrt(&r.listed) => painted(&mut found, r, (w, h)),
            None => {}
        }
        let Some(beside) = beside else {
            for s in &mut found {
                (s.window, s.aligned) = ([0, 0, w, h], Some(false));
            }
            all.extend(found);
            continue;
        };
        let mut side = Vec::new();
        for (file, prints) in found.iter().zip(beside) {
            for (path, fingerprint) in prints {
                side.push(Source {
                    path,
                    fingerprint,
                    sidecar: true,
                    ..file.clone()
                });
            }
        }
        all.extend(found);
        all.extend(side);
    }
    Ok(all)
}

/// The sources of a VRT given as such that does more than paste its files (resampling,
/// scaling, nesting): each of its own sources' files keyed over its georeferenced window and
/// where the VRT paints it (`<DstRect>`: a source paints nowhere else, however it resamples),
/// so that a VRT placing a file away from its georeferencing keys the right tiles; a file found
/// only through a nested VRT, or any file of a VRT that does not parse, over the whole raster.
fn painted(sources: &mut [Source], r: &crate::io::RasterInfo, (w, h): (usize, usize)) {
    let windows = painted_windows(&r.path, &r.listed, (w, h));
    let vrt = canonical(&r.listed);
    for s in sources.iter_mut().filter(|s| s.path != vrt) {
        match windows.as_ref().and_then(|m| m.get(&s.path)) {
            Some(p) => {
                let o = s.window;
                s.window = [
                    o[0].min(p[0]),
                    o[1].min(p[1]),
                    o[2].max(p[2]),
                    o[3].max(p[3]),
                ];
            }
            None => (s.window, s.aligned) = ([0, 0, w, h], Some(false)),
        }
    }
}

/// The window `[x0, y0, x1, y1)` each file named by a source of the VRT at `path` is painted
/// in (the union of its `<DstRect>`s, clipped to the raster; the whole raster for a source
/// without one), by canonical name; relative names are relative to `named` (the VRT given,
/// of which `path` may be a copy). `None` when the text does not parse.
fn painted_windows(
    path: &Path,
    named: &Path,
    (w, h): (usize, usize),
) -> Option<HashMap<PathBuf, [usize; 4]>> {
    let text = std::fs::read_to_string(path).ok()?;
    let doc = roxmltree::Document::parse(&text).ok()?;
    let base = crate::io::mosaic::vrt_folder(named);
    let mut out: HashMap<PathBuf, [usize; 4]> = HashMap::new();
    for src in doc.descendants().filter(|n| n.is_element()) {
        let child = |tag: &str| src.children().find(|c| c.has_tag_name(tag));
        let Some(file) = child("SourceFilename") else {
            continue;
        };
        let name = file.text().unwrap_or("").trim();
        let relative = file
            .attributes()
            .any(|a| a.name().eq_ignore_ascii_case("relativeToVRT") && a.value().trim() == "1");
        let name = if relative {
            base.join(name)
        } else {
            PathBuf::from(name)
        };
        let clamp = |v: f64, hi: usize| v.max(0.0).min(hi as f64);
        let win = child("DstRect").and_then(|d| {
            let v = |k: &str| {
                d.attribute(k)?
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
            };
            let (x, y) = (v("xOff")?, v("yOff")?);
            let (x1, y1) = (x + v("xSize")?, y + v("ySize")?);
            Some([
                clamp(x.floor(), w) as usize,
                clamp(y.floor(), h) as usize,
                clamp(x1.ceil(), w) as usize,
                clamp(y1.ceil(), h) as usize,
            ])
        });
        let win = win.unwrap_or([0, 0, w, h]);
        let b = out.entry(canonical(&name)).or_insert(win);
        *b = [
            b[0].min(win[0]),
            b[1].min(win[1]),
            b[2].max(win[2]),
            b[3].max(win[3]),
        ];
    }
    Some(out)
}

/// The sources of a VRT whose files its plan pastes (`RasterInfo::pasted`): each file's
/// window is where the VRT paints it (its georeferencing may say otherwise), on the grid by
/// construction. Any other file GDAL lists for the VRT but the VRT itself (a nested VRT, say)
/// is not known to be read value for value: it is marked off the grid, so that tiles do not
/// take their rings from their neighbours (`rims_apply`).
fn placed(sources: &mut [Source], pasted: &[(PathBuf, [usize; 4])], vrt: &Path) {
    let windows: HashMap<&Path, [usize; 4]> =
        pasted.iter().map(|(p, w)| (p.as_path(), *w)).collect();
    let vrt = std::fs::canonicalize(vrt).unwrap_or_else(|_| vrt.to_path_buf());
    for s in sources {
        match windows.get(s.path.as_path()) {
            Some(w) => {
                s.window = *w;
                s.aligned = Some(true);
            }
            None if s.path == vrt => {}
            None => s.aligned = Some(false),
        }
    }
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
    let (gt, wkt) = (dsm.geo_transform, dsm.crs.as_ref().map(|c| &c.wkt));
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
/// folder mosaics (built here) of files on the run's pixel grid, or VRTs whose plan pastes
/// their files' pixels as they are (`RasterInfo::pasted`), so a pixel reads the same in a
/// tile's core as in its neighbour's ring. Anything else (a VRT that resamples, scales or
/// nests) keys tiles by the files their padded window touches.
pub fn rims_apply(
    dsm: &crate::io::RasterInfo,
    dtm: &crate::io::RasterInfo,
    sources: &[Source],
) -> bool {
    let pastes = |r: &crate::io::RasterInfo| !r.sources.is_empty() || r.pasted.is_some();
    pastes(dsm) && pastes(dtm) && sources.iter().all(|s| s.aligned == Some(true))
}

/// The processing tile for a `--state` run on folder mosaics of files on the run's pixel grid:
/// the side, in [`FILE_TILES`] px and accepted by `usable` (a quadtree's blocks must divide
/// it), whose tiles a file's window touches the fewest pixels of, summed over the files. A
/// nightly rerun recomputes the tiles a changed file touches, so this is what one changed file
/// costs: for files on a regular grid a tile that divides their step or is the step itself
/// (ties: the side nearest 1024, the smaller of two), for files too small or irregular for
/// that (333 and 334 px side by side) small tiles that a file straddles by a little. Sides
/// tried: multiples of 16, and the files' own sides, their multiples and their whole
/// divisors. `None` for fewer than two files or any file off the pixel grid (then the
/// default tile).
pub fn tile_for_files(
    sources: &[Source],
    raster: (usize, usize),
    usable: impl Fn(usize) -> bool,
) -> Option<usize> {
    // (A sidecar has its file's window.)
    let files: Vec<&Source> = sources.iter().filter(|s| !s.sidecar).collect();
    if files.len() < 2 || files.iter().any(|s| s.aligned != Some(true)) {
        return None;
    }
    let windows = Windows::of(files.iter().map(|s| s.window), raster);
    let mut sides: Vec<usize> = FILE_TILES.step_by(16).collect();
    let spans = windows.columns.iter().chain(&windows.rows);
    let mut own: Vec<usize> = spans.map(|(a, b)| b - a).collect();
    own.sort_unstable();
    own.dedup();
    // (Files of a mosaic come in a few sizes; a thousand distinct ones add nothing.)
    for &f in own.iter().take(64) {
        let multiples = (1..).map(|k| f * k).take_while(|t| t <= FILE_TILES.end());
        let divisors = (2..=f / FILE_TILES.start())
            .filter(|k| f.is_multiple_of(*k))
            .map(|k| f / k);
        sides.extend(multiples.chain(divisors).filter(|t| FILE_TILES.contains(t)));
    }
    sides.sort_unstable();
    sides.dedup();
    sides.retain(|&t| usable(t));
    sides
        .into_iter()
        .map(|t| (touched_pixels(&windows, t, raster), t.abs_diff(1024), t))
        .min()
        .map(|(_, _, t)| t)
}

/// The processing tile sides [`tile_for_files`] chooses from.
pub const FILE_TILES: std::ops::RangeInclusive<usize> = 256..=2048;

/// The files' windows as pairs of their distinct column and row spans: a mosaic of 10⁵ files
/// has a few hundred of each, so a side's cost takes a division per span and a product per
/// file, where dividing every window for every side was most of the choice's time.
struct Windows {
    columns: Vec<(usize, usize)>,
    rows: Vec<(usize, usize)>,
    /// Each non-empty window as (index in `columns`, index in `rows`).
    pairs: Vec<(u32, u32)>,
}

impl Windows {
    /// `windows` cut to the `w × h` raster (a window kept in a manifest is not trusted to lie
    /// within it); empty ones left out.
    fn of(windows: impl Iterator<Item = [usize; 4]>, (w, h): (usize, usize)) -> Windows {
        let windows: Vec<[usize; 4]> = windows
            .map(|[x0, y0, x1, y1]| [x0, y0, x1.min(w), y1.min(h)])
            .filter(|[x0, y0, x1, y1]| x1 > x0 && y1 > y0)
            .collect();
        let distinct = |spans: Vec<(usize, usize)>| {
            let mut s = spans;
            s.sort_unstable();
            s.dedup();
            s
        };
        let columns = distinct(windows.iter().map(|w| (w[0], w[2])).collect());
        let rows = distinct(windows.iter().map(|w| (w[1], w[3])).collect());
        let at = |spans: &[(usize, usize)], s| spans.binary_search(&s).expect("listed") as u32;
        let pairs = windows
            .iter()
            .map(|w| (at(&columns, (w[0], w[2])), at(&rows, (w[1], w[3]))))
            .collect();
        Windows {
            columns,
            rows,
            pairs,
        }
    }
}

/// The pixels of the `t`-px tiles each window touches (within the `w × h` raster), summed.
fn touched_pixels(windows: &Windows, t: usize, (w, h): (usize, usize)) -> u64 {
    // Along one axis: from the first tile's start to the last tile's end, inside the raster.
    let span =
        |n: usize| move |&(a, b): &(usize, usize)| (((b - 1) / t + 1) * t).min(n) - a / t * t;
    let across: Vec<u64> = windows
        .columns
        .iter()
        .map(span(w))
        .map(|s| s as u64)
        .collect();
    let down: Vec<u64> = windows.rows.iter().map(span(h)).map(|s| s as u64).collect();
    windows
        .pairs
        .iter()
        .map(|&(c, r)| across[c as usize] * down[r as usize])
        .sum()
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
                    sidecar: false,
                });
            }
        }
        out
    }

    /// `nx × ny` files splitting a `w × h` raster as evenly as whole pixels allow (2000 px in
    /// six: 333, 334, 333, …), as `landing-sites synth --tiles` does.
    fn split(nx: usize, ny: usize, w: usize, h: usize) -> Vec<Source> {
        let one = grid_of(w, h, w, h).remove(0);
        let at = |i: usize, j: usize| Source {
            window: [i * w / nx, j * h / ny, (i + 1) * w / nx, (j + 1) * h / ny],
            ..one.clone()
        };
        (0..ny)
            .flat_map(|j| (0..nx).map(move |i| (i, j)))
            .map(|(i, j)| at(i, j))
            .collect()
    }

    fn chosen(files: &[Source]) -> Option<usize> {
        tile_for_files(files, extent(files), |_| true)
    }

    fn cost(files: &[Source], t: usize) -> u64 {
        touched_pixels(
            &Windows::of(files.iter().map(|s| s.window), extent(files)),
            t,
            extent(files),
        )
    }

    /// The raster the files cover.
    fn extent(files: &[Source]) -> (usize, usize) {
        let w = files.iter().map(|s| s.window[2]).max().unwrap();
        (w, files.iter().map(|s| s.window[3]).max().unwrap())
    }

    /// The pixels of the files: what a changed file cannot cost less than.
    fn area(files: &[Source]) -> u64 {
        let size = |[x0, y0, x1, y1]: [usize; 4]| ((x1 - x0) * (y1 - y0)) as u64;
        files.iter().map(|s| size(s.window)).sum()
    }

    #[test]
    fn tiles_on_a_regular_grid_of_files_divide_the_files() {
        // EA 5 km tiles at 1 m, 2 m, 0.5 m; 500 px and 768 px files (one file, one tile);
        // 1000 px files: a changed file recomputes itself alone, and of the sides that do
        // so, the one nearest 1024.
        for (f, w, h, t) in [
            (5000, 20000, 15000, 1000),
            (2500, 10000, 9000, 1250),
            (10000, 30000, 30000, 1000),
            (500, 5200, 3100, 500),
            (768, 5200, 3100, 768),
            (1000, 6000, 6000, 1000),
        ] {
            let files = grid_of(f, f, w, h);
            assert_eq!(chosen(&files), Some(t), "{f}-px files");
            assert_eq!(cost(&files, t), area(&files), "{f}-px files, tile {t}");
        }
        // 200 px and 400 × 300 px files: the side with the fewest pixels touched of every
        // side, by brute force.
        for files in [grid_of(200, 200, 5200, 3100), grid_of(400, 300, 4000, 3000)] {
            let t = chosen(&files).unwrap();
            let best = FILE_TILES.map(|t| cost(&files, t)).min().unwrap();
            assert_eq!(cost(&files, t), best, "tile {t}");
        }
        // A file off the pixel grid, a single file: the default.
        let mut off = grid_of(1000, 1000, 4000, 4000);
        off[2].aligned = Some(false);
        assert_eq!(chosen(&off), None);
        assert_eq!(chosen(&grid_of(4000, 4000, 4000, 4000)), None);
        // A window reaching past the raster (a damaged manifest) is cut to it, not counted
        // past it nor allowed to wrap the sum round.
        let mut past = grid_of(1000, 1000, 4000, 4000);
        past[0].window = [3000, 3000, 9000, 9000];
        past[1].window = [5000, 0, 6000, 1000];
        let mut cut = past.clone();
        cut[0].window = [3000, 3000, 4000, 4000];
        cut[1].window = [0, 0, 0, 0];
        let t = tile_for_files(&past, (4000, 4000), |_| true);
        assert_eq!(t, tile_for_files(&cut, (4000, 4000), |_| true));
        let of = |f: &[Source]| Windows::of(f.iter().map(|s| s.window), (4000, 4000));
        for t in [256, 1000, 2048] {
            assert_eq!(
                touched_pixels(&of(&past), t, (4000, 4000)),
                touched_pixels(&of(&cut), t, (4000, 4000))
            );
        }
        // Only the sides the method can use (a quadtree's blocks must divide them).
        let files = grid_of(1000, 1000, 6000, 6000);
        let t = tile_for_files(&files, extent(&files), |t| t.is_multiple_of(256)).unwrap();
        assert!(t.is_multiple_of(256), "{t}");
    }

    #[test]
    fn tiles_over_uneven_files_cost_a_changed_file_little() {
        // The synthetic default in 6 × 6 files (333/334 × 250 px): on the files' grid only
        // 1000-px tiles fit, twelve files to a tile; the 3 × 3 mosaic of 2000 px (666/667 px
        // files): 1333 fits, four files to a tile, and 1024-px tiles put the middle file in
        // all four.
        for (nx, ny, w, h) in [(6, 6, 2000, 1500), (3, 3, 2000, 2000), (7, 5, 6000, 4000)] {
            let files = split(nx, ny, w, h);
            let t = chosen(&files).unwrap();
            let c = cost(&files, t);
            let brute = FILE_TILES.map(|t| cost(&files, t)).min().unwrap();
            // Within 10 % of the best of every side, and under half of the default's.
            assert!(
                c * 10 <= brute * 11,
                "{nx} × {ny}: tile {t}, {c} against {brute}"
            );
            assert!(c * 2 <= cost(&files, 1024), "{nx} × {ny}: tile {t}");
        }
    }
}
