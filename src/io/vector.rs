//! GDAL/OGR output of `detect --zones`: one MultiPolygon per landing zone (exact pixel
//! boundaries, holes kept, valid by construction: `algo::outline`) with the statistics of
//! `zones`, and in a GeoPackage a second layer of touchdown points. Features are written as the
//! zones pass finishes them, in a fixed order, straight into the output file.

use std::path::Path;

use crate::algo::rtree::Entry;
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{
    FieldValue, Geometry, LayerAccess, LayerOptions, OGRFieldType, OGRwkbGeometryType,
};
use gdal::{Dataset, DriverManager, Metadata};

use crate::algo::outline::to_wkb_on;
use crate::engine::zones::{zone_pass, Zone, ZoneRun, ZoneSource};
use crate::error::{Error, Result};

/// The vector formats `--zones` writes, chosen by the file's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ZonesFormat {
    /// `.gpkg`: zones and touchdown layers, one transaction, R-tree spatial indexes.
    GeoPackage,
    /// `.geojson`: RFC 7946 (WGS 84 longitude/latitude, counter-clockwise shells, no `crs`).
    GeoJson,
    /// `.fgb`: FlatGeobuf with its packed R-tree.
    FlatGeobuf,
}

/// What `--zones` accepts, for messages.
pub const ZONES_EXTENSIONS: &str =
    ".gpkg (GeoPackage), .geojson (RFC 7946 GeoJSON), .fgb (FlatGeobuf)";

impl ZonesFormat {
    /// The format a zones file name asks for; `None` for any other extension.
    pub fn for_path(path: &Path) -> Option<ZonesFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "gpkg" => Some(ZonesFormat::GeoPackage),
            "geojson" => Some(ZonesFormat::GeoJson),
            "fgb" => Some(ZonesFormat::FlatGeobuf),
            _ => None,
        }
    }
    fn driver(self) -> &'static str {
        match self {
            ZonesFormat::GeoPackage => "GPKG",
            ZonesFormat::GeoJson => "GeoJSON",
            ZonesFormat::FlatGeobuf => "FlatGeobuf",
        }
    }
}

/// Radii of the zones written, for the summary.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RadiusDistribution {
    pub zones: u64,
    pub min_m: f64,
    pub median_m: f64,
    pub p90_m: f64,
    pub max_m: f64,
    /// Zones per inscribed-radius class: [0,1) [1,2) [2,4) [4,8) [8,16) [16,32) [32,∞) metres.
    pub histogram: [u64; 7],
}

fn distribution(mut radii: Vec<f64>) -> RadiusDistribution {
    if radii.is_empty() {
        return RadiusDistribution::default();
    }
    radii.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let q = |f: f64| radii[((radii.len() - 1) as f64 * f).round() as usize];
    let mut histogram = [0u64; 7];
    for &r in &radii {
        let bin = if r < 1.0 {
            0
        } else {
            ((r.log2().floor() as usize) + 1).min(6)
        };
        histogram[bin] += 1;
    }
    RadiusDistribution {
        zones: radii.len() as u64,
        min_m: radii[0],
        median_m: q(0.5),
        p90_m: q(0.9),
        max_m: *radii.last().unwrap(),
        histogram,
    }
}

/// Attribute fields of a zone, in order.
const FIELDS: [(&str, OGRFieldType::Type); 12] = [
    ("id", OGRFieldType::OFTInteger64),
    ("area_m2", OGRFieldType::OFTReal),
    ("centroid_x", OGRFieldType::OFTReal),
    ("centroid_y", OGRFieldType::OFTReal),
    ("lon", OGRFieldType::OFTReal),
    ("lat", OGRFieldType::OFTReal),
    ("mean_slope_deg", OGRFieldType::OFTReal),
    ("max_slope_deg", OGRFieldType::OFTReal),
    ("inscribed_radius_m", OGRFieldType::OFTReal),
    ("touchdown_x", OGRFieldType::OFTReal),
    ("touchdown_y", OGRFieldType::OFTReal),
    ("pixels", OGRFieldType::OFTInteger64),
];

/// Attribute fields of a touchdown point, in order.
const POINT_FIELDS: [(&str, OGRFieldType::Type); 5] = [
    ("id", OGRFieldType::OFTInteger64),
    ("inscribed_radius_m", OGRFieldType::OFTReal),
    ("area_m2", OGRFieldType::OFTReal),
    ("lon", OGRFieldType::OFTReal),
    ("lat", OGRFieldType::OFTReal),
];

