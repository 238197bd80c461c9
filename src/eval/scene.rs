//! Writing a synthetic scene to disk with GDAL: the `synth` command's output.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::eval::synth::Scene;
use crate::io;
use crate::io::cog::{self, GeoRef};

/// British National Grid: the scenes stand in for Environment Agency coverage.
pub const SCENE_EPSG: u32 = 27700;

/// The files a scene was written to.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SceneFiles {
    pub dsm: PathBuf,
    pub dtm: PathBuf,
    /// Absent when the scene was generated without truth.
    pub truth: Option<PathBuf>,
    /// The clean bare ground (before noise) the truth is defined on.
    pub ground: PathBuf,
    /// The road centre lines (GeoPackage, EPSG:27700, layer `roads`): give them to `detect`
    /// as `--exclude roads.gpkg --exclude-buffer 3` (the roads' half width).
    pub roads: PathBuf,
}

/// Writes `dsm`, `dtm` (as `k × k` tiles behind a VRT when `tiles > 1`), `truth` and `ground`
/// into `dir`. On failure what it wrote is removed (and `dir`, when it made it and nothing else
/// is in it), after the error has measured the disk (a full one is named: `with_free_space`).
pub fn write_scene(scene: &Scene, dir: &Path, tiles: usize) -> Result<SceneFiles> {
    let made = !dir.is_dir();
    if made {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Input(format!("cannot create --out {}: {e}", dir.display())))?;
    }
    write_into(scene, dir, tiles).map_err(|e| {
        let e = crate::engine::workdir::with_free_space(e, &[dir]);
        remove_scene(dir, tiles, made);
        e
    })
}

/// Removes the files [`write_into`] writes into `dir` (only those: `--out` may hold others),
/// the tile folders when left empty, and `dir` when `made` and left empty.
fn remove_scene(dir: &Path, tiles: usize, made: bool) {
    for name in ["dsm", "dtm"] {
        if tiles > 1 {
            let folder = dir.join(name);
            for r in 0..tiles {
                for c in 0..tiles {
                    let _ = std::fs::remove_file(folder.join(format!("{name}_{r}_{c}.tif")));
                }
            }
            let _ = std::fs::remove_dir(&folder);
        }
        let ext = if tiles > 1 { "vrt" } else { "tif" };
        let _ = std::fs::remove_file(dir.join(format!("{name}.{ext}")));
    }
    for f in ["ground.tif", "truth.tif", "truth.tif.aux.xml", "roads.gpkg"] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    if made {
        let _ = std::fs::remove_dir(dir);
    }
}

fn write_into(scene: &Scene, dir: &Path, tiles: usize) -> Result<SceneFiles> {
    let p = &scene.params;
    let wkt = gdal::spatial_ref::SpatialRef::from_epsg(SCENE_EPSG)
        .and_then(|s| s.to_wkt())
        .map_err(|e| Error::gdal("EPSG:27700", e))?;
    let gt = [
        400_000.0,
        p.res,
        0.0,
        300_000.0 + p.height as f64 * p.res,
        0.0,
        -p.res,
    ];
    let (w, h) = (p.width, p.height);
    let model = |name: &str, values: &[f32]| -> Result<PathBuf> {
        if tiles > 1 {
            let vrt = dir.join(format!("{name}.vrt"));
            io::write_model_tiles(&dir.join(name), name, &vrt, tiles, w, h, gt, &wkt, values)?;
            Ok(vrt)
        } else {
            let path = dir.join(format!("{name}.tif"));
            io::write_model(&path, w, h, gt, &wkt, values)?;
            Ok(path)
        }
    };
    let dsm = model("dsm", &scene.dsm)?;
    let dtm = model("dtm", &scene.dtm)?;
    let ground_path = dir.join("ground.tif");
    io::write_model(&ground_path, w, h, gt, &wkt, &scene.ground)?;
    let truth = dir.join("truth.tif");
    let metadata: Vec<(String, String)> = [
        ("SYNTH_SEED", p.seed.to_string()),
        ("SYNTH_LANDSCAPE", p.landscape.name().to_string()),
        ("MAX_SLOPE_DEG", p.max_slope_deg.to_string()),
        ("MIN_AREA_M2", p.min_area_m2.to_string()),
        ("OBJECT_HEIGHT_M", p.object_height_m.to_string()),
        (
            "TRUTH_DEFINITION",
            "1 = 8-connected components of (Horn slope of ground.tif <= MAX_SLOPE_DEG and no object, not water, not road) with area >= MIN_AREA_M2; 3 = object footprint (buildings, trees higher than OBJECT_HEIGHT_M); 4 = water (lakes: no DSM return); 5 = road (within 3 m of a centre line in roads.gpkg); 2 = other surveyed ground; 0 = outside the survey".to_string(),
        ),
        ("LANDING_SITES_VERSION", crate::VERSION.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let georef = GeoRef {
        geo_transform: gt,
        srs: Some(wkt.clone()),
    };
    let truth = if scene.truth.is_empty() {
        None
    } else {
        cog::write_classes(&truth, w, h, &georef, &scene.truth, &metadata)?;
        Some(truth)
    };
    let roads = dir.join("roads.gpkg");
    write_roads(&roads, scene, gt, &wkt)?;
    Ok(SceneFiles {
        dsm,
        dtm,
        truth,
        ground: ground_path,
        roads,
    })
}

/// The scene's road centre lines as a GeoPackage layer in the scene's CRS (replaced whole).
fn write_roads(path: &Path, scene: &Scene, gt: [f64; 6], wkt: &str) -> Result<()> {
    use gdal::vector::{Geometry, LayerAccess, LayerOptions, OGRwkbGeometryType};
    let err = |e| Error::gdal(format!("writing {}", path.display()), e);
    let _ = std::fs::remove_file(path);
    let driver = gdal::DriverManager::get_driver_by_name("GPKG").map_err(err)?;
    let mut ds = driver.create_vector_only(path).map_err(err)?;
    let srs = gdal::spatial_ref::SpatialRef::from_wkt(wkt).map_err(err)?;
    let layer = ds
        .create_layer(LayerOptions {
            name: "roads",
            srs: Some(&srs),
            ty: OGRwkbGeometryType::wkbLineString,
            options: None,
        })
        .map_err(err)?;
    for line in &scene.roads {
        let pts: Vec<String> = line
            .iter()
            .map(|&(x, y)| format!("{} {}", gt[0] + x * gt[1], gt[3] + y * gt[5]))
            .collect();
        let g = Geometry::from_wkt(&format!("LINESTRING ({})", pts.join(", "))).map_err(err)?;
        let mut f = gdal::vector::Feature::new(layer.defn()).map_err(err)?;
        f.set_geometry(g).map_err(err)?;
        f.create(&layer).map_err(err)?;
    }
    Ok(())
}
