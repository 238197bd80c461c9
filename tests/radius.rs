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
