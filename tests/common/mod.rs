//! Shared test helpers: an independent, whole-raster implementation of SPEC.md (the oracle),
//! and GDAL helpers for end-to-end tests.
#![allow(dead_code)]

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The SPEC parameters, spelled out for the oracle.
#[derive(Debug, Clone, Copy)]
pub struct Spec {
    pub dx: f64,
    pub dy: f64,
    pub max_slope: f64,
    pub object_height: f64,
    pub min_area: f64,
    pub four: bool,
    pub strict: bool,
    /// `--dsm-gaps ground`: the paper's fill; otherwise (the default) a DSM gap over valid
    /// DTM is class 4 and takes no part in zones.
    pub gaps_ground: bool,
}

impl Default for Spec {
    fn default() -> Self {
        Spec {
            dx: 1.0,
            dy: 1.0,
            max_slope: 10.0,
            object_height: 0.5,
            min_area: 100.0,
            four: false,
            strict: false,
            gaps_ground: false,
        }
    }
}

/// What the oracle computes: the class map and the number of landing zones (large labelled
/// components keeping at least one landing pixel).
pub struct Oracle {
    pub classes: Vec<u8>,
    pub zones: u64,
    /// Horn slope in degrees per pixel (NaN where invalid).
    pub slope: Vec<f64>,
}

/// SPEC step 1, first: a DSM height more than 10 m under a valid DTM is no surface, a DSM gap.
pub fn sunk_as_gaps(dsm: &[f64], dtm: &[f64]) -> Vec<f64> {
    dsm.iter()
        .zip(dtm)
        .map(|(&s, &t)| if s < t - 10.0 { f64::NAN } else { s })
        .collect()
}

/// SPEC step 1's gap fill: a DSM gap takes the DTM value; no DTM, no value (NaN).
pub fn fill(dsm: &[f64], dtm: &[f64]) -> Vec<f64> {
    dsm.iter()
        .zip(dtm)
        .map(|(&s, &t)| {
            if t.is_nan() {
                f64::NAN
            } else if s.is_nan() {
                t
            } else {
                s
            }
        })
        .collect()
}

/// SPEC.md, literally, on a whole raster at once: NaN marks nodata in both inputs.
pub fn oracle(dsm: &[f64], dtm: &[f64], w: usize, h: usize, s: Spec) -> Oracle {
    oracle_excluding(dsm, dtm, &vec![false; w * h], w, h, s)
}

