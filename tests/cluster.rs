//! The run spread over shards — by hand, through a real single-node Slurm on loopback, and
//! reading inputs through /vsicurl/ from a local HTTP server — equals single-machine `detect`.

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{read_u8, run, run_ok, validate_cog};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn scene(dir: &Path) -> PathBuf {
    let sc = dir.join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "1100",
        "800",
        "--tiles",
        "3",
        "--seed",
        "41",
        "--landscape",
        "urban",
    ]);
    sc
}

/// A copy of the folder `from` at `to`, then `edit` (Python with GDAL and numpy as `np`; `{}`
/// in it is the path of the copy) run on it, unless empty.
fn edited_copy(from: &Path, to: &Path, edit: &str) {
    std::fs::create_dir(to).unwrap();
    for f in std::fs::read_dir(from).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, to.join(f.file_name().unwrap())).unwrap();
    }
    if edit.is_empty() {
        return;
    }
    let script = format!(
        "from osgeo import gdal; import numpy as np; {}",
        edit.replace("{}", s(to))
    );
    common::sh("/usr/bin/python3", &["-c", &script]);
}

/// `plan` of `dsm` and `dtm` into `state` in two shards of 100-px tiles, quietly, with `extra`.
fn two_shards<'a>(
    dsm: &'a Path,
    dtm: &'a Path,
    state: &'a Path,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut a = vec![
        "plan",
        "--dsm",
        s(dsm),
        "--dtm",
        s(dtm),
        "--state",
        s(state),
        "--shards",
        "2",
        "--tile-size",
        "100",
        "-q",
    ];
    a.extend_from_slice(extra);
    a
}

fn detect_classes(dsm: &str, dtm: &str, dir: &Path, extra: &[&str]) -> Vec<u8> {
    let out = dir.join("single.tif");
    let mut a = vec!["detect", "--dsm", dsm, "--dtm", dtm, "--out", s(&out), "-q"];
    a.extend_from_slice(extra);
    run_ok(&a);
    let c = read_u8(&out).2;
    std::fs::remove_file(out).unwrap();
    c
}

fn steps_by_hand(state: &Path, shards: usize, out: &Path) {
    for i in 0..shards {
        run_ok(&[
            "pass1",
            "--state",
            s(state),
            "--shard",
            &i.to_string(),
            "-q",
        ]);
    }
    run_ok(&["stitch", "--state", s(state)]);
    for i in 0..shards {
        run_ok(&[
            "classify",
            "--state",
            s(state),
            "--shard",
            &i.to_string(),
            "-q",
        ]);
    }
    run_ok(&["publish", "--state", s(state), "--out", s(out), "-q"]);
}

#[test]
fn shards_by_hand_equal_single_machine_detect() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let (dsm, dtm) = (sc.join("dsm"), sc.join("dtm"));
    for (shards, tile, extra) in [
        (1, "200", vec![]),
        (3, "128", vec!["--order", "paper"]),
        (4, "100", vec!["--connectivity", "4"]),
    ] {
        let want = detect_classes(
            s(&dsm),
            s(&dtm),
            t.path(),
            &[&["--tile-size", tile][..], &extra].concat(),
        );
        let st = t.path().join(format!("state{shards}"));
        let n = shards.to_string();
        let mut a = vec![
            "plan",
            "--dsm",
            s(&dsm),
            "--dtm",
            s(&dtm),
            "--state",
            s(&st),
            "--shards",
            n.as_str(),
            "--tile-size",
            tile,
            "-q",
        ];
        a.extend(extra.iter().copied());
        run_ok(&a);
        let out = t.path().join(format!("out{shards}.tif"));
        steps_by_hand(&st, shards, &out);
        assert_eq!(read_u8(&out).2, want, "{shards} shards");
        validate_cog(&out);
    }
}

