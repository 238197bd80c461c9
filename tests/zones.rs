//! `detect --zones`: one valid (GEOS) MultiPolygon per landing component of the output at
//! `--connectivity`, with exact areas, the input CRS and typed attributes, the same for every
//! tile size; feature count = components of class 1 in the COG = the summary's count = the
//! touchdown points; GeoJSON (RFC 7946) and FlatGeobuf read back through OGR.

mod common;

use std::path::Path;

use common::zones::{components as components_at, zones_on};
use common::{data, read_u8, run, run_ok};
use gdal::vector::{FieldValue, Geometry, LayerAccess, OGRFieldType};
use landing_sites::algo::outline::to_wkb;
use landing_sites::Connectivity;
use proptest::prelude::*;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// 8-connected components of class 1: (pixel count) per component, sorted.
fn components(c: &[u8], w: usize, h: usize) -> Vec<u64> {
    let mut seen = vec![false; w * h];
    let mut sizes = vec![];
    for start in 0..w * h {
        if c[start] != 1 || seen[start] {
            continue;
        }
        seen[start] = true;
        let mut stack = vec![start];
        let mut n = 0;
        while let Some(p) = stack.pop() {
            n += 1;
            let (x, y) = ((p % w) as isize, (p / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx >= 0 && ny >= 0 && nx < w as isize && ny < h as isize {
                        let q = ny as usize * w + nx as usize;
                        if c[q] == 1 && !seen[q] {
                            seen[q] = true;
                            stack.push(q);
                        }
                    }
                }
            }
        }
        sizes.push(n);
    }
    sizes.sort();
    sizes
}

/// Pixels, inscribed radius, touchdown point: what identifies a zone across runs.
type ZoneKey = (i64, f64, (f64, f64));

struct Zone {
    pixels: i64,
    area: f64,
    geometry_area: f64,
    radius: f64,
    touchdown: (f64, f64),
    lon: f64,
}

fn zones(path: &Path) -> (Vec<Zone>, gdal::spatial_ref::SpatialRef) {
    let ds = gdal::Dataset::open(path).unwrap();
    let mut layer = ds.layer(0).unwrap();
    let srs = layer.spatial_ref().unwrap();
    let defn = layer.defn();
    let types: Vec<(String, OGRFieldType::Type)> =
        defn.fields().map(|f| (f.name(), f.field_type())).collect();
    for (name, ty) in &types {
        if name == "id" || name == "pixels" {
            // GeoJSON has one number type: a reader narrows small integers to 32 bits.
            assert!(
                *ty == OGRFieldType::OFTInteger64 || *ty == OGRFieldType::OFTInteger,
                "type of {name}"
            );
        } else {
            assert_eq!(*ty, OGRFieldType::OFTReal, "type of {name}");
        }
    }
    for name in [
        "id",
        "area_m2",
        "centroid_x",
        "centroid_y",
        "lon",
        "lat",
        "mean_slope_deg",
        "max_slope_deg",
        "inscribed_radius_m",
        "touchdown_x",
        "touchdown_y",
    ] {
        assert!(types.iter().any(|(n, _)| n == name), "field {name}");
    }

    let mut out = vec![];
    for f in layer.features() {
        let real = |n: &str| match f.field(f.field_index(n).unwrap()).unwrap() {
            Some(FieldValue::RealValue(v)) => v,
            other => panic!("{n}: {other:?}"),
        };
        let pixels = match f.field(f.field_index("pixels").unwrap()).unwrap() {
            Some(FieldValue::Integer64Value(v)) => v,
            Some(FieldValue::IntegerValue(v)) => i64::from(v),
            other => panic!("pixels: {other:?}"),
        };
        let g = f.geometry().unwrap();
        assert!(
            g.is_valid(),
            "feature {pixels} px is not valid: {}",
            g.wkt().unwrap()
        );
        out.push(Zone {
            pixels,
            area: real("area_m2"),
            geometry_area: f.geometry().unwrap().area(),
            radius: real("inscribed_radius_m"),
            touchdown: (real("touchdown_x"), real("touchdown_y")),
            lon: real("lon"),
        });
    }
    (out, srs)
}

