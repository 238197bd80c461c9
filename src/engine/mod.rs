//! The generic engine, with no GDAL in it: one tiled driver and the passes built on it.
//!
//! ```text
//! DSM reader ┐ (a pair per band group,  ─▶ bounded ─▶ workers: first_pass ─▶ scratch.put
//! DTM reader ┘  each its own dataset)                         └─ seams ─▶ Stitcher (this thread)
//! tile ids ─▶ workers: scratch.get + second_pass ─▶ bounded ─▶ ClassWriter (this thread)
//! tile ids ─▶ workers: radius / zone kernels (own class reader each) ─▶ stitch, write
//! ```
//! Every pass is a kernel over tiles run by [`driver`]; every channel is bounded, so at most a
//! few tiles per thread are in memory whatever the size of the raster. The output does not
//! depend on the order tiles finish in (SPEC "Seam exactness").

/// Files that appear whole or not at all (write, then rename).
pub mod atomic;
/// One run configuration, validated once (grid, parameters, cell size, threads, progress).
pub mod config;
/// The one tiled driver: workers with their own state, feeders, a sink, first error, panics.
pub mod driver;
/// Tiles a class raster kept from the last run already holds: pass 2 passes over them.
pub mod held;
/// Stopping cleanly on SIGINT/SIGTERM: the flag the driver and the COG copy look at.
pub mod interrupt;
/// The engine on plain arrays: in-memory inputs, writer and runs (tests, small rasters).
pub mod memory;
/// Pass 1 (read, slope, masks, labels, perimeters) and pass 2 (classes) on the driver.
pub mod passes;
/// Progress bars and log lines on stderr.
pub mod progress;
/// The `--min-radius` filter as two kernels on the driver.
pub mod radius;
/// Where first-pass results wait for the second pass: in memory or one file per tile.
pub mod scratch;
/// Outline pieces of zones open across seams: in memory up to a budget, then in a file.
pub mod spill;
/// Locked work directories, and the sweep that removes killed runs' leftovers.
pub mod workdir;
/// The `--zones` statistics and zone ids as two kernels on the driver.
pub mod zones;

/// What returns freed memory to the system between the big steps of a run, when the binary
/// sets one ([`set_memory_release`]; glibc's `malloc_trim`). Without it, glibc kept the tile
/// pass's freed buffers, scattered between live ones, while the zones' seam step allocated
/// its own: peak RSS of the same `--zones` run varied by 100 MiB from run to run.
static MEMORY_RELEASE: std::sync::OnceLock<fn()> = std::sync::OnceLock::new();

/// Sets the function [`release_memory`] calls (once; later calls are ignored).
pub fn set_memory_release(release: fn()) {
    let _ = MEMORY_RELEASE.set(release);
}

/// Returns freed memory to the system, if the binary said how.
pub fn release_memory() {
    if let Some(release) = MEMORY_RELEASE.get() {
        release();
    }
}

pub use memory::{
    run_in_memory, run_inputs_in_memory, Excluding, MemoryInputs, MemoryReader, MemoryWriter,
    SinglePrecision,
};
pub use passes::{pass1, pass2, run};
pub use scratch::{dir_bytes, DirScratch, MemoryScratch};

use crate::algo::classify::Classified;
use crate::algo::grid::{Rect, Window};
use crate::algo::mask::class;
use crate::algo::rim::Rim;
use crate::algo::sample::Sample;
use crate::algo::tile::{FirstPass, TileHead};
use crate::error::Result;

/// Which of the two input models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Model {
    Dsm,
    Dtm,
}

/// Reads padded windows of one model (NaN for nodata and outside the raster).
pub trait Reader {
    /// Fills `buf` (`padded_size` of the window) for `window`.
    fn read<T: Sample>(&mut self, window: &Window, buf: &mut [T]) -> Result<()>;
    /// Fills `rect` (in raster coordinates, inside the raster) at `(ox, oy)` of the window's
    /// padded buffer `buf`: the core, or a piece of the ring ([`Window::ring_piece`]), for a
    /// caller that has the rest of the ring from the neighbours' rims (`algo::rim`): a halo
    /// read decodes the neighbours' blocks.
    fn read_part<T: Sample>(
        &mut self,
        window: &Window,
        part: (Rect, usize, usize),
        buf: &mut [T],
    ) -> Result<()>;
    /// Fills the core of `buf` only ([`Reader::read_part`]).
    fn read_core<T: Sample>(&mut self, window: &Window, buf: &mut [T]) -> Result<()> {
        self.read_part(window, (window.core(), 1, 1), buf)
    }
}

/// Reads windows of a class raster (the map pass 2 wrote); pixels outside the raster are
/// not asked for. Each worker of the radius and zones passes holds its own.
pub trait ClassSource {
    fn read_classes(&mut self, rect: Rect) -> Result<Vec<u8>>;
}

impl<F: FnMut(Rect) -> Result<Vec<u8>>> ClassSource for F {
    fn read_classes(&mut self, rect: Rect) -> Result<Vec<u8>> {
        self(rect)
    }
}

/// One reader shared by turns (the single-threaded entry points hand their one closure to
/// the driver this way).
impl<S: ClassSource> ClassSource for std::sync::MutexGuard<'_, S> {
    fn read_classes(&mut self, rect: Rect) -> Result<Vec<u8>> {
        (**self).read_classes(rect)
    }
}

/// Which core pixels of a tile the user's exclusion layers cover (`--exclude`). Each worker
/// of pass 1 holds its own.
pub trait Exclusion {
    /// One flag per pixel of `core`, row-major.
    fn excluded(&mut self, core: Rect) -> Result<Vec<bool>>;
}

