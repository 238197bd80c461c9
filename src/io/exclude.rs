//! Exclusion layers (`--exclude PATH`, `--exclude-buffer M`): what elevation cannot show —
//! roads, railways, water courses, power lines, no-fly areas — as pixels that can never be
//! landing (class 5), before the connected components.
//!
//! A layer is any OGR vector (polygons, lines, points; GeoPackage, Shapefile, GeoJSON,
//! FlatGeobuf, …) or a raster mask (non-zero and not nodata = excluded), in any CRS. Each pass-1
//! worker opens its own datasets and, per tile, reads only what touches the tile: vector
//! features through a spatial filter on the tile's extent (widened by the buffer), transformed
//! into the DSM's CRS, buffered, and burnt by GDAL's rasteriser with `ALL_TOUCHED` (every pixel
//! the geometry touches is excluded); raster masks warped onto the tile's pixels (nearest
//! neighbour, exact transformation) and widened by an exact distance transform. Every tile is
//! rasterised with a margin, so each pixel is decided away from its window's edge: the result
//! does not depend on the tile size.

use std::path::PathBuf;

use gdal::raster::{rasterize, RasterizeOptions};
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::vector::{Geometry, LayerAccess};
use gdal::{Dataset, DatasetOptions, DriverManager, GdalOpenFlags};

use crate::algo::grid::Rect;
use crate::algo::params::CellSize;
use crate::engine::Exclusion;
use crate::error::{Error, Result};

/// Segments per quarter circle of a buffer's round caps and joins.
const QUAD_SEGS: u32 = 8;

/// Pixels of margin around a tile when rasterising vectors (see the module doc).
const MARGIN: usize = 2;

/// One exclusion layer as the user named it.
#[derive(Debug, Clone)]
enum Kind {
    Vector,
    /// A raster mask; `same_grid` when it is on the DSM's grid (read directly, no warping).
    Raster {
        same_grid: bool,
    },
}

#[derive(Debug, Clone)]
struct Layer {
    path: String,
    kind: Kind,
}

/// The exclusion layers of a run, checked to open, with the DSM's grid they are burnt onto.
#[derive(Debug, Clone)]
pub struct ExclusionLayers {
    layers: Vec<Layer>,
    buffer_m: f64,
    geo_transform: [f64; 6],
    wkt: Option<String>,
    cell: CellSize,
    size: (usize, usize),
    /// What the user should know of the layers: a layer without a CRS, read in the DSM's.
    warnings: Vec<String>,
}

fn open_vector(path: &str) -> Option<Dataset> {
    Dataset::open_ex(
        path,
        DatasetOptions {
            open_flags: GdalOpenFlags::GDAL_OF_VECTOR | GdalOpenFlags::GDAL_OF_READONLY,
            ..Default::default()
        },
    )
    .ok()
    .filter(|ds| ds.layer_count() > 0)
}

fn open_raster(path: &str) -> Option<Dataset> {
    Dataset::open_ex(
        path,
        DatasetOptions {
            open_flags: GdalOpenFlags::GDAL_OF_RASTER | GdalOpenFlags::GDAL_OF_READONLY,
            ..Default::default()
        },
    )
    .ok()
    .filter(|ds| ds.raster_count() > 0)
}

/// A layer's extent: the one its driver knows, else computed (GDAL 3.6's GeoJSON driver knows
/// none without reading its features, which it holds in memory anyway).
fn extent(layer: &gdal::vector::Layer) -> Option<gdal::vector::Envelope> {
    match layer.try_get_extent() {
        Ok(Some(e)) => Some(e),
        _ => layer.get_extent().ok(),
    }
}

/// The raster's box `[x0, x1, y0, y1]` in its CRS (north-up).
fn raster_box(gt: &[f64; 6], (w, h): (usize, usize)) -> [f64; 4] {
    let (xa, xb) = (gt[0], gt[0] + w as f64 * gt[1]);
    let (ya, yb) = (gt[3], gt[3] + h as f64 * gt[5]);
    [xa.min(xb), xa.max(xb), ya.min(yb), ya.max(yb)]
}

