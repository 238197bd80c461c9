//! Connected-component labelling of one tile (SPEC step 4, local part), and the tile's
//! perimeter: which local components touch each of its four edges.

use crate::params::Connectivity;
use crate::union_find::UnionFind;

/// Labels of a `w × h` mask: 0 is background, components are `1..=count()` numbered in the
/// order their first pixel appears in a row-major scan (so labels are deterministic).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Labels {
    pub width: usize,
    pub height: usize,
    pub labels: Vec<u32>,
    /// Pixel count of component `l` at index `l - 1`.
    pub sizes: Vec<u64>,
}

impl Labels {
    pub fn count(&self) -> usize {
        self.sizes.len()
    }
    pub fn at(&self, x: usize, y: usize) -> u32 {
        self.labels[y * self.width + x]
    }
}

/// Labels the pixels where `mask` is true.
pub fn label(mask: &[bool], width: usize, height: usize, conn: Connectivity) -> Labels {
    assert_eq!(mask.len(), width * height, "mask size");
    let mut prov = vec![0u32; mask.len()];
    let mut uf = UnionFind::new();
    uf.push(); // id 0 = background, never joined
    let eight = conn == Connectivity::Eight;
    for y in 0..height {
        let row = y * width;
        for x in 0..width {
            if !mask[row + x] {
                continue;
            }
            // Already-visited neighbours: W, and in the previous row NW, N, NE.
            let mut current = 0u32;
            let join = |n: u32, current: &mut u32, uf: &mut UnionFind| {
                if n != 0 {
                    if *current == 0 {
                        *current = n;
                    } else if n != *current {
                        uf.union(*current, n);
                    }
                }
            };
            if x > 0 {
                join(prov[row + x - 1], &mut current, &mut uf);
            }
            if y > 0 {
                let up = row - width;
                join(prov[up + x], &mut current, &mut uf);
                if eight {
                    if x > 0 {
                        join(prov[up + x - 1], &mut current, &mut uf);
                    }
                    if x + 1 < width {
                        join(prov[up + x + 1], &mut current, &mut uf);
                    }
                }
            }
            prov[row + x] = if current == 0 { uf.push() } else { current };
        }
    }
    // Second pass: provisional id -> root -> final label in first-appearance order.
    let mut final_of_root = vec![0u32; uf.len()];
    let mut sizes: Vec<u64> = Vec::new();
    for p in prov.iter_mut() {
        if *p == 0 {
            continue;
        }
        let root = uf.find(*p) as usize;
        if final_of_root[root] == 0 {
            sizes.push(0);
            final_of_root[root] = sizes.len() as u32;
        }
        let l = final_of_root[root];
        sizes[l as usize - 1] += 1;
        *p = l;
    }
    Labels {
        width,
        height,
        labels: prov,
        sizes,
    }
}

/// The components of a tile that touch its edges, numbered compactly as *seam labels*
/// `1..=count` (0 = no component there), in a fixed order: top row, bottom row, left column,
/// right column, each in increasing coordinate. Only these can continue into a neighbour tile.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Perimeter {
    pub top: Vec<u32>,
    pub bottom: Vec<u32>,
    pub left: Vec<u32>,
    pub right: Vec<u32>,
    /// Number of seam labels.
    pub count: u32,
}

/// The perimeter of a labelled tile, and for each local label its seam label (index = local
/// label, 0 = interior component).
pub fn perimeter(labels: &Labels) -> (Perimeter, Vec<u32>) {
    let (w, h) = (labels.width, labels.height);
    let mut seam_of = vec![0u32; labels.count() + 1];
    let mut count = 0u32;
    let mut edge = |coords: &mut dyn Iterator<Item = (usize, usize)>| -> Vec<u32> {
        coords
            .map(|(x, y)| {
                let l = labels.at(x, y) as usize;
                if l == 0 {
                    return 0;
                }
                if seam_of[l] == 0 {
                    count += 1;
                    seam_of[l] = count;
                }
                seam_of[l]
            })
            .collect()
    };
    let top = edge(&mut (0..w).map(|x| (x, 0)));
    let bottom = edge(&mut (0..w).map(|x| (x, h - 1)));
    let left = edge(&mut (0..h).map(|y| (0, y)));
    let right = edge(&mut (0..h).map(|y| (w - 1, y)));
    (
        Perimeter {
            top,
            bottom,
            left,
            right,
            count,
        },
        seam_of,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Brute-force oracle: flood fill from each unvisited mask pixel, in scan order.
    fn flood(mask: &[bool], w: usize, h: usize, conn: Connectivity) -> Vec<u32> {
        let mut out = vec![0u32; w * h];
        let mut next = 0;
        for start in 0..w * h {
            if !mask[start] || out[start] != 0 {
                continue;
            }
            next += 1;
            out[start] = next;
            let mut stack = vec![start];
            while let Some(p) = stack.pop() {
                let (x, y) = ((p % w) as isize, (p / w) as isize);
                for dy in -1..=1isize {
                    for dx in -1..=1isize {
                        if (dx == 0 && dy == 0)
                            || (conn == Connectivity::Four && dx != 0 && dy != 0)
                        {
                            continue;
                        }
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                            continue;
                        }
                        let q = ny as usize * w + nx as usize;
                        if mask[q] && out[q] == 0 {
                            out[q] = next;
                            stack.push(q);
                        }
                    }
                }
            }
        }
        out
    }

    fn mask_strategy() -> impl Strategy<Value = (usize, usize, Vec<bool>)> {
        (1usize..24, 1usize..24, 0.0f64..1.0).prop_flat_map(|(w, h, p)| {
            (
                Just(w),
                Just(h),
                proptest::collection::vec(proptest::bool::weighted(p), w * h),
            )
        })
    }

    proptest! {
        #[test]
        fn equals_flood_fill((w, h, mask) in mask_strategy(), four in any::<bool>()) {
            let conn = if four { Connectivity::Four } else { Connectivity::Eight };
            let got = label(&mask, w, h, conn);
            // Flood fill in scan order numbers components by first pixel, like `label`.
            prop_assert_eq!(&got.labels, &flood(&mask, w, h, conn));
            for (i, &s) in got.sizes.iter().enumerate() {
                prop_assert_eq!(s, got.labels.iter().filter(|&&l| l == i as u32 + 1).count() as u64);
            }
        }

        #[test]
        fn perimeter_lists_exactly_the_edge_components((w, h, mask) in mask_strategy()) {
            let l = label(&mask, w, h, Connectivity::Eight);
            let (p, seam_of) = perimeter(&l);
            let on_edge = |lab: u32| (0..w * h).any(|i| l.labels[i] == lab && (i % w == 0 || i % w == w - 1 || i / w == 0 || i / w == h - 1));
            for lab in 1..=l.count() as u32 {
                prop_assert_eq!(seam_of[lab as usize] != 0, on_edge(lab));
            }
            prop_assert_eq!(p.count as usize, seam_of.iter().filter(|&&s| s != 0).count());
            for x in 0..w {
                prop_assert_eq!(p.top[x], seam_of[l.at(x, 0) as usize]);
                prop_assert_eq!(p.bottom[x], seam_of[l.at(x, h - 1) as usize]);
            }
        }
    }

    #[test]
    fn diagonal_touch_depends_on_connectivity() {
        let mask = [true, false, false, true];
        assert_eq!(label(&mask, 2, 2, Connectivity::Eight).count(), 1);
        assert_eq!(label(&mask, 2, 2, Connectivity::Four).count(), 2);
    }
}
