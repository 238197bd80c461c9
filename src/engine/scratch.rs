//! Where first-pass results wait for the second pass: in memory (tests) or one small,
//! checksummed file per tile (bounded memory; reusable across runs with `--state`).

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use crate::algo::classify::Classified;
use crate::algo::grid::TileGrid;
use crate::algo::mask::class;
use crate::algo::rim::{self, Rim};
use crate::algo::tile::{seal, unseal, FirstPass, TileHead};
use crate::engine::Scratch;
use crate::error::{Error, Result};

#[derive(Default)]
pub struct MemoryScratch {
    tiles: Mutex<std::collections::HashMap<usize, Vec<u8>>>,
}

impl Scratch for MemoryScratch {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()> {
        let bytes = fp.encode();
        self.tiles
            .lock()
            .expect("scratch lock")
            .insert(tile_index, bytes);
        Ok(())
    }
    fn get(&self, tile_index: usize) -> Result<FirstPass> {
        let tiles = self.tiles.lock().expect("scratch lock");
        let bytes = tiles
            .get(&tile_index)
            .ok_or_else(|| Error::Internal(format!("tile {tile_index} missing from scratch")))?;
        FirstPass::decode(bytes).map_err(|source| Error::Scratch {
            path: PathBuf::from(format!("<memory tile {tile_index}>")),
            source,
        })
    }
}

/// Scratch as one small file per tile in a directory.
///
/// With input keys (`--state`, see `state::tile_keys`) each file starts with its tile's key,
/// and [`Scratch::reuse`] hands back a tile kept from an earlier run when the key still
/// matches. Files are written under a temporary name and renamed, so a killed run leaves only
/// whole files; a torn or corrupted one fails its checksum and is recomputed, never trusted.
pub struct DirScratch {
    dir: PathBuf,
    keys: Option<Keys>,
}

/// The input keys of a [`DirScratch`] kept across runs.
struct Keys {
    /// Each tile's input key, once known: from the start when keys cover the padded window's
    /// files; with rims, when its neighbours' rims are known (or when it is computed).
    input: Vec<OnceLock<u64>>,
    rims: Option<Rims>,
}

/// Tiles keyed by their core's files and the values of their ring (`algo::rim`).
struct Rims {
    grid: TileGrid,
    /// Each tile's core key (`state::core_keys`).
    core: Vec<u64>,
    /// The digests of each tile's rim valid for this run: kept from an earlier run under the
    /// same core key, or made by this run's first pass.
    digests: Vec<OnceLock<[u64; 8]>>,
}

/// Bytes of the files directly in `dir`.
pub fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok()?.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

/// 1: `core key, seal(w, h, tag, values)` (`Rim::encode`).
const RIM_MAGIC: &[u8; 8] = b"LSRIM001";