/// The zones layer's name, and the touchdown layer's (GeoPackage only).
pub const ZONES_LAYER: &str = "landing_zones";
pub const TOUCHDOWN_LAYER: &str = "touchdown";

fn gdal_err(what: &str) -> impl FnOnce(gdal::errors::GdalError) -> Error + '_ {
    move |e| Error::gdal(what.to_string(), e)
}

/// Where the zones go and how they are placed on the map.
pub struct ZonesOutput<'a> {
    /// The file to create (new), in the format its extension names.
    pub path: &'a Path,
    pub geo_transform: [f64; 6],
    pub srs: Option<&'a SpatialRef>,
    /// Layer metadata: the run's parameters, with units in the names.
    pub metadata: &'a [(String, String)],
    /// The raster's size in pixels, which bounds a zone's outline (see [`GPKG_LARGE_PAGES_PX`]).
    pub pixels: u64,
    /// Returns once the transformation to WGS 84 that another thread is making is in GDAL's
    /// cache (`io::proj`): the writer's own one is then a clone of it.
    pub transform_made: Option<&'a (dyn Fn() + Sync)>,
    /// Into a copy of the published GeoPackage ([`copy_zones_file`]): the ids of its zones to
    /// delete (those the run does not keep: `engine::zones::Zone::kept`); the zones the pass
    /// marks kept are left as the copy holds them.
    pub delete: Option<&'a [u64]>,
}

/// From this raster size on, a GeoPackage is made with SQLite pages of 64 KiB instead of 4 KiB.
/// A zone is one blob, and a large zone's blob (tens of MB at 25 Mpx) is a chain of overflow
/// pages that SQLite writes one call per page: on a 36 Mpx mosaic's rerun, writing the 24.7 Mpx
/// zone took 128–185 ms with 4 KiB pages and 107–134 ms with 64 KiB ones, and the reruns 0.84–1.08
/// against 0.76–0.93 s (docs/PERFORMANCE.md run S; zones written in grid order, as here, are as
/// fast with either size). Below it, where a zone's blob is a few MB at
/// most, the small pages keep the file small (a 1 Mpx scene's 44 zones: 0.24 against 1.9 MB).
pub const GPKG_LARGE_PAGES_PX: u64 = 4_000_000;

/// The SQLite pragma that sets them, through GDAL's `OGR_SQLITE_PRAGMA` (applied when the file
/// is created).
const GPKG_LARGE_PAGES: &str = "page_size=65536";

/// No rollback journal and no sync of SQLite's own for the copy of the published GeoPackage a
/// rerun updates: the copy is private until it is published, a failed run discards it, and
/// publication syncs it before renaming it into place (`engine::atomic::Staged`). With SQLite's
/// defaults its commit journalled every page it changed and waited for two syncs: 41.5 ms
/// against 1.7 ms (200 zones deleted and written again, docs/PERFORMANCE.md run Z). A new
/// file keeps SQLite's own sync, at its commit on the zones' thread, while the COG may still be
/// being written.
const GPKG_PRIVATE: [&str; 2] = ["journal_mode=OFF", "synchronous=OFF"];

/// Deleted rows are not overwritten with zeros (Debian builds SQLite with `secure_delete` on):
/// deleting a 29 Mpx zone took 118–149 ms so, 10 ms with `FAST` (docs/PERFORMANCE.md run Z).
const GPKG_FAST_DELETE: &str = "secure_delete=FAST";

/// Runs `open` with `OGR_SQLITE_PRAGMA` on this thread holding `pragmas` besides the user's own
/// (a pragma the user sets is theirs: ours for it is left out).
fn with_pragmas<T>(pragmas: &[&str], open: impl FnOnce() -> T) -> T {
    const KEY: &str = "OGR_SQLITE_PRAGMA";
    let theirs = gdal::config::get_config_option(KEY, "").unwrap_or_default();
    let set = |p: &str| {
        p.split('=')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
    };
    let their_keys: Vec<String> = theirs.split(',').map(set).collect();
    let mut all: Vec<&str> = theirs.split(',').filter(|p| !p.trim().is_empty()).collect();
    all.extend(pragmas.iter().filter(|p| !their_keys.contains(&set(p))));
    crate::io::with_thread_option(KEY, &all.join(","), open)
}

