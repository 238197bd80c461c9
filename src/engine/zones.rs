//! `--zones` on the driver: the kernel ([`zones::zone_tile`]) gives each tile's zones —
//! complete for zones inside the tile (statistics and polygons, built on the worker), in
//! parts for zones crossing its edges — and the stitcher joins the parts across seams, whose
//! outline pieces are then closed into rings (`outline::close_chains`). One pass, every thread.
//!
//! A zone's id is its first pixel ([`zone_id`]), so ids do not depend on tiles or threads.
//! Zones are emitted in a fixed order whatever the thread count — interior zones tile by tile
//! in grid order, then zones crossing seams in the stitcher's node order — so the pass
//! delivers its tiles to the sink in grid order (the driver's reorder buffer holds only zone
//! records, not pixels) and the file written is the same on every run.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use rayon::prelude::*;

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::label::{label_counting, perimeter, ByteMask};
use crate::algo::mask::class;
use crate::algo::outline::{assemble, close_chains, simple_rings, Outline, Polygon};
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::stitch::Stitcher;
use crate::algo::tile::{fnv, Seams};
use crate::algo::zones::{self, ZoneStats, ZoneTile};
use crate::engine::config::Threads;
use crate::engine::driver::{drive_tiles, Progress};
use crate::engine::held::HeldTile;
use crate::engine::progress::Mode;
use crate::engine::spill::{self, OpenParts};
use crate::engine::ClassSource;
use crate::error::{Error, Result};

/// What a worker of the first zones pass reads: the classes and the slope of a tile's core
/// (or, when pass 1 kept them, its labels' slope sums: see [`zones::LabelSlopes`]).
pub trait ZoneSource: ClassSource {
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>>;
    fn label_slopes(&mut self, id: TileId) -> Result<Option<zones::LabelSlopes>> {
        let _ = id;
        Ok(None)
    }
}

impl<Z: ZoneSource> ZoneSource for std::sync::MutexGuard<'_, Z> {
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>> {
        (**self).slope(id)
    }
    fn label_slopes(&mut self, id: TileId) -> Result<Option<zones::LabelSlopes>> {
        (**self).label_slopes(id)
    }
}

/// A worker of the zones pass: its [`ZoneSource`] and the halo its last tile needed.
struct Worker<Z> {
    src: AsInput<Z>,
    hint: usize,
}

/// A [`ZoneSource`] as the kernel's input, remembering the widest class window read since
/// [`AsInput::widest`] was last taken (what the tile's result depends on).
struct AsInput<Z>(Z, Option<Rect>);

impl<Z> AsInput<Z> {
    fn widest(&mut self) -> Option<Rect> {
        self.1.take()
    }
}

impl<Z: ZoneSource> zones::ZoneInput for AsInput<Z> {
    fn classes(&mut self, rect: Rect) -> Result<Vec<u8>> {
        if self.1.is_none_or(|w| rect.w * rect.h > w.w * w.h) {
            self.1 = Some(rect);
        }
        self.0.read_classes(rect)
    }
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>> {
        self.0.slope(id)
    }
    fn label_slopes(&mut self, id: TileId) -> Result<Option<zones::LabelSlopes>> {
        self.0.label_slopes(id)
    }
}

/// A class reader and a slope function as one [`ZoneSource`].
pub struct Closures<R, S> {
    pub read: R,
    pub slope: S,
}

impl<R, S> ClassSource for Closures<R, S>
where
    R: FnMut(Rect) -> Result<Vec<u8>>,
{
    fn read_classes(&mut self, rect: Rect) -> Result<Vec<u8>> {
        (self.read)(rect)
    }
}

impl<R, S> ZoneSource for Closures<R, S>
where
    R: FnMut(Rect) -> Result<Vec<u8>>,
    S: FnMut(TileId) -> Result<Vec<f64>>,
{
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>> {
        (self.slope)(id)
    }
}