#[test]
fn one_feature_per_landing_component_with_exact_areas_for_every_tile_size() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let mut previous: Option<Vec<ZoneKey>> = None;
    for tile in ["37", "128", "1000"] {
        let out = t.path().join(format!("z{tile}.tif"));
        let gpkg = t.path().join(format!("z{tile}.gpkg"));
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "--zones",
            s(&gpkg),
            "--tile-size",
            tile,
            "-q",
        ]);
        let (w, h, c) = read_u8(&out);
        let want = components(&c, w, h);
        let (z, srs) = zones(&gpkg);
        let mut got: Vec<u64> = z.iter().map(|z| z.pixels as u64).collect();
        got.sort();
        assert_eq!(
            got, want,
            "tile {tile}: one feature per 8-connected landing component"
        );
        let landing = c.iter().filter(|&&v| v == 1).count() as f64;
        assert!(
            (z.iter().map(|z| z.geometry_area).sum::<f64>() - landing).abs() < 1e-6,
            "polygon areas add up to the landing area"
        );
        for zone in &z {
            assert!((zone.area - zone.geometry_area).abs() < 1e-6 && zone.radius >= 1.0);
            assert!(
                (23.0..24.5).contains(&zone.lon),
                "WGS 84 longitude of Athens"
            );
        }
        assert!(srs == gdal::Dataset::open(&dsm).unwrap().spatial_ref().unwrap());
        // The same zones, seams or not.
        let mut key: Vec<ZoneKey> = z
            .iter()
            .map(|z| (z.pixels, z.radius, z.touchdown))
            .collect();
        key.sort_by(|a, b| a.partial_cmp(b).unwrap());
        if let Some(p) = &previous {
            assert_eq!(&key, p, "tile {tile}");
        }
        previous = Some(key);
    }
}

#[test]
fn with_min_radius_every_zone_holds_the_disc_and_geojson_works() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let out = t.path().join("z.tif");
    let gj = t.path().join("z.geojson");
    let summary = t.path().join("s.json");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "--zones",
        s(&gj),
        "--min-radius",
        "4",
        "--order",
        "paper",
        "--tile-size",
        "64",
        "-q",
        "--summary",
        s(&summary),
    ]);
    let (z, _) = zones(&gj);
    assert!(!z.is_empty());
    assert!(
        z.iter().all(|z| z.radius >= 4.0),
        "every zone holds a disc of 4 m"
    );
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    assert_eq!(j["zone_features"]["zones"].as_u64(), Some(z.len() as u64));
    assert_eq!(j["zones_with_disc"].as_u64(), Some(z.len() as u64));
    assert!(j["zone_features"]["min_m"].as_f64().unwrap() >= 4.0);
    let names: Vec<String> = common::listing(t.path());
    assert_eq!(
        names,
        ["s.json", "z.geojson", "z.tif", "z.tif.aux.xml"],
        "no temporary files left"
    );
    let o = run(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&t.path().join("q.tif")),
        "--zones",
        "/nonexistent/dir/z.gpkg",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(!t.path().join("q.tif").exists());
}

