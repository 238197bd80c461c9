//! The direct GeoTIFF reader (`tiff` + `blocks`) against GDAL's own `RasterIO` on the same
//! files: every window of every tile grid must hold the same bits, for every layout the direct
//! reader takes, and the layouts it does not take must fall back to `RasterIO`.

mod common;

use std::path::{Path, PathBuf};

use common::{bin, data, read_u8, sh};
use landing_sites::engine::Reader;
use landing_sites::grid::TileGrid;
use landing_sites::io::{resolve, GdalReader};

const W: usize = 301;
const H: usize = 217;
const NODATA: f64 = -9999.0;

/// A Float32 raster with relief, noise, NaNs, a block-aligned nodata square and a zero square
/// (so sparse files have blocks left unwritten), as an uncompressed GeoTIFF.
fn base(dir: &Path) -> PathBuf {
    base_sized(dir, W, H)
}

/// [`base`] of any size (its squares stay where they are).
fn base_sized(dir: &Path, w: usize, h: usize) -> PathBuf {
    let path = dir.join(format!("base-{w}x{h}.tif"));
    let mut values = vec![0f32; w * h];
    let mut seed = 7u64;
    for y in 0..h {
        for x in 0..w {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = (seed >> 40) as f32 / (1u64 << 24) as f32;
            let v = 100.0 + (x as f32 * 0.05).sin() * 20.0 + y as f32 * 0.3 + noise;
            values[y * w + x] = match (x, y) {
                (64..=191, 64..=127) => NODATA as f32,
                (192..=255, 128..=191) => 0.0,
                _ if (x * 7 + y * 13) % 97 == 0 => f32::NAN,
                _ => v,
            };
        }
    }
    let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver
        .create_with_band_type::<f32, _>(&path, w, h, 1)
        .unwrap();
    ds.set_geo_transform(&[400000.0, 1.0, 0.0, 300000.0, 0.0, -1.0])
        .unwrap();
    let mut band = ds.rasterband(1).unwrap();
    band.set_no_data_value(Some(NODATA)).unwrap();
    let mut buf = gdal::raster::Buffer::new((w, h), values);
    band.write((0, 0), (w, h), &mut buf).unwrap();
    path
}

/// How many files a direct reader of `path` reads.
fn direct_files(path: &Path) -> usize {
    let tmp = tempfile::tempdir().unwrap();
    let info = resolve("DSM", path.to_str().unwrap(), tmp.path()).unwrap();
    GdalReader::open(&info, true).unwrap().direct_files()
}

/// Every window of grids with several tile sizes, read both ways, must be bit-identical.
fn assert_same_windows(path: &Path, expect_direct: bool, what: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let info = resolve("DSM", path.to_str().unwrap(), tmp.path()).unwrap();
    let mut direct = GdalReader::open(&info, true).unwrap();
    let mut gdal = GdalReader::open(&info, false).unwrap();
    assert_eq!(
        direct.is_direct(),
        expect_direct,
        "{what}: direct path taken?"
    );
    assert!(!gdal.is_direct());
    for tile in [50, 64, 97, 400] {
        let grid = TileGrid::new(info.width, info.height, tile).unwrap();
        for id in grid.reading_order(128) {
            let window = grid.window(id);
            let (pw, ph) = window.padded_size();
            let (mut a, mut b) = (vec![f64::NAN; pw * ph], vec![f64::NAN; pw * ph]);
            direct.read(&window, &mut a).unwrap();
            gdal.read(&window, &mut b).unwrap();
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                assert!(
                    x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                    "{what}, tile {tile}, window {id:?}, pixel {i}: direct {x} vs RasterIO {y}"
                );
            }
        }
    }
}

