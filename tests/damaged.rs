//! Damaged inputs and careless output paths, end to end: a bad tile in a folder is refused
//! (exit 2) unless accepted, no output flag can overwrite an input or another output, special
//! files stay special, symlinks are written through, `--summary -` prints the JSON, absurd
//! thread counts answer at once, a full disk is named in the error (detect, the cluster steps,
//! synth) with nothing half written left, and what a killed run left
//! is swept by the next one.

mod common;

use std::path::{Path, PathBuf};

use common::{athens, listing, refused_with as refused, run, run_ok};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The Athens DSM and DTM cut into 2 × 2 tiles each, in folders `dsm/` and `dtm/`.
fn tiled(dir: &Path) -> (PathBuf, PathBuf) {
    let (dsm, dem) = athens();
    let mut out = Vec::new();
    for (src, name) in [(&dsm, "dsm"), (&dem, "dtm")] {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        for (i, (x, y)) in [(0, 0), (200, 0), (0, 200), (200, 200)].iter().enumerate() {
            common::sh(
                "gdal_translate",
                &[
                    "-q",
                    "-srcwin",
                    &x.to_string(),
                    &y.to_string(),
                    "200",
                    "200",
                    s(src),
                    s(&d.join(format!("t{i}.tif"))),
                ],
            );
        }
        out.push(d);
    }
    (out[0].clone(), out[1].clone())
}

#[test]
fn a_bad_tile_in_a_folder_is_refused_naming_it_unless_accepted() {
    let t = tempfile::tempdir().unwrap();
    let (dsm, dtm) = tiled(t.path());
    // A damaged download: the tile is cut to its first 300 bytes.
    let bad = dsm.join("t3.tif");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..300]).unwrap();
    let outs = t.path().join("out");
    std::fs::create_dir(&outs).unwrap();
    let out = outs.join("o.tif");
    let err = refused(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&out),
            "-q",
        ],
        "t3.tif",
    );
    assert!(err.contains("left out of the mosaic"), "{err}");
    assert!(err.contains("--accept skipped-tiles"), "{err}");
    assert!(listing(&outs).is_empty(), "{:?}", listing(&outs));
    let sum = outs.join("s.json");
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "--accept",
        "skipped-tiles",
        "--summary",
        s(&sum),
        "-q",
    ]);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&sum).unwrap()).unwrap();
    assert_eq!(j["dsm"]["files"], 3, "{j}");
    assert!(j["dsm"]["skipped"][0]["file"]
        .as_str()
        .unwrap()
        .ends_with("t3.tif"));
    assert_eq!(j["accepted"][0]["check"], "skipped-tiles");
}

#[test]
fn no_output_can_overwrite_an_input_or_another_output() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    // Copies of the inputs, so a failure could not hurt the fixtures.
    let (a, b) = (t.path().join("dsm.tif"), t.path().join("dtm.tif"));
    std::fs::copy(&dsm, &a).unwrap();
    std::fs::copy(&dem, &b).unwrap();
    let before = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let out = t.path().join("o.tif");
    let base = ["detect", "--dsm", s(&a), "--dtm", s(&b), "--out", s(&out)];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter()
            .chain(extra)
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
    };
    let dotted = format!("{}/./o.tif", t.path().display());
    let link = t.path().join("link-to-dsm.tif");
    std::os::unix::fs::symlink(&a, &link).unwrap();
    for (extra, needle) in [
        (vec!["--summary", s(&a)], "would overwrite the input"),
        (vec!["--zones", s(&b)], "would overwrite the input"),
        (vec!["--preview", s(&link)], "would overwrite the input"),
        (vec!["--summary", &dotted], "are the same file"),
    ] {
        let args = with(&extra);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        refused(&args, needle);
    }
    // --out inside the DSM's folder would be read as a tile next time.
    let (tdsm, tdtm) = tiled(&t.path().join("tiles"));
    refused(
        &[
            "detect",
            "--dsm",
            s(&tdsm),
            "--dtm",
            s(&tdtm),
            "--out",
            s(&tdsm.join("zones.tif")),
        ],
        "inside the input folder",
    );
    // A mosaic member given through a VRT is an input too.
    let vrt = t.path().join("m.vrt");
    common::sh("gdalbuildvrt", &["-q", s(&vrt), s(&a)]);
    refused(
        &["detect", "--dsm", s(&vrt), "--dtm", s(&b), "--out", s(&a)],
        "would overwrite the input",
    );
    assert_eq!(
        (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap()),
        before
    );
}

