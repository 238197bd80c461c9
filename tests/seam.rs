//! THE invariant (SPEC "Seam exactness"): for random rasters, masks, parameters, tile sizes and
//! thread counts, the tiled engine equals the whole-raster oracle pixel for pixel.

mod common;

use common::{oracle, Spec};
use landing_sites::engine::{
    run_in_memory, run_inputs_in_memory, Excluding, MemoryInputs, SinglePrecision,
};
use landing_sites::grid::{Rect, Window};
use landing_sites::{CellSize, Connectivity, DsmGaps, Order, Params};
use proptest::prelude::*;

/// A random scene: terrain from a few levels (so both flat runs and steep steps occur), objects,
/// DSM heights under the ground, and nodata holes in either model.
fn scene() -> impl Strategy<Value = (usize, usize, Vec<f64>, Vec<f64>)> {
    (1usize..48, 1usize..48).prop_flat_map(|(w, h)| {
        let n = w * h;
        (
            Just(w),
            Just(h),
            proptest::collection::vec((0u8..8, 0u8..20, 0u8..40, 0u8..30), n),
        )
            .prop_map(|(w, h, cells)| {
                let mut dsm = Vec::with_capacity(w * h);
                let mut dtm = Vec::with_capacity(w * h);
                for (level, obj, hole, dtm_hole) in cells {
                    // Mostly gentle ground, sometimes a 1 m step: slopes straddle 10°.
                    let t = if level < 6 {
                        f64::from(level) * 0.02
                    } else {
                        f64::from(level) - 5.0
                    };
                    // Sometimes an object; sometimes a DSM sunk 12 m under the ground (an
                    // undeclared fill value), which step 1 takes as a DSM gap.
                    let s = t + match obj {
                        0 => 2.0,
                        1 => -12.0,
                        _ => 0.0,
                    };
                    dtm.push(if dtm_hole == 0 { f64::NAN } else { t });
                    dsm.push(if hole == 0 { f64::NAN } else { s });
                }
                (w, h, dsm, dtm)
            })
    })
}

