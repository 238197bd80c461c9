//! Checks for inputs that are wrong but plausible (a map made from them would be confidently
//! wrong): a DSM with a CRS and a DTM without (or the reverse), a folder or glob whose tiles
//! overlap (usually a folder holding both models), a file whose name says the other model.
//! The pixel checks are made from pass 1's counts (`detect`): identical models here, swapped
//! models by the engine's own rule (`algo::tile::Checks::swapped_models`, which pass 1 refuses
//! with as soon as it can);
//! the heights' encoding (GDAL's scale, offset and unit type) is checked on every file opened.

use std::path::Path;

use crate::io::RasterInfo;

/// The message when exactly one of the models declares a CRS.
pub fn one_sided_crs(dsm: &RasterInfo, dtm: &RasterInfo) -> Option<String> {
    let msg = |with: &RasterInfo, without: &RasterInfo| {
        format!(
            "the {} {} declares a CRS ({}) but the {} {} declares none: they may not be the same survey",
            with.role,
            with.given,
            crate::io::crs_name(with),
            without.role,
            without.given
        )
    };
    match (&dsm.crs, &dtm.crs) {
        (Some(_), None) => Some(msg(dsm, dtm)),
        (None, Some(_)) => Some(msg(dtm, dsm)),
        _ => None,
    }
}

/// A warning when the name of what was given for `role` says the other model: `…DTM…` or
/// `…DEM…` given as the DSM, `…DSM…` given as the DTM.
pub fn name_says_other_model(r: &RasterInfo) -> Option<String> {
    let name = Path::new(&r.given)
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_else(|| r.given.to_ascii_lowercase());
    let has = |t: &str| name.contains(t);
    let terrain = has("dtm") || has("dem");
    let surface = has("dsm");
    let other = match r.role {
        "DSM" if terrain && !surface => "a terrain model (DTM)",
        "DTM" if surface && !terrain => "a surface model (DSM)",
        _ => return None,
    };
    Some(format!(
        "the {} {} is named like {other}: are --dsm and --dtm swapped?",
        r.role, r.given
    ))
}

/// Two source files of a folder or glob mosaic whose footprints overlap, read from the VRT
/// GDAL's builder wrote (`r.path`), found by a sweep along x; `None` for a single file.
pub fn overlapping_sources(r: &RasterInfo) -> Option<(String, String)> {
    if r.files < 2 {
        return None;
    }
    let text = std::fs::read_to_string(&r.path).ok()?;
    let doc = roxmltree::Document::parse(&text).ok()?;
    let mut rects: Vec<(f64, f64, f64, f64, String)> = Vec::new();
    for src in doc.descendants().filter(|n| {
        n.is_element() && matches!(n.tag_name().name(), "SimpleSource" | "ComplexSource")
    }) {
        let child = |name: &str| src.children().find(|c| c.tag_name().name() == name);
        let (Some(file), Some(dst)) = (child("SourceFilename"), child("DstRect")) else {
            continue;
        };
        let v = |k: &str| dst.attribute(k).and_then(|s| s.parse::<f64>().ok());
        let (Some(x), Some(y), Some(w), Some(h)) = (v("xOff"), v("yOff"), v("xSize"), v("ySize"))
        else {
            continue;
        };
        rects.push((
            x,
            y,
            x + w,
            y + h,
            file.text().unwrap_or_default().to_string(),
        ));
    }
    rects.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Half a pixel of tolerance: abutting tiles share an edge, not an area.
    const TOL: f64 = 0.5;
    let mut active: Vec<usize> = Vec::new();
    for i in 0..rects.len() {
        active.retain(|&j| rects[j].2 > rects[i].0 + TOL);
        for &j in &active {
            let (a, b) = (&rects[j], &rects[i]);
            let dx = a.2.min(b.2) - a.0.max(b.0);
            let dy = a.3.min(b.3) - a.1.max(b.1);
            if dx > TOL && dy > TOL {
                return Some((a.4.clone(), b.4.clone()));
            }
        }
        active.push(i);
    }
    None
}

/// The share of the pixels valid in both models under which too few have the DSM near the DTM
/// ([`no_ground`]). Real pairs have far more bare ground than that: Athens' dense blocks about
/// half their pixels, Gothenburg's wooded campus (29 % canopy) most.
pub const GROUND_MIN_SHARE: f64 = 0.001;

