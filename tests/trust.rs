//! A map you can trust (SPEC step 1, classes 4 and 5, input checks), end to end on the real
//! Athens pair: swapped models and mixed folders refused, DSM gaps never landing, exclusion
//! layers made with OGR (a lake polygon in the DSM's CRS, a road line in WGS 84, raster masks)
//! kept out for every tile size, and a changed layer rerunning under `--state`.

mod common;

use std::path::{Path, PathBuf};

use common::{athens, distance_to_line, listing, read, read_u8, run_ok, write_like};
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{Geometry, LayerAccess, LayerOptions, OGRwkbGeometryType};
use gdal::DriverManager;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Refused with exit 2, `needle` in the message, nothing left in the output's folder.
fn refused(args: &[&str], out_dir: &Path, needle: &str) -> String {
    let err = common::refused_with(args, needle);
    assert!(listing(out_dir).is_empty(), "left {:?}", listing(out_dir));
    err
}

fn summary(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn swapped_models_are_refused_unless_accepted() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o.tif");
    let args = [
        "detect",
        "--dsm",
        s(&dem),
        "--dtm",
        s(&dsm),
        "--out",
        s(&out),
    ];
    let err = refused(&args, t.path(), "swapped");
    assert!(err.contains("--accept swapped-models"), "{err}");
    // The name says it too (a warning).
    assert!(err.contains("named like"), "{err}");
    // The right way round passes; accepted, the swapped pair runs and the summary says so.
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "-q",
    ]);
    let sum = t.path().join("s.json");
    let mut a = args.to_vec();
    a.extend(["--accept", "swapped-models", "--summary", s(&sum), "-q"]);
    run_ok(&a);
    let j = summary(&sum);
    assert_eq!(j["accepted"][0]["check"], "swapped-models", "{j}");
    assert!(j["accepted"][0]["finding"]
        .as_str()
        .unwrap()
        .contains("swapped"));
}

/// The `N` and `M` of "pass 1 stopped after N of M tiles" in `err`.
fn stopped_after(err: &str) -> (usize, usize) {
    let rest = err.split("pass 1 stopped after ").nth(1).expect(err);
    let words: Vec<&str> = rest.split_whitespace().take(3).collect();
    (words[0].parse().unwrap(), words[2].parse().unwrap())
}

#[test]
fn a_swapped_pair_stops_pass_1_once_the_tiles_left_cannot_change_the_verdict() {
    // Swapped, half of Athens' pixels hang below the ground: a few of 169 tiles decide what
    // all would, so pass 1 stops there rather than both passes running to the refusal.
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let st = t.path().join("state");
    let mut args = vec![
        "detect",
        "--dsm",
        s(&dem),
        "--dtm",
        s(&dsm),
        "--out",
        s(&out),
        "--tile-size",
        "32",
        "-v",
    ];
    let err = refused(&args, &outs, "look swapped");
    let (n, all) = stopped_after(&err);
    assert!(all == 169 && n < all / 2, "{err}");
    assert!(
        err.contains(&format!("whatever the other {} hold", all - n))
            && err.contains("--accept swapped-models")
            && !err.contains("pass 2:"),
        "{err}"
    );
    // With --state the tiles computed by then are kept and still count: refused again.
    args.extend(["--state", s(&st)]);
    for _ in 0..2 {
        let err = refused(&args, &outs, "look swapped");
        assert!(err.contains("--accept swapped-models"), "{err}");
    }
    // Accepted, the whole raster is read and its counts say the same.
    let sum = t.path().join("s.json");
    args.truncate(args.len() - 3);
    args.extend(["--accept", "swapped-models", "--summary", s(&sum)]);
    run_ok(&args);
    let finding = summary(&sum)["accepted"][0]["finding"].to_string();
    assert!(finding.contains("look swapped"), "{finding}");
    // Accepted under --state, then run again without --accept: refused as a clean run is
    // (not "up to date" with the last run's acceptance), the published map left as it was;
    // with the acceptance again, up to date.
    let st2 = t.path().join("state-accepted");
    let mut accepted = args.clone();
    accepted.extend(["--state", s(&st2)]);
    run_ok(&accepted);
    let published = std::fs::read(&out).unwrap();
    let plain = accepted[..accepted.len() - 6].to_vec();
    let mut without = plain.clone();
    without.extend(["--state", s(&st2)]);
    let err = common::refused_with(&without, "look swapped");
    assert!(err.contains("--accept swapped-models"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), published);
    let o = common::run(&accepted);
    let said = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success() && said.contains("up to date"), "{said}");
    // Up to date, it still says what the map rests on: the recorded run's acceptance and
    // warnings (the DSM gaps it found), the name warnings once.
    assert!(
        said.contains("accepted: ")
            && said.contains("look swapped")
            && said.contains("taken as DSM gaps")
            && said.matches("is named like a terrain model").count() == 1,
        "{said}"
    );
    // Exact, not a guess from the first tiles: the right pair with its top 32 rows (the
    // first band of tiles read) lowered a metre under the DTM looks swapped in those tiles,
    // yet the whole has 9 % below and far more above the object height, and passes.
    let lowered = t.path().join("lowered-dsm.tif");
    let (top, bare) = (read(&dsm), read(&dem));
    let values: Vec<f64> = (0..top.w * top.h)
        .map(|i| match i / top.w < 32 {
            true if !bare.values[i].is_nan() => bare.values[i] - 1.0,
            _ => top.values[i],
        })
        .map(|v| if v.is_nan() { -9999.0 } else { v })
        .collect();
    write_like(&dsm, &lowered, &values, false, -9999.0);
    run_ok(&[
        "detect",
        "--dsm",
        s(&lowered),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--tile-size",
        "32",
        "-q",
    ]);
}

