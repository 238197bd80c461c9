//! The first pass over one tile (SPEC steps 1–4, local part) and its serialisable result.
//!
//! A tile's first pass depends only on its own padded window, so tiles can run in any order, on
//! any thread (or, later, any machine); everything the rest of the run needs from a tile is in
//! [`FirstPass`], which round-trips through bytes for the on-disk scratch.

use thiserror::Error;

use crate::algo::grid::{TileId, Window};
use crate::algo::label::{label_counting, label_levels, perimeter, ByteMask, Labels, Perimeter};
use crate::algo::mask::{self, Cell};
use crate::algo::params::{CellSize, DsmGaps, Method, Order, Params};
use crate::algo::quadtree;
use crate::algo::sample::Sample;

/// A tile's padded DSM and DTM (core + 1-pixel ring), NaN for nodata and outside the raster.
#[derive(Debug, Clone)]
pub struct TileInput<T = f64> {
    pub id: TileId,
    pub window: Window,
    pub dsm: Vec<T>,
    pub dtm: Vec<T>,
    /// One flag per core pixel inside an exclusion layer (`--exclude`); empty without layers.
    pub excluded: Vec<bool>,
}

/// What the global stitch needs from a tile: its perimeter and the size of each seam label.
#[derive(Debug, Clone, PartialEq)]
pub struct Seams {
    pub id: TileId,
    pub perimeter: Perimeter,
    /// Pixel count of seam label `k` at index `k - 1`.
    pub sizes: Vec<u64>,
    /// Clear flat (landing-capable) pixels of seam label `k` at index `k - 1`.
    pub clear: Vec<u64>,
}

/// The whole first-pass result of a tile.
#[derive(Debug, Clone, PartialEq)]
pub struct FirstPass {
    pub seams: Seams,
    /// Core width and height.
    pub width: usize,
    pub height: usize,
    /// Components entirely inside the tile that are large and keep at least one clear pixel.
    pub interior_zones: u64,
    /// The per-pixel scratch: one [`Cell`] per core pixel, row-major.
    pub cells: Vec<Cell>,
    /// With the quadtree: each pixel's block mean (its merge level); empty otherwise.
    pub levels: Vec<f32>,
    /// What the input checks need from the tile (see `commands::detect`: swapped models).
    pub checks: Checks,
    /// When asked for ([`first_pass_with`]): per label, in the order of their first pixels,
    /// where it starts, its size, and the sum and maximum of the Horn slope (degrees) of its
    /// pixels, summed in row-major order — what the zones pass needs of the slope, so that it
    /// need neither decode the DSM again nor label the tile a second time. `None` when not
    /// computed.
    pub zone_slopes: Option<Vec<ZoneSlope>>,
}

/// One pass-1 component's slope statistics (see [`FirstPass::zone_slopes`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoneSlope {
    /// Its first pixel, as a row-major index into the tile's core.
    pub first: u32,
    pub pixels: u32,
    /// In fixed point (`zones::slope_fixed`).
    pub sum: i128,
    pub max: f64,
}

/// Per-tile counts behind the swapped-models check, kept with the scratch so a tile reused
/// from an earlier run still counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Checks {
    /// Pixels valid in both models whose DSM lies more than [`BELOW_DTM_M`] below the DTM.
    pub below_dtm: u64,
    /// Pixels valid in both models whose DSM lies more than the object height above the DTM.
    pub above_dtm: u64,
    /// Pixels valid in both models.
    pub valid_both: u64,
    /// Pixels valid in both models with the very same value in both (the identical-models
    /// check: the same surface given twice finds no object, and flat roofs become landing).
    pub equal: u64,
    /// Valid pixels of the DSM and of the DTM whose height lies outside [`PLAUSIBLE_M`] (a fill
    /// value the file does not declare as nodata, as −3.4·10³⁸: a block of it is flat, and
    /// below the DTM no object, so it would be landing ground).
    pub implausible: [u64; 2],
    /// Of those heights, the one farthest from zero, as `f64` bits (0, a plausible height,
    /// when there is none).
    pub farthest_bits: u64,
    /// Pixels valid in both models whose DSM lies more than [`mask::UNDERGROUND_M`] below the
    /// DTM: taken as DSM gaps.
    pub underground: u64,
}

/// The heights a DSM or DTM can hold, in metres: from below the Dead Sea's shore (−430 m) to
/// above Everest (8 849 m), with room for ellipsoidal heights and survey offsets.
pub const PLAUSIBLE_M: std::ops::RangeInclusive<f64> = -1000.0..=10000.0;

