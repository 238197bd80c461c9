//! `landing-sites nearest`: the k touchdown points nearest a position, read through the layer's
//! spatial index (the GeoPackage R-tree, FlatGeobuf's packed R-tree, PostGIS's GiST), never by
//! scanning the layer.
//!
//! The search asks the index for the features in a square around the query, widening it
//! (doubling its half-side) until k points lie within the half-side — then no point outside the
//! square can be nearer than the k-th — or the square reaches `--max-distance`, or covers the
//! layer's extent. Distances are Euclidean in the layer's projected CRS, converted to metres by
//! the CRS's linear unit; ties go to the smaller id, so the answer is exact and the same as a
//! brute-force search over every point ([`ZonesIndex::scan`]).

use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{Feature, Layer, LayerAccess, LayerCaps};
use gdal::{Dataset, DatasetOptions, GdalOpenFlags};

use super::vector::{TOUCHDOWN_LAYER, ZONES_LAYER};
use crate::error::{Error, Result};

/// One query.
#[derive(Debug, Clone, Copy)]
pub struct Query {
    /// Position in the zones' CRS.
    pub x: f64,
    pub y: f64,
    /// How many zones to return (at most).
    pub k: usize,
    /// Only zones holding a disc of at least this radius (m).
    pub min_radius_m: Option<f64>,
    /// Only zones of at least this area (m²).
    pub min_area_m2: Option<f64>,
    /// Only zones within this distance (m).
    pub max_distance_m: Option<f64>,
}

/// One touchdown point found, with its zone's attributes.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Hit {
    pub id: i64,
    /// The touchdown point in the zones' CRS.
    pub x: f64,
    pub y: f64,
    pub distance_m: f64,
    /// Grid bearing from the query to the point, degrees clockwise from the CRS's north (the
    /// +y axis), in [0, 360).
    pub bearing_deg: f64,
    pub inscribed_radius_m: f64,
    pub area_m2: f64,
    pub lon: Option<f64>,
    pub lat: Option<f64>,
}

/// Where a feature's touchdown point is: its geometry (the `touchdown` layer) or two attributes
/// (the zones layer of a FlatGeobuf, which holds one layer).
#[derive(Clone, Copy)]
enum PointFrom {
    Geometry,
    Fields { x: usize, y: usize },
}

/// An open zones file or database, ready for queries.
pub struct ZonesIndex {
    ds: Dataset,
    layer: String,
    point: PointFrom,
    /// Field indexes: id, inscribed_radius_m, area_m2, lon, lat.
    fields: [usize; 5],
    extent: Option<[f64; 4]>,
    count: u64,
    metres_per_unit: f64,
    srs: Option<SpatialRef>,
}

fn gdal_err(what: &str) -> impl FnOnce(gdal::errors::GdalError) -> Error + '_ {
    move |e| Error::gdal(what.to_string(), e)
}

