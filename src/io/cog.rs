//! GDAL output: the class raster (a tiled GeoTIFF written tile by tile), its conversion to a
//! Cloud-Optimised GeoTIFF by GDAL's COG driver, and publication by atomic rename.

use std::ffi::{c_char, c_int, c_void, CString};
use std::path::Path;

use gdal::raster::{
    ColorEntry, ColorInterpretation, ColorTable, PaletteInterpretation, RasterCreationOptions,
};
use gdal::{Dataset, DriverManager, Metadata};

use crate::algo::grid::Rect;
use crate::engine::held::{HeldClasses, HeldTile};
use crate::engine::progress::{Mode, Pass};
use crate::engine::ClassWriter;
use crate::error::{Error, Result};
use crate::io::last_gdal_message;

/// The colour table of SPEC.md, as RGBA per class value.
pub const COLOURS: [(u8, [i16; 4]); 6] = [
    (0, [0, 0, 0, 0]),
    (1, [0, 0, 255, 255]),
    (2, [173, 216, 230, 255]),
    (3, [255, 255, 0, 255]),
    (4, [128, 128, 128, 255]),
    (5, [220, 20, 60, 255]),
];

/// The SPEC colour table as a GDAL colour table.
pub fn colour_table() -> ColorTable<'static> {
    let mut ct = ColorTable::new(PaletteInterpretation::Rgba);
    for (v, [r, g, b, a]) in COLOURS {
        ct.set_color_entry(v as u16, &ColorEntry::rgba(r, g, b, a));
    }
    ct
}

/// Georeferencing copied from the inputs to the output.
#[derive(Debug, Clone)]
pub struct GeoRef {
    pub geo_transform: [f64; 6],
    /// The CRS as GDAL reads it (`-a_srs` takes it): `EPSG:n` for an EPSG CRS, else its WKT
    /// (`io::crs::Crs::definition`).
    pub srs: Option<String>,
}

impl GeoRef {
    /// The georeferencing of a raster on `geo_transform` in `crs`.
    pub fn of(geo_transform: [f64; 6], crs: Option<&crate::io::crs::Crs>) -> GeoRef {
        GeoRef {
            geo_transform,
            srs: crs.map(crate::io::crs::Crs::definition),
        }
    }
}

/// The intermediate class raster, written one processing tile at a time.
pub struct ClassRaster {
    ds: Dataset,
    /// The TIFF block size when one processing tile is exactly one block.
    block: Option<usize>,
    /// Overview levels written beside each tile ([`ClassRaster::create_for_cog`]): the
    /// decimation factor and the overview's size.
    overviews: Vec<(usize, usize, usize)>,
    /// One block's bytes, reused from tile to tile: a fresh megabyte per tile was mostly
    /// page faults (18 ms of a 36-tile nightly rerun's writer).
    spare: Vec<u8>,
    /// What the file already holds when it was kept from the last run ([`ClassRaster::open_kept`]).
    held: Option<HeldClasses>,
}

/// Class rasters up to this many pixels (bytes) stay uncompressed: the file lives only until
/// the COG is written, mostly in the page cache, and PackBits cost 0.13 s of the 72 Mpx
/// benchmark's 2.8 (encoding here, decoding in the COG driver). Larger ones — a national run
/// would need 130 GB — are PackBits-compressed, a few percent of that on class maps.
pub const RAW_INTERMEDIATE_MAX_PX: usize = 1 << 32;

/// [`RAW_INTERMEDIATE_MAX_PX`], or `LANDING_SITES_RAW_INTERMEDIATE_MAX_PX` when set (the tests
/// use it to run the compressed path on small rasters).
fn raw_intermediate_max_px() -> usize {
    std::env::var("LANDING_SITES_RAW_INTERMEDIATE_MAX_PX")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(RAW_INTERMEDIATE_MAX_PX)
}

/// The COG's block size, which is also where its overview pyramid stops.
pub const COG_BLOCK: usize = 512;

/// Overview factors the COG driver would make for a `width × height` raster: halve until
/// both sides are at most one block (the driver's own rule).
pub fn overview_factors(width: usize, height: usize) -> Vec<usize> {
    let (mut w, mut h, mut f) = (width, height, 1);
    let mut out = vec![];
    while w > COG_BLOCK || h > COG_BLOCK {
        f *= 2;
        w /= 2;
        h /= 2;
        out.push(f);
    }
    out
}

