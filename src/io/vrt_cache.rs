//! A folder mosaic's VRT kept in the `--state` folder between runs, so a nightly rerun does not
//! rebuild it from every file.
//!
//! GDAL's VRT builder reads each file's CRS through PROJ: ≈ 1.5 ms a file after PROJ's start,
//! 0.13 s of each model's side of a 36-file rerun (`-v` timestamps), where one file changed.
//! What it writes depends only on the list of files, its options (none) and its version, and
//! on what it reads of each file; so the VRT kept from the last run is the VRT it would build
//! again when the list and the version are the same and every file either is unchanged
//! ([`Fingerprint`]: size, times, inode) or, rebuilt alone onto the mosaic's grid (`-te`,
//! `-tr`), gives the very elements the kept VRT holds for it: the CRS and geotransform, each
//! band's header, and the file's source element in each band (its size, type, blocks, windows
//! and nodata). Anything else — a file added or removed, a changed file placed, typed or
//! referenced otherwise, a VRT the builder left a file out of, another GDAL — is built again.
//! A mismatch only costs the build; the kept VRT is never patched.
//!
//! A changed file whose directories say what they said when its part was written (the same
//! [`header::digest`], taken before that build, block tables aside) and that has still no
//! sidecar gives that part again without the one-file build: GDAL reads nothing else of it to
//! write its part (new pixels in a file rewritten alike are what a nightly change is).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use roxmltree::{Document, Node};

use crate::io::fingerprint::Fingerprint;
use crate::io::header;
use crate::io::tiff::KeptLayout;

/// What is kept of one model's mosaic.
#[derive(serde::Serialize, serde::Deserialize)]
struct Kept {
    /// GDAL's version: another builder may write another VRT.
    gdal: String,
    /// The files in mosaic order (as given to the builder) with their fingerprints.
    files: Vec<(PathBuf, Fingerprint)>,
    /// Each file's [`header::digest`] when its part of `vrt` was written and it had no
    /// sidecar (else `None`: the file is checked by a build when it changes).
    #[serde(default)]
    headers: Vec<Option<u64>>,
    /// Every name beside the files that GDAL could read with one of them (`.aux.xml`, world
    /// files, masks, …: [`header::sidecars`]) with its fingerprint: one added, removed or
    /// changed since says GDAL may read an unchanged file otherwise, and the VRT is built again.
    #[serde(default)]
    sidecars: Vec<(PathBuf, Fingerprint)>,
    /// The VRT the builder wrote for them.
    vrt: String,
    /// XXH3 of the five above: a damaged file (a flipped byte inside the VRT's text still
    /// parses) is built again, never used.
    check: u64,
}

impl Kept {
    fn sum(gdal: &str, files: &[(PathBuf, Fingerprint)], seen: &Seen, vrt: &str) -> u64 {
        let bytes = serde_json::to_vec(&(gdal, files, &seen.headers, &seen.sidecars, vrt))
            .expect("serialises");
        crate::algo::tile::checksum(&bytes)
    }
}

/// At most this share of a mosaic's files is checked one by one; with more changed, one build
/// of the whole mosaic costs about as much.
const MAX_CHANGED_SHARE: usize = 4;

/// Whether `dir` keeps a VRT for both models (whether it is still valid is only known when it
/// is checked against the files).
pub fn kept_for_both(dir: &Path) -> bool {
    ["DSM", "DTM"].iter().all(|r| kept_path(dir, r).is_file())
}

fn kept_path(dir: &Path, role: &str) -> PathBuf {
    dir.join(format!("mosaic-{}.json", role.to_ascii_lowercase()))
}

fn gdal_version() -> String {
    gdal::version::version_info("RELEASE_NAME")
}

/// The fingerprints of `files` (the builder's input names), or `None` when one cannot be had.
pub(crate) fn fingerprints(files: &[PathBuf]) -> Option<Vec<(PathBuf, Fingerprint)>> {
    files
        .iter()
        .map(|f| Fingerprint::of(f).ok().map(|p| (f.clone(), p)))
        .collect()
}

/// What is seen of the files besides their fingerprints: each one's [`header::digest`] when
/// it has no sidecar (`None` for the others: they are checked by a build when they change),
/// and the sidecars beside them with their fingerprints.
#[derive(Debug, PartialEq)]
pub(crate) struct Seen {
    headers: Vec<Option<u64>>,
    sidecars: Vec<(PathBuf, Fingerprint)>,
}

