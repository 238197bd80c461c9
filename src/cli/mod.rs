//! The command line's types (clap) and their conversion into the library's requests; what
//! each command prints when it is done. `main.rs` only parses, dispatches and maps errors.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

mod run;
pub use run::dispatch;

#[derive(Parser)]
#[command(
    name = "landing-sites",
    version,
    about = "Find flat, large, unobstructed UAV landing zones in a DSM and a DTM",
    long_about = "Find flat, large, unobstructed UAV landing zones in a digital surface model (DSM: \
ground, buildings, trees) and a digital terrain model (DTM: bare ground), after Kakaletsis & \
Nikolaidis (EUSIPCO 2019). Streams tiles, so rasters of any size run in bounded memory; writes a \
Cloud-Optimised GeoTIFF.\n\nExit codes: 0 success, 1 failure while running, 2 bad arguments or input, 130/143 stopped by SIGINT/SIGTERM (nothing published)."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// More log lines on stderr: -v what each step did (inputs, grid, tiles, outputs, timings),
    /// -vv also debugging detail and GDAL's own debug messages (CPL_DEBUG). Timestamped when
    /// stderr is not a terminal
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
}

#[derive(Subcommand)]
pub enum Command {
    /// Classify every pixel as landing zone, steep-or-small, or object, into a COG
    #[command(after_long_help = DETECT_EXAMPLES)]
    Detect(Box<DetectCli>),
    /// Generate a synthetic DSM/DTM scene with its ground truth (the paper's synthetic maps)
    #[command(after_long_help = SYNTH_HELP)]
    Synth(SynthCli),
    /// Score a landing map against a truth: precision, recall, F1, IoU, confusion matrix
    #[command(after_long_help = EVAL_HELP)]
    Eval(EvalCli),
    /// Cluster step 1 of 5: fix inputs, grid, parameters and shard count in a shared directory
    #[command(after_long_help = CLUSTER_HELP)]
    Plan(Box<PlanCli>),
    /// Cluster step 2 (array task I): first pass of shard I's tiles
    Pass1(ShardCli),
    /// Cluster step 3 (one job): join components across all tile seams
    Stitch(StateCli),
    /// Cluster step 4 (array task I): classes of shard I's rows
    Classify(ShardCli),
    /// Cluster step 5 (one job): assemble the Cloud-Optimised GeoTIFF
    Publish(PublishCli),
    /// Write the four steps as Slurm batch scripts (and submit them with --submit)
    #[command(after_long_help = CLUSTER_HELP)]
    Slurm(SlurmCli),
    /// The landing zones nearest a position, from the zones file or database (spatial index)
    #[command(after_long_help = NEAREST_HELP)]
    Nearest(NearestCli),
    /// Print a shell completion script (e.g. `landing-sites completions bash >
    /// /etc/bash_completion.d/landing-sites`)
    Completions {
        /// The shell
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Print the manual page (roff; e.g. `landing-sites man > landing-sites.1 && man
    /// ./landing-sites.1`)
    Man,
}

const CLUSTER_HELP: &str = "\
The cluster steps give the same output as `detect`, pixel for pixel, spread over machines that
share DIR (and can read the inputs: a shared filesystem, /vsicurl/, /vsis3/):

