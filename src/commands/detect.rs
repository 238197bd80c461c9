//! The `detect` command: check everything that can be checked before any work, run the engine
//! over GDAL inputs, write the COG, and only then make the results appear.
//!
//! All temporary files live in one hidden work directory beside `--out`, removed on success and
//! on failure alike; `--out`, `--preview`, `--zones` and `--summary` are staged complete beside
//! their targets and only then renamed into place, together.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crate::algo::grid::TileGrid;
use crate::algo::mask::class;
use crate::algo::params::{CellSize, DsmGaps, Params};
use crate::commands::kept_classes::Keeping;
use crate::commands::paths;
use crate::commands::state::{self, fnv, Fingerprint, Manifest, Published, Source, State};
use crate::commands::zone_index::{WrittenIndex, ZoneIndex};
use crate::engine::atomic::Staged;
use crate::engine::config::{RunConfig, Threads};
use crate::engine::progress::Mode;
use crate::engine::workdir::{self, WorkDir};
use crate::engine::{self, DirScratch, RunStats};
use crate::error::{Error, Result};
use crate::io::checks;
use crate::io::cog::{self, ClassRaster, GeoRef};
use crate::io::exclude::ExclusionLayers;
use crate::io::postgis;
use crate::io::preview;
use crate::io::proj::ProjThread;
use crate::io::{self, GdalInputs, Nodata, RasterInfo};

/// The processing tile side without `--tile-size` (and without `--state` on a folder mosaic).
pub const DEFAULT_TILE: usize = 1024;

/// Everything `detect` needs, already parsed.
#[derive(Debug, Clone)]
pub struct DetectArgs {
    pub dsm: String,
    pub dtm: String,
    pub out: PathBuf,
    pub params: Params,
    /// `None`: [`DEFAULT_TILE`], or with `--state` on a folder mosaic a side chosen by its
    /// files (`state::tile_for_files`).
    pub tile_size: Option<usize>,
    pub threads: Threads,
    pub summary: Option<PathBuf>,
    pub preview: Option<PathBuf>,
    pub progress: Mode,
    /// `--state DIR`: reuse unchanged tiles from earlier runs (see `state`).
    pub state: Option<PathBuf>,
    /// `--min-radius R`: zones must hold a disc of radius R metres (see `radius`).
    pub min_radius: Option<f64>,
    /// `--zones FILE`: the landing zones as polygons (GeoPackage, or GeoJSON by extension).
    pub zones: Option<PathBuf>,
    /// `--exclude PATH…`: vector layers or raster masks whose pixels can never be landing.
    pub exclude: Vec<String>,
    /// `--exclude-buffer M`: every excluded feature widened by this many metres.
    pub exclude_buffer: f64,
    /// `--accept CHECK…`: input checks the user overrides (recorded in the summary).
    pub accept: Vec<Accept>,
    /// `-co KEY=VALUE…`: the COG driver's creation options, over this tool's defaults.
    pub creation_options: Vec<String>,
    /// `-a_srs SRS`: the CRS of inputs that declare none (as GDAL's `-a_srs` assigns it).
    pub assign_srs: Option<String>,
}

/// An input check that refuses a run unless the user accepts it (`--accept`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Accept {
    /// The pixels say the DSM and the DTM are swapped (see `algo::tile::Checks::swapped_models`).
    SwappedModels,
    /// The pixels say the DSM and the DTM are one surface (see `io::checks::identical_models`).
    IdenticalModels,
    /// Tiles of one model's folder or glob overlap (usually: a folder holding both models).
    OverlappingTiles,
    /// One model declares a CRS and the other none.
    OneSidedCrs,
    /// GDAL's VRT builder left tiles of a folder or glob out of the mosaic (a damaged file,
    /// another CRS or band count): without them their area would be nodata.
    SkippedTiles,
}

impl Accept {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Accept::SwappedModels => "swapped-models",
            Accept::IdenticalModels => "identical-models",
            Accept::OverlappingTiles => "overlapping-tiles",
            Accept::OneSidedCrs => "one-sided-crs",
            Accept::SkippedTiles => "skipped-tiles",
        }
    }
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
    /// The version of this document's layout (docs/USAGE.md, "Summary"): `landing-sites.summary/N`.
    pub schema: &'static str,
    pub tool: &'static str,
    pub version: &'static str,
    /// When the run started and ended (UTC, RFC 3339).
    pub started_at: String,
    pub finished_at: String,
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
    /// Landing zones: connected components (at `--connectivity`) of the landing class in the
    /// published map — the features `--zones` writes.
    pub landing_zones: u64,
    pub landing_area_m2: f64,
    pub seam_components: u64,
    pub scratch_bytes: u64,
    pub seconds: Seconds,
    pub warnings: Vec<String>,
    /// With `--min-radius`: the radius, and the zones that hold a disc of that radius and
    /// remain (equal to `landing_zones`).
    pub min_radius_m: Option<f64>,
    pub zones_with_disc: Option<u64>,
    /// With `--zones`: how many features were written and their inscribed radii.
    pub zone_features: Option<crate::io::vector::RadiusDistribution>,
    /// With `--state` and `--zones`: tiles whose kept zones were reused (not recomputed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub zone_tiles_reused: Option<u64>,
    /// With `--zones PG:…`: the rows the update kept, deleted and inserted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub postgis: Option<crate::io::postgis::PgUpdate>,
    /// With `--state`: tiles kept from earlier runs and tiles computed now.
    pub tiles_reused: u64,
    pub tiles_computed: u64,
    /// With `--state`: tiles whose classes the class raster kept from the last run already
    /// held, so they were not written again.
    pub class_tiles_kept: u64,
    /// `--exclude` layers and `--exclude-buffer`.
    pub exclude: Vec<String>,
    pub exclude_buffer_m: f64,
    /// Input checks the user overrode with `--accept`, each with what it found (empty when it
    /// found nothing).
    pub accepted: Vec<Accepted>,
}

