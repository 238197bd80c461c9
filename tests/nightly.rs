//! `detect --state`: incremental, resumable, atomic reruns over a tile mosaic. Every output is
//! compared with a clean run without `--state` on the same inputs.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use common::{bin, listing, read_u8, run, run_ok, sh, zone_features};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A mosaic of 3×3 source tiles per model (1200×900 px), optionally uncompressed.
fn scene(dir: &Path, seed: &str) -> PathBuf {
    let sc = dir.join("scene");
    run_ok(&[
        "synth",
        "--out",
        s(&sc),
        "--size",
        "1200",
        "900",
        "--tiles",
        "3",
        "--seed",
        seed,
        "--landscape",
        "rolling",
    ]);
    sc
}

fn detect(sc: &Path, out: &Path, state: Option<&Path>, extra: &[&str]) -> std::process::Output {
    detect_tiled(sc, out, state, Some("128"), extra)
}

/// `detect` on the scene's folders with `--tile-size tile` (`None`: the tool's choice).
fn detect_tiled(
    sc: &Path,
    out: &Path,
    state: Option<&Path>,
    tile: Option<&str>,
    extra: &[&str],
) -> std::process::Output {
    let a = detect_args(sc, out, state, tile, extra);
    run(&a.iter().map(String::as_str).collect::<Vec<_>>())
}

/// The arguments of [`detect_tiled`].
fn detect_args(
    sc: &Path,
    out: &Path,
    state: Option<&Path>,
    tile: Option<&str>,
    extra: &[&str],
) -> Vec<String> {
    let models = (sc.join("dsm"), sc.join("dtm"));
    model_args((&models.0, &models.1), out, state, tile, extra)
}

/// [`detect_args`] on any DSM and DTM (a folder, a VRT, a file).
fn model_args(
    (dsm, dtm): (&Path, &Path),
    out: &Path,
    state: Option<&Path>,
    tile: Option<&str>,
    extra: &[&str],
) -> Vec<String> {
    let mut a = vec!["detect", "--dsm", s(dsm), "--dtm", s(dtm), "--out", s(out)];
    if let Some(t) = tile {
        a.extend(["--tile-size", t]);
    }
    if let Some(st) = state {
        a.extend(["--state", s(st)]);
    }
    a.extend_from_slice(extra);
    a.into_iter().map(String::from).collect()
}

/// `synth`'s default landscape in 3 × 3 files of 400 px (1200 × 1200 px) in `dir/scene`.
fn square_scene(dir: &Path, seed: &str) -> PathBuf {
    let sc = dir.join("scene");
    let size = ["--size", "1200", "1200", "--tiles", "3", "--seed", seed];
    run_ok(&[&["synth", "--out", s(&sc)][..], &size].concat());
    sc
}

/// The classes of a clean run (no state) on the current inputs.
fn clean(sc: &Path, extra: &[&str]) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("clean.tif");
    let o = detect(sc, &out, None, extra);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    read_u8(&out).2
}

/// The zones (every feature of both layers, `common::zone_features`) of a clean run (no
/// state) on the current inputs.
fn clean_zones(sc: &Path, extra: &[&str]) -> Vec<String> {
    let d = tempfile::tempdir().unwrap();
    let cz = d.path().join("clean.gpkg");
    let mut a = vec!["--zones", s(&cz), "-q"];
    a.extend_from_slice(extra);
    let o = detect(sc, &d.path().join("c.tif"), None, &a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    zone_features(&cz)
}

fn summary(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// Rewrites the pixels of a source tile in place with GDAL (`f(x, y, old) -> new` written as a
/// numpy expression of `a`, `y`, `x`), its nodata pixels left as they are.
fn edit(tile: &Path, expr: &str) {
    sh(
        "/usr/bin/python3",
        &["-c", &format!("from osgeo import gdal\nimport numpy as np\nd=gdal.Open('{}', 1)\nb=d.GetRasterBand(1)\na=b.ReadAsArray().astype('float64')\ny,x=np.indices(a.shape)\nnd=b.GetNoDataValue()\na=np.where(a == nd, a, {expr}) if nd is not None else {expr}\nb.WriteArray(a)\nd=None", s(tile))],
    );
}

#[test]
fn unchanged_rerun_is_skipped_and_changed_tiles_alone_are_recomputed() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "31");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let s1 = t.path().join("s1.json");
    assert!(detect(&sc, &out, Some(&st), &["--summary", s(&s1), "-q"])
        .status
        .success());
    let first = summary(&s1);
    let total = first["tiles_computed"].as_u64().unwrap();
    assert_eq!(first["tiles_reused"].as_u64(), Some(0));
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
    let bytes = std::fs::read(&out).unwrap();

    // Unchanged: nothing to do, and it says so; the output is the same file.
    let s2 = t.path().join("s2.json");
    let o = detect(&sc, &out, Some(&st), &["--summary", s(&s2)]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("up to date"));
    assert_eq!(summary(&s2)["up_to_date"].as_bool(), Some(true));
    assert_eq!(std::fs::read(&out).unwrap(), bytes);

    // Changes: a corner tile; a flat platform straddling the seam of two source tiles (merges
    // zones across it); a 5 m wall through the middle tile (splits zones).
    let changes: [(&str, &str); 3] = [
        ("dsm_0_0.tif", "np.where((y < 40) & (x < 40), a + 3.0, a)"),
        (
            "dtm_1_1.tif",
            "np.where((y > 100) & (y < 160) & (x > 330), 120.0, a)",
        ),
        ("dsm_1_1.tif", "np.where((x > 180) & (x < 183), a + 5.0, a)"),
    ];
    for (i, (tile, expr)) in changes.iter().enumerate() {
        let model = &tile[..3];
        edit(&sc.join(model).join(tile), expr);
        if tile.starts_with("dtm_1_1") {
            // keep the DSM consistent: the platform is bare ground
            edit(
                &sc.join("dsm").join("dsm_1_1.tif"),
                "np.where((y > 100) & (y < 160) & (x > 330), 120.0, a)",
            );
        }
        let sj = t.path().join(format!("c{i}.json"));
        let o = detect(&sc, &out, Some(&st), &["--summary", s(&sj), "-q"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let j = summary(&sj);
        let computed = j["tiles_computed"].as_u64().unwrap();
        assert!(
            computed > 0 && computed < total / 2,
            "change {i}: {computed} of {total} tiles recomputed"
        );
        assert_eq!(j["tiles_reused"].as_u64().unwrap() + computed, total);
        assert_eq!(read_u8(&out).2, clean(&sc, &[]), "change {i}");
    }
    assert_eq!(
        listing(t.path()),
        [
            "c0.json",
            "c1.json",
            "c2.json",
            "out.tif",
            "out.tif.aux.xml",
            "s1.json",
            "s2.json",
            "scene",
            "state"
        ]
    );
}

#[test]
fn a_change_that_keeps_the_file_size_is_still_seen() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "32");
    // Uncompressed copies of the DSM tiles: an edit keeps each file's size.
    for f in std::fs::read_dir(sc.join("dsm")).unwrap() {
        let p = f.unwrap().path();
        let tmp = p.with_extension("raw.tif");
        sh(
            "gdal_translate",
            &["-q", "-co", "COMPRESS=NONE", s(&p), s(&tmp)],
        );
        std::fs::rename(&tmp, &p).unwrap();
    }
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
    let tile = sc.join("dsm/dsm_2_2.tif");
    let size = std::fs::metadata(&tile).unwrap().len();
    edit(
        &tile,
        "np.where((y > 50) & (y < 90) & (x > 50) & (x < 90), a + 4.0, a)",
    );
    assert_eq!(
        std::fs::metadata(&tile).unwrap().len(),
        size,
        "the edit keeps the size"
    );
    let sj = t.path().join("s.json");
    assert!(detect(&sc, &out, Some(&st), &["-q", "--summary", s(&sj)])
        .status
        .success());
    assert!(summary(&sj)["tiles_computed"].as_u64().unwrap() > 0);
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
}

#[test]
fn a_file_that_now_says_its_heights_are_feet_is_refused_and_nothing_is_published() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "33");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let zones = t.path().join("z.gpkg");
    let extra = ["-q", "--zones", s(&zones)];
    assert!(detect(&sc, &out, Some(&st), &extra).status.success());
    let before = (std::fs::read(&out).unwrap(), std::fs::read(&zones).unwrap());
    // Only the band's unit type changes: the pixels and every other tag stay.
    let tile = sc.join("dsm/dsm_1_2.tif");
    gdal_edit(&tile, "d.GetRasterBand(1).SetUnitType('ft')");
    let o = detect(&sc, &out, Some(&st), &extra);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("dsm_1_2.tif declares its heights in feet"),
        "{err}"
    );
    let after = (std::fs::read(&out).unwrap(), std::fs::read(&zones).unwrap());
    assert!(before == after, "the published map and zones are untouched");
    // Back in metres, the rerun goes on and equals a clean run.
    gdal_edit(&tile, "d.GetRasterBand(1).SetUnitType('m')");
    assert!(detect(&sc, &out, Some(&st), &extra).status.success());
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
}

