//! GDAL inputs: resolving what the user named (a file, a directory or a glob of tiles, a VRT),
//! checking that the DSM and DTM share a grid, and reading padded windows.

use std::ffi::{c_void, CString};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use gdal::raster::GdalDataType;
use gdal::spatial_ref::SpatialRef;
use gdal::Dataset;

use crate::algo::grid::{Rect, Window};
use crate::algo::params::CellSize;
use crate::algo::sample::Sample;
use crate::engine;
use crate::error::{Error, Result};
use crate::io::blocks::BlockCache;
use crate::io::crs::{self, Crs};
use crate::io::mosaic::{Mosaic, MosaicPlan};
use crate::io::tiff::{TiffBlocks, Values};
use crate::io::vrt_cache;

/// File endings taken from a directory of tiles.
pub const TILE_EXTENSIONS: &[&str] = &[
    "tif", "tiff", "asc", "img", "vrt", "bil", "flt", "hgt", "dem",
];

/// One input model (DSM or DTM) as GDAL sees it.
#[derive(Debug, Clone)]
pub struct RasterInfo {
    /// Which model this is ("DSM" or "DTM"), for messages.
    pub role: &'static str,
    /// What the user gave.
    pub given: String,
    /// What GDAL opens: the file itself or the mosaic VRT built for a directory or glob (or,
    /// with `--state`, this run's copy of a VRT given as such without its CRS: `given_vrt`).
    pub path: PathBuf,
    /// The file the model's files are listed from (`state::model_files`) and named by in
    /// messages: `path`, or the VRT given when `path` is this run's copy of it.
    pub listed: PathBuf,
    /// Number of source files (1 unless a directory or glob).
    pub files: usize,
    /// The files of a directory or glob mosaic (empty for a single file or VRT given as such).
    pub sources: Vec<PathBuf>,
    pub width: usize,
    pub height: usize,
    pub geo_transform: [f64; 6],
    /// The CRS, when the raster declares one.
    pub crs: Option<Crs>,
    pub nodata: Nodata,
    pub data_type: String,
    pub block: (usize, usize),
    /// Tiles of a folder or glob that GDAL's VRT builder left out (see `build_vrt`).
    pub skipped: Vec<Skipped>,
    /// A folder mosaic's plan for direct reads, worked out where the mosaic was opened.
    pub plan: PreparedPlan,
    /// A VRT given as such whose plan (with `--state`) pastes its files' pixels as they are
    /// (`io::mosaic`): the window `[x0, y0, x1, y1)` each file is painted in, by canonical
    /// path. Then a pixel reads the same in any window, as in a folder mosaic, and a changed
    /// file changes only its window (`state::input_sources`).
    pub pasted: Option<Windows>,
    /// A unit type on its band that is not known to be metres, taken as metres
    /// (`checks::height_values`).
    pub unit_warning: Option<String>,
}

/// Files and the windows `[x0, y0, x1, y1)` of a raster they cover.
pub type Windows = Vec<(PathBuf, [usize; 4])>;

/// A mosaic's plan worked out by [`resolve`] on the thread that opened the mosaic: readers
/// then need no GDAL dataset of their own, and their threads skip PROJ's start-up (opening
/// the VRT parses its CRS, unless the state kept it (`io::crs`): 25 ms a thread, measured by
/// `strace -tt`). `None`: not worked out (readers do it).
#[derive(Default)]
pub struct PreparedPlan(Mutex<Option<Option<MosaicPlan>>>);

impl PreparedPlan {
    fn get(&self) -> Option<Option<MosaicPlan>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
    fn take(&self) -> Option<Option<MosaicPlan>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).take()
    }
}

impl Clone for PreparedPlan {
    fn clone(&self) -> Self {
        PreparedPlan(Mutex::new(self.get()))
    }
}

impl std::fmt::Debug for PreparedPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let slot = self.0.lock().unwrap_or_else(|p| p.into_inner());
        f.write_str(match &*slot {
            None => "not prepared",
            Some(None) => "not read directly",
            Some(Some(_)) => "read directly",
        })
    }
}

/// SPEC "nodata": the band's nodata value, compared at the band's precision, or NaN.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Nodata {
    pub value: Option<f64>,
    /// Float32 bands: compare in f32, so a nodata of -3.4028235e38 matches `f32::MIN`.
    pub single: bool,
}

impl Nodata {
    #[inline]
    pub fn is_nodata(&self, v: f64) -> bool {
        v.is_nan()
            || match self.value {
                Some(nd) if self.single => v as f32 == nd as f32,
                Some(nd) => v == nd,
                None => false,
            }
    }
}

fn has_glob_chars(s: &str) -> bool {
    s.contains(['*', '?', '['])
}

/// The files a directory or glob names, sorted (so a mosaic is the same on every run).
fn list_tiles(given: &str) -> Result<Option<Vec<PathBuf>>> {
    if given.starts_with("/vsi") {
        return list_vsi_tiles(given);
    }
    let p = Path::new(given);
    let files: Vec<PathBuf> = if p.is_dir() {
        std::fs::read_dir(p)
            .map_err(|e| Error::Input(format!("cannot list directory {given}: {e}")))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| f.is_file() && is_tile_name(f))
            .collect()
    } else if has_glob_chars(given) && !p.exists() {
        glob::glob(given)
            .map_err(|e| Error::Input(format!("bad glob pattern {given}: {e}")))?
            .filter_map(|r| r.ok())
            .filter(|f| f.is_file())
            .collect()
    } else {
        return Ok(None);
    };
    sorted_tiles(given, files)
}

/// The tiles a listing found, sorted (so a mosaic is the same on every run); none is an error.
fn sorted_tiles(given: &str, mut files: Vec<PathBuf>) -> Result<Option<Vec<PathBuf>>> {
    if files.is_empty() {
        return Err(Error::Input(format!(
            "{given} names no raster files (looked for *.{})",
            TILE_EXTENSIONS.join(", *.")
        )));
    }
    files.sort();
    Ok(Some(files))
}

fn is_tile_name(name: impl AsRef<Path>) -> bool {
    name.as_ref()
        .extension()
        .and_then(|x| x.to_str())
        .is_some_and(|x| TILE_EXTENSIONS.contains(&x.to_ascii_lowercase().as_str()))
}

/// [`list_tiles`] in GDAL's virtual file systems (`/vsizip/tiles.zip`, `/vsitar/…`,
/// `/vsis3/bucket/prefix/`, …): a folder there is listed with `VSIReadDir` (an archive is a
/// folder), a glob matches the names of its folder's listing. `None` for a single file.
fn list_vsi_tiles(given: &str) -> Result<Option<Vec<PathBuf>>> {
    let trimmed = given.trim_end_matches('/');
    let (dir, pattern) = if has_glob_chars(trimmed) {
        let (d, pat) = trimmed.rsplit_once('/').unwrap_or(("", trimmed));
        if has_glob_chars(d) {
            return Err(Error::Input(format!(
                "{given}: a glob in a virtual file system may only match file names, not folders"
            )));
        }
        let pat = glob::Pattern::new(pat)
            .map_err(|e| Error::Input(format!("bad glob pattern {given}: {e}")))?;
        (d.to_string(), Some(pat))
    } else {
        (trimmed.to_string(), None)
    };
    let Ok(names) = gdal::vsi::read_dir(&dir, false) else {
        // Not a folder GDAL can list: a single file (or nothing), opened as such.
        return match pattern {
            Some(_) => Err(Error::Input(format!(
                "{given}: the folder {dir} cannot be listed"
            ))),
            None => Ok(None),
        };
    };
    if pattern.is_none() && names.is_empty() {
        return Ok(None);
    }
    let files: Vec<PathBuf> = names
        .iter()
        .filter_map(|n| n.to_str())
        .filter(|n| match &pattern {
            Some(p) => p.matches(n),
            None => is_tile_name(n),
        })
        .map(|n| PathBuf::from(format!("{dir}/{n}")))
        .collect();
    sorted_tiles(given, files)
}

