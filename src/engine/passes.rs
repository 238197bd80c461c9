//! The method's two passes as kernels on the [`driver`](crate::engine::driver): pass 1 reads
//! both models and computes each tile's cells, labels and perimeter; the stitch joins seams;
//! pass 2 classifies each tile from its scratch.

use crossbeam_channel::{bounded, unbounded, Receiver, Sender};

use crate::algo::classify::{second_pass, Classified};
use crate::algo::grid::{Rect, TileGrid, TileId, Window};
use crate::algo::mask::class;
use crate::algo::rim::{self, Rim};
use crate::algo::sample::Sample;
use crate::algo::stitch::{SeamTable, Stitcher};
use crate::algo::tile::{first_pass_with, Checks, Seams, TileInput};
use crate::engine::config::RunConfig;
use crate::engine::driver::{drive, drive_tiles, Feeder, Progress};
use crate::engine::{
    ClassWriter, Exclusion, Inputs, Model, Reader, RunStats, Scratch, READ_BAND_PX,
};
use crate::error::{Error, Result};

/// Runs pass 1, the stitch and pass 2 over `cfg.grid`.
pub fn run<I: Inputs, S: Scratch + ?Sized, W: ClassWriter>(
    cfg: &RunConfig,
    inputs: &I,
    scratch: &S,
    writer: &mut W,
) -> Result<RunStats> {
    let (grid, params) = (cfg.grid, &cfg.params);
    // Tiles kept from an earlier run go straight to the stitcher; the rest are read.
    let mut order = grid.reading_order(READ_BAND_PX);
    let mut g = Gathered {
        stitcher: Stitcher::new(grid, params.connectivity(), params.merge_tolerance()),
        stats: RunStats::default(),
        interior_zones: 0,
        seen: Seen::default(),
    };
    // (A kept tile without zone slopes is still reused: the zones pass then takes its slope
    // from the DSM, to the same values.)
    // A tile whose key waits for a neighbour's new rim is decided after the others.
    let mut waiting = Vec::new();
    let keep = |id: TileId, g: &mut Gathered| match scratch.reuse(grid.index(id)) {
        Some(fp) => {
            g.add(grid.core(id), fp.seams, fp.interior_zones, &fp.checks);
            true
        }
        None => false,
    };
    order.retain(|&id| {
        if scratch.waits(grid.index(id)) {
            waiting.push(id);
            return false;
        }
        !keep(id, &mut g)
    });
    let mut computed = order.len();
    log::info!(
        "pass 1: {} tiles to compute, {} waiting for their neighbours, {} kept from an earlier run",
        order.len(),
        waiting.len(),
        grid.len() - order.len() - waiting.len(),
    );
    g.refuse_early(cfg, Stop::KeptFirst)?;
    let mut seconds = pass1(cfg, &order, inputs, scratch, &mut |seams, zones, checks| {
        g.add_computed(cfg, seams, zones, checks)
    })?;
    // Their neighbours' rims are all known now: kept, or computed again.
    waiting.retain(|&id| !keep(id, &mut g));
    g.refuse_early(cfg, Stop::Kept)?;
    if !waiting.is_empty() {
        log::info!("pass 1: {} tiles whose ring changed", waiting.len());
        computed += waiting.len();
        seconds += pass1(
            cfg,
            &waiting,
            inputs,
            scratch,
            &mut |seams, zones, checks| g.add_computed(cfg, seams, zones, checks),
        )?;
    }
    let Gathered {
        stitcher,
        mut stats,
        interior_zones,
        ..
    } = g;
    stats.seconds_pass1 = seconds;
    stats.tiles_computed = computed as u64;
    stats.tiles_reused = (grid.len() - computed) as u64;

    let t = std::time::Instant::now();
    stats.seam_components = stitcher.nodes() as u64;
    let table: SeamTable = stitcher.finish(cfg.cell, params);
    stats.zones = interior_zones + table.zones;
    stats.seconds_stitch = t.elapsed().as_secs_f64();
    log::info!(
        "stitch: {} seam components; {} large flat components",
        stats.seam_components,
        stats.zones
    );

    let all: Vec<usize> = (0..grid.len()).collect();
    let p2 = pass2(cfg, &all, &table, scratch, writer)?;
    stats.class_counts = p2.counts;
    stats.seconds_pass2 = p2.seconds;
    stats.class_stamps = p2.class_stamps;
    stats.tiles_held = p2.tiles_held;
    Ok(stats)
}