/// Random class maps dense in corner touches, holes and holes in holes.
fn speckled() -> impl Strategy<Value = (usize, usize, Vec<u8>)> {
    (1usize..36, 1usize..36).prop_flat_map(|(w, h)| {
        (
            Just(w),
            Just(h),
            proptest::collection::vec(prop_oneof![3 => Just(1u8), 2 => Just(2u8)], w * h),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    /// GEOS (through OGR) finds every zone valid, of its pixels' exact area, on a map with a
    /// north-up or a south-up geotransform, for any tile size and connectivity.
    #[test]
    fn every_zone_is_a_valid_multipolygon_of_exact_area(
        (w, h, c) in speckled(), tile in 3usize..20, four in any::<bool>(), south_up in any::<bool>()
    ) {
        let conn = if four { Connectivity::Four } else { Connectivity::Eight };
        let zones = zones_on(&c, w, h, tile, 1, conn);
        prop_assert_eq!(zones.len(), components_at(&c, w, h, conn).1);
        let gt = if south_up {
            [1000.0, 2.0, 0.0, 500.0, 0.0, 2.0]
        } else {
            [1000.0, 2.0, 0.0, 500.0, 0.0, -2.0]
        };
        for (id, z, polys) in &zones {
            let g = Geometry::from_wkb(&to_wkb(polys, &gt)).unwrap();
            prop_assert!(g.is_valid(), "zone {}: {}", id, g.wkt().unwrap());
            prop_assert_eq!(g.geometry_count(), polys.len());
            prop_assert!((g.area() - 4.0 * z.pixels as f64).abs() < 1e-9);
            // RFC 7946's winding: shells counter-clockwise on the map.
            for i in 0..g.geometry_count() {
                let ring = g.get_geometry(i);
                let ring = ring.get_geometry(0);
                let shell: Vec<(f64, f64)> = (0..ring.point_count() as i32)
                    .map(|k| { let p = ring.get_point(k); (p.0, p.1) })
                    .collect();
                let a2: f64 = shell.windows(2).map(|p| p[0].0 * p[1].1 - p[1].0 * p[0].1).sum();
                prop_assert!(a2 > 0.0, "zone {}: a clockwise shell", id);
            }
        }
    }
}

fn summary_of(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// On a synthetic town (corner touches, yards, seams every 97 px): for each order and
/// connectivity, features = components of class 1 in the COG = the summary's count = touchdown
/// points, each point inside its zone, every feature valid.
#[test]
fn one_definition_of_a_zone_in_map_file_and_summary() {
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "700",
        "500",
        "--seed",
        "7",
        "--landscape",
        "urban",
    ]);
    for (order, conn) in [
        ("strict", "8"),
        ("paper", "8"),
        ("strict", "4"),
        ("paper", "4"),
    ] {
        let out = t.path().join(format!("{order}{conn}.tif"));
        let gpkg = t.path().join(format!("{order}{conn}.gpkg"));
        let sum = t.path().join(format!("{order}{conn}.json"));
        let o = run_ok(&[
            "detect",
            "--dsm",
            s(&sc.join("dsm.tif")),
            "--dtm",
            s(&sc.join("dtm.tif")),
            "--out",
            s(&out),
            "--zones",
            s(&gpkg),
            "--summary",
            s(&sum),
            "--order",
            order,
            "--connectivity",
            conn,
            "--tile-size",
            "97",
        ]);
        let (w, h, c) = read_u8(&out);
        let want = components_at(
            &c,
            w,
            h,
            if conn == "4" {
                Connectivity::Four
            } else {
                Connectivity::Eight
            },
        )
        .1;
        let (z, _) = zones(&gpkg);
        assert_eq!(
            z.len(),
            want,
            "{order} {conn}: features = components of class 1"
        );
        assert_eq!(
            summary_of(&sum)["landing_zones"].as_u64(),
            Some(want as u64)
        );
        let line = String::from_utf8_lossy(&o.stderr);
        assert!(line.contains(&format!(": {want} landing zones")), "{line}");
        let ds = gdal::Dataset::open(&gpkg).unwrap();
        // Both layers spatially indexed: one R-tree entry per feature, exactly the box SQLite
        // makes of the geometry's bounds (an R-tree filled by SQLite itself from the features,
        // the GeoPackage standard's statement, is the oracle), and a tree SQLite's own
        // integrity check passes (the index is packed whole after the features, `gpkg_index`).
        for layer in ["landing_zones", "touchdown"] {
            let one = |sql: String| -> String {
                let mut rs = ds
                    .execute_sql(sql, None, gdal::vector::sql::Dialect::DEFAULT)
                    .unwrap()
                    .unwrap();
                let f = rs.features().next().unwrap();
                f.field_as_string(0).unwrap().unwrap()
            };
            let rtree = format!("rtree_{layer}_geom");
            assert_eq!(
                one(format!("SELECT count(*) FROM {rtree}")),
                want.to_string()
            );
            assert_eq!(
                one(format!("SELECT rtreecheck('{rtree}')")),
                "ok",
                "{layer}"
            );
            let oracle = format!("temp.oracle_{layer}");
            for sql in [
                format!("CREATE VIRTUAL TABLE {oracle} USING rtree(id, minx, maxx, miny, maxy)"),
                format!(
                    "INSERT INTO {oracle} SELECT fid, ST_MinX(geom), ST_MaxX(geom), \
                     ST_MinY(geom), ST_MaxY(geom) FROM {layer}"
                ),
            ] {
                ds.execute_sql(sql, None, gdal::vector::sql::Dialect::DEFAULT)
                    .unwrap();
            }
            for (a, b) in [(&rtree, &oracle), (&oracle, &rtree)] {
                assert_eq!(
                    one(format!(
                        "SELECT count(*) FROM (SELECT * FROM {a} EXCEPT SELECT * FROM {b})"
                    )),
                    "0",
                    "{layer}: R-tree entries are SQLite's boxes of the geometries"
                );
            }
        }
        let mut points = ds.layer_by_name("touchdown").unwrap();
        assert_eq!(points.feature_count() as usize, want);
        {
            use gdal::Metadata;
            assert_eq!(points.metadata_item("ORDER", "").as_deref(), Some(order));
            assert_eq!(
                points.metadata_item("CONNECTIVITY", "").as_deref(),
                Some(conn)
            );
            assert!(
                points.metadata_item("MIN_AREA_M2", "").is_some(),
                "parameters with units"
            );
        }
        let mut polys = ds.layer_by_name("landing_zones").unwrap();
        let shapes: std::collections::HashMap<i64, Geometry> = polys
            .features()
            .map(|f| {
                (
                    f.field_as_integer64(f.field_index("id").unwrap())
                        .unwrap()
                        .unwrap(),
                    f.geometry().unwrap().clone(),
                )
            })
            .collect();
        for p in points.features() {
            let id = p
                .field_as_integer64(p.field_index("id").unwrap())
                .unwrap()
                .unwrap();
            assert!(
                shapes[&id].contains(p.geometry().unwrap()),
                "touchdown {id} inside its zone"
            );
        }
        if order == "strict" {
            let (zz, _) = zones(&gpkg);
            assert!(
                zz.iter().all(|z| z.area >= 100.0),
                "strict: every zone meets --min-area"
            );
        }
        // Without --zones the summary still counts the map's components.
        let sum2 = t.path().join(format!("{order}{conn}-plain.json"));
        run_ok(&[
            "detect",
            "--dsm",
            s(&sc.join("dsm.tif")),
            "--dtm",
            s(&sc.join("dtm.tif")),
            "--out",
            s(&t.path().join("plain.tif")),
            "--summary",
            s(&sum2),
            "-q",
            "--order",
            order,
            "--connectivity",
            conn,
            "--tile-size",
            "97",
        ]);
        assert_eq!(
            summary_of(&sum2)["landing_zones"].as_u64(),
            Some(want as u64),
            "{order} {conn}"
        );
    }
}

/// GeoJSON is RFC 7946 (WGS 84, no `crs` member) and FlatGeobuf reads back with the same
/// zones as the GeoPackage; any other extension is refused before any work, with the list.
#[test]
fn formats_follow_the_extension() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let mut areas = vec![];
    for ext in ["gpkg", "geojson", "fgb"] {
        let z = t.path().join(format!("z.{ext}"));
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&t.path().join(format!("{ext}.tif"))),
            "--zones",
            s(&z),
            "-q",
        ]);
        let (zs, srs) = zones(&z);
        let mut a: Vec<i64> = zs.iter().map(|z| z.pixels).collect();
        a.sort();
        areas.push(a);
        if ext == "geojson" {
            let text = std::fs::read_to_string(&z).unwrap();
            let j: serde_json::Value = serde_json::from_str(&text).unwrap();
            assert!(j.get("crs").is_none(), "RFC 7946 has no crs member");
            assert!(srs.is_geographic(), "WGS 84 longitude/latitude");
            // The first position, whatever the nesting (GDAL writes one-part zones as Polygon).
            let mut c = &j["features"][0]["geometry"]["coordinates"];
            while c[0].is_array() {
                c = &c[0];
            }
            assert!(
                (23.0..24.5).contains(&c[0].as_f64().unwrap()),
                "longitude first: {c}"
            );
        }
    }
    assert!(areas.windows(2).all(|p| p[0] == p[1]));
    let bad = t.path().join("z.shp");
    let msg = common::refused_with(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&t.path().join("x.tif")),
            "--zones",
            s(&bad),
        ],
        ".fgb",
    );
    assert!(msg.contains(".gpkg") && msg.contains(".geojson"), "{msg}");
    assert!(!t.path().join("x.tif").exists() && !bad.exists());
}