/// Almost no pixel with the DSM near the DTM (from `tile::BELOW_DTM_M` below it to the object
/// height above): every other one is an object, so almost nothing can be landing. A warning:
/// the map is sound for what it was given, but two models on different vertical datums (the
/// DSM in ellipsoidal heights, the DTM orthometric: about 50 m apart in Britain) look like
/// this, and make a map of nothing. Returns the message, or `None` when the pair has ground.
pub fn no_ground(checks: &crate::algo::tile::Checks, object_height_m: f64) -> Option<String> {
    if checks.valid_both == 0 {
        return None;
    }
    // (Disjoint subsets of `valid_both`; saturating all the same: counts come from files.)
    let near = checks
        .valid_both
        .saturating_sub(checks.above_dtm)
        .saturating_sub(checks.below_dtm);
    let share = near as f64 / checks.valid_both as f64;
    (share < GROUND_MIN_SHARE).then(|| {
        format!(
            "only {near} of the {} pixels valid in both models ({:.2} %) have the DSM near the DTM (from {} m below it to {object_height_m} m above): nearly every pixel is an object, and almost none can be landing. Unless the scene is all roofs and canopy, the two models may stand on different vertical datums (ellipsoidal and orthometric heights differ by about 50 m in Britain): compare both at a road or field (`gdallocationinfo -geoloc DSM X Y`, then the DTM)",
            checks.valid_both,
            100.0 * share,
            crate::algo::tile::BELOW_DTM_M,
        )
    })
}

/// The identical-models rule: refused when more than [`IDENTICAL_MIN_SHARE`] of the pixels
/// valid in both models have the very same value in both. The same surface given twice (one
/// file as both, or a copy) finds no object at all, and every flat roof then becomes landing
/// ground; on real pairs the share is at most about half (bare ground where the DSM was made
/// from the DTM: Athens 49.8 %). Returns the message, or `None` when the pair passes.
pub fn identical_models(checks: &crate::algo::tile::Checks) -> Option<String> {
    if checks.valid_both == 0 {
        return None;
    }
    let share = checks.equal as f64 / checks.valid_both as f64;
    (share > IDENTICAL_MIN_SHARE).then(|| {
        format!(
            "{:.1} % of the pixels valid in both models have the same height in the DSM and the DTM: they look like one surface given twice, in which no building or tree would be found and flat roofs would be landing zones — give the surface model as --dsm and the bare-ground model as --dtm",
            100.0 * share
        )
    })
}

/// Gaps taken as ground (`--dsm-gaps ground`) where the DSM has no valid pixel over the DTM's
/// (`dtm_valid`: the DTM has one): a map of the DTM alone, every roof and tree in it bare
/// ground — refused, with no `--accept`. (With the default, all gaps are class 4: a warning.)
pub fn no_dsm_as_ground(
    checks: &crate::algo::tile::Checks,
    gaps: crate::algo::params::DsmGaps,
    dtm_valid: bool,
) -> Option<String> {
    (gaps == crate::algo::params::DsmGaps::Ground && checks.valid_both == 0 && dtm_valid).then(|| {
        "the DSM has no valid pixel where the DTM has one: with --dsm-gaps ground every pixel would take the DTM's height, a map with no building or tree in it — check the DSM's nodata value (`gdalinfo -stats`)".to_string()
    })
}

/// A model with no valid pixel, from the published map's class counts (`pixels` in all) and
/// the pixels valid in both models (`valid_both`, when counted): an all-nodata output (the DTM
/// has none), or a DSM with none where the DTM has one (every valid pixel a gap, class 4; with
/// `--dsm-gaps ground` that is refused: [`no_dsm_as_ground`]). A warning: the map is sound,
/// but a model that reads as all nodata more often has a wrong nodata value than no data.
pub fn empty_models(
    counts: &[u64; crate::algo::mask::class::COUNT],
    pixels: u64,
    valid_both: Option<u64>,
) -> Option<String> {
    if counts[crate::algo::mask::class::NODATA as usize] == pixels {
        return Some(
            "every pixel is nodata (the DTM has no valid pixel): the output is all nodata".into(),
        );
    }
    (valid_both == Some(0)).then(|| {
        "the DSM has no valid pixel where the DTM has one: every valid pixel is a DSM gap, class 4 (no surface data), and none is landing — check the DSM's nodata value (`gdalinfo -stats`)".to_string()
    })
}

/// DSM heights more than [`crate::algo::mask::UNDERGROUND_M`] under the DTM, which pass 1
/// took as DSM gaps: a warning (the map is sound: those pixels are never landing, unless
/// `--dsm-gaps ground` says gaps are ground).
pub fn underground(
    checks: &crate::algo::tile::Checks,
    gaps: crate::algo::params::DsmGaps,
) -> Option<String> {
    let n = checks.underground;
    let taken = match gaps {
        crate::algo::params::DsmGaps::NoSurface => "class 4, no surface data, never landing",
        crate::algo::params::DsmGaps::Ground => "--dsm-gaps ground: the DTM's height",
    };
    (n > 0).then(|| {
        format!(
            "{n} pixels have the DSM more than {} m below the DTM, where no surface can lie — most often a fill value the DSM does not declare as nodata (0 over higher ground), or models of different dates: they are taken as DSM gaps ({taken})",
            crate::algo::mask::UNDERGROUND_M
        )
    })
}

/// See [`identical_models`].
pub const IDENTICAL_MIN_SHARE: f64 = 0.99;