/// A layer (vector or mask) without a CRS, beside a DSM with one: read in the DSM's CRS, with
/// a warning, when its extent (`[x0, x1, y0, y1]`, if known) meets the raster there; refused
/// when it lies off the raster, as in another CRS (degrees, most often) it would. `parts`: what
/// it is made of (features, pixels); `recipe`: the command that gives it a CRS.
fn without_crs(
    path: &str,
    extent: Option<[f64; 4]>,
    (parts, recipe): (&str, &str),
    gt: &[f64; 6],
    size: (usize, usize),
) -> Result<String> {
    let [x0, x1, y0, y1] = raster_box(gt, size);
    if let Some(e) = extent.filter(|&e| !overlaps(e, [x0, x1, y0, y1])) {
        return Err(Error::Input(format!(
            "--exclude {path}: the layer declares no CRS, so it is read in the DSM's, and there none of its {parts} lies on the raster (the layer spans x {}…{}, y {}…{}; the raster x {x0}…{x1}, y {y0}…{y1}): give the layer its CRS, e.g. `{recipe}`",
            e[0], e[1], e[2], e[3]
        )));
    }
    Ok(format!(
        "--exclude {path}: the layer declares no CRS: it is read in the DSM's"
    ))
}

/// How far beyond its CRS's area of use (degrees) a layer may still lie: data often runs past
/// a zone's edge (a UTM zone's neighbours, offshore works).
const AREA_OF_USE_MARGIN_DEG: f64 = 10.0;

/// Points of an extent `[x0, x1, y0, y1]` (a 5 × 5 lattice: corners, edge midpoints, inside)
/// transformed by `ct`, those that transform to finite coordinates.
fn lattice(extent: [f64; 4], ct: &CoordTransform) -> Vec<(f64, f64)> {
    let [x0, x1, y0, y1] = extent;
    let at = |a: f64, b: f64, i: usize| a + (b - a) * i as f64 / 4.0;
    let points = (0..5).flat_map(|i| (0..5).map(move |j| (at(x0, x1, i), at(y0, y1, j))));
    // Failures are expected here (points outside a projection's domain): GDAL's messages of
    // them are not the user's.
    crate::io::capturing(|| {
        points
            .filter_map(|(x, y)| {
                let (mut xs, mut ys, mut zs) = ([x], [y], [0.0]);
                ct.transform_coords(&mut xs, &mut ys, &mut zs).ok()?;
                (xs[0].is_finite() && ys[0].is_finite()).then_some((xs[0], ys[0]))
            })
            .collect()
    })
    .0
}

/// The bounding box `[x0, x1, y0, y1]` of `points`.
fn bbox(points: &[(f64, f64)]) -> [f64; 4] {
    points.iter().fold(
        [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ],
        |[a, b, c, d], &(x, y)| [a.min(x), b.max(x), c.min(y), d.max(y)],
    )
}

/// Whether two boxes `[x0, x1, y0, y1]` overlap.
fn overlaps(a: [f64; 4], b: [f64; 4]) -> bool {
    a[0] <= b[1] && b[0] <= a[1] && a[2] <= b[3] && b[2] <= a[3]
}

/// Checks where a layer with a CRS lands, from its extent `[x0, x1, y0, y1]` in that CRS.
/// Refused: coordinates that lie nowhere its CRS is defined — a GeoJSON file of British
/// National Grid metres reads as WGS 84 (RFC 7946) and, unchecked, would exclude nothing,
/// silently. A warning: a layer whose extent, in the DSM's CRS, misses the raster (a national
/// layer beside a local survey may; it then excludes nothing here).
fn placement(
    path: &str,
    extent: [f64; 4],
    srs: &SpatialRef,
    dem: &SpatialRef,
    raster: [f64; 4],
) -> Result<Option<String>> {
    let [x0, x1, y0, y1] = extent;
    let name = srs.name().unwrap_or_else(|| "its CRS".into());
    let spans = format!("x {x0}…{x1}, y {y0}…{y1}");
    let wrong = |why: String| {
        Error::Input(format!(
            "--exclude {path}: the layer's coordinates ({spans}) {why}, so the CRS it declares ({name}) cannot be its own; a GeoJSON file without a `crs` member is WGS 84 (RFC 7946): give the layer its CRS, e.g. `ogr2ogr -a_srs EPSG:27700 fixed.gpkg {path}`"
        ))
    };
    let geographic = traditional(
        srs.geog_cs()
            .map_err(|e| Error::gdal(format!("--exclude {path}"), e))?,
    );
    let to_degrees = CoordTransform::new(srs, &geographic)
        .map_err(|e| Error::gdal(format!("--exclude {path}"), e))?;
    let degrees: Vec<(f64, f64)> = lattice(extent, &to_degrees)
        .into_iter()
        .filter(|&(lon, lat)| lat.abs() <= 90.0 && lon.abs() <= 360.0)
        .collect();
    if degrees.is_empty() {
        return Err(wrong("are no place on Earth in it".into()));
    }
    if let Some(a) = srs.area_of_use() {
        let m = AREA_OF_USE_MARGIN_DEG;
        let area = [
            a.west_lon_degree - m,
            a.east_lon_degree + m,
            a.south_lat_degree - m,
            a.north_lat_degree + m,
        ];
        // (An area across the antimeridian, west > east, is not judged.)
        if a.west_lon_degree <= a.east_lon_degree && !overlaps(bbox(&degrees), area) {
            return Err(wrong(format!(
                "lie far outside where it is used ({}: longitude {}…{}, latitude {}…{})",
                a.name,
                a.west_lon_degree,
                a.east_lon_degree,
                a.south_lat_degree,
                a.north_lat_degree
            )));
        }
    }
    let to_dem =
        CoordTransform::new(srs, dem).map_err(|e| Error::gdal(format!("--exclude {path}"), e))?;
    let there = lattice(extent, &to_dem);
    Ok((there.is_empty() || !overlaps(bbox(&there), raster)).then(|| {
        format!("--exclude {path}: no part of the layer ({spans} in {name}) lies on the raster: it excludes nothing here")
    }))
}