/// RFC 7946 GeoJSON needs a CRS to transform from: EA tiles without `.prj` are refused (exit
/// 2, nothing written) until `-a_srs` gives theirs.
#[test]
fn geojson_of_inputs_without_a_crs_is_refused_until_a_srs() {
    let t = tempfile::tempdir().unwrap();
    let tiles = data("ea_tl35ne_dsm");
    let (out, z) = (t.path().join("o.tif"), t.path().join("z.geojson"));
    let args = [
        "detect",
        "--dsm",
        s(&tiles),
        "--dtm",
        s(&tiles),
        "--out",
        s(&out),
        "--zones",
        s(&z),
        "-q",
    ];
    common::refused_with(&args, "-a_srs");
    assert!(common::listing(t.path()).is_empty(), "nothing written");
    // The DSM tiles stand in for the DTM (there are no DTM tiles).
    let srs_given = ["-a_srs", "EPSG:27700", "--accept", "identical-models"];
    run_ok(&[&args[..], &srs_given].concat());
    let (zs, srs) = zones(&z);
    assert!(!zs.is_empty() && srs.is_geographic());
}

/// Pass 1 keeps each component's slope sums for the zones pass (no second DSM decode): the
/// zones — statistics bit for bit, geometry, touchdown layer — are those of the pass that
/// recomputes the slope pixel by pixel, on real data and on a synthetic town, in strict order
/// with and without --min-radius and exclusions; in paper order, where zones are not pass 1's
/// components, the kept sums are not used.
#[test]
fn zones_from_kept_slopes_equal_zones_from_the_dsm() {
    let t = tempfile::tempdir().unwrap();
    let (adsm, adtm) = common::athens();
    let town = t.path().join("town");
    run_ok(&[
        "synth",
        "--out",
        town.to_str().unwrap(),
        "--size",
        "700",
        "600",
        "--landscape",
        "urban",
        "--seed",
        "3",
    ]);
    let (tdsm, tdtm) = (town.join("dsm.tif"), town.join("dtm.tif"));
    let roads = town.join("roads.gpkg");
    let cases: Vec<(&Path, &Path, Vec<&str>)> = vec![
        (&adsm, &adtm, vec![]),
        (&adsm, &adtm, vec!["--min-radius", "3"]),
        (&tdsm, &tdtm, vec!["--tile-size", "128"]),
        (
            &tdsm,
            &tdtm,
            vec!["--tile-size", "96", "--exclude", roads.to_str().unwrap()],
        ),
        (&tdsm, &tdtm, vec!["--order", "paper", "--tile-size", "128"]),
    ];
    for (i, (dsm, dtm, extra)) in cases.iter().enumerate() {
        let mut out = Vec::new();
        for mode in ["kept", "pixel"] {
            let z = t.path().join(format!("z{i}-{mode}.gpkg"));
            let mut c = std::process::Command::new(common::bin());
            c.args([
                "detect",
                "--dsm",
                dsm.to_str().unwrap(),
                "--dtm",
                dtm.to_str().unwrap(),
            ])
            .args(["--out", t.path().join("o.tif").to_str().unwrap()])
            .args(["--zones", z.to_str().unwrap(), "--min-area", "30", "-q"])
            .args(extra);
            if mode == "pixel" {
                c.env("LANDING_SITES_ZONE_SLOPES", "pixel");
            }
            let o = c.output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            out.push(common::zone_features(&z));
        }
        assert!(out[0].len() > 4, "case {i}: {} features", out[0].len());
        assert_eq!(out[0], out[1], "case {i}: {extra:?}");
    }
}

