//! Horn slope against an independent implementation: `gdaldem slope` on the same real rasters.
//! SPEC: interior cells equal gdaldem to float rounding (gdaldem writes Float32).

mod common;

use std::path::Path;

use common::{read, sh};
use landing_sites::slope::slope_degrees;
use landing_sites::CellSize;

/// Our kernel over a whole raster: pad with a NaN ring, NaN for nodata.
fn our_slope(values: &[f64], w: usize, h: usize, cell: CellSize) -> Vec<f64> {
    let (pw, ph) = (w + 2, h + 2);
    let mut z = vec![f64::NAN; pw * ph];
    for y in 0..h {
        z[(y + 1) * pw + 1..(y + 1) * pw + 1 + w].copy_from_slice(&values[y * w..(y + 1) * w]);
    }
    slope_degrees(&z, pw, ph, cell)
}

/// How far gdaldem's own arithmetic may stray: it sums the window in float32, so each of the
/// two gradient sums carries up to ~8 float32 roundings of terms as large as the elevations.
fn float32_bound(win: &[f64; 9], cell: CellSize) -> f64 {
    let eps = f32::EPSILON as f64;
    let m = win
        .iter()
        .filter(|v| !v.is_nan())
        .fold(0.0f64, |a, v| a.max(v.abs()));
    let dg = 8.0 * 4.0 * m * eps / (8.0 * cell.dx().min(cell.dy()));
    // d(atan g)/dg ≤ 1, in degrees; plus float32 rounding of the output itself.
    dg.to_degrees() + 90.0 * eps
}

/// Compares interior pixels (not on the raster border) where both have a value; returns how many.
/// Ours (float64) must be within 1e-4° plus gdaldem's float32 rounding bound, and Horn's formula
/// in gdaldem's float32 arithmetic within 1e-4° with no allowance.
fn compare(dem: &Path, extra: &[&str]) -> usize {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("slope.tif");
    let mut args = vec!["slope", dem.to_str().unwrap(), out.to_str().unwrap()];
    args.extend_from_slice(extra);
    sh("gdaldem", &args);
    let input = read(dem);
    let theirs = read(&out);
    let cell = CellSize::new(input.gt[1].abs(), input.gt[5].abs()).unwrap();
    let ours = our_slope(&input.values, input.w, input.h, cell);
    let mut compared = 0;
    for y in 1..input.h - 1 {
        for x in 1..input.w - 1 {
            let i = y * input.w + x;
            let (a, b) = (ours[i], theirs.values[i]);
            if input.values[i].is_nan() {
                assert!(a.is_nan(), "({x},{y}) invalid centre must have no slope");
                continue;
            }
            assert!(!b.is_nan(), "gdaldem has no slope at valid ({x},{y})");
            let mut win = [0.0; 9];
            for (k, v) in win.iter_mut().enumerate() {
                *v = input.values[(y + k / 3 - 1) * input.w + x + k % 3 - 1];
            }
            let tol = 1e-4 + float32_bound(&win, cell);
            assert!(
                (a - b).abs() < tol,
                "({x},{y}): ours {a} gdaldem {b} tolerance {tol}"
            );
            let emulated = horn_f32(&win, cell);
            assert!(
                (emulated - b).abs() < 1e-4,
                "({x},{y}): float32 Horn {emulated} gdaldem {b}"
            );
            compared += 1;
        }
    }
    compared
}

/// Horn's formula evaluated the way gdaldem does, on a float32 window with float32 sums: this
/// shows the residual between us and gdaldem is its float32 arithmetic, not a different formula.
fn horn_f32(win: &[f64; 9], cell: CellSize) -> f64 {
    let e = win[4] as f32;
    let w: Vec<f32> = win
        .iter()
        .map(|&v| if v.is_nan() { e } else { v as f32 })
        .collect();
    let gx = ((w[2] + w[5] + w[5] + w[8]) - (w[0] + w[3] + w[3] + w[6])) as f64 / (8.0 * cell.dx());
    let gy = ((w[6] + w[7] + w[7] + w[8]) - (w[0] + w[1] + w[1] + w[2])) as f64 / (8.0 * cell.dy());
    (gx * gx + gy * gy).sqrt().atan().to_degrees()
}

#[test]
fn float32_dsm_matches_gdaldem() {
    let src = common::data("umep_goteborg_kronenhuset/DSM_KRbig.tif");
    assert_eq!(compare(&src, &[]), 232 * 221);
}

#[test]
fn float64_dsm_with_1m_and_2m_cells_matches_gdaldem() {
    for (name, n) in [
        ("umep_athens/DSM.tif", 398 * 398),
        ("umep_gvc/DSM_GVC_1m.tif", 178 * 178),
        ("umep_gustav_adolfs/DSM_GA.tif", 114 * 102),
    ] {
        assert_eq!(compare(&common::data(name), &[]), n, "{name}");
    }
}

#[test]
fn nodata_neighbours_take_the_centre_value_like_gdaldem() {
    // Punch holes into a real DSM; gdaldem -compute_edges replaces nodata neighbours by the
    // centre value, as SPEC.md does.
    let dir = tempfile::tempdir().unwrap();
    let holed = dir.path().join("holed.tif");
    let src = common::data("umep_goteborg_kronenhuset/DSM_KRbig.tif");
    sh(
        "gdal_calc.py",
        &[
            "-A",
            src.to_str().unwrap(),
            "--outfile",
            holed.to_str().unwrap(),
            "--NoDataValue=-9999",
            "--type=Float32",
            "--calc",
            "where((((A*7).astype(int)) % 13) == 0, -9999, A)",
            "--quiet",
        ],
    );
    let r = read(&holed);
    let holes = r.values.iter().filter(|v| v.is_nan()).count();
    assert!(holes > 1000, "expected holes, got {holes}");
    let n = compare(&holed, &["-compute_edges"]);
    assert!(n > 40_000, "compared {n}");
}
