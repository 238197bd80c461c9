//! End to end: the built binary on real rasters, checked against the whole-raster oracle, GDAL's
//! COG validator, and every kind of bad input SPEC.md and the detect issue name.

mod common;

use std::path::{Path, PathBuf};

use common::{data, listing, oracle, read, read_u8, run, run_ok, sh, validate_cog, Spec};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs detect and checks the output against the oracle of the same inputs.
fn check_against_oracle(
    dsm: &Path,
    dtm: &Path,
    spec: Spec,
    extra: &[&str],
) -> (Vec<u8>, std::process::Output) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("zones.tif");
    let mut args = vec![
        "detect",
        "--dsm",
        s(dsm),
        "--dtm",
        s(dtm),
        "--out",
        s(&out),
        "--quiet",
    ];
    // The oracle's order unless the caller says it.
    if !extra.contains(&"--order") {
        args.extend(["--order", if spec.strict { "strict" } else { "paper" }]);
    }
    args.extend_from_slice(extra);
    let o = run_ok(&args);
    let (a, b) = (read(dsm), read(dtm));
    let spec = Spec {
        dx: a.gt[1].abs(),
        dy: a.gt[5].abs(),
        ..spec
    };
    let want = oracle(&a.values, &b.values, a.w, a.h, spec);
    let (w, h, got) = read_u8(&out);
    assert_eq!((w, h), (a.w, a.h));
    let diff = got
        .iter()
        .zip(&want.classes)
        .filter(|(x, y)| x != y)
        .count();
    assert_eq!(
        diff,
        0,
        "{} pixels differ from the oracle for {} {:?}",
        diff,
        dsm.display(),
        extra
    );
    (got, o)
}

fn uniform_surface(dir: &Path, dsm: &Path, dem: &Path, cdsm: &Path) -> PathBuf {
    // SOURCES.md: the UMEP DSM has buildings only; trees come from the canopy raster.
    let out = dir.join("surface.tif");
    sh(
        "gdal_calc.py",
        &[
            "-A",
            s(dsm),
            "-B",
            s(dem),
            "-C",
            s(cdsm),
            "--outfile",
            s(&out),
            "--type=Float32",
            "--NoDataValue=-9999",
            "--calc",
            "maximum(A, B + C)",
            "--quiet",
        ],
    );
    out
}

#[test]
fn athens_float64_matches_the_oracle_for_every_tile_size_and_order() {
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    for tile in ["64", "97", "400", "1024"] {
        for strict in [false, true] {
            let mut extra = vec![
                "--tile-size",
                tile,
                "--threads",
                if tile == "97" { "1" } else { "2" },
            ];
            extra.extend(["--order", if strict { "strict" } else { "paper" }]);
            check_against_oracle(
                &dsm,
                &dtm,
                Spec {
                    strict,
                    ..Spec::default()
                },
                &extra,
            );
        }
    }
}

#[test]
fn gothenburg_pairs_match_the_oracle_with_other_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let kr = (
        "umep_goteborg_kronenhuset",
        "DSM_KRbig.tif",
        "DEM_KRbig.tif",
        "CDSM_KRbig.tif",
    );
    let ga = (
        "umep_gustav_adolfs",
        "DSM_GA.tif",
        "DEM_GA.tif",
        "CDSM_GA.tif",
    );
    let gvc = (
        "umep_gvc",
        "DSM_GVC_1m.tif",
        "DEM_GVC_1m.tif",
        "CDSM_GVC_1m.tif",
    );
    for (i, (folder, dsm, dem, cdsm)) in [kr, ga, gvc].into_iter().enumerate() {
        let sub = dir.path().join(folder);
        std::fs::create_dir(&sub).unwrap();
        let dem = data(&format!("{folder}/{dem}"));
        let surface = uniform_surface(
            &sub,
            &data(&format!("{folder}/{dsm}")),
            &dem,
            &data(&format!("{folder}/{cdsm}")),
        );
        let spec = Spec {
            max_slope: 7.5,
            object_height: 2.0,
            min_area: 60.0,
            four: i == 1,
            ..Spec::default()
        };
        let conn = if spec.four { "4" } else { "8" };
        check_against_oracle(
            &surface,
            &dem,
            spec,
            &[
                "--max-slope",
                "7.5",
                "--object-height",
                "2",
                "--min-area",
                "60",
                "--connectivity",
                conn,
                "--tile-size",
                "64",
            ],
        );
    }
}