impl Checks {
    pub fn add(&mut self, o: &Checks) {
        self.below_dtm += o.below_dtm;
        self.above_dtm += o.above_dtm;
        self.valid_both += o.valid_both;
        self.equal += o.equal;
        self.implausible[0] += o.implausible[0];
        self.implausible[1] += o.implausible[1];
        self.note_implausible(f64::from_bits(o.farthest_bits));
        self.underground += o.underground;
    }

    /// The swapped-models rule: refused when more than [`SWAP_MAX_SHARE`] of the pixels valid
    /// in both models have the DSM more than [`BELOW_DTM_M`] below the DTM, or more than
    /// [`SWAP_MIN_SHARE`] do and they outnumber the pixels standing above the object height (on
    /// a correct pair objects stand above the ground; on a swapped pair they hang below it).
    /// Returns the finding, or `None` when the pair passes.
    pub fn swapped_models(&self) -> Option<String> {
        if !swapped(self.below_dtm, self.above_dtm, self.valid_both) {
            return None;
        }
        let share = |n: u64| 100.0 * n as f64 / self.valid_both as f64;
        Some(format!(
            "{:.1} % of the pixels valid in both models have the DSM more than {} m below the DTM (and {:.1} % stand above the object height): the DSM and the DTM look swapped — give the surface model (with buildings and trees) as --dsm and the bare ground as --dtm",
            share(self.below_dtm),
            BELOW_DTM_M,
            share(self.above_dtm)
        ))
    }

    /// Whether [`Checks::swapped_models`] refuses the pair whatever `unseen` more pixels hold,
    /// so that pass 1 can stop before reading them. The rule refuses less as pixels valid in
    /// both and pixels above the object height are added, and more as pixels below the DTM
    /// are, so the one completion to try is every unseen pixel valid in both and above.
    pub fn swapped_whatever_the_rest(&self, unseen: u64) -> bool {
        let (above, valid) = (self.above_dtm + unseen, self.valid_both + unseen);
        swapped(self.below_dtm, above, valid)
    }

    /// The implausible height farthest from zero (0 when there is none).
    pub fn farthest(&self) -> f64 {
        f64::from_bits(self.farthest_bits)
    }

    /// Heights no terrain has ([`PLAUSIBLE_M`]) in either model: the refusal's message, or
    /// `None` when every valid height is plausible. No `--accept` takes it (a block of an
    /// undeclared fill value is flat and no object: landing), so the engine refuses a run at
    /// the first tile that holds one (`engine::run`).
    pub fn implausible_heights(&self) -> Option<String> {
        let [dsm, dtm] = self.implausible;
        if dsm + dtm == 0 {
            return None;
        }
        let r = PLAUSIBLE_M;
        let v = self.farthest();
        // As the file most likely spells it: a Float32 fill value in its shortest form.
        let farthest = match v as f32 {
            f if f as f64 == v && v.abs() >= 1e6 => format!("{f:e}"),
            f if f as f64 == v => format!("{f}"),
            _ => format!("{v}"),
        };
        Some(format!(
            "{dsm} pixels of the DSM and {dtm} of the DTM hold heights outside {}…{} m (the farthest: {}): no terrain lies there — most often a fill value the file does not declare as nodata (declare it: `gdal_edit.py -a_nodata VALUE FILE`), or heights that are not metres",
            r.start(),
            r.end(),
            farthest
        ))
    }

    /// Keeps `v` as the farthest implausible height if it is farther than the one kept.
    fn note_implausible(&mut self, v: f64) {
        // NaN never comes here; ±∞ does, and wins.
        if v.abs() > self.farthest().abs() {
            self.farthest_bits = v.to_bits();
        }
    }
}

/// See [`Checks::swapped_models`].
pub const SWAP_MAX_SHARE: f64 = 0.10;
/// See [`Checks::swapped_models`].
pub const SWAP_MIN_SHARE: f64 = 0.01;

/// The swapped-models rule on counts (see [`Checks::swapped_models`]).
fn swapped(below: u64, above: u64, valid: u64) -> bool {
    if valid == 0 {
        return false;
    }
    let share = below as f64 / valid as f64;
    share > SWAP_MAX_SHARE || (share > SWAP_MIN_SHARE && below > above)
}