#[test]
fn stitch_refuses_a_swapped_pair_one_surface_given_twice_heights_no_terrain_has_and_no_dsm_as_ground(
) {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let (dsm, dtm) = (sc.join("dsm"), sc.join("dtm"));
    // The DSM with a block of an undeclared fill value in one file (detect refuses it too).
    let filled = t.path().join("filled");
    edited_copy(
        &dsm,
        &filled,
        "d = gdal.Open('{}/dsm_1_1.tif', 1); d.GetRasterBand(1).WriteArray(np.full((30, 30), -32767.0, dtype='float32'), 40, 40)",
    );
    // A DSM of nothing but nodata, its gaps taken as ground: a map of the DTM alone.
    let empty = t.path().join("empty");
    edited_copy(
        &dsm,
        &empty,
        "import glob; [(lambda d: d.GetRasterBand(1).Fill(-9999.0))(gdal.Open(f, 1)) for f in glob.glob('{}/*.tif')]",
    );
    for (k, (a, b), needle) in [
        (0, (&dtm, &dsm), "look swapped"),
        (1, (&dsm, &dsm), "one surface given twice"),
        (2, (&filled, &dtm), "900 pixels of the DSM and 0 of the DTM"),
        (
            3,
            (&empty, &dtm),
            "the DSM has no valid pixel where the DTM has one",
        ),
    ] {
        let st = t.path().join(format!("state{k}"));
        let gaps: &[&str] = if k == 3 {
            &["--dsm-gaps", "ground"]
        } else {
            &[]
        };
        run_ok(&two_shards(a, b, &st, gaps));
        for i in ["0", "1"] {
            run_ok(&["pass1", "--state", s(&st), "--shard", i, "-q"]);
        }
        let err = common::refused_with(&["stitch", "--state", s(&st)], needle);
        // (No --accept anywhere takes heights no terrain has, or a DSM of nothing.)
        assert_eq!(err.contains("plan --accept"), k < 2, "{err}");
        assert!(
            !st.join("seams.bin").exists(),
            "nothing for classify to go on with"
        );
    }
    // One surface given twice, accepted at plan: the stitch goes on, warns, and the published
    // summary records what was accepted.
    let st = t.path().join("accepted");
    let summary = t.path().join("summary.json");
    let extra = ["--accept", "identical-models", "--summary", s(&summary)];
    run_ok(&two_shards(&dsm, &dsm, &st, &extra));
    let out = t.path().join("accepted.tif");
    for i in ["0", "1"] {
        run_ok(&["pass1", "--state", s(&st), "--shard", i, "-q"]);
    }
    let stitched = run_ok(&["stitch", "--state", s(&st)]);
    let said = String::from_utf8_lossy(&stitched.stderr);
    assert!(
        said.contains("warning: accepted: ") && said.contains("one surface given twice"),
        "{said}"
    );
    for i in ["0", "1"] {
        run_ok(&["classify", "--state", s(&st), "--shard", i, "-q"]);
    }
    run_ok(&["publish", "--state", s(&st), "--out", s(&out), "-q"]);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    let accepted = j["accepted"]
        .as_array()
        .expect("the summary lists what was accepted");
    assert_eq!(accepted.len(), 1, "{accepted:?}");
    assert_eq!(accepted[0]["check"], "identical-models");
    assert!(accepted[0]["finding"]
        .as_str()
        .unwrap()
        .contains("one surface given twice"));
}