#[test]
fn output_is_a_valid_cog_with_georeferencing_colours_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("zones.tif");
    let summary = dir.path().join("summary.json");
    let preview = dir.path().join("preview.png");
    // Upsample Athens 2× (800×800 at 0.5 m) so the COG has overviews.
    let big = dir.path().join("dsm.tif");
    let big_dtm = dir.path().join("dtm.tif");
    sh(
        "gdal_translate",
        &[
            "-q",
            "-outsize",
            "200%",
            "200%",
            "-r",
            "bilinear",
            s(&data("umep_athens/DSM.tif")),
            s(&big),
        ],
    );
    sh(
        "gdal_translate",
        &[
            "-q",
            "-outsize",
            "200%",
            "200%",
            "-r",
            "bilinear",
            s(&data("umep_athens/DEM.tif")),
            s(&big_dtm),
        ],
    );
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&big),
        "--dtm",
        s(&big_dtm),
        "--out",
        s(&out),
        "--summary",
        s(&summary),
        "--preview",
        s(&preview),
        "--tile-size",
        "256",
    ]);
    validate_cog(&out);
    // Nothing but the three outputs, the COG's class names (GDAL's side file) and the inputs
    // is left in the directory.
    assert_eq!(
        listing(dir.path()),
        [
            "dsm.tif",
            "dtm.tif",
            "preview.png",
            "preview.png.aux.xml",
            "preview.wld",
            "summary.json",
            "zones.tif",
            "zones.tif.aux.xml"
        ]
    );

    let ds = gdal::Dataset::open(&out).unwrap();
    let src = gdal::Dataset::open(&big).unwrap();
    assert_eq!(ds.geo_transform().unwrap(), src.geo_transform().unwrap());
    assert!(ds.spatial_ref().unwrap() == src.spatial_ref().unwrap());
    let band = ds.rasterband(1).unwrap();
    assert_eq!(band.band_type(), gdal::raster::GdalDataType::UInt8);
    assert_eq!(band.no_data_value(), Some(0.0));
    assert!(
        band.overview_count().unwrap() >= 1,
        "COG should have overviews"
    );
    let ct = band.color_table().expect("colour table");
    for (v, rgba) in [
        (0, [0, 0, 0, 0]),
        (1, [0, 0, 255, 255]),
        (2, [173, 216, 230, 255]),
        (3, [255, 255, 0, 255]),
    ] {
        let e = ct.entry_as_rgb(v).unwrap();
        assert_eq!([e.r, e.g, e.b, e.a], rgba, "colour of class {v}");
    }
    use gdal::Metadata;
    assert_eq!(ds.metadata_item("MAX_SLOPE_DEG", "").as_deref(), Some("10"));
    assert_eq!(ds.metadata_item("MIN_AREA_M2", "").as_deref(), Some("100"));
    assert_eq!(
        ds.metadata_item("ORDER", "").as_deref(),
        Some("strict"),
        "the default order"
    );
    assert_eq!(
        ds.metadata_item("LANDING_SITES_VERSION", "").as_deref(),
        Some(env!("CARGO_PKG_VERSION"))
    );

    // The summary agrees with the pixels of the output.
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    let (_, _, px) = read_u8(&out);
    let count = |c: u8| px.iter().filter(|&&v| v == c).count() as u64;
    assert_eq!(j["class_pixels"]["landing"].as_u64(), Some(count(1)));
    assert_eq!(j["class_pixels"]["no_landing"].as_u64(), Some(count(2)));
    assert_eq!(j["class_pixels"]["object"].as_u64(), Some(count(3)));
    assert_eq!(j["width"].as_u64(), Some(800));
    assert_eq!(j["cell_size_m"]["dx"].as_f64(), Some(0.5));
    assert!((j["landing_area_m2"].as_f64().unwrap() - count(1) as f64 * 0.25).abs() < 1e-9);
    assert!(j["landing_zones"].as_u64().unwrap() > 0);
    for k in ["pass1", "stitch", "pass2", "cog", "total"] {
        assert!(j["seconds"][k].as_f64().is_some(), "seconds.{k}");
    }
    // The preview: an RGBA PNG whose map part GDAL (reading the world file and the CRS in its
    // side file) places exactly on the COG, pixel for pixel in the class colours, with a title
    // above and the legend's swatches below.
    let p = gdal::Dataset::open(&preview).unwrap();
    assert_eq!(p.driver().short_name(), "PNG");
    assert_eq!(p.raster_count(), 4);
    let (pw, phh) = p.raster_size();
    assert!(pw >= 800 && phh > 800, "{pw} × {phh}");
    assert!(p.spatial_ref().unwrap() == ds.spatial_ref().unwrap());
    let (pg, cg) = (p.geo_transform().unwrap(), ds.geo_transform().unwrap());
    assert_eq!((pg[0], pg[1], pg[5]), (cg[0], cg[1], cg[5]));
    let title_rows = (cg[3] - pg[3]) / pg[5];
    assert!(
        title_rows > 0.0 && title_rows.fract() == 0.0,
        "{title_rows}"
    );
    let top = title_rows as usize;
    let rgba: Vec<Vec<u8>> = (1..=4)
        .map(|b| {
            p.rasterband(b)
                .unwrap()
                .read_as::<u8>((0, 0), (pw, phh), (pw, phh), None)
                .unwrap()
                .data()
                .to_vec()
        })
        .collect();
    let at = |x: usize, y: usize| [0, 1, 2, 3].map(|b| rgba[b][y * pw + x]);
    let colour = |v: u8| {
        let e = ct.entry_as_rgb(v as usize).unwrap();
        [e.r as u8, e.g as u8, e.b as u8, e.a as u8]
    };
    for y in 0..800 {
        for x in 0..800 {
            assert_eq!(at(x, top + y), colour(px[y * 800 + x]), "map pixel {x},{y}");
        }
    }
    let swatch = (top + 800..phh).any(|y| (0..pw).any(|x| at(x, y) == colour(1)));
    assert!(swatch, "the legend shows the landing colour below the map");
    assert!(
        (0..top).all(|y| (0..pw).all(|x| at(x, y)[3] == 255)),
        "an opaque title band"
    );
    // Progress went to stderr as plain lines (stderr is not a terminal here).
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("pass 1: done") && err.contains("pass 2: done") && err.contains("COG: done"),
        "{err}"
    );
}

