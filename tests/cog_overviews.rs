//! The COG's overviews, which `detect` writes itself beside each tile: every overview pixel
//! is the full-resolution pixel under its centre, for every tile size, with and without
//! `--min-radius`, and the file stays a valid COG.

mod common;

use std::path::Path;

use common::{run_ok, validate_cog};

/// Full resolution and every overview of band 1, each as (width, height, pixels).
fn levels(path: &Path) -> Vec<(usize, usize, Vec<u8>)> {
    let ds = gdal::Dataset::open(path).unwrap();
    let band = ds.rasterband(1).unwrap();
    let read = |b: &gdal::raster::RasterBand| {
        let (w, h) = b.size();
        let v = b.read_as::<u8>((0, 0), (w, h), (w, h), None).unwrap();
        (w, h, v.data().to_vec())
    };
    let mut out = vec![read(&band)];
    for k in 0..band.overview_count().unwrap() as usize {
        out.push(read(&band.overview(k).unwrap()));
    }
    out
}

#[test]
fn overviews_sample_the_pixel_under_their_centre_for_every_tile_size() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let (w, h) = (1300usize, 700usize);
    run_ok(&[
        "synth",
        "--out",
        scene.to_str().unwrap(),
        "--size",
        &w.to_string(),
        &h.to_string(),
        "--seed",
        "3",
    ]);
    let (dsm, dtm) = (scene.join("dsm.tif"), scene.join("dtm.tif"));
    let mut first: Option<Vec<(usize, usize, Vec<u8>)>> = None;
    for (tile, extra) in [
        ("1024", None),
        ("128", None),
        ("100", None),
        ("37", None),
        ("128", Some("3")),
    ] {
        let out = tmp
            .path()
            .join(format!("z{tile}{}.tif", extra.unwrap_or("")));
        let mut args = vec![
            "detect",
            "-q",
            "--dsm",
            dsm.to_str().unwrap(),
            "--dtm",
            dtm.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--tile-size",
            tile,
        ];
        if let Some(r) = extra {
            args.extend(["--min-radius", r]);
        }
        run_ok(&args);
        validate_cog(&out);
        let lv = levels(&out);
        // The COG driver's pyramid: halve until both sides fit one 512-pixel block.
        assert_eq!(lv.len(), 1 + 2, "1300 → 650 → 325: two overviews");
        let (fw, fh, full) = &lv[0];
        assert_eq!((*fw, *fh), (w, h));
        for (k, (ow, oh, ov)) in lv[1..].iter().enumerate() {
            let f = 2usize << k;
            assert_eq!((*ow, *oh), (w.div_ceil(f), h.div_ceil(f)), "overview size");
            for j in 0..*oh {
                // The pixel whose area contains the overview pixel's centre.
                let sy = (((j as f64 + 0.5) * h as f64 / *oh as f64).floor() as usize).min(h - 1);
                for i in 0..*ow {
                    let sx =
                        (((i as f64 + 0.5) * w as f64 / *ow as f64).floor() as usize).min(w - 1);
                    assert_eq!(
                        ov[j * ow + i],
                        full[sy * w + sx],
                        "tile {tile}, overview {k}, pixel ({i}, {j})"
                    );
                }
            }
        }
        if extra.is_none() {
            match &first {
                None => first = Some(lv),
                Some(f) => assert!(f == &lv, "tile {tile} differs from tile 1024"),
            }
        }
    }
}

#[test]
fn the_compressed_intermediate_gives_the_same_cog() {
    // Above `cog::RAW_INTERMEDIATE_MAX_PX` the class raster is PackBits-compressed; force that
    // path on a small scene and compare with the default (uncompressed) one.
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    run_ok(&[
        "synth",
        "--out",
        scene.to_str().unwrap(),
        "--size",
        "700",
        "600",
    ]);
    let mut got = vec![];
    for (max, tile) in [("0", "128"), ("0", "1024"), ("100000000000", "128")] {
        let out = tmp.path().join(format!("z{max}-{tile}.tif"));
        let o = std::process::Command::new(common::bin())
            .env("LANDING_SITES_RAW_INTERMEDIATE_MAX_PX", max)
            .args(["detect", "-q", "--tile-size", tile, "--dsm"])
            .arg(scene.join("dsm.tif"))
            .arg("--dtm")
            .arg(scene.join("dtm.tif"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        validate_cog(&out);
        got.push(levels(&out));
    }
    assert_eq!(got[0].len(), 2, "one overview");
    assert!(
        got[0] == got[1] && got[0] == got[2],
        "PackBits vs raw intermediate"
    );
}
