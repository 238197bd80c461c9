//! Serving the zones: `nearest` against a brute-force search over every touchdown point (on
//! GeoPackage, FlatGeobuf and PostGIS), and `--zones PG:` against a real PostgreSQL + PostGIS
//! started here (tests/pg/start.sh): the same zones as the GeoPackage of the same run, and a
//! nightly update that readers see whole or not at all, even when it is killed.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use gdal::vector::LayerAccess;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

// ------------------------------------------------------------------------------------------
// The oracle: every touchdown point, read with GDAL, sorted by brute force
// ------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy)]
struct Point {
    id: i64,
    x: f64,
    y: f64,
    radius: f64,
    area: f64,
}

/// Every touchdown point of a zones file or database: the `touchdown` layer, or the touchdown
/// attributes of `landing_zones` where there is no such layer (FlatGeobuf).
fn all_points(target: &str) -> Vec<Point> {
    let ds = gdal::Dataset::open_ex(
        target,
        gdal::DatasetOptions {
            open_flags: gdal::GdalOpenFlags::GDAL_OF_VECTOR,
            ..Default::default()
        },
    )
    .unwrap();
    let field = |f: &gdal::vector::Feature, n: &str| {
        f.field_as_double(f.field_index(n).unwrap())
            .unwrap()
            .unwrap()
    };
    let mut out = Vec::new();
    if let Ok(mut l) = ds.layer_by_name("touchdown") {
        for f in l.features() {
            let (x, y, _) = f.geometry().unwrap().get_point(0);
            out.push(Point {
                id: f
                    .field_as_integer64(f.field_index("id").unwrap())
                    .unwrap()
                    .unwrap(),
                x,
                y,
                radius: field(&f, "inscribed_radius_m"),
                area: field(&f, "area_m2"),
            });
        }
    } else {
        let mut l = ds.layer_by_name("landing_zones").unwrap();
        for f in l.features() {
            out.push(Point {
                id: f
                    .field_as_integer64(f.field_index("id").unwrap())
                    .unwrap()
                    .unwrap(),
                x: field(&f, "touchdown_x"),
                y: field(&f, "touchdown_y"),
                radius: field(&f, "inscribed_radius_m"),
                area: field(&f, "area_m2"),
            });
        }
    }
    out
}

#[derive(Debug, Clone, Copy, Default)]
struct Ask {
    x: f64,
    y: f64,
    k: usize,
    min_radius: Option<f64>,
    min_area: Option<f64>,
    max_distance: Option<f64>,
}

/// The answer by brute force: every point, filtered, sorted by (distance, id).
fn brute(points: &[Point], q: &Ask) -> Vec<(i64, f64)> {
    let mut d: Vec<(f64, i64)> = points
        .iter()
        .filter(|p| q.min_radius.is_none_or(|r| p.radius >= r))
        .filter(|p| q.min_area.is_none_or(|a| p.area >= a))
        .map(|p| ((p.x - q.x).hypot(p.y - q.y), p.id))
        .filter(|(d, _)| q.max_distance.is_none_or(|m| *d <= m))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.into_iter().take(q.k).map(|(d, id)| (id, d)).collect()
}

/// `landing-sites nearest` on `zones`: (id, distance_m) in the order printed; checks the
/// GeoJSON's shape on the way.
fn nearest(zones: &str, q: &Ask) -> Vec<(i64, f64)> {
    let at = format!("{},{}", q.x, q.y);
    let k = q.k.to_string();
    let mut args = vec!["nearest", "--zones", zones, "--at", &at, "-k", &k];
    let (r, a, m) = (
        q.min_radius.map(|v| v.to_string()),
        q.min_area.map(|v| v.to_string()),
        q.max_distance.map(|v| v.to_string()),
    );
    for (flag, v) in [
        ("--min-radius", &r),
        ("--min-area", &a),
        ("--max-distance", &m),
    ] {
        if let Some(v) = v {
            args.extend([flag, v.as_str()]);
        }
    }
    let o = run_ok(&args);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["type"], "FeatureCollection");
    doc["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let p = &f["properties"];
            let b = p["bearing_deg"].as_f64().unwrap();
            assert!((0.0..360.0).contains(&b), "bearing {b}");
            if let Some(c) = f["geometry"]["coordinates"].as_array() {
                assert_eq!(c[0].as_f64(), p["lon"].as_f64());
            }
            (p["id"].as_i64().unwrap(), p["distance_m"].as_f64().unwrap())
        })
        .collect()
}

