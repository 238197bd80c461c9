//! `--zones` on the driver: the first kernel ([`zones::zone_tile`]) gives each tile's zone
//! statistics, the stitcher joins the parts of zones crossing seams, and the second kernel
//! ([`zones::zone_ids`]) writes every pixel's zone id. Both run on every thread.
//!
//! Ids are numbered in a fixed order whatever the thread count: interior zones tile by tile in
//! grid order, then zones crossing seams in the stitcher's node order. The first pass therefore
//! delivers its tiles to the sink in grid order (the driver's reorder buffer holds only zone
//! records, not pixels).

use std::collections::HashMap;
use std::sync::Mutex;

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::stitch::Stitcher;
use crate::algo::zones::{self, ZoneStats, ZoneTile};
use crate::engine::config::Threads;
use crate::engine::driver::{drive_tiles, Progress};
use crate::engine::progress::Mode;
use crate::engine::ClassSource;
use crate::error::Result;

/// What a worker of the first zones pass reads: the classes and the slope of a tile's core.
pub trait ZoneSource: ClassSource {
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>>;
}

impl<Z: ZoneSource> ZoneSource for std::sync::MutexGuard<'_, Z> {
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>> {
        (**self).slope(id)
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
pub struct ZoneRun<'a, Z, C> {
    pub grid: TileGrid,
    pub cell: CellSize,
    pub threads: Threads,
    pub mode: Mode,
    /// A first-pass worker's source (classes and slope).
    pub open_zones: &'a (dyn Fn() -> Result<Z> + Sync),
    /// A second-pass worker's source (classes only).
    pub open_classes: &'a (dyn Fn() -> Result<C> + Sync),
}

/// The zones pass, in bounded memory but for one record per component crossing a seam: every
/// zone gets an id (1, 2, …) and its statistics go to `emit` once final; then `write_ids`
/// receives, tile by tile, each pixel's zone id (0 off the zones). Returns the zone count.
pub fn zone_pass<Z: ZoneSource, C: ClassSource>(
    run: &ZoneRun<'_, Z, C>,
    emit: &mut dyn FnMut(u32, &ZoneStats) -> Result<()>,
    write_ids: &mut dyn FnMut(Rect, &[u32]) -> Result<()>,
) -> Result<u32> {
    let (grid, cell) = (run.grid, run.cell);
    let all: Vec<usize> = (0..grid.len()).collect();
    let mut stitcher = Stitcher::new(grid, Connectivity::Eight, None);
    let mut seam_parts: Vec<ZoneStats> = Vec::new();
    // Per tile: the first id of its interior zones, and the first node of its seam labels.
    let mut first_interior = vec![0u32; grid.len()];
    let mut first_node = vec![0usize; grid.len()];
    let mut next_id = 1u32;
    let stats = |src: &mut Z, index: usize| {
        let id = grid.id(index);
        let core = grid.core(id);
        let labels = zones::landing_labels(&src.read_classes(core)?, core);
        // The slope is read only for tiles with zones.
        let slopes = if labels.count() > 0 {
            src.slope(id)?
        } else {
            Vec::new()
        };
        zones::zone_tile(&grid, id, cell, &labels, &slopes, &mut |r| {
            src.read_classes(r)
        })
    };
    let progress = |name| Progress {
        mode: run.mode,
        name,
        total: 0,
    };
    drive_tiles(
        run.threads,
        progress("zones"),
        &all,
        true,
        run.open_zones,
        &stats,
        &mut |t: ZoneTile| {
            let index = grid.index(t.seams.id);
            first_interior[index] = next_id;
            first_node[index] = seam_parts.len();
            for z in &t.interior {
                emit(next_id, z)?;
                next_id += 1;
            }
            seam_parts.extend(t.seam_parts);
            stitcher.add(t.seams);
            Ok(())
        },
    )?;
    // Zones crossing seams: merge their parts, then give each an id, in node order.
    let roots = stitcher.into_roots();
    let mut merged: HashMap<u32, ZoneStats> = HashMap::new();
    for (node, part) in seam_parts.iter().enumerate() {
        merged
            .entry(roots[node])
            .and_modify(|z| z.merge(part))
            .or_insert(*part);
    }
    let mut root_ids: HashMap<u32, u32> = HashMap::new();
    for &root in &roots {
        if let std::collections::hash_map::Entry::Vacant(e) = root_ids.entry(root) {
            e.insert(next_id);
            emit(next_id, &merged[&root])?;
            next_id += 1;
        }
    }
    drop(merged);
    // Ids per pixel, tile by tile, from the same labels.
    let (roots, root_ids, first_interior, first_node) =
        (&roots, &root_ids, &first_interior, &first_node);
    let ids = |src: &mut C, index: usize| {
        let core = grid.core(grid.id(index));
        let classes = src.read_classes(core)?;
        let seam_id = |k: u32| root_ids[&roots[first_node[index] + k as usize - 1]];
        Ok((
            core,
            zones::zone_ids(&classes, core, first_interior[index], &seam_id),
        ))
    };
    drive_tiles(
        run.threads,
        progress("zone ids"),
        &all,
        false,
        run.open_classes,
        &ids,
        &mut |(core, ids)| write_ids(core, &ids),
    )?;
    Ok(next_id - 1)
}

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
            threads: Threads::ONE,
            mode: Mode::Quiet,
            open_zones: &open,
            open_classes: &open,
        },
        &mut |_, z| {
            zones.insert(z.first, *z);
            Ok(())
        },
        &mut |_, _| Ok(()),
    )?;
    Ok(zones)
}
