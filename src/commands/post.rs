//! The steps of `detect` on the class raster after pass 2: the `--min-radius` filter and the
//! `--zones` vectors. Both run on the engine's driver, every worker with its own GDAL datasets.

use std::path::Path;

use crate::algo::grid::{Rect, TileId};
use crate::algo::mask::class;
use crate::algo::zones::LabelSlopes;
use crate::commands::zone_index::{IndexTile, IndexZone, ZoneIndex};
use crate::engine::config::RunConfig;
use crate::engine::zones::{ClassKeys, ZoneReuse, ZoneRun, ZoneSource};
use crate::engine::{self, ClassSource, Inputs, Model, Reader, Scratch};
use crate::error::Result;
use crate::io::cog::{ClassRaster, GeoRef};
use crate::io::{ClassFile, GdalInputs, GdalReader};

/// Rewrites the class raster `src` into `dst` with the radius filter of `min_radius_m`;
/// returns the pixels per class and the zones kept.
pub fn apply_min_radius(
    cfg: &RunConfig,
    src: &Path,
    dst: &Path,
    min_radius_m: f64,
    georef: &GeoRef,
    metadata: &[(String, String)],
    mut keys: Option<&mut ClassKeys>,
) -> Result<([u64; class::COUNT], u64)> {
    let grid = cfg.grid;
    let mut out = ClassRaster::create_for_cog(
        dst,
        grid.width(),
        grid.height(),
        grid.tile_size(),
        georef,
        metadata,
    )?;
    let mut counts = [0u64; class::COUNT];
    let open = || ClassFile::open(src, "--min-radius");
    let (kept, _) = engine::radius::filter_on(
        &engine::radius::RadiusRun {
            grid,
            cell: cfg.cell,
            connectivity: cfg.params.connectivity(),
            min_radius_m,
            threads: cfg.threads,
            mode: cfg.progress,
            open: &open,
        },
        &mut |rect, classes| {
            class::count_into(&mut counts, classes);
            if let Some(k) = keys.as_deref_mut() {
                k.record(rect, classes);
            }
            engine::ClassWriter::write(&mut out, rect, classes)
        },
    )?;
    out.close()?;
    Ok((counts, kept))
}

/// What a worker of the zones pass reads: its own class raster dataset and DSM/DTM readers,
/// and pass 1's scratch when it kept the zone slopes.
struct ZoneReader<'a> {
    classes: ClassFile,
    /// Opened on the first tile whose slope pass 1 did not keep (a national mosaic's readers
    /// open every file's block table: not for nothing).
    models: Option<(GdalReader, GdalReader)>,
    inputs: &'a GdalInputs,
    cfg: RunConfig,
    scratch: Option<&'a dyn Scratch>,
}

impl ClassSource for ZoneReader<'_> {
    fn read_classes(&mut self, rect: crate::algo::grid::Rect) -> Result<Vec<u8>> {
        self.classes.read_classes(rect)
    }
}

impl ZoneSource for ZoneReader<'_> {
    /// Pass 1's components and their slope sums, from the scratch (no DSM read).
    fn label_slopes(&mut self, id: TileId) -> Result<Option<LabelSlopes>> {
        let Some(scratch) = self.scratch else {
            return Ok(None);
        };
        let fp = scratch.get(self.cfg.grid.index(id))?;
        Ok(fp.zone_slopes)
    }
    /// The zones' slope statistics: Horn slope of the gap-filled DSM, as in pass 1 (the DTM is
    /// read only when the DSM window has a gap to fill).
    fn slope(&mut self, id: TileId) -> Result<Vec<f64>> {
        let window = self.cfg.grid.window(id);
        let (pw, ph) = window.padded_size();
        if self.models.is_none() {
            let dsm = self.inputs.reader(Model::Dsm)?;
            self.models = Some((dsm, self.inputs.reader(Model::Dtm)?));
        }
        let (dsm, dtm) = self.models.as_mut().expect("just opened");
        let mut s = vec![f64::NAN; pw * ph];
        dsm.read(&window, &mut s)?;
        if s.iter().any(|v| v.is_nan()) {
            let mut t = vec![f64::NAN; pw * ph];
            dtm.read(&window, &mut t)?;
            crate::algo::mask::fill_dsm_gaps(&mut s, &t);
        }
        Ok(crate::algo::slope::slope_degrees(&s, pw, ph, self.cfg.cell))
    }
}

