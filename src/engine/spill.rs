//! The parts of zones still open across seams, held by the zones pass until the stitcher says
//! their zone is whole: statistics always in memory, outline pieces in memory up to a budget
//! and beyond it in an unnamed file beside the zones file being written. The outline pieces of
//! the zones open across the rows being read follow the raster's width and the zones' shapes
//! (on a 4 × 4 mosaic of the benchmark pair, four zones of 50 Mpx each, ~100 MB of pieces),
//! so without the file the pass's memory would follow them too.
//!
//! A piece read back goes through a checksum (`zone_codec::encode_outline`); the space it took
//! is given back to the filesystem (a punched hole), so the file holds only open pieces.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use rustc_hash::FxHashMap as HashMap;

use crate::algo::outline::Outline;
use crate::algo::zone_codec::{decode_outline, encode_outline};
use crate::algo::zones::{ZonePart, ZoneStats};
use crate::error::{Error, Result};

/// Bytes of outline pieces kept in memory before pieces go to the file: small enough not to
/// show in the pass's peak, large enough that a raster with modest zones never spills.
pub const BUDGET: usize = 16 << 20;

/// The open parts, by stitch node.
pub struct OpenParts {
    parts: HashMap<u32, Held>,
    /// Bytes of the pieces in memory ([`outline_bytes`]).
    resident: usize,
    /// The folder pieces go to beyond how many bytes of them stay in memory; `None`: never
    /// spill (tests, in-memory runs).
    spill_to: Option<(PathBuf, usize)>,
    file: Option<SpillFile>,
}

struct Held {
    stats: ZoneStats,
    /// Bytes of the piece in memory, whichever place it is in now.
    bytes: usize,
    piece: Piece,
}

enum Piece {
    Memory(Outline),
    Disk { at: u64, len: usize },
}

struct SpillFile {
    file: File,
    /// Where the next piece goes: also every byte written so far (pieces are only appended).
    end: u64,
    /// Bytes written and not read back yet, and the most there ever were (`-v`).
    live: u64,
    peak: u64,
}

/// What the spill file saw over a pass (`-v`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SpillStats {
    pub written: u64,
    pub peak: u64,
}

impl OpenParts {
    /// Open parts spilling into a file in `dir` beyond `budget` bytes in memory, given
    /// `Some((dir, budget))`; never with `None`.
    pub fn new(spill_to: Option<(&Path, usize)>) -> OpenParts {
        OpenParts {
            parts: HashMap::default(),
            resident: 0,
            spill_to: spill_to.map(|(d, b)| (d.to_path_buf(), b)),
            file: None,
        }
    }

    pub fn len(&self) -> usize {
        self.parts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.parts.is_empty()
    }

    /// Holds `part` as `node`'s, in memory while the budget allows.
    pub fn insert(&mut self, node: u32, part: ZonePart) -> Result<()> {
        if self.parts.contains_key(&node) {
            return Err(Error::Internal(format!("zone part {node} held twice")));
        }
        let bytes = outline_bytes(&part.outline);
        let piece = match &self.spill_to {
            Some((_, budget)) if self.resident + bytes > *budget => self.spill(&part.outline)?,
            _ => {
                self.resident += bytes;
                Piece::Memory(part.outline)
            }
        };
        let held = Held {
            stats: part.stats,
            bytes,
            piece,
        };
        self.parts.insert(node, held);
        Ok(())
    }

    /// Appends `outline` to the spill file (made on the first piece).
    fn spill(&mut self, outline: &Outline) -> Result<Piece> {
        let f = match (&mut self.file, &self.spill_to) {
            (Some(f), _) => f,
            (file, Some((dir, _))) => {
                let made = tempfile::tempfile_in(dir)
                    .map_err(|e| Error::io(format!("a spill file in {}", dir.display()), e))?;
                file.insert(SpillFile {
                    file: made,
                    end: 0,
                    live: 0,
                    peak: 0,
                })
            }
            (None, None) => return Err(Error::Internal("spilling without a folder".into())),
        };
        let data = encode_outline(outline);
        f.file
            .write_all_at(&data, f.end)
            .map_err(|e| Error::io("writing the zones' spill file", e))?;
        let at = f.end;
        f.end += data.len() as u64;
        f.live += data.len() as u64;
        f.peak = f.peak.max(f.live);
        Ok(Piece::Disk {
            at,
            len: data.len(),
        })
    }

    /// Bytes in memory the outline pieces of `nodes` take (what building their zone holds).
    pub fn bytes(&self, nodes: &[u32]) -> usize {
        nodes
            .iter()
            .filter_map(|n| self.parts.get(n))
            .map(|h| h.bytes)
            .sum()
    }

    /// The parts of `nodes` taken out and merged: statistics and outline pieces, in node order.
    pub fn take(&mut self, nodes: &[u32]) -> Result<(ZoneStats, Outline)> {
        let mut stats: Option<ZoneStats> = None;
        let mut outline = Outline::default();
        for node in nodes {
            let held = self
                .parts
                .remove(node)
                .ok_or_else(|| Error::Internal(format!("zone part {node} is not open")))?;
            match &mut stats {
                Some(s) => s.merge(&held.stats),
                None => stats = Some(held.stats),
            }
            let piece = match held.piece {
                Piece::Memory(o) => {
                    self.resident -= held.bytes;
                    o
                }
                Piece::Disk { at, len } => self.read_back(at, len)?,
            };
            outline.append(piece);
        }
        let stats = stats.ok_or_else(|| Error::Internal("a zone without parts".into()))?;
        Ok((stats, outline))
    }

