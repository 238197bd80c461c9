//! A digest of everything a TIFF's directories say except where its blocks lie, and whether
//! a file has a sidecar beside it.
//!
//! GDAL's VRT builder writes a file's part of a mosaic (its CRS, geotransform, size, type,
//! blocks, nodata, mask) from what GDAL reads of the file: its tags and their values, in every
//! directory (overviews and masks too), and its sidecars (`.aux.xml`, world files, `.msk`, …).
//! A file rewritten with new pixels but the same tags, the block tables aside, and still no
//! sidecar therefore gets the very part it had: `vrt_cache` then skips the one-file build that
//! would show it (1–3 ms a file, and PROJ's start on the first). Anything this reader does not
//! take — big-endian, a directory pointing at other directories (SubIFDs, EXIF, GPS), a
//! compression whose stream says more than its tags (JPEG), a truncated or absurd table — has
//! no digest, and the file is built as before.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::io::ifd::{header, type_size, uint, ReadAt};

/// At most this many directories (a COG with overviews and masks has a dozen).
const MAX_IFDS: usize = 256;
/// At most this many entries in one directory.
const MAX_ENTRIES: u64 = 4096;
/// At most this many bytes of values read out of line, in all.
const MAX_VALUE_BYTES: u64 = 4 << 20;
/// StripOffsets, StripByteCounts, TileOffsets, TileByteCounts: where the blocks lie, which
/// changes with the pixels and is not part of what GDAL describes.
const BLOCK_TABLES: [u16; 4] = [273, 279, 324, 325];
/// SubIFDs, EXIF, GPS and Interoperability directories: values that are offsets to more tags.
const POINTERS: [u16; 4] = [330, 34665, 34853, 40965];
/// Compressions whose streams tell GDAL nothing its tags do not: none, LZW, Deflate (both
/// codes), PackBits, LZMA, Zstandard.
const PLAIN_COMPRESSIONS: [u64; 7] = [1, 5, 8, 32946, 32773, 34925, 50000];

/// The digest of `f`'s directories: every entry's tag, type and count, and every value but the
/// block tables'; `None` for what this reader does not take (see the module's doc).
pub fn digest(f: &mut dyn ReadAt, file_len: u64) -> Option<u64> {
    let (big, mut next) = header(f)?;
    let (field, count_size, entry_size) = if big { (8u64, 8u64, 20u64) } else { (4, 2, 12) };
    let mut said = vec![big as u8];
    let mut out_of_line = 0u64;
    let mut ifds = 0;
    while next != 0 {
        ifds += 1;
        if ifds > MAX_IFDS {
            return None;
        }
        let mut n = [0u8; 8];
        if !f.read_at(next, &mut n[..count_size as usize]) {
            return None;
        }
        let entries = uint(&n, count_size);
        if entries == 0 || entries > MAX_ENTRIES {
            return None;
        }
        let table_len = entries * entry_size;
        if next.checked_add(count_size + table_len + field)? > file_len {
            return None;
        }
        // The entries and, after them, the next directory's offset.
        let mut table = vec![0u8; (table_len + field) as usize];
        if !f.read_at(next + count_size, &mut table) {
            return None;
        }
        said.extend_from_slice(&entries.to_le_bytes());
        for e in table[..table_len as usize].chunks_exact(entry_size as usize) {
            let tag = u16::from_le_bytes([e[0], e[1]]);
            let ty = u16::from_le_bytes([e[2], e[3]]);
            let count = uint(&e[4..], field);
            let size = type_size(ty)?;
            if POINTERS.contains(&tag) || matches!(ty, 13 | 18) {
                return None;
            }
            said.extend_from_slice(&tag.to_le_bytes());
            said.extend_from_slice(&ty.to_le_bytes());
            said.extend_from_slice(&count.to_le_bytes());
            if BLOCK_TABLES.contains(&tag) {
                continue;
            }
            let len = count.checked_mul(size)?;
            let value = &e[4 + field as usize..4 + 2 * field as usize];
            if tag == 259 && (count != 1 || !PLAIN_COMPRESSIONS.contains(&uint(value, size))) {
                return None;
            }
            if len <= field {
                said.extend_from_slice(&value[..len as usize]);
                continue;
            }
            out_of_line += len;
            let at = uint(value, field);
            if out_of_line > MAX_VALUE_BYTES || at.checked_add(len)? > file_len {
                return None;
            }
            let mut raw = vec![0u8; len as usize];
            if !f.read_at(at, &mut raw) {
                return None;
            }
            said.extend_from_slice(&raw);
        }
        next = uint(&table[table_len as usize..], field);
    }
    Some(crate::algo::tile::checksum(&said))
}