/// The DSM's CRS (x east, y north), if it has one.
fn dem_srs(wkt: Option<&str>) -> Result<Option<SpatialRef>> {
    wkt.map(|w| {
        SpatialRef::from_wkt(w)
            .map(traditional)
            .map_err(|e| Error::gdal("the DSM's CRS", e))
    })
    .transpose()
}

fn traditional(mut srs: SpatialRef) -> SpatialRef {
    srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    srs
}

/// The checks of a vector `--exclude` file `ds` at `path` against the DSM's CRS `dem` and grid
/// (`geo_transform`, `size`): refused, a layer with a CRS when the DSM has none, or one without
/// a CRS that lies off the raster; warned of, a layer with no feature (or a file with no layer:
/// most likely not the one meant), one without a CRS (read in the DSM's), one whose extent
/// misses the raster. Returns the warnings.
fn vector_checks(
    path: &str,
    ds: &Dataset,
    dem: Option<&SpatialRef>,
    geo_transform: &[f64; 6],
    size: (usize, usize),
) -> Result<Vec<String>> {
    let mut warnings = Vec::new();
    if ds.layer_count() == 0 {
        warnings.push(format!(
            "--exclude {path}: it holds no layer: it excludes nothing"
        ));
    }
    for mut l in ds.layers() {
        // The driver's count when it has one; else one feature read, not a count of them all
        // (a forced count reads every feature of a GML or KML file).
        let empty = match l.try_feature_count() {
            Some(n) => n == 0,
            None => l.features().next().is_none(),
        };
        if empty {
            warnings.push(format!(
                "--exclude {path}: its layer {} holds no feature: it excludes nothing",
                l.name()
            ));
            continue;
        }
        match (l.spatial_ref(), dem) {
            (Some(_), None) => {
                return Err(Error::Input(format!(
                    "--exclude {path}: the layer has a CRS but the DSM has none, so it cannot be placed (give the DSM a CRS)"
                )));
            }
            (None, Some(_)) => {
                let e = extent(&l).map(|e| [e.MinX, e.MaxX, e.MinY, e.MaxY]);
                let recipe = format!("ogr2ogr -a_srs EPSG:4326 with-crs.gpkg {path}");
                warnings.push(without_crs(
                    path,
                    e,
                    ("features", &recipe),
                    geo_transform,
                    size,
                )?);
            }
            (Some(srs), Some(dem)) => {
                if let Some(e) = extent(&l) {
                    warnings.extend(placement(
                        path,
                        [e.MinX, e.MaxX, e.MinY, e.MaxY],
                        &traditional(srs),
                        dem,
                        raster_box(geo_transform, size),
                    )?);
                }
            }
            (None, None) => {}
        }
    }
    Ok(warnings)
}