#[test]
fn direct_reads_equal_rasterio_for_every_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let src = base(tmp.path());
    let s = src.to_str().unwrap();
    // (name, gdal_translate arguments, whether the direct reader takes it)
    let variants: &[(&str, &str, bool)] = &[
        ("national tiles", "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES -co BLOCKXSIZE=64 -co BLOCKYSIZE=64", true),
        ("deflate, no predictor", "-co COMPRESS=DEFLATE -co TILED=YES -co BLOCKXSIZE=128 -co BLOCKYSIZE=32", true),
        ("uncompressed strips", "-co BLOCKYSIZE=10", true),
        ("deflate strips, predictor", "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co BLOCKYSIZE=16", true),
        ("sparse tiles", "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES -co BLOCKXSIZE=64 -co BLOCKYSIZE=64 -co SPARSE_OK=TRUE", true),
        ("sparse tiles, no nodata", "-a_nodata none -co COMPRESS=DEFLATE -co TILED=YES -co BLOCKXSIZE=64 -co BLOCKYSIZE=64 -co SPARSE_OK=TRUE", true),
        ("no nodata", "-a_nodata none -co COMPRESS=DEFLATE -co PREDICTOR=3", true),
        // One block for the whole raster: its block tables sit in their directory entries.
        ("one tile larger than the raster", "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES -co BLOCKXSIZE=512 -co BLOCKYSIZE=512", true),
        ("one strip", "-co COMPRESS=DEFLATE -co BLOCKYSIZE=4096", true),
        ("strips, BigTIFF", "-co BIGTIFF=YES -co BLOCKYSIZE=10", true),
        ("one strip, BigTIFF", "-co BIGTIFF=YES -co COMPRESS=DEFLATE -co BLOCKYSIZE=4096", true),
        // GDAL shows one uncompressed strip as blocks of a few rows: left to GDAL.
        ("one uncompressed strip", "-co BLOCKYSIZE=4096", false),
        ("two tiles, BigTIFF", "-co BIGTIFF=YES -co TILED=YES -co BLOCKXSIZE=512 -co BLOCKYSIZE=256", true),
        ("two bands, band-interleaved", "-b 1 -b 1 -co INTERLEAVE=BAND -co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES", true),
        ("two bands, pixel-interleaved", "-b 1 -b 1 -co INTERLEAVE=PIXEL -co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES", false),
        ("big-endian", "-co ENDIANNESS=BIG -co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES", false),
        ("LZW", "-co COMPRESS=LZW -co PREDICTOR=3 -co TILED=YES", false),
        ("Float64", "-ot Float64 -co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES", false),
    ];
    for (i, (name, args, direct)) in variants.iter().enumerate() {
        let out = tmp.path().join(format!("v{i}.tif"));
        let mut a = vec!["-q"];
        a.extend(args.split_whitespace());
        a.extend([s, out.to_str().unwrap()]);
        sh("gdal_translate", &a);
        assert_same_windows(&out, *direct, name);
    }
    // The real fixtures: uncompressed strips, Float32 and Float64.
    for f in [
        "umep_goteborg_kronenhuset/DSM_KRbig.tif",
        "umep_gvc/DEM_GVC_1m.tif",
        "umep_athens/DSM.tif",
    ] {
        let single = !f.contains("athens");
        assert_same_windows(&data(f), single, f);
    }
}

/// `src` stored as national tiles are (DEFLATE, floating-point predictor), in 64-px blocks.
fn national_tiles(src: &Path, out: &Path) {
    let co = [
        "COMPRESS=DEFLATE",
        "PREDICTOR=3",
        "TILED=YES",
        "BLOCKXSIZE=64",
        "BLOCKYSIZE=64",
    ];
    let mut args = vec!["-q"];
    for c in &co {
        args.extend(["-co", c]);
    }
    args.extend([src.to_str().unwrap(), out.to_str().unwrap()]);
    sh("gdal_translate", &args);
}

