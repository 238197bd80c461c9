//! Speed and memory of `detect` against peers measured in the same run.
//!
//! ```sh
//! cargo run --release --example bench [-- --size 8485 --runs 3 --dir target/bench]
//!     [--baseline OTHER-landing-sites-binary]
//! ```
//! Creates a DSM/DTM pair with `synth` (rolling landscape; GeoTIFF, DEFLATE, floating-point
//! predictor, 512×512 blocks, as national tiles are stored), then alternately runs
//! `gdaldem slope -compute_edges` on the DSM, GDAL decoding both inputs (`gdalinfo -checksum`,
//! one process per model, in parallel), `landing-sites detect` with default settings and
//! `detect --threads 1`, each under `/usr/bin/time -v`. Then once `detect` reading through
//! GDAL's RasterIO instead of the direct GeoTIFF reader, and `detect` on a 4×4 VRT mosaic of
//! the same pair (16× the pixels) for memory flatness. `detect --min-radius 4` and
//! `detect --zones` are alternated with the others. With `--baseline BIN`, `BIN detect` (e.g.
//! a build of an earlier commit) is alternated too, for a before/after ratio in one run.
//! Prints medians and ratios; asserts nothing.

use std::path::{Path, PathBuf};
use std::process::Command;

use landing_sites::scene::write_scene;
use landing_sites::synth::{generate, Landscape, SynthParams};

struct Measured {
    wall: f64,
    rss_mib: f64,
}

/// Runs `cmd` under GNU time and reads wall time and peak RSS from its report.
fn timed(cmd: &[&str]) -> Measured {
    timed_env(cmd, &[])
}