/// The digest of the file at `path`, read through GDAL's virtual file layer.
pub fn of_file(path: &Path) -> Option<u64> {
    let c = std::ffi::CString::new(path.to_str()?.as_bytes()).ok()?;
    let mut f = crate::io::tiff::VsiFile::open(&c)?;
    let len = f.len()?;
    digest(&mut f, len)
}

/// For each of `files`, the other names of its folder that GDAL could read with it as
/// sidecars: those that start with the file's stem followed by `.` or `_` (`a.tif.aux.xml`,
/// `a.tfw`, `a.wld`, `a.tif.msk`, `a_rpc.txt`, …), case aside, other than the files
/// themselves. `None` when a folder cannot be listed. Each folder is listed once.
pub fn sidecars(files: &[&Path]) -> Option<Vec<Vec<PathBuf>>> {
    let mut folders: HashMap<&Path, Folder> = HashMap::new();
    let ours: HashSet<String> = files
        .iter()
        .filter_map(|f| f.to_str().map(str::to_lowercase))
        .collect();
    files
        .iter()
        .map(|f| {
            let dir = f.parent()?;
            let name = f.file_name()?.to_str()?.to_lowercase();
            if !folders.contains_key(dir) {
                folders.insert(dir, Folder::list(dir)?);
            }
            let folder = &folders[dir];
            let stem = name.rfind('.').map_or(&name[..], |i| &name[..i]);
            let found = folder.by_prefix.get(stem).map_or(&[][..], Vec::as_slice);
            Some(
                found
                    .iter()
                    .map(|&i| &folder.paths[i as usize])
                    .filter(|p| !p.to_str().is_some_and(|p| ours.contains(&p.to_lowercase())))
                    .cloned()
                    .collect(),
            )
        })
        .collect()
}

/// A folder's names, and under each prefix (lowercase) that a `.` or `_` ends in them, which
/// of them (indices: a national folder holds 10⁵ names).
struct Folder {
    paths: Vec<PathBuf>,
    by_prefix: HashMap<String, Vec<u32>>,
}

