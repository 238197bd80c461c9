//! A CRS as a run carries it: what GDAL said of it once, and a definition that is quick to
//! read again on any thread.
//!
//! PROJ's cost is not the arithmetic but its database, and PROJ's work does not run in
//! parallel (every thread's context queries one shared SQLite handle; `docs/PERFORMANCE.md`
//! run X). On fresh threads of one process, for the British National Grid
//! (`scripts/proj-costs.py`, `docs/PERFORMANCE.md` run Y): reading GDAL's WKT1 of it takes 17 ms
//! a thread (PROJ looks the WKT1's names up: `AuthorityFactory::createObjectsFromName`),
//! reading `EPSG:27700` 1.5 ms; writing a GeoTIFF's keys from the WKT1 18 ms, from the code
//! 2 ms. So a CRS that is an EPSG CRS travels as `EPSG:n` ([`Crs::definition`]); any other as
//! its WKT1.
//!
//! With `--state`, what a run derived from a folder mosaic's CRS is kept beside the mosaic's
//! VRT ([`keep`], [`kept`]) under the exact `<SRS>` element it was read from and the GDAL, PROJ
//! and PROJ database it was read with: a rerun whose kept VRT holds that element then opens the
//! VRT without it and takes the CRS from the state, reading nothing through PROJ.

use std::path::{Path, PathBuf};

use gdal::spatial_ref::{AxisMappingStrategy, SpatialRef};

use crate::error::{Error, Result};
use crate::io::fingerprint::Fingerprint;

/// What a run needs of a CRS, read once through PROJ.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Crs {
    /// GDAL's WKT1 of it (`OSRExportToWkt`): what checks compare and run keys hold.
    pub wkt: String,
    /// Its EPSG code, when its root carries one and PROJ finds it equivalent to that EPSG CRS
    /// (with GDAL's raster axis order).
    pub epsg: Option<u32>,
    /// How messages name it: `name (AUTHORITY:code)`, its name, or the WKT's start.
    pub name: String,
    /// Whether it is geographic (cells in degrees).
    pub geographic: bool,
    /// Its linear unit in metres (1 for metres; 0 when it has none) and the unit's name.
    pub unit: f64,
    pub unit_name: String,
}

impl Crs {
    /// What `srs` is (PROJ reads its database here).
    pub fn of(srs: &SpatialRef) -> Result<Crs> {
        let wkt = srs
            .to_wkt()
            .map_err(|e| Error::gdal("exporting the CRS", e))?;
        Ok(Crs {
            epsg: epsg_of(srs),
            name: name_of(srs, &wkt),
            geographic: srs.is_geographic(),
            unit: srs.linear_units(),
            unit_name: srs.linear_units_name().unwrap_or_default(),
            wkt,
        })
    }

    /// The CRS GDAL reads from `definition` (anything `-a_srs` takes); refused (exit 2) when
    /// it reads none.
    pub fn from_definition(definition: &str) -> Result<Crs> {
        SpatialRef::from_definition(definition)
            .map_err(|e| Error::Input(format!("-a_srs {definition}: not a CRS GDAL knows: {e}")))
            .and_then(|s| Crs::of(&s))
    }

    /// The shortest definition GDAL reads as this CRS: `EPSG:n`, else the WKT1.
    pub fn definition(&self) -> String {
        match self.epsg {
            Some(code) => format!("EPSG:{code}"),
            None => self.wkt.clone(),
        }
    }
}

/// The EPSG code of `srs` when its root carries one and PROJ finds it the same CRS as that
/// code's (data axes in GDAL's raster order, as `srs` has them from a raster).
fn epsg_of(srs: &SpatialRef) -> Option<u32> {
    if !srs.auth_name()?.eq_ignore_ascii_case("EPSG") {
        return None;
    }
    let code = u32::try_from(srs.auth_code().ok()?).ok()?;
    let mut known = SpatialRef::from_epsg(code).ok()?;
    known.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let mut own = srs.clone();
    own.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    (known == own).then_some(code)
}

fn name_of(srs: &SpatialRef, wkt: &str) -> String {
    let code = srs.auth_code().ok();
    match (srs.auth_name(), code, srs.name()) {
        (Some(a), Some(c), Some(n)) => format!("{n} ({a}:{c})"),
        (_, _, Some(n)) => n,
        _ => wkt.chars().take(80).collect(),
    }
}

