//! landing-sites: flat, large, unobstructed UAV landing zones from a DSM and a DTM.
//!
//! The method is Kakaletsis & Nikolaidis (EUSIPCO 2019 workshop); `docs/SPEC.md` is the
//! contract of what each output pixel means. The crate is layered, one folder a layer, each
//! using only the ones above it in this list (docs/ARCHITECTURE.md draws it):
//!
//! - [`algo`]: the method on plain arrays — grid, parameters, slope, masks, labelling,
//!   union-find, stitching, classification, radius, zone statistics, quadtree. No GDAL.
//! - [`engine`]: the generic tiled driver (threads, channels, halos, ordering, scratch,
//!   stitching) that runs the algorithms' per-tile kernels. No GDAL.
//! - `io`: the GDAL layer — inputs, the direct GeoTIFF/VRT reader, the COG, vectors, preview.
//! - `commands`: `detect`, its `--state`, and the cluster steps.
//! - [`eval`]: synthetic scenes with truth, and scores against a truth.
//!
//! Without the default `gdal` feature only the GDAL-free layers build
//! (`cargo test --lib --no-default-features`): the compiler keeps the core free of GDAL.
//!
//! The modules re-exported at the top level below are the supported API.

pub mod algo;
pub mod engine;
mod error;
pub mod eval;

#[cfg(feature = "gdal")]
pub mod commands;
#[cfg(feature = "gdal")]
pub mod io;

pub use algo::params::{CellSize, Connectivity, DsmGaps, Method, Order, Params, Quadtree};
pub use algo::{grid, slope};

/// Footprint-aware safety (`--min-radius`): the distance transform and the tiled filter.
pub mod radius {
    pub use crate::algo::radius::*;
    pub use crate::engine::radius::{filter, filter_on, RadiusRun};
}

/// Landing zones as records: statistics, and the tiled zones pass.
pub mod zones {
    pub use crate::algo::zones::*;
    pub use crate::engine::zones::{
        count_zones, zone_id, zone_pass, zone_stats, ClassKeys, Closures, KeyedWriter, Zone,
        ZoneReuse, ZoneRun, ZoneSource, ZoneStore,
    };
}
pub use engine::config::{RunConfig, Threads};
pub use error::{Error, Result};
pub use eval::synth;

#[cfg(feature = "gdal")]
pub use commands::{cluster, detect};
#[cfg(feature = "gdal")]
pub use eval::scene;
#[cfg(feature = "gdal")]
pub use io::cog;

/// The tool's version, recorded in every output.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
