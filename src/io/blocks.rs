//! Source blocks decoded once, kept in a small cache and copied into padded windows; the TIFF
//! floating-point predictor.
//!
//! This is the GDAL-free half of the direct GeoTIFF reader (`tiff` holds the GDAL half). It
//! exists for speed: on national LiDAR tiles (DEFLATE, floating-point predictor) libtiff's
//! predictor loop is almost half of all decoding time, and undoing it here, with the running sum
//! kept in a register, makes decoding each model about twice as fast (docs/PERFORMANCE.md).

use std::collections::HashMap;

use crate::algo::grid::Rect;
use crate::algo::sample::Sample;
use crate::error::Result;

/// How a raster is cut into blocks (TIFF tiles, or strips of full rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockGrid {
    pub width: usize,
    pub height: usize,
    pub block_w: usize,
    pub block_h: usize,
}

impl BlockGrid {
    pub fn blocks_x(&self) -> usize {
        self.width.div_ceil(self.block_w)
    }
    pub fn blocks_y(&self) -> usize {
        self.height.div_ceil(self.block_h)
    }
    /// The part of block `(bx, by)` that lies inside the raster.
    pub fn valid(&self, bx: usize, by: usize) -> Rect {
        let (x, y) = (bx * self.block_w, by * self.block_h);
        Rect {
            x,
            y,
            w: self.block_w.min(self.width - x),
            h: self.block_h.min(self.height - y),
        }
    }
}

/// Decodes one block of a Float32 raster: `out` receives at least `block_w × valid rows`
/// values, rows `block_w` apart, with nodata already NaN.
pub trait BlockSource {
    fn grid(&self) -> BlockGrid;
    fn decode(&mut self, bx: usize, by: usize, out: &mut Vec<f32>) -> Result<()>;
}

/// Decoded blocks of one or more sources (the files of a mosaic), least recently used evicted
/// first, within one budget of bytes.
///
/// A reader always reads the same band of tiles in row order (`TileGrid::reading_order`), so a
/// window's halo finds the previous tile row's blocks here if the cache holds about two block
/// rows of the band: each block is then decoded once.
pub struct BlockCache<S> {
    sources: Vec<S>,
    grids: Vec<BlockGrid>,
    budget: usize,
    held: usize,
    blocks: HashMap<(usize, usize, usize), (u64, Vec<f32>)>,
    /// The cached blocks by last use: eviction takes the first, in O(log n) (a scan of the
    /// cache made 16-pixel blocks decode 15× slower than GDAL).
    by_use: std::collections::BTreeMap<u64, (usize, usize, usize)>,
    tick: u64,
    /// Blocks decoded so far (a block decoded twice counts twice).
    pub decoded: u64,
}

impl<S: BlockSource> BlockCache<S> {
    /// A cache of at most `bytes` of decoded blocks (always room for one block).
    pub fn new(sources: Vec<S>, bytes: usize) -> BlockCache<S> {
        BlockCache {
            grids: sources.iter().map(|s| s.grid()).collect(),
            sources,
            budget: bytes,
            held: 0,
            blocks: HashMap::new(),
            by_use: std::collections::BTreeMap::new(),
            tick: 0,
            decoded: 0,
        }
    }

    /// A cache of a single source (index 0).
    pub fn single(source: S, bytes: usize) -> BlockCache<S> {
        BlockCache::new(vec![source], bytes)
    }

    /// Number of sources.
    pub fn sources(&self) -> usize {
        self.sources.len()
    }

    /// Copies `rect` of source `s` into `buf` at `(ox, oy)` of rows `stride` apart.
    pub fn read_into<T: Sample>(
        &mut self,
        s: usize,
        rect: Rect,
        buf: &mut [T],
        stride: usize,
        ox: usize,
        oy: usize,
    ) -> Result<()> {
        self.read_with(s, rect, |y, x, values| {
            let at = (oy + y) * stride + ox + x;
            for (d, &v) in buf[at..at + values.len()].iter_mut().zip(values) {
                *d = T::from_f32(v);
            }
        })
    }