#[test]
fn quiet_prints_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("z.tif");
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&data("umep_gustav_adolfs/DSM_GA.tif")),
        "--dtm",
        s(&data("umep_gustav_adolfs/DEM_GA.tif")),
        "--out",
        s(&out),
        "-q",
    ]);
    assert!(o.stderr.is_empty() && o.stdout.is_empty());
}

#[test]
fn a_directory_or_glob_mosaic_equals_one_merged_file() {
    let dir = tempfile::tempdir().unwrap();
    let tiles = data("ea_tl35ne_dsm");
    let vrt = dir.path().join("both.vrt");
    let merged = dir.path().join("merged.tif");
    sh(
        "gdalbuildvrt",
        &[
            "-q",
            s(&vrt),
            s(&tiles.join("tl3555_DSM_1M.asc")),
            s(&tiles.join("tl3556_DSM_1M.asc")),
        ],
    );
    sh("gdal_translate", &["-q", s(&vrt), s(&merged)]);
    // The EA tiles are DSM only: a DTM 1 m under the DSM on a checkerboard of 50 m squares
    // gives objects too (a made-up but deterministic object layer).
    let dtm_merged = dir.path().join("dtm_merged.tif");
    sh(
        "gdal_calc.py",
        &[
            "-A",
            s(&merged),
            "--outfile",
            s(&dtm_merged),
            "--NoDataValue=-9999",
            "--calc",
            "A - 0.8*(((indices(A.shape)[0]//50 + indices(A.shape)[1]//50) % 2)==0)",
            "--quiet",
        ],
    );
    let dtm_tiles = dir.path().join("dtm_tiles");
    std::fs::create_dir(&dtm_tiles).unwrap();
    sh(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            "0",
            "0",
            "1000",
            "1000",
            s(&dtm_merged),
            s(&dtm_tiles.join("north.tif")),
        ],
    );
    sh(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            "0",
            "1000",
            "1000",
            "1000",
            s(&dtm_merged),
            s(&dtm_tiles.join("south.tif")),
        ],
    );

    let (whole, _) = check_against_oracle(
        &merged,
        &dtm_merged,
        Spec {
            strict: true,
            ..Spec::default()
        },
        &["--tile-size", "300"],
    );
    for (dsm, tile) in [
        (s(&tiles).to_string(), "256"),
        (format!("{}/*_DSM_1M.asc", s(&tiles)), "1000"),
    ] {
        let out = dir.path().join(format!("mosaic-{tile}.tif"));
        let o = run_ok(&[
            "detect",
            "--dsm",
            &dsm,
            "--dtm",
            s(&dtm_tiles),
            "--out",
            s(&out),
            "--tile-size",
            tile,
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("CRS"),
            "a warning about the missing CRS: {err}"
        );
        let (_, _, got) = read_u8(&out);
        assert_eq!(got, whole, "mosaic {dsm} tile {tile}");
    }
}