/// Runs the zones pass (`engine::zones`, on every thread of `run`) and writes one feature per
/// zone to `out.path` as each zone is finished; returns the radii of the zones written.
pub fn write_zones<Z: ZoneSource>(
    out: &ZonesOutput<'_>,
    run: &ZoneRun<'_, Z>,
) -> Result<ZonesWritten> {
    write_zones_into(create_zones_file(out)?, out, run)
}

/// A zones file created with its layers (empty), for [`write_zones_into`].
pub struct ZonesFile {
    ds: Dataset,
    format: ZonesFormat,
    path: std::path::PathBuf,
    /// A copy of the published file, opened for update ([`copy_zones_file`]).
    copy: bool,
    /// A new GeoPackage's R-trees, filled once its features are in (`io::gpkg_index`).
    index_later: Vec<crate::io::gpkg_index::IndexLater>,
}

/// What writing the zones gave: the radii of all of them, the zones touching each tile (id
/// and pixels: what a rerun updating the file deletes, `commands::zone_index`).
pub struct ZonesWritten {
    pub radii: RadiusDistribution,
    /// Per tile: id, pixels, interior (`engine::zones::Zone::interior`).
    pub zones_by_tile: Vec<Vec<(u64, u64, bool)>>,
}

/// Creates `out.path` in the format its extension names, with its layers, their fields and
/// metadata (and a GeoPackage's R-trees).
pub fn create_zones_file(out: &ZonesOutput<'_>) -> Result<ZonesFile> {
    let format = ZonesFormat::for_path(out.path).ok_or_else(|| {
        Error::Input(format!(
            "--zones {}: unknown extension; use one of {ZONES_EXTENSIONS}",
            out.path.display()
        ))
    })?;
    if format == ZonesFormat::GeoJson && out.srs.is_none() {
        return Err(Error::Input(format!(
            "--zones {}: RFC 7946 GeoJSON is WGS 84, and the inputs have no CRS to transform \
             from; give the inputs' CRS with -a_srs, or write .gpkg or .fgb",
            out.path.display()
        )));
    }
    let driver =
        DriverManager::get_driver_by_name(format.driver()).map_err(gdal_err("zones driver"))?;
    let create = || crate::io::unchecked_options(|| driver.create_vector_only(out.path));
    let made = match format == ZonesFormat::GeoPackage && out.pixels >= GPKG_LARGE_PAGES_PX {
        true => with_pragmas(&[GPKG_LARGE_PAGES], create),
        false => create(),
    };
    let mut ds = made.map_err(|e| Error::gdal(format!("creating {}", out.path.display()), e))?;
    let index_later = if format == ZonesFormat::GeoPackage {
        // One transaction for the tables: in autocommit the layers' tables, metadata and
        // R-trees were ~20 transactions (0.02 s of a rerun, by `strace -tt`).
        let mut txn = ds
            .start_transaction()
            .map_err(gdal_err("starting the zones transaction"))?;
        let later = create_layers(&mut txn, out, format)?;
        txn.commit().map_err(|e| {
            Error::Runtime(format!(
                "creating the zones layers failed: {e}: {}",
                crate::io::last_gdal_message()
            ))
        })?;
        later
    } else {
        create_layers(&mut ds, out, format)?
    };
    Ok(ZonesFile {
        ds,
        format,
        path: out.path.to_path_buf(),
        copy: false,
        index_later,
    })
}

/// Copies the published GeoPackage `published` to `path` and opens the copy for update: a
/// rerun then deletes and inserts only the zones near what changed ([`ZonesOutput::delete`]),
/// and the copy replaces the published file as a new file would. The caller has checked that
/// `published` is the file the last run wrote (`commands::zone_index`).
pub fn copy_zones_file(published: &Path, path: &Path) -> Result<ZonesFile> {
    std::fs::copy(published, path).map_err(|e| {
        Error::io(
            format!("copying {} to {}", published.display(), path.display()),
            e,
        )
    })?;
    let open = || {
        Dataset::open_ex(
            path,
            gdal::DatasetOptions {
                open_flags: gdal::GdalOpenFlags::GDAL_OF_VECTOR
                    | gdal::GdalOpenFlags::GDAL_OF_UPDATE,
                allowed_drivers: Some(&["GPKG"]),
                ..Default::default()
            },
        )
    };
    let pragmas = [GPKG_PRIVATE[0], GPKG_PRIVATE[1], GPKG_FAST_DELETE];
    let ds = with_pragmas(&pragmas, open)
        .map_err(|e| Error::gdal(format!("opening {} for update", path.display()), e))?;
    // The copy's pages on disk while the zones are written, not all at the commit's sync.
    crate::engine::atomic::flush_soon(path);
    Ok(ZonesFile {
        ds,
        format: ZonesFormat::GeoPackage,
        path: path.to_path_buf(),
        copy: true,
        index_later: Vec::new(),
    })
}