    fn read_back(&mut self, at: u64, len: usize) -> Result<Outline> {
        let f = self
            .file
            .as_mut()
            .ok_or_else(|| Error::Internal("a spilled zone part without a file".into()))?;
        let mut data = vec![0u8; len];
        f.file
            .read_exact_at(&mut data, at)
            .map_err(|e| Error::io("reading the zones' spill file", e))?;
        // Only open pieces keep their space; where holes cannot be punched the file just
        // grows to what was spilled over the pass.
        let _ = rustix::fs::fallocate(
            &f.file,
            rustix::fs::FallocateFlags::PUNCH_HOLE | rustix::fs::FallocateFlags::KEEP_SIZE,
            at,
            len as u64,
        );
        f.live -= len as u64;
        decode_outline(&data).map_err(|e| {
            Error::Runtime(format!(
                "the zones' spill file did not read back as written ({e}): the disk under the \
                 work directory is failing"
            ))
        })
    }

    /// What went through the spill file.
    pub fn stats(&self) -> SpillStats {
        self.file
            .as_ref()
            .map_or(SpillStats::default(), |f| SpillStats {
                written: f.end,
                peak: f.peak,
            })
    }
}

/// Bytes an outline takes in memory: its vertices and each vector's header.
pub fn outline_bytes(o: &Outline) -> usize {
    let vec = std::mem::size_of::<Vec<u32>>();
    let pt = std::mem::size_of::<crate::algo::outline::Pt>();
    let rings: usize = o.rings.iter().map(|r| vec + r.len() * pt).sum();
    let chains: usize = o
        .chains
        .iter()
        .map(|c| std::mem::size_of_val(c) + c.pts.len() * pt)
        .sum();
    rings + chains
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::outline::{Chain, Dir};

    fn part(i: u32, n: usize) -> ZonePart {
        let ring: Vec<_> = (0..n as u32).map(|k| (i + k, 2 * k)).collect();
        ZonePart {
            stats: ZoneStats {
                first: (i, 0),
                pixels: u64::from(i) + 1,
                sum_col: 0.5,
                sum_row: f64::from(i),
                slope_sum: 1 << 40,
                slope_max: f64::from(i),
                max_d2: 2.0,
                touchdown: (i, 1),
                bbox: [i, 0, i + 2, 5],
            },
            outline: Outline {
                rings: vec![ring.clone(), ring[..n / 2].to_vec()],
                chains: vec![Chain {
                    pts: ring,
                    first: Dir::S,
                    next: Dir::W,
                }],
            },
        }
    }

    /// Holds 20 parts under `budget`, takes them back in pairs; returns what came back, the
    /// spill's counts and the file's allocated bytes once every part was taken.
    fn round_trip(budget: usize) -> (Vec<(ZoneStats, Outline)>, SpillStats, Option<u64>) {
        let dir = tempfile::tempdir().unwrap();
        let mut open = OpenParts::new(Some((dir.path(), budget)));
        for i in 0..20 {
            open.insert(i, part(i, 1000 + i as usize)).unwrap();
        }
        assert!(open.insert(3, part(3, 10)).is_err(), "a node held twice");
        let back: Vec<_> = (0..10)
            .map(|k| open.take(&[2 * k + 1, 2 * k]).unwrap())
            .collect();
        assert!(open.is_empty());
        assert!(open.take(&[0]).is_err(), "a part taken twice");
        let allocated = open.file.as_ref().map(|f| {
            use std::os::unix::fs::MetadataExt;
            f.file.metadata().unwrap().blocks() * 512
        });
        (back, open.stats(), allocated)
    }

    #[test]
    fn parts_come_back_merged_in_node_order_whether_spilled_or_not() {
        let (kept, none, _) = round_trip(usize::MAX);
        assert_eq!(none, SpillStats::default());
        for k in 0..10u32 {
            let (a, b) = (
                part(2 * k + 1, 1001 + 2 * k as usize),
                part(2 * k, 1000 + 2 * k as usize),
            );
            let mut stats = a.stats;
            stats.merge(&b.stats);
            let mut outline = a.outline;
            outline.append(b.outline);
            assert!(kept[k as usize] == (stats, outline), "pair {k}");
        }
        // Some in memory and some on disk, or all on disk: the same parts.
        let one = outline_bytes(&part(0, 1000).outline);
        for budget in [5 * one, 0] {
            let (spilled, s, allocated) = round_trip(budget);
            assert!(spilled == kept, "budget {budget}");
            assert!(s.written > 0 && s.peak <= s.written);
            if budget == 0 {
                assert_eq!(s.peak, s.written, "nothing taken before all were held");
            }
            // Holes punched as parts were taken (tmpfs, ext4, xfs): nearly nothing left.
            assert!(
                allocated.unwrap() < s.written / 4,
                "{allocated:?} of {}",
                s.written
            );
        }
    }

    #[test]
    fn a_damaged_spill_file_is_an_error_not_a_zone() {
        let dir = tempfile::tempdir().unwrap();
        let mut open = OpenParts::new(Some((dir.path(), 0)));
        open.insert(0, part(0, 500)).unwrap();
        let f = open.file.as_ref().unwrap();
        f.file.write_all_at(&[0xff; 4], 100).unwrap();
        let err = open.take(&[0]).unwrap_err().to_string();
        assert!(err.contains("did not read back"), "{err}");
    }
}
