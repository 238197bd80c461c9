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
//!
//! The per-tile kernels are [`zone_tile`] and [`zone_ids`]; `engine::zones` runs them on the
//! driver and joins zones across seams.

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::label::{label, perimeter, Labels};
use crate::algo::mask::class;
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::radius::window_distances;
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

/// The largest halo the zones pass reads (pixels). Beyond it a distance is known only to be at
/// least `(MAX_HALO + 1)` cells, and is reported as that bound: memory stays bounded on a
/// huge flat field (whose window would otherwise grow to the whole raster), and the value is
/// the same for every tile size.
pub const MAX_HALO: usize = 512;

/// The inscribed radius (m) up to which zones' radii are exact; larger ones are reported as
/// this (see [`MAX_HALO`]).
pub fn radius_cap_m(cell: CellSize) -> f64 {
    (MAX_HALO + 1) as f64 * cell.dx().min(cell.dy())
}

/// Squared distances to the nearest obstacle for the core pixels of `core`, exact up to
/// [`radius_cap_m`] and that bound beyond: the halo doubles from 16 pixels until every
/// distance is shorter than what the halo guarantees, the window is the whole raster, or the
/// halo reaches [`MAX_HALO`].
fn core_distances(
    grid: &TileGrid,
    core: Rect,
    cell: CellSize,
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<Vec<f64>> {
    let min_cell = cell.dx().min(cell.dy());
    let cap = radius_cap_m(cell).powi(2);
    let mut halo = FIRST_HALO;
    loop {
        let mut d2 = window_distances(grid, core, halo, cell, read)?;
        let whole = core.x <= halo
            && core.y <= halo
            && core.x + core.w + halo >= grid.width()
            && core.y + core.h + halo >= grid.height();
        let limit = ((halo + 1) as f64 * min_cell).powi(2);
        if whole || halo >= MAX_HALO || d2.iter().all(|&d| d.is_infinite() || d < limit) {
            // min(exact, cap): a distance at or past the window's guarantee is at least the
            // cap when the halo is MAX_HALO, and exact otherwise.
            d2.iter_mut().for_each(|d| *d = d.min(cap));
            return Ok(d2);
        }
        halo = (halo * 2).min(MAX_HALO);
    }
}

/// What the first zones kernel finds in one tile: the statistics of its interior zones (in
/// label order) and of the parts of zones that touch its edges (in seam-label order), and the
/// seams the stitcher joins those parts by.
#[derive(Debug, Clone)]
pub struct ZoneTile {
    pub interior: Vec<ZoneStats>,
    pub seam_parts: Vec<ZoneStats>,
    pub seams: Seams,
}

/// The landing components of one tile's classes (8-connected).
pub fn landing_labels(classes: &[u8], core: Rect) -> Labels {
    let mask: Vec<bool> = classes.iter().map(|&c| c == class::LANDING).collect();
    label(&mask, core.w, core.h, Connectivity::Eight)
}

/// First zones kernel: the statistics of tile `id`'s zones, from the landing components of
/// its core (`labels`, see [`landing_labels`]), the slope of its core (`slopes`; unused, and may
/// be empty, when there is no zone) and its classes with the halo the exact distances need
/// (`read`).
pub fn zone_tile(
    grid: &TileGrid,
    id: TileId,
    cell: CellSize,
    labels: &Labels,
    slopes: &[f64],
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<ZoneTile> {
    let core = grid.core(id);
    let (perim, seam_of) = perimeter(labels);
    let n_seam = perim.count as usize;
    let seams = Seams {
        id,
        perimeter: perim,
        sizes: vec![0; n_seam],
        clear: vec![0; n_seam],
    };
    if labels.count() == 0 {
        return Ok(ZoneTile {
            interior: vec![],
            seam_parts: vec![],
            seams,
        });
    }
    let d2 = core_distances(grid, core, cell, read)?;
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
    let mut interior = Vec::new();
    let mut seam_parts = vec![None; n_seam];
    for (l, part) in parts.into_iter().enumerate() {
        let part = part.expect("every label has pixels");
        match seam_of[l + 1] {
            0 => interior.push(part),
            k => seam_parts[k as usize - 1] = Some(part),
        }
    }
    let seam_parts = seam_parts
        .into_iter()
        .map(|s| s.expect("every seam label has pixels"))
        .collect();
    Ok(ZoneTile {
        interior,
        seam_parts,
        seams,
    })
}

/// Second zones kernel: each core pixel's zone id (0 off the zones). Interior zones of the tile
/// are numbered from `first_interior` in label order; a seam label `k` (1-based) has the id
/// `seam_id(k)`.
pub fn zone_ids(
    classes: &[u8],
    core: Rect,
    first_interior: u32,
    seam_id: &dyn Fn(u32) -> u32,
) -> Vec<u32> {
    let labels = landing_labels(classes, core);
    let (_, seam_of) = perimeter(&labels);
    let mut interior = first_interior;
    let ids_of: Vec<u32> = std::iter::once(0)
        .chain((1..=labels.count()).map(|l| match seam_of[l] {
            0 => {
                interior += 1;
                interior - 1
            }
            k => seam_id(k),
        }))
        .collect();
    labels.labels.iter().map(|&l| ids_of[l as usize]).collect()
}
