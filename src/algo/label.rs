//! Connected-component labelling of one tile (SPEC step 4, local part), and the tile's
//! perimeter: which local components touch each of its four edges.

use crate::algo::params::Connectivity;
use crate::algo::union_find::UnionFind;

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

/// A horizontal run of mask pixels `[x0, x1)` in one row, with its provisional label.
#[derive(Clone, Copy)]
struct Run {
    x0: u32,
    x1: u32,
    label: u32,
}

/// Labels the pixels where `mask` is true.
///
/// Run-based two-pass labelling: each row is cut into runs, a run is joined with the runs of
/// the previous row it touches (sharing a column, or a corner with 8-connectivity), and a
/// union-find resolves provisional labels. Runs make flat ground (long runs) cheap.
pub fn label(mask: &[bool], width: usize, height: usize, conn: Connectivity) -> Labels {
    // SAFETY: `bool` is one byte holding 0 or 1.
    let bytes = unsafe { std::slice::from_raw_parts(mask.as_ptr().cast::<u8>(), mask.len()) };
    label_counting(bytes, ByteMask::NonZero, None, width, height, conn).0
}

/// Which bytes (all below 128) a labelling takes, testable eight at a time in a `u64`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ByteMask {
    NonZero,
    AtLeast(u8),
    Equal(u8),
    /// `lo..=hi`.
    Between(u8, u8),
}

const LOW7: u64 = 0x7f7f_7f7f_7f7f_7f7f;
const HIGH: u64 = 0x8080_8080_8080_8080;
const ONES: u64 = 0x0101_0101_0101_0101;

/// Bit 7 of each byte set where that byte of `x` is not zero (exact, no carries between bytes).
#[inline]
fn nonzero_bytes(x: u64) -> u64 {
    (((x & LOW7) + LOW7) | x) & HIGH
}

impl ByteMask {
    #[inline]
    pub fn test(self, b: u8) -> bool {
        match self {
            ByteMask::NonZero => b != 0,
            ByteMask::AtLeast(k) => b >= k,
            ByteMask::Equal(k) => b == k,
            ByteMask::Between(lo, hi) => (lo..=hi).contains(&b),
        }
    }
    /// Bit 7 of each byte of the result set where that byte of `x` is taken.
    #[inline]
    fn word(self, x: u64) -> u64 {
        match self {
            ByteMask::NonZero => nonzero_bytes(x),
            // b + (128 − k) reaches bit 7 exactly when b ≥ k, with no carry out for b < 128.
            ByteMask::AtLeast(k) => (x + (128 - u64::from(k.min(128))) * ONES) & HIGH,
            ByteMask::Equal(k) => !nonzero_bytes(x ^ (u64::from(k) * ONES)) & HIGH,
            ByteMask::Between(lo, hi) => {
                ByteMask::AtLeast(lo).word(x) & !ByteMask::AtLeast(hi.saturating_add(1)).word(x)
            }
        }
    }
}

/// The runs `[x0, x1)` of taken bytes in `row`, found eight bytes at a time: on rough ground
/// runs are short, and a byte-by-byte scan mispredicts a branch at every run end.
fn row_runs(row: &[u8], take: ByteMask, out: &mut Vec<(u32, u32)>) {
    out.clear();
    let n = row.len();
    let mut start: Option<usize> = None;
    let mut x = 0;
    while x + 8 <= n {
        let w = u64::from_le_bytes(row[x..x + 8].try_into().expect("8 bytes"));
        let m = take.word(w);
        let mut pos = 0; // bytes of this word already handled
        while pos < 8 {
            // The next byte at or after `pos` that ends the current state.
            let flips = if start.is_none() { m } else { !m & HIGH } >> (8 * pos);
            if flips == 0 {
                break;
            }
            pos += (flips.trailing_zeros() / 8) as usize;
            match start.take() {
                None => start = Some(x + pos),
                Some(s) => out.push((s as u32, (x + pos) as u32)),
            }
        }
        x += 8;
    }
    for (i, &b) in row.iter().enumerate().skip(x) {
        match (start, take.test(b)) {
            (None, true) => start = Some(i),
            (Some(s), false) => {
                out.push((s as u32, i as u32));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s as u32, n as u32));
    }
}

