//! Tiles whose final classes a class raster kept from the last run already holds (`detect
//! --state`): pass 2 neither reads nor writes them again.
//!
//! A tile's classes are a function of its input key (its sources, the parameters, the grid)
//! and of its seam verdicts, exactly as [`Scratch::kept_classes`](crate::engine::Scratch)
//! relies on; their *stamp* hashes the two ([`Scratch::stamp`](crate::engine::Scratch)). A
//! raster that holds a tile under this run's stamp holds this run's classes there, so a rerun
//! rewrites only the tiles whose stamp changed: the changed files' tiles and those whose
//! components changed verdict.

use crate::algo::mask::class;

/// What a kept class raster holds of one tile.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeldTile {
    /// The stamp of the classes written there.
    pub stamp: u64,
    /// Their pixels per class.
    pub counts: [u64; class::COUNT],
    /// Their zone keys (`engine::zones::ClassKeys`), empty when the run that wrote them kept
    /// none (no `--zones`).
    pub keys: Vec<u64>,
}

/// Per tile of the grid (by index), what a class raster holds.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeldClasses {
    pub tiles: Vec<Option<HeldTile>>,
}

impl HeldClasses {
    /// Tile `index`'s record when the raster holds classes stamped `stamp` there.
    pub fn holding(&self, index: usize, stamp: u64) -> Option<&HeldTile> {
        self.tiles.get(index)?.as_ref().filter(|t| t.stamp == stamp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tile_is_held_only_under_its_own_stamp() {
        let t = HeldTile {
            stamp: 7,
            counts: [1; class::COUNT],
            keys: vec![3],
        };
        let h = HeldClasses {
            tiles: vec![None, Some(t.clone())],
        };
        assert_eq!(h.holding(1, 7), Some(&t));
        assert_eq!(h.holding(1, 8), None);
        assert_eq!(h.holding(0, 7), None);
        assert_eq!(h.holding(2, 7), None);
    }
}
