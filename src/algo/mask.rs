//! Per-pixel states of SPEC steps 1–3: DSM gap fill, objects, flatness.
//!
//! A pixel's [`Cell`] is everything the later steps need to know about it, in one byte; it is
//! what the first pass keeps as its per-tile scratch.

use crate::algo::params::{CellSize, DsmGaps, Order, Params};
use crate::algo::sample::Sample;

/// What steps 1–3 say about one pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Cell {
    /// DTM missing: nodata in the output.
    Nodata = 0,
    /// Slope above the threshold, no object.
    Steep = 1,
    /// Slope above the threshold, object on it.
    SteepObject = 2,
    /// Slope within the threshold, no object.
    Flat = 3,
    /// Slope within the threshold, object on it.
    FlatObject = 4,
    /// DTM valid, DSM missing (no LiDAR return), with [`DsmGaps::NoSurface`]: never landing.
    NoSurface = 5,
    /// Inside an exclusion layer (`--exclude`): never landing.
    Excluded = 6,
}

impl Cell {
    pub fn from_u8(v: u8) -> Option<Cell> {
        Some(match v {
            0 => Cell::Nodata,
            1 => Cell::Steep,
            2 => Cell::SteepObject,
            3 => Cell::Flat,
            4 => Cell::FlatObject,
            5 => Cell::NoSurface,
            6 => Cell::Excluded,
            _ => return None,
        })
    }
    /// Whether the pixel takes part in connected-component labelling (SPEC step 4).
    #[inline]
    pub fn labelled(self, order: Order) -> bool {
        match order {
            Order::Paper => matches!(self, Cell::Flat | Cell::FlatObject),
            Order::Strict => self == Cell::Flat,
        }
    }
    /// Flat ground with no object: a pixel that is landing when its component is large.
    #[inline]
    pub fn is_clear_flat(self) -> bool {
        self == Cell::Flat
    }
}

/// Output classes (SPEC.md "Output classes").
pub mod class {
    pub const NODATA: u8 = 0;
    pub const LANDING: u8 = 1;
    pub const NO_LANDING: u8 = 2;
    pub const OBJECT: u8 = 3;
    pub const NO_SURFACE: u8 = 4;
    pub const EXCLUDED: u8 = 5;
    /// Number of classes, for per-class counts.
    pub const COUNT: usize = 6;
    /// Each class's name, as metadata, category names and legends show it.
    pub const NAMES: [&str; COUNT] = [
        "nodata",
        "landing",
        "steep-or-small",
        "object",
        "no-surface-data",
        "excluded",
    ];

    /// Adds the pixels of each class in `classes` to `counts` (a value past the last class
    /// counts as the last). Four interleaved tables, so that runs of one class do not wait on
    /// one counter (a writer's sink counts every pixel of the raster on one thread).
    pub fn count_into(counts: &mut [u64; COUNT], classes: &[u8]) {
        for part in classes.chunks(1 << 30) {
            let mut t = [[0u32; 256]; 4];
            let mut quads = part.chunks_exact(4);
            for q in &mut quads {
                t[0][q[0] as usize] += 1;
                t[1][q[1] as usize] += 1;
                t[2][q[2] as usize] += 1;
                t[3][q[3] as usize] += 1;
            }
            for &c in quads.remainder() {
                t[0][c as usize] += 1;
            }
            for v in 0..256 {
                let n: u64 = t.iter().map(|t| u64::from(t[v])).sum();
                counts[v.min(COUNT - 1)] += n;
            }
        }
    }
}

/// The final class of a pixel given its cell and whether its component is large (step 5).
#[inline]
pub fn final_class(cell: Cell, large: bool) -> u8 {
    match cell {
        Cell::Nodata => class::NODATA,
        Cell::SteepObject | Cell::FlatObject => class::OBJECT,
        Cell::Steep => class::NO_LANDING,
        Cell::Flat if large => class::LANDING,
        Cell::Flat => class::NO_LANDING,
        Cell::NoSurface => class::NO_SURFACE,
        Cell::Excluded => class::EXCLUDED,
    }
}