#[test]
fn one_surface_given_as_both_models_is_refused_unless_accepted() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let copy = t.path().join("copy-of-the-dsm.tif");
    std::fs::copy(&dsm, &copy).unwrap();
    for dtm in [&dsm, &copy] {
        let args = [
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(dtm),
            "--out",
            s(&out),
        ];
        let err = refused(&args, &outs, "one surface given twice");
        assert!(
            err.contains("100.0 %") && err.contains("--accept identical-models"),
            "{err}"
        );
    }
    // What the check keeps from being published: flat roofs as landing ground.
    let sum = t.path().join("s.json");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&copy),
        "--out",
        s(&out),
        "-q",
        "--accept",
        "identical-models",
        "--summary",
        s(&sum),
    ]);
    let j = summary(&sum);
    assert_eq!(j["accepted"][0]["check"], "identical-models", "{j}");
    let fake = j["class_pixels"]["landing"].as_u64().unwrap();
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "-q",
        "--summary",
        s(&sum),
    ]);
    let real = summary(&sum)["class_pixels"]["landing"].as_u64().unwrap();
    assert!(
        fake > real * 2,
        "{fake} landing pixels from one surface, {real} from the pair"
    );
}

#[test]
fn a_folder_holding_both_models_is_refused_naming_two_files() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let both = t.path().join("tiles");
    std::fs::create_dir(&both).unwrap();
    std::fs::copy(&dsm, both.join("athens_dsm.tif")).unwrap();
    std::fs::copy(&dem, both.join("athens_dtm.tif")).unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let err = refused(
        &[
            "detect",
            "--dsm",
            s(&both),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
        ],
        &outs,
        "overlap",
    );
    assert!(
        err.contains("athens_dsm.tif") && err.contains("athens_dtm.tif"),
        "{err}"
    );
}

#[test]
fn a_crs_on_one_side_only_is_refused() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    // The DTM's values and geotransform without its CRS.
    let r = read(&dem);
    let bare = t.path().join("dtm-no-crs.tif");
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver
        .create_with_band_type::<f64, _>(&bare, r.w, r.h, 1)
        .unwrap();
    ds.set_geo_transform(&r.gt).unwrap();
    {
        let mut b = ds.rasterband(1).unwrap();
        let mut buf = gdal::raster::Buffer::new((r.w, r.h), r.values.clone());
        b.write((0, 0), (r.w, r.h), &mut buf).unwrap();
    }
    drop(ds);
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    refused(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&bare),
            "--out",
            s(&out),
        ],
        &outs,
        "declares none",
    );
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&bare),
        "--out",
        s(&out),
        "--accept",
        "one-sided-crs",
        "-q",
    ]);
}

/// The Athens DSM with a 40 × 30 "lake" of no return on mostly open ground.
fn with_lake(dir: &Path) -> (PathBuf, Vec<usize>) {
    let (dsm, _) = athens();
    let mut r = read(&dsm);
    let mut lake = Vec::new();
    for y in 360..390 {
        for x in 320..360 {
            r.values[y * r.w + x] = f64::NAN;
            lake.push(y * r.w + x);
        }
    }
    let path = dir.join("dsm-lake.tif");
    write_like(&dsm, &path, &r.values, false, -9999.0);
    (path, lake)
}

#[test]
fn dsm_gaps_over_valid_dtm_are_class_4_and_never_landing() {
    let (_, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let (lake_dsm, lake) = with_lake(t.path());
    let out = t.path().join("o.tif");
    let sum = t.path().join("s.json");
    run_ok(&[
        "detect",
        "--dsm",
        s(&lake_dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--summary",
        s(&sum),
        "-q",
    ]);
    let (_, _, c) = read_u8(&out);
    assert!(
        lake.iter().all(|&i| c[i] == 4),
        "every lake pixel is class 4"
    );
    assert_eq!(
        c.iter().filter(|&&v| v == 4).count(),
        lake.len(),
        "only gaps are class 4"
    );
    let j = summary(&sum);
    assert_eq!(j["class_pixels"]["no_surface"], lake.len() as u64);
    assert_eq!(j["parameters"]["dsm_gaps"], "no-surface");
    // The paper's fill: the lake becomes ground again, some of it landing.
    let paper = t.path().join("p.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&lake_dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&paper),
        "--dsm-gaps",
        "ground",
        "-q",
    ]);
    let (_, _, p) = read_u8(&paper);
    assert!(!p.contains(&4));
    assert!(
        lake.iter().filter(|&&i| p[i] == 1).count() > lake.len() / 4,
        "filled from a flat DTM, the lake is a landing zone"
    );
    // Colour table and metadata name the class.
    let ds = gdal::Dataset::open(&out).unwrap();
    let band = ds.rasterband(1).unwrap();
    let ct = band.color_table().unwrap();
    let e = ct.entry_as_rgb(4).unwrap();
    assert_eq!((e.r, e.g, e.b), (128, 128, 128));
    use gdal::Metadata;
    assert!(ds
        .metadata_item("CLASSES", "")
        .unwrap()
        .contains("4=no-surface-data"));
}

/// Geographic coordinates of pixel-space points of a raster with `gt` in `srs`.
fn world(gt: &[f64; 6], px: &[(f64, f64)]) -> Vec<(f64, f64)> {
    px.iter()
        .map(|&(c, r)| (gt[0] + c * gt[1], gt[3] + r * gt[5]))
        .collect()
}

/// A GeoPackage with one layer of `geoms` in `srs`.
fn write_layer(path: &Path, srs: &SpatialRef, geoms: &[Geometry]) {
    let driver = DriverManager::get_driver_by_name(if s(path).ends_with(".geojson") {
        "GeoJSON"
    } else {
        "GPKG"
    })
    .unwrap();
    let mut ds = driver.create_vector_only(path).unwrap();
    let layer = ds
        .create_layer(LayerOptions {
            name: "features",
            srs: Some(srs),
            ty: OGRwkbGeometryType::wkbUnknown,
            options: None,
        })
        .unwrap();
    for g in geoms {
        let mut f = gdal::vector::Feature::new(layer.defn()).unwrap();
        f.set_geometry(g.clone()).unwrap();
        f.create(&layer).unwrap();
    }
}

fn wkt_polygon(pts: &[(f64, f64)]) -> Geometry {
    let ring: Vec<String> = pts.iter().map(|(x, y)| format!("{x} {y}")).collect();
    Geometry::from_wkt(&format!("POLYGON (({}))", ring.join(", "))).unwrap()
}

fn wkt_line(pts: &[(f64, f64)]) -> Geometry {
    let p: Vec<String> = pts.iter().map(|(x, y)| format!("{x} {y}")).collect();
    Geometry::from_wkt(&format!("LINESTRING ({})", p.join(", "))).unwrap()
}

fn inside(p: (f64, f64), poly: &[(f64, f64)]) -> bool {
    let mut c = false;
    for i in 0..poly.len() - 1 {
        let (a, b) = (poly[i], poly[i + 1]);
        if (a.1 > p.1) != (b.1 > p.1) && p.0 < (b.0 - a.0) * (p.1 - a.1) / (b.1 - a.1) + a.0 {
            c = !c;
        }
    }
    c
}

/// The Athens pair, the DSM's values and its CRS (x east, y north).
fn athens_in_its_crs() -> (PathBuf, PathBuf, common::Raster, SpatialRef) {
    let (dsm, dem) = athens();
    let r = read(&dsm);
    let ds = gdal::Dataset::open(&dsm).unwrap();
    let mut srs = ds.spatial_ref().unwrap();
    srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    (dsm, dem, r, srs)
}

#[test]
fn an_invalid_polygon_is_excluded_whole_with_and_without_a_buffer() {
    let (dsm, dem, r, srs) = athens_in_its_crs();
    let t = tempfile::tempdir().unwrap();
    // A bow tie over most of the scene: one ring crossing itself at its centre, invalid for
    // GEOS (whose buffer of it keeps one of its two triangles).
    let bow = world(
        &r.gt,
        &[
            (10.2, 10.7),
            (390.1, 380.4),
            (390.6, 20.3),
            (10.9, 390.2),
            (10.2, 10.7),
        ],
    );
    let g = wkt_polygon(&bow);
    assert!(!g.is_valid(), "the bow tie is invalid");
    let path = t.path().join("bow.gpkg");
    write_layer(&path, &srs, &[g]);
    let base = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "-q",
        "--exclude",
        s(&path),
    ];
    for buffer in [0.0, 5.0] {
        let mut maps = Vec::new();
        for tile in ["64", "333"] {
            let out = t.path().join(format!("o{tile}.tif"));
            let b = buffer.to_string();
            let args = [
                "--out",
                s(&out),
                "--exclude-buffer",
                &b,
                "--tile-size",
                tile,
            ];
            run_ok(&[&base[..], &args].concat());
            maps.push(read_u8(&out).2);
        }
        assert_eq!(maps[0], maps[1], "buffer {buffer}: tile 64 = tile 333");
        let (mut covered, mut kept_out) = (0, 0);
        for y in 0..r.h {
            for x in 0..r.w {
                let p = (r.gt[0] + (x as f64 + 0.5), r.gt[3] - (y as f64 + 0.5));
                let near = (0..bow.len() - 1)
                    .map(|i| distance_to_line(p, &bow[i..i + 2]))
                    .fold(f64::INFINITY, f64::min);
                if inside(p, &bow) || near <= buffer {
                    covered += 1;
                    let v = maps[0][y * r.w + x];
                    assert_ne!(
                        v, 1,
                        "buffer {buffer}: landing at ({x}, {y}) in the bow tie"
                    );
                    kept_out += usize::from(v == 5);
                }
            }
        }
        // Both triangles (most of the scene), not one: nearly every covered pixel is class 5
        // (the rest were nodata or are invalid in both models: none in Athens).
        assert!(
            covered > 60_000 && kept_out == covered,
            "{kept_out} of {covered}"
        );
    }
}