#[test]
fn holes_odd_nodata_values_and_mixed_types_follow_the_spec() {
    let dir = tempfile::tempdir().unwrap();
    let src_dsm = data("umep_goteborg_kronenhuset/DSM_KRbig.tif");
    let src_dtm = data("umep_goteborg_kronenhuset/DEM_KRbig.tif");
    let dsm = dir.path().join("dsm.tif");
    let dtm = dir.path().join("dtm.tif");
    // DSM: Float64 with nodata 12345.5 in diagonal stripes, plus NaN pixels; DTM: Float32 with
    // the original odd nodata −3.4028235e38 (f32::MIN), a block and scattered pixels missing.
    let mut a = read(&src_dsm).values;
    let mut b = read(&src_dtm).values;
    let w = 234;
    for (i, v) in a.iter_mut().enumerate() {
        let (x, y) = (i % w, i / w);
        if (x + y) % 17 < 2 {
            *v = f64::NAN;
        }
    }
    for (i, v) in b.iter_mut().enumerate() {
        let (x, y) = (i % w, i / w);
        if (100..130).contains(&y) && x < 60 || (y * 31 + x * 7) % 53 == 0 {
            *v = f64::NAN;
        }
    }
    common::write_like(&src_dsm, &dsm, &a, false, 12345.5);
    common::write_like(&src_dtm, &dtm, &b, true, f32::MIN as f64);
    let a = read(&dsm);
    let b = read(&dtm);
    assert!(a.values.iter().filter(|v| v.is_nan()).count() > 2000);
    let dtm_holes = b.values.iter().filter(|v| v.is_nan()).count();
    assert!(dtm_holes > 1500);
    for tile in ["64", "100"] {
        let (got, _) = check_against_oracle(&dsm, &dtm, Spec::default(), &["--tile-size", tile]);
        assert_eq!(
            got.iter().filter(|&&c| c == 0).count(),
            dtm_holes,
            "nodata exactly where the DTM is missing"
        );
    }
}