/// Files with their fingerprints.
pub(crate) type Prints = Vec<(PathBuf, Fingerprint)>;

/// The sidecars beside `files`, fingerprinted, and for each file whether it has none; `None`
/// when a folder cannot be listed or a sidecar fingerprinted.
fn sidecars(files: &[&Path]) -> Option<(Prints, Vec<bool>)> {
    let each = sidecars_of_each(files)?;
    let alone = each.iter().map(Vec::is_empty).collect();
    let mut all: Prints = each.into_iter().flatten().collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    all.dedup_by(|a, b| a.0 == b.0);
    Some((all, alone))
}

/// The sidecars beside each of `files` ([`header::sidecars`]) with their fingerprints; `None`
/// when a folder cannot be listed or a sidecar fingerprinted.
pub(crate) fn sidecars_of_each(files: &[&Path]) -> Option<Vec<Prints>> {
    let print = |p: PathBuf| Fingerprint::of(&p).ok().map(|f| (p, f));
    header::sidecars(files)?
        .into_iter()
        .map(|names| names.into_iter().map(print).collect())
        .collect()
}

/// Every sidecar beside `files` ([`header::sidecars`]), fingerprinted and sorted: what GDAL
/// may read with them besides the files; `None` when a folder cannot be listed.
pub(crate) fn sidecar_prints(files: &[&Path]) -> Option<Prints> {
    sidecars(files).map(|(prints, _)| prints)
}

/// [`Seen`] of `files`, taken before a build; `None` when a folder cannot be listed (then
/// nothing is kept).
pub(crate) fn seen(files: &[PathBuf]) -> Option<Seen> {
    let paths: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
    let (sidecars, alone) = sidecars(&paths)?;
    let headers = alone
        .into_iter()
        .zip(files)
        .map(|(alone, f)| alone.then(|| header::of_file(f)).flatten())
        .collect();
    Some(Seen { headers, sidecars })
}

/// `seen` (taken before a build) without the digests of files whose fingerprint moved since
/// `files` were taken: their part may have been written from what they became.
pub(crate) fn still(files: &[(PathBuf, Fingerprint)], mut seen: Seen) -> Seen {
    for ((f, print), h) in files.iter().zip(seen.headers.iter_mut()) {
        if Fingerprint::of(f).ok() != Some(*print) {
            *h = None;
        }
    }
    seen
}

/// Keeps `vrt_text`, built from `files` (fingerprinted before the build), in `dir`. Only a VRT
/// with every file in it and absolute source names is kept. Best effort: a state folder that
/// cannot take it only means the next run builds the VRT again.
pub(crate) fn keep(
    dir: &Path,
    role: &str,
    files: Vec<(PathBuf, Fingerprint)>,
    seen: Seen,
    vrt_text: &str,
) {
    let path = kept_path(dir, role);
    let _ = std::fs::remove_file(&path);
    let Ok(doc) = Document::parse(vrt_text) else {
        return;
    };
    let names: Vec<Node> = doc
        .descendants()
        .filter(|n| n.has_tag_name("SourceFilename"))
        .collect();
    // (A set: a national mosaic has 10⁵ files.)
    let named: std::collections::HashSet<&str> = names.iter().filter_map(|n| n.text()).collect();
    let complete = files
        .iter()
        .all(|(f, _)| f.to_str().is_some_and(|f| named.contains(f)));
    let absolute = names
        .iter()
        .all(|n| n.attribute("relativeToVRT") != Some("1"));
    if !complete || !absolute || seen.headers.len() != files.len() {
        return;
    }
    let gdal = gdal_version();
    let check = Kept::sum(&gdal, &files, &seen, vrt_text);
    let kept = Kept {
        gdal,
        files,
        headers: seen.headers,
        sidecars: seen.sidecars,
        vrt: vrt_text.to_string(),
        check,
    };
    let json = serde_json::to_vec(&kept).expect("serialises");
    let _ = crate::engine::atomic::write(&path, &json);
}

/// The layouts of a mosaic's files as a run's plan read them (`mosaic::Layouts`), kept in
/// the state folder for the next run: this build's and GDAL's versions, and a checksum (a
/// damaged file is not used: its files are opened again).
#[derive(serde::Serialize, serde::Deserialize)]
struct KeptLayouts {
    /// This build's version and [`LAYOUTS_FORMAT`].
    version: String,
    gdal: String,
    files: Vec<(PathBuf, Fingerprint, KeptLayout)>,
    /// For a VRT given as such, the sidecars beside its files ([`sidecar_prints`]) when the
    /// layouts were read (a folder mosaic's are vouched for by its kept VRT: empty).
    sidecars: Vec<(PathBuf, Fingerprint)>,
    check: u64,
}