/// A SpatialRef of `definition` (an [`Crs::definition`]).
pub fn spatial_ref(definition: &str) -> Result<SpatialRef> {
    SpatialRef::from_definition(definition).map_err(|e| Error::gdal("reading the CRS", e))
}

/// What a CRS kept in the state was read with: GDAL's version and build (which names PROJ's),
/// and PROJ's database.
#[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct ReadWith {
    gdal: String,
    build: String,
    proj_db: Fingerprint,
}

impl ReadWith {
    /// Now; `None` when PROJ's database is not where PROJ looks by default (then nothing is
    /// kept: another database may say another thing).
    fn now() -> Option<ReadWith> {
        Some(ReadWith {
            gdal: gdal::version::version_info("RELEASE_NAME"),
            build: gdal::version::version_info("BUILD_INFO"),
            proj_db: Fingerprint::of(&proj_db()?).ok()?,
        })
    }
}

/// PROJ's database as PROJ finds it: in `PROJ_DATA` (or the older `PROJ_LIB`), else in the
/// directory it was installed with.
fn proj_db() -> Option<PathBuf> {
    let listed = ["PROJ_DATA", "PROJ_LIB"]
        .iter()
        .find_map(|v| std::env::var(v).ok().filter(|s| !s.is_empty()));
    let dirs: Vec<PathBuf> = match listed {
        Some(l) => std::env::split_paths(&l).collect(),
        None => vec![PathBuf::from("/usr/share/proj")],
    };
    dirs.into_iter()
        .map(|d| d.join("proj.db"))
        .find(|p| p.is_file())
}

/// A folder mosaic's CRS as kept in the state.
#[derive(serde::Serialize, serde::Deserialize)]
struct KeptCrs {
    with: ReadWith,
    /// The VRT's `<SRS>` element, as GDAL's builder wrote it.
    element: String,
    crs: Crs,
    /// XXH3 of the three above: a damaged file is read again, never used.
    check: u64,
}

fn kept_crs_sum(with: &ReadWith, element: &str, crs: &Crs) -> u64 {
    let bytes = serde_json::to_vec(&(with, element, crs)).expect("serialises");
    crate::algo::tile::checksum(&bytes)
}

fn kept_path(dir: &Path, role: &str) -> PathBuf {
    dir.join(format!("crs-{}.json", role.to_ascii_lowercase()))
}

fn read_kept(dir: &Path, role: &str) -> Option<KeptCrs> {
    let k: KeptCrs = serde_json::from_slice(&std::fs::read(kept_path(dir, role)).ok()?).ok()?;
    (k.check == kept_crs_sum(&k.with, &k.element, &k.crs)).then_some(k)
}

/// The CRS kept in `dir` for `role`'s mosaic when it was read from `element` by this GDAL,
/// PROJ and PROJ database.
pub fn kept(dir: &Path, role: &str, element: &str) -> Option<Crs> {
    let k = read_kept(dir, role)?;
    (k.element == element && Some(&k.with) == ReadWith::now().as_ref()).then_some(k.crs)
}

/// The definition of the CRS kept for the DSM's mosaic, whatever it was read from: the last
/// run's CRS, which this run's most likely is (PROJ can be warmed for it before the inputs
/// are read: `io::proj`).
pub fn last_definition(dir: &Path) -> Option<String> {
    read_kept(dir, "DSM").map(|k| k.crs.definition())
}

/// Keeps `crs`, read from the VRT element `element`, in `dir` for `role`'s mosaic. Best
/// effort, as the kept VRT: a state folder that cannot take it only means PROJ reads it again.
pub fn keep(dir: &Path, role: &str, element: &str, crs: &Crs) {
    let path = kept_path(dir, role);
    let Some(with) = ReadWith::now() else {
        let _ = std::fs::remove_file(&path);
        return;
    };
    if read_kept(dir, role).is_some_and(|k| k.with == with && k.element == element && &k.crs == crs)
    {
        return;
    }
    let check = kept_crs_sum(&with, element, crs);
    let kept = KeptCrs {
        with,
        element: element.to_string(),
        crs: crs.clone(),
        check,
    };
    let json = serde_json::to_vec(&kept).expect("serialises");
    let _ = crate::engine::atomic::write(&path, &json);
}

