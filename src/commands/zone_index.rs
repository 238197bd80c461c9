//! The published GeoPackage's index in the `--state` folder: for each tile, the key its zones
//! had (`engine::zones::ZoneReuse`) and the ids of the zones touching it. With it a rerun
//! updates a copy of the published file — the zones near what changed deleted and written
//! again, every other one left as it is — in place of rebuilding and rewriting every zone.
//!
//! Why that is exact: a tile whose key is the one in the index (unchanged) has the pieces
//! the published file was made from. An interior zone of an unchanged tile is one of those
//! pieces; a zone across seams whose every tile, and every neighbour of those tiles, is
//! unchanged is joined from the same pieces across the same seams. The file holds either as a
//! new run would write it. Every other zone of the file is deleted, and every other zone of
//! this run written (`engine::zones::Zone::kept`): the two rules pick the same zones on both
//! sides, so the copy ends with the rows a new file would have.

use std::path::{Path, PathBuf};

use crate::algo::grid::{Rect, TileGrid};
use crate::algo::tile::{fnv, seal, unseal, DecodeError, Reader};
use crate::error::Result;
use crate::io::fingerprint::Fingerprint;

/// 01: the first.
const MAGIC: &[u8; 8] = b"LSZIDX01";

const FILE: &str = "zones-index.bin";

/// One tile of the index.
#[derive(Debug, Clone, PartialEq)]
pub struct IndexTile {
    /// The class window its zones were computed from, and their key.
    pub depends: Rect,
    pub key: u64,
    /// The zones touching it.
    pub zones: Vec<IndexZone>,
}

/// A zone of the index, in the list of each tile it touches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct IndexZone {
    pub id: u64,
    pub pixels: u64,
    /// Inside its tile's core (`engine::zones::Zone::interior`).
    pub interior: bool,
}

/// What the published zones file was written from.
#[derive(Debug, Clone, PartialEq)]
pub struct ZoneIndex {
    /// [`file_key`] of the run that wrote it.
    pub file_key: u64,
    /// The published file as it was once in place, and the XXH3 of its bytes: any other file
    /// there, or one that does not read back as written, is not updated.
    pub published: Fingerprint,
    pub digest: u64,
    pub tiles: Vec<IndexTile>,
}

/// The index of a zones file a run wrote, before the file is published: it describes a file
/// only once that file is in place ([`WrittenIndex::published_as`]).
pub struct WrittenIndex {
    pub file_key: u64,
    pub tiles: Vec<IndexTile>,
}

impl WrittenIndex {
    /// The index of the file now at `published` (its fingerprint and the XXH3 of its bytes).
    pub fn published_as(self, published: &Path) -> Result<ZoneIndex> {
        let digest = digest(published).ok_or_else(|| {
            crate::Error::Runtime(format!("reading {} back failed", published.display()))
        })?;
        Ok(ZoneIndex {
            file_key: self.file_key,
            published: Fingerprint::of(published)?,
            digest,
            tiles: self.tiles,
        })
    }
}

/// What a zones file's features depend on besides the tiles' pieces: the grid, how pixels
/// land on the map and in WGS 84 (geotransform, CRS, this build of the tool and GDAL, which
/// names PROJ's), the layers' metadata (the run's parameters).
pub fn file_key(
    grid: &TileGrid,
    (geo_transform, srs): (&[f64; 6], Option<&str>),
    metadata: &[(String, String)],
) -> u64 {
    let mut h = fnv(0x005a_1de5_eed5, crate::VERSION.as_bytes());
    for v in [grid.width(), grid.height(), grid.tile_size()] {
        h = fnv(h, &(v as u64).to_le_bytes());
    }
    for v in geo_transform {
        h = fnv(h, &v.to_bits().to_le_bytes());
    }
    let text = serde_json::to_vec(&(
        srs,
        metadata,
        gdal::version::version_info("RELEASE_NAME"),
        gdal::version::version_info("BUILD_INFO"),
    ))
    .expect("serialises");
    fnv(h, &text)
}

fn path(state_dir: &Path) -> PathBuf {
    state_dir.join(FILE)
}

/// The XXH3 of a file's bytes (about 10 ms for a 59 MB GeoPackage in the page cache).
fn digest(path: &Path) -> Option<u64> {
    crate::commands::kept_classes::digest(path)
        .ok()
        .map(|(_, d)| d)
}

impl ZoneIndex {
    /// The index kept in `state_dir`, if there is one that reads back intact.
    pub fn load(state_dir: &Path) -> Option<ZoneIndex> {
        let bytes = std::fs::read(path(state_dir)).ok()?;
        Self::decode(&bytes).ok()
    }

    /// Writes the index into `state_dir`, atomically.
    pub fn save(&self, state_dir: &Path) -> Result<()> {
        crate::engine::atomic::write(&path(state_dir), &self.encode())
    }

    /// Removes the kept index (the zones file published now is not one it describes).
    pub fn remove(state_dir: &Path) -> Result<()> {
        match std::fs::remove_file(path(state_dir)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(crate::Error::io(
                format!("removing {}", path(state_dir).display()),
                e,
            )),
            _ => Ok(()),
        }
    }

