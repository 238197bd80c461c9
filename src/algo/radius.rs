//! Footprint-aware safety (`--min-radius R`): a landing zone counts only if a disc of radius R
//! of landing pixels fits in it; other zones become class 2.
//!
//! Distances are Euclidean, in metres, from a landing pixel's centre to the nearest centre of a
//! non-landing pixel; the raster edge and nodata are obstacles (pixels outside the raster count
//! as non-landing). A zone (a component of landing pixels in the final map, at `--connectivity`) passes
//! when some pixel has distance ≥ R. Each tile decides "distance ≥ R" exactly on its core plus
//! a halo of `⌈R / cell⌉ + 1` pixels (an obstacle nearer than R always lies in the halo) from
//! each column's nearest obstacle up or down, compared with whole-number thresholds
//! (`core_discs_in`), and a zone's verdict crosses tile seams through the same stitcher as the
//! area filter. The zones' inscribed radii (`window_zone_maxima`) use the same column
//! distances, by branch and bound. The exact distance transform (Felzenszwalb–Huttenlocher,
//! [`distance_sq`]) remains for the exclusion layers' buffers and as the tests' reference.
//!
//! The two per-tile kernels are [`disc_tile`] and [`apply_tile`]; `engine::radius` runs them
//! on the driver.

use crate::algo::grid::{Rect, TileGrid, TileId};
use crate::algo::label::{label_counting, perimeter, ByteMask, Labels};
use crate::algo::mask::class;
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::stitch::SeamTable;
use crate::algo::tile::Seams;

/// Squared distance transform of one line: `f` holds 0 at obstacles and +∞ elsewhere (or the
/// squared distances of a previous pass); `s` is the spacing between samples. Lower envelope
/// of parabolas, O(n).
fn edt_1d(f: &[f64], s: f64, out: &mut [f64], v: &mut Vec<usize>, z: &mut Vec<f64>) {
    let n = f.len();
    v.clear();
    z.clear();
    let s2 = s * s;
    for q in 0..n {
        if f[q].is_infinite() {
            continue;
        }
        loop {
            match v.last() {
                None => {
                    v.push(q);
                    z.push(f64::NEG_INFINITY);
                    break;
                }
                Some(&p) => {
                    let (qf, pf) = (q as f64, p as f64);
                    let x =
                        ((f[q] + s2 * qf * qf) - (f[p] + s2 * pf * pf)) / (2.0 * s2 * (qf - pf));
                    if x <= *z.last().unwrap() {
                        v.pop();
                        z.pop();
                    } else {
                        v.push(q);
                        z.push(x);
                        break;
                    }
                }
            }
        }
    }
    if v.is_empty() {
        out.iter_mut().for_each(|o| *o = f64::INFINITY);
        return;
    }
    let mut k = 0;
    for (i, o) in out.iter_mut().enumerate() {
        while k + 1 < v.len() && z[k + 1] < i as f64 {
            k += 1;
        }
        let d = (i as f64 - v[k] as f64) * s;
        *o = d * d + f[v[k]];
    }
}

/// Squared Euclidean distance (m²) from each cell to the nearest obstacle (`!free`), for a
/// `w × h` grid of `cell`-sized pixels; +∞ when there is no obstacle.
pub fn distance_sq(free: &[bool], w: usize, h: usize, cell: CellSize) -> Vec<f64> {
    let mut d: Vec<f64> = free
        .iter()
        .map(|&f| if f { f64::INFINITY } else { 0.0 })
        .collect();
    let (mut v, mut z) = (Vec::new(), Vec::new());
    let mut col = vec![0.0; h];
    let mut out = vec![0.0; h.max(w)];
    for x in 0..w {
        for y in 0..h {
            col[y] = d[y * w + x];
        }
        edt_1d(&col, cell.dy(), &mut out[..h], &mut v, &mut z);
        for y in 0..h {
            d[y * w + x] = out[y];
        }
    }
    let mut row = vec![0.0; w];
    for y in 0..h {
        row.copy_from_slice(&d[y * w..(y + 1) * w]);
        edt_1d(&row, cell.dx(), &mut out[..w], &mut v, &mut z);
        d[y * w..(y + 1) * w].copy_from_slice(&out[..w]);
    }
    d
}