    /// Hands every row segment of `rect` of source `s` to `put(y, x, values)`, with `y` and `x`
    /// relative to the rect's corner.
    pub fn read_with(
        &mut self,
        s: usize,
        rect: Rect,
        mut put: impl FnMut(usize, usize, &[f32]),
    ) -> Result<()> {
        if rect.w == 0 || rect.h == 0 {
            return Ok(());
        }
        let g = self.grids[s];
        let (bx0, bx1) = (rect.x / g.block_w, (rect.x + rect.w - 1) / g.block_w);
        let (by0, by1) = (rect.y / g.block_h, (rect.y + rect.h - 1) / g.block_h);
        for by in by0..=by1 {
            for bx in bx0..=bx1 {
                let b = g.valid(bx, by);
                let block = self.block(s, bx, by)?;
                // The intersection of the block with the rect, in source coordinates.
                let (x0, x1) = (b.x.max(rect.x), (b.x + b.w).min(rect.x + rect.w));
                let (y0, y1) = (b.y.max(rect.y), (b.y + b.h).min(rect.y + rect.h));
                for y in y0..y1 {
                    let src = &block[(y - b.y) * g.block_w + (x0 - b.x)..][..x1 - x0];
                    put(y - rect.y, x0 - rect.x, src);
                }
            }
        }
        Ok(())
    }

    /// Block `(bx, by)` of source `s`, decoded now unless cached.
    fn block(&mut self, s: usize, bx: usize, by: usize) -> Result<&[f32]> {
        self.tick += 1;
        let tick = self.tick;
        let key = (s, bx, by);
        if !self.blocks.contains_key(&key) {
            let g = self.grids[s];
            let bytes = g.block_w * g.block_h * 4;
            let mut data = Vec::new();
            while self.held + bytes > self.budget {
                let Some((_, oldest)) = self.by_use.pop_first() else {
                    break;
                };
                let (_, v) = self
                    .blocks
                    .remove(&oldest)
                    .expect("indexed blocks are cached");
                self.held -= v.capacity() * 4;
                data = v;
            }
            self.sources[s].decode(bx, by, &mut data)?;
            self.decoded += 1;
            self.held += data.capacity() * 4;
            self.blocks.insert(key, (tick, data));
            self.by_use.insert(tick, key);
        }
        let entry = self.blocks.get_mut(&key).expect("cached above");
        if entry.0 != tick {
            self.by_use.remove(&entry.0);
            self.by_use.insert(tick, key);
            entry.0 = tick;
        }
        Ok(&entry.1)
    }
}

/// The values of one row of Float32 samples (`row.len() / 4` of them) with TIFF's
/// floating-point predictor (PREDICTOR=3) undone, for appending to a buffer without writing it
/// twice. The encoder split the row's values into four byte planes, most significant byte
/// first, and replaced every byte of the plane sequence by its difference from the previous
/// one (TIFF Technical Note 3); so a running sum restores the planes, and each value is the
/// big-endian number made of its four plane bytes.
///
/// Values equal to `nodata` become NaN on the way (pass NaN for none).
pub fn predicted_values(row: &mut [u8], nodata: f32) -> impl ExactSizeIterator<Item = f32> + '_ {
    let n = row.len() / 4;
    running_sum(row);
    let (p0, rest) = row.split_at(n);
    let (p1, rest) = rest.split_at(n);
    let (p2, p3) = rest.split_at(n);
    (0..n).map(move |x| {
        let v = f32::from_bits(u32::from_be_bytes([p0[x], p1[x], p2[x], p3[x]]));
        if v == nodata {
            f32::NAN
        } else {
            v
        }
    })
}