/// The full-resolution pixel that overview pixel `i` samples (nearest: the pixel under the
/// overview pixel's centre, as GDAL's NEAREST resampling picks it).
#[inline]
pub fn nearest_source(i: usize, full: usize, overview: usize) -> usize {
    // floor((i + ½) · full / overview), in integers.
    let s = ((2 * i as u128 + 1) * full as u128 / (2 * overview as u128)) as usize;
    s.min(full - 1)
}

/// The overview pixels whose source lies in `[x0, x1)` of the full resolution.
pub fn sampled_in(x0: usize, x1: usize, full: usize, overview: usize) -> std::ops::Range<usize> {
    let first = |x: usize| {
        // The first overview pixel sampling at or after `x`; `nearest_source` is monotone.
        let mut i = (x * overview / full).saturating_sub(1);
        while i < overview && nearest_source(i, full, overview) < x {
            i += 1;
        }
        i
    };
    first(x0)..first(x1)
}

impl ClassRaster {
    /// Creates the tiled GeoTIFF at `path`. When the processing tile is a multiple of 16 pixels
    /// each tile is exactly one TIFF block, written once; above [`RAW_INTERMEDIATE_MAX_PX`]
    /// such blocks are PackBits-compressed (run-length coding, which suits class maps).
    /// Otherwise (small test tiles) the file is uncompressed and blocks are updated in place.
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        tile: usize,
        georef: &GeoRef,
        metadata: &[(String, String)],
    ) -> Result<Self> {
        let pack = width * height > raw_intermediate_max_px();
        ClassRaster::create_packed(path, width, height, tile, georef, metadata, pack)
    }

    /// [`ClassRaster::create`] with the PackBits choice made by the caller (`pack`; it only
    /// applies when a tile is one block).
    fn create_packed(
        path: &Path,
        width: usize,
        height: usize,
        tile: usize,
        georef: &GeoRef,
        metadata: &[(String, String)],
        pack: bool,
    ) -> Result<Self> {
        let driver = DriverManager::get_driver_by_name("GTiff")
            .map_err(|e| Error::gdal("GTiff driver", e))?;
        let (block, aligned) = ClassRaster::block_for(tile);
        let mut opts = vec![
            "TILED=YES".to_string(),
            format!("BLOCKXSIZE={block}"),
            format!("BLOCKYSIZE={block}"),
            "BIGTIFF=IF_SAFER".to_string(),
        ];
        if aligned && pack {
            opts.push("COMPRESS=PACKBITS".to_string());
        }
        let opts = RasterCreationOptions::from_iter(opts.iter().map(String::as_str));
        let mut ds = driver
            .create_with_band_type_with_options::<u8, _>(path, width, height, 1, &opts)
            .map_err(|e| Error::gdal(format!("creating {}", path.display()), e))?;
        ds.set_geo_transform(&georef.geo_transform)
            .map_err(|e| Error::gdal("setting the geotransform", e))?;
        if let Some(def) = &georef.srs {
            let srs = crate::io::crs::spatial_ref(def)?;
            ds.set_spatial_ref(&srs)
                .map_err(|e| Error::gdal("setting the CRS", e))?;
        }
        for (k, v) in metadata {
            ds.set_metadata_item(k, v, "")
                .map_err(|e| Error::gdal("setting metadata", e))?;
        }
        {
            let mut band = ds
                .rasterband(1)
                .map_err(|e| Error::gdal("output band", e))?;
            band.set_no_data_value(Some(0.0))
                .map_err(|e| Error::gdal("setting nodata", e))?;
            band.set_color_table(&colour_table());
            band.set_color_interpretation(ColorInterpretation::PaletteIndex)
                .map_err(|e| Error::gdal("setting the colour interpretation", e))?;
            band.set_description(
                "landing class: 0 nodata, 1 landing, 2 steep or small, 3 object, \
                 4 no surface data, 5 excluded",
            )
            .map_err(|e| Error::gdal("setting the band description", e))?;
        }
        Ok(ClassRaster {
            ds,
            block: aligned.then_some(block),
            overviews: vec![],
            spare: Vec::new(),
            held: None,
        })
    }

    /// Whether [`ClassRaster::create_for_cog`] makes a file that a later run may keep and
    /// update in place ([`ClassRaster::open_kept`]): one uncompressed block per tile, so that a
    /// tile written again goes where it was.
    pub fn keepable(width: usize, height: usize, tile: usize) -> bool {
        !(ClassRaster::aligned(tile) && width * height > raw_intermediate_max_px())
    }

    /// The TIFF block of the class raster for processing tiles of `tile` pixels, and whether
    /// a tile is exactly one block.
    fn block_for(tile: usize) -> (usize, bool) {
        match ClassRaster::aligned(tile) {
            true => (tile, true),
            false => (256, false),
        }
    }

    fn aligned(tile: usize) -> bool {
        tile.is_multiple_of(16) && tile <= 4096
    }

    /// Opens for update a class raster [`ClassRaster::create_for_cog`] made with the same
    /// arguments in an earlier run (`held`: what it holds, checked by the caller against the
    /// file's digest); `None` when its blocks or overviews are not those `create_for_cog`
    /// would make now.
    pub fn open_kept(path: &Path, tile: usize, held: HeldClasses) -> Option<ClassRaster> {
        let options = gdal::DatasetOptions {
            open_flags: gdal::GdalOpenFlags::GDAL_OF_RASTER | gdal::GdalOpenFlags::GDAL_OF_UPDATE,
            allowed_drivers: Some(&["GTiff"]),
            ..Default::default()
        };
        let ds = Dataset::open_ex(path, options).ok()?;
        let (width, height) = ds.raster_size();
        if !ClassRaster::keepable(width, height, tile) || ds.raster_count() != 1 {
            return None;
        }
        let band = ds.rasterband(1).ok()?;
        let (block, aligned) = ClassRaster::block_for(tile);
        if band.block_size() != (block, block)
            || band.band_type() != gdal::raster::GdalDataType::UInt8
        {
            return None;
        }
        let factors = overview_factors(width, height);
        if band.overview_count().ok()? != factors.len() as i32 {
            return None;
        }
        let mut overviews = Vec::new();
        for (k, &f) in factors.iter().enumerate() {
            let (w, h) = band.overview(k).ok()?.size();
            overviews.push((f, w, h));
        }
        Some(ClassRaster {
            ds,
            block: aligned.then_some(block),
            overviews,
            spare: Vec::new(),
            held: Some(held),
        })
    }

    /// Like [`ClassRaster::create`], with the overview pyramid the COG will carry created
    /// empty and filled as tiles are written (nearest sampling). The COG driver then copies
    /// the overviews instead of computing them through a temporary file, which took 40 % of
    /// the COG step (docs/PERFORMANCE.md).
    pub fn create_for_cog(
        path: &Path,
        width: usize,
        height: usize,
        tile: usize,
        georef: &GeoRef,
        metadata: &[(String, String)],
    ) -> Result<Self> {
        let mut r = ClassRaster::create(path, width, height, tile, georef, metadata)?;
        let factors = overview_factors(width, height);
        if factors.is_empty() {
            return Ok(r);
        }
        let levels: Vec<i32> = factors.iter().map(|&f| f as i32).collect();
        r.ds.build_overviews("NONE", &levels, &[])
            .map_err(|e| Error::gdal("creating the overviews", e))?;
        let band =
            r.ds.rasterband(1)
                .map_err(|e| Error::gdal("output band", e))?;
        for (k, &f) in factors.iter().enumerate() {
            let (w, h) = band
                .overview(k)
                .map_err(|e| Error::gdal("overview band", e))?
                .size();
            r.overviews.push((f, w, h));
        }
        Ok(r)
    }

    /// Flushes and closes the file.
    pub fn close(self) -> Result<()> {
        self.ds
            .close()
            .map_err(|e| Error::gdal("closing the class raster", e))
    }
}

