//! `--min-radius` on the driver: the first kernel ([`radius::disc_tile`]) finds each tile's
//! landing components and which hold a disc, the stitcher joins them across seams, the second
//! kernel ([`radius::apply_tile`]) rewrites the tiles. Both run on every thread, each worker
//! reading the class raster through its own [`ClassSource`].

use std::sync::Mutex;

use crate::algo::grid::{Rect, TileGrid};
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::radius::{self, DiscTile};
use crate::algo::stitch::Stitcher;
use crate::engine::config::Threads;
use crate::engine::driver::{drive_tiles, Progress};
use crate::engine::progress::Mode;
use crate::engine::ClassSource;
use crate::error::Result;

/// Where the radius filter runs and what each worker reads.
pub struct RadiusRun<'a, W> {
    pub grid: TileGrid,
    pub cell: CellSize,
    /// The connectivity of zones (`--connectivity`).
    pub connectivity: Connectivity,
    pub min_radius_m: f64,
    pub threads: Threads,
    pub mode: Mode,
    /// A worker's class reader.
    pub open: &'a (dyn Fn() -> Result<W> + Sync),
}

/// Applies the radius filter to a class map read through the workers' sources (`open` gives
/// each worker one) and written through `write` on this thread. Returns the number of zones
/// kept, and of zones lying inside one tile that were removed (zones crossing seams are counted
/// only when kept).
pub fn filter_on<W: ClassSource>(
    run: &RadiusRun<'_, W>,
    write: &mut dyn FnMut(Rect, &[u8]) -> Result<()>,
) -> Result<(u64, u64)> {
    let (grid, cell, conn, min_radius_m) = (run.grid, run.cell, run.connectivity, run.min_radius_m);
    let (threads, mode, open) = (run.threads, run.mode, run.open);
    let all: Vec<usize> = (0..grid.len()).collect();
    let mut stitcher = Stitcher::new(grid, conn, None);
    let mut local: Vec<Vec<bool>> = vec![Vec::new(); grid.len()];
    let (mut kept, mut removed) = (0u64, 0u64);
    let discs = |src: &mut W, index: usize| {
        radius::disc_tile(&grid, grid.id(index), cell, conn, min_radius_m, &mut |r| {
            src.read_classes(r)
        })
    };
    let progress = |name| Progress {
        mode,
        name,
        total: 0,
        pixels: (grid.width() * grid.height()) as u64,
    };
    drive_tiles(
        threads,
        progress("radius"),
        &all,
        false,
        open,
        &discs,
        &mut |t: DiscTile| {
            kept += t.kept;
            removed += t.removed;
            local[grid.index(t.seams.id)] = t.pass;
            stitcher.add(t.seams);
            Ok(())
        },
    )?;
    // Seam components: kept when any part holds a disc; counted once, at their root.
    let table = stitcher.finish_by(|_, discs| (discs > 0, true));
    let (table, local) = (&table, &local);
    let apply = |src: &mut W, index: usize| {
        let core = grid.core(grid.id(index));
        let mut classes = src.read_classes(core)?;
        radius::apply_tile(&mut classes, core, conn, index, &local[index], table);
        Ok((core, classes))
    };
    drive_tiles(
        threads,
        progress("radius 2"),
        &all,
        false,
        open,
        &apply,
        &mut |(core, classes)| write(core, &classes),
    )?;
    Ok((kept + table.zones, removed))
}

/// [`filter_on`] with one reader on one thread, 8-connected zones (tests, small rasters).
pub fn filter(
    grid: TileGrid,
    cell: CellSize,
    min_radius_m: f64,
    read: impl FnMut(Rect) -> Result<Vec<u8>> + Send,
    mut write: impl FnMut(Rect, &[u8]) -> Result<()>,
) -> Result<(u64, u64)> {
    let read = Mutex::new(read);
    let open = || Ok(read.lock().unwrap_or_else(|p| p.into_inner()));
    filter_on(
        &RadiusRun {
            grid,
            cell,
            connectivity: Connectivity::Eight,
            min_radius_m,
            threads: Threads::ONE,
            mode: Mode::Quiet,
            open: &open,
        },
        &mut write,
    )
}