/// What pass 1 gathers from each tile, computed or kept: its seams, its interior zones and
/// its input checks' counts.
struct Gathered {
    stitcher: Stitcher,
    stats: RunStats,
    interior_zones: u64,
    /// The tiles whose counts are in `stats.checks` (what an early refusal may rest on).
    seen: Seen,
}

impl Gathered {
    fn add(&mut self, core: Rect, seams: Seams, interior: u64, checks: &Checks) {
        self.stitcher.add(seams);
        self.interior_zones += interior;
        self.stats.checks.add(checks);
        self.seen.add(core);
    }

    /// A tile pass 1 computed, whose counts refuse the run at once when they can.
    fn add_computed(
        &mut self,
        cfg: &RunConfig,
        seams: Seams,
        interior: u64,
        checks: Checks,
    ) -> Result<()> {
        let core = cfg.grid.core(seams.id);
        self.add(core, seams, interior, &checks);
        self.refuse_early(cfg, Stop::Tile(core))
    }

    fn refuse_early(&self, cfg: &RunConfig, stop: Stop) -> Result<()> {
        refuse_early(cfg, &self.stats.checks, &self.seen, stop)
    }
}

/// The tiles pass 1 has counted so far.
#[derive(Default)]
struct Seen {
    tiles: usize,
    pixels: u64,
}

impl Seen {
    fn add(&mut self, core: Rect) {
        self.tiles += 1;
        self.pixels += (core.w * core.h) as u64;
    }
}

/// Where pass 1 was when [`refuse_early`] refused.
#[derive(Clone, Copy)]
enum Stop {
    /// At the tile whose core this is, just computed.
    Tile(Rect),
    /// In tiles kept from an earlier run, before any was computed.
    KeptFirst,
    /// In tiles kept from an earlier run that waited for their neighbours.
    Kept,
}

/// Refuses the run in pass 1, rather than after both passes (on a national run, hours sooner),
/// when what pass 1 has counted already decides it. Heights no terrain has refuse a run
/// whatever else it finds (no `--accept` takes them: `Checks::implausible_heights`), so at
/// the first tile found to hold them, or before reading anything when the tiles kept from an
/// earlier run hold them. A swapped pair, unless accepted (`RunConfig::refuse_swapped`), once
/// the tiles left could not bring it under the rule's shares
/// (`Checks::swapped_whatever_the_rest`): a refusal the whole raster's counts would make too.
/// The counts are then of the tiles seen by that moment, which the message says.
fn refuse_early(cfg: &RunConfig, checks: &Checks, seen: &Seen, stop: Stop) -> Result<()> {
    if let Some(m) = checks.implausible_heights() {
        return Err(Error::Input(match stop {
            Stop::Tile(c) => format!(
                "{m} — pass 1 stopped at the first tile found to hold them (rows {}…{}, columns {}…{}): the counts are of the tiles read by then",
                c.y,
                c.y + c.h - 1,
                c.x,
                c.x + c.w - 1
            ),
            Stop::KeptFirst => format!(
                "{m} — in tiles kept from an earlier run (--state): pass 1 stopped before reading the rest"
            ),
            Stop::Kept => format!("{m} — in tiles kept from an earlier run (--state)"),
        }));
    }
    if !cfg.refuse_swapped {
        return Ok(());
    }
    let (grid, total) = (cfg.grid, (cfg.grid.width() * cfg.grid.height()) as u64);
    if !checks.swapped_whatever_the_rest(total.saturating_sub(seen.pixels)) {
        return Ok(());
    }
    let Some(m) = checks.swapped_models() else {
        return Ok(());
    };
    let (n, all) = (seen.tiles, grid.len());
    let accept = "(if this is intended: --accept swapped-models)";
    if n == all {
        // Every tile counted: the refusal the checks after pass 2 would make, without pass 2.
        return Err(Error::Input(format!("{m} {accept}")));
    }
    let kept = match stop {
        Stop::Tile(_) => "",
        Stop::KeptFirst => " kept from an earlier run (--state), before reading any",
        Stop::Kept => " computed or kept from an earlier run (--state)",
    };
    Err(Error::Input(format!(
        "{m} — pass 1 stopped after {n} of {all} tiles{kept}: whatever the other {} hold, the whole pair is refused too {accept}",
        all - n
    )))
}

