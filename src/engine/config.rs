//! One run configuration, validated once: the grid, the method's parameters, the cell size,
//! the thread count and how progress is shown. Every command builds one and passes it down
//! whole, so no step re-checks a tile size or a thread count.

use std::num::NonZeroUsize;

use crate::algo::grid::TileGrid;
use crate::algo::params::{CellSize, Params};
use crate::engine::progress::Mode;
use crate::error::{Error, Result};

/// A number of worker threads: at least 1 by type, at most [`Threads::MAX`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "usize", into = "usize")]
pub struct Threads(NonZeroUsize);

impl Threads {
    /// More threads than this only add memory (a few tiles each) and contention; a request
    /// above it is refused rather than left to spawn thousands of readers.
    pub const MAX: usize = 256;

    /// One thread: reading and computing in turn.
    pub const ONE: Threads = Threads(NonZeroUsize::MIN);

    /// `n` threads, refused (exit 2) outside `1..=MAX`.
    pub fn new(n: usize) -> Result<Self> {
        match NonZeroUsize::new(n) {
            Some(n) if n.get() <= Self::MAX => Ok(Threads(n)),
            _ => Err(Error::Input(format!(
                "--threads must be at least 1 and at most {}, got {n}",
                Self::MAX
            ))),
        }
    }

    /// One per core the process may run on (capped at [`Threads::MAX`]).
    pub fn all_cores() -> Self {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        Threads::new(n.min(Self::MAX)).expect("1..=MAX")
    }

    pub fn get(self) -> usize {
        self.0.get()
    }
}

impl std::fmt::Display for Threads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.get())
    }
}

impl TryFrom<usize> for Threads {
    type Error = Error;
    fn try_from(n: usize) -> Result<Self> {
        Threads::new(n)
    }
}

impl From<Threads> for usize {
    fn from(t: Threads) -> usize {
        t.get()
    }
}

/// Everything the tiled driver needs for one run over one raster.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunConfig {
    pub grid: TileGrid,
    pub params: Params,
    pub cell: CellSize,
    pub threads: Threads,
    pub progress: Mode,
    /// Keep each label's slope sum and maximum in pass 1's scratch, for the zones pass
    /// (`algo::tile::first_pass_with`); set by `detect --zones` in strict order.
    pub zone_slopes: bool,
    /// Pass 1 refuses a swapped pair as soon as the counts of the tiles seen refuse it
    /// whatever the other tiles hold (`Checks::swapped_whatever_the_rest`); false where
    /// swapped models are accepted (`--accept swapped-models`) or judged by another step (a
    /// cluster shard: `stitch` judges).
    pub refuse_swapped: bool,
}

impl RunConfig {
    /// Whether pass 1 keeps the zone slopes: asked for, and the zones are pass 1's components
    /// (the paper's method in strict order).
    pub fn keeps_zone_slopes(&self) -> bool {
        use crate::algo::params::{Method, Order};
        self.zone_slopes
            && self.params.method() == Method::Paper
            && self.params.order() == Order::Strict
    }

    /// The configuration of a `width × height` raster processed in tiles of `tile_size`
    /// pixels (rounded up for the quadtree, see [`Params::tile_for`]).
    pub fn new(
        width: usize,
        height: usize,
        params: Params,
        cell: CellSize,
        tile_size: usize,
        threads: Threads,
        progress: Mode,
    ) -> Result<Self> {
        Ok(RunConfig {
            grid: TileGrid::new(width, height, params.tile_for(tile_size))?,
            params,
            cell,
            threads,
            progress,
            zone_slopes: false,
            refuse_swapped: false,
        })
    }

    /// Refuses a tile size that no raster could use, before anything is opened.
    pub fn check_tile_size(tile_size: usize) -> Result<()> {
        TileGrid::new(1, 1, tile_size)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_are_bounded() {
        assert!(Threads::new(0).is_err());
        assert!(Threads::new(Threads::MAX + 1).is_err());
        assert_eq!(Threads::new(3).unwrap().get(), 3);
        assert!(Threads::all_cores().get() >= 1);
        let t: Threads = serde_json::from_str("2").unwrap();
        assert_eq!(t.get(), 2);
        assert!(serde_json::from_str::<Threads>("0").is_err());
    }

    #[test]
    fn tile_size_checked_once() {
        assert!(RunConfig::check_tile_size(2).is_err());
        assert!(RunConfig::check_tile_size(64).is_ok());
    }
}