/// The zones of the class raster at `classes` as features with statistics, into `out` (its
/// extension names the format), placed by `georef`, with `metadata` on its layers; with
/// `reuse` (`--state`), tiles whose zones were kept and are still valid are not recomputed;
/// `ahead`, the file already made for `out` (`vector::zones_file_ahead`), or made here;
/// `proj`, the thread making the transformation to WGS 84 (`io::proj`), if one is.
/// Returns the radii written and the tiles reused.
pub fn write_zones(
    cfg: &RunConfig,
    classes: &Path,
    out: &Path,
    inputs: &GdalInputs,
    (georef, metadata): (&GeoRef, &[(String, String)]),
    (reuse, scratch, tiles_done): (
        Option<ZoneReuse<'_>>,
        Option<&dyn Scratch>,
        crate::engine::zones::TilesDone<'_>,
    ),
    (ahead, proj, update): (
        Option<crate::io::vector::ZonesAhead>,
        Option<&crate::io::proj::ProjThread>,
        Option<&ZoneUpdate>,
    ),
) -> Result<ZonesMade> {
    let scratch = scratch.filter(|_| cfg.keeps_zone_slopes());
    // Updating a copy of the published file: the tiles whose zones it holds as they are, and
    // the zones to delete from it; unless those hold too much of it (see `MAX_UPDATE_SHARE`).
    let plan = match (update, &reuse) {
        (Some(u), Some(r)) => update_plan(cfg, u, r),
        (Some(_), None) => {
            return Err(crate::Error::Internal(
                "the zones file updated without the tiles' keys".into(),
            ))
        }
        _ => None,
    };
    let srs = match &georef.srs {
        Some(def) => Some(crate::io::crs::spatial_ref(def)?),
        None => None,
    };
    let made = |p: &crate::io::proj::ProjThread, def: &str| p.wait_transform(def);
    let transform_made = match (proj, &georef.srs) {
        (Some(p), Some(def)) => Some(move || made(p, def)),
        _ => None,
    };
    let transform_made = transform_made.as_ref().map(|f| f as &(dyn Fn() + Sync));
    let published = update
        .filter(|_| plan.is_some())
        .map(|u| u.published.as_path());
    let (file, plan) = zones_file(
        ahead,
        (published, plan),
        out,
        (srs.as_ref(), transform_made),
    )?;
    let (unchanged, delete) = match plan {
        Some((u, d)) => (Some(u), Some(d)),
        None => (None, None),
    };
    let open_zones = || {
        Ok(ZoneReader {
            classes: ClassFile::open(classes, "--zones")?,
            models: None,
            inputs,
            cfg: *cfg,
            scratch,
        })
    };
    let run = ZoneRun {
        grid: cfg.grid,
        cell: cfg.cell,
        connectivity: cfg.params.connectivity(),
        threads: cfg.threads,
        mode: cfg.progress,
        open_zones: &open_zones,
        reuse,
        // Beside the zones file being written: the run's work directory.
        spill: Some((
            out.parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new(".")),
            std::env::var("LANDING_SITES_ZONE_SPILL_BYTES")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(crate::engine::spill::BUDGET),
        )),
        tiles_done,
        unchanged: unchanged.as_deref(),
    };
    let output = crate::io::vector::ZonesOutput {
        path: out,
        geo_transform: georef.geo_transform,
        srs: srs.as_ref(),
        metadata,
        pixels: (cfg.grid.width() * cfg.grid.height()) as u64,
        transform_made,
        delete: delete.as_deref(),
    };
    let written = match file {
        Some(file) => crate::io::vector::write_zones_into(file, &output, &run)?,
        None => crate::io::vector::write_zones(&output, &run)?,
    };
    let Some(r) = run.reuse else {
        return Ok(ZonesMade {
            radii: written.radii,
            reused: None,
            index: None,
        });
    };
    let used = r.used.into_inner().unwrap_or_else(|p| p.into_inner());
    Ok(ZonesMade {
        radii: written.radii,
        reused: Some(r.reused.into_inner()),
        index: index_tiles(cfg.grid.len(), used, written.zones_by_tile),
    })
}

/// The index of the file written, for the next run: every tile's key (as the pass `used` it)
/// and zones; `None` unless all `tiles` were keyed.
fn index_tiles(
    tiles: usize,
    used: Vec<Option<(Rect, u64)>>,
    zones_by_tile: Vec<Vec<(u64, u64, bool)>>,
) -> Option<Vec<IndexTile>> {
    if used.len() != tiles || used.iter().any(Option::is_none) {
        return None;
    }
    let zone = |(id, pixels, interior)| IndexZone {
        id,
        pixels,
        interior,
    };
    let each = used.into_iter().flatten().zip(zones_by_tile);
    Some(
        each.map(|((depends, key), zones)| IndexTile {
            depends,
            key,
            zones: zones.into_iter().map(zone).collect(),
        })
        .collect(),
    )
}

