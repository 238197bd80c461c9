//! The `detect` command: check everything that can be checked before any work, run the engine
//! over GDAL inputs, write the COG, and only then make the results appear.
//!
//! All temporary files live in one hidden work directory beside `--out`, removed on success and
//! on failure alike; `--out`, `--summary` and `--preview` each appear by a rename once complete.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::algo::grid::TileGrid;
use crate::algo::mask::class;
use crate::algo::params::{CellSize, Params};
use crate::commands::state::{self, fnv, Fingerprint, Manifest, Published, Source, State};
use crate::engine::progress::Mode;
use crate::engine::{self, DirScratch, RunStats};
use crate::error::{Error, Result};
use crate::io::cog::{self, ClassRaster, GeoRef};
use crate::io::preview;
use crate::io::{self, GdalInputs, Nodata, RasterInfo};

/// Everything `detect` needs, already parsed.
#[derive(Debug, Clone)]
pub struct DetectArgs {
    pub dsm: String,
    pub dtm: String,
    pub out: PathBuf,
    pub params: Params,
    pub tile_size: usize,
    pub threads: usize,
    pub summary: Option<PathBuf>,
    pub preview: Option<PathBuf>,
    pub progress: Mode,
    /// `--state DIR`: reuse unchanged tiles from earlier runs (see `state`).
    pub state: Option<PathBuf>,
    /// `--min-radius R`: zones must hold a disc of radius R metres (see `radius`).
    pub min_radius: Option<f64>,
    /// `--zones FILE`: the landing zones as polygons (GeoPackage, or GeoJSON by extension).
    pub zones: Option<PathBuf>,
}

/// What `detect` did.
#[derive(Debug)]
pub enum Report {
    /// A run, complete and published.
    Ran(Box<Summary>),
    /// Nothing changed since the run recorded in the state; `--out` is that run's output.
    UpToDate { previous: serde_json::Value },
}

