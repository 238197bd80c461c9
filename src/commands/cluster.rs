//! The same run spread over many machines: `plan`, `pass1 --shard I`, `stitch`,
//! `classify --shard I`, `publish`, and `slurm` to write (and submit) them as Slurm jobs.
//!
//! Everything moves through one shared directory (the state of `detect --state`, plus):
//! ```text
//! DIR/plan.json            inputs, grid, parameters, shard count (written by plan)
//! DIR/keys.json            each tile's input key (plan)
//! DIR/inputs-…/*.vrt       mosaics of directory or glob inputs (plan; plan.json names it)
//! DIR/tiles/tile-N.bin     first pass of each tile (pass1 shards; reused when still valid)
//! DIR/seams.bin            one bit per seam component: large or not (stitch)
//! DIR/classes/strip-I.tif  classes of shard I's rows (classify shards)
//! ```
//! Shard I owns the tile rows `[I·rows/N, (I+1)·rows/N)`. Every step is idempotent and
//! writes by rename, so a failed task is simply run again; the output equals `detect`'s.

use std::path::{Path, PathBuf};

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::params::Params;
use crate::algo::stitch::{SeamTable, Stitcher};
use crate::commands::detect::{self, target_dir, Accept, Accepted};
use crate::commands::state;
use crate::engine::config::{RunConfig, Threads};
use crate::engine::progress::Mode;
use crate::engine::{self, ClassWriter, DirScratch, Scratch, READ_BAND_PX};
use crate::error::{Error, Result};
use crate::io::cog::{self, ClassRaster, GeoRef};
use crate::io::{self, GdalInputs, RasterInfo};

/// What `plan` fixes for all later steps.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Plan {
    pub version: String,
    /// What GDAL opens for each model (a file, a `/vsi…` path or `DIR/inputs-…/*.vrt`).
    pub dsm: String,
    pub dtm: String,
    /// As the user gave them, for the output's metadata.
    pub dsm_given: String,
    pub dtm_given: String,
    pub params: Params,
    pub tile_size: usize,
    pub width: usize,
    pub height: usize,
    pub shards: usize,
    pub threads: Threads,
    /// Where `slurm`'s publish job writes when `slurm --out` is not given.
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// What `publish` writes besides the COG, and the exclusion layers of pass 1.
    #[serde(default)]
    pub outputs: PlanOutputs,
    /// `plan --accept`: the input checks the user overrides (those on pixels at `stitch`).
    #[serde(default)]
    pub accept: Vec<Accept>,
    /// The checks on the files `plan` made that were accepted, with their findings.
    #[serde(default)]
    pub accepted: Vec<Accepted>,
}

/// The `detect` options that change the published result, fixed by `plan` for every step:
/// exclusion layers (pass 1), the radius filter, zones, summary, preview and COG creation
/// options (`publish`).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct PlanOutputs {
    #[serde(default)]
    pub summary: Option<PathBuf>,
    #[serde(default)]
    pub preview: Option<PathBuf>,
    #[serde(default)]
    pub min_radius_m: Option<f64>,
    #[serde(default)]
    pub zones: Option<PathBuf>,
    #[serde(default)]
    pub exclude: Vec<String>,
    #[serde(default)]
    pub exclude_buffer_m: f64,
    #[serde(default)]
    pub creation_options: Vec<String>,
    /// `-a_srs`: the CRS of inputs that declare none.
    #[serde(default)]
    pub assign_srs: Option<String>,
}

impl PlanOutputs {
    /// Everything that can be checked before any work, as `detect` checks it; paths made
    /// absolute (the steps run elsewhere). With the exclusion layers' warnings.
    fn checked(mut self, d: &RasterInfo, t: &RasterInfo) -> Result<(PlanOutputs, Vec<String>)> {
        if let Some(r) = self.min_radius_m {
            if !(r.is_finite() && r > 0.0) {
                return Err(Error::Input(format!(
                    "--min-radius must be a finite number greater than 0, got {r}"
                )));
            }
        }
        cog::check_cog_options(&self.creation_options)?;
        let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
        for (p, what) in [
            (&mut self.summary, "--summary"),
            (&mut self.preview, "--preview"),
        ] {
            if let Some(x) = p {
                target_dir(x, what)?;
                *x = abs(x);
            }
        }
        if let Some(z) = &mut self.zones {
            if crate::io::postgis::is_postgis(z) {
                crate::io::postgis::open(&z.to_string_lossy())?;
            } else {
                if crate::io::vector::ZonesFormat::for_path(z).is_none() {
                    return Err(Error::Input(format!(
                        "--zones {}: the extension names the format; use one of {}",
                        z.display(),
                        crate::io::vector::ZONES_EXTENSIONS
                    )));
                }
                target_dir(z, "--zones")?;
                *z = abs(z);
            }
        }
        for layer in &mut self.exclude {
            let p = Path::new(layer.as_str());
            if p.exists() {
                *layer = abs(p).display().to_string();
            }
        }
        let warnings = self
            .exclusion(d, t)?
            .map(|l| l.warnings().to_vec())
            .unwrap_or_default();
        Ok((self, warnings))
    }