/// Labels the pixels of `bytes` that `take` takes, also counting each component's pixels that
/// `count` takes (at index `l - 1`; all zero without `count`), run by run rather than pixel by
/// pixel.
pub fn label_counting(
    bytes: &[u8],
    take: ByteMask,
    count: Option<ByteMask>,
    width: usize,
    height: usize,
    conn: Connectivity,
) -> (Labels, Vec<u64>) {
    assert_eq!(bytes.len(), width * height, "mask size");
    let reach = u32::from(conn == Connectivity::Eight);
    let mut uf = UnionFind::new();
    let mut runs: Vec<Run> = Vec::new();
    let mut row_start = Vec::with_capacity(height + 1);
    let mut row_spans = Vec::new();
    for y in 0..height {
        row_runs(&bytes[y * width..(y + 1) * width], take, &mut row_spans);
        let prev = row_start.last().copied().unwrap_or(0)..runs.len();
        row_start.push(runs.len());
        let mut j = prev.start;
        for &(x0, x1) in &row_spans {
            // Previous-row runs touch [x0, x1) when they overlap [x0 - reach, x1 + reach).
            while j < prev.end && runs[j].x1 + reach <= x0 {
                j += 1;
            }
            let mut label = u32::MAX;
            let mut k = j;
            while k < prev.end && runs[k].x0 < x1 + reach {
                let other = runs[k].label;
                if label == u32::MAX {
                    label = other;
                } else {
                    uf.union(label, other);
                }
                k += 1;
            }
            if label == u32::MAX {
                label = uf.push();
            }
            runs.push(Run { x0, x1, label });
        }
    }
    row_start.push(runs.len());
    // Second pass: final labels numbered by first appearance in the row-major scan.
    let mut final_of_root = vec![0u32; uf.len()];
    let mut sizes: Vec<u64> = Vec::new();
    let mut counts: Vec<u64> = Vec::new();
    let mut labels = vec![0u32; width * height];
    for y in 0..height {
        for run in &runs[row_start[y]..row_start[y + 1]] {
            let root = uf.find(run.label) as usize;
            if final_of_root[root] == 0 {
                sizes.push(0);
                counts.push(0);
                final_of_root[root] = sizes.len() as u32;
            }
            let l = final_of_root[root];
            let span = y * width + run.x0 as usize..y * width + run.x1 as usize;
            sizes[l as usize - 1] += u64::from(run.x1 - run.x0);
            if let Some(count) = count {
                counts[l as usize - 1] += bytes[span.clone()]
                    .iter()
                    .filter(|&&c| count.test(c))
                    .count() as u64;
            }
            labels[span].fill(l);
        }
    }
    let labels = Labels {
        width,
        height,
        labels,
        sizes,
    };
    (labels, counts)
}

