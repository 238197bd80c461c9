//! The steps of `detect` on the class raster after pass 2: the `--min-radius` filter and the
//! `--zones` vectors. Both run on the engine's driver, every worker with its own GDAL datasets.

use std::path::Path;

use crate::algo::grid::TileId;
use crate::algo::mask::class;
use crate::algo::zones::LabelSlopes;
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
    (ahead, proj): (
        Option<crate::io::vector::ZonesAhead>,
        Option<&crate::io::proj::ProjThread>,
    ),
) -> Result<(crate::io::vector::RadiusDistribution, Option<u64>)> {
    let scratch = scratch.filter(|_| cfg.keeps_zone_slopes());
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
    let output = crate::io::vector::ZonesOutput {
        path: out,
        geo_transform: georef.geo_transform,
        srs: srs.as_ref(),
        metadata,
        pixels: (cfg.grid.width() * cfg.grid.height()) as u64,
        transform_made: transform_made.as_ref().map(|f| f as &(dyn Fn() + Sync)),
    };
    let radii = match ahead {
        Some(file) => crate::io::vector::write_zones_into(file?, &output, &run)?,
        None => crate::io::vector::write_zones(&output, &run)?,
    };
    let reused = run.reuse.map(|r| r.reused.into_inner());
    Ok((radii, reused))
}