impl Folder {
    fn list(dir: &Path) -> Option<Folder> {
        let mut f = Folder {
            paths: Vec::new(),
            by_prefix: HashMap::new(),
        };
        for entry in std::fs::read_dir(dir).ok()? {
            let entry = entry.ok()?;
            let name = entry.file_name().to_string_lossy().to_lowercase();
            let i = u32::try_from(f.paths.len()).ok()?;
            for (at, c) in name.char_indices() {
                if c == '.' || c == '_' {
                    f.by_prefix
                        .entry(name[..at].to_string())
                        .or_default()
                        .push(i);
                }
            }
            f.paths.push(entry.path());
        }
        Some(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::ifd::Bytes;

    /// A classic TIFF of one directory (tag, type, count, value) then `data`, then a second
    /// directory of `second` when given.
    fn tiff(
        entries: &[(u16, u16, u32, u32)],
        data: &[u8],
        second: &[(u16, u16, u32, u32)],
    ) -> Vec<u8> {
        let dir = |b: &mut Vec<u8>, entries: &[(u16, u16, u32, u32)], next: u32| {
            b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
            for &(tag, ty, count, value) in entries {
                b.extend_from_slice(&tag.to_le_bytes());
                b.extend_from_slice(&ty.to_le_bytes());
                b.extend_from_slice(&count.to_le_bytes());
                b.extend_from_slice(&value.to_le_bytes());
            }
            b.extend_from_slice(&next.to_le_bytes());
        };
        let mut b = b"II*\0".to_vec();
        b.extend_from_slice(&8u32.to_le_bytes());
        let first_end = 8 + 2 + 12 * entries.len() + 4;
        let next = if second.is_empty() {
            0
        } else {
            (first_end + data.len()) as u32
        };
        dir(&mut b, entries, next);
        b.extend_from_slice(data);
        if !second.is_empty() {
            dir(&mut b, second, 0);
        }
        b
    }

    fn of(b: Vec<u8>) -> Option<u64> {
        let len = b.len() as u64;
        digest(&mut Bytes(b), len)
    }

    const BASE: [(u16, u16, u32, u32); 5] = [
        (256, 3, 1, 100),
        (257, 3, 1, 90),
        (259, 3, 1, 8),
        (273, 4, 1, 5000),
        (279, 4, 1, 77),
    ];

    #[test]
    fn the_digest_ignores_where_blocks_lie_and_nothing_else() {
        let base = of(tiff(&BASE, &[], &[])).unwrap();
        // Other block offsets and byte counts: the same digest.
        let mut moved = BASE;
        moved[3].3 = 9000;
        moved[4].3 = 1234;
        assert_eq!(of(tiff(&moved, &[], &[])), Some(base));
        // Another size, compression, an added tag, another overview: another digest.
        for (i, v) in [(0usize, 101u32), (1, 91), (2, 5)] {
            let mut t = BASE;
            t[i].3 = v;
            assert_ne!(of(tiff(&t, &[], &[])), Some(base), "entry {i}");
        }
        let mut more = BASE.to_vec();
        more.push((42113, 2, 2, u32::from_le_bytes(*b"0\0\0\0")));
        assert_ne!(of(tiff(&more, &[], &[])), Some(base));
        let ov = |w: u32| {
            tiff(
                &BASE,
                &[],
                &[(256, 3, 1, w), (257, 3, 1, 45), (259, 3, 1, 8)],
            )
        };
        let (a, b) = (of(ov(50)).unwrap(), of(ov(51)).unwrap());
        assert!(a != b && a != base);
    }

    #[test]
    fn values_out_of_line_count_by_their_bytes_not_their_place() {
        // A nodata string of 6 bytes (out of line) after the directory, then the same string
        // one byte further on: the same digest; another string: another one.
        let end = (8 + 2 + 12 * 6 + 4) as u32;
        let with = |pad: usize, text: &[u8; 6]| {
            let mut t = BASE.to_vec();
            t.push((42113, 2, 6, end + pad as u32));
            let mut data = vec![0u8; pad];
            data.extend_from_slice(text);
            tiff(&t, &data, &[])
        };
        let a = of(with(0, b"-9999\0")).unwrap();
        assert_eq!(of(with(1, b"-9999\0")), Some(a));
        assert_ne!(of(with(0, b"-9998\0")), Some(a));
    }

    /// A BigTIFF of one directory of (tag, type, count, value) entries.
    fn bigtiff(entries: &[(u16, u16, u64, u64)]) -> Vec<u8> {
        let mut b = b"II+\0".to_vec();
        b.extend_from_slice(&8u16.to_le_bytes());
        b.extend_from_slice(&0u16.to_le_bytes());
        b.extend_from_slice(&16u64.to_le_bytes());
        b.extend_from_slice(&(entries.len() as u64).to_le_bytes());
        for &(tag, ty, count, value) in entries {
            b.extend_from_slice(&tag.to_le_bytes());
            b.extend_from_slice(&ty.to_le_bytes());
            b.extend_from_slice(&count.to_le_bytes());
            b.extend_from_slice(&value.to_le_bytes());
        }
        b.extend_from_slice(&0u64.to_le_bytes());
        b
    }

    #[test]
    fn a_bigtiff_is_read_as_one_too() {
        let base = [
            (256u16, 3u16, 1u64, 100u64),
            (257, 3, 1, 90),
            (259, 3, 1, 8),
            (324, 16, 1, 5000),
            (325, 16, 1, 77),
        ];
        let a = of(bigtiff(&base)).unwrap();
        let mut moved = base;
        moved[3].3 = 123_456;
        assert_eq!(of(bigtiff(&moved)), Some(a));
        let mut wider = base;
        wider[0].3 = 101;
        assert_ne!(of(bigtiff(&wider)), Some(a));
        // Not the classic file of the same entries.
        let classic: Vec<(u16, u16, u32, u32)> = base
            .iter()
            .map(|&(t, y, c, v)| (t, if y == 16 { 4 } else { y }, c as u32, v as u32))
            .collect();
        assert_ne!(of(tiff(&classic, &[], &[])), Some(a));
    }

    #[test]
    fn what_this_reader_does_not_take_has_no_digest() {
        let mut be = tiff(&BASE, &[], &[]);
        be[..2].copy_from_slice(b"MM");
        assert_eq!(of(be), None);
        let mut jpeg = BASE;
        jpeg[2].3 = 7;
        assert_eq!(of(tiff(&jpeg, &[], &[])), None);
        let mut sub = BASE.to_vec();
        sub.push((330, 4, 1, 8));
        assert_eq!(of(tiff(&sub, &[], &[])), None);
        let mut t = tiff(&BASE, &[], &[]);
        t.truncate(30);
        assert_eq!(of(t), None);
        // A value past the end of the file.
        let mut past = BASE.to_vec();
        past.push((42113, 2, 6, 100_000));
        assert_eq!(of(tiff(&past, &[], &[])), None);
        // A directory chain that loops on itself ends, refused.
        let mut lp = tiff(&BASE, &[], &[]);
        let at = 8 + 2 + 12 * BASE.len();
        lp[at..at + 4].copy_from_slice(&8u32.to_le_bytes());
        assert_eq!(of(lp), None);
    }

    #[test]
    fn a_file_with_any_name_gdal_could_read_beside_it_has_sidecars() {
        let dir = tempfile::tempdir().unwrap();
        let names = [
            "a.tif",
            "a_1.tif",
            "b.tif",
            "b.tif.aux.xml",
            "c.tif",
            "C.TFW",
            "d.tif",
            "d_rpc.txt",
            "e.tif",
            "e1.tif",
            "f.tif",
            "f.tif.msk",
        ];
        for n in names {
            std::fs::write(dir.path().join(n), b"").unwrap();
        }
        // `a_1.tif` is a file of the mosaic, not a sidecar of `a.tif`.
        let files: Vec<PathBuf> = ["a", "a_1", "b", "c", "d", "e", "f"]
            .iter()
            .map(|n| dir.path().join(format!("{n}.tif")))
            .collect();
        let refs: Vec<&Path> = files.iter().map(|p| p.as_path()).collect();
        let found = sidecars(&refs).unwrap();
        let names: Vec<Vec<String>> = found
            .iter()
            .map(|v| {
                v.iter()
                    .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
                    .collect()
            })
            .collect();
        let want: [&[&str]; 7] = [
            &[],
            &[],
            &["b.tif.aux.xml"],
            &["C.TFW"],
            &["d_rpc.txt"],
            &[],
            &["f.tif.msk"],
        ];
        assert_eq!(
            names,
            want.map(|w| w.iter().map(|s| s.to_string()).collect::<Vec<_>>())
        );
        let missing = dir.path().join("nowhere/a.tif");
        assert_eq!(sidecars(&[missing.as_path()]), None);
    }
}
