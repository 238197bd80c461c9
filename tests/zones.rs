//! `detect --zones`: one polygon per 8-connected landing component of the output, with exact
//! areas, the input CRS and typed attributes, the same for every tile size.

mod common;

use std::path::Path;

use common::{data, read_u8, run, run_ok};
use gdal::vector::{FieldValue, LayerAccess, OGRFieldType};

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