fn tile_for(choice: u8, w: usize, h: usize, random: usize) -> usize {
    match choice % 6 {
        0 => 3,
        1 => [5, 7, 11, 13][random % 4],
        2 => w.max(h).max(3),
        3 => w.max(h) + 7,
        4 => (w.max(h) / 2).max(3) + 1, // a non-divisor near half
        _ => 3 + random % 40,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn tiled_equals_whole_raster_oracle(
        (w, h, dsm, dtm) in scene(),
        tile_choice in 0u8..6,
        random in 0usize..1000,
        threads in 1usize..=2,
        four in any::<bool>(),
        strict in any::<bool>(),
        min_area in 1.0f64..40.0,
        cell in prop_oneof![Just(1.0f64), Just(0.5), Just(2.0)],
        gaps_ground in any::<bool>(),
    ) {
        let tile = tile_for(tile_choice, w, h, random);
        let conn = if four { Connectivity::Four } else { Connectivity::Eight };
        let order = if strict { Order::Strict } else { Order::Paper };
        let gaps = if gaps_ground { DsmGaps::Ground } else { DsmGaps::NoSurface };
        let params = Params::new(10.0, 0.5, min_area, conn, order).unwrap().with_dsm_gaps(gaps);
        let cs = CellSize::new(cell, cell).unwrap();
        let inputs = MemoryInputs { width: w, height: h, dsm: dsm.clone(), dtm: dtm.clone() };
        let (got, stats) = run_in_memory(&inputs, &params, cs, tile, threads).unwrap();
        let want = oracle(&dsm, &dtm, w, h, Spec {
            dx: cell, dy: cell, min_area, four, strict, gaps_ground, ..Spec::default()
        });
        prop_assert_eq!(&got, &want.classes, "tile {} threads {}", tile, threads);
        prop_assert_eq!(stats.zones, want.zones);
        let mut counts = [0u64; 6];
        for &c in &want.classes { counts[c as usize] += 1; }
        prop_assert_eq!(stats.class_counts, counts);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 150, ..ProptestConfig::default() })]

    /// Float32 inputs are read into f32 windows; on values that are f32 numbers the maps and
    /// counts equal those of f64 windows.
    #[test]
    fn f32_windows_equal_f64_windows(
        (w, h, dsm, dtm) in scene(),
        tile_choice in 0u8..6,
        random in 0usize..1000,
        threads in 1usize..=2,
        strict in any::<bool>(),
        quadtree in any::<bool>(),
    ) {
        let round = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|x| x as f32 as f64).collect() };
        let (dsm, dtm) = (round(dsm), round(dtm));
        let tile = tile_for(tile_choice, w, h, random);
        let order = if strict { Order::Strict } else { Order::Paper };
        let mut params = Params::new(10.0, 0.5, 12.0, Connectivity::Eight, order).unwrap();
        if quadtree {
            let q = landing_sites::Quadtree { max_variance_m2: 0.01, min_block: 1, max_block: 4, merge_tolerance_m: 0.05 };
            params = params.with_quadtree(q).unwrap();
        }
        let cs = CellSize::new(0.5, 0.5).unwrap();
        let inputs = MemoryInputs { width: w, height: h, dsm, dtm };
        let (want, want_stats) = run_in_memory(&inputs, &params, cs, tile, threads).unwrap();
        let single = SinglePrecision(inputs);
        let (got, stats) = run_inputs_in_memory(&single, w, h, &params, cs, tile, threads).unwrap();
        prop_assert_eq!(&got, &want);
        prop_assert_eq!(stats.class_counts, want_stats.class_counts);
        prop_assert_eq!(stats.zones, want_stats.zones);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    /// Exclusion masks (`--exclude`): excluded pixels are class 5 and split zones, exactly as
    /// the whole-raster oracle says, for every tile size and thread count.
    #[test]
    fn exclusions_are_seam_exact(
        (w, h, dsm, dtm) in scene(),
        tile_choice in 0u8..6,
        random in 0usize..1000,
        threads in 1usize..=3,
        strict in any::<bool>(),
        lines in proptest::collection::vec((0usize..48, any::<bool>()), 0..4),
    ) {
        // Excluded rows and columns (roads through fields), plus a scatter.
        let mut excluded = vec![false; w * h];
        for (i, e) in excluded.iter_mut().enumerate() {
            let (x, y) = (i % w, i / w);
            *e = (i * 7919) % 37 == 0
                || lines.iter().any(|&(k, row)| if row { y == k % h } else { x == k % w });
        }
        let tile = tile_for(tile_choice, w, h, random);
        let order = if strict { Order::Strict } else { Order::Paper };
        let params = Params::new(10.0, 0.5, 6.0, Connectivity::Eight, order).unwrap();
        let cs = CellSize::new(1.0, 1.0).unwrap();
        let inputs = Excluding {
            inputs: MemoryInputs { width: w, height: h, dsm: dsm.clone(), dtm: dtm.clone() },
            excluded: excluded.clone(),
        };
        let (got, stats) = run_inputs_in_memory(&inputs, w, h, &params, cs, tile, threads).unwrap();
        let want = common::oracle_excluding(&dsm, &dtm, &excluded, w, h, Spec {
            min_area: 6.0, strict, ..Spec::default()
        });
        prop_assert_eq!(&got, &want.classes, "tile {} threads {}", tile, threads);
        prop_assert_eq!(stats.zones, want.zones);
    }
}

/// A single component snaking through many tiles, whose area only passes the filter when every
/// seam is joined: a tiling bug shows up as class 2 instead of 1.
#[test]
fn a_zone_spanning_many_tiles_is_measured_whole() {
    let (w, h) = (40, 40);
    // Flat ground at 0 everywhere but a comb of 1-pixel-wide walls 3 m high (steep around them),
    // leaving a serpentine corridor.
    let mut dtm = vec![0.0; w * h];
    for x in (4..w).step_by(8) {
        for y in 0..h - 4 {
            dtm[y * w + x] = 3.0;
        }
    }
    for x in (8..w).step_by(8) {
        for y in 4..h {
            dtm[y * w + x] = 3.0;
        }
    }
    let dsm = dtm.clone();
    let want = oracle(
        &dsm,
        &dtm,
        w,
        h,
        Spec {
            min_area: 600.0,
            ..Spec::default()
        },
    );
    assert!(
        want.classes.contains(&1),
        "the corridor should be one large zone"
    );
    let params = Params::new(10.0, 0.5, 600.0, Connectivity::Eight, Order::Paper).unwrap();
    for tile in [3, 4, 5, 7, 9, 16, 39, 40, 64] {
        for threads in [1, 2] {
            let inputs = MemoryInputs {
                width: w,
                height: h,
                dsm: dsm.clone(),
                dtm: dtm.clone(),
            };
            let (got, _) = run_in_memory(
                &inputs,
                &params,
                CellSize::new(1.0, 1.0).unwrap(),
                tile,
                threads,
            )
            .unwrap();
            assert_eq!(got, want.classes, "tile {tile} threads {threads}");
        }
    }
}