#[test]
fn special_files_stay_special_symlinks_are_written_through_and_dash_is_stdout() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o.tif");
    let err = refused(
        &[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
            "--summary",
            "/dev/null",
        ],
        "not a regular file",
    );
    assert!(err.contains("--summary -"), "{err}");
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::metadata("/dev/null")
        .unwrap()
        .file_type()
        .is_char_device());
    // `--summary -`: the JSON on standard output, nothing else there.
    let o = run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
        "--summary",
        "-",
        "-q",
    ]);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["tool"], "landing-sites");
    assert!(!t.path().join("-").exists());
    // A symlinked output: the file it points to is replaced, the link stays a link.
    let real = t.path().join("real.tif");
    std::fs::write(&real, "old").unwrap();
    let link = t.path().join("published.tif");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    run_ok(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--out",
        s(&link),
        "-q",
    ]);
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert!(std::fs::metadata(&real).unwrap().len() > 1000);
}

#[test]
fn absurd_thread_counts_answer_at_once() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o.tif");
    for n in ["3000", "0", "18446744073709551615"] {
        let o = run(&[
            "detect",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
            "--threads",
            n,
        ]);
        assert_eq!(o.status.code(), Some(2), "--threads {n}");
    }
    assert!(listing(t.path()).is_empty());
}

/// Unmounts the tmpfs at its path when dropped (also when the test fails).
struct Unmount(PathBuf);

impl Drop for Unmount {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_named_in_the_error_and_leaves_nothing() {
    // GDAL says a full disk as "Write error at scanline 0": the error adds which disk and how
    // much room it has. A 200 KiB tmpfs holds less than the Athens run's class raster. (Mounting
    // needs root, as CI has: `.ci/run` installs GDAL with apt-get.)
    let dir = tempfile::tempdir().unwrap();
    let disk = dir.path().join("disk");
    std::fs::create_dir(&disk).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=200k", "tmpfs", s(&disk)])
        .status()
        .is_ok_and(|st| st.success());
    if !mounted {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    }
    let _unmount = Unmount(disk.clone());
    let (dsm, dtm) = athens();
    let out = disk.join("o.tif");
    let o = run(&[
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "-q",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("— the disk holding {} has ", disk.display()))
            && err.contains("KiB free: make room"),
        "{err}"
    );
    assert!(listing(&disk).is_empty(), "left {:?}", listing(&disk));
    // The cluster's steps with their state and output on that disk: the first that fails says
    // the same (which one depends on what fits).
    let st = disk.join("state");
    let c = disk.join("c.tif");
    let steps: [&[&str]; 5] = [
        &[
            "plan",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--state",
            s(&st),
            "--shards",
            "1",
            "-q",
        ],
        &["pass1", "--state", s(&st), "--shard", "0", "-q"],
        &["stitch", "--state", s(&st)],
        &["classify", "--state", s(&st), "--shard", "0", "-q"],
        &["publish", "--state", s(&st), "--out", s(&c), "-q"],
    ];
    let failed = steps.iter().find_map(|a| {
        let o = run(a);
        (!o.status.success()).then(|| (a[0], o))
    });
    let (step, o) = failed.expect("a step fails on a 200 KiB disk");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{step}: {err}");
    assert!(err.contains("KiB free: make room"), "{step}: {err}");
    // And the step left nothing half written (a failed classify left its strip's part file,
    // which kept the disk full).
    let mut left = Vec::new();
    let mut dirs = vec![disk.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if s(&p).contains(".part.") {
                left.push(p);
            }
        }
    }
    assert!(left.is_empty(), "{step} left {left:?}");
    // `synth` too: named, and the half-written scene removed with the folder it made.
    let _ = std::fs::remove_dir_all(&st);
    let scene = disk.join("scene");
    let o = run(&[
        "synth",
        "--out",
        s(&scene),
        "--size",
        "400",
        "400",
        "--tiles",
        "2",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("KiB free: make room"), "{err}");
    assert!(!scene.exists(), "left {:?}", listing(&scene));
}

#[test]
fn what_a_killed_run_left_is_swept_by_the_next_run() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o.tif");
    // A killed run's work directory (its lock file unheld) and a staged file of a dead process.
    let dead = t.path().join(".o.tif.landing-sites-Xyz123");
    std::fs::create_dir(&dead).unwrap();
    std::fs::write(dead.join("lock"), "").unwrap();
    std::fs::write(dead.join("classes.tif"), vec![0u8; 4096]).unwrap();
    let staged = t.path().join(".landing-sites-4294967295-abcd.tmp");
    std::fs::write(&staged, "partial").unwrap();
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
    assert_eq!(
        listing(t.path()),
        vec!["o.tif".to_string(), "o.tif.aux.xml".to_string()]
    );
}

