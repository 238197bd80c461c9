//! The `landing-sites` command line: a thin layer that parses arguments and maps errors to
//! exit codes (0 success, 1 failure while running, 2 bad arguments or bad input).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

use landing_sites::detect::{detect, DetectArgs};
use landing_sites::progress::Mode;
use landing_sites::{Connectivity, Order, Params};

#[derive(Parser)]
#[command(
    name = "landing-sites",
    version,
    about = "Find flat, large, unobstructed UAV landing zones in a DSM and a DTM",
    long_about = "Find flat, large, unobstructed UAV landing zones in a digital surface model (DSM: \
ground, buildings, trees) and a digital terrain model (DTM: bare ground), after Kakaletsis & \
Nikolaidis (EUSIPCO 2019). Streams tiles, so rasters of any size run in bounded memory; writes a \
Cloud-Optimised GeoTIFF.\n\nExit codes: 0 success, 1 failure while running, 2 bad arguments or input."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Classify every pixel as landing zone, steep-or-small, or object, into a COG
    #[command(after_long_help = DETECT_EXAMPLES)]
    Detect(DetectCli),
}

const DETECT_EXAMPLES: &str = "\
Output classes (uint8, colour table included):
  0 nodata (DTM missing)   1 landing zone (blue)   2 too steep or too small (light blue)
  3 building or vegetation (yellow)

Examples:
  # one pair of GeoTIFFs, paper defaults
  landing-sites detect --dsm dsm.tif --dtm dtm.tif --out zones.tif

  # Environment Agency tiles: a directory (or a quoted glob) is mosaicked through a VRT
  landing-sites detect --dsm 'dsm/*.asc' --dtm dtm/ --out zones.tif --summary zones.json

  # a heavier aircraft: gentler slope, larger clear area, objects removed before measuring area
  landing-sites detect --dsm dsm.tif --dtm dtm.tif --out zones.tif \\
      --max-slope 5 --min-area 400 --strict --preview zones.png";

#[derive(Clone, Copy, ValueEnum)]
enum ConnArg {
    #[value(name = "8")]
    Eight,
    #[value(name = "4")]
    Four,
}

#[derive(clap::Args)]
struct DetectCli {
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
    /// Remove objects before measuring areas, so every zone is at least --min-area of clear
    /// ground (default: the paper's order, objects cut out after the area filter)
    #[arg(long)]
    strict: bool,
    /// Processing tile side in pixels (memory grows with its square; the output does not change)
    #[arg(long, value_name = "PX", default_value_t = 1024)]
    tile_size: usize,
    /// Worker threads [default: all cores]
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
    /// Also write a JSON summary: inputs, grid, parameters, pixels per class, zones, timings
    #[arg(long, value_name = "SUMMARY.json")]
    summary: Option<PathBuf>,
    /// Also write a downsampled PNG preview in the class colours
    #[arg(long, value_name = "PREVIEW.png")]
    preview: Option<PathBuf>,
    /// No progress and no warnings on stderr (errors are still reported)
    #[arg(long, short)]
    quiet: bool,
}

fn run_detect(c: DetectCli) -> Result<(), landing_sites::Error> {
    let connectivity = match c.connectivity {
        ConnArg::Eight => Connectivity::Eight,
        ConnArg::Four => Connectivity::Four,
    };
    let order = if c.strict {
        Order::Strict
    } else {
        Order::Paper
    };
    let params = Params::new(
        c.max_slope,
        c.object_height,
        c.min_area,
        connectivity,
        order,
    )?;
    let threads = c
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let args = DetectArgs {
        dsm: c.dsm,
        dtm: c.dtm,
        out: c.out,
        params,
        tile_size: c.tile_size,
        threads,
        summary: c.summary,
        preview: c.preview,
        progress: Mode::detect(c.quiet),
    };
    let s = detect(&args)?;
    if !c.quiet {
        eprintln!(
            "{}: {} landing zones, {:.0} m² of landing ground ({:.1} % of valid pixels), {:.1} s",
            args.out.display(),
            s.landing_zones,
            s.landing_area_m2,
            100.0 * s.class_pixels.landing as f64
                / (s.pixels - s.class_pixels.nodata).max(1) as f64,
            s.seconds.total
        );
    }
    Ok(())
}

/// Tile buffers are allocated by reader threads and freed by compute threads; glibc's default
/// of one arena per thread then keeps freed memory in arenas nobody reuses. Two arenas keep
/// peak memory flat over long runs (measured in docs/PERFORMANCE.md).
fn limit_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

fn main() -> ExitCode {
    limit_malloc_arenas();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Detect(c) => run_detect(c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Each error's message already carries its cause.
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}