impl DirScratch {
    /// A scratch for this run only.
    pub fn new(dir: impl Into<PathBuf>) -> Result<Self> {
        Self::create(dir.into(), None)
    }
    /// A scratch whose tiles carry input keys (`state::tile_keys`) and can be reused by later
    /// runs.
    pub fn with_keys(dir: impl Into<PathBuf>, keys: Vec<u64>) -> Result<Self> {
        let input = keys.into_iter().map(OnceLock::from).collect();
        Self::create(dir.into(), Some(Keys { input, rims: None }))
    }
    /// A scratch whose tiles are keyed by their core keys (`state::core_keys`) and the rims
    /// of their neighbours, kept beside them (`tile-N.rim`). Reads every kept rim.
    pub fn with_rims(dir: impl Into<PathBuf>, grid: TileGrid, core: Vec<u64>) -> Result<Self> {
        let mut s = Self::create(dir.into(), None)?;
        use rayon::prelude::*;
        let digests = (0..grid.len())
            .into_par_iter()
            .map(|i| {
                let cell = OnceLock::new();
                if let Some(r) = s.load_rim(i, core[i], &grid) {
                    let _ = cell.set(r.digests());
                }
                cell
            })
            .collect();
        let input = (0..grid.len()).map(|_| OnceLock::new()).collect();
        s.keys = Some(Keys {
            input,
            rims: Some(Rims {
                grid,
                core,
                digests,
            }),
        });
        Ok(s)
    }
    fn create(dir: PathBuf, keys: Option<Keys>) -> Result<Self> {
        std::fs::create_dir_all(&dir)
            .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
        Ok(DirScratch { dir, keys })
    }
    pub fn path(&self, tile_index: usize) -> PathBuf {
        self.dir.join(format!("tile-{tile_index:08}.bin"))
    }
    /// Where tile `tile_index`'s classes are kept for the next run (`--state` only).
    pub fn classes_path(&self, tile_index: usize) -> PathBuf {
        self.dir.join(format!("tile-{tile_index:08}.cls"))
    }
    /// Where tile `tile_index`'s rim is kept (`--state` with rims only).
    pub fn rim_path(&self, tile_index: usize) -> PathBuf {
        self.dir.join(format!("tile-{tile_index:08}.rim"))
    }
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    /// Every tile's input key, once the run has settled them all (after its first pass);
    /// `None` before, or without keys.
    pub fn input_keys(&self) -> Option<Vec<u64>> {
        let keys = self.keys.as_ref()?;
        (0..keys.input.len()).map(|i| self.key(i)).collect()
    }
    /// Tile `i`'s input key, when it is known.
    fn key(&self, i: usize) -> Option<u64> {
        let keys = self.keys.as_ref()?;
        if let Some(k) = keys.input[i].get() {
            return Some(*k);
        }
        let r = keys.rims.as_ref()?;
        let id = r.grid.id(i);
        let mut pieces = [None; 8];
        for (d, p) in pieces.iter_mut().enumerate() {
            let (dr, dc) = rim::DIRS[d];
            if let Some(n) = r.grid.neighbour(id, dr, dc) {
                *p = Some(r.digests[r.grid.index(n)].get()?[rim::opposite(d)]);
            }
        }
        Some(*keys.input[i].get_or_init(|| rim_key(r.core[i], rim::ring_digest(pieces))))
    }
    /// Tile `i`'s rim as kept under core key `core`, if it reads back whole and fits the grid.
    fn load_rim(&self, i: usize, core: u64, grid: &TileGrid) -> Option<Rim> {
        let bytes = std::fs::read(self.rim_path(i)).ok()?;
        if bytes.len() < 8 || bytes[..8] != core.to_le_bytes() {
            return None;
        }
        let rim = Rim::decode(&unseal(RIM_MAGIC, &bytes[8..]).ok()?)?;
        let c = grid.core(grid.id(i));
        (rim.w == c.w && rim.h == c.h).then_some(rim)
    }
    /// Reads a tile's file and returns it with the key prefix checked and its length; `None`
    /// when the file is missing or was made from other inputs. A plain read, not a memory
    /// map: the file is a few compressed kilobytes that are decompressed at once anyway.
    fn load(&self, tile_index: usize) -> Result<Option<(PathBuf, Vec<u8>, usize)>> {
        let path = self.path(tile_index);
        // Without keys, the file has no key prefix; with keys, an unknown key keeps nothing.
        let key = match &self.keys {
            None => None,
            Some(_) => match self.key(tile_index) {
                Some(k) => Some(k),
                None => return Ok(None),
            },
        };
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(format!("reading {}", path.display()), e)),
        };
        match key {
            None => Ok(Some((path, bytes, 0))),
            Some(k) if bytes.len() >= 8 && bytes[..8] == k.to_le_bytes() => {
                Ok(Some((path, bytes, 8)))
            }
            Some(_) => Ok(None),
        }
    }
}

/// A tile's input key with rims: its core key and the digest of its ring.
fn rim_key(core: u64, ring: u64) -> u64 {
    crate::algo::tile::fnv(core, &ring.to_le_bytes())
}