impl ExclusionLayers {
    /// Opens and checks every layer of `paths` for a DSM grid (`geo_transform`, `wkt`, `size`).
    /// Refused (exit 2): a path that is neither a vector nor a raster, a negative or non-finite
    /// buffer, a rotated grid, a layer with a CRS when the DSM has none, a layer without a CRS
    /// (read in the DSM's) none of whose features lies on the raster there — a Shapefile
    /// without its `.prj` in degrees would otherwise exclude nothing, silently.
    pub fn open(
        paths: &[String],
        buffer_m: f64,
        geo_transform: [f64; 6],
        wkt: Option<String>,
        size: (usize, usize),
    ) -> Result<ExclusionLayers> {
        if !(buffer_m.is_finite() && buffer_m >= 0.0) {
            return Err(Error::Input(format!(
                "--exclude-buffer must be a finite number, at least 0, got {buffer_m}"
            )));
        }
        if geo_transform[2] != 0.0 || geo_transform[4] != 0.0 {
            return Err(Error::Input(
                "--exclude needs a north-up DSM grid (its geotransform is rotated)".into(),
            ));
        }
        let cell = CellSize::new(geo_transform[1].abs(), geo_transform[5].abs())?;
        let dem = dem_srs(wkt.as_deref())?;
        let mut layers = Vec::new();
        let mut warnings = Vec::new();
        for path in paths {
            let kind = if let Some(ds) = open_vector(path) {
                warnings.extend(vector_checks(
                    path,
                    &ds,
                    dem.as_ref(),
                    &geo_transform,
                    size,
                )?);
                Kind::Vector
            } else if let Some(ds) = open_raster(path) {
                let Ok(g) = ds.geo_transform() else {
                    return Err(Error::Input(format!(
                        "--exclude {path}: the mask has no geotransform, so it cannot be placed on the DSM (give it its georeferencing, e.g. `gdal_translate -a_ullr` or a world file)"
                    )));
                };
                let b = raster_box(&g, ds.raster_size());
                match (ds.spatial_ref().ok(), &dem) {
                    (Some(srs), Some(dem)) => warnings.extend(placement(
                        path,
                        b,
                        &traditional(srs),
                        dem,
                        raster_box(&geo_transform, size),
                    )?),
                    (None, Some(_)) => {
                        let recipe = format!("gdal_edit.py -a_srs EPSG:4326 {path}");
                        warnings.push(without_crs(
                            path,
                            Some(b),
                            ("pixels", &recipe),
                            &geo_transform,
                            size,
                        )?);
                    }
                    _ => {}
                }
                let same_crs = ds
                    .spatial_ref()
                    .ok()
                    .and_then(|s| s.to_wkt().ok())
                    .as_deref()
                    == wkt.as_deref();
                Kind::Raster {
                    same_grid: g == geo_transform && ds.raster_size() == size && same_crs,
                }
            } else {
                return Err(Error::Input(format!(
                    "--exclude {path}: GDAL opens it neither as a vector layer nor as a raster"
                )));
            };
            layers.push(Layer {
                path: path.clone(),
                kind,
            });
        }
        Ok(ExclusionLayers {
            layers,
            buffer_m,
            geo_transform,
            wkt,
            cell,
            size,
            warnings,
        })
    }

    /// What the user should know of the layers (warnings).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// The paths as given, for fingerprints and metadata.
    pub fn paths(&self) -> Vec<PathBuf> {
        self.layers.iter().map(|l| PathBuf::from(&l.path)).collect()
    }

    pub fn buffer_m(&self) -> f64 {
        self.buffer_m
    }

    /// One worker's reader: its own datasets and transformations.
    pub fn reader(&self) -> Result<LayerReader<'_>> {
        let dem = dem_srs(self.wkt.as_deref())?;
        let mut vectors = Vec::new();
        let mut rasters = Vec::new();
        for l in &self.layers {
            match l.kind {
                Kind::Vector => {
                    let ds = open_vector(&l.path).ok_or_else(|| {
                        Error::Runtime(format!("--exclude {}: cannot be opened", l.path))
                    })?;
                    let mut transforms = Vec::new();
                    for layer in ds.layers() {
                        transforms.push(match (layer.spatial_ref(), &dem) {
                            (Some(srs), Some(dem)) => {
                                let srs = traditional(srs);
                                let to_dem = CoordTransform::new(&srs, dem)
                                    .map_err(|e| Error::gdal(format!("--exclude {}", l.path), e))?;
                                let to_layer = CoordTransform::new(dem, &srs)
                                    .map_err(|e| Error::gdal(format!("--exclude {}", l.path), e))?;
                                Some((to_dem, to_layer))
                            }
                            // No CRS on the layer: it is taken to be in the DSM's.
                            _ => None,
                        });
                    }
                    vectors.push((ds, transforms));
                }
                Kind::Raster { same_grid } => {
                    let ds = open_raster(&l.path).ok_or_else(|| {
                        Error::Runtime(format!("--exclude {}: cannot be opened", l.path))
                    })?;
                    rasters.push((ds, same_grid));
                }
            }
        }
        Ok(LayerReader {
            layers: self,
            vectors,
            rasters,
        })
    }
}