#[test]
fn polygon_and_line_layers_in_two_crs_are_excluded_for_every_tile_size() {
    let (dsm, dem, r, srs) = athens_in_its_crs();
    let t = tempfile::tempdir().unwrap();
    // A lake polygon (EPSG:2100, as the DSM) and a road polyline given in WGS 84.
    let lake = world(
        &r.gt,
        &[
            (30.3, 20.7),
            (150.2, 35.1),
            (160.9, 140.4),
            (60.5, 120.0),
            (30.3, 20.7),
        ],
    );
    let road = world(
        &r.gt,
        &[(0.0, 250.5), (180.3, 200.2), (260.7, 330.9), (399.9, 310.0)],
    );
    let lake_path = t.path().join("lake.gpkg");
    write_layer(&lake_path, &srs, &[wkt_polygon(&lake)]);
    let mut wgs = SpatialRef::from_epsg(4326).unwrap();
    wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let to_wgs = CoordTransform::new(&srs, &wgs).unwrap();
    let road_ll: Vec<(f64, f64)> = road
        .iter()
        .map(|&(x, y)| {
            let (mut xs, mut ys, mut zs) = ([x], [y], [0.0]);
            to_wgs.transform_coords(&mut xs, &mut ys, &mut zs).unwrap();
            (xs[0], ys[0])
        })
        .collect();
    let road_path = t.path().join("road.geojson");
    write_layer(&road_path, &wgs, &[wkt_line(&road_ll)]);

    let mut maps = Vec::new();
    for tile in ["64", "333", "1024"] {
        let out = t.path().join(format!("o{tile}.tif"));
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
            "--exclude",
            s(&lake_path),
            "--exclude",
            s(&road_path),
            "--exclude-buffer",
            "5",
            "--tile-size",
            tile,
            "--threads",
            "2",
            "-q",
        ]);
        maps.push(read_u8(&out).2);
    }
    assert_eq!(maps[0], maps[1], "tile 64 = tile 333");
    assert_eq!(maps[0], maps[2], "tile 64 = tile 1024");
    let c = &maps[0];
    let (mut in_lake, mut near_road, mut excluded) = (0, 0, 0);
    let half_diag = 0.5 * 2f64.sqrt();
    for y in 0..r.h {
        for x in 0..r.w {
            let p = (r.gt[0] + (x as f64 + 0.5), r.gt[3] - (y as f64 + 0.5));
            let (il, d) = (inside(p, &lake), distance_to_line(p, &road));
            let v = c[y * r.w + x];
            if il || d <= 5.0 {
                assert_ne!(
                    v, 1,
                    "landing at ({x}, {y}): in lake {il}, {d:.2} m from the road"
                );
                assert_eq!(v, 5, "({x}, {y}) is excluded");
                in_lake += il as usize;
                near_road += (d <= 5.0) as usize;
            }
            if v == 5 {
                excluded += 1;
                // Nothing far from the layers is excluded (touching pixels: half a diagonal).
                let near_lake = il || distance_to_line(p, &lake) <= half_diag + 5.0;
                assert!(
                    near_lake || d <= 5.0 + half_diag + 0.1,
                    "({x}, {y}) excluded"
                );
            }
        }
    }
    assert!(in_lake > 5000 && near_road > 3000, "{in_lake} {near_road}");
    assert!(excluded >= in_lake);
    // Without the layers, the same places hold landing pixels: the layers did the work.
    let plain = t.path().join("plain.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&plain),
        "-q",
    ]);
    let (_, _, p) = read_u8(&plain);
    assert!(!p.contains(&5));
    let freed = p
        .iter()
        .zip(c)
        .filter(|(a, b)| **a == 1 && **b == 5)
        .count();
    assert!(freed > 100, "{freed}");
}