/// A tile of a folder or glob that GDAL's VRT builder left out of the mosaic, and why.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Skipped {
    pub file: PathBuf,
    pub reason: String,
}

/// Builds a VRT mosaic of `files` at `vrt` with GDAL's own VRT builder (`gdalbuildvrt`), by
/// file name, so that GDAL opens tiles lazily instead of all at once. Returns the files the
/// builder left out (a damaged tile, another CRS or band count), each with GDAL's reason.
fn build_vrt(files: &[PathBuf], vrt: &Path) -> Result<Vec<Skipped>> {
    let (built, messages) = crate::io::capturing(|| build_vrt_raw(files, vrt, &[]));
    built?;
    let text = std::fs::read_to_string(vrt)
        .map_err(|e| Error::io(format!("reading {}", vrt.display()), e))?;
    let dir = vrt.parent().unwrap_or(Path::new("."));
    let in_vrt: std::collections::HashSet<PathBuf> = roxmltree::Document::parse(&text)
        .map_err(|e| Error::Runtime(format!("the mosaic VRT GDAL built is not XML: {e}")))?
        .descendants()
        .filter(|n| n.tag_name().name() == "SourceFilename")
        .filter_map(|n| {
            let name = n.text()?;
            let p = if n.attribute("relativeToVRT") == Some("1") {
                dir.join(name)
            } else {
                PathBuf::from(name)
            };
            Some(std::fs::canonicalize(&p).unwrap_or(p))
        })
        .collect();
    Ok(files
        .iter()
        .filter(|f| !in_vrt.contains(&std::fs::canonicalize(f).unwrap_or_else(|_| f.to_path_buf())))
        .map(|f| {
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            // The builder's last word on the file is its verdict ("… Skipping it").
            let reason = messages
                .iter()
                .rev()
                .find(|m| !name.is_empty() && m.contains(&name))
                .cloned()
                .unwrap_or_else(|| "GDAL's VRT builder left it out".to_string());
            Skipped {
                file: f.clone(),
                reason,
            }
        })
        .collect())
}

/// The mosaic VRT of `files` at `vrt`: the one kept in the state folder `kept` when GDAL's
/// builder would write it again (`vrt_cache`), else built (and then kept for the next run).
/// What [`mosaic_vrt`] knows of a folder mosaic's files with `--state`: their fingerprints
/// (taken before anything was read), and whether the kept VRT was used (then nothing GDAL
/// reads beside the files changed either: `vrt_cache`).
struct Mosaicked {
    prints: Vec<(PathBuf, crate::io::fingerprint::Fingerprint)>,
    kept_vrt: bool,
    /// The VRT's `<SRS>` element, and the CRS kept for it when the VRT was written without
    /// it (`io::crs`).
    srs: Option<(String, Option<Crs>)>,
}

fn mosaic_vrt(
    role: &str,
    files: &[PathBuf],
    vrt: &Path,
    kept: Option<&Path>,
) -> Result<(Vec<Skipped>, Option<Mosaicked>)> {
    let Some(dir) = kept else {
        return Ok((checked_build_vrt(role, files, vrt)?, None));
    };
    let names: Vec<PathBuf> = files
        .iter()
        .map(|f| std::fs::canonicalize(f).unwrap_or_else(|_| f.clone()))
        .collect();
    // Fingerprinted before the build: a file changing during it is then seen as changed.
    let Some(prints) = vrt_cache::fingerprints(&names) else {
        return Ok((checked_build_vrt(role, files, vrt)?, None));
    };
    let work = vrt.parent().unwrap_or(Path::new("."));
    // A changed file whose heights are not metres fails here: the VRT is then built again,
    // and that refuses it.
    let alone = |f: &Path, options: &[String], at: &Path| {
        heights_in_metres(role, std::slice::from_ref(&f.to_path_buf())).is_ok()
            && crate::io::capturing(|| build_vrt_raw(&[f.to_path_buf()], at, options))
                .0
                .is_ok()
    };
    if let Some(r) = vrt_cache::reuse(dir, role, &prints, work, alone) {
        // The CRS this element said last time, when the same GDAL and PROJ read it: then GDAL
        // opens the VRT without it, and PROJ reads nothing.
        let srs = crs::split_srs(&r.vrt).map(|(element, without)| {
            let known = crs::kept(dir, role, element);
            (element.to_string(), known.map(|c| (c, without)))
        });
        let text = match &srs {
            Some((_, Some((_, without)))) => without.as_str(),
            _ => r.vrt.as_str(),
        };
        std::fs::write(vrt, text)
            .map_err(|e| Error::io(format!("writing {}", vrt.display()), e))?;
        log::info!(
            "{role}: the mosaic's VRT kept from the state ({} changed files checked, {} by their \
             tags alone)",
            r.checked,
            r.by_headers
        );
        // Kept again under the files' new fingerprints: checked tonight, not every night.
        if r.checked > 0 {
            vrt_cache::keep(dir, role, prints.clone(), r.seen, &r.vrt);
        }
        let m = Mosaicked {
            prints,
            kept_vrt: true,
            srs: srs.map(|(e, known)| (e, known.map(|(c, _)| c))),
        };
        return Ok((Vec::new(), Some(m)));
    }
    // Taken before the build; a file's digest is kept only when it did not move during it.
    let seen = vrt_cache::seen(&names);
    let skipped = checked_build_vrt(role, files, vrt)?;
    let text = std::fs::read_to_string(vrt).ok();
    if let (true, Some(seen), Some(text)) = (skipped.is_empty(), seen, &text) {
        vrt_cache::keep(
            dir,
            role,
            prints.clone(),
            vrt_cache::still(&prints, seen),
            text,
        );
    }
    let m = Mosaicked {
        prints,
        kept_vrt: false,
        srs: text
            .as_deref()
            .and_then(crs::split_srs)
            .map(|(e, _)| (e.to_string(), None)),
    };
    Ok((skipped, Some(m)))
}

/// Whether what `role` names holds heights (the DSM, the DTM) and is checked for them; the
/// class rasters `eval` compares do not.
fn holds_heights(role: &str) -> bool {
    matches!(role, "DSM" | "DTM")
}

/// Refuses `band` of `what` unless it holds heights in metres (`checks::height_band`,
/// `checks::height_values`); returns the warning of a unit type it does not know.
fn band_of_heights(what: &str, band: &gdal::raster::RasterBand) -> Result<Option<String>> {
    crate::io::checks::height_band(what, &band.color_interpretation().name())
        .map_err(Error::Input)?;
    crate::io::checks::height_values(what, band.scale(), band.offset(), &band.unit())
        .map_err(Error::Input)
}