/// A check overridden with `--accept`, and its finding.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Accepted {
    pub check: Accept,
    pub finding: Option<String>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct InputSummary {
    pub given: String,
    pub files: usize,
    pub data_type: String,
    pub nodata: Nodata,
    /// Tiles left out of a folder or glob mosaic (only with `--accept skipped-tiles`).
    pub skipped: Vec<crate::io::Skipped>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ClassPixels {
    pub nodata: u64,
    pub landing: u64,
    pub no_landing: u64,
    pub object: u64,
    /// DTM valid, DSM missing (no LiDAR return): never landing (class 4).
    pub no_surface: u64,
    /// Inside an `--exclude` layer (class 5).
    pub excluded: u64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Seconds {
    pub pass1: f64,
    pub stitch: f64,
    pub pass2: f64,
    pub cog: f64,
    /// Only when `--preview` ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preview: Option<f64>,
    pub total: f64,
}

/// The summary's layout version (bumped when a field changes meaning or goes).
pub const SUMMARY_SCHEMA: &str = "landing-sites.summary/2";

/// `t` as an RFC 3339 UTC timestamp (`2026-12-15T07:31:04Z`).
use crate::engine::progress::rfc3339;

fn input_summary(r: &RasterInfo) -> InputSummary {
    InputSummary {
        given: r.given.clone(),
        files: r.files,
        data_type: r.data_type.clone(),
        nodata: r.nodata,
        skipped: r.skipped.clone(),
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

/// Keeps GDAL's block cache bounded (SPEC "Bounded memory") unless the user set it.
pub fn configure_gdal(quiet: bool) {
    if !user_set("GDAL_CACHEMAX") {
        let _ = gdal::config::set_config_option("GDAL_CACHEMAX", DEFAULT_CACHE_MB);
    }
    // GDAL's own errors come back to us as results and are reported once, with context; its
    // warnings are passed on unless --quiet.
    gdal::config::set_error_handler(move |class, _no, msg| {
        if crate::io::captured(msg) {
            return;
        }
        if class == gdal::errors::CplErrType::Warning && !quiet {
            eprintln!("warning: GDAL: {msg}");
        }
        if class == gdal::errors::CplErrType::Debug {
            log::debug!("{msg}");
        }
    });
}

impl DetectArgs {
    /// Everything the user can get wrong in the arguments, checked before any work is done;
    /// returns the output's directory.
    fn check(&self) -> Result<PathBuf> {
        if let Some(t) = self.tile_size {
            RunConfig::check_tile_size(t)?;
        }
        if let Some(r) = self.min_radius {
            if !(r.is_finite() && r > 0.0) {
                return Err(Error::Input(format!(
                    "--min-radius must be a finite number greater than 0, got {r}"
                )));
            }
        }
        let out_dir = target_dir(&self.out, "--out")?;
        for (p, what) in [
            (&self.summary, "--summary"),
            (&self.preview, "--preview"),
            (&self.zones, "--zones"),
        ] {
            if let Some(p) = p
                .as_ref()
                .filter(|p| !is_stdout(p) && !postgis::is_postgis(p))
            {
                target_dir(p, what)?;
            }
        }
        crate::io::cog::check_cog_options(&self.creation_options)?;
        let targets = self.targets()?;
        paths::distinct(&targets)?;
        // What can be checked before opening anything: the paths as given.
        let given: Vec<PathBuf> = [&self.dsm, &self.dtm]
            .into_iter()
            .chain(&self.exclude)
            .map(PathBuf::from)
            .filter(|p| p.is_file())
            .collect();
        let folders: Vec<PathBuf> = [&self.dsm, &self.dtm]
            .into_iter()
            .map(PathBuf::from)
            .filter(|p| p.is_dir())
            .collect();
        paths::not_inputs(&targets, &given, &folders)?;
        if let Some(z) = self.zones.as_ref().filter(|z| postgis::is_postgis(z)) {
            // A connection that fails is the user's to fix, before any work.
            postgis::open(&z.to_string_lossy())?;
        } else if let Some(z) = &self.zones {
            if crate::io::vector::ZonesFormat::for_path(z).is_none() {
                return Err(Error::Input(format!(
                    "--zones {}: the extension names the format; use one of {}",
                    z.display(),
                    crate::io::vector::ZONES_EXTENSIONS
                )));
            }
        }
        if let Some(st) = &self.state {
            // The state holds tiles and a manifest: never an input folder, never an output.
            let dir = paths::canonical(st);
            if folders.iter().any(|f| paths::canonical(f) == dir) {
                return Err(Error::Input(format!(
                    "--state {} is an input folder: give the state a folder of its own",
                    st.display()
                )));
            }
            if let Some(t) = targets.iter().find(|t| t.path == dir) {
                return Err(Error::Input(format!(
                    "--state {} and {} are the same path",
                    st.display(),
                    t.what
                )));
            }
        }
        Ok(out_dir)
    }

    /// Where each output will land (`--summary -` is standard output: no file).
    fn targets(&self) -> Result<Vec<paths::Target>> {
        let mut t = vec![paths::Target::new("--out", &self.out)?];
        for (p, what) in [
            (&self.summary, "--summary"),
            (&self.preview, "--preview"),
            (&self.zones, "--zones"),
        ] {
            if let Some(p) = p
                .as_ref()
                .filter(|p| !is_stdout(p) && !postgis::is_postgis(p))
            {
                t.push(paths::Target::new(what, p)?);
            }
        }
        Ok(t)
    }

    /// Every file GDAL will read — each model's file or mosaic members, a VRT's sources, the
    /// exclusion layers' files — against the outputs.
    fn check_outputs_against_inputs(&self, dsm: &RasterInfo, dtm: &RasterInfo) -> Result<()> {
        let mut inputs: Vec<PathBuf> = Vec::new();
        for r in [dsm, dtm] {
            inputs.extend(r.sources.iter().cloned());
            inputs.extend(state::model_files(r).unwrap_or_default());
        }
        for layer in &self.exclude {
            inputs.extend(state::gdal_file_list(Path::new(layer)).unwrap_or_default());
        }
        paths::not_inputs(&self.targets()?, &inputs, &[])
    }

    /// An input check's `finding`: refused (exit 2) unless `--accept` names the check, then
    /// recorded (and warned about).
    fn check_input(
        &self,
        check: Accept,
        finding: Option<String>,
        accepted: &mut Vec<Accepted>,
    ) -> Result<()> {
        let warn = |w: &str| self.warn(w);
        check_input((&self.accept, "--accept", &warn), check, finding, accepted)
    }

    /// The checks made on the passes' counts: implausible heights, a DSM with no valid pixel
    /// taken as ground, swapped models, identical models.
    fn check_pixels(&self, stats: &RunStats, pixels: u64) -> Result<Vec<Accepted>> {
        let counts = &stats.checks;
        // First: implausible heights also look like swapped models, and no --accept takes them.
        if let Some(m) = counts.implausible_heights() {
            return Err(Error::Input(m));
        }
        let dtm_valid = stats.class_counts[class::NODATA as usize] < pixels;
        if let Some(m) = checks::no_dsm_as_ground(counts, self.params.dsm_gaps(), dtm_valid) {
            return Err(Error::Input(m));
        }
        let mut accepted = Vec::new();
        let swapped = counts.swapped_models();
        self.check_input(Accept::SwappedModels, swapped, &mut accepted)?;
        let identical = checks::identical_models(counts);
        self.check_input(Accept::IdenticalModels, identical, &mut accepted)?;
        Ok(accepted)
    }

    fn quiet(&self) -> bool {
        self.progress == Mode::Quiet
    }

    fn warn(&self, w: &str) {
        if !self.quiet() {
            eprintln!("warning: {w}");
        }
    }
}

/// How [`check_input`] decides: the checks accepted, the option that accepts them (named in a
/// refusal), and where an accepted finding is warned of.
pub type Acceptance<'a> = (&'a [Accept], &'a str, &'a dyn Fn(&str));

/// An input check's `finding`: refused (exit 2) unless `accept` names the check (the option
/// `flag` does, which the refusal names), then recorded in `accepted` and warned of with `warn`.
/// An accepted check that found nothing is recorded too, with no finding.
pub fn check_input(
    (accept, flag, warn): Acceptance<'_>,
    check: Accept,
    finding: Option<String>,
    accepted: &mut Vec<Accepted>,
) -> Result<()> {
    match (&finding, accept.contains(&check)) {
        (Some(f), false) => Err(Error::Input(format!(
            "{f} (if this is intended: {flag} {})",
            check.name()
        ))),
        (Some(f), true) => {
            warn(&format!("accepted: {f}"));
            accepted.push(Accepted { check, finding });
            Ok(())
        }
        (None, true) => {
            accepted.push(Accepted { check, finding });
            Ok(())
        }
        (None, false) => Ok(()),
    }
}

/// Whether the user set GDAL option `key` (in the environment or with `--config`); a value
/// this tool set itself earlier in the run does not count.
fn user_set(key: &str) -> bool {
    std::env::var_os(key).is_some()
        || USER_CONFIG
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .contains(&key.to_string())
}

/// The GDAL options given with `--config`, set by [`set_config`].
static USER_CONFIG: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());

/// `--config KEY VALUE`, as every GDAL program takes it: set before anything else.
pub fn set_config(pairs: &[(String, String)]) -> Result<()> {
    for (k, v) in pairs {
        gdal::config::set_config_option(k, v)
            .map_err(|e| Error::Input(format!("--config {k} {v}: {e}")))?;
        USER_CONFIG
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(k.clone());
    }
    Ok(())
}

/// `-`: standard output (for `--summary`).
fn is_stdout(p: &Path) -> bool {
    p.as_os_str() == "-"
}

fn print_json(json: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    out.write_all(json)
        .and_then(|_| out.write_all(b"\n"))
        .and_then(|_| out.flush())
        .map_err(|e| Error::io("writing the summary to standard output", e))
}

/// `-a_srs`: the CRS of the inputs that declare none. As documented, a declared CRS is kept;
/// returns a warning for each input that declares another one.
pub(crate) fn assign_srs(srs: Option<&str>, inputs: [&mut RasterInfo; 2]) -> Result<Vec<String>> {
    let Some(srs) = srs else {
        return Ok(Vec::new());
    };
    let given = io::crs::Crs::from_definition(srs)?;
    let mut warnings = Vec::new();
    for r in inputs {
        match &r.crs {
            Some(own) if own.wkt != given.wkt => warnings.push(format!(
                "the {} {} declares {}: -a_srs {srs} applies only to inputs without a CRS",
                r.role, r.given, own.name
            )),
            Some(_) => {}
            None => r.crs = Some(given.clone()),
        }
    }
    Ok(warnings)
}

/// What GDAL's VRT builder left out of the inputs' mosaics, as one finding.
/// The first two tiles of a folder or glob mosaic that overlap, as the `overlapping-tiles`
/// check's finding.
pub fn overlapping_tiles(inputs: &[&RasterInfo]) -> Option<String> {
    inputs.iter().find_map(|r| {
        checks::overlapping_sources(r).map(|(a, b)| {
            format!(
                "the {} tiles {a} and {b} overlap: is this a folder holding both the DSM and the DTM?",
                r.role
            )
        })
    })
}

/// The tiles GDAL's VRT builder left out of a folder or glob mosaic, as the `skipped-tiles`
/// check's finding.
pub fn skipped_tiles(inputs: &[&RasterInfo]) -> Option<String> {
    let all: Vec<String> = inputs
        .iter()
        .flat_map(|r| {
            r.skipped.iter().map(move |s| {
                format!(
                    "the {} tile {} was left out of the mosaic: {}",
                    r.role,
                    s.file.display(),
                    s.reason
                )
            })
        })
        .collect();
    (!all.is_empty()).then(|| all.join("; "))
}

/// The file name of `--out`, which names its work directory.
fn out_name(out: &Path) -> String {
    out.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Opens the state (`--state`) and, with its lock held, removes the torn tile files killed runs
/// left in it.
fn open_state(args: &DetectArgs) -> Result<Option<State>> {
    let Some(dir) = &args.state else {
        return Ok(None);
    };
    let st = State::open(dir)?;
    // With the state's lock held, torn tile files of earlier killed runs can go.
    remove_stale(&st.tiles_dir(), crate::engine::workdir::TEMP_PREFIX);
    Ok(Some(st))
}

/// The PROJ thread (`io::proj`), warming PROJ up for the last run's CRS (kept in the state)
/// while the inputs are resolved; none with one thread (everything then runs in turn).
fn start_proj(args: &DetectArgs, state: Option<&State>) -> Result<Option<ProjThread>> {
    if args.threads.get() == 1 {
        return Ok(None);
    }
    let p = ProjThread::start()?;
    if let Some(def) = state.and_then(|s| io::crs::last_definition(s.dir())) {
        p.warm(&def, args.zones.is_some());
    }
    Ok(Some(p))
}

/// What each model's own name and band say that is worth a warning: a name that says the other
/// model, a unit type that is not known to be metres.
pub fn model_warnings(dsm: &RasterInfo, dtm: &RasterInfo) -> Vec<String> {
    let names = [dsm, dtm]
        .into_iter()
        .filter_map(checks::name_says_other_model);
    names
        .chain(
            [dsm, dtm]
                .into_iter()
                .filter_map(|r| r.unit_warning.clone()),
        )
        .collect()
}

/// Runs `detect`. Prints warnings on stderr (unless quiet) and returns the summary.
pub fn detect(args: &DetectArgs) -> Result<Report> {
    let started = Instant::now();
    // First: GDAL's messages are then captured or passed on from the first check on.
    configure_gdal(args.quiet());
    let out_dir = args.check()?;
    let state = open_state(args)?;
    gdal::DriverManager::register_all();
    let proj = start_proj(args, state.as_ref())?;
    // What killed runs left beside the outputs goes first (never a live run's).
    for t in args.targets()? {
        if let Some(d) = t.path.parent() {
            workdir::sweep(d);
        }
    }
    let work = WorkDir::create(
        &out_dir,
        &format!(".{}.landing-sites-", out_name(&args.out)),
    )?;
    let kept = state.as_ref().map(State::dir);
    let (dsm, dtm) = resolve_models(args, work.path(), kept);
    // The DSM's error first, as if read in turn.
    let (mut dsm, mut dtm) = (dsm?, dtm?);
    let srs_warnings = assign_srs(args.assign_srs.as_deref(), [&mut dsm, &mut dtm])?;
    args.check_outputs_against_inputs(&dsm, &dtm)?;
    // What the mosaics say first: a skipped or overlapping tile explains a grid mismatch.
    let mut accepted = Vec::new();
    args.check_input(
        Accept::OverlappingTiles,
        overlapping_tiles(&[&dsm, &dtm]),
        &mut accepted,
    )?;
    args.check_input(
        Accept::SkippedTiles,
        skipped_tiles(&[&dsm, &dtm]),
        &mut accepted,
    )?;
    let (cell, crs_warning) = io::check_pair(&dsm, &dtm)?;
    let mut warnings: Vec<String> = crs_warning.into_iter().chain(srs_warnings).collect();
    warnings.extend(model_warnings(&dsm, &dtm));
    warnings.iter().for_each(|w| args.warn(w));
    args.check_input(
        Accept::OneSidedCrs,
        checks::one_sided_crs(&dsm, &dtm),
        &mut accepted,
    )?;
    // With --state: keys of every tile's inputs, and the shortcut when nothing changed.
    let (cfg, plan) = configure(args, state.as_ref(), (&dsm, &dtm), cell)?;
    if let (Some(st), Some(p)) = (&state, &plan) {
        if let Some(mut previous) = p.run_key().and_then(|k| up_to_date(st, &args.out, k)) {
            recorded_warnings(args, &previous, &warnings);
            previous["up_to_date"] = serde_json::Value::Bool(true);
            let json = serde_json::to_vec_pretty(&previous).expect("serialises");
            match &args.summary {
                Some(p) if is_stdout(p) => print_json(&json)?,
                Some(p) => crate::engine::atomic::write(p, &json)?,
                None => {}
            }
            return Ok(Report::UpToDate { previous });
        }
    }
    // This run's CRS, when it is not the last run's.
    if let (Some(p), Some(c)) = (&proj, dsm.crs.as_ref().or(dtm.crs.as_ref())) {
        p.warm(&c.definition(), args.zones.is_some());
    }
    let mut inputs = GdalInputs::new(dsm, dtm);
    geojson_has_crs(args, &inputs)?;
    if !args.exclude.is_empty() {
        let d = &inputs.dsm;
        let layers = ExclusionLayers::open(
            &args.exclude,
            args.exclude_buffer,
            d.geo_transform,
            d.crs
                .as_ref()
                .or(inputs.dtm.crs.as_ref())
                .map(|c| c.wkt.clone()),
            (d.width, d.height),
        )?;
        for w in layers.warnings() {
            args.warn(w);
            warnings.push(w.clone());
        }
        inputs = inputs.with_exclusion(layers);
    }
    let written: Vec<&Path> = [Some(out_dir.as_path()), kept]
        .into_iter()
        .flatten()
        .collect();
    let mut made = produce(
        args,
        &cfg,
        &inputs,
        work.path(),
        (state.as_ref(), plan.as_ref()),
        proj.as_ref(),
    )
    .map_err(|e| workdir::with_free_space(e, &written))?;
    accepted.append(&mut made.accepted);
    made.accepted = accepted;
    for w in made_warnings(&cfg, &made.stats, args.params.dsm_gaps()) {
        args.warn(&w);
        warnings.push(w);
    }
    let mut summary = summarise(args, &cfg, &inputs, &made, warnings, started);
    // The last point to stop at: after it, the outputs are renamed into place.
    crate::engine::interrupt::check()?;
    // PostGIS first: its one transaction is what is most likely to fail (then nothing at all
    // is published); the renames after it are on local files already checked.
    summary.postgis = update_postgis(args, &inputs, cfg.cell, work.path())?;
    publish(args, work.path(), &summary, state.as_ref(), plan)
        .map_err(|e| workdir::with_free_space(e, &written))?;
    if let Some(st) = &state {
        keep_zone_index(args, st, made.zone_index.take());
    }
    if let (Some(st), Some(k)) = (&state, made.keeping) {
        k.keep(st);
    }
    drop(work);
    Ok(Report::Ran(Box::new(summary)))
}

/// What the user should know of what the passes saw: an all-nodata output or a DSM with no
/// valid pixel over the DTM's, almost no bare ground, DSM heights under the ground taken as
/// gaps.
fn made_warnings(cfg: &RunConfig, stats: &RunStats, gaps: DsmGaps) -> Vec<String> {
    let pixels = (cfg.grid.width() * cfg.grid.height()) as u64;
    let valid_both = Some(stats.checks.valid_both);
    checks::empty_models(&stats.class_counts, pixels, valid_both)
        .into_iter()
        .chain(checks::no_ground(
            &stats.checks,
            cfg.params.object_height_m(),
        ))
        .chain(checks::underground(&stats.checks, gaps))
        .collect()
}

/// What a run made in its work directory, before publication.
struct Made {
    /// Components of the landing class in the published map (at `--connectivity`).
    zones: u64,
    stats: RunStats,
    scratch_bytes: u64,
    zones_with_disc: Option<u64>,
    zone_features: Option<crate::io::vector::RadiusDistribution>,
    zone_tiles_reused: Option<u64>,
    /// The index of the zones file written, to keep once it is published (`zone_index`).
    zone_index: Option<WrittenIndex>,
    crs: Option<String>,
    cog_seconds: f64,
    preview_seconds: f64,
    accepted: Vec<Accepted>,
    /// The class raster to keep in the state folder once published (`kept_classes`).
    keeping: Option<Keeping>,
}

/// Work-directory names of the finished outputs.
const COG_FILE: &str = "out.tif";
const PREVIEW_FILE: &str = "preview.png";
const ZONES_STEM: &str = "zones";

/// The engine, the radius filter, the zones, the COG and the preview, all into `work`.
fn produce(
    args: &DetectArgs,
    cfg: &RunConfig,
    inputs: &GdalInputs,
    work: &Path,
    (state, plan): (Option<&State>, Option<&StatePlan>),
    proj: Option<&ProjThread>,
) -> Result<Made> {
    let (dsm, dtm) = (&inputs.dsm, &inputs.dtm);
    let georef = GeoRef::of(dsm.geo_transform, dsm.crs.as_ref().or(dtm.crs.as_ref()));
    let metadata = run_metadata(args, inputs, cfg.cell);
    let classes_path = work.join("classes.tif");
    let (mut raster, keeping) = class_raster(
        args,
        cfg,
        state.filter(|_| plan.is_some()),
        &classes_path,
        (&georef, &metadata),
    )?;
    let mut own = None;
    let scratch = match plan {
        Some(p) => &p.scratch,
        None => own.insert(DirScratch::new(work.join("scratch"))?),
    };
    // With --state and --zones: each tile's final classes hashed, to check kept zones by.
    let keys = plan.is_some() && args.zones.is_some();
    let mut passes = || run_engine(cfg, inputs, scratch, &mut raster, keys);
    let (engine, mut zones_ahead) = match zones_ahead(args, cfg, work, (&georef, &metadata)) {
        Some(make) => beside_engine(&mut passes, make).map(|(e, z)| (e, Some(z)))?,
        None => (passes(), None),
    };
    let (mut stats, mut class_keys) = engine?;
    let accepted = args.check_pixels(&stats, (cfg.grid.width() * cfg.grid.height()) as u64)?;
    let scratch_bytes = engine::dir_bytes(scratch.dir());
    raster.close()?;
    let keeping = keeping.map(|k| k.closed(&stats, class_keys.as_ref()));
    let mut zones_with_disc = None;
    let classes_path = match args.min_radius {
        None => classes_path,
        Some(r) => {
            let t = Instant::now();
            let filtered = work.join("classes-radius.tif");
            let (counts, kept) = crate::commands::post::apply_min_radius(
                cfg,
                &classes_path,
                &filtered,
                r,
                &georef,
                &metadata,
                class_keys.as_mut(),
            )?;
            let _ = std::fs::remove_file(&classes_path);
            stats.class_counts = counts;
            zones_with_disc = Some(kept);
            stats.seconds_pass2 += t.elapsed().as_secs_f64();
            filtered
        }
    };
    let cog_tmp = work.join(COG_FILE);
    let cog = cog_writer(args, cfg, &classes_path, &cog_tmp);
    let mut zone_seconds = 0.0;
    let zones = |tiles_done: Option<&(dyn Fn() + Sync)>| {
        let t = Instant::now();
        let made = zones_step(
            args,
            cfg,
            inputs,
            (work, &classes_path),
            (state, plan, class_keys.as_ref()),
            (&georef, &metadata),
            (scratch, tiles_done, zones_ahead.take(), proj),
        );
        zone_seconds = t.elapsed().as_secs_f64();
        made
    };
    let (zones_made, cog_seconds) = zones_and_cog(zones, cog, proj)?;
    let (zone_features, zone_tiles_reused, zone_index) =
        zones_made_parts(zones_made, zone_file_key(cfg, &georef, &metadata));
    stats.seconds_pass2 += zone_seconds;
    let zones = published_zones(
        cfg,
        &classes_path,
        zone_features.as_ref().map(|d| d.zones),
        zones_with_disc,
        stats.zones,
    )?;
    if keeping.is_none() {
        let _ = std::fs::remove_file(&classes_path);
    }
    cog::name_classes(&cog_tmp)?;
    let t = Instant::now();
    if args.preview.is_some() {
        let text = preview::PreviewText {
            title: preview_title(&args.params, args.min_radius, cfg.cell),
            counts: stats.class_counts,
        };
        preview::write_preview(&cog_tmp, &work.join(PREVIEW_FILE), &text)?;
    }
    Ok(Made {
        zones,
        stats,
        scratch_bytes,
        zones_with_disc,
        zone_features,
        zone_tiles_reused,
        zone_index,
        crs: dsm
            .crs
            .as_ref()
            .or(dtm.crs.as_ref())
            .map(|c| c.name.clone()),
        cog_seconds,
        preview_seconds: t.elapsed().as_secs_f64(),
        accepted,
        keeping,
    })
}

/// With `--zones` on two threads or more: what makes the zones file ahead
/// (`vector::zones_file_ahead`) while the raster passes run (with one thread everything runs
/// in turn).
fn zones_ahead<'a>(
    args: &'a DetectArgs,
    cfg: &'a RunConfig,
    work: &'a Path,
    (georef, metadata): (&'a GeoRef, &'a [(String, String)]),
) -> Option<impl FnOnce() -> crate::io::vector::ZonesAhead + 'a> {
    let threads = cfg.threads.get() > 1;
    args.zones.as_ref().filter(|_| threads).map(move |z| {
        move || {
            crate::io::vector::zones_file_ahead(
                &work.join(zones_file(z)),
                georef.srs.as_deref(),
                georef.geo_transform,
                metadata,
                (cfg.grid.width() * cfg.grid.height()) as u64,
            )
        }
    })
}

/// The raster passes (`engine`) on a thread of their own while this thread, the one that
/// resolved the inputs, runs `ahead` (the zones file: its CRS, as `EPSG:n`, reads in 1.5 ms
/// here, `io::crs`; the transformation's search is the PROJ thread's, `io::proj`). A rerun
/// of a 3 Mpx mosaic: 193 against 209 ms (median of 12, `scripts/rerun-ab.sh`,
/// `docs/PERFORMANCE.md` run X) with the zones file made on a thread of its own, which read
/// the CRS's WKT1 again and was still searching PROJ's operations when the zones began.
fn beside_engine<E: Send, A>(
    engine: impl FnOnce() -> E + Send,
    ahead: impl FnOnce() -> A,
) -> Result<(E, A)> {
    std::thread::scope(|s| {
        let passes = std::thread::Builder::new()
            .name("passes".into())
            .spawn_scoped(s, engine)
            .map_err(|e| Error::Internal(format!("starting the raster passes' thread: {e}")))?;
        let made = ahead();
        let e = passes
            .join()
            .map_err(|p| crate::engine::driver::panicked("the raster passes", &*p))?;
        Ok((e, made))
    })
}

/// The class raster the passes write at `path`; without `--min-radius` it becomes the COG, so
/// it carries the overviews. With `--state` (`state`), the one kept from the last run when it
/// holds this run's grid (updated in place: `kept_classes`), and what to keep of this one.
fn class_raster(
    args: &DetectArgs,
    cfg: &RunConfig,
    state: Option<&State>,
    path: &Path,
    (georef, metadata): (&GeoRef, &[(String, String)]),
) -> Result<(ClassRaster, Option<Keeping>)> {
    let grid = cfg.grid;
    let (w, h, tile) = (grid.width(), grid.height(), grid.tile_size());
    let keeping = Keeping::plan(
        cfg,
        state.is_some(),
        args.min_radius,
        (path, georef, metadata),
    );
    let kept = keeping
        .as_ref()
        .zip(state)
        .and_then(|(k, st)| k.open_kept(st, tile));
    if let Some(r) = kept {
        return Ok((r, keeping));
    }
    let create = if args.min_radius.is_none() {
        ClassRaster::create_for_cog
    } else {
        ClassRaster::create
    };
    Ok((create(path, w, h, tile, georef, metadata)?, keeping))
}

/// The COG copy of the class raster `src` into `dst`. Given a stop flag it runs beside the
/// zones' seam step (with two threads or more), at background priority: its compression
/// threads take the core the seam step leaves idle, and both once the seam step is done,
/// without slowing the seam step down (on one thread beside it, the COG was the last step of
/// an urban rerun; on every thread at normal priority it would take its share of the seam
/// step's core too).
/// It owns what it needs: beside the zones it runs on the PROJ thread (`io::proj`), whose PROJ
/// context has read the CRS's names the copy reads back (17–20 ms on a thread of its own).
fn cog_writer(args: &DetectArgs, cfg: &RunConfig, src: &Path, dst: &Path) -> CogWriter {
    // (GDAL reads GDAL_CACHEMAX once, at its first read: a smaller cache for the copy cannot
    // be set here, and `configure_gdal`'s 128 MiB holds for the whole run.)
    let (src, dst) = (src.to_path_buf(), dst.to_path_buf());
    let (threads, co, mode) = (
        cfg.threads.get(),
        args.creation_options.clone(),
        args.progress,
    );
    Arc::new(move |stop: Option<&AtomicBool>| {
        if stop.is_some() {
            io::background_priority();
        }
        let seconds = cog::write_cog(&src, &dst, threads, &co, (mode, stop))?;
        crate::engine::atomic::flush_soon(&dst);
        Ok(seconds)
    })
}

/// The COG copy as [`cog_writer`] makes it; given a stop flag, it runs beside the zones.
type CogWriter = Arc<dyn Fn(Option<&AtomicBool>) -> Result<f64> + Send + Sync>;

/// The DSM and the DTM opened (a folder's mosaic built, or kept from the state folder `kept`).
fn resolve_models(
    args: &DetectArgs,
    work: &Path,
    kept: Option<&Path>,
) -> (Result<RasterInfo>, Result<RasterInfo>) {
    if kept.is_some_and(io::vrt_cache::kept_for_both) {
        // With both mosaics' VRTs kept, resolving reads little (with their CRSs kept too,
        // nothing through PROJ: `io::crs`). Measured before the CRSs were kept, when PROJ's
        // start-up was paid per thread (≈ 15 ms each, contended), in turn on one thread was
        // quicker (42 against 55 ms on a 36-file rerun, the median of six).
        let dsm = io::resolve_kept("DSM", &args.dsm, work, kept);
        (dsm, io::resolve_kept("DTM", &args.dtm, work, kept))
    } else {
        // The two models on two threads: a folder's mosaic opens every file (a millisecond
        // each, and PROJ's first look-up), a tenth of a second on each side of 36 files.
        std::thread::scope(|s| {
            let dtm = s.spawn(|| io::resolve_kept("DTM", &args.dtm, work, kept));
            let dsm = io::resolve_kept("DSM", &args.dsm, work, kept);
            let dtm = dtm
                .join()
                .unwrap_or_else(|_| Err(Error::Internal("resolving the DTM panicked".into())));
            (dsm, dtm)
        })
    }
}

/// The zones, and the COG written on the PROJ thread `proj` from the moment the zones' tiles
/// are done: the seam step that follows runs on fewer threads than the tiles did (the largest
/// zone on one), and the two read the same final class raster and write different files.
/// When the zones fail, the copy is stopped and their error returned.
fn beside_zones<Z>(
    zones: impl FnOnce(Option<&(dyn Fn() + Sync)>) -> Result<Z>,
    cog: CogWriter,
    proj: &ProjThread,
) -> Result<(Z, f64)> {
    let stop = Arc::new(AtomicBool::new(false));
    let (start, started) = crossbeam_channel::bounded::<()>(1);
    let copy = {
        let (cog, stop) = (Arc::clone(&cog), Arc::clone(&stop));
        proj.run(move || started.recv().ok().map(|()| cog(Some(&stop))))
    };
    let tiles_done = move || {
        let _ = start.try_send(());
    };
    let z = zones(Some(&tiles_done));
    drop(tiles_done);
    if z.is_err() {
        stop.store(true, Ordering::Relaxed);
    }
    let c = copy.recv().map_err(|_| cog_panicked())?;
    let z = z?;
    // Not started: the zones finished without reaching their seam step.
    let seconds = match c {
        Some(c) => c?,
        None => proj
            .run(move || cog(None))
            .recv()
            .map_err(|_| cog_panicked())??,
    };
    Ok((z, seconds))
}

/// The zones (when asked for) and the COG: with the PROJ thread, the COG on it, beside the
/// zones' seam step; with one thread (`--threads 1` uses one core), in turn.
fn zones_and_cog<Z>(
    zones: impl FnOnce(Option<&(dyn Fn() + Sync)>) -> Result<Z>,
    cog: CogWriter,
    proj: Option<&ProjThread>,
) -> Result<(Z, f64)> {
    match proj {
        Some(p) => beside_zones(zones, cog, p),
        None => Ok((zones(None)?, cog(None)?)),
    }
}

fn cog_panicked() -> Error {
    Error::Internal("the COG copy panicked".into())
}

/// Passes 1 and 2 into `raster`; with `keys`, each tile's classes hashed on the way
/// (`engine::zones::ClassKeys`).
fn run_engine(
    cfg: &RunConfig,
    inputs: &GdalInputs,
    scratch: &DirScratch,
    raster: &mut ClassRaster,
    keys: bool,
) -> Result<(RunStats, Option<crate::engine::zones::ClassKeys>)> {
    if !keys {
        return Ok((engine::run(cfg, inputs, scratch, raster)?, None));
    }
    let mut keys = crate::engine::zones::ClassKeys::new(cfg.grid);
    let writer = &mut crate::engine::zones::KeyedWriter {
        inner: raster,
        keys: &mut keys,
    };
    Ok((engine::run(cfg, inputs, scratch, writer)?, Some(keys)))
}

/// `--zones`: the zones of the class raster at `classes` into the work directory; with
/// `--state`, tiles whose kept zones are still valid are reused. Returns the radii written and
/// the tiles reused (with `--state`).
fn zones_step(
    args: &DetectArgs,
    cfg: &RunConfig,
    inputs: &GdalInputs,
    (work, classes): (&Path, &Path),
    (state, plan, class_keys): (
        Option<&State>,
        Option<&StatePlan>,
        Option<&crate::engine::zones::ClassKeys>,
    ),
    place: (&GeoRef, &[(String, String)]),
    (scratch, tiles_done, ahead, proj): (
        &DirScratch,
        crate::engine::zones::TilesDone<'_>,
        Option<crate::io::vector::ZonesAhead>,
        Option<&ProjThread>,
    ),
) -> Result<Option<crate::commands::post::ZonesMade>> {
    let Some(z) = &args.zones else {
        return Ok(None);
    };
    // Settled by the first pass.
    let input_keys = match plan {
        Some(_) => Some(scratch.input_keys().ok_or_else(|| {
            Error::Internal("a tile's input key was not settled by pass 1".into())
        })?),
        None => None,
    };
    let store = match state {
        Some(st) => Some(state::ZoneFiles::new(st.zones_dir())?),
        None => None,
    };
    let reuse = match (&store, &input_keys, class_keys) {
        (Some(store), Some(keys), Some(k)) => Some(crate::engine::zones::ZoneReuse {
            input_keys: keys,
            class_keys: k,
            store,
            reused: Default::default(),
            used: Default::default(),
        }),
        _ => None,
    };
    // With --state: the published zones file, when its index allows updating a copy of it.
    let update = zone_update(args, cfg, (state, plan), place.0, place.1);
    let tmp = work.join(zones_file(z));
    log::info!("zones: into {}", tmp.display());
    let flushing = crate::engine::atomic::FlushWhileWritten::start(&tmp);
    let made = crate::commands::post::write_zones(
        cfg,
        classes,
        &tmp,
        inputs,
        place,
        (reuse, Some(scratch), tiles_done),
        (ahead, proj, update.as_ref()),
    )?;
    drop(flushing);
    crate::engine::atomic::flush_soon(&tmp);
    log::info!(
        "zones: {} written{}",
        made.radii.zones,
        made.reused.map_or(String::new(), |r| format!(
            ", {r} tiles' zones kept from the state"
        ))
    );
    Ok(Some(made))
}

/// What the zones step made: the radii written, the tiles reused, and the index of the file
/// (of `file_key`).
fn zones_made_parts(
    made: Option<crate::commands::post::ZonesMade>,
    file_key: u64,
) -> (
    Option<crate::io::vector::RadiusDistribution>,
    Option<u64>,
    Option<WrittenIndex>,
) {
    let Some(m) = made else {
        return (None, None, None);
    };
    let index = m.index.map(|tiles| WrittenIndex { file_key, tiles });
    (Some(m.radii), m.reused, index)
}

/// With `--state` and `--zones FILE.gpkg`: the published file and its index, when this run
/// can update a copy of it (`commands::zone_index`).
fn zone_update(
    args: &DetectArgs,
    cfg: &RunConfig,
    (state, plan): (Option<&State>, Option<&StatePlan>),
    georef: &GeoRef,
    metadata: &[(String, String)],
) -> Option<crate::commands::post::ZoneUpdate> {
    let (st, _) = (state?, plan?);
    let z = args.zones.as_ref().filter(|z| is_updatable(z))?;
    let published = paths::canonical(z);
    let index = ZoneIndex::load(st.dir())?;
    let key = zone_file_key(cfg, georef, metadata);
    index
        .updates(&published, key, &cfg.grid, &georef.geo_transform)
        .then_some(crate::commands::post::ZoneUpdate { published, index })
}

/// A zones file a rerun may update: a GeoPackage (not one staged for PostGIS).
fn is_updatable(z: &Path) -> bool {
    !postgis::is_postgis(z)
        && crate::io::vector::ZonesFormat::for_path(z)
            == Some(crate::io::vector::ZonesFormat::GeoPackage)
}

fn zone_file_key(cfg: &RunConfig, georef: &GeoRef, metadata: &[(String, String)]) -> u64 {
    crate::commands::zone_index::file_key(
        &cfg.grid,
        (&georef.geo_transform, georef.srs.as_deref()),
        metadata,
    )
}

/// After publication with `--state`: the index of the zones file published (`zone_index`),
/// or none. Failing to keep it costs the next run the whole file, nothing else: a warning.
fn keep_zone_index(args: &DetectArgs, st: &State, index: Option<WrittenIndex>) {
    let kept = match (index, args.zones.as_ref().filter(|z| is_updatable(z))) {
        (Some(ix), Some(z)) => ix
            .published_as(&paths::canonical(z))
            .and_then(|ix| ix.save(st.dir())),
        _ => ZoneIndex::remove(st.dir()),
    };
    if let Err(e) = kept {
        log::warn!("the zones file's index was not kept in the state: {e}");
        let _ = ZoneIndex::remove(st.dir());
    }
}

/// With `--zones PG:…`: the staged zones into the database, in one transaction.
fn update_postgis(
    args: &DetectArgs,
    inputs: &GdalInputs,
    cell: CellSize,
    work: &Path,
) -> Result<Option<postgis::PgUpdate>> {
    let Some(conn) = args.zones.as_deref().filter(|z| postgis::is_postgis(z)) else {
        return Ok(None);
    };
    let staged = work.join(zones_file(conn));
    let metadata = run_metadata(args, inputs, cell);
    let u = postgis::update(&conn.to_string_lossy(), &staged, &metadata)?;
    log::info!(
        "PostGIS: {} zone rows kept, {} deleted, {} inserted, committed",
        u.kept,
        u.deleted,
        u.inserted
    );
    Ok(Some(u))
}

/// The run's configuration, and what `-v` says of the inputs and the grid.
fn run_config(
    args: &DetectArgs,
    (dsm, dtm): (&RasterInfo, &RasterInfo),
    cell: CellSize,
    sources: Option<&[Source]>,
) -> Result<RunConfig> {
    // With --state on a folder of files on the pixel grid, processing tiles chosen so that a
    // changed file costs few (a quadtree's blocks must divide the tile).
    let by_files = sources.and_then(|s| {
        state::tile_for_files(s, (dsm.width, dsm.height), |t| args.params.tile_for(t) == t)
    });
    let tile = args.tile_size.or(by_files).unwrap_or(DEFAULT_TILE);
    let mut cfg = RunConfig::new(
        dsm.width,
        dsm.height,
        args.params,
        cell,
        tile,
        args.threads,
        args.progress,
    )?;
    // Pass 1 keeps the zones' slope sums (=pixel: the per-pixel reference of the tests).
    cfg.zone_slopes = args.zones.is_some()
        && std::env::var("LANDING_SITES_ZONE_SLOPES").as_deref() != Ok("pixel");
    // A swapped pair is refused in pass 1 once the tiles left cannot change that.
    cfg.refuse_swapped = !args.accept.contains(&Accept::SwappedModels);
    for r in [dsm, dtm] {
        log::info!(
            "{}: {} ({} file{}), {} × {} px, {}, nodata {}, {}",
            r.role,
            r.listed.display(),
            r.files,
            if r.files == 1 { "" } else { "s" },
            r.width,
            r.height,
            r.data_type,
            r.nodata.value.map_or("none".to_string(), |v| v.to_string()),
            io::crs_name(r)
        );
    }
    let g = cfg.grid;
    log::info!(
        "grid: {} × {} px of {} × {} m in {} tiles of {} px{}, {} threads",
        g.width(),
        g.height(),
        cell.dx(),
        cell.dy(),
        g.len(),
        g.tile_size(),
        match (args.tile_size, by_files) {
            (None, Some(_)) => " (chosen by the source files)",
            _ => "",
        },
        cfg.threads.get()
    );
    log::debug!("parameters: {:?}", args.params);
    Ok(cfg)
}

/// The preview's title: the parameters that decide what is landing.
pub(crate) fn preview_title(p: &Params, min_radius: Option<f64>, cell: CellSize) -> String {
    let mut t = format!(
        "landing-sites {}: slope <= {}°, area >= {} m², objects > {} m, {} order, {}-connected, cell {} m",
        crate::VERSION,
        p.max_slope_deg(),
        p.min_area_m2(),
        p.object_height_m(),
        match p.order() {
            crate::Order::Strict => "strict",
            crate::Order::Paper => "paper",
        },
        match p.connectivity() {
            crate::Connectivity::Eight => 8,
            crate::Connectivity::Four => 4,
        },
        cell.dx()
    );
    if let Some(r) = min_radius {
        t.push_str(&format!(", disc >= {r} m"));
    }
    if let crate::Method::Quadtree(_) = p.method() {
        t.push_str(", quadtree method");
    }
    t
}

/// What every output records of the run (the COG's metadata, the zones' layer metadata, the
/// PostGIS metadata table): the parameters, with units in the names.
fn run_metadata(args: &DetectArgs, inputs: &GdalInputs, cell: CellSize) -> Vec<(String, String)> {
    let mut m = metadata(&args.params, &inputs.dsm, &inputs.dtm, cell);
    if let Some(r) = args.min_radius {
        m.push(("MIN_RADIUS_M".to_string(), r.to_string()));
    }
    m
}

/// The zones of the published map (components of class 1 at `--connectivity`): counted by the
/// zones pass or the radius filter when they ran, equal to the area filter's components in
/// strict order, else counted on the map.
pub(crate) fn published_zones(
    cfg: &RunConfig,
    classes_path: &Path,
    zone_features: Option<u64>,
    zones_with_disc: Option<u64>,
    components: u64,
) -> Result<u64> {
    Ok(match (zone_features, zones_with_disc) {
        (Some(n), _) | (None, Some(n)) => n,
        // Strict order: the zones are the components that passed the area filter.
        (None, None)
            if cfg.params.order() == crate::Order::Strict
                && cfg.params.method() == crate::Method::Paper =>
        {
            components
        }
        // Otherwise objects (or the quadtree's blocks) may split them: count the map's.
        (None, None) => crate::engine::zones::count_zones(
            cfg.grid,
            cfg.params.connectivity(),
            cfg.threads,
            cfg.progress,
            &|| crate::io::ClassFile::open(classes_path, "counting zones"),
        )?,
    })
}

/// RFC 7946 GeoJSON is WGS 84: `--zones *.geojson` needs inputs with a CRS.
fn geojson_has_crs(args: &DetectArgs, inputs: &GdalInputs) -> Result<()> {
    let geojson = args
        .zones
        .as_deref()
        .and_then(crate::io::vector::ZonesFormat::for_path)
        == Some(crate::io::vector::ZonesFormat::GeoJson);
    if geojson && inputs.dsm.crs.is_none() && inputs.dtm.crs.is_none() {
        return Err(Error::Input(
            "--zones *.geojson is RFC 7946 GeoJSON, in WGS 84, and the inputs declare no CRS \
             to transform from: give theirs with -a_srs, or write .gpkg or .fgb"
                .into(),
        ));
    }
    Ok(())
}

/// The work-directory name of the zones file: keeps the extension, which picks the driver.
pub(crate) fn zones_file(z: &Path) -> String {
    if postgis::is_postgis(z) {
        return format!("{ZONES_STEM}.gpkg");
    }
    match z.extension() {
        Some(e) => format!("{ZONES_STEM}.{}", e.to_string_lossy()),
        None => ZONES_STEM.to_string(),
    }
}

/// The summary of a finished run.
fn summarise(
    args: &DetectArgs,
    cfg: &RunConfig,
    inputs: &GdalInputs,
    made: &Made,
    warnings: Vec<String>,
    started: Instant,
) -> Summary {
    let (grid, cell, stats) = (cfg.grid, cfg.cell, &made.stats);
    let [nodata, landing, no_landing, object, no_surface, excluded] = stats.class_counts;
    Summary {
        schema: SUMMARY_SCHEMA,
        tool: "landing-sites",
        version: crate::VERSION,
        started_at: rfc3339(std::time::SystemTime::now() - started.elapsed()),
        finished_at: rfc3339(std::time::SystemTime::now()),
        dsm: input_summary(&inputs.dsm),
        dtm: input_summary(&inputs.dtm),
        output: args.out.display().to_string(),
        width: grid.width(),
        height: grid.height(),
        pixels: (grid.width() * grid.height()) as u64,
        cell_size_m: cell,
        crs: made.crs.clone(),
        parameters: args.params,
        tile_size: grid.tile_size(),
        threads: args.threads.get(),
        class_pixels: ClassPixels {
            nodata,
            landing,
            no_landing,
            object,
            no_surface,
            excluded,
        },
        landing_zones: made.zones,
        landing_area_m2: landing as f64 * cell.area(),
        seam_components: stats.seam_components,
        scratch_bytes: made.scratch_bytes,
        seconds: Seconds {
            pass1: stats.seconds_pass1,
            stitch: stats.seconds_stitch,
            pass2: stats.seconds_pass2,
            cog: made.cog_seconds,
            preview: args.preview.as_ref().map(|_| made.preview_seconds),
            total: started.elapsed().as_secs_f64(),
        },
        warnings,
        min_radius_m: args.min_radius,
        zones_with_disc: made.zones_with_disc,
        zone_features: made.zone_features.clone(),
        zone_tiles_reused: made.zone_tiles_reused,
        postgis: None,
        tiles_reused: stats.tiles_reused,
        class_tiles_kept: stats.tiles_held,
        tiles_computed: stats.tiles_computed,
        exclude: args.exclude.clone(),
        exclude_buffer_m: args.exclude_buffer,
        accepted: made.accepted.clone(),
    }
}

/// Publication: every output is staged complete beside its target first, then all are renamed
/// into place, so a failure before the renames leaves every previous output as it was.
fn publish(
    args: &DetectArgs,
    work: &Path,
    summary: &Summary,
    state: Option<&State>,
    plan: Option<StatePlan>,
) -> Result<()> {
    // Renamed onto the files themselves: a symlinked output is written through.
    let real = |p: &Path| paths::canonical(p);
    let mut staged = Staged::default();
    // With the class names GDAL keeps beside the COG (see `cog::name_classes`), and the
    // preview's world file and CRS.
    stage_with_sides(&mut staged, &real(&args.out), &work.join(COG_FILE))?;
    if let Some(p) = &args.preview {
        stage_with_sides(&mut staged, &real(p), &work.join(PREVIEW_FILE))?;
    }
    if let Some(z) = args.zones.as_ref().filter(|z| !postgis::is_postgis(z)) {
        staged.file(&real(z), &work.join(zones_file(z)))?;
    }
    // What a rerun with nothing to do checks is still in place (the summary it writes again):
    // every file staged, and each output also under the name it was given, so that a symlink
    // pointed at another file since is a changed output.
    let mut outputs = staged.targets();
    let given = [Some(&args.out), args.preview.as_ref()]
        .into_iter()
        .flatten();
    let zones = args.zones.as_ref().filter(|z| !postgis::is_postgis(z));
    for p in given.chain(zones) {
        match std::path::absolute(p) {
            Ok(a) if !outputs.contains(&a) => outputs.push(a),
            _ => {}
        }
    }
    let json = serde_json::to_vec_pretty(summary).expect("summary serialises");
    if let Some(p) = args.summary.as_ref().filter(|p| !is_stdout(p)) {
        staged.bytes(&real(p), &json)?;
    }
    staged.commit()?;
    log::info!("published {}", args.out.display());
    if args.summary.as_ref().is_some_and(|p| is_stdout(p)) {
        print_json(&json)?;
    }
    if let (Some(st), Some(p)) = (state, plan) {
        let run_key = p.run_key().ok_or_else(|| {
            Error::Internal("a tile's input key was not settled by the run".into())
        })?;
        let summary_json = serde_json::to_value(summary).expect("summary serialises");
        st.save(&Manifest {
            version: crate::VERSION.to_string(),
            base_key: p.base_key,
            sources: p.sources,
            published: Some(Published {
                out: args.out.clone(),
                outputs: Some(
                    outputs
                        .into_iter()
                        .map(|o| {
                            let print = Fingerprint::of(&o).ok();
                            (o, print)
                        })
                        .collect(),
                ),
                run_key,
                summary: Some(summary_json),
            }),
        })?;
    }
    Ok(())
}

/// Stages `src` as `target` with the side files GDAL wrote beside it — `SRC.aux.xml` (class
/// names, a PNG's CRS) and a PNG's world file `SRC.wld` — beside the target.
pub(crate) fn stage_with_sides(staged: &mut Staged, target: &Path, src: &Path) -> Result<()> {
    staged.file(target, src)?;
    let aux = PathBuf::from(format!("{}.aux.xml", src.display()));
    if aux.exists() {
        staged.file(Path::new(&format!("{}.aux.xml", target.display())), &aux)?;
    }
    let wld = src.with_extension("wld");
    if wld.exists() {
        staged.file(&target.with_extension("wld"), &wld)?;
    }
    Ok(())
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

/// The run's configuration and, with `--state`, its plan: the source files and their
/// fingerprints (nothing decoded) first, since processing tiles may follow the files.
fn configure(
    args: &DetectArgs,
    state: Option<&State>,
    (dsm, dtm): (&RasterInfo, &RasterInfo),
    cell: CellSize,
) -> Result<(RunConfig, Option<StatePlan>)> {
    let Some(st) = state else {
        return Ok((run_config(args, (dsm, dtm), cell, None)?, None));
    };
    let sources = state::input_sources(dsm, dtm, st.previous.as_ref())?;
    let cfg = run_config(args, (dsm, dtm), cell, Some(&sources))?;
    let plan = plan_state(st, args, (dsm, dtm, sources), &cfg.grid, cell, &|w| {
        args.warn(w)
    })?;
    Ok((cfg, Some(plan)))
}

/// What a run with `--state` computed before starting.
struct StatePlan {
    base_key: u64,
    sources: Vec<Source>,
    /// The state's tiles, keyed (by their rims when `state::rims_apply`).
    scratch: DirScratch,
    /// What the published result depends on besides the tiles.
    after_key: u64,
}

impl StatePlan {
    /// The key of everything published: every tile's input key and the other outputs'
    /// options. `None` while a tile's key waits for this run's first pass.
    fn run_key(&self) -> Option<u64> {
        let keys = self.scratch.input_keys()?;
        let tiles = keys
            .iter()
            .fold(self.base_key, |h, k| fnv(h, &k.to_le_bytes()));
        Some(fnv(tiles, &self.after_key.to_le_bytes()))
    }
}

/// Fingerprints the sources, keys every tile, and voids the state if it was made with other
/// parameters, another grid or another version.
fn plan_state(
    st: &State,
    args: &DetectArgs,
    (dsm, dtm, sources): (&RasterInfo, &RasterInfo, Vec<Source>),
    grid: &TileGrid,
    cell: CellSize,
    warn: &dyn Fn(&str),
) -> Result<StatePlan> {
    // What the first pass depends on: a change voids the tiles. The exclusion layers' files
    // (every file GDAL reads for each) count: a changed layer reruns every tile.
    let mut base_key = state::base_key(&args.params, grid, (dsm, dtm), cell);
    for layer in &args.exclude {
        for f in state::gdal_file_list(Path::new(layer))? {
            let print = serde_json::to_vec(&(&f, Fingerprint::of(&f).ok())).expect("serialises");
            base_key = fnv(base_key, &print);
        }
    }
    base_key = fnv(base_key, &args.exclude_buffer.to_le_bytes());
    if let Some(prev) = &st.previous {
        if prev.base_key != base_key {
            warn("the state was made with other parameters, another grid or another version of landing-sites: rebuilding it");
            st.clear_tiles()?;
        }
    }
    // Folder mosaics on the run's pixel grid: tiles keyed by their core's files and the
    // values of their ring (`algo::rim`), so a changed file recomputes the tiles it covers.
    let scratch = if state::rims_apply(dsm, dtm, &sources) {
        DirScratch::with_rims(
            st.tiles_dir(),
            *grid,
            state::core_keys(grid, base_key, &sources),
        )?
    } else {
        DirScratch::with_keys(st.tiles_dir(), state::tile_keys(grid, base_key, &sources))?
    };
    // The checks accepted too: a run that no longer accepts what the last one did must make
    // the checks again (and refuse, as a clean run would), not report that run's map and its
    // acceptance up to date.
    let mut accepted: Vec<&str> = args.accept.iter().map(|a| a.name()).collect();
    accepted.sort_unstable();
    accepted.dedup();
    let after = serde_json::to_vec(&(
        args.min_radius,
        &args.zones,
        &args.preview,
        &args.creation_options,
        accepted,
    ))
    .expect("serialises");
    Ok(StatePlan {
        base_key,
        sources,
        scratch,
        after_key: fnv(0, &after),
    })
}

/// Passes on what the run recorded in the state warned of and accepted (its summary's
/// `warnings` and `accepted`) when this run finds its map up to date: the map has the same
/// caveats every night it is kept, and a nightly log shows them each time. Warnings this run
/// has already given (`given`: names, CRS) are not repeated.
fn recorded_warnings(args: &DetectArgs, previous: &serde_json::Value, given: &[String]) {
    let texts = |key: &str, field: Option<&str>| -> Vec<String> {
        let items = previous[key]
            .as_array()
            .map(Vec::as_slice)
            .unwrap_or_default();
        items
            .iter()
            .filter_map(|v| field.map_or(v, |f| &v[f]).as_str().map(String::from))
            .collect()
    };
    for w in texts("warnings", None) {
        if !given.contains(&w) {
            args.warn(&format!("{w} (found by the run recorded in the state)"));
        }
    }
    for f in texts("accepted", Some("finding")) {
        args.warn(&format!("accepted: {f} (by the run recorded in the state)"));
    }
}

/// The previous run's summary when it published exactly this run's result and `out` is still
/// the file it wrote.
fn up_to_date(st: &State, out: &Path, run_key: u64) -> Option<serde_json::Value> {
    let p = st.previous.as_ref()?.published.as_ref()?;
    let same_out = std::fs::canonicalize(&p.out).ok()? == std::fs::canonicalize(out).ok()?;
    // Every output as published (the COG among them): one deleted or rewritten since (a zones
    // file, a preview, the COG's class names) is made again, not reported up to date.
    let in_place = p
        .outputs
        .as_ref()?
        .iter()
        .all(|(f, print)| print.is_some() && *print == Fingerprint::of(f).ok());
    (same_out && in_place && p.run_key == run_key).then(|| p.summary.clone().unwrap_or_default())
}

/// Removes entries of `dir` whose names start with `prefix` that a killed run left (used on
/// the state's tile folder, under the state's lock): directories and `*.tmp` files.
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
    // Only what the method that ran uses: the quadtree ignores slope, objects and order.
    let method: Vec<(&str, String)> = match p.method() {
        crate::algo::params::Method::Paper => vec![
            (
                "LANDING_SITES_METHOD",
                "Kakaletsis & Nikolaidis (EUSIPCO 2019), Horn slope".to_string(),
            ),
            ("MAX_SLOPE_DEG", p.max_slope_deg().to_string()),
            ("OBJECT_HEIGHT_M", p.object_height_m().to_string()),
            ("ORDER", p.order().to_string()),
        ],
        crate::algo::params::Method::Quadtree(_) => vec![(
            "LANDING_SITES_METHOD",
            "quadtree height-variance comparator (as in Kakaletsis & Nikolaidis, EUSIPCO 2019)"
                .to_string(),
        )],
    };
    [
        ("LANDING_SITES_VERSION", crate::VERSION.to_string()),
        ("DSM", dsm.given.clone()),
        ("DTM", dtm.given.clone()),
        ("MIN_AREA_M2", p.min_area_m2().to_string()),
        ("CONNECTIVITY", p.connectivity().to_string()),
        ("DSM_GAPS", p.dsm_gaps().to_string()),
        ("METHOD", method_description(p)),
        ("CELL_SIZE_M", format!("{} {}", cell.dx(), cell.dy())),
        (
            "CLASSES",
            "0=nodata 1=landing 2=steep-or-small 3=object 4=no-surface-data 5=excluded".to_string(),
        ),
    ]
    .into_iter()
    .chain(method)
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    /// The COG beside the zones: started once when their tiles are done, on the PROJ thread
    /// (also when they never got there: after them), stopped when they fail (and their error
    /// is the one returned).
    #[test]
    fn the_cog_beside_the_zones_starts_once_and_stops_with_them() {
        #[derive(Default)]
        struct Seen {
            calls: AtomicUsize,
            beside: AtomicUsize,
            elsewhere: AtomicUsize,
            finish: AtomicBool,
            saw_stop: AtomicBool,
        }
        let seen = Arc::new(Seen::default());
        let cog: CogWriter = {
            let seen = Arc::clone(&seen);
            Arc::new(move |stop: Option<&AtomicBool>| {
                seen.calls.fetch_add(1, Ordering::SeqCst);
                if std::thread::current().name() != Some("proj") {
                    seen.elsewhere.fetch_add(1, Ordering::SeqCst);
                }
                if let Some(stop) = stop {
                    seen.beside.fetch_add(1, Ordering::SeqCst);
                    // A copy that ends when the test lets it, or when it is stopped (a minute
                    // at most, so that a broken stop fails the test instead of hanging it).
                    for _ in 0..60_000 {
                        if stop.load(Ordering::SeqCst) {
                            seen.saw_stop.store(true, Ordering::SeqCst);
                            return Err(Error::Runtime("stopped".into()));
                        }
                        if seen.finish.load(Ordering::SeqCst) {
                            break;
                        }
                        std::thread::sleep(std::time::Duration::from_millis(1));
                    }
                }
                Ok(1.5)
            })
        };
        let proj = ProjThread::start().unwrap();
        let counts = || {
            (
                seen.calls.load(Ordering::SeqCst),
                seen.beside.load(Ordering::SeqCst),
            )
        };
        // Tiles done (the hook called twice), then the zones succeed: one copy, beside them.
        let ok = |done: Option<&(dyn Fn() + Sync)>| {
            let done = done.expect("a hook");
            done();
            done();
            seen.finish.store(true, Ordering::SeqCst);
            Ok(7)
        };
        assert_eq!(beside_zones(ok, cog.clone(), &proj).unwrap(), (7, 1.5));
        assert_eq!(counts(), (1, 1));
        assert!(!seen.saw_stop.load(Ordering::SeqCst));
        // The zones never reach their seam step: the copy runs after them.
        let early = |_: Option<&(dyn Fn() + Sync)>| Ok(8);
        assert_eq!(beside_zones(early, cog.clone(), &proj).unwrap(), (8, 1.5));
        assert_eq!(counts(), (2, 1));
        // The zones fail after their tiles: the copy is stopped, the zones' error comes back.
        seen.finish.store(false, Ordering::SeqCst);
        let fail = |done: Option<&(dyn Fn() + Sync)>| -> Result<u32> {
            done.expect("a hook")();
            Err(Error::Input("the zones failed".into()))
        };
        let err = beside_zones(fail, cog, &proj).unwrap_err();
        assert!(err.to_string().contains("the zones failed"), "{err}");
        assert_eq!(counts(), (3, 2));
        assert!(seen.saw_stop.load(Ordering::SeqCst), "the copy was stopped");
        assert_eq!(
            seen.elsewhere.load(Ordering::SeqCst),
            0,
            "every copy on the PROJ thread"
        );
    }

    /// The passes beside what is made ahead: both run, on two threads (the passes on one of
    /// their own, what is made ahead on this one), both results come back; a panic of the
    /// passes is an internal error with its message, after what was made ahead finished.
    #[test]
    fn the_passes_run_on_a_thread_of_their_own_beside_what_is_made_ahead() {
        let here = std::thread::current().id();
        let engine = || {
            (
                std::thread::current().id(),
                std::thread::current().name().map(String::from),
            )
        };
        let ahead = || std::thread::current().id();
        let ((passes, name), made) = beside_engine(engine, ahead).unwrap();
        assert_ne!(passes, here, "the passes ran on this thread");
        assert_eq!(name.as_deref(), Some("passes"));
        assert_eq!(made, here, "what is made ahead ran elsewhere");
        let finished = AtomicBool::new(false);
        let err = beside_engine(
            || -> u8 { panic!("a tile's kernel broke") },
            || finished.store(true, Ordering::SeqCst),
        )
        .unwrap_err();
        assert!(matches!(err, Error::Internal(_)), "{err:?}");
        assert!(err.to_string().contains("a tile's kernel broke"), "{err}");
        assert!(finished.load(Ordering::SeqCst));
    }
}