/// Labels the cells of a tile the way both passes must: same mask, same order, same numbers.
/// Also returns each label's clear flat pixels ([`Cell::is_clear_flat`]) at index `l - 1`.
pub fn label_cells(
    cells: &[Cell],
    levels: &[f32],
    w: usize,
    h: usize,
    params: &Params,
) -> (Labels, Perimeter, Vec<u32>, Vec<u64>) {
    let (labels, clear) = match params.method() {
        Method::Paper => {
            // The codes of `Cell`: Flat = 3, FlatObject = 4 (see `Cell::labelled`).
            let take = match params.order() {
                Order::Paper => ByteMask::Between(Cell::Flat as u8, Cell::FlatObject as u8),
                Order::Strict => ByteMask::Equal(Cell::Flat as u8),
            };
            let clear = ByteMask::Equal(Cell::Flat as u8);
            let conn = params.connectivity();
            label_counting(mask::cell_bytes(cells), take, Some(clear), w, h, conn)
        }
        Method::Quadtree(q) => {
            let mask: Vec<bool> = cells.iter().map(|&c| c == Cell::Flat).collect();
            let labels = label_levels(&mask, levels, q.merge_tolerance_m as f32, w, h);
            let mut clear = vec![0u64; labels.count()];
            for (&l, c) in labels.labels.iter().zip(cells) {
                if l != 0 && c.is_clear_flat() {
                    clear[l as usize - 1] += 1;
                }
            }
            (labels, clear)
        }
    };
    let (mut perim, seam_of) = perimeter(&labels);
    if !levels.is_empty() {
        perim.set_levels(levels, w, h);
    }
    (labels, perim, seam_of, clear)
}

/// Runs steps 1–4 on one tile. The DSM buffer is gap-filled in place; the caller may reuse
/// both buffers afterwards.
pub fn first_pass<T: Sample>(
    input: &mut TileInput<T>,
    params: &Params,
    cell: CellSize,
) -> FirstPass {
    first_pass_with(input, params, cell, false)
}

/// [`first_pass`], with each label's slope sum and maximum when `zone_slopes` (and the
/// labels are the zones' components: the paper's method in strict order).
pub fn first_pass_with<T: Sample>(
    input: &mut TileInput<T>,
    params: &Params,
    cell: CellSize,
    zone_slopes: bool,
) -> FirstPass {
    let (pw, ph) = input.window.padded_size();
    let (w, h) = (pw - 2, ph - 2);
    let checks = input_counts(input, params);
    mask::drop_underground(&mut input.dsm, &input.dtm);
    let gaps = match params.dsm_gaps() {
        DsmGaps::NoSurface => mask::dsm_gaps(&input.dsm, &input.dtm, pw, ph),
        DsmGaps::Ground => Vec::new(),
    };
    mask::fill_dsm_gaps(&mut input.dsm, &input.dtm);
    let strict_paper = params.method() == Method::Paper && params.order() == Order::Strict;
    let (mut cells, levels, degrees) = match params.method() {
        Method::Paper if zone_slopes && strict_paper => {
            let (cells, degrees) =
                mask::cells_and_slopes(&input.dsm, &input.dtm, pw, ph, cell, params);
            (cells, Vec::new(), Some(degrees))
        }
        Method::Paper => (
            mask::cells(&input.dsm, &input.dtm, pw, ph, cell, params),
            Vec::new(),
            None,
        ),
        Method::Quadtree(q) => {
            let (cells, levels) = quadtree::cells(&input.dsm, pw, ph, input.window.core(), &q);
            (cells, levels, None)
        }
    };
    mask::overlay(&mut cells, &gaps, &input.excluded, params);
    let (labels, perim, seam_of, clear) = label_cells(&cells, &levels, w, h, params);
    let zone_slopes = degrees.map(|d| label_slopes(&d, &labels));
    let n_seam = perim.count as usize;
    let mut seam_sizes = vec![0u64; n_seam];
    let mut seam_clear = vec![0u64; n_seam];
    let mut interior_zones = 0;
    for l in 1..=labels.count() {
        let (size, cl) = (labels.sizes[l - 1], clear[l - 1]);
        match seam_of[l] {
            0 => interior_zones += u64::from(cell.is_large(size, params) && cl > 0),
            k => {
                seam_sizes[k as usize - 1] = size;
                seam_clear[k as usize - 1] = cl;
            }
        }
    }
    FirstPass {
        seams: Seams {
            id: input.id,
            perimeter: perim,
            sizes: seam_sizes,
            clear: seam_clear,
        },
        width: w,
        height: h,
        interior_zones,
        cells,
        levels,
        checks,
        zone_slopes,
    }
}