impl ClassWriter for ClassRaster {
    fn holding(&self, index: usize, stamp: u64) -> Option<&HeldTile> {
        self.held.as_ref()?.holding(index, stamp)
    }
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()> {
        let mut band = self
            .ds
            .rasterband(1)
            .map_err(|e| Error::gdal("output band", e))?;
        match self.block {
            // One tile is one block: compressed and written now, on this thread while the
            // workers classify the next tiles, instead of piling up in GDAL's cache until
            // `close` (which then took 0.2 s at the end of the 72 Mpx benchmark).
            Some(b)
                if core.x.is_multiple_of(b)
                    && core.y.is_multiple_of(b)
                    && core.w <= b
                    && core.h <= b =>
            {
                // A whole block of bytes (an edge tile padded with 0, which GDAL never reads
                // back: it lies outside the raster).
                let mut data = std::mem::take(&mut self.spare);
                data.clear();
                if core.w == b && core.h == b {
                    data.extend_from_slice(classes);
                } else {
                    data.resize(b * b, 0);
                    for (row, src) in data.chunks_exact_mut(b).zip(classes.chunks_exact(core.w)) {
                        row[..core.w].copy_from_slice(src);
                    }
                }
                let mut buf = gdal::raster::Buffer::new((b, b), data);
                let written = band.write_block((core.x / b, core.y / b), &mut buf);
                self.spare = buf.into_shape_and_vec().1;
                written.map_err(|e| {
                    Error::Runtime(format!(
                        "writing the tile at ({}, {}) failed: {e}",
                        core.x, core.y
                    ))
                })?;
            }
            _ => {
                let mut buf = gdal::raster::Buffer::new((core.w, core.h), classes.to_vec());
                band.write(
                    (core.x as isize, core.y as isize),
                    (core.w, core.h),
                    &mut buf,
                )
                .map_err(|e| Error::gdal(format!("writing tile at ({}, {})", core.x, core.y), e))?;
            }
        }
        let (width, height) = band.size();
        for (k, &(_, ow, oh)) in self.overviews.iter().enumerate() {
            let xs = sampled_in(core.x, core.x + core.w, width, ow);
            let ys = sampled_in(core.y, core.y + core.h, height, oh);
            if xs.is_empty() || ys.is_empty() {
                continue;
            }
            let sx: Vec<usize> = xs
                .clone()
                .map(|i| nearest_source(i, width, ow) - core.x)
                .collect();
            let mut data = Vec::with_capacity(xs.len() * ys.len());
            for j in ys.clone() {
                let row = &classes[(nearest_source(j, height, oh) - core.y) * core.w..];
                data.extend(sx.iter().map(|&x| row[x]));
            }
            let mut ov = band
                .overview(k)
                .map_err(|e| Error::gdal("overview band", e))?;
            let mut buf = gdal::raster::Buffer::new((xs.len(), ys.len()), data);
            ov.write(
                (xs.start as isize, ys.start as isize),
                (xs.len(), ys.len()),
                &mut buf,
            )
            .map_err(|e| Error::gdal("writing an overview", e))?;
        }
        Ok(())
    }
}