/// Where the zones pass runs and what each of its workers reads.
pub struct ZoneRun<'a, Z> {
    pub grid: TileGrid,
    pub cell: CellSize,
    /// The connectivity of zones (`--connectivity`).
    pub connectivity: Connectivity,
    pub threads: Threads,
    pub mode: Mode,
    /// A worker's source (classes and slope).
    pub open_zones: &'a (dyn Fn() -> Result<Z> + Sync),
    /// Zones kept from an earlier run (`--state`), or `None`.
    pub reuse: Option<ZoneReuse<'a>>,
    /// Where outline pieces of zones open across seams go beyond how many bytes of them stay
    /// in memory (an unnamed file in that folder; see [`spill`], [`spill::BUDGET`]); `None`
    /// keeps them all in memory.
    pub spill: Option<(&'a std::path::Path, usize)>,
    /// Called once when every tile is done, before the zones crossing seams are joined on
    /// fewer threads than the tiles used (`detect` starts writing the COG then).
    pub tiles_done: TilesDone<'a>,
    /// Per tile, whether its zones are those the zones file being updated was written from
    /// (`--state`: see [`Zone::kept`]); `None` when every zone is to be written.
    pub unchanged: Option<&'a [bool]>,
}

/// What [`ZoneRun::tiles_done`] holds.
pub type TilesDone<'a> = Option<&'a (dyn Fn() + Sync)>;

/// Where a tile's zones are kept between runs.
pub trait ZoneStore: Sync {
    /// The tile's kept zones: the class window they were computed from, their key and the
    /// zones; `None` when there are none or they do not read back intact.
    fn get(&self, tile_index: usize) -> Option<(Rect, u64, ZoneTile)>;
    fn put(&self, tile_index: usize, depends: Rect, key: u64, zones: &ZoneTile) -> Result<()>;
}

/// Reuse of kept zones (`--state`). A tile's zones are a function of its slope (its inputs'
/// key, which covers the parameters) and of the classes in the window its kernel read, so
/// they are reused when the tile's input key and the class keys of every tile that window
/// touches are those they were computed from; otherwise they are recomputed and kept.
pub struct ZoneReuse<'a> {
    /// Each tile's input key (`commands::state::tile_keys`).
    pub input_keys: &'a [u64],
    /// Hashes of the published classes (see [`ClassKeys`]).
    pub class_keys: &'a ClassKeys,
    pub store: &'a dyn ZoneStore,
    /// Tiles whose kept zones were reused (counted by the pass).
    pub reused: AtomicU64,
    /// Per tile, the class window its zones were computed from and their key, as this run
    /// used them (`commands::zone_index`); filled by the pass.
    pub used: Mutex<Vec<Option<(Rect, u64)>>>,
}

impl ZoneReuse<'_> {
    /// Records what tile `index`'s zones were computed from, and their key.
    fn record(&self, index: usize, depends: Rect, key: u64) {
        let mut used = self.used.lock().unwrap_or_else(|p| p.into_inner());
        if used.len() <= index {
            used.resize(index + 1, None);
        }
        used[index] = Some((depends, key));
    }
    /// The key of tile `index`'s zones computed from the classes in `depends`.
    pub fn key(&self, index: usize, depends: Rect) -> u64 {
        let mut h = fnv(self.input_keys[index], &[0]);
        for v in [depends.x, depends.y, depends.w, depends.h] {
            h = fnv(h, &(v as u64).to_le_bytes());
        }
        self.class_keys.fold(h, depends)
    }
}

/// Side of the blocks whose classes are hashed: a change invalidates the kept zones of the
/// tiles whose windows reach its blocks, not of every tile near it. 8 bytes per 128 × 128
/// pixels: 49 MB for England at 1 m.
pub const KEY_BLOCK: usize = 128;

/// A hash of each block (up to [`KEY_BLOCK`] pixels square, aligned to its tile's core) of
/// each tile's classes, taken as the pass that writes the final classes hands them to its
/// writer (pass 2, or the radius filter): what kept zones are checked against.
pub struct ClassKeys {
    grid: TileGrid,
    block: usize,
    /// Per tile, its blocks' keys in row-major order.
    keys: Vec<Vec<u64>>,
}