#[test]
fn a_killed_run_leaves_the_previous_output_and_resumes_to_the_clean_result() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "33");
    let out = t.path().join("out.tif");
    assert!(detect(&sc, &out, None, &["-q"]).status.success());
    let previous = std::fs::read(&out).unwrap();
    // New inputs: the published output must survive every kill until a run completes.
    edit(&sc.join("dtm/dtm_0_1.tif"), "a - 0.7");
    let want = clean(&sc, &[]);
    let start = Instant::now();
    assert!(detect(&sc, &t.path().join("timing.tif"), None, &["-q"])
        .status
        .success());
    let full = start.elapsed();
    std::fs::remove_file(t.path().join("timing.tif")).unwrap();
    let kill_run = |st: &Path| {
        Command::new(bin())
            .args(detect_args(&sc, &out, Some(st), Some("128"), &["-q"]))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let resume = |st: &Path, what: &str| -> u64 {
        let sj = t.path().join("resume.json");
        let o = detect(&sc, &out, Some(st), &["-q", "--summary", s(&sj)]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(read_u8(&out).2, want, "resumed after {what}");
        let reused = summary(&sj)["tiles_reused"].as_u64().unwrap_or(0);
        std::fs::remove_file(&sj).unwrap();
        // The resumed run cleaned what the killed ones left beside --out.
        let stray: Vec<String> = listing(t.path())
            .into_iter()
            .filter(|n| n.starts_with(".out.tif"))
            .collect();
        assert!(stray.is_empty(), "left behind: {stray:?}");
        // restore the previous output for the next round
        std::fs::write(&out, &previous).unwrap();
        reused
    };
    let survived = |what: &str| {
        let now = std::fs::read(&out).unwrap();
        assert!(
            now == previous || read_u8(&out).2 == want,
            "{what}: --out is neither the previous nor the finished output"
        );
    };
    for (k, frac) in [0.05, 0.2, 0.4, 0.6, 0.8, 0.95].iter().enumerate() {
        let st = t.path().join(format!("state{k}"));
        // Kill the same run twice, at an early and a later moment, then let it finish.
        for f in [frac * 0.5, *frac] {
            let mut child = kill_run(&st);
            std::thread::sleep(full.mul_f64(f));
            let _ = child.kill(); // SIGKILL
            let _ = child.wait();
            survived(&format!("kill at {f:.2}"));
        }
        resume(&st, &format!("kills at {frac}"));
    }
    // Killed the moment its first tiles are kept (no guess at timing): every tile kept whole
    // is reused by the resumed run, and only those.
    let finished_tiles = |st: &Path| {
        listing(&st.join("tiles"))
            .into_iter()
            .filter(|n| n.starts_with("tile-") && n.ends_with(".bin"))
            .count() as u64
    };
    let mut rounds = 0;
    loop {
        rounds += 1;
        let st = t.path().join(format!("state-first{rounds}"));
        let mut child = kill_run(&st);
        let finished_alone = loop {
            if child.try_wait().unwrap().is_some() {
                break true;
            }
            if st.join("tiles").is_dir() && finished_tiles(&st) > 0 {
                let _ = child.kill();
                break child.wait().unwrap().success();
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        };
        survived("kill after the first kept tile");
        if finished_alone {
            // The run outpaced the polling: nothing learnt, try again.
            assert!(rounds < 20, "20 runs finished before a kill could land");
            std::fs::write(&out, &previous).unwrap();
            continue;
        }
        let kept = finished_tiles(&st);
        assert!(kept > 0);
        assert_eq!(
            resume(&st, "a kill after the first kept tile"),
            kept,
            "the resumed run reuses exactly the tiles the killed one kept"
        );
        break;
    }
}

/// For each of `syscalls`, the most calls one thread of a `detect` run makes (from
/// `strace -f`): strace's fault injection counts calls per thread, so `when=k` is reached for
/// every k up to that number.
fn syscall_counts(args: &[String], syscalls: &str) -> Vec<(String, u32)> {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace");
    let o = Command::new("strace")
        .args(["-f", "-e"])
        .arg(format!("trace={syscalls}"))
        .arg("-o")
        .arg(&trace)
        .arg(bin())
        .args(args)
        .output()
        .expect("strace runs (scripts/deps.sh installs it)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Lines "PID call(arguments…" (a call resumed after another thread's reads "<... call").
    let mut per_thread = std::collections::HashMap::<(String, String), u32>::new();
    for line in std::fs::read_to_string(&trace).unwrap().lines() {
        let Some((pid, rest)) = line.split_once(' ') else {
            continue;
        };
        let Some((call, _)) = rest.trim_start().split_once('(') else {
            continue;
        };
        if syscalls.split(',').any(|c| c == call) {
            *per_thread
                .entry((call.to_string(), pid.to_string()))
                .or_default() += 1;
        }
    }
    let mut most = std::collections::BTreeMap::<String, u32>::new();
    for ((call, _), n) in per_thread {
        let m = most.entry(call).or_default();
        *m = (*m).max(n);
    }
    most.into_iter().collect()
}

#[test]
fn a_run_killed_at_any_rename_removal_or_lock_leaves_nothing_behind_after_the_next() {
    // SIGKILL delivered by strace's fault injection at the n-th call of each system call that
    // makes, names or unmakes a run's files (its work directory, staged outputs, kept tiles):
    // the moments between two such steps are reached by construction, not by timing. After
    // each kill, the next run succeeds, equals a clean run and leaves nothing of either beside
    // --out or in the state. One thread, so that nearly every call is the main thread's:
    // strace counts calls per thread (not with --seccomp-bpf: strace 6.1 then injects nothing).
    let t = tempfile::tempdir().unwrap();
    let sc = t.path().join("scene");
    let size = ["--size", "600", "450", "--tiles", "3", "--seed", "36"];
    run_ok(
        &[
            &["synth", "--out", s(&sc), "--landscape", "rolling"][..],
            &size,
        ]
        .concat(),
    );
    let out = t.path().join("out.tif");
    let zones = t.path().join("zones.gpkg");
    let extra = ["-q", "--zones", s(&zones), "--threads", "1"];
    let want = clean(&sc, &[]);
    let args = |state: &Path| detect_args(&sc, &out, Some(state), Some("64"), &extra);
    let calls = "mkdir,rename,renameat,renameat2,unlink,unlinkat,rmdir,flock";
    // Counted as the killed runs will run: a fresh state, the outputs already there.
    assert!(detect(&sc, &out, None, &extra[..3]).status.success());
    let counts = syscall_counts(&args(&t.path().join("count")), calls);
    assert!(
        counts.iter().any(|(c, n)| c == "flock" && *n > 0),
        "{counts:?}"
    );
    let mut missed = Vec::new();
    for (call, n) in counts {
        // Each call's first and last three, and one in the middle: the kept tiles' renames
        // (one per tile file) are many and all alike.
        let mut at: Vec<u32> = (1..=n.min(3))
            .chain(n.saturating_sub(2).max(1)..=n)
            .collect();
        at.push(n.div_ceil(2));
        at.sort_unstable();
        at.dedup();
        for k in at {
            let state = t.path().join(format!("state-{call}-{k}"));
            let o = Command::new("strace")
                .args(["-f", "-o", "/dev/null", "-e"])
                .arg(format!("trace={call}"))
                .arg("-e")
                .arg(format!("inject={call}:signal=SIGKILL:when={k}"))
                .arg(bin())
                .args(args(&state))
                .output()
                .unwrap();
            if o.status.success() {
                missed.push(format!("{call} #{k}"));
            }
            let o = detect(&sc, &out, Some(&state), &extra[..3]);
            let what = format!("after a kill at {call} #{k}");
            assert!(
                o.status.success(),
                "{what}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            assert_eq!(read_u8(&out).2, want, "{what}");
            let stray: Vec<String> = listing(t.path())
                .into_iter()
                .filter(|f| f.contains(".landing-sites-"))
                .chain(
                    listing(&state.join("tiles"))
                        .into_iter()
                        .filter(|f| f.starts_with(".landing-sites-")),
                )
                .collect();
            assert!(stray.is_empty(), "{what}: left behind {stray:?}");
            std::fs::remove_dir_all(&state).unwrap();
        }
    }
    assert!(missed.is_empty(), "runs not killed: {missed:?}");
}

#[test]
fn corrupt_state_is_rebuilt_not_trusted_and_other_parameters_void_it() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "34");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
    // Flip bytes in the middle of some tiles' first passes, of other tiles' kept classes and
    // of others' rims, and lose the output.
    let mut files: Vec<_> = std::fs::read_dir(st.join("tiles"))
        .unwrap()
        .map(|f| f.unwrap().path())
        .collect();
    files.sort();
    let passes: Vec<_> = files.iter().filter(|p| s(p).ends_with(".bin")).collect();
    let classes: Vec<_> = files.iter().filter(|p| s(p).ends_with(".cls")).collect();
    let rims: Vec<_> = files.iter().filter(|p| s(p).ends_with(".rim")).collect();
    assert!(passes.len() >= 10 && classes.len() == passes.len() && rims.len() == passes.len());
    let mut n = 0;
    // (Rims of tiles in the middle: their neighbours wait for them, and are kept.)
    let middle = rims.iter().skip(rims.len() / 2).take(3);
    for p in passes
        .iter()
        .take(5)
        .chain(classes.iter().rev().take(5))
        .chain(middle)
    {
        let mut b = std::fs::read(p).unwrap();
        let m = b.len() / 2;
        b[m] ^= 0xFF;
        std::fs::write(p, b).unwrap();
        n += u64::from(!s(p).ends_with(".cls"));
    }
    std::fs::remove_file(&out).unwrap();
    let sj = t.path().join("s.json");
    assert!(detect(&sc, &out, Some(&st), &["-q", "--summary", s(&sj)])
        .status
        .success());
    assert!(summary(&sj)["tiles_computed"].as_u64().unwrap() >= n);
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
    // A garbage manifest is ignored, not fatal.
    std::fs::write(st.join("manifest.json"), b"{ not json").unwrap();
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
    // Other parameters: the state is rebuilt, with a message.
    let o = detect(&sc, &out, Some(&st), &["--max-slope", "6"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("rebuilding"));
    assert_eq!(read_u8(&out).2, clean(&sc, &["--max-slope", "6"]));
}

#[test]
fn a_second_run_on_the_same_state_refuses() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "35");
    let st = t.path().join("state");
    std::fs::create_dir_all(&st).unwrap();
    let lock = std::fs::File::create(st.join("lock")).unwrap();
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a descriptor this test owns, held like a running detect would hold it.
    assert_eq!(
        unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) },
        0
    );
    let out = t.path().join("out.tif");
    let o = detect(&sc, &out, Some(&st), &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("another landing-sites run is using the state directory"));
    assert!(!out.exists());
    drop(lock);
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
}

