//! The paper's comparator: quadtree blocks of low DSM height variance as landing candidates.
//!
//! Root blocks of `max_block` pixels are aligned to a global grid (and processing tiles to
//! multiples of it), so no block crosses a tile seam and the blocks are the same for every
//! tiling. A block is split into four until its height variance is at most `max_variance` or
//! it reaches `min_block`; a block containing nodata is split too, and at `min_block` it is no
//! candidate. Candidates carry their mean height as a *level*: neighbouring candidates whose
//! levels differ by at most `merge_tolerance` merge (see `label::label_levels` and the
//! stitcher's tolerance), and merged regions of at least `min_area` are landing zones.

use crate::algo::grid::Rect;
use crate::algo::mask::Cell;
use crate::algo::params::Quadtree;
use crate::algo::sample::Sample;

/// Cells (`Flat` = candidate block, `Steep` = other valid pixel, `Nodata`) and levels (block
/// mean, 0 outside candidates) for the core of padded buffers; `dsm` gap-filled, NaN invalid.
pub fn cells<T: Sample>(
    dsm: &[T],
    pw: usize,
    ph: usize,
    core: Rect,
    q: &Quadtree,
) -> (Vec<Cell>, Vec<f32>) {
    let (w, h) = (pw - 2, ph - 2);
    debug_assert_eq!((core.w, core.h), (w, h));
    debug_assert!(
        core.x.is_multiple_of(q.max_block) && core.y.is_multiple_of(q.max_block),
        "tiles align to root blocks"
    );
    let z = |x: usize, y: usize| dsm[(y + 1) * pw + x + 1].to_f64();
    let mut cells = vec![Cell::Steep; w * h];
    let mut levels = vec![0f32; w * h];
    for (i, c) in cells.iter_mut().enumerate() {
        if z(i % w, i / w).is_nan() {
            *c = Cell::Nodata;
        }
    }
    let mut stack: Vec<(usize, usize, usize)> = Vec::new();
    for by in (0..h).step_by(q.max_block) {
        for bx in (0..w).step_by(q.max_block) {
            stack.push((bx, by, q.max_block));
        }
    }
    while let Some((x0, y0, s)) = stack.pop() {
        let (x1, y1) = ((x0 + s).min(w), (y0 + s).min(h));
        let (mut n, mut sum, mut all_valid) = (0usize, 0.0f64, true);
        for y in y0..y1 {
            for x in x0..x1 {
                let v = z(x, y);
                if v.is_nan() {
                    all_valid = false;
                } else {
                    n += 1;
                    sum += v;
                }
            }
        }
        let mean = if n > 0 { sum / n as f64 } else { 0.0 };
        let var = if all_valid {
            let mut acc = 0.0;
            for y in y0..y1 {
                for x in x0..x1 {
                    acc += (z(x, y) - mean).powi(2);
                }
            }
            acc / n as f64
        } else {
            f64::INFINITY
        };
        if all_valid && var <= q.max_variance_m2 {
            for y in y0..y1 {
                for x in x0..x1 {
                    cells[y * w + x] = Cell::Flat;
                    levels[y * w + x] = mean as f32;
                }
            }
        } else if s > q.min_block {
            let half = s / 2;
            for (dx, dy) in [(0, 0), (half, 0), (0, half), (half, half)] {
                if x0 + dx < x1 && y0 + dy < y1 {
                    stack.push((x0 + dx, y0 + dy, half));
                }
            }
        }
    }
    (cells, levels)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(max_var: f64) -> Quadtree {
        Quadtree {
            max_variance_m2: max_var,
            min_block: 2,
            max_block: 8,
            merge_tolerance_m: 0.1,
        }
    }

    fn padded(w: usize, h: usize, f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
        let mut z = vec![f64::NAN; (w + 2) * (h + 2)];
        for y in 0..h {
            for x in 0..w {
                z[(y + 1) * (w + 2) + x + 1] = f(x, y);
            }
        }
        z
    }

    #[test]
    fn a_flat_root_block_is_one_candidate() {
        let z = padded(8, 8, |_, _| 5.0);
        let (c, l) = cells(
            &z,
            10,
            10,
            Rect {
                x: 0,
                y: 0,
                w: 8,
                h: 8,
            },
            &q(0.01),
        );
        assert!(c.iter().all(|&c| c == Cell::Flat));
        assert!(l.iter().all(|&l| l == 5.0));
    }

    #[test]
    fn a_step_splits_down_to_flat_quadrants() {
        // Left half at 0, right half at 10: the root's variance is 25, each 4×4 quadrant is flat.
        let z = padded(8, 8, |x, _| if x < 4 { 0.0 } else { 10.0 });
        let (c, l) = cells(
            &z,
            10,
            10,
            Rect {
                x: 0,
                y: 0,
                w: 8,
                h: 8,
            },
            &q(0.01),
        );
        assert!(c.iter().all(|&c| c == Cell::Flat));
        assert_eq!((l[0], l[7]), (0.0, 10.0));
    }

    #[test]
    fn rough_ground_and_nodata_are_no_candidates() {
        // A checkerboard of ±1 m never gets below the variance limit, even at 2×2.
        let z = padded(8, 8, |x, y| ((x + y) % 2) as f64);
        let (c, _) = cells(
            &z,
            10,
            10,
            Rect {
                x: 0,
                y: 0,
                w: 8,
                h: 8,
            },
            &q(0.01),
        );
        assert!(c.iter().all(|&c| c == Cell::Steep));
        let mut z = padded(8, 8, |_, _| 1.0);
        z[11] = f64::NAN; // pixel (0, 0)
        let (c, _) = cells(
            &z,
            10,
            10,
            Rect {
                x: 0,
                y: 0,
                w: 8,
                h: 8,
            },
            &q(0.01),
        );
        assert_eq!(c[0], Cell::Nodata);
        assert_eq!(c[1], Cell::Steep); // the 2×2 block holding the hole
        assert_eq!(c[2], Cell::Flat);
    }
}