struct CopyProgress<'a> {
    pass: Pass,
    reported: u64,
    /// Set when the work this copy runs beside failed.
    stop: Option<&'a std::sync::atomic::AtomicBool>,
}

extern "C" fn copy_progress(complete: f64, _msg: *const c_char, arg: *mut c_void) -> c_int {
    // SAFETY: `arg` is the `CopyProgress` passed by `write_cog`, alive for the whole copy.
    let p = unsafe { &mut *(arg as *mut CopyProgress) };
    let now = (complete.clamp(0.0, 1.0) * 100.0) as u64;
    if now > p.reported {
        p.pass.inc(now - p.reported);
        p.reported = now;
    }
    // 0 stops the copy: a SIGINT/SIGTERM arrived (see `engine::interrupt`), or the work it
    // runs beside failed.
    let stopped = p
        .stop
        .is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed));
    c_int::from(crate::engine::interrupt::requested().is_none() && !stopped)
}

/// The COG driver's creation options: this tool's defaults (DEFLATE level 1, 512-pixel blocks,
/// NEAREST overviews, BigTIFF if needed, `threads` threads), each replaced by a `KEY=VALUE` of
/// `user` with the same key (`-co`), the rest of `user` appended. A user `COMPRESS` other than
/// DEFLATE drops the default `LEVEL` (it is DEFLATE's).
pub fn cog_options(threads: usize, user: &[String]) -> Vec<String> {
    let key = |o: &str| o.split('=').next().unwrap_or("").to_ascii_uppercase();
    let user_keys: Vec<String> = user.iter().map(|o| key(o)).collect();
    let deflate = user
        .iter()
        .find(|o| key(o) == "COMPRESS")
        .is_none_or(|o| o.to_ascii_uppercase().ends_with("=DEFLATE"));
    let mut out: Vec<String> = [
        "COMPRESS=DEFLATE".to_string(),
        "LEVEL=1".to_string(),
        "BLOCKSIZE=512".to_string(),
        "OVERVIEW_RESAMPLING=NEAREST".to_string(),
        "BIGTIFF=IF_SAFER".to_string(),
        format!("NUM_THREADS={}", threads.max(1)),
    ]
    .into_iter()
    .filter(|o| !user_keys.contains(&key(o)) && (deflate || key(o) != "LEVEL"))
    .collect();
    out.extend(user.iter().cloned());
    out
}