impl ClassKeys {
    pub fn new(grid: TileGrid) -> ClassKeys {
        ClassKeys::with_block(grid, KEY_BLOCK)
    }
    /// Keys over blocks of `block` pixels (tests use small ones).
    pub fn with_block(grid: TileGrid, block: usize) -> ClassKeys {
        ClassKeys {
            grid,
            block: block.max(1),
            keys: vec![Vec::new(); grid.len()],
        }
    }
    /// Records the classes of the tile whose core is `core`.
    pub fn record(&mut self, core: Rect, classes: &[u8]) {
        let i = self.index_of(core);
        let (bw, bh) = (core.w.div_ceil(self.block), core.h.div_ceil(self.block));
        let mut keys = vec![0u64; bw * bh];
        // XXH3, chained row piece by row piece: on the writer's thread, which every class
        // byte of the raster passes (FNV's byte-at-a-time loop was half of a rerun's pass 2).
        for y in 0..core.h {
            let row = &classes[y * core.w..(y + 1) * core.w];
            for (bx, piece) in row.chunks(self.block).enumerate() {
                let k = &mut keys[(y / self.block) * bw + bx];
                *k = twox_hash::XxHash3_64::oneshot_with_seed(*k, piece);
            }
        }
        self.keys[i] = keys;
    }
    /// The keys [`ClassKeys::record`] gives the tile whose core is `core`, when they were
    /// recorded before (a class raster kept from the last run holds them: `engine::held`).
    /// Keys of another length (another block size) are refused.
    pub fn restore(&mut self, core: Rect, keys: &[u64]) -> bool {
        let i = self.index_of(core);
        if keys.len() != self.blocks(core) {
            return false;
        }
        self.keys[i] = keys.to_vec();
        true
    }
    /// The keys recorded for tile `index` (empty when none was).
    pub fn of_tile(&self, index: usize) -> &[u64] {
        &self.keys[index]
    }
    /// The number of blocks of the tile whose core is `core`.
    fn blocks(&self, core: Rect) -> usize {
        core.w.div_ceil(self.block) * core.h.div_ceil(self.block)
    }
    fn index_of(&self, core: Rect) -> usize {
        let ts = self.grid.tile_size();
        self.grid.index(TileId {
            row: core.y / ts,
            col: core.x / ts,
        })
    }
    /// `h` chained with the keys of every block that `rect` touches.
    fn fold(&self, mut h: u64, rect: Rect) -> u64 {
        let ts = self.grid.tile_size();
        for row in rect.y / ts..=(rect.y + rect.h - 1) / ts {
            for col in rect.x / ts..=(rect.x + rect.w - 1) / ts {
                let id = TileId { row, col };
                let core = self.grid.core(id);
                let keys = &self.keys[self.grid.index(id)];
                let bw = core.w.div_ceil(self.block);
                // The blocks of this core that `rect` overlaps.
                let x0 = rect.x.max(core.x) - core.x;
                let x1 = (rect.x + rect.w).min(core.x + core.w) - core.x;
                let y0 = rect.y.max(core.y) - core.y;
                let y1 = (rect.y + rect.h).min(core.y + core.h) - core.y;
                for by in y0 / self.block..=(y1 - 1) / self.block {
                    for bx in x0 / self.block..=(x1 - 1) / self.block {
                        let k = keys.get(by * bw + bx).copied().unwrap_or(0);
                        h = fnv(h, &k.to_le_bytes());
                    }
                }
            }
        }
        h
    }
}

/// A class writer that also records each tile's [`ClassKeys`].
pub struct KeyedWriter<'a, W> {
    pub inner: &'a mut W,
    pub keys: &'a mut ClassKeys,
}

impl<W: crate::engine::ClassWriter> crate::engine::ClassWriter for KeyedWriter<'_, W> {
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()> {
        self.keys.record(core, classes);
        self.inner.write(core, classes)
    }
    /// A held tile without its zone keys (kept by a run without `--zones`) is not held here:
    /// its classes are written again, and their keys recorded.
    fn holding(&self, index: usize, stamp: u64) -> Option<&HeldTile> {
        let core = self.keys.grid.core(self.keys.grid.id(index));
        let blocks = self.keys.blocks(core);
        self.inner
            .holding(index, stamp)
            .filter(|t| t.keys.len() == blocks)
    }
    fn pass_over(&mut self, index: usize, core: Rect, tile: &HeldTile) -> Result<()> {
        if !self.keys.restore(core, &tile.keys) {
            return Err(Error::Internal(format!(
                "tile {index} was held without its zone keys"
            )));
        }
        self.inner.pass_over(index, core, tile)
    }
}

