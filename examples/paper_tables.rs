//! Rebuilds the tables of docs/RESULTS.md: precision and recall of the paper's method and of
//! the quadtree comparator on three synthetic scenes and the real UMEP pairs, the quadtree's
//! variance sweep, and time per megapixel.
//!
//! ```sh
//! cargo run --release --example paper_tables [-- --dir target/paper]
//! ```
//! Everything runs through the built `landing-sites` binary (synth, detect, eval); the real
//! pairs' truth is formed here from the bare-ground DEM and the known building and canopy layers.

use std::path::{Path, PathBuf};
use std::process::Command;

use landing_sites::cog::{write_classes, GeoRef};
use landing_sites::synth::{truth_classes, Landscape, SynthParams};

const VARIANCES: [f64; 9] = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0];

struct Scene {
    name: String,
    dsm: PathBuf,
    dtm: PathBuf,
    truth: PathBuf,
    mpx: f64,
    synthetic: bool,
    /// The synthetic scenes' road centre lines (`synth`'s roads.gpkg).
    roads: Option<PathBuf>,
}

#[derive(Clone, Copy, Default)]
struct Score {
    p: f64,
    r: f64,
    f1: f64,
    secs_per_mpx: f64,
    /// Share of missed landing pixels (truth 1, predicted otherwise) within 2 pixels of an object.
    misses_near_objects: f64,
    /// Pixels predicted landing on water (truth 4) and on roads (truth 5).
    on_water: u64,
    on_roads: u64,
}

fn classes(path: &Path) -> (usize, usize, Vec<u8>) {
    let ds = gdal::Dataset::open(path).unwrap();
    let b = ds.rasterband(1).unwrap();
    let (w, h) = b.size();
    (
        w,
        h,
        b.read_as::<u8>((0, 0), (w, h), (w, h), None)
            .unwrap()
            .data()
            .to_vec(),
    )
}

fn misses_near_objects(pred: &Path, truth: &Path) -> f64 {
    let (w, h, p) = classes(pred);
    let (_, _, t) = classes(truth);
    let near = |i: usize| {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        (-2..=2).any(|dy| {
            (-2..=2).any(|dx| {
                let (nx, ny) = (x + dx, y + dy);
                nx >= 0
                    && ny >= 0
                    && nx < w as isize
                    && ny < h as isize
                    && t[ny as usize * w + nx as usize] == 3
            })
        })
    };
    let missed: Vec<usize> = (0..w * h)
        .filter(|&i| t[i] == 1 && p[i] != 1 && p[i] != 0)
        .collect();
    missed.iter().filter(|&&i| near(i)).count() as f64 / missed.len().max(1) as f64
}