/// [`write_zones`] into a file [`create_zones_file`] made for `out`.
pub fn write_zones_into<Z: ZoneSource>(
    file: ZonesFile,
    out: &ZonesOutput<'_>,
    run: &ZoneRun<'_, Z>,
) -> Result<ZonesWritten> {
    let ZonesFile {
        mut ds,
        format,
        path,
        copy,
        index_later,
    } = file;
    if path != out.path {
        return Err(Error::Internal(format!(
            "zones made for {} written as {}",
            path.display(),
            out.path.display()
        )));
    }
    // A copy is updated with the zones the pass did not keep; a new file gets them all.
    if copy != (out.delete.is_some() && run.unchanged.is_some()) {
        return Err(Error::Internal(
            "a zones file updated without its kept zones, or rewritten with them".into(),
        ));
    }
    let written = if format == ZonesFormat::GeoPackage {
        // The features in one transaction: SQLite writes far faster so.
        let txn = ds
            .start_transaction()
            .map_err(gdal_err("starting the zones transaction"))?;
        if let Some(ids) = out.delete {
            delete_zones(&txn, ids)?;
        }
        let mut written = write_features(&txn, out, run, (true, !index_later.is_empty()))?;
        fill_indexes(&txn, &index_later, &mut written)?;
        txn.commit().map_err(|e| {
            Error::Runtime(format!(
                "committing the zones failed: {e}: {}",
                crate::io::last_gdal_message()
            ))
        })?;
        if copy {
            // GDAL grows a layer's extent as features come, never shrinks it: a clean run's.
            set_extent(&ds, ZONES_LAYER, written.zones_extent)?;
            set_extent(&ds, TOUCHDOWN_LAYER, written.points_extent)?;
        }
        written
    } else {
        write_features(&ds, out, run, (false, false))?
    };
    ds.close().map_err(gdal_err("closing the zones file"))?;
    Ok(ZonesWritten {
        radii: distribution(written.radii),
        zones_by_tile: written.zones_by_tile,
    })
}

/// Fills each R-tree left for the end (`io::gpkg_index`): packed from the boxes kept as the
/// features were written, or by SQLite from the features when there were too many to keep.
fn fill_indexes(
    ds: &Dataset,
    later: &[crate::io::gpkg_index::IndexLater],
    written: &mut Written,
) -> Result<()> {
    use crate::io::gpkg_index::{fill, fill_by_sqlite, MAX_PACKED};
    for l in later {
        let boxes = match l.layer() {
            ZONES_LAYER => std::mem::take(&mut written.boxes[0]),
            TOUCHDOWN_LAYER => std::mem::take(&mut written.boxes[1]),
            other => {
                return Err(Error::Internal(format!(
                    "no boxes kept for the layer {other}"
                )))
            }
        };
        match boxes.len() > MAX_PACKED {
            true => fill_by_sqlite(ds, l)?,
            false => fill(ds, l, boxes)?,
        }
    }
    Ok(())
}

