//! The first image file directory of a little-endian TIFF or BigTIFF, read from the file's
//! own bytes: every tag that changes how the pixel bytes are decoded, and the block offsets and
//! byte counts. The direct reader (`tiff`) takes a file only when these say exactly the layout
//! it decodes; GDAL's metadata is not enough (it names some compressions and predictors the
//! same although the bytes differ, and hides short or zero-offset block tables).
//!
//! Every array is read only when its length is what the block grid needs and fits in the
//! file, so nothing here allocates more than the file and the grid justify.

/// What the direct reader needs from the tags.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tags {
    pub width: u64,
    pub height: u64,
    pub bits_per_sample: Vec<u64>,
    pub sample_format: Vec<u64>,
    pub samples_per_pixel: u64,
    pub compression: u64,
    /// Absent: 1.
    pub predictor: u64,
    /// Absent: 1.
    pub fill_order: u64,
    /// Absent: 1.
    pub planar: u64,
    /// Tile size for tiled files; `None` for strips.
    pub tile: Option<(u64, u64)>,
    /// Rows per strip for stripped files (absent: the whole height).
    pub rows_per_strip: u64,
    /// Where the offsets and byte counts arrays are: `(type, count, value-or-offset)`.
    offsets: Entry,
    counts: Entry,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Entry {
    ty: u16,
    count: u64,
    /// Where the values are, when they do not fit in the entry.
    at: u64,
    inline: bool,
    /// The entry's value field: the values themselves when `inline`.
    value: [u8; 8],
}

/// Reads `len` bytes at `offset` of the file, or `None` when it ends first.
pub trait ReadAt {
    fn read_at(&mut self, offset: u64, buf: &mut [u8]) -> bool;
}

pub(crate) fn type_size(ty: u16) -> Option<u64> {
    match ty {
        1 | 2 | 6 | 7 => Some(1),
        3 | 8 => Some(2),
        4 | 9 | 11 => Some(4),
        5 | 10 | 12 | 16 | 17 | 18 => Some(8),
        _ => None,
    }
}

pub(crate) fn uint(bytes: &[u8], size: u64) -> u64 {
    match size {
        1 => bytes[0] as u64,
        2 => u16::from_le_bytes([bytes[0], bytes[1]]) as u64,
        4 => u32::from_le_bytes(bytes[..4].try_into().expect("4 bytes")) as u64,
        _ => u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")),
    }
}

/// At most this many entries in one IFD (TIFFs in the wild have a few dozen).
const MAX_ENTRIES: u64 = 4096;

/// Whether the file is a little-endian BigTIFF (`true`) or classic TIFF (`false`), and where
/// its first IFD is; `None` for anything else (big-endian included).
pub(crate) fn header(f: &mut dyn ReadAt) -> Option<(bool, u64)> {
    let mut head = [0u8; 16];
    if !f.read_at(0, &mut head[..8]) || &head[..2] != b"II" {
        return None;
    }
    let big = match u16::from_le_bytes([head[2], head[3]]) {
        42 => false,
        43 => {
            if !f.read_at(0, &mut head) || u16::from_le_bytes([head[4], head[5]]) != 8 {
                return None;
            }
            true
        }
        _ => return None,
    };
    let ifd = if big {
        uint(&head[8..16], 8)
    } else {
        uint(&head[4..8], 4)
    };
    Some((big, ifd))
}

/// The first IFD's entry table of a little-endian TIFF (`false`) or BigTIFF (`true`).
fn directory(f: &mut dyn ReadAt, file_len: u64) -> Option<(Vec<u8>, bool)> {
    let (big, ifd) = header(f)?;
    let (count_size, entry_size) = if big { (8u64, 20u64) } else { (2, 12) };
    let mut n = [0u8; 8];
    if ifd == 0 || !f.read_at(ifd, &mut n[..count_size as usize]) {
        return None;
    }
    let entries = uint(&n, count_size);
    if entries == 0 || entries > MAX_ENTRIES {
        return None;
    }
    let table_len = entries * entry_size;
    if ifd.checked_add(count_size + table_len)? > file_len {
        return None;
    }
    let mut table = vec![0u8; table_len as usize];
    if !f.read_at(ifd + count_size, &mut table) {
        return None;
    }
    Some((table, big))
}

