//! The second pass over one tile (SPEC step 5): cells + component sizes → output classes.

use crate::algo::mask::{class, final_class};
use crate::algo::params::{CellSize, Params};
use crate::algo::stitch::SeamTable;
use crate::algo::tile::{label_cells, FirstPass};

/// Classes of a tile's core (row-major) and how many pixels fell in each class.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Classified {
    pub classes: Vec<u8>,
    pub counts: [u64; class::COUNT],
}

/// Re-labels the tile's scratch (the same labels as its first pass, by construction) and decides
/// each component with the local size for interior components and the global one for seam
/// components.
pub fn second_pass(
    fp: &FirstPass,
    tile_index: usize,
    table: &SeamTable,
    params: &Params,
    cell: CellSize,
) -> Classified {
    let (labels, _, seam_of, _) = label_cells(&fp.cells, &fp.levels, fp.width, fp.height, params);
    let large: Vec<bool> = std::iter::once(false)
        .chain((1..=labels.count()).map(|l| match seam_of[l] {
            0 => cell.is_large(labels.sizes[l - 1], params),
            k => table.is_large(tile_index, k),
        }))
        .collect();
    let mut counts = [0u64; class::COUNT];
    let classes: Vec<u8> = fp
        .cells
        .iter()
        .zip(&labels.labels)
        .map(|(&c, &l)| {
            let k = final_class(c, large[l as usize]);
            counts[k as usize] += 1;
            k
        })
        .collect();
    Classified { classes, counts }
}