    /// Whether the file at `published` can be updated by a run of `file_key` on `grid`: it is
    /// the file this index was written for, the run's features depend on what its did, the
    /// grid has as many tiles, and a zone's envelope is its box's corners (a north-up
    /// geotransform; a rotated one would need every vertex).
    pub fn updates(&self, published: &Path, file_key: u64, grid: &TileGrid, gt: &[f64; 6]) -> bool {
        self.file_key == file_key
            && self.tiles.len() == grid.len()
            && gt[2] == 0.0
            && gt[4] == 0.0
            && Fingerprint::of(published).is_ok_and(|f| f == self.published)
            && digest(published).is_some_and(|d| d == self.digest)
    }

    /// Per tile, whether it has the key of the index (`key(index, depends)` gives this run's
    /// key of a tile's zones computed from `depends`): `engine::zones::ZoneRun::unchanged`.
    pub fn unchanged(&self, key: impl Fn(usize, Rect) -> u64) -> Vec<bool> {
        self.tiles
            .iter()
            .enumerate()
            .map(|(i, t)| key(i, t.depends) == t.key)
            .collect()
    }

    /// The ids of the published zones a run with `unchanged` tiles does not keep (deleted from
    /// the copy: an interior zone of a changed tile, a zone across seams touching a changed
    /// tile or a neighbour of one), and the share of the published zones' pixels they hold.
    pub fn deleted(&self, grid: &TileGrid, unchanged: &[bool]) -> (Vec<u64>, f64) {
        let near_change = |i: usize| !unchanged[i] || grid.around(i).any(|n| !unchanged[n]);
        let unique = |zones: &mut Vec<IndexZone>| {
            zones.sort_unstable();
            zones.dedup();
        };
        let mut all: Vec<IndexZone> = self.tiles.iter().flat_map(|t| t.zones.clone()).collect();
        unique(&mut all);
        let mut gone: Vec<IndexZone> = Vec::new();
        for (i, t) in self.tiles.iter().enumerate() {
            let (changed, near) = (!unchanged[i], near_change(i));
            let dropped = t.zones.iter().filter(|z| match z.interior {
                true => changed,
                false => near,
            });
            gone.extend(dropped);
        }
        unique(&mut gone);
        let px = |z: &[IndexZone]| z.iter().map(|z| z.pixels as f64).sum::<f64>();
        let share = match px(&all) {
            0.0 => 0.0,
            total => px(&gone) / total,
        };
        (gone.into_iter().map(|z| z.id).collect(), share)
    }

    fn encode(&self) -> Vec<u8> {
        let p = &self.published;
        let mut v: Vec<u64> = vec![
            self.file_key,
            p.len,
            p.mtime_ns as u64,
            (p.mtime_ns >> 64) as u64,
            p.ctime_ns as u64,
            (p.ctime_ns >> 64) as u64,
            p.ino,
            self.digest,
            self.tiles.len() as u64,
        ];
        for t in &self.tiles {
            let d = t.depends;
            v.extend([d.x, d.y, d.w, d.h].map(|x| x as u64));
            v.push(t.key);
            v.push(t.zones.len() as u64);
            v.extend(
                t.zones
                    .iter()
                    .flat_map(|z| [z.id, z.pixels << 1 | u64::from(z.interior)]),
            );
        }
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        seal(MAGIC, &bytes)
    }