/// Raised whenever what `TiffBlocks::open` finds of a file, or how, changes: layouts kept by
/// another reader are then not used.
const LAYOUTS_FORMAT: u32 = 2;

fn layouts_version() -> String {
    format!("{}/{LAYOUTS_FORMAT}", crate::VERSION)
}

fn layouts_path(dir: &Path, role: &str) -> PathBuf {
    dir.join(format!("layouts-{}.json", role.to_ascii_lowercase()))
}

/// Files' layouts with their fingerprints.
pub(crate) type FileLayouts = Vec<(PathBuf, Fingerprint, KeptLayout)>;

fn layouts_sum(
    version: &str,
    gdal: &str,
    files: &[(PathBuf, Fingerprint, KeptLayout)],
    sidecars: &[(PathBuf, Fingerprint)],
) -> u64 {
    let bytes = serde_json::to_vec(&(version, gdal, files, sidecars)).expect("serialises");
    crate::algo::tile::checksum(&bytes)
}

/// The layouts kept in `dir` for `role`'s mosaic and the sidecars kept with them (none when
/// missing, damaged or from another build or GDAL).
pub(crate) fn kept_layouts(dir: &Path, role: &str) -> (FileLayouts, Prints) {
    let Some(k) = std::fs::read(layouts_path(dir, role))
        .ok()
        .and_then(|b| serde_json::from_slice::<KeptLayouts>(&b).ok())
    else {
        return Default::default();
    };
    let fresh = k.version == layouts_version() && k.gdal == gdal_version();
    match fresh && k.check == layouts_sum(&k.version, &k.gdal, &k.files, &k.sidecars) {
        true => (k.files, k.sidecars),
        false => Default::default(),
    }
}

/// Keeps `files`' layouts in `dir` for the next run, with `sidecars` (best effort, as
/// [`keep`]).
pub(crate) fn keep_layouts(
    dir: &Path,
    role: &str,
    files: &[(PathBuf, Fingerprint, KeptLayout)],
    sidecars: &[(PathBuf, Fingerprint)],
) {
    let (version, gdal) = (layouts_version(), gdal_version());
    let check = layouts_sum(&version, &gdal, files, sidecars);
    let kept = KeptLayouts {
        version,
        gdal,
        files: files.to_vec(),
        sidecars: sidecars.to_vec(),
        check,
    };
    let json = serde_json::to_vec(&kept).expect("serialises");
    let _ = crate::engine::atomic::write(&layouts_path(dir, role), &json);
}

/// What [`reuse`] found: the kept VRT, how many changed files were checked and how many of
/// them by their directories alone, and the digests to keep with the files' new fingerprints.
pub(crate) struct Reused {
    pub vrt: String,
    pub checked: usize,
    pub by_headers: usize,
    pub seen: Seen,
}