  landing-sites plan --dsm DSM --dtm DTM --state DIR --shards 4
  landing-sites slurm --state DIR --out national.tif --submit     # or, by hand:
  landing-sites pass1 --state DIR --shard I        # I = 0..3, in parallel
  landing-sites stitch --state DIR
  landing-sites classify --state DIR --shard I     # I = 0..3, in parallel
  landing-sites publish --state DIR --out national.tif

Each step can be rerun alone after a failure; pass1 reuses the tiles it already finished.
See docs/SCALE_OUT.md.";

#[derive(clap::Args)]
pub struct PlanCli {
    /// Surface model (same forms as detect --dsm)
    #[arg(long)]
    dsm: String,
    /// Terrain model (same forms as detect --dtm)
    #[arg(long)]
    dtm: String,
    /// The shared state directory
    #[arg(long, value_name = "DIR")]
    state: PathBuf,
    /// Number of shards (array tasks) for pass1 and classify
    #[arg(long, value_name = "N")]
    shards: usize,
    #[command(flatten)]
    method: MethodCli,
    /// Processing tile side in pixels
    #[arg(long, value_name = "PX", default_value_t = 1024)]
    tile_size: usize,
    /// Threads per task
    #[arg(long, value_name = "N", default_value_t = 1)]
    threads: usize,
    /// Where `slurm`'s publish job writes the COG [default: DIR/landing-zones.tif]
    #[arg(long, value_name = "ZONES.tif")]
    out: Option<PathBuf>,
    /// What `publish` writes besides the COG, and the exclusion layers pass 1 burns in: as
    /// for detect
    #[command(flatten)]
    outputs: OutputsCli,
    /// The CRS of inputs that declare none (as detect -a_srs)
    #[arg(long = "a_srs", value_name = "SRS")]
    a_srs: Option<String>,
    /// Go on although an input check failed, as for detect: the checks on the files at plan,
    /// swapped-models and identical-models at stitch; recorded in publish's summary. Repeatable
    #[arg(long, value_enum, value_name = "CHECK")]
    accept: Vec<AcceptArg>,
    /// No progress and no warnings on stderr (errors are still reported)
    #[arg(long, short)]
    quiet: bool,
}

#[derive(clap::Args)]
pub struct StateCli {
    /// The shared state directory made by `plan`
    #[arg(long, value_name = "DIR")]
    state: PathBuf,
}

#[derive(clap::Args)]
pub struct ShardCli {
    /// The shared state directory made by `plan`
    #[arg(long, value_name = "DIR")]
    state: PathBuf,
    /// Which shard, 0..N-1 (Slurm: $SLURM_ARRAY_TASK_ID)
    #[arg(long, value_name = "I")]
    shard: usize,
    /// No progress and no warnings on stderr (errors are still reported)
    #[arg(long, short)]
    quiet: bool,
}

#[derive(clap::Args)]
pub struct PublishCli {
    /// The shared state directory made by `plan`
    #[arg(long, value_name = "DIR")]
    state: PathBuf,
    /// The Cloud-Optimised GeoTIFF to write (renamed into place when complete)
    #[arg(long, value_name = "ZONES.tif")]
    out: PathBuf,
    /// No progress and no warnings on stderr (errors are still reported)
    #[arg(long, short)]
    quiet: bool,
}

#[derive(clap::Args)]
pub struct SlurmCli {
    /// The shared state directory made by `plan`
    #[arg(long, value_name = "DIR")]
    state: PathBuf,
    /// Where the publish job writes the COG [default: plan --out, else DIR/landing-zones.tif]
    #[arg(long, value_name = "ZONES.tif")]
    out: Option<PathBuf>,
    /// Slurm partition for all jobs
    #[arg(long)]
    partition: Option<String>,
    /// Wall-clock limit of each job (sbatch --time), e.g. 02:00:00
    #[arg(long, value_name = "TIME")]
    time: Option<String>,
    /// Memory of each job (sbatch --mem), e.g. 4G
    #[arg(long, value_name = "MEM")]
    mem: Option<String>,
    /// Account the jobs are charged to (sbatch --account)
    #[arg(long, value_name = "ACCOUNT")]
    account: Option<String>,
    /// Any other sbatch option for every job, as --name=value (e.g. --sbatch-arg=--qos=long).
    /// Repeatable
    #[arg(
        long = "sbatch-arg",
        value_name = "--NAME=VALUE",
        allow_hyphen_values = true
    )]
    sbatch_arg: Vec<String>,
    /// Submit the jobs (pass1 array → stitch → classify array → publish, afterok) and print their ids
    #[arg(long)]
    submit: bool,
}