/// [`build_vrt`], after [`heights_in_metres`] of every file.
fn checked_build_vrt(role: &str, files: &[PathBuf], vrt: &Path) -> Result<Vec<Skipped>> {
    heights_in_metres(role, files)?;
    build_vrt(files, vrt)
}

/// Refuses the first of `files` (when `role` [`holds_heights`]) whose band 1 does not hold
/// heights in metres ([`band_of_heights`]: a colour channel, values stored scaled, feet). The
/// mosaic's VRT cannot say it for them: GDAL's builder copies the first file's scale and
/// offset, and no unit type. A file GDAL cannot open is left to the builder (which skips it,
/// and says so). The unit types are read from each file's GDAL metadata and `.aux.xml` alone
/// (`GDAL_GEOREF_SOURCES=PAM` while they are opened): asking a GeoTIFF for its unit type
/// otherwise reads its CRS through PROJ first, 1.7 ms a file (36 files in 62 ms against
/// 4.5 ms, `scripts/unit-type-costs.py`).
fn heights_in_metres(role: &str, files: &[PathBuf]) -> Result<()> {
    if !holds_heights(role) {
        return Ok(());
    }
    crate::io::with_thread_option("GDAL_GEOREF_SOURCES", "PAM", || {
        for f in files {
            let Ok(ds) = Dataset::open(f) else { continue };
            let Ok(band) = ds.rasterband(1) else { continue };
            band_of_heights(&format!("the mosaic's file {}", f.display()), &band)?;
        }
        Ok(())
    })
}

/// A folder mosaic's plan for direct reads; with `--state` (`kept`), the files unchanged
/// since the last run described from the layouts kept there (only when the kept VRT was
/// used: else a sidecar may have changed what GDAL reads of them), and this run's kept for
/// the next.
fn mosaic_plan(
    ds: &Dataset,
    path: &Path,
    role: &str,
    kept: Option<&Path>,
    m: Option<Mosaicked>,
) -> Result<Option<MosaicPlan>> {
    let (Some(dir), Some(m)) = (kept, m) else {
        return MosaicPlan::open(ds, path);
    };
    let known = match m.kept_vrt {
        true => vrt_cache::kept_layouts(dir, role).0,
        false => Vec::new(),
    };
    let had = known.len();
    let layouts = crate::io::mosaic::Layouts::new(known, &m.prints);
    let (plan, layouts) = plan_told(ds, path, role, layouts)?;
    if let Some(l) = layouts {
        if l.reused != l.found.len() || had != l.found.len() {
            vrt_cache::keep_layouts(dir, role, &l.found, &[]);
        }
    }
    Ok(plan)
}

/// [`MosaicPlan::open_with`] `layouts`, and what `-v` says of them; the layouts only with a
/// plan.
fn plan_told(
    ds: &Dataset,
    path: &Path,
    role: &str,
    layouts: crate::io::mosaic::Layouts,
) -> Result<(Option<MosaicPlan>, Option<crate::io::mosaic::Layouts>)> {
    let (plan, layouts) = MosaicPlan::open_with(ds, path, Some(layouts))?;
    let layouts = layouts.filter(|_| plan.is_some());
    if let Some(l) = &layouts {
        log::info!(
            "{role}: {} files' layouts kept from the state, {} read",
            l.reused,
            l.found.len() - l.reused
        );
    }
    Ok((plan, layouts))
}

/// The CRS of the model open as `ds`: the one the state kept for its VRT's `<SRS>` element
/// when `srs` holds it, else read through PROJ (and, with `--state`, kept for that element).
fn model_crs(
    ds: &Dataset,
    role: &str,
    kept: Option<&Path>,
    srs: Option<(String, Option<Crs>)>,
) -> Option<Crs> {
    if let Some((_, Some(known))) = srs {
        log::info!("{role}: the CRS kept from the state ({})", known.name);
        return Some(known);
    }
    let read = ds
        .spatial_ref()
        .ok()
        .and_then(|s| Crs::of(&s).ok())
        .filter(|c| !c.wkt.is_empty());
    if let (Some(dir), Some((element, _)), Some(c)) = (kept, &srs, &read) {
        crs::keep(dir, role, element, c);
    }
    read
}

/// A VRT given as such, with `--state` (`dir`): its `<SRS>` element, with the CRS kept for it
/// when the same GDAL and PROJ read it last time (`io::crs::kept`), and what GDAL is to open.
/// With a kept CRS, a copy of the VRT in `workdir` without the element (sources named from
/// any folder: [`movable_vrt`]), so that PROJ reads nothing (GDAL parses a VRT's CRS on every
/// open: 30 ms a thread); else the VRT itself, whose CRS is then kept for the next run.
/// Anything that is not such a VRT is opened as it is.
fn given_vrt(
    role: &str,
    vrt: &Path,
    workdir: &Path,
    dir: &Path,
) -> (PathBuf, Option<(String, Option<Crs>)>) {
    let as_is = (vrt.to_path_buf(), None);
    let is_vrt = vrt
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("vrt"));
    if !is_vrt || vrt.to_string_lossy().starts_with("/vsi") {
        return as_is;
    }
    let Ok(text) = std::fs::read_to_string(vrt) else {
        return as_is;
    };
    let Some((element, without)) = crs::split_srs(&text) else {
        return as_is;
    };
    let known = crs::kept(dir, role, element);
    let base = crate::io::mosaic::vrt_folder(vrt);
    let copy = workdir.join(format!("{}-given.vrt", role.to_ascii_lowercase()));
    let moved = known
        .is_some()
        .then(|| movable_vrt(&without, &base))
        .flatten();
    match moved.map(|t| std::fs::write(&copy, t)) {
        Some(Ok(())) => (copy, Some((element.to_string(), known))),
        _ => (vrt.to_path_buf(), Some((element.to_string(), None))),
    }
}

/// The text of a VRT in folder `base` readable from any folder: every `<SourceFilename>` or
/// `<SourceDataset>` relative to the VRT named by `base` joined to it, as GDAL joins them
/// (`base` made absolute; the working folder when empty); `None` when the text does not parse
/// or names anything else relative to the VRT.
fn movable_vrt(text: &str, base: &Path) -> Option<String> {
    let doc = roxmltree::Document::parse(text).ok()?;
    let base = match base.as_os_str().is_empty() {
        true => std::env::current_dir().ok()?,
        false => std::path::absolute(base).ok()?,
    };
    let esc = |v: &str| {
        v.replace('&', "&amp;")
            .replace('<', "&lt;")
            .replace('>', "&gt;")
            .replace('"', "&quot;")
    };
    let (mut out, mut at) = (String::with_capacity(text.len()), 0);
    for n in doc.descendants().filter(|n| n.is_element()) {
        let is_rel = |a: &roxmltree::Attribute| a.name().eq_ignore_ascii_case("relativeToVRT");
        let Some(rel) = n.attributes().find(is_rel) else {
            continue;
        };
        match rel.value().trim() {
            "0" => continue,
            "1" if matches!(n.tag_name().name(), "SourceFilename" | "SourceDataset") => {}
            _ => return None,
        }
        let tag = n.tag_name().name();
        let name = base.join(n.text().unwrap_or("").trim());
        let mut el = format!("<{tag}");
        for a in n.attributes().filter(|a| !is_rel(a)) {
            el.push_str(&format!(" {}=\"{}\"", a.name(), esc(a.value())));
        }
        el.push_str(&format!(
            " relativeToVRT=\"0\">{}</{tag}>",
            esc(name.to_str()?)
        ));
        let r = n.range();
        out.push_str(&text[at..r.start]);
        out.push_str(&el);
        at = r.end;
    }
    out.push_str(&text[at..]);
    Some(out)
}