/// [`timed`] with extra environment variables.
fn timed_env(cmd: &[&str], env: &[(&str, &str)]) -> Measured {
    let out = Command::new("/usr/bin/time")
        .arg("-v")
        .args(cmd)
        .envs(env.iter().copied())
        .output()
        .expect("run /usr/bin/time");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{cmd:?} failed: {err}");
    let field = |name: &str| {
        err.lines()
            .find_map(|l| l.trim().strip_prefix(name))
            .unwrap_or_else(|| panic!("no {name} in {err}"))
            .trim()
            .to_string()
    };
    let wall = field("Elapsed (wall clock) time (h:mm:ss or m:ss):");
    let wall = wall
        .split(':')
        .fold(0.0, |acc, part| acc * 60.0 + part.parse::<f64>().unwrap());
    let rss_kb: f64 = field("Maximum resident set size (kbytes):")
        .parse()
        .unwrap();
    Measured {
        wall,
        rss_mib: rss_kb / 1024.0,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn sh(cmd: &str, args: &[&str]) {
    let st = Command::new(cmd)
        .args(args)
        .status()
        .unwrap_or_else(|e| panic!("{cmd}: {e}"));
    assert!(st.success(), "{cmd} {args:?}");
}

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .map(|i| args[i + 1].clone())
        .unwrap_or_else(|| default.to_string())
}

fn main() {
    let size: usize = arg("--size", "8485").parse().unwrap();
    let runs: usize = arg("--runs", "3").parse().unwrap();
    let dir = PathBuf::from(arg("--dir", "target/bench"));
    std::fs::create_dir_all(&dir).unwrap();
    // Absolute, so the mosaic VRTs name their sources wherever they are opened from.
    let dir = std::fs::canonicalize(&dir).unwrap();
    sh(
        "cargo",
        &["build", "--release", "--quiet", "--bin", "landing-sites"],
    );
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("landing-sites");
    let bin = bin.to_str().unwrap();

    // Inputs (kept between runs of the benchmark; delete the folder to regenerate).
    let scene_dir = dir.join(format!("scene-{size}"));
    if !scene_dir.join("dtm.tif").exists() {
        eprintln!(
            "generating a {size}×{size} scene in {}",
            scene_dir.display()
        );
        let p = SynthParams {
            width: size,
            height: size,
            res: 1.0,
            seed: 2026,
            landscape: Landscape::Rolling,
            max_slope_deg: 10.0,
            min_area_m2: 100.0,
            object_height_m: 0.5,
            truth: false,
        };
        let scene = generate(&p);
        write_scene(&scene, &scene_dir, 1).unwrap();
    }
    let (dsm, dtm) = (scene_dir.join("dsm.tif"), scene_dir.join("dtm.tif"));
    let big = mosaic_16x(&scene_dir, size);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (dsm_s, dtm_s) = (s(&dsm), s(&dtm));
    let out = s(&dir.join("zones.tif"));
    let slope = s(&dir.join("slope.tif"));
    let mpx = (size * size) as f64 / 1e6;

    let detect = |extra: &[&str], env: &[(&str, &str)]| {
        let mut cmd = vec![
            bin, "detect", "--dsm", &dsm_s, "--dtm", &dtm_s, "--out", &out, "-q",
        ];
        cmd.extend_from_slice(extra);
        timed_env(&cmd, env)
    };
    let baseline = arg("--baseline", "");
    let zones_out = s(&dir.join("zones.gpkg"));
    let (mut gd, mut dec, mut det, mut det_rss, mut one) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut radius, mut zones, mut zones_rss, mut base, mut base_rss) =
        (vec![], vec![], vec![], vec![], vec![]);
    for i in 0..runs {
        eprintln!("run {}/{runs}", i + 1);
        gd.push(timed(&["gdaldem", "slope", "-compute_edges", "-q", &dsm_s, &slope]).wall);
        let script = format!(
            "gdalinfo -checksum {dsm_s} >/dev/null & gdalinfo -checksum {dtm_s} >/dev/null; wait"
        );
        dec.push(timed(&["sh", "-c", &script]).wall);
        let m = detect(&[], &[]);
        det.push(m.wall);
        det_rss.push(m.rss_mib);
        one.push(detect(&["--threads", "1"], &[]).wall);
        radius.push(detect(&["--min-radius", "4"], &[]).wall);
        let z = detect(&["--zones", &zones_out], &[]);
        zones.push(z.wall);
        zones_rss.push(z.rss_mib);
        if !baseline.is_empty() {
            let b = timed(&[
                &baseline, "detect", "--dsm", &dsm_s, "--dtm", &dtm_s, "--out", &out, "-q",
            ]);
            base.push(b.wall);
            base_rss.push(b.rss_mib);
        }
    }
    // Without the direct GeoTIFF reader: what `tiff`/`blocks` buy on this input.
    let rasterio = detect(&[], &[("LANDING_SITES_DIRECT_READ", "0")]);
    let summary = s(&dir.join("summary.json"));
    detect(&["--summary", &summary], &[]);
    let big_out = s(&dir.join("zones-16x.tif"));
    let (big_dsm, big_dtm) = (s(&big.0), s(&big.1));
    let on_mosaic = |extra: &[&str]| {
        let mut cmd = vec![
            bin, "detect", "--dsm", &big_dsm, "--dtm", &big_dtm, "--out", &big_out, "-q",
        ];
        cmd.extend_from_slice(extra);
        timed(&cmd)
    };
    let bigm = on_mosaic(&[]);
    // The same mosaic with --zones: memory flat with 16× the zones and seams?
    let big_zones = s(&dir.join("zones-16x.gpkg"));
    let bigz = on_mosaic(&["--zones", &big_zones]);
    let _ = std::fs::remove_file(&slope);

    let (g, d, t, t1) = (median(gd), median(dec), median(det.clone()), median(one));
    let rss = det_rss.iter().cloned().fold(0.0, f64::max);
    println!(
        "| measure ({size}×{size} = {mpx:.1} Mpx, {runs} alternating runs, medians) | value |"
    );
    println!("|---|---|");
    println!("| `gdaldem slope -compute_edges` on the DSM | {g:.2} s |");
    println!("| GDAL decoding DSM and DTM (`gdalinfo -checksum`, one process each, in parallel) | {d:.2} s |");
    println!(
        "| `detect` (default settings, 2 threads) | {t:.2} s ({:.1} Mpx/s) |",
        mpx / t
    );
    println!("| ratio detect / gdaldem | **{:.2}** |", t / g);
    println!("| ratio detect / decode of both inputs | {:.2} |", t / d);
    println!(
        "| `detect --threads 1` | {t1:.2} s; speed-up of 2 threads **{:.2}×** |",
        t1 / t
    );
    println!(
        "| `detect` reading through GDAL's RasterIO (`LANDING_SITES_DIRECT_READ=0`, one run) | {:.2} s, {:.0} MiB |",
        rasterio.wall, rasterio.rss_mib
    );
    println!("| peak RSS of detect, {mpx:.0} Mpx | **{rss:.0} MiB** |");
    let (r, z) = (median(radius), median(zones));
    let zrss = zones_rss.iter().cloned().fold(0.0, f64::max);
    println!(
        "| `detect --min-radius 4` | {r:.2} s, **{:.2}×** detect |",
        r / t
    );
    println!(
        "| `detect --zones` | {z:.2} s, **{:.2}×** detect, peak RSS {zrss:.0} MiB |",
        z / t
    );
    if !base.is_empty() {
        let b = median(base);
        let brss = base_rss.iter().cloned().fold(0.0, f64::max);
        println!("| baseline `{baseline} detect` | {b:.2} s, {brss:.0} MiB; this build / baseline **{:.2}** (time), {:.2} (RSS) |", t / b, rss / brss);
    }
    println!("| peak RSS of detect, {:.0} Mpx (4×4 VRT mosaic of the same pair) | **{:.0} MiB** ({:+.0} %), {:.1} s ({:.1} Mpx/s) |", 16.0 * mpx, bigm.rss_mib, 100.0 * (bigm.rss_mib / rss - 1.0), bigm.wall, 16.0 * mpx / bigm.wall);
    println!("| peak RSS of detect --zones, {:.0} Mpx (the same mosaic) | **{:.0} MiB** ({:+.0} % of the {mpx:.0} Mpx run), {:.1} s ({:.1} Mpx/s) |", 16.0 * mpx, bigz.rss_mib, 100.0 * (bigz.rss_mib / zrss - 1.0), bigz.wall, 16.0 * mpx / bigz.wall);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    println!();
    println!("per pass (one run with --summary): pass 1 (decode, slope, labelling, scratch) {:.2} s, stitch {:.4} s, pass 2 (relabel, classify, write) {:.2} s, COG (copy, overviews) {:.2} s; scratch {:.2} bytes/pixel",
        j["seconds"]["pass1"].as_f64().unwrap(), j["seconds"]["stitch"].as_f64().unwrap(), j["seconds"]["pass2"].as_f64().unwrap(), j["seconds"]["cog"].as_f64().unwrap(),
        j["scratch_bytes"].as_f64().unwrap() / (size * size) as f64);
    println!("all times in seconds of wall clock; England at 1 m (1.3e11 px) at {:.1} Mpx/s: {:.1} h on this machine", mpx / t, 1.3e11 / (mpx / t * 1e6) / 3600.0);
    println!(
        "with --zones at {:.1} Mpx/s: {:.1} h (at the mosaic's {:.1} Mpx/s: {:.1} h)",
        mpx / z,
        1.3e11 / (mpx / z * 1e6) / 3600.0,
        16.0 * mpx / bigz.wall,
        1.3e11 / (16.0 * mpx / bigz.wall * 1e6) / 3600.0
    );
}

