//! The generic driver of a run, with no GDAL in it: pass 1 over all tiles, the stitch, pass 2.
//!
//! ```text
//! DSM reader ┐ (a pair per band group,  ─▶ bounded ─▶ rayon: first_pass ─▶ scratch.put
//! DTM reader ┘  each its own dataset)                         └─ seams ─▶ Stitcher (this thread)
//! tile ids ─▶ rayon: scratch.get + second_pass ─▶ bounded ─▶ ClassWriter (this thread)
//! ```
//! Every channel is bounded, so at most a few tiles per thread are in memory whatever the size
//! of the raster. The output does not depend on the order tiles finish in (SPEC "Seam exactness").

/// Files that appear whole or not at all (write, then rename).
pub mod atomic;
/// One run configuration, validated once (grid, parameters, cell size, threads, progress).
pub mod config;
/// Progress bars and log lines on stderr.
pub mod progress;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use crossbeam_channel::{bounded, unbounded, Receiver};

use crate::algo::classify::{second_pass, Classified};
use crate::algo::grid::{Rect, TileGrid, TileId, Window};
use crate::algo::mask::class;
use crate::algo::params::{CellSize, Params};
use crate::algo::sample::Sample;
use crate::algo::stitch::{SeamTable, Stitcher};
use crate::algo::tile::{first_pass, FirstPass, TileInput};
use crate::engine::progress::{Mode, Pass};
use crate::error::{Error, Result};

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
}

/// Opens readers. Each reading thread gets its own, and each reader always reads the same
/// band group of tiles: GDAL caches decoded blocks per dataset, so a halo finds its block in
/// the cache only if the same dataset decoded the neighbouring tile.
pub trait Inputs: Sync {
    type Reader<'a>: Reader
    where
        Self: 'a;
    fn reader(&self, model: Model) -> Result<Self::Reader<'_>>;
    /// Whether windows may hold `f32` without changing a value (both inputs Float32).
    fn single_precision(&self) -> bool {
        false
    }
}

/// Where first-pass results wait for the second pass.
pub trait Scratch: Sync {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()>;
    fn get(&self, tile_index: usize) -> Result<FirstPass>;
    /// A first pass kept from an earlier run that is still valid for this one (see `state`).
    fn reuse(&self, _tile_index: usize) -> Option<FirstPass> {
        None
    }
}

/// Receives classified tiles, one at a time, on the thread that called [`run`].
pub trait ClassWriter {
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()>;
}

/// What a run found and how long each pass took.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RunStats {
    /// Pixels per output class 0..=3.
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
}

/// Width of the vertical bands tiles are read in (see [`TileGrid::reading_order`]). A band's
/// halo rows must still be in GDAL's block cache when the next tile row needs them: 4096 px
/// of 512-pixel Float32 blocks is ~36 MiB per model and block row, which the default 128 MiB
/// cache holds; wider bands need a larger cache, narrower ones decode more halo blocks twice
/// (measured in docs/PERFORMANCE.md).
pub const READ_BAND_PX: usize = 4096;

/// A compute pool of `threads` threads.
fn compute_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("compute-{i}"))
        .build()
        .map_err(|e| Error::Internal(format!("thread pool: {e}")))
}

/// Runs the three steps over `grid` with `threads` threads.
#[allow(clippy::too_many_arguments)]
pub fn run<I: Inputs, S: Scratch + ?Sized, W: ClassWriter>(
    grid: TileGrid,
    params: &Params,
    cell: CellSize,
    inputs: &I,
    scratch: &S,
    writer: &mut W,
    threads: usize,
    progress: Mode,
) -> Result<RunStats> {
    let mut stats = RunStats::default();
    // Tiles kept from an earlier run go straight to the stitcher; the rest are read.
    let mut order = grid.reading_order(READ_BAND_PX);
    let mut interior_zones = 0u64;
    let mut stitcher = Stitcher::new(grid, params.connectivity(), params.merge_tolerance());
    order.retain(|&id| match scratch.reuse(grid.index(id)) {
        Some(fp) => {
            interior_zones += fp.interior_zones;
            stitcher.add(fp.seams);
            false
        }
        None => true,
    });
    stats.tiles_reused = (grid.len() - order.len()) as u64;
    stats.tiles_computed = order.len() as u64;
    stats.seconds_pass1 = pass1(
        grid,
        &order,
        params,
        cell,
        inputs,
        scratch,
        threads,
        progress,
        &mut |seams, zones| {
            stitcher.add(seams);
            interior_zones += zones;
        },
    )?;

    let t = std::time::Instant::now();
    stats.seam_components = stitcher.nodes() as u64;
    let table: SeamTable = stitcher.finish(cell, params);
    stats.zones = interior_zones + table.zones;
    stats.seconds_stitch = t.elapsed().as_secs_f64();

    let all: Vec<usize> = (0..grid.len()).collect();
    let (counts, secs) = pass2(
        grid, &all, &table, params, cell, scratch, writer, threads, progress,
    )?;
    stats.class_counts = counts;
    stats.seconds_pass2 = secs;
    Ok(stats)
}