/// A mosaic's plan for direct reads while it is open on this thread (it opens every file): a
/// folder mosaic's, and with `--state` a VRT's given as such; for such a VRT, the windows its
/// files are painted in ([`RasterInfo::pasted`]).
fn prepared_plan(
    ds: &Dataset,
    (path, role): (&Path, &str),
    kept: Option<&Path>,
    (files, sources): (usize, &[PathBuf]),
    mosaicked: Option<Mosaicked>,
) -> Result<(PreparedPlan, Option<Windows>)> {
    let direct = crate::io::tiff::direct_reads_enabled();
    let plan = match kept {
        _ if !direct => PreparedPlan::default(),
        _ if files > 1 => PreparedPlan(Mutex::new(Some(mosaic_plan(
            ds, path, role, kept, mosaicked,
        )?))),
        Some(dir) if sources.is_empty() && ds.driver().short_name() == "VRT" => {
            PreparedPlan(Mutex::new(Some(vrt_plan(ds, path, role, dir)?)))
        }
        _ => PreparedPlan::default(),
    };
    let pasted = match (files, plan.get()) {
        (1, Some(Some(p))) => Some(placed_windows(&p, ds.raster_size())),
        _ => None,
    };
    Ok((plan, pasted))
}

/// The windows of the raster (`size`) that `plan` paints its files in, by canonical path.
fn placed_windows(plan: &MosaicPlan, (w, h): (usize, usize)) -> Windows {
    let clamp = |v: i64, hi: usize| v.clamp(0, hi as i64) as usize;
    plan.placements()
        .into_iter()
        .map(|(p, b)| {
            let p = std::fs::canonicalize(&p).unwrap_or(p);
            (
                p,
                [
                    clamp(b[0], w),
                    clamp(b[1], h),
                    clamp(b[2], w),
                    clamp(b[3], h),
                ],
            )
        })
        .collect()
}

/// A VRT given as such, with `--state` (`dir`): its plan for direct reads, made here once for
/// every reader (none of them then opens the VRT, whose CRS each would parse through PROJ),
/// describing the files unchanged since the last run from the layouts kept there — only while
/// the sidecars beside them are unchanged too: one may change what GDAL reads of a file — and
/// this run's kept for the next. A file is fingerprinted when the plan first meets it.
fn vrt_plan(ds: &Dataset, path: &Path, role: &str, dir: &Path) -> Result<Option<MosaicPlan>> {
    let (known, then) = vrt_cache::kept_layouts(dir, role);
    let paths: Vec<&Path> = known.iter().map(|(p, _, _)| p.as_path()).collect();
    let known = match vrt_cache::sidecar_prints(&paths) {
        Some(now) if now == then => known,
        _ => Vec::new(),
    };
    let had = known.len();
    let layouts = crate::io::mosaic::Layouts::fingerprinting(known);
    let (plan, layouts) = plan_told(ds, path, role, layouts)?;
    if let Some(l) = layouts {
        let found: Vec<&Path> = l.found.iter().map(|(p, _, _)| p.as_path()).collect();
        if let Some(sidecars) = vrt_cache::sidecar_prints(&found) {
            if l.reused != l.found.len() || had != l.found.len() || sidecars != then {
                vrt_cache::keep_layouts(dir, role, &l.found, &sidecars);
            }
        }
    }
    Ok(plan)
}

/// GDAL's VRT builder on `files` into `vrt`, with `options` as `gdalbuildvrt` takes them.
fn build_vrt_raw(files: &[PathBuf], vrt: &Path, options: &[String]) -> Result<()> {
    // Raw GDAL calls below do not register drivers by themselves as the safe API does.
    gdal::DriverManager::register_all();
    let names: Vec<CString> = files
        .iter()
        .map(|f| {
            let abs = std::fs::canonicalize(f).unwrap_or_else(|_| f.clone());
            CString::new(abs.to_string_lossy().as_bytes()).expect("path without NUL")
        })
        .collect();
    let mut ptrs: Vec<*mut std::ffi::c_char> = names.iter().map(|c| c.as_ptr() as *mut _).collect();
    ptrs.push(std::ptr::null_mut());
    let dest = CString::new(vrt.to_string_lossy().as_bytes()).expect("path without NUL");
    let args: Vec<CString> = options
        .iter()
        .map(|o| CString::new(o.as_bytes()).expect("option without NUL"))
        .collect();
    let mut argv: Vec<*mut std::ffi::c_char> = args.iter().map(|c| c.as_ptr() as *mut _).collect();
    argv.push(std::ptr::null_mut());
    // SAFETY: every pointer passed lives until the call returns (the NULL-terminated option
    // list is only read); the options and the returned dataset are released here.
    unsafe {
        let opts = gdal_sys::GDALBuildVRTOptionsNew(argv.as_mut_ptr(), std::ptr::null_mut());
        if opts.is_null() {
            return Err(Error::Internal(format!(
                "VRT builder options {options:?} refused"
            )));
        }
        let mut usage_error = 0;
        let ds = gdal_sys::GDALBuildVRT(
            dest.as_ptr(),
            files.len() as i32,
            std::ptr::null_mut(),
            ptrs.as_ptr() as *const *const std::ffi::c_char,
            opts,
            &mut usage_error,
        );
        gdal_sys::GDALBuildVRTOptionsFree(opts);
        if ds.is_null() {
            let msg = last_gdal_message();
            return Err(Error::Input(format!(
                "cannot mosaic the tiles into a VRT: {msg}"
            )));
        }
        gdal_sys::GDALClose(ds);
    }
    Ok(())
}

pub(crate) fn last_gdal_message() -> String {
    // SAFETY: CPLGetLastErrorMsg returns a pointer to a thread-local, NUL-terminated string.
    unsafe {
        let p = gdal_sys::CPLGetLastErrorMsg();
        if p.is_null() {
            String::new()
        } else {
            std::ffi::CStr::from_ptr(p).to_string_lossy().into_owned()
        }
    }
}

/// The largest storage block a model may have: every reader decodes whole blocks, so a file
/// declaring one huge block would take that much memory per reader.
pub const MAX_BLOCK_BYTES: u64 = 256 << 20;

/// Opens what the user named for `role`, building a mosaic VRT in `workdir` when it is a
/// directory or a glob.
pub fn resolve(role: &'static str, given: &str, workdir: &Path) -> Result<RasterInfo> {
    resolve_kept(role, given, workdir, None)
}