const NEAREST_HELP: &str = "\
Reads only features near the position, through the layer's spatial index (GeoPackage R-tree,
FlatGeobuf packed R-tree, PostGIS GiST), widening the search until k zones are found or
--max-distance is reached. Distances are straight lines in the zones' projected CRS, in metres
(a --lonlat position is first transformed into that CRS); bearings are grid bearings, degrees
clockwise from the CRS's north. Equal distances: the smaller id first.

Prints a GeoJSON FeatureCollection (RFC 7946: points in WGS 84; null geometry when the zones
have no CRS) sorted by distance; each feature's properties: id, distance_m, bearing_deg,
inscribed_radius_m, area_m2, lon, lat, x, y (x, y in the zones' CRS).

Examples:
  landing-sites nearest --zones zones.gpkg --lonlat -1.2577,51.7520 -k 3 --min-radius 4
  landing-sites nearest --zones zones.fgb --at 451234,206789 --max-distance 2000 --format text
  landing-sites nearest --zones 'PG:dbname=geo host=/run/postgresql' --lonlat -1.25,51.75

Exit codes: 0 answered (also when no zone qualifies: an empty collection), 2 bad arguments,
an unreadable zones file, or a layer without a spatial index.";

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum NearestFormat {
    /// GeoJSON FeatureCollection (RFC 7946)
    Geojson,
    /// One line per zone, for people
    Text,
}

/// A coordinate pair written `A,B`.
fn pair(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("expected two numbers as A,B, got {s:?}"))?;
    let num = |t: &str| {
        t.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{t:?} is not a finite number"))
    };
    Ok((num(a)?, num(b)?))
}

#[derive(clap::Args)]
#[command(group = clap::ArgGroup::new("position").required(true).args(["at", "lonlat"]))]
pub struct NearestCli {
    /// The zones: a GeoPackage or FlatGeobuf written by detect --zones, or a PG:"…" connection
    #[arg(long, value_name = "ZONES")]
    pub zones: String,
    /// Position in the zones' CRS, as X,Y (e.g. 451234.5,206789)
    #[arg(long, value_name = "X,Y", value_parser = pair, allow_hyphen_values = true)]
    pub at: Option<(f64, f64)>,
    /// Position in WGS 84 as LON,LAT (e.g. -1.2577,51.7520)
    #[arg(long, value_name = "LON,LAT", value_parser = pair, allow_hyphen_values = true)]
    pub lonlat: Option<(f64, f64)>,
    /// How many zones, nearest first
    #[arg(short, value_name = "N", default_value_t = 5)]
    pub k: usize,
    /// Only zones that hold a disc of this radius, metres (the aircraft's footprint)
    #[arg(long, value_name = "M")]
    pub min_radius: Option<f64>,
    /// Only zones of at least this area, m²
    #[arg(long, value_name = "M2")]
    pub min_area: Option<f64>,
    /// Only zones within this distance, metres
    #[arg(long, value_name = "M")]
    pub max_distance: Option<f64>,
    /// Output: geojson (for programs) or text (for people)
    #[arg(long, value_enum, default_value = "geojson")]
    pub format: NearestFormat,
}

const SYNTH_HELP: &str = "\
Writes into --out: dsm.tif and dtm.tif (or, with --tiles K, K×K tiles in dsm/ and dtm/ behind
dsm.vrt and dtm.vrt), truth.tif (classes 0-5 like detect's output), ground.tif (the clean
bare ground before noise, on which the truth is defined) and roads.gpkg (the roads' centre
lines; roads are 6 m wide). GeoTIFF, EPSG:27700, nodata -9999.

Scenes hold multi-scale relief, levelled fields/terraces/car parks, narrow level lanes,
flat-roofed buildings, tree clusters, lakes (flat water: no DSM return, truth class 4), roads
(truth class 5: give roads.gpkg to detect --exclude with --exclude-buffer 3), 3 cm LiDAR noise
on both models, DSM gaps and an irregular survey edge. The same seed always gives the same
files.