#[test]
fn raster_masks_on_the_grid_and_in_another_crs_are_excluded() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let r = read(&dsm);
    // A mask on the DSM's grid: a 60 × 50 block of 1, the rest 0.
    let mut m = vec![0.0; r.w * r.h];
    for y in 200..250 {
        for x in 250..310 {
            m[y * r.w + x] = 1.0;
        }
    }
    let mask = t.path().join("mask.tif");
    write_like(&dsm, &mask, &m, true, -1.0);
    // The same mask warped to WGS 84 (another grid and CRS).
    let warped = t.path().join("mask-4326.tif");
    common::sh(
        "gdalwarp",
        &[
            "-q",
            "-t_srs",
            "EPSG:4326",
            "-r",
            "near",
            s(&mask),
            s(&warped),
        ],
    );
    for (layer, buffer) in [(&mask, "0"), (&mask, "3"), (&warped, "0")] {
        let maps: Vec<Vec<u8>> = ["50", "1024"]
            .iter()
            .map(|tile| {
                let out = t.path().join(format!("o-{tile}.tif"));
                run_ok(&[
                    "detect",
                    "--dsm",
                    s(&dsm),
                    "--dtm",
                    s(&dem),
                    "--out",
                    s(&out),
                    "--exclude",
                    s(layer),
                    "--exclude-buffer",
                    buffer,
                    "--tile-size",
                    tile,
                    "-q",
                ]);
                read_u8(&out).2
            })
            .collect();
        assert_eq!(maps[0], maps[1], "{} buffer {buffer}", layer.display());
        let c = &maps[0];
        let b: f64 = buffer.parse().unwrap();
        for y in 0..r.h {
            for x in 0..r.w {
                let v = c[y * r.w + x];
                // Distance from the pixel centre to the block of mask pixel centres.
                let dx = (250.0 - x as f64).max(x as f64 - 309.0).max(0.0);
                let dy = (200.0 - y as f64).max(y as f64 - 249.0).max(0.0);
                let d = (dx * dx + dy * dy).sqrt();
                if layer == &mask {
                    assert_eq!(v == 5, d <= b, "({x}, {y}) d {d} buffer {b}");
                } else if d > 2.0 {
                    // Warped twice: allow a pixel or two of resampling at the block's edge.
                    assert_ne!(v, 5, "({x}, {y})");
                } else if dx == 0.0 && dy == 0.0 && x > 251 && x < 308 && y > 201 && y < 248 {
                    assert_eq!(v, 5, "({x}, {y})");
                }
            }
        }
    }
}

#[test]
fn a_changed_exclusion_layer_reruns_under_state() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let r = read(&dsm);
    let ds = gdal::Dataset::open(&dsm).unwrap();
    let srs = ds.spatial_ref().unwrap();
    let layer = t.path().join("x.gpkg");
    let sq = |x0: f64| {
        wkt_polygon(&world(
            &r.gt,
            &[
                (x0, 10.0),
                (x0 + 50.0, 10.0),
                (x0 + 50.0, 60.0),
                (x0, 60.0),
                (x0, 10.0),
            ],
        ))
    };
    write_layer(&layer, &srs, &[sq(10.0)]);
    let state = t.path().join("state");
    let out = t.path().join("o.tif");
    let sum = t.path().join("s.json");
    let args = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--exclude",
        s(&layer),
        "--state",
        s(&state),
        "--summary",
        s(&sum),
        "--tile-size",
        "100",
        "-q",
    ];
    run_ok(&args);
    let first = read_u8(&out).2;
    run_ok(&args);
    assert_eq!(summary(&sum)["up_to_date"], true, "nothing changed");
    std::fs::remove_file(&layer).unwrap();
    write_layer(&layer, &srs, &[sq(200.0)]);
    run_ok(&args);
    let j = summary(&sum);
    assert!(j["tiles_computed"].as_u64().unwrap() > 0, "{j}");
    let second = read_u8(&out).2;
    assert_ne!(first, second);
    // Equal to a clean run with the new layer.
    let clean = t.path().join("clean.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&clean),
        "--exclude",
        s(&layer),
        "--tile-size",
        "100",
        "-q",
    ]);
    assert_eq!(second, read_u8(&clean).2);
}

#[test]
fn bad_exclusion_arguments_are_refused() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let junk = t.path().join("junk.txt");
    std::fs::write(&junk, "not a layer").unwrap();
    refused(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
            "--exclude",
            s(&junk),
        ],
        &outs,
        "neither as a vector layer nor as a raster",
    );
    refused(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
            "--exclude",
            s(&dsm),
            "--exclude-buffer",
            "-1",
        ],
        &outs,
        "--exclude-buffer",
    );
}

/// A Shapefile of one polygon and no `.prj` (no CRS).
fn shapefile_without_crs(path: &Path, ring: &[(f64, f64)]) {
    let driver = DriverManager::get_driver_by_name("ESRI Shapefile").unwrap();
    let mut ds = driver.create_vector_only(path).unwrap();
    let layer = ds
        .create_layer(LayerOptions {
            name: "area",
            srs: None,
            ty: OGRwkbGeometryType::wkbPolygon,
            options: None,
        })
        .unwrap();
    let mut f = gdal::vector::Feature::new(layer.defn()).unwrap();
    f.set_geometry(wkt_polygon(ring)).unwrap();
    f.create(&layer).unwrap();
}