/// Pass 1 over `tiles` (in reading order): read, compute, keep the scratch; each tile's seams
/// and interior zone count are handed to `on_seams` on this thread. Returns its seconds.
/// Windows hold `f32` when the inputs allow it (`Inputs::single_precision`), else `f64`.
#[allow(clippy::too_many_arguments)]
pub fn pass1<I: Inputs, S: Scratch + ?Sized>(
    grid: TileGrid,
    tiles: &[TileId],
    params: &Params,
    cell: CellSize,
    inputs: &I,
    scratch: &S,
    threads: usize,
    progress: Mode,
    on_seams: &mut dyn FnMut(crate::algo::tile::Seams, u64),
) -> Result<f64> {
    if inputs.single_precision() {
        pass1_as::<f32, I, S>(
            grid, tiles, params, cell, inputs, scratch, threads, progress, on_seams,
        )
    } else {
        pass1_as::<f64, I, S>(
            grid, tiles, params, cell, inputs, scratch, threads, progress, on_seams,
        )
    }
}

#[allow(clippy::too_many_arguments)]
fn pass1_as<T: Sample, I: Inputs, S: Scratch + ?Sized>(
    grid: TileGrid,
    tiles: &[TileId],
    params: &Params,
    cell: CellSize,
    inputs: &I,
    scratch: &S,
    threads: usize,
    progress: Mode,
    on_seams: &mut dyn FnMut(crate::algo::tile::Seams, u64),
) -> Result<f64> {
    let threads = threads.max(1);
    let pool = compute_pool(threads)?;
    let pool = &pool;
    let bar = Pass::start(progress, "pass 1", tiles.len() as u64);
    let failure = Failure::default();
    let order = tiles;
    // Reading: with one thread, it reads both models in turn; with more, a DSM thread and a
    // DTM thread per band group decode in parallel and their windows are zipped.
    let groups = if threads == 1 { 1 } else { threads / 2 };
    let band_tiles = (READ_BAND_PX / grid.tile_size()).max(1);
    let group_of = |id: TileId| (id.col / band_tiles) % groups;
    // Spare window buffers; as many circulate as windows can be in flight.
    let (spare_tx, spare_rx) = unbounded::<Vec<T>>();
    let (spare_tx, spare_rx) = (&spare_tx, &spare_rx);
    // Seams are small (a tile's perimeter) and the stitcher is fast: an unbounded channel means
    // a worker never waits on it, so the stitcher can stop listening after a failure.
    let (seam_tx, seam_rx) = unbounded();
    // First pass of one tile: compute, keep the scratch, hand the seams to the stitcher.
    let compute = |mut input: TileInput<T>| -> Result<()> {
        let index = grid.index(input.id);
        let fp = first_pass(&mut input, params, cell);
        // Window buffers go back to the readers: steady memory, no page faults.
        let _ = spare_tx.send(input.dsm);
        let _ = spare_tx.send(input.dtm);
        scratch.put(index, &fp)?;
        let _ = seam_tx.send((fp.seams, fp.interior_zones));
        Ok(())
    };
    let compute = &compute;
    std::thread::scope(|s| {
        let (tile_tx, tile_rx) = bounded::<TileInput<T>>(1);
        for g in 0..groups {
            let mine: Vec<TileId> = order
                .iter()
                .copied()
                .filter(|&id| group_of(id) == g)
                .collect();
            let tile_tx = tile_tx.clone();
            let failure = &failure;
            if threads == 1 {
                spawn_named(s, format!("reader-{g}"), move || {
                    failure.record((|| {
                        let mut dsm_reader = inputs.reader(Model::Dsm)?;
                        let mut dtm_reader = inputs.reader(Model::Dtm)?;
                        for id in mine {
                            if failure.stopped() {
                                break;
                            }
                            // One thread: read and compute in turn, so --threads 1 uses one core.
                            let window = grid.window(id);
                            let dsm = read_window(&mut dsm_reader, &window, spare_rx)?;
                            let dtm = read_window(&mut dtm_reader, &window, spare_rx)?;
                            compute(TileInput {
                                id,
                                window,
                                dsm,
                                dtm,
                            })?;
                        }
                        Ok(())
                    })())
                });
                continue;
            }
            // Capacity 1: decoding is the slow side, so deeper queues would only hold memory.
            let (dsm_tx, dsm_rx) = bounded::<Vec<T>>(1);
            let (dtm_tx, dtm_rx) = bounded::<Vec<T>>(1);
            for (model, tx) in [(Model::Dsm, dsm_tx), (Model::Dtm, dtm_tx)] {
                let mine = mine.clone();
                spawn_named(s, format!("reader-{g}-{model:?}"), move || {
                    failure.record((|| {
                        let mut reader = inputs.reader(model)?;
                        for id in mine {
                            if failure.stopped()
                                || tx
                                    .send(read_window(&mut reader, &grid.window(id), spare_rx)?)
                                    .is_err()
                            {
                                break;
                            }
                        }
                        Ok(())
                    })())
                });
            }
            spawn_named(s, format!("zip-{g}"), move || {
                for (id, (dsm, dtm)) in mine.into_iter().zip(dsm_rx.iter().zip(dtm_rx.iter())) {
                    let window = grid.window(id);
                    if tile_tx
                        .send(TileInput {
                            id,
                            window,
                            dsm,
                            dtm,
                        })
                        .is_err()
                    {
                        break;
                    }
                }
            });
        }
        drop(tile_tx);
        let failure = &failure;
        s.spawn(move || {
            // One long job per pool thread, each blocking on the channel: idle workers sleep
            // in `recv` instead of spinning for work (`par_bridge` cost the readers ~10 % of
            // the CPU on two cores).
            pool.scope(|sc| {
                for _ in 0..threads {
                    let tile_rx = tile_rx.clone();
                    sc.spawn(move |_| {
                        for input in tile_rx.iter() {
                            if !failure.stopped() {
                                failure.record(compute(input));
                            }
                        }
                    });
                }
            });
        });
        let mut received = 0;
        while received < order.len() {
            match seam_rx.recv_timeout(std::time::Duration::from_millis(50)) {
                Ok((seams, zones)) => {
                    on_seams(seams, zones);
                    received += 1;
                    bar.inc(1);
                }
                Err(_) if failure.stopped() => break,
                Err(_) => {}
            }
        }
    });
    failure.take()?;
    Ok(bar.finish())
}