/// Pass 1 over `tiles` (in reading order): read, compute, keep the scratch; each tile's seams
/// interior zone count and input-check counts are handed to `on_seams` on this thread, whose
/// error stops the pass. Returns its seconds.
/// Windows hold `f32` when the inputs allow it (`Inputs::single_precision`), else `f64`.
pub fn pass1<I: Inputs, S: Scratch + ?Sized>(
    cfg: &RunConfig,
    tiles: &[TileId],
    inputs: &I,
    scratch: &S,
    on_seams: &mut dyn FnMut(Seams, u64, Checks) -> Result<()>,
) -> Result<f64> {
    if inputs.single_precision() {
        pass1_as::<f32, I, S>(cfg, tiles, inputs, scratch, on_seams)
    } else {
        pass1_as::<f64, I, S>(cfg, tiles, inputs, scratch, on_seams)
    }
}

fn pass1_as<T: Sample, I: Inputs, S: Scratch + ?Sized>(
    cfg: &RunConfig,
    tiles: &[TileId],
    inputs: &I,
    scratch: &S,
    on_seams: &mut dyn FnMut(Seams, u64, Checks) -> Result<()>,
) -> Result<f64> {
    let (grid, params, cell) = (cfg.grid, &cfg.params, cfg.cell);
    let progress = Progress {
        mode: cfg.progress,
        name: "pass 1",
        total: tiles.len() as u64,
        pixels: tiles.iter().map(|&id| grid.core(id).len() as u64).sum(),
    };
    // Spare window buffers; as many circulate as windows can be in flight.
    let (spare_tx, spare_rx) = unbounded::<Vec<T>>();
    // The kernel: first pass of one tile, scratch kept, seams handed to the sink.
    // The pieces of a tile's ring whose neighbours' rims are kept come from those rims; only
    // its core and the rest are read (see `algo::rim`).
    let mut rim_sides = vec![0u8; grid.len()];
    for &id in tiles {
        let i = grid.index(id);
        rim_sides[i] = scratch.rim_sides(i);
    }
    let rim_sides = &rim_sides;
    let compute = |mut input: TileInput<T>| -> Result<(Seams, u64, Checks)> {
        let index = grid.index(input.id);
        let core = input.window.core();
        if rim_sides[index] != 0 {
            let rims = scratch.neighbour_rims(index, rim_sides[index])?;
            Rim::fill_ring((core.w, core.h), &mut input.dsm, &mut input.dtm, &rims);
        }
        if scratch.keeps_rims() {
            let present = std::array::from_fn(|d| {
                let (dr, dc) = rim::DIRS[d];
                grid.neighbour(input.id, dr, dc).is_some()
            });
            let ring = rim::ring_digest_of((core.w, core.h), &input.dsm, &input.dtm, present);
            scratch.put_rim(
                index,
                &Rim::of((core.w, core.h), &input.dsm, &input.dtm),
                ring,
            )?;
        }
        let fp = first_pass_with(&mut input, params, cell, cfg.keeps_zone_slopes());
        // Window buffers go back to the readers: steady memory, no page faults.
        let _ = spare_tx.send(input.dsm);
        let _ = spare_tx.send(input.dtm);
        scratch.put(grid.index(input.id), &fp)?;
        Ok((fp.seams, fp.interior_zones, fp.checks))
    };
    let mut sink = |(seams, zones, checks)| on_seams(seams, zones, checks);
    if cfg.threads.get() == 1 {
        // One thread: read both models and compute in turn, so --threads 1 uses one core.
        let indices: Vec<usize> = tiles.iter().map(|&id| grid.index(id)).collect();
        let open = || {
            Ok((
                inputs.reader(Model::Dsm)?,
                inputs.reader(Model::Dtm)?,
                inputs.exclusion()?,
            ))
        };
        let kernel = |(dsm, dtm, ex): &mut Readers<'_, I>, index| {
            let id = grid.id(index);
            let window = grid.window(id);
            let dsm = read_window(dsm, &window, rim_sides[index], &spare_rx)?;
            let dtm = read_window(dtm, &window, rim_sides[index], &spare_rx)?;
            let excluded = excluded(ex, &window)?;
            compute(TileInput {
                id,
                window,
                dsm,
                dtm,
                excluded,
            })
        };
        return drive_tiles(
            cfg.threads,
            progress,
            &indices,
            false,
            &open,
            &kernel,
            &mut sink,
        );
    }
    // Capacity 1: decoding is the slow side, so deeper queues would only hold memory.
    let (tile_tx, tile_rx) = bounded::<TileInput<T>>(1);
    let feeders = reading_feeders(cfg, (tiles, rim_sides), inputs, &tile_tx, &spare_rx);
    drop(tile_tx);
    // The exclusion layers are rasterised by the workers, each with its own datasets.
    drive(
        cfg.threads,
        progress,
        tile_rx,
        feeders,
        &|| inputs.exclusion(),
        &|ex, mut input: TileInput<T>| {
            input.excluded = excluded(ex, &input.window)?;
            compute(input)
        },
        &mut sink,
    )
}