    fn decode(bytes: &[u8]) -> std::result::Result<ZoneIndex, DecodeError> {
        let b = unseal(MAGIC, bytes)?;
        let mut r = Reader { b: &b, at: 0 };
        let h = r.u64s(9)?;
        let wide = |lo: u64, hi: u64| i128::from(lo) | i128::from(hi as i64) << 64;
        let published = Fingerprint {
            len: h[1],
            mtime_ns: wide(h[2], h[3]),
            ctime_ns: wide(h[4], h[5]),
            ino: h[6],
        };
        let n = usize::try_from(h[8]).map_err(|_| DecodeError::Malformed("tiles"))?;
        let mut tiles = Vec::new();
        for _ in 0..n {
            let t = r.u64s(6)?;
            let u = |x: u64| usize::try_from(x).map_err(|_| DecodeError::Malformed("window"));
            let depends = Rect {
                x: u(t[0])?,
                y: u(t[1])?,
                w: u(t[2])?,
                h: u(t[3])?,
            };
            let count = usize::try_from(t[5]).map_err(|_| DecodeError::Malformed("zones"))?;
            let pairs = r.u64s(
                count
                    .checked_mul(2)
                    .ok_or(DecodeError::Malformed("zones"))?,
            )?;
            tiles.push(IndexTile {
                depends,
                key: t[4],
                zones: pairs
                    .chunks_exact(2)
                    .map(|p| IndexZone {
                        id: p[0],
                        pixels: p[1] >> 1,
                        interior: p[1] & 1 == 1,
                    })
                    .collect(),
            });
        }
        if r.at != b.len() {
            return Err(DecodeError::Malformed("trailing bytes"));
        }
        Ok(ZoneIndex {
            file_key: h[0],
            published,
            digest: h[7],
            tiles,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index(grid: &TileGrid) -> ZoneIndex {
        ZoneIndex {
            file_key: 7,
            published: Fingerprint {
                len: 10,
                mtime_ns: -3,
                ctime_ns: 1 << 70,
                ino: 9,
            },
            digest: 11,
            tiles: (0..grid.len())
                .map(|i| IndexTile {
                    depends: Rect {
                        x: i,
                        y: 1,
                        w: 2,
                        h: 3,
                    },
                    key: 100 + i as u64,
                    // Zone 10 i + k, k + 1 pixels; every other one interior.
                    zones: (0..i as u64 % 3)
                        .map(|k| IndexZone {
                            id: 10 * i as u64 + k,
                            pixels: k + 1,
                            interior: k % 2 == 0,
                        })
                        .collect(),
                })
                .collect(),
        }
    }

    #[test]
    fn an_index_reads_back_as_written_and_a_damaged_one_not_at_all() {
        let grid = TileGrid::new(40, 30, 10).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let ix = index(&grid);
        assert!(ix.tiles.iter().any(|t| t.zones.iter().any(|z| z.interior)));
        ix.save(dir.path()).unwrap();
        assert_eq!(ZoneIndex::load(dir.path()), Some(ix));
        let p = path(dir.path());
        let mut bytes = std::fs::read(&p).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&p, &bytes).unwrap();
        assert_eq!(ZoneIndex::load(dir.path()), None);
        ZoneIndex::remove(dir.path()).unwrap();
        ZoneIndex::remove(dir.path()).unwrap();
        assert_eq!(ZoneIndex::load(dir.path()), None);
    }

    /// The file an index was written for is updated; another file, one whose bytes no longer
    /// read back as they were (even under the same fingerprint), another run's key, another
    /// grid or a rotated geotransform: not.
    #[test]
    fn only_the_file_written_for_reading_back_the_same_is_updated() {
        let grid = TileGrid::new(40, 30, 10).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("z.gpkg");
        std::fs::write(&f, b"the zones as published").unwrap();
        let gt = [0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
        let (file_key, tiles) = (7, index(&grid).tiles);
        let ix = WrittenIndex { file_key, tiles }.published_as(&f).unwrap();
        assert!(ix.updates(&f, 7, &grid, &gt));
        assert!(!ix.updates(&f, 8, &grid, &gt), "another key");
        assert!(!ix.updates(&f, 7, &TileGrid::new(40, 30, 20).unwrap(), &gt));
        assert!(!ix.updates(&f, 7, &grid, &[0.0, 1.0, 0.1, 0.0, 0.0, -1.0]));
        assert!(!ix.updates(&dir.path().join("other.gpkg"), 7, &grid, &gt));
        std::fs::write(&f, b"the zones as published!").unwrap();
        assert!(!ix.updates(&f, 7, &grid, &gt), "another fingerprint");
        // Damaged in place with the fingerprint it was published with (bit rot): its bytes.
        std::fs::write(&f, b"the zones as publisheD").unwrap();
        let mut same_print = ix.clone();
        same_print.published = Fingerprint::of(&f).unwrap();
        assert!(!same_print.updates(&f, 7, &grid, &gt), "bytes changed");
    }

    /// One tile's key changed: its zones are deleted, and the zones across seams of its eight
    /// neighbours, not their interior ones; with the share of the pixels deleted.
    #[test]
    fn a_changed_tile_drops_its_zones_and_its_neighbours_seam_zones() {
        let grid = TileGrid::new(50, 40, 10).unwrap(); // 5 × 4 tiles
        let ix = index(&grid);
        let changed = grid.index(crate::algo::grid::TileId { row: 1, col: 3 });
        let unchanged = ix.unchanged(|i, d| {
            assert_eq!(
                d, ix.tiles[i].depends,
                "keyed over the window it was computed from"
            );
            if i == changed {
                0
            } else {
                100 + i as u64
            }
        });
        assert_eq!(unchanged.iter().filter(|&&u| !u).count(), 1);
        let mut gone = Vec::new();
        for i in 0..grid.len() {
            let id = grid.id(i);
            let near = id.row <= 2 && id.col >= 2;
            for z in &ix.tiles[i].zones {
                if i == changed || (near && !z.interior) {
                    gone.push(*z);
                }
            }
        }
        let all: Vec<IndexZone> = ix.tiles.iter().flat_map(|t| t.zones.clone()).collect();
        assert!(gone.iter().any(|z| z.interior) && gone.len() < all.len());
        let px = |z: &[IndexZone]| z.iter().map(|z| z.pixels).sum::<u64>() as f64;
        let (ids, share) = ix.deleted(&grid, &unchanged);
        assert_eq!(ids, gone.iter().map(|z| z.id).collect::<Vec<_>>());
        assert_eq!(share, px(&gone) / px(&all));
        assert_eq!(ix.deleted(&grid, &vec![true; grid.len()]), (vec![], 0.0));
    }
}
