//! Damaged and hostile GeoTIFFs, differentially: a generator patches tags, block tables and
//! bytes of real-layout files and truncates them, and every window must either fail on both the
//! direct reader and GDAL's own `RasterIO`, or give bit-identical pixels — or be refused by the
//! direct reader as damaged where GDAL reads something (never the other way round: nothing
//! GDAL refuses is read, and nothing is read differently). The cases that once
//! gave a silently wrong map are kept below as named tests (the corpus); proptest keeps any new
//! failure in `tests/hostile.proptest-regressions`.

mod common;

use std::path::{Path, PathBuf};

use common::sh;
use landing_sites::engine::Reader;
use landing_sites::grid::TileGrid;
use landing_sites::io::{resolve, GdalReader};
use proptest::prelude::*;

const W: usize = 150;
const H: usize = 110;

/// A Float32 raster with relief, NaNs and a nodata square, as an uncompressed GeoTIFF.
fn base(dir: &Path) -> PathBuf {
    let path = dir.join("base.tif");
    if path.exists() {
        return path;
    }
    let mut values = vec![0f32; W * H];
    for y in 0..H {
        for x in 0..W {
            values[y * W + x] = match (x, y) {
                (64..=100, 20..=50) => -9999.0,
                _ if (x * 7 + y * 13) % 97 == 0 => f32::NAN,
                _ => 100.0 + (x as f32 * 0.05).sin() * 20.0 + y as f32 * 0.3,
            };
        }
    }
    let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver
        .create_with_band_type::<f32, _>(&path, W, H, 1)
        .unwrap();
    ds.set_geo_transform(&[400000.0, 1.0, 0.0, 300000.0, 0.0, -1.0])
        .unwrap();
    let mut band = ds.rasterband(1).unwrap();
    band.set_no_data_value(Some(-9999.0)).unwrap();
    let mut buf = gdal::raster::Buffer::new((W, H), values);
    band.write((0, 0), (W, H), &mut buf).unwrap();
    path
}

/// The layouts national tiles come in, each one `gdal_translate` line.
const LAYOUTS: [&str; 4] = [
    "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES -co BLOCKXSIZE=32 -co BLOCKYSIZE=32",
    "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co BLOCKYSIZE=16",
    "-co TILED=YES -co BLOCKXSIZE=64 -co BLOCKYSIZE=64",
    "-co COMPRESS=DEFLATE -co PREDICTOR=3 -co TILED=YES -co BIGTIFF=YES -co BLOCKXSIZE=32 -co BLOCKYSIZE=32",
];

fn layout(dir: &Path, k: usize) -> Vec<u8> {
    let out = dir.join(format!("layout-{k}.tif"));
    if !out.exists() {
        let src = base(dir);
        let mut args: Vec<&str> = vec!["-q"];
        args.extend(LAYOUTS[k].split(' '));
        args.extend([src.to_str().unwrap(), out.to_str().unwrap()]);
        sh("gdal_translate", &args);
    }
    std::fs::read(out).unwrap()
}

/// The first IFD's entries: `(tag, type, count, offset of the entry)`, classic or BigTIFF.
/// Entries past the end of a truncated file are left out.
fn entries(b: &[u8]) -> Vec<(u16, u16, u64, usize)> {
    let big = b[2] == 43;
    let u = |o: usize, n: usize| -> u64 {
        let mut v = 0u64;
        for i in (0..n).rev() {
            v = (v << 8) | *b.get(o + i).unwrap_or(&0) as u64;
        }
        v
    };
    let (ifd, cs, es, fs) = if big {
        (u(8, 8) as usize, 8, 20, 8)
    } else {
        (u(4, 4) as usize, 2, 12, 4)
    };
    let n = (u(ifd, cs) as usize).min(b.len() / es);
    (0..n)
        .map(|i| ifd + cs + i * es)
        .take_while(|&e| e + es <= b.len())
        .map(|e| (u(e, 2) as u16, u(e + 2, 2) as u16, u(e + 4, fs), e))
        .collect()
}

fn field(b: &[u8]) -> usize {
    if b[2] == 43 {
        8
    } else {
        4
    }
}

fn put(b: &mut [u8], at: usize, v: u64, n: usize) {
    for i in 0..n {
        if at + i < b.len() {
            b[at + i] = (v >> (8 * i)) as u8;
        }
    }
}