/// [`resolve`], keeping a folder mosaic's VRT in `kept` (the `--state` folder) between runs.
pub fn resolve_kept(
    role: &'static str,
    given: &str,
    workdir: &Path,
    kept: Option<&Path>,
) -> Result<RasterInfo> {
    let (mut skipped, mut mosaicked) = (Vec::new(), None);
    let (path, files, sources) = match list_tiles(given)? {
        Some(files) if files.len() == 1 => (files[0].clone(), 1, files),
        Some(files) => {
            let vrt = workdir.join(format!("{}-mosaic.vrt", role.to_ascii_lowercase()));
            (skipped, mosaicked) = mosaic_vrt(role, &files, &vrt, kept)?;
            (vrt, files.len() - skipped.len(), files)
        }
        None => {
            let p = PathBuf::from(given);
            if !given.starts_with("/vsi") && !p.exists() {
                return Err(Error::Input(format!(
                    "{role} {given}: no such file or directory"
                )));
            }
            (p, 1, Vec::new())
        }
    };
    // With --state, a VRT given as such: its CRS as for a folder mosaic's VRT (`io::crs`).
    let (listed, mut given_srs) = (path.clone(), None);
    let path = match (kept, sources.is_empty()) {
        (Some(dir), true) => {
            let (p, srs) = given_vrt(role, &path, workdir, dir);
            given_srs = srs;
            p
        }
        _ => path,
    };
    let (opened, messages) = crate::io::capturing(|| Dataset::open(&path));
    let ds = opened.map_err(|e| {
        // GDAL's own words when it said any; when it said nothing, say what that means.
        let reason = match messages.last() {
            Some(m) => m.clone(),
            None if e.to_string().contains("''") => {
                "GDAL recognises no raster format in it (damaged, or not a raster)".to_string()
            }
            None => e.to_string(),
        };
        Error::Input(format!(
            "{role} {given} cannot be opened as a raster: {reason}"
        ))
    })?;
    if ds.raster_count() < 1 {
        return Err(Error::Input(format!("{role} {given} has no raster band")));
    }
    let (width, height) = ds.raster_size();
    let geo_transform = ds.geo_transform().map_err(|_| {
        Error::Input(format!(
            "{role} {given} has no geotransform: cell sizes are unknown"
        ))
    })?;
    let srs = mosaicked.as_mut().and_then(|m| m.srs.take()).or(given_srs);
    let crs = model_crs(&ds, role, kept, srs);
    let band = ds
        .rasterband(1)
        .map_err(|e| Error::gdal(format!("{role} band 1"), e))?;
    let data_type = band.band_type();
    let unit_warning = match holds_heights(role) {
        true => band_of_heights(&format!("the {role} {given}"), &band)?,
        false => None,
    };
    // A plain GeoTIFF whose block tables cannot be right is refused now, before any work.
    if data_type == GdalDataType::Float32 {
        TiffBlocks::open(&ds, &path, Values::NodataAsNan, false)
            .map_err(|e| Error::Input(format!("{role} {e}")))?;
    }
    let (bw, bh) = band.block_size();
    let block_bytes = (bw as u64)
        .saturating_mul(bh as u64)
        .saturating_mul(data_type.bytes() as u64);
    if block_bytes > MAX_BLOCK_BYTES {
        return Err(Error::Input(format!(
            "{role} {given} is stored in blocks of {bw} × {bh} pixels ({} MiB each): too large to read in bounded memory (at most {} MiB a block); rewrite it tiled, e.g. `gdal_translate -co TILED=YES in.tif out.tif`",
            block_bytes >> 20,
            MAX_BLOCK_BYTES >> 20
        )));
    }
    let (plan, pasted) = prepared_plan(&ds, (&path, role), kept, (files, &sources), mosaicked)?;
    Ok(RasterInfo {
        role,
        given: given.to_string(),
        path,
        listed,
        files,
        sources,
        plan,
        pasted,
        width,
        height,
        geo_transform,
        crs,
        nodata: Nodata {
            value: band.no_data_value(),
            single: data_type == GdalDataType::Float32,
        },
        data_type: data_type.name(),
        block: band.block_size(),
        skipped,
        unit_warning,
    })
}

fn fmt_gt(gt: &[f64; 6]) -> String {
    format!(
        "[{}, {}, {}, {}, {}, {}]",
        gt[0], gt[1], gt[2], gt[3], gt[4], gt[5]
    )
}

/// How messages name a raster's CRS.
pub fn crs_name(r: &RasterInfo) -> String {
    r.crs
        .as_ref()
        .map_or_else(|| "no CRS".to_string(), |c| c.name.clone())
}

/// The checks of SPEC "Inputs": same size, geotransform and CRS; no rotation; metric cells.
/// Returns the cell size in metres and a warning when neither model declares a CRS.
pub fn check_pair(dsm: &RasterInfo, dtm: &RasterInfo) -> Result<(CellSize, Option<String>)> {
    same_grid(
        dsm,
        dtm,
        "(the DSM and DTM must share size, geotransform and CRS)",
    )
    .map_err(|e| match (e, onto_dsm_grid(dsm, dtm)) {
        (Error::Input(m), Some(hint)) => Error::Input(format!("{m}; {hint}")),
        (e, _) => e,
    })?;
    metric_cell_size(dsm, dtm)
}

/// The `gdalwarp` command that puts a DTM file on the DSM's grid (its extent, size and CRS):
/// what a refusal of two grids suggests. `None` when the DSM's grid is not north-up (its own
/// refusal says so) or the DTM is a folder or glob mosaic (a command over its files would be
/// long; the same options apply).
fn onto_dsm_grid(dsm: &RasterInfo, dtm: &RasterInfo) -> Option<String> {
    let g = &dsm.geo_transform;
    if g[2] != 0.0 || g[4] != 0.0 || !dtm.sources.is_empty() {
        return None;
    }
    let (x0, x1) = (g[0], g[0] + dsm.width as f64 * g[1]);
    let (y0, y1) = (g[3], g[3] + dsm.height as f64 * g[5]);
    let srs = match (&dsm.crs, &dtm.crs) {
        (Some(c), Some(d)) if c.wkt != d.wkt => match c.epsg {
            Some(code) => format!(" -t_srs EPSG:{code}"),
            // (GDAL takes a raster file's CRS from its path.)
            None if dsm.sources.is_empty() => format!(" -t_srs {}", shell_quoted(&dsm.given)),
            None => return None,
        },
        _ => String::new(),
    };
    Some(format!(
        "to put the DTM on the DSM's grid: `gdalwarp -te {} {} {} {} -ts {} {}{srs} -r bilinear {} dtm-on-dsm-grid.tif`",
        x0.min(x1),
        y0.min(y1),
        x0.max(x1),
        y0.max(y1),
        dsm.width,
        dsm.height,
        shell_quoted(&dtm.given)
    ))
}