/// A layer's transformations into the DSM's CRS and back (`None`: already in it).
type Transforms = (CoordTransform, CoordTransform);

/// One worker's open exclusion layers.
pub struct LayerReader<'a> {
    layers: &'a ExclusionLayers,
    /// Each vector dataset with, per layer, the transformations to and from the DSM's CRS.
    vectors: Vec<(Dataset, Vec<Option<Transforms>>)>,
    rasters: Vec<(Dataset, bool)>,
}

/// A window of the DSM grid that may reach outside the raster: `x`, `y` may be negative.
#[derive(Debug, Clone, Copy)]
struct Span {
    x: isize,
    y: isize,
    w: usize,
    h: usize,
}

impl Span {
    fn around(core: Rect, margin: usize) -> Span {
        Span {
            x: core.x as isize - margin as isize,
            y: core.y as isize - margin as isize,
            w: core.w + 2 * margin,
            h: core.h + 2 * margin,
        }
    }
    fn geo_transform(&self, gt: &[f64; 6]) -> [f64; 6] {
        [
            gt[0] + self.x as f64 * gt[1],
            gt[1],
            0.0,
            gt[3] + self.y as f64 * gt[5],
            0.0,
            gt[5],
        ]
    }
    /// `(min_x, min_y, max_x, max_y)` in the DSM's CRS, widened by `by` metres.
    fn bounds(&self, gt: &[f64; 6], by: f64) -> [f64; 4] {
        let g = self.geo_transform(gt);
        let (x0, x1) = (g[0], g[0] + self.w as f64 * g[1]);
        let (y0, y1) = (g[3], g[3] + self.h as f64 * g[5]);
        [
            x0.min(x1) - by,
            y0.min(y1) - by,
            x0.max(x1) + by,
            y0.max(y1) + by,
        ]
    }
    /// The flags of `core`, cut out of flags of this span.
    fn cut(&self, flags: &[bool], core: Rect) -> Vec<bool> {
        let (ox, oy) = (
            (core.x as isize - self.x) as usize,
            (core.y as isize - self.y) as usize,
        );
        let mut out = Vec::with_capacity(core.len());
        for r in 0..core.h {
            out.extend_from_slice(&flags[(oy + r) * self.w + ox..][..core.w]);
        }
        out
    }
}

/// A zeroed single-band byte raster in memory over `span` of the DSM grid.
fn mem_raster(span: Span, layers: &ExclusionLayers) -> Result<Dataset> {
    let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| Error::gdal("MEM driver", e))?;
    let mut ds = mem
        .create_with_band_type::<u8, _>("", span.w, span.h, 1)
        .map_err(|e| Error::gdal("an exclusion window", e))?;
    ds.set_geo_transform(&span.geo_transform(&layers.geo_transform))
        .map_err(|e| Error::gdal("an exclusion window", e))?;
    if let Some(w) = &layers.wkt {
        ds.set_projection(w)
            .map_err(|e| Error::gdal("an exclusion window", e))?;
    }
    Ok(ds)
}

fn read_u8(ds: &Dataset, w: usize, h: usize) -> Result<Vec<u8>> {
    let band = ds
        .rasterband(1)
        .map_err(|e| Error::gdal("exclusion band", e))?;
    let buf = band
        .read_as::<u8>((0, 0), (w, h), (w, h), None)
        .map_err(|e| Error::gdal("reading an exclusion window", e))?;
    Ok(buf.data().to_vec())
}

/// `g` made valid by GEOS keeping every ring as a shell's or a hole's outline
/// (`METHOD=STRUCTURE`): a bow tie becomes its two triangles, a ring wound twice its area.
fn repair(g: &Geometry) -> Result<Geometry> {
    let mut opts = gdal::cpl::CslStringList::new();
    opts.set_name_value("METHOD", "STRUCTURE")
        .map_err(|e| Error::gdal("MakeValid options", e))?;
    g.make_valid(&opts)
        .map_err(|e| Error::gdal("repairing an invalid excluded feature", e))
}

