//! The radius filter and the zones pass on several threads (the engine's driver, one reader
//! per worker): equal to the brute-force oracle and to one thread, for random class maps, tile
//! sizes and thread counts. Zone ids must not depend on the order tiles finish in.

use landing_sites::grid::TileGrid;
use landing_sites::radius::{filter_on, RadiusRun};
use landing_sites::{CellSize, Connectivity, Threads};
use proptest::prelude::*;

mod common;
use common::radius_oracle as oracle;
use common::zones::{
    components, covers, quiet, reader, zones_kept, zones_on, zones_spilling, MemoryStore, Zones,
};

fn classes() -> impl Strategy<Value = (usize, usize, Vec<u8>)> {
    (1usize..40, 1usize..40).prop_flat_map(|(w, h)| {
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

fn radius_on(c: &[u8], w: usize, h: usize, tile: usize, r: f64, threads: usize) -> Vec<u8> {
    let grid = TileGrid::new(w, h, tile).unwrap();
    let cell = CellSize::new(1.0, 1.0).unwrap();
    let mut out = vec![u8::MAX; w * h];
    let open = || Ok(reader(c, w));
    filter_on(
        &RadiusRun {
            grid,
            cell,
            connectivity: Connectivity::Eight,
            min_radius_m: r,
            threads: Threads::new(threads).unwrap(),
            mode: quiet(),
            open: &open,
        },
        &mut |rect, got| {
            for y in 0..rect.h {
                out[(rect.y + y) * w + rect.x..(rect.y + y) * w + rect.x + rect.w]
                    .copy_from_slice(&got[y * rect.w..(y + 1) * rect.w]);
            }
            Ok(())
        },
    )
    .unwrap();
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 150, ..ProptestConfig::default() })]

    #[test]
    fn parallel_radius_filter_equals_brute_force(
        (w, h, c) in classes(), tile in 3usize..30, r in 0.5f64..4.0, threads in 2usize..5
    ) {
        prop_assert_eq!(radius_on(&c, w, h, tile, r, threads), oracle(&c, w, h, 1.0, 1.0, r));
    }

    #[test]
    fn parallel_zones_equal_one_thread_and_outline_exactly_their_pixels(
        (w, h, c) in classes(), tile in 3usize..30, threads in 2usize..5, four in any::<bool>(),
        budget in 0usize..400
    ) {
        let conn = if four { Connectivity::Four } else { Connectivity::Eight };
        let one = zones_on(&c, w, h, tile, 1, conn);
        let many = zones_on(&c, w, h, tile, threads, conn);
        prop_assert_eq!(&many, &one, "ids, statistics and polygons");
        // Outline pieces of open zones beyond `budget` bytes through the spill file.
        let spilled = zones_spilling(&c, (w, h), (tile, threads), conn, budget);
        prop_assert_eq!(&spilled, &one, "the same zones through the spill file");
        // Other tiles, same zones with the same ids (emitted in another order).
        let whole = zones_on(&c, w, h, w.max(h).max(3), 1, conn);
        let key = |z: &Zones| {
            let mut k: Vec<_> = z.iter().map(|(id, s, p)| (*id, s.pixels, p.clone())).collect();
            k.sort_by_key(|a| a.0);
            k
        };
        prop_assert_eq!(key(&many), key(&whole));
        // One zone per landing component, named by its first pixel (1 + row × w + column),
        // whose polygons cover exactly its pixels.
        let (comp, n) = components(&c, w, h, conn);
        prop_assert_eq!(many.len(), n);
        for (id, z, polys) in many.iter() {
            prop_assert!(comp[(*id - 1) as usize] != 0, "zone {} names a landing pixel", id);
            let first = (0..w * h).find(|&i| comp[i] == comp[(*id - 1) as usize]).unwrap();
            prop_assert_eq!(*id as usize, first + 1, "the id is the first pixel");
            let (r, col) = (z.first.0 as usize, z.first.1 as usize);
            let own = comp[r * w + col];
            for y in 0..h {
                for x in 0..w {
                    prop_assert_eq!(covers(polys, x, y), comp[y * w + x] == own, "pixel {},{}", x, y);
                }
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Kept zones (`--state`): after random edits — single pixels, blocks on seams and at
    /// corners, which merge, split, create and remove zones — a run reusing the zones kept from
    /// the first equals a clean run on the edited map, for every tile size and thread count;
    /// an unchanged map reuses every tile, and new input keys (a changed DSM) none.
    #[test]
    fn kept_zones_after_edits_equal_a_clean_run(
        (w, h, c) in classes(), tile in 3usize..30, threads in 1usize..4, four in any::<bool>(),
        edits in prop::collection::vec((0usize..1000, 0usize..1000, 0usize..6, 0u8..3), 1..6),
        block in 1usize..12,
    ) {
        let conn = if four { Connectivity::Four } else { Connectivity::Eight };
        let store = MemoryStore::default();
        let first = zones_kept(&c, w, h, tile, threads, conn, Some((&store, 7, block))).0;
        let sorted = |mut z: Zones| { z.sort_by_key(|a| a.0); z };
        let (again, reused) = zones_kept(&c, w, h, tile, threads, conn, Some((&store, 7, block)));
        let tiles = w.div_ceil(tile) * h.div_ceil(tile);
        prop_assert_eq!(reused as usize, tiles, "nothing changed: every tile reused");
        prop_assert_eq!(sorted(again), sorted(first.clone()));
        let mut edited = c.clone();
        for (x, y, size, value) in edits {
            let (x0, y0) = (x % w, y % h);
            for yy in y0..(y0 + size).min(h) {
                for xx in x0..(x0 + size).min(w) {
                    edited[yy * w + xx] = [1u8, 2, 3][value as usize];
                }
            }
        }
        let (kept, _) = zones_kept(&edited, w, h, tile, threads, conn, Some((&store, 7, block)));
        let clean = zones_on(&edited, w, h, tile, 1, conn);
        prop_assert_eq!(sorted(kept), sorted(clean.clone()));
        let (other_inputs, reused) = zones_kept(&edited, w, h, tile, threads, conn, Some((&store, 8, block)));
        prop_assert_eq!(reused, 0, "new input keys: every tile recomputed");
        prop_assert_eq!(sorted(other_inputs), sorted(clean));
    }
}

/// One huge flat field: its inscribed radius is past the zones pass's halo cap, so it is
/// reported as the cap (513 cells), the same for every tile size — and the windows never grow
/// to the whole raster.
#[test]
fn a_field_larger_than_the_halo_cap_reports_the_cap_for_every_tile_size() {
    let (w, h) = (1300, 1200);
    let c = vec![1u8; w * h];
    let cap = landing_sites::zones::radius_cap_m(CellSize::new(1.0, 1.0).unwrap());
    assert_eq!(cap, 513.0);
    let mut seen = Vec::new();
    for (tile, threads) in [(250, 2), (1300, 1), (333, 3)] {
        let stats = zones_on(&c, w, h, tile, threads, Connectivity::Eight);
        assert_eq!(stats.len(), 1);
        let z = stats[0].1;
        assert_eq!(z.max_d2, cap * cap, "tile {tile}");
        seen.push((z.touchdown, z.pixels));
    }
    assert!(seen.windows(2).all(|p| p[0] == p[1]), "{seen:?}");
}
