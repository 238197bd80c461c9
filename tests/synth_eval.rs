//! `synth` and `eval` end to end: determinism, the truth against its own definition, tiles
//! behind a VRT, and scores against an independent count.

mod common;

use std::collections::VecDeque;
use std::path::Path;

use common::{distance_to_line, oracle, read, read_u8, run, run_ok, Spec};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn synth(dir: &Path, args: &[&str]) {
    let mut a = vec!["synth", "--out", s(dir), "--size", "400", "300"];
    a.extend_from_slice(args);
    run_ok(&a);
}

#[test]
fn synth_is_deterministic_for_a_seed() {
    let t = tempfile::tempdir().unwrap();
    let (a, b, c) = (t.path().join("a"), t.path().join("b"), t.path().join("c"));
    synth(&a, &["--seed", "11", "--landscape", "urban"]);
    synth(&b, &["--seed", "11", "--landscape", "urban"]);
    synth(&c, &["--seed", "12", "--landscape", "urban"]);
    for f in ["dsm.tif", "dtm.tif", "ground.tif"] {
        let (x, y, z) = (read(&a.join(f)), read(&b.join(f)), read(&c.join(f)));
        let bits = |r: &common::Raster| r.values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x), bits(&y), "{f} differs for the same seed");
        assert_ne!(bits(&x), bits(&z), "{f} equal for different seeds");
    }
    assert_eq!(
        read_u8(&a.join("truth.tif")).2,
        read_u8(&b.join("truth.tif")).2
    );
}

/// Recomputes the truth from `ground.tif` and the object footprint by its documented
/// definition, with an independent flood fill.
#[test]
fn truth_matches_its_own_definition() {
    for (landscape, min_area, slope) in [
        ("rolling", "100", "10"),
        ("mountain", "60", "12"),
        ("urban", "150", "8"),
    ] {
        let t = tempfile::tempdir().unwrap();
        synth(
            t.path(),
            &[
                "--seed",
                "5",
                "--landscape",
                landscape,
                "--min-area",
                min_area,
                "--max-slope",
                slope,
                "--res",
                "0.5",
            ],
        );
        let ground = read(&t.path().join("ground.tif"));
        let (w, h, truth) = read_u8(&t.path().join("truth.tif"));
        let max_slope: f64 = slope.parse().unwrap();
        let min_area: f64 = min_area.parse().unwrap();
        let o = oracle(
            &ground.values,
            &ground.values,
            w,
            h,
            Spec {
                dx: 0.5,
                dy: 0.5,
                ..Spec::default()
            },
        );
        let valid: Vec<bool> = ground.values.iter().map(|v| !v.is_nan()).collect();
        // Objects (3), water (4) and roads (5) are footprints the truth is built from; landing
        // ground is the rest of the flat ground.
        let footprint = |c: u8| matches!(c, 3..=5);
        let mask: Vec<bool> = (0..w * h)
            .map(|i| valid[i] && !footprint(truth[i]) && o.slope[i] <= max_slope)
            .collect();
        let mut comp = vec![usize::MAX; w * h];
        let mut large = Vec::new();
        for start in 0..w * h {
            if !mask[start] || comp[start] != usize::MAX {
                continue;
            }
            let (id, mut n) = (large.len(), 0usize);
            comp[start] = id;
            let mut q = VecDeque::from([start]);
            while let Some(p) = q.pop_front() {
                n += 1;
                let (x, y) = ((p % w) as isize, (p / w) as isize);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                            continue;
                        }
                        let j = ny as usize * w + nx as usize;
                        if mask[j] && comp[j] == usize::MAX {
                            comp[j] = id;
                            q.push_back(j);
                        }
                    }
                }
            }
            large.push(n as f64 * 0.25 >= min_area);
        }
        let mut objects = 0;
        for i in 0..w * h {
            let want = if !valid[i] {
                0
            } else if footprint(truth[i]) {
                objects += usize::from(truth[i] == 3);
                truth[i]
            } else if mask[i] && large[comp[i]] {
                1
            } else {
                2
            };
            assert_eq!(truth[i], want, "{landscape}: pixel {i}");
        }
        assert!(objects > 0, "{landscape}: the scene has objects");
        // Objects stand above the ground in the DSM (noise is a few cm; objects are ≥ 0.5 m).
        let dsm = read(&t.path().join("dsm.tif"));
        let dtm = read(&t.path().join("dtm.tif"));
        let raised = (0..w * h)
            .filter(|&i| truth[i] == 3 && dsm.values[i] - dtm.values[i] > 0.3)
            .count();
        assert!(
            raised as f64 > 0.95 * objects as f64,
            "{landscape}: {raised} of {objects} object pixels raised"
        );
        // Water returns nothing: no DSM over a lake, the DTM at the water level.
        for (i, _) in truth.iter().enumerate().filter(|(_, &c)| c == 4) {
            assert!(
                dsm.values[i].is_nan() && !dtm.values[i].is_nan(),
                "{landscape}: {i}"
            );
        }
        // Roads: exactly the surveyed, non-water pixels within 3 m of a line of roads.gpkg.
        let lines = road_lines(&t.path().join("roads.gpkg"));
        assert!(!lines.is_empty(), "{landscape}: roads");
        let gt = ground.gt;
        let mut road_px = 0;
        for i in 0..w * h {
            if !valid[i] || truth[i] == 4 {
                continue;
            }
            let p = (
                gt[0] + ((i % w) as f64 + 0.5) * gt[1],
                gt[3] + ((i / w) as f64 + 0.5) * gt[5],
            );
            let d = lines
                .iter()
                .map(|l| distance_to_line(p, l))
                .fold(f64::INFINITY, f64::min);
            // Off the exact 3 m line by float rounding only.
            if (d - 3.0).abs() > 1e-6 {
                assert_eq!(truth[i] == 5, d < 3.0, "{landscape}: pixel {i} at {d} m");
            }
            road_px += usize::from(truth[i] == 5);
        }
        assert!(road_px > 100, "{landscape}: {road_px} road pixels");
    }
}