impl LayerReader<'_> {
    /// The vector features touching `span` (widened by the buffer), in the DSM's CRS, buffered.
    fn geometries(&mut self, span: Span) -> Result<Vec<Geometry>> {
        let l = self.layers;
        let buffer = l.buffer_m;
        // A polygon with QUAD_SEGS segments per quarter lies inside its circle; widened by
        // 1/cos(π/(4·QUAD_SEGS)) it contains it, so nothing within the buffer is missed.
        let widened = buffer / (std::f64::consts::PI / (4.0 * QUAD_SEGS as f64)).cos();
        let bounds = span.bounds(&l.geo_transform, widened);
        let mut out = Vec::new();
        for (ds, transforms) in &mut self.vectors {
            for (mut layer, t) in ds.layers().zip(transforms.iter()) {
                let b = match t {
                    Some((_, to_layer)) => to_layer
                        .transform_bounds(&bounds, 21)
                        .map_err(|e| Error::gdal("transforming a tile's extent", e))?,
                    None => bounds,
                };
                layer.set_spatial_filter_rect(b[0], b[1], b[2], b[3]);
                for f in layer.features() {
                    let Some(g) = f.geometry() else { continue };
                    let g = match t {
                        Some((to_dem, _)) => g
                            .transform(to_dem)
                            .map_err(|e| Error::gdal("transforming an excluded feature", e))?,
                        None => g.clone(),
                    };
                    // An invalid feature (a ring crossing itself, as in a bow tie) is burnt as
                    // drawn and as GEOS repairs it: the rasteriser fills rings even-odd, and
                    // GEOS buffers only part of such a ring (a bow tie's `Buffer` keeps one
                    // of its two triangles), so neither alone keeps all of it out.
                    // (GEOS's reason, a GDAL warning per feature and tile, is not passed on.)
                    let (whole, as_drawn) = match crate::io::capturing(|| g.is_valid()).0 {
                        true => (g, None),
                        false => (repair(&g)?, Some(g)),
                    };
                    out.push(match buffer > 0.0 {
                        true => whole
                            .buffer(widened, QUAD_SEGS)
                            .map_err(|e| Error::gdal("buffering an excluded feature", e))?,
                        false => whole,
                    });
                    out.extend(as_drawn);
                }
            }
        }
        Ok(out)
    }

    /// Vector layers burnt onto `core` (with a margin), `ALL_TOUCHED`.
    fn vector_flags(&mut self, core: Rect) -> Result<Option<Vec<bool>>> {
        if self.vectors.is_empty() {
            return Ok(None);
        }
        let span = Span::around(core, MARGIN);
        let geoms = self.geometries(span)?;
        if geoms.is_empty() {
            return Ok(Some(vec![false; core.len()]));
        }
        let mut ds = mem_raster(span, self.layers)?;
        let burn = vec![1.0; geoms.len()];
        let options = RasterizeOptions {
            all_touched: true,
            ..Default::default()
        };
        rasterize(&mut ds, &[1], &geoms, &burn, Some(options))
            .map_err(|e| Error::gdal("rasterising the exclusion layers", e))?;
        let flags: Vec<bool> = read_u8(&ds, span.w, span.h)?
            .into_iter()
            .map(|v| v != 0)
            .collect();
        Ok(Some(span.cut(&flags, core)))
    }

    /// Raster masks on `core`: non-zero and not nodata, widened by the buffer.
    fn raster_flags(&mut self, core: Rect) -> Result<Option<Vec<bool>>> {
        if self.rasters.is_empty() {
            return Ok(None);
        }
        let l = self.layers;
        let halo = if l.buffer_m > 0.0 {
            (l.buffer_m / l.cell.dx().min(l.cell.dy())).ceil() as usize + 1
        } else {
            0
        };
        let span = Span::around(core, halo);
        let mut mask = vec![false; span.w * span.h];
        for (ds, same_grid) in &self.rasters {
            let values = if *same_grid {
                read_same_grid(ds, span, l.size)?
            } else {
                warp_onto(ds, span, l)?
            };
            for (m, v) in mask.iter_mut().zip(values) {
                *m |= v;
            }
        }
        if l.buffer_m > 0.0 {
            let free: Vec<bool> = mask.iter().map(|&m| !m).collect();
            let d2 = crate::algo::radius::distance_sq(&free, span.w, span.h, l.cell);
            let b2 = l.buffer_m * l.buffer_m;
            mask = d2.iter().map(|&d| d <= b2).collect();
        }
        Ok(Some(span.cut(&mask, core)))
    }
}