/// What the kernel cannot see, laid over its cells (SPEC step 1): a core pixel inside an
/// exclusion layer becomes [`Cell::Excluded`], and, with [`DsmGaps::NoSurface`], one whose DSM
/// is missing over a valid DTM becomes [`Cell::NoSurface`]. `dsm_gaps` marks the core pixels
/// whose DSM was missing (before the fill); `excluded` is empty or one flag per core pixel.
/// Nodata (DTM missing) stays nodata.
pub fn overlay(cells: &mut [Cell], dsm_gaps: &[bool], excluded: &[bool], params: &Params) {
    if params.dsm_gaps() == DsmGaps::NoSurface {
        for (c, &gap) in cells.iter_mut().zip(dsm_gaps) {
            if gap && *c != Cell::Nodata {
                *c = Cell::NoSurface;
            }
        }
    }
    for (c, &ex) in cells.iter_mut().zip(excluded) {
        if ex && *c != Cell::Nodata {
            *c = Cell::Excluded;
        }
    }
}

/// The core pixels of a padded `pw × ph` window whose DSM is missing and DTM present.
pub fn dsm_gaps<T: Sample>(dsm: &[T], dtm: &[T], pw: usize, ph: usize) -> Vec<bool> {
    let mut gaps = Vec::with_capacity((pw - 2) * (ph - 2));
    for y in 1..ph - 1 {
        let (s, t) = (&dsm[y * pw + 1..][..pw - 2], &dtm[y * pw + 1..][..pw - 2]);
        gaps.extend(s.iter().zip(t).map(|(s, t)| s.is_nan() && !t.is_nan()));
    }
    gaps
}

/// How far below the DTM a DSM height can lie and still be a surface (metres). Real pairs stay
/// within a few metres (Gothenburg's deepest: 6.8 m); deeper is a fill value the file does not
/// declare (0 over ground above 10 m) or a DSM of another epoch than the DTM: no surface this
/// tool can vouch for.
pub const UNDERGROUND_M: f64 = 10.0;

/// Step 1, before the gap fill, on padded buffers: a DSM height more than [`UNDERGROUND_M`]
/// below a valid DTM becomes a DSM gap (NaN). Decided per pixel, halo included, so every tile
/// sees the same value at a shared pixel.
pub fn drop_underground<T: Sample>(dsm: &mut [T], dtm: &[T]) {
    assert_eq!(dsm.len(), dtm.len());
    for (s, &t) in dsm.iter_mut().zip(dtm) {
        // (NaN on either side compares false: left as it is.)
        if s.to_f64() < t.to_f64() - UNDERGROUND_M {
            *s = T::NAN;
        }
    }
}

/// Step 1's gap fill, in place on padded buffers: a DSM gap takes the DTM value; where the DTM
/// is missing the pixel is invalid and both become NaN.
pub fn fill_dsm_gaps<T: Sample>(dsm: &mut [T], dtm: &[T]) {
    assert_eq!(dsm.len(), dtm.len());
    for (s, &t) in dsm.iter_mut().zip(dtm) {
        if t.is_nan() {
            *s = T::NAN;
        } else if s.is_nan() {
            *s = t;
        }
    }
}

/// `tan²` of the slope threshold: `slope <= max` exactly when `tan²(slope) <= tan²(max)`, since
/// tan is increasing on [0°, 90°). Comparing squared gradients avoids an `atan` and a `sqrt`
/// per pixel; the two tests can differ only for a slope within float rounding of the threshold.
pub fn tan2_threshold(params: &Params) -> f64 {
    params.max_slope_deg().to_radians().tan().powi(2)
}

/// Cells of the core of padded `pw × ph` buffers: `dsm` already gap-filled, `dtm` with NaN for
/// missing pixels.
pub fn cells<T: Sample>(
    dsm: &[T],
    dtm: &[T],
    pw: usize,
    ph: usize,
    cell: CellSize,
    params: &Params,
) -> Vec<Cell> {
    let k = Kernel::new(dsm, dtm, pw, ph, cell, params);
    let (w, h) = (pw - 2, ph - 2);
    let mut codes = vec![0u8; w * h];
    k.run::<T, false>(dsm, dtm, &mut codes, &mut [], w);
    into_cells(codes)
}

