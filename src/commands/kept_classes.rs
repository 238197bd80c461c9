//! The class raster a `--state` run wrote, kept in the state folder for the next run, which
//! updates it in place instead of writing every tile's classes again (`engine::held`).
//!
//! ```text
//! DIR/classes.tif   the class raster with its overviews, as the last publishing run left it
//! DIR/classes.json  what it holds per tile, the key of its header, its size and XXH3
//! ```
//! A run takes the raster out of the state folder (a rename into its work folder; a copy
//! across file systems) before it writes to it, and the description goes first, so a killed
//! run leaves no description of a raster it changed. The file is read back whole against its
//! XXH3 before use: a damaged raster is never trusted, only written again.

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::engine::config::RunConfig;
use crate::engine::held::{HeldClasses, HeldTile};
use crate::engine::zones::ClassKeys;
use crate::engine::RunStats;
use crate::error::Result;
use crate::io::cog::{ClassRaster, GeoRef};

use super::state::State;

#[derive(serde::Serialize, serde::Deserialize)]
struct Description {
    /// What the file's header depends on ([`Keeping::plan`]): another key, another raster.
    header: u64,
    bytes: u64,
    digest: u64,
    held: HeldClasses,
    /// XXH3 of the four above: a description damaged since (a flipped digit of a count still
    /// parses) is not used.
    check: u64,
}

impl Description {
    fn sum(&self) -> u64 {
        let what = (self.header, self.bytes, self.digest, &self.held);
        crate::algo::tile::checksum(&serde_json::to_vec(&what).expect("serialises"))
    }
}

const RASTER: &str = "classes.tif";
const DESCRIPTION: &str = "classes.json";

/// The size and XXH3 of the file at `path`.
pub fn digest(path: &Path) -> std::io::Result<(u64, u64)> {
    let mut f = std::fs::File::open(path)?;
    let mut h = twox_hash::XxHash3_64::with_seed(0);
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        std::hash::Hasher::write(&mut h, &buf[..n]);
        bytes += n as u64;
    }
    Ok((bytes, std::hash::Hasher::finish(&h)))
}

/// The digest of a kept class raster being taken on a thread.
pub type Digesting = std::thread::JoinHandle<std::io::Result<(u64, u64)>>;

/// Starts reading the class raster kept in the state folder `dir`, when one is described.
pub fn start_digest(dir: &Path) -> Option<Digesting> {
    if !dir.join(DESCRIPTION).is_file() {
        return None;
    }
    let raster = dir.join(RASTER);
    Some(std::thread::spawn(move || digest(&raster)))
}

/// Moves the kept class raster to `to` when it was made under `header` and reads back whole
/// (its digest taken since the state was opened, under the state's lock); returns what it
/// holds. `None` (and nothing at `to`) otherwise.
pub fn take(state: &State, header: u64, to: &Path) -> Option<HeldClasses> {
    let dir = state.dir();
    let description = std::fs::read(dir.join(DESCRIPTION)).ok();
    // Whatever happens next, the state no longer describes a raster.
    let _ = std::fs::remove_file(dir.join(DESCRIPTION));
    let d: Description = serde_json::from_slice(&description?).ok()?;
    if d.header != header || d.check != d.sum() {
        let _ = std::fs::remove_file(dir.join(RASTER));
        return None;
    }
    let read_back = state.kept_digest();
    move_file(&dir.join(RASTER), to).ok()?;
    if read_back != Some((d.bytes, d.digest)) {
        log::warn!(
            "the class raster kept in {} does not read back as written: its tiles are written again",
            dir.display()
        );
        let _ = std::fs::remove_file(to);
        return None;
    }
    Some(d.held)
}