/// Per label, its first pixel, size, and the sum (row-major order) and maximum of the Horn
/// slope in degrees of its pixels, from the slope of every core pixel
/// (`mask::cells_and_slopes`): the values and the order of `slope::slope_degrees` summed
/// pixel by pixel. Sorted by first pixel.
fn label_slopes(degrees: &[f64], labels: &Labels) -> Vec<ZoneSlope> {
    let mut out = vec![
        ZoneSlope {
            first: u32::MAX,
            pixels: 0,
            sum: 0,
            max: f64::NEG_INFINITY,
        };
        labels.count()
    ];
    for (i, (&l, &s)) in labels.labels.iter().zip(degrees).enumerate() {
        if l == 0 {
            continue;
        }
        // 0 + s = s and max(−∞, s) = s: the first pixel's value exactly, as a running sum
        // started from it would have (a labelled pixel's slope is a number).
        let z = &mut out[l as usize - 1];
        if z.pixels == 0 {
            z.first = i as u32;
        }
        z.pixels += 1;
        z.sum += crate::algo::zones::slope_fixed(s);
        z.max = z.max.max(s);
    }
    // Labels are numbered in the order of their first pixels already; sorting keeps the
    // lookup right if that ever changes.
    out.sort_by_key(|z| z.first);
    out
}

/// How far below the DTM a DSM pixel must lie to count as "under the ground" in [`Checks`].
pub const BELOW_DTM_M: f64 = 0.5;

