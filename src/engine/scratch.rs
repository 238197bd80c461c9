//! Where first-pass results wait for the second pass: in memory (tests) or one small,
//! checksummed file per tile (bounded memory; reusable across runs with `--state`).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::algo::classify::Classified;
use crate::algo::mask::class;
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
    keys: Option<Vec<u64>>,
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

impl DirScratch {
    /// A scratch for this run only.
    pub fn new(dir: impl Into<PathBuf>) -> Result<Self> {
        Self::create(dir.into(), None)
    }
    /// A scratch whose tiles carry input keys and can be reused by later runs.
    pub fn with_keys(dir: impl Into<PathBuf>, keys: Vec<u64>) -> Result<Self> {
        Self::create(dir.into(), Some(keys))
    }
    fn create(dir: PathBuf, keys: Option<Vec<u64>>) -> Result<Self> {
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
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    /// Reads a tile's file and returns it with the key prefix checked and its length; `None`
    /// when the file is missing or was made from other inputs. A plain read, not a memory
    /// map: the file is a few compressed kilobytes that are decompressed at once anyway.
    fn load(&self, tile_index: usize) -> Result<Option<(PathBuf, Vec<u8>, usize)>> {
        let path = self.path(tile_index);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(format!("reading {}", path.display()), e)),
        };
        let skip = match &self.keys {
            None => 0,
            Some(keys) => {
                if bytes.len() < 8 || bytes[..8] != keys[tile_index].to_le_bytes() {
                    return Ok(None);
                }
                8
            }
        };
        Ok(Some((path, bytes, skip)))
    }
}

impl Scratch for DirScratch {
    fn put(&self, tile_index: usize, fp: &FirstPass) -> Result<()> {
        let mut bytes = self
            .keys
            .as_ref()
            .map(|k| k[tile_index].to_le_bytes().to_vec())
            .unwrap_or_default();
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
        let keys = self.keys.as_ref()?;
        let bytes = std::fs::read(self.classes_path(tile_index)).ok()?;
        if bytes.len() < 8 || bytes[..8] != keys[tile_index].to_le_bytes() {
            return None;
        }
        decode_classes(&bytes[8..], verdicts)
    }
    fn keep_classes(&self, tile_index: usize, verdicts: u64, c: &Classified) -> Result<()> {
        let Some(keys) = &self.keys else {
            return Ok(());
        };
        let mut bytes = keys[tile_index].to_le_bytes().to_vec();
        bytes.extend_from_slice(&encode_classes(verdicts, c));
        crate::engine::atomic::write(&self.classes_path(tile_index), &bytes)
    }
    fn reuse(&self, tile_index: usize) -> Option<TileHead> {
        self.keys.as_ref()?;
        let (_, bytes, skip) = self.load(tile_index).ok()??;
        // The head decoded, the cells (most of the file) only checksummed: pass 2 decodes them.
        FirstPass::decode_head_checked(&bytes[skip..]).ok()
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
    let b = unseal(CLASSES_MAGIC, bytes).ok()?;
    if b.len() < 8 || b[..8] != verdicts.to_le_bytes() {
        return None;
    }
    let classes = b[8..].to_vec();
    let mut counts = [0u64; class::COUNT];
    class::count_into(&mut counts, &classes);
    Some(Classified { classes, counts })
}