/// [`oracle`] with an exclusion mask (`--exclude`): excluded valid pixels are class 5 and take
/// no part in zones.
pub fn oracle_excluding(
    dsm: &[f64],
    dtm: &[f64],
    excluded: &[bool],
    w: usize,
    h: usize,
    s: Spec,
) -> Oracle {
    let n = w * h;
    let dsm = &sunk_as_gaps(dsm, dtm)[..];
    let valid: Vec<bool> = dtm.iter().map(|t| !t.is_nan()).collect();
    let excluded: Vec<bool> = (0..n).map(|i| valid[i] && excluded[i]).collect();
    let no_surface: Vec<bool> = (0..n)
        .map(|i| valid[i] && dsm[i].is_nan() && !s.gaps_ground && !excluded[i])
        .collect();
    // Step 1: gap fill.
    let z = fill(dsm, dtm);
    let object: Vec<bool> = (0..n)
        .map(|i| valid[i] && z[i] - dtm[i] > s.object_height)
        .collect();
    // Step 2: Horn slope; outside or invalid neighbours take the centre value.
    let mut slope = vec![f64::NAN; n];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !valid[i] {
                continue;
            }
            let e = z[i];
            let at = |dx: isize, dy: isize| -> f64 {
                let (nx, ny) = (x as isize + dx, y as isize + dy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    return e;
                }
                let j = ny as usize * w + nx as usize;
                if valid[j] {
                    z[j]
                } else {
                    e
                }
            };
            let (a, b, c) = (at(-1, -1), at(0, -1), at(1, -1));
            let (d, f) = (at(-1, 0), at(1, 0));
            let (g, hh, ii) = (at(-1, 1), at(0, 1), at(1, 1));
            let dzdx = ((c + 2.0 * f + ii) - (a + 2.0 * d + g)) / (8.0 * s.dx);
            let dzdy = ((g + 2.0 * hh + ii) - (a + 2.0 * b + c)) / (8.0 * s.dy);
            slope[i] = (dzdx * dzdx + dzdy * dzdy).sqrt().atan() * 180.0 / std::f64::consts::PI;
        }
    }
    // Step 3 and the labelled mask of step 4.
    let flat: Vec<bool> = (0..n)
        .map(|i| valid[i] && slope[i] <= s.max_slope)
        .collect();
    let mask: Vec<bool> = (0..n)
        .map(|i| {
            let clear_enough = !(s.strict && object[i]);
            let seen = !no_surface[i] && !excluded[i];
            flat[i] && clear_enough && seen
        })
        .collect();
    // Step 4: breadth-first flood fill.
    let mut comp = vec![usize::MAX; n];
    let mut large = Vec::new();
    let mut zones = 0;
    for start in 0..n {
        if !mask[start] || comp[start] != usize::MAX {
            continue;
        }
        let id = large.len();
        let mut members = vec![start];
        comp[start] = id;
        let mut q = VecDeque::from([start]);
        while let Some(p) = q.pop_front() {
            let (x, y) = ((p % w) as isize, (p / w) as isize);
            for (ox, oy) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                if s.four && ox != 0 && oy != 0 {
                    continue;
                }
                let (nx, ny) = (x + ox, y + oy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if mask[j] && comp[j] == usize::MAX {
                    comp[j] = id;
                    members.push(j);
                    q.push_back(j);
                }
            }
        }
        let is_large = members.len() as f64 * s.dx * s.dy >= s.min_area;
        if is_large && members.iter().any(|&m| !object[m]) {
            zones += 1;
        }
        large.push(is_large);
    }
    // Step 5.
    let classes = (0..n)
        .map(|i| {
            if !valid[i] {
                0
            } else if excluded[i] {
                5
            } else if no_surface[i] {
                4
            } else if object[i] {
                3
            } else if flat[i] && large[comp[i]] {
                1
            } else {
                2
            }
        })
        .collect();
    Oracle {
        classes,
        zones,
        slope,
    }
}

// ------------------------------------------------------------------------------------------
// GDAL helpers
// ------------------------------------------------------------------------------------------

pub fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_landing-sites"))
}

/// A raster read by GDAL: values as f64 with the band's nodata (at band precision) as NaN.
pub struct Raster {
    pub w: usize,
    pub h: usize,
    pub values: Vec<f64>,
    pub gt: [f64; 6],
}

pub fn read(path: &Path) -> Raster {
    let ds = gdal::Dataset::open(path).unwrap_or_else(|e| panic!("open {}: {e}", path.display()));
    let band = ds.rasterband(1).unwrap();
    let (w, h) = band.size();
    let nd = band.no_data_value();
    let single = band.band_type() == gdal::raster::GdalDataType::Float32;
    let buf = band.read_as::<f64>((0, 0), (w, h), (w, h), None).unwrap();
    let values = buf
        .data()
        .iter()
        .map(|&v| {
            let is_nd = match nd {
                Some(nd) if single => (v as f32) == (nd as f32),
                Some(nd) => v == nd,
                None => false,
            };
            if is_nd || v.is_nan() {
                f64::NAN
            } else {
                v
            }
        })
        .collect();
    Raster {
        w,
        h,
        values,
        gt: ds.geo_transform().unwrap(),
    }
}

pub fn read_u8(path: &Path) -> (usize, usize, Vec<u8>) {
    let ds = gdal::Dataset::open(path).unwrap_or_else(|e| panic!("open {}: {e}", path.display()));
    let band = ds.rasterband(1).unwrap();
    let (w, h) = band.size();
    (
        w,
        h,
        band.read_as::<u8>((0, 0), (w, h), (w, h), None)
            .unwrap()
            .data()
            .to_vec(),
    )
}