/// Whether the copy's kept zones have the longitudes and latitudes this run would write: every
/// touchdown point of `file` (a copy, [`copy_zones_file`]) transforms to the `lon`, `lat` it
/// holds, to the bit, with this run's transformation to WGS 84. A kept zone's are not computed
/// again, and PROJ's choice of operation can change under the same GDAL and CRS (a grid
/// installed, another database); then the file is written anew. `transform_made` as in
/// [`ZonesOutput`].
pub fn lonlat_agree(
    file: &ZonesFile,
    srs: Option<&SpatialRef>,
    transform_made: Option<&(dyn Fn() + Sync)>,
) -> Result<bool> {
    if let Some(made) = transform_made {
        made();
    }
    let to_wgs84 = wgs84_transform(srs)?;
    let mut points = file
        .ds
        .layer_by_name(TOUCHDOWN_LAYER)
        .map_err(gdal_err("touchdown layer"))?;
    let (lon, lat) = (3, 4); // POINT_FIELDS
    let (mut xs, mut ys, mut held) = (Vec::new(), Vec::new(), Vec::new());
    for f in points.features() {
        let Some(g) = f.geometry() else {
            return Ok(false);
        };
        let (x, y, _) = g.get_point(0);
        xs.push(x);
        ys.push(y);
        let field = |i| f.field_as_double(i).map_err(gdal_err("touchdown field"));
        held.push((field(lon)?, field(lat)?));
    }
    let Some(t) = to_wgs84 else {
        return Ok(held.iter().all(|&h| h == (None, None)));
    };
    if xs.is_empty() {
        return Ok(true);
    }
    let mut zs = vec![0.0; xs.len()];
    t.transform_coords(&mut xs, &mut ys, &mut zs)
        .map_err(gdal_err("transforming the touchdown points"))?;
    let same = |(a, b): (f64, f64), h: (Option<f64>, Option<f64>)| {
        h.0.map(f64::to_bits) == Some(a.to_bits()) && h.1.map(f64::to_bits) == Some(b.to_bits())
    };
    Ok(xs.into_iter().zip(ys).zip(held).all(|(p, h)| same(p, h)))
}

/// Deletes the zones `ids` (their fids) and their touchdown points; SQLite's triggers take
/// them out of the R-trees.
fn delete_zones(ds: &Dataset, ids: &[u64]) -> Result<()> {
    for chunk in ids.chunks(500) {
        let list: Vec<String> = chunk.iter().map(u64::to_string).collect();
        for layer in [ZONES_LAYER, TOUCHDOWN_LAYER] {
            let delete = format!("DELETE FROM \"{layer}\" WHERE fid IN ({})", list.join(","));
            sql(ds, delete, "deleting the zones that changed")?;
        }
    }
    Ok(())
}

/// A layer's extent `[min_x, min_y, max_x, max_y]`, or none when it has no features.
type Extent = Option<[f64; 4]>;

fn grow(e: &mut Extent, (x, y): (f64, f64)) {
    let b = e.get_or_insert([x, y, x, y]);
    *b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
}

/// Sets a GeoPackage layer's extent in `gpkg_contents` (after GDAL has written its own).
fn set_extent(ds: &Dataset, layer: &str, extent: Extent) -> Result<()> {
    let values = match extent {
        Some([a, b, c, d]) => format!("min_x = {a:?}, min_y = {b:?}, max_x = {c:?}, max_y = {d:?}"),
        None => "min_x = NULL, min_y = NULL, max_x = NULL, max_y = NULL".to_string(),
    };
    let table = format!("lower(table_name) = lower('{layer}')");
    sql(
        ds,
        format!("UPDATE gpkg_contents SET {values} WHERE {table}"),
        "setting the zones' extent",
    )
}

/// Runs one SQL statement that returns no rows (`what` names it in an error).
fn sql(ds: &Dataset, statement: String, what: &str) -> Result<()> {
    ds.execute_sql(statement, None, gdal::vector::sql::Dialect::DEFAULT)
        .map_err(gdal_err(what))?;
    Ok(())
}

/// A zones file made ahead ([`zones_file_ahead`]), or why it could not be made.
pub type ZonesAhead = Result<ZonesFile>;

/// The zones file made before the zones pass, while the raster passes run on other threads
/// (`detect::produce`): its tables, the CRS's entry and the R-trees took 12–38 ms on the path
/// of a nightly rerun (`-v` timestamps). The transformation to WGS 84 that the touchdown points
/// need is the PROJ thread's to make (`io::proj`); the CRS, given as `EPSG:n`, reads in 2 ms
/// on any thread (`io::crs`).
pub fn zones_file_ahead(
    path: &Path,
    wkt: Option<&str>,
    geo_transform: [f64; 6],
    metadata: &[(String, String)],
    pixels: u64,
) -> ZonesAhead {
    let srs = match wkt {
        Some(def) => Some(crate::io::crs::spatial_ref(def)?),
        None => None,
    };
    let file = create_zones_file(&ZonesOutput {
        path,
        geo_transform,
        srs: srs.as_ref(),
        metadata,
        pixels,
        transform_made: None,
        delete: None,
    })?;
    Ok(file)
}

