//! VRT mosaics of plain GeoTIFFs read without GDAL's VRT driver: the VRT's sources become
//! rectangles painted in order from directly read blocks (`tiff`), with the VRT's own rules.
//!
//! National coverage arrives as thousands of tiles behind one VRT; through `RasterIO` every
//! window then goes through the VRT driver and every source's GDAL dataset and block cache
//! (measured: 35 % slower per pixel than one file, and more memory). Here all sources of one
//! reader share one block cache, so memory does not depend on the number of files.
//!
//! The rules reproduced, from GDAL's VRT driver: the band starts as its nodata value (0 without
//! one); sources paint in file order; a `SimpleSource` copies every value; a `ComplexSource`
//! with `<NODATA>` leaves the pixels equal to it unpainted. Nested VRTs are flattened into the
//! outer one when that is exact (see [`flatten`]). Anything else — resampling, scaling, LUTs,
//! masks, other drivers or types — is not taken, and GDAL's `RasterIO` reads the whole mosaic;
//! `tests/direct_read.rs` checks the two agree bit for bit.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use gdal::Dataset;

use crate::algo::grid::Rect;
use crate::algo::sample::Sample;
use crate::error::Result;
use crate::io::blocks::BlockCache;
use crate::io::fingerprint::Fingerprint;
use crate::io::tiff::{KeptLayout, TiffBlocks, Values};

/// How deep VRTs may nest before the mosaic is left to GDAL.
const MAX_DEPTH: usize = 8;

/// At most this many painted pieces in a directly read mosaic (a national mosaic of 10⁵ tiles
/// is 10⁵ pieces; see `flatten`).
const MAX_PIECES: usize = 1 << 20;

/// A rectangle in integer pixel coordinates that may start left of or above the origin.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct IRect {
    x: i64,
    y: i64,
    w: i64,
    h: i64,
}

impl IRect {
    fn intersect(self, o: IRect) -> Option<IRect> {
        let (x0, y0) = (self.x.max(o.x), self.y.max(o.y));
        let (x1, y1) = (
            (self.x + self.w).min(o.x + o.w),
            (self.y + self.h).min(o.y + o.h),
        );
        (x1 > x0 && y1 > y0).then_some(IRect {
            x: x0,
            y: y0,
            w: x1 - x0,
            h: y1 - y0,
        })
    }
    fn shift(self, dx: i64, dy: i64) -> IRect {
        IRect {
            x: self.x + dx,
            y: self.y + dy,
            ..self
        }
    }
}

/// What one painted rectangle holds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Paint {
    /// A VRT's background value.
    Constant(f32),
    /// File `file`; mosaic pixel `(x, y)` is its pixel `(x + dx, y + dy)`.
    File { file: usize, dx: i64, dy: i64 },
}

/// One rectangle of the mosaic, painted unless its value is one of `skip` (`<NODATA>`s).
#[derive(Debug, Clone, PartialEq)]
struct Piece {
    rect: IRect,
    paint: Paint,
    skip: Vec<f32>,
}

#[inline]
fn skipped(v: f32, skip: &[f32]) -> bool {
    skip.iter().any(|&s| {
        if s.is_nan() {
            v.is_nan()
        } else {
            !v.is_nan() && are_real_equal(v, s)
        }
    })
}

/// GDAL's `ARE_REAL_EQUAL` (gdal_priv.h), the test its VRT sources make against `<NODATA>`:
/// equal, or closer than two float epsilons of their sum, so a `<NODATA>` written with a few
/// digits (−9999.002 for −9999) still matches.
pub(crate) fn are_real_equal(a: f32, b: f32) -> bool {
    a == b || (a - b).abs() < f32::EPSILON * (a + b).abs() * 2.0
}

/// Side of the squares pieces are indexed by, so a window looks at the pieces near it only
/// (a national mosaic has ~10⁵ files).
const BUCKET_PX: i64 = 2048;