    /// Refuses outputs that are one another or an input file (each model's files, the
    /// exclusion layers' files) or lie in an input folder, as `detect` does.
    fn refuse_overwrites(&self, out: Option<&Path>, d: &RasterInfo, t: &RasterInfo) -> Result<()> {
        use crate::commands::paths;
        let mut targets = Vec::new();
        if let Some(o) = out {
            targets.push(paths::Target::new("--out", o)?);
        }
        for (p, what) in [
            (&self.summary, "--summary"),
            (&self.preview, "--preview"),
            (&self.zones, "--zones"),
        ] {
            if let Some(p) = p.as_ref().filter(|p| !crate::io::postgis::is_postgis(p)) {
                targets.push(paths::Target::new(what, p)?);
            }
        }
        paths::distinct(&targets)?;
        let mut inputs: Vec<PathBuf> = Vec::new();
        for r in [d, t] {
            inputs.extend(r.sources.iter().cloned());
            inputs.extend(state::model_files(r).unwrap_or_default());
        }
        for layer in &self.exclude {
            inputs.extend(state::gdal_file_list(Path::new(layer)).unwrap_or_default());
        }
        let folders: Vec<PathBuf> = [&d.given, &t.given]
            .into_iter()
            .map(PathBuf::from)
            .filter(|p| p.is_dir())
            .collect();
        paths::not_inputs(&targets, &inputs, &folders)
    }

    /// The exclusion layers opened on the inputs' grid, if any.
    fn exclusion(
        &self,
        d: &RasterInfo,
        t: &RasterInfo,
    ) -> Result<Option<crate::io::exclude::ExclusionLayers>> {
        if self.exclude.is_empty() {
            return Ok(None);
        }
        crate::io::exclude::ExclusionLayers::open(
            &self.exclude,
            self.exclude_buffer_m,
            d.geo_transform,
            d.crs.as_ref().or(t.crs.as_ref()).map(|c| c.wkt.clone()),
            (d.width, d.height),
        )
        .map(Some)
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let b = std::fs::read(path).map_err(|e| {
        Error::Input(format!(
            "cannot read {}: {e} (run `landing-sites plan` first)",
            path.display()
        ))
    })?;
    serde_json::from_slice(&b)
        .map_err(|e| Error::Input(format!("{} is not a valid plan file: {e}", path.display())))
}

/// The opened inputs, grid and cell size of a plan, checked to be what `plan` saw.
struct Opened {
    dir: PathBuf,
    plan: Plan,
    dsm: RasterInfo,
    dtm: RasterInfo,
    cfg: RunConfig,
    keys: Vec<u64>,
}

impl Opened {
    /// The first passes of every tile, kept under the plan's input keys.
    fn tiles(&self) -> Result<DirScratch> {
        DirScratch::with_keys(self.dir.join("tiles"), self.keys.clone())
    }
}

fn open(dir: &Path, progress: Mode) -> Result<Opened> {
    detect::configure_gdal(progress == Mode::Quiet);
    let plan: Plan = read_json(&dir.join("plan.json"))?;
    let keys: Vec<u64> = read_json(&dir.join("keys.json"))?;
    let inputs = dir.join("inputs");
    let mut dsm = io::resolve("DSM", &plan.dsm, &inputs)?;
    let mut dtm = io::resolve("DTM", &plan.dtm, &inputs)?;
    detect::assign_srs(plan.outputs.assign_srs.as_deref(), [&mut dsm, &mut dtm])?;
    let (cell, _) = io::check_pair(&dsm, &dtm)?;
    if (dsm.width, dsm.height) != (plan.width, plan.height) {
        return Err(Error::Input(format!(
            "the inputs changed size since `plan` ({}×{} now); plan again",
            dsm.width, dsm.height
        )));
    }
    let mut cfg = RunConfig::new(
        plan.width,
        plan.height,
        plan.params,
        cell,
        plan.tile_size,
        plan.threads,
        progress,
    )?;
    // With --zones, pass 1 keeps the zones' slope sums, so that publish need not decode the
    // DSM again on its one machine.
    cfg.zone_slopes = plan.outputs.zones.is_some();
    if keys.len() != cfg.grid.len() {
        return Err(Error::Input(format!(
            "{} does not match the plan; plan again",
            dir.join("keys.json").display()
        )));
    }
    Ok(Opened {
        dir: dir.to_path_buf(),
        plan,
        dsm,
        dtm,
        cfg,
        keys,
    })
}

/// The tile rows of shard `i` of `n`.
pub fn shard_rows(rows: usize, n: usize, i: usize) -> std::ops::Range<usize> {
    i * rows / n..(i + 1) * rows / n
}

fn shard_tiles(grid: &TileGrid, n: usize, i: usize) -> Vec<TileId> {
    let rows = shard_rows(grid.rows(), n, i);
    grid.reading_order(READ_BAND_PX)
        .into_iter()
        .filter(|t| rows.contains(&t.row))
        .collect()
}

fn check_shard(plan: &Plan, shard: usize) -> Result<()> {
    if shard >= plan.shards {
        return Err(Error::Input(format!(
            "--shard {shard}: the plan has shards 0..{}",
            plan.shards
        )));
    }
    Ok(())
}

/// What `plan` is asked for.
#[derive(Debug, Clone)]
pub struct PlanRequest<'a> {
    pub dsm: &'a str,
    pub dtm: &'a str,
    /// The shared state directory.
    pub dir: &'a Path,
    /// Array tasks for pass1 and classify.
    pub shards: usize,
    pub params: Params,
    pub tile_size: usize,
    /// Threads per task.
    pub threads: Threads,
    /// Where `slurm`'s publish job writes.
    pub out: Option<&'a Path>,
    pub quiet: bool,
    /// The input checks to go on past (`--accept`).
    pub accept: &'a [Accept],
    pub outputs: PlanOutputs,
}