/// `s` in single quotes for a POSIX shell, a single quote in it written `'\''`.
fn shell_quoted(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Refuses two rasters that are not on one north-up grid in one CRS; `both` ends each message.
pub fn same_grid(dsm: &RasterInfo, dtm: &RasterInfo, both: &str) -> Result<()> {
    if (dsm.width, dsm.height) != (dtm.width, dtm.height) {
        return Err(Error::Input(format!(
            "{} {} is {}×{} pixels but {} {} is {}×{} {both}",
            dsm.role, dsm.given, dsm.width, dsm.height, dtm.role, dtm.given, dtm.width, dtm.height
        )));
    }
    for r in [dsm, dtm] {
        let gt = &r.geo_transform;
        if gt[2] != 0.0 || gt[4] != 0.0 {
            return Err(Error::Input(format!(
                "{} {} has a rotated geotransform {}; warp it north-up first (gdalwarp)",
                r.role,
                r.given,
                fmt_gt(gt)
            )));
        }
    }
    let (a, b) = (&dsm.geo_transform, &dtm.geo_transform);
    let px = a[1].abs().min(a[5].abs());
    let close = |x: f64, y: f64, tol: f64| (x - y).abs() <= tol;
    let same_gt = close(a[0], b[0], 1e-6 * px)
        && close(a[3], b[3], 1e-6 * px)
        && close(a[1], b[1], 1e-9 * a[1].abs())
        && close(a[5], b[5], 1e-9 * a[5].abs());
    if !same_gt {
        return Err(Error::Input(format!(
            "{} {} has geotransform {} but {} {} has {} {both}",
            dsm.role,
            dsm.given,
            fmt_gt(a),
            dtm.role,
            dtm.given,
            fmt_gt(b)
        )));
    }
    // The same WKT is the same CRS; two WKTs are compared by PROJ.
    let srs = |c: &Crs| SpatialRef::from_wkt(&c.wkt).ok();
    if let (Some(x), Some(y)) = (&dsm.crs, &dtm.crs) {
        let differ = x.wkt != y.wkt && matches!((srs(x), srs(y)), (Some(a), Some(b)) if a != b);
        if differ {
            return Err(Error::Input(format!(
                "{} {} is in CRS {} but {} {} is in {} {both}",
                dsm.role, dsm.given, x.name, dtm.role, dtm.given, y.name
            )));
        }
    }
    Ok(())
}

/// Cell size in metres of two rasters already on the same grid, refusing degrees.
fn metric_cell_size(dsm: &RasterInfo, dtm: &RasterInfo) -> Result<(CellSize, Option<String>)> {
    let a = &dsm.geo_transform;
    let mut warning = None;
    let mut to_metres = 1.0;
    match dsm.crs.as_ref().or(dtm.crs.as_ref()) {
        Some(s) if s.geographic => {
            return Err(Error::Input(format!(
                "{} uses the geographic CRS {}: its cells are in degrees, not metres. Reproject both models to a projected CRS first, e.g. `gdalwarp -t_srs EPSG:27700 in.tif out.tif`",
                dsm.given, s.name
            )));
        }
        Some(s) => {
            let unit = s.unit;
            if unit > 0.0 && (unit - 1.0).abs() > 1e-12 {
                to_metres = unit;
                warning = Some(format!(
                    "the CRS unit is {} ({unit} m): cell sizes are converted to metres; elevations are taken as metres",
                    s.unit_name
                ));
            }
        }
        None => {
            warning = Some(
                "neither the DSM nor the DTM declares a CRS: cell sizes are taken as metres (true for Environment Agency .asc tiles, British National Grid)".to_string(),
            )
        }
    }
    let cell = CellSize::new(a[1].abs() * to_metres, a[5].abs() * to_metres)
        .map_err(|e| Error::Input(format!("DSM {}: unusable cell size: {e}", dsm.given)))?;
    if cell.dx().min(cell.dy()) < MIN_CELL_M {
        return Err(Error::Input(format!(
            "{} {} has cells of {:.3e} × {:.3e} m: no surface model is that fine. Coordinates in degrees (a 1 m cell is about 0.00001°) under a CRS that says metres, or none, look like this: give both models their true CRS (`gdal_edit.py -a_srs EPSG:4326 FILE`) and reproject them to a projected one (`gdalwarp -t_srs EPSG:27700 in.tif out.tif`)",
            dsm.role,
            dsm.given,
            cell.dx(),
            cell.dy()
        )));
    }
    Ok((cell, warning))
}

/// The finest cell accepted, in metres. Surface models from LiDAR come at 0.25–2 m, those from
/// drone photogrammetry at a few centimetres; a cell of a millimetre or less is what degrees
/// give when read as metres (1 m is about 0.00001°, 30 m about 0.0003°): slopes would come out
/// thousands of times too steep and areas a billion times too small, a map of nothing that
/// exits 0 (SPEC "Inputs").
pub const MIN_CELL_M: f64 = 0.001;

/// The pair of inputs, opened by every reading thread for itself.
pub struct GdalInputs {
    pub dsm: RasterInfo,
    pub dtm: RasterInfo,
    /// Each model's mosaic plan, worked out by the first reader and cloned by the others
    /// (working it out opens every file of the mosaic).
    plans: [Mutex<Option<Option<MosaicPlan>>>; 2],
    /// The exclusion layers (`--exclude`), rasterised per tile by each worker.
    exclusion: Option<crate::io::exclude::ExclusionLayers>,
}

impl GdalInputs {
    pub fn new(dsm: RasterInfo, dtm: RasterInfo) -> GdalInputs {
        GdalInputs {
            plans: [Mutex::new(dsm.plan.take()), Mutex::new(dtm.plan.take())],
            dsm,
            dtm,
            exclusion: None,
        }
    }

    /// The same inputs with exclusion layers.
    pub fn with_exclusion(self, layers: crate::io::exclude::ExclusionLayers) -> GdalInputs {
        GdalInputs {
            exclusion: Some(layers),
            ..self
        }
    }
}

/// One reading thread's own dataset of one model: its blocks read directly when the file is a
/// plain GeoTIFF (`tiff`), else through GDAL's `RasterIO` and block cache.
pub struct GdalReader {
    /// GDAL's dataset, for readers that use `RasterIO`.
    ds: Option<Dataset>,
    direct: Option<Direct>,
    nodata: Nodata,
    role: &'static str,
}

/// How a reader reads without `RasterIO`.
enum Direct {
    /// One plain GeoTIFF.
    File(BlockCache<TiffBlocks>),
    /// A VRT mosaic of plain GeoTIFFs.
    Mosaic(Mosaic),
}

/// Decoded blocks one direct reader keeps: two block rows of a reading band
/// (`engine::READ_BAND_PX`) and its halo columns, 512-pixel Float32 blocks, with room to spare.
pub const DIRECT_CACHE_BYTES: usize = 48 << 20;

impl engine::Inputs for GdalInputs {
    type Reader<'a> = GdalReader;
    fn single_precision(&self) -> bool {
        // `single` is set for Float32 bands: every value (and the nodata test, made in f32)
        // is the same in an f32 window.
        self.dsm.nodata.single && self.dtm.nodata.single
    }
    fn reader(&self, model: engine::Model) -> Result<GdalReader> {
        let (r, plan) = match model {
            engine::Model::Dsm => (&self.dsm, &self.plans[0]),
            engine::Model::Dtm => (&self.dtm, &self.plans[1]),
        };
        GdalReader::open_with(r, crate::io::tiff::direct_reads_enabled(), Some(plan))
    }
    fn exclusion(&self) -> Result<Option<Box<dyn engine::Exclusion + '_>>> {
        match &self.exclusion {
            Some(layers) => Ok(Some(Box::new(layers.reader()?))),
            None => Ok(None),
        }
    }
}

impl GdalReader {
    /// Opens a dataset of its own for `r`; with `direct`, a plain GeoTIFF's blocks are read
    /// by `tiff` instead of `RasterIO` (same values, faster: see `tiff`).
    pub fn open(r: &RasterInfo, direct: bool) -> Result<GdalReader> {
        GdalReader::open_with(r, direct, None)
    }