/// The kept VRT of `files` when the builder would write it again (see the module's doc);
/// `build_one(file, options, vrt)` builds a one-file VRT (it is given a path in `work` to
/// build at).
pub(crate) fn reuse(
    dir: &Path,
    role: &str,
    files: &[(PathBuf, Fingerprint)],
    work: &Path,
    build_one: impl Fn(&Path, &[String], &Path) -> bool,
) -> Option<Reused> {
    let kept: Kept = serde_json::from_slice(&std::fs::read(kept_path(dir, role)).ok()?).ok()?;
    let kept_seen = Seen {
        headers: kept.headers,
        sidecars: kept.sidecars,
    };
    if kept.check != Kept::sum(&kept.gdal, &kept.files, &kept_seen, &kept.vrt) {
        return None;
    }
    let same_list =
        kept.files.len() == files.len() && kept.files.iter().zip(files).all(|(a, b)| a.0 == b.0);
    if kept.gdal != gdal_version() || !same_list || kept_seen.headers.len() != files.len() {
        return None;
    }
    // Taken before any build below: a digest kept is one of what the part was written from.
    let paths: Vec<&Path> = files.iter().map(|f| f.0.as_path()).collect();
    let (sidecars_now, alone) = sidecars(&paths)?;
    if sidecars_now != kept_seen.sidecars {
        return None;
    }
    let changed: Vec<usize> = (0..files.len())
        .filter(|&i| kept.files[i].1 != files[i].1)
        .collect();
    if changed.len() * MAX_CHANGED_SHARE > files.len() {
        return None;
    }
    let mut headers = kept_seen.headers.clone();
    let mut to_build = Vec::new();
    for &i in &changed {
        let digest = alone[i].then(|| header::of_file(paths[i])).flatten();
        if digest.is_none() || digest != kept_seen.headers[i] {
            to_build.push(i);
        }
        headers[i] = digest;
    }
    if !to_build.is_empty() {
        let mosaic = Document::parse(&kept.vrt).ok()?;
        let options = grid_options(mosaic.root_element())?;
        let sources = sources_by_file(&mosaic);
        let one = work.join(format!("{}-check.vrt", role.to_ascii_lowercase()));
        for &i in &to_build {
            let f = files[i].0.as_path();
            let built = build_one(f, &options, &one);
            let text = std::fs::read_to_string(&one).ok();
            let _ = std::fs::remove_file(&one);
            let alone = Document::parse(text.as_deref().filter(|_| built)?).ok()?;
            let mine = f
                .to_str()
                .and_then(|f| sources.get(f))
                .map_or(&[][..], Vec::as_slice);
            if !same_contribution(&mosaic, &alone, mine) {
                return None;
            }
        }
    }
    Some(Reused {
        vrt: kept.vrt,
        checked: changed.len(),
        by_headers: changed.len() - to_build.len(),
        seen: Seen {
            headers,
            sidecars: sidecars_now,
        },
    })
}

/// The builder's options that put one file on the mosaic's grid: `-te` and `-tr` from its
/// size and geotransform (north-up only).
fn grid_options(root: Node) -> Option<Vec<String>> {
    let size = |a: &str| root.attribute(a)?.parse::<f64>().ok();
    let (w, h) = (size("rasterXSize")?, size("rasterYSize")?);
    let gt: Vec<f64> = root
        .children()
        .find(|n| n.has_tag_name("GeoTransform"))?
        .text()?
        .split(',')
        .map(|v| v.trim().parse().ok())
        .collect::<Option<_>>()?;
    let [x0, dx, rx, y0, ry, dy] = gt[..] else {
        return None;
    };
    if rx != 0.0 || ry != 0.0 || dy >= 0.0 {
        return None;
    }
    // `{}` prints the shortest text that parses back to the same double.
    let te = [x0, y0 + h * dy, x0 + w * dx, y0];
    let mut o = vec!["-te".to_string()];
    o.extend(te.iter().map(|v| format!("{v}")));
    o.extend(["-tr".to_string(), format!("{dx}"), format!("{}", -dy)]);
    Some(o)
}

/// Each file's source elements in the mosaic, with the index of their band (a national
/// mosaic has 10⁵ files: looked up, not searched).
fn sources_by_file<'a, 'i>(
    mosaic: &'a Document<'i>,
) -> HashMap<&'a str, Vec<(usize, Node<'a, 'i>)>> {
    let mut by_file: HashMap<&str, Vec<(usize, Node)>> = HashMap::new();
    for (b, band) in elements(mosaic.root_element(), is_band)
        .into_iter()
        .enumerate()
    {
        for source in elements(band, is_source) {
            let name = source
                .children()
                .find(|c| c.has_tag_name("SourceFilename"))
                .and_then(|c| c.text());
            if let Some(name) = name {
                by_file.entry(name).or_default().push((b, source));
            }
        }
    }
    by_file
}

fn is_band(tag: &str) -> bool {
    tag == "VRTRasterBand"
}

fn is_source(tag: &str) -> bool {
    tag.ends_with("Source")
}