/// Runs `gdal_translate`/`gdalbuildvrt`-style commands; panics with their stderr on failure.
pub fn sh(cmd: &str, args: &[&str]) {
    let o = Command::new(cmd)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{cmd}: {e}"));
    assert!(
        o.status.success(),
        "{cmd} {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Runs the tool; returns its output.
pub fn run(args: &[&str]) -> Output {
    Command::new(bin())
        .args(args)
        .output()
        .expect("run landing-sites")
}

pub fn run_ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(
        o.status.success(),
        "landing-sites {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Debian's Python with GDAL (the first `python3` on PATH may be another interpreter).
pub fn validate_cog(path: &Path) {
    let o = Command::new("/usr/bin/python3")
        .args([
            "-m",
            "osgeo_utils.samples.validate_cloud_optimized_geotiff",
            "--full-check=yes",
        ])
        .arg(path)
        .output()
        .expect("run the COG validator (/usr/bin/python3 with python3-gdal)");
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && text.contains("is a valid cloud optimized GeoTIFF"),
        "COG validation of {}: {text}",
        path.display()
    );
}

/// Files in `dir`, for checking that nothing was left behind.
pub fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Writes `values` as a GeoTIFF of type f32 or f64 with the georeferencing of `like`, NaN
/// written as `nodata`.
pub fn write_like(like: &Path, path: &Path, values: &[f64], single: bool, nodata: f64) {
    let src = gdal::Dataset::open(like).unwrap();
    let (w, h) = src.raster_size();
    let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = if single {
        driver
            .create_with_band_type::<f32, _>(path, w, h, 1)
            .unwrap()
    } else {
        driver
            .create_with_band_type::<f64, _>(path, w, h, 1)
            .unwrap()
    };
    ds.set_geo_transform(&src.geo_transform().unwrap()).unwrap();
    ds.set_spatial_ref(&src.spatial_ref().unwrap()).unwrap();
    let mut band = ds.rasterband(1).unwrap();
    band.set_no_data_value(Some(nodata)).unwrap();
    let v: Vec<f64> = values
        .iter()
        .map(|&v| if v.is_nan() { nodata } else { v })
        .collect();
    if single {
        let mut b =
            gdal::raster::Buffer::new((w, h), v.iter().map(|&x| x as f32).collect::<Vec<f32>>());
        band.write((0, 0), (w, h), &mut b).unwrap();
    } else {
        let mut b = gdal::raster::Buffer::new((w, h), v);
        band.write((0, 0), (w, h), &mut b).unwrap();
    }
}

/// Brute force: for every landing pixel the distance to the nearest non-landing centre, the
/// raster surrounded by a ring of obstacles; 8-connected zones pass when a pixel reaches r.
pub fn radius_oracle(classes: &[u8], w: usize, h: usize, dx: f64, dy: f64, r: f64) -> Vec<u8> {
    let wi = w as isize;
    let hi = h as isize;
    let obstacle = |x: isize, y: isize| {
        x < 0 || y < 0 || x >= wi || y >= hi || classes[(y * wi + x) as usize] != 1
    };
    let mut obstacles = vec![];
    for y in -1..=hi {
        for x in -1..=wi {
            if obstacle(x, y) {
                obstacles.push((x, y));
            }
        }
    }
    let dist = |x: isize, y: isize| {
        obstacles
            .iter()
            .map(|&(ox, oy)| ((ox - x) as f64 * dx).hypot((oy - y) as f64 * dy))
            .fold(f64::INFINITY, f64::min)
    };
    let mut out = classes.to_vec();
    let mut seen = vec![false; w * h];
    for start in 0..w * h {
        if classes[start] != 1 || seen[start] {
            continue;
        }
        seen[start] = true;
        let mut members = vec![start];
        let mut k = 0;
        while k < members.len() {
            let p = members[k];
            k += 1;
            let (x, y) = ((p % w) as isize, (p / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if !obstacle(nx, ny) {
                        let q = (ny * wi + nx) as usize;
                        if !seen[q] {
                            seen[q] = true;
                            members.push(q);
                        }
                    }
                }
            }
        }
        let holds = members
            .iter()
            .any(|&p| dist((p % w) as isize, (p / w) as isize) >= r);
        if !holds {
            for m in members {
                out[m] = 2;
            }
        }
    }
    out
}

/// The bundled Athens pair (DSM, DEM).
pub fn athens() -> (PathBuf, PathBuf) {
    (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"))
}

/// Runs the tool expecting exit 2 with `needle` in its message; returns the message.
pub fn refused_with(args: &[&str], needle: &str) -> String {
    let o = run(args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(err.contains(needle), "expected {needle:?} in {err}");
    err
}

/// Every feature of a zones GeoPackage as text (id, attributes, geometry WKT), sorted: two
/// files hold the same zones exactly when these are equal.
pub fn zone_features(path: &Path) -> Vec<String> {
    use gdal::vector::LayerAccess;
    let ds = gdal::Dataset::open(path).unwrap();
    let mut out = Vec::new();
    for name in ["landing_zones", "touchdown"] {
        let mut l = ds.layer_by_name(name).unwrap();
        for f in l.features() {
            let fields: Vec<String> = (0..f.field_count())
                .map(|i| format!("{:?}", f.field(i).unwrap()))
                .collect();
            out.push(format!(
                "{name} {} {}",
                fields.join(","),
                f.geometry().unwrap().wkt().unwrap()
            ));
        }
    }
    out.sort();
    out
}

/// A GeoPackage's zones as its tables hold them, for comparing two files row for row: both
/// layers' features in fid order (fid, fields, geometry as WKB), their feature counts, extents
/// (GDAL's and `gpkg_contents`') and R-tree rows.
pub fn gpkg_rows(path: &Path) -> Vec<String> {
    use gdal::vector::LayerAccess;
    let ds = gdal::Dataset::open(path).unwrap();
    let mut out = Vec::new();
    for name in ["landing_zones", "touchdown"] {
        let mut l = ds.layer_by_name(name).unwrap();
        out.push(format!(
            "{name}: {} features, extent {:?}",
            l.feature_count(),
            l.get_extent()
                .ok()
                .map(|e| (e.MinX, e.MinY, e.MaxX, e.MaxY))
        ));
        for f in l.features() {
            let fields: Vec<String> = (0..f.field_count())
                .map(|i| format!("{:?}", f.field(i).unwrap()))
                .collect();
            let wkb = f.geometry().map(|g| g.wkb().unwrap());
            out.push(format!("{name} {:?} {} {wkb:?}", f.fid(), fields.join(",")));
        }
        for sql in [
            format!(
                "SELECT min_x, min_y, max_x, max_y FROM gpkg_contents WHERE table_name = '{name}'"
            ),
            format!("SELECT count(*) FROM rtree_{name}_geom"),
            format!("SELECT rtreecheck('rtree_{name}_geom')"),
            format!("SELECT * FROM rtree_{name}_geom ORDER BY id"),
        ] {
            let mut r = ds
                .execute_sql(&sql, None, gdal::vector::sql::Dialect::DEFAULT)
                .unwrap()
                .unwrap();
            for f in r.features() {
                let v: Vec<String> = (0..f.field_count())
                    .map(|i| format!("{:?}", f.field(i).unwrap()))
                    .collect();
                out.push(format!("{sql}: {}", v.join(",")));
            }
        }
    }
    out
}

/// Distance from `p` to the polyline `line`.
pub fn distance_to_line(p: (f64, f64), line: &[(f64, f64)]) -> f64 {
    line.windows(2)
        .map(|w| {
            let (a, b) = (w[0], w[1]);
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let t = (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
            ((a.0 + t * dx - p.0).powi(2) + (a.1 + t * dy - p.1).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The zones pass on in-memory class maps (engine level, no GDAL), and its oracles.
pub mod zones {
    use landing_sites::algo::outline::Polygon;
    use landing_sites::grid::{Rect, TileGrid, TileId};
    use landing_sites::zones::{
        zone_pass, ClassKeys, Closures, ZoneReuse, ZoneRun, ZoneStats, ZoneStore, ZoneTile,
    };
    use landing_sites::{CellSize, Connectivity, Threads};

    pub type Read<'a> = Box<dyn FnMut(Rect) -> landing_sites::Result<Vec<u8>> + Send + 'a>;

    /// A reader of `classes` (row-major, `w` wide) for one worker.
    pub fn reader(classes: &[u8], w: usize) -> Read<'_> {
        Box::new(move |rect: Rect| {
            Ok((rect.y..rect.y + rect.h)
                .flat_map(|y| classes[y * w + rect.x..y * w + rect.x + rect.w].to_vec())
                .collect())
        })
    }

    pub fn quiet() -> landing_sites::engine::progress::Mode {
        landing_sites::engine::progress::Mode::Quiet
    }

    /// Every zone in the order the pass emits them: id, statistics, polygons (pixel corners).
    pub type Zones = Vec<(u64, ZoneStats, Vec<Polygon>)>;

    pub fn zones_on(
        c: &[u8],
        w: usize,
        h: usize,
        tile: usize,
        threads: usize,
        conn: Connectivity,
    ) -> Zones {
        zones_kept(c, w, h, tile, threads, conn, None).0
    }

    /// Zones kept in memory between runs (`--state`'s store, without files).
    #[derive(Default)]
    pub struct MemoryStore(
        std::sync::Mutex<std::collections::HashMap<usize, (Rect, u64, ZoneTile)>>,
    );

    impl ZoneStore for MemoryStore {
        fn get(&self, i: usize) -> Option<(Rect, u64, ZoneTile)> {
            self.0.lock().unwrap().get(&i).cloned()
        }
        fn put(&self, i: usize, d: Rect, k: u64, z: &ZoneTile) -> landing_sites::Result<()> {
            self.0.lock().unwrap().insert(i, (d, k, z.clone()));
            Ok(())
        }
    }

    /// [`zones_on`], reusing the zones kept in `store` (with every tile's input key
    /// `input_key`, classes hashed over `block`-pixel blocks); returns the zones and the tiles
    /// reused.
    pub fn zones_kept(
        c: &[u8],
        w: usize,
        h: usize,
        tile: usize,
        threads: usize,
        conn: Connectivity,
        store: Option<(&MemoryStore, u64, usize)>,
    ) -> (Zones, u64) {
        zones_with(c, (w, h), (tile, threads), conn, (store, None))
    }

    /// [`zones_on`] with the zones pass's open outline pieces beyond `budget` bytes spilled to
    /// an unnamed file (`engine::spill`).
    pub fn zones_spilling(
        c: &[u8],
        (w, h): (usize, usize),
        (tile, threads): (usize, usize),
        conn: Connectivity,
        budget: usize,
    ) -> Zones {
        let dir = tempfile::tempdir().unwrap();
        let z = zones_with(
            c,
            (w, h),
            (tile, threads),
            conn,
            (None, Some((dir.path(), budget))),
        );
        z.0
    }

    type Kept<'a> = Option<(&'a MemoryStore, u64, usize)>;

    fn zones_with(
        c: &[u8],
        (w, h): (usize, usize),
        (tile, threads): (usize, usize),
        conn: Connectivity,
        (store, spill): (Kept<'_>, Option<(&std::path::Path, usize)>),
    ) -> (Zones, u64) {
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
        // The class keys as pass 2 would record them, tile by tile.
        let mut keys = ClassKeys::with_block(grid, store.map_or(1, |s| s.2));
        for id in grid.tiles() {
            let r = grid.core(id);
            keys.record(r, &reader(c, w)(r).unwrap());
        }
        let input_keys = vec![store.map_or(0, |s| s.1); grid.len()];
        let done = std::sync::atomic::AtomicUsize::new(0);
        let tiles_done = || {
            done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        };
        let run = ZoneRun {
            grid,
            cell: CellSize::new(1.0, 1.0).unwrap(),
            connectivity: conn,
            threads: Threads::new(threads).unwrap(),
            mode: quiet(),
            open_zones: &open_zones,
            reuse: store.map(|(s, _, _)| ZoneReuse {
                input_keys: &input_keys,
                class_keys: &keys,
                store: s,
                reused: Default::default(),
                used: Default::default(),
            }),
            spill,
            tiles_done: Some(&tiles_done),
            unchanged: None,
        };
        let mut zones = Vec::new();
        zone_pass(&run, &mut |z| {
            zones.push((z.id, z.stats, z.polygons));
            Ok(())
        })
        .unwrap();
        let done = done.load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(done, 1, "tiles_done is called once, after the tiles");
        let reused = run.reuse.map_or(0, |r| r.reused.into_inner());
        (zones, reused)
    }

    /// Whether pixel centre `(x + ½, y + ½)` is inside the polygons (even-odd over all rings).
    pub fn covers(polys: &[Polygon], x: usize, y: usize) -> bool {
        let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
        let mut inside = false;
        for ring in polys
            .iter()
            .flat_map(|p| std::iter::once(&p.outer).chain(&p.holes))
        {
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
    pub fn components(c: &[u8], w: usize, h: usize, conn: Connectivity) -> (Vec<usize>, usize) {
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
}