    /// [`GdalReader::open`], taking a mosaic's plan from `shared` (or leaving it there).
    fn open_with(
        r: &RasterInfo,
        direct: bool,
        shared: Option<&Mutex<Option<Option<MosaicPlan>>>>,
    ) -> Result<GdalReader> {
        // A plan already worked out: no dataset to open (nor its CRS to parse).
        if let (true, Some(m)) = (direct, shared) {
            let slot = m.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(Some(plan)) = slot.as_ref() {
                return Ok(GdalReader {
                    ds: None,
                    direct: Some(Direct::Mosaic(Mosaic::new(
                        plan.clone(),
                        DIRECT_CACHE_BYTES,
                    ))),
                    nodata: r.nodata,
                    role: r.role,
                });
            }
        }
        let ds = Dataset::open(&r.path)
            .map_err(|e| Error::gdal(format!("opening {} {}", r.role, r.given), e))?;
        let direct = match direct {
            true => match TiffBlocks::open(&ds, &r.path, Values::NodataAsNan, true)? {
                Some(t) => Some(Direct::File(BlockCache::single(t, DIRECT_CACHE_BYTES))),
                None => {
                    let plan = match shared {
                        Some(m) => {
                            let mut slot = m.lock().unwrap_or_else(|p| p.into_inner());
                            if slot.is_none() {
                                *slot = Some(MosaicPlan::open(&ds, &r.path)?);
                            }
                            slot.clone().flatten()
                        }
                        None => MosaicPlan::open(&ds, &r.path)?,
                    };
                    plan.map(|p| Direct::Mosaic(Mosaic::new(p, DIRECT_CACHE_BYTES)))
                }
            },
            false => None,
        };
        // A direct reader needs GDAL's dataset no more (a national VRT's is large).
        let ds = if direct.is_some() { None } else { Some(ds) };
        Ok(GdalReader {
            ds,
            direct,
            nodata: r.nodata,
            role: r.role,
        })
    }

    /// Whether blocks are read directly (`tiff`, `mosaic`) rather than by `RasterIO`.
    pub fn is_direct(&self) -> bool {
        self.direct.is_some()
    }

    /// Files read directly: 1 for a plain GeoTIFF, the files of a mosaic, 0 for `RasterIO`.
    pub fn direct_files(&self) -> usize {
        match &self.direct {
            None => 0,
            Some(Direct::File(_)) => 1,
            Some(Direct::Mosaic(m)) => m.files(),
        }
    }
}

/// Reads `rect` of band 1 straight into the padded buffer at `(ox, oy)`, as `T`.
fn read_padded<T: Sample>(
    ds: &Dataset,
    (rect, ox, oy): (Rect, usize, usize),
    (pw, ph): (usize, usize),
    buf: &mut [T],
    what: &str,
) -> Result<()> {
    assert_eq!(buf.len(), pw * ph);
    let band = ds
        .rasterband(1)
        .map_err(|e| Error::gdal(what.to_string(), e))?;
    // SAFETY: the destination region (rect.h rows of rect.w values, pw apart, starting at
    // (ox, oy)) lies inside `buf`, which outlives the call. The error state reset and read
    // around it is GDAL's thread-local one.
    let err = unsafe {
        gdal_sys::CPLErrorReset();
        let err = gdal_sys::GDALRasterIOEx(
            band.c_rasterband(),
            gdal_sys::GDALRWFlag::GF_Read,
            rect.x as i32,
            rect.y as i32,
            rect.w as i32,
            rect.h as i32,
            buf.as_mut_ptr().add(oy * pw + ox) as *mut c_void,
            rect.w as i32,
            rect.h as i32,
            if T::SINGLE {
                gdal_sys::GDALDataType::GDT_Float32
            } else {
                gdal_sys::GDALDataType::GDT_Float64
            },
            std::mem::size_of::<T>() as i64,
            (pw * std::mem::size_of::<T>()) as i64,
            std::ptr::null_mut(),
        );
        // A driver may report a damaged block (libtiff's "Decoding error") and still return
        // CE_None with the block partly filled: that is a failure here, never a map.
        if err == gdal_sys::CPLErr::CE_None
            && gdal_sys::CPLGetLastErrorType() >= gdal_sys::CPLErr::CE_Failure
        {
            gdal_sys::CPLErr::CE_Failure
        } else {
            err
        }
    };
    if err != gdal_sys::CPLErr::CE_None {
        return Err(Error::Runtime(format!(
            "{what}: reading pixels {}..{} × {}..{} failed (a damaged or truncated file?): {}",
            rect.x,
            rect.x + rect.w,
            rect.y,
            rect.y + rect.h,
            last_gdal_message()
        )));
    }
    Ok(())
}

impl engine::Reader for GdalReader {
    fn read<T: Sample>(&mut self, window: &Window, buf: &mut [T]) -> Result<()> {
        let (rect, ox, oy) = window.readable();
        self.read_rect(rect, (ox, oy), window.padded_size(), buf)
    }
    fn read_part<T: Sample>(
        &mut self,
        window: &Window,
        (rect, ox, oy): (Rect, usize, usize),
        buf: &mut [T],
    ) -> Result<()> {
        self.read_rect(rect, (ox, oy), window.padded_size(), buf)
    }
}

impl GdalReader {
    /// Reads `rect` into the `pw × ph` buffer at `(ox, oy)`; nodata becomes NaN.
    fn read_rect<T: Sample>(
        &mut self,
        rect: Rect,
        (ox, oy): (usize, usize),
        (stride, ph): (usize, usize),
        buf: &mut [T],
    ) -> Result<()> {
        // A block the direct reader cannot decode is a refusal naming the file, never a guess:
        // GDAL may read such a block (a stream longer than its block, say) into pixels that
        // are not even the same from one read to the next.
        match &mut self.direct {
            // Nodata is already NaN in decoded blocks.
            Some(Direct::File(cache)) => return cache.read_into(0, rect, buf, stride, ox, oy),
            Some(Direct::Mosaic(m)) => m.read_into(rect, buf, stride, ox, oy)?,
            None => {
                let ds = self
                    .ds
                    .as_ref()
                    .expect("a RasterIO reader keeps its dataset");
                read_padded(ds, (rect, ox, oy), (stride, ph), buf, self.role)?
            }
        }
        // SPEC: a pixel equal to the band's nodata (or NaN) is nodata. Only the pixels just read:
        // the rest of the buffer is read by other calls, or outside the raster (NaN already).
        if self.nodata.value.is_some() {
            for row in buf.chunks_exact_mut(stride).skip(oy).take(rect.h) {
                for v in &mut row[ox..ox + rect.w] {
                    if self.nodata.is_nodata(v.to_f64()) {
                        *v = T::NAN;
                    }
                }
            }
        }
        Ok(())
    }
}

/// Reads `rect` of a byte band (a class raster); `what` names the purpose in errors.
pub fn read_classes(
    band: &gdal::raster::RasterBand,
    rect: crate::algo::grid::Rect,
    what: &str,
) -> Result<Vec<u8>> {
    let b = band
        .read_as::<u8>(
            (rect.x as isize, rect.y as isize),
            (rect.w, rect.h),
            (rect.w, rect.h),
            None,
        )
        .map_err(|e| Error::gdal(format!("reading classes for {what}"), e))?;
    Ok(b.data().to_vec())
}

/// A class raster opened by one worker of the radius or zones pass: GDAL datasets are not
/// shared between threads, so each worker opens its own.
pub struct ClassFile {
    ds: Dataset,
    what: &'static str,
}