/// Diagonal contact across a tile corner joins components with 8-connectivity only.
#[test]
fn corner_contact_follows_connectivity() {
    // Two flat 3×3 blocks of valid ground in a 6×6 raster that is otherwise nodata; they touch
    // only at the corner shared by tiles (0,0) and (1,1) of a 3-pixel grid. Each block is 9 m²,
    // so with min_area 10 m² they are landing only when joined.
    let (w, h) = (6, 6);
    let mut dtm = vec![f64::NAN; w * h];
    for y in 0..3 {
        for x in 0..3 {
            dtm[y * w + x] = 0.0;
            dtm[(y + 3) * w + x + 3] = 0.0;
        }
    }
    let dsm = dtm.clone();
    for (four, expect) in [(false, 1u8), (true, 2u8)] {
        let spec = Spec {
            min_area: 10.0,
            four,
            ..Spec::default()
        };
        let want = oracle(&dsm, &dtm, w, h, spec);
        assert_eq!(want.classes[0], expect, "oracle, four={four}");
        let conn = if four {
            Connectivity::Four
        } else {
            Connectivity::Eight
        };
        let params = Params::new(10.0, 0.5, 10.0, conn, Order::Paper).unwrap();
        let inputs = MemoryInputs {
            width: w,
            height: h,
            dsm: dsm.clone(),
            dtm: dtm.clone(),
        };
        for tile in [3, 4, 6] {
            let (got, stats) =
                run_in_memory(&inputs, &params, CellSize::new(1.0, 1.0).unwrap(), tile, 2).unwrap();
            assert_eq!(got, want.classes, "tile {tile} four={four}");
            assert_eq!(stats.zones, want.zones, "tile {tile} four={four}");
        }
    }
}