/// What a mosaic paints, worked out once (it opens every file) and cloned for each reader.
#[derive(Clone)]
pub struct MosaicPlan {
    pieces: Vec<Piece>,
    files: Vec<TiffBlocks>,
    /// Indices of the pieces meeting each `BUCKET_PX` square, in paint order.
    buckets: HashMap<(i64, i64), Vec<u32>>,
}

impl MosaicPlan {
    /// The plan of the mosaic `ds` (a VRT at `path`), or `None` when it uses anything this
    /// reader does not reproduce exactly.
    pub fn open(ds: &Dataset, path: &Path) -> Result<Option<MosaicPlan>> {
        Ok(Self::open_with(ds, path, None)?.0)
    }

    /// [`MosaicPlan::open`], describing the files `layouts` knows unchanged from there instead
    /// of opening them, and giving `layouts` back with what this plan found of each file.
    pub fn open_with(
        ds: &Dataset,
        path: &Path,
        layouts: Option<Layouts>,
    ) -> Result<(Option<MosaicPlan>, Option<Layouts>)> {
        let mut files = Files {
            layouts,
            ..Files::default()
        };
        let plan = Self::flattened(ds, path, &mut files)?;
        Ok((plan, files.layouts.take()))
    }

    /// Where the plan paints each file: the smallest window `[x0, y0, x1, y1)` of the mosaic
    /// holding every piece of it, by the file's path as the VRT names it. A file no piece
    /// shows is not listed.
    pub fn placements(&self) -> Vec<(PathBuf, [i64; 4])> {
        let mut boxes: Vec<Option<[i64; 4]>> = vec![None; self.files.len()];
        for p in &self.pieces {
            if let Paint::File { file, .. } = p.paint {
                let r = p.rect;
                let b = boxes[file].get_or_insert([r.x, r.y, r.x + r.w, r.y + r.h]);
                *b = [
                    b[0].min(r.x),
                    b[1].min(r.y),
                    b[2].max(r.x + r.w),
                    b[3].max(r.y + r.h),
                ];
            }
        }
        self.files
            .iter()
            .zip(boxes)
            .filter_map(|(f, b)| Some((PathBuf::from(f.path()), b?)))
            .collect()
    }

    fn flattened(ds: &Dataset, path: &Path, files: &mut Files) -> Result<Option<MosaicPlan>> {
        let Some(vrt) = Vrt::of(ds, path) else {
            return Ok(None);
        };
        let whole = IRect {
            x: 0,
            y: 0,
            w: vrt.width,
            h: vrt.height,
        };
        let mut pieces = vec![];
        if !flatten(&vrt, whole, 0, 0, &[], 0, files, &mut pieces)? {
            return Ok(None);
        }
        let mut buckets: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, p) in pieces.iter().enumerate() {
            for key in bucket_keys(p.rect) {
                buckets.entry(key).or_default().push(i as u32);
            }
        }
        Ok(Some(MosaicPlan {
            pieces,
            files: std::mem::take(&mut files.readers),
            buckets,
        }))
    }
}

/// The index squares a rectangle meets.
fn bucket_keys(r: IRect) -> impl Iterator<Item = (i64, i64)> {
    let (x0, x1) = (
        r.x.div_euclid(BUCKET_PX),
        (r.x + r.w - 1).div_euclid(BUCKET_PX),
    );
    let (y0, y1) = (
        r.y.div_euclid(BUCKET_PX),
        (r.y + r.h - 1).div_euclid(BUCKET_PX),
    );
    (y0..=y1).flat_map(move |y| (x0..=x1).map(move |x| (x, y)))
}

/// A VRT mosaic as painted pieces over one block cache (one per reader).
pub struct Mosaic {
    pieces: Vec<Piece>,
    buckets: HashMap<(i64, i64), Vec<u32>>,
    cache: BlockCache<TiffBlocks>,
    /// Pieces meeting the current window, in paint order (reused).
    near: Vec<u32>,
}

impl Mosaic {
    pub fn new(plan: MosaicPlan, cache_bytes: usize) -> Mosaic {
        Mosaic {
            pieces: plan.pieces,
            buckets: plan.buckets,
            cache: BlockCache::new(plan.files, cache_bytes),
            near: Vec::new(),
        }
    }