#[test]
fn a_file_declaring_huge_blocks_is_refused_promptly() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let tiled = t.path().join("tiled.tif");
    common::sh(
        "gdal_translate",
        &[
            "-q",
            "-co",
            "TILED=YES",
            "-co",
            "COMPRESS=DEFLATE",
            s(&dsm),
            s(&tiled),
        ],
    );
    // Patch TileWidth and TileLength (classic TIFF, SHORT or LONG) to 32768.
    let mut b = std::fs::read(&tiled).unwrap();
    let ifd = u32::from_le_bytes(b[4..8].try_into().unwrap()) as usize;
    let n = u16::from_le_bytes([b[ifd], b[ifd + 1]]) as usize;
    for i in 0..n {
        let e = ifd + 2 + i * 12;
        let tag = u16::from_le_bytes([b[e], b[e + 1]]);
        if tag == 322 || tag == 323 {
            b[e + 8..e + 12].copy_from_slice(&0u32.to_le_bytes());
            b[e + 8..e + 10].copy_from_slice(&32768u16.to_le_bytes());
        }
    }
    let huge = t.path().join("huge.tif");
    std::fs::write(&huge, &b).unwrap();
    let out = t.path().join("o.tif");
    let o = run(&[
        "detect",
        "--dsm",
        s(&huge),
        "--dtm",
        s(&dem),
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_ne!(o.status.code(), Some(0), "{err}");
    assert!(
        o.status.code() == Some(2) && err.contains("too large"),
        "{err}"
    );
    assert!(!out.exists());
}

/// A VRT of `inner` in `n` vertical stripes, each its own source (the same pixels).
fn nested_vrt(path: &Path, inner: &Path, n: usize, w: usize, h: usize, gt: [f64; 6]) {
    let mut x = format!(
        "<VRTDataset rasterXSize=\"{w}\" rasterYSize=\"{h}\">\n  <GeoTransform>{}</GeoTransform>\n  <VRTRasterBand dataType=\"Float32\" band=\"1\">\n    <NoDataValue>-9999</NoDataValue>\n",
        gt.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ")
    );
    for i in 0..n {
        let (x0, x1) = (i * w / n, (i + 1) * w / n);
        let sw = x1 - x0;
        x += &format!(
            "    <SimpleSource><SourceFilename relativeToVRT=\"0\">{}</SourceFilename><SourceBand>1</SourceBand><SrcRect xOff=\"{x0}\" yOff=\"0\" xSize=\"{sw}\" ySize=\"{h}\"/><DstRect xOff=\"{x0}\" yOff=\"0\" xSize=\"{sw}\" ySize=\"{h}\"/></SimpleSource>\n",
            inner.display()
        );
    }
    x += "  </VRTRasterBand>\n</VRTDataset>\n";
    std::fs::write(path, x).unwrap();
}

#[test]
fn deeply_nested_vrts_are_read_as_gdal_reads_them() {
    let (dsm, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let base = t.path().join("level0.tif");
    common::sh(
        "gdal_translate",
        &[
            "-q",
            "-ot",
            "Float32",
            "-co",
            "TILED=YES",
            "-co",
            "COMPRESS=DEFLATE",
            s(&dsm),
            s(&base),
        ],
    );
    let r = common::read(&base);
    // 5 sources a level, 9 levels: 5⁹ ≈ 2 million source visits if each is opened anew.
    let mut inner = base.clone();
    for level in 1..=9 {
        let p = t.path().join(format!("level{level}.vrt"));
        nested_vrt(&p, &inner, 5, r.w, r.h, r.gt);
        inner = p;
    }
    let (a, b) = (t.path().join("a.tif"), t.path().join("b.tif"));
    run_ok(&[
        "detect",
        "--dsm",
        s(&inner),
        "--dtm",
        s(&dem),
        "--out",
        s(&a),
        "-q",
        "--accept",
        "one-sided-crs",
    ]);
    let o = std::process::Command::new(common::bin())
        .args([
            "detect",
            "--dsm",
            s(&inner),
            "--dtm",
            s(&dem),
            "--out",
            s(&b),
            "-q",
            "--accept",
            "one-sided-crs",
        ])
        .env("LANDING_SITES_DIRECT_READ", "0")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(common::read_u8(&a).2, common::read_u8(&b).2);
}

#[test]
fn a_file_gdal_cannot_read_is_refused_with_a_reason_not_an_empty_message() {
    let (_, dem) = athens();
    let t = tempfile::tempdir().unwrap();
    let junk = t.path().join("dsm.tif");
    std::fs::write(&junk, "not a raster at all").unwrap();
    let out = t.path().join("o.tif");
    let err = refused(
        &[
            "detect",
            "--dsm",
            s(&junk),
            "--dtm",
            s(&dem),
            "--out",
            s(&out),
        ],
        "cannot be opened as a raster",
    );
    assert!(!err.contains("''"), "{err}");
    assert!(
        err.contains("no raster format") || err.contains("not recognized"),
        "{err}"
    );
}

#[test]
fn sigterm_mid_run_stops_cleanly_leaving_the_old_output_and_no_work_folder() {
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("sc");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "3000",
        "2500",
        "--seed",
        "3",
    ]);
    let (dsm, dtm) = (sc.join("dsm.tif"), sc.join("dtm.tif"));
    let out = t.path().join("o.tif");
    let args = [
        "detect",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--out",
        s(&out),
        "--threads",
        "1",
        "--tile-size",
        "256",
        "-q",
    ];
    run_ok(&args);
    let before = std::fs::read(&out).unwrap();
    let mut child = std::process::Command::new(common::bin())
        .args(args)
        .spawn()
        .unwrap();
    // Signal as soon as the run's work folder exists.
    let work_exists = || {
        std::fs::read_dir(t.path()).unwrap().flatten().any(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(".o.tif.landing-sites-")
        })
    };
    while !work_exists() {
        if child.try_wait().unwrap().is_some() {
            panic!("the run ended before it could be signalled");
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    common::sh("kill", &["-TERM", &child.id().to_string()]);
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(128 + 15), "{status:?}");
    assert!(!work_exists(), "{:?}", listing(t.path()));
    assert_eq!(
        std::fs::read(&out).unwrap(),
        before,
        "the old output is intact"
    );
}
