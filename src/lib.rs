//! landing-sites: flat, large, unobstructed UAV landing zones from a DSM and a DTM.
//!
//! The method is Kakaletsis & Nikolaidis (EUSIPCO 2019 workshop); `docs/SPEC.md` is the
//! contract of what each output pixel means. The core — `grid`, `mask`, `slope`, `label`,
//! `stitch`, `tile`, `classify`, `engine`, `blocks`, `sample` and the other algorithms — needs no
//! GDAL and runs on plain arrays; `io`, `tiff`, `mosaic`, `cog`, `preview`, `detect`, `vector`,
//! `state` and `cluster` are the GDAL layer (docs/ARCHITECTURE.md has the table).

/// Files that appear whole or not at all (write, then rename).
pub mod atomic;
/// Decoded source blocks, their cache, and the TIFF floating-point predictor.
pub mod blocks;
/// Second pass of one tile: the final classes.
pub mod classify;
/// The generic, GDAL-free driver of a run (pass 1, stitch, pass 2) and in-memory backends.
pub mod engine;
/// The library error type and its exit codes.
pub mod error;
/// Precision, recall, F1, IoU and the confusion matrix of a prediction against a truth.
pub mod eval;
/// The tile grid: cores and their 1-pixel halo.
pub mod grid;
/// Connected-component labelling of one tile and its perimeter.
pub mod label;
/// Per-pixel states: gap fill, objects, flatness; output classes.
pub mod mask;
/// Validated parameters (thresholds, connectivity, order) and cell size.
pub mod params;
/// Progress reporting on stderr.
pub mod progress;
/// The quadtree height-variance comparator's per-tile kernel.
pub mod quadtree;
/// Footprint-aware safety: the minimum-radius filter and its distance transform.
pub mod radius;
/// Window sample types (f32 for Float32 inputs, f64 otherwise).
pub mod sample;
/// Horn's 3×3 slope kernel.
pub mod slope;
/// Global union-find across tile seams.
pub mod stitch;
/// Synthetic scenes with ground truth (the paper's synthetic procedure).
pub mod synth;
/// First pass of one tile and its serialisable result.
pub mod tile;
/// Compact disjoint-set forest.
pub mod union_find;
/// Landing zones as features: per-zone statistics, inscribed radius, touchdown point.
pub mod zones;

/// The run spread over machines: plan, pass1, stitch, classify, publish, slurm.
pub mod cluster;
/// GDAL output: the class raster, the Cloud-Optimised GeoTIFF, atomic publication.
pub mod cog;
/// The `detect` command: inputs → engine → COG, with summary.
pub mod detect;
/// GDAL inputs: opening, mosaicking, validating and reading windows.
pub mod io;
/// VRT mosaics of plain GeoTIFFs read as painted pieces over one block cache.
pub mod mosaic;
/// A downsampled PNG preview in the class colours.
pub mod preview;
/// Writing synthetic scenes to disk.
pub mod scene;
/// Incremental, resumable runs: the state directory.
pub mod state;
/// Direct block reads of plain Float32 GeoTIFFs (offsets, VSI bytes, GDAL's zlib).
pub mod tiff;
/// GDAL/OGR output of the zones as polygons with their attributes.
pub mod vector;

pub use error::{Error, Result};
pub use params::{CellSize, Connectivity, Method, Order, Params, Quadtree};

/// The tool's version, recorded in every output.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