#[test]
fn plan_refuses_what_detect_refuses_of_the_files_unless_accepted() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let (dsm, dtm) = (sc.join("dsm"), sc.join("dtm"));
    // A folder holding both models' tiles (a DSM partly replaced by the DTM: objects gone,
    // roofs landing), and a DTM that declares no CRS where the DSM does.
    let both = t.path().join("both");
    edited_copy(&dsm, &both, "");
    for f in std::fs::read_dir(&dtm).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, both.join(f.file_name().unwrap())).unwrap();
    }
    let no_crs = t.path().join("no_crs");
    edited_copy(
        &dtm,
        &no_crs,
        "import glob\nfor f in glob.glob('{}/*.tif'):\n    d = gdal.Open(f, 1); d.SetSpatialRef(None); d = None",
    );
    let cases = [
        ((&both, &dtm), "overlapping-tiles", "overlap"),
        ((&dsm, &no_crs), "one-sided-crs", "CRS"),
    ];
    for (k, &((a, b), check, needle)) in cases.iter().enumerate() {
        let st = t.path().join(format!("state{k}"));
        let refused = two_shards(a, b, &st, &[]);
        let err = common::refused_with(&refused, needle);
        assert!(err.contains(&format!("--accept {check}")), "{err}");
        assert!(
            !st.exists(),
            "a refused plan leaves nothing of the folder it made"
        );
        // The same as detect says.
        let detect = run(&[
            "detect",
            "--dsm",
            s(a),
            "--dtm",
            s(b),
            "--out",
            s(&t.path().join("d.tif")),
            "-q",
        ]);
        assert_eq!(detect.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&detect.stderr).contains(&format!("--accept {check}")));
        // Accepted: planned, and the plan carries the finding for publish's summary.
        run_ok(&two_shards(a, b, &st, &["--accept", check]));
        let p: serde_json::Value =
            serde_json::from_slice(&std::fs::read(st.join("plan.json")).unwrap()).unwrap();
        assert_eq!(p["accepted"][0]["check"], check, "{p}");
        assert!(p["accepted"][0]["finding"]
            .as_str()
            .unwrap()
            .contains(needle));
        // Planned again on the other case's inputs, refused: the plan before stays whole (the
        // mosaics it names are not rebuilt under it from other files).
        let listed = common::listing(&st);
        let vrts: Vec<(String, Vec<u8>)> = [&p["dsm"], &p["dtm"]]
            .iter()
            .filter_map(|v| v.as_str())
            .filter(|v| v.ends_with(".vrt"))
            .map(|v| (v.to_string(), std::fs::read(v).unwrap()))
            .collect();
        assert!(!vrts.is_empty(), "{p}");
        let ((oa, ob), _, other_needle) = cases[1 - k];
        common::refused_with(&two_shards(oa, ob, &st, &[]), other_needle);
        assert_eq!(common::listing(&st), listed);
        for (path, bytes) in &vrts {
            assert_eq!(&std::fs::read(path).unwrap(), bytes, "{path}");
        }
    }
    // And warns of what detect warns of: a DSM named like a terrain model.
    let named = t.path().join("DTM_1_1.tif");
    std::fs::copy(dsm.join("dsm_1_1.tif"), &named).unwrap();
    let st = t.path().join("named");
    let o = run_ok(&[
        "plan",
        "--dsm",
        s(&named),
        "--dtm",
        s(&dtm.join("dtm_1_1.tif")),
        "--state",
        s(&st),
        "--shards",
        "1",
        "--tile-size",
        "100",
    ]);
    let said = String::from_utf8_lossy(&o.stderr);
    assert!(said.contains("named like a terrain model"), "{said}");
}

#[test]
fn the_cluster_steps_warn_of_a_dsm_with_no_valid_pixel_or_no_ground_as_detect_does() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let dtm = sc.join("dtm");
    // A DSM all nodata (publish's warning: it needs the map's counts), and one standing 45 m
    // above its DTM, as on another vertical datum (the stitch's, repeated by publish).
    let empty = t.path().join("empty");
    edited_copy(
        &sc.join("dsm"),
        &empty,
        "import glob; [(lambda d: d.GetRasterBand(1).Fill(-9999.0))(gdal.Open(f, 1)) for f in glob.glob('{}/*.tif')]",
    );
    let raised = t.path().join("raised");
    edited_copy(
        &sc.join("dsm"),
        &raised,
        "import glob; [(lambda b, a: b.WriteArray(np.where(a == -9999.0, a, a + 45.0)))(d.GetRasterBand(1), d.GetRasterBand(1).ReadAsArray()) for d in [gdal.Open(f, 1) for f in glob.glob('{}/*.tif')]]",
    );
    for (k, (dsm, needle)) in [
        (&empty, "the DSM has no valid pixel where the DTM has one"),
        (&raised, "have the DSM near the DTM"),
    ]
    .into_iter()
    .enumerate()
    {
        let warning = |o: &std::process::Output| -> Vec<String> {
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .filter(|l| l.starts_with("warning: "))
                .map(str::to_string)
                .collect()
        };
        let single = t.path().join(format!("single{k}.tif"));
        let detected = run_ok(&[
            "detect",
            "--dsm",
            s(dsm),
            "--dtm",
            s(&dtm),
            "--out",
            s(&single),
        ]);
        let want = warning(&detected);
        assert!(want.len() == 1 && want[0].contains(needle), "{want:?}");
        let st = t.path().join(format!("state{k}"));
        let summary = t.path().join(format!("summary{k}.json"));
        run_ok(&two_shards(dsm, &dtm, &st, &["--summary", s(&summary)]));
        for i in ["0", "1"] {
            run_ok(&["pass1", "--state", s(&st), "--shard", i, "-q"]);
        }
        let stitched = warning(&run_ok(&["stitch", "--state", s(&st)]));
        assert_eq!(stitched, if k == 0 { vec![] } else { want.clone() });
        for i in ["0", "1"] {
            run_ok(&["classify", "--state", s(&st), "--shard", i, "-q"]);
        }
        let out = t.path().join(format!("out{k}.tif"));
        let published = run_ok(&["publish", "--state", s(&st), "--out", s(&out)]);
        assert_eq!(warning(&published), want);
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
        assert!(j["warnings"].to_string().contains(needle), "{j}");
        assert_eq!(read_u8(&out).2, read_u8(&single).2);
    }
}

