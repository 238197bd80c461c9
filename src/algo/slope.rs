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
    degrees_of_tan_sq(horn_tan_sq(w, cell))
}

/// The slope in degrees whose squared tangent is `t2` (≥ 0, or NaN): `atan(√t2)` in degrees,
/// by [`atan_nonneg`], the one arctangent every slope in degrees goes through.
#[inline(always)]
pub fn degrees_of_tan_sq(t2: f64) -> f64 {
    atan_nonneg(t2.sqrt()).to_degrees()
}

/// `atan(x)` for `x ≥ 0` (NaN gives NaN, +∞ gives π/2), from selects, divisions and
/// multiplications only, so that a loop over a row of pixels vectorises (the library's `atan`
/// is a call per pixel; in pass 1 with `--zones` it was a third of the slope sums' cost). It is
/// Cephes' method (S. L. Moshier): reduce to `[0, 0.66]` by `atan x = π/2 − atan(1/x)` above
/// `tan(3π/8)` and `atan x = π/4 + atan((x−1)/(x+1))` above 0.66, then
/// `atan t = t + t·z·P(z)/Q(z)`, `z = t²`; within 2 ulp of the library's `atan`
/// (`atan_nonneg_matches_the_library`). No fused multiply-add: every instruction set gives the
/// same bits.
#[inline(always)]
pub fn atan_nonneg(x: f64) -> f64 {
    const T3P8: f64 = 2.414_213_562_373_095; // tan(3π/8) = 1 + √2
    const MOREBITS: f64 = 6.123_233_995_736_766e-17; // π/2 − FRAC_PI_2
    let big = x > T3P8;
    let mid = x > 0.66;
    let num = if big {
        -1.0
    } else if mid {
        x - 1.0
    } else {
        x
    };
    let den = if big {
        x
    } else if mid {
        x + 1.0
    } else {
        1.0
    };
    let t = num / den;
    let (base, more) = if big {
        (std::f64::consts::FRAC_PI_2, MOREBITS)
    } else if mid {
        (std::f64::consts::FRAC_PI_4, 0.5 * MOREBITS)
    } else {
        (0.0, 0.0)
    };
    let z = t * t;
    let p = (((-8.750_608_600_031_904e-1 * z - 1.615_753_718_733_365e1) * z
        - 7.500_855_792_314_705e1)
        * z
        - 1.228_866_684_490_136_2e2)
        * z
        - 6.485_021_904_942_025e1;
    let q = ((((z + 2.485_846_490_142_306_3e1) * z + 1.650_270_098_316_988_5e2) * z
        + 4.328_810_604_912_903e2)
        * z
        + 4.853_903_996_359_137e2)
        * z
        + 1.945_506_571_482_614e2;
    let r = t * z * (p / q) + t;
    // +∞: t = −1/∞ = −0, and the sum is π/2 exactly as the library gives.
    base + (r + more)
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
    fn atan_nonneg_matches_the_library() {
        // Uniform over the three ranges and their borders, and log-spaced over 20 decades.
        let uniform = (0..300_000).map(|i| i as f64 * 1e-5);
        let logs = (0..200_000).map(|i| 10f64.powf(-10.0 + i as f64 * 1e-4));
        let mut worst = 0.0f64;
        for x in uniform.chain(logs) {
            let (ours, lib) = (atan_nonneg(x), x.atan());
            let ulps = (ours - lib).abs() / (lib.abs() * f64::EPSILON).max(f64::MIN_POSITIVE);
            worst = worst.max(ulps);
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(atan_nonneg(0.0), 0.0);
        assert_eq!(atan_nonneg(f64::INFINITY), std::f64::consts::FRAC_PI_2);
        assert!(atan_nonneg(f64::NAN).is_nan());
        assert_eq!(atan_nonneg(1.0), std::f64::consts::FRAC_PI_4);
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