/// `plan`: resolve and check the inputs, key every tile, fix the shard count. The mosaics of
/// folder inputs are built into a folder of this plan's own (`DIR/inputs-…`), which
/// `plan.json` names: a plan that fails (a refused input) leaves an earlier plan of the folder
/// whole, and a folder it made itself is removed again.
pub fn plan(req: &PlanRequest<'_>) -> Result<Plan> {
    if req.shards == 0 {
        return Err(Error::Input("--shards must be at least 1".into()));
    }
    RunConfig::check_tile_size(req.tile_size)?;
    detect::configure_gdal(req.quiet);
    let dir = req.dir;
    let made_dir = !dir.exists();
    let st = state::State::open(dir)?;
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let inputs = dir.join(format!("inputs-{}-{stamp:x}", std::process::id()));
    let planned = std::fs::create_dir(&inputs)
        .map_err(|e| Error::Input(format!("cannot create {}: {e}", inputs.display())))
        .and_then(|()| plan_in(req, &inputs, &st));
    match &planned {
        // The inputs of earlier plans (and `inputs`, as older versions named it) are void.
        Ok(_) => {
            for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if (name == "inputs" || name.starts_with("inputs-")) && e.path() != inputs {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        Err(_) if made_dir => {
            drop(st);
            let _ = std::fs::remove_dir_all(dir);
        }
        Err(_) => {
            let _ = std::fs::remove_dir_all(&inputs);
        }
    }
    planned
}

/// [`plan`] with the state folder locked and the folder for its mosaics made.
fn plan_in(req: &PlanRequest<'_>, inputs: &Path, st: &state::State) -> Result<Plan> {
    let PlanRequest {
        dsm,
        dtm,
        dir,
        shards,
        params,
        tile_size,
        threads,
        out,
        quiet,
        accept,
        ref outputs,
    } = *req;
    let mut d = io::resolve("DSM", dsm, inputs)?;
    let mut t = io::resolve("DTM", dtm, inputs)?;
    let warn = |w: &str| {
        if !quiet {
            eprintln!("warning: {w}");
        }
    };
    for w in detect::assign_srs(outputs.assign_srs.as_deref(), [&mut d, &mut t])? {
        warn(&w);
    }
    // `detect`'s checks on the files, in its order: a skipped or overlapping tile explains a
    // grid mismatch.
    let how = (accept, "--accept", &warn as &dyn Fn(&str));
    let mut accepted = Vec::new();
    let overlaps = detect::overlapping_tiles(&[&d, &t]);
    detect::check_input(how, Accept::OverlappingTiles, overlaps, &mut accepted)?;
    let skipped = detect::skipped_tiles(&[&d, &t]);
    detect::check_input(how, Accept::SkippedTiles, skipped, &mut accepted)?;
    let (cell, warning) = io::check_pair(&d, &t)?;
    warning
        .into_iter()
        .chain(detect::model_warnings(&d, &t))
        .for_each(|w| warn(&w));
    let one_sided = crate::io::checks::one_sided_crs(&d, &t);
    detect::check_input(how, Accept::OneSidedCrs, one_sided, &mut accepted)?;
    let mode = if quiet { Mode::Quiet } else { Mode::Lines };
    let grid = RunConfig::new(d.width, d.height, params, cell, tile_size, threads, mode)?.grid;
    let (outputs, layer_warnings) = outputs.clone().checked(&d, &t)?;
    layer_warnings.iter().for_each(|w| warn(w));
    outputs.refuse_overwrites(out, &d, &t)?;
    let mut base_key = state::base_key(&params, &grid, (&d, &t), cell);
    // The exclusion layers' files count, as in detect: a changed layer reruns every tile.
    for layer in &outputs.exclude {
        for f in state::gdal_file_list(Path::new(layer))? {
            let print =
                serde_json::to_vec(&(&f, state::Fingerprint::of(&f).ok())).expect("serialises");
            base_key = state::fnv(base_key, &print);
        }
    }
    base_key = state::fnv(base_key, &outputs.exclude_buffer_m.to_le_bytes());
    let sources = state::input_sources(&d, &t, st.previous.as_ref())?;
    let keys = state::tile_keys(&grid, base_key, &sources);
    let abs = |r: &RasterInfo| {
        std::fs::canonicalize(&r.path)
            .map(|p| p.display().to_string())
            .unwrap_or_else(|_| r.path.display().to_string())
    };
    let plan = Plan {
        version: crate::VERSION.to_string(),
        dsm: abs(&d),
        dtm: abs(&t),
        dsm_given: dsm.to_string(),
        dtm_given: dtm.to_string(),
        params,
        tile_size,
        width: grid.width(),
        height: grid.height(),
        shards: shards.min(grid.rows()),
        threads,
        out: out.map(|o| std::path::absolute(o).unwrap_or_else(|_| o.to_path_buf())),
        outputs,
        accept: accept.to_vec(),
        accepted,
    };
    crate::engine::atomic::write(
        &dir.join("keys.json"),
        &serde_json::to_vec(&keys).expect("serialises"),
    )?;
    crate::engine::atomic::write(
        &dir.join("plan.json"),
        &serde_json::to_vec_pretty(&plan).expect("serialises"),
    )?;
    // Results of another plan are void.
    let _ = std::fs::remove_file(dir.join("seams.bin"));
    let _ = std::fs::remove_file(dir.join(FINDINGS_FILE));
    let _ = std::fs::remove_dir_all(dir.join("classes"));
    Ok(plan)
}

/// `pass1 --shard I`: first pass of the shard's tiles not already valid in the state.
pub fn pass1(dir: &Path, shard: usize, progress: Mode) -> Result<(usize, usize)> {
    let o = open(dir, progress)?;
    check_shard(&o.plan, shard)?;
    let scratch = o.tiles()?;
    let grid = o.cfg.grid;
    let mine = shard_tiles(&grid, o.plan.shards, shard);
    let todo: Vec<TileId> = mine
        .iter()
        .copied()
        .filter(|&t| scratch.reuse(grid.index(t)).is_none())
        .collect();
    let exclusion = o.plan.outputs.exclusion(&o.dsm, &o.dtm)?;
    let mut inputs = GdalInputs::new(o.dsm, o.dtm);
    if let Some(layers) = exclusion {
        inputs = inputs.with_exclusion(layers);
    }
    engine::pass1(&o.cfg, &todo, &inputs, &scratch, &mut |_, _, _| Ok(()))?;
    Ok((mine.len() - todo.len(), todo.len()))
}

/// What `stitch` found: the large flat components (the zones in strict order) and what the
/// user should know of pass 1's counts.
pub struct Stitched {
    pub zones: u64,
    pub findings: Findings,
}

/// What `stitch` tells of pass 1's counts, as `detect` would: its warnings (DSM heights under
/// the ground) and the checks `plan --accept` let through. Kept in the state folder for
/// `publish` to repeat and put in the summary.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Findings {
    pub warnings: Vec<String>,
    pub accepted: Vec<Accepted>,
    /// Pixels valid in both models (`publish` warns of a DSM with none: `empty_models`).
    #[serde(default)]
    pub valid_both: Option<u64>,
}

/// Where the stitch keeps its [`Findings`].
const FINDINGS_FILE: &str = "findings.json";

/// `stitch`: the global union-find over every tile's seams.
pub fn stitch(dir: &Path) -> Result<Stitched> {
    let o = open(dir, Mode::Quiet)?;
    // An earlier stitch's results go first: a stitch that refuses leaves `classify` and
    // `publish` nothing to go on with, not the results of tiles since recomputed.
    for f in ["seams.bin", "zones.json", FINDINGS_FILE] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let scratch = o.tiles()?;
    let (grid, cell) = (o.cfg.grid, o.cfg.cell);
    let mut stitcher = Stitcher::new(
        grid,
        o.plan.params.connectivity(),
        o.plan.params.merge_tolerance(),
    );
    let mut zones = 0;
    let mut missing = Vec::new();
    let mut checks = crate::algo::tile::Checks::default();
    for id in grid.reading_order(READ_BAND_PX) {
        match scratch.reuse(grid.index(id)) {
            Some(fp) => {
                zones += fp.interior_zones;
                checks.add(&fp.checks);
                stitcher.add(fp.seams);
            }
            None => missing.push(id),
        }
    }
    if !missing.is_empty() {
        let shards: std::collections::BTreeSet<usize> = missing
            .iter()
            .map(|t| {
                (0..o.plan.shards)
                    .find(|&i| shard_rows(grid.rows(), o.plan.shards, i).contains(&t.row))
                    .unwrap_or(0)
            })
            .collect();
        return Err(Error::Runtime(format!(
            "{} tiles have no valid first pass; rerun pass1 for shards {shards:?}",
            missing.len()
        )));
    }
    // `detect`'s checks on pass 1's counts: heights no terrain has refused whatever `plan
    // --accept` said, the pair's checks unless it named them.
    if let Some(why) = checks.implausible_heights() {
        return Err(Error::Input(why));
    }
    // (Whether the DTM has a valid pixel is not counted here: with none, there is no map to
    // make either.)
    let gaps = o.plan.params.dsm_gaps();
    if let Some(why) = crate::io::checks::no_dsm_as_ground(&checks, gaps, true) {
        return Err(Error::Input(why));
    }
    let mut accepted = Vec::new();
    let warn = |w: &str| eprintln!("warning: {w}");
    let how = (&o.plan.accept[..], "plan --accept", &warn as &dyn Fn(&str));
    let swapped = checks.swapped_models();
    detect::check_input(how, Accept::SwappedModels, swapped, &mut accepted)?;
    let identical = crate::io::checks::identical_models(&checks);
    detect::check_input(how, Accept::IdenticalModels, identical, &mut accepted)?;
    let params = &o.plan.params;
    let findings = Findings {
        warnings: crate::io::checks::no_ground(&checks, params.object_height_m())
            .into_iter()
            .chain(crate::io::checks::underground(&checks, params.dsm_gaps()))
            .collect(),
        accepted,
        valid_both: Some(checks.valid_both),
    };
    let table = stitcher.finish(cell, &o.plan.params);
    zones += table.zones;
    // (Written before the count `publish` requires, so a count found has its findings.)
    crate::engine::atomic::write(
        &dir.join(FINDINGS_FILE),
        &serde_json::to_vec(&findings).expect("serialises"),
    )?;
    crate::engine::atomic::write(&dir.join("seams.bin"), &table.encode())?;
    crate::engine::atomic::write(&dir.join("zones.json"), zones.to_string().as_bytes())?;
    Ok(Stitched { zones, findings })
}

/// The findings the stitch wrote into the state folder `dir` (none when it wrote none: a
/// state stitched by an earlier version).
fn stitch_findings(dir: &Path) -> Result<Findings> {
    let path = dir.join(FINDINGS_FILE);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| {
            Error::Input(format!(
                "{}: {e} (run `landing-sites stitch` again)",
                path.display()
            ))
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Findings::default()),
        Err(e) => Err(Error::io(format!("reading {}", path.display()), e)),
    }
}