/// Pass 2 over `tiles` (indices): classify in parallel, write from this thread. Returns the
/// pixels per class and its seconds.
#[allow(clippy::too_many_arguments)]
pub fn pass2<S: Scratch + ?Sized, W: ClassWriter>(
    grid: TileGrid,
    tiles: &[usize],
    table: &SeamTable,
    params: &Params,
    cell: CellSize,
    scratch: &S,
    writer: &mut W,
    threads: usize,
    progress: Mode,
) -> Result<([u64; class::COUNT], f64)> {
    let threads = threads.max(1);
    let mut counts = [0u64; class::COUNT];
    let bar = Pass::start(progress, "pass 2", tiles.len() as u64);
    if threads == 1 {
        // One thread: classify and write in turn, so --threads 1 uses one core (as pass 1).
        for &index in tiles {
            let fp = scratch.get(index)?;
            let done = second_pass(&fp, index, table, params, cell);
            writer.write(grid.core(grid.id(index)), &done.classes)?;
            for (total, n) in counts.iter_mut().zip(done.counts) {
                *total += n;
            }
            bar.inc(1);
        }
        return Ok((counts, bar.finish()));
    }
    let pool = compute_pool(threads)?;
    let pool = &pool;
    let failure = Failure::default();
    let mut write_result = Ok(());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let next = &next;
    std::thread::scope(|s| {
        let (out_tx, out_rx) = bounded::<(Rect, Classified)>(threads);
        let (table, failure) = (&table, &failure);
        s.spawn(move || {
            // As in pass 1: one job per pool thread, taking the next tile until none is left.
            pool.scope(|sc| {
                for _ in 0..threads {
                    let out_tx = out_tx.clone();
                    sc.spawn(move |_| {
                        while let Some(&index) = tiles.get(next.fetch_add(1, Ordering::Relaxed)) {
                            if failure.stopped() {
                                return;
                            }
                            let result = scratch.get(index).map(|fp| {
                                let core = grid.core(grid.id(index));
                                let done = second_pass(&fp, index, table, params, cell);
                                let _ = out_tx.send((core, done));
                            });
                            failure.record(result);
                        }
                    });
                }
            });
        });
        for (core, done) in &out_rx {
            if let Err(e) = writer.write(core, &done.classes) {
                failure.stop();
                write_result = Err(e);
                break;
            }
            for (total, n) in counts.iter_mut().zip(done.counts) {
                *total += n;
            }
            bar.inc(1);
        }
        drop(out_rx); // unblocks workers if the writer failed
    });
    write_result?;
    failure.take()?;
    Ok((counts, bar.finish()))
}