/// Queries spread over and around the points' extent (some on lattice points, so that equal
/// distances occur), with and without thresholds.
fn asks(points: &[Point], n: usize, seed: u64) -> Vec<Ask> {
    let (x0, x1) = points
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.x), b.max(p.x)));
    let (y0, y1) = points
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.y), b.max(p.y)));
    let mut r = seed;
    let mut next = || {
        r = r
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (r >> 11) as f64 / (1u64 << 53) as f64
    };
    let radii: Vec<f64> = points.iter().map(|p| p.radius).collect();
    let median_radius = {
        let mut v = radii.clone();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (0..n)
        .map(|i| {
            let (w, h) = (x1 - x0, y1 - y0);
            let mut x = x0 - 0.2 * w + 1.4 * w * next();
            let mut y = y0 - 0.2 * h + 1.4 * h * next();
            if i % 3 == 0 {
                (x, y) = ((x / 10.0).round() * 10.0, (y / 10.0).round() * 10.0);
            }
            Ask {
                x,
                y,
                k: [1, 5, 12][i % 3],
                min_radius: (i % 2 == 1).then_some(median_radius),
                min_area: (i % 5 == 2).then_some(150.0),
                max_distance: (i % 4 == 3).then_some(0.3 * w.max(h)),
            }
        })
        .collect()
}

fn same_answer(zones: &str, points: &[Point], q: &Ask) {
    let got = nearest(zones, q);
    let want = brute(points, q);
    let ids = |v: &[(i64, f64)]| v.iter().map(|p| p.0).collect::<Vec<_>>();
    assert_eq!(ids(&got), ids(&want), "{zones}: {q:?}");
    for (g, w) in got.iter().zip(&want) {
        assert!(
            (g.1 - w.1).abs() < 1e-6,
            "{q:?}: distance {} vs {}",
            g.1,
            w.1
        );
    }
}

/// `n` touchdown points on a 10 m lattice (so many distances tie), written by ogr2ogr into a
/// GeoPackage `touchdown` layer with its R-tree: input made by GDAL, not by the tool.
fn lattice_points(dir: &Path, n: usize) -> PathBuf {
    let csv = dir.join("points.csv");
    let mut text = String::from("id,x,y,inscribed_radius_m,area_m2,lon,lat\n");
    let mut r = 7u64;
    for i in 0..n {
        r = r
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let x = 400_000 + 10 * ((r >> 40) as i64 % 300);
        let y = 200_000 + 10 * ((r >> 20) as i64 % 200);
        let radius = ((r >> 8) % 20) as f64 * 0.5;
        let area = ((r >> 16) % 400) as f64 + 1.0;
        text += &format!("{},{x},{y},{radius},{area},,\n", 10 * i + 3);
    }
    std::fs::write(&csv, text).unwrap();
    let gpkg = dir.join("points.gpkg");
    sh(
        "ogr2ogr",
        &[
            "-f",
            "GPKG",
            s(&gpkg),
            s(&csv),
            "-nln",
            "touchdown",
            "-a_srs",
            "EPSG:27700",
            "-oo",
            "X_POSSIBLE_NAMES=x",
            "-oo",
            "Y_POSSIBLE_NAMES=y",
            "-oo",
            "AUTODETECT_TYPE=YES",
            "-sql",
            "SELECT CAST(id AS integer(64)) AS id, CAST(inscribed_radius_m AS float) AS inscribed_radius_m, CAST(area_m2 AS float) AS area_m2, CAST(lon AS float) AS lon, CAST(lat AS float) AS lat FROM points",
        ],
    );
    gpkg
}