/// Opens readers. Each reading thread gets its own, and each reader always reads the same
/// band group of tiles: GDAL caches decoded blocks per dataset, so a halo finds its block in
/// the cache only if the same dataset decoded the neighbouring tile.
pub trait Inputs: Sync {
    type Reader<'a>: Reader
    where
        Self: 'a;
    fn reader(&self, model: Model) -> Result<Self::Reader<'_>>;
    /// A worker's reader of the exclusion layers; `None` when there are none.
    fn exclusion(&self) -> Result<Option<Box<dyn Exclusion + '_>>> {
        Ok(None)
    }
    /// Whether windows may hold `f32` without changing a value (both inputs Float32).
    fn single_precision(&self) -> bool {
        false
    }
}

/// Where first-pass results wait for the second pass.
pub trait Scratch: Sync {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()>;
    fn get(&self, tile_index: usize) -> Result<FirstPass>;
    /// The head of a first pass kept from an earlier run that is still valid for this one
    /// (see `state`): what the stitch needs, without decoding the tile's cells.
    fn reuse(&self, _tile_index: usize) -> Option<TileHead> {
        None
    }
    /// A tile's classes from an earlier run whose cells and seam `verdicts`
    /// ([`SeamTable::verdicts`](crate::algo::stitch::SeamTable::verdicts)) were this run's:
    /// then the classes are too, and pass 2 need not label the tile again (`--state`).
    fn kept_classes(&self, _tile_index: usize, _verdicts: u64) -> Option<Classified> {
        None
    }
    /// Keeps a tile's classes for a later run's [`Scratch::kept_classes`] (nothing without
    /// `--state`).
    fn keep_classes(&self, _tile_index: usize, _verdicts: u64, _c: &Classified) -> Result<()> {
        Ok(())
    }
    /// With rims (`algo::rim`): whether a tile's key waits for a neighbour's rim that this
    /// run's first pass makes; its reuse is decided after the others' first pass.
    fn waits(&self, _tile_index: usize) -> bool {
        false
    }
    /// The neighbours whose rims are kept (bit `d` for direction `rim::DIRS[d]`): the tile's
    /// first pass takes those pieces of its ring from [`Scratch::neighbour_rims`] and reads
    /// only its core and the other pieces (none: it reads its whole window).
    fn rim_sides(&self, _tile_index: usize) -> u8 {
        0
    }
    /// The rims of the neighbours on `sides` ([`Scratch::rim_sides`]), in `rim::DIRS` order
    /// (`None` elsewhere).
    fn neighbour_rims(&self, _tile_index: usize, _sides: u8) -> Result<[Option<Rim>; 8]> {
        Err(crate::error::Error::Internal(
            "rims asked of a scratch without them".into(),
        ))
    }
    /// Whether a computed tile's rim is kept ([`Scratch::put_rim`], before `put`).
    fn keeps_rims(&self) -> bool {
        false
    }
    /// Keeps a computed tile's rim and the digest of the ring it was computed with (part of
    /// its input key).
    fn put_rim(&self, _tile_index: usize, _rim: &Rim, _ring: u64) -> Result<()> {
        Ok(())
    }
    /// The stamp of a tile's classes under seam `verdicts` (see [`held`]): a hash of its input
    /// key and the verdicts, `None` without keys (no `--state`).
    fn stamp(&self, _tile_index: usize, _verdicts: u64) -> Option<u64> {
        None
    }
}

/// Receives classified tiles, one at a time, on the thread that called [`run`].
pub trait ClassWriter {
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()>;
    /// What the writer already holds at tile `index` when it holds classes stamped `stamp`
    /// there (a class raster kept from the last run: [`held`]); pass 2 then passes over it.
    fn holding(&self, _index: usize, _stamp: u64) -> Option<&held::HeldTile> {
        None
    }
    /// Tile `index` (core `core`), which the writer holds as `tile`, passed over.
    fn pass_over(&mut self, _index: usize, _core: Rect, _tile: &held::HeldTile) -> Result<()> {
        Ok(())
    }
}

/// What a run found and how long each pass took.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RunStats {
    /// Pixels per output class (`mask::class`).
    pub class_counts: [u64; class::COUNT],
    /// Large flat components that keep at least one landing pixel.
    pub zones: u64,
    /// Components that crossed a tile seam (size of the global graph).
    pub seam_components: u64,
    /// Tiles whose first pass was kept from an earlier run, and tiles computed now.
    pub tiles_reused: u64,
    pub tiles_computed: u64,
    pub seconds_pass1: f64,
    pub seconds_stitch: f64,
    pub seconds_pass2: f64,
    /// What the input checks count over the whole raster (swapped models).
    #[serde(skip)]
    pub checks: crate::algo::tile::Checks,
    /// Per tile (by index), the stamp and class counts of the classes pass 2 gave it (`None`
    /// without `--state`): what a kept class raster holds after this run ([`held`]).
    #[serde(skip)]
    pub class_stamps: Vec<Option<(u64, [u64; class::COUNT])>>,
    /// Tiles pass 2 passed over: the writer held their classes.
    #[serde(skip)]
    pub tiles_held: u64,
}

/// Width of the vertical bands tiles are read in (see [`crate::algo::grid::TileGrid::reading_order`]). A band's
/// halo rows must still be in GDAL's block cache when the next tile row needs them: 4096 px
/// of 512-pixel Float32 blocks is ~36 MiB per model and block row, which the default 128 MiB
/// cache holds; wider bands need a larger cache, narrower ones decode more halo blocks twice
/// (measured in docs/PERFORMANCE.md).
pub const READ_BAND_PX: usize = 4096;