/// One finished zone: its id, statistics and polygons (pixel corners), handed over whole so
/// that the writer can free the polygons once it has their geometry (the largest zones have
/// millions of vertices).
pub struct Zone {
    /// `1 + row × width + column` of the zone's first pixel in row-major order: the same for
    /// every tile size and thread count, and from night to night for a zone that did not
    /// change (a service may keep it as a reference; see [`zone_id`]).
    pub id: u64,
    pub stats: ZoneStats,
    /// Empty when `kept`.
    pub polygons: Vec<Polygon>,
    /// The tiles it has pixels in (indices, increasing).
    pub tiles: Vec<u32>,
    /// Inside one tile's core, touching none of its edges (else joined across seams).
    pub interior: bool,
    /// The file being updated holds this zone as it is, so its polygons are not built: an
    /// interior zone of an unchanged tile ([`ZoneRun::unchanged`]: same pieces), or a zone
    /// across seams whose every tile and every neighbour of those is unchanged (same pieces,
    /// joined across the same seams: a change next to it could join it to more, or cut it).
    pub kept: bool,
}

/// A zone's id from its first pixel `(row, col)` on a raster `width` pixels wide.
pub fn zone_id(first: (u32, u32), width: usize) -> u64 {
    1 + first.0 as u64 * width as u64 + first.1 as u64
}

/// The zones pass: every zone goes to `emit` once complete — interior zones as their tile
/// arrives (in grid order), a zone crossing seams as soon as every tile it touches has all
/// its neighbours. What it holds between tiles: the statistics of the parts of zones still
/// open across seams, and their outline pieces up to the spill budget (`run.spill`), the
/// rest on disk. Returns the zone count.
pub fn zone_pass<Z: ZoneSource>(
    run: &ZoneRun<'_, Z>,
    emit: &mut dyn FnMut(Zone) -> Result<()>,
) -> Result<u64> {
    let (grid, conn) = (run.grid, run.connectivity);
    let all: Vec<usize> = (0..grid.len()).collect();
    // Zones crossing seams are finished as soon as they are whole (every tile they touch has
    // all its neighbours), so the pass holds only the zones still open across the tiles
    // being read, not every seam zone of the raster until the last tile.
    let mut stitcher = Stitcher::tracking_completion(grid, conn);
    // Their outline pieces beyond a budget wait on disk (see `spill`).
    let mut open_parts = OpenParts::new(run.spill);
    let mut next_node = 0u32;
    // The tile of each part (by node): the tiles a seam zone touches.
    let mut node_tile: Vec<u32> = Vec::new();
    let mut arrived = 0usize;
    // Those the last tile completes (the largest often are) are built on every thread below.
    let mut last: Vec<Vec<u32>> = Vec::new();
    let (mut count, mut seam_zones) = (0u64, 0usize);
    let (t0, mut seam_time, mut writing) = (
        std::time::Instant::now(),
        std::time::Duration::ZERO,
        std::time::Duration::ZERO,
    );
    let width = grid.width();
    let kernel = |w: &mut Worker<Z>, index: usize| tile_zones(run, w, index);
    let open = || {
        Ok(Worker {
            src: AsInput((run.open_zones)()?, None),
            hint: 0,
        })
    };
    drive_tiles(
        run.threads,
        Progress {
            mode: run.mode,
            name: "zones",
            total: 0,
            pixels: (grid.width() * grid.height()) as u64,
        },
        &all,
        true,
        &open,
        &kernel,
        &mut |t: ZoneTile| {
            // Tiles arrive in grid order.
            let index = arrived as u32;
            let kept = run.unchanged.is_some_and(|u| u[index as usize]);
            for (stats, polygons) in t.interior {
                emit(Zone {
                    id: zone_id(stats.first, width),
                    stats,
                    polygons: if kept { Vec::new() } else { polygons },
                    tiles: vec![index],
                    interior: true,
                    kept,
                })?;
                count += 1;
            }
            for part in t.seam_parts {
                open_parts.insert(next_node, part)?;
                node_tile.push(index);
                next_node += 1;
            }
            stitcher.add(t.seams);
            arrived += 1;
            for (_, nodes) in stitcher.take_completed() {
                seam_zones += 1;
                if arrived == grid.len() {
                    last.push(nodes);
                    continue;
                }
                let s = std::time::Instant::now();
                let tiles = tiles_of(&node_tile, &nodes);
                let merged = open_parts.take(&nodes)?;
                writing += emit_seam_zone(merged, tiles, (grid, run.unchanged), width, emit)?;
                seam_time += s.elapsed();
                count += 1;
            }
            Ok(())
        },
    )?;
    let left = open_parts.len() - last.iter().map(Vec::len).sum::<usize>();
    if left != 0 {
        return Err(Error::Internal(format!(
            "{left} zone parts left open after the last tile"
        )));
    }
    crate::engine::release_memory();
    if let Some(done) = run.tiles_done {
        done();
    }
    // The last tile's zones: outlines closed and cut into polygons on every thread.
    let t = std::time::Instant::now();
    let (n, w) = emit_in_parallel(
        run.threads,
        (last, &mut open_parts, &node_tile),
        (grid, run.unchanged),
        emit,
    )?;
    let spilled = open_parts.stats();
    if spilled.written > 0 {
        log::info!(
            "zones: {:.1} MB of outline pieces went through the spill file, at most {:.1} MB at once",
            spilled.written as f64 / 1e6,
            spilled.peak as f64 / 1e6
        );
    }
    count += n;
    writing += w;
    seam_time += t.elapsed();
    log::info!(
        "zones: {seam_zones} zones across seams in {:.2} s ({:.2} s after the last tile), of which {:.2} s writing them; pass {:.2} s",
        seam_time.as_secs_f64(),
        t.elapsed().as_secs_f64(),
        writing.as_secs_f64(),
        t0.elapsed().as_secs_f64()
    );
    Ok(count)
}