#[test]
fn nearest_equals_brute_force_on_a_geopackage_with_ties() {
    let t = tempfile::tempdir().unwrap();
    let gpkg = lattice_points(t.path(), 4000);
    let points = all_points(s(&gpkg));
    assert_eq!(points.len(), 4000);
    for q in asks(&points, 45, 11) {
        same_answer(s(&gpkg), &points, &q);
    }
    // A position on a point: distance 0, that point first.
    let p = points[17];
    let on = Ask {
        x: p.x,
        y: p.y,
        k: 3,
        ..Default::default()
    };
    let got = nearest(s(&gpkg), &on);
    assert_eq!((got[0].0, got[0].1), (p.id, 0.0));
    same_answer(s(&gpkg), &points, &on);
}

#[test]
fn nearest_on_detect_zones_equals_brute_force_in_gpkg_and_fgb_and_lonlat_is_the_same_place() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = athens();
    let (gpkg, fgb) = (t.path().join("z.gpkg"), t.path().join("z.fgb"));
    for z in [&gpkg, &fgb] {
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&t.path().join("z.tif")),
            "--zones",
            s(z),
            "--min-area",
            "25",
            "-q",
        ]);
    }
    let points = all_points(s(&gpkg));
    assert!(points.len() > 40, "{} zones", points.len());
    assert_eq!(all_points(s(&fgb)).len(), points.len());
    for q in asks(&points, 24, 5) {
        same_answer(s(&gpkg), &points, &q);
        same_answer(s(&fgb), &points, &q);
    }
    // --lonlat: the zones' own lon/lat of a touchdown point finds that point first.
    let ds = gdal::Dataset::open(&gpkg).unwrap();
    let mut l = ds.layer_by_name("touchdown").unwrap();
    let f = l.features().nth(3).unwrap();
    let get = |n: &str| {
        f.field_as_double(f.field_index(n).unwrap())
            .unwrap()
            .unwrap()
    };
    let id = f
        .field_as_integer64(f.field_index("id").unwrap())
        .unwrap()
        .unwrap();
    let ll = format!("{},{}", get("lon"), get("lat"));
    let o = run_ok(&[
        "nearest",
        "--zones",
        s(&gpkg),
        "--lonlat",
        &ll,
        "-k",
        "1",
        "--format",
        "text",
    ]);
    let text = String::from_utf8_lossy(&o.stdout);
    let row = text.lines().nth(1).unwrap();
    assert_eq!(
        row.split_whitespace().nth(1),
        Some(id.to_string().as_str()),
        "{text}"
    );
    let d: f64 = row.split_whitespace().nth(2).unwrap().parse().unwrap();
    assert!(d < 0.01, "{text}");
}

#[test]
fn nearest_refuses_a_layer_without_an_index_and_bad_arguments() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = athens();
    let gj = t.path().join("z.geojson");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&t.path().join("z.tif")),
        "--zones",
        s(&gj),
        "-q",
    ]);
    refused_with(
        &["nearest", "--zones", s(&gj), "--at", "0,0"],
        "no spatial index",
    );
    refused_with(
        &[
            "nearest",
            "--zones",
            s(&t.path().join("none.gpkg")),
            "--at",
            "0,0",
        ],
        "cannot open",
    );
    // A `touchdown` layer that holds no points (here the zone polygons) is not touchdown
    // points: refused, never measured from some vertex.
    let (gpkg, bad) = (t.path().join("z.gpkg"), t.path().join("bad.gpkg"));
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&t.path().join("y.tif")),
        "--zones",
        s(&gpkg),
        "-q",
    ]);
    sh(
        "ogr2ogr",
        &[
            "-f",
            "GPKG",
            s(&bad),
            s(&gpkg),
            "landing_zones",
            "-nln",
            "touchdown",
        ],
    );
    refused_with(&["nearest", "--zones", s(&bad), "--at", "0,0"], "not zones");
    let o = run(&["nearest", "--zones", s(&gj), "--at", "1;2"]);
    assert_eq!(o.status.code(), Some(2));
    let o = run(&["nearest", "--zones", s(&gj)]);
    assert_eq!(o.status.code(), Some(2), "a position is required");
}