/// The line strings of a vector file, as coordinate lists.
fn road_lines(path: &Path) -> Vec<Vec<(f64, f64)>> {
    use gdal::vector::LayerAccess;
    let ds = gdal::Dataset::open(path).unwrap();
    let mut layer = ds.layer(0).unwrap();
    layer
        .features()
        .map(|f| {
            let g = f.geometry().unwrap();
            (0..g.point_count())
                .map(|k| {
                    let (x, y, _) = g.get_point(k as i32);
                    (x, y)
                })
                .collect()
        })
        .collect()
}

#[test]
fn tiles_behind_a_vrt_hold_the_same_scene() {
    let t = tempfile::tempdir().unwrap();
    let (one, tiled) = (t.path().join("one"), t.path().join("tiled"));
    synth(&one, &["--seed", "3", "--landscape", "mountain"]);
    synth(
        &tiled,
        &["--seed", "3", "--landscape", "mountain", "--tiles", "3"],
    );
    assert_eq!(std::fs::read_dir(tiled.join("dsm")).unwrap().count(), 9);
    assert_eq!(
        read(&one.join("dsm.tif")).values.len(),
        read(&tiled.join("dsm.vrt")).values.len()
    );
    let zones = |d: &Path, dsm: &str, dtm: &str| {
        let out = d.join("zones.tif");
        run_ok(&[
            "detect",
            "--dsm",
            s(&d.join(dsm)),
            "--dtm",
            s(&d.join(dtm)),
            "--out",
            s(&out),
            "-q",
            "--tile-size",
            "128",
        ]);
        read_u8(&out).2
    };
    assert_eq!(
        zones(&one, "dsm.tif", "dtm.tif"),
        zones(&tiled, "dsm.vrt", "dtm.vrt")
    );
    // The directory form of the same tiles, mosaicked by detect itself.
    assert_eq!(
        zones(&one, "dsm.tif", "dtm.tif"),
        zones(&tiled, "dsm", "dtm")
    );
}