Example:
  landing-sites synth --out scene --landscape urban --seed 4
  landing-sites detect --dsm scene/dsm.tif --dtm scene/dtm.tif --out scene/zones.tif
  landing-sites eval --pred scene/zones.tif --truth scene/truth.tif
  landing-sites detect --dsm scene/dsm.tif --dtm scene/dtm.tif --out scene/zones-roads.tif \\
      --exclude scene/roads.gpkg --exclude-buffer 3";

const EVAL_HELP: &str = "\
Scores count the landing class (1) over pixels that are valid (non-zero) in both rasters:
precision = TP/(TP+FP), recall = TP/(TP+FN), F1, IoU = TP/(TP+FP+FN). The confusion matrix
(rows: truth class 0-5, columns: predicted class 0-5) counts every pixel.";

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum MethodArg {
    Paper,
    Quadtree,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum LandscapeArg {
    Rolling,
    Mountain,
    Urban,
}

#[derive(clap::Args)]
pub struct SynthCli {
    /// Output directory (created if missing)
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Width and height in pixels
    #[arg(long, num_args = 2, value_names = ["W", "H"], default_values_t = [2000, 1500])]
    size: Vec<usize>,
    /// Cell size in metres
    #[arg(long, value_name = "M", default_value_t = 1.0)]
    res: f64,
    /// Random seed: the same seed gives the same scene
    #[arg(long, value_name = "N", default_value_t = 1)]
    seed: u64,
    /// Split the DSM and DTM into K×K tile files behind a VRT
    #[arg(long, value_name = "K", default_value_t = 1)]
    tiles: usize,
    /// Kind of terrain
    #[arg(long, value_enum, default_value = "rolling")]
    landscape: LandscapeArg,
    /// Truth: steepest flat ground, degrees
    #[arg(long, value_name = "DEG", default_value_t = 10.0)]
    max_slope: f64,
    /// Truth: smallest landing zone, m²
    #[arg(long, value_name = "M2", default_value_t = 100.0)]
    min_area: f64,
    /// Truth: objects lower than this (m) above ground are not obstacles
    #[arg(long, value_name = "M", default_value_t = 0.5)]
    object_height: f64,
}

#[derive(clap::Args)]
pub struct EvalCli {
    /// The landing map to score (detect's output)
    #[arg(long, value_name = "ZONES.tif")]
    pred: String,
    /// The truth on the same grid (e.g. synth's truth.tif)
    #[arg(long, value_name = "TRUTH.tif")]
    truth: String,
    /// Print one JSON object (precision, recall, f1, iou, counts, confusion)
    #[arg(long)]
    json: bool,
}

const DETECT_EXAMPLES: &str = "\
Output classes (uint8, colour table included):
  0 nodata (DTM missing)   1 landing zone (blue)   2 too steep or too small (light blue)
  3 building or vegetation (yellow)   4 no surface data: DSM missing, often water (grey)
  5 excluded by an --exclude layer (red)

Examples:
  # one pair of GeoTIFFs, paper defaults
  landing-sites detect --dsm dsm.tif --dtm dtm.tif --out zones.tif

  # Environment Agency tiles: a directory (or a quoted glob) is mosaicked through a VRT
  landing-sites detect --dsm 'dsm/*.asc' --dtm dtm/ --out zones.tif --summary zones.json

  # roads and rivers from OS Open Zoomstack / OpenStreetMap kept out, 5 m either side
  landing-sites detect --dsm dsm.tif --dtm dtm.tif --out zones.tif \\
      --exclude roads.gpkg --exclude rivers.shp --exclude-buffer 5

  # a heavier aircraft: gentler slope, larger clear area, objects removed before measuring area
  landing-sites detect --dsm dsm.tif --dtm dtm.tif --out zones.tif \\
      --max-slope 5 --min-area 400 --order paper --preview zones.png";

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum DsmGapsArg {
    NoSurface,
    Ground,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum AcceptArg {
    /// DSM below the DTM over much of the raster
    SwappedModels,
    /// the DSM and the DTM hold the same heights nearly everywhere
    IdenticalModels,
    /// tiles of one model's folder or glob overlap
    OverlappingTiles,
    /// one model declares a CRS, the other none
    OneSidedCrs,
    /// GDAL's VRT builder left tiles of a folder or glob out of the mosaic
    SkippedTiles,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum OrderArg {
    Strict,
    Paper,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum ConnArg {
    #[value(name = "8")]
    Eight,
    #[value(name = "4")]
    Four,
}

/// The method and its thresholds, shared by `detect` and `plan`.
#[derive(clap::Args, Clone)]
pub struct MethodCli {
    /// Steepest ground that still counts as flat, in degrees (Horn's slope of the DSM)
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    max_slope: f64,
    /// Height above the DTM from which a DSM pixel is an object (building, vegetation), metres
    #[arg(
        long,
        value_name = "M",
        default_value_t = 0.5,
        allow_negative_numbers = true
    )]
    object_height: f64,
    /// Smallest flat area that counts as a landing zone, square metres
    #[arg(
        long,
        value_name = "M2",
        default_value_t = 100.0,
        allow_negative_numbers = true
    )]
    min_area: f64,
    /// Pixel connectivity of zones: 8 (corners touch) or 4 (edges only)
    #[arg(long, value_enum, default_value = "8")]
    connectivity: ConnArg,
    /// What a DSM gap over valid DTM is (no LiDAR return: mostly water, also glass and dark
    /// roofs): no-surface = class 4, never landing; ground = the paper's rule, filled from
    /// the DTM as bare ground (only when you know your gaps are ground)
    #[arg(long, value_enum, default_value = "no-surface")]
    pub dsm_gaps: DsmGapsArg,
    /// When objects are cut out: strict = before measuring areas, so every zone is at least
    /// --min-area of clear ground; paper = after the area filter, as the paper does (zones may
    /// then be smaller than --min-area)
    #[arg(long, value_enum, default_value = "strict")]
    order: OrderArg,
    /// Method: the paper's slope/object/area method, or its quadtree height-variance
    /// comparator (which ignores objects: classes 0, 1 and 2 only)
    #[arg(long, value_enum, default_value = "paper")]
    method: MethodArg,
    /// Quadtree: largest height variance of a landing block, m² (default: best mean F1 of a
    /// sweep on synthetic scenes, docs/RESULTS.md)
    #[arg(
        long,
        value_name = "M2",
        default_value_t = 1.0,
        allow_negative_numbers = true
    )]
    max_variance: f64,
    /// Quadtree: smallest block side, pixels (a power of two)
    #[arg(long, value_name = "PX", default_value_t = 4)]
    min_block: usize,
    /// Quadtree: root block side, pixels (a power of two; tiles are rounded up to multiples)
    #[arg(long, value_name = "PX", default_value_t = 64)]
    max_block: usize,
    /// Quadtree: neighbouring blocks merge when their mean heights differ by at most this, m
    #[arg(
        long,
        value_name = "M",
        default_value_t = 0.15,
        allow_negative_numbers = true
    )]
    merge_tolerance: f64,
}