    /// Files the mosaic reads.
    pub fn files(&self) -> usize {
        self.cache.sources()
    }

    /// Paints `rect` of the mosaic into `buf` at `(ox, oy)` of rows `stride` apart.
    /// Values are the mosaic's own (its nodata is not turned into NaN here).
    pub fn read_into<T: Sample>(
        &mut self,
        rect: Rect,
        buf: &mut [T],
        stride: usize,
        ox: usize,
        oy: usize,
    ) -> Result<()> {
        let want = IRect {
            x: rect.x as i64,
            y: rect.y as i64,
            w: rect.w as i64,
            h: rect.h as i64,
        };
        self.near.clear();
        for key in bucket_keys(want) {
            if let Some(b) = self.buckets.get(&key) {
                self.near.extend_from_slice(b);
            }
        }
        self.near.sort_unstable();
        self.near.dedup();
        for &i in &self.near {
            let piece = &self.pieces[i as usize];
            let Some(r) = piece.rect.intersect(want) else {
                continue;
            };
            // Where `r` starts in the buffer.
            let (bx, by) = (ox + (r.x - want.x) as usize, oy + (r.y - want.y) as usize);
            match piece.paint {
                Paint::Constant(c) => {
                    if skipped(c, &piece.skip) {
                        continue;
                    }
                    for y in 0..r.h as usize {
                        let at = (by + y) * stride + bx;
                        buf[at..at + r.w as usize].fill(T::from_f32(c));
                    }
                }
                Paint::File { file, dx, dy } => {
                    let src = Rect {
                        x: (r.x + dx) as usize,
                        y: (r.y + dy) as usize,
                        w: r.w as usize,
                        h: r.h as usize,
                    };
                    let skip = &piece.skip;
                    self.cache.read_with(file, src, |y, x, values| {
                        let at = (by + y) * stride + bx + x;
                        let out = &mut buf[at..at + values.len()];
                        if skip.is_empty() {
                            for (d, &v) in out.iter_mut().zip(values) {
                                *d = T::from_f32(v);
                            }
                        } else {
                            for (d, &v) in out.iter_mut().zip(values) {
                                if !skipped(v, skip) {
                                    *d = T::from_f32(v);
                                }
                            }
                        }
                    })?;
                }
            }
        }
        Ok(())
    }
}

/// The files of a mosaic, each opened once for direct reads, and every source seen while
/// flattening, opened and described once however often nested VRTs refer to it.
#[derive(Default)]
struct Files {
    index: HashMap<PathBuf, usize>,
    readers: Vec<TiffBlocks>,
    seen: HashMap<PathBuf, std::rc::Rc<Seen>>,
    layouts: Option<Layouts>,
}

/// The layouts of a mosaic's plain GeoTIFFs, kept between runs in the `--state` folder: a file
/// whose fingerprint is the one its layout was read under is described from here, without GDAL
/// opening it (about 0.5 ms a file: 0.9 s of a rerun of 900 files a model).
#[derive(Debug, Default)]
pub struct Layouts {
    /// From the last run: each file's fingerprint then, and its layout.
    known: HashMap<PathBuf, (Fingerprint, KeptLayout)>,
    /// This run's fingerprints of the mosaic's files (taken before anything was read).
    now: HashMap<PathBuf, Fingerprint>,
    /// Whether a file missing from `now` is fingerprinted when the plan first meets it, before
    /// anything is read of it (a VRT given as such: its files are known only from it).
    lazy: bool,
    /// What this run's plan holds of each file, for the next run.
    pub found: Vec<(PathBuf, Fingerprint, KeptLayout)>,
    /// How many files were described from `known`.
    pub reused: usize,
}

impl Layouts {
    /// `known` from the last run (empty: learn only), `now` this run's fingerprints.
    pub fn new(
        known: Vec<(PathBuf, Fingerprint, KeptLayout)>,
        now: &[(PathBuf, Fingerprint)],
    ) -> Layouts {
        Layouts {
            known: known.into_iter().map(|(p, f, l)| (p, (f, l))).collect(),
            now: now.iter().cloned().collect(),
            lazy: false,
            found: Vec::new(),
            reused: 0,
        }
    }