/// Each zone's largest squared distance (m²) from a pixel centre to the nearest obstacle
/// (non-landing pixel), capped at `cap`, and the first core pixel (row-major index in `core`)
/// where it is reached, for the zones `labels` of `core` (`core.w × core.h`, 0 outside every
/// zone, labels `1..=count`), on a window of `halo` pixels around the core clipped to the
/// raster; the outside of the raster counts as obstacle. Exact for every maximum shorter than
/// `(halo + 1) × the smaller cell side`; longer ones are only known to be at least that.
#[allow(clippy::too_many_arguments)]
pub fn window_zone_maxima(
    grid: &TileGrid,
    core: Rect,
    halo: usize,
    cell: CellSize,
    labels: &[u32],
    count: usize,
    cap: f64,
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<Vec<(f64, usize)>> {
    let win = window_of(grid, core, halo);
    let classes = read(win)?;
    Ok(zone_maxima_in(
        &classes,
        win,
        core,
        cell,
        (labels, count),
        cap,
    ))
}

/// [`window_zone_maxima`] on the window `win` of `classes`: for each zone, the maximum over its
/// pixels of `min(d², cap)` with `d²` what [`core_distances_in`] gives (`(k·dx)² + (v·dy)²` for
/// the nearest obstacle `v` rows away in the column `k` columns away, the ring around the
/// window included), ties to the first pixel — without computing `d²` at every pixel. Branch
/// and bound: a pixel's distances to the nearest obstacle along its column and along its row
/// bound its `d²` from above; only a pixel whose bound beats its zone's best so far is
/// evaluated, column offset by offset, and the evaluation stops as soon as it cannot beat it.
/// On a tile of large fields most pixels are never evaluated.
fn zone_maxima_in(
    classes: &[u8],
    win: Rect,
    core: Rect,
    cell: CellSize,
    zones: (&[u32], usize),
    cap: f64,
) -> Vec<(f64, usize)> {
    // Row counts in 16 bits where the window is low enough (every count exact): half the
    // memory traffic and twice the lanes of the sweeps.
    match win.h < i16::MAX as usize {
        true => zone_maxima_as::<i16>(classes, win, core, cell, zones, cap),
        false => zone_maxima_as::<u32>(classes, win, core, cell, zones, cap),
    }
}

/// [`zone_maxima_in`] with row counts in `T`.
fn zone_maxima_as<T: Rows + Into<f64>>(
    classes: &[u8],
    win: Rect,
    core: Rect,
    cell: CellSize,
    (labels, count): (&[u32], usize),
    cap: f64,
) -> Vec<(f64, usize)> {
    let w = win.w;
    let (ox, oy) = (core.x - win.x, core.y - win.y);
    let (dx, dy) = (cell.dx(), cell.dy());
    let near = vertical_near_as::<T>(classes, win, core);
    let mut best = vec![(f64::NEG_INFINITY, usize::MAX); count];
    let mut across = vec![0u32; core.w];
    for r in 0..core.h {
        let lab = &labels[r * core.w..(r + 1) * core.w];
        if lab.iter().all(|&l| l == 0) {
            continue;
        }
        let cls = &classes[(oy + r) * w..(oy + r + 1) * w];
        let column = &near[r * w..(r + 1) * w];
        row_near(cls, (ox, core.w), &mut across);
        for (c, &l) in lab.iter().enumerate() {
            if l == 0 {
                continue;
            }
            let x = ox + c;
            let (v, h) = (column[x].into() * dy, across[c] as f64 * dx);
            let b = &mut best[l as usize - 1];
            if (v * v).min(h * h).min(cap) <= b.0 {
                continue;
            }
            let d2 = exact_at(column, x, cell, b.0, cap).min(cap);
            if d2 > b.0 {
                *b = (d2, r * core.w + c);
            }
        }
    }
    best
}

/// For the pixels `ox..ox + n` of a row of classes: how many pixels left or right the nearest
/// obstacle is (the ring around the window counts; 0 on an obstacle). Outside that span only
/// the landing run touching it is walked.
fn row_near(cls: &[u8], (ox, n): (usize, usize), out: &mut [u32]) {
    let landing = |c: &&u8| **c == class::LANDING;
    let mut run = cls[..ox].iter().rev().take_while(landing).count() as u32;
    for (o, &c) in out.iter_mut().zip(&cls[ox..ox + n]) {
        run = if c == class::LANDING { run + 1 } else { 0 };
        *o = run;
    }
    run = cls[ox + n..].iter().take_while(landing).count() as u32;
    for (o, &c) in out.iter_mut().zip(&cls[ox..ox + n]).rev() {
        run = if c == class::LANDING { run + 1 } else { 0 };
        *o = (*o).min(run);
    }
}

/// `d²` at column `x` of a row whose pixels' nearest obstacles up or down their columns are
/// `column` (rows): the least `(k·dx)² + (column[x ± k]·dy)²`, the ring at columns −1 and
/// `column.len()` included. Stops once no further column can bring it below `floor` or `cap`,
/// or below what it has (then the value is exact); a value returned at or below `floor` may
/// be larger than `d²`, which is then at or below `floor` too.
fn exact_at<T: Rows + Into<f64>>(
    column: &[T],
    x: usize,
    cell: CellSize,
    floor: f64,
    cap: f64,
) -> f64 {
    let (dx, dy) = (cell.dx(), cell.dy());
    let w = column.len();
    let f = |q: usize| {
        let b = column[q].into() * dy;
        b * b
    };
    let ring = (x + 1).min(w - x) as f64 * dx;
    let mut m = f(x).min(ring * ring);
    for k in 1..w {
        let a = k as f64 * dx;
        let a2 = a * a;
        if a2 >= m || a2 >= cap || m <= floor {
            break;
        }
        if k <= x {
            m = m.min(a2 + f(x - k));
        }
        if x + k < w {
            m = m.min(a2 + f(x + k));
        }
    }
    m
}

/// `core` and `halo` pixels around it, clipped to the raster.
pub(crate) fn window_of(grid: &TileGrid, core: Rect, halo: usize) -> Rect {
    let (x0, y0) = (core.x.saturating_sub(halo), core.y.saturating_sub(halo));
    Rect {
        x: x0,
        y: y0,
        w: (core.x + core.w + halo).min(grid.width()) - x0,
        h: (core.y + core.h + halo).min(grid.height()) - y0,
    }
}

/// [`distance_sq`] of the landing pixels of `classes` (the window `win`, with a ring of
/// obstacles around it for the outside), for the pixels of `core` only, value for value. The
/// first (vertical) pass of a binary image is the distance to the nearest obstacle in the
/// column, found by one sweep down and one up over the rows in memory order; the second
/// (horizontal) pass, the exact lower envelope of [`edt_1d`], runs only over the core's rows.
/// The tests' reference for [`zone_maxima_in`] and [`core_discs_in`].
#[cfg(test)]
fn core_distances_in(classes: &[u8], win: Rect, core: Rect, cell: CellSize) -> Vec<f64> {
    let w = win.w;
    let ox = core.x - win.x;
    let near = vertical_near(classes, win, core);
    // `distance_sq`'s first pass writes ((i − p) · dy)² + 0 for the nearest obstacle p.
    let (mut v, mut z) = (Vec::new(), Vec::new());
    let mut f = vec![0.0; w + 2];
    let mut out = vec![0.0; w + 2];
    let mut d2 = Vec::with_capacity(core.w * core.h);
    for r in 0..core.h {
        for (fx, &n) in f[1..=w].iter_mut().zip(&near[r * w..(r + 1) * w]) {
            let d = n as f64 * cell.dy();
            *fx = d * d;
        }
        edt_1d(&f, cell.dx(), &mut out, &mut v, &mut z);
        d2.extend_from_slice(&out[ox + 1..ox + 1 + core.w]);
    }
    d2
}

/// For each pixel of `core`'s rows across the whole window `win`: how many pixels up or down
/// its column the nearest obstacle is (the ring of obstacles around the window counts; 0 on an
/// obstacle). One sweep down and one up over the rows, in memory order.
#[cfg(test)]
fn vertical_near(classes: &[u8], win: Rect, core: Rect) -> Vec<u32> {
    vertical_near_as::<u32>(classes, win, core)
}

/// A count of rows: `u32`, or `i16` where the window is less than 32767 rows high (every count
/// below its height, so exact). Signed 16-bit lanes are what baseline x86-64 (SSE2) compares
/// and takes minima of in one instruction; unsigned ones need SSE4.1, so with `u16` or `u32`
/// the disc test stayed scalar.
trait Rows: Copy + Ord + Default {
    fn inc(self) -> Self;
    fn of(t: u32) -> Self;
}

impl Rows for u32 {
    #[inline]
    fn inc(self) -> Self {
        self + 1
    }
    fn of(t: u32) -> Self {
        t
    }
}

impl Rows for i16 {
    #[inline]
    fn inc(self) -> Self {
        self.saturating_add(1)
    }
    fn of(t: u32) -> Self {
        i16::try_from(t).unwrap_or(i16::MAX)
    }
}

/// [`vertical_near`] in `T`.
fn vertical_near_as<T: Rows>(classes: &[u8], win: Rect, core: Rect) -> Vec<T> {
    let (w, h) = (win.w, win.h);
    let oy = core.y - win.y;
    let mut up = vec![T::default(); w];
    let mut near = Vec::with_capacity(w * core.h);
    for y in 0..oy + core.h {
        let row = &classes[y * w..(y + 1) * w];
        for (u, &c) in up.iter_mut().zip(row) {
            *u = if c == class::LANDING {
                u.inc()
            } else {
                T::default()
            };
        }
        if y >= oy {
            near.extend_from_slice(&up);
        }
    }
    let mut down = vec![T::default(); w];
    for y in (oy..h).rev() {
        let row = &classes[y * w..(y + 1) * w];
        for (d, &c) in down.iter_mut().zip(row) {
            *d = if c == class::LANDING {
                d.inc()
            } else {
                T::default()
            };
        }
        if y < oy + core.h {
            let n = &mut near[(y - oy) * w..(y - oy + 1) * w];
            for (n, &d) in n.iter_mut().zip(&down) {
                *n = (*n).min(d);
            }
        }
    }
    near
}

/// Whether each pixel of `core` holds a disc of squared radius `r2` (m²): it is landing and no
/// obstacle lies nearer than the radius, exactly `core_distances_in(…) ≥ r2` (the same
/// expressions, `(k·dx)² + (v·dy)²`), without the distance transform: for each column offset
/// `k` within the radius, the nearest obstacle of that column must be at least the smallest
/// whole number of rows `T_k` that keeps it outside — integer comparisons along the row.
fn core_discs_in(classes: &[u8], win: Rect, core: Rect, cell: CellSize, r2: f64) -> Vec<bool> {
    if win.h < i16::MAX as usize {
        core_discs_as::<i16>(classes, win, core, cell, r2)
    } else {
        core_discs_as::<u32>(classes, win, core, cell, r2)
    }
}

/// [`core_discs_in`] with row counts in `T` (exact: see [`Rows`]).
fn core_discs_as<T: Rows>(
    classes: &[u8],
    win: Rect,
    core: Rect,
    cell: CellSize,
    r2: f64,
) -> Vec<bool> {
    let w = win.w;
    let (ox, oy) = (core.x - win.x, core.y - win.y);
    let near = vertical_near_as::<T>(classes, win, core);
    let d2 = |k: usize, v: u32| {
        let (a, b) = (k as f64 * cell.dx(), v as f64 * cell.dy());
        a * a + b * b
    };
    // Column offsets whose obstacles can be nearer than the radius, and their thresholds.
    let mut need: Vec<T> = Vec::new();
    while d2(need.len(), 0) < r2 {
        let k = need.len();
        let mut t = 0u32;
        while d2(k, t) < r2 {
            t += 1;
        }
        need.push(T::of(t));
    }
    let kmax = need.len().saturating_sub(1);
    // Pixels whose offsets stay inside the window; the others meet the ring of obstacles.
    let lo = ox.max(kmax).min(ox + core.w);
    let hi = (ox + core.w).min(w.saturating_sub(kmax)).max(lo);
    let mut out = vec![false; core.w * core.h];
    // Whether each pixel fits so far, in lanes as wide as the counts: 1 or 0, and "and" as a
    // minimum (no bools, no narrowing: the loop vectorises).
    let (one, zero) = (T::of(1), T::of(0));
    let mut fit = vec![zero; hi - lo];
    for r in 0..core.h {
        let row = &near[r * w..(r + 1) * w];
        let cls = &classes[(oy + r) * w + lo..(oy + r) * w + hi];
        for (f, &c) in fit.iter_mut().zip(cls) {
            *f = if c == class::LANDING { one } else { zero };
        }
        // One pass per column offset over the row.
        for (k, &t) in need.iter().enumerate().filter(|_| hi > lo) {
            keep_clear(&mut fit, (&row[lo - k..hi - k], &row[lo + k..hi + k]), t);
        }
        let o = &mut out[r * core.w + lo - ox..r * core.w + hi - ox];
        for (o, &f) in o.iter_mut().zip(&fit) {
            *o = f != zero;
        }
    }
    out
}

/// `fit &= min(left, right) ≥ t`, lane by lane (1 or 0 in `T`). A function of its own: its
/// arguments are known not to overlap, so the loop is vectorised; inlined into the disc test
/// it stayed scalar.
#[inline(never)]
fn keep_clear<T: Rows>(fit: &mut [T], (left, right): (&[T], &[T]), t: T) {
    let (one, zero) = (T::of(1), T::of(0));
    for ((f, &a), &b) in fit.iter_mut().zip(left).zip(right) {
        *f = (*f).min(if a.min(b) >= t { one } else { zero });
    }
}

/// Halo in pixels for radius `r` metres.
pub fn halo(r: f64, cell: CellSize) -> usize {
    (r / cell.dx().min(cell.dy())).ceil() as usize + 1
}

/// What the first radius kernel finds in one tile: for each local label of its landing pixels
/// whether the component holds a disc (final for interior labels; seam labels are decided by
/// the stitcher from `seams.clear`: 1 where the part holds a disc pixel, else 0), and the
/// interior zones kept and removed.
#[derive(Debug, Clone)]
pub struct DiscTile {
    pub pass: Vec<bool>,
    pub seams: Seams,
    pub kept: u64,
    pub removed: u64,
}

/// First radius kernel: the exact distances of tile `id`'s landing pixels (window of
/// [`halo`] pixels read through `read`), its landing components and which hold a disc of
/// `min_radius_m`.
pub fn disc_tile(
    grid: &TileGrid,
    id: TileId,
    cell: CellSize,
    conn: Connectivity,
    min_radius_m: f64,
    read: &mut dyn FnMut(Rect) -> crate::Result<Vec<u8>>,
) -> crate::Result<DiscTile> {
    let core = grid.core(id);
    let r2 = min_radius_m * min_radius_m;
    let win = window_of(grid, core, halo(min_radius_m, cell));
    let classes = read(win)?;
    let fits = core_discs_in(&classes, win, core, cell, r2);
    let labels = landing_labels(&win.cut(&classes, core), core, conn);
    // Whether each label holds a disc pixel (1) or not (0): a flag, not a count, so that
    // the loop stores without reading back what it stored for the pixel before.
    let mut disc = vec![0u64; labels.count() + 1];
    for (&l, &f) in labels.labels.iter().zip(&fits) {
        if f {
            disc[l as usize] = 1;
        }
    }
    disc[0] = 0;
    let disc = &disc[1..];
    let (perim, seam_of) = perimeter(&labels);
    let mut sizes = vec![0u64; perim.count as usize];
    let mut discs = vec![0u64; perim.count as usize];
    let mut pass = vec![false; labels.count() + 1];
    let (mut kept, mut removed) = (0u64, 0u64);
    for l in 1..=labels.count() {
        match seam_of[l] {
            0 => {
                pass[l] = disc[l - 1] > 0;
                if pass[l] {
                    kept += 1;
                } else {
                    removed += 1;
                }
            }
            k => {
                sizes[k as usize - 1] = labels.sizes[l - 1];
                discs[k as usize - 1] = disc[l - 1];
            }
        }
    }
    Ok(DiscTile {
        pass,
        seams: Seams {
            id,
            perimeter: perim,
            sizes,
            clear: discs,
        },
        kept,
        removed,
    })
}

/// The landing components of a core's classes.
fn landing_labels(classes: &[u8], core: Rect, conn: Connectivity) -> Labels {
    let landing = ByteMask::Equal(class::LANDING);
    label_counting(classes, landing, None, core.w, core.h, conn).0
}

/// Second radius kernel: turns the landing pixels of tile `index` (its core's `classes`) whose
/// zone holds no disc into class 2. `pass` is the tile's [`DiscTile::pass`]; `table` is the
/// stitched verdict of seam components (large = holds a disc).
pub fn apply_tile(
    classes: &mut [u8],
    core: Rect,
    conn: Connectivity,
    index: usize,
    pass: &[bool],
    table: &SeamTable,
) {
    let labels = landing_labels(classes, core, conn);
    let (_, seam_of) = perimeter(&labels);
    // Each label's verdict once, then the pixels (label 0 is no zone: kept as it is).
    let ok: Vec<bool> = (0..=labels.count())
        .map(|l| match (l, seam_of[l]) {
            (0, _) => true,
            (_, 0) => pass[l],
            (_, k) => table.is_large(index, k),
        })
        .collect();
    for (c, &l) in classes.iter_mut().zip(&labels.labels) {
        if !ok[l as usize] {
            *c = class::NO_LANDING;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::label::Labels;
    use proptest::prelude::*;

    /// The reference: `distance_sq` over the whole padded window, then the core cut out.
    fn reference(classes: &[u8], win: Rect, core: Rect, cell: CellSize) -> Vec<f64> {
        let (pw, ph) = (win.w + 2, win.h + 2);
        let mut free = vec![false; pw * ph];
        for y in 0..win.h {
            for x in 0..win.w {
                free[(y + 1) * pw + x + 1] = classes[y * win.w + x] == class::LANDING;
            }
        }
        let d2 = distance_sq(&free, pw, ph, cell);
        let (ox, oy) = (core.x - win.x + 1, core.y - win.y + 1);
        (0..core.len())
            .map(|i| d2[(oy + i / core.w) * pw + ox + i % core.w])
            .collect()
    }

    /// `n` classes, each an obstacle (2) with probability `density / of`, else landing (1).
    fn random_classes(n: usize, seed: u64, density: u64, of: u64) -> Vec<u8> {
        let mut s = seed | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                if s % of < density {
                    2
                } else {
                    1
                }
            })
            .collect()
    }

    /// Brute force: each core pixel's least squared distance to every obstacle of the window
    /// and of the ring around it, then each zone's maximum of `min(d², cap)`, first pixel on ties.
    fn brute_maxima(
        classes: &[u8],
        win: Rect,
        core: Rect,
        cell: CellSize,
        labels: &Labels,
        cap: f64,
    ) -> Vec<(f64, usize)> {
        let (w, h) = (win.w as i64, win.h as i64);
        let obstacle = |x: i64, y: i64| {
            x < 0 || y < 0 || x >= w || y >= h || classes[(y * w + x) as usize] != class::LANDING
        };
        let obstacles: Vec<(i64, i64)> = (-1..=h)
            .flat_map(|y| (-1..=w).map(move |x| (x, y)))
            .filter(|&(x, y)| obstacle(x, y))
            .collect();
        let mut best = vec![(f64::NEG_INFINITY, usize::MAX); labels.count()];
        for (i, &l) in labels.labels.iter().enumerate() {
            if l == 0 {
                continue;
            }
            let x = (core.x - win.x + i % core.w) as i64;
            let y = (core.y - win.y + i / core.w) as i64;
            let d2 = obstacles
                .iter()
                .map(|&(ox, oy)| {
                    let a = (ox - x).unsigned_abs() as f64 * cell.dx();
                    let b = (oy - y).unsigned_abs() as f64 * cell.dy();
                    a * a + b * b
                })
                .fold(f64::INFINITY, f64::min)
                .min(cap);
            let b = &mut best[l as usize - 1];
            if d2 > b.0 {
                *b = (d2, i);
            }
        }
        best
    }

    proptest! {
        /// The zones' largest distances by branch and bound are the brute-force maxima, value
        /// for value, and where they are reached.
        #[test]
        fn zone_maxima_equal_brute_force(
            w in 1usize..36, h in 1usize..36, seed in any::<u64>(), density in 0u64..8,
            cx in 0usize..36, cy in 0usize..36, cw in 1usize..36, ch in 1usize..36,
            dx in 0.25f64..3.0, dy in 0.25f64..3.0, cap in prop::option::of(0.5f64..40.0),
            four in any::<bool>(),
        ) {
            let classes = random_classes(w * h, seed, density, 40);
            let win = Rect { x: 4, y: 7, w, h };
            let (cx, cy) = (cx % w, cy % h);
            let core = Rect { x: 4 + cx, y: 7 + cy, w: cw.min(w - cx), h: ch.min(h - cy) };
            let cell = CellSize::new(dx, dy).unwrap();
            let mask: Vec<bool> = (0..core.len())
                .map(|i| {
                    let (x, y) = (cx + i % core.w, cy + i / core.w);
                    classes[y * w + x] == class::LANDING
                })
                .collect();
            let conn = if four { Connectivity::Four } else { Connectivity::Eight };
            let labels = crate::algo::label::label(&mask, core.w, core.h, conn);
            let cap = cap.map_or(f64::INFINITY, |c| c * c);
            let got = zone_maxima_in(&classes, win, core, cell, (&labels.labels, labels.count()), cap);
            let want = brute_maxima(&classes, win, core, cell, &labels, cap);
            prop_assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                prop_assert_eq!(g.0.to_bits(), w.0.to_bits());
                prop_assert_eq!(g.1, w.1);
            }
        }

        /// The disc test without a distance transform says what the transform's distances say.
        #[test]
        fn discs_equal_distances_at_least_the_radius(
            w in 1usize..40, h in 1usize..40, seed in any::<u64>(), density in 0u64..6,
            cx in 0usize..40, cy in 0usize..40, cw in 1usize..40, ch in 1usize..40,
            dx in 0.25f64..3.0, dy in 0.25f64..3.0, r in 0.1f64..9.0,
        ) {
            let classes = random_classes(w * h, seed, density, 20);
            let win = Rect { x: 3, y: 2, w, h };
            let (cx, cy) = (cx % w, cy % h);
            let core = Rect { x: 3 + cx, y: 2 + cy, w: cw.min(w - cx), h: ch.min(h - cy) };
            let cell = CellSize::new(dx, dy).unwrap();
            let got = core_discs_in(&classes, win, core, cell, r * r);
            let d2 = core_distances_in(&classes, win, core, cell);
            let want: Vec<bool> = d2.iter().map(|&d| d > 0.0 && d >= r * r).collect();
            prop_assert_eq!(got, want);
        }

        #[test]
        fn core_distances_equal_the_whole_window_transform(
            w in 1usize..40, h in 1usize..40, seed in any::<u64>(), density in 1u64..10,
            cx in 0usize..40, cy in 0usize..40, cw in 1usize..40, ch in 1usize..40,
            dx in 0.25f64..3.0, dy in 0.25f64..3.0,
        ) {
            let classes = random_classes(w * h, seed, density, 10);
            let win = Rect { x: 5, y: 9, w, h };
            let (cx, cy) = (cx % w, cy % h);
            let core = Rect { x: 5 + cx, y: 9 + cy, w: cw.min(w - cx), h: ch.min(h - cy) };
            let cell = CellSize::new(dx, dy).unwrap();
            let got = core_distances_in(&classes, win, core, cell);
            let want = reference(&classes, win, core, cell);
            prop_assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                prop_assert_eq!(g.to_bits(), w.to_bits());
            }
        }
    }
}