/// What a band's GDAL scale, offset and unit type say of its values as heights in metres, for
/// `what` (a model or one of its files). Refused (an input error): values stored scaled (GDAL
/// reads the raw numbers; the whole method, from slopes to object heights, would then work on
/// numbers that are not metres) and heights in feet (a 2 m object threshold would be 0.6 m, a
/// 10° slope threshold about 3°: a confident, wrong map). `Ok(Some(warning))`: a unit type this
/// does not know, taken as metres.
pub fn height_values(
    what: &str,
    scale: Option<f64>,
    offset: Option<f64>,
    unit: &str,
) -> Result<Option<String>, String> {
    let (s, o) = (scale.unwrap_or(1.0), offset.unwrap_or(0.0));
    if s != 1.0 || o != 0.0 {
        return Err(format!(
            "{what} stores its heights scaled (value = raw × {s} + {o}, GDAL's scale and offset), and landing-sites reads the raw values: write them out first, e.g. `gdal_translate -unscale -ot Float32 IN.tif OUT.tif`"
        ));
    }
    let u = unit.trim().trim_end_matches('.').to_ascii_lowercase();
    let feet = match u.as_str() {
        "" | "m" | "metre" | "metres" | "meter" | "meters" => return Ok(None),
        "ft" | "foot" | "feet" | "international foot" | "international feet" => Some(FOOT_M),
        "us-ft" | "ftus" | "us ft" | "usft" | "us-foot" | "us survey foot" | "us survey feet"
        | "us_survey_foot" | "us_survey_feet" | "survey foot" => Some(US_SURVEY_FOOT_M),
        _ => None,
    };
    match feet {
        Some(f) => Err(format!(
            "{what} declares its heights in feet (band unit type `{unit}`), and landing-sites works in metres: convert them first, e.g. `gdal_calc.py -A IN.tif --calc=\"A*{f}\" --type=Float32 --outfile=OUT.tif` (then the unit type is unset: metres)"
        )),
        None => Ok(Some(format!(
            "{what} declares the unit type `{unit}`, which landing-sites does not know: its heights are taken as metres"
        ))),
    }
}

/// Refuses a band that GDAL says is a colour channel (`colour`: GDAL's name of its colour
/// interpretation — `Red`, `Palette`, `Alpha`, …) for `what`: an orthophoto or a classified
/// map given as a model. Heights are `Undefined` or `Gray`.
pub fn height_band(what: &str, colour: &str) -> Result<(), String> {
    match colour {
        "" | "Undefined" | "Gray" => Ok(()),
        c => Err(format!(
            "{what} is an image, not heights: its band 1 is a colour channel ({c}, GDAL's colour interpretation) — give an elevation raster"
        )),
    }
}

/// The international foot, in metres.
pub const FOOT_M: f64 = 0.3048;
/// The US survey foot (1200/3937 m), in metres.
pub const US_SURVEY_FOOT_M: f64 = 1200.0 / 3937.0;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::tile::Checks;

    #[test]
    fn colour_channels_are_not_heights() {
        for c in ["", "Undefined", "Gray"] {
            assert_eq!(height_band("x", c), Ok(()));
        }
        for c in [
            "Red", "Green", "Blue", "Alpha", "Palette", "Hue", "Cyan", "YCbCr_Y",
        ] {
            let e = height_band("the DSM rgb.tif", c).unwrap_err();
            assert!(e.contains("rgb.tif is an image") && e.contains(c), "{e}");
        }
    }

    #[test]
    fn heights_in_metres_pass_scaled_or_in_feet_are_refused() {
        for unit in ["", "m", "metre", " Metres ", "meter", "METERS"] {
            assert_eq!(height_values("x", None, None, unit), Ok(None), "{unit:?}");
            assert_eq!(height_values("x", Some(1.0), Some(0.0), unit), Ok(None));
        }
        for (scale, offset) in [
            (Some(0.01), None),
            (None, Some(-100.0)),
            (Some(2.0), Some(1.0)),
        ] {
            let e = height_values("DSM a.tif", scale, offset, "m").unwrap_err();
            assert!(
                e.contains("a.tif stores its heights scaled") && e.contains("-unscale"),
                "{e}"
            );
        }
        for (unit, factor) in [
            ("ft", "0.3048"),
            ("Feet", "0.3048"),
            ("US survey foot", "0.3048006"),
        ] {
            let e = height_values("DTM b.tif", None, None, unit).unwrap_err();
            assert!(e.contains("in feet") && e.contains(factor), "{unit}: {e}");
        }
        let w = height_values("DSM c.tif", None, None, "elevation").unwrap();
        assert!(w.is_some_and(|w| w.contains("`elevation`") && w.contains("taken as metres")));
    }

    #[test]
    fn identical_rule() {
        let c = |equal, valid_both| Checks {
            equal,
            valid_both,
            ..Checks::default()
        };
        assert!(identical_models(&c(0, 0)).is_none(), "nothing valid");
        assert!(
            identical_models(&c(498, 1000)).is_none(),
            "half: bare ground"
        );
        assert!(identical_models(&c(990, 1000)).is_none(), "at the limit");
        let m = identical_models(&c(991, 1000)).expect("past the limit");
        assert!(
            m.contains("99.1 %") && m.contains("one surface given twice"),
            "{m}"
        );
        assert!(identical_models(&c(1000, 1000)).is_some());
    }
}