impl ZonesIndex {
    /// Opens the zones written by `detect --zones`: a GeoPackage (its `touchdown` layer), a
    /// FlatGeobuf (touchdown attributes of `landing_zones`) or a `PG:` connection (the
    /// `touchdown` table). A layer without a spatial index is refused (exit 2).
    pub fn open(target: &str) -> Result<ZonesIndex> {
        let shown = super::postgis::shown(target);
        let ds = Dataset::open_ex(
            target,
            DatasetOptions {
                open_flags: GdalOpenFlags::GDAL_OF_VECTOR,
                ..Default::default()
            },
        )
        .map_err(|e| {
            Error::Input(format!(
                "--zones {shown}: cannot open: {e}: {}",
                super::last_gdal_message()
            ))
        })?;
        // The touchdown layer; else the zones layer (by name, or a file's only layer: GeoJSON
        // names it after the file) with the touchdown point in its attributes.
        let (layer, point) = if ds.layer_by_name(TOUCHDOWN_LAYER).is_ok() {
            (Some(TOUCHDOWN_LAYER.to_string()), PointFrom::Geometry)
        } else {
            let l = match ds.layer_by_name(ZONES_LAYER) {
                Ok(l) => l,
                Err(_) if ds.layer_count() == 1 => ds.layer(0).map_err(gdal_err("zones layer"))?,
                Err(_) => return Err(not_zones(&shown)),
            };
            let idx = |n: &str| l.defn().field_index(n).ok();
            match (idx("touchdown_x"), idx("touchdown_y")) {
                (Some(x), Some(y)) => (Some(l.name()), PointFrom::Fields { x, y }),
                _ => return Err(not_zones(&shown)),
            }
        };
        let layer = layer.expect("a layer was found");
        let l = ds.layer_by_name(&layer).map_err(gdal_err("zones layer"))?;
        if matches!(point, PointFrom::Geometry) {
            let ty = l
                .defn()
                .geom_fields()
                .next()
                .map(|g| g.field_type())
                .unwrap_or(gdal::vector::OGRwkbGeometryType::wkbUnknown);
            // Z/M variants of Point included.
            if flat_type(ty) != gdal::vector::OGRwkbGeometryType::wkbPoint {
                return Err(not_zones(&shown));
            }
        }
        if !l.has_capability(LayerCaps::OLCFastSpatialFilter) {
            return Err(Error::Input(format!(
                "--zones {shown}: layer {layer} has no spatial index, so every query would \
                 read the whole layer; write the zones as .gpkg, .fgb or PG: (detect --zones)"
            )));
        }
        let mut fields = [0usize; 5];
        for (i, n) in ["id", "inscribed_radius_m", "area_m2", "lon", "lat"]
            .iter()
            .enumerate()
        {
            fields[i] = l.defn().field_index(n).map_err(|_| not_zones(&shown))?;
        }
        let srs = l.spatial_ref();
        let metres_per_unit = match &srs {
            Some(s) if s.is_geographic() => {
                return Err(Error::Input(format!(
                    "--zones {shown}: the zones are in a geographic CRS; nearest measures \
                     distances in a projected CRS (detect writes zones in its inputs' CRS)"
                )))
            }
            Some(s) => s.linear_units(),
            // No CRS: the grid's units are taken as metres, as detect does.
            None => 1.0,
        };
        let extent = l
            .try_get_extent()
            .ok()
            .flatten()
            .or_else(|| l.get_extent().ok())
            .map(|e| [e.MinX, e.MinY, e.MaxX, e.MaxY]);
        let count = l.try_feature_count().unwrap_or_else(|| l.feature_count());
        Ok(ZonesIndex {
            ds,
            layer,
            point,
            fields,
            extent,
            count,
            metres_per_unit,
            srs,
        })
    }

    /// The zones' CRS, if they have one.
    pub fn srs(&self) -> Option<&SpatialRef> {
        self.srs.as_ref()
    }

    /// Touchdown points in the layer.
    pub fn len(&self) -> u64 {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The zones' CRS coordinates of a WGS 84 longitude/latitude.
    pub fn from_lonlat(&self, lon: f64, lat: f64) -> Result<(f64, f64)> {
        let Some(srs) = &self.srs else {
            return Err(Error::Input(
                "--lonlat: the zones have no CRS to transform WGS 84 into; give --at X,Y".into(),
            ));
        };
        let mut wgs = SpatialRef::from_epsg(4326).map_err(gdal_err("EPSG:4326"))?;
        wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let mut to = srs.clone();
        to.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        let t = CoordTransform::new(&wgs, &to).map_err(gdal_err("transform from WGS 84"))?;
        let (mut xs, mut ys, mut zs) = ([lon], [lat], [0.0]);
        t.transform_coords(&mut xs, &mut ys, &mut zs).map_err(|e| {
            Error::Input(format!(
                "--lonlat {lon},{lat}: outside what the zones' CRS can hold: {e}"
            ))
        })?;
        Ok((xs[0], ys[0]))
    }

    fn layer(&self) -> Result<Layer<'_>> {
        self.ds
            .layer_by_name(&self.layer)
            .map_err(gdal_err("zones layer"))
    }