/// The zones layer, and in a GeoPackage the touchdown layer, with their fields and metadata.
fn create_layers(
    ds: &mut Dataset,
    out: &ZonesOutput<'_>,
    format: ZonesFormat,
) -> Result<Vec<crate::io::gpkg_index::IndexLater>> {
    let layer_opts: &[&str] = match format {
        ZonesFormat::GeoJson => &["RFC7946=YES", "WRITE_NAME=NO"],
        ZonesFormat::FlatGeobuf => &["SPATIAL_INDEX=YES"],
        // The R-tree is made below, before the first feature (see `index_as_written`).
        ZonesFormat::GeoPackage => &["SPATIAL_INDEX=NO"],
    };
    let mut zl = ds
        .create_layer(LayerOptions {
            name: ZONES_LAYER,
            srs: out.srs,
            ty: OGRwkbGeometryType::wkbMultiPolygon,
            options: Some(layer_opts),
        })
        .map_err(gdal_err("zones layer"))?;
    zl.create_defn_fields(&FIELDS)
        .map_err(gdal_err("zone fields"))?;
    set_layer_metadata(&mut zl, out.metadata)?;
    if format == ZonesFormat::GeoPackage {
        let mut tl = ds
            .create_layer(LayerOptions {
                name: TOUCHDOWN_LAYER,
                srs: out.srs,
                ty: OGRwkbGeometryType::wkbPoint,
                options: Some(&["SPATIAL_INDEX=NO"]),
            })
            .map_err(gdal_err("touchdown layer"))?;
        tl.create_defn_fields(&POINT_FIELDS)
            .map_err(gdal_err("touchdown fields"))?;
        set_layer_metadata(&mut tl, out.metadata)?;
        index_as_written(ds, &[ZONES_LAYER, TOUCHDOWN_LAYER])?;
        return crate::io::gpkg_index::defer(ds, &[ZONES_LAYER, TOUCHDOWN_LAYER]);
    }
    Ok(Vec::new())
}

/// Creates each GeoPackage layer's R-tree spatial index while the layer is still empty: GDAL
/// makes its table, triggers and `gpkg_extensions` entry as for any indexed layer. A new file's
/// trees are then filled whole once the features are in (`io::gpkg_index`), a copy's kept by
/// the triggers. GDAL's default defers the index to the close, which then reads every geometry
/// back (0.07 s of a 31 MB file whose largest zone alone has 1.8 M vertices) and inserts the
/// boxes one by one.
fn index_as_written(ds: &Dataset, layers: &[&str]) -> Result<()> {
    for name in layers {
        let geom = crate::io::gpkg_index::geometry_column(ds, name)?;
        let index = format!("SELECT CreateSpatialIndex('{name}', '{geom}')");
        sql(ds, index, "creating the zones' spatial index")?;
    }
    Ok(())
}

/// Layer metadata (GeoPackage: `gpkg_metadata`; FlatGeobuf and GeoJSON keep what they can).
fn set_layer_metadata(layer: &mut gdal::vector::Layer, items: &[(String, String)]) -> Result<()> {
    for (k, v) in items {
        layer
            .set_metadata_item(k, v, "")
            .map_err(gdal_err("zones layer metadata"))?;
    }
    Ok(())
}

/// What [`write_features`] gives: every zone's radius, the zones touching each tile, and the
/// extents of all zones and of their touchdown points (kept ones too).
struct Written {
    radii: Vec<f64>,
    zones_by_tile: Vec<Vec<(u64, u64, bool)>>,
    zones_extent: Extent,
    points_extent: Extent,
    /// Each written feature's R-tree box, zones then points (when the R-trees are filled at
    /// the end), until [`gpkg_index::MAX_PACKED`](crate::io::gpkg_index::MAX_PACKED).
    boxes: [Vec<Entry>; 2],
}