/// Reads a window into a spare buffer when there is one.
fn read_window<T: Sample, R: Reader>(
    reader: &mut R,
    window: &Window,
    spare: &Receiver<Vec<T>>,
) -> Result<Vec<T>> {
    let (pw, ph) = window.padded_size();
    let mut buf = spare.try_recv().unwrap_or_default();
    buf.resize(pw * ph, T::NAN);
    window.fill_outside(&mut buf, T::NAN);
    reader.read(window, &mut buf)?;
    Ok(buf)
}

fn spawn_named<'scope, 'env, F>(s: &'scope std::thread::Scope<'scope, 'env>, name: String, f: F)
where
    F: FnOnce() + Send + 'scope,
{
    std::thread::Builder::new()
        .name(name)
        .spawn_scoped(s, f)
        .expect("spawn thread");
}

/// The first error of any worker, and a flag that tells the others to stop.
#[derive(Default)]
struct Failure {
    stop: AtomicBool,
    first: Mutex<Option<Error>>,
}

impl Failure {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
    fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
    fn record(&self, r: Result<()>) {
        if let Err(e) = r {
            self.stop();
            self.first.lock().expect("failure lock").get_or_insert(e);
        }
    }
    fn take(&self) -> Result<()> {
        match self.first.lock().expect("failure lock").take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Plain-memory implementations: the engine on ordinary arrays, for tests and small rasters.
// ---------------------------------------------------------------------------------------------

/// A DSM and DTM held in memory, row-major, NaN for nodata.
#[derive(Debug, Clone)]
pub struct MemoryInputs {
    pub width: usize,
    pub height: usize,
    pub dsm: Vec<f64>,
    pub dtm: Vec<f64>,
}

impl Inputs for MemoryInputs {
    type Reader<'a> = MemoryReader<'a>;
    fn reader(&self, model: Model) -> Result<MemoryReader<'_>> {
        let values = match model {
            Model::Dsm => &self.dsm,
            Model::Dtm => &self.dtm,
        };
        Ok(MemoryReader {
            width: self.width,
            values,
        })
    }
}

/// Reader over one array of [`MemoryInputs`].
pub struct MemoryReader<'a> {
    width: usize,
    values: &'a [f64],
}

impl Reader for MemoryReader<'_> {
    fn read<T: Sample>(&mut self, window: &Window, buf: &mut [T]) -> Result<()> {
        let (rect, ox, oy) = window.readable();
        let (pw, _) = window.padded_size();
        for r in 0..rect.h {
            let src = (rect.y + r) * self.width + rect.x;
            let dst = (oy + r) * pw + ox;
            for (d, &v) in buf[dst..dst + rect.w]
                .iter_mut()
                .zip(&self.values[src..src + rect.w])
            {
                *d = T::from_f64(v);
            }
        }
        Ok(())
    }
}

/// Scratch kept in memory (tests); [`DirScratch`] is the bounded-memory one.
#[derive(Default)]
pub struct MemoryScratch {
    tiles: Mutex<std::collections::HashMap<usize, Vec<u8>>>,
}

impl Scratch for MemoryScratch {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()> {
        let bytes = fp.encode();
        self.tiles
            .lock()
            .expect("scratch lock")
            .insert(tile_index, bytes);
        Ok(())
    }
    fn get(&self, tile_index: usize) -> Result<FirstPass> {
        let tiles = self.tiles.lock().expect("scratch lock");
        let bytes = tiles
            .get(&tile_index)
            .ok_or_else(|| Error::Internal(format!("tile {tile_index} missing from scratch")))?;
        FirstPass::decode(bytes).map_err(|source| Error::Scratch {
            path: PathBuf::from(format!("<memory tile {tile_index}>")),
            source,
        })
    }
}

/// Scratch as one small file per tile in a directory.
///
/// With input keys (`--state`, see `state::tile_keys`) each file starts with its tile's key,
/// and [`Scratch::reuse`] hands back a tile kept from an earlier run when the key still
/// matches. Files are written under a temporary name and renamed, so a killed run leaves only
/// whole files; a torn or corrupted one fails its checksum and is recomputed, never trusted.
pub struct DirScratch {
    dir: PathBuf,
    keys: Option<Vec<u64>>,
}

/// Bytes of the files directly in `dir`.
pub fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok()?.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