#[test]
fn one_by_one_and_two_by_two_rasters_work() {
    let dir = tempfile::tempdir().unwrap();
    for n in ["1", "2"] {
        let dsm = dir.path().join(format!("dsm{n}.tif"));
        let dtm = dir.path().join(format!("dtm{n}.tif"));
        sh(
            "gdal_translate",
            &[
                "-q",
                "-srcwin",
                "10",
                "10",
                n,
                n,
                s(&data("umep_athens/DSM.tif")),
                s(&dsm),
            ],
        );
        sh(
            "gdal_translate",
            &[
                "-q",
                "-srcwin",
                "10",
                "10",
                n,
                n,
                s(&data("umep_athens/DEM.tif")),
                s(&dtm),
            ],
        );
        check_against_oracle(
            &dsm,
            &dtm,
            Spec {
                min_area: 1.0,
                ..Spec::default()
            },
            &["--min-area", "1"],
        );
        let out = dir.path().join(format!("z{n}.tif"));
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "-q",
        ]);
        validate_cog(&out);
    }
}

#[test]
fn an_all_nodata_dtm_gives_a_warning_and_an_all_nodata_cog() {
    let dir = tempfile::tempdir().unwrap();
    let dtm = dir.path().join("empty.tif");
    sh(
        "gdal_calc.py",
        &[
            "-A",
            s(&data("umep_gustav_adolfs/DEM_GA.tif")),
            "--outfile",
            s(&dtm),
            "--NoDataValue=-9999",
            "--calc",
            "A*0-9999",
            "--quiet",
        ],
    );
    let out = dir.path().join("z.tif");
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&data("umep_gustav_adolfs/DSM_GA.tif")),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("every pixel is nodata"));
    let (_, _, px) = read_u8(&out);
    assert!(px.iter().all(|&v| v == 0));
    validate_cog(&out);
}