/// The zones pass, each finished zone written as a feature (and a touchdown point) unless it
/// is kept in the file being updated; in a GeoPackage a zone's fid is its id, so a file
/// updated holds the rows a new one would.
fn write_features<Z: ZoneSource>(
    ds: &Dataset,
    out: &ZonesOutput<'_>,
    run: &ZoneRun<'_, Z>,
    (touchdown, keep_boxes): (bool, bool),
) -> Result<Written> {
    let gt = out.geo_transform;
    let zones = ds
        .layer_by_name(ZONES_LAYER)
        .map_err(gdal_err("zones layer"))?;
    let points = if touchdown {
        Some(
            ds.layer_by_name(TOUCHDOWN_LAYER)
                .map_err(gdal_err("touchdown layer"))?,
        )
    } else {
        None
    };
    // Made at the first zone ([`lon_lat`]).
    let mut to_wgs84: Option<Option<CoordTransform>> = None;
    let at = |col: f64, row: f64| {
        (
            gt[0] + col * gt[1] + row * gt[2],
            gt[3] + col * gt[4] + row * gt[5],
        )
    };
    let cell_area = run.cell.area();
    let mut w = Written {
        radii: Vec::new(),
        zones_by_tile: vec![Vec::new(); run.grid.len()],
        zones_extent: None,
        points_extent: None,
        boxes: [Vec::new(), Vec::new()],
    };
    // `b` gives the box (min x, max x, min y, max y) only when one is kept.
    let keep = |w: &mut Written, layer: usize, id: u64, b: &dyn Fn() -> [f64; 4]| {
        let held = &mut w.boxes[layer];
        if keep_boxes && held.len() <= crate::io::gpkg_index::MAX_PACKED {
            held.push(Entry::new(id as i64, b()));
        }
    };
    // The fid is the zone's id in a GeoPackage (FlatGeobuf and GeoJSON number their own).
    let fid = |id: u64| touchdown.then_some(id);
    zone_pass(run, &mut |zone: Zone| {
        let z = zone.stats;
        for &t in &zone.tiles {
            w.zones_by_tile[t as usize].push((zone.id, z.pixels, zone.interior));
        }
        let [r0, c0, r1, c1] = z.bbox;
        for corner in [(c0, r0), (c1 + 1, r1 + 1)] {
            grow(
                &mut w.zones_extent,
                crate::algo::outline::corner_at(&gt, corner),
            );
        }
        let (tx, ty) = at(z.touchdown.1 as f64 + 0.5, z.touchdown.0 as f64 + 0.5);
        grow(&mut w.points_extent, (tx, ty));
        let radius = z.inscribed_radius_m();
        w.radii.push(radius);
        if zone.kept {
            return Ok(());
        }
        // Of a large zone's vertices, at most two copies at a time: polygons and WKB, WKB and
        // OGR geometry, then OGR geometry and the file's blob while OGR writes it.
        let (wkb, area2) = to_wkb_on(&zone.polygons, &gt, run.threads.get());
        drop(zone.polygons);
        if area2 != 2 * z.pixels as i128 {
            return Err(Error::Internal(format!(
                "zone {}: the outline's area is not its {} pixels",
                zone.id, z.pixels
            )));
        }
        let (cx, cy) = at(
            z.sum_col / z.pixels as f64 + 0.5,
            z.sum_row / z.pixels as f64 + 0.5,
        );
        let (lon, lat) = lon_lat(&mut to_wgs84, out, (tx, ty))?;
        let area = z.pixels as f64 * cell_area;
        let id = Some(FieldValue::Integer64Value(zone.id as i64));
        let values = [
            id.clone(),
            Some(FieldValue::RealValue(area)),
            Some(FieldValue::RealValue(cx)),
            Some(FieldValue::RealValue(cy)),
            lon.map(FieldValue::RealValue),
            lat.map(FieldValue::RealValue),
            Some(FieldValue::RealValue(z.mean_slope_deg())),
            Some(FieldValue::RealValue(z.slope_max)),
            Some(FieldValue::RealValue(radius)),
            Some(FieldValue::RealValue(tx)),
            Some(FieldValue::RealValue(ty)),
            Some(FieldValue::Integer64Value(z.pixels as i64)),
        ];
        let geometry = Geometry::from_wkb(&wkb).map_err(gdal_err("zone geometry"))?;
        drop(wkb);
        keep(&mut w, 0, zone.id, &|| {
            let e = geometry.envelope();
            [e.MinX, e.MaxX, e.MinY, e.MaxY]
        });
        write_feature(&zones, (fid(zone.id), Some(geometry)), &values)?;
        if let Some(points) = &points {
            let mut p = Geometry::empty(OGRwkbGeometryType::wkbPoint)
                .map_err(gdal_err("touchdown point"))?;
            p.add_point_2d((tx, ty));
            let values = [
                id,
                Some(FieldValue::RealValue(radius)),
                Some(FieldValue::RealValue(area)),
                lon.map(FieldValue::RealValue),
                lat.map(FieldValue::RealValue),
            ];
            write_feature(points, (fid(zone.id), Some(p)), &values)?;
            keep(&mut w, 1, zone.id, &|| [tx, tx, ty, ty]);
        }
        Ok(())
    })?;
    Ok(w)
}