#[test]
fn a_write_error_exits_1_and_keeps_the_previous_output_and_a_usable_state() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "36");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
    let previous = std::fs::read(&out).unwrap();
    edit(&sc.join("dsm/dsm_1_0.tif"), "a + 0.9");
    // A tiny filesystem: the file-size limit makes every write past 100 KiB fail (EFBIG).
    let cmd = format!(
        "ulimit -f 200; trap '' XFSZ; exec {} detect --dsm {} --dtm {} --out {} --tile-size 128 -q --state {}",
        s(&bin()),
        s(&sc.join("dsm")),
        s(&sc.join("dtm")),
        s(&out),
        s(&st)
    );
    let o = Command::new("sh").args(["-c", &cmd]).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).starts_with("error:"));
    assert_eq!(std::fs::read(&out).unwrap(), previous);
    // The state is still usable: the next run finishes with the clean result.
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
    let stray: Vec<String> = listing(t.path())
        .into_iter()
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
}

#[test]
fn asking_for_more_outputs_is_not_up_to_date_and_reuses_every_tile() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "37");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    assert!(detect(&sc, &out, Some(&st), &["-q"]).status.success());
    let zones = t.path().join("zones.gpkg");
    let sj = t.path().join("s.json");
    let o = detect(
        &sc,
        &out,
        Some(&st),
        &[
            "--zones",
            s(&zones),
            "--min-radius",
            "3",
            "--summary",
            s(&sj),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("up to date"));
    assert!(zones.exists());
    let j = summary(&sj);
    assert_eq!(
        j["tiles_computed"].as_u64(),
        Some(0),
        "the first passes are all reused"
    );
    assert_eq!(read_u8(&out).2, clean(&sc, &["--min-radius", "3"]));
}

#[test]
fn kept_zones_rebuild_only_changed_tiles_and_equal_a_clean_run() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "31");
    let (out, st, z) = (
        t.path().join("out.tif"),
        t.path().join("state"),
        t.path().join("zones.gpkg"),
    );
    let zones = ["--zones", s(&z), "--min-area", "4", "-q"];
    let clean_zones = |sc: &Path| clean_zones(sc, &["--min-area", "4"]);
    let j0 = t.path().join("z0.json");
    let mut a: Vec<&str> = zones.to_vec();
    a.extend(["--summary", s(&j0)]);
    assert!(detect(&sc, &out, Some(&st), &a).status.success());
    let first = summary(&j0);
    assert_eq!(first["zone_tiles_reused"].as_u64(), Some(0));
    let total = first["tiles_computed"].as_u64().unwrap();
    let n = zone_features(&z).len();
    assert!(n > 20, "{n} features");
    // A corner tile, a platform across a seam (zones merge), a wall (zones split), a building
    // on flat ground at a tile corner (a zone shrinks, another appears elsewhere).
    let changes: [(&str, &str); 4] = [
        ("dsm_0_0.tif", "np.where((y < 40) & (x < 40), a + 3.0, a)"),
        (
            "dtm_1_1.tif",
            "np.where((y > 100) & (y < 160) & (x > 330), 120.0, a)",
        ),
        ("dsm_1_1.tif", "np.where((x > 180) & (x < 183), a + 5.0, a)"),
        ("dsm_2_2.tif", "np.where((y < 12) & (x < 12), a + 8.0, a)"),
    ];
    for (i, (tile, expr)) in changes.iter().enumerate() {
        edit(&sc.join(&tile[..3]).join(tile), expr);
        if tile.starts_with("dtm_1_1") {
            edit(
                &sc.join("dsm").join("dsm_1_1.tif"),
                "np.where((y > 100) & (y < 160) & (x > 330), 120.0, a)",
            );
        }
        let sj = t.path().join(format!("z{}.json", i + 1));
        let mut a: Vec<&str> = zones.to_vec();
        a.extend(["--summary", s(&sj)]);
        let o = detect(&sc, &out, Some(&st), &a);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let reused = summary(&sj)["zone_tiles_reused"].as_u64().unwrap();
        assert!(
            reused > total / 2 && reused < total,
            "change {i}: {reused} of {total} zone tiles reused"
        );
        assert_eq!(zone_features(&z), clean_zones(&sc), "change {i}");
    }
    // Damaged kept zones — a garbage header (window, key), a torn body — are recomputed,
    // never trusted and never a crash.
    let mut files: Vec<PathBuf> = std::fs::read_dir(st.join("zones"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    for (k, f) in files.iter().enumerate() {
        let mut b = std::fs::read(f).unwrap();
        if k % 2 == 0 {
            b[..40].iter_mut().for_each(|x| *x = 0xFF);
        } else {
            let n = b.len();
            b.truncate(n / 2);
        }
        std::fs::write(f, b).unwrap();
    }
    edit(
        &sc.join("dsm").join("dsm_0_2.tif"),
        "np.where((y < 30) & (x > 350), a + 4.0, a)",
    );
    let sj = t.path().join("damaged.json");
    let mut a: Vec<&str> = zones.to_vec();
    a.extend(["--summary", s(&sj)]);
    let o = detect(&sc, &out, Some(&st), &a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(summary(&sj)["zone_tiles_reused"].as_u64(), Some(0));
    assert_eq!(zone_features(&z), clean_zones(&sc), "after damage");
}

/// `detect` on the scene with `--state`, tiles of 128 px, and a copy of the published zones
/// file updated whatever share of it the change reaches (`LANDING_SITES_ZONE_UPDATE_SHARE`).
fn detect_updating(sc: &Path, out: &Path, st: &Path, extra: &[&str]) -> std::process::Output {
    detect_with(&[], sc, out, Some(st), extra)
}

/// `detect` as [`detect_updating`] (without `--state` when `st` is `None`), with `env` set.
fn detect_with(
    env: &[(&str, &str)],
    sc: &Path,
    out: &Path,
    st: Option<&Path>,
    extra: &[&str],
) -> std::process::Output {
    let mut a = detect_args(sc, out, st, Some("128"), extra);
    a.push("-v".into());
    Command::new(bin())
        .env("LANDING_SITES_ZONE_UPDATE_SHARE", "1")
        .envs(env.iter().copied())
        .args(&a)
        .output()
        .unwrap()
}

/// A rerun updates a copy of the published GeoPackage (the zones near a change deleted and
/// written again, the rest left as they are): after changes at a corner, across a seam (zones
/// merge), in a wall (a zone splits), on a tile corner, the copy holds the rows of a new file,
/// row for row — fids, fields, geometry, feature counts, extents, R-trees. A published file
/// changed by someone else since is not updated but written anew.
#[test]
fn an_updated_zones_file_holds_the_rows_of_a_new_one() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "43");
    let (out, st, z) = (
        t.path().join("out.tif"),
        t.path().join("state"),
        t.path().join("zones.gpkg"),
    );
    let zones = ["--zones", s(&z), "--min-area", "4"];
    let new_file = |sc: &Path| {
        let d = tempfile::tempdir().unwrap();
        let cz = d.path().join("clean.gpkg");
        let o = detect(
            sc,
            &d.path().join("c.tif"),
            None,
            &["--zones", s(&cz), "--min-area", "4", "-q"],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        common::gpkg_rows(&cz)
    };
    let o = detect_updating(&sc, &out, &st, &zones);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("updating a copy"));
    assert_eq!(common::gpkg_rows(&z), new_file(&sc), "first run");
    // The last one takes the raster's six eastern columns out of every zone: the zones'
    // extent shrinks (GDAL only ever grows a layer's).
    let east = "np.where(x >= a.shape[1] - 6, a + 8.0, a)";
    let changes: [(&[&str], &str); 6] = [
        (
            &["dsm_0_0.tif"],
            "np.where((y < 40) & (x < 40), a + 3.0, a)",
        ),
        (
            &["dsm_1_1.tif"],
            "np.where((y > 100) & (y < 160) & (x > 330), a - 30.0, a)",
        ),
        (
            &["dsm_1_1.tif"],
            "np.where((x > 180) & (x < 183), a + 5.0, a)",
        ),
        (
            &["dsm_2_2.tif"],
            "np.where((y < 12) & (x < 12), a + 8.0, a)",
        ),
        (
            &["dsm_1_1.tif"],
            "np.where((y > 100) & (y < 160) & (x > 330), a + 30.0, a)",
        ),
        (&["dsm_0_2.tif", "dsm_1_2.tif", "dsm_2_2.tif"], east),
    ];
    for (i, (tiles, expr)) in changes.iter().enumerate() {
        for tile in tiles.iter() {
            edit(&sc.join("dsm").join(tile), expr);
        }
        let o = detect_updating(&sc, &out, &st, &zones);
        let log = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{log}");
        assert!(log.contains("updating a copy"), "change {i}: {log}");
        assert_eq!(common::gpkg_rows(&z), new_file(&sc), "change {i}");
    }
    // PROJ gives another transformation to WGS 84 (here GDAL's approximate transverse
    // Mercator; in the field a grid installed or another database): the kept zones'
    // longitudes and latitudes are not this run's, so the file is written anew.
    let approx = [("OSR_USE_APPROX_TMERC", "YES")];
    edit(
        &sc.join("dsm").join("dsm_2_0.tif"),
        "np.where((y < 20) & (x < 20), a + 4.0, a)",
    );
    let o = detect_with(&approx, &sc, &out, Some(&st), &zones);
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && !log.contains("updating a copy"),
        "{log}"
    );
    assert!(log.contains("longitudes and latitudes"), "{log}");
    let d = tempfile::tempdir().unwrap();
    let cz = d.path().join("clean.gpkg");
    let clean = ["--zones", s(&cz), "--min-area", "4"];
    let o = detect_with(&approx, &sc, &d.path().join("c.tif"), None, &clean);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        common::gpkg_rows(&z),
        common::gpkg_rows(&cz),
        "another transformation"
    );
    // Someone deletes a zone from the published file: it is written anew, with that zone.
    sh(
        "/usr/bin/python3",
        &["-c", &format!("from osgeo import ogr\nd = ogr.Open('{}', 1)\nl = d.GetLayer('landing_zones')\nf = l.GetNextFeature()\nl.DeleteFeature(f.GetFID())\nd = None", s(&z))],
    );
    edit(
        &sc.join("dsm").join("dsm_0_2.tif"),
        "np.where((y < 30) & (x > 350), a + 4.0, a)",
    );
    let o = detect_updating(&sc, &out, &st, &zones);
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && !log.contains("updating a copy"),
        "{log}"
    );
    assert_eq!(
        common::gpkg_rows(&z),
        new_file(&sc),
        "after an edit of the published file"
    );
}

