//! Horn's 3×3 slope kernel (SPEC step 2), the same operator as `gdaldem slope`.
//!
//! Buffers here are *padded*: the tile core plus a one-pixel ring, row-major, with NaN for any
//! pixel that is invalid or outside the raster. The edge rule of SPEC.md (a missing neighbour
//! takes the centre value) is applied inside the kernel, so the caller never special-cases edges.

use crate::algo::params::CellSize;

/// Slope in degrees at the centre `e` of the window `a b c / d e f / g h i` (row-major),
/// after replacing NaN neighbours with `e`. The centre itself must be a number.
#[inline]
pub fn horn_slope_deg(w: [f64; 9], cell: CellSize) -> f64 {
    horn_tan_sq(w, cell).sqrt().atan().to_degrees()
}

/// `tan²(slope)`: the squared gradient magnitude, with the same neighbour rule.
#[inline]
pub fn horn_tan_sq(w: [f64; 9], cell: CellSize) -> f64 {
    let e = w[4];
    let v = |z: f64| if z.is_nan() { e } else { z };
    let [a, b, c, d, _, f, g, h, i] = w.map(v);
    let dzdx = ((c + 2.0 * f + i) - (a + 2.0 * d + g)) / (8.0 * cell.dx());
    let dzdy = ((g + 2.0 * h + i) - (a + 2.0 * b + c)) / (8.0 * cell.dy());
    dzdx * dzdx + dzdy * dzdy
}

/// The 3×3 window centred on core pixel `(x, y)` of a padded buffer `pw` wide.
#[inline]
pub fn window_at(z: &[f64], pw: usize, x: usize, y: usize) -> [f64; 9] {
    let r0 = y * pw + x;
    let r1 = r0 + pw;
    let r2 = r1 + pw;
    [
        z[r0],
        z[r0 + 1],
        z[r0 + 2],
        z[r1],
        z[r1 + 1],
        z[r1 + 2],
        z[r2],
        z[r2 + 1],
        z[r2 + 2],
    ]
}

/// Slope in degrees of every core pixel of a padded `pw × ph` buffer; NaN where the centre is
/// invalid. Returns `(pw-2)·(ph-2)` values, row-major.
pub fn slope_degrees(z: &[f64], pw: usize, ph: usize, cell: CellSize) -> Vec<f64> {
    assert_eq!(z.len(), pw * ph, "padded buffer size");
    let (w, h) = (pw - 2, ph - 2);
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let win = window_at(z, pw, x, y);
            out.push(if win[4].is_nan() {
                f64::NAN
            } else {
                horn_slope_deg(win, cell)
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(d: f64) -> CellSize {
        CellSize::new(d, d).unwrap()
    }

    #[test]
    fn flat_plane_has_zero_slope() {
        assert_eq!(horn_slope_deg([5.0; 9], cell(1.0)), 0.0);
    }

    #[test]
    fn unit_ramp_along_x_is_45_degrees() {
        // z = x on a 1 m grid: dz/dx = ((1+2+1) - (-1-2-1)) / 8 = 1.
        let w = [-1.0, 0.0, 1.0, -1.0, 0.0, 1.0, -1.0, 0.0, 1.0];
        assert!((horn_slope_deg(w, cell(1.0)) - 45.0).abs() < 1e-12);
        // The same numbers on a 2 m grid are half as steep: atan(0.5).
        assert!((horn_slope_deg(w, cell(2.0)) - 0.5f64.atan().to_degrees()).abs() < 1e-12);
    }

    #[test]
    fn hand_computed_mixed_window() {
        // a b c / d e f / g h i = 1 2 4 / 2 3 5 / 4 5 9, dx = dy = 1
        // dz/dx = ((4 + 10 + 9) - (1 + 4 + 4)) / 8 = 14/8; dz/dy = ((4 + 10 + 9) - (1 + 4 + 4)) / 8 = 14/8
        let w = [1.0, 2.0, 4.0, 2.0, 3.0, 5.0, 4.0, 5.0, 9.0];
        let expect = ((2.0f64 * (14.0f64 / 8.0).powi(2)).sqrt())
            .atan()
            .to_degrees();
        assert!((horn_slope_deg(w, cell(1.0)) - expect).abs() < 1e-12);
    }

    #[test]
    fn missing_neighbours_take_the_centre_value() {
        // Right column missing: it becomes e = 0, so dz/dx = (0 - (-1 -2 -1))/8 = 0.5.
        let n = f64::NAN;
        let w = [-1.0, 0.0, n, -1.0, 0.0, n, -1.0, 0.0, n];
        assert!((horn_slope_deg(w, cell(1.0)) - 0.5f64.atan().to_degrees()).abs() < 1e-12);
        // All neighbours missing: flat.
        assert_eq!(
            horn_slope_deg([n, n, n, n, 7.0, n, n, n, n], cell(1.0)),
            0.0
        );
    }

    #[test]
    fn padded_buffer_edges_follow_the_rule() {
        // A 1×1 raster: its padded buffer is NaN all round, so slope is 0.
        let n = f64::NAN;
        let z = [n, n, n, n, 3.0, n, n, n, n];
        assert_eq!(slope_degrees(&z, 3, 3, cell(1.0)), vec![0.0]);
    }
}