impl Tags {
    /// Parses the first IFD of a file of `file_len` bytes; `None` for anything this parser does
    /// not take (big-endian, a truncated or absurd directory, a value of an unexpected type).
    pub fn read(f: &mut dyn ReadAt, file_len: u64) -> Option<Tags> {
        let (table, big) = directory(f, file_len)?;
        let entry_size: u64 = if big { 20 } else { 12 };
        let mut tags = Tags {
            width: 0,
            height: 0,
            bits_per_sample: vec![],
            sample_format: vec![],
            samples_per_pixel: 1,
            compression: 1,
            predictor: 1,
            fill_order: 1,
            planar: 1,
            tile: None,
            rows_per_strip: u64::MAX,
            offsets: Entry {
                ty: 0,
                count: 0,
                at: 0,
                inline: false,
                value: [0; 8],
            },
            counts: Entry {
                ty: 0,
                count: 0,
                at: 0,
                inline: false,
                value: [0; 8],
            },
        };
        let (mut tile_w, mut tile_h) = (None, None);
        let (mut strip_offsets, mut strip_counts) = (None, None);
        let (mut tile_offsets, mut tile_counts) = (None, None);
        let field = if big { 8usize } else { 4 };
        for e in table.chunks_exact(entry_size as usize) {
            let tag = u16::from_le_bytes([e[0], e[1]]);
            let ty = u16::from_le_bytes([e[2], e[3]]);
            let count = uint(&e[4..], field as u64);
            let value = &e[4 + field..4 + 2 * field];
            let size = type_size(ty)?;
            let inline = count.checked_mul(size)? <= field as u64;
            let mut raw_value = [0u8; 8];
            raw_value[..field].copy_from_slice(value);
            let entry = Entry {
                ty,
                count,
                at: if inline { 0 } else { uint(value, field as u64) },
                inline,
                value: raw_value,
            };
            // Small scalar or per-sample values, read in place or from the file.
            let values = |f: &mut dyn ReadAt| -> Option<Vec<u64>> {
                if !matches!(ty, 1 | 3 | 4 | 16) || count == 0 || count > 64 {
                    return None;
                }
                let mut raw = vec![0u8; (count * size) as usize];
                if inline {
                    let n = raw.len();
                    raw.copy_from_slice(&value[..n]);
                } else if entry.at.checked_add(raw.len() as u64)? > file_len
                    || !f.read_at(entry.at, &mut raw)
                {
                    return None;
                }
                Some(
                    raw.chunks_exact(size as usize)
                        .map(|c| uint(c, size))
                        .collect(),
                )
            };
            let one = |f: &mut dyn ReadAt| -> Option<u64> {
                let v = values(f)?;
                (v.len() == 1).then(|| v[0])
            };
            match tag {
                256 => tags.width = one(f)?,
                257 => tags.height = one(f)?,
                258 => tags.bits_per_sample = values(f)?,
                259 => tags.compression = one(f)?,
                266 => tags.fill_order = one(f)?,
                273 => strip_offsets = Some(entry),
                277 => tags.samples_per_pixel = one(f)?,
                278 => tags.rows_per_strip = one(f)?,
                279 => strip_counts = Some(entry),
                284 => tags.planar = one(f)?,
                317 => tags.predictor = one(f)?,
                322 => tile_w = Some(one(f)?),
                323 => tile_h = Some(one(f)?),
                324 => tile_offsets = Some(entry),
                325 => tile_counts = Some(entry),
                339 => tags.sample_format = values(f)?,
                _ => {}
            }
        }
        match (tile_w, tile_h, tile_offsets, tile_counts) {
            (Some(w), Some(h), Some(o), Some(c)) => {
                tags.tile = Some((w, h));
                tags.offsets = o;
                tags.counts = c;
            }
            (None, None, None, None) => {
                tags.offsets = strip_offsets?;
                tags.counts = strip_counts?;
            }
            _ => return None,
        }
        Some(tags)
    }

    /// Each block's `(offset, byte count)`, for `blocks` blocks: `None` unless both arrays have
    /// exactly `per_band × bands` entries of an integer type and lie inside the file; only the
    /// first `blocks` (band 1's) are returned.
    pub fn extents(
        &self,
        f: &mut dyn ReadAt,
        file_len: u64,
        blocks: u64,
        bands: u64,
    ) -> Option<Vec<(u64, u64)>> {
        let want = blocks.checked_mul(bands)?;
        let read = |f: &mut dyn ReadAt, e: &Entry| -> Option<Vec<u64>> {
            if e.count != want || !matches!(e.ty, 3 | 4 | 16) {
                return None;
            }
            let size = type_size(e.ty)?;
            let len = blocks.checked_mul(size)?;
            let mut raw = vec![0u8; usize::try_from(len).ok()?];
            // Arrays small enough (a file of one or two blocks) sit in the entry itself: a
            // mosaic of 500-px files with 512-px blocks is read directly too.
            if e.inline {
                let n = raw.len();
                raw.copy_from_slice(e.value.get(..n)?);
            } else if e.at.checked_add(e.count.checked_mul(size)?)? > file_len
                || !f.read_at(e.at, &mut raw)
            {
                return None;
            }
            Some(
                raw.chunks_exact(size as usize)
                    .map(|c| uint(c, size))
                    .collect(),
            )
        };
        let offsets = read(f, &self.offsets)?;
        let counts = read(f, &self.counts)?;
        Some(offsets.into_iter().zip(counts).collect())
    }
}

