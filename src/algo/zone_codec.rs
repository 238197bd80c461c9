//! A tile's zones ([`ZoneTile`]) as bytes and back, so that `--state` keeps them between runs:
//! `MAGIC, checksum, lz4(payload)`, as the first-pass scratch is stored (`algo::tile`). A file
//! that does not decode is recomputed, never trusted.

use crate::algo::grid::TileId;
use crate::algo::label::Perimeter;
use crate::algo::outline::{Chain, Dir, Outline, Polygon, Pt};
use crate::algo::tile::{checksum, seal, unseal, DecodeError, Reader, Seams};
use crate::algo::zones::{ZonePart, ZoneStats, ZoneTile};

/// 05: each zone's bounding box; 03: XXH3 checksums; 02: slope sums through
/// `slope::atan_nonneg` (zones kept by an older build are rebuilt).
const MAGIC: &[u8; 8] = b"LSZONE05";

struct Writer(Vec<u8>);

impl Writer {
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn u32s(&mut self, v: &[u32]) {
        self.u64(v.len() as u64);
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn pts(&mut self, v: &[Pt]) {
        self.u64(v.len() as u64);
        for &(x, y) in v {
            self.0.extend_from_slice(&x.to_le_bytes());
            self.0.extend_from_slice(&y.to_le_bytes());
        }
    }
    fn outline(&mut self, o: &Outline) {
        self.u64(o.rings.len() as u64);
        for r in &o.rings {
            self.pts(r);
        }
        self.u64(o.chains.len() as u64);
        for c in &o.chains {
            self.pts(&c.pts);
            self.u64(c.first as u64);
            self.u64(c.next as u64);
        }
    }
    fn stats(&mut self, z: &ZoneStats) {
        for v in [z.first.0, z.first.1, z.touchdown.0, z.touchdown.1] {
            self.u64(u64::from(v));
        }
        self.u64(z.pixels);
        for v in [z.sum_col, z.sum_row] {
            self.f64(v);
        }
        self.u64(z.slope_sum as u64);
        self.u64((z.slope_sum >> 64) as u64);
        for v in [z.slope_max, z.max_d2] {
            self.f64(v);
        }
        for v in z.bbox {
            self.u64(u64::from(v));
        }
    }
}

impl Reader<'_> {
    fn len(&mut self) -> Result<usize, DecodeError> {
        let n = self.u64()?;
        // Every element takes at least 4 bytes: a length past the rest is malformed.
        if n > (self.b.len() - self.at) as u64 / 4 + 1 {
            return Err(DecodeError::Malformed("length"));
        }
        Ok(n as usize)
    }
    fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        u32::try_from(self.u64()?).map_err(|_| DecodeError::Malformed("u32"))
    }
    fn pts(&mut self) -> Result<Vec<Pt>, DecodeError> {
        let n = self.len()?;
        let v = self.u32s(n.checked_mul(2).ok_or(DecodeError::Malformed("size"))?)?;
        Ok(v.chunks_exact(2).map(|c| (c[0], c[1])).collect())
    }
    fn vec_u32(&mut self) -> Result<Vec<u32>, DecodeError> {
        let n = self.len()?;
        self.u32s(n)
    }
    fn stats(&mut self) -> Result<ZoneStats, DecodeError> {
        let (r, c, tr, tc) = (self.u32()?, self.u32()?, self.u32()?, self.u32()?);
        Ok(ZoneStats {
            first: (r, c),
            touchdown: (tr, tc),
            pixels: self.u64()?,
            sum_col: self.f64()?,
            sum_row: self.f64()?,
            slope_sum: i128::from(self.u64()?) | i128::from(self.u64()? as i64) << 64,
            slope_max: self.f64()?,
            max_d2: self.f64()?,
            bbox: [self.u32()?, self.u32()?, self.u32()?, self.u32()?],
        })
    }
    fn outline(&mut self) -> Result<Outline, DecodeError> {
        let mut outline = Outline::default();
        for _ in 0..self.len()? {
            outline.rings.push(self.pts()?);
        }
        for _ in 0..self.len()? {
            let pts = self.pts()?;
            let (first, next) = (self.dir()?, self.dir()?);
            outline.chains.push(Chain { pts, first, next });
        }
        Ok(outline)
    }
    fn dir(&mut self) -> Result<Dir, DecodeError> {
        Ok(match self.u64()? {
            0 => Dir::E,
            1 => Dir::S,
            2 => Dir::W,
            3 => Dir::N,
            _ => return Err(DecodeError::Malformed("direction")),
        })
    }
}

/// The bytes of `t`.
pub fn encode(t: &ZoneTile) -> Vec<u8> {
    let mut w = Writer(Vec::new());
    w.u64(t.interior.len() as u64);
    for (z, polys) in &t.interior {
        w.stats(z);
        w.u64(polys.len() as u64);
        for p in polys {
            w.pts(&p.outer);
            w.u64(p.holes.len() as u64);
            for h in &p.holes {
                w.pts(h);
            }
        }
    }
    w.u64(t.seam_parts.len() as u64);
    for part in &t.seam_parts {
        w.stats(&part.stats);
        w.outline(&part.outline);
    }
    let s = &t.seams;
    w.u64(s.id.row as u64);
    w.u64(s.id.col as u64);
    w.u64(u64::from(s.perimeter.count));
    for edge in [
        &s.perimeter.top,
        &s.perimeter.bottom,
        &s.perimeter.left,
        &s.perimeter.right,
    ] {
        w.u32s(edge);
    }
    seal(MAGIC, &w.0)
}