/// Tiles keyed by their core's files and their ring's values (`algo::rim`): a change inside
/// one source file recomputes exactly the tiles that file covers; a change on its edge adds
/// the neighbours whose one-pixel ring it reaches, and no other. Each rerun equals a clean
/// run, zones included.
#[test]
fn a_changed_file_recomputes_the_tiles_it_covers_and_the_rings_it_reaches() {
    let t = tempfile::tempdir().unwrap();
    let sc = square_scene(t.path(), "5");
    let (out, st, z) = (
        t.path().join("out.tif"),
        t.path().join("state"),
        t.path().join("zones.gpkg"),
    );
    let go = |out: &Path, state: Option<&Path>, zones: &Path, sj: &Path| {
        let extra = [
            "--zones",
            s(zones),
            "--min-area",
            "4",
            "-q",
            "--summary",
            s(sj),
        ];
        let o = detect_tiled(&sc, out, state, Some("200"), &extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        summary(sj)
    };
    let first = go(&out, Some(&st), &z, &t.path().join("j0.json"));
    assert_eq!(first["tiles_computed"].as_u64(), Some(36));
    // Inside dsm_1_1 (mosaic pixels 400..800 both ways): its 4 tiles; then on its left
    // column, rows 450..500: and the ring of the tile left of it (core x 200..400, y 400..600).
    let changes = [
        (
            "np.where((y > 50) & (y < 100) & (x > 50) & (x < 100), a + 6.0, a)",
            4,
        ),
        ("np.where((y > 50) & (y < 100) & (x == 0), a + 6.0, a)", 5),
    ];
    for (i, (expr, want)) in changes.into_iter().enumerate() {
        edit(&sc.join("dsm").join("dsm_1_1.tif"), expr);
        let j = go(
            &out,
            Some(&st),
            &z,
            &t.path().join(format!("j{}.json", i + 1)),
        );
        assert_eq!(j["tiles_computed"].as_u64(), Some(want), "change {i}");
        let d = tempfile::tempdir().unwrap();
        let (co, cz) = (d.path().join("c.tif"), d.path().join("c.gpkg"));
        go(&co, None, &cz, &d.path().join("c.json"));
        assert_eq!(read_u8(&out).2, read_u8(&co).2, "change {i}");
        assert_eq!(zone_features(&z), zone_features(&cz), "change {i}");
    }
    // Without --tile-size, a --state run on a folder of 400 px files on one grid tiles by
    // 400 px (one file, one tile); without --state, the default.
    let sj = t.path().join("auto.json");
    let (auto, plain) = (t.path().join("auto.tif"), t.path().join("plain.tif"));
    let extra = ["-q", "--summary", s(&sj)];
    let o = detect_tiled(&sc, &auto, Some(&t.path().join("auto")), None, &extra);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(summary(&sj)["tile_size"].as_u64(), Some(400));
    let o = detect_tiled(&sc, &plain, None, None, &extra);
    assert!(o.status.success());
    assert_eq!(summary(&sj)["tile_size"].as_u64(), Some(1024));
}

/// GDAL on a source file in place (`d` is the dataset opened for update).
fn gdal_edit(tile: &Path, code: &str) {
    sh(
        "/usr/bin/python3",
        &[
            "-c",
            &format!(
                "from osgeo import gdal, osr\nd=gdal.Open('{}', 1)\n{code}\nd=None",
                s(tile)
            ),
        ],
    );
}

/// The CRS GDAL reads from a file (`/usr/bin/python3`): its WKT1, and whether it is `EPSG:code`.
fn crs_of(path: &Path, code: u32) -> (String, bool) {
    let o = Command::new("/usr/bin/python3")
        .args([
            "-c",
            &format!(
                "from osgeo import gdal, osr\ns = gdal.Open('{}').GetSpatialRef()\ne = osr.SpatialReference()\ne.ImportFromEPSG({code})\nprint(s.ExportToWkt())\nprint(bool(s.IsSame(e)))",
                s(path)
            ),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let (wkt, same) = text.trim_end().rsplit_once('\n').unwrap();
    (wkt.to_string(), same == "True")
}

/// A folder mosaic's CRS is read through PROJ once: reruns whose kept VRT holds the same
/// `<SRS>` element take it from the state, and write the very outputs a clean run does; files
/// rewritten in another CRS, or a damaged kept CRS, are read again.
#[test]
fn a_mosaics_crs_is_kept_only_for_the_vrt_element_it_was_read_from() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "23");
    let (out, st, z) = (
        t.path().join("out.tif"),
        t.path().join("state"),
        t.path().join("z.gpkg"),
    );
    let sj = t.path().join("s.json");
    let rerun = || {
        let o = detect(
            &sc,
            &out,
            Some(&st),
            &["-v", "--zones", s(&z), "--summary", s(&sj)],
        );
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{err}");
        let kept =
            ["DSM", "DTM"].map(|r| err.contains(&format!("{r}: the CRS kept from the state")));
        (kept, err)
    };
    let (kept, err) = rerun();
    assert_eq!(kept, [false, false], "{err}");
    assert!(st.join("crs-dsm.json").is_file() && st.join("crs-dtm.json").is_file());
    let input = sc.join("dsm").join("dsm_1_1.tif");
    let (first_wkt, bng) = crs_of(&out, 27700);
    assert!(bng && crs_of(&input, 27700).1, "{first_wkt}");
    let name = summary(&sj)["crs"].clone();
    assert!(name.as_str().unwrap().contains("EPSG:27700"), "{name}");

    // New heights: both CRSs from the state, and the outputs of a clean run.
    edit(&input, "a + 3.0 * (x > y)");
    let (kept, err) = rerun();
    assert_eq!(kept, [true, true], "{err}");
    assert_eq!(crs_of(&out, 27700).0, first_wkt);
    assert_eq!(summary(&sj)["crs"], name);
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
    let cz = t.path().join("clean.gpkg");
    let o = detect(
        &sc,
        &t.path().join("c.tif"),
        None,
        &["-q", "--zones", s(&cz)],
    );
    assert!(o.status.success());
    assert_eq!(zone_features(&z), zone_features(&cz));

    // A damaged kept CRS: read again (and kept anew).
    let kept_dsm = st.join("crs-dsm.json");
    let text = std::fs::read_to_string(&kept_dsm).unwrap();
    std::fs::write(&kept_dsm, text.replace("27700", "27701")).unwrap();
    edit(&input, "a - 3.0 * (x > y)");
    let (kept, err) = rerun();
    assert_eq!(kept, [false, true], "{err}");
    assert_eq!(crs_of(&out, 27700).0, first_wkt);

    // Every file given another CRS (same grid): the VRT is built again, and its CRS read.
    let set_crs = |code: u32| {
        for model in ["dsm", "dtm"] {
            for e in std::fs::read_dir(sc.join(model)).unwrap() {
                let code = format!(
                    "s = osr.SpatialReference()\ns.ImportFromEPSG({code})\nd.SetSpatialRef(s)"
                );
                gdal_edit(&e.unwrap().path(), &code);
            }
        }
    };
    set_crs(32630);
    let (kept, err) = rerun();
    assert_eq!(kept, [false, false], "{err}");
    assert!(crs_of(&out, 32630).1, "the output is in the files' new CRS");
    assert!(summary(&sj)["crs"].as_str().unwrap().contains("EPSG:32630"));
    let (kept, err) = rerun();
    assert_eq!(kept, [true, true], "{err}");
    assert!(crs_of(&out, 32630).1);

    // Back in the British grid, with the DSM's kept CRS then swapped for the one read from
    // the other grid's VRT (intact, but of another element): read again, never used.
    let other = std::fs::read(&kept_dsm).unwrap();
    set_crs(27700);
    let (kept, err) = rerun();
    assert_eq!(kept, [false, false], "{err}");
    std::fs::write(&kept_dsm, other).unwrap();
    edit(&input, "a + 3.0 * (x > y)");
    let (kept, err) = rerun();
    assert_eq!(kept, [false, true], "{err}");
    assert!(crs_of(&out, 27700).1, "the output is in the files' CRS");
}

#[test]
fn a_kept_mosaic_vrt_is_used_only_while_gdal_would_build_the_same_again() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "17");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let rerun = |what: &str| {
        let o = detect(&sc, &out, Some(&st), &["-v"]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        let kept =
            |role: &str| err.contains(&format!("{role}: the mosaic's VRT kept from the state"));
        (o, kept("DSM"), kept("DTM"), format!("{what}: {err}"))
    };
    let (o, dsm_kept, _, err) = rerun("first run");
    assert!(o.status.success(), "{err}");
    assert!(!dsm_kept, "{err}");
    // What is kept is what GDAL's own builder writes for the files (absolute names).
    let kept: serde_json::Value =
        serde_json::from_slice(&std::fs::read(st.join("mosaic-dsm.json")).unwrap()).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(sc.join("dsm"))
        .unwrap()
        .map(|e| s(&std::fs::canonicalize(e.unwrap().path()).unwrap()).to_string())
        .collect();
    files.sort();
    // (Outside the scene's folder, where GDAL writes names relative to the VRT.)
    let elsewhere = tempfile::tempdir().unwrap();
    let fresh = elsewhere.path().join("fresh.vrt");
    let mut a = vec!["-q".to_string(), s(&fresh).to_string()];
    a.extend(files.iter().cloned());
    sh(
        "gdalbuildvrt",
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
    );
    assert_eq!(
        kept["vrt"].as_str().unwrap(),
        std::fs::read_to_string(&fresh).unwrap()
    );

    // New heights, same header: kept (one changed file checked), and the map of a clean run.
    edit(&sc.join("dsm").join("dsm_1_1.tif"), "a + 2.0 * (x > y)");
    let (o, dsm_kept, dtm_kept, err) = rerun("new heights");
    assert!(o.status.success(), "{err}");
    assert!(dsm_kept && dtm_kept, "{err}");
    // (Its directory says what it said: no one-file build needed to show it.)
    assert!(
        err.contains("(1 changed files checked, 1 by their tags alone)"),
        "{err}"
    );
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
    // Kept again under the new fingerprints: the next run checks nothing.
    let (o, dsm_kept, _, err) = rerun("the night after");
    assert!(o.status.success() && dsm_kept, "{err}");
    assert!(
        err.contains("DSM: the mosaic's VRT kept from the state (0 changed files checked"),
        "{err}"
    );
    // A sidecar GDAL reads (PAM) appears beside an unchanged file: GDAL may read that file
    // otherwise now, so the VRT is built again; and while it is there, a change to that file
    // is checked by a build, not by its tags.
    let dsm_1_1 = sc.join("dsm").join("dsm_1_1.tif");
    let pam = sc.join("dsm").join("dsm_1_1.tif.aux.xml");
    std::fs::write(
        &pam,
        "<PAMDataset><Metadata><MDI key=\"NOTE\">x</MDI></Metadata></PAMDataset>",
    )
    .unwrap();
    let (o, dsm_kept, dtm_kept, err) = rerun("a sidecar added");
    assert!(o.status.success() && !dsm_kept && dtm_kept, "{err}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
    edit(&dsm_1_1, "a - 2.0 * (x > y)");
    let (o, dsm_kept, _, err) = rerun("a change beside a sidecar");
    assert!(o.status.success() && dsm_kept, "{err}");
    assert!(
        err.contains("(1 changed files checked, 0 by their tags alone)"),
        "{err}"
    );
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
    std::fs::remove_file(&pam).unwrap();
    let (o, dsm_kept, _, err) = rerun("the sidecar removed");
    assert!(o.status.success() && !dsm_kept, "{err}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
    // A damaged kept VRT that still parses (one source moved a pixel) is built again, not used.
    let kept_dsm = st.join("mosaic-dsm.json");
    let text = std::fs::read_to_string(&kept_dsm).unwrap();
    let moved = text.replacen(
        r#"DstRect xOff=\"400\" yOff=\"300\""#,
        r#"DstRect xOff=\"401\" yOff=\"300\""#,
        1,
    );
    assert_ne!(moved, text);
    std::fs::write(&kept_dsm, moved).unwrap();
    let (o, dsm_kept, _, err) = rerun("damaged kept VRT");
    assert!(o.status.success() && !dsm_kept, "{err}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");

    // Another nodata value in one file: its sources change, so the VRT is built again.
    gdal_edit(
        &sc.join("dsm").join("dsm_2_0.tif"),
        "b=d.GetRasterBand(1); a=b.ReadAsArray(); a[a==-9999]=-32768; b.SetNoDataValue(-32768); b.WriteArray(a)",
    );
    let (o, dsm_kept, dtm_kept, err) = rerun("new nodata");
    assert!(o.status.success(), "{err}");
    assert!(!dsm_kept && dtm_kept, "{err}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");

    // Another CRS in one file: GDAL's builder leaves it out, and the run refuses as a clean
    // run does (a kept VRT would still hold it).
    let dtm_1_1 = sc.join("dtm").join("dtm_1_1.tif");
    gdal_edit(
        &dtm_1_1,
        "r=osr.SpatialReference(); r.ImportFromEPSG(32630); d.SetProjection(r.ExportToWkt())",
    );
    let (o, _, dtm_kept, err) = rerun("new CRS");
    assert!(!dtm_kept, "{err}");
    let c = detect(&sc, &t.path().join("c.tif"), None, &[]);
    assert_eq!(o.status.code(), c.status.code(), "{err}");
    assert!(
        !o.status.success() && err.contains("dtm_1_1.tif was left out"),
        "{err}"
    );

    // The CRS back; then a corner file fewer in both models: other lists, built again, and
    // the clean run's map.
    gdal_edit(
        &dtm_1_1,
        "r=osr.SpatialReference(); r.ImportFromEPSG(27700); d.SetProjection(r.ExportToWkt())",
    );
    let (o, _, _, err) = rerun("the CRS back");
    assert!(o.status.success(), "{err}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
    for m in ["dsm", "dtm"] {
        std::fs::remove_file(sc.join(m).join(format!("{m}_2_2.tif"))).unwrap();
    }
    let (o, dsm_kept, dtm_kept, err) = rerun("a file fewer");
    assert!(o.status.success(), "{err}");
    assert!(!dsm_kept && !dtm_kept, "{err}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{err}");
}

/// An output deleted or rewritten since the run the state recorded — the zones file, the
/// preview, the COG's class names beside it — is made again, the same as before, not
/// reported up to date; with every output back in place, the next run is up to date again.
#[test]
fn a_deleted_or_rewritten_output_is_made_again_not_reported_up_to_date() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "41");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let zones = t.path().join("zones.gpkg");
    let png = t.path().join("p.png");
    let aux = t.path().join("out.tif.aux.xml");
    let rerun = || {
        let o = detect(
            &sc,
            &out,
            Some(&st),
            &["--zones", s(&zones), "--preview", s(&png)],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).contains("up to date")
    };
    assert!(!rerun(), "a first run");
    let (features, preview) = (zone_features(&zones), std::fs::read(&png).unwrap());
    let names = std::fs::read(&aux).unwrap();
    assert!(rerun(), "nothing changed");
    std::fs::remove_file(&zones).unwrap();
    assert!(!rerun(), "the zones file was deleted");
    assert_eq!(zone_features(&zones), features);
    assert!(rerun(), "everything back in place");
    std::fs::write(&png, b"not a PNG").unwrap();
    assert!(!rerun(), "the preview was overwritten");
    assert_eq!(std::fs::read(&png).unwrap(), preview);
    std::fs::remove_file(&aux).unwrap();
    assert!(!rerun(), "the COG's class names were deleted");
    assert_eq!(std::fs::read(&aux).unwrap(), names);
    assert!(rerun());
}

/// `--zones` a symlink, pointed at another file after a run: the output under the name given
/// changed, so the next run writes the zones through the link again instead of reporting up
/// to date (the file first linked keeps what it had).
#[test]
fn an_output_symlink_pointed_elsewhere_is_written_again() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "43");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let (a, b, link) = (
        t.path().join("a.gpkg"),
        t.path().join("b.gpkg"),
        t.path().join("zones.gpkg"),
    );
    std::fs::write(&a, b"placeholder").unwrap();
    std::fs::write(&b, b"another file").unwrap();
    std::os::unix::fs::symlink(&a, &link).unwrap();
    let rerun = || {
        let o = detect(&sc, &out, Some(&st), &["--zones", s(&link)]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).contains("up to date")
    };
    assert!(!rerun(), "a first run");
    let features = zone_features(&a);
    assert!(rerun(), "nothing changed");
    std::fs::remove_file(&link).unwrap();
    std::os::unix::fs::symlink(&b, &link).unwrap();
    assert!(!rerun(), "the link now names another file");
    assert_eq!(zone_features(&b), features);
    assert_eq!(zone_features(&a), features);
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert!(rerun());
}