/// What [`update_plan`] decided: the tiles unchanged, the zones to delete.
type UpdatePlan = Option<(Vec<bool>, Vec<u64>)>;

/// The file the zones go into at `out`, and the plan it is updated by: a copy of the
/// `published` one to update by `plan`, unless its kept zones' longitudes and latitudes are
/// not this run's (`vector::lonlat_agree`, with `wgs84`: the CRS and the wait for the PROJ
/// thread's transformation); else the new one made ahead, or (`None`) one to make now.
fn zones_file(
    ahead: Option<crate::io::vector::ZonesAhead>,
    (published, plan): (Option<&Path>, UpdatePlan),
    out: &Path,
    wgs84: (
        Option<&gdal::spatial_ref::SpatialRef>,
        Option<&(dyn Fn() + Sync)>,
    ),
) -> Result<(Option<crate::io::vector::ZonesFile>, UpdatePlan)> {
    let (Some(p), Some(plan)) = (published, plan) else {
        return Ok((ahead.transpose()?, None));
    };
    let remove = |out: &Path| {
        std::fs::remove_file(out)
            .map_err(|e| crate::Error::io(format!("removing {}", out.display()), e))
    };
    // The new file made ahead is not needed.
    if let Some(Ok(file)) = ahead {
        drop(file);
        remove(out)?;
    }
    let copy = crate::io::vector::copy_zones_file(p, out)?;
    if crate::io::vector::lonlat_agree(&copy, wgs84.0, wgs84.1)? {
        log::info!("zones: updating a copy of {}", p.display());
        return Ok((Some(copy), Some(plan)));
    }
    log::info!(
        "zones: written anew: the published touchdown points' longitudes and latitudes are not \
         this run's (PROJ chose another transformation to WGS 84)"
    );
    drop(copy);
    remove(out)?;
    Ok((None, None))
}

/// The share of the published zones' pixels above which the zones near a change are not
/// deleted from a copy of the file but the whole file written anew: where nearly every zone is
/// written again anyway, a copy gains nothing. `synth`'s scenes join nearly all flat ground into
/// one zone through their roads (98 % of a 36 Mpx mosaic's zone pixels, touching every tile):
/// its reruns took 748 ms updating a copy, 749 ms writing anew (docs/PERFORMANCE.md run Z).
pub const MAX_UPDATE_SHARE: f64 = 1.0 / 3.0;

/// Which tiles are unchanged since the published file was written, and which of its zones a
/// copy of it deletes; `None` when those hold more than [`MAX_UPDATE_SHARE`] of its pixels.
fn update_plan(
    cfg: &RunConfig,
    u: &ZoneUpdate,
    r: &ZoneReuse<'_>,
) -> Option<(Vec<bool>, Vec<u64>)> {
    let g = cfg.grid;
    let inside = |d: Rect| d.w > 0 && d.h > 0 && d.x + d.w <= g.width() && d.y + d.h <= g.height();
    let unchanged = u.index.unchanged(|i, d| match inside(d) {
        true => r.key(i, d),
        false => !u.index.tiles[i].key,
    });
    let (delete, share) = u.index.deleted(&g, &unchanged);
    let n = unchanged.iter().filter(|&&k| k).count();
    // (Tests set another share, to update a copy whatever the scene.)
    let most = std::env::var("LANDING_SITES_ZONE_UPDATE_SHARE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(MAX_UPDATE_SHARE);
    if share > most {
        log::info!(
            "zones: written anew: the zones near what changed ({} of {} tiles unchanged) hold \
             {:.0} % of the published zones' pixels",
            n,
            unchanged.len(),
            share * 100.0
        );
        return None;
    }
    log::info!(
        "zones: {n} of {} tiles unchanged since {} was published: {} of its zones ({:.1} % of \
         their pixels) to delete",
        unchanged.len(),
        u.published.display(),
        delete.len(),
        share * 100.0
    );
    Some((unchanged, delete))
}

/// Updating the published GeoPackage (`commands::zone_index`): where it is, and its index.
pub struct ZoneUpdate {
    pub published: std::path::PathBuf,
    pub index: ZoneIndex,
}

/// What [`write_zones`] made: the radii written, the tiles whose kept zones were reused (with
/// `--state`), and the index of the file written (with `--state`, when every tile's zones were
/// keyed).
pub struct ZonesMade {
    pub radii: crate::io::vector::RadiusDistribution,
    pub reused: Option<u64>,
    pub index: Option<Vec<IndexTile>>,
}