/// A raster attribute table on the class band (kept by GDAL beside the COG, as the category
/// names are): per class its value, name and colour — what QGIS offers as a legend.
fn set_rat(band: &gdal::raster::RasterBand<'_>) -> Result<()> {
    use gdal_sys::{GDALRATFieldType as T, GDALRATFieldUsage as U};
    let cols: [(&str, T::Type, U::Type); 6] = [
        ("Value", T::GFT_Integer, U::GFU_MinMax),
        ("Class", T::GFT_String, U::GFU_Name),
        ("Red", T::GFT_Integer, U::GFU_Red),
        ("Green", T::GFT_Integer, U::GFU_Green),
        ("Blue", T::GFT_Integer, U::GFU_Blue),
        ("Alpha", T::GFT_Integer, U::GFU_Alpha),
    ];
    let names: Vec<CString> = cols
        .iter()
        .map(|c| CString::new(c.0).expect("no NUL"))
        .chain(
            crate::algo::mask::class::NAMES
                .iter()
                .map(|n| CString::new(*n).expect("no NUL")),
        )
        .collect();
    // SAFETY: the table is created, filled within its declared columns and rows (6 × 6),
    // handed to the band (GDAL copies it) and destroyed here, once; every string is
    // NUL-terminated and outlives the calls; `band` is alive.
    let err = unsafe {
        let rat = gdal_sys::GDALCreateRasterAttributeTable();
        for (i, (_, t, u)) in cols.iter().enumerate() {
            gdal_sys::GDALRATCreateColumn(rat, names[i].as_ptr(), *t, *u);
        }
        gdal_sys::GDALRATSetRowCount(rat, COLOURS.len() as i32);
        for (row, (v, rgba)) in COLOURS.iter().enumerate() {
            let row = row as i32;
            gdal_sys::GDALRATSetValueAsInt(rat, row, 0, i32::from(*v));
            gdal_sys::GDALRATSetValueAsString(rat, row, 1, names[6 + row as usize].as_ptr());
            for (k, c) in rgba.iter().enumerate() {
                gdal_sys::GDALRATSetValueAsInt(rat, row, 2 + k as i32, i32::from(*c));
            }
        }
        let err = gdal_sys::GDALSetDefaultRAT(band.c_rasterband(), rat);
        gdal_sys::GDALDestroyRasterAttributeTable(rat);
        err
    };
    if err != gdal_sys::CPLErr::CE_None {
        return Err(Error::Runtime(format!(
            "writing the class table failed: {}",
            last_gdal_message()
        )));
    }
    Ok(())
}

/// Names the classes of the COG at `path` (category names and a raster attribute table: `gdalinfo` lists them, QGIS shows
/// them as the legend). A GeoTIFF keeps them in GDAL's side file `PATH.aux.xml`, written when
/// the dataset closes; returns that file's path when GDAL wrote it.
pub fn name_classes(path: &Path) -> Result<Option<std::path::PathBuf>> {
    let names: Vec<CString> = crate::algo::mask::class::NAMES
        .iter()
        .map(|n| CString::new(*n).expect("no NUL"))
        .collect();
    let mut ptrs: Vec<*mut c_char> = names.iter().map(|c| c.as_ptr() as *mut c_char).collect();
    ptrs.push(std::ptr::null_mut());
    {
        let ds = Dataset::open(path)
            .map_err(|e| Error::gdal(format!("opening {}", path.display()), e))?;
        let band = ds.rasterband(1).map_err(|e| Error::gdal("class band", e))?;
        // SAFETY: a valid band handle (`band` and `ds` are alive) and a NULL-terminated list of
        // NUL-terminated strings that outlive the call; GDAL copies them.
        let err =
            unsafe { gdal_sys::GDALSetRasterCategoryNames(band.c_rasterband(), ptrs.as_mut_ptr()) };
        if err != gdal_sys::CPLErr::CE_None {
            return Err(Error::Runtime(format!(
                "naming the classes failed: {}",
                last_gdal_message()
            )));
        }
        set_rat(&band)?;
    }
    let aux = std::path::PathBuf::from(format!("{}.aux.xml", path.display()));
    Ok(aux.exists().then_some(aux))
}

