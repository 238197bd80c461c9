//! GDAL/OGR output of `detect --zones`: one polygon per landing zone, exact pixel boundaries
//! and holes by GDAL's polygonizer, with the statistics of `zones`.

use std::ffi::{c_char, CString};
use std::path::Path;

use gdal::raster::RasterCreationOptions;
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{
    FieldValue, Geometry, LayerAccess, LayerOptions, OGRFieldType, OGRwkbGeometryType,
};
use gdal::{Dataset, DriverManager};

use crate::error::{Error, Result};

/// The OGR driver for a zones file name: GeoJSON for `.geojson`/`.json`, else GeoPackage.
pub fn driver_for(path: &Path) -> &'static str {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .as_deref()
    {
        Some("geojson") | Some("json") => "GeoJSON",
        _ => "GPKG",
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

fn gdal_err(what: &str) -> impl FnOnce(gdal::errors::GdalError) -> Error + '_ {
    move |e| Error::gdal(what.to_string(), e)
}

/// Runs the zones pass over the class raster `classes` and writes one polygon per zone to
/// `out` (created new). Bounded memory: per-pixel zone ids go to a raster, statistics and raw
/// polygons to a scratch GeoPackage in `work`, and SQLite joins them on disk.
pub fn write_zones(
    classes: &Path,
    out: &Path,
    work: &Path,
    cell: crate::algo::params::CellSize,
    tile: usize,
    mut slope: impl FnMut(crate::algo::grid::TileId) -> Result<Vec<f64>>,
    progress: crate::engine::progress::Mode,
) -> Result<RadiusDistribution> {
    let src = Dataset::open(classes).map_err(gdal_err("opening the classes"))?;
    let gt = src.geo_transform().map_err(gdal_err("geotransform"))?;
    let srs = src.spatial_ref().ok();
    let (w, h) = src.raster_size();
    let grid = crate::algo::grid::TileGrid::new(w, h, tile)?;
    let bar = crate::engine::progress::Pass::start(progress, "zones", grid.len() as u64);
    let band = src.rasterband(1).map_err(gdal_err("class band"))?;
    let read = |rect: crate::algo::grid::Rect| crate::io::read_classes(&band, rect, "--zones");
    // Zone ids per pixel (0 off the zones): the polygonizer's source, mask and value.
    let ids_path = work.join("zone-ids.tif");
    let gtiff = DriverManager::get_driver_by_name("GTiff").map_err(gdal_err("GTiff"))?;
    let opts = RasterCreationOptions::from_iter([
        "TILED=YES",
        "COMPRESS=ZSTD",
        "ZSTD_LEVEL=1",
        "BIGTIFF=IF_SAFER",
    ]);
    let mut ids = gtiff
        .create_with_band_type_with_options::<u32, _>(&ids_path, w, h, 1, &opts)
        .map_err(gdal_err("creating the zone ids"))?;
    ids.set_geo_transform(&gt)
        .map_err(gdal_err("geotransform"))?;
    // Scratch GeoPackage: statistics now, raw polygons after.
    let gpkg = DriverManager::get_driver_by_name("GPKG").map_err(gdal_err("GPKG driver"))?;
    let raw_path = work.join("zones-scratch.gpkg");
    let mut raw = gpkg
        .create_vector_only(&raw_path)
        .map_err(gdal_err("creating the zones scratch"))?;
    let to_wgs84 = match &srs {
        Some(s) => {
            let mut wgs = SpatialRef::from_epsg(4326).map_err(gdal_err("EPSG:4326"))?;
            wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
            let mut s = s.clone();
            s.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
            Some(CoordTransform::new(&s, &wgs).map_err(gdal_err("transform to WGS 84"))?)
        }
        None => None,
    };
    let at = |col: f64, row: f64| {
        (
            gt[0] + col * gt[1] + row * gt[2],
            gt[3] + col * gt[4] + row * gt[5],
        )
    };
    let mut radii = Vec::new();
    {
        let stats = raw
            .create_layer(LayerOptions {
                name: "stats",
                srs: None,
                ty: OGRwkbGeometryType::wkbNone,
                options: None,
            })
            .map_err(gdal_err("stats layer"))?;
        stats
            .create_defn_fields(&FIELDS)
            .map_err(gdal_err("stats fields"))?;
        // SAFETY: the layer handle lives until the commit below.
        unsafe { gdal_sys::OGR_L_StartTransaction(stats.c_layer()) };
        let mut id_band = ids.rasterband(1).map_err(gdal_err("id band"))?;
        crate::algo::zones::zone_pass(
            grid,
            cell,
            read,
            |id| {
                bar.inc(1);
                slope(id)
            },
            |zid, z| {
                let (cx, cy) = at(
                    z.sum_col / z.pixels as f64 + 0.5,
                    z.sum_row / z.pixels as f64 + 0.5,
                );
                let (tx, ty) = at(z.touchdown.1 as f64 + 0.5, z.touchdown.0 as f64 + 0.5);
                let (lon, lat) = match &to_wgs84 {
                    Some(t) => {
                        let (mut xs, mut ys, mut zs) = ([tx], [ty], [0.0]);
                        t.transform_coords(&mut xs, &mut ys, &mut zs)
                            .map_err(gdal_err("transforming a touchdown point"))?;
                        (Some(xs[0]), Some(ys[0]))
                    }
                    None => (None, None),
                };
                let radius = z.inscribed_radius_m();
                radii.push(radius);
                let values = [
                    Some(FieldValue::Integer64Value(i64::from(zid))),
                    Some(FieldValue::RealValue(z.pixels as f64 * cell.area())),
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
                let mut f =
                    gdal::vector::Feature::new(stats.defn()).map_err(gdal_err("feature"))?;
                for (i, v) in values.iter().enumerate() {
                    match v {
                        Some(v) => f.set_field(i, v),
                        None => f.set_field_null(i),
                    }
                    .map_err(gdal_err("zone field"))?;
                }
                f.create(&stats)
                    .map_err(gdal_err("writing zone statistics"))
            },
            |rect, zone_ids| {
                let mut b = gdal::raster::Buffer::new((rect.w, rect.h), zone_ids.to_vec());
                id_band
                    .write((rect.x as isize, rect.y as isize), (rect.w, rect.h), &mut b)
                    .map_err(gdal_err("writing zone ids"))
            },
        )?;
        // SAFETY: as above.
        unsafe { gdal_sys::OGR_L_CommitTransaction(stats.c_layer()) };
    }
    // The slope readers (and their block caches) are done: free them before polygonizing,
    // where the peak memory is.
    drop(slope);
    ids.flush_cache()
        .map_err(gdal_err("flushing the zone ids"))?;
    // Raw polygons, 8-connected, holes included, each carrying its zone id.
    {
        let poly = raw
            .create_layer(LayerOptions {
                name: "raw",
                srs: srs.as_ref(),
                ty: OGRwkbGeometryType::wkbPolygon,
                options: None,
            })
            .map_err(gdal_err("raw layer"))?;
        poly.create_defn_fields(&[("zid", OGRFieldType::OFTInteger64)])
            .map_err(gdal_err("raw field"))?;
        let ib = ids.rasterband(1).map_err(gdal_err("id band"))?;
        let opt = CString::new("8CONNECTED=8").expect("no NUL");
        let mut opts: [*mut c_char; 2] = [opt.as_ptr() as *mut c_char, std::ptr::null_mut()];
        // SAFETY: band and layer handles are alive for the call; options NULL-terminated.
        let err = unsafe {
            gdal_sys::OGR_L_StartTransaction(poly.c_layer());
            let e = gdal_sys::GDALPolygonize(
                ib.c_rasterband(),
                ib.c_rasterband(),
                poly.c_layer(),
                0,
                opts.as_mut_ptr(),
                None,
                std::ptr::null_mut(),
            );
            gdal_sys::OGR_L_CommitTransaction(poly.c_layer());
            e
        };
        if err != gdal_sys::CPLErr::CE_None {
            return Err(Error::Runtime(format!(
                "polygonizing the landing zones failed: {}",
                crate::io::last_gdal_message()
            )));
        }
    }
    drop(ids);
    bar.finish();
    let bar = crate::engine::progress::Pass::start(progress, "polygons", 1);
    raw.execute_sql(
        "CREATE INDEX stats_id ON stats(id)",
        None,
        gdal::vector::sql::Dialect::SQLITE,
    )
    .map_err(gdal_err("indexing zone statistics"))?;
    // The join, on disk: polygons with their statistics, in id order.
    let driver =
        DriverManager::get_driver_by_name(driver_for(out)).map_err(gdal_err("zones driver"))?;
    let mut ds = driver
        .create_vector_only(out)
        .map_err(|e| Error::gdal(format!("creating {}", out.display()), e))?;
    let layer = ds
        .create_layer(LayerOptions {
            name: "landing_zones",
            srs: srs.as_ref(),
            ty: OGRwkbGeometryType::wkbPolygon,
            options: None,
        })
        .map_err(gdal_err("zones layer"))?;
    layer
        .create_defn_fields(&FIELDS)
        .map_err(gdal_err("zone fields"))?;
    let cols = FIELDS
        .iter()
        .map(|f| format!("s.{}", f.0))
        .collect::<Vec<_>>()
        .join(", ");
    let sql = format!(
        "SELECT r.geom AS geom, {cols} FROM raw r JOIN stats s ON s.id = r.zid ORDER BY s.id"
    );
    let mut joined = raw
        .execute_sql(&sql, None, gdal::vector::sql::Dialect::SQLITE)
        .map_err(gdal_err("joining polygons and statistics"))?
        .ok_or_else(|| Error::Internal("the join returned no layer".into()))?;
    // SAFETY: the layer handle lives until the commit below; drivers without transactions refuse.
    let tx = unsafe { gdal_sys::OGR_L_StartTransaction(layer.c_layer()) }
        == gdal_sys::OGRErr::OGRERR_NONE;
    let mut written = 0u64;
    for f in joined.features() {
        let Some(g) = f.geometry() else { continue };
        let mut out_f = gdal::vector::Feature::new(layer.defn()).map_err(gdal_err("feature"))?;
        out_f
            .set_geometry(Geometry::clone(g))
            .map_err(gdal_err("zone geometry"))?;
        for (i, (name, _)) in FIELDS.iter().enumerate() {
            let v = f
                .field(f.field_index(name).map_err(gdal_err("joined field"))?)
                .map_err(gdal_err("joined value"))?;
            match v {
                Some(v) => out_f.set_field(i, &v),
                None => out_f.set_field_null(i),
            }
            .map_err(gdal_err("zone field"))?;
        }
        out_f.create(&layer).map_err(gdal_err("writing a zone"))?;
        written += 1;
    }
    // SAFETY: as above.
    if tx
        && unsafe { gdal_sys::OGR_L_CommitTransaction(layer.c_layer()) }
            != gdal_sys::OGRErr::OGRERR_NONE
    {
        return Err(Error::Runtime(format!(
            "committing the zones failed: {}",
            crate::io::last_gdal_message()
        )));
    }
    bar.inc(1);
    bar.finish();
    let d = distribution(radii);
    if written != d.zones {
        return Err(Error::Internal(format!(
            "{written} polygons for {} zones",
            d.zones
        )));
    }
    Ok(d)
}