/// Writes tiles into a strip raster whose first row is raster row `y0`.
struct StripWriter {
    raster: ClassRaster,
    y0: usize,
}

impl ClassWriter for StripWriter {
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()> {
        self.raster.write(
            Rect {
                y: core.y - self.y0,
                ..core
            },
            classes,
        )
    }
}

fn strip_path(dir: &Path, i: usize) -> PathBuf {
    dir.join("classes").join(format!("strip-{i:05}.tif"))
}

/// `classify --shard I`: second pass of the shard's tiles into its strip.
pub fn classify(
    dir: &Path,
    shard: usize,
    progress: Mode,
) -> Result<[u64; crate::algo::mask::class::COUNT]> {
    let o = open(dir, progress)?;
    let grid = o.cfg.grid;
    check_shard(&o.plan, shard)?;
    let seams = std::fs::read(dir.join("seams.bin")).map_err(|e| {
        Error::Input(format!(
            "no stitch result in {}: {e} (run `landing-sites stitch`)",
            dir.display()
        ))
    })?;
    let table = SeamTable::decode(&seams).ok_or_else(|| {
        Error::Runtime("seams.bin is corrupt; rerun `landing-sites stitch`".into())
    })?;
    let scratch = o.tiles()?;
    let rows = shard_rows(grid.rows(), o.plan.shards, shard);
    let t = grid.tile_size();
    let (y0, y1) = (rows.start * t, (rows.end * t).min(grid.height()));
    let tiles: Vec<usize> = shard_tiles(&grid, o.plan.shards, shard)
        .iter()
        .map(|&id| grid.index(id))
        .collect();
    std::fs::create_dir_all(dir.join("classes")).map_err(|e| Error::io("creating classes/", e))?;
    let out = strip_path(dir, shard);
    let tmp = out.with_extension("part.tif");
    let gt = o.dsm.geo_transform;
    let georef = GeoRef::of(
        [gt[0], gt[1], 0.0, gt[3] + y0 as f64 * gt[5], 0.0, gt[5]],
        o.dsm.crs.as_ref().or(o.dtm.crs.as_ref()),
    );
    let write = || -> Result<_> {
        let raster = ClassRaster::create(&tmp, grid.width(), y1 - y0, t, &georef, &[])?;
        let mut w = StripWriter { raster, y0 };
        let counts = engine::pass2(&o.cfg, &tiles, &table, &scratch, &mut w)?.counts;
        w.raster.close()?;
        Ok(counts)
    };
    // A strip half written goes (on a full disk it held the room the next step needs).
    let counts = write().inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })?;
    std::fs::rename(&tmp, &out).map_err(|e| Error::io(format!("writing {}", out.display()), e))?;
    Ok(counts)
}