#[test]
fn a_truncated_file_is_a_runtime_error_not_garbage() {
    let tmp = tempfile::tempdir().unwrap();
    let src = base(tmp.path());
    let full = tmp.path().join("full.tif");
    national_tiles(&src, &full);
    // One block larger than the raster: its block tables sit in their directory entries.
    let one = tmp.path().join("one.tif");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let co =
        "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES -co BLOCKXSIZE=512 -co BLOCKYSIZE=512";
    let mut args: Vec<String> = vec!["-q".into()];
    args.extend(co.split_whitespace().map(String::from));
    args.extend([s(&src), s(&one)]);
    sh(
        "gdal_translate",
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
    );
    for (i, full) in [full, one].iter().enumerate() {
        // Cut the file in the middle of its block data; the header and offsets stay readable.
        let bytes = std::fs::read(full).unwrap();
        let cut = tmp.path().join(format!("cut{i}.tif"));
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        // Its block tables point past the end of the file: refused when opened, before any work.
        let err = resolve("DSM", cut.to_str().unwrap(), tmp.path()).unwrap_err();
        let msg = err.to_string();
        assert_eq!(err.exit_code(), 2, "{msg}");
        assert!(
            msg.contains(&format!("cut{i}.tif"))
                && (msg.contains("truncated") || msg.contains("damaged")),
            "{msg}"
        );
    }
}

#[test]
fn detect_gives_the_same_map_with_and_without_direct_reads() {
    let tmp = tempfile::tempdir().unwrap();
    let mut paths = vec![];
    for (m, f) in [
        ("dsm", "umep_goteborg_kronenhuset/DSM_KRbig.tif"),
        ("dtm", "umep_goteborg_kronenhuset/DEM_KRbig.tif"),
    ] {
        let out = tmp.path().join(format!("{m}.tif"));
        national_tiles(&data(f), &out);
        paths.push(out);
    }
    let mut maps = vec![];
    for (direct, tile) in [("1", "50"), ("0", "50"), ("1", "1024")] {
        let out = tmp.path().join(format!("z{direct}{tile}.tif"));
        let o = std::process::Command::new(bin())
            .env("LANDING_SITES_DIRECT_READ", direct)
            .args(["detect", "-q", "--tile-size", tile, "--dsm"])
            .arg(&paths[0])
            .arg("--dtm")
            .arg(&paths[1])
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        maps.push(read_u8(&out));
    }
    assert!(maps[0].2.contains(&1), "some landing pixels");
    assert_eq!(maps[0], maps[1], "direct vs RasterIO");
    assert_eq!(maps[0], maps[2], "tile sizes");
}

/// `gdal_translate -srcwin` of the base: one tile of a mosaic, its values raised by `add`
/// (nodata stays nodata) so that overlapping tiles tell which one painted a pixel.
fn piece(src: &Path, out: &Path, win: [usize; 4], add: u32) {
    let w = win.map(|v| v.to_string());
    let (lo, hi) = (add.to_string(), (add + 1).to_string());
    sh(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            &w[0],
            &w[1],
            &w[2],
            &w[3],
            "-scale",
            "0",
            "1",
            &lo,
            &hi,
            "-ot",
            "Float32",
            "-co",
            "COMPRESS=DEFLATE",
            "-co",
            "PREDICTOR=3",
            "-co",
            "TILED=YES",
            "-co",
            "BLOCKXSIZE=32",
            "-co",
            "BLOCKYSIZE=32",
            src.to_str().unwrap(),
            out.to_str().unwrap(),
        ],
    );
}

