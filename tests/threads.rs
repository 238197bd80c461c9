//! The radius filter and the zones pass on several threads (the engine's driver, one reader
//! per worker): equal to the brute-force oracle and to one thread, for random class maps, tile
//! sizes and thread counts. Zone ids must not depend on the order tiles finish in.

use std::collections::HashMap;

use landing_sites::grid::{Rect, TileGrid, TileId};
use landing_sites::radius::filter_on;
use landing_sites::zones::{zone_pass, Closures, ZoneRun, ZoneStats};
use landing_sites::{CellSize, Threads};
use proptest::prelude::*;

mod common;
use common::radius_oracle as oracle;

type Read<'a> = Box<dyn FnMut(Rect) -> landing_sites::Result<Vec<u8>> + Send + 'a>;

/// A reader of `classes` (row-major, `w` wide) for one worker.
fn reader(classes: &[u8], w: usize) -> Read<'_> {
    Box::new(move |rect: Rect| {
        Ok((rect.y..rect.y + rect.h)
            .flat_map(|y| classes[y * w + rect.x..y * w + rect.x + rect.w].to_vec())
            .collect())
    })
}

fn quiet() -> landing_sites::engine::progress::Mode {
    landing_sites::engine::progress::Mode::Quiet
}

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
        grid,
        cell,
        r,
        Threads::new(threads).unwrap(),
        quiet(),
        &open,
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

/// Every zone (id → statistics) and every pixel's zone id, on `threads` threads.
fn zones_on(
    c: &[u8],
    w: usize,
    h: usize,
    tile: usize,
    threads: usize,
) -> (Vec<(u32, ZoneStats)>, Vec<u32>) {
    let grid = TileGrid::new(w, h, tile).unwrap();
    let slope: Vec<f64> = (0..w * h).map(|i| ((i * 37) % 23) as f64 * 0.5).collect();
    let slope = &slope;
    let open_zones = || {
        Ok(Closures {
            read: reader(c, w),
            slope: move |id: TileId| -> landing_sites::Result<Vec<f64>> {
                let r = grid.core(id);
                Ok((r.y..r.y + r.h)
                    .flat_map(|y| slope[y * w + r.x..y * w + r.x + r.w].to_vec())
                    .collect())
            },
        })
    };
    let open_classes = || Ok(reader(c, w));
    let run = ZoneRun {
        grid,
        cell: CellSize::new(1.0, 1.0).unwrap(),
        threads: Threads::new(threads).unwrap(),
        mode: quiet(),
        open_zones: &open_zones,
        open_classes: &open_classes,
    };
    let mut stats = Vec::new();
    let mut ids = vec![u32::MAX; w * h];
    zone_pass(
        &run,
        &mut |id, z| {
            stats.push((id, *z));
            Ok(())
        },
        &mut |rect, got| {
            for y in 0..rect.h {
                ids[(rect.y + y) * w + rect.x..(rect.y + y) * w + rect.x + rect.w]
                    .copy_from_slice(&got[y * rect.w..(y + 1) * rect.w]);
            }
            Ok(())
        },
    )
    .unwrap();
    (stats, ids)
}

/// Connected components of class 1 (8-connected) by flood fill: the number of zones.
fn components(c: &[u8], w: usize, h: usize) -> usize {
    let mut seen = vec![false; w * h];
    let mut n = 0;
    for start in 0..w * h {
        if c[start] != 1 || seen[start] {
            continue;
        }
        n += 1;
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(i) = stack.pop() {
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if c[j] == 1 && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
    }
    n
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
    fn parallel_zones_equal_one_thread_ids_and_all(
        (w, h, c) in classes(), tile in 3usize..30, threads in 2usize..5
    ) {
        let (one_stats, one_ids) = zones_on(&c, w, h, tile, 1);
        let (stats, ids) = zones_on(&c, w, h, tile, threads);
        prop_assert_eq!(&ids, &one_ids);
        prop_assert_eq!(stats.len(), one_stats.len());
        let by_id: HashMap<u32, ZoneStats> = one_stats.into_iter().collect();
        for (id, z) in &stats {
            prop_assert_eq!(Some(z), by_id.get(id));
        }
        // One id per landing component, 1..=n, every landing pixel labelled.
        prop_assert_eq!(stats.len(), components(&c, w, h));
        for (i, &id) in ids.iter().enumerate() {
            prop_assert_eq!(id != 0, c[i] == 1);
            prop_assert!(id as usize <= stats.len());
        }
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
        let (stats, _) = zones_on(&c, w, h, tile, threads);
        assert_eq!(stats.len(), 1);
        let z = stats[0].1;
        assert_eq!(z.max_d2, cap * cap, "tile {tile}");
        seen.push((z.touchdown, z.pixels));
    }
    assert!(seen.windows(2).all(|p| p[0] == p[1]), "{seen:?}");
}