/// Labels 4-connected components of `mask` where two neighbours join only when their `levels`
/// differ by at most `tolerance` (the quadtree's merge of neighbouring blocks, pixel by pixel:
/// pixels of one block share its mean, so blocks join exactly when they share an edge and
/// their means are close). Numbered by first appearance, like [`label`].
pub fn label_levels(
    mask: &[bool],
    levels: &[f32],
    tolerance: f32,
    width: usize,
    height: usize,
) -> Labels {
    assert!(
        mask.len() == width * height && levels.len() == mask.len(),
        "mask size"
    );
    let mut prov = vec![0u32; mask.len()];
    let mut uf = UnionFind::new();
    uf.push(); // 0 = background
    let joins = |a: usize, b: usize| mask[b] && (levels[a] - levels[b]).abs() <= tolerance;
    for i in 0..mask.len() {
        if !mask[i] {
            continue;
        }
        let (x, y) = (i % width, i / width);
        let w = (x > 0 && joins(i, i - 1)).then(|| prov[i - 1]);
        let n = (y > 0 && joins(i, i - width)).then(|| prov[i - width]);
        prov[i] = match (w, n) {
            (Some(a), Some(b)) => {
                uf.union(a, b);
                a.min(b)
            }
            (Some(a), None) | (None, Some(a)) => a,
            (None, None) => uf.push(),
        };
    }
    let mut final_of_root = vec![0u32; uf.len()];
    let mut sizes: Vec<u64> = Vec::new();
    for p in prov.iter_mut().filter(|p| **p != 0) {
        let root = uf.find(*p) as usize;
        if final_of_root[root] == 0 {
            sizes.push(0);
            final_of_root[root] = sizes.len() as u32;
        }
        *p = final_of_root[root];
        sizes[*p as usize - 1] += 1;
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
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Perimeter {
    pub top: Vec<u32>,
    pub bottom: Vec<u32>,
    pub left: Vec<u32>,
    pub right: Vec<u32>,
    /// Number of seam labels.
    pub count: u32,
    /// With the quadtree: the level (block mean) of each edge pixel, same layout as the labels;
    /// empty otherwise.
    pub levels: [Vec<f32>; 4],
}

impl Perimeter {
    /// Records the levels of the edge pixels of a `w × h` tile.
    pub fn set_levels(&mut self, levels: &[f32], w: usize, h: usize) {
        self.levels = [
            levels[..w].to_vec(),
            levels[(h - 1) * w..].to_vec(),
            (0..h).map(|y| levels[y * w]).collect(),
            (0..h).map(|y| levels[y * w + w - 1]).collect(),
        ];
    }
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
            levels: Default::default(),
        },
        seam_of,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_found_eight_at_a_time_equal_a_byte_by_byte_scan() {
        let mut seed = 99u64;
        let mut next = |m: u64| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) % m
        };
        let masks = [
            ByteMask::NonZero,
            ByteMask::AtLeast(3),
            ByteMask::AtLeast(1),
            ByteMask::Equal(3),
            ByteMask::Equal(0),
            ByteMask::Between(3, 4),
            ByteMask::Between(1, 1),
        ];
        let mut got = vec![];
        for _ in 0..3000 {
            let n = next(45) as usize;
            // Long stretches of one value as well as noise: both paths of the word loop.
            let sticky = next(2) == 0;
            let mut row = vec![0u8; n];
            for i in 0..n {
                row[i] = if sticky && i > 0 && next(5) != 0 {
                    row[i - 1]
                } else {
                    next(7) as u8
                };
            }
            for take in masks {
                row_runs(&row, take, &mut got);
                let mut want = vec![];
                let mut x = 0;
                while x < n {
                    if take.test(row[x]) {
                        let x0 = x;
                        while x < n && take.test(row[x]) {
                            x += 1;
                        }
                        want.push((x0 as u32, x as u32));
                    } else {
                        x += 1;
                    }
                }
                assert_eq!(got, want, "{take:?} on {row:?}");
            }
        }
    }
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

    proptest! {
        #[test]
        fn label_levels_equals_a_flood_fill_with_the_predicate((w, h, mask) in mask_strategy(), seed in 0u64..1000) {
            let levels: Vec<f32> = (0..w * h).map(|i| ((i as u64 * 2654435761 + seed) % 7) as f32 * 0.2).collect();
            let got = label_levels(&mask, &levels, 0.25, w, h);
            // Oracle: flood fill over 4-neighbours whose levels differ by at most 0.25.
            let mut want = vec![0u32; w * h];
            let mut next = 0;
            for start in 0..w * h {
                if !mask[start] || want[start] != 0 { continue; }
                next += 1;
                want[start] = next;
                let mut stack = vec![start];
                while let Some(p) = stack.pop() {
                    let (x, y) = (p % w, p / w);
                    let mut around = vec![];
                    if x > 0 { around.push(p - 1); }
                    if x + 1 < w { around.push(p + 1); }
                    if y > 0 { around.push(p - w); }
                    if y + 1 < h { around.push(p + w); }
                    for q in around {
                        if mask[q] && want[q] == 0 && (levels[p] - levels[q]).abs() <= 0.25 {
                            want[q] = next;
                            stack.push(q);
                        }
                    }
                }
            }
            prop_assert_eq!(got.labels, want);
        }
    }

    #[test]
    fn diagonal_touch_depends_on_connectivity() {
        let mask = [true, false, false, true];
        assert_eq!(label(&mask, 2, 2, Connectivity::Eight).count(), 1);
        assert_eq!(label(&mask, 2, 2, Connectivity::Four).count(), 2);
    }
}
