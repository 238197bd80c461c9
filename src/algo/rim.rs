//! A tile's rim: its outermost core pixels, one piece facing each of its eight neighbours.
//!
//! A tile's first pass reads its core and the one-pixel ring around it, and the ring is made
//! of its neighbours' rims. Kept in the `--state`, rims let a rerun (1) key a tile by the
//! *values* of its ring rather than by the files the ring came from, so a changed source file
//! recomputes only the tiles whose core it covers, and the neighbours whose ring really
//! changed; and (2) give a recomputed tile its ring without decoding the neighbours' blocks:
//! with 512-pixel blocks, a one-pixel halo around a 1000-pixel tile decodes four times the
//! tile's own blocks.
//!
//! Pieces are in [`DIRS`] order, each row-major. The piece of a tile's ring towards direction
//! `d` and the rim piece of its neighbour there towards `-d` hold the same pixels in the same
//! order (the grid's tiles in one row share their height, in one column their width).

/// The eight directions `(row, col)` of a tile's neighbours, in the order of every array here.
pub use crate::algo::grid::AROUND as DIRS;

/// Index in [`DIRS`] of the opposite direction: the piece a neighbour keeps for us.
pub fn opposite(d: usize) -> usize {
    7 - d
}

/// Rows or columns `[start, start + len)` of a padded buffer along one axis of a core of
/// `n` pixels: the ring's (`ring`) or the rim's for direction component `c`.
fn span(c: isize, n: usize, ring: bool) -> (usize, usize) {
    match (c, ring) {
        (-1, true) => (0, 1),
        (-1, false) => (1, 1),
        (1, true) => (n + 1, 1),
        (1, false) => (n, 1),
        _ => (1, n),
    }
}

/// Positions in a tile's `(w + 2) × (h + 2)` padded buffer of its ring piece (`ring`) or rim
/// piece towards direction `d`, row-major.
fn positions(d: usize, w: usize, h: usize, ring: bool) -> impl Iterator<Item = usize> {
    let (dr, dc) = DIRS[d];
    let (y0, ny) = span(dr, h, ring);
    let (x0, nx) = span(dc, w, ring);
    let pw = w + 2;
    (y0..y0 + ny).flat_map(move |y| (x0..x0 + nx).map(move |x| y * pw + x))
}

/// XXH3 of two pieces' values, bit for bit (as `f64`, so a window's sample type does not
/// change it: `f32` values widen exactly).
fn digest_of(dsm: impl Iterator<Item = f64>, dtm: impl Iterator<Item = f64>) -> u64 {
    let bytes: Vec<u8> = dsm
        .chain(dtm)
        .flat_map(|v| v.to_bits().to_le_bytes())
        .collect();
    twox_hash::XxHash3_64::oneshot_with_seed(0x7269_6d00, &bytes)
}

/// The digest of a whole ring from its eight pieces' digests (`None` where no neighbour is:
/// that part of the ring lies outside the raster and is NaN by the grid's rule).
pub fn ring_digest(pieces: [Option<u64>; 8]) -> u64 {
    let mut bytes = Vec::with_capacity(72);
    for p in pieces {
        bytes.push(p.is_some() as u8);
        bytes.extend_from_slice(&p.unwrap_or(0).to_le_bytes());
    }
    twox_hash::XxHash3_64::oneshot_with_seed(0x7269_6e67, &bytes)
}

/// The digest of the ring a tile's padded buffers hold (`present[d]`: a neighbour exists in
/// direction `d`). Equal to [`ring_digest`] of the neighbours' [`Rim::digests`] towards this
/// tile whenever the ring holds their rims.
pub fn ring_digest_of<T: crate::algo::sample::Sample>(
    (w, h): (usize, usize),
    dsm: &[T],
    dtm: &[T],
    present: [bool; 8],
) -> u64 {
    let mut pieces = [None; 8];
    for (d, p) in pieces.iter_mut().enumerate() {
        if present[d] {
            let at = |buf: &[T]| {
                positions(d, w, h, true)
                    .map(|i| buf[i].to_f64())
                    .collect::<Vec<_>>()
            };
            *p = Some(digest_of(at(dsm).into_iter(), at(dtm).into_iter()));
        }
    }
    ring_digest(pieces)
}

/// A tile's rim: the DSM and DTM values of its eight pieces, concatenated in [`DIRS`] order.
#[derive(Debug, Clone, PartialEq)]
pub struct Rim {
    pub w: usize,
    pub h: usize,
    pub dsm: Vec<f64>,
    pub dtm: Vec<f64>,
}

/// Length of the rim piece towards `d` of a `w × h` core.
fn piece_len(d: usize, w: usize, h: usize) -> usize {
    let (dr, dc) = DIRS[d];
    (if dr == 0 { h } else { 1 }) * (if dc == 0 { w } else { 1 })
}

