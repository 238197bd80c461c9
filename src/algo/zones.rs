//! Landing zones as features (`detect --zones`): per zone — a connected component (at
//! `--connectivity`) of landing pixels in the final map, across tile seams — its area,
//! centroid, slope statistics, inscribed radius, touchdown point (the centre of the largest
//! disc of landing pixels) and outline (`outline`).
//!
//! The inscribed radius is the largest distance from a zone pixel's centre to the nearest
//! non-landing pixel centre (raster edge and nodata are obstacles), computed exactly per tile
//! from a window around it (see `zone_maxima`). Statistics and outlines of zones crossing
//! seams are merged through the stitcher's union-find. Zones are keyed by their first pixel
//! in a row-major scan.
//!
//! The per-tile kernel is [`zone_tile`]; `engine::zones` runs it on the driver and joins zones
//! across seams.

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::label::{label, perimeter, Labels};
use crate::algo::mask::class;
use crate::algo::outline::{polygons, simple_rings, trace_tile, Outline, Polygon};
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::radius::{window_of, window_zone_maxima};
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
    /// The sum of its pixels' slopes in fixed point ([`slope_fixed`]): integer sums do not
    /// depend on how the zone is cut into parts, nor on the order the parts join in, so the
    /// mean slope is the same for every tile size, thread count and rerun.
    pub slope_sum: i128,
    pub slope_max: f64,
    /// Largest squared distance (m²) to an obstacle, and where (`(row, col)`; ties: first).
    pub max_d2: f64,
    pub touchdown: (u32, u32),
    /// The pixels' bounding box, `[row_min, col_min, row_max, col_max]` (inclusive): the
    /// polygon's envelope without its vertices (a zone kept in the published file is not
    /// rebuilt, but the layer's extent covers it).
    pub bbox: [u32; 4],
}

impl ZoneStats {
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
        let (a, b) = (self.bbox, o.bbox);
        self.bbox = [
            a[0].min(b[0]),
            a[1].min(b[1]),
            a[2].max(b[2]),
            a[3].max(b[3]),
        ];
    }
    pub fn inscribed_radius_m(&self) -> f64 {
        self.max_d2.sqrt()
    }
    pub fn mean_slope_deg(&self) -> f64 {
        self.slope_sum as f64 / SLOPE_SCALE / self.pixels as f64
    }
}

/// Units of a degree in a fixed-point slope sum: 2⁴⁰, so one pixel's slope loses at most
/// 9.1 × 10⁻¹³ degrees, one slope of 90° (9.9 × 10¹³ units) fits an `i64`, and 1.3 × 10¹¹ of
/// them (England at 1 m) sum to 1.3 × 10²⁵, far inside an `i128`.
pub const SLOPE_SCALE: f64 = (1u64 << 40) as f64;

