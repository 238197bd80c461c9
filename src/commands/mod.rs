//! The commands a user runs: `detect` on one machine, its `--state`, and the cluster steps.

/// The run spread over machines: plan, pass1, stitch, classify, publish, slurm.
pub mod cluster;
/// The `detect` command: inputs → engine → COG, with summary.
pub mod detect;
/// The class raster kept in the `--state` folder and updated in place by the next run.
pub(crate) mod kept_classes;
/// Output paths against inputs and each other (canonical path, inode, special files).
pub(crate) mod paths;
/// Steps on the class raster after pass 2: `--min-radius` and `--zones`.
pub(crate) mod post;
/// Incremental, resumable runs: the state directory.
pub(crate) mod state;
/// The published GeoPackage's index in the state, by which a rerun updates a copy of it.
pub(crate) mod zone_index;