impl ClassFile {
    /// Opens `path`; `what` names the pass in errors.
    pub fn open(path: &Path, what: &'static str) -> Result<ClassFile> {
        let ds = Dataset::open(path)
            .map_err(|e| Error::gdal(format!("opening the classes for {what}"), e))?;
        Ok(ClassFile { ds, what })
    }
}

impl engine::ClassSource for ClassFile {
    fn read_classes(&mut self, rect: crate::algo::grid::Rect) -> Result<Vec<u8>> {
        let band = self
            .ds
            .rasterband(1)
            .map_err(|e| Error::gdal("class band", e))?;
        read_classes(&band, rect, self.what)
    }
}

/// How a model raster is written: as national LiDAR tiles are (GeoTIFF, DEFLATE with the
/// floating-point predictor, 512-pixel blocks), nodata −9999.
pub const MODEL_NODATA: f64 = -9999.0;

/// Writes `values` (row-major, NaN = nodata) as a Float32 GeoTIFF model raster at `path`.
pub fn write_model(
    path: &Path,
    width: usize,
    height: usize,
    geo_transform: [f64; 6],
    wkt: &str,
    values: &[f32],
) -> Result<()> {
    let driver = gdal::DriverManager::get_driver_by_name("GTiff")
        .map_err(|e| Error::gdal("GTiff driver", e))?;
    let opts = gdal::raster::RasterCreationOptions::from_iter([
        "COMPRESS=DEFLATE",
        "PREDICTOR=3",
        "TILED=YES",
        "BLOCKXSIZE=512",
        "BLOCKYSIZE=512",
        "BIGTIFF=IF_SAFER",
    ]);
    let mut ds = driver
        .create_with_band_type_with_options::<f32, _>(path, width, height, 1, &opts)
        .map_err(|e| Error::gdal(format!("creating {}", path.display()), e))?;
    ds.set_geo_transform(&geo_transform)
        .map_err(|e| Error::gdal("geotransform", e))?;
    let srs = SpatialRef::from_wkt(wkt).map_err(|e| Error::gdal("CRS", e))?;
    ds.set_spatial_ref(&srs)
        .map_err(|e| Error::gdal("CRS", e))?;
    let mut band = ds.rasterband(1).map_err(|e| Error::gdal("band", e))?;
    band.set_no_data_value(Some(MODEL_NODATA))
        .map_err(|e| Error::gdal("nodata", e))?;
    let data: Vec<f32> = values
        .iter()
        .map(|&v| if v.is_nan() { MODEL_NODATA as f32 } else { v })
        .collect();
    let mut buf = gdal::raster::Buffer::new((width, height), data);
    band.write((0, 0), (width, height), &mut buf)
        .map_err(|e| Error::gdal(format!("writing {}", path.display()), e))?;
    ds.close()
        .map_err(|e| Error::gdal(format!("closing {}", path.display()), e))
}

/// Writes `values` as `k × k` model tiles `NAME_ROW_COL.tif` in `dir` and a VRT mosaic of them
/// at `vrt` (built by GDAL's VRT builder), as national coverage is distributed.
#[allow(clippy::too_many_arguments)]
pub fn write_model_tiles(
    dir: &Path,
    name: &str,
    vrt: &Path,
    k: usize,
    width: usize,
    height: usize,
    gt: [f64; 6],
    wkt: &str,
    values: &[f32],
) -> Result<()> {
    std::fs::create_dir_all(dir)
        .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
    let mut files = Vec::new();
    for r in 0..k {
        for c in 0..k {
            let (x0, x1) = (c * width / k, (c + 1) * width / k);
            let (y0, y1) = (r * height / k, (r + 1) * height / k);
            if x1 == x0 || y1 == y0 {
                continue;
            }
            let part: Vec<f32> = (y0..y1)
                .flat_map(|y| values[y * width + x0..y * width + x1].iter().copied())
                .collect();
            let tgt = [
                gt[0] + x0 as f64 * gt[1],
                gt[1],
                0.0,
                gt[3] + y0 as f64 * gt[5],
                0.0,
                gt[5],
            ];
            let path = dir.join(format!("{name}_{r}_{c}.tif"));
            write_model(&path, x1 - x0, y1 - y0, tgt, wkt, &part)?;
            files.push(path);
        }
    }
    build_vrt(&files, vrt).map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_moved_vrt_names_its_relative_sources_from_the_vrt_s_folder() {
        let text = r#"<VRTDataset rasterXSize="2" rasterYSize="1">
  <VRTRasterBand dataType="Float32" band="1">
    <SimpleSource><SourceFilename relativeToVRT="1" shared="0">a&amp;b.tif</SourceFilename></SimpleSource>
    <SimpleSource><SourceFilename relativeToVRT="0">/abs/c.tif</SourceFilename></SimpleSource>
    <SimpleSource><SourceFilename>here.tif</SourceFilename></SimpleSource>
  </VRTRasterBand>
</VRTDataset>"#;
        let moved = movable_vrt(text, Path::new("/data/tiles")).unwrap();
        let doc = roxmltree::Document::parse(&moved).unwrap();
        let names: Vec<(Option<&str>, Option<&str>, &str)> = doc
            .descendants()
            .filter(|n| n.has_tag_name("SourceFilename"))
            .map(|n| {
                let a = |k| n.attribute(k);
                (a("relativeToVRT"), a("shared"), n.text().unwrap())
            })
            .collect();
        assert_eq!(
            names,
            [
                (Some("0"), Some("0"), "/data/tiles/a&b.tif"),
                (Some("0"), None, "/abs/c.tif"),
                (None, None, "here.tif"),
            ]
        );
        // Everything else as it was.
        assert_eq!(
            moved.replace(
                r#"<SourceFilename shared="0" relativeToVRT="0">/data/tiles/a&amp;b.tif"#,
                ""
            ),
            text.replace(
                r#"<SourceFilename relativeToVRT="1" shared="0">a&amp;b.tif"#,
                ""
            )
        );
        // A name relative to the VRT elsewhere (here a warped VRT's source in another element):
        // not moved.
        let other = text.replace(
            "<SimpleSource>",
            r#"<X relativeToVRT="1">x.tif</X><SimpleSource>"#,
        );
        assert_eq!(movable_vrt(&other, Path::new("/data")), None);
    }

    #[test]
    fn a_quoted_path_reads_back_through_the_shell() {
        for p in [
            "dtm.tif",
            "my dtm's copy.tif",
            "a'b'c $HOME `x` \\.tif",
            "'",
        ] {
            let o = std::process::Command::new("sh")
                .args(["-c", &format!("printf %s {}", shell_quoted(p))])
                .output()
                .unwrap();
            assert_eq!(String::from_utf8_lossy(&o.stdout), p);
        }
    }

    #[test]
    fn nodata_compares_at_band_precision_and_nan_is_always_nodata() {
        let f32_band = Nodata {
            value: Some(-3.4028235e38),
            single: true,
        };
        assert!(f32_band.is_nodata(f32::MIN as f64));
        assert!(f32_band.is_nodata(f64::NAN));
        assert!(!f32_band.is_nodata(0.0));
        let f64_band = Nodata {
            value: Some(-3.4028235e38),
            single: false,
        };
        assert!(!f64_band.is_nodata(f32::MIN as f64));
        assert!(Nodata {
            value: None,
            single: false
        }
        .is_nodata(f64::NAN));
        assert!(!Nodata {
            value: None,
            single: false
        }
        .is_nodata(-9999.0));
    }
}