/// Outline pieces of open seam zones sent through the spill file (`engine::spill`, budget 0)
/// give the same features as pieces kept in memory, and the file leaves nothing behind.
#[test]
fn zones_through_the_spill_file_are_the_zones_kept_in_memory() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let mut features = Vec::new();
    for budget in [None, Some("0")] {
        let dir = t.path().join(format!("run-{}", budget.unwrap_or("memory")));
        std::fs::create_dir(&dir).unwrap();
        let (out, z) = (dir.join("o.tif"), dir.join("z.gpkg"));
        let mut c = std::process::Command::new(common::bin());
        c.args([
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
        ])
        .args(["--zones", s(&z), "--tile-size", "37", "-v"]);
        if let Some(b) = budget {
            c.env("LANDING_SITES_ZONE_SPILL_BYTES", b);
        }
        let o = c.output().unwrap();
        let log = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{log}");
        assert_eq!(
            log.contains("went through the spill file"),
            budget.is_some(),
            "{log}"
        );
        let mut left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(
            left,
            ["o.tif", "o.tif.aux.xml", "z.gpkg"],
            "the outputs (and the class names' side file), nothing else"
        );
        features.push(common::zone_features(&z));
    }
    assert!(features[0].len() > 10, "{} features", features[0].len());
    assert_eq!(features[0], features[1]);
}