    /// The attribute filter of `q`'s thresholds (metres, as the fields are).
    fn attribute_filter(q: &Query) -> String {
        let mut parts = Vec::new();
        if let Some(r) = q.min_radius_m {
            parts.push(format!("inscribed_radius_m >= {r}"));
        }
        if let Some(a) = q.min_area_m2 {
            parts.push(format!("area_m2 >= {a}"));
        }
        parts.join(" AND ")
    }

    fn hit(&self, f: &Feature<'_>, q: &Query) -> Result<Option<Hit>> {
        let (x, y) = match self.point {
            PointFrom::Geometry => match f.geometry() {
                Some(g) => {
                    let (x, y, _) = g.get_point(0);
                    (x, y)
                }
                None => return Ok(None),
            },
            PointFrom::Fields { x, y } => match (
                f.field_as_double(x).map_err(gdal_err("touchdown_x"))?,
                f.field_as_double(y).map_err(gdal_err("touchdown_y"))?,
            ) {
                (Some(x), Some(y)) => (x, y),
                _ => return Ok(None),
            },
        };
        let real = |i: usize| f.field_as_double(self.fields[i]).ok().flatten();
        let Some(id) = f
            .field_as_integer64(self.fields[0])
            .map_err(gdal_err("id"))?
        else {
            return Ok(None);
        };
        let (dx, dy) = (x - q.x, y - q.y);
        let bearing = dx.atan2(dy).to_degrees();
        Ok(Some(Hit {
            id,
            x,
            y,
            distance_m: dx.hypot(dy) * self.metres_per_unit,
            bearing_deg: if bearing < 0.0 {
                bearing + 360.0
            } else {
                bearing
            },
            inscribed_radius_m: real(1).unwrap_or(f64::NAN),
            area_m2: real(2).unwrap_or(f64::NAN),
            lon: real(3),
            lat: real(4),
        }))
    }

    /// Every point the layer holds that passes `q`'s thresholds, within `rect` if given.
    fn read(&self, q: &Query, rect: Option<[f64; 4]>) -> Result<Vec<Hit>> {
        let mut layer = self.layer()?;
        let filter = Self::attribute_filter(q);
        if filter.is_empty() {
            layer.clear_attribute_filter();
        } else {
            layer
                .set_attribute_filter(&filter)
                .map_err(gdal_err("attribute filter"))?;
        }
        match rect {
            Some([x0, y0, x1, y1]) => layer.set_spatial_filter_rect(x0, y0, x1, y1),
            None => layer.clear_spatial_filter(),
        }
        let mut hits = Vec::new();
        for f in layer.features() {
            if let Some(h) = self.hit(&f, q)? {
                hits.push(h);
            }
        }
        Ok(hits)
    }

    /// The answer from candidates that include every point within `within_m`: the k nearest,
    /// by distance then id.
    fn best(mut hits: Vec<Hit>, within_m: f64, k: usize) -> Vec<Hit> {
        hits.retain(|h| h.distance_m <= within_m);
        hits.sort_by(|a, b| {
            a.distance_m
                .total_cmp(&b.distance_m)
                .then_with(|| a.id.cmp(&b.id))
        });
        hits.truncate(k);
        hits
    }