/// One mutation of a file.
#[derive(Debug, Clone)]
enum Mutation {
    /// Set the value of the first tag numbered `tag` (if present) to `value`.
    Tag { tag: u16, value: u64 },
    /// Turn the Photometric entry (262, a SHORT) into tag `to` with `value`: how a tag GDAL
    /// does not write (FillOrder, 266) gets into a file, the directory still in tag order.
    Retag { to: u16, value: u64 },
    /// Set the count of the offsets (`which` 0) or byte counts (1) array.
    Count { which: u8, count: u64 },
    /// Set element `index` of the offsets (0) or byte counts (1) array.
    Element { which: u8, index: usize, value: u64 },
    /// Keep only `permille` ‰ of the file.
    Truncate { permille: u64 },
    /// Overwrite `len` bytes at `permille` ‰ of the file with `byte`.
    Bytes { permille: u64, len: usize, byte: u8 },
}

fn apply(b: &mut Vec<u8>, m: &Mutation) {
    let f = field(b);
    let es = entries(b);
    // Strip or tile offsets (which 0), strip or tile byte counts (which 1).
    let array = |which: u8| {
        let tags = [[273u16, 324], [279, 325]][which as usize];
        es.iter().copied().find(|e| tags.contains(&e.0))
    };
    match *m {
        Mutation::Tag { tag, value } => {
            if let Some(&(_, ty, _, at)) = es.iter().find(|e| e.0 == tag) {
                let size = match ty {
                    3 => 2,
                    4 => 4,
                    _ => f,
                };
                put(b, at + 4 + f, value, size);
            }
        }
        Mutation::Retag { to, value } => {
            if let Some(&(_, _, _, at)) = es.iter().find(|e| e.0 == 262) {
                put(b, at, to as u64, 2);
                put(b, at + 4 + f, value, 2);
            }
        }
        Mutation::Count { which, count } => {
            if let Some((_, _, _, at)) = array(which) {
                put(b, at + 4, count, f);
            }
        }
        Mutation::Element {
            which,
            index,
            value,
        } => {
            if let Some((_, ty, count, at)) = array(which) {
                let size = match ty {
                    3 => 2,
                    4 => 4,
                    _ => 8,
                };
                let base = {
                    let mut v = 0usize;
                    for i in (0..f).rev() {
                        v = (v << 8) | *b.get(at + 4 + f + i).unwrap_or(&0) as usize;
                    }
                    v
                };
                if count > 0 && (count as usize) * size > f {
                    put(b, base + (index % count as usize) * size, value, size);
                }
            }
        }
        Mutation::Truncate { permille } => {
            let n = b.len() * permille as usize / 1000;
            b.truncate(n.max(16));
        }
        Mutation::Bytes {
            permille,
            len,
            byte,
        } => {
            let at = b.len() * permille as usize / 1000;
            for i in at..(at + len).min(b.len()) {
                b[i] = byte;
            }
        }
    }
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let tags = prop_oneof![
        Just(258u16),
        Just(259),
        Just(266),
        Just(277),
        Just(278),
        Just(284),
        Just(317),
        Just(322),
        Just(323),
        Just(339),
        Just(256),
        Just(257)
    ];
    let values = prop_oneof![
        Just(0u64),
        Just(1),
        Just(2),
        Just(3),
        Just(4),
        Just(8),
        Just(16),
        Just(31),
        Just(32),
        Just(64),
        Just(5),
        Just(32946),
        Just(65535),
        Just(7),
        Just(24)
    ];
    let big = prop_oneof![
        Just(0u64),
        Just(1),
        Just(100),
        Just(10_000),
        Just(1 << 31),
        Just(u32::MAX as u64),
        Just(u64::MAX),
        Just(3)
    ];
    prop_oneof![
        (tags, values.clone()).prop_map(|(tag, value)| Mutation::Tag { tag, value }),
        (prop_oneof![Just(266u16), Just(263), Just(265)], values)
            .prop_map(|(to, value)| Mutation::Retag { to, value }),
        (
            0u8..2,
            prop_oneof![
                Just(0u64),
                Just(1),
                Just(5),
                Just(14),
                Just(15),
                Just(16),
                Just(1000),
                Just(1 << 40)
            ]
        )
            .prop_map(|(which, count)| Mutation::Count { which, count }),
        (0u8..2, 0usize..40, big).prop_map(|(which, index, value)| Mutation::Element {
            which,
            index,
            value
        }),
        (10u64..1000).prop_map(|permille| Mutation::Truncate { permille }),
        (50u64..1000, 1usize..200, any::<u8>()).prop_map(|(permille, len, byte)| Mutation::Bytes {
            permille,
            len,
            byte
        }),
    ]
}