/// The COG of a run with a fresh state on the current inputs (the same tile size): what a
/// rerun's COG must equal byte for byte.
fn fresh_cog(sc: &Path, extra: &[&str]) -> Vec<u8> {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("fresh.tif");
    let o = detect(sc, &out, Some(&d.path().join("state")), extra);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::read(&out).unwrap()
}

#[test]
fn the_kept_class_raster_is_rewritten_where_classes_changed_and_never_trusted_damaged() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "37");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let run = |name: &str| {
        let j = t.path().join(format!("{name}.json"));
        let o = detect(&sc, &out, Some(&st), &["--summary", s(&j), "-v"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (summary(&j), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (first, _) = run("s0");
    assert_eq!(first["class_tiles_kept"].as_u64(), Some(0));
    let total = first["tiles_computed"].as_u64().unwrap();
    assert!(st.join("classes.tif").is_file() && st.join("classes.json").is_file());

    // A raised platform in one file: only the tiles whose classes changed are written again.
    edit(
        &sc.join("dsm").join("dsm_1_1.tif"),
        "np.where((y > 50) & (y < 90) & (x > 60) & (x < 120), a + 6.0, a)",
    );
    let (second, _) = run("s1");
    let kept = second["class_tiles_kept"].as_u64().unwrap();
    assert!(
        kept > total / 2 && kept < total,
        "{kept} of {total} tiles kept"
    );
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
    assert_eq!(std::fs::read(&out).unwrap(), fresh_cog(&sc, &[]));

    // One block of the kept raster turned to landing: its digest no longer matches, so
    // nothing of it is used and the map is still the clean one.
    gdal_edit(
        &st.join("classes.tif"),
        "import numpy as np\nb = d.GetRasterBand(1)\nb.WriteArray(np.ones((40, 40), dtype='uint8'), 300, 200)",
    );
    edit(
        &sc.join("dsm").join("dsm_0_2.tif"),
        "np.where((y < 30) & (x < 30), a + 4.0, a)",
    );
    let (third, log) = run("s2");
    assert_eq!(third["class_tiles_kept"].as_u64(), Some(0), "{log}");
    assert!(log.contains("does not read back as written"), "{log}");
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
    assert_eq!(std::fs::read(&out).unwrap(), fresh_cog(&sc, &[]));

    // A description damaged since (one tile's count changed, still JSON): not used either.
    let desc = st.join("classes.json");
    let json = std::fs::read_to_string(&desc).unwrap();
    let at = json.find("\"counts\":[").unwrap() + "\"counts\":[".len();
    let damaged = format!("{}1{}", &json[..at], &json[at..]);
    std::fs::write(&desc, damaged).unwrap();
    edit(
        &sc.join("dsm").join("dsm_2_1.tif"),
        "np.where((y > 200) & (x > 300), a + 2.0, a)",
    );
    let (fourth, _) = run("s3");
    assert_eq!(fourth["class_tiles_kept"].as_u64(), Some(0));
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));

    // Another grid (tile size): the kept raster is not this run's and goes unused.
    let o = detect_tiled(&sc, &out, Some(&st), Some("256"), &["-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
}

#[test]
fn tiles_kept_without_their_zone_keys_are_written_again_for_the_zones() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "41");
    let (out, st, z) = (
        t.path().join("out.tif"),
        t.path().join("state"),
        t.path().join("zones.gpkg"),
    );
    let clean_zones = || clean_zones(&sc, &[]);
    let run = |name: &str, zones: bool| {
        let j = t.path().join(format!("{name}.json"));
        let mut a = vec!["--summary", s(&j), "-q"];
        if zones {
            a.extend(["--zones", s(&z)]);
        }
        let o = detect(&sc, &out, Some(&st), &a);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        summary(&j)
    };
    run("s0", false);
    edit(
        &sc.join("dsm").join("dsm_2_0.tif"),
        "np.where((y > 20) & (y < 60) & (x > 20) & (x < 60), a + 5.0, a)",
    );
    // The kept raster holds every tile but without the keys kept zones are checked by.
    let with_zones = run("s1", true);
    assert_eq!(with_zones["class_tiles_kept"].as_u64(), Some(0));
    assert_eq!(zone_features(&z), clean_zones());
    edit(
        &sc.join("dsm").join("dsm_0_1.tif"),
        "np.where((y > 100) & (y < 140) & (x > 200) & (x < 260), a - 3.0, a)",
    );
    let again = run("s2", true);
    assert!(again["class_tiles_kept"].as_u64().unwrap() > 0);
    assert_eq!(zone_features(&z), clean_zones());
    assert_eq!(read_u8(&out).2, clean(&sc, &[]));
}

/// The direct reader's layouts of a mosaic's files are kept in the state folder: a rerun opens
/// only the files that changed, and a file rewritten with another layout, a damaged layouts
/// file or a kept VRT not used (a sidecar added) all read the files again; every map is the
/// clean run's.
#[test]
fn kept_layouts_describe_only_unchanged_files() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "23");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let rerun = |what: &str| {
        let o = detect(&sc, &out, Some(&st), &["-v"]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{what}: {err}");
        assert_eq!(read_u8(&out).2, clean(&sc, &[]), "{what}: {err}");
        err
    };
    let said = |err: &str, role: &str, kept: usize, read: usize| {
        err.contains(&format!(
            "{role}: {kept} files' layouts kept from the state, {read} read"
        ))
    };
    let err = rerun("first run");
    assert!(said(&err, "DSM", 0, 9) && said(&err, "DTM", 0, 9), "{err}");
    let kept = st.join("layouts-dsm.json");
    assert!(kept.is_file());

    // New heights in one file: it alone is read again.
    edit(&sc.join("dsm").join("dsm_1_1.tif"), "a + 1.5 * (x > y)");
    let err = rerun("new heights");
    assert!(said(&err, "DSM", 8, 1) && said(&err, "DTM", 9, 0), "{err}");

    // The same file rewritten uncompressed, in the same blocks: the VRT is the same, the
    // layout another (the kept one would decode garbage), and the file alone is read again.
    let dsm_1_1 = sc.join("dsm").join("dsm_1_1.tif");
    let copy = t.path().join("copy.tif");
    let rewrite = |options: &[&str]| {
        let mut a = vec!["-q"];
        for o in options {
            a.extend(["-co", o]);
        }
        a.extend([s(&dsm_1_1), s(&copy)]);
        sh("gdal_translate", &a);
        std::fs::rename(&copy, &dsm_1_1).unwrap();
    };
    rewrite(&[
        "TILED=YES",
        "BLOCKXSIZE=512",
        "BLOCKYSIZE=512",
        "COMPRESS=NONE",
    ]);
    let err = rerun("uncompressed");
    assert!(
        err.contains("DSM: the mosaic's VRT kept from the state") && said(&err, "DSM", 8, 1),
        "{err}"
    );
    // In 64-px blocks: another VRT, built again, and every file read again.
    rewrite(&[
        "TILED=YES",
        "BLOCKXSIZE=64",
        "BLOCKYSIZE=64",
        "COMPRESS=DEFLATE",
    ]);
    let err = rerun("another layout");
    assert!(said(&err, "DSM", 0, 9), "{err}");

    // A damaged layouts file (a block's offset moved, the JSON still parses): not used.
    let text = std::fs::read_to_string(&kept).unwrap();
    let at = text.find("[[").expect("extents");
    let digit = text[at..].find(|c: char| c.is_ascii_digit()).unwrap() + at;
    let mut bytes = text.into_bytes();
    bytes[digit] = if bytes[digit] == b'9' {
        b'1'
    } else {
        bytes[digit] + 1
    };
    std::fs::write(&kept, bytes).unwrap();
    edit(&sc.join("dsm").join("dsm_0_0.tif"), "a - 1.5 * (x > y)");
    let err = rerun("damaged layouts");
    assert!(said(&err, "DSM", 0, 9), "{err}");

    // A sidecar beside an unchanged file: the kept VRT is not used, nor the layouts.
    std::fs::write(
        sc.join("dtm").join("dtm_2_2.tif.aux.xml"),
        "<PAMDataset><Metadata><MDI key=\"NOTE\">x</MDI></Metadata></PAMDataset>",
    )
    .unwrap();
    let err = rerun("a sidecar");
    assert!(said(&err, "DTM", 0, 9) && said(&err, "DSM", 9, 0), "{err}");
}