/// Refuses (exit 2, with GDAL's words) creation options the COG driver does not take.
pub fn check_cog_options(user: &[String]) -> Result<()> {
    if user.is_empty() {
        return Ok(());
    }
    if let Some(bad) = user.iter().find(|o| !o.contains('=')) {
        return Err(Error::Input(format!("-co {bad}: give KEY=VALUE")));
    }
    let driver =
        DriverManager::get_driver_by_name("COG").map_err(|e| Error::gdal("COG driver", e))?;
    let opts: Vec<CString> = cog_options(1, user)
        .into_iter()
        .map(|s| CString::new(s).map_err(|_| Error::Input("-co: a NUL byte".into())))
        .collect::<Result<_>>()?;
    let mut ptrs: Vec<*mut c_char> = opts.iter().map(|c| c.as_ptr() as *mut c_char).collect();
    ptrs.push(std::ptr::null_mut());
    let (ok, messages) = crate::io::capturing(|| {
        // SAFETY: a valid driver handle and a NULL-terminated list of NUL-terminated strings
        // that outlive the call; GDAL only reads them.
        unsafe { gdal_sys::GDALValidateCreationOptions(driver.c_driver(), ptrs.as_mut_ptr()) }
    });
    if ok == 0 {
        return Err(Error::Input(format!(
            "-co: GDAL's COG driver refuses the creation options: {}",
            messages.join("; ")
        )));
    }
    Ok(())
}

/// Converts the class raster at `src` into a COG at `dst` with GDAL's COG driver, with
/// [`cog_options`] (`user` from `-co`): overviews copied when `src` already has them (see
/// [`ClassRaster::create_for_cog`]), the colour table, nodata and metadata carried over.
/// `stop`, when set during the copy, abandons it (an error). Returns the seconds it took.
pub fn write_cog(
    src: &Path,
    dst: &Path,
    threads: usize,
    user: &[String],
    (progress, stop): (Mode, Option<&std::sync::atomic::AtomicBool>),
) -> Result<f64> {
    let source =
        Dataset::open(src).map_err(|e| Error::gdal(format!("opening {}", src.display()), e))?;
    let driver =
        DriverManager::get_driver_by_name("COG").map_err(|e| Error::gdal("COG driver", e))?;
    let (w, h) = source.raster_size();
    let wanted = overview_factors(w, h).len();
    let has = source
        .rasterband(1)
        .map_err(|e| Error::gdal("class band", e))?
        .overview_count()
        .map_err(|e| Error::gdal("overviews", e))?;
    // The pyramid `create_for_cog` built, or none to copy (small rasters, other class rasters).
    let overviews = if wanted > 0 && has == wanted as i32 {
        "OVERVIEWS=FORCE_USE_EXISTING"
    } else {
        "OVERVIEWS=AUTO"
    };
    let mut all = vec![overviews.to_string()];
    all.extend(cog_options(threads, user));
    let opts: Vec<CString> = all
        .into_iter()
        .map(|s| CString::new(s).expect("checked for NUL by check_cog_options"))
        .collect();
    let mut ptrs: Vec<*mut c_char> = opts.iter().map(|c| c.as_ptr() as *mut c_char).collect();
    ptrs.push(std::ptr::null_mut());
    let name = CString::new(dst.to_string_lossy().as_bytes()).expect("path without NUL");
    let mut state = CopyProgress {
        pass: Pass::start(progress, "COG", 100, crate::engine::progress::Unit::Percent),
        reported: 0,
        stop,
    };
    // SAFETY: the driver, the name, the source, the NULL-terminated options (whose strings
    // live in `opts`) and `state` (the progress callback's argument) all outlive the call; the
    // returned dataset, when there is one, is closed here, once.
    let written = crate::io::unchecked_options(|| unsafe {
        let out = gdal_sys::GDALCreateCopy(
            driver.c_driver(),
            name.as_ptr(),
            source.c_dataset(),
            0,
            ptrs.as_mut_ptr(),
            Some(copy_progress),
            &mut state as *mut CopyProgress as *mut c_void,
        );
        if !out.is_null() {
            gdal_sys::GDALClose(out);
        }
        !out.is_null()
    });
    crate::engine::interrupt::check()?;
    if !written {
        return Err(Error::Runtime(format!(
            "writing the COG {} failed: {}",
            dst.display(),
            last_gdal_message()
        )));
    }
    Ok(state.pass.finish())
}