/// Runs detect expecting exit 2, a message containing `needle`, and nothing at --out.
fn refused(dsm: &str, dtm: &str, extra: &[&str], needle: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("zones.tif");
    let mut args = vec!["detect", "--dsm", dsm, "--dtm", dtm, "--out", s(&out)];
    args.extend_from_slice(extra);
    let o = run(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(
        err.contains(needle),
        "{args:?}: expected {needle:?} in {err}"
    );
    assert!(
        listing(dir.path()).is_empty(),
        "{args:?} left {:?}",
        listing(dir.path())
    );
}

#[test]
fn bad_inputs_are_refused_with_exit_2_and_nothing_written() {
    let dir = tempfile::tempdir().unwrap();
    let ath_dsm = data("umep_athens/DSM.tif");
    let ath_dtm = data("umep_athens/DEM.tif");
    let (dsm, dtm) = (s(&ath_dsm), s(&ath_dtm));
    let kr = data("umep_goteborg_kronenhuset/DEM_KRbig.tif");
    let text = dir.path().join("notes.tif");
    std::fs::write(&text, "not a raster\n").unwrap();
    let shifted = dir.path().join("shifted.tif");
    sh(
        "gdal_translate",
        &[
            "-q",
            "-a_ullr",
            "476810",
            "4206250",
            "477210",
            "4205850",
            dtm,
            s(&shifted),
        ],
    );
    let other_crs = dir.path().join("other_crs.tif");
    sh(
        "gdal_translate",
        &["-q", "-a_srs", "EPSG:3006", dtm, s(&other_crs)],
    );
    let geo_dsm = dir.path().join("geo_dsm.tif");
    let geo_dtm = dir.path().join("geo_dtm.tif");
    sh(
        "gdal_translate",
        &[
            "-q",
            "-a_srs",
            "EPSG:4326",
            "-a_ullr",
            "23.7",
            "38.0",
            "23.704",
            "37.996",
            dsm,
            s(&geo_dsm),
        ],
    );
    sh(
        "gdal_translate",
        &[
            "-q",
            "-a_srs",
            "EPSG:4326",
            "-a_ullr",
            "23.7",
            "38.0",
            "23.704",
            "37.996",
            dtm,
            s(&geo_dtm),
        ],
    );
    // Degrees read as metres: the same corner in the Athens CRS (which says metres), and in
    // ESRI ASCII grids, which carry no CRS.
    let deg = |model: &str, name: &str, opts: &[&str]| {
        let p = dir.path().join(name);
        let mut a = vec!["-q", "-a_ullr", "23.7", "38.0", "23.704", "37.996"];
        a.extend_from_slice(opts);
        a.extend_from_slice(&[model, s(&p)]);
        sh("gdal_translate", &a);
        p
    };
    let deg_dsm = deg(dsm, "deg_dsm.tif", &[]);
    let deg_dtm = deg(dtm, "deg_dtm.tif", &[]);
    let deg_dsm_asc = deg(dsm, "deg_dsm.asc", &["-of", "AAIGrid"]);
    let deg_dtm_asc = deg(dtm, "deg_dtm.asc", &["-of", "AAIGrid"]);
    for p in [&deg_dsm_asc, &deg_dtm_asc] {
        let _ = std::fs::remove_file(p.with_extension("prj"));
    }
    let rotated = dir.path().join("rotated.tif");
    sh("gdal_translate", &["-q", dtm, s(&rotated)]);
    sh("/usr/bin/python3", &["-c", &format!("from osgeo import gdal; d=gdal.Open('{}', 1); g=list(d.GetGeoTransform()); g[2]=0.1; g[4]=0.1; d.SetGeoTransform(g)", s(&rotated))]);
    let rotated_dsm = dir.path().join("rotated_dsm.tif");
    sh("gdal_translate", &["-q", dsm, s(&rotated_dsm)]);
    sh("/usr/bin/python3", &["-c", &format!("from osgeo import gdal; d=gdal.Open('{}', 1); g=list(d.GetGeoTransform()); g[2]=0.1; g[4]=0.1; d.SetGeoTransform(g)", s(&rotated_dsm))]);
    let empty_dir = dir.path().join("no_tiles");
    std::fs::create_dir(&empty_dir).unwrap();

    refused("/nonexistent/dsm.tif", dtm, &[], "no such file");
    refused(dsm, "/nonexistent/dtm.tif", &[], "DTM /nonexistent/dtm.tif");
    refused(s(&text), dtm, &[], "cannot be opened as a raster");
    refused(dsm, s(&kr), &[], "400×400 pixels but DTM");
    refused(
        dsm,
        s(&shifted),
        &[],
        "geotransform [476800, 1, 0, 4206250, 0, -1] but DTM",
    );
    refused(dsm, s(&other_crs), &[], "EPSG:3006");
    refused(s(&geo_dsm), s(&geo_dtm), &[], "geographic CRS");
    let fine = "has cells of 1.000e-5 × 1.000e-5 m: no surface model is that fine";
    refused(s(&deg_dsm), s(&deg_dtm), &[], fine);
    refused(s(&deg_dsm_asc), s(&deg_dtm_asc), &[], fine);
    refused(s(&rotated_dsm), s(&rotated), &[], "rotated geotransform");
    refused(s(&empty_dir), dtm, &[], "names no raster files");
    refused(
        &format!("{}/*.nothing", s(&empty_dir)),
        dtm,
        &[],
        "names no raster files",
    );
    for (flag, value, needle) in [
        (
            "--max-slope",
            "-1",
            "--max-slope must be a finite number greater than 0",
        ),
        ("--max-slope", "0", "--max-slope must be"),
        ("--max-slope", "NaN", "--max-slope must be"),
        ("--max-slope", "90", "below 90"),
        ("--min-area", "0", "--min-area must be"),
        ("--min-area", "-5", "--min-area must be"),
        ("--object-height", "nan", "--object-height must be"),
        ("--object-height", "0", "--object-height must be"),
        ("--tile-size", "2", "tile size 2 is too small"),
        ("--tile-size", "0", "too small"),
        ("--threads", "0", "--threads must be at least 1"),
        ("--connectivity", "6", "invalid value '6'"),
        ("--tile-size", "many", "invalid value"),
    ] {
        refused(dsm, dtm, &[flag, value], needle);
    }
}

#[test]
fn a_refused_pair_of_grids_gives_the_gdalwarp_that_mends_it() {
    // A DTM at 2 m under a 1 m DSM, one cut to part of it, one warped to another CRS: each refusal
    // ends with a gdalwarp command; run as given, it makes a DTM the DSM runs with.
    let dir = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let made = |name: &str, opts: &[&str]| {
        let p = dir.path().join(name);
        sh(
            "gdal_translate",
            &[&["-q"], opts, &[s(&dtm), s(&p)]].concat(),
        );
        p
    };
    let warped = |name: &str, crs: &str| {
        let p = dir.path().join(name);
        sh("gdalwarp", &["-q", "-t_srs", crs, s(&dtm), s(&p)]);
        p
    };
    for (dtm, needle) in [
        (made("coarse.tif", &["-tr", "2", "2"]), "-ts 400 400 -r"),
        (
            made("part.tif", &["-srcwin", "50", "50", "300", "300"]),
            "-ts 400 400 -r",
        ),
        (warped("other.tif", "EPSG:3857"), "-t_srs EPSG:2100 -r"),
    ] {
        let out = dir.path().join("o.tif");
        let args = [
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
        ];
        let err = common::refused_with(&args, "the DSM and DTM must share");
        let cmd = err.split('`').nth(1).unwrap_or_default().to_string();
        assert!(
            cmd.starts_with("gdalwarp -te 476800 4205850 477200 4206250 ") && cmd.contains(needle),
            "{err}"
        );
        let mended = dir.path().join("dtm-on-dsm-grid.tif");
        let _ = std::fs::remove_file(&mended);
        let o = std::process::Command::new("sh")
            .args(["-c", &format!("{cmd} -q")])
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(o.status.success(), "{cmd}: {o:?}");
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&mended),
            "--out",
            s(&out),
            "-q",
        ]);
    }
}