/// The longitude and latitude of `(x, y)`, none without a CRS; the transformation is made at
/// the first point (the zones' tiles run meanwhile, and one being made on another thread,
/// `transform_made`, is then more likely done).
fn lon_lat(
    to_wgs84: &mut Option<Option<CoordTransform>>,
    out: &ZonesOutput<'_>,
    (x, y): (f64, f64),
) -> Result<(Option<f64>, Option<f64>)> {
    if to_wgs84.is_none() {
        if let Some(made) = out.transform_made {
            made();
        }
        *to_wgs84 = Some(wgs84_transform(out.srs)?);
    }
    Ok(match to_wgs84.as_ref().and_then(Option::as_ref) {
        Some(t) => {
            let (mut xs, mut ys, mut zs) = ([x], [y], [0.0]);
            t.transform_coords(&mut xs, &mut ys, &mut zs)
                .map_err(gdal_err("transforming a touchdown point"))?;
            (Some(xs[0]), Some(ys[0]))
        }
        None => (None, None),
    })
}

/// Makes and drops the transformation from the CRS `definition` to WGS 84: GDAL keeps a
/// dropped transformation in its cache, and the zones writer's own one is then a clone of it
/// (0.2 ms) instead of a search of PROJ's operations (20–40 ms). Any failure is the writer's
/// to report.
pub(crate) fn cache_wgs84_transform(definition: &str) {
    if let Ok(s) = crate::io::crs::spatial_ref(definition) {
        drop(wgs84_transform(Some(&s)));
    }
}

/// A transformation from `srs` to WGS 84 longitude/latitude, when the raster has a CRS.
fn wgs84_transform(srs: Option<&SpatialRef>) -> Result<Option<CoordTransform>> {
    let Some(s) = srs else { return Ok(None) };
    let mut wgs = SpatialRef::from_epsg(4326).map_err(gdal_err("EPSG:4326"))?;
    wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let mut s = s.clone();
    s.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    Ok(Some(
        CoordTransform::new(&s, &wgs).map_err(gdal_err("transform to WGS 84"))?,
    ))
}

/// Writes one feature with `values` (None = null field), its fid if given (else the layer
/// numbers it) and an optional geometry.
fn write_feature(
    layer: &gdal::vector::Layer,
    (fid, geometry): (Option<u64>, Option<Geometry>),
    values: &[Option<FieldValue>],
) -> Result<()> {
    let mut f = gdal::vector::Feature::new(layer.defn()).map_err(gdal_err("feature"))?;
    let fid = match fid {
        Some(id) => i64::try_from(id)
            .map_err(|_| Error::Internal(format!("zone id {id} is past a GeoPackage's fids")))?,
        None => -1, // OGRNullFID
    };
    // The feature takes the geometry itself: the crate's `set_geometry` copies it, which for
    // the largest zones (millions of vertices) cost as much time and memory again.
    // SAFETY: `f` is a valid feature; OGR_F_SetFID only stores the number. `into_c_geometry`
    // gives up ownership of a valid geometry handle and OGR_F_SetGeometryDirectly takes it (the
    // feature frees it), on success or failure.
    let err = unsafe {
        gdal_sys::OGR_F_SetFID(f.c_feature(), fid);
        match geometry {
            Some(g) => gdal_sys::OGR_F_SetGeometryDirectly(f.c_feature(), g.into_c_geometry()),
            None => gdal_sys::OGRErr::OGRERR_NONE,
        }
    };
    if err != gdal_sys::OGRErr::OGRERR_NONE {
        return Err(Error::Runtime(format!(
            "zone geometry: OGR_F_SetGeometryDirectly failed ({err})"
        )));
    }
    for (i, v) in values.iter().enumerate() {
        match v {
            Some(v) => f.set_field(i, v),
            None => f.set_field_null(i),
        }
        .map_err(gdal_err("zone field"))?;
    }
    f.create(layer).map_err(gdal_err("writing a zone"))
}