    /// [`Layouts::new`] for files not listed before the plan: each is fingerprinted when the
    /// plan first meets it.
    pub fn fingerprinting(known: Vec<(PathBuf, Fingerprint, KeptLayout)>) -> Layouts {
        Layouts {
            lazy: true,
            ..Layouts::new(known, &[])
        }
    }

    /// The reader of `path` from its kept layout, when its fingerprint has not moved.
    fn unchanged(&mut self, path: &Path) -> Option<TiffBlocks> {
        if self.lazy && !self.now.contains_key(path) {
            let print = Fingerprint::of(path).ok()?;
            self.now.insert(path.to_path_buf(), print);
        }
        let now = self.now.get(path)?;
        let (_, layout) = self.known.get(path).filter(|(then, _)| then == now)?;
        let reader = TiffBlocks::from_kept(path, layout)?;
        self.found.push((path.to_path_buf(), *now, layout.clone()));
        self.reused += 1;
        Some(reader)
    }

    /// Records what was read of `path` now (under the fingerprint taken before).
    fn read(&mut self, path: &Path, reader: &TiffBlocks) {
        if let Some(now) = self.now.get(path) {
            self.found.push((path.to_path_buf(), *now, reader.kept()));
        }
    }
}

/// What flattening needs of one source file.
struct Seen {
    size: (usize, usize),
    /// Its description when it is itself a plain VRT.
    vrt: Option<Vrt>,
    /// Its direct reader's index when it is a plain GeoTIFF.
    file: Option<usize>,
}

impl Files {
    /// The source at `path`, opened the first time only; `None` when GDAL cannot open it.
    fn seen(&mut self, path: &Path) -> Result<Option<std::rc::Rc<Seen>>> {
        if let Some(s) = self.seen.get(path) {
            return Ok(Some(s.clone()));
        }
        if let Some(reader) = self.layouts.as_mut().and_then(|l| l.unchanged(path)) {
            let s = std::rc::Rc::new(Seen {
                size: reader.size(),
                vrt: None,
                file: Some(self.readers.len()),
            });
            self.readers.push(reader);
            self.index
                .insert(path.to_path_buf(), self.readers.len() - 1);
            self.seen.insert(path.to_path_buf(), s.clone());
            return Ok(Some(s));
        }
        let Ok(ds) = Dataset::open(path) else {
            return Ok(None);
        };
        let vrt = Vrt::of(&ds, path);
        let file = match vrt {
            Some(_) => None,
            None => self.get(path, &ds)?,
        };
        let s = std::rc::Rc::new(Seen {
            size: ds.raster_size(),
            vrt,
            file,
        });
        self.seen.insert(path.to_path_buf(), s.clone());
        Ok(Some(s))
    }

    /// The index of the plain GeoTIFF at `path`, or `None` when it is not one.
    fn get(&mut self, path: &Path, ds: &Dataset) -> Result<Option<usize>> {
        if let Some(&i) = self.index.get(path) {
            return Ok(Some(i));
        }
        let Some(t) = TiffBlocks::open(ds, path, Values::Raw, false)? else {
            return Ok(None);
        };
        if let Some(l) = self.layouts.as_mut() {
            l.read(path, &t);
        }
        self.readers.push(t);
        self.index
            .insert(path.to_path_buf(), self.readers.len() - 1);
        Ok(Some(self.readers.len() - 1))
    }
}

/// The folder GDAL names a VRT's relative sources from: the real one of the file, a symlink
/// followed to its target (GDAL's VRT driver does; the link's own folder would name other
/// files), else its folder as named.
pub fn vrt_folder(path: &Path) -> PathBuf {
    let real = std::fs::canonicalize(path).ok();
    let named = || path.parent().map(Path::to_path_buf).unwrap_or_default();
    real.and_then(|r| r.parent().map(Path::to_path_buf))
        .unwrap_or_else(named)
}

/// One source element of a VRT band, as far as this reader understands it.
#[derive(Debug)]
struct Source {
    path: PathBuf,
    src: IRect,
    dst: IRect,
    nodata: Option<f32>,
}