#[test]
fn a_layer_without_a_crs_is_read_in_the_dsms_and_refused_when_it_misses_the_raster() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let r = read(&dsm);
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    // The scene's box in degrees, its .prj lost: nothing of it lies on the raster in metres.
    let degrees = t.path().join("degrees.shp");
    let box_ll = [
        (23.70, 37.97),
        (23.80, 37.97),
        (23.80, 38.0),
        (23.70, 38.0),
        (23.70, 37.97),
    ];
    shapefile_without_crs(&degrees, &box_ll);
    let args = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
    ];
    let err = refused(
        &[&args[..], &["--exclude", s(&degrees)]].concat(),
        &outs,
        "declares no CRS",
    );
    assert!(err.contains("none of its features lies on the raster") && err.contains("-a_srs"));
    // The same without a .prj but in the DSM's metres: read in the DSM's CRS, with a warning.
    let metres = t.path().join("metres.shp");
    let square = world(
        &r.gt,
        &[
            (50.0, 50.0),
            (150.0, 50.0),
            (150.0, 150.0),
            (50.0, 150.0),
            (50.0, 50.0),
        ],
    );
    shapefile_without_crs(&metres, &square);
    let sum = t.path().join("s.json");
    let o = run_ok(&[&args[..], &["--exclude", s(&metres), "--summary", s(&sum)]].concat());
    assert!(String::from_utf8_lossy(&o.stderr).contains("declares no CRS: it is read in the DSM's"));
    let j = summary(&sum);
    assert!(j["warnings"].to_string().contains("declares no CRS"), "{j}");
    // The 100 × 100 px square, and the pixels its edges touch where the rasteriser counts them.
    let excluded = j["class_pixels"]["excluded"].as_u64().unwrap();
    assert!((100 * 100..=102 * 102).contains(&excluded), "{excluded}");
}

#[test]
fn on_a_scene_with_lakes_and_roads_no_landing_pixel_lies_on_water_or_road() {
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "1200",
        "900",
        "--landscape",
        "rolling",
        "--seed",
        "3",
    ]);
    let (dsm, dtm, truth, roads) = (
        sc.join("dsm.tif"),
        sc.join("dtm.tif"),
        sc.join("truth.tif"),
        sc.join("roads.gpkg"),
    );
    let (_, _, want) = read_u8(&truth);
    let water = want.iter().filter(|&&c| c == 4).count();
    let road = want.iter().filter(|&&c| c == 5).count();
    assert!(water > 1000 && road > 1000, "water {water} road {road}");
    let detect = |name: &str, extra: &[&str]| -> (Vec<u8>, f64) {
        let out = t.path().join(name);
        let mut a = vec![
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "-q",
        ];
        a.extend_from_slice(extra);
        run_ok(&a);
        let j: serde_json::Value = serde_json::from_slice(
            &run_ok(&["eval", "--pred", s(&out), "--truth", s(&truth), "--json"]).stdout,
        )
        .unwrap();
        (read_u8(&out).2, j["precision"].as_f64().unwrap())
    };
    let on = |map: &[u8], k: u8| {
        map.iter()
            .zip(&want)
            .filter(|(p, t)| **p == 1 && **t == k)
            .count()
    };
    let (fill, p_fill) = detect("fill.tif", &["--dsm-gaps", "ground"]);
    let (plain, p_plain) = detect("plain.tif", &[]);
    let (roads_out, p_roads) = detect(
        "roads.tif",
        &[
            "--exclude",
            s(&roads),
            "--exclude-buffer",
            "3",
            "--tile-size",
            "333",
        ],
    );
    assert!(on(&fill, 4) > 100, "the paper's fill makes water landing");
    assert_eq!(on(&plain, 4), 0, "no landing on water by default");
    assert!(on(&plain, 5) > 100, "roads are flat ground to elevation");
    assert_eq!(
        on(&roads_out, 4) + on(&roads_out, 5),
        0,
        "none on water or road"
    );
    assert!(
        p_fill < p_plain && p_plain < p_roads,
        "{p_fill} {p_plain} {p_roads}"
    );
    assert!(p_roads >= 0.95, "{p_roads}");
}

/// `gdal_edit.py` (GDAL's own tool) with `args` on `path`.
fn gdal_edit(path: &Path, args: &[&str]) {
    let o = std::process::Command::new("gdal_edit.py")
        .args(args)
        .arg(path)
        .output()
        .expect("gdal_edit.py (gdal-bin)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn heights_stored_scaled_or_in_feet_are_refused_in_files_and_mosaics() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let detect = |dsm: &Path, dtm: &Path| {
        [
            "detect".to_string(),
            "--dsm".into(),
            s(dsm).into(),
            "--dtm".into(),
            s(dtm).into(),
            "--out".into(),
            s(&out).into(),
        ]
    };
    let refused_pair = |dsm: &Path, dtm: &Path, needle: &str| {
        let a = detect(dsm, dtm);
        refused(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            &outs,
            needle,
        )
    };
    // Centimetres as GDAL's scale: the raw numbers are a hundred times the heights.
    let r = read(&dsm);
    let cm: Vec<f64> = r.values.iter().map(|v| (v * 100.0).round()).collect();
    let scaled = t.path().join("dsm-cm.tif");
    write_like(&dsm, &scaled, &cm, false, -999_900.0);
    gdal_edit(&scaled, &["-scale", "0.01"]);
    let e = refused_pair(&scaled, &dem, "stores its heights scaled");
    assert!(e.contains("dsm-cm.tif") && e.contains("-unscale"), "{e}");
    let offset = t.path().join("dtm-offset.tif");
    std::fs::copy(&dem, &offset).unwrap();
    gdal_edit(&offset, &["-offset", "-100"]);
    refused_pair(&dsm, &offset, "+ -100");
    // Heights in feet, on either side, and one file of a folder mosaic in US survey feet.
    let feet = t.path().join("dtm-ft.tif");
    std::fs::copy(&dem, &feet).unwrap();
    gdal_edit(&feet, &["-units", "ft"]);
    let e = refused_pair(&dsm, &feet, "declares its heights in feet");
    assert!(e.contains("the DTM") && e.contains("0.3048"), "{e}");
    let tiles = t.path().join("tiles");
    std::fs::create_dir(&tiles).unwrap();
    for (name, x) in [("west.tif", 0), ("east.tif", r.w / 2)] {
        let o = std::process::Command::new("gdal_translate")
            .args(["-q", "-srcwin", &x.to_string(), "0", &(r.w / 2).to_string()])
            .arg(r.h.to_string())
            .arg(&dsm)
            .arg(tiles.join(name))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let fine = t.path().join("fine.tif");
    let mut a = detect(&tiles, &dem).to_vec();
    a[6] = s(&fine).into();
    run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    gdal_edit(&tiles.join("east.tif"), &["-units", "US survey foot"]);
    let e = refused_pair(&tiles, &dem, "declares its heights in feet");
    assert!(e.contains("east.tif") && !e.contains("west.tif"), "{e}");
    // An image is not heights: an RGB rendering of the DSM, the tool's own class map.
    let rgb = t.path().join("rendered.tif");
    let o = std::process::Command::new("gdal_translate")
        .args([
            "-q", "-ot", "Byte", "-scale", "-b", "1", "-b", "1", "-b", "1",
        ])
        .args(["-co", "PHOTOMETRIC=RGB"])
        .arg(&dsm)
        .arg(&rgb)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = refused_pair(&rgb, &dem, "is an image, not heights");
    assert!(e.contains("rendered.tif") && e.contains("Red"), "{e}");
    let classes = t.path().join("classes.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&classes),
        "-q",
    ]);
    let e = refused_pair(&dsm, &classes, "is an image, not heights");
    assert!(e.contains("the DTM") && e.contains("Palette"), "{e}");
    // Metres by name pass; a unit type this does not know is a warning, taken as metres.
    let named = t.path().join("dsm-named.tif");
    std::fs::copy(&dsm, &named).unwrap();
    gdal_edit(&named, &["-units", "metre"]);
    let mut a = detect(&named, &dem).to_vec();
    a[6] = s(&fine).into();
    let o = run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!String::from_utf8_lossy(&o.stderr).contains("unit type"));
    gdal_edit(&named, &["-units", "elevation"]);
    let o = run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("`elevation`") && err.contains("taken as metres"),
        "{err}"
    );
}