impl Scratch for DirScratch {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()> {
        let mut bytes = match &self.keys {
            None => Vec::new(),
            Some(_) => self
                .key(tile_index)
                .ok_or_else(|| {
                    Error::Internal(format!("tile {tile_index} kept before its key was known"))
                })?
                .to_le_bytes()
                .to_vec(),
        };
        bytes.extend_from_slice(&fp.encode());
        crate::engine::atomic::write(&self.path(tile_index), &bytes)
    }
    fn get(&self, tile_index: usize) -> Result<FirstPass> {
        let (path, map, skip) = self.load(tile_index)?.ok_or_else(|| {
            Error::Runtime(format!(
                "scratch tile {} is missing or stale",
                self.path(tile_index).display()
            ))
        })?;
        FirstPass::decode(&map[skip..]).map_err(|source| Error::Scratch { path, source })
    }
    fn kept_classes(&self, tile_index: usize, verdicts: u64) -> Option<Classified> {
        let key = self.key(tile_index)?;
        let bytes = std::fs::read(self.classes_path(tile_index)).ok()?;
        if bytes.len() < 8 || bytes[..8] != key.to_le_bytes() {
            return None;
        }
        decode_classes(&bytes[8..], verdicts)
    }
    fn keep_classes(&self, tile_index: usize, verdicts: u64, c: &Classified) -> Result<()> {
        if self.keys.is_none() {
            return Ok(());
        }
        let key = self
            .key(tile_index)
            .ok_or_else(|| Error::Internal(format!("tile {tile_index} has no key in pass 2")))?;
        let mut bytes = key.to_le_bytes().to_vec();
        bytes.extend_from_slice(&encode_classes(verdicts, c));
        crate::engine::atomic::write(&self.classes_path(tile_index), &bytes)
    }
    fn reuse(&self, tile_index: usize) -> Option<TileHead> {
        let keys = self.keys.as_ref()?;
        // With rims, a tile whose own rim is not kept is computed again: its neighbours'
        // keys need it.
        if let Some(r) = &keys.rims {
            r.digests[tile_index].get()?;
        }
        let (_, bytes, skip) = self.load(tile_index).ok()??;
        // The head decoded, the cells (most of the file) only checksummed: pass 2 decodes them.
        FirstPass::decode_head_checked(&bytes[skip..]).ok()
    }
    fn waits(&self, tile_index: usize) -> bool {
        let Some(r) = self.keys.as_ref().and_then(|k| k.rims.as_ref()) else {
            return false;
        };
        r.digests[tile_index].get().is_some() && self.key(tile_index).is_none()
    }
    fn rim_sides(&self, tile_index: usize) -> u8 {
        let Some(r) = self.keys.as_ref().and_then(|k| k.rims.as_ref()) else {
            return 0;
        };
        let id = r.grid.id(tile_index);
        let kept = |&(dr, dc): &(isize, isize)| {
            r.grid
                .neighbour(id, dr, dc)
                .is_some_and(|n| r.digests[r.grid.index(n)].get().is_some())
        };
        (0..rim::DIRS.len())
            .filter(|&d| kept(&rim::DIRS[d]))
            .fold(0, |sides, d| sides | 1 << d)
    }
    fn neighbour_rims(&self, tile_index: usize, sides: u8) -> Result<[Option<Rim>; 8]> {
        let r = self
            .keys
            .as_ref()
            .and_then(|k| k.rims.as_ref())
            .ok_or_else(|| Error::Internal("rims asked of a scratch without them".into()))?;
        let id = r.grid.id(tile_index);
        let mut out: [Option<Rim>; 8] = Default::default();
        for (d, o) in out.iter_mut().enumerate() {
            let (dr, dc) = rim::DIRS[d];
            let Some(n) = r.grid.neighbour(id, dr, dc).filter(|_| sides & 1 << d != 0) else {
                continue;
            };
            let j = r.grid.index(n);
            let rim = self
                .load_rim(j, r.core[j], &r.grid)
                .filter(|rim| r.digests[j].get() == Some(&rim.digests()))
                .ok_or_else(|| {
                    Error::Runtime(format!(
                        "{} changed or vanished during the run: is another process writing the state?",
                        self.rim_path(j).display()
                    ))
                })?;
            *o = Some(rim);
        }
        Ok(out)
    }
    fn keeps_rims(&self) -> bool {
        self.keys.as_ref().is_some_and(|k| k.rims.is_some())
    }
    fn stamp(&self, tile_index: usize, verdicts: u64) -> Option<u64> {
        let key = self.key(tile_index)?;
        Some(crate::algo::tile::fnv(
            crate::algo::tile::fnv(key, b"classes"),
            &verdicts.to_le_bytes(),
        ))
    }
    fn put_rim(&self, tile_index: usize, rim: &Rim, ring: u64) -> Result<()> {
        let Some(keys) = &self.keys else {
            return Ok(());
        };
        let Some(r) = &keys.rims else {
            return Ok(());
        };
        let core = r.core[tile_index];
        let key = rim_key(core, ring);
        if *keys.input[tile_index].get_or_init(|| key) != key {
            return Err(Error::Internal(format!(
                "tile {tile_index}'s ring differs from its neighbours' rims"
            )));
        }
        let mut bytes = core.to_le_bytes().to_vec();
        bytes.extend_from_slice(&seal(RIM_MAGIC, &rim.encode()));
        crate::engine::atomic::write(&self.rim_path(tile_index), &bytes)?;
        let _ = r.digests[tile_index].set(rim.digests());
        Ok(())
    }
}

/// 2: no stored counts (they are counted from the classes); 1: classes by `mask::final_class`.
/// A change to what a tile's classes are made of must bump it, so that classes kept by an
/// older build are recomputed.
const CLASSES_MAGIC: &[u8; 8] = b"LSCLASS2";

/// `seal(verdicts, classes)`: a tile's kept classes.
fn encode_classes(verdicts: u64, c: &Classified) -> Vec<u8> {
    let mut b = Vec::with_capacity(8 + c.classes.len());
    b.extend_from_slice(&verdicts.to_le_bytes());
    b.extend_from_slice(&c.classes);
    seal(CLASSES_MAGIC, &b)
}

/// The classes [`encode_classes`] kept, when they were kept under `verdicts` and pass their
/// checksum; `None` otherwise (then they are computed again).
fn decode_classes(bytes: &[u8], verdicts: u64) -> Option<Classified> {
    let mut classes = unseal(CLASSES_MAGIC, bytes).ok()?;
    if classes.len() < 8 || classes[..8] != verdicts.to_le_bytes() {
        return None;
    }
    // In place: a copy was a fresh megabyte (page faults) per kept tile.
    classes.drain(..8);
    let mut counts = [0u64; class::COUNT];
    class::count_into(&mut counts, &classes);
    Some(Classified { classes, counts })
}