/// Swaps the `<DstRect>`s of the sources of `a` and `b` in the VRT at `vrt`: the VRT then
/// paints each where the other's georeferencing says it lies.
fn swap_placements(vrt: &Path, a: &str, b: &str) {
    let text = std::fs::read_to_string(vrt).unwrap();
    let dst = |name: &str| {
        let at = text
            .find(name)
            .unwrap_or_else(|| panic!("{name} in {text}"));
        let start = text[at..].find("<DstRect").unwrap() + at;
        let end = text[start..].find("/>").unwrap() + start + 2;
        (start, end)
    };
    let ((a0, a1), (b0, b1)) = (dst(a), dst(b));
    assert!(a1 < b0, "{a} before {b}");
    let swapped = format!(
        "{}{}{}{}{}",
        &text[..a0],
        &text[b0..b1],
        &text[a1..b0],
        &text[a0..a1],
        &text[b1..]
    );
    std::fs::write(vrt, swapped).unwrap();
}

#[test]
fn a_vrt_given_as_such_reruns_like_a_folder_mosaic() {
    let t = tempfile::tempdir().unwrap();
    let sc = square_scene(t.path(), "5");
    let (out, st, z) = (
        t.path().join("out.tif"),
        t.path().join("state"),
        t.path().join("zones.gpkg"),
    );
    let (dsm, dtm) = (sc.join("dsm.vrt"), sc.join("dtm.vrt"));
    let go = |out: &Path, state: Option<&Path>, zones: &Path| {
        let sj = out.with_extension("json");
        let extra = [
            "--zones",
            s(zones),
            "--min-area",
            "4",
            "-v",
            "--summary",
            s(&sj),
        ];
        let a = model_args((&dsm, &dtm), out, state, Some("200"), &extra);
        let o = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{err}");
        (summary(&sj)["tiles_computed"].as_u64().unwrap(), err)
    };
    // Each rerun's map and zones are a clean run's (no state) on the same VRTs.
    let same_as_clean = |what: &str| {
        let d = tempfile::tempdir().unwrap();
        let (co, cz) = (d.path().join("c.tif"), d.path().join("c.gpkg"));
        go(&co, None, &cz);
        let (a, b) = (read_u8(&out).2, read_u8(&co).2);
        let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        assert!(
            a.len() == b.len() && differ == 0,
            "{what}: {differ} pixels differ"
        );
        assert_eq!(zone_features(&z), zone_features(&cz), "{what}");
    };
    let said = |err: &str, role: &str, kept: usize, read: usize| {
        err.contains(&format!(
            "{role}: {kept} files' layouts kept from the state, {read} read"
        ))
    };
    // The CRS: read through PROJ once, then kept for the VRTs' `<SRS>` elements (GDAL opens a
    // copy of each VRT without it, its sources named from anywhere).
    let kept = |err: &str| {
        ["DSM", "DTM"].map(|r| err.contains(&format!("{r}: the CRS kept from the state")))
    };
    let (n, err) = go(&out, Some(&st), &z);
    assert_eq!(n, 36);
    assert!(said(&err, "DSM", 0, 9) && said(&err, "DTM", 0, 9), "{err}");
    assert_eq!(kept(&err), [false, false], "{err}");
    assert!(st.join("crs-dsm.json").is_file() && st.join("crs-dtm.json").is_file());

    // As for the folder (`a_changed_file_recomputes_the_tiles_it_covers_and_the_rings_it_
    // reaches`): inside dsm_1_1, its 4 tiles; on its left column, the left tile's ring too.
    // The changed file alone has its layout read again.
    let dsm_1_1 = sc.join("dsm").join("dsm_1_1.tif");
    for (i, (expr, want)) in [
        (
            "np.where((y > 50) & (y < 100) & (x > 50) & (x < 100), a + 6.0, a)",
            4,
        ),
        ("np.where((y > 50) & (y < 100) & (x == 0), a + 6.0, a)", 5),
    ]
    .into_iter()
    .enumerate()
    {
        edit(&dsm_1_1, expr);
        let (n, err) = go(&out, Some(&st), &z);
        assert_eq!(n, want, "change {i}: {err}");
        assert!(said(&err, "DSM", 8, 1) && said(&err, "DTM", 9, 0), "{err}");
        assert_eq!(kept(&err), [true, true], "{err}");
        assert!(crs_of(&out, 27700).1, "change {i}");
        same_as_clean(&format!("change {i}"));
    }

    // A sidecar beside an unchanged file (GDAL may read that file otherwise): no kept layout
    // of that model is used.
    std::fs::write(
        sc.join("dtm").join("dtm_2_2.tif.aux.xml"),
        "<PAMDataset><Metadata><MDI key=\"NOTE\">x</MDI></Metadata></PAMDataset>",
    )
    .unwrap();
    edit(&dsm_1_1, "a - 1.0 * (x > y)");
    let (_, err) = go(&out, Some(&st), &z);
    assert!(said(&err, "DTM", 0, 9) && said(&err, "DSM", 8, 1), "{err}");
    same_as_clean("a sidecar");

    // VRTs painting two files where their georeferencing does not place them: a change to
    // one recomputes the tiles where it is painted (by its georeferencing, the other corner's
    // tiles would be recomputed and these kept stale).
    for (vrt, m) in [(&dsm, "dsm"), (&dtm, "dtm")] {
        swap_placements(vrt, &format!("{m}_0_0.tif"), &format!("{m}_2_2.tif"));
    }
    let (n, _) = go(&out, Some(&st), &z);
    assert_eq!(n, 36, "a changed VRT recomputes every tile");
    same_as_clean("swapped");
    edit(
        &sc.join("dsm").join("dsm_0_0.tif"),
        "np.where((y > 50) & (y < 100) & (x > 50) & (x < 100), a + 6.0, a)",
    );
    let (n, err) = go(&out, Some(&st), &z);
    assert_eq!(n, 4, "{err}");
    same_as_clean("a swapped file changed");

    // The VRTs say another CRS (the files' grid unchanged): read again, every tile recomputed,
    // the outputs in it; the next run takes it from the state.
    let utm = Command::new("/usr/bin/python3")
        .args([
            "-c",
            "from osgeo import osr\ns = osr.SpatialReference()\ns.ImportFromEPSG(32630)\nprint(s.ExportToWkt())",
        ])
        .output()
        .unwrap();
    let utm = String::from_utf8(utm.stdout).unwrap();
    for vrt in [&dsm, &dtm] {
        let text = std::fs::read_to_string(vrt).unwrap();
        let (a, b) = (text.find("<SRS").unwrap(), text.find("</SRS>").unwrap() + 6);
        let srs = format!("<SRS dataAxisToSRSAxisMapping=\"1,2\">{}</SRS>", utm.trim());
        std::fs::write(vrt, format!("{}{srs}{}", &text[..a], &text[b..])).unwrap();
    }
    let (n, err) = go(&out, Some(&st), &z);
    assert_eq!((n, kept(&err)), (36, [false, false]), "{err}");
    assert!(crs_of(&out, 32630).1, "the output is in the VRTs' new CRS");
    same_as_clean("another CRS");
    edit(&dsm_1_1, "a + 1.0 * (x > y)");
    let (_, err) = go(&out, Some(&st), &z);
    assert_eq!(kept(&err), [true, true], "{err}");
    assert!(crs_of(&out, 32630).1);
    same_as_clean("another CRS, kept");

    // The VRTs named relative to the working folder, or in it: their copies still find the
    // sources.
    for (i, (cwd, folder)) in [(t.path(), "scene/"), (sc.as_path(), "")]
        .into_iter()
        .enumerate()
    {
        edit(
            &dsm_1_1,
            &format!("a + {} * (x > y)", 1 - 2 * (i as i32 % 2)),
        );
        let (dsm, dtm) = (format!("{folder}dsm.vrt"), format!("{folder}dtm.vrt"));
        let o = Command::new(common::bin())
            .current_dir(cwd)
            .args(["detect", "--dsm", &dsm, "--dtm", &dtm])
            .args(["--out", s(&out), "--zones", s(&z), "--min-area", "4"])
            .args(["--tile-size", "200", "-v", "--state", s(&st)])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{err}");
        assert_eq!(kept(&err), [true, true], "{err}");
        same_as_clean(&format!("relative names {i}"));
    }

    // The VRTs reached through symlinks in a folder holding other files of the same names:
    // their sources are named from the VRTs' own folder, as GDAL names them.
    let linked = t.path().join("linked");
    for m in ["dsm", "dtm"] {
        std::fs::create_dir_all(linked.join(m)).unwrap();
        for e in std::fs::read_dir(sc.join(m)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_none_or(|x| x != "tif") {
                continue;
            }
            std::fs::copy(&p, linked.join(m).join(p.file_name().unwrap())).unwrap();
            edit(&linked.join(m).join(p.file_name().unwrap()), "a + 40.0");
        }
        let to = format!("../scene/{m}.vrt");
        std::os::unix::fs::symlink(to, linked.join(format!("{m}.vrt"))).unwrap();
    }
    edit(&dsm_1_1, "a + 1.0 * (x > y)");
    let (ld, lt) = (linked.join("dsm.vrt"), linked.join("dtm.vrt"));
    let o = run(&[
        "detect",
        "--dsm",
        s(&ld),
        "--dtm",
        s(&lt),
        "--out",
        s(&out),
        "--zones",
        s(&z),
        "--min-area",
        "4",
        "--tile-size",
        "200",
        "-v",
        "--state",
        s(&st),
    ]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "{err}");
    assert_eq!(kept(&err), [true, true], "{err}");
    same_as_clean("through symlinks");
}