#[test]
fn a_layer_whose_crs_cannot_be_its_own_is_refused_and_one_off_the_raster_or_empty_is_warned_of() {
    let (dsm, dem, r, srs) = athens_in_its_crs();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    // What a published run leaves in `outs` (the map and its .aux.xml) goes before a refusal.
    let clear = || {
        for f in std::fs::read_dir(&outs).unwrap() {
            std::fs::remove_file(f.unwrap().path()).unwrap();
        }
    };
    let args = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
    ];
    let square = world(
        &r.gt,
        &[
            (50.0, 50.0),
            (150.0, 50.0),
            (150.0, 150.0),
            (50.0, 150.0),
            (50.0, 50.0),
        ],
    );
    let ring: Vec<String> = square.iter().map(|(x, y)| format!("[{x}, {y}]")).collect();
    let geojson = |crs: &str| {
        format!(
            r#"{{"type": "FeatureCollection", {crs} "features": [{{"type": "Feature", "properties": {{}}, "geometry": {{"type": "Polygon", "coordinates": [[{}]]}}}}]}}"#,
            ring.join(", ")
        )
    };
    // The Greek Grid metres of the scene in a GeoJSON file without a `crs` member: GDAL reads
    // it as WGS 84 (RFC 7946), where those numbers are no place on Earth.
    let no_member = t.path().join("no-member.geojson");
    std::fs::write(&no_member, geojson("")).unwrap();
    let err = refused(
        &[&args[..], &["--exclude", s(&no_member)]].concat(),
        &outs,
        "are no place on Earth in it",
    );
    assert!(err.contains("WGS 84") && err.contains("-a_srs"), "{err}");
    // The same with its CRS named: excluded, no warning.
    let named = t.path().join("named.geojson");
    let member =
        r#""crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::2100"}},"#;
    std::fs::write(&named, geojson(member)).unwrap();
    let sum = t.path().join("s.json");
    run_ok(&[&args[..], &["--exclude", s(&named), "--summary", s(&sum)]].concat());
    let j = summary(&sum);
    let excluded = j["class_pixels"]["excluded"].as_u64().unwrap();
    assert!((100 * 100..=102 * 102).contains(&excluded), "{excluded}");
    assert_eq!(j["warnings"].as_array().map(Vec::len), Some(0), "{j}");
    clear();
    // Greek Grid metres declared British National Grid: 4 200 km north of Britain's false
    // origin, far outside where that CRS is used.
    let british = t.path().join("british.gpkg");
    let bng = SpatialRef::from_epsg(27700).unwrap();
    write_layer(&british, &bng, &[wkt_polygon(&square)]);
    let err = refused(
        &[&args[..], &["--exclude", s(&british)]].concat(),
        &outs,
        "lie far outside where it is used",
    );
    assert!(err.contains("British National Grid"), "{err}");
    // A layer in the right CRS 100 km away: a national layer may miss a survey; warned of.
    let far = t.path().join("far.gpkg");
    let away: Vec<(f64, f64)> = square.iter().map(|&(x, y)| (x + 1e5, y)).collect();
    write_layer(&far, &srs, &[wkt_polygon(&away)]);
    let o = run_ok(&[&args[..], &["--exclude", s(&far), "--summary", s(&sum)]].concat());
    assert!(String::from_utf8_lossy(&o.stderr).contains("it excludes nothing here"));
    let j = summary(&sum);
    assert!(
        j["warnings"].to_string().contains("excludes nothing here"),
        "{j}"
    );
    assert_eq!(j["class_pixels"]["excluded"].as_u64(), Some(0));
    clear();
    // A layer with no feature at all (most likely not the one meant): warned of too.
    let none = t.path().join("none.gpkg");
    write_layer(&none, &srs, &[]);
    let o = run_ok(&[&args[..], &["--exclude", s(&none), "--summary", s(&sum)]].concat());
    let said = String::from_utf8_lossy(&o.stderr);
    assert!(
        said.contains("--exclude") && said.contains("holds no feature: it excludes nothing"),
        "{said}"
    );
    assert!(summary(&sum)["warnings"]
        .to_string()
        .contains("holds no feature"));
    clear();
    // The cluster's plan checks the layers as detect does, and says the same.
    let plan = |layer: &Path, dir: &str| {
        let st = t.path().join(dir);
        let a = [
            "plan",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dem),
            "--state",
            s(&st),
        ];
        common::run(&[&a[..], &["--shards", "1", "--exclude", s(layer)]].concat())
    };
    let o = plan(&far, "plan-far");
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("it excludes nothing here"));
    let o = plan(&no_member, "plan-no-member");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("are no place on Earth in it"));
    // A raster mask on the DSM's grid whose CRS says degrees: refused too.
    let mask = t.path().join("mask.tif");
    let ones: Vec<f64> = vec![1.0; r.w * r.h];
    write_like(&dsm, &mask, &ones, true, -1.0);
    {
        let mut ds = open_update(&mask);
        ds.set_spatial_ref(&SpatialRef::from_epsg(4326).unwrap())
            .unwrap();
    }
    refused(
        &[&args[..], &["--exclude", s(&mask)]].concat(),
        &outs,
        "are no place on Earth in it",
    );
    // The mask without a CRS: read in the DSM's, with a warning, as a vector layer is; its
    // grid in degrees then lies off the raster and is refused; without a geotransform too.
    let edit = |f: &dyn Fn(&mut gdal::Dataset)| {
        let mut ds = open_update(&mask);
        f(&mut ds);
    };
    edit(&|ds| ds.set_projection("").unwrap());
    run_ok(&[&args[..], &["--exclude", s(&mask), "--summary", s(&sum)]].concat());
    let j = summary(&sum);
    assert!(j["warnings"].to_string().contains("declares no CRS"), "{j}");
    assert_eq!(
        j["class_pixels"]["excluded"].as_u64(),
        Some((r.w * r.h) as u64)
    );
    clear();
    edit(&|ds| {
        ds.set_geo_transform(&[23.7, 1e-5, 0.0, 38.0, 0.0, -1e-5])
            .unwrap()
    });
    refused(
        &[&args[..], &["--exclude", s(&mask)]].concat(),
        &outs,
        "none of its pixels lies on the raster",
    );
    let bare = t.path().join("bare.tif");
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    driver
        .create_with_band_type::<u8, _>(&bare, r.w, r.h, 1)
        .unwrap();
    refused(
        &[&args[..], &["--exclude", s(&bare)]].concat(),
        &outs,
        "the mask has no geotransform",
    );
}

