//! Speed of `nearest` on a national-size zones file, against a full scan in the same run.
//!
//! ```sh
//! cargo run --release --example nearest_bench [-- --zones 1000000 --queries 2000 --scans 5]
//! ```
//! Writes (once, into `target/bench/`) a GeoPackage `touchdown` layer of N synthetic touchdown
//! points, uniform over 400 km × 330 km of EPSG:27700 (England's extent; at 10⁶ points about
//! 7.6 zones per km²) with random radii (0–20 m) and areas, through GDAL in one transaction,
//! with GDAL's R-tree. Then, in one process and on the same open layer: `queries` k = 5
//! searches through the index (`ZonesIndex::nearest`; every second one with `--min-radius 4`),
//! and `scans` of the same queries by reading every point (`ZonesIndex::scan`), checking both
//! give the same ids. Prints queries per second, latency percentiles and the ratio; then the
//! whole command (`landing-sites nearest`, process start and file open included) run 20 times.
//! Asserts nothing but the equality of answers.

use std::path::{Path, PathBuf};
use std::time::Instant;

use gdal::spatial_ref::SpatialRef;
use gdal::vector::{FieldValue, Geometry, LayerAccess, LayerOptions, OGRFieldType};
use gdal::DriverManager;
use landing_sites::io::nearest::{Query, ZonesIndex};

struct Lcg(u64);

impl Lcg {
    fn unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

const X0: f64 = 130_000.0;
const Y0: f64 = 10_000.0;
const W: f64 = 400_000.0;
const H: f64 = 330_000.0;

fn write_points(path: &Path, n: usize) {
    let driver = DriverManager::get_driver_by_name("GPKG").unwrap();
    let tmp = path.with_extension("partial.gpkg");
    let _ = std::fs::remove_file(&tmp);
    let mut ds = driver.create_vector_only(&tmp).unwrap();
    let srs = SpatialRef::from_epsg(27700).unwrap();
    let layer = ds
        .create_layer(LayerOptions {
            name: "touchdown",
            srs: Some(&srs),
            ty: gdal::vector::OGRwkbGeometryType::wkbPoint,
            options: None,
        })
        .unwrap();
    layer
        .create_defn_fields(&[
            ("id", OGRFieldType::OFTInteger64),
            ("inscribed_radius_m", OGRFieldType::OFTReal),
            ("area_m2", OGRFieldType::OFTReal),
            ("lon", OGRFieldType::OFTReal),
            ("lat", OGRFieldType::OFTReal),
        ])
        .unwrap();
    let txn = ds.start_transaction().unwrap();
    let layer = txn.layer_by_name("touchdown").unwrap();
    let mut r = Lcg(42);
    for i in 0..n {
        let (x, y) = (X0 + W * r.unit(), Y0 + H * r.unit());
        let radius = 20.0 * r.unit();
        let mut p = Geometry::empty(gdal::vector::OGRwkbGeometryType::wkbPoint).unwrap();
        p.add_point_2d((x, y));
        let mut f = gdal::vector::Feature::new(layer.defn()).unwrap();
        f.set_geometry(p).unwrap();
        f.set_field(0, &FieldValue::Integer64Value(i as i64 * 7 + 1))
            .unwrap();
        f.set_field(1, &FieldValue::RealValue(radius)).unwrap();
        f.set_field(2, &FieldValue::RealValue(radius * radius * 4.0 + 100.0))
            .unwrap();
        f.create(&layer).unwrap();
    }
    txn.commit().unwrap();
    drop(ds);
    std::fs::rename(&tmp, path).unwrap();
}

fn arg(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("a number"))
        .unwrap_or(default)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n = arg(&args, "--zones", 1_000_000);
    let queries = arg(&args, "--queries", 2000);
    let scans = arg(&args, "--scans", 5);
    let dir = PathBuf::from("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("touchdown-{n}.gpkg"));
    if !path.exists() {
        let t = Instant::now();
        write_points(&path, n);
        println!(
            "wrote {} ({n} points, R-tree) in {:.1} s",
            path.display(),
            t.elapsed().as_secs_f64()
        );
    }
    let index = ZonesIndex::open(path.to_str().unwrap()).unwrap();
    assert_eq!(index.len(), n as u64);
    let mut r = Lcg(7);
    let qs: Vec<Query> = (0..queries)
        .map(|i| Query {
            x: X0 + W * r.unit(),
            y: Y0 + H * r.unit(),
            k: 5,
            min_radius_m: (i % 2 == 1).then_some(4.0),
            min_area_m2: None,
            max_distance_m: None,
        })
        .collect();
    // Warm the page cache and GDAL's caches once.
    index.nearest(&qs[0]).unwrap();
    let mut lat = Vec::with_capacity(queries);
    let mut answers = Vec::with_capacity(queries);
    let t = Instant::now();
    for q in &qs {
        let s = Instant::now();
        answers.push(index.nearest(q).unwrap());
        lat.push(s.elapsed().as_secs_f64() * 1e3);
    }
    let indexed = t.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    let per_query_ms = indexed * 1e3 / queries as f64;
    println!(
        "nearest through the R-tree: {queries} queries in {indexed:.2} s = {:.0} queries/s; \
         latency ms p50 {:.2} p90 {:.2} p99 {:.2} max {:.2}",
        queries as f64 / indexed,
        percentile(&lat, 0.5),
        percentile(&lat, 0.9),
        percentile(&lat, 0.99),
        lat.last().unwrap()
    );
    let t = Instant::now();
    for (q, want) in qs.iter().zip(&answers).take(scans) {
        let got = index.scan(q).unwrap();
        let ids =
            |v: &[landing_sites::io::nearest::Hit]| v.iter().map(|h| h.id).collect::<Vec<_>>();
        assert_eq!(ids(&got), ids(want), "index and scan disagree on {q:?}");
    }
    let scan_ms = t.elapsed().as_secs_f64() * 1e3 / scans.max(1) as f64;
    println!(
        "full scan (every point read): {scan_ms:.0} ms a query ({scans} queries, same answers)"
    );
    println!(
        "ratio: the index answers {:.0}x faster than the scan",
        scan_ms / per_query_ms
    );
    // The whole command, as a script would call it (built as bench.rs builds it).
    let built = std::process::Command::new("cargo")
        .args(["build", "--release", "--quiet", "--bin", "landing-sites"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("landing-sites");
    if built && bin.exists() {
        let t = Instant::now();
        for q in qs.iter().take(20) {
            let o = std::process::Command::new(&bin)
                .args(["nearest", "--zones", path.to_str().unwrap()])
                .args(["--at", &format!("{},{}", q.x, q.y), "-k", "5"])
                .output()
                .unwrap();
            assert!(o.status.success());
        }
        println!(
            "landing-sites nearest (process start, open, query, print): {:.1} ms a call (20 calls)",
            t.elapsed().as_secs_f64() * 1e3 / 20.0
        );
    } else {
        println!(
            "({} could not be built: no timing of the command)",
            bin.display()
        );
    }
}