/// A slope in degrees as a term of a fixed-point slope sum ([`ZoneStats::slope_sum`]), rounded
/// toward zero (through `i64`: one instruction, where a float-to-`i128` conversion is a call).
#[inline]
pub fn slope_fixed(degrees: f64) -> i128 {
    i128::from((degrees * SLOPE_SCALE) as i64)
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

/// Each zone's largest squared distance to an obstacle and the first core pixel (row-major
/// index) where it is reached, for the zones `labels` of `core`; exact up to [`radius_cap_m`]
/// and that bound beyond. A window's maximum is exact when it is shorter than what the halo
/// guarantees (`window_zone_maxima`); until every one is, the halo doubles, up to the whole
/// raster or [`MAX_HALO`]. `hint` is the halo to try first (the one the worker's previous
/// tile needed: neighbours need similar ones, and most tiles then take one window instead of
/// several); it is set to the halo that sufficed. The maxima do not depend on it.
fn zone_maxima(
    grid: &TileGrid,
    core: Rect,
    cell: CellSize,
    labels: &Labels,
    hint: &mut usize,
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<Vec<(f64, usize)>> {
    let min_cell = cell.dx().min(cell.dy());
    let cap = radius_cap_m(cell).powi(2);
    let mut halo = (*hint).clamp(FIRST_HALO, MAX_HALO);
    loop {
        let (lab, n) = (&labels.labels[..], labels.count());
        let maxima = window_zone_maxima(grid, core, halo, cell, lab, n, cap, read)?;
        let whole = core.x <= halo
            && core.y <= halo
            && core.x + core.w + halo >= grid.width()
            && core.y + core.h + halo >= grid.height();
        let limit = ((halo + 1) as f64 * min_cell).powi(2);
        // At MAX_HALO the limit is the cap: a maximum at the cap is at least the cap.
        if whole || halo >= MAX_HALO || maxima.iter().all(|&(d, _)| d < limit) {
            *hint = halo;
            return Ok(maxima);
        }
        halo = (halo * 2).min(MAX_HALO);
    }
}

/// A part of a zone that crosses the tile's edges: its statistics and its outline so far (its
/// closed rings already simple: `outline::simple_rings`).
#[derive(Debug, Clone, PartialEq)]
pub struct ZonePart {
    pub stats: ZoneStats,
    pub outline: Outline,
}

/// What the zones kernel finds in one tile: its interior zones, complete (statistics and
/// polygons, in label order), the parts of zones that touch its edges (in seam-label order),
/// and the seams the stitcher joins those parts by.
#[derive(Debug, Clone, PartialEq)]
pub struct ZoneTile {
    pub interior: Vec<(ZoneStats, Vec<Polygon>)>,
    pub seam_parts: Vec<ZonePart>,
    pub seams: Seams,
}

/// The zone mask (landing pixels) of `core` and a one-pixel halo, false outside the raster:
/// `(core.w + 2) × (core.h + 2)`.
pub fn padded_landing(
    grid: &TileGrid,
    core: Rect,
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<Vec<bool>> {
    let (x0, y0) = (core.x.saturating_sub(1), core.y.saturating_sub(1));
    let win = Rect {
        x: x0,
        y: y0,
        w: (core.x + core.w + 1).min(grid.width()) - x0,
        h: (core.y + core.h + 1).min(grid.height()) - y0,
    };
    let classes = read(win)?;
    let pw = core.w + 2;
    let mut padded = vec![false; pw * (core.h + 2)];
    let (ox, oy) = (x0 + 1 - core.x, y0 + 1 - core.y);
    for y in 0..win.h {
        for x in 0..win.w {
            padded[(y + oy) * pw + x + ox] = classes[y * win.w + x] == class::LANDING;
        }
    }
    Ok(padded)
}

/// The core of a padded mask.
fn core_of(padded: &[bool], core: Rect) -> Vec<bool> {
    let (pw, ph) = (core.w + 2, core.h + 2);
    let whole = Rect {
        x: 0,
        y: 0,
        w: pw,
        h: ph,
    };
    whole.cut(padded, Rect { x: 1, y: 1, ..core })
}

/// What the zones kernel reads: classes of any window, and the slope of a tile's core.
pub trait ZoneInput {
    fn classes(&mut self, rect: Rect) -> crate::Result<Vec<u8>>;
    fn slope(&mut self, id: TileId) -> crate::Result<Vec<f64>>;
    /// The slope as pass 1 kept it, per pass-1 label, when the source has it (then
    /// [`ZoneInput::slope`] is not called).
    fn label_slopes(&mut self, id: TileId) -> crate::Result<Option<LabelSlopes>> {
        let _ = id;
        Ok(None)
    }
}

/// Pass 1's components of a tile's core with their slope sums and maxima, sorted by first
/// pixel (`algo::tile::FirstPass::zone_slopes`). In strict order each zone's part in a tile is
/// one pass-1 component, pixel for pixel, so these give the zones' slope statistics exactly as
/// the pixel-by-pixel sums would; a part is found by its first pixel and checked by its size.
pub type LabelSlopes = Vec<crate::algo::tile::ZoneSlope>;

/// Each label's statistics in `core`: pixel count, first pixel, centroid sums and slope sums
/// (row-major order, as merging pixel by pixel would add them; `slopes` empty: zero, to be
/// filled from pass 1), and its largest distance from `maxima`.
fn part_stats(
    labels: &Labels,
    core: Rect,
    slopes: &[f64],
    maxima: &[(f64, usize)],
) -> Vec<ZoneStats> {
    /// A label's sums in integers, row and column within the core: the same values as the
    /// float sums they become (every partial sum is below 2⁵³), without a float add, a
    /// division or a slope of zero per pixel.
    #[derive(Clone, Copy)]
    struct Sums {
        first: usize,
        pixels: u64,
        cols: u64,
        rows: u64,
        slope_sum: i128,
        slope_max: f64,
        /// Columns within the core: smallest and largest; rows: the last (the first is
        /// the first pixel's).
        col_min: usize,
        col_max: usize,
        row_max: usize,
    }
    let w = core.w;
    let none = Sums {
        first: 0,
        pixels: 0,
        cols: 0,
        rows: 0,
        slope_sum: 0,
        slope_max: f64::NEG_INFINITY,
        col_min: usize::MAX,
        col_max: 0,
        row_max: 0,
    };
    let mut sums = vec![none; labels.count()];
    for (r, row) in labels.labels.chunks_exact(w).enumerate() {
        for (c, &l) in row.iter().enumerate() {
            if l == 0 {
                continue;
            }
            let s = &mut sums[l as usize - 1];
            if s.pixels == 0 {
                s.first = r * w + c;
            }
            s.pixels += 1;
            s.cols += c as u64;
            s.rows += r as u64;
            s.col_min = s.col_min.min(c);
            s.col_max = s.col_max.max(c);
            s.row_max = r;
            if !slopes.is_empty() {
                // (A pixel past the slopes given has slope 0, as it always had.)
                let v = slopes.get(r * w + c).copied().unwrap_or(0.0);
                s.slope_sum += slope_fixed(v);
                s.slope_max = s.slope_max.max(v);
            }
        }
    }
    let at = |i: usize| ((core.y + i / w) as u32, (core.x + i % w) as u32);
    sums.into_iter()
        .zip(maxima)
        .map(|(s, &(d2, best))| {
            assert!(s.pixels > 0, "every label has pixels");
            ZoneStats {
                first: at(s.first),
                pixels: s.pixels,
                sum_col: (s.pixels * core.x as u64 + s.cols) as f64,
                sum_row: (s.pixels * core.y as u64 + s.rows) as f64,
                slope_sum: s.slope_sum,
                // No slopes here: zero, to be filled from pass 1.
                slope_max: if slopes.is_empty() { 0.0 } else { s.slope_max },
                max_d2: d2,
                touchdown: at(best),
                bbox: [
                    (core.y + s.first / w) as u32,
                    (core.x + s.col_min) as u32,
                    (core.y + s.row_max) as u32,
                    (core.x + s.col_max) as u32,
                ],
            }
        })
        .collect()
}

/// The zones kernel: the statistics and outlines of tile `id`'s zones (components of landing
/// pixels at `conn`), from its classes with the halo the exact distances need and the slope
/// of its core (read only when the tile has a zone). `halo_hint` is the worker's: the halo its
/// previous tile needed (see `zone_maxima`).
pub fn zone_tile(
    grid: &TileGrid,
    id: TileId,
    cell: CellSize,
    conn: Connectivity,
    src: &mut dyn ZoneInput,
    halo_hint: &mut usize,
) -> crate::Result<ZoneTile> {
    let core = grid.core(id);
    // The window of the halo to try first is read once: the mask and the first try of the
    // distances are cut from it.
    let first = window_of(grid, core, (*halo_hint).clamp(FIRST_HALO, MAX_HALO));
    let kept = (first, src.classes(first)?);
    let read = &mut |r: Rect| match kept.0.contains(r) {
        true => Ok(kept.0.cut(&kept.1, r)),
        false => src.classes(r),
    };
    let padded = padded_landing(grid, core, read)?;
    let labels = label(&core_of(&padded, core), core.w, core.h, conn);
    let (perim, seam_of) = perimeter(&labels);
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
    let maxima = zone_maxima(grid, core, cell, &labels, halo_hint, read)?;
    let kept = src.label_slopes(id)?;
    let slopes = match kept {
        Some(_) => Vec::new(),
        None => src.slope(id)?,
    };
    let mut parts = part_stats(&labels, core, &slopes, &maxima);
    if let Some(k) = &kept {
        for part in parts.iter_mut() {
            let i = (part.first.0 as usize - core.y) * core.w + (part.first.1 as usize - core.x);
            // The same pixels, or the kept slopes do not describe this zone.
            let kept = k
                .binary_search_by_key(&(i as u64), |z| u64::from(z.first))
                .ok()
                .map(|j| k[j])
                .filter(|z| u64::from(z.pixels) == part.pixels);
            let Some(crate::algo::tile::ZoneSlope { sum, max, .. }) = kept else {
                return Err(crate::Error::Internal(format!(
                    "tile {id:?}: the zone at row {}, column {} is not a component of pass 1",
                    part.first.0, part.first.1
                )));
            };
            (part.slope_sum, part.slope_max) = (sum, max);
        }
    }
    let outlines = trace_tile(&padded, core, &labels);
    let mut interior = Vec::new();
    let mut seam_parts = vec![None; n_seam];
    for (l, (stats, outline)) in parts.into_iter().zip(outlines).enumerate() {
        match seam_of[l + 1] {
            0 => interior.push((stats, polygons(outline.rings))),
            k => {
                let outline = Outline {
                    rings: simple_rings(outline.rings),
                    chains: outline.chains,
                };
                seam_parts[k as usize - 1] = Some(ZonePart { stats, outline });
            }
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