/// Whether `alone` (the builder's VRT of one file alone on the mosaic's grid) holds what the
/// kept `mosaic` holds of that file (`mine`: its source elements there, with their bands): the
/// same root attributes, the same dataset elements other than bands (CRS, geotransform, …), as
/// many bands with the same headers, and in each band `alone`'s one source the same text as
/// the file's one source in that band of `mosaic`.
fn same_contribution(mosaic: &Document, alone: &Document, mine: &[(usize, Node)]) -> bool {
    let (m, a) = (mosaic.root_element(), alone.root_element());
    let attrs = |n: Node| -> Vec<(String, String)> {
        n.attributes()
            .map(|x| (x.name().to_string(), x.value().to_string()))
            .collect()
    };
    let text = |d: &Document, n: Node| d.input_text()[n.range()].to_string();
    let others = |d: &Document, n: Node, skip: fn(&str) -> bool| -> Vec<String> {
        n.children()
            .filter(|c| c.is_element() && !skip(c.tag_name().name()))
            .map(|c| text(d, c))
            .collect()
    };
    let (mb, ab) = (elements(m, is_band), elements(a, is_band));
    if attrs(m) != attrs(a) || others(mosaic, m, is_band) != others(alone, a, is_band) {
        return false;
    }
    mb.len() == ab.len()
        && mb.iter().zip(&ab).enumerate().all(|(b, (&mband, &aband))| {
            let here: Vec<Node> = mine
                .iter()
                .filter(|(i, _)| *i == b)
                .map(|(_, n)| *n)
                .collect();
            let one = elements(aband, is_source);
            attrs(mband) == attrs(aband)
                && others(mosaic, mband, is_source) == others(alone, aband, is_source)
                && here.len() == 1
                && one.len() == 1
                && text(mosaic, here[0]) == text(alone, one[0])
        })
}

/// The child elements of `n` whose tag `keep` takes.
fn elements<'a, 'i>(n: Node<'a, 'i>, keep: fn(&str) -> bool) -> Vec<Node<'a, 'i>> {
    n.children()
        .filter(|c| c.is_element() && keep(c.tag_name().name()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(name: &str, x: u32) -> String {
        format!(
            "<ComplexSource>\n<SourceFilename relativeToVRT=\"0\">{name}</SourceFilename>\n<DstRect xOff=\"{x}\" yOff=\"0\" xSize=\"10\" ySize=\"10\" />\n</ComplexSource>"
        )
    }

    fn vrt(width: u32, sources: &[String]) -> String {
        format!(
            "<VRTDataset rasterXSize=\"{width}\" rasterYSize=\"10\">\n<SRS>X</SRS>\n<GeoTransform>100, 1, 0, 50, 0, -1</GeoTransform>\n<VRTRasterBand dataType=\"Float32\" band=\"1\">\n<NoDataValue>-9999</NoDataValue>\n{}\n</VRTRasterBand>\n</VRTDataset>",
            sources.join("\n")
        )
    }

    fn same(mosaic: &str, alone: &str, file: &str) -> bool {
        let (m, a) = (
            Document::parse(mosaic).unwrap(),
            Document::parse(alone).unwrap(),
        );
        let sources = sources_by_file(&m);
        let mine = sources.get(file).map_or(&[][..], Vec::as_slice);
        same_contribution(&m, &a, mine)
    }
    #[test]
    fn a_file_contributes_the_same_only_with_the_same_elements() {
        let m = vrt(20, &[source("/a.tif", 0), source("/b.tif", 10)]);
        assert!(same(&m, &vrt(20, &[source("/b.tif", 10)]), "/b.tif"));
        assert!(same(&m, &vrt(20, &[source("/a.tif", 0)]), "/a.tif"));
        // Elsewhere, another grid, another file, another nodata or CRS: not the same.
        assert!(!same(&m, &vrt(20, &[source("/b.tif", 11)]), "/b.tif"));
        assert!(!same(&m, &vrt(21, &[source("/b.tif", 10)]), "/b.tif"));
        assert!(!same(&m, &vrt(20, &[source("/c.tif", 10)]), "/c.tif"));
        let nodata = vrt(20, &[source("/b.tif", 10)]).replace("-9999", "0");
        assert!(!same(&m, &nodata, "/b.tif"));
        let crs = vrt(20, &[source("/b.tif", 10)]).replace("<SRS>X", "<SRS>Y");
        assert!(!same(&m, &crs, "/b.tif"));
        // A file left out of the mosaic, or in it twice, is not a contribution to compare.
        let twice = vrt(20, &[source("/b.tif", 10), source("/b.tif", 10)]);
        assert!(!same(&twice, &vrt(20, &[source("/b.tif", 10)]), "/b.tif"));
    }

    #[test]
    fn the_grid_options_span_the_mosaic() {
        let m = vrt(20, &[]);
        let doc = Document::parse(&m).unwrap();
        let o = grid_options(doc.root_element()).unwrap();
        assert_eq!(o, ["-te", "100", "40", "120", "50", "-tr", "1", "1"]);
        let rotated = m.replace("100, 1, 0, 50, 0, -1", "100, 1, 0.5, 50, 0, -1");
        let doc = Document::parse(&rotated).unwrap();
        assert_eq!(grid_options(doc.root_element()), None);
    }
}