/// The parts of a VRT that say how its band 1 is painted.
#[derive(Debug)]
struct Vrt {
    width: i64,
    height: i64,
    /// The background: the band's nodata value, or 0.
    init: f32,
    sources: Vec<Source>,
}

impl Vrt {
    /// Reads the VRT's description from GDAL (`xml:VRT`), or `None` when it is not a plain
    /// mosaic of unscaled, unresampled sources on band 1 of a Float32 VRT.
    fn of(ds: &Dataset, path: &Path) -> Option<Vrt> {
        if ds.driver().short_name() != "VRT" {
            return None;
        }
        let band = ds.rasterband(1).ok()?;
        if band.band_type() != gdal::raster::GdalDataType::Float32 {
            return None;
        }
        let xml = vrt_xml(ds)?;
        let root = if xml.name == "VRTDataset" {
            xml
        } else {
            xml.children.into_iter().find(|c| c.name == "VRTDataset")?
        };
        let band_el = root
            .children
            .iter()
            .find(|c| c.name == "VRTRasterBand" && c.attr("band").unwrap_or("1") == "1")?;
        if band_el.attr("subClass").is_some() {
            return None; // derived or warped bands
        }
        let base = vrt_folder(path);
        let mut sources = vec![];
        for el in &band_el.children {
            match el.name.as_str() {
                "SimpleSource" | "ComplexSource" => {
                    sources.push(Source::of(el, &base, el.name == "ComplexSource")?)
                }
                // Band properties that do not change values read as Float64.
                "NoDataValue" | "ColorInterp" | "Description" | "Metadata" | "Histograms"
                | "Overview" | "CategoryNames" | "ColorTable" | "UnitType" => {}
                _ => return None,
            }
        }
        let (w, h) = ds.raster_size();
        Some(Vrt {
            width: w as i64,
            height: h as i64,
            init: band.no_data_value().map_or(0.0, |v| v as f32),
            sources,
        })
    }
}

impl Source {
    fn of(el: &Xml, base: &Path, complex: bool) -> Option<Source> {
        let mut path = None;
        let (mut src, mut dst, mut nodata) = (None, None, None);
        for c in &el.children {
            match c.name.as_str() {
                "SourceFilename" => {
                    let p = PathBuf::from(c.text.trim());
                    path = Some(match c.attr("relativeToVRT") {
                        Some("1") => base.join(p),
                        _ => p,
                    });
                }
                "SourceBand" if c.text.trim() != "1" => return None,
                "SourceBand" | "SourceProperties" => {}
                "SrcRect" => src = Some(c.rect()?),
                "DstRect" => dst = Some(c.rect()?),
                "NODATA" if complex => nodata = Some(c.text.trim().parse::<f64>().ok()? as f32),
                // Scaling, LUTs, masks, colour components, open options…: not reproduced.
                _ => return None,
            }
        }
        let (src, dst) = (src?, dst?);
        (src.w == dst.w && src.h == dst.h).then_some(Source {
            path: path?,
            src,
            dst,
            nodata,
        })
    }
}

