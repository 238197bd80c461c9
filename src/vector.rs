//! GDAL/OGR output of `detect --zones`: one polygon per landing zone, exact pixel boundaries
//! and holes by GDAL's polygonizer, with the statistics of `zones`.

use std::collections::HashMap;
use std::ffi::{c_char, CString};
use std::path::Path;

use gdal::raster::RasterCreationOptions;
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{
    FieldValue, Geometry, LayerAccess, LayerOptions, OGRFieldType, OGRwkbGeometryType,
};
use gdal::{Dataset, DriverManager};

use crate::error::{Error, Result};
use crate::zones::ZoneStats;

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

/// Writes the zones of the class raster `classes` to `out` (created new), using `work` for the
/// landing mask and the raw polygons.
pub fn write_zones(
    classes: &Path,
    out: &Path,
    work: &Path,
    zones: &HashMap<(u32, u32), ZoneStats>,
    cell_area: f64,
) -> Result<RadiusDistribution> {
    let src = Dataset::open(classes)
        .map_err(|e| Error::gdal(format!("opening {}", classes.display()), e))?;
    let gt = src
        .geo_transform()
        .map_err(|e| Error::gdal("geotransform", e))?;
    let srs = src.spatial_ref().ok();
    let (w, h) = src.raster_size();
    // 1 where landing, 0 elsewhere: the polygonizer's source and mask.
    let mask_path = work.join("landing-mask.tif");
    let gtiff = DriverManager::get_driver_by_name("GTiff").map_err(|e| Error::gdal("GTiff", e))?;
    let opts =
        RasterCreationOptions::from_iter(["TILED=YES", "COMPRESS=PACKBITS", "BIGTIFF=IF_SAFER"]);
    let mut mask = gtiff
        .create_with_band_type_with_options::<u8, _>(&mask_path, w, h, 1, &opts)
        .map_err(|e| Error::gdal("creating the landing mask", e))?;
    mask.set_geo_transform(&gt)
        .map_err(|e| Error::gdal("geotransform", e))?;
    {
        let band = src
            .rasterband(1)
            .map_err(|e| Error::gdal("class band", e))?;
        let mut mb = mask
            .rasterband(1)
            .map_err(|e| Error::gdal("mask band", e))?;
        let rows = ((1 << 22) / w.max(1)).max(1);
        let mut y = 0;
        while y < h {
            let n = rows.min(h - y);
            let b = band
                .read_as::<u8>((0, y as isize), (w, n), (w, n), None)
                .map_err(|e| Error::gdal("reading classes", e))?;
            let mut m = gdal::raster::Buffer::new(
                (w, n),
                b.data()
                    .iter()
                    .map(|&c| u8::from(c == crate::mask::class::LANDING))
                    .collect(),
            );
            mb.write((0, y as isize), (w, n), &mut m)
                .map_err(|e| Error::gdal("writing the landing mask", e))?;
            y += n;
        }
    }
    // Raw polygons (8-connected, holes included) into a scratch GeoPackage.
    let gpkg =
        DriverManager::get_driver_by_name("GPKG").map_err(|e| Error::gdal("GPKG driver", e))?;
    let raw_path = work.join("raw-zones.gpkg");
    let mut raw = gpkg
        .create_vector_only(&raw_path)
        .map_err(|e| Error::gdal("creating raw polygons", e))?;
    {
        let raw_layer = raw
            .create_layer(LayerOptions {
                name: "raw",
                srs: srs.as_ref(),
                ty: OGRwkbGeometryType::wkbPolygon,
                options: None,
            })
            .map_err(|e| Error::gdal("raw layer", e))?;
        let mb = mask
            .rasterband(1)
            .map_err(|e| Error::gdal("mask band", e))?;
        let opt = CString::new("8CONNECTED=8").expect("no NUL");
        let mut opts: [*mut c_char; 2] = [opt.as_ptr() as *mut c_char, std::ptr::null_mut()];
        // SAFETY: band, mask and layer handles are alive for the call; options NULL-terminated.
        let err = unsafe {
            gdal_sys::GDALPolygonize(
                mb.c_rasterband(),
                mb.c_rasterband(),
                raw_layer.c_layer(),
                -1,
                opts.as_mut_ptr(),
                None,
                std::ptr::null_mut(),
            )
        };
        if err != gdal_sys::CPLErr::CE_None {
            return Err(Error::Runtime(format!(
                "polygonizing the landing zones failed: {}",
                crate::io::last_gdal_message()
            )));
        }
    }
    drop(mask);
    // WGS 84 longitude/latitude of the touchdown points, when the CRS is known.
    let to_wgs84 = match &srs {
        Some(s) => {
            let mut wgs = SpatialRef::from_epsg(4326).map_err(|e| Error::gdal("EPSG:4326", e))?;
            wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
            let mut s = s.clone();
            s.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
            Some(CoordTransform::new(&s, &wgs).map_err(|e| Error::gdal("transform to WGS 84", e))?)
        }
        None => None,
    };
    let driver = DriverManager::get_driver_by_name(driver_for(out))
        .map_err(|e| Error::gdal("zones driver", e))?;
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
        .map_err(|e| Error::gdal("zones layer", e))?;
    let fields: [(&str, OGRFieldType::Type); 12] = [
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
    layer
        .create_defn_fields(&fields)
        .map_err(|e| Error::gdal("zone fields", e))?;
    let names: Vec<String> = fields.iter().map(|f| f.0.to_string()).collect();
    let at = |col: f64, row: f64| {
        (
            gt[0] + col * gt[1] + row * gt[2],
            gt[3] + col * gt[4] + row * gt[5],
        )
    };
    // Inverse geotransform (north-up or not) to find a polygon's first pixel.
    let det = gt[1] * gt[5] - gt[2] * gt[4];
    let pixel_of = |x: f64, y: f64| {
        let (dx, dy) = (x - gt[0], y - gt[3]);
        (
            ((gt[1] * dy - gt[4] * dx) / det).round() as i64,
            ((gt[5] * dx - gt[2] * dy) / det).round() as i64,
        )
    };
    let mut raw_layer = raw.layer(0).map_err(|e| Error::gdal("raw layer", e))?;
    let mut radii = Vec::with_capacity(zones.len());
    // One transaction for all features (GeoPackage writes are otherwise one commit each);
    // drivers without transactions (GeoJSON) just refuse, which is fine.
    // SAFETY: the layer handle is alive until the commit below.
    let tx = unsafe { gdal_sys::OGR_L_StartTransaction(layer.c_layer()) }
        == gdal_sys::OGRErr::OGRERR_NONE;
    let mut next_id = 1i64;
    let mut missing = 0;
    for f in raw_layer.features() {
        let Some(g) = f.geometry() else { continue };
        let ring = g.get_geometry(0);
        let mut pts = Vec::new();
        ring.get_points(&mut pts);
        // The polygon's top-left corner: the smallest (row, col) of its vertices.
        let key = pts
            .iter()
            .map(|&(x, y, _)| pixel_of(x, y))
            .min()
            .unwrap_or((0, 0));
        let Some(z) = zones.get(&(key.0 as u32, key.1 as u32)) else {
            missing += 1;
            continue;
        };
        let (cx, cy) = at(
            z.sum_col / z.pixels as f64 + 0.5,
            z.sum_row / z.pixels as f64 + 0.5,
        );
        let (tx_, ty_) = at(z.touchdown.1 as f64 + 0.5, z.touchdown.0 as f64 + 0.5);
        let (lon, lat) = match &to_wgs84 {
            Some(t) => {
                let (mut xs, mut ys, mut zs) = ([tx_], [ty_], [0.0]);
                t.transform_coords(&mut xs, &mut ys, &mut zs)
                    .map_err(|e| Error::gdal("transforming a touchdown point", e))?;
                (Some(xs[0]), Some(ys[0]))
            }
            None => (None, None),
        };
        let radius = z.inscribed_radius_m();
        radii.push(radius);
        let values: Vec<Option<FieldValue>> = vec![
            Some(FieldValue::Integer64Value(next_id)),
            Some(FieldValue::RealValue(z.pixels as f64 * cell_area)),
            Some(FieldValue::RealValue(cx)),
            Some(FieldValue::RealValue(cy)),
            lon.map(FieldValue::RealValue),
            lat.map(FieldValue::RealValue),
            Some(FieldValue::RealValue(z.mean_slope_deg())),
            Some(FieldValue::RealValue(z.slope_max)),
            Some(FieldValue::RealValue(radius)),
            Some(FieldValue::RealValue(tx_)),
            Some(FieldValue::RealValue(ty_)),
            Some(FieldValue::Integer64Value(z.pixels as i64)),
        ];
        next_id += 1;
        let defn = layer.defn();
        let mut feat = gdal::vector::Feature::new(defn).map_err(|e| Error::gdal("feature", e))?;
        feat.set_geometry(Geometry::clone(g))
            .map_err(|e| Error::gdal("feature geometry", e))?;
        for (i, v) in values.iter().enumerate() {
            match v {
                Some(v) => feat.set_field(i, v),
                None => feat.set_field_null(i),
            }
            .map_err(|e| Error::gdal(format!("field {}", names[i]), e))?;
        }
        feat.create(&layer)
            .map_err(|e| Error::gdal("writing a zone", e))?;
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
    if missing > 0 {
        return Err(Error::Internal(format!(
            "{missing} polygons had no zone statistics"
        )));
    }
    Ok(distribution(radii))
}
