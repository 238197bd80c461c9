//! Landing zones as features (`detect --zones`): per zone — an 8-connected component of
//! landing pixels in the final map, across tile seams — its area, centroid, slope statistics,
//! inscribed radius and touchdown point (the centre of the largest disc of landing pixels).
//!
//! The inscribed radius is the largest distance from a zone pixel's centre to the nearest
//! non-landing pixel centre (raster edge and nodata are obstacles), computed exactly per tile:
//! the tile is read with a halo, and the halo is doubled until every distance found is shorter
//! than the halo, so no obstacle outside it could be nearer. Statistics of zones crossing seams
//! are merged through the stitcher's union-find. Zones are keyed by their first pixel in a
//! row-major scan, which is also the top-left corner of their polygon's topmost row.

use std::collections::HashMap;

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::label::{label, perimeter};
use crate::algo::mask::class;
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::radius::window_distances;
use crate::algo::stitch::Stitcher;
use crate::algo::tile::Seams;

/// What is known of one zone (or part of one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoneStats {
    /// First pixel in row-major order: `(row, col)`.
    pub first: (u32, u32),
    pub pixels: u64,
    /// Sums of pixel-centre column and row indices (for the centroid).
    pub sum_col: f64,
    pub sum_row: f64,
    pub slope_sum: f64,
    pub slope_max: f64,
    /// Largest squared distance (m²) to an obstacle, and where (`(row, col)`; ties: first).
    pub max_d2: f64,
    pub touchdown: (u32, u32),
}

impl ZoneStats {
    fn pixel(row: u32, col: u32, slope: f64, d2: f64) -> ZoneStats {
        ZoneStats {
            first: (row, col),
            pixels: 1,
            sum_col: col as f64,
            sum_row: row as f64,
            slope_sum: slope,
            slope_max: slope,
            max_d2: d2,
            touchdown: (row, col),
        }
    }
    /// Merges another part of the same zone (commutative, so seams may join in any order).
    pub fn merge(&mut self, o: &ZoneStats) {
        self.first = self.first.min(o.first);
        self.pixels += o.pixels;
        self.sum_col += o.sum_col;
        self.sum_row += o.sum_row;
        self.slope_sum += o.slope_sum;
        self.slope_max = self.slope_max.max(o.slope_max);
        if o.max_d2 > self.max_d2 || (o.max_d2 == self.max_d2 && o.touchdown < self.touchdown) {
            self.max_d2 = o.max_d2;
            self.touchdown = o.touchdown;
        }
    }
    pub fn inscribed_radius_m(&self) -> f64 {
        self.max_d2.sqrt()
    }
    pub fn mean_slope_deg(&self) -> f64 {
        self.slope_sum / self.pixels as f64
    }
}

/// First halo tried, in pixels.
const FIRST_HALO: usize = 16;