/// A raster opened by GDAL for update.
fn open_update(path: &Path) -> gdal::Dataset {
    let update = gdal::DatasetOptions {
        open_flags: gdal::GdalOpenFlags::GDAL_OF_UPDATE,
        ..Default::default()
    };
    gdal::Dataset::open_ex(path, update).unwrap()
}

/// Overwrites rows `rows` × columns `cols` of band 1 of the Float32 GeoTIFF `path` with `v`.
fn fill_block(path: &Path, cols: std::ops::Range<usize>, rows: std::ops::Range<usize>, v: f32) {
    let ds = open_update(path);
    let mut band = ds.rasterband(1).unwrap();
    let (w, h) = (cols.len(), rows.len());
    let mut b = gdal::raster::Buffer::new((w, h), vec![v; w * h]);
    band.write((cols.start as isize, rows.start as isize), (w, h), &mut b)
        .unwrap();
}

#[test]
fn heights_no_terrain_has_are_refused_and_a_dsm_under_the_ground_is_no_surface() {
    // A block of Float32's lowest value, a fill value its file does not declare as nodata: flat,
    // and far below the DTM (no object), it was landing ground (3 364 of its 3 600 pixels on
    // Athens, exit 0). Refused, before the swapped-models check it would also trip, with no
    // --accept; declared as nodata, the same file runs and the block is never landing.
    let (dsm, dem, r, _) = athens_in_its_crs();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let filled = t.path().join("filled.tif");
    write_like(&dsm, &filled, &r.values, true, -9999.0);
    fill_block(&filled, 100..160, 100..160, f32::MIN);
    let args = |d: &Path| {
        let a = ["detect", "--dsm", s(d), "--dtm", s(&dem), "--out", s(&out)];
        a.iter().map(|x| x.to_string()).collect::<Vec<_>>()
    };
    let a = args(&filled);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let err = refused(&a, &outs, "3600 pixels of the DSM and 0 of the DTM");
    assert!(
        err.contains("-3.4028235e38") && err.contains("-a_nodata"),
        "{err}"
    );
    assert!(!err.contains("swapped"), "{err}");
    let err = refused(
        &[&a[..], &["--accept", "swapped-models"]].concat(),
        &outs,
        "hold heights outside",
    );
    assert!(!err.contains("accepted"), "{err}");
    // Declared: the block is nodata in the DSM over a valid DTM, class 4.
    common::sh(
        "/usr/bin/python3",
        &[
            "-c",
            &format!(
                "from osgeo import gdal; d = gdal.Open('{}', 1); d.GetRasterBand(1).SetNoDataValue(float.fromhex('-0x1.fffffe0000000p+127'))",
                s(&filled)
            ),
        ],
    );
    run_ok(&[&a[..], &["-q"]].concat());
    let (w, _, classes) = read_u8(&out);
    for y in 100..160 {
        for x in 100..160 {
            assert_eq!(classes[y * w + x], 4, "({x}, {y})");
        }
    }
    // A fill value in range (0 over ground at 100 m and more), undeclared: flat and far under
    // the DTM, it was landing too (3 364 pixels). Now DSM gaps, class 4, with a warning.
    let zero = t.path().join("zero.tif");
    write_like(&dsm, &zero, &r.values, true, -9999.0);
    fill_block(&zero, 100..160, 100..160, 0.0);
    let sum = t.path().join("s.json");
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&zero),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--summary",
        s(&sum),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("3600 pixels have the DSM more than 10 m below the DTM"));
    let j = summary(&sum);
    assert!(
        j["warnings"]
            .to_string()
            .contains("taken as DSM gaps (class 4"),
        "{j}"
    );
    let (w, _, classes) = read_u8(&out);
    for y in 100..160 {
        for x in 100..160 {
            assert_eq!(classes[y * w + x], 4, "({x}, {y})");
        }
    }
    // The same DSM without the block: nothing under the ground, no warning.
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--summary",
        s(&sum),
    ]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("below the DTM"));
    assert_eq!(summary(&sum)["warnings"].as_array().map(Vec::len), Some(0));
    // Heights in centimetres (a DTM ×100) are refused too.
    let cm = t.path().join("dtm-cm.tif");
    let dtm = read(&dem);
    let scaled: Vec<f64> = dtm.values.iter().map(|v| v * 100.0).collect();
    write_like(&dem, &cm, &scaled, true, -9999.0);
    let outs2 = t.path().join("out2");
    std::fs::create_dir(&outs2).unwrap();
    let out2 = outs2.join("o.tif");
    refused(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&cm),
            "--out",
            s(&out2),
        ],
        &outs2,
        "0 pixels of the DSM and 160000 of the DTM",
    );
}

