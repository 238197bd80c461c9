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

use crate::engine::progress::Pass;
use crate::engine::zones::{zone_pass, ZoneRun, ZoneSource};
use crate::engine::ClassSource;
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

/// Runs the zones pass (`engine::zones`, on every thread of `run`) over the class raster
/// `classes` and writes one polygon per zone to `out` (created new). Bounded memory: per-pixel
/// zone ids go to a raster, statistics and raw polygons to a scratch GeoPackage in `work`, and
/// SQLite joins them on disk.
pub fn write_zones<Z: ZoneSource, C: ClassSource>(
    classes: &Path,
    out: &Path,
    work: &Path,
    run: &ZoneRun<'_, Z, C>,
) -> Result<RadiusDistribution> {
    let src = Dataset::open(classes).map_err(gdal_err("opening the classes"))?;
    let gt = src.geo_transform().map_err(gdal_err("geotransform"))?;
    let srs = src.spatial_ref().ok();
    let (w, h) = src.raster_size();
    drop(src);
    let gpkg = DriverManager::get_driver_by_name("GPKG").map_err(gdal_err("GPKG driver"))?;
    let mut raw = gpkg
        .create_vector_only(work.join("zones-scratch.gpkg"))
        .map_err(gdal_err("creating the zones scratch"))?;
    let ids_path = work.join("zone-ids.tif");
    let radii = zone_statistics(&mut raw, &ids_path, (w, h), gt, srs.as_ref(), run)?;
    polygonize(&mut raw, &ids_path, srs.as_ref())?;
    let bar = Pass::start(run.mode, "polygons", 1);
    let written = join_into(&raw, out, srs.as_ref())?;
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

/// The zones pass into the `stats` layer of `raw` and the zone-id raster at `ids_path`;
/// returns every zone's inscribed radius.
fn zone_statistics<Z: ZoneSource, C: ClassSource>(
    raw: &mut Dataset,
    ids_path: &Path,
    (w, h): (usize, usize),
    gt: [f64; 6],
    srs: Option<&SpatialRef>,
    run: &ZoneRun<'_, Z, C>,
) -> Result<Vec<f64>> {
    // Zone ids per pixel (0 off the zones): the polygonizer's source, mask and value.
    let gtiff = DriverManager::get_driver_by_name("GTiff").map_err(gdal_err("GTiff"))?;
    let opts = RasterCreationOptions::from_iter([
        "TILED=YES",
        "COMPRESS=ZSTD",
        "ZSTD_LEVEL=1",
        "BIGTIFF=IF_SAFER",
    ]);
    let mut ids = gtiff
        .create_with_band_type_with_options::<u32, _>(ids_path, w, h, 1, &opts)
        .map_err(gdal_err("creating the zone ids"))?;
    ids.set_geo_transform(&gt)
        .map_err(gdal_err("geotransform"))?;
    raw.create_layer(LayerOptions {
        name: "stats",
        srs: None,
        ty: OGRwkbGeometryType::wkbNone,
        options: None,
    })
    .map_err(gdal_err("stats layer"))?
    .create_defn_fields(&FIELDS)
    .map_err(gdal_err("stats fields"))?;
    let to_wgs84 = wgs84_transform(srs)?;
    let at = |col: f64, row: f64| {
        (
            gt[0] + col * gt[1] + row * gt[2],
            gt[3] + col * gt[4] + row * gt[5],
        )
    };
    let cell_area = run.cell.area();
    let mut radii = Vec::new();
    let txn = raw
        .start_transaction()
        .map_err(gdal_err("starting the statistics transaction"))?;
    {
        let stats = txn
            .layer_by_name("stats")
            .map_err(gdal_err("stats layer"))?;
        let mut id_band = ids.rasterband(1).map_err(gdal_err("id band"))?;
        zone_pass(
            run,
            &mut |zid, z| {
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
                    Some(FieldValue::RealValue(z.pixels as f64 * cell_area)),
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
                write_feature(&stats, None, &values)
            },
            &mut |rect, zone_ids| {
                let mut b = gdal::raster::Buffer::new((rect.w, rect.h), zone_ids.to_vec());
                id_band
                    .write((rect.x as isize, rect.y as isize), (rect.w, rect.h), &mut b)
                    .map_err(gdal_err("writing zone ids"))
            },
        )?;
    }
    txn.commit()
        .map_err(gdal_err("committing the zone statistics"))?;
    ids.flush_cache()
        .map_err(gdal_err("flushing the zone ids"))?;
    Ok(radii)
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

/// Writes one feature with `values` (None = null field) and an optional geometry.
fn write_feature(
    layer: &gdal::vector::Layer,
    geometry: Option<Geometry>,
    values: &[Option<FieldValue>],
) -> Result<()> {
    let mut f = gdal::vector::Feature::new(layer.defn()).map_err(gdal_err("feature"))?;
    if let Some(g) = geometry {
        f.set_geometry(g).map_err(gdal_err("zone geometry"))?;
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

/// Raw polygons of the zone ids into the `raw` layer, 8-connected, holes included, each
/// carrying its zone id.
fn polygonize(raw: &mut Dataset, ids_path: &Path, srs: Option<&SpatialRef>) -> Result<()> {
    raw.create_layer(LayerOptions {
        name: "raw",
        srs,
        ty: OGRwkbGeometryType::wkbPolygon,
        options: None,
    })
    .map_err(gdal_err("raw layer"))?
    .create_defn_fields(&[("zid", OGRFieldType::OFTInteger64)])
    .map_err(gdal_err("raw field"))?;
    let ids = Dataset::open(ids_path).map_err(gdal_err("opening the zone ids"))?;
    let ib = ids.rasterband(1).map_err(gdal_err("id band"))?;
    let txn = raw
        .start_transaction()
        .map_err(gdal_err("starting the polygon transaction"))?;
    let err = {
        let poly = txn.layer_by_name("raw").map_err(gdal_err("raw layer"))?;
        let opt = CString::new("8CONNECTED=8").expect("no NUL");
        let mut opts: [*mut c_char; 2] = [opt.as_ptr() as *mut c_char, std::ptr::null_mut()];
        // SAFETY: the band and layer handles outlive the call (`ids`, `poly` are alive), the
        // option list is NULL-terminated and its strings outlive the call; no progress callback.
        unsafe {
            gdal_sys::GDALPolygonize(
                ib.c_rasterband(),
                ib.c_rasterband(),
                poly.c_layer(),
                0,
                opts.as_mut_ptr(),
                None,
                std::ptr::null_mut(),
            )
        }
    };
    if err != gdal_sys::CPLErr::CE_None {
        return Err(Error::Runtime(format!(
            "polygonizing the landing zones failed: {}",
            crate::io::last_gdal_message()
        )));
    }
    txn.commit().map_err(gdal_err("committing the polygons"))
}

/// The join, on disk: polygons with their statistics, in id order, into a new `out`; returns
/// the number of features written.
fn join_into(raw: &Dataset, out: &Path, srs: Option<&SpatialRef>) -> Result<u64> {
    raw.execute_sql(
        "CREATE INDEX stats_id ON stats(id)",
        None,
        gdal::vector::sql::Dialect::SQLITE,
    )
    .map_err(gdal_err("indexing zone statistics"))?;
    let name = driver_for(out);
    let driver = DriverManager::get_driver_by_name(name).map_err(gdal_err("zones driver"))?;
    let mut ds = driver
        .create_vector_only(out)
        .map_err(|e| Error::gdal(format!("creating {}", out.display()), e))?;
    ds.create_layer(LayerOptions {
        name: "landing_zones",
        srs,
        ty: OGRwkbGeometryType::wkbPolygon,
        options: None,
    })
    .map_err(gdal_err("zones layer"))?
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
    // GeoPackage writes in one transaction; GeoJSON has none (its file appears by rename).
    if name != "GPKG" {
        let layer = ds.layer(0).map_err(gdal_err("zones layer"))?;
        return copy_features(&mut joined, &layer);
    }
    let txn = ds
        .start_transaction()
        .map_err(gdal_err("starting the zones transaction"))?;
    let written = {
        let layer = txn.layer(0).map_err(gdal_err("zones layer"))?;
        copy_features(&mut joined, &layer)?
    };
    txn.commit().map_err(|e| {
        Error::Runtime(format!(
            "committing the zones failed: {e}: {}",
            crate::io::last_gdal_message()
        ))
    })?;
    Ok(written)
}

/// Copies every feature of `joined` that has a geometry into `layer`, fields by name.
fn copy_features(joined: &mut gdal::vector::Layer, layer: &gdal::vector::Layer) -> Result<u64> {
    let mut written = 0u64;
    for f in joined.features() {
        let Some(g) = f.geometry() else { continue };
        let mut values = Vec::with_capacity(FIELDS.len());
        for (name, _) in FIELDS.iter() {
            let i = f.field_index(name).map_err(gdal_err("joined field"))?;
            values.push(f.field(i).map_err(gdal_err("joined value"))?);
        }
        write_feature(layer, Some(Geometry::clone(g)), &values)?;
        written += 1;
    }
    Ok(written)
}
