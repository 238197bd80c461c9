//! Where first-pass results wait for the second pass: in memory (tests) or one small,
//! checksummed file per tile (bounded memory; reusable across runs with `--state`).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::algo::tile::{FirstPass, TileHead, HEAD_PREFIX};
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
    fn reuse(&self, tile_index: usize) -> Option<TileHead> {
        use std::io::Read;
        let keys = self.keys.as_ref()?;
        // The key, the magic and the head's length, then the head alone: the cells (most of
        // the file) wait for pass 2.
        let mut f = std::fs::File::open(self.path(tile_index)).ok()?;
        let mut prefix = [0u8; 8 + HEAD_PREFIX];
        f.read_exact(&mut prefix).ok()?;
        if prefix[..8] != keys[tile_index].to_le_bytes() {
            return None;
        }
        let n = FirstPass::head_len(&prefix[8..]).ok()?;
        // A corrupted length must not size the buffer.
        if n as u64 > f.metadata().ok()?.len().saturating_sub(8) {
            return None;
        }
        let mut head = prefix[8..].to_vec();
        head.resize(n, 0);
        f.read_exact(&mut head[HEAD_PREFIX..]).ok()?;
        FirstPass::decode_head(&head).ok()
    }
}