#[test]
fn direct_mosaics_equal_rasterio_for_every_vrt_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let src = base(t);
    let p = |n: &str| t.join(n);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    // Four tiles with a gap, and two that overlap each other.
    piece(&src, &p("a.tif"), [0, 0, 160, 120], 0);
    piece(&src, &p("b.tif"), [160, 0, 141, 120], 0);
    piece(&src, &p("c.tif"), [0, 120, 150, 97], 0);
    piece(&src, &p("d.tif"), [100, 60, 150, 100], 1000);
    piece(&src, &p("e.tif"), [120, 90, 181, 127], 2000);
    let vrt = |name: &str, extra: &[&str], files: &[&str]| {
        let mut args = vec!["-q".to_string()];
        args.extend(extra.iter().map(|a| a.to_string()));
        args.push(s(&p(name)));
        args.extend(files.iter().map(|f| s(&p(f))));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        sh("gdalbuildvrt", &args);
        p(name)
    };
    let cases: Vec<(PathBuf, bool, &str)> = vec![
        (
            vrt("tiles.vrt", &[], &["a.tif", "b.tif", "c.tif"]),
            true,
            "tiles with a gap",
        ),
        (
            vrt("overlap.vrt", &[], &["a.tif", "d.tif", "e.tif", "c.tif"]),
            true,
            "overlapping tiles, nodata transparent",
        ),
        (
            vrt("overlap-rev.vrt", &[], &["e.tif", "d.tif", "a.tif"]),
            true,
            "overlapping tiles, other order",
        ),
        (
            vrt(
                "no-srcnodata.vrt",
                &["-srcnodata", "None"],
                &["a.tif", "d.tif", "e.tif"],
            ),
            true,
            "sources without <NODATA>",
        ),
        (
            vrt(
                "no-nodata.vrt",
                &["-srcnodata", "None", "-vrtnodata", "None"],
                &["a.tif", "e.tif"],
            ),
            true,
            "no nodata at all: gaps are 0",
        ),
        (
            vrt(
                "other-nodata.vrt",
                &["-vrtnodata", "5"],
                &["a.tif", "e.tif"],
            ),
            true,
            "VRT nodata differs from the sources'",
        ),
        (
            vrt(
                "extent.vrt",
                &["-te", "400020", "299800", "400280", "299990"],
                &["a.tif", "b.tif", "c.tif", "e.tif"],
            ),
            true,
            "VRT extent cuts the sources",
        ),
        (
            vrt("resampled.vrt", &["-tr", "2", "2"], &["a.tif", "b.tif"]),
            false,
            "resampled",
        ),
    ];
    for (path, direct, what) in &cases {
        assert_same_windows(path, *direct, what);
    }
    // Nested VRTs: wrappers of each tile behind a mosaic, as the benchmark builds them.
    for f in ["a", "b", "c"] {
        sh(
            "gdal_translate",
            &[
                "-q",
                "-of",
                "VRT",
                &s(&p(&format!("{f}.tif"))),
                &s(&p(&format!("w{f}.vrt"))),
            ],
        );
    }
    let nested = vrt("nested.vrt", &[], &["wa.vrt", "wb.vrt", "wc.vrt"]);
    assert_same_windows(&nested, true, "nested VRTs");
    assert_eq!(direct_files(&nested), 3, "one file behind each wrapper");
    // Wrappers of one file, placed side by side (as the benchmark's mosaic): read as one file.
    let mut same = vec![];
    for (i, x0) in [400000, 400301].into_iter().enumerate() {
        let w = p(&format!("same{i}.vrt"));
        let (x1, y1) = ((x0 + 301).to_string(), (300000 - 217).to_string());
        sh(
            "gdal_translate",
            &[
                "-q",
                "-of",
                "VRT",
                "-a_ullr",
                &x0.to_string(),
                "300000",
                &x1,
                &y1,
                &s(&src),
                &s(&w),
            ],
        );
        same.push(format!("same{i}.vrt"));
    }
    let same: Vec<&str> = same.iter().map(String::as_str).collect();
    let twice = vrt("twice.vrt", &[], &same);
    assert_same_windows(&twice, true, "one file twice");
    assert_eq!(
        direct_files(&twice),
        1,
        "the same file is decoded through one reader"
    );
    // A nested mosaic whose sources overlap, referenced with <NODATA>: not flattened.
    let inner = vrt("inner.vrt", &[], &["a.tif", "d.tif"]);
    let outer = vrt(
        "outer.vrt",
        &[],
        &[inner.file_name().unwrap().to_str().unwrap(), "c.tif"],
    );
    assert_same_windows(&outer, false, "nested overlap under <NODATA>");
    let plain = vrt(
        "plain-outer.vrt",
        &["-srcnodata", "None"],
        &["inner.vrt", "c.tif"],
    );
    assert_same_windows(&plain, true, "nested overlap without <NODATA>");
    // Scaled sources and sources of other formats are left to GDAL.
    sh(
        "gdal_translate",
        &[
            "-q",
            "-of",
            "VRT",
            "-scale",
            "0",
            "200",
            "0",
            "100",
            "-ot",
            "Float32",
            &s(&p("a.tif")),
            &s(&p("scaled.vrt")),
        ],
    );
    assert_same_windows(&p("scaled.vrt"), false, "scaled source");
    sh(
        "gdal_translate",
        &[
            "-q",
            "-co",
            "COMPRESS=LZW",
            &s(&p("b.tif")),
            &s(&p("b-lzw.tif")),
        ],
    );
    let lzw = vrt("lzw.vrt", &[], &["a.tif", "b-lzw.tif"]);
    assert_same_windows(&lzw, false, "a source the direct reader does not take");
}

