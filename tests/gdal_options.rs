//! Speaking GDAL (part of issue 14): `-co` creation options for the COG, `--config` options,
//! `-a_srs` for inputs without a CRS, and `--version` naming GDAL and PROJ.

mod common;

use std::path::Path;

use common::{data, refused_with, run_ok, validate_cog};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn creation_options_reach_the_cog_driver_and_bad_ones_are_refused_with_its_words() {
    let (dsm, dem) = common::athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("z.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "-q",
        "-co",
        "COMPRESS=ZSTD",
        "-co",
        "LEVEL=9",
    ]);
    validate_cog(&out);
    use gdal::Metadata;
    let ds = gdal::Dataset::open(&out).unwrap();
    assert_eq!(
        ds.metadata_item("COMPRESSION", "IMAGE_STRUCTURE")
            .as_deref(),
        Some("ZSTD")
    );
    // The same pixels as with the defaults.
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
    assert_eq!(common::read_u8(&out).2, common::read_u8(&plain).2);
    let bad = t.path().join("bad.tif");
    for (co, needle) in [
        ("COMPRESS=BOGUS", "BOGUS"),
        ("NOT_AN_OPTION=1", "NOT_AN_OPTION"),
        ("LEVEL", "KEY=VALUE"),
    ] {
        let err = refused_with(
            &[
                "detect",
                "--dsm",
                s(&dsm),
                "--dtm",
                s(&dem),
                "--out",
                s(&bad),
                "-co",
                co,
            ],
            needle,
        );
        assert!(err.contains("-co"), "{err}");
    }
    assert!(!bad.exists());
}

#[test]
fn config_options_are_taken_as_gdal_programs_take_them() {
    let (dsm, dem) = common::athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("z.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "-q",
        "--config",
        "GDAL_CACHEMAX",
        "64",
        "--config",
        "GDAL_NUM_THREADS",
        "1",
    ]);
    validate_cog(&out);
}

#[test]
fn a_srs_gives_prj_less_ascii_tiles_their_crs() {
    let asc = data("ea_tl35ne_dsm/tl3555_DSM_1M.asc");
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("z.tif");
    let sum = t.path().join("s.json");
    // There is no DTM tile: the DSM a metre lower stands in for it (so nothing is an object),
    // written by GDAL without a CRS, as the tile has none.
    let dtm = t.path().join("lower.tif");
    common::sh(
        "gdal_calc.py",
        &["--quiet", "-A", s(&asc), "--calc=A-1", "--outfile", s(&dtm)],
    );
    run_ok(&[
        "detect",
        "--dsm",
        s(&asc),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "-q",
        "-a_srs",
        "EPSG:27700",
        "--summary",
        s(&sum),
    ]);
    let ds = gdal::Dataset::open(&out).unwrap();
    let srs = ds.spatial_ref().unwrap();
    assert_eq!(srs.auth_code().unwrap(), 27700);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&sum).unwrap()).unwrap();
    assert!(j["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .all(|w| !w.as_str().unwrap().contains("declares a CRS")));
    refused_with(
        &[
            "detect",
            "--dsm",
            s(&asc),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "-a_srs",
            "EPSG:99999999",
        ],
        "-a_srs",
    );
    // The cluster steps take it too: plan fixes it, every step applies it.
    let st = t.path().join("state");
    let cout = t.path().join("c.tif");
    run_ok(&[
        "plan",
        "--dsm",
        s(&asc),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st),
        "--shards",
        "2",
        "--tile-size",
        "256",
        "-a_srs",
        "EPSG:27700",
        "-q",
    ]);
    for step in ["pass1", "stitch", "classify", "publish"] {
        let shards: &[&str] = if step == "pass1" || step == "classify" {
            &["0", "1"]
        } else {
            &[""]
        };
        for sh in shards {
            let mut a = vec![step, "--state", s(&st)];
            if !sh.is_empty() {
                a.extend(["--shard", sh]);
            }
            if step == "publish" {
                a.extend(["--out", s(&cout)]);
            }
            run_ok(&a);
        }
    }
    let c = gdal::Dataset::open(&cout).unwrap();
    assert_eq!(c.spatial_ref().unwrap().auth_code().unwrap(), 27700);
    assert_eq!(common::read_u8(&cout).2, common::read_u8(&out).2);
}

#[test]
fn version_names_gdal_and_proj() {
    let o = run_ok(&["--version"]);
    let v = String::from_utf8_lossy(&o.stdout);
    assert!(v.contains("GDAL 3.") && v.contains("PROJ "), "{v}");
}