/// The JSON written by `--summary`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub tool: &'static str,
    pub version: &'static str,
    pub dsm: InputSummary,
    pub dtm: InputSummary,
    pub output: String,
    pub width: usize,
    pub height: usize,
    pub pixels: u64,
    pub cell_size_m: CellSize,
    pub crs: Option<String>,
    pub parameters: Params,
    pub tile_size: usize,
    pub threads: usize,
    pub class_pixels: ClassPixels,
    /// Connected flat components that pass the area filter and keep at least one landing pixel.
    pub landing_zones: u64,
    pub landing_area_m2: f64,
    pub seam_components: u64,
    pub scratch_bytes: u64,
    pub seconds: Seconds,
    pub warnings: Vec<String>,
    /// With `--min-radius`: the radius, and the zones (8-connected landing components) that
    /// hold a disc of that radius and remain.
    pub min_radius_m: Option<f64>,
    pub zones_with_disc: Option<u64>,
    /// With `--zones`: how many features were written and their inscribed radii.
    pub zone_features: Option<crate::io::vector::RadiusDistribution>,
    /// With `--state`: tiles kept from earlier runs and tiles computed now.
    pub tiles_reused: u64,
    pub tiles_computed: u64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct InputSummary {
    pub given: String,
    pub files: usize,
    pub data_type: String,
    pub nodata: Nodata,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ClassPixels {
    pub nodata: u64,
    pub landing: u64,
    pub no_landing: u64,
    pub object: u64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Seconds {
    pub pass1: f64,
    pub stitch: f64,
    pub pass2: f64,
    pub cog: f64,
    pub preview: f64,
    pub total: f64,
}

fn input_summary(r: &RasterInfo) -> InputSummary {
    InputSummary {
        given: r.given.clone(),
        files: r.files,
        data_type: r.data_type.clone(),
        nodata: r.nodata,
    }
}

/// The directory a file will be written in, checked to exist and be a directory.
pub fn target_dir(path: &Path, what: &str) -> Result<PathBuf> {
    if path.as_os_str().is_empty() {
        return Err(Error::Input(format!("{what}: empty path")));
    }
    if path.is_dir() {
        return Err(Error::Input(format!(
            "{what} {} is a directory; give a file name",
            path.display()
        )));
    }
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !parent.is_dir() {
        return Err(Error::Input(format!(
            "{what} {}: the directory {} does not exist",
            path.display(),
            parent.display()
        )));
    }
    Ok(parent)
}

/// GDAL block cache (MiB): holds a band's worth of source blocks so halos rarely decode a
/// block twice (see `engine::READ_BAND_PX`), while keeping peak memory well under 512 MiB.
pub const DEFAULT_CACHE_MB: &str = "128";

/// GDAL block cache while writing the COG.
const COG_CACHE_BYTES: i64 = 48 << 20;

/// Keeps GDAL's block cache bounded (SPEC "Bounded memory") unless the user set it.
pub fn configure_gdal(quiet: bool) {
    if std::env::var_os("GDAL_CACHEMAX").is_none() {
        let _ = gdal::config::set_config_option("GDAL_CACHEMAX", DEFAULT_CACHE_MB);
    }
    // GDAL's own errors come back to us as results and are reported once, with context; its
    // warnings are passed on unless --quiet.
    gdal::config::set_error_handler(move |class, _no, msg| {
        if class == gdal::errors::CplErrType::Warning && !quiet {
            eprintln!("warning: GDAL: {msg}");
        }
    });
}

/// Runs `detect`. Prints warnings on stderr (unless quiet) and returns the summary.
pub fn detect(args: &DetectArgs) -> Result<Report> {
    let started = Instant::now();
    let quiet = args.progress == Mode::Quiet;
    let warn = |w: &str| {
        if !quiet {
            eprintln!("warning: {w}");
        }
    };
    // Everything the user can get wrong is checked before any work is done.
    if args.tile_size < crate::algo::grid::MIN_TILE || args.tile_size > crate::algo::grid::MAX_TILE
    {
        TileGrid::new(1, 1, args.tile_size)?;
    }
    if args.threads == 0 {
        return Err(Error::Input("--threads must be at least 1".into()));
    }
    let out_dir = target_dir(&args.out, "--out")?;
    for (p, what) in [
        (&args.summary, "--summary"),
        (&args.preview, "--preview"),
        (&args.zones, "--zones"),
    ] {
        if let Some(p) = p {
            target_dir(p, what)?;
            if p == &args.out {
                return Err(Error::Input(format!(
                    "{what} and --out are the same file {}",
                    p.display()
                )));
            }
        }
    }
    for given in [&args.dsm, &args.dtm] {
        let same = std::fs::canonicalize(given)
            .ok()
            .zip(std::fs::canonicalize(&args.out).ok());
        if same.is_some_and(|(a, b)| a == b) {
            return Err(Error::Input(format!(
                "--out {} would overwrite the input {given}",
                args.out.display()
            )));
        }
    }
    configure_gdal(quiet);
    let out_name = args
        .out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let state = match &args.state {
        Some(dir) => {
            let st = State::open(dir)?;
            // With the lock held, work directories of earlier killed runs for this output and
            // torn tile files can go.
            remove_stale(&out_dir, &format!(".{out_name}.landing-sites-"));
            remove_stale(&st.tiles_dir(), ".landing-sites-");
            Some(st)
        }
        None => None,
    };
    let work = tempfile::Builder::new()
        .prefix(&format!(".{out_name}.landing-sites-"))
        .tempdir_in(&out_dir)
        .map_err(|e| {
            Error::Input(format!(
                "cannot write in the output directory {}: {e}",
                out_dir.display()
            ))
        })?;

    let dsm = io::resolve("DSM", &args.dsm, work.path())?;
    let dtm = io::resolve("DTM", &args.dtm, work.path())?;
    let (cell, crs_warning) = io::check_pair(&dsm, &dtm)?;
    let mut warnings: Vec<String> = crs_warning.into_iter().collect();
    warnings.iter().for_each(|w| warn(w));
    let grid = TileGrid::new(dsm.width, dsm.height, args.params.tile_for(args.tile_size))?;

    // ---- the run ----
    let georef = GeoRef {
        geo_transform: dsm.geo_transform,
        wkt: dsm.wkt.clone().or_else(|| dtm.wkt.clone()),
    };
    let mut metadata = metadata(&args.params, &dsm, &dtm, cell);
    if let Some(r) = args.min_radius {
        metadata.push(("MIN_RADIUS_M".to_string(), r.to_string()));
    }
    let classes_path = work.path().join("classes.tif");
    // Without --min-radius this raster becomes the COG, so it carries the overviews.
    let create = if args.min_radius.is_none() {
        ClassRaster::create_for_cog
    } else {
        ClassRaster::create
    };
    let mut raster = create(
        &classes_path,
        grid.width(),
        grid.height(),
        grid.tile_size(),
        &georef,
        &metadata,
    )?;
    // With --state: keys of every tile's inputs, and the shortcut when nothing changed.
    let plan = match &state {
        Some(st) => Some(plan_state(st, args, &dsm, &dtm, &grid, cell, &warn)?),
        None => None,
    };
    if let (Some(st), Some(p)) = (&state, &plan) {
        if let Some(mut previous) = up_to_date(st, &args.out, p.run_key) {
            drop(raster);
            previous["up_to_date"] = serde_json::Value::Bool(true);
            if let Some(path) = &args.summary {
                crate::engine::atomic::write(
                    path,
                    &serde_json::to_vec_pretty(&previous).expect("serialises"),
                )?;
            }
            return Ok(Report::UpToDate { previous });
        }
    }
    let inputs = GdalInputs::new(dsm, dtm);
    let scratch = match (&state, &plan) {
        (Some(st), Some(p)) => DirScratch::with_keys(st.tiles_dir(), p.keys.clone())?,
        _ => DirScratch::new(work.path().join("scratch"))?,
    };
    let stats: RunStats = engine::run(
        grid,
        &args.params,
        cell,
        &inputs,
        &scratch,
        &mut raster,
        args.threads,
        args.progress,
    )?;
    let scratch_bytes = engine::dir_bytes(scratch.dir());
    raster.close()?;
    let mut stats = stats;
    let mut zones_with_disc = None;
    let classes_path = match args.min_radius {
        None => classes_path,
        Some(r) => {
            let t = Instant::now();
            let filtered = work.path().join("classes-radius.tif");
            let (counts, kept) =
                apply_min_radius(&classes_path, &filtered, grid, cell, r, &georef, &metadata)?;
            let _ = std::fs::remove_file(&classes_path);
            stats.class_counts = counts;
            zones_with_disc = Some(kept);
            stats.seconds_pass2 += t.elapsed().as_secs_f64();
            filtered
        }
    };
    let zones_tmp = args.zones.as_ref().map(|z| {
        let name = z
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        // Keeps the extension, which picks the OGR driver.
        z.with_file_name(format!(".landing-sites-{}-{name}", std::process::id()))
    });
    let mut zone_features = None;
    if let (Some(tmp), Some(_)) = (&zones_tmp, &args.zones) {
        let t = Instant::now();
        let _ = std::fs::remove_file(tmp);
        let result = write_zones(
            &classes_path,
            tmp,
            work.path(),
            grid,
            cell,
            &inputs,
            args.progress,
        );
        if result.is_err() {
            let _ = std::fs::remove_file(tmp);
        }
        zone_features = Some(result?);
        stats.seconds_pass2 += t.elapsed().as_secs_f64();
    }
    let [nodata, landing, no_landing, object] = stats.class_counts;
    let pixels = (grid.width() * grid.height()) as u64;
    if nodata == pixels {
        let w = "every pixel is nodata (the DTM has no valid pixel): the output is all nodata"
            .to_string();
        warn(&w);
        warnings.push(w);
    }

    let cog_tmp = work.path().join("out.tif");
    // The inputs are closed; the COG copy needs far less cache than reading did, and what it
    // does not get it does not keep.
    if std::env::var_os("GDAL_CACHEMAX").is_none() {
        // SAFETY: a plain setter of GDAL's global cache size.
        unsafe { gdal_sys::GDALSetCacheMax64(COG_CACHE_BYTES) };
    }
    let cog_seconds = cog::write_cog(&classes_path, &cog_tmp, args.threads, args.progress)?;
    let _ = std::fs::remove_file(&classes_path);
    let t = Instant::now();
    let preview_tmp = work.path().join("preview.png");
    if args.preview.is_some() {
        preview::write_preview(&cog_tmp, &preview_tmp)?;
    }
    let preview_seconds = t.elapsed().as_secs_f64();

    let summary = Summary {
        tool: "landing-sites",
        version: crate::VERSION,
        dsm: input_summary(&inputs.dsm),
        dtm: input_summary(&inputs.dtm),
        output: args.out.display().to_string(),
        width: grid.width(),
        height: grid.height(),
        pixels,
        cell_size_m: cell,
        crs: georef.wkt.as_deref().map(io::crs_name),
        parameters: args.params,
        tile_size: grid.tile_size(),
        threads: args.threads,
        class_pixels: ClassPixels {
            nodata,
            landing,
            no_landing,
            object,
        },
        landing_zones: stats.zones,
        landing_area_m2: landing as f64 * cell.area(),
        seam_components: stats.seam_components,
        scratch_bytes,
        seconds: Seconds {
            pass1: stats.seconds_pass1,
            stitch: stats.seconds_stitch,
            pass2: stats.seconds_pass2,
            cog: cog_seconds,
            preview: preview_seconds,
            total: started.elapsed().as_secs_f64(),
        },
        warnings,
        min_radius_m: args.min_radius,
        zones_with_disc,
        zone_features,
        tiles_reused: stats.tiles_reused,
        tiles_computed: stats.tiles_computed,
    };

    // ---- publication: nothing appears until everything above succeeded ----
    cog::publish(&cog_tmp, &args.out)?;
    if let Some(p) = &args.preview {
        std::fs::rename(&preview_tmp, p)
            .or_else(|_| std::fs::copy(&preview_tmp, p).map(|_| ()))
            .map_err(|e| Error::io(format!("writing {}", p.display()), e))?;
    }
    if let (Some(tmp), Some(z)) = (&zones_tmp, &args.zones) {
        std::fs::rename(tmp, z).map_err(|e| Error::io(format!("writing {}", z.display()), e))?;
    }
    if let Some(p) = &args.summary {
        let json = serde_json::to_vec_pretty(&summary).expect("summary serialises");
        crate::engine::atomic::write(p, &json)?;
    }
    if let (Some(st), Some(p)) = (&state, plan) {
        let summary_json = serde_json::to_value(&summary).expect("summary serialises");
        st.save(&Manifest {
            version: crate::VERSION.to_string(),
            base_key: p.base_key,
            sources: p.sources,
            published: Some(Published {
                out: args.out.clone(),
                out_fingerprint: Fingerprint::of(&args.out).ok(),
                run_key: p.run_key,
                summary: Some(summary_json),
            }),
        })?;
    }
    drop(work);
    Ok(Report::Ran(Box::new(summary)))
}

fn method_description(p: &Params) -> String {
    match p.method() {
        crate::algo::params::Method::Paper => "paper".to_string(),
        crate::algo::params::Method::Quadtree(q) => format!(
            "quadtree max_variance_m2={} min_block={} max_block={} merge_tolerance_m={}",
            q.max_variance_m2, q.min_block, q.max_block, q.merge_tolerance_m
        ),
    }
}

/// Rewrites the class raster `src` into `dst` with the radius filter; returns the pixels per
/// class and the zones kept.
fn apply_min_radius(
    src: &Path,
    dst: &Path,
    grid: TileGrid,
    cell: CellSize,
    r: f64,
    georef: &GeoRef,
    metadata: &[(String, String)],
) -> Result<([u64; class::COUNT], u64)> {
    let ds = gdal::Dataset::open(src)
        .map_err(|e| Error::gdal(format!("opening {}", src.display()), e))?;
    let band = ds.rasterband(1).map_err(|e| Error::gdal("class band", e))?;
    let mut out = ClassRaster::create_for_cog(
        dst,
        grid.width(),
        grid.height(),
        grid.tile_size(),
        georef,
        metadata,
    )?;
    let mut counts = [0u64; class::COUNT];
    let read = |rect: crate::algo::grid::Rect| crate::io::read_classes(&band, rect, "--min-radius");
    let (kept, _) = crate::algo::radius::filter(grid, cell, r, read, |rect, classes| {
        for &c in classes {
            counts[(c as usize).min(class::COUNT - 1)] += 1;
        }
        engine::ClassWriter::write(&mut out, rect, classes)
    })?;
    out.close()?;
    Ok((counts, kept))
}

/// The zones of the class raster at `classes` as polygons with statistics, into `out`.
fn write_zones(
    classes: &Path,
    out: &Path,
    work: &Path,
    grid: TileGrid,
    cell: CellSize,
    inputs: &GdalInputs,
    progress: Mode,
) -> Result<crate::io::vector::RadiusDistribution> {
    use crate::engine::{Inputs, Model, Reader};
    let mut dsm = inputs.reader(Model::Dsm)?;
    let mut dtm = inputs.reader(Model::Dtm)?;
    // The zones' slope statistics: Horn slope of the gap-filled DSM, as in pass 1.
    let slope = |id: crate::algo::grid::TileId| -> Result<Vec<f64>> {
        let window = grid.window(id);
        let (pw, ph) = window.padded_size();
        let (mut s, mut t) = (vec![f64::NAN; pw * ph], vec![f64::NAN; pw * ph]);
        dsm.read(&window, &mut s)?;
        dtm.read(&window, &mut t)?;
        crate::algo::mask::fill_dsm_gaps(&mut s, &t);
        Ok(crate::algo::slope::slope_degrees(&s, pw, ph, cell))
    };
    crate::io::vector::write_zones(classes, out, work, cell, grid.tile_size(), slope, progress)
}

/// What a run with `--state` computed before starting.
struct StatePlan {
    base_key: u64,
    sources: Vec<Source>,
    keys: Vec<u64>,
    run_key: u64,
}

/// Fingerprints the sources, keys every tile, and voids the state if it was made with other
/// parameters, another grid or another version.
fn plan_state(
    st: &State,
    args: &DetectArgs,
    dsm: &RasterInfo,
    dtm: &RasterInfo,
    grid: &TileGrid,
    cell: CellSize,
    warn: &dyn Fn(&str),
) -> Result<StatePlan> {
    // What the first pass depends on: a change voids the tiles.
    let base_key = state::base_key(&args.params, grid, dsm.geo_transform, &dsm.wkt, cell);
    if let Some(prev) = &st.previous {
        if prev.base_key != base_key {
            warn("the state was made with other parameters, another grid or another version of landing-sites: rebuilding it");
            st.clear_tiles()?;
        }
    }
    let sources = state::input_sources(dsm, dtm, grid, st.previous.as_ref())?;
    let keys = state::tile_keys(grid, base_key, &sources);
    // What else the published result depends on: a change reruns from the kept tiles.
    let after =
        serde_json::to_vec(&(args.min_radius, &args.zones, &args.preview)).expect("serialises");
    let run_key = fnv(
        keys.iter().fold(base_key, |h, k| fnv(h, &k.to_le_bytes())),
        &after,
    );
    Ok(StatePlan {
        base_key,
        sources,
        keys,
        run_key,
    })
}

/// The previous run's summary when it published exactly this run's result and `out` is still
/// the file it wrote.
fn up_to_date(st: &State, out: &Path, run_key: u64) -> Option<serde_json::Value> {
    let p = st.previous.as_ref()?.published.as_ref()?;
    let same_out = std::fs::canonicalize(&p.out).ok()? == std::fs::canonicalize(out).ok()?;
    (same_out && p.run_key == run_key && p.out_fingerprint == Fingerprint::of(out).ok())
        .then(|| p.summary.clone().unwrap_or_default())
}

/// Removes entries of `dir` whose names start with `prefix` and that a killed run left:
/// directories (work directories) and `*.tmp` files.
fn remove_stale(dir: &Path, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !name.starts_with(prefix) {
            continue;
        }
        let p = e.path();
        if p.is_dir() {
            let _ = std::fs::remove_dir_all(&p);
        } else if name.ends_with(".tmp") {
            let _ = std::fs::remove_file(&p);
        }
    }
}

/// Metadata recorded in the output: the tool, its version, the inputs and every parameter.
pub fn metadata(
    p: &Params,
    dsm: &RasterInfo,
    dtm: &RasterInfo,
    cell: CellSize,
) -> Vec<(String, String)> {
    [
        ("LANDING_SITES_VERSION", crate::VERSION.to_string()),
        (
            "LANDING_SITES_METHOD",
            "Kakaletsis & Nikolaidis (EUSIPCO 2019), Horn slope".to_string(),
        ),
        ("DSM", dsm.given.clone()),
        ("DTM", dtm.given.clone()),
        ("MAX_SLOPE_DEG", p.max_slope_deg().to_string()),
        ("OBJECT_HEIGHT_M", p.object_height_m().to_string()),
        ("MIN_AREA_M2", p.min_area_m2().to_string()),
        ("CONNECTIVITY", p.connectivity().to_string()),
        ("ORDER", p.order().to_string()),
        ("METHOD", method_description(p)),
        ("CELL_SIZE_M", format!("{} {}", cell.dx(), cell.dy())),
        (
            "CLASSES",
            "0=nodata 1=landing 2=steep-or-small 3=object".to_string(),
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}