/// Every window of a 40-px grid through both readers: each window fails on both or gives the
/// same bits (see the module doc). Returns whether the direct reader took the file (false as
/// well when GDAL does not read the file the same way twice).
fn same_on_both(path: &Path, work: &Path) -> Result<bool, String> {
    let Ok(info) = resolve("DSM", path.to_str().unwrap(), work) else {
        return Ok(false); // GDAL cannot open it: refused before any reading.
    };
    let (Ok(mut direct), Ok(mut gdal), Ok(mut again)) = (
        GdalReader::open(&info, true),
        GdalReader::open(&info, false),
        GdalReader::open(&info, false),
    ) else {
        return Ok(false);
    };
    let took = direct.is_direct();
    if !took {
        return Ok(false); // Both paths are GDAL's RasterIO: nothing to compare.
    }
    let grid = TileGrid::new(info.width, info.height, 40).unwrap();
    for id in grid.tiles() {
        let window = grid.window(id);
        let (pw, ph) = window.padded_size();
        let (mut a, mut b) = (vec![f32::NAN; pw * ph], vec![f32::NAN; pw * ph]);
        window.fill_outside(&mut a, f32::NAN);
        window.fill_outside(&mut b, f32::NAN);
        let (ra, rb) = (direct.read(&window, &mut a), gdal.read(&window, &mut b));
        // Some damage makes GDAL itself read different pixels each time (uninitialised memory
        // behind a patched width): its decoding is then no reference, and the case is skipped.
        let mut c = vec![f32::NAN; pw * ph];
        window.fill_outside(&mut c, f32::NAN);
        let rc = again.read(&window, &mut c);
        let bits = |v: &[f32]| {
            v.iter()
                .map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() })
                .collect::<Vec<_>>()
        };
        if rb.is_ok() != rc.is_ok() || (rb.is_ok() && bits(&b) != bits(&c)) {
            return Ok(false);
        }
        match (ra, rb) {
            (Ok(()), Ok(())) => {
                let (ba, bb) = (bits(&a), bits(&b));
                if let Some(i) = (0..ba.len()).find(|&i| ba[i] != bb[i]) {
                    return Err(format!(
                        "window {id:?} differs at {i}: direct {} GDAL {} (direct reader: {took})",
                        a[i], b[i]
                    ));
                }
            }
            (Err(_), Err(_)) => {}
            // Stricter than GDAL, never different: a block the direct reader cannot vouch for
            // is a refusal that names the damage (GDAL may read it into unstable pixels).
            (Err(e), Ok(())) if e.to_string().contains("damaged") => {}
            (ra, rb) => return Err(format!("window {id:?}: direct {ra:?}, GDAL {rb:?}")),
        }
    }
    Ok(took)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn mutated_geotiffs_fail_on_both_readers_or_read_the_same(
        k in 0usize..LAYOUTS.len(),
        muts in proptest::collection::vec(mutation(), 1..3),
    ) {
        // The base layouts are made once, in Cargo's scratch folder for integration tests.
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("hostile");
        std::fs::create_dir_all(&dir).unwrap();
        let mut bytes = layout(&dir, k);
        for m in &muts {
            apply(&mut bytes, m);
        }
        let case = tempfile::tempdir().unwrap();
        let path = case.path().join("case.tif");
        std::fs::write(&path, &bytes).unwrap();
        let r = same_on_both(&path, case.path());
        prop_assert!(r.is_ok(), "{:?} on layout {}: {}", muts, k, r.unwrap_err());
    }
}

/// The corpus: mutations that once gave a silently wrong map through the direct reader.
fn corpus_case(k: usize, muts: &[Mutation]) -> bool {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = layout(dir.path(), k);
    for m in muts {
        apply(&mut bytes, m);
    }
    let path = dir.path().join("case.tif");
    std::fs::write(&path, &bytes).unwrap();
    same_on_both(&path, dir.path()).unwrap_or_else(|e| panic!("{muts:?}: {e}"))
}