/// Replaces each byte by the wrapping sum of it and all bytes before it.
pub fn running_sum(bytes: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    let done = running_sum_sse2(bytes);
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    let acc = if done > 0 { bytes[done - 1] } else { 0 };
    running_sum_scalar(&mut bytes[done..], acc);
}

/// The plain loop, continuing from the running sum `acc` of the bytes before `bytes`.
pub fn running_sum_scalar(bytes: &mut [u8], mut acc: u8) {
    for b in bytes.iter_mut() {
        acc = acc.wrapping_add(*b);
        *b = acc;
    }
}

/// Running sum of whole 16-byte chunks in SSE2 registers (part of every x86-64 CPU): four
/// shifted adds sum each chunk, then the previous chunk's last byte is added to all of it.
/// The serial dependency is one add per chunk instead of one per byte (libtiff's loop also
/// reloads each byte it just stored). Returns how many leading bytes it did.
#[cfg(target_arch = "x86_64")]
fn running_sum_sse2(bytes: &mut [u8]) -> usize {
    use std::arch::x86_64::*;
    let whole = bytes.len() / 16 * 16;
    let mut chunks = bytes[..whole].chunks_exact_mut(16);
    // SAFETY: SSE2 is part of x86-64; loads and stores are unaligned and within each chunk.
    unsafe {
        let mut carry = _mm_setzero_si128();
        for c in &mut chunks {
            let p = c.as_mut_ptr().cast::<__m128i>();
            let mut x = _mm_loadu_si128(p);
            x = _mm_add_epi8(x, _mm_slli_si128::<1>(x));
            x = _mm_add_epi8(x, _mm_slli_si128::<2>(x));
            x = _mm_add_epi8(x, _mm_slli_si128::<4>(x));
            x = _mm_add_epi8(x, _mm_slli_si128::<8>(x));
            x = _mm_add_epi8(x, carry);
            _mm_storeu_si128(p, x);
            // Broadcast byte 15 to all bytes.
            let t = _mm_unpackhi_epi8(x, x);
            let t = _mm_shufflehi_epi16::<0xFF>(t);
            carry = _mm_shuffle_epi32::<0xFF>(t);
        }
    }
    whole
}