/// Zones crossing seams (by their parts' nodes), built a batch at a time on `threads` threads
/// (the largest zones are these) and emitted in order. A batch holds at most [`SEAM_BATCH`]
/// zones and, unless it is one zone, [`spill::BUDGET`] bytes of outline pieces. Returns how
/// many and the time spent emitting.
fn emit_in_parallel(
    threads: crate::engine::config::Threads,
    (zones, parts, node_tile): (Vec<Vec<u32>>, &mut OpenParts, &[u32]),
    unchanged: (TileGrid, Option<&[bool]>),
    emit: &mut dyn FnMut(Zone) -> Result<()>,
) -> Result<(u64, std::time::Duration)> {
    let width = unchanged.0.width();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.get())
        .build()
        .map_err(|e| Error::Internal(format!("thread pool: {e}")))?;
    let (mut count, mut writing) = (0u64, std::time::Duration::ZERO);
    let mut zones = zones.into_iter().peekable();
    loop {
        let (mut batch, mut bytes) = (Vec::new(), 0usize);
        while let Some(nodes) = zones.peek() {
            let b = parts.bytes(nodes);
            if batch.len() == SEAM_BATCH || (!batch.is_empty() && bytes + b > spill::BUDGET) {
                break;
            }
            bytes += b;
            batch.push((parts.take(nodes)?, tiles_of(node_tile, nodes)));
            zones.next();
        }
        if batch.is_empty() {
            break;
        }
        // Kept zones are not built (`Zone::kept`).
        let built: Vec<Result<Built>> = pool.install(|| {
            batch
                .into_par_iter()
                .map(|(merged, tiles)| match seam_kept(unchanged, &tiles) {
                    true => Ok((Joined::Kept(merged.0), tiles)),
                    false => Ok((Joined::Built(seam_polygons(merged)?), tiles)),
                })
                .collect()
        });
        for b in built {
            let (zone, tiles) = b?;
            writing += emit_joined(zone, tiles, width, emit)?;
            count += 1;
        }
    }
    Ok((count, writing))
}

/// A zone crossing seams once its parts are joined: its polygons built, or only its
/// statistics when it is kept.
enum Joined {
    Built((ZoneStats, Vec<Polygon>)),
    Kept(ZoneStats),
}