/// Keeps the class raster at `from` (moved; `sum`: its size and XXH3) as holding `held`.
/// Best effort: a state folder that cannot take it only means the next run writes every tile.
pub fn keep(state: &State, header: u64, from: &Path, sum: (u64, u64), held: HeldClasses) {
    let dir = state.dir();
    let _ = std::fs::remove_file(dir.join(DESCRIPTION));
    if move_file(from, &dir.join(RASTER)).is_err() {
        return;
    }
    let mut d = Description {
        header,
        bytes: sum.0,
        digest: sum.1,
        held,
        check: 0,
    };
    d.check = d.sum();
    let json = serde_json::to_vec(&d).expect("serialises");
    let _ = crate::engine::atomic::write(&dir.join(DESCRIPTION), &json);
}

/// Renames `from` to `to`, or copies it when they are on different file systems.
fn move_file(from: &Path, to: &Path) -> Result<()> {
    if std::fs::rename(from, to).is_ok() {
        return Ok(());
    }
    std::fs::copy(from, to)
        .map_err(|e| crate::error::Error::io(format!("copying {}", from.display()), e))?;
    let _ = std::fs::remove_file(from);
    Ok(())
}

/// A `--state` run's class raster, to be kept for the next run: where it is, what its header
/// depends on, and (once closed) its digest, taken on a thread of its own while the zones and
/// the COG read the file.
pub struct Keeping {
    header: u64,
    path: PathBuf,
    sum: Option<std::thread::JoinHandle<std::io::Result<(u64, u64)>>>,
    held: HeldClasses,
}

impl Keeping {
    /// When this run's class raster can be kept (with `--state`, without `--min-radius`,
    /// whose filtered raster is another file, and when `ClassRaster::keepable`): what its header
    /// depends on (the version, GDAL's, the grid, the georeferencing, the metadata).
    pub fn plan(
        cfg: &RunConfig,
        state: bool,
        min_radius: Option<f64>,
        (path, georef, metadata): (&Path, &GeoRef, &[(String, String)]),
    ) -> Option<Keeping> {
        let g = cfg.grid;
        let (w, h, tile) = (g.width(), g.height(), g.tile_size());
        if !state || min_radius.is_some() || !ClassRaster::keepable(w, h, tile) {
            return None;
        }
        let what = serde_json::to_vec(&(
            crate::VERSION,
            gdal::version::version_info("RELEASE_NAME"),
            (w, h, tile),
            georef.geo_transform,
            &georef.srs,
            metadata,
        ))
        .expect("serialises");
        Some(Keeping {
            header: crate::algo::tile::checksum(&what),
            path: path.to_path_buf(),
            sum: None,
            held: HeldClasses::default(),
        })
    }

    /// The kept raster at this run's path, opened for update, when the state holds one made
    /// under the same header that reads back whole.
    pub fn open_kept(&self, state: &State, tile: usize) -> Option<ClassRaster> {
        let held = take(state, self.header, &self.path)?;
        let opened = ClassRaster::open_kept(&self.path, tile, held);
        if opened.is_none() {
            let _ = std::fs::remove_file(&self.path);
        }
        opened
    }

    /// The raster is closed after pass 2 (`stats`; `keys`: the zone keys, with `--zones`): its
    /// digest is taken from now on, and what it holds is each tile's stamp, counts and keys.
    pub fn closed(mut self, stats: &RunStats, keys: Option<&ClassKeys>) -> Keeping {
        if stats.tiles_held > 0 {
            log::info!(
                "pass 2: {} of {} tiles already in the class raster kept from the last run",
                stats.tiles_held,
                stats.class_stamps.len()
            );
        }
        let path = self.path.clone();
        self.sum = Some(std::thread::spawn(move || digest(&path)));
        let tiles = stats.class_stamps.iter().enumerate();
        self.held.tiles = tiles
            .map(|(i, s)| {
                s.map(|(stamp, counts)| HeldTile {
                    stamp,
                    counts,
                    keys: keys.map(|k| k.of_tile(i).to_vec()).unwrap_or_default(),
                })
            })
            .collect();
        self
    }

    /// Moves the raster into the state folder (after the run published).
    pub fn keep(self, state: &State) {
        let sum = self.sum.and_then(|s| s.join().ok()).and_then(|s| s.ok());
        if let Some(sum) = sum {
            keep(state, self.header, &self.path, sum, self.held);
        }
    }
}