#[test]
fn a_zip_of_ascii_tiles_is_a_folder_and_equals_the_unzipped_one() {
    let t = tempfile::tempdir().unwrap();
    let folder = t.path().join("tiles");
    std::fs::create_dir(&folder).unwrap();
    for f in ["tl3555_DSM_1M.asc", "tl3556_DSM_1M.asc"] {
        std::fs::copy(data(&format!("ea_tl35ne_dsm/{f}")), folder.join(f)).unwrap();
    }
    let zip = t.path().join("ea.zip");
    common::sh(
        "/usr/bin/python3",
        &[
            "-c",
            "import sys, zipfile, pathlib; z = zipfile.ZipFile(sys.argv[1], 'w', zipfile.ZIP_DEFLATED); [z.write(p, p.name) for p in sorted(pathlib.Path(sys.argv[2]).glob('*.asc'))]; z.close()",
            s(&zip),
            s(&folder),
        ],
    );
    let as_folder = format!("/vsizip/{}", zip.display());
    let as_glob = format!("/vsizip/{}/*.asc", zip.display());
    let mut maps = Vec::new();
    for (i, given) in [folder.to_str().unwrap(), &as_folder, &as_glob]
        .iter()
        .enumerate()
    {
        let out = t.path().join(format!("o{i}.tif"));
        run_ok(&[
            "detect",
            "--dsm",
            given,
            "--dtm",
            given,
            "--out",
            s(&out),
            "-q",
            "-a_srs",
            "EPSG:27700",
            // The DSM tiles stand in for the DTM (there are no DTM tiles).
            "--accept",
            "identical-models",
        ]);
        maps.push(common::read_u8(&out).2);
    }
    assert_eq!(maps[0], maps[1], "/vsizip/… as a folder");
    assert_eq!(maps[0], maps[2], "a glob inside the zip");
    assert_eq!(maps[0].len(), 1000 * 2000);
}

#[test]
fn the_classes_have_names_gdal_reports() {
    let (dsm, dem) = common::athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("z.tif");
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
    let o = std::process::Command::new("gdalinfo")
        .arg(&out)
        .output()
        .unwrap();
    let info = String::from_utf8_lossy(&o.stdout);
    assert!(info.contains("Categories:"), "{info}");
    for (k, name) in [(1, "landing"), (4, "no-surface-data"), (5, "excluded")] {
        assert!(info.contains(&format!("{k}: {name}")), "{info}");
    }
    // A raster attribute table too, read back by Debian's Python GDAL: value, name, colour.
    let script = format!(
        "from osgeo import gdal\nd = gdal.Open('{}')\nr = d.GetRasterBand(1).GetDefaultRAT()\n\
         print(r.GetRowCount(), [r.GetNameOfCol(i) for i in range(r.GetColumnCount())])\n\
         for i in range(r.GetRowCount()): print(r.GetValueAsInt(i, 0), r.GetValueAsString(i, 1), \
         [r.GetValueAsInt(i, c) for c in range(2, 6)])",
        s(&out)
    );
    let o = std::process::Command::new("/usr/bin/python3")
        .args(["-c", &script])
        .output()
        .unwrap();
    let rat = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut lines = rat.lines();
    assert_eq!(
        lines.next(),
        Some("6 ['Value', 'Class', 'Red', 'Green', 'Blue', 'Alpha']"),
        "{rat}"
    );
    assert_eq!(lines.nth(1), Some("1 landing [0, 0, 255, 255]"), "{rat}");
    validate_cog(&out);
}

#[test]
fn metadata_is_true_for_the_method_that_ran_and_creation_options_rerun_a_state() {
    use gdal::Metadata;
    let (dsm, dem) = common::athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("q.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "-q",
        "--method",
        "quadtree",
    ]);
    let ds = gdal::Dataset::open(&out).unwrap();
    assert!(ds
        .metadata_item("LANDING_SITES_METHOD", "")
        .unwrap()
        .contains("quadtree"));
    assert!(ds.metadata_item("MAX_SLOPE_DEG", "").is_none());
    assert!(ds.metadata_item("OBJECT_HEIGHT_M", "").is_none());
    // With --state, another -co is another output: not "up to date".
    let state = t.path().join("state");
    let (o2, sum) = (t.path().join("o.tif"), t.path().join("s.json"));
    let base = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&o2),
        "-q",
        "--state",
        s(&state),
        "--summary",
        s(&sum),
    ];
    run_ok(&base);
    let mut zstd = base.to_vec();
    zstd.extend(["-co", "COMPRESS=ZSTD"]);
    run_ok(&zstd);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&sum).unwrap()).unwrap();
    assert!(j.get("up_to_date").is_none(), "{j}");
    let ds = gdal::Dataset::open(&o2).unwrap();
    assert_eq!(
        ds.metadata_item("COMPRESSION", "IMAGE_STRUCTURE")
            .as_deref(),
        Some("ZSTD")
    );
}

#[test]
fn shell_completions_and_a_man_page_come_from_the_cli_itself() {
    for shell in ["bash", "zsh", "fish"] {
        let o = run_ok(&["completions", shell]);
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(
            text.contains("landing-sites") && text.contains("exclude-buffer"),
            "{shell}"
        );
    }
    let o = run_ok(&["man"]);
    let roff = String::from_utf8_lossy(&o.stdout);
    assert!(
        roff.starts_with(".ie") || roff.contains(".TH landing-sites 1"),
        "{roff}"
    );
    assert!(roff.contains("detect"));
}

#[test]
fn a_srs_never_overrides_a_declared_crs_and_says_so() {
    let (dsm, dem) = common::athens();
    let t = tempfile::tempdir().unwrap();
    let (out, sum) = (t.path().join("z.tif"), t.path().join("s.json"));
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "-q",
        "-a_srs",
        "EPSG:27700",
        "--summary",
        s(&sum),
    ]);
    let srs = gdal::Dataset::open(&out).unwrap().spatial_ref().unwrap();
    assert_eq!(srs.auth_code().unwrap(), 2100);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&sum).unwrap()).unwrap();
    assert!(
        j["warnings"]
            .to_string()
            .contains("applies only to inputs without a CRS"),
        "{j}"
    );
}