/// A 4×4 mosaic of the same pair: 16 wrapper VRTs, each shifted, behind one VRT per model.
fn mosaic_16x(scene: &Path, size: usize) -> (PathBuf, PathBuf) {
    let dir = scene.join("mosaic16");
    std::fs::create_dir_all(&dir).unwrap();
    let mut out = vec![];
    for m in ["dsm", "dtm"] {
        let src = scene.join(format!("{m}.tif"));
        let ds = gdal::Dataset::open(&src).unwrap();
        let gt = ds.geo_transform().unwrap();
        let mut parts = vec![];
        for i in 0..4 {
            for j in 0..4 {
                let (x0, y0) = (
                    gt[0] + (i * size) as f64 * gt[1],
                    gt[3] + (j * size) as f64 * gt[5],
                );
                let (x1, y1) = (x0 + size as f64 * gt[1], y0 + size as f64 * gt[5]);
                let part = dir.join(format!("{m}_{i}_{j}.vrt"));
                let b = |v: f64| v.to_string();
                sh(
                    "gdal_translate",
                    &[
                        "-q",
                        "-of",
                        "VRT",
                        "-a_ullr",
                        &b(x0),
                        &b(y0),
                        &b(x1),
                        &b(y1),
                        src.to_str().unwrap(),
                        part.to_str().unwrap(),
                    ],
                );
                parts.push(part.to_str().unwrap().to_string());
            }
        }
        let vrt = dir.join(format!("{m}.vrt"));
        let mut args = vec!["-q".to_string(), vrt.to_str().unwrap().to_string()];
        args.extend(parts);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        sh("gdalbuildvrt", &args);
        out.push(vrt);
    }
    (out[0].clone(), out[1].clone())
}