#[test]
fn unusable_output_locations_are_refused() {
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no/such/dir/zones.tif");
    for (out, needle) in [
        (missing.to_str().unwrap().to_string(), "does not exist"),
        (
            "/proc/landing-sites-test.tif".to_string(),
            "cannot write in the output directory",
        ),
        (dir.path().to_str().unwrap().to_string(), "is a directory"),
        (s(&dsm).to_string(), "would overwrite the input"),
    ] {
        let o = run(&["detect", "--dsm", s(&dsm), "--dtm", s(&dtm), "--out", &out]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{out}: {err}");
        assert!(err.contains(needle), "{out}: {err}");
    }
    assert!(listing(dir.path()).is_empty());
    let missing_summary = dir.path().join("nope/s.json");
    let o = run(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&dir.path().join("z.tif")),
        "--summary",
        s(&missing_summary),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(listing(dir.path()).is_empty());
}

#[test]
fn a_failure_while_running_exits_1_and_leaves_the_previous_output() {
    // A mosaic whose second tile vanishes after the VRT is built cannot be read mid-run.
    let dir = tempfile::tempdir().unwrap();
    let tiles = dir.path().join("tiles");
    std::fs::create_dir(&tiles).unwrap();
    let src = data("umep_athens/DSM.tif");
    sh(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            "0",
            "0",
            "400",
            "200",
            s(&src),
            s(&tiles.join("a.tif")),
        ],
    );
    sh(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            "0",
            "200",
            "400",
            "200",
            s(&src),
            s(&tiles.join("b.tif")),
        ],
    );
    let vrt = dir.path().join("m.vrt");
    sh(
        "gdalbuildvrt",
        &[
            "-q",
            s(&vrt),
            s(&tiles.join("a.tif")),
            s(&tiles.join("b.tif")),
        ],
    );
    std::fs::write(tiles.join("b.tif"), b"truncated").unwrap();
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("zones.tif");
    std::fs::write(&out, b"previous output").unwrap();
    let o = run(&[
        "detect",
        "--dsm",
        s(&vrt),
        "--dtm",
        s(&vrt),
        "--out",
        s(&out),
        "--tile-size",
        "64",
    ]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(std::fs::read(&out).unwrap(), b"previous output");
    assert_eq!(listing(&out_dir), ["zones.tif"]);
}