/// Writes a one-pixel GeoTIFF in the CRS `definition` to memory and reads its CRS back, as
/// GDAL's COG driver reads back the COG it wrote: the look-ups of the CRS's names PROJ makes
/// for that (17–20 ms on a thread's first GeoTIFF, 2 ms after: `docs/PERFORMANCE.md` run Y)
/// are then done on this thread. Nothing is left behind; a failure only leaves them undone.
pub fn read_keys_in(definition: &str) {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = format!("/vsimem/landing-sites-keys-{}-{n}.tif", std::process::id());
    let _read = (|| -> Option<()> {
        let srs = crate::io::crs::spatial_ref(definition).ok()?;
        let driver = DriverManager::get_driver_by_name("GTiff").ok()?;
        let mut ds = driver.create_with_band_type::<u8, _>(&name, 1, 1, 1).ok()?;
        ds.set_spatial_ref(&srs).ok()?;
        ds.close().ok()?;
        Dataset::open(&name).ok()?.spatial_ref().ok().map(drop)
    })();
    let _ = gdal::vsi::unlink_mem_file(&name);
}

/// Writes a whole class raster (e.g. a synthetic truth) as a tiled GeoTIFF with the colour
/// table, nodata 0 and `metadata`.
pub fn write_classes(
    path: &Path,
    width: usize,
    height: usize,
    georef: &GeoRef,
    classes: &[u8],
    metadata: &[(String, String)],
) -> Result<()> {
    let mut r = ClassRaster::create(path, width, height, 256, georef, metadata)?;
    r.write(
        Rect {
            x: 0,
            y: 0,
            w: width,
            h: height,
        },
        classes,
    )?;
    r.close()
}

/// Makes `tmp` appear at `out` in one step (same directory, so `rename` is atomic).
pub fn publish(tmp: &Path, out: &Path) -> Result<()> {
    // The class names' side file first: the COG appears last, with its names already there.
    let aux = |p: &Path| std::path::PathBuf::from(format!("{}.aux.xml", p.display()));
    if aux(tmp).exists() {
        std::fs::rename(aux(tmp), aux(out))
            .map_err(|e| Error::io(format!("moving {}", aux(out).display()), e))?;
    }
    std::fs::rename(tmp, out)
        .map_err(|e| Error::io(format!("moving the finished file to {}", out.display()), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn compression(path: &Path) -> Option<String> {
        Dataset::open(path)
            .unwrap()
            .metadata_item("COMPRESSION", "IMAGE_STRUCTURE")
    }

    #[test]
    fn class_rasters_are_packed_only_when_asked_and_read_back_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let georef = GeoRef {
            geo_transform: [0.0, 1.0, 0.0, 0.0, 0.0, -1.0],
            srs: None,
        };
        let (w, h, tile) = (100, 70, 64);
        let classes: Vec<u8> = (0..w * h).map(|i| ((i / 7) % 4) as u8).collect();
        for (pack, want) in [(true, Some("PACKBITS")), (false, None)] {
            let path = dir.path().join(format!("c{pack}.tif"));
            let mut r = ClassRaster::create_packed(&path, w, h, tile, &georef, &[], pack).unwrap();
            for (y0, x0) in [(0, 0), (0, 64), (64, 0), (64, 64)] {
                let core = Rect {
                    x: x0,
                    y: y0,
                    w: tile.min(w - x0),
                    h: tile.min(h - y0),
                };
                let tile_classes: Vec<u8> = (0..core.h)
                    .flat_map(|y| classes[(y0 + y) * w + x0..][..core.w].to_vec())
                    .collect();
                r.write(core, &tile_classes).unwrap();
            }
            r.close().unwrap();
            assert_eq!(compression(&path).as_deref(), want, "pack {pack}");
            let ds = Dataset::open(&path).unwrap();
            let band = ds.rasterband(1).unwrap();
            let got = crate::io::read_classes(&band, Rect { x: 0, y: 0, w, h }, "test").unwrap();
            assert_eq!(got, classes, "pack {pack}");
        }
        // The default threshold keeps small rasters uncompressed.
        let path = dir.path().join("default.tif");
        ClassRaster::create(&path, w, h, tile, &georef, &[])
            .unwrap()
            .close()
            .unwrap();
        assert_eq!(compression(&path), None);
    }
}