/// `publish --out`: the strips into one class raster, then what `plan` asked for — the radius
/// filter, the zones, the COG, the preview, the summary — in a work directory beside `--out`,
/// and all renamed into place together (a PostGIS target updated in one transaction first),
/// as `detect` publishes. Returns the stitch's warnings and its own (a model with no valid
/// pixel: `empty_models`), for the caller to repeat.
pub fn publish(dir: &Path, out: &Path, progress: Mode) -> Result<Vec<String>> {
    let o = open(dir, progress)?;
    let mut findings = stitch_findings(dir)?;
    let out_dir = target_dir(out, "--out")?;
    let (mut d, mut t) = (o.dsm.clone(), o.dtm.clone());
    (d.given, t.given) = (o.plan.dsm_given.clone(), o.plan.dtm_given.clone());
    o.plan.outputs.refuse_overwrites(Some(out), &d, &t)?;
    let strips: Vec<PathBuf> = (0..o.plan.shards).map(|i| strip_path(dir, i)).collect();
    if let Some(m) = strips.iter().position(|p| !p.exists()) {
        return Err(Error::Runtime(format!(
            "shard {m} has no classes yet ({}); run classify --shard {m}",
            strips[m].display()
        )));
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    crate::engine::workdir::sweep(&out_dir);
    let work =
        crate::engine::workdir::WorkDir::create(&out_dir, &format!(".{name}.landing-sites-"))?;
    let georef = GeoRef::of(
        o.dsm.geo_transform,
        o.dsm.crs.as_ref().or(o.dtm.crs.as_ref()),
    );
    let mut dsm_named = o.dsm.clone();
    dsm_named.given = o.plan.dsm_given.clone();
    let mut dtm_named = o.dtm.clone();
    dtm_named.given = o.plan.dtm_given.clone();
    let mut metadata = detect::metadata(&o.plan.params, &dsm_named, &dtm_named, o.cfg.cell);
    if let Some(r) = o.plan.outputs.min_radius_m {
        metadata.push(("MIN_RADIUS_M".to_string(), r.to_string()));
    }
    let classes = work.path().join("classes.tif");
    let counts = assemble(&o, &strips, &classes, &georef, &metadata)?;
    let pixels = (o.cfg.grid.width() * o.cfg.grid.height()) as u64;
    let empty = crate::io::checks::empty_models(&counts, pixels, findings.valid_both);
    findings.warnings.splice(0..0, empty);
    let made = post_steps(&o, work.path(), &classes, counts, (&georef, &metadata))?;
    let tmp = work.path().join("out.tif");
    cog::write_cog(
        &made.classes,
        &tmp,
        o.plan.threads.get(),
        &o.plan.outputs.creation_options,
        (progress, None),
    )?;
    cog::name_classes(&tmp)?;
    let outs = &o.plan.outputs;
    if outs.preview.is_some() {
        let text = crate::io::preview::PreviewText {
            title: detect::preview_title(&o.plan.params, outs.min_radius_m, o.cfg.cell),
            counts: made.counts,
        };
        crate::io::preview::write_preview(&tmp, &work.path().join("preview.png"), &text)?;
    }
    if let Some(z) = outs
        .zones
        .as_ref()
        .filter(|z| crate::io::postgis::is_postgis(z))
    {
        let staged = work.path().join(detect::zones_file(z));
        crate::io::postgis::update(&z.to_string_lossy(), &staged, &metadata)?;
    }
    stage_all(&o, out, work.path(), &made, &findings)?;
    Ok(findings.warnings)
}

/// The classes of every strip copied into one raster at `classes`; returns the pixels per
/// class.
fn assemble(
    o: &Opened,
    strips: &[PathBuf],
    classes: &Path,
    georef: &GeoRef,
    metadata: &[(String, String)],
) -> Result<[u64; crate::algo::mask::class::COUNT]> {
    use crate::algo::mask::class;
    let grid = o.cfg.grid;
    // The COG's overviews are built as tiles are written, unless the radius filter rewrites it.
    let create = if o.plan.outputs.min_radius_m.is_none() {
        ClassRaster::create_for_cog
    } else {
        ClassRaster::create
    };
    let mut full = create(
        classes,
        grid.width(),
        grid.height(),
        grid.tile_size(),
        georef,
        metadata,
    )?;
    let mut counts = [0u64; class::COUNT];
    let t = grid.tile_size();
    for (i, p) in strips.iter().enumerate() {
        let ds = gdal::Dataset::open(p)
            .map_err(|e| Error::gdal(format!("opening {}", p.display()), e))?;
        let band = ds.rasterband(1).map_err(|e| Error::gdal("strip band", e))?;
        let (w, h) = band.size();
        let y0 = shard_rows(grid.rows(), o.plan.shards, i).start * t;
        let mut y = 0;
        while y < h {
            let n = t.min(h - y);
            let buf = band
                .read_as::<u8>((0, y as isize), (w, n), (w, n), None)
                .map_err(|e| Error::gdal(format!("reading {}", p.display()), e))?;
            class::count_into(&mut counts, buf.data());
            let rect = Rect {
                x: 0,
                y: y0 + y,
                w,
                h: n,
            };
            full.write(rect, buf.data())?;
            y += n;
        }
    }
    full.close()?;
    Ok(counts)
}

/// What `publish` made in its work directory besides the COG.
struct Published {
    /// The class raster the COG is copied from (after the radius filter, if any).
    classes: PathBuf,
    counts: [u64; crate::algo::mask::class::COUNT],
    landing_zones: u64,
    zone_features: Option<crate::io::vector::RadiusDistribution>,
}

/// The radius filter and the zones on the assembled classes, as `detect` runs them.
fn post_steps(
    o: &Opened,
    work: &Path,
    classes: &Path,
    mut counts: [u64; crate::algo::mask::class::COUNT],
    place: (&GeoRef, &[(String, String)]),
) -> Result<Published> {
    let outs = &o.plan.outputs;
    let mut classes = classes.to_path_buf();
    let mut kept = None;
    if let Some(r) = outs.min_radius_m {
        let filtered = work.join("classes-radius.tif");
        let (c, k) = crate::commands::post::apply_min_radius(
            &o.cfg, &classes, &filtered, r, place.0, place.1, None,
        )?;
        let _ = std::fs::remove_file(&classes);
        (classes, counts, kept) = (filtered, c, Some(k));
    }
    let zone_features = match &outs.zones {
        Some(z) => {
            let inputs = GdalInputs::new(o.dsm.clone(), o.dtm.clone());
            let tmp = work.join(detect::zones_file(z));
            let scratch = o.tiles()?;
            let made = crate::commands::post::write_zones(
                &o.cfg,
                &classes,
                &tmp,
                &inputs,
                place,
                (None, Some(&scratch), None),
                (None, None, None),
            )?;
            Some(made.radii)
        }
        None => None,
    };
    // The stitch's count of large components (the zones in strict order), as it wrote it.
    let components: u64 = std::fs::read_to_string(o.dir.join("zones.json"))
        .ok()
        .and_then(|t| t.trim().parse().ok())
        .ok_or_else(|| {
            Error::Input(format!(
                "no stitch result in {} (run `landing-sites stitch`)",
                o.dir.display()
            ))
        })?;
    let landing_zones = detect::published_zones(
        &o.cfg,
        &classes,
        zone_features.as_ref().map(|d| d.zones),
        kept,
        components,
    )?;
    Ok(Published {
        classes,
        counts,
        landing_zones,
        zone_features,
    })
}

/// Stages every output beside its target, then renames all into place.
fn stage_all(
    o: &Opened,
    out: &Path,
    work: &Path,
    made: &Published,
    findings: &Findings,
) -> Result<()> {
    use crate::engine::atomic::Staged;
    let outs = &o.plan.outputs;
    let mut staged = Staged::default();
    detect::stage_with_sides(&mut staged, out, &work.join("out.tif"))?;
    if let Some(p) = &outs.preview {
        detect::stage_with_sides(&mut staged, p, &work.join("preview.png"))?;
    }
    if let Some(z) = outs
        .zones
        .as_ref()
        .filter(|z| !crate::io::postgis::is_postgis(z))
    {
        staged.file(z, &work.join(detect::zones_file(z)))?;
    }
    if let Some(p) = &outs.summary {
        let [nodata, landing, no_landing, object, no_surface, excluded] = made.counts;
        let j = serde_json::json!({
            "schema": "landing-sites.cluster-summary/1",
            "tool": "landing-sites",
            "version": crate::VERSION,
            "finished_at": crate::engine::progress::rfc3339(std::time::SystemTime::now()),
            "dsm": o.plan.dsm_given,
            "dtm": o.plan.dtm_given,
            "output": out.display().to_string(),
            "width": o.cfg.grid.width(),
            "height": o.cfg.grid.height(),
            "shards": o.plan.shards,
            "parameters": o.plan.params,
            "class_pixels": {"nodata": nodata, "landing": landing, "no_landing": no_landing,
                "object": object, "no_surface": no_surface, "excluded": excluded},
            "landing_zones": made.landing_zones,
            "landing_area_m2": landing as f64 * o.cfg.cell.area(),
            "min_radius_m": outs.min_radius_m,
            "zone_features": made.zone_features,
            "exclude": outs.exclude,
            "exclude_buffer_m": outs.exclude_buffer_m,
            "warnings": findings.warnings,
            "accepted": o.plan.accepted.iter().chain(&findings.accepted).collect::<Vec<_>>(),
        });
        staged.bytes(
            p,
            &serde_json::to_vec_pretty(&j).expect("summary serialises"),
        )?;
    }
    staged.commit()
}

/// `slurm`: writes the four sbatch scripts into `DIR/slurm/` (each with the `#SBATCH` lines of
/// `sbatch`, e.g. `--partition=x`, `--time=02:00:00`) and, with `submit`, submits them
/// chained by `afterok` dependencies; returns where publish writes and the job ids when
/// submitted. Without `out`, publish writes to `plan --out`, else to `DIR/landing-zones.tif`.
pub fn slurm(
    dir: &Path,
    out: Option<&Path>,
    sbatch: &[String],
    submit: bool,
) -> Result<(PathBuf, Vec<String>)> {
    for a in sbatch {
        if !a.starts_with("--") || a.contains('\n') {
            return Err(Error::Input(format!(
                "{a:?}: give sbatch options as --name=value (e.g. --time=02:00:00)"
            )));
        }
    }
    let plan: Plan = read_json(&dir.join("plan.json"))?;
    let out = out
        .map(Path::to_path_buf)
        .or(plan.out.clone())
        .unwrap_or_else(|| dir.join("landing-zones.tif"));
    let exe = std::env::current_exe().map_err(|e| Error::io("locating landing-sites", e))?;
    let dir = std::fs::canonicalize(dir)
        .map_err(|e| Error::io(format!("resolving {}", dir.display()), e))?;
    let out = if out.is_absolute() {
        out.to_path_buf()
    } else {
        std::env::current_dir()
            .map_err(|e| Error::io("cwd", e))?
            .join(out)
    };
    let sdir = dir.join("slurm");
    std::fs::create_dir_all(sdir.join("logs")).map_err(|e| Error::io("creating slurm/", e))?;
    let scripts = sbatch_scripts(&plan, &exe, &dir, &out, sbatch);
    for (name, text) in &scripts {
        std::fs::write(sdir.join(format!("{name}.sbatch")), text)
            .map_err(|e| Error::io(format!("writing {name}.sbatch"), e))?;
    }
    if !submit {
        return Ok((out, Vec::new()));
    }
    let names: Vec<&str> = scripts.iter().map(|(n, _)| *n).collect();
    Ok((out, submit_chain(&sdir, &names)?))
}

/// The four batch scripts (name, text) of a plan: the two array steps and the two single jobs.
fn sbatch_scripts(
    plan: &Plan,
    exe: &Path,
    dir: &Path,
    out: &Path,
    sbatch: &[String],
) -> [(&'static str, String); 4] {
    let sdir = dir.join("slurm");
    let q = |p: &Path| format!("'{}'", p.display().to_string().replace('\'', "'\\''"));
    let header = |name: &str, array: bool| {
        let mut h = format!(
            "#!/bin/bash\n#SBATCH --job-name=ls-{name}\n#SBATCH --cpus-per-task={}\n",
            plan.threads
        );
        if array {
            h += &format!(
                "#SBATCH --array=0-{}\n#SBATCH --output={}/logs/{name}-%a.log\n",
                plan.shards - 1,
                sdir.display()
            );
        } else {
            h += &format!("#SBATCH --output={}/logs/{name}.log\n", sdir.display());
        }
        for a in sbatch {
            h += &format!("#SBATCH {a}\n");
        }
        h + "set -euo pipefail\n"
    };
    let (e, d) = (q(exe), q(dir));
    [
        (
            "pass1",
            format!(
                "{}exec {e} pass1 --state {d} --shard \"$SLURM_ARRAY_TASK_ID\"\n",
                header("pass1", true)
            ),
        ),
        (
            "stitch",
            format!("{}exec {e} stitch --state {d}\n", header("stitch", false)),
        ),
        (
            "classify",
            format!(
                "{}exec {e} classify --state {d} --shard \"$SLURM_ARRAY_TASK_ID\"\n",
                header("classify", true)
            ),
        ),
        (
            "publish",
            format!(
                "{}exec {e} publish --state {d} --out {}\n",
                header("publish", false),
                q(out)
            ),
        ),
    ]
}

/// Submits the scripts `names` in order, each after the previous one succeeded (`afterok`);
/// returns the job ids.
fn submit_chain(sdir: &Path, names: &[&str]) -> Result<Vec<String>> {
    let mut ids: Vec<String> = Vec::new();
    for name in names {
        let mut cmd = std::process::Command::new("sbatch");
        cmd.arg("--parsable");
        if let Some(prev) = ids.last() {
            cmd.arg(format!("--dependency=afterok:{prev}"));
        }
        let o = cmd
            .arg(sdir.join(format!("{name}.sbatch")))
            .output()
            .map_err(|e| Error::Runtime(format!("running sbatch: {e} (is Slurm installed?)")))?;
        if !o.status.success() {
            return Err(Error::Runtime(format!(
                "sbatch {name}.sbatch failed: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            )));
        }
        let id = String::from_utf8_lossy(&o.stdout)
            .trim()
            .split(';')
            .next()
            .unwrap_or_default()
            .to_string();
        ids.push(id);
    }
    Ok(ids)
}