/// The core's pixels valid in both models with DSM < DTM − [`BELOW_DTM_M`], with DSM − DTM >
/// the object height, valid in both, and with DSM = DTM, before any fill.
fn input_counts<T: Sample>(input: &TileInput<T>, params: &Params) -> Checks {
    let (pw, ph) = input.window.padded_size();
    let (mut below, mut valid, mut above, mut equal) = (0u64, 0u64, 0u64, 0u64);
    let mut c = Checks::default();
    let object = params.object_height_m();
    for y in 1..ph - 1 {
        let s = &input.dsm[y * pw + 1..][..pw - 2];
        let t = &input.dtm[y * pw + 1..][..pw - 2];
        for (s, t) in s.iter().zip(t) {
            let (s, t) = (s.to_f64(), t.to_f64());
            for (i, v) in [s, t].into_iter().enumerate() {
                // (NaN, not there, is neither in the range nor counted.)
                if !v.is_nan() && !PLAUSIBLE_M.contains(&v) {
                    c.implausible[i] += 1;
                    c.note_implausible(v);
                }
            }
            if s.is_nan() || t.is_nan() {
                continue;
            }
            valid += 1;
            c.underground += u64::from(s < t - mask::UNDERGROUND_M);
            below += u64::from(s < t - BELOW_DTM_M);
            above += u64::from(s - t > object);
            equal += u64::from(s == t);
        }
    }
    Checks {
        below_dtm: below,
        above_dtm: above,
        valid_both: valid,
        equal,
        ..c
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    #[error("not a landing-sites tile scratch (bad magic)")]
    Magic,
    #[error("checksum mismatch")]
    Checksum,
    #[error("truncated or malformed: {0}")]
    Malformed(&'static str),
}

/// 09: the DSM-under-the-ground count in the head; 08: the implausible heights' counts and
/// farthest value; 07: the identical-models count in the head; 05: the head (what the stitch needs) sealed
/// apart from the cells; 04: slope sums through `slope::atan_nonneg`, with first pixels and
/// sizes. Tiles kept by an older build are recomputed.
const MAGIC: &[u8; 8] = b"LSTILE09";
const HEAD_MAGIC: &[u8; 8] = b"LSTHEAD1";
const BODY_MAGIC: &[u8; 8] = b"LSTBODY1";

/// The bytes before an encoded first pass's sealed head: the magic and the head's length.
const HEAD_PREFIX: usize = 16;

/// `magic, checksum, lz4(payload)`: how scratch files are stored.
pub(crate) fn seal(magic: &[u8; 8], payload: &[u8]) -> Vec<u8> {
    let body = lz4_flex::compress_prepend_size(payload);
    let mut out = Vec::with_capacity(16 + body.len());
    out.extend_from_slice(magic);
    out.extend_from_slice(&checksum(&body).to_le_bytes());
    out.extend_from_slice(&body);
    out
}

/// Whether `bytes` are [`seal`]'s, magic and checksum, without decompressing them.
pub(crate) fn is_sealed(magic: &[u8; 8], bytes: &[u8]) -> Result<(), DecodeError> {
    if bytes.len() < 16 || &bytes[..8] != magic {
        return Err(DecodeError::Magic);
    }
    if checksum(&bytes[16..]).to_le_bytes() != bytes[8..16] {
        return Err(DecodeError::Checksum);
    }
    Ok(())
}

/// The payload of [`seal`]'s bytes, or what is wrong with them.
pub(crate) fn unseal(magic: &[u8; 8], bytes: &[u8]) -> Result<Vec<u8>, DecodeError> {
    is_sealed(magic, bytes)?;
    lz4_flex::decompress_size_prepended(&bytes[16..]).map_err(|_| DecodeError::Malformed("lz4"))
}

/// XXH3 (64 bits): detects torn or corrupted scratch files at memory speed (FNV's
/// byte-at-a-time loop cost a rerun more than reading them).
pub(crate) fn checksum(bytes: &[u8]) -> u64 {
    twox_hash::XxHash3_64::oneshot(bytes)
}

/// FNV-1a over bytes, chained from `seed`: a hash that stays the same across Rust versions and
/// platforms (state keys, zone content keys).
pub fn fnv(seed: u64, bytes: &[u8]) -> u64 {
    let mut h = seed ^ 0xcbf29ce484222325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// The part of a first pass that the stitch needs (and a tile kept from an earlier run gives
/// it without decoding its cells): seams, the interior zone count and the input checks.
#[derive(Debug, Clone, PartialEq)]
pub struct TileHead {
    pub seams: Seams,
    pub interior_zones: u64,
    pub checks: Checks,
}

impl FirstPass {
    /// The stitch's part of this first pass.
    pub fn head(&self) -> TileHead {
        TileHead {
            seams: self.seams.clone(),
            interior_zones: self.interior_zones,
            checks: self.checks,
        }
    }

    /// Serialises to `MAGIC, n, head, body`: the head (seams, counts: [`TileHead`]) and the
    /// body (cells, levels, zone slopes) each `magic, checksum, lz4(payload)`, the head's
    /// length `n` first so that [`FirstPass::decode_head`] reads the head alone. The cells
    /// compress to a few bits per pixel on real terrain because flat and steep ground come in
    /// runs.
    pub fn encode(&self) -> Vec<u8> {
        let head = seal(HEAD_MAGIC, &self.encode_head());
        let body = seal(BODY_MAGIC, &self.encode_body());
        let mut out = Vec::with_capacity(16 + head.len() + body.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(head.len() as u64).to_le_bytes());
        out.extend_from_slice(&head);
        out.extend_from_slice(&body);
        out
    }

    fn encode_head(&self) -> Vec<u8> {
        let s = &self.seams;
        let p = &s.perimeter;
        let mut b = Vec::with_capacity(128 + 8 * (2 * self.width + 2 * self.height));
        for v in [
            s.id.row,
            s.id.col,
            self.width,
            self.height,
            p.count as usize,
        ] {
            b.extend_from_slice(&(v as u64).to_le_bytes());
        }
        b.extend_from_slice(&self.interior_zones.to_le_bytes());
        for v in [
            self.checks.below_dtm,
            self.checks.above_dtm,
            self.checks.valid_both,
            self.checks.equal,
            self.checks.implausible[0],
            self.checks.implausible[1],
            self.checks.farthest_bits,
            self.checks.underground,
        ] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        for edge in [&p.top, &p.bottom, &p.left, &p.right] {
            for v in edge {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        for v in s.sizes.iter().chain(&s.clear) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        // The quadtree's edge levels (the stitch merges by them), or none.
        let levelled = !p.levels[0].is_empty();
        b.extend_from_slice(&u64::from(levelled).to_le_bytes());
        if levelled {
            for v in p.levels.iter().flatten() {
                b.extend_from_slice(&v.to_bits().to_le_bytes());
            }
        }
        b
    }

    fn encode_body(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(64 + self.cells.len() + 4 * self.levels.len());
        b.extend(self.cells.iter().map(|&c| c as u8));
        b.extend_from_slice(&(self.levels.len() as u64).to_le_bytes());
        for v in &self.levels {
            b.extend_from_slice(&v.to_le_bytes());
        }
        // 0: no zone slopes; n + 1: n labels' (first, pixels, sum, max).
        match &self.zone_slopes {
            None => b.extend_from_slice(&0u64.to_le_bytes()),
            Some(z) => {
                b.extend_from_slice(&(z.len() as u64 + 1).to_le_bytes());
                for v in z {
                    let at = u64::from(v.first) | u64::from(v.pixels) << 32;
                    b.extend_from_slice(&at.to_le_bytes());
                    b.extend_from_slice(&v.sum.to_le_bytes());
                    b.extend_from_slice(&v.max.to_bits().to_le_bytes());
                }
            }
        }
        b
    }

    /// How many leading bytes of an encoded first pass [`FirstPass::decode_head`] needs, from
    /// its first [`HEAD_PREFIX`] bytes (a reader can then read just those).
    pub fn head_len(prefix: &[u8]) -> Result<usize, DecodeError> {
        if prefix.len() < HEAD_PREFIX || &prefix[..8] != MAGIC {
            return Err(DecodeError::Magic);
        }
        let n = u64::from_le_bytes(prefix[8..16].try_into().unwrap());
        usize::try_from(n)
            .ok()
            .and_then(|n| n.checked_add(HEAD_PREFIX))
            .ok_or(DecodeError::Malformed("head length"))
    }

    /// The head, when the whole of `bytes` is sound: the body's checksum is checked too (not
    /// decompressed), so a tile kept on its head alone never fails later in pass 2.
    pub fn decode_head_checked(bytes: &[u8]) -> Result<TileHead, DecodeError> {
        let head = FirstPass::decode_head(bytes)?;
        is_sealed(BODY_MAGIC, &bytes[FirstPass::head_len(bytes)?..])?;
        Ok(head)
    }

    /// The head alone ([`TileHead`]), from the first [`FirstPass::head_len`] bytes or more.
    pub fn decode_head(bytes: &[u8]) -> Result<TileHead, DecodeError> {
        let end = FirstPass::head_len(bytes)?;
        let sealed = bytes
            .get(HEAD_PREFIX..end)
            .ok_or(DecodeError::Malformed("truncated"))?;
        let b = unseal(HEAD_MAGIC, sealed)?;
        let mut r = Reader { b: &b, at: 0 };
        let row = r.u64()? as usize;
        let col = r.u64()? as usize;
        let width = r.u64()? as usize;
        let height = r.u64()? as usize;
        let count = r.u64()? as u32;
        let interior_zones = r.u64()?;
        let checks = Checks {
            below_dtm: r.u64()?,
            above_dtm: r.u64()?,
            valid_both: r.u64()?,
            equal: r.u64()?,
            implausible: [r.u64()?, r.u64()?],
            farthest_bits: r.u64()?,
            underground: r.u64()?,
        };
        let top = r.u32s(width)?;
        let bottom = r.u32s(width)?;
        let left = r.u32s(height)?;
        let right = r.u32s(height)?;
        let sizes = r.u64s(count as usize)?;
        let clear = r.u64s(count as usize)?;
        let levels = match r.u64()? {
            0 => Default::default(),
            1 => {
                let mut edge = |n| -> Result<Vec<f32>, DecodeError> {
                    Ok(r.u32s(n)?.into_iter().map(f32::from_bits).collect())
                };
                [edge(width)?, edge(width)?, edge(height)?, edge(height)?]
            }
            _ => return Err(DecodeError::Malformed("edge levels")),
        };
        if r.at != b.len() {
            return Err(DecodeError::Malformed("trailing bytes in the head"));
        }
        Ok(TileHead {
            seams: Seams {
                id: TileId { row, col },
                perimeter: Perimeter {
                    top,
                    bottom,
                    left,
                    right,
                    count,
                    levels,
                },
                sizes,
                clear,
            },
            interior_zones,
            checks,
        })
    }

    pub fn decode(bytes: &[u8]) -> Result<FirstPass, DecodeError> {
        let head = FirstPass::decode_head(bytes)?;
        let end = FirstPass::head_len(bytes)?;
        let b = unseal(BODY_MAGIC, &bytes[end..])?;
        let (width, height) = (
            head.seams.perimeter.top.len(),
            head.seams.perimeter.left.len(),
        );
        let mut r = Reader { b: &b, at: 0 };
        let cells = crate::algo::mask::cells_from_codes(r.take(width * height)?.to_vec())
            .ok_or(DecodeError::Malformed("cell value"))?;
        let n_levels = r.u64()? as usize;
        let levels = r.u32s(n_levels)?.into_iter().map(f32::from_bits).collect();
        let zone_slopes = match r.u64()? {
            0 => None,
            n => {
                let v = r.u64s(
                    ((n - 1) as usize)
                        .checked_mul(4)
                        .ok_or(DecodeError::Malformed("size"))?,
                )?;
                Some(
                    v.chunks_exact(4)
                        .map(|c| ZoneSlope {
                            first: c[0] as u32,
                            pixels: (c[0] >> 32) as u32,
                            sum: i128::from(c[1]) | i128::from(c[2] as i64) << 64,
                            max: f64::from_bits(c[3]),
                        })
                        .collect(),
                )
            }
        };
        if r.at != b.len() {
            return Err(DecodeError::Malformed("trailing bytes"));
        }
        Ok(FirstPass {
            seams: head.seams,
            width,
            height,
            interior_zones: head.interior_zones,
            cells,
            levels,
            checks: head.checks,
            zone_slopes,
        })
    }
}

/// Little-endian fields read from a decoded scratch body (shared with `zone_codec`).
pub(crate) struct Reader<'a> {
    pub(crate) b: &'a [u8],
    pub(crate) at: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or(DecodeError::Malformed("truncated"))?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    pub(crate) fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    pub(crate) fn u32s(&mut self, n: usize) -> Result<Vec<u32>, DecodeError> {
        let s = self.take(n.checked_mul(4).ok_or(DecodeError::Malformed("size"))?)?;
        Ok(s.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    pub(crate) fn u64s(&mut self, n: usize) -> Result<Vec<u64>, DecodeError> {
        let s = self.take(n.checked_mul(8).ok_or(DecodeError::Malformed("size"))?)?;
        Ok(s.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::grid::TileGrid;

    fn sample() -> FirstPass {
        sample_with(false)
    }

    #[test]
    fn swapped_rule() {
        let c = |below, above| Checks {
            below_dtm: below,
            above_dtm: above,
            valid_both: 1000,
            ..Checks::default()
        };
        assert!(c(0, 300).swapped_models().is_none());
        assert!(c(9, 0).swapped_models().is_none(), "under 1 %: noise");
        assert!(
            c(20, 300).swapped_models().is_none(),
            "2 % below, 30 % above"
        );
        assert!(c(20, 5).swapped_models().is_some(), "rural swapped");
        let m = c(490, 600).swapped_models().expect("over 10 %");
        assert!(m.contains("49.0 %") && m.contains("60.0 %"), "{m}");
        assert!(Checks::default().swapped_models().is_none());
        // Whatever the rest: 490 of 1000 below stay over 10 % of up to 4900 pixels, not of more.
        assert!(c(490, 600).swapped_whatever_the_rest(3899));
        assert!(!c(490, 600).swapped_whatever_the_rest(3900));
        // Under 10 %, the second clause needs the count above to stay under the count below.
        assert!(c(50, 0).swapped_whatever_the_rest(49) && !c(50, 0).swapped_whatever_the_rest(50));
        assert!(
            !c(20, 5).swapped_whatever_the_rest(1000),
            "20 of 2000: 1 %, not over"
        );
    }

    proptest::proptest! {
        /// Refusing early is never wrong: whenever the counts of the tiles seen so far refuse
        /// whatever the other tiles' pixels hold, the counts of all the tiles refuse too.
        #[test]
        fn refusing_whatever_the_rest_agrees_with_the_whole(
            tiles in proptest::collection::vec(
                (proptest::bool::weighted(0.2), 0u64..100, 0u64..100, 0u64..100, 1u64..400),
                1..40,
            )
        ) {
            // Each tile: pixels, of which valid in both, of which below or above; most tiles
            // of a right pair (few below), some that look swapped, so the whole goes both ways.
            let tiles: Vec<(u64, Checks)> = tiles
                .into_iter()
                .map(|(swappedish, b, a, v, px)| {
                    let b = if swappedish { b } else { b / 25 };
                    let valid = v * px / 100;
                    let below = b * valid / 100;
                    let above = (a * valid / 100).min(valid - below);
                    let c = Checks { below_dtm: below, above_dtm: above, valid_both: valid, ..Checks::default() };
                    (px, c)
                })
                .collect();
            let mut whole = Checks::default();
            tiles.iter().for_each(|(_, c)| whole.add(c));
            let total: u64 = tiles.iter().map(|(px, _)| px).sum();
            let (mut seen, mut px_seen) = (Checks::default(), 0);
            for (px, c) in &tiles {
                seen.add(c);
                px_seen += px;
                if seen.swapped_whatever_the_rest(total - px_seen) {
                    proptest::prop_assert!(whole.swapped_models().is_some(), "{seen:?} of {whole:?}");
                }
            }
            // At the end nothing is unseen: the two rules are one.
            proptest::prop_assert_eq!(
                seen.swapped_whatever_the_rest(0),
                whole.swapped_models().is_some()
            );
        }
    }

    #[test]
    fn implausible_rule() {
        assert!(Checks::default().implausible_heights().is_none());
        let mut c = Checks::default();
        for (i, v) in [(0, 12000.0), (0, -3.4028235e38_f32 as f64), (1, -1500.0)] {
            let mut one = Checks::default();
            one.implausible[i] = 1;
            one.farthest_bits = f64::to_bits(v);
            c.add(&one);
        }
        let m = c.implausible_heights().expect("refused");
        assert!(
            m.contains("2 pixels of the DSM and 1 of the DTM")
                && m.contains("-3.4028235e38")
                && m.contains("-a_nodata"),
            "{m}"
        );
    }

    fn sample_with(zone_slopes: bool) -> FirstPass {
        let g = TileGrid::new(7, 5, 4).unwrap();
        let id = TileId { row: 1, col: 0 };
        let window = g.window(id);
        let (pw, ph) = window.padded_size();
        let mut dsm: Vec<f64> = (0..pw * ph).map(|i| ((i * 37) % 11) as f64 * 0.1).collect();
        let dtm = dsm.clone();
        dsm[5] = f64::NAN;
        first_pass_with(
            &mut TileInput {
                id,
                window,
                dsm,
                dtm,
                excluded: Vec::new(),
            },
            &Params::new(10.0, 0.5, 100.0, crate::Connectivity::Eight, Order::Strict).unwrap(),
            CellSize::new(1.0, 1.0).unwrap(),
            zone_slopes,
        )
    }

    #[test]
    fn encode_decode_round_trips() {
        for zone_slopes in [false, true] {
            let fp = sample_with(zone_slopes);
            assert_eq!(fp.zone_slopes.is_some(), zone_slopes);
            assert_eq!(FirstPass::decode(&fp.encode()).unwrap(), fp);
        }
    }

    #[test]
    fn the_head_decodes_alone_from_its_prefix() {
        for zone_slopes in [false, true] {
            let fp = sample_with(zone_slopes);
            let bytes = fp.encode();
            let n = FirstPass::head_len(&bytes[..HEAD_PREFIX]).unwrap();
            assert!(n < bytes.len());
            assert_eq!(FirstPass::decode_head(&bytes[..n]).unwrap(), fp.head());
            // A torn body leaves the head readable and the whole refused.
            let mut torn = bytes.clone();
            let last = torn.len() - 1;
            torn[last] ^= 0x55;
            assert_eq!(FirstPass::decode_head(&torn).unwrap(), fp.head());
            assert_eq!(FirstPass::decode(&torn), Err(DecodeError::Checksum));
            // ... but not kept on its head: pass 2 could not decode its cells.
            assert_eq!(
                FirstPass::decode_head_checked(&torn),
                Err(DecodeError::Checksum)
            );
            assert_eq!(FirstPass::decode_head_checked(&bytes).unwrap(), fp.head());
            // A torn head refuses both.
            let mut torn = bytes.clone();
            torn[HEAD_PREFIX + 20] ^= 0x55;
            assert_eq!(FirstPass::decode_head(&torn), Err(DecodeError::Checksum));
            assert_eq!(FirstPass::decode(&torn), Err(DecodeError::Checksum));
        }
    }

    #[test]
    fn quadtree_edge_levels_round_trip_in_the_head() {
        // Tiles aligned to the quadtree's root blocks (4 px), as `Params::tile_for` makes them.
        let g = TileGrid::new(9, 7, 4).unwrap();
        let id = TileId { row: 0, col: 1 };
        let window = g.window(id);
        let (pw, ph) = window.padded_size();
        let dsm: Vec<f64> = (0..pw * ph).map(|i| ((i * 13) % 7) as f64 * 0.02).collect();
        let params = Params::new(10.0, 0.5, 10.0, crate::Connectivity::Four, Order::Strict)
            .unwrap()
            .with_quadtree(crate::algo::params::Quadtree {
                max_variance_m2: 1.0,
                min_block: 1,
                max_block: 4,
                merge_tolerance_m: 0.5,
            })
            .unwrap();
        let fp = first_pass(
            &mut TileInput {
                id,
                window,
                dtm: dsm.clone(),
                dsm,
                excluded: Vec::new(),
            },
            &params,
            CellSize::new(1.0, 1.0).unwrap(),
        );
        assert!(!fp.seams.perimeter.levels[0].is_empty());
        let bytes = fp.encode();
        assert_eq!(FirstPass::decode_head(&bytes).unwrap(), fp.head());
        assert_eq!(FirstPass::decode(&bytes).unwrap(), fp);
    }

    #[test]
    fn corruption_is_detected() {
        let mut bytes = sample().encode();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x55;
        assert_eq!(FirstPass::decode(&bytes), Err(DecodeError::Checksum));
        assert_eq!(FirstPass::decode(&bytes[..10]), Err(DecodeError::Magic));
    }
}