/// Whole-raster quadtree oracle: recursive blocks on a global grid, then a flood fill over
/// 4-neighbour candidates whose block means (as f32) differ by at most the tolerance.
fn quadtree_oracle(
    dsm: &[f64],
    dtm: &[f64],
    w: usize,
    h: usize,
    q: landing_sites::Quadtree,
    min_area: f64,
    cell: f64,
) -> Vec<u8> {
    let dsm = &common::sunk_as_gaps(dsm, dtm)[..];
    let valid: Vec<bool> = dtm.iter().map(|t| !t.is_nan()).collect();
    let z = common::fill(dsm, dtm);
    let mut level: Vec<Option<f32>> = vec![None; w * h];
    #[allow(clippy::too_many_arguments)]
    fn block(
        z: &[f64],
        w: usize,
        h: usize,
        x0: usize,
        y0: usize,
        s: usize,
        q: &landing_sites::Quadtree,
        level: &mut [Option<f32>],
    ) {
        let (x1, y1) = ((x0 + s).min(w), (y0 + s).min(h));
        let px: Vec<f64> = (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .map(|(x, y)| z[y * w + x])
            .collect();
        let ok = px.iter().all(|v| !v.is_nan());
        let mean = px.iter().sum::<f64>() / px.len() as f64;
        let var = px.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / px.len() as f64;
        if ok && var <= q.max_variance_m2 {
            for y in y0..y1 {
                for x in x0..x1 {
                    level[y * w + x] = Some(mean as f32);
                }
            }
        } else if s > q.min_block {
            let hs = s / 2;
            for (dx, dy) in [(0, 0), (hs, 0), (0, hs), (hs, hs)] {
                if x0 + dx < x1 && y0 + dy < y1 {
                    block(z, w, h, x0 + dx, y0 + dy, hs, q, level);
                }
            }
        }
    }
    for by in (0..h).step_by(q.max_block) {
        for bx in (0..w).step_by(q.max_block) {
            block(&z, w, h, bx, by, q.max_block, &q, &mut level);
        }
    }
    let tol = q.merge_tolerance_m as f32;
    let mut out = vec![0u8; w * h];
    let mut seen = vec![false; w * h];
    // SPEC step 1 (default): a DSM gap over valid DTM is class 4 and in no zone.
    let gap = |i: usize| valid[i] && dsm[i].is_nan();
    for start in 0..w * h {
        if !valid[start] {
            continue;
        }
        if gap(start) {
            out[start] = 4;
            continue;
        }
        if level[start].is_none() {
            out[start] = 2;
            continue;
        }
        if seen[start] {
            continue;
        }
        seen[start] = true;
        let mut members = vec![start];
        let mut k = 0;
        while k < members.len() {
            let p = members[k];
            k += 1;
            let (x, y) = (p % w, p / w);
            let mut around = vec![];
            if x > 0 {
                around.push(p - 1);
            }
            if x + 1 < w {
                around.push(p + 1);
            }
            if y > 0 {
                around.push(p - w);
            }
            if y + 1 < h {
                around.push(p + w);
            }
            for n in around {
                if let (Some(a), Some(b)) = (level[p], level[n]) {
                    if !seen[n] && !gap(n) && (a - b).abs() <= tol {
                        seen[n] = true;
                        members.push(n);
                    }
                }
            }
        }
        let class = if members.len() as f64 * cell * cell >= min_area {
            1
        } else {
            2
        };
        for m in members {
            out[m] = class;
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn quadtree_tiled_equals_whole_raster_oracle(
        (w, h, dsm, dtm) in scene(),
        tile in 1usize..7,
        threads in 1usize..=2,
        max_block_log in 1u32..4,
        min_area in 1.0f64..30.0,
        var in prop_oneof![Just(0.0f64), Just(0.001), Just(0.05), Just(0.5)],
        tol in prop_oneof![Just(0.0f64), Just(0.05), Just(1.0)],
    ) {
        let max_block = 1usize << max_block_log;
        let q = landing_sites::Quadtree { max_variance_m2: var, min_block: 1, max_block, merge_tolerance_m: tol };
        let params = Params::new(10.0, 0.5, min_area, Connectivity::Eight, Order::Paper).unwrap().with_quadtree(q).unwrap();
        let inputs = MemoryInputs { width: w, height: h, dsm: dsm.clone(), dtm: dtm.clone() };
        // Tile sizes are rounded up to whole root blocks; 1..7 blocks covers smaller and larger than the raster.
        let (got, _) = run_in_memory(&inputs, &params, CellSize::new(1.0, 1.0).unwrap(), tile * max_block, threads).unwrap();
        let want = quadtree_oracle(&dsm, &dtm, w, h, q, min_area, 1.0);
        prop_assert_eq!(got, want, "tile {} max_block {}", tile * max_block, max_block);
    }
}

/// Flat ground crossed by walls (1 m steps on both sides: steep), with a few objects: large
/// flat components that cross several tiles, which moving a wall joins or splits.
/// A wall: its first pixel, whether it runs across (else down), its length.
type Wall = (usize, usize, bool, usize);

fn walled() -> impl Strategy<Value = (usize, usize, Vec<Wall>)> {
    (
        8usize..48,
        8usize..48,
        proptest::collection::vec((0usize..48, 0usize..48, any::<bool>(), 2usize..40), 0..6),
    )
}

fn walls(w: usize, h: usize, list: &[Wall]) -> Vec<f64> {
    let mut dsm = vec![0.0; w * h];
    for (px, py) in list.iter().flat_map(wall_pixels) {
        if px < w && py < h {
            dsm[py * w + px] = 1.0;
        }
    }
    dsm
}

/// The pixels of a wall.
fn wall_pixels(&(x, y, across, len): &Wall) -> impl Iterator<Item = (usize, usize)> {
    (0..len).map(move |k| if across { (x + k, y) } else { (x, y + k) })
}

/// The strict-order configuration the `--state` tests run.
fn state_config(
    w: usize,
    h: usize,
    tile: usize,
    threads: usize,
    min_area: f64,
) -> landing_sites::RunConfig {
    use landing_sites::{engine::progress::Mode, RunConfig, Threads};
    let params = Params::new(10.0, 0.5, min_area, Connectivity::Eight, Order::Strict).unwrap();
    let cs = CellSize::new(1.0, 1.0).unwrap();
    RunConfig::new(
        w,
        h,
        params,
        cs,
        tile,
        Threads::new(threads).unwrap(),
        Mode::Quiet,
    )
    .unwrap()
}

/// The engine on `scratch` (a state's), checked against a clean run in memory: the same map,
/// class counts and zones. Returns its stats.
/// [`MemoryInputs`] whose readers note every rectangle of the inputs they read.
struct Recording<'a> {
    inner: &'a MemoryInputs,
    read: std::sync::Mutex<Vec<Rect>>,
}

struct RecordingReader<'a> {
    inner: landing_sites::engine::memory::MemoryReader<'a>,
    read: &'a std::sync::Mutex<Vec<Rect>>,
}

impl landing_sites::engine::Reader for RecordingReader<'_> {
    fn read<T: landing_sites::algo::sample::Sample>(
        &mut self,
        window: &Window,
        buf: &mut [T],
    ) -> landing_sites::Result<()> {
        self.read.lock().unwrap().push(window.readable().0);
        self.inner.read(window, buf)
    }
    fn read_part<T: landing_sites::algo::sample::Sample>(
        &mut self,
        window: &Window,
        part: (Rect, usize, usize),
        buf: &mut [T],
    ) -> landing_sites::Result<()> {
        self.read.lock().unwrap().push(part.0);
        self.inner.read_part(window, part, buf)
    }
}