/// A single-threaded pass 1 worker's readers: DSM, DTM, exclusion layers.
type Readers<'a, I> = (
    <I as Inputs>::Reader<'a>,
    <I as Inputs>::Reader<'a>,
    Option<Box<dyn Exclusion + 'a>>,
);

/// The excluded core pixels of `window` (empty without exclusion layers).
fn excluded(ex: &mut Option<Box<dyn Exclusion + '_>>, window: &Window) -> Result<Vec<bool>> {
    match ex {
        Some(e) => e.excluded(window.core()),
        None => Ok(Vec::new()),
    }
}

/// The readers of pass 1 with two or more threads: per band group, a DSM and a DTM thread
/// (each its own dataset, so a halo finds its block in that dataset's cache) decode in
/// parallel, and a third zips their windows into tile inputs.
fn reading_feeders<'a, T: Sample, I: Inputs>(
    cfg: &RunConfig,
    (tiles, rim_sides): (&[TileId], &'a [u8]),
    inputs: &'a I,
    tile_tx: &Sender<TileInput<T>>,
    spare_rx: &'a Receiver<Vec<T>>,
) -> Vec<Feeder<'a>> {
    let grid = cfg.grid;
    let groups = (cfg.threads.get() / 2).max(1);
    let band_tiles = (READ_BAND_PX / grid.tile_size()).max(1);
    let mut feeders: Vec<Feeder<'a>> = Vec::new();
    for g in 0..groups {
        let mine: Vec<TileId> = tiles
            .iter()
            .copied()
            .filter(|&id| (id.col / band_tiles) % groups == g)
            .collect();
        let (dsm_tx, dsm_rx) = bounded::<Vec<T>>(1);
        let (dtm_tx, dtm_rx) = bounded::<Vec<T>>(1);
        for (model, tx) in [(Model::Dsm, dsm_tx), (Model::Dtm, dtm_tx)] {
            let mine = mine.clone();
            feeders.push(Box::new(move |failure| {
                let mut reader = inputs.reader(model)?;
                for id in mine {
                    if failure.stopped() {
                        break;
                    }
                    let sides = rim_sides[grid.index(id)];
                    if tx
                        .send(read_window(&mut reader, &grid.window(id), sides, spare_rx)?)
                        .is_err()
                    {
                        break;
                    }
                }
                Ok(())
            }));
        }
        let tile_tx = tile_tx.clone();
        feeders.push(Box::new(move |_| {
            for (id, (dsm, dtm)) in mine.into_iter().zip(dsm_rx.iter().zip(dtm_rx.iter())) {
                let window = grid.window(id);
                let input = TileInput {
                    id,
                    window,
                    dsm,
                    dtm,
                    excluded: Vec::new(),
                };
                if tile_tx.send(input).is_err() {
                    break;
                }
            }
            Ok(())
        }));
    }
    feeders
}