/// A joined zone and the tiles it touches.
type Built = (Joined, Vec<u32>);

/// Whether a zone across seams touching `tiles` is kept ([`Zone::kept`]): they and their
/// neighbours are unchanged.
fn seam_kept((grid, unchanged): (TileGrid, Option<&[bool]>), tiles: &[u32]) -> bool {
    let Some(u) = unchanged else { return false };
    let t = |t: &u32| *t as usize;
    tiles
        .iter()
        .map(t)
        .all(|t| u[t] && grid.around(t).all(|n| u[n]))
}

/// The tiles of a seam zone's parts `nodes`, increasing.
fn tiles_of(node_tile: &[u32], nodes: &[u32]) -> Vec<u32> {
    let mut t: Vec<u32> = nodes.iter().map(|&n| node_tile[n as usize]).collect();
    t.sort_unstable();
    t.dedup();
    t
}

/// Emits a zone crossing seams, its parts `merged` built into polygons unless it is kept;
/// returns the time it took.
fn emit_seam_zone(
    merged: (ZoneStats, Outline),
    tiles: Vec<u32>,
    unchanged: (TileGrid, Option<&[bool]>),
    width: usize,
    emit: &mut dyn FnMut(Zone) -> Result<()>,
) -> Result<std::time::Duration> {
    let zone = match seam_kept(unchanged, &tiles) {
        true => Joined::Kept(merged.0),
        false => Joined::Built(seam_polygons(merged)?),
    };
    emit_joined(zone, tiles, width, emit)
}

/// Emits a joined zone crossing seams; returns the time it took.
fn emit_joined(
    zone: Joined,
    tiles: Vec<u32>,
    width: usize,
    emit: &mut dyn FnMut(Zone) -> Result<()>,
) -> Result<std::time::Duration> {
    let w = std::time::Instant::now();
    let (stats, polygons, kept) = match zone {
        Joined::Built((stats, polygons)) => (stats, polygons, false),
        Joined::Kept(stats) => (stats, Vec::new(), true),
    };
    emit(Zone {
        id: zone_id(stats.first, width),
        stats,
        polygons,
        tiles,
        interior: false,
        kept,
    })?;
    if stats.pixels >= BIG_ZONE_PX {
        // What building and writing a large zone took (its vertices as polygons, WKB, OGR
        // geometry and the file's blob, two of them at a time) is returned now, not kept free
        // among the tiles' buffers until the next large zone reuses part of it.
        crate::engine::release_memory();
    }
    Ok(w.elapsed())
}

/// One tile's zones: kept ones when still valid (`run.reuse`), else computed (and kept).
fn tile_zones<Z: ZoneSource>(
    run: &ZoneRun<'_, Z>,
    w: &mut Worker<Z>,
    index: usize,
) -> Result<ZoneTile> {
    let grid = run.grid;
    if let Some(r) = &run.reuse {
        // A window outside the raster (a damaged header) is stale, not a crash.
        let inside = |d: &Rect| {
            d.w > 0
                && d.h > 0
                && d.x.saturating_add(d.w) <= grid.width()
                && d.y.saturating_add(d.h) <= grid.height()
        };
        if let Some((depends, key, zones)) = r.store.get(index).filter(|e| inside(&e.0)) {
            if key == r.key(index, depends) {
                r.reused.fetch_add(1, Ordering::Relaxed);
                r.record(index, depends, key);
                return Ok(zones);
            }
            // Stale: the halo it needed is the best first guess for this tile.
            let core = grid.core(grid.id(index));
            w.hint = (core.x.saturating_sub(depends.x))
                .max(core.y.saturating_sub(depends.y))
                .max((depends.x + depends.w).saturating_sub(core.x + core.w))
                .max((depends.y + depends.h).saturating_sub(core.y + core.h));
        }
    }
    w.src.widest();
    let (cell, conn) = (run.cell, run.connectivity);
    let t = zones::zone_tile(&grid, grid.id(index), cell, conn, &mut w.src, &mut w.hint)?;
    if let (Some(r), Some(depends)) = (&run.reuse, w.src.widest()) {
        let key = r.key(index, depends);
        r.store.put(index, depends, key, &t)?;
        r.record(index, depends, key);
    }
    Ok(t)
}