/// The excluded flags of `span` of a mask on the DSM's grid (outside the raster: not excluded).
fn read_same_grid(ds: &Dataset, span: Span, size: (usize, usize)) -> Result<Vec<bool>> {
    let band = ds
        .rasterband(1)
        .map_err(|e| Error::gdal("exclusion band", e))?;
    let nodata = band.no_data_value();
    let mut out = vec![false; span.w * span.h];
    let x0 = span.x.max(0) as usize;
    let y0 = span.y.max(0) as usize;
    let x1 = ((span.x + span.w as isize).max(0) as usize).min(size.0);
    let y1 = ((span.y + span.h as isize).max(0) as usize).min(size.1);
    if x1 <= x0 || y1 <= y0 {
        return Ok(out);
    }
    let (w, h) = (x1 - x0, y1 - y0);
    let buf = band
        .read_as::<f64>((x0 as isize, y0 as isize), (w, h), (w, h), None)
        .map_err(|e| Error::gdal("reading an exclusion mask", e))?;
    let (ox, oy) = (
        (x0 as isize - span.x) as usize,
        (y0 as isize - span.y) as usize,
    );
    for (r, row) in buf.data().chunks_exact(w).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            out[(oy + r) * span.w + ox + c] = excluded_value(v, nodata);
        }
    }
    Ok(out)
}

/// Non-zero, not NaN and not the mask's nodata.
fn excluded_value(v: f64, nodata: Option<f64>) -> bool {
    v != 0.0 && !v.is_nan() && nodata.is_none_or(|nd| v != nd)
}

/// A mask on another grid or CRS, warped onto `span` by nearest neighbour with the exact
/// transformation (no approximation, so a pixel's source does not depend on its window).
fn warp_onto(src: &Dataset, span: Span, layers: &ExclusionLayers) -> Result<Vec<bool>> {
    let band = src
        .rasterband(1)
        .map_err(|e| Error::gdal("exclusion band", e))?;
    let nodata = band.no_data_value();
    let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| Error::gdal("MEM driver", e))?;
    let mut dst = mem
        .create_with_band_type::<f64, _>("", span.w, span.h, 1)
        .map_err(|e| Error::gdal("an exclusion window", e))?;
    dst.set_geo_transform(&span.geo_transform(&layers.geo_transform))
        .map_err(|e| Error::gdal("an exclusion window", e))?;
    if let Some(w) = &layers.wkt {
        dst.set_projection(w)
            .map_err(|e| Error::gdal("an exclusion window", e))?;
    }
    // SAFETY: both dataset handles are valid for the call (`src`, `dst` are alive); the NULL
    // WKTs mean each dataset's own CRS; no progress callback, no warp options.
    let err = unsafe {
        gdal_sys::GDALReprojectImage(
            src.c_dataset(),
            std::ptr::null(),
            dst.c_dataset(),
            std::ptr::null(),
            gdal_sys::GDALResampleAlg::GRA_NearestNeighbour,
            0.0,
            0.0,
            None,
            std::ptr::null_mut(),
            std::ptr::null_mut(),
        )
    };
    if err != gdal_sys::CPLErr::CE_None {
        return Err(Error::Runtime(format!(
            "warping an exclusion mask onto the DSM's grid failed: {}",
            crate::io::last_gdal_message()
        )));
    }
    let b = dst
        .rasterband(1)
        .map_err(|e| Error::gdal("exclusion band", e))?;
    let buf = b
        .read_as::<f64>((0, 0), (span.w, span.h), (span.w, span.h), None)
        .map_err(|e| Error::gdal("reading a warped exclusion mask", e))?;
    Ok(buf
        .data()
        .iter()
        .map(|&v| excluded_value(v, nodata))
        .collect())
}

impl Exclusion for LayerReader<'_> {
    fn excluded(&mut self, core: Rect) -> Result<Vec<bool>> {
        let mut out = vec![false; core.len()];
        for flags in [self.vector_flags(core)?, self.raster_flags(core)?]
            .into_iter()
            .flatten()
        {
            for (o, f) in out.iter_mut().zip(flags) {
                *o |= f;
            }
        }
        Ok(out)
    }
}