/// Pass 2 over `tiles` (indices): classify in parallel, write from this thread. Returns the
/// pixels per class and its seconds.
pub fn pass2<S: Scratch + ?Sized, W: ClassWriter>(
    cfg: &RunConfig,
    tiles: &[usize],
    table: &SeamTable,
    scratch: &S,
    writer: &mut W,
) -> Result<Pass2> {
    let (grid, params, cell): (TileGrid, _, _) = (cfg.grid, &cfg.params, cfg.cell);
    let mut counts = [0u64; class::COUNT];
    // Each tile's stamp, and whether the writer already holds its classes (`engine::held`):
    // those are neither read nor written.
    let mut stamps = vec![None; grid.len()];
    let mut held = vec![false; grid.len()];
    for &i in tiles {
        stamps[i] = scratch.stamp(i, table.verdicts(i));
        held[i] = stamps[i].is_some_and(|s| writer.holding(i, s).is_some());
    }
    let progress = Progress {
        mode: cfg.progress,
        name: "pass 2",
        total: tiles.len() as u64,
        pixels: tiles
            .iter()
            .map(|&i| grid.core(grid.id(i)).len() as u64)
            .sum(),
    };
    let (stamps_ref, held_ref) = (&stamps, &held);
    let kernel = |_: &mut (), index: usize| {
        let core = grid.core(grid.id(index));
        if held_ref[index] {
            return Ok((index, core, None));
        }
        // Cells and seam verdicts as in the run that kept the classes: the same classes.
        let verdicts = table.verdicts(index);
        if let Some(kept) = scratch
            .kept_classes(index, verdicts)
            .filter(|c| c.classes.len() == core.len())
        {
            return Ok((index, core, Some(kept)));
        }
        let fp = scratch.get(index)?;
        let done = second_pass(&fp, index, table, params, cell);
        scratch.keep_classes(index, verdicts, &done)?;
        Ok((index, core, Some(done)))
    };
    let mut class_stamps = vec![None; grid.len()];
    let mut tiles_held = 0;
    let secs = drive_tiles(
        cfg.threads,
        progress,
        tiles,
        false,
        &|| Ok(()),
        &kernel,
        &mut |(index, core, done): (usize, Rect, Option<Classified>)| {
            let tile_counts = match done {
                Some(done) => {
                    writer.write(core, &done.classes)?;
                    done.counts
                }
                None => {
                    let stamp = stamps_ref[index].unwrap_or_default();
                    let tile = writer.holding(index, stamp).cloned().ok_or_else(|| {
                        Error::Internal(format!("tile {index} is no longer held"))
                    })?;
                    writer.pass_over(index, core, &tile)?;
                    tiles_held += 1;
                    tile.counts
                }
            };
            for (total, n) in counts.iter_mut().zip(tile_counts) {
                *total += n;
            }
            class_stamps[index] = stamps_ref[index].map(|s| (s, tile_counts));
            Ok(())
        },
    )?;
    Ok(Pass2 {
        counts,
        seconds: secs,
        class_stamps,
        tiles_held,
    })
}

/// What [`pass2`] returns.
pub struct Pass2 {
    /// Pixels per class over the tiles.
    pub counts: [u64; class::COUNT],
    pub seconds: f64,
    /// Per tile (by index), the stamp and counts of its classes ([`RunStats::class_stamps`]).
    pub class_stamps: Vec<Option<(u64, [u64; class::COUNT])>>,
    /// Tiles the writer held, passed over.
    pub tiles_held: u64,
}

/// Reads a window into a spare buffer when there is one, but for the pieces of its ring on
/// `sides` ([`Scratch::rim_sides`]: the kernel fills those from the neighbours' rims, and
/// reading them would decode the neighbours' blocks).
fn read_window<T: Sample, R: Reader>(
    reader: &mut R,
    window: &Window,
    sides: u8,
    spare: &Receiver<Vec<T>>,
) -> Result<Vec<T>> {
    let (pw, ph) = window.padded_size();
    let mut buf = spare.try_recv().unwrap_or_default();
    buf.resize(pw * ph, T::NAN);
    window.fill_outside(&mut buf, T::NAN);
    if sides == 0 {
        reader.read(window, &mut buf)?;
        return Ok(buf);
    }
    reader.read_core(window, &mut buf)?;
    for d in (0..rim::DIRS.len()).filter(|d| sides & 1 << d == 0) {
        if let Some(piece) = window.ring_piece(d) {
            reader.read_part(window, piece, &mut buf)?;
        }
    }
    Ok(buf)
}