/// The tile back from [`encode`]'s bytes; any damage is an error.
pub fn decode(bytes: &[u8]) -> Result<ZoneTile, DecodeError> {
    let b = unseal(MAGIC, bytes)?;
    let mut r = Reader { b: &b, at: 0 };
    let mut interior = Vec::new();
    for _ in 0..r.len()? {
        let z = r.stats()?;
        let mut polys = Vec::new();
        for _ in 0..r.len()? {
            let outer = r.pts()?;
            let mut holes = Vec::new();
            for _ in 0..r.len()? {
                holes.push(r.pts()?);
            }
            polys.push(Polygon { outer, holes });
        }
        interior.push((z, polys));
    }
    let mut seam_parts = Vec::new();
    for _ in 0..r.len()? {
        let stats = r.stats()?;
        let outline = r.outline()?;
        seam_parts.push(ZonePart { stats, outline });
    }
    let id = TileId {
        row: r.u64()? as usize,
        col: r.u64()? as usize,
    };
    let count = r.u32()?;
    let (top, bottom, left, right) = (r.vec_u32()?, r.vec_u32()?, r.vec_u32()?, r.vec_u32()?);
    if r.at != b.len() {
        return Err(DecodeError::Malformed("trailing bytes"));
    }
    let n = count as usize;
    Ok(ZoneTile {
        interior,
        seam_parts,
        seams: Seams {
            id,
            perimeter: Perimeter {
                top,
                bottom,
                left,
                right,
                count,
                levels: Default::default(),
            },
            sizes: vec![0; n],
            clear: vec![0; n],
        },
    })
}

/// An outline piece as the zones pass spills it (`engine::spill`): `checksum, payload`, not
/// compressed, since it is read back within the run (at memory speed, where lz4 would cost
/// the seam step's one thread as much again).
pub fn encode_outline(o: &Outline) -> Vec<u8> {
    let mut w = Writer(vec![0; 8]);
    w.outline(o);
    let sum = checksum(&w.0[8..]);
    w.0[..8].copy_from_slice(&sum.to_le_bytes());
    w.0
}

/// The piece back from [`encode_outline`]'s bytes; any damage is an error.
pub fn decode_outline(bytes: &[u8]) -> Result<Outline, DecodeError> {
    if bytes.len() < 8 || checksum(&bytes[8..]).to_le_bytes() != bytes[..8] {
        return Err(DecodeError::Checksum);
    }
    let mut r = Reader { b: bytes, at: 8 };
    let o = r.outline()?;
    if r.at != bytes.len() {
        return Err(DecodeError::Malformed("trailing bytes"));
    }
    Ok(o)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::grid::{Rect, TileGrid};
    use crate::algo::params::{CellSize, Connectivity};
    use crate::algo::zones::{zone_tile, ZoneInput};

    struct Map {
        c: Vec<u8>,
        w: usize,
    }

    impl ZoneInput for Map {
        fn classes(&mut self, r: Rect) -> crate::Result<Vec<u8>> {
            Ok((r.y..r.y + r.h)
                .flat_map(|y| self.c[y * self.w + r.x..y * self.w + r.x + r.w].to_vec())
                .collect())
        }
        fn slope(&mut self, id: TileId) -> crate::Result<Vec<f64>> {
            let _ = id;
            Ok(vec![1.25; 16 * 16])
        }
    }

    /// Tiles of a speckled map with holes, corner touches and zones crossing every edge.
    fn tiles() -> Vec<ZoneTile> {
        let (w, h) = (40, 37);
        // 6 × 5 blocks with a one-pixel hole, some joined by speckle.
        let c: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let block = x % 9 < 6 && y % 7 < 5 && !(x % 9 == 2 && y % 7 == 2);
                if block || (i * 7919) % 23 == 0 {
                    1
                } else {
                    2
                }
            })
            .collect();
        let grid = TileGrid::new(w, h, 16).unwrap();
        let mut map = Map { c, w };
        (0..grid.len())
            .map(|i| {
                let mut hint = 0;
                zone_tile(
                    &grid,
                    grid.id(i),
                    CellSize::new(1.0, 1.0).unwrap(),
                    Connectivity::Eight,
                    &mut map,
                    &mut hint,
                )
                .unwrap()
            })
            .collect()
    }

    #[test]
    fn round_trips_every_tile() {
        let tiles = tiles();
        assert!(tiles.iter().any(|t| !t.interior.is_empty()));
        assert!(tiles
            .iter()
            .any(|t| t.seam_parts.iter().any(|p| !p.outline.chains.is_empty())));
        for t in &tiles {
            assert_eq!(&decode(&encode(t)).unwrap(), t);
        }
    }

    #[test]
    fn outline_pieces_round_trip_and_damage_is_an_error() {
        let pieces: Vec<Outline> = tiles()
            .into_iter()
            .flat_map(|t| t.seam_parts.into_iter().map(|p| p.outline))
            .collect();
        assert!(pieces
            .iter()
            .any(|o| !o.chains.is_empty() && !o.rings.is_empty()));
        for o in &pieces {
            let bytes = encode_outline(o);
            assert_eq!(&decode_outline(&bytes).unwrap(), o);
            for at in [0, 9, bytes.len() - 1] {
                let mut b = bytes.clone();
                b[at] ^= 0x10;
                assert_eq!(decode_outline(&b), Err(DecodeError::Checksum));
            }
            assert!(decode_outline(&bytes[..bytes.len() - 4]).is_err());
        }
        assert!(decode_outline(b"short").is_err());
    }

    #[test]
    fn damage_is_an_error_not_a_tile() {
        let t = &tiles()[3];
        let bytes = encode(t);
        let mut flipped = bytes.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 1;
        assert_eq!(decode(&flipped), Err(DecodeError::Checksum));
        assert_eq!(
            decode(&bytes[..bytes.len() - 3]),
            Err(DecodeError::Checksum)
        );
        assert_eq!(decode(b"LSTILE02........"), Err(DecodeError::Magic));
    }
}