impl landing_sites::engine::Inputs for Recording<'_> {
    type Reader<'b>
        = RecordingReader<'b>
    where
        Self: 'b;
    fn reader(
        &self,
        model: landing_sites::engine::Model,
    ) -> landing_sites::Result<RecordingReader<'_>> {
        Ok(RecordingReader {
            inner: self.inner.reader(model)?,
            read: &self.read,
        })
    }
}

fn equals_a_clean_run<I: landing_sites::engine::Inputs>(
    cfg: &landing_sites::RunConfig,
    (inputs, read_through): (&MemoryInputs, &I),
    scratch: &landing_sites::engine::DirScratch,
    round: usize,
) -> Result<landing_sites::engine::RunStats, TestCaseError> {
    let mut writer = landing_sites::engine::memory::MemoryWriter::new(inputs.width, inputs.height);
    let stats = landing_sites::engine::run(cfg, read_through, scratch, &mut writer).unwrap();
    let (tile, threads) = (cfg.grid.tile_size(), cfg.threads.get());
    let (want, want_stats) = run_in_memory(inputs, &cfg.params, cfg.cell, tile, threads).unwrap();
    prop_assert_eq!(&writer.classes, &want, "round {} tile {}", round, tile);
    prop_assert_eq!(stats.class_counts, want_stats.class_counts);
    prop_assert_eq!(stats.zones, want_stats.zones);
    Ok(stats)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 120, ..ProptestConfig::default() })]

    /// `--state` at the engine level: after edits (walls added, the tiles whose padded window
    /// they touch given new input keys), the tiles kept from the state — their seams from the
    /// head alone, their classes when their seam verdicts are unchanged — give the map and the
    /// counts of a clean run, round after round. An edit that splits or joins a component
    /// changes the verdicts of tiles it never touched, whose kept classes must then be redone.
    #[test]
    fn kept_tiles_and_classes_after_edits_equal_a_clean_run(
        (w, h, first) in walled(),
        rounds in proptest::collection::vec(
            proptest::collection::vec((0usize..48, 0usize..48, any::<bool>(), 2usize..40), 1..3),
            1..4,
        ),
        tile in 4usize..14,
        threads in 1usize..=2,
        min_area in 20.0f64..300.0,
    ) {
        use landing_sites::engine::DirScratch;
        let cfg = state_config(w, h, tile, threads, min_area);
        let grid = cfg.grid;
        let dir = tempfile::tempdir().unwrap();
        let mut walls_now = first.clone();
        let mut keys: Vec<u64> = (0..grid.len() as u64).collect();
        for (round, added) in std::iter::once(Vec::new()).chain(rounds).enumerate() {
            // Every tile whose padded window an added wall's pixels touch gets a new key.
            for wall in &added {
                for id in grid.tiles() {
                    let c = grid.core(id);
                    let touches = wall_pixels(wall).any(|(px, py)| {
                        px + 1 >= c.x && px <= c.x + c.w && py + 1 >= c.y && py <= c.y + c.h
                    });
                    if touches {
                        keys[grid.index(id)] += 1000 * (round as u64 + 1);
                    }
                }
            }
            walls_now.extend(added);
            let dsm = walls(w, h, &walls_now);
            let inputs = MemoryInputs { width: w, height: h, dsm: dsm.clone(), dtm: vec![0.0; w * h] };
            let scratch = DirScratch::with_keys(dir.path(), keys.clone()).unwrap();
            let stats = equals_a_clean_run(&cfg, (&inputs, &inputs), &scratch, round)?;
            if round > 0 {
                prop_assert!(stats.tiles_reused > 0 || keys.iter().all(|&k| k >= 1000));
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 120, ..ProptestConfig::default() })]

    /// `--state` with rims (`algo::rim`): tiles keyed by their core's inputs and the values of
    /// their ring. After edits (walls added; the tiles whose *core* they touch given new core
    /// keys, as a rewritten source file would) and a damaged rim file now and then, the run
    /// gives the map and counts of a clean run, and recomputes exactly the tiles whose core
    /// key changed, whose ring's pixels changed, or whose rim was lost. A recomputed
    /// tile reads its core and only the pieces of its ring whose neighbour is recomputed too
    /// (`Reader::read_part`): no pixel outside the recomputed tiles' cores is read, and a
    /// ring filled wrongly from the rims would change the map.
    #[test]
    fn tiles_keyed_by_their_ring_recompute_what_changed_and_equal_a_clean_run(
        (w, h, first) in walled(),
        rounds in proptest::collection::vec(
            (
                proptest::collection::vec((0usize..48, 0usize..48, any::<bool>(), 1usize..40), 1..3),
                proptest::option::of(0usize..64),
            ),
            1..4,
        ),
        tile in 4usize..14,
        threads in 1usize..=2,
        min_area in 20.0f64..300.0,
    ) {
        use landing_sites::engine::DirScratch;
        let cfg = state_config(w, h, tile, threads, min_area);
        let grid = cfg.grid;
        let dir = tempfile::tempdir().unwrap();
        let mut walls_now = first.clone();
        let mut keys: Vec<u64> = (0..grid.len() as u64).collect();
        let mut before = walls(w, h, &walls_now);
        for (round, (added, lost)) in std::iter::once((Vec::new(), None)).chain(rounds).enumerate() {
            let mut expect = std::collections::BTreeSet::new();
            for wall in &added {
                for id in grid.tiles() {
                    let c = grid.core(id);
                    let touches = wall_pixels(wall)
                        .any(|(px, py)| px >= c.x && px < c.x + c.w && py >= c.y && py < c.y + c.h);
                    if touches {
                        keys[grid.index(id)] += 1000 * (round as u64 + 1);
                        expect.insert(grid.index(id));
                    }
                }
            }
            walls_now.extend(added);
            let dsm = walls(w, h, &walls_now);
            // Tiles whose ring's pixels changed (a pixel of the padded window outside the core).
            for id in grid.tiles() {
                let c = grid.core(id);
                let ring_changed = (c.y.saturating_sub(1)..(c.y + c.h + 1).min(h)).any(|y| {
                    (c.x.saturating_sub(1)..(c.x + c.w + 1).min(w)).any(|x| {
                        let in_core = x >= c.x && x < c.x + c.w && y >= c.y && y < c.y + c.h;
                        !in_core && dsm[y * w + x] != before[y * w + x]
                    })
                });
                if ring_changed {
                    expect.insert(grid.index(id));
                }
            }
            if let Some(i) = lost.map(|l| l % grid.len()) {
                let path = dir.path().join(format!("tile-{i:08}.rim"));
                let mut bytes = std::fs::read(&path).unwrap();
                let n = bytes.len();
                bytes[n - 1] ^= 0x55;
                std::fs::write(&path, bytes).unwrap();
                expect.insert(i);
            }
            before = dsm.clone();
            let inputs = MemoryInputs { width: w, height: h, dsm: dsm.clone(), dtm: vec![0.0; w * h] };
            let scratch = DirScratch::with_rims(dir.path(), grid, keys.clone()).unwrap();
            let recording = Recording { inner: &inputs, read: Default::default() };
            let stats = equals_a_clean_run(&cfg, (&inputs, &recording), &scratch, round)?;
            if round > 0 {
                prop_assert_eq!(stats.tiles_computed as usize, expect.len(), "round {} expected {:?}", round, expect);
                // A recomputed tile reads its ring from its neighbours' rims where they are
                // kept: no pixel is read from the inputs outside the recomputed tiles' cores.
                let cores: Vec<Rect> = expect.iter().map(|&i| grid.core(grid.id(i))).collect();
                for r in recording.read.lock().unwrap().iter() {
                    let pixels = (r.y..r.y + r.h).flat_map(|y| (r.x..r.x + r.w).map(move |x| (x, y)));
                    for (x, y) in pixels {
                        let px = Rect { x, y, w: 1, h: 1 };
                        prop_assert!(
                            cores.iter().any(|c| c.contains(px)),
                            "round {} read {:?} ({}, {}), outside the cores of the recomputed tiles {:?}", round, r, x, y, expect
                        );
                    }
                }
            }
            prop_assert!(scratch.input_keys().is_some());
        }
    }
}