/// The options that change what a run publishes, shared by `detect` and `plan`.
#[derive(clap::Args)]
pub struct OutputsCli {
    /// Also write a JSON summary: inputs, grid, parameters, pixels per class, zones, timings
    #[arg(long, value_name = "SUMMARY.json")]
    pub summary: Option<PathBuf>,
    /// Also write a PNG preview: the map in the class colours with a title, scale bar and
    /// legend, and a world file (FILE.wld) beside it
    #[arg(long, value_name = "PREVIEW.png")]
    pub preview: Option<PathBuf>,
    /// Footprint-aware safety: a zone counts only if a disc of this radius (metres) of landing
    /// ground fits in it (raster edge and nodata are obstacles); others become class 2
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    pub min_radius: Option<f64>,
    /// Also write the landing zones as polygons with area, centroid, WGS 84 touchdown point,
    /// slope statistics and inscribed radius: .gpkg (with a touchdown layer), .geojson
    /// (RFC 7946), .fgb, or a PostGIS database as PG:"dbname=… host=…" (updated in one
    /// transaction; see docs/SERVING.md)
    #[arg(long, value_name = "ZONES.gpkg|PG:…")]
    pub zones: Option<PathBuf>,
    /// An exclusion layer: any OGR vector (GeoPackage, Shapefile, GeoJSON, FlatGeobuf;
    /// polygons, lines, points) or a raster mask (non-zero = excluded), in any CRS (refused
    /// when its coordinates cannot be in the CRS it declares, as a GeoJSON file of metres
    /// without a `crs` member). Its pixels become class 5 before zones are formed. Repeatable
    #[arg(long, value_name = "PATH")]
    pub exclude: Vec<String>,
    /// Widen every excluded feature by this many metres (e.g. half a road's width plus a margin)
    #[arg(
        long,
        value_name = "M",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub exclude_buffer: f64,
    /// A creation option of GDAL's COG driver, as gdal_translate takes it (COMPRESS=ZSTD,
    /// LEVEL=9, PREDICTOR=YES, BLOCKSIZE=256, OVERVIEW_RESAMPLING=MODE, …), over this tool's
    /// defaults (DEFLATE level 1, 512-px blocks, NEAREST overviews). Repeatable; options the
    /// driver does not take are refused with GDAL's message
    #[arg(long = "co", value_name = "KEY=VALUE")]
    pub co: Vec<String>,
}

