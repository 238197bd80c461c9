//! The method's algorithms on plain arrays, with no GDAL and no threads: what a pixel, a window
//! or a tile becomes. Everything here is testable on in-memory rasters.

/// Second pass of one tile: the final classes.
pub mod classify;
/// The tile grid: cores and their halo.
pub mod grid;
/// Connected-component labelling of one tile and its perimeter.
pub mod label;
/// Per-pixel states: gap fill, objects, flatness; output classes.
pub mod mask;
/// Zone outlines along pixel edges: tracing per tile, joining across seams, valid polygons.
pub mod outline;
/// Validated parameters (thresholds, connectivity, order) and cell size.
pub mod params;
/// The quadtree height-variance comparator's per-tile kernel.
pub mod quadtree;
/// Footprint-aware safety: the exact distance transform and the per-tile radius kernel.
pub mod radius;
/// A tile's outermost core pixels, which make its neighbours' halos (`--state` reruns).
pub mod rim;
/// An SQLite R*-tree packed whole from its boxes, in SQLite's node format (GeoPackage indexes).
pub mod rtree;
/// Window sample types (f32 for Float32 inputs, f64 otherwise).
pub mod sample;
/// Horn's 3×3 slope kernel.
pub mod slope;
/// Global union-find across tile seams.
pub mod stitch;
/// First pass of one tile and its serialisable result.
pub mod tile;
/// Compact disjoint-set forest.
pub mod union_find;
/// A tile's zones as bytes and back (kept in the `--state` between runs).
pub mod zone_codec;
/// Landing zones as records: per-zone statistics, inscribed radius, touchdown point.
pub mod zones;