/// Seam zones built in parallel at a time.
const SEAM_BATCH: usize = 64;

/// A zone crossing seams, its pieces merged: its chains closed into rings, then polygons.
fn seam_polygons((stats, outline): (ZoneStats, Outline)) -> Result<(ZoneStats, Vec<Polygon>)> {
    let t = std::time::Instant::now();
    // The tiles' closed rings are simple already; the joined ones are cut here.
    let mut rings = outline.rings;
    let joined = close_chains(outline.chains).ok_or_else(|| {
        Error::Internal(format!(
            "the outline of the zone at row {}, column {} does not close",
            stats.first.0, stats.first.1
        ))
    })?;
    rings.extend(simple_rings(joined));
    let n_rings = rings.len();
    let polys = assemble(rings);
    if stats.pixels >= BIG_ZONE_PX {
        log::info!(
            "zones: the zone at row {}, column {}: {} px across seams, {n_rings} rings, {} \
             polygons, joined and cut in {:.2} s",
            stats.first.0,
            stats.first.1,
            stats.pixels,
            polys.len(),
            t.elapsed().as_secs_f64()
        );
    }
    Ok((stats, polys))
}

/// Zones at least this large are reported one by one at `-v` (they dominate the seam step).
const BIG_ZONE_PX: u64 = 1_000_000;

/// Statistics of every zone, keyed by first pixel (see [`zone_pass`]; one thread, for tests
/// and small rasters).
pub fn zone_stats(
    grid: TileGrid,
    cell: CellSize,
    read: impl FnMut(Rect) -> Result<Vec<u8>> + Send,
    slope: impl FnMut(TileId) -> Result<Vec<f64>> + Send,
) -> Result<HashMap<(u32, u32), ZoneStats>> {
    let source = Mutex::new(Closures { read, slope });
    let open = || Ok(source.lock().unwrap_or_else(|p| p.into_inner()));
    let mut zones = HashMap::new();
    zone_pass(
        &ZoneRun {
            grid,
            cell,
            connectivity: Connectivity::Eight,
            threads: Threads::ONE,
            mode: Mode::Quiet,
            open_zones: &open,
            reuse: None,
            spill: None,
            tiles_done: None,
            unchanged: None,
        },
        &mut |z| {
            zones.insert(z.stats.first, z.stats);
            Ok(())
        },
    )?;
    Ok(zones)
}

/// The number of zones (components of landing pixels at `conn`) of a class map, without their
/// statistics: labels per tile, seams stitched. What the summary reports when no other pass
/// has counted the zones of the published map.
pub fn count_zones<C: ClassSource>(
    grid: TileGrid,
    conn: Connectivity,
    threads: Threads,
    mode: Mode,
    open: &(dyn Fn() -> Result<C> + Sync),
) -> Result<u64> {
    let all: Vec<usize> = (0..grid.len()).collect();
    let mut stitcher = Stitcher::new(grid, conn, None);
    let mut interior = 0u64;
    let kernel = |src: &mut C, index: usize| {
        let id = grid.id(index);
        let core = grid.core(id);
        let landing = ByteMask::Equal(class::LANDING);
        let (labels, _) = label_counting(
            &src.read_classes(core)?,
            landing,
            None,
            core.w,
            core.h,
            conn,
        );
        let (perimeter, _) = perimeter(&labels);
        let n_seam = perimeter.count as usize;
        Ok((
            labels.count() as u64 - n_seam as u64,
            Seams {
                id,
                perimeter,
                sizes: vec![0; n_seam],
                clear: vec![0; n_seam],
            },
        ))
    };
    drive_tiles(
        threads,
        Progress {
            mode,
            name: "zone count",
            total: 0,
            pixels: (grid.width() * grid.height()) as u64,
        },
        &all,
        false,
        open,
        &kernel,
        &mut |(n, seams)| {
            interior += n;
            stitcher.add(seams);
            Ok(())
        },
    )?;
    // Every component crossing a seam counts once, at its root.
    Ok(interior + stitcher.finish_by(|_, _| (true, true)).zones)
}
