//! `--min-radius`: the tiled distance-transform filter against brute force, for random class
//! maps, radii, cell sizes and tile sizes (seam exactness again).

use landing_sites::grid::{Rect, TileGrid};
use landing_sites::radius::{distance_sq, filter};
use landing_sites::CellSize;
use proptest::prelude::*;

mod common;
use common::radius_oracle as oracle;

fn run(classes: &[u8], w: usize, h: usize, tile: usize, cell: CellSize, r: f64) -> Vec<u8> {
    let grid = TileGrid::new(w, h, tile).unwrap();
    let mut out = vec![u8::MAX; w * h];
    let read = |rect: Rect| -> landing_sites::Result<Vec<u8>> {
        Ok((rect.y..rect.y + rect.h)
            .flat_map(|y| classes[y * w + rect.x..y * w + rect.x + rect.w].to_vec())
            .collect())
    };
    filter(grid, cell, r, read, |rect, c| {
        for y in 0..rect.h {
            out[(rect.y + y) * w + rect.x..(rect.y + y) * w + rect.x + rect.w]
                .copy_from_slice(&c[y * rect.w..(y + 1) * rect.w]);
        }
        Ok(())
    })
    .unwrap();
    out
}

fn classes() -> impl Strategy<Value = (usize, usize, Vec<u8>)> {
    (1usize..28, 1usize..28).prop_flat_map(|(w, h)| {
        // Mostly landing, with scattered obstacles of every class.
        (
            Just(w),
            Just(h),
            proptest::collection::vec(
                prop_oneof![8 => Just(1u8), 1 => Just(2u8), 1 => Just(3u8), 1 => Just(0u8)],
                w * h,
            ),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn tiled_filter_equals_brute_force((w, h, c) in classes(), tile in 3usize..40, r in 0.5f64..4.0, half in any::<bool>()) {
        let d = if half { 0.5 } else { 1.0 };
        let cell = CellSize::new(d, d).unwrap();
        prop_assert_eq!(run(&c, w, h, tile, cell, r), oracle(&c, w, h, d, d, r));
    }
}

#[test]
fn distance_transform_matches_brute_force_with_rectangular_cells() {
    let (w, h) = (13, 9);
    let free: Vec<bool> = (0..w * h).map(|i| (i * 7919) % 11 != 0).collect();
    let cell = CellSize::new(2.0, 0.5).unwrap();
    let d2 = distance_sq(&free, w, h, cell);
    for y in 0..h {
        for x in 0..w {
            let want = (0..w * h)
                .filter(|&j| !free[j])
                .map(|j| {
                    ((j % w) as f64 - x as f64).powi(2) * 4.0
                        + ((j / w) as f64 - y as f64).powi(2) * 0.25
                })
                .fold(f64::INFINITY, f64::min);
            assert!(
                (d2[y * w + x] - want).abs() < 1e-9,
                "({x},{y}) {} vs {want}",
                d2[y * w + x]
            );
        }
    }
}

#[test]
fn a_long_narrow_lane_fails_and_a_square_field_passes() {
    // A 3-pixel-wide, 60-pixel lane (180 m² at 1 m) and a 15 × 15 field, on steep ground.
    let (w, h) = (70, 30);
    let mut c = vec![2u8; w * h];
    for y in 2..5 {
        for x in 5..65 {
            c[y * w + x] = 1;
        }
    }
    for y in 10..25 {
        for x in 20..35 {
            c[y * w + x] = 1;
        }
    }
    let out = run(&c, w, h, 16, CellSize::new(1.0, 1.0).unwrap(), 4.0);
    assert_eq!(out[3 * w + 30], 2, "the lane holds no disc of 4 m");
    assert_eq!(out[17 * w + 27], 1, "the field does");
}

/// Per zone (keyed by first pixel): pixels, max squared distance, touchdown, mean and max slope.
type ZoneTruth = std::collections::HashMap<(u32, u32), (u64, f64, (u32, u32), f64, f64)>;

/// Brute-force zone statistics: flood fill, distances to every obstacle (with the outside ring).
fn zones_oracle(c: &[u8], w: usize, h: usize, d: f64, slope: &[f64]) -> ZoneTruth {
    let (wi, hi) = (w as isize, h as isize);
    let obstacle =
        |x: isize, y: isize| x < 0 || y < 0 || x >= wi || y >= hi || c[(y * wi + x) as usize] != 1;
    let mut obs = vec![];
    for y in -1..=hi {
        for x in -1..=wi {
            if obstacle(x, y) {
                obs.push((x, y));
            }
        }
    }
    let d2 = |x: isize, y: isize| {
        obs.iter()
            .map(|&(ox, oy)| (((ox - x) as f64) * d).powi(2) + (((oy - y) as f64) * d).powi(2))
            .fold(f64::INFINITY, f64::min)
    };
    let mut seen = vec![false; w * h];
    let mut out = std::collections::HashMap::new();
    for start in 0..w * h {
        if c[start] != 1 || seen[start] {
            continue;
        }
        seen[start] = true;
        let mut m = vec![start];
        let mut k = 0;
        while k < m.len() {
            let p = m[k];
            k += 1;
            let (x, y) = ((p % w) as isize, (p / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    if !obstacle(x + dx, y + dy) {
                        let q = ((y + dy) * wi + x + dx) as usize;
                        if !seen[q] {
                            seen[q] = true;
                            m.push(q);
                        }
                    }
                }
            }
        }
        m.sort();
        let first = ((m[0] / w) as u32, (m[0] % w) as u32);
        let (mut best, mut at) = (f64::NEG_INFINITY, (0, 0));
        for &p in &m {
            let v = d2((p % w) as isize, (p / w) as isize);
            if v > best {
                best = v;
                at = ((p / w) as u32, (p % w) as u32);
            }
        }
        let mean_slope = m.iter().map(|&p| slope[p]).sum::<f64>() / m.len() as f64;
        let max_slope = m
            .iter()
            .map(|&p| slope[p])
            .fold(f64::NEG_INFINITY, f64::max);
        out.insert(first, (m.len() as u64, best, at, mean_slope, max_slope));
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn zone_statistics_equal_brute_force_for_every_tile_size((w, h, c) in classes(), tile in 3usize..40, half in any::<bool>()) {
        let d = if half { 0.5 } else { 1.0 };
        let cell = CellSize::new(d, d).unwrap();
        let slope: Vec<f64> = (0..w * h).map(|i| ((i * 37) % 23) as f64 * 0.5).collect();
        let grid = TileGrid::new(w, h, tile).unwrap();
        let read = |rect: Rect| -> landing_sites::Result<Vec<u8>> {
            Ok((rect.y..rect.y + rect.h).flat_map(|y| c[y * w + rect.x..y * w + rect.x + rect.w].to_vec()).collect())
        };
        let tile_slope = |id: landing_sites::grid::TileId| -> landing_sites::Result<Vec<f64>> {
            let r = grid.core(id);
            Ok((r.y..r.y + r.h).flat_map(|y| slope[y * w + r.x..y * w + r.x + r.w].to_vec()).collect())
        };
        let got = landing_sites::zones::zone_stats(grid, cell, read, tile_slope).unwrap();
        let want = zones_oracle(&c, w, h, d, &slope);
        prop_assert_eq!(got.len(), want.len());
        for (k, z) in &got {
            let (n, d2, at, mean, max) = want[k];
            prop_assert_eq!(z.pixels, n);
            prop_assert!((z.max_d2 - d2).abs() < 1e-9, "{:?}: {} vs {}", k, z.max_d2, d2);
            prop_assert_eq!(z.touchdown, at);
            prop_assert!((z.mean_slope_deg() - mean).abs() < 1e-9);
            prop_assert_eq!(z.slope_max, max);
        }
    }
}

#[test]
fn a_large_field_grows_the_halo_until_the_radius_is_exact() {
    // 150 × 120 of landing with two small obstacles: the inscribed disc (radius ~50 px) is far
    // larger than the first halo, so tiles of 32 px must widen their windows.
    let (w, h) = (150, 120);
    let mut c = vec![1u8; w * h];
    c[30 * w + 40] = 3;
    c[90 * w + 120] = 2;
    let slope = vec![1.0; w * h];
    let want = zones_oracle(&c, w, h, 1.0, &slope);
    let grid = TileGrid::new(w, h, 32).unwrap();
    let read = |rect: Rect| -> landing_sites::Result<Vec<u8>> {
        Ok((rect.y..rect.y + rect.h)
            .flat_map(|y| c[y * w + rect.x..y * w + rect.x + rect.w].to_vec())
            .collect())
    };
    let got =
        landing_sites::zones::zone_stats(grid, CellSize::new(1.0, 1.0).unwrap(), read, |id| {
            Ok(vec![1.0; grid.core(id).len()])
        })
        .unwrap();
    assert_eq!(got.len(), 1);
    let z = got.values().next().unwrap();
    let (n, d2, at, _, _) = want[&z.first];
    assert_eq!((z.pixels, z.touchdown), (n, at));
    assert!(
        (z.max_d2 - d2).abs() < 1e-9 && d2 > 40.0 * 40.0,
        "{} vs {d2}",
        z.max_d2
    );
}