impl Rim {
    /// The rim of the core of `(w + 2) × (h + 2)` padded buffers.
    pub fn of<T: crate::algo::sample::Sample>((w, h): (usize, usize), dsm: &[T], dtm: &[T]) -> Rim {
        let take = |buf: &[T]| {
            (0..8)
                .flat_map(|d| positions(d, w, h, false))
                .map(|i| buf[i].to_f64())
                .collect()
        };
        Rim {
            w,
            h,
            dsm: take(dsm),
            dtm: take(dtm),
        }
    }

    /// Where piece `d` starts and ends in `dsm` and `dtm`.
    fn range(&self, d: usize) -> std::ops::Range<usize> {
        let start: usize = (0..d).map(|e| piece_len(e, self.w, self.h)).sum();
        start..start + piece_len(d, self.w, self.h)
    }

    /// The digest of each piece (see [`ring_digest`]).
    pub fn digests(&self) -> [u64; 8] {
        std::array::from_fn(|d| {
            let r = self.range(d);
            digest_of(
                self.dsm[r.clone()].iter().copied(),
                self.dtm[r].iter().copied(),
            )
        })
    }

    /// Writes the ring of a `(w + 2) × (h + 2)` padded tile from its neighbours' rims
    /// (`neighbours[d]`, in direction `d`); pieces without a neighbour are left as they are
    /// (outside the raster: the reader's NaN).
    pub fn fill_ring<T: crate::algo::sample::Sample>(
        (w, h): (usize, usize),
        dsm: &mut [T],
        dtm: &mut [T],
        neighbours: &[Option<Rim>; 8],
    ) {
        for (d, n) in neighbours.iter().enumerate() {
            let Some(n) = n else { continue };
            let r = n.range(opposite(d));
            for (i, (&s, &t)) in
                positions(d, w, h, true).zip(n.dsm[r.clone()].iter().zip(&n.dtm[r]))
            {
                dsm[i] = T::from_f64(s);
                dtm[i] = T::from_f64(t);
            }
        }
    }

    /// Whether every value is an `f32` (then it is stored as one).
    fn single(&self) -> bool {
        self.dsm
            .iter()
            .chain(&self.dtm)
            .all(|&v| (v as f32) as f64 == v || v.is_nan())
    }