#[test]
fn the_cluster_steps_warn_of_a_dsm_under_the_ground_as_detect_does() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let dtm = sc.join("dtm");
    // The DSM with a 30 × 30 block 12 m under its DTM in one file (an undeclared fill, say).
    let sunk = t.path().join("sunk");
    let edit = format!(
        "g = gdal.Open('{}'); t = g.GetRasterBand(1).ReadAsArray(40, 40, 30, 30); d = gdal.Open('{{}}/dsm_1_1.tif', 1); d.GetRasterBand(1).WriteArray(t - 12.0, 40, 40)",
        s(&dtm.join("dtm_1_1.tif"))
    );
    edited_copy(&sc.join("dsm"), &sunk, &edit);
    let detected = run_ok(&[
        "detect",
        "--dsm",
        s(&sunk),
        "--dtm",
        s(&dtm),
        "--out",
        s(&t.path().join("single.tif")),
        "--tile-size",
        "100",
    ]);
    let warning = |o: &std::process::Output| -> Vec<String> {
        String::from_utf8_lossy(&o.stderr)
            .lines()
            .filter(|l| l.contains("below the DTM"))
            .map(str::to_string)
            .collect()
    };
    let want = warning(&detected);
    assert_eq!(want.len(), 1, "{want:?}");
    assert!(want[0].contains("900 pixels"), "{}", want[0]);
    let st = t.path().join("state");
    let summary = t.path().join("summary.json");
    run_ok(&two_shards(&sunk, &dtm, &st, &["--summary", s(&summary)]));
    for i in ["0", "1"] {
        run_ok(&["pass1", "--state", s(&st), "--shard", i, "-q"]);
    }
    assert_eq!(warning(&run_ok(&["stitch", "--state", s(&st)])), want);
    for i in ["0", "1"] {
        run_ok(&["classify", "--state", s(&st), "--shard", i, "-q"]);
    }
    let out = t.path().join("out.tif");
    let published = run_ok(&["publish", "--state", s(&st), "--out", s(&out)]);
    assert_eq!(warning(&published), want);
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    let listed: Vec<String> = j["warnings"]
        .as_array()
        .expect("the summary lists the warnings")
        .iter()
        .map(|w| format!("warning: {}", w.as_str().unwrap()))
        .collect();
    assert_eq!(listed, want);
    // The two maps are the same.
    assert_eq!(read_u8(&out).2, read_u8(&t.path().join("single.tif")).2);
    // A new plan voids the stitch's warnings with its results: publish has nothing to go on.
    run_ok(&[
        "plan",
        "--dsm",
        s(&sc.join("dsm")),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st),
        "--shards",
        "2",
        "--tile-size",
        "100",
        "-q",
    ]);
    assert!(!st.join("warnings.json").exists());
}