/// [`cells`] and the slope in degrees of every core pixel, row-major (the values of
/// `slope::slope_degrees`, bit for bit: the same expressions, NaN where the centre is), from
/// the gradients the flatness test computes anyway.
pub fn cells_and_slopes<T: Sample>(
    dsm: &[T],
    dtm: &[T],
    pw: usize,
    ph: usize,
    cell: CellSize,
    params: &Params,
) -> (Vec<Cell>, Vec<f64>) {
    let k = Kernel::new(dsm, dtm, pw, ph, cell, params);
    let (w, h) = (pw - 2, ph - 2);
    let mut codes = vec![0u8; w * h];
    let mut degrees = vec![0.0; w * h];
    k.run::<T, true>(dsm, dtm, &mut codes, &mut degrees, w);
    (into_cells(codes), degrees)
}

/// The cells as their codes (the discriminants), for byte-wise scans such as labelling.
pub fn cell_bytes(cells: &[Cell]) -> &[u8] {
    // SAFETY: `Cell` is `repr(u8)`: same size and alignment as `u8`, every value a valid byte.
    unsafe { std::slice::from_raw_parts(cells.as_ptr().cast::<u8>(), cells.len()) }
}

/// Cells from their codes (the discriminants, as [`cell_bytes`] gives them), e.g. read back
/// from a scratch file; `None` if a byte is not a cell. One vectorised check and no copy
/// (a per-byte conversion was a tenth of a nightly rerun).
pub fn cells_from_codes(codes: Vec<u8>) -> Option<Vec<Cell>> {
    codes
        .iter()
        .fold(true, |ok, &c| ok & (c <= Cell::Excluded as u8))
        .then(|| into_cells(codes))
}

/// Codes `1 + object + 2·flat` (0 = nodata) are exactly the discriminants of [`Cell`].
fn into_cells(codes: Vec<u8>) -> Vec<Cell> {
    debug_assert!(codes.iter().all(|&c| c <= Cell::Excluded as u8));
    let mut codes = std::mem::ManuallyDrop::new(codes);
    // SAFETY: `Cell` is `repr(u8)` with discriminants 0..=6 and every code is in 0..=6 (made
    // by `Kernel::row`, 0..=4, or checked by `cells_from_codes`), so the bytes are valid
    // `Cell`s; same size, alignment and allocation.
    unsafe {
        Vec::from_raw_parts(
            codes.as_mut_ptr().cast::<Cell>(),
            codes.len(),
            codes.capacity(),
        )
    }
}

/// Steps 1–3 of one pixel row: `slope::horn_tan_sq` written out over row slices as a loop the
/// compiler vectorises (calling it through `window_at` per pixel made pass 1 of the 72 Mpx
/// benchmark 2.2 s → 2.9 s; vectorised with AVX2 it is ~2× faster again). The test
/// `cells_agree_with_the_slope_kernel` keeps the two copies equal; there is no fused
/// multiply-add, so every instruction set gives the same bits.
struct Kernel {
    pw: usize,
    tan2_max: f64,
    object_height: f64,
    ex: f64,
    ey: f64,
}

impl Kernel {
    fn new<T: Sample>(
        dsm: &[T],
        dtm: &[T],
        pw: usize,
        ph: usize,
        cell: CellSize,
        params: &Params,
    ) -> Kernel {
        assert!(
            dsm.len() == pw * ph && dtm.len() == pw * ph,
            "padded buffer size"
        );
        Kernel {
            pw,
            tan2_max: tan2_threshold(params),
            object_height: params.object_height_m(),
            ex: 8.0 * cell.dx(),
            ey: 8.0 * cell.dy(),
        }
    }