    /// `w, h, tag, values` (tag 4: `f32`, 8: `f64`), little-endian.
    pub fn encode(&self) -> Vec<u8> {
        let single = self.single() && self.nan_bits_survive();
        let mut b = Vec::with_capacity(17 + self.dsm.len() * 16);
        b.extend_from_slice(&(self.w as u64).to_le_bytes());
        b.extend_from_slice(&(self.h as u64).to_le_bytes());
        b.push(if single { 4 } else { 8 });
        for &v in self.dsm.iter().chain(&self.dtm) {
            if single {
                b.extend_from_slice(&(v as f32).to_le_bytes());
            } else {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b
    }

    /// NaNs keep their bits through `f32` (the digest hashes bits).
    fn nan_bits_survive(&self) -> bool {
        self.dsm
            .iter()
            .chain(&self.dtm)
            .filter(|v| v.is_nan())
            .all(|&v| ((v as f32) as f64).to_bits() == v.to_bits())
    }

    /// [`Rim::encode`]'s bytes back, or `None` when they are not a rim.
    pub fn decode(b: &[u8]) -> Option<Rim> {
        let w = u64::from_le_bytes(b.get(..8)?.try_into().ok()?) as usize;
        let h = u64::from_le_bytes(b.get(8..16)?.try_into().ok()?) as usize;
        let n = 2 * (w.checked_add(h)?) + 4;
        let tag = *b.get(16)? as usize;
        let values = b.get(17..)?;
        if !(tag == 4 || tag == 8) || values.len() != 2 * n * tag {
            return None;
        }
        let all: Vec<f64> = values
            .chunks_exact(tag)
            .map(|c| match tag {
                4 => f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64,
                _ => f64::from_le_bytes(c.try_into().expect("8 bytes")),
            })
            .collect();
        let (dsm, dtm) = all.split_at(n);
        Some(Rim {
            w,
            h,
            dsm: dsm.to_vec(),
            dtm: dtm.to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::grid::{TileGrid, TileId};

    /// The padded buffer of tile `id` cut straight out of a whole raster (the oracle).
    fn padded(values: &[f64], grid: &TileGrid, id: TileId) -> Vec<f64> {
        let win = grid.window(id);
        let (pw, ph) = win.padded_size();
        let mut buf = vec![f64::NAN; pw * ph];
        let (rect, ox, oy) = win.readable();
        for r in 0..rect.h {
            for c in 0..rect.w {
                buf[(oy + r) * pw + ox + c] = values[(rect.y + r) * grid.width() + rect.x + c];
            }
        }
        buf
    }

    fn neighbours<F: Fn(TileId) -> Rim>(grid: &TileGrid, id: TileId, rim: F) -> [Option<Rim>; 8] {
        std::array::from_fn(|d| grid.neighbour(id, DIRS[d].0, DIRS[d].1).map(&rim))
    }

    fn check(width: usize, height: usize, tile: usize, seed: u64) {
        let grid = TileGrid::new(width, height, tile).unwrap();
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            match s >> 60 {
                0 => f64::NAN,
                _ => ((s >> 33) % 1000) as f64 / 8.0,
            }
        };
        let dsm: Vec<f64> = (0..width * height).map(|_| next()).collect();
        let dtm: Vec<f64> = (0..width * height).map(|_| next()).collect();
        let rim = |id: TileId| {
            let c = grid.core(id);
            Rim::of(
                (c.w, c.h),
                &padded(&dsm, &grid, id),
                &padded(&dtm, &grid, id),
            )
        };
        for id in grid.tiles() {
            let c = grid.core(id);
            let (want_s, want_t) = (padded(&dsm, &grid, id), padded(&dtm, &grid, id));
            // The core alone, the ring from the neighbours' rims (through their bytes).
            let (mut got_s, mut got_t) = (want_s.clone(), want_t.clone());
            let win = grid.window(id);
            for (i, (s, t)) in got_s.iter_mut().zip(got_t.iter_mut()).enumerate() {
                let (x, y) = (i % (c.w + 2), i / (c.w + 2));
                if x == 0 || y == 0 || x == c.w + 1 || y == c.h + 1 {
                    (*s, *t) = (-7.0, -7.0);
                }
            }
            win.fill_outside(&mut got_s, f64::NAN);
            win.fill_outside(&mut got_t, f64::NAN);
            let ns = neighbours(&grid, id, |n| Rim::decode(&rim(n).encode()).unwrap());
            Rim::fill_ring((c.w, c.h), &mut got_s, &mut got_t, &ns);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got_s), bits(&want_s), "{id:?}");
            assert_eq!(bits(&got_t), bits(&want_t), "{id:?}");
            // The ring's digest from the buffers equals the one from the neighbours' digests.
            let present = std::array::from_fn(|d| ns[d].is_some());
            let from_rims = ring_digest(std::array::from_fn(|d| {
                ns[d].as_ref().map(|n| n.digests()[opposite(d)])
            }));
            assert_eq!(
                ring_digest_of((c.w, c.h), &want_s, &want_t, present),
                from_rims
            );
        }
    }

    #[test]
    fn a_ring_filled_from_the_neighbours_rims_is_the_ring_read() {
        for (w, h, t, seed) in [
            (10, 7, 3, 1),
            (9, 9, 3, 2),
            (17, 5, 4, 3),
            (4, 4, 4, 4),
            (31, 23, 7, 5),
        ] {
            check(w, h, t, seed);
        }
    }

    #[test]
    fn a_changed_ring_pixel_changes_the_digest() {
        let (w, h) = (4, 3);
        let n = (w + 2) * (h + 2);
        let dsm: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let dtm = vec![0.0; n];
        let all = [true; 8];
        let base = ring_digest_of((w, h), &dsm, &dtm, all);
        for i in 0..n {
            let (x, y) = (i % (w + 2), i / (w + 2));
            let on_ring = x == 0 || y == 0 || x == w + 1 || y == h + 1;
            let mut changed = dsm.clone();
            changed[i] += 0.5;
            let d = ring_digest_of((w, h), &changed, &dtm, all);
            assert_eq!(d != base, on_ring, "pixel ({x}, {y})");
        }
        // A missing neighbour is not a neighbour whose piece hashes to anything.
        let mut some = all;
        some[2] = false;
        assert_ne!(ring_digest_of((w, h), &dsm, &dtm, some), base);
    }

    #[test]
    fn rims_round_trip_in_both_widths_and_refuse_other_bytes() {
        let rim = Rim {
            w: 2,
            h: 1,
            dsm: vec![1.5, f64::NAN, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0],
            dtm: vec![0.25; 10],
        };
        let b = rim.encode();
        assert_eq!(b[16], 4);
        let back = Rim::decode(&b).unwrap();
        assert_eq!(back.digests(), rim.digests());
        let wide = Rim {
            dtm: vec![0.1; 10],
            ..rim.clone()
        };
        let b = wide.encode();
        assert_eq!(b[16], 8);
        assert_eq!(Rim::decode(&b).unwrap().digests(), wide.digests());
        assert!(Rim::decode(&b[..b.len() - 1]).is_none());
        assert!(Rim::decode(&[]).is_none());
    }
}