/// A file's bytes in memory (the tests' files).
#[cfg(test)]
pub(crate) struct Bytes(pub Vec<u8>);

#[cfg(test)]
impl ReadAt for Bytes {
    fn read_at(&mut self, offset: u64, buf: &mut [u8]) -> bool {
        let o = offset as usize;
        match self.0.get(o..o + buf.len()) {
            Some(s) => {
                buf.copy_from_slice(s);
                true
            }
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A classic TIFF with the given entries (tag, type, count, value) and extra data.
    fn tiff(entries: &[(u16, u16, u32, u32)], data: &[u8]) -> Vec<u8> {
        let mut b = b"II*\0".to_vec();
        b.extend_from_slice(&8u32.to_le_bytes());
        b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        for &(tag, ty, count, value) in entries {
            b.extend_from_slice(&tag.to_le_bytes());
            b.extend_from_slice(&ty.to_le_bytes());
            b.extend_from_slice(&count.to_le_bytes());
            b.extend_from_slice(&value.to_le_bytes());
        }
        b.extend_from_slice(&0u32.to_le_bytes());
        b.extend_from_slice(data);
        b
    }

    #[test]
    fn reads_a_hand_made_tiled_directory() {
        // 4 tiles: offsets and counts arrays after the directory.
        let dir_end = 8 + 2 + 9 * 12 + 4;
        let offs = dir_end as u32;
        let counts = offs + 16;
        let mut data = Vec::new();
        for v in [1000u32, 2000, 3000, 4000, 10, 20, 30, 40] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let b = tiff(
            &[
                (256, 3, 1, 100),
                (257, 3, 1, 90),
                (258, 3, 1, 32),
                (259, 3, 1, 8),
                (317, 3, 1, 3),
                (322, 3, 1, 64),
                (323, 3, 1, 64),
                (324, 4, 4, offs),
                (325, 4, 4, counts),
            ],
            &data,
        );
        let len = b.len() as u64;
        let mut f = Bytes(b);
        let t = Tags::read(&mut f, len).unwrap();
        assert_eq!(
            (t.width, t.height, t.compression, t.predictor),
            (100, 90, 8, 3)
        );
        assert_eq!(t.tile, Some((64, 64)));
        assert_eq!(t.bits_per_sample, vec![32]);
        assert_eq!(t.fill_order, 1);
        let e = t.extents(&mut f, len, 4, 1).unwrap();
        assert_eq!(e, vec![(1000, 10), (2000, 20), (3000, 30), (4000, 40)]);
        // Arrays of the wrong length, or past the end of the file, are not taken.
        assert!(t.extents(&mut f, len, 5, 1).is_none());
        assert!(t.extents(&mut f, len - 4, 4, 1).is_none());
    }

    #[test]
    fn refuses_big_endian_truncated_and_absurd_directories() {
        let mut be = tiff(&[(256, 3, 1, 1)], &[]);
        be[..2].copy_from_slice(b"MM");
        let len = be.len() as u64;
        assert!(Tags::read(&mut Bytes(be), len).is_none());
        let mut t = tiff(&[(256, 3, 1, 1), (257, 3, 1, 1)], &[]);
        t.truncate(20);
        assert!(Tags::read(&mut Bytes(t), 20).is_none());
        // 60 000 entries claimed in a 30-byte file.
        let mut huge = tiff(&[(256, 3, 1, 1)], &[]);
        huge[8..10].copy_from_slice(&60000u16.to_le_bytes());
        let len = huge.len() as u64;
        assert!(Tags::read(&mut Bytes(huge), len).is_none());
        // Strips without byte counts.
        let s = tiff(&[(256, 3, 1, 1), (257, 3, 1, 1), (273, 4, 1, 100)], &[]);
        let len = s.len() as u64;
        assert!(Tags::read(&mut Bytes(s), len).is_none());
    }
}