#[test]
fn help_explains_the_options() {
    let o = run_ok(&["detect", "--help"]);
    let text = String::from_utf8_lossy(&o.stdout);
    for word in [
        "--max-slope",
        "--order",
        "--tile-size",
        "--summary",
        "--preview",
        "Output classes",
        "Examples",
    ] {
        assert!(text.contains(word), "--help lacks {word}");
    }
}

#[test]
fn min_radius_keeps_exactly_the_zones_that_hold_a_disc_for_every_tile_size() {
    let dir = tempfile::tempdir().unwrap();
    let (dsm, dtm) = (data("umep_athens/DSM.tif"), data("umep_athens/DEM.tif"));
    let plain = dir.path().join("plain.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&plain),
        "-q",
    ]);
    let (w, h, before) = read_u8(&plain);
    let want = common::radius_oracle(&before, w, h, 1.0, 1.0, 4.0);
    assert!(
        want.iter().filter(|&&c| c == 1).count() < before.iter().filter(|&&c| c == 1).count(),
        "the filter removes something here"
    );
    for tile in ["64", "97", "1000"] {
        let out = dir.path().join(format!("r{tile}.tif"));
        let summary = dir.path().join(format!("r{tile}.json"));
        run_ok(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "-q",
            "--min-radius",
            "4",
            "--tile-size",
            tile,
            "--summary",
            s(&summary),
        ]);
        assert_eq!(read_u8(&out).2, want, "tile {tile}");
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
        assert_eq!(
            j["class_pixels"]["landing"].as_u64(),
            Some(want.iter().filter(|&&c| c == 1).count() as u64)
        );
        assert!(j["zones_with_disc"].as_u64().unwrap() > 0);
    }
    validate_cog(&dir.path().join("r97.tif"));
    let o = run(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&dir.path().join("bad.tif")),
        "--min-radius",
        "-2",
    ]);
    assert_eq!(o.status.code(), Some(2));
}

/// `-v` says what each step did, `-vv` adds GDAL's own debug messages; in a log (stderr not a
/// terminal, as here) every progress and log line starts with an RFC 3339 UTC timestamp.
#[test]
fn verbose_logs_are_timestamped_and_vv_passes_gdal_debug_through() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = common::athens();
    let out = t.path().join("o.tif");
    let stamped = |l: &str| {
        let b = l.as_bytes();
        l.len() > 21 && b[4] == b'-' && b[10] == b'T' && b[19] == b'Z' && b[20] == b' '
    };
    let quiet = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
    ]);
    let quiet = String::from_utf8_lossy(&quiet.stderr).to_string();
    assert!(!quiet.contains("info:"), "{quiet}");
    let v = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "-v",
    ]);
    let v = String::from_utf8_lossy(&v.stderr).to_string();
    for want in [
        "info: DSM: ",
        "info: grid: 400 × 400 px",
        "info: published ",
        "pass 1: done, 1/1 tiles",
    ] {
        assert!(v.contains(want), "{want:?} in {v}");
    }
    // Every line but the final summary line is timestamped.
    let lines: Vec<&str> = v.lines().collect();
    assert!(lines[..lines.len() - 1].iter().all(|l| stamped(l)), "{v}");
    assert!(!v.contains("debug:"), "{v}");
    let vv = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "-vv",
    ]);
    let vv = String::from_utf8_lossy(&vv.stderr).to_string();
    assert!(
        vv.contains("debug: GDAL: GDALOpen("),
        "GDAL's CPL_DEBUG output: {vv}"
    );
    // synth reports its steps too.
    let sy = run_ok(&[
        "synth",
        "--out",
        s(&t.path().join("sc")),
        "--size",
        "200",
        "150",
    ]);
    let sy = String::from_utf8_lossy(&sy.stderr).to_string();
    assert!(
        sy.contains("synth: generating 200 × 150 px") && sy.contains("synth: done, 2/2 steps"),
        "{sy}"
    );
}