    /// Every row, with AVX2 when the CPU has it. With `SLOPES`, `degrees` (as long as `codes`)
    /// receives each pixel's slope in degrees.
    fn run<T: Sample, const SLOPES: bool>(
        &self,
        dsm: &[T],
        dtm: &[T],
        codes: &mut [u8],
        degrees: &mut [f64],
        w: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.rows_avx2::<T, SLOPES>(dsm, dtm, codes, degrees, w) };
            return;
        }
        self.rows::<T, SLOPES>(dsm, dtm, codes, degrees, w);
    }

    #[inline(always)]
    fn row<T: Sample, const SLOPES: bool>(
        &self,
        dsm: &[T],
        dtm: &[T],
        y: usize,
        o: &mut [u8],
        deg: &mut [f64],
    ) {
        let (pw, w) = (self.pw, o.len());
        let r0 = &dsm[y * pw..][..w + 2];
        let r1 = &dsm[(y + 1) * pw..][..w + 2];
        let r2 = &dsm[(y + 2) * pw..][..w + 2];
        let t = &dtm[(y + 1) * pw + 1..][..w];
        let deg = if SLOPES { &mut deg[..w] } else { deg };
        for x in 0..w {
            let e = r1[x + 1].to_f64();
            let v = |z: T| {
                let z = z.to_f64();
                if z.is_nan() {
                    e
                } else {
                    z
                }
            };
            let (a, b, c) = (v(r0[x]), v(r0[x + 1]), v(r0[x + 2]));
            let (d, f) = (v(r1[x]), v(r1[x + 2]));
            let (g, hh, i) = (v(r2[x]), v(r2[x + 1]), v(r2[x + 2]));
            let dzdx = ((c + 2.0 * f + i) - (a + 2.0 * d + g)) / self.ex;
            let dzdy = ((g + 2.0 * hh + i) - (a + 2.0 * b + c)) / self.ey;
            let g2 = dzdx * dzdx + dzdy * dzdy;
            let flat = g2 <= self.tan2_max;
            let t = t[x].to_f64();
            let object = e - t > self.object_height;
            o[x] = (1 + object as u8 + 2 * flat as u8) * !t.is_nan() as u8;
            if SLOPES {
                let s = crate::algo::slope::degrees_of_tan_sq(g2);
                deg[x] = if e.is_nan() { f64::NAN } else { s };
            }
        }
    }

    #[inline(always)]
    fn rows<T: Sample, const SLOPES: bool>(
        &self,
        dsm: &[T],
        dtm: &[T],
        codes: &mut [u8],
        degrees: &mut [f64],
        w: usize,
    ) {
        for (y, o) in codes.chunks_exact_mut(w).enumerate() {
            let deg = if SLOPES {
                &mut degrees[y * w..(y + 1) * w]
            } else {
                &mut []
            };
            self.row::<T, SLOPES>(dsm, dtm, y, o, deg);
        }
    }

    /// [`Kernel::rows`] compiled for AVX2 (same operations, no FMA: same bits). Safe to define;
    /// calling it needs `unsafe` and a CPU with AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn rows_avx2<T: Sample, const SLOPES: bool>(
        &self,
        dsm: &[T],
        dtm: &[T],
        codes: &mut [u8],
        degrees: &mut [f64],
        w: usize,
    ) {
        self.rows::<T, SLOPES>(dsm, dtm, codes, degrees, w);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_from_codes_takes_every_cell_and_refuses_other_bytes() {
        let all: Vec<u8> = (0..=6).collect();
        let cells = cells_from_codes(all.clone()).unwrap();
        assert_eq!(cell_bytes(&cells), &all[..]);
        for (c, &b) in cells.iter().zip(&all) {
            assert_eq!(Some(*c), Cell::from_u8(b));
        }
        assert!(cells_from_codes(vec![3, 7, 1]).is_none());
        assert!(cells_from_codes(vec![255]).is_none());
    }

    #[test]
    fn class_counts_are_the_pixel_by_pixel_counts() {
        let mut s = 7u64;
        for n in [0usize, 1, 3, 4, 5, 1000, 4099] {
            let classes: Vec<u8> = (0..n)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    // Mostly runs of one class, some values past the last class.
                    if s.is_multiple_of(5) {
                        (s % 9) as u8
                    } else {
                        1
                    }
                })
                .collect();
            let mut want = [0u64; class::COUNT];
            for &c in &classes {
                want[(c as usize).min(class::COUNT - 1)] += 1;
            }
            let mut got = [3u64; class::COUNT];
            class::count_into(&mut got, &classes);
            assert_eq!(got.map(|g| g - 3), want, "{n} pixels");
        }
    }

    #[test]
    fn fill_takes_dtm_and_invalidates_missing_dtm() {
        let n = f64::NAN;
        let mut dsm = vec![1.0, n, 3.0, n];
        let dtm = vec![0.5, 2.0, n, n];
        fill_dsm_gaps(&mut dsm, &dtm);
        assert_eq!(dsm[0], 1.0);
        assert_eq!(dsm[1], 2.0);
        assert!(dsm[2].is_nan() && dsm[3].is_nan());
    }

    #[test]
    fn single_pixel_states() {
        let p = Params::paper_defaults();
        let c = CellSize::new(1.0, 1.0).unwrap();
        let n = f64::NAN;
        let pad = |v: f64| vec![n, n, n, n, v, n, n, n, n];
        // A 1×1 raster is flat (no neighbours); 0.6 m above ground is an object.
        assert_eq!(
            cells(&pad(10.6), &pad(10.0), 3, 3, c, &p),
            vec![Cell::FlatObject]
        );
        assert_eq!(cells(&pad(10.5), &pad(10.0), 3, 3, c, &p), vec![Cell::Flat]);
        assert_eq!(cells(&pad(n), &pad(n), 3, 3, c, &p), vec![Cell::Nodata]);
    }

    #[test]
    fn tan2_threshold_agrees_with_the_degree_test() {
        let p = Params::paper_defaults();
        let t2 = tan2_threshold(&p);
        for k in 0..2000 {
            let g2 = k as f64 * 1e-4; // gradients² from 0 to 0.2 (tan²(10°) ≈ 0.0311)
            let deg = g2.sqrt().atan().to_degrees();
            if (deg - 10.0).abs() > 1e-9 {
                assert_eq!(g2 <= t2, deg <= 10.0, "g2 {g2}");
            }
        }
    }

    #[test]
    fn cells_agree_with_the_slope_kernel() {
        use crate::algo::slope::{horn_tan_sq, window_at};
        let (pw, ph) = (9, 7);
        // Heights with steps, NaN holes (including the ring) and a 2 m × 0.5 m cell.
        let dsm: Vec<f64> = (0..pw * ph)
            .map(|i| {
                if i % 11 == 0 {
                    f64::NAN
                } else {
                    ((i * 7919) % 13) as f64 * 0.07
                }
            })
            .collect();
        // The DTM has gaps of its own, and values under the DSM's gaps (which fill from it).
        let dtm: Vec<f64> = (0..pw * ph)
            .map(|i| {
                if i % 7 == 3 {
                    f64::NAN
                } else {
                    ((i * 31) % 5) as f64 * 0.05
                }
            })
            .collect();
        let mut dsm = dsm;
        fill_dsm_gaps(&mut dsm, &dtm);
        let cell = CellSize::new(2.0, 0.5).unwrap();
        for max in [1.0, 5.0, 10.0, 30.0] {
            let p = Params::new(
                max,
                0.5,
                100.0,
                crate::algo::params::Connectivity::Eight,
                Order::Paper,
            )
            .unwrap();
            let got = cells(&dsm, &dtm, pw, ph, cell, &p);
            for y in 0..ph - 2 {
                for x in 0..pw - 2 {
                    let win = window_at(&dsm, pw, x, y);
                    let k = (y + 1) * pw + x + 1;
                    let flat = horn_tan_sq(win, cell) <= tan2_threshold(&p);
                    let object = dsm[k] - dtm[k] > 0.5;
                    let want = match (dtm[k].is_nan(), flat, object) {
                        (true, _, _) => Cell::Nodata,
                        (_, true, true) => Cell::FlatObject,
                        (_, true, false) => Cell::Flat,
                        (_, false, true) => Cell::SteepObject,
                        (_, false, false) => Cell::Steep,
                    };
                    assert_eq!(got[y * (pw - 2) + x], want, "({x},{y}) max {max}");
                }
            }
        }
    }

    #[test]
    fn object_wins_in_the_final_class() {
        assert_eq!(final_class(Cell::FlatObject, true), class::OBJECT);
        assert_eq!(final_class(Cell::Flat, true), class::LANDING);
        assert_eq!(final_class(Cell::Flat, false), class::NO_LANDING);
        assert_eq!(final_class(Cell::Steep, true), class::NO_LANDING);
        assert_eq!(final_class(Cell::Nodata, true), class::NODATA);
    }
}