/// SQLite's page size of a zones GeoPackage, read back through OGR.
fn page_size(gpkg: &Path) -> i64 {
    let ds = gdal::Dataset::open(gpkg).unwrap();
    let mut rs = ds
        .execute_sql(
            "PRAGMA page_size",
            None,
            gdal::vector::sql::Dialect::DEFAULT,
        )
        .unwrap()
        .unwrap();
    let f = rs.features().next().unwrap();
    f.field_as_integer64(0).unwrap().unwrap()
}

/// A GeoPackage of a raster of 4 Mpx or more gets 64 KiB SQLite pages (a large zone's blob is
/// written in a sixteenth of the calls), a smaller raster's keeps SQLite's 4 KiB; a page size
/// the user sets through GDAL's OGR_SQLITE_PRAGMA wins; the zones are the same whatever the
/// pages.
#[test]
fn large_rasters_get_large_geopackage_pages_unless_the_user_sets_them() {
    let t = tempfile::tempdir().unwrap();
    // 2000 × 2000 px of flat ground with a block of buildings: one zone with a hole.
    let (w, h) = (2000usize, 2000usize);
    let dtm = vec![20.0; w * h];
    let mut dsm = dtm.clone();
    for r in 700..900 {
        for c in 300..1200 {
            dsm[r * w + c] = 32.0;
        }
    }
    let (athens_dsm, _) = common::athens();
    let write = |name: &str, v: &[f64]| {
        let p = t.path().join(name);
        let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
        let mut ds = driver.create_with_band_type::<f32, _>(&p, w, h, 1).unwrap();
        ds.set_geo_transform(&[500_000.0, 1.0, 0.0, 200_000.0, 0.0, -1.0])
            .unwrap();
        let like = gdal::Dataset::open(&athens_dsm).unwrap();
        ds.set_spatial_ref(&like.spatial_ref().unwrap()).unwrap();
        let mut b = gdal::raster::Buffer::new((w, h), v.iter().map(|&x| x as f32).collect());
        ds.rasterband(1)
            .unwrap()
            .write((0, 0), (w, h), &mut b)
            .unwrap();
        p
    };
    let (dsm, dtm) = (write("dsm.tif", &dsm), write("dtm.tif", &dtm));
    let detect = |gpkg: &Path, pragma: Option<&str>| {
        let out = gpkg.with_extension("tif");
        let mut c = std::process::Command::new(common::bin());
        c.args([
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
        ]);
        c.args(["--zones", s(gpkg), "-q"]);
        match pragma {
            Some(p) => c.env("OGR_SQLITE_PRAGMA", p),
            None => c.env_remove("OGR_SQLITE_PRAGMA"),
        };
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let large = t.path().join("large.gpkg");
    detect(&large, None);
    assert_eq!(page_size(&large), 65536);
    let theirs = t.path().join("theirs.gpkg");
    detect(&theirs, Some("page_size=8192"));
    assert_eq!(page_size(&theirs), 8192);
    // Another pragma of the user's is kept beside the page size.
    let beside = t.path().join("beside.gpkg");
    detect(&beside, Some("journal_mode=MEMORY"));
    assert_eq!(page_size(&beside), 65536);
    let features = common::zone_features(&large);
    assert_eq!(features.len(), 2, "one zone and its touchdown point");
    assert_eq!(common::zone_features(&theirs), features);
    assert_eq!(common::zone_features(&beside), features);
    // Athens (about a megapixel): SQLite's default.
    let (a_dsm, a_dtm) = common::athens();
    let small = t.path().join("small.gpkg");
    run_ok(&[
        "detect",
        "--dsm",
        s(&a_dsm),
        "--dtm",
        s(&a_dtm),
        "--out",
        s(&small.with_extension("tif")),
        "--zones",
        s(&small),
        "-q",
    ]);
    assert_eq!(page_size(&small), 4096);
}

/// Every zone's lon/lat is its touchdown point transformed to WGS 84 by GDAL from the DSM's
/// own CRS (read from the file, not from the tool's WKT): whatever thread made the tool's
/// transformation, and whether the writer's is a copy from GDAL's cache, the coordinates are
/// these to the bit; in every format.
#[test]
fn lon_lat_are_the_touchdown_points_in_wgs84_from_the_dsms_own_crs() {
    use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = common::athens();
    let mut from = gdal::Dataset::open(&dsm).unwrap().spatial_ref().unwrap();
    from.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let mut wgs = SpatialRef::from_epsg(4326).unwrap();
    wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let ct = CoordTransform::new(&from, &wgs).unwrap();
    for (name, threads) in [("z.gpkg", "2"), ("t1.gpkg", "1"), ("z.fgb", "2")] {
        let zones = t.path().join(name);
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&t.path().join(format!("{name}.tif"))),
            "--zones",
            s(&zones),
            "--threads",
            threads,
            "-q",
        ]);
        let ds = gdal::Dataset::open(&zones).unwrap();
        let mut layer = ds.layer_by_name("landing_zones").unwrap();
        let mut n = 0;
        for f in layer.features() {
            let real = |n: &str| {
                f.field_as_double(f.field_index(n).unwrap())
                    .unwrap()
                    .unwrap()
            };
            let (mut x, mut y, mut z) = ([real("touchdown_x")], [real("touchdown_y")], [0.0]);
            ct.transform_coords(&mut x, &mut y, &mut z).unwrap();
            assert_eq!((real("lon"), real("lat")), (x[0], y[0]), "{name}");
            n += 1;
        }
        assert!(n > 10, "{name}: {n} zones");
    }
}

