//! The radius filter and the zones pass on several threads (the engine's driver, one reader
//! per worker): equal to the brute-force oracle and to one thread, for random class maps, tile
//! sizes and thread counts. Zone ids must not depend on the order tiles finish in.

use landing_sites::grid::{Rect, TileGrid, TileId};
use landing_sites::radius::filter_on;
use landing_sites::algo::outline::Polygon;
use landing_sites::zones::{zone_pass, Closures, ZoneRun, ZoneStats};
use landing_sites::{CellSize, Connectivity, Threads};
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
        landing_sites::Connectivity::Eight,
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

/// Every zone in id order: id, statistics, polygons (pixel corners), at `conn`.
type Zones = Vec<(u32, ZoneStats, Vec<Polygon>)>;

fn zones_on(c: &[u8], w: usize, h: usize, tile: usize, threads: usize, conn: Connectivity) -> Zones {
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
    let run = ZoneRun {
        grid,
        cell: CellSize::new(1.0, 1.0).unwrap(),
        connectivity: conn,
        threads: Threads::new(threads).unwrap(),
        mode: quiet(),
        open_zones: &open_zones,
    };
    let mut zones = Vec::new();
    zone_pass(&run, &mut |z| {
        zones.push((z.id, *z.stats, z.polygons.to_vec()));
        Ok(())
    })
    .unwrap();
    zones
}

/// Whether pixel centre `(x + ½, y + ½)` is inside the polygons (even-odd over all rings).
fn covers(polys: &[Polygon], x: usize, y: usize) -> bool {
    let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
    let mut inside = false;
    for ring in polys.iter().flat_map(|p| std::iter::once(&p.outer).chain(&p.holes)) {
        for i in 0..ring.len() {
            let (a, b) = (ring[i], ring[(i + 1) % ring.len()]);
            let (ax, ay, by) = (a.0 as f64, a.1 as f64, b.1 as f64);
            if a.0 == b.0 && ax > px && (ay < py) != (by < py) {
                inside = !inside;
            }
        }
    }
    inside
}

/// Connected components of class 1 at `conn` by flood fill: each pixel's component (0 off
/// the landing class, else 1..=n) and n.
fn components(c: &[u8], w: usize, h: usize, conn: Connectivity) -> (Vec<usize>, usize) {
    let mut seen = vec![0usize; w * h];
    let mut n = 0;
    for start in 0..w * h {
        if c[start] != 1 || seen[start] != 0 {
            continue;
        }
        n += 1;
        let mut stack = vec![start];
        seen[start] = n;
        while let Some(i) = stack.pop() {
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    let diagonal = dx != 0 && dy != 0;
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    if diagonal && conn == Connectivity::Four {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if c[j] == 1 && seen[j] == 0 {
                        seen[j] = n;
                        stack.push(j);
                    }
                }
            }
        }
    }
    (seen, n)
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
        (w, h, c) in classes(), tile in 3usize..30, threads in 2usize..5, four in any::<bool>()
    ) {
        let conn = if four { Connectivity::Four } else { Connectivity::Eight };
        let one = zones_on(&c, w, h, tile, 1, conn);
        let many = zones_on(&c, w, h, tile, threads, conn);
        prop_assert_eq!(&many, &one, "ids, statistics and polygons");
        // Other tiles, same zones (as a set: ids follow the tiles).
        let whole = zones_on(&c, w, h, w.max(h), 1, conn);
        let key = |z: &Zones| {
            let mut k: Vec<_> = z.iter().map(|(_, s, p)| (s.first, s.pixels, p.clone())).collect();
            k.sort_by(|a, b| a.0.cmp(&b.0));
            k
        };
        prop_assert_eq!(key(&many), key(&whole));
        // One zone per landing component, 1..=n, whose polygons cover exactly its pixels.
        let (comp, n) = components(&c, w, h, conn);
        prop_assert_eq!(many.len(), n);
        for (k, (id, z, polys)) in many.iter().enumerate() {
            prop_assert_eq!(*id as usize, k + 1);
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