fn run(bin: &str, args: &[&str]) -> String {
    let o = Command::new(bin)
        .args(args)
        .output()
        .expect("run landing-sites");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// detect with `extra` options, then eval against the truth.
fn score(bin: &str, sc: &Scene, dir: &Path, tag: &str, extra: &[&str]) -> Score {
    let out = dir.join(format!("{}-{tag}.tif", sc.name));
    let summary = dir.join(format!("{}-{tag}.json", sc.name));
    let mut args = vec![
        "detect",
        "--dsm",
        s(&sc.dsm),
        "--dtm",
        s(&sc.dtm),
        "--out",
        s(&out),
        "-q",
        "--summary",
        s(&summary),
    ];
    // The paper's order unless the row says otherwise: these tables reproduce the paper.
    if !extra.contains(&"--order") {
        args.extend_from_slice(&["--order", "paper"]);
    }
    args.extend_from_slice(extra);
    run(bin, &args);
    let j: serde_json::Value = serde_json::from_str(&run(
        bin,
        &["eval", "--pred", s(&out), "--truth", s(&sc.truth), "--json"],
    ))
    .unwrap();
    let sm: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    let misses_near_objects = misses_near_objects(&out, &sc.truth);
    let (_, _, pred) = classes(&out);
    let (_, _, truth) = classes(&sc.truth);
    let on = |k: u8| {
        pred.iter()
            .zip(&truth)
            .filter(|(p, t)| **p == 1 && **t == k)
            .count() as u64
    };
    let (on_water, on_roads) = (on(4), on(5));
    let _ = std::fs::remove_file(&out);
    Score {
        misses_near_objects,
        on_water,
        on_roads,
        p: j["precision"].as_f64().unwrap(),
        r: j["recall"].as_f64().unwrap(),
        f1: j["f1"].as_f64().unwrap(),
        secs_per_mpx: sm["seconds"]["total"].as_f64().unwrap() / sc.mpx,
    }
}

fn read(path: &Path) -> (Vec<f64>, usize, usize, [f64; 6], String) {
    let ds = gdal::Dataset::open(path).unwrap();
    let b = ds.rasterband(1).unwrap();
    let (w, h) = b.size();
    let nd = b.no_data_value();
    let v = b
        .read_as::<f64>((0, 0), (w, h), (w, h), None)
        .unwrap()
        .data()
        .iter()
        .map(|&x| {
            if Some(x) == nd || nd.is_some_and(|n| (x as f32) == (n as f32)) {
                f64::NAN
            } else {
                x
            }
        })
        .collect();
    (
        v,
        w,
        h,
        ds.geo_transform().unwrap(),
        ds.spatial_ref().unwrap().to_wkt().unwrap(),
    )
}

/// A real UMEP pair: surface = max(DSM, DEM + CDSM); truth from the DEM and the object layers.
fn real_scene(
    dir: &Path,
    name: &str,
    folder: &str,
    dsm: &str,
    dem: &str,
    cdsm: Option<&str>,
) -> Scene {
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(folder);
    let (d, w, h, gt, wkt) = read(&data.join(dsm));
    let (g, _, _, _, _) = read(&data.join(dem));
    let c = cdsm
        .map(|c| read(&data.join(c)).0)
        .unwrap_or_else(|| vec![0.0; w * h]);
    let surface: Vec<f64> = (0..w * h).map(|i| d[i].max(g[i] + c[i].max(0.0))).collect();
    let above: Vec<f64> = (0..w * h).map(|i| surface[i] - g[i]).collect();
    let inside: Vec<bool> = g.iter().map(|v| !v.is_nan()).collect();
    let p = SynthParams {
        width: w,
        height: h,
        res: gt[1].abs(),
        seed: 0,
        landscape: Landscape::Urban,
        max_slope_deg: 10.0,
        min_area_m2: 100.0,
        object_height_m: 0.5,
        truth: true,
    };
    let truth = truth_classes(&g, &above, &inside, &p);
    let sdir = dir.join(name);
    std::fs::create_dir_all(&sdir).unwrap();
    let surface_path = sdir.join("surface.tif");
    let s32: Vec<f32> = surface.iter().map(|&v| v as f32).collect();
    landing_sites::io::write_model(&surface_path, w, h, gt, &wkt, &s32).unwrap();
    let truth_path = sdir.join("truth.tif");
    write_classes(
        &truth_path,
        w,
        h,
        &GeoRef {
            geo_transform: gt,
            srs: Some(wkt),
        },
        &truth,
        &[],
    )
    .unwrap();
    Scene {
        name: name.into(),
        dsm: surface_path,
        dtm: data.join(dem),
        truth: truth_path,
        mpx: (w * h) as f64 / 1e6,
        synthetic: false,
        roads: None,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(
        args.iter()
            .position(|a| a == "--dir")
            .map(|i| args[i + 1].clone())
            .unwrap_or_else(|| "target/paper".into()),
    );
    std::fs::create_dir_all(&dir).unwrap();
    assert!(Command::new("cargo")
        .args(["build", "--release", "--quiet", "--bin", "landing-sites"])
        .status()
        .unwrap()
        .success());
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("landing-sites");
    let bin = s(&bin).to_string();

    let mut scenes = Vec::new();
    for (name, landscape, seed) in [
        ("synthetic-rolling", "rolling", "4"),
        ("synthetic-mountain", "mountain", "5"),
        ("synthetic-urban", "urban", "6"),
    ] {
        let d = dir.join(name);
        run(
            &bin,
            &[
                "synth",
                "--out",
                s(&d),
                "--landscape",
                landscape,
                "--seed",
                seed,
            ],
        );
        scenes.push(Scene {
            name: name.into(),
            dsm: d.join("dsm.tif"),
            dtm: d.join("dtm.tif"),
            truth: d.join("truth.tif"),
            mpx: 3.0,
            synthetic: true,
            roads: Some(d.join("roads.gpkg")),
        });
    }
    scenes.push(real_scene(
        &dir,
        "kronenhuset",
        "umep_goteborg_kronenhuset",
        "DSM_KRbig.tif",
        "DEM_KRbig.tif",
        Some("CDSM_KRbig.tif"),
    ));
    scenes.push(real_scene(
        &dir,
        "gustav-adolfs-torg",
        "umep_gustav_adolfs",
        "DSM_GA.tif",
        "DEM_GA.tif",
        Some("CDSM_GA.tif"),
    ));
    scenes.push(real_scene(
        &dir,
        "geoscience-centre",
        "umep_gvc",
        "DSM_GVC_1m.tif",
        "DEM_GVC_1m.tif",
        Some("CDSM_GVC_1m.tif"),
    ));
    scenes.push(real_scene(
        &dir,
        "athens",
        "umep_athens",
        "DSM.tif",
        "DEM.tif",
        None,
    ));

    // The quadtree's variance sweep, as the paper did: best mean F1 over the synthetic scenes.
    let sweep: Vec<Vec<Score>> = VARIANCES
        .iter()
        .map(|v| {
            scenes
                .iter()
                .map(|sc| {
                    score(
                        &bin,
                        sc,
                        &dir,
                        &format!("qt{v}"),
                        &["--method", "quadtree", "--max-variance", &v.to_string()],
                    )
                })
                .collect()
        })
        .collect();
    let synth_idx: Vec<usize> = (0..scenes.len()).filter(|&i| scenes[i].synthetic).collect();
    let mean_f1 = |row: &Vec<Score>| {
        synth_idx.iter().map(|&i| row[i].f1).sum::<f64>() / synth_idx.len() as f64
    };
    let best = (0..VARIANCES.len())
        .max_by(|&a, &b| mean_f1(&sweep[a]).partial_cmp(&mean_f1(&sweep[b])).unwrap())
        .unwrap();

    println!("### Precision and recall of the landing class (defaults: 10°, 0.5 m, 100 m²)\n");
    println!("| scene | size | paper P | paper R | paper F1 | paper misses ≤ 2 px from an object | strict P | strict R | quadtree P | quadtree R | quadtree F1 |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let mut times = Vec::new();
    for (i, sc) in scenes.iter().enumerate() {
        let paper = score(&bin, sc, &dir, "paper", &[]);
        let strict = score(&bin, sc, &dir, "strict", &["--order", "strict"]);
        let q = sweep[best][i];
        println!(
            "| {} | {:.2} Mpx | **{:.3}** | {:.3} | {:.3} | {:.1} % | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            sc.name, sc.mpx, paper.p, paper.r, paper.f1, 100.0 * paper.misses_near_objects, strict.p, strict.r, q.p, q.r, q.f1
        );
        times.push((sc.name.clone(), sc.mpx, paper.secs_per_mpx, q.secs_per_mpx));
    }
    println!("\n### Water, roads and DSM gaps (synthetic scenes): precision / recall, landing pixels on water / on roads\n");
    println!(
        "| variant | {} |",
        synth_idx
            .iter()
            .map(|&i| scenes[i].name.as_str())
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("|---|{}", "---|".repeat(synth_idx.len()));
    for (name, tag) in [
        ("the paper's fill (`--dsm-gaps ground`)", "fill"),
        ("default (DSM gaps are class 4)", "default"),
        (
            "default, `--exclude roads.gpkg --exclude-buffer 3`",
            "roads",
        ),
    ] {
        print!("| {name} |");
        for &i in &synth_idx {
            let sc = &scenes[i];
            let roads = sc
                .roads
                .as_ref()
                .map(|r| s(r).to_string())
                .unwrap_or_default();
            let extra: Vec<&str> = match tag {
                "fill" => vec!["--dsm-gaps", "ground"],
                "default" => vec![],
                _ => vec!["--exclude", &roads, "--exclude-buffer", "3"],
            };
            let v = score(&bin, sc, &dir, tag, &extra);
            print!(
                " {:.3} / {:.3}; {} / {} px |",
                v.p, v.r, v.on_water, v.on_roads
            );
        }
        println!();
    }
    println!("\nquadtree at --max-variance {} (best mean F1 on the synthetic scenes), --min-block 4 --max-block 64 --merge-tolerance 0.15\n", VARIANCES[best]);
    println!("### The quadtree's variance sweep (F1 / precision per scene)\n");
    print!("| max variance (m²) |");
    for sc in &scenes {
        print!(" {} |", sc.name);
    }
    println!(" mean F1 (synthetic) |");
    println!("|---|{}---|", "---|".repeat(scenes.len()));
    for (k, v) in VARIANCES.iter().enumerate() {
        print!("| {v} |");
        for sc in &sweep[k] {
            print!(" {:.3} / {:.3} |", sc.f1, sc.p);
        }
        println!(" {:.3} |", mean_f1(&sweep[k]));
    }
    println!("\n### Order and footprint: precision / recall of the landing class\n");
    let variants: [(&str, &[&str]); 6] = [
        ("paper order", &[]),
        ("strict order", &["--order", "strict"]),
        ("paper, --min-radius 2", &["--min-radius", "2"]),
        ("paper, --min-radius 4", &["--min-radius", "4"]),
        ("paper, --min-radius 8", &["--min-radius", "8"]),
        (
            "strict, --min-radius 4",
            &["--order", "strict", "--min-radius", "4"],
        ),
    ];
    print!("| variant |");
    for sc in &scenes {
        print!(" {} |", sc.name);
    }
    println!();
    println!("|---|{}", "---|".repeat(scenes.len()));
    for (name, extra) in variants {
        print!("| {name} |");
        for sc in &scenes {
            let v = score(
                &bin,
                sc,
                &dir,
                &format!("v{}", name.replace([' ', ',', '-'], "")),
                extra,
            );
            print!(" {:.3} / {:.3} |", v.p, v.r);
        }
        println!();
    }
    println!("\n### Time per megapixel (whole run: read, compute, COG; 2 threads)\n");
    println!("| scene | size | paper method | quadtree |");
    println!("|---|---|---|---|");
    for (n, mpx, a, b) in times {
        println!("| {n} | {mpx:.2} Mpx | {a:.3} s/Mpx | {b:.3} s/Mpx |");
    }
}