/// Every attribute of every feature (mean slope and centroid included, compared as written)
/// and every geometry is the same whatever the tile size, the thread count or `--state`: a
/// zone's sums do not depend on how tiles cut it (the slope sum is fixed point).
#[test]
fn every_attribute_is_the_same_for_every_tile_size_thread_count_and_state() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let mut previous: Option<Vec<String>> = None;
    let runs: [(&str, &str, bool); 5] = [
        ("37", "2", false),
        ("128", "1", false),
        ("1000", "2", false),
        ("100", "2", true),
        ("37", "1", true),
    ];
    for (i, (tile, threads, state)) in runs.into_iter().enumerate() {
        let out = t.path().join(format!("z{i}.tif"));
        let gpkg = t.path().join(format!("z{i}.gpkg"));
        let st = t.path().join(format!("state{i}"));
        let mut a = vec![
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "--zones",
            s(&gpkg),
            "--tile-size",
            tile,
            "--threads",
            threads,
            "-q",
        ];
        if state {
            a.extend(["--state", s(&st)]);
        }
        run_ok(&a);
        let features = common::zone_features(&gpkg);
        assert!(features.len() > 40, "{} features", features.len());
        if let Some(p) = &previous {
            let differ = features.iter().zip(p).filter(|(a, b)| a != b).count();
            assert_eq!(differ, 0, "tile {tile}, {threads} threads, state {state}");
        }
        previous = Some(features);
    }
}