#[test]
fn a_failed_shard_is_rerun_alone() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let (dsm, dtm) = (sc.join("dsm"), sc.join("dtm"));
    let st = t.path().join("state");
    run_ok(&[
        "plan",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st),
        "--shards",
        "4",
        "--tile-size",
        "128",
        "-q",
    ]);
    for i in [0, 1, 3] {
        run_ok(&["pass1", "--state", s(&st), "--shard", &i.to_string(), "-q"]);
    }
    // Shard 2 never ran: the stitch refuses and names it.
    let o = run(&["stitch", "--state", s(&st)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("rerun pass1 for shards {2}"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = run_ok(&["pass1", "--state", s(&st), "--shard", "2"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("already done"));
    // Rerunning a finished shard recomputes nothing; a shard killed half-way (two of its tile
    // files missing, one torn) recomputes just those.
    let o = run_ok(&["pass1", "--state", s(&st), "--shard", "1"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("0 tiles computed"));
    let mut shard3: Vec<PathBuf> = std::fs::read_dir(st.join("tiles"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    shard3.sort();
    let last = &shard3[shard3.len() - 3..];
    std::fs::remove_file(&last[0]).unwrap();
    std::fs::remove_file(&last[1]).unwrap();
    std::fs::write(&last[2], b"torn").unwrap();
    let o = run_ok(&["pass1", "--state", s(&st), "--shard", "3"]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("shard 3: 3 tiles computed"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Scripts without --out: publish writes where the plan says, by default DIR/landing-zones.tif.
    let o = run_ok(&["slurm", "--state", s(&st)]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("landing-zones.tif"));
    assert!(st.join("slurm/classify.sbatch").exists());
    let out = t.path().join("out.tif");
    run_ok(&["stitch", "--state", s(&st)]);
    for i in 0..4 {
        run_ok(&[
            "classify",
            "--state",
            s(&st),
            "--shard",
            &i.to_string(),
            "-q",
        ]);
    }
    run_ok(&["publish", "--state", s(&st), "--out", s(&out), "-q"]);
    assert_eq!(
        read_u8(&out).2,
        detect_classes(s(&dsm), s(&dtm), t.path(), &["--tile-size", "128"])
    );
    let o = run(&["classify", "--state", s(&st), "--shard", "4"]);
    assert_eq!(o.status.code(), Some(2));
    // A tile lost after the stitch: the next stitch refuses, and leaves classify and publish
    // nothing of the one before to go on with.
    std::fs::remove_file(&last[0]).unwrap();
    assert_eq!(run(&["stitch", "--state", s(&st)]).status.code(), Some(1));
    common::refused_with(
        &["classify", "--state", s(&st), "--shard", "0"],
        "no stitch result",
    );
    assert!(!st.join("zones.json").exists() && !st.join("findings.json").exists());
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A single-node Slurm started by this test, stopped (by pid) when dropped.
struct Slurm {
    dir: PathBuf,
}

impl Slurm {
    fn start(dir: &Path) -> Slurm {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/slurm/start.sh");
        let o = Command::new("bash")
            .args([s(&script), s(dir), &free_port().to_string(), &free_port().to_string()])
            .output()
            .expect("run tests/slurm/start.sh (needs slurmctld, slurmd, munge: scripts/deps.sh installs them)");
        assert!(
            o.status.success(),
            "slurm did not start: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        Slurm {
            dir: dir.to_path_buf(),
        }
    }
    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }
    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.conf());
        c
    }
    fn out(&self, program: &str, args: &[&str]) -> String {
        let o = self.cmd(program).args(args).output().unwrap();
        assert!(
            o.status.success(),
            "{program} {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    }
    /// Waits (bounded) until none of `ids` is queued or running.
    fn wait(&self, ids: &[String]) {
        let start = Instant::now();
        loop {
            let q = self.out("squeue", &["-h", "-o", "%i", "-j", &ids.join(",")]);
            if q.is_empty() {
                return;
            }
            assert!(
                start.elapsed() < Duration::from_secs(180),
                "jobs still queued after 180 s: {q}"
            );
            std::thread::sleep(Duration::from_millis(300));
        }
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        for name in ["slurmd", "slurmctld", "munged"] {
            if let Ok(pid) = std::fs::read_to_string(self.dir.join(format!("{name}.pid"))) {
                let pid = pid.trim();
                let _ = Command::new("kill").arg(pid).status();
                // Dead daemons can linger as zombies here: judge by process state.
                for _ in 0..50 {
                    let st =
                        std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
                    if st.is_empty()
                        || st
                            .lines()
                            .any(|l| l.starts_with("State:") && l.contains('Z'))
                    {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
                let _ = Command::new("kill")
                    .args(["-9", pid])
                    .stderr(Stdio::null())
                    .status();
            }
        }
    }
}

#[test]
fn a_four_shard_run_through_a_real_slurm_equals_detect_and_survives_a_killed_task() {
    let t = tempfile::tempdir().unwrap();
    let slurm = Slurm::start(&t.path().join("slurm"));
    let sc = scene(t.path());
    let (dsm, dtm) = (sc.join("dsm.vrt"), sc.join("dtm.vrt"));
    let want = detect_classes(s(&dsm), s(&dtm), t.path(), &["--tile-size", "128"]);
    let st = t.path().join("state");
    run_ok(&[
        "plan",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st),
        "--shards",
        "4",
        "--tile-size",
        "128",
        "-q",
    ]);
    let out = t.path().join("national.tif");

    // The whole chain, submitted with afterok dependencies.
    let o = slurm
        .cmd(s(&common::bin()))
        .args([
            "slurm",
            "--state",
            s(&st),
            "--out",
            s(&out),
            "--partition",
            "test",
            "--submit",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ids: Vec<String> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| l.split_whitespace().nth(1).unwrap().to_string())
        .collect();
    assert_eq!(ids.len(), 4);
    slurm.wait(&ids);
    assert_eq!(read_u8(&out).2, want, "Slurm run equals detect");
    validate_cog(&out);
    let script = std::fs::read_to_string(st.join("slurm/pass1.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-3") && script.contains("--partition=test"));

    // Again from scratch, with one array task killed: the chain stops, the shard is rerun alone.
    std::fs::remove_dir_all(st.join("tiles")).unwrap();
    std::fs::remove_file(&out).unwrap();
    let sb = |args: &[&str]| slurm.out("sbatch", args);
    let pass1 = sb(&["--parsable", "--hold", s(&st.join("slurm/pass1.sbatch"))]);
    for i in [0, 2, 3] {
        slurm.out("scontrol", &["release", &format!("{pass1}_{i}")]);
    }
    slurm.out("scancel", &[&format!("{pass1}_1")]);
    slurm.wait(std::slice::from_ref(&pass1));
    let o = slurm
        .cmd("sbatch")
        .args(["--wait", s(&st.join("slurm/stitch.sbatch"))])
        .output()
        .unwrap();
    assert!(
        !o.status.success(),
        "the stitch must fail while shard 1 is missing"
    );
    let log = std::fs::read_to_string(st.join("slurm/logs/stitch.log")).unwrap_or_default();
    assert!(log.contains("rerun pass1 for shards {1}"), "{log}");
    // Rerun shard 1 alone, then the rest of the chain.
    sb(&["--wait", "--array=1", s(&st.join("slurm/pass1.sbatch"))]);
    for step in ["stitch", "classify", "publish"] {
        sb(&["--wait", s(&st.join(format!("slurm/{step}.sbatch")))]);
    }
    assert_eq!(
        read_u8(&out).2,
        want,
        "after rerunning the killed shard alone"
    );
}

/// A static HTTP server with Range support on 127.0.0.1 (tests/http/range_server.py), stopped
/// when dropped.
struct Http(Child, u16);

impl Drop for Http {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(dir: &Path) -> Http {
    let port = free_port();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/http/range_server.py");
    let child = Command::new("/usr/bin/python3")
        .args([s(&script), &port.to_string(), s(dir)])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "http server did not start"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    Http(child, port)
}

#[test]
fn inputs_read_through_vsicurl_from_a_local_server_give_the_same_output() {
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "600",
        "500",
        "--seed",
        "42",
    ]);
    let http = serve(&sc);
    let url = |f: &str| format!("/vsicurl/http://127.0.0.1:{}/{f}", http.1);
    let local = detect_classes(
        s(&sc.join("dsm.tif")),
        s(&sc.join("dtm.tif")),
        t.path(),
        &["--tile-size", "128"],
    );
    let remote = detect_classes(
        &url("dsm.tif"),
        &url("dtm.tif"),
        t.path(),
        &["--tile-size", "128"],
    );
    assert_eq!(local, remote);
    // The cluster steps too (plan fingerprints the remote files by size and date).
    let st = t.path().join("state");
    run_ok(&[
        "plan",
        "--dsm",
        &url("dsm.tif"),
        "--dtm",
        &url("dtm.tif"),
        "--state",
        s(&st),
        "--shards",
        "2",
        "--tile-size",
        "128",
        "-q",
    ]);
    let out = t.path().join("out.tif");
    steps_by_hand(&st, 2, &out);
    assert_eq!(read_u8(&out).2, local);
}

#[test]
fn slurm_scripts_carry_time_memory_account_and_any_sbatch_option() {
    let (dsm, dem) = common::athens();
    let t = tempfile::tempdir().unwrap();
    let st = t.path().join("state");
    run_ok(&[
        "plan",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dem),
        "--state",
        s(&st),
        "--shards",
        "2",
        "-q",
    ]);
    run_ok(&[
        "slurm",
        "--state",
        s(&st),
        "--time",
        "01:30:00",
        "--mem",
        "2G",
        "--account",
        "geo",
        "--partition",
        "short",
        "--sbatch-arg=--qos=normal",
    ]);
    for step in ["pass1", "stitch", "classify", "publish"] {
        let script = std::fs::read_to_string(st.join(format!("slurm/{step}.sbatch"))).unwrap();
        for line in [
            "#SBATCH --time=01:30:00",
            "#SBATCH --mem=2G",
            "#SBATCH --account=geo",
            "#SBATCH --partition=short",
            "#SBATCH --qos=normal",
        ] {
            assert!(script.contains(line), "{step}: {line} in\n{script}");
        }
    }
    let o = run(&["slurm", "--state", s(&st), "--sbatch-arg", "qos normal"]);
    assert_eq!(o.status.code(), Some(2));
}

/// `plan` takes every detect option that changes the output: exclusion layers (pass 1), the
/// radius filter, zones, preview, summary and COG creation options (publish). The cluster's
/// COG, zones and class counts equal single-machine detect with the same options.
#[test]
fn plan_carries_every_output_option_to_the_steps() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path());
    let (dsm, dtm) = (sc.join("dsm"), sc.join("dtm"));
    let roads = sc.join("roads.gpkg");
    let opts = [
        "--tile-size",
        "128",
        "--min-radius",
        "2",
        "--exclude",
        s(&roads),
        "--exclude-buffer",
        "3",
        "--min-area",
        "40",
    ];
    let single = t.path().join("single");
    std::fs::create_dir_all(&single).unwrap();
    let (sz, sj, so) = (
        single.join("z.gpkg"),
        single.join("s.json"),
        single.join("o.tif"),
    );
    let mut a = vec!["detect", "--dsm", s(&dsm), "--dtm", s(&dtm)];
    a.extend([
        "--out",
        s(&so),
        "--zones",
        s(&sz),
        "--summary",
        s(&sj),
        "-q",
    ]);
    a.extend(opts);
    run_ok(&a);
    let st = t.path().join("state");
    let cl = t.path().join("cluster");
    std::fs::create_dir_all(&cl).unwrap();
    let (cz, cj, cp, co) = (
        cl.join("z.gpkg"),
        cl.join("s.json"),
        cl.join("p.png"),
        cl.join("o.tif"),
    );
    let mut a = vec![
        "plan",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st),
        "--shards",
        "3",
    ];
    a.extend([
        "--zones",
        s(&cz),
        "--summary",
        s(&cj),
        "--preview",
        s(&cp),
        "-q",
    ]);
    a.extend(["-co", "COMPRESS=ZSTD"]);
    a.extend(opts);
    run_ok(&a);
    steps_by_hand(&st, 3, &co);
    assert_eq!(read_u8(&co).2, read_u8(&so).2, "classes");
    validate_cog(&co);
    let ds = gdal::Dataset::open(&co).unwrap();
    use gdal::Metadata;
    assert_eq!(
        ds.metadata_item("COMPRESSION", "IMAGE_STRUCTURE")
            .as_deref(),
        Some("ZSTD")
    );
    assert_eq!(
        common::zone_features(&cz),
        common::zone_features(&sz),
        "zones"
    );
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let (j1, j2) = (read(&sj), read(&cj));
    assert_eq!(j2["class_pixels"], j1["class_pixels"]);
    assert_eq!(j2["landing_zones"], j1["landing_zones"]);
    assert!(
        j1["class_pixels"]["excluded"].as_u64().unwrap() > 0,
        "the roads are class 5"
    );
    assert!(
        cp.exists() && cl.join("p.wld").exists(),
        "the preview and its world file"
    );
    // Bad options are refused by plan, before any step runs.
    let (st2, shp) = (t.path().join("st2"), t.path().join("z.shp"));
    let o = run(&[
        "plan",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st2),
        "--shards",
        "2",
        "--zones",
        s(&shp),
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // An output that is an input is refused too, as detect refuses it.
    let tile = dsm.join("dsm_0_0.tif");
    let o = run(&[
        "plan",
        "--dsm",
        s(&dsm),
        "--dtm",
        s(&dtm),
        "--state",
        s(&st2),
        "--shards",
        "2",
        "--preview",
        s(&tile),
    ]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("input"), "{err}");
}