/// What GDAL reads besides the files named are inputs too: a nested VRT's files (GDAL lists
/// the nested VRT, not its sources) and a sidecar beside a file (here a PAM `.aux.xml` that
/// makes one of a tile's heights its nodata). A change to either is not `up to date`: the
/// rerun is the clean run's map.
#[test]
fn a_nested_vrts_files_and_a_files_sidecar_are_inputs_too() {
    let t = tempfile::tempdir().unwrap();
    let sc = scene(t.path(), "31");
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let cell = |f: &Path| {
        let o = Command::new("/usr/bin/python3")
            .args([
                "-c",
                &format!(
                    "from osgeo import gdal\nprint(repr(float(gdal.Open('{}').ReadAsArray()[60, 60])))",
                    s(f)
                ),
            ])
            .output()
            .unwrap();
        String::from_utf8(o.stdout).unwrap().trim().to_string()
    };
    // The run that makes the state for `args` (the models), then a rerun after a change.
    let first = |args: &[&str]| {
        let o = run(&[
            &["detect"],
            args,
            &["--out", s(&out), "--state", s(&st), "-q"],
        ]
        .concat());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let rerun = |args: &[&str], what: &str| {
        let mut a = vec!["detect"];
        a.extend_from_slice(args);
        let o = run(&[&a[..], &["--out", s(&out), "--state", s(&st), "-v"]].concat());
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{what}: {err}");
        assert!(!err.contains("up to date"), "{what}: {err}");
        let d = tempfile::tempdir().unwrap();
        let c = d.path().join("c.tif");
        run_ok(&[&a[..], &["--out", s(&c), "-q"]].concat());
        assert_eq!(read_u8(&out).2, read_u8(&c).2, "{what}: {err}");
    };
    // A sidecar beside a file of a folder mosaic, added then removed.
    let folders = [
        "--dsm",
        &*sc.join("dsm").to_string_lossy(),
        "--dtm",
        &*sc.join("dtm").to_string_lossy(),
    ]
    .map(String::from);
    let folders: Vec<&str> = folders.iter().map(String::as_str).collect();
    first(&folders);
    let tile = sc.join("dsm").join("dsm_1_1.tif");
    let aux = sc.join("dsm").join("dsm_1_1.tif.aux.xml");
    let pam = format!(
        "<PAMDataset><PAMRasterBand band=\"1\"><NoDataValue>{}</NoDataValue></PAMRasterBand></PAMDataset>",
        cell(&tile)
    );
    std::fs::write(&aux, pam).unwrap();
    rerun(&folders, "a sidecar added");
    std::fs::remove_file(&aux).unwrap();
    rerun(&folders, "a sidecar removed");

    // A VRT of a VRT and files: a file behind the nested one changed.
    let (mut outer, mut inner) = (Vec::new(), Vec::new());
    for m in ["dsm", "dtm"] {
        let files: Vec<String> = (0..3)
            .flat_map(|y| (0..3).map(move |x| (x, y)))
            .map(|(x, y)| s(&sc.join(m).join(format!("{m}_{y}_{x}.tif"))).to_string())
            .collect();
        let (i, o) = (
            sc.join(format!("{m}_inner.vrt")),
            sc.join(format!("{m}_outer.vrt")),
        );
        let mut a = vec!["-q", s(&i)];
        a.extend(files[..6].iter().map(String::as_str));
        sh("gdalbuildvrt", &a);
        let mut a = vec!["-q", s(&o), s(&i)];
        a.extend(files[6..].iter().map(String::as_str));
        sh("gdalbuildvrt", &a);
        inner.push(i);
        outer.push(o);
    }
    let vrts = ["--dsm", s(&outer[0]), "--dtm", s(&outer[1])];
    first(&vrts);
    edit(
        &tile,
        "np.where((y > 50) & (y < 100) & (x > 50) & (x < 100), a + 6.0, a)",
    );
    rerun(&vrts, "a file behind a nested VRT");
}

/// A VRT given as such that scales its sources (a scale of 1: the same heights, but not a
/// plain paste for the direct reader) and paints two files where their georeferencing does
/// not place them: a change to one recomputes the tiles where it is painted, not only those
/// where its georeferencing says it lies.
#[test]
fn a_vrt_that_does_more_than_paste_keys_the_tiles_where_it_paints_a_file() {
    let t = tempfile::tempdir().unwrap();
    let sc = square_scene(t.path(), "7");
    let (dsm, dtm) = (sc.join("dsm.vrt"), sc.join("dtm.vrt"));
    for (vrt, m) in [(&dsm, "dsm"), (&dtm, "dtm")] {
        let text = std::fs::read_to_string(vrt).unwrap();
        let scaled = text.replace(
            "</ComplexSource>",
            "<ScaleRatio>1</ScaleRatio></ComplexSource>",
        );
        assert_ne!(scaled, text);
        std::fs::write(vrt, scaled).unwrap();
        swap_placements(vrt, &format!("{m}_0_0.tif"), &format!("{m}_2_2.tif"));
    }
    let (out, st) = (t.path().join("out.tif"), t.path().join("state"));
    let go = |out: &Path, state: Option<&Path>| {
        let a = model_args((&dsm, &dtm), out, state, Some("200"), &["-q"]);
        let o = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    go(&out, Some(&st));
    edit(
        &sc.join("dsm").join("dsm_0_0.tif"),
        "np.where((y > 50) & (y < 150) & (x > 50) & (x < 150), a + 8.0, a)",
    );
    go(&out, Some(&st));
    let c = t.path().join("clean.tif");
    go(&c, None);
    let (a, b) = (read_u8(&out).2, read_u8(&c).2);
    let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    assert_eq!(differ, 0, "pixels differing from a clean run");
}