/// Values of little-endian Float32 bytes (a TIFF without predictor, byte order `II`), with
/// `nodata` as NaN (pass NaN for none).
pub fn le_values(bytes: &[u8], nodata: f32) -> impl ExactSizeIterator<Item = f32> + '_ {
    bytes.chunks_exact(4).map(move |b| {
        let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if v == nodata {
            f32::NAN
        } else {
            v
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The encoder as TIFF Technical Note 3 describes it, written independently of the decoder.
    fn encode(values: &[f32]) -> Vec<u8> {
        let n = values.len();
        let mut planes = vec![0u8; 4 * n];
        for (x, v) in values.iter().enumerate() {
            let b = v.to_bits().to_be_bytes();
            for k in 0..4 {
                planes[k * n + x] = b[k];
            }
        }
        let mut out = planes.clone();
        for i in (1..out.len()).rev() {
            out[i] = planes[i].wrapping_sub(planes[i - 1]);
        }
        out
    }

    #[test]
    fn predictor_round_trips() {
        let values = [
            0.0f32,
            -0.0,
            1.5,
            -9999.0,
            f32::MIN,
            f32::MAX,
            123.456,
            f32::NAN,
            1e-40,
        ];
        let mut row = encode(&values);
        let out: Vec<f32> = predicted_values(&mut row, f32::NAN).collect();
        assert_eq!(out.len(), values.len());
        for (a, b) in values.iter().zip(&out) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    #[test]
    fn running_sum_equals_the_plain_loop() {
        let mut seed = 12345u64;
        for len in (0..100).chain([1000, 4096, 4097]) {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    seed = seed
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (seed >> 56) as u8
                })
                .collect();
            let (mut fast, mut plain) = (bytes.clone(), bytes);
            running_sum(&mut fast);
            running_sum_scalar(&mut plain, 0);
            assert_eq!(fast, plain, "length {len}");
        }
    }

    #[test]
    fn predictor_by_hand() {
        // 1.0 = 3f800000, 2.0 = 40000000: planes 3f 40 | 80 00 | 00 00 | 00 00, differenced
        // along the whole sequence: 3f 01 40 80 00 00 00 00.
        let mut row = vec![0x3f, 0x01, 0x40, 0x80, 0x00, 0x00, 0x00, 0x00];
        let out: Vec<f32> = predicted_values(&mut row.clone(), f32::NAN).collect();
        assert_eq!(out, [1.0, 2.0]);
        let out: Vec<f32> = predicted_values(&mut row, 2.0).collect();
        assert!(out[0] == 1.0 && out[1].is_nan(), "nodata 2.0 becomes NaN");
    }

    /// A raster whose value at (x, y) is `x + 1000 y`, cut into blocks; counts decodes.
    struct Ramp {
        grid: BlockGrid,
        decodes: usize,
    }
    impl BlockSource for Ramp {
        fn grid(&self) -> BlockGrid {
            self.grid
        }
        fn decode(&mut self, bx: usize, by: usize, out: &mut Vec<f32>) -> Result<()> {
            self.decodes += 1;
            let g = self.grid;
            out.clear();
            out.resize(g.block_w * g.block_h, -1.0);
            let v = g.valid(bx, by);
            for y in 0..v.h {
                for x in 0..v.w {
                    out[y * g.block_w + x] = ((v.x + x) + 1000 * (v.y + y)) as f32;
                }
            }
            Ok(())
        }
    }

    #[test]
    fn windows_equal_the_raster_for_any_rect_and_cache_size() {
        let grid = BlockGrid {
            width: 23,
            height: 17,
            block_w: 5,
            block_h: 4,
        };
        for cache_blocks in [1, 2, 7, 100] {
            let src = Ramp { grid, decodes: 0 };
            let mut cache = BlockCache::single(src, cache_blocks * 5 * 4 * 4);
            for (x, y, w, h) in [(0, 0, 23, 17), (3, 2, 9, 11), (22, 16, 1, 1), (4, 3, 2, 2)] {
                let rect = Rect { x, y, w, h };
                let stride = w + 3;
                let mut buf = vec![f64::NAN; stride * (h + 2)];
                cache.read_into(0, rect, &mut buf, stride, 2, 1).unwrap();
                for yy in 0..h + 2 {
                    for xx in 0..stride {
                        let v = buf[yy * stride + xx];
                        if (1..=h).contains(&yy) && (2..2 + w).contains(&xx) {
                            let expect = (x + xx - 2) + 1000 * (y + yy - 1);
                            assert_eq!(v, expect as f64, "cache {cache_blocks}, rect {rect:?}");
                        } else {
                            assert!(v.is_nan(), "written outside the rect");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_cache_of_two_block_rows_decodes_each_block_once_in_row_order() {
        let grid = BlockGrid {
            width: 40,
            height: 40,
            block_w: 4,
            block_h: 4,
        };
        let src = Ramp { grid, decodes: 0 };
        // 10 blocks per row; windows of 8 rows with a 1-row halo.
        let mut cache = BlockCache::single(src, 2 * 10 * 4 * 4 * 4 + 10 * 4 * 4 * 4);
        let mut buf = vec![0.0; 40 * 10];
        for ty in 0..5 {
            let y0 = (ty * 8usize).saturating_sub(1);
            let y1 = (ty * 8 + 9).min(40);
            let rect = Rect {
                x: 0,
                y: y0,
                w: 40,
                h: y1 - y0,
            };
            cache.read_into(0, rect, &mut buf, 40, 0, 0).unwrap();
        }
        assert_eq!(cache.decoded, 100);
        assert_eq!(cache.sources[0].decodes, 100);
    }
}