#[test]
fn eval_agrees_with_an_independent_count() {
    let t = tempfile::tempdir().unwrap();
    synth(t.path(), &["--seed", "9", "--landscape", "rolling"]);
    let out = t.path().join("zones.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&t.path().join("dsm.tif")),
        "--dtm",
        s(&t.path().join("dtm.tif")),
        "--out",
        s(&out),
        "-q",
    ]);
    let o = run_ok(&[
        "eval",
        "--pred",
        s(&out),
        "--truth",
        s(&t.path().join("truth.tif")),
        "--json",
    ]);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (_, _, pred) = read_u8(&out);
    let (_, _, truth) = read_u8(&t.path().join("truth.tif"));
    let (mut tp, mut fp, mut fn_) = (0f64, 0f64, 0f64);
    for (&p, &t) in pred.iter().zip(&truth) {
        if p == 0 || t == 0 {
            continue;
        }
        tp += f64::from(p == 1 && t == 1);
        fp += f64::from(p == 1 && t != 1);
        fn_ += f64::from(p != 1 && t == 1);
    }
    let (pr, rc) = (tp / (tp + fp), tp / (tp + fn_));
    for (k, v) in [
        ("precision", pr),
        ("recall", rc),
        ("f1", 2.0 * pr * rc / (pr + rc)),
        ("iou", tp / (tp + fp + fn_)),
    ] {
        assert!(
            (j[k].as_f64().unwrap() - v).abs() < 1e-12,
            "{k}: {} vs {v}",
            j[k]
        );
    }
    assert!(
        j["precision"].as_f64().unwrap() >= 0.9,
        "the paper's method is precise on its own kind of scene"
    );
    let total: u64 = j["confusion"]["matrix"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap())
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, pred.len() as u64);
}

#[test]
fn eval_refuses_rasters_on_different_grids() {
    let t = tempfile::tempdir().unwrap();
    synth(&t.path().join("a"), &["--seed", "1"]);
    let other = t.path().join("b");
    run_ok(&[
        "synth",
        "--out",
        s(&other),
        "--size",
        "300",
        "300",
        "--seed",
        "1",
    ]);
    let o = run(&[
        "eval",
        "--pred",
        s(&t.path().join("a/truth.tif")),
        "--truth",
        s(&other.join("truth.tif")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("400×300 pixels but truth"));
    let o = run(&[
        "eval",
        "--pred",
        "/nonexistent.tif",
        "--truth",
        s(&other.join("truth.tif")),
    ]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn quadtree_ignores_objects_and_the_paper_method_is_more_precise() {
    let t = tempfile::tempdir().unwrap();
    synth(
        t.path(),
        &[
            "--seed",
            "21",
            "--landscape",
            "urban",
            "--size",
            "600",
            "500",
        ],
    );
    let (dsm, dtm, truth) = (
        t.path().join("dsm.tif"),
        t.path().join("dtm.tif"),
        t.path().join("truth.tif"),
    );
    let precision = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(out),
            "-q",
        ];
        a.extend_from_slice(extra);
        run_ok(&a);
        let j: serde_json::Value = serde_json::from_slice(
            &run_ok(&["eval", "--pred", s(out), "--truth", s(&truth), "--json"]).stdout,
        )
        .unwrap();
        j["precision"].as_f64().unwrap()
    };
    let qt = t.path().join("qt.tif");
    let q = precision(&qt, &["--method", "quadtree", "--tile-size", "100"]);
    let p = precision(&t.path().join("paper.tif"), &[]);
    assert!(p >= 0.9 && p > q, "paper {p} quadtree {q}");
    let (_, _, px) = read_u8(&qt);
    // The quadtree ignores objects (no class 3); DSM gaps are class 4 as for every method.
    assert!(
        px.iter().all(|&c| c <= 2 || c == 4),
        "quadtree output has classes 0, 1, 2 and 4 only"
    );
    assert!(px.contains(&1));
    common::validate_cog(&qt);
    // The tile size is rounded up to whole root blocks; the output does not depend on it.
    let qt2 = t.path().join("qt2.tif");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&qt2),
        "-q",
        "--method",
        "quadtree",
        "--tile-size",
        "1000",
        "--threads",
        "1",
    ]);
    assert_eq!(read_u8(&qt2).2, px);
    for (flag, value) in [
        ("--min-block", "3"),
        ("--max-block", "8192"),
        ("--max-variance", "-1"),
        ("--merge-tolerance", "NaN"),
    ] {
        let o = run(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&t.path().join("bad.tif")),
            "--method",
            "quadtree",
            flag,
            value,
        ]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        assert!(!t.path().join("bad.tif").exists());
    }
}