/// Exact squared distances to the nearest obstacle for the core pixels of `core`: the halo
/// doubles until every distance is shorter than what the halo guarantees (or the window is the
/// whole raster).
fn core_distances(
    grid: &TileGrid,
    core: Rect,
    cell: CellSize,
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<Vec<f64>> {
    let min_cell = cell.dx().min(cell.dy());
    let mut halo = FIRST_HALO;
    loop {
        let d2 = window_distances(grid, core, halo, cell, read)?;
        let whole = core.x <= halo
            && core.y <= halo
            && core.x + core.w + halo >= grid.width()
            && core.y + core.h + halo >= grid.height();
        let limit = ((halo + 1) as f64 * min_cell).powi(2);
        if whole || d2.iter().all(|&d| d.is_infinite() || d < limit) {
            return Ok(d2);
        }
        halo *= 2;
    }
}

/// Statistics of every zone, keyed by first pixel (see [`zone_pass`]; for tests and small
/// rasters).
pub fn zone_stats(
    grid: TileGrid,
    cell: CellSize,
    read: impl FnMut(Rect) -> crate::Result<Vec<u8>>,
    slope: impl FnMut(TileId) -> crate::Result<Vec<f64>>,
) -> crate::Result<HashMap<(u32, u32), ZoneStats>> {
    let mut zones = HashMap::new();
    zone_pass(
        grid,
        cell,
        read,
        slope,
        |_, z| {
            zones.insert(z.first, *z);
            Ok(())
        },
        |_, _| Ok(()),
    )?;
    Ok(zones)
}

/// The zones pass, in bounded memory but for one record per component crossing a seam: every
/// zone gets an id (1, 2, …) and its statistics go to `emit` once final; then `write_ids`
/// receives, tile by tile, each pixel's zone id (0 off the zones).
pub fn zone_pass(
    grid: TileGrid,
    cell: CellSize,
    mut read: impl FnMut(Rect) -> crate::Result<Vec<u8>>,
    mut slope: impl FnMut(TileId) -> crate::Result<Vec<f64>>,
    mut emit: impl FnMut(u32, &ZoneStats) -> crate::Result<()>,
    mut write_ids: impl FnMut(Rect, &[u32]) -> crate::Result<()>,
) -> crate::Result<u32> {
    let mut stitcher = Stitcher::new(grid, Connectivity::Eight, None);
    let mut seam_parts: Vec<ZoneStats> = Vec::new();
    // Per tile: the first id of its interior zones, and the first node of its seam labels.
    let mut first_interior = vec![0u32; grid.len()];
    let mut first_node = vec![0usize; grid.len()];
    let mut next_id = 1u32;
    let landing_labels = |classes: &[u8], core: Rect| {
        let mask: Vec<bool> = classes.iter().map(|&c| c == class::LANDING).collect();
        label(&mask, core.w, core.h, Connectivity::Eight)
    };
    for id in grid.tiles() {
        let index = grid.index(id);
        let core = grid.core(id);
        let labels = landing_labels(&read(core)?, core);
        first_interior[index] = next_id;
        first_node[index] = seam_parts.len();
        if labels.count() == 0 {
            stitcher.add(Seams {
                id,
                perimeter: perimeter(&labels).0,
                sizes: vec![],
                clear: vec![],
            });
            continue;
        }
        let d2 = core_distances(&grid, core, cell, &mut read)?;
        let slopes = slope(id)?;
        let mut parts: Vec<Option<ZoneStats>> = vec![None; labels.count()];
        for (i, &l) in labels.labels.iter().enumerate() {
            if l == 0 {
                continue;
            }
            let (row, col) = ((core.y + i / core.w) as u32, (core.x + i % core.w) as u32);
            let px = ZoneStats::pixel(row, col, slopes[i], d2[i]);
            match &mut parts[l as usize - 1] {
                Some(z) => z.merge(&px),
                slot => *slot = Some(px),
            }
        }
        let (perim, seam_of) = perimeter(&labels);
        let n_seam = perim.count as usize;
        let mut seam_stats = vec![None; n_seam];
        for (l, part) in parts.into_iter().enumerate() {
            let part = part.expect("every label has pixels");
            match seam_of[l + 1] {
                0 => {
                    emit(next_id, &part)?;
                    next_id += 1;
                }
                k => seam_stats[k as usize - 1] = Some(part),
            }
        }
        seam_parts.extend(
            seam_stats
                .into_iter()
                .map(|s| s.expect("every seam label has pixels")),
        );
        stitcher.add(Seams {
            id,
            perimeter: perim,
            sizes: vec![0; n_seam],
            clear: vec![0; n_seam],
        });
    }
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
    for id in grid.tiles() {
        let index = grid.index(id);
        let core = grid.core(id);
        let labels = landing_labels(&read(core)?, core);
        let (_, seam_of) = perimeter(&labels);
        let mut interior = first_interior[index];
        let ids_of: Vec<u32> = std::iter::once(0)
            .chain((1..=labels.count()).map(|l| match seam_of[l] {
                0 => {
                    interior += 1;
                    interior - 1
                }
                k => root_ids[&roots[first_node[index] + k as usize - 1]],
            }))
            .collect();
        let ids: Vec<u32> = labels.labels.iter().map(|&l| ids_of[l as usize]).collect();
        write_ids(core, &ids)?;
    }
    Ok(next_id - 1)
}