#[test]
fn the_untouched_layouts_are_read_directly() {
    for k in 0..LAYOUTS.len() {
        assert!(
            corpus_case(k, &[]),
            "layout {k} is taken by the direct reader"
        );
    }
}

#[test]
fn corpus_legacy_deflate_predictor_zero_fill_order_and_half_floats_step_aside() {
    for (tag, value) in [(259u16, 32946u64), (317, 0), (258, 16), (339, 1)] {
        assert!(
            !corpus_case(0, &[Mutation::Tag { tag, value }]),
            "tag {tag} = {value} must be left to GDAL"
        );
    }
    assert!(
        !corpus_case(0, &[Mutation::Retag { to: 266, value: 2 }]),
        "FillOrder 2 must be left to GDAL"
    );
}

#[test]
fn corpus_short_block_tables_and_zero_offsets_step_aside() {
    for muts in [
        vec![Mutation::Count { which: 0, count: 5 }],
        vec![Mutation::Count { which: 1, count: 5 }],
        vec![Mutation::Element {
            which: 0,
            index: 3,
            value: 0,
        }],
        vec![Mutation::Element {
            which: 1,
            index: 3,
            value: 1 << 31,
        }],
        vec![Mutation::Element {
            which: 0,
            index: 2,
            value: u32::MAX as u64,
        }],
    ] {
        assert!(!corpus_case(0, &muts), "{muts:?} must be left to GDAL");
    }
}

#[test]
fn a_vrt_nodata_written_with_few_digits_matches_as_gdal_matches_it() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = layout(dir.path(), 0);
    let tile = dir.path().join("t.tif");
    std::fs::write(&tile, &bytes).unwrap();
    // The source's nodata is −9999; the mosaic says −9999.002 (as some tools write it).
    let vrt = dir.path().join("m.vrt");
    sh(
        "gdalbuildvrt",
        &[
            "-q",
            "-srcnodata",
            "-9999.002",
            "-vrtnodata",
            "-9999.002",
            vrt.to_str().unwrap(),
            tile.to_str().unwrap(),
        ],
    );
    assert!(
        same_on_both(&vrt, dir.path()).unwrap(),
        "read directly, same bits as GDAL"
    );
}

#[test]
fn corpus_a_size_claimed_far_beyond_the_block_tables_is_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    for (tag, value) in [(256u16, 1_000_000u64), (257, 1_000_000), (256, 100_000)] {
        let mut bytes = layout(dir.path(), 0);
        apply(&mut bytes, &Mutation::Tag { tag, value });
        let path = dir.path().join("case.tif");
        std::fs::write(&path, &bytes).unwrap();
        let err = resolve("DSM", path.to_str().unwrap(), dir.path()).unwrap_err();
        assert!(
            err.to_string().contains("damaged"),
            "{tag} = {value}: {err}"
        );
        assert_eq!(err.exit_code(), 2);
    }
}

/// One source of a generated VRT.
#[derive(Debug, Clone)]
struct VrtSource {
    /// Which tile (0..3), or 4: the nested VRT.
    file: usize,
    complex: bool,
    nodata: Option<f64>,
    src: (i64, i64, i64, i64),
    dst: (i64, i64, i64, i64),
}

fn vrt_source() -> impl Strategy<Value = VrtSource> {
    let rect = (-20i64..120, -20i64..100, 1i64..160, 1i64..120);
    let nodata = prop_oneof![
        Just(None),
        Just(Some(-9999.0)),
        Just(Some(-9999.002)),
        Just(Some(f64::NAN)),
        Just(Some(0.0)),
        Just(Some(100.0))
    ];
    (
        0usize..5,
        any::<bool>(),
        nodata,
        rect.clone(),
        rect,
        any::<bool>(),
    )
        .prop_map(|(file, complex, nodata, src, dst, same)| VrtSource {
            file,
            complex,
            nodata,
            src,
            // Mostly unscaled (what the direct reader takes), sometimes resampled.
            dst: if same {
                (dst.0, dst.1, src.2, src.3)
            } else {
                dst
            },
        })
}