#[test]
fn a_model_with_no_valid_pixel_is_warned_of_and_no_dsm_is_refused_as_ground() {
    // A DSM all nodata over a valid DTM: every pixel a gap, class 4, with a warning that
    // points at the nodata value; with --dsm-gaps ground it would be a map of the DTM alone
    // (12 landing zones on Athens, every roof bare ground): refused. A DTM all nodata: the
    // output is all nodata, with its own warning.
    let (dsm, dem, r, _) = athens_in_its_crs();
    let t = tempfile::tempdir().unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let sum = t.path().join("s.json");
    let none = t.path().join("none.tif");
    write_like(&dsm, &none, &vec![-9999.0; r.values.len()], true, -9999.0);
    let no_dsm = "the DSM has no valid pixel where the DTM has one";
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&none),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--summary",
        s(&sum),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "warning: {no_dsm}: every valid pixel is a DSM gap"
        )),
        "{err}"
    );
    assert!(summary(&sum)["warnings"].to_string().contains(no_dsm));
    let (_, _, classes) = read_u8(&out);
    assert!(classes.iter().all(|&c| c == 4));
    let outs2 = t.path().join("out2");
    std::fs::create_dir(&outs2).unwrap();
    let out2 = outs2.join("o.tif");
    let a = [
        "detect",
        "--dsm",
        s(&none),
        "--dtm",
        s(&dem),
        "--out",
        s(&out2),
        "--dsm-gaps",
        "ground",
    ];
    let err = refused(&a, &outs2, no_dsm);
    assert!(
        err.contains("--dsm-gaps ground") && err.contains("nodata value"),
        "{err}"
    );
    // The other way round.
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&none),
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("every pixel is nodata (the DTM has no valid pixel)"),
        "{err}"
    );
    assert!(!err.contains(no_dsm), "{err}");
    // And a DSM with valid pixels warns of neither.
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--dsm-gaps",
        "ground",
    ]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("no valid pixel"));
}

#[test]
fn a_dsm_on_another_vertical_datum_is_warned_of() {
    // The Athens DSM 45 m higher, as ellipsoidal heights over an orthometric DTM: every pixel
    // an object, 0 landing zones, exit 0 with nothing said before. Now a warning (the map is
    // sound for what it was given: nothing is landing); the real pair has none.
    let (dsm, dem, r, _) = athens_in_its_crs();
    let t = tempfile::tempdir().unwrap();
    let raised = t.path().join("raised.tif");
    let up: Vec<f64> = r.values.iter().map(|v| v + 45.0).collect();
    write_like(&dsm, &raised, &up, true, -9999.0);
    let (out, sum) = (t.path().join("o.tif"), t.path().join("s.json"));
    let run = |d: &Path| {
        let o = run_ok(&[
            "detect",
            "--dsm",
            s(d),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
            "--summary",
            s(&sum),
        ]);
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let err = run(&raised);
    assert!(
        err.contains("warning: only 0 of the 160000 pixels valid in both models (0.00 %) have the DSM near the DTM")
            && err.contains("vertical datums"),
        "{err}"
    );
    assert!(summary(&sum)["warnings"]
        .to_string()
        .contains("vertical datums"));
    let (_, _, classes) = read_u8(&out);
    assert!(classes.iter().all(|&c| c == 3));
    let err = run(&dsm);
    assert!(!err.contains("near the DTM"), "{err}");
}

#[test]
fn implausible_heights_stop_pass_1_at_the_first_tile_and_a_kept_tile_still_counts_them() {
    // No --accept takes heights no terrain has, so pass 1 stops at the first tile that holds
    // them rather than after both passes (on a national run, hours sooner). With --state the
    // tiles computed by then are kept; the next run reuses them on their heads alone, which
    // must carry the count: refused again, before reading anything, not published.
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "600",
        "450",
        "--tiles",
        "3",
        "--seed",
        "5",
    ]);
    // In the first tile read (64 px tiles, the top left).
    fill_block(&sc.join("dsm/dsm_0_0.tif"), 20..60, 20..60, f32::MIN);
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let st = t.path().join("state");
    let (dsm, dtm) = (sc.join("dsm"), sc.join("dtm"));
    let a = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "--state",
        s(&st),
        "--tile-size",
        "64",
        "-v",
    ];
    let err = refused(&a, &outs, "1600 pixels of the DSM and 0 of the DTM");
    assert!(
        err.contains(
            "pass 1 stopped at the first tile found to hold them (rows 0…63, columns 0…63)"
        ) && err.contains("-3.4028235e38"),
        "{err}"
    );
    assert!(!err.contains("pass 2") && !err.contains("stitch:"), "{err}");
    // Stopped early: of the 80 tiles, those the two workers and the reader's queue held.
    let kept = std::fs::read_dir(st.join("tiles"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension() == Some("bin".as_ref()))
        .count();
    assert!((1..=10).contains(&kept), "{kept} tiles computed");
    // (The tile holding them waits for its neighbours' rims, which the stop left unmade.)
    let err = refused(&a, &outs, "1600 pixels of the DSM and 0 of the DTM");
    assert!(
        err.contains("in tiles kept from an earlier run (--state)") && !err.contains("pass 2"),
        "{err}"
    );
    // Every tile is in the state now, each with its rim: all kept, refused before reading.
    let err = refused(&a, &outs, "1600 pixels of the DSM and 0 of the DTM");
    assert!(
        err.contains("pass 1: 0 tiles to compute, 0 waiting for their neighbours, 80 kept")
            && err.contains("in tiles kept from an earlier run (--state): pass 1 stopped before reading the rest"),
        "{err}"
    );
}