#[derive(clap::Args)]
pub struct DetectCli {
    /// Surface model: a raster file GDAL opens (GeoTIFF, .asc, VRT), a directory of tiles, or a
    /// quoted glob such as 'tiles/*_DSM_1M.asc'
    #[arg(long, value_name = "DSM")]
    dsm: String,
    /// Terrain model (bare ground) on the same grid as the DSM; same forms as --dsm
    #[arg(long, value_name = "DTM")]
    dtm: String,
    /// Output Cloud-Optimised GeoTIFF; written beside itself and renamed into place when complete
    #[arg(long, value_name = "ZONES.tif")]
    out: PathBuf,
    #[command(flatten)]
    method: MethodCli,
    /// Processing tile side in pixels (memory grows with its square; the output does not
    /// change) [default: 1024; with --state on a folder of files on one pixel grid, the side in
    /// 256-2048 px whose tiles a changed file touches the fewest pixels of (on a regular grid,
    /// one that divides the files or the files' own; on a tie the nearest 1024), so a nightly
    /// rerun recomputes little more than the files that changed]
    #[arg(long, value_name = "PX")]
    tile_size: Option<usize>,
    /// Worker threads [default: all cores]
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
    #[command(flatten)]
    outputs: OutputsCli,
    /// Go on although an input check failed, and record it in the summary: swapped-models,
    /// identical-models, overlapping-tiles, one-sided-crs, skipped-tiles. Repeatable
    #[arg(long, value_enum, value_name = "CHECK")]
    accept: Vec<AcceptArg>,
    /// A GDAL configuration option for this run, as every GDAL program takes it (e.g.
    /// --config GDAL_CACHEMAX 64, --config AWS_REGION eu-west-2). Repeatable
    #[arg(long = "config", num_args = 2, value_names = ["KEY", "VALUE"])]
    config: Vec<String>,
    /// The CRS of inputs that declare none, as GDAL's -a_srs assigns it (EPSG:27700 for
    /// Environment Agency .asc tiles shipped without a .prj; a WKT, PROJ string or file too)
    #[arg(long = "a_srs", value_name = "SRS")]
    a_srs: Option<String>,
    /// Keep per-tile results in DIR so a later run recomputes only the tiles whose source files
    /// changed, resumes after a crash, and skips the whole run when nothing changed
    /// (docs/NIGHTLY.md). One run at a time per DIR.
    #[arg(long, value_name = "DIR")]
    state: Option<PathBuf>,
    /// No progress and no warnings on stderr (errors are still reported)
    #[arg(long, short)]
    quiet: bool,
}