impl DirScratch {
    /// A scratch for this run only.
    pub fn new(dir: impl Into<PathBuf>) -> Result<Self> {
        Self::create(dir.into(), None)
    }
    /// A scratch whose tiles carry input keys and can be reused by later runs.
    pub fn with_keys(dir: impl Into<PathBuf>, keys: Vec<u64>) -> Result<Self> {
        Self::create(dir.into(), Some(keys))
    }
    fn create(dir: PathBuf, keys: Option<Vec<u64>>) -> Result<Self> {
        std::fs::create_dir_all(&dir)
            .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
        Ok(DirScratch { dir, keys })
    }
    pub fn path(&self, tile_index: usize) -> PathBuf {
        self.dir.join(format!("tile-{tile_index:08}.bin"))
    }
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    /// Reads a tile's file and returns it with the key prefix checked and its length; `None`
    /// when the file is missing or was made from other inputs. A plain read, not a memory
    /// map: the file is a few compressed kilobytes that are decompressed at once anyway.
    fn load(&self, tile_index: usize) -> Result<Option<(PathBuf, Vec<u8>, usize)>> {
        let path = self.path(tile_index);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(format!("reading {}", path.display()), e)),
        };
        let skip = match &self.keys {
            None => 0,
            Some(keys) => {
                if bytes.len() < 8 || bytes[..8] != keys[tile_index].to_le_bytes() {
                    return Ok(None);
                }
                8
            }
        };
        Ok(Some((path, bytes, skip)))
    }
}

impl Scratch for DirScratch {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()> {
        let mut bytes = self
            .keys
            .as_ref()
            .map(|k| k[tile_index].to_le_bytes().to_vec())
            .unwrap_or_default();
        bytes.extend_from_slice(&fp.encode());
        crate::engine::atomic::write(&self.path(tile_index), &bytes)
    }
    fn get(&self, tile_index: usize) -> Result<FirstPass> {
        let (path, map, skip) = self.load(tile_index)?.ok_or_else(|| {
            Error::Runtime(format!(
                "scratch tile {} is missing or stale",
                self.path(tile_index).display()
            ))
        })?;
        FirstPass::decode(&map[skip..]).map_err(|source| Error::Scratch { path, source })
    }
    fn reuse(&self, tile_index: usize) -> Option<FirstPass> {
        self.keys.as_ref()?;
        let (_, map, skip) = self.load(tile_index).ok()??;
        FirstPass::decode(&map[skip..]).ok()
    }
}

/// Collects the classes of a whole raster in memory (tests, previews of small rasters).
pub struct MemoryWriter {
    pub width: usize,
    pub classes: Vec<u8>,
}

impl MemoryWriter {
    pub fn new(width: usize, height: usize) -> Self {
        MemoryWriter {
            width,
            classes: vec![u8::MAX; width * height],
        }
    }
}

impl ClassWriter for MemoryWriter {
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()> {
        for r in 0..core.h {
            let dst = (core.y + r) * self.width + core.x;
            self.classes[dst..dst + core.w].copy_from_slice(&classes[r * core.w..(r + 1) * core.w]);
        }
        Ok(())
    }
}

/// Runs the whole method on in-memory arrays; the reference path for tests.
pub fn run_in_memory(
    inputs: &MemoryInputs,
    params: &Params,
    cell: CellSize,
    tile: usize,
    threads: usize,
) -> Result<(Vec<u8>, RunStats)> {
    run_inputs_in_memory(
        inputs,
        inputs.width,
        inputs.height,
        params,
        cell,
        tile,
        threads,
    )
}

/// [`MemoryInputs`] read into `f32` windows, the path Float32 rasters take (for tests: the
/// values should be f32 numbers already).
pub struct SinglePrecision(pub MemoryInputs);

impl Inputs for SinglePrecision {
    type Reader<'a> = MemoryReader<'a>;
    fn reader(&self, model: Model) -> Result<MemoryReader<'_>> {
        self.0.reader(model)
    }
    fn single_precision(&self) -> bool {
        true
    }
}

/// [`run_in_memory`] for any inputs of `width × height`.
pub fn run_inputs_in_memory<I: Inputs>(
    inputs: &I,
    width: usize,
    height: usize,
    params: &Params,
    cell: CellSize,
    tile: usize,
    threads: usize,
) -> Result<(Vec<u8>, RunStats)> {
    let grid = TileGrid::new(width, height, params.tile_for(tile))?;
    let scratch = MemoryScratch::default();
    let mut writer = MemoryWriter::new(width, height);
    let stats = run(
        grid,
        params,
        cell,
        inputs,
        &scratch,
        &mut writer,
        threads,
        Mode::Quiet,
    )?;
    Ok((writer.classes, stats))
}