    /// The k nearest touchdown points to `q`, through the spatial index (see the module).
    pub fn nearest(&self, q: &Query) -> Result<Vec<Hit>> {
        let limit_m = q.max_distance_m.unwrap_or(f64::INFINITY);
        if q.k == 0 || self.count == 0 {
            return Ok(Vec::new());
        }
        let Some([ex0, ey0, ex1, ey1]) = self.extent else {
            return Ok(Vec::new());
        };
        // The half-side that would hold k points if they were spread evenly, at least a metre.
        let area = (ex1 - ex0).max(1.0) * (ey1 - ey0).max(1.0);
        let even = (q.k as f64 * area / (std::f64::consts::PI * self.count as f64)).sqrt();
        let limit = limit_m / self.metres_per_unit;
        let mut half = even.max(1.0 / self.metres_per_unit).min(limit);
        loop {
            let rect = [q.x - half, q.y - half, q.x + half, q.y + half];
            let hits = self.read(q, Some(rect))?;
            let covers = rect[0] <= ex0 && rect[1] <= ey0 && rect[2] >= ex1 && rect[3] >= ey1;
            let half_m = half * self.metres_per_unit;
            let within = hits.iter().filter(|h| h.distance_m <= half_m).count();
            if within >= q.k || half >= limit {
                return Ok(Self::best(hits, half_m.min(limit_m), q.k));
            }
            if covers {
                // Every point of the layer was a candidate.
                return Ok(Self::best(hits, limit_m, q.k));
            }
            half = (half * 2.0).min(limit);
        }
    }

    /// The same answer by reading every point of the layer: the oracle of the tests and the
    /// benchmark's peer.
    pub fn scan(&self, q: &Query) -> Result<Vec<Hit>> {
        let hits = self.read(q, None)?;
        Ok(Self::best(
            hits,
            q.max_distance_m.unwrap_or(f64::INFINITY),
            q.k,
        ))
    }
}

/// The 2-D type of an OGR geometry type (Point for Point Z, Point M, Point ZM).
fn flat_type(ty: gdal::vector::OGRwkbGeometryType::Type) -> gdal::vector::OGRwkbGeometryType::Type {
    use gdal::vector::OGRwkbGeometryType as G;
    match ty {
        G::wkbPoint | G::wkbPoint25D | G::wkbPointM | G::wkbPointZM => G::wkbPoint,
        other => other,
    }
}

fn not_zones(shown: &str) -> Error {
    Error::Input(format!(
        "--zones {shown}: not zones written by landing-sites detect --zones (no {TOUCHDOWN_LAYER} \
         layer, and no {ZONES_LAYER} layer with touchdown_x, touchdown_y, id, \
         inscribed_radius_m, area_m2, lon, lat)"
    ))
}

/// The hits as an RFC 7946 FeatureCollection: points in WGS 84 (null without a CRS), nearest
/// first.
pub fn feature_collection(hits: &[Hit]) -> serde_json::Value {
    let features: Vec<serde_json::Value> = hits
        .iter()
        .map(|h| {
            let geometry = match (h.lon, h.lat) {
                (Some(lon), Some(lat)) => {
                    serde_json::json!({"type": "Point", "coordinates": [lon, lat]})
                }
                _ => serde_json::Value::Null,
            };
            serde_json::json!({
                "type": "Feature",
                "id": h.id,
                "geometry": geometry,
                "properties": {
                    "id": h.id,
                    "distance_m": h.distance_m,
                    "bearing_deg": h.bearing_deg,
                    "inscribed_radius_m": h.inscribed_radius_m,
                    "area_m2": h.area_m2,
                    "lon": h.lon,
                    "lat": h.lat,
                    "x": h.x,
                    "y": h.y,
                },
            })
        })
        .collect();
    serde_json::json!({"type": "FeatureCollection", "features": features})
}

/// The hits as lines a person reads.
pub fn text(hits: &[Hit]) -> String {
    if hits.is_empty() {
        return "no landing zone matches".to_string();
    }
    let mut lines = vec![format!(
        "{:>4}  {:>14}  {:>10}  {:>7}  {:>10}  {:>12}  {:>11}  {:>10}",
        "rank", "id", "distance_m", "bearing", "radius_m", "area_m2", "lon", "lat"
    )];
    let deg = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.6}"));
    for (i, h) in hits.iter().enumerate() {
        lines.push(format!(
            "{:>4}  {:>14}  {:>10.1}  {:>7.1}  {:>10.2}  {:>12.1}  {:>11}  {:>10}",
            i + 1,
            h.id,
            h.distance_m,
            h.bearing_deg,
            h.inscribed_radius_m,
            h.area_m2,
            deg(h.lon),
            deg(h.lat)
        ));
    }
    lines.join("\n")
}