/// Appends the pieces that paint `vrt` into the mosaic: its pixel `(x, y)` is mosaic pixel
/// `(x + ox, y + oy)`, only its part `clip` (its own coordinates) shows, and `outer_skip` are
/// the `<NODATA>`s of the sources that reference it. Returns false when that cannot be done
/// exactly.
///
/// A nested VRT's composite `u` is copied by the outer source unless `u` is an outer
/// `<NODATA>`. Painting the nested pieces in its place gives the same pixels when the outer
/// source has no `<NODATA>`, or when the nested background is one of them and the nested
/// sources do not overlap (then each pixel has one candidate value, and skipping it at either
/// level leaves what was under it).
#[allow(clippy::too_many_arguments)]
fn flatten(
    vrt: &Vrt,
    clip: IRect,
    ox: i64,
    oy: i64,
    outer_skip: &[f32],
    depth: usize,
    files: &mut Files,
    pieces: &mut Vec<Piece>,
) -> Result<bool> {
    if depth > MAX_DEPTH {
        return Ok(false);
    }
    if !outer_skip.is_empty() {
        let overlap = vrt.sources.iter().enumerate().any(|(i, a)| {
            vrt.sources[i + 1..]
                .iter()
                .any(|b| a.dst.intersect(b.dst).is_some())
        });
        if overlap || !skipped(vrt.init, outer_skip) {
            return Ok(false);
        }
    }
    pieces.push(Piece {
        rect: clip.shift(ox, oy),
        paint: Paint::Constant(vrt.init),
        skip: outer_skip.to_vec(),
    });
    for s in &vrt.sources {
        // A mosaic that paints more pieces than this is read by GDAL, which evaluates it
        // lazily (nested VRTs can describe exponentially many pieces in a few kilobytes).
        if pieces.len() > MAX_PIECES {
            return Ok(false);
        }
        let Some(seen) = files.seen(&s.path)? else {
            return Ok(false);
        };
        let (sw, sh) = seen.size;
        // Source pixel = VRT pixel + (dx, dy); only pixels inside the source raster paint.
        let (dx, dy) = (s.src.x - s.dst.x, s.src.y - s.dst.y);
        let inside = IRect {
            x: 0,
            y: 0,
            w: sw as i64,
            h: sh as i64,
        }
        .shift(-dx, -dy);
        let Some(rect) = s.dst.intersect(clip).and_then(|r| r.intersect(inside)) else {
            continue;
        };
        let mut skip = outer_skip.to_vec();
        skip.extend(s.nodata);
        if let Some(inner) = &seen.vrt {
            // The nested VRT shows its part `rect` shifted into its own coordinates.
            let ok = flatten(
                inner,
                rect.shift(dx, dy),
                ox - dx,
                oy - dy,
                &skip,
                depth + 1,
                files,
                pieces,
            )?;
            if !ok {
                return Ok(false);
            }
            continue;
        }
        let Some(file) = seen.file else {
            return Ok(false);
        };
        pieces.push(Piece {
            rect: rect.shift(ox, oy),
            paint: Paint::File {
                file,
                dx: dx - ox,
                dy: dy - oy,
            },
            skip,
        });
    }
    Ok(true)
}

/// An XML element: name, attributes, text and child elements.
#[derive(Debug, Default)]
struct Xml {
    name: String,
    attrs: Vec<(String, String)>,
    text: String,
    children: Vec<Xml>,
}

impl Xml {
    fn attr(&self, key: &str) -> Option<&str> {
        self.attrs
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
    /// `xOff yOff xSize ySize` as whole pixels, or `None` if any is fractional.
    fn rect(&self) -> Option<IRect> {
        let v = |k: &str| -> Option<i64> {
            let f: f64 = self.attr(k)?.parse().ok()?;
            (f.fract() == 0.0).then_some(f as i64)
        };
        Some(IRect {
            x: v("xOff")?,
            y: v("yOff")?,
            w: v("xSize")?,
            h: v("ySize")?,
        })
    }
}

/// The VRT's own description as GDAL serialises it (its `xml:VRT` metadata), parsed.
fn vrt_xml(ds: &Dataset) -> Option<Xml> {
    use gdal::Metadata;
    let text = ds.metadata_domain("xml:VRT")?.into_iter().next()?;
    let doc = roxmltree::Document::parse(&text).ok()?;
    let root = doc.root_element();
    (root.tag_name().name() == "VRTDataset").then(|| to_xml(root))
}

/// One element with its attributes, its own text and its child elements.
fn to_xml(node: roxmltree::Node<'_, '_>) -> Xml {
    Xml {
        name: node.tag_name().name().to_string(),
        attrs: node
            .attributes()
            .map(|a| (a.name().to_string(), a.value().to_string()))
            .collect(),
        text: node
            .children()
            .filter(|c| c.is_text())
            .filter_map(|c| c.text())
            .collect(),
        children: node
            .children()
            .filter(|c| c.is_element())
            .map(to_xml)
            .collect(),
    }
}