/// The `<SRS>` element of a VRT's text (the root's child) and the text without it; `None`
/// when the text does not parse or has no such element.
pub fn split_srs(vrt: &str) -> Option<(&str, String)> {
    let doc = roxmltree::Document::parse(vrt).ok()?;
    let srs = doc
        .root_element()
        .children()
        .find(|n| n.has_tag_name("SRS"))?;
    let r = srs.range();
    Some((
        &vrt[r.clone()],
        format!("{}{}", &vrt[..r.start], &vrt[r.end..]),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    const BNG: &str = "EPSG:27700";

    #[test]
    fn an_epsg_crs_travels_as_its_code_and_reads_back_the_same() {
        let from_code = SpatialRef::from_definition(BNG).unwrap();
        // As a raster gives it: GDAL's WKT1, read back.
        let wkt = from_code.to_wkt().unwrap();
        let read = SpatialRef::from_wkt(&wkt).unwrap();
        let crs = Crs::of(&read).unwrap();
        assert_eq!(crs.epsg, Some(27700));
        assert_eq!(crs.definition(), BNG);
        assert_eq!(crs.wkt, wkt);
        assert!(!crs.geographic);
        assert_eq!(crs.unit, 1.0);
        assert!(
            crs.name.contains("British National Grid (EPSG:27700)"),
            "{}",
            crs.name
        );
        // The definition reads back as the same CRS.
        assert!(spatial_ref(&crs.definition()).unwrap() == read);
    }

    #[test]
    fn a_crs_unlike_its_code_travels_as_its_wkt() {
        // EPSG:27700's root authority on another false easting.
        let mut odd = SpatialRef::from_definition(BNG).unwrap();
        odd.set_proj_param("false_easting", 500000.0).unwrap();
        let wkt = odd.to_wkt().unwrap();
        assert!(wkt.contains("AUTHORITY[\"EPSG\",\"27700\"]") || odd.auth_code().is_err());
        let crs = Crs::of(&SpatialRef::from_wkt(&wkt).unwrap()).unwrap();
        assert_eq!(crs.epsg, None);
        assert_eq!(crs.definition(), crs.wkt);
        // A CRS with no authority at all.
        let plain = SpatialRef::from_proj4("+proj=tmerc +lat_0=49 +lon_0=-2 +k=0.9996 +x_0=400000 +y_0=-100000 +ellps=airy +units=m").unwrap();
        let crs = Crs::of(&plain).unwrap();
        assert_eq!(crs.epsg, None);
        assert!(spatial_ref(&crs.definition()).unwrap() == plain);
    }

    #[test]
    fn a_kept_crs_is_used_only_for_its_element_and_intact() {
        let dir = tempfile::tempdir().unwrap();
        let crs = Crs::of(&SpatialRef::from_definition(BNG).unwrap()).unwrap();
        let element = "<SRS dataAxisToSRSAxisMapping=\"1,2\">PROJCS[...]</SRS>";
        keep(dir.path(), "DSM", element, &crs);
        assert_eq!(kept(dir.path(), "DSM", element), Some(crs.clone()));
        assert_eq!(last_definition(dir.path()).as_deref(), Some(BNG));
        // Another element, another role, a flipped byte: not used.
        assert_eq!(kept(dir.path(), "DSM", "<SRS>PROJCS[...]</SRS>"), None);
        assert_eq!(kept(dir.path(), "DTM", element), None);
        let path = kept_path(dir.path(), "DSM");
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("British", "Brutish")).unwrap();
        assert_eq!(kept(dir.path(), "DSM", element), None);
        assert_eq!(last_definition(dir.path()), None);
    }

    #[test]
    fn the_srs_element_comes_out_whole() {
        let vrt = "<VRTDataset rasterXSize=\"2\" rasterYSize=\"1\">\n  <SRS dataAxisToSRSAxisMapping=\"1,2\">PROJCS[&quot;x&quot;]</SRS>\n  <GeoTransform>0, 1, 0, 0, 0, -1</GeoTransform>\n</VRTDataset>";
        let (element, rest) = split_srs(vrt).unwrap();
        assert_eq!(
            element,
            "<SRS dataAxisToSRSAxisMapping=\"1,2\">PROJCS[&quot;x&quot;]</SRS>"
        );
        assert_eq!(rest, vrt.replace(element, ""));
        assert!(roxmltree::Document::parse(&rest).is_ok());
        assert!(split_srs("<VRTDataset/>").is_none());
        assert!(split_srs("<VRTDataset>").is_none());
    }
}