// ------------------------------------------------------------------------------------------
// A real PostgreSQL + PostGIS
// ------------------------------------------------------------------------------------------

/// A PostgreSQL 15 server with PostGIS started by tests/pg/start.sh in a temporary directory,
/// on a unix socket only; stopped (by its pid) when dropped.
struct Postgres {
    dir: PathBuf,
    port: u16,
}

impl Postgres {
    fn start(dir: &Path) -> Postgres {
        // The socket is in `dir`, so the number only names it; distinct anyway.
        static NEXT: std::sync::atomic::AtomicU16 = std::sync::atomic::AtomicU16::new(0);
        let port = 20000
            + (std::process::id() % 20000) as u16
            + NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/pg/start.sh");
        let o = Command::new("bash")
            .args([s(&script), s(dir), &port.to_string()])
            .output()
            .expect("run tests/pg/start.sh (scripts/deps.sh installs PostgreSQL and PostGIS)");
        assert!(
            o.status.success(),
            "PostgreSQL did not start: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        Postgres {
            dir: std::fs::canonicalize(dir).unwrap(),
            port,
        }
    }
    fn conn(&self) -> String {
        format!(
            "PG:host={} port={} user=postgres dbname=landing",
            self.dir.display(),
            self.port
        )
    }
    fn psql_cmd(&self) -> Command {
        let mut c = Command::new("/usr/lib/postgresql/15/bin/psql");
        c.args(["-h", s(&self.dir), "-p", &self.port.to_string()])
            .args([
                "-U",
                "postgres",
                "-d",
                "landing",
                "-At",
                "-v",
                "ON_ERROR_STOP=1",
            ]);
        c
    }
    /// One query's rows, `|`-separated.
    fn query(&self, sql: &str) -> String {
        let o = self.psql_cmd().args(["-c", sql]).output().unwrap();
        assert!(
            o.status.success(),
            "{sql}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    }
    fn count(&self, table: &str) -> usize {
        self.query(&format!("SELECT count(*) FROM {table}"))
            .parse()
            .unwrap()
    }
    /// A session holding `lock` in an open transaction until [`Locker::release`].
    fn lock(&self, lock: &str) -> Locker {
        let mut child = self
            .psql_cmd()
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut stdin = child.stdin.take().unwrap();
        writeln!(stdin, "BEGIN; {lock}; SELECT 'locked';").unwrap();
        // psql prints the command tags (BEGIN, LOCK TABLE) before the row.
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        while !line.contains("locked") {
            line.clear();
            assert!(
                out.read_line(&mut line).unwrap() > 0,
                "psql ended before the lock"
            );
        }
        Locker { child, stdin }
    }
    /// Waits (bounded) until a session waits for a lock.
    fn wait_for_a_blocked_session(&self, what: &mut Child) {
        let start = Instant::now();
        loop {
            let n: usize = self
                .query("SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock'")
                .parse()
                .unwrap();
            if n > 0 {
                return;
            }
            if let Some(st) = what.try_wait().unwrap() {
                let mut err = String::new();
                let _ = std::io::Read::read_to_string(what.stderr.as_mut().unwrap(), &mut err);
                panic!("the run ended ({st}) before it reached the tables: {err}");
            }
            assert!(
                start.elapsed() < Duration::from_secs(180),
                "no session blocked"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

struct Locker {
    child: Child,
    stdin: ChildStdin,
}

impl Locker {
    fn release(mut self) {
        writeln!(self.stdin, "COMMIT;").unwrap();
        drop(self.stdin);
        self.child.wait().unwrap();
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let pid = std::fs::read_to_string(self.dir.join("data/postmaster.pid")).unwrap_or_default();
        if let Some(pid) = pid.lines().next() {
            // SIGQUIT: immediate shutdown, the cluster is thrown away.
            let _ = Command::new("kill").args(["-QUIT", pid]).status();
            for _ in 0..100 {
                if !Path::new(&format!("/proc/{pid}")).exists() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

fn summary(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// (id, area_m2, polygon area) of every zone, by id: from a GeoPackage through OGR.
fn gpkg_zones(path: &Path) -> Vec<(i64, f64, f64)> {
    let ds = gdal::Dataset::open(path).unwrap();
    let mut l = ds.layer_by_name("landing_zones").unwrap();
    let mut v: Vec<(i64, f64, f64)> = l
        .features()
        .map(|f| {
            (
                f.field_as_integer64(f.field_index("id").unwrap())
                    .unwrap()
                    .unwrap(),
                f.field_as_double(f.field_index("area_m2").unwrap())
                    .unwrap()
                    .unwrap(),
                f.geometry().unwrap().area(),
            )
        })
        .collect();
    v.sort_by_key(|z| z.0);
    v
}

/// The same from the PostGIS table, areas by PostGIS itself.
fn pg_zones(pg: &Postgres) -> Vec<(i64, f64, f64)> {
    let rows = pg.query("SELECT id, area_m2, ST_Area(geom) FROM landing_zones ORDER BY id");
    rows.lines()
        .filter(|l| !l.is_empty())
        .map(|l| {
            let c: Vec<&str> = l.split('|').collect();
            (
                c[0].parse().unwrap(),
                c[1].parse().unwrap(),
                c[2].parse().unwrap(),
            )
        })
        .collect()
}

fn assert_same_zones(pg: &Postgres, gpkg: &Path) {
    let (a, b) = (pg_zones(pg), gpkg_zones(gpkg));
    assert_eq!(a.len(), b.len(), "zones in PostGIS and in the GeoPackage");
    for (p, g) in a.iter().zip(&b) {
        assert_eq!(p.0, g.0, "ids");
        assert_eq!(p.1, g.1, "area_m2 of zone {}", p.0);
        assert!(
            (p.2 - g.2).abs() < 1e-6 * g.2.max(1.0),
            "polygon area of {}",
            p.0
        );
        assert!(
            (p.2 - p.1).abs() < 1e-6 * p.1,
            "zone {}: ST_Area = area_m2",
            p.0
        );
    }
    assert_eq!(
        pg.count("touchdown"),
        b.len(),
        "one touchdown point per zone"
    );
}

#[test]
fn postgis_holds_the_zones_of_the_geopackage_and_nearest_reads_it() {
    let t = tempfile::tempdir().unwrap();
    let pg = Postgres::start(&t.path().join("pg"));
    let (dsm, dtm) = athens();
    let gpkg = t.path().join("z.gpkg");
    for z in [pg.conn(), s(&gpkg).to_string()] {
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&t.path().join("z.tif")),
            "--zones",
            &z,
            "--min-area",
            "25",
            "-q",
        ]);
    }
    assert_same_zones(&pg, &gpkg);
    // Spatial indexes and the run's parameters, as SERVING.md says.
    let idx = pg
        .query("SELECT indexdef FROM pg_indexes WHERE tablename IN ('landing_zones', 'touchdown')");
    assert_eq!(idx.matches("USING gist").count(), 2, "{idx}");
    assert_eq!(idx.matches("UNIQUE INDEX").count(), 2 + 2, "{idx}");
    assert_eq!(
        pg.query("SELECT value FROM landing_sites_metadata WHERE key = 'MIN_AREA_M2'"),
        "25"
    );
    let points = all_points(&pg.conn());
    for q in asks(&points, 12, 9) {
        same_answer(&pg.conn(), &points, &q);
    }
    // The exact KNN statement of docs/SERVING.md, read from the page, on points with ties.
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/SERVING.md"))
            .unwrap();
    let statement = doc
        .split("-- nearest: exact\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("docs/SERVING.md holds the nearest statement");
    pg.query("CREATE SCHEMA lattice");
    let lattice = lattice_points(t.path(), 3000);
    sh(
        "ogr2ogr",
        &[
            "-f",
            "PostgreSQL",
            &pg.conn(),
            s(&lattice),
            "-nln",
            "lattice.touchdown",
            "-lco",
            "GEOMETRY_NAME=geom",
        ],
    );
    let lattice_points = all_points(s(&lattice));
    for q in asks(&lattice_points, 20, 3) {
        let r = q.min_radius.unwrap_or(0.0);
        let got = pg.query(&format!(
            "{} EXECUTE nearest({}, {}, {r}, {});",
            statement.replace("FROM touchdown", "FROM lattice.touchdown"),
            q.x,
            q.y,
            q.k
        ));
        // Rows (id|distance|…), not psql's command tags.
        let got: Vec<i64> = got
            .lines()
            .filter(|l| l.contains('|'))
            .map(|l| {
                l.split('|')
                    .next()
                    .unwrap()
                    .parse()
                    .unwrap_or_else(|_| panic!("{l:?}"))
            })
            .collect();
        let want = brute(
            &lattice_points,
            &Ask {
                min_radius: Some(r),
                min_area: None,
                max_distance: None,
                ..q
            },
        );
        assert_eq!(got, want.iter().map(|h| h.0).collect::<Vec<_>>(), "{q:?}");
    }
    // A connection that fails is refused before any work, nothing written.
    let out = t.path().join("never.tif");
    let bad = format!(
        "PG:host={} port=1 dbname=landing user=postgres",
        s(t.path())
    );
    refused_with(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "--zones",
            &bad,
        ],
        "cannot connect",
    );
    assert!(!out.exists());
}

/// A 3 × 3-file mosaic (1200 × 900 px) with many small zones.
fn mosaic(dir: &Path) -> PathBuf {
    let sc = dir.join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "1200",
        "900",
        "--tiles",
        "3",
        "--seed",
        "5",
        "--landscape",
        "rolling",
    ]);
    sc
}

fn detect_mosaic(sc: &Path, out: &Path, zones: &str, state: Option<&Path>) -> Command {
    let mut c = Command::new(bin());
    c.args([
        "detect",
        "--dsm",
        s(&sc.join("dsm")),
        "--dtm",
        s(&sc.join("dtm")),
    ])
    .args(["--out", s(out), "--zones", zones, "--tile-size", "128"])
    .args(["--min-area", "10", "-q"]);
    if let Some(st) = state {
        c.args(["--state", s(st)]);
    }
    c
}

/// Rewrites a source tile in place: `expr` is a numpy expression of `a` (the values), `y`, `x`.
fn edit(tile: &Path, expr: &str) {
    sh(
        "/usr/bin/python3",
        &["-c", &format!("from osgeo import gdal\nimport numpy as np\nd=gdal.Open('{}', 1)\nb=d.GetRasterBand(1)\na=b.ReadAsArray().astype('float64')\ny,x=np.indices(a.shape)\nnd=b.GetNoDataValue()\na=np.where(a == nd, a, {expr}) if nd is not None else {expr}\nb.WriteArray(a)\nd=None", s(tile))],
    );
}

/// The zones' (id, content_key) rows: what a reader would see.
fn rows(pg: &Postgres) -> String {
    pg.query("SELECT id, content_key FROM landing_zones ORDER BY id")
}

#[test]
fn a_nightly_postgis_update_is_one_transaction_readers_see_whole_states_and_a_kill_changes_nothing()
{
    let t = tempfile::tempdir().unwrap();
    let pg = Postgres::start(&t.path().join("pg"));
    let sc = mosaic(t.path());
    let (out, state, js) = (
        t.path().join("map.tif"),
        t.path().join("state"),
        t.path().join("run.json"),
    );
    let first = detect_mosaic(&sc, &out, &pg.conn(), Some(&state))
        .args(["--summary", s(&js)])
        .status()
        .unwrap();
    assert!(first.success());
    let before = rows(&pg);
    let n_before = pg.count("landing_zones");
    assert!(n_before > 20, "{n_before} zones");
    assert_eq!(summary(&js)["postgis"]["inserted"], n_before);

    // Tonight: one corner tile changes (a flat pad levelled where there was relief, and a
    // building put on flat ground), so zones appear, vanish and change there.
    let tile = sc.join("dsm").join("dsm_0_0.tif");
    edit(&tile, "np.where((x > 40) & (x < 140) & (y > 40) & (y < 140), 123.0, np.where((x > 200) & (x < 230) & (y > 200) & (y < 230), a + 12, a))");
    edit(
        &sc.join("dtm").join("dtm_0_0.tif"),
        "np.where((x > 40) & (x < 140) & (y > 40) & (y < 140), 123.0, a)",
    );

    // 1. A run killed inside its transaction leaves the tables as they were. The metadata
    // table, written last, is held locked, so the run stops inside its transaction.
    let lock = pg.lock("LOCK TABLE landing_sites_metadata IN EXCLUSIVE MODE");
    let mut run = detect_mosaic(&sc, &out, &pg.conn(), Some(&state))
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    pg.wait_for_a_blocked_session(&mut run);
    // The run has deleted and inserted its rows, uncommitted: readers see last night.
    for _ in 0..5 {
        assert_eq!(rows(&pg), before);
        assert_eq!(pg.count("touchdown"), n_before);
    }
    run.kill().unwrap();
    run.wait().unwrap();
    lock.release();
    let start = Instant::now();
    while pg.query("SELECT count(*) FROM pg_stat_activity WHERE application_name <> 'psql' AND backend_type = 'client backend'") != "0" {
        assert!(start.elapsed() < Duration::from_secs(60), "the killed run's session lingers");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(rows(&pg), before, "the killed update changed the tables");
    assert_eq!(pg.count("touchdown"), n_before);

    // 2. The update again, with a reader polling all along: only whole states.
    let lock = pg.lock("LOCK TABLE landing_sites_metadata IN EXCLUSIVE MODE");
    let mut run = detect_mosaic(&sc, &out, &pg.conn(), Some(&state))
        .args(["--summary", s(&js)])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    pg.wait_for_a_blocked_session(&mut run);
    assert_eq!(rows(&pg), before, "mid-update");
    let stop = std::sync::atomic::AtomicBool::new(false);
    let seen = std::thread::scope(|scope| {
        let poller = scope.spawn(|| {
            let mut seen = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let one = pg.query(
                    "SELECT (SELECT count(*) FROM landing_zones) || ' ' || (SELECT count(*) FROM touchdown) || ' ' || (SELECT value FROM landing_sites_metadata WHERE key = 'ZONES')",
                );
                seen.push(one);
            }
            seen
        });
        std::thread::sleep(Duration::from_millis(300));
        lock.release();
        assert!(run.wait().unwrap().success());
        std::thread::sleep(Duration::from_millis(300));
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        poller.join().unwrap()
    });
    let n_after = pg.count("landing_zones");
    let old = format!("{n_before} {n_before} {n_before}");
    let new = format!("{n_after} {n_after} {n_after}");
    assert!(
        seen.iter().all(|c| *c == old || *c == new),
        "a mixed state: {seen:?}"
    );
    assert!(seen.contains(&old) && seen.contains(&new), "{seen:?}");

    // The tables equal a clean run's GeoPackage on tonight's inputs; only changed zones
    // were written.
    let clean = t.path().join("clean.gpkg");
    assert!(
        detect_mosaic(&sc, &t.path().join("clean.tif"), s(&clean), None)
            .status()
            .unwrap()
            .success()
    );
    assert_same_zones(&pg, &clean);
    assert_ne!(rows(&pg), before, "the edit changed zones");
    let u = &summary(&js)["postgis"];
    eprintln!("nightly update: {u} ({n_before} zones before, {n_after} after)");
    let (kept, inserted) = (u["kept"].as_u64().unwrap(), u["inserted"].as_u64().unwrap());
    assert_eq!(kept + inserted, n_after as u64);
    assert!(
        kept > inserted,
        "most zones are untouched by one corner tile: {u}"
    );
    assert!(inserted > 0 && u["deleted"].as_u64().unwrap() > 0, "{u}");
}