fn vrt_xml(
    w: usize,
    h: usize,
    nodata: Option<f64>,
    ty: &str,
    sources: &[VrtSource],
    files: &[PathBuf],
) -> String {
    let mut x = format!(
        "<VRTDataset rasterXSize=\"{w}\" rasterYSize=\"{h}\"><GeoTransform>400000, 1, 0, 300000, 0, -1</GeoTransform><VRTRasterBand dataType=\"{ty}\" band=\"1\">"
    );
    if let Some(nd) = nodata {
        x += &format!("<NoDataValue>{nd}</NoDataValue>");
    }
    for s in sources {
        let kind = if s.complex {
            "ComplexSource"
        } else {
            "SimpleSource"
        };
        x += &format!(
            "<{kind}><SourceFilename relativeToVRT=\"0\">{}</SourceFilename><SourceBand>1</SourceBand><SrcRect xOff=\"{}\" yOff=\"{}\" xSize=\"{}\" ySize=\"{}\"/><DstRect xOff=\"{}\" yOff=\"{}\" xSize=\"{}\" ySize=\"{}\"/>",
            files[s.file].display(), s.src.0, s.src.1, s.src.2, s.src.3, s.dst.0, s.dst.1, s.dst.2, s.dst.3
        );
        if let (true, Some(nd)) = (s.complex, s.nodata) {
            x += &format!("<NODATA>{nd}</NODATA>");
        }
        x += &format!("</{kind}>");
    }
    x + "</VRTRasterBand></VRTDataset>"
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 150, ..ProptestConfig::default() })]

    /// Random VRT mosaics of real-layout tiles and of a nested VRT — gaps, overlaps, sources
    /// past the edges, `<NODATA>`s written loosely, NaN, resampled sources, Float64 bands —
    /// read directly or by GDAL, always the same bits.
    #[test]
    fn generated_vrt_mosaics_read_the_same_directly_and_through_gdal(
        outer in proptest::collection::vec(vrt_source(), 1..6),
        inner in proptest::collection::vec(vrt_source(), 1..4),
        nodata in prop_oneof![Just(None), Just(Some(-9999.0)), Just(Some(0.0))],
        ty in prop_oneof![4 => Just("Float32"), 1 => Just("Float64")],
        size in (40usize..140, 30usize..120),
    ) {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("hostile");
        std::fs::create_dir_all(&dir).unwrap();
        let mut files: Vec<PathBuf> = (0..4)
            .map(|k| {
                layout(&dir, k);
                dir.join(format!("layout-{k}.tif"))
            })
            .collect();
        let case = tempfile::tempdir().unwrap();
        let nested = case.path().join("nested.vrt");
        // The nested VRT refers to tiles only (no cycles).
        let inner: Vec<VrtSource> = inner.into_iter().map(|s| VrtSource { file: s.file % 4, ..s }).collect();
        std::fs::write(&nested, vrt_xml(W, H, Some(-9999.0), "Float32", &inner, &files)).unwrap();
        files.push(nested);
        let top = case.path().join("top.vrt");
        std::fs::write(&top, vrt_xml(size.0, size.1, nodata, ty, &outer, &files)).unwrap();
        let r = same_on_both(&top, case.path());
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }
}

/// The generator's plain cases are read directly (about one generated case in seven is: the
/// rest are resampled or otherwise left to GDAL), so the comparison above is not vacuous.
#[test]
fn a_plain_generated_mosaic_with_a_nested_vrt_is_read_directly() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("hostile");
    std::fs::create_dir_all(&dir).unwrap();
    let mut files: Vec<PathBuf> = (0..4)
        .map(|k| {
            layout(&dir, k);
            dir.join(format!("layout-{k}.tif"))
        })
        .collect();
    let case = tempfile::tempdir().unwrap();
    let src = |file, nodata, dst: (i64, i64)| VrtSource {
        file,
        complex: true,
        nodata,
        src: (0, 0, 100, 80),
        dst: (dst.0, dst.1, 100, 80),
    };
    let nested = case.path().join("nested.vrt");
    std::fs::write(
        &nested,
        vrt_xml(
            W,
            H,
            Some(-9999.0),
            "Float32",
            &[src(1, None, (5, 5))],
            &files,
        ),
    )
    .unwrap();
    files.push(nested);
    let top = case.path().join("top.vrt");
    let sources = [
        src(0, Some(-9999.002), (10, 5)),
        src(4, Some(-9999.0), (40, 30)),
    ];
    std::fs::write(
        &top,
        vrt_xml(150, 120, Some(-9999.0), "Float32", &sources, &files),
    )
    .unwrap();
    assert_eq!(same_on_both(&top, case.path()), Ok(true));
}