#[test]
fn a_wide_mosaic_of_many_files_paints_across_index_squares() {
    // Pieces are indexed by 2048-pixel squares: files and windows that straddle them.
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let (w, h) = (4700, 90);
    let src = base_sized(t, w, h);
    let mut files = vec![];
    for (i, x) in (0..w).step_by(470).enumerate() {
        let f = t.join(format!("t{i}.tif"));
        piece(&src, &f, [x, 0, 470.min(w - x), h], 0);
        files.push(f.to_str().unwrap().to_string());
    }
    // One more, overlapping a square's edge, painted last with other values.
    let over = t.join("over.tif");
    piece(&src, &over, [1900, 10, 300, 60], 3000);
    files.push(over.to_str().unwrap().to_string());
    let vrt = t.join("wide.vrt");
    let mut args = vec!["-q".to_string(), vrt.to_str().unwrap().to_string()];
    args.extend(files);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    sh("gdalbuildvrt", &args);
    assert_same_windows(&vrt, true, "wide mosaic");
}

/// A VRT reached through a symlink in another folder names its relative sources from its own
/// folder, as GDAL does (the VRT driver follows the link), not from the link's: there, files of
/// the same names hold other heights, and the direct reader must not take them.
#[test]
fn a_symlinked_vrt_reads_its_own_files_not_the_links_neighbours() {
    let t = tempfile::tempdir().unwrap();
    let src = base(t.path());
    let (real, link) = (t.path().join("real"), t.path().join("link"));
    std::fs::create_dir_all(&real).unwrap();
    std::fs::create_dir_all(&link).unwrap();
    for (dir, add) in [(&real, 0), (&link, 50)] {
        piece(&src, &dir.join("a.tif"), [0, 0, 150, H], add);
        piece(&src, &dir.join("b.tif"), [150, 0, W - 150, H], add);
    }
    let vrt = real.join("m.vrt");
    let (a, b) = (real.join("a.tif"), real.join("b.tif"));
    sh(
        "gdalbuildvrt",
        &[
            "-q",
            vrt.to_str().unwrap(),
            a.to_str().unwrap(),
            b.to_str().unwrap(),
        ],
    );
    let text = std::fs::read_to_string(&vrt).unwrap();
    assert!(text.contains("relativeToVRT=\"1\">a.tif"), "{text}");
    let linked = link.join("m.vrt");
    std::os::unix::fs::symlink("../real/m.vrt", &linked).unwrap();
    assert_same_windows(&linked, true, "a symlinked VRT");
}
