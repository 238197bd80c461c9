//! The global step of SPEC step 4: a union-find over the components that touch tile seams.
//!
//! Only seam labels enter the graph (RichDEM's "exchange only perimeters"), so its size is the
//! number of components crossing tile edges, not the number of pixels. Tiles may arrive in any
//! order; a tile's perimeter is kept only until all its neighbours have arrived.

use std::collections::HashMap;

use crate::algo::grid::{TileGrid, TileId, AROUND};
use crate::algo::label::Perimeter;
use crate::algo::params::{CellSize, Connectivity, Params};
use crate::algo::tile::Seams;
use crate::algo::union_find::UnionFind;

const NOT_ARRIVED: u32 = u32::MAX;

/// Accumulates tiles' seams and merges components across tile edges.
pub struct Stitcher {
    grid: TileGrid,
    eight: bool,
    /// With the quadtree: edge pixels join only when their levels differ by at most this.
    tolerance: Option<f32>,
    /// First global node of each tile's seam labels (`NOT_ARRIVED` until it arrives).
    offsets: Vec<u32>,
    /// Seam labels of each tile.
    counts: Vec<u32>,
    uf: UnionFind,
    /// Pixel and clear-pixel counts per node; meaningful at roots.
    size: Vec<u64>,
    clear: Vec<u64>,
    /// Perimeters still needed by a neighbour that has not arrived.
    waiting: HashMap<usize, Perimeter>,
    /// With [`Stitcher::tracking_completion`]: when components are complete.
    completion: Option<Completion>,
}

/// Which components can grow no more: every node of theirs lies in a tile whose eight
/// neighbours have all arrived (no later tile can join them). Lets a streaming consumer (the
/// zones pass) finish a component as soon as it is whole instead of holding every component
/// that crosses a seam until the last tile.
#[derive(Debug, Default)]
struct Completion {
    /// Nodes of the component in tiles not yet closed; meaningful at roots.
    open: Vec<u32>,
    /// Each component's nodes as a cycle (`next`), merged in O(1) on union.
    next: Vec<u32>,
    /// Roots completed since [`Stitcher::take_completed`] was last called.
    done: Vec<u32>,
}

impl Stitcher {
    pub fn new(grid: TileGrid, connectivity: Connectivity, tolerance: Option<f32>) -> Self {
        Stitcher {
            grid,
            eight: connectivity == Connectivity::Eight,
            tolerance,
            offsets: vec![NOT_ARRIVED; grid.len()],
            counts: vec![0; grid.len()],
            uf: UnionFind::new(),
            size: Vec::new(),
            clear: Vec::new(),
            waiting: HashMap::new(),
            completion: None,
        }
    }

    /// A stitcher that also tells when each component is complete ([`Stitcher::take_completed`]).
    pub fn tracking_completion(grid: TileGrid, connectivity: Connectivity) -> Self {
        Stitcher {
            completion: Some(Completion::default()),
            ..Stitcher::new(grid, connectivity, None)
        }
    }

    /// The components completed since the last call (each by its root node, in increasing
    /// order), with their nodes; only with [`Stitcher::tracking_completion`].
    pub fn take_completed(&mut self) -> Vec<(u32, Vec<u32>)> {
        let Some(c) = self.completion.as_mut() else {
            return Vec::new();
        };
        let mut roots = std::mem::take(&mut c.done);
        roots.sort_unstable();
        roots
            .into_iter()
            .map(|r| {
                let mut nodes = vec![r];
                let mut n = c.next[r as usize];
                while n != r {
                    nodes.push(n);
                    n = c.next[n as usize];
                }
                nodes.sort_unstable();
                (r, nodes)
            })
            .collect()
    }

    /// Number of global nodes so far (seam labels of all arrived tiles).
    pub fn nodes(&self) -> usize {
        self.uf.len()
    }

    /// Perimeters currently held (bounded by about one row of tiles in row-major arrival order).
    pub fn held(&self) -> usize {
        self.waiting.len()
    }

    fn arrived(&self, id: TileId) -> bool {
        self.offsets[self.grid.index(id)] != NOT_ARRIVED
    }

    /// Adds a tile's seams and merges them with every neighbour that has already arrived.
    pub fn add(&mut self, seams: Seams) {
        let idx = self.grid.index(seams.id);
        assert!(!self.arrived(seams.id), "tile {:?} added twice", seams.id);
        let first = self.uf.extend(seams.perimeter.count as usize);
        assert!(first < NOT_ARRIVED, "more than 2^32 seam components");
        self.offsets[idx] = first;
        self.counts[idx] = seams.perimeter.count;
        self.size.extend_from_slice(&seams.sizes);
        self.clear.extend_from_slice(&seams.clear);
        if let Some(c) = self.completion.as_mut() {
            let n = seams.perimeter.count;
            c.open.extend(std::iter::repeat_n(1, n as usize));
            c.next.extend(first..first + n);
        }
        let id = seams.id;
        self.waiting.insert(idx, seams.perimeter);

        for (dr, dc) in AROUND {
            let Some(n) = self.grid.neighbour(id, dr, dc) else {
                continue;
            };
            if !self.arrived(n) {
                continue;
            }
            // Normalise so that `a` is above, or left of, `b`.
            let (a, b, dir) = if (dr, dc) > (0, 0) {
                (id, n, (dr, dc))
            } else {
                (n, id, (-dr, -dc))
            };
            self.join_seam(a, b, dir);
        }
        // Free perimeters whose whole neighbourhood has arrived.
        for (dr, dc) in AROUND.iter().copied().chain([(0, 0)]) {
            let Some(t) = self.grid.neighbour(id, dr, dc) else {
                continue;
            };
            let done = AROUND
                .iter()
                .all(|&(r, c)| self.grid.neighbour(t, r, c).is_none_or(|m| self.arrived(m)));
            if done && self.waiting.remove(&self.grid.index(t)).is_some() {
                self.close(self.grid.index(t));
            }
        }
    }

    /// Tile `t`'s neighbourhood has all arrived: its nodes join nothing more.
    fn close(&mut self, t: usize) {
        if self.completion.is_none() {
            return;
        }
        let (first, n) = (self.offsets[t], self.counts[t]);
        for node in first..first + n {
            let root = self.uf.find(node);
            let c = self.completion.as_mut().expect("tracking");
            c.open[root as usize] -= 1;
            if c.open[root as usize] == 0 {
                c.done.push(root);
            }
        }
    }

    /// Unions the components across the seam between `a` and `b`, where `b` lies in direction
    /// `dir` from `a`: (0,1) right, (1,0) below, (1,1) below-right, (1,-1) below-left.
    fn join_seam(&mut self, a: TileId, b: TileId, dir: (isize, isize)) {
        let (ia, ib) = (self.grid.index(a), self.grid.index(b));
        let (oa, ob) = (self.offsets[ia], self.offsets[ib]);
        let pa = &self.waiting[&ia];
        let pb = &self.waiting[&ib];
        let mut pairs: Vec<(u32, u32)> = Vec::new();
        let tolerance = self.tolerance;
        // `va`, `vb`: the edges' levels, used only with a tolerance (4-connected, no diagonals).
        let mut edge = |ea: &[u32], eb: &[u32], va: &[f32], vb: &[f32], eight: bool| {
            for (i, &la) in ea.iter().enumerate() {
                if la == 0 {
                    continue;
                }
                let lo = if eight { i.saturating_sub(1) } else { i };
                let hi = if eight { (i + 1).min(eb.len() - 1) } else { i };
                for (j, &lb) in eb.iter().enumerate().take(hi + 1).skip(lo) {
                    let close = tolerance.is_none_or(|t| (va[i] - vb[j]).abs() <= t);
                    if lb != 0 && close {
                        pairs.push((oa + la - 1, ob + lb - 1));
                    }
                }
            }
        };
        let (la, lb) = (&pa.levels, &pb.levels);
        match dir {
            (0, 1) => edge(&pa.right, &pb.left, &la[3], &lb[2], self.eight),
            (1, 0) => edge(&pa.bottom, &pb.top, &la[1], &lb[0], self.eight),
            (1, 1) if self.eight => edge(
                &pa.bottom[pa.bottom.len() - 1..],
                &pb.top[..1],
                &[],
                &[],
                false,
            ),
            (1, -1) if self.eight => edge(
                &pa.bottom[..1],
                &pb.top[pb.top.len() - 1..],
                &[],
                &[],
                false,
            ),
            _ => {}
        }
        for (x, y) in pairs {
            if let Some((keep, gone)) = self.uf.union(x, y) {
                self.size[keep as usize] += self.size[gone as usize];
                self.clear[keep as usize] += self.clear[gone as usize];
                if let Some(c) = self.completion.as_mut() {
                    c.open[keep as usize] += c.open[gone as usize];
                    c.next.swap(keep as usize, gone as usize);
                }
            }
        }
    }

    /// Ends the stitch: decides for every seam node whether its global component is large.
    pub fn finish(self, cell: CellSize, params: &Params) -> SeamTable {
        self.finish_by(|size, clear| (cell.is_large(size, params), clear > 0))
    }

    /// Ends the stitch by handing back the root node of every seam node (nodes are numbered in
    /// the order tiles were added, each tile's seam labels consecutively).
    pub fn into_roots(mut self) -> Vec<u32> {
        (0..self.uf.len() as u32).map(|i| self.uf.find(i)).collect()
    }

    /// Ends the stitch with another rule: `decide(size, clear)` of a whole component says
    /// whether it is kept (its seam bit) and whether it counts as a zone.
    pub fn finish_by(mut self, decide: impl Fn(u64, u64) -> (bool, bool)) -> SeamTable {
        assert!(
            self.offsets.iter().all(|&o| o != NOT_ARRIVED),
            "stitch finished before every tile arrived"
        );
        let n = self.uf.len();
        let mut large = vec![0u64; n.div_ceil(64)];
        let mut zones = 0;
        for i in 0..n as u32 {
            let root = self.uf.find(i);
            let (keep, counts) = decide(self.size[root as usize], self.clear[root as usize]);
            if keep {
                large[i as usize / 64] |= 1 << (i % 64);
            }
            if root == i && keep && counts {
                zones += 1;
            }
        }
        SeamTable {
            offsets: self.offsets,
            counts: self.counts,
            large,
            zones,
        }
    }
}

/// The stitch's answer, small enough to share with every second-pass worker: one bit per seam
/// label saying whether its global component is large.
#[derive(Debug, Clone)]
pub struct SeamTable {
    offsets: Vec<u32>,
    counts: Vec<u32>,
    large: Vec<u64>,
    /// Large components that cross at least one seam and keep a clear pixel.
    pub zones: u64,
}

impl SeamTable {
    /// Whether seam label `k` (1-based) of tile `tile_index` belongs to a large component.
    #[inline]
    pub fn is_large(&self, tile_index: usize, k: u32) -> bool {
        let node = (self.offsets[tile_index] + k - 1) as usize;
        self.large[node / 64] >> (node % 64) & 1 == 1
    }

    /// A key of every verdict of tile `tile_index`'s seam labels: with the tile's cells, what
    /// decides its classes (an interior component's verdict depends on the cells alone), so
    /// a tile whose cells and key are unchanged has unchanged classes.
    pub fn verdicts(&self, tile_index: usize) -> u64 {
        let n = self.counts[tile_index];
        let mut h = crate::algo::tile::fnv(u64::from(n), &(tile_index as u64).to_le_bytes());
        let mut word = 0u64;
        for k in 0..n {
            word |= u64::from(self.is_large(tile_index, k + 1)) << (k % 64);
            if k % 64 == 63 || k + 1 == n {
                h = crate::algo::tile::fnv(h, &word.to_le_bytes());
                word = 0;
            }
        }
        h
    }
}

impl SeamTable {
    /// Serialises the table for the cluster's stitch step (read by every classify task).
    pub fn encode(&self) -> Vec<u8> {
        let mut b = b"LSSEAM02".to_vec();
        b.extend_from_slice(&self.zones.to_le_bytes());
        b.extend_from_slice(&(self.offsets.len() as u64).to_le_bytes());
        b.extend_from_slice(&(self.large.len() as u64).to_le_bytes());
        self.offsets
            .iter()
            .chain(&self.counts)
            .for_each(|v| b.extend_from_slice(&v.to_le_bytes()));
        self.large
            .iter()
            .for_each(|v| b.extend_from_slice(&v.to_le_bytes()));
        b
    }

    pub fn decode(b: &[u8]) -> Option<SeamTable> {
        let word = |at: usize| {
            b.get(at..at + 8)
                .map(|s| u64::from_le_bytes(s.try_into().unwrap()))
        };
        if b.get(..8)? != b"LSSEAM02" {
            return None;
        }
        let zones = word(8)?;
        let (n_off, n_large) = (word(16)? as usize, word(24)? as usize);
        let off_end = n_off.checked_mul(8)?.checked_add(32)?;
        if b.len() != off_end.checked_add(n_large.checked_mul(8)?)? {
            return None;
        }
        let u32s = |s: &[u8]| -> Vec<u32> {
            s.chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let offsets = u32s(&b[32..32 + 4 * n_off]);
        let counts = u32s(&b[32 + 4 * n_off..off_end]);
        let large: Vec<u64> = b[off_end..]
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        // Every tile's labels within the bits: a damaged table is refused, never read past.
        let bits = large.len() as u64 * 64;
        if offsets.len() != counts.len()
            || offsets
                .iter()
                .zip(&counts)
                .any(|(&o, &n)| u64::from(o) + u64::from(n) > bits)
        {
            return None;
        }
        Some(SeamTable {
            offsets,
            counts,
            large,
            zones,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::label::Perimeter;
    use crate::algo::params::Connectivity;

    fn seams(id: TileId, t: usize) -> Seams {
        // Every edge pixel is one component: the worst case for what the stitcher holds.
        let edge = vec![1u32; t];
        Seams {
            id,
            perimeter: Perimeter {
                top: edge.clone(),
                bottom: edge.clone(),
                left: edge.clone(),
                right: edge,
                count: 1,
                levels: Default::default(),
            },
            sizes: vec![(t * t) as u64],
            clear: vec![(t * t) as u64],
        }
    }

    #[test]
    fn perimeters_are_held_only_until_the_neighbours_arrive() {
        let grid = TileGrid::new(100, 80, 10).unwrap();
        let mut st = Stitcher::new(grid, Connectivity::Eight, None);
        let mut most = 0;
        for id in grid.tiles() {
            st.add(seams(id, 10));
            most = most.max(st.held());
        }
        // Row-major arrival: at most about one row of tiles (10 columns) plus one is waiting.
        assert!(most <= grid.cols() + 2, "held {most}");
        assert_eq!(st.held(), 0);
        // All tiles touch: one component of the whole raster.
        let cell = CellSize::new(1.0, 1.0).unwrap();
        let params = Params::new(
            10.0,
            0.5,
            8000.0,
            Connectivity::Eight,
            crate::algo::params::Order::Paper,
        )
        .unwrap();
        let table = st.finish(cell, &params);
        assert_eq!(table.zones, 1);
        let bytes = table.encode();
        let round = SeamTable::decode(&bytes).unwrap();
        assert_eq!(round.zones, 1);
        assert!(round.is_large(grid.len() - 1, 1));
        for i in 0..grid.len() {
            assert_eq!(round.verdicts(i), table.verdicts(i));
        }
        // A tile whose labels would lie past the bits (a damaged count) is refused.
        let mut bad = bytes.clone();
        let first_count = 32 + 4 * grid.len();
        bad[first_count..first_count + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(SeamTable::decode(&bad).is_none());
        assert!(SeamTable::decode(&bytes[..bytes.len() - 1]).is_none());
    }

    #[test]
    fn verdicts_change_with_any_seam_verdict_of_the_tile_only() {
        // Tile 0 holds nodes 0..70 (past the first word), tile 1 nodes 70..75, tile 2 none.
        let table = |node: Option<u32>| {
            let mut large = vec![0u64; 2];
            if let Some(n) = node {
                large[n as usize / 64] |= 1 << (n % 64);
            }
            SeamTable {
                offsets: vec![0, 70, 75],
                counts: vec![70, 5, 0],
                large,
                zones: 0,
            }
        };
        let none = table(None);
        for (node, tile, other) in [(3, 0, 1), (67, 0, 1), (72, 1, 0)] {
            let one = table(Some(node));
            assert_ne!(one.verdicts(tile), none.verdicts(tile), "node {node}");
            assert_eq!(one.verdicts(other), none.verdicts(other), "node {node}");
            assert_eq!(one.verdicts(2), none.verdicts(2));
        }
    }

    /// Components reported complete as tiles arrive in row-major order are exactly the final
    /// components, each reported once, with all its nodes, at the arrival that closes the last
    /// of its tiles — not later (what bounds the zones pass's memory): random masks, tile
    /// sizes, both connectivities (the oracle: the stitch's own roots once every tile has
    /// arrived).
    #[test]
    fn completed_components_are_the_final_ones_each_once() {
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            seed >> 33
        };
        for case in 0..300 {
            let (w, h) = (3 + next() as usize % 40, 3 + next() as usize % 40);
            let t = 3 + next() as usize % 12;
            let density = 30 + next() % 50;
            let mask: Vec<bool> = (0..w * h).map(|_| next() % 100 < density).collect();
            let conn = if case % 2 == 0 {
                Connectivity::Eight
            } else {
                Connectivity::Four
            };
            let grid = TileGrid::new(w, h, t).unwrap();
            let mut tracked = Stitcher::tracking_completion(grid, conn);
            let mut plain = Stitcher::new(grid, conn, None);
            let mut reported: Vec<Vec<u32>> = Vec::new();
            let mut tile_of: Vec<usize> = Vec::new();
            let mut when: Vec<usize> = Vec::new();
            for id in grid.tiles() {
                let c = grid.core(id);
                let sub: Vec<bool> = (0..c.h)
                    .flat_map(|y| (0..c.w).map(move |x| (x, y)))
                    .map(|(x, y)| mask[(c.y + y) * w + c.x + x])
                    .collect();
                let labels = crate::algo::label::label(&sub, c.w, c.h, conn);
                let (perimeter, _) = crate::algo::label::perimeter(&labels);
                let n = perimeter.count as usize;
                tile_of.extend(std::iter::repeat_n(grid.index(id), n));
                let seams = Seams {
                    id,
                    perimeter,
                    sizes: vec![1; n],
                    clear: vec![1; n],
                };
                plain.add(seams.clone());
                tracked.add(seams);
                for (root, nodes) in tracked.take_completed() {
                    assert!(nodes.contains(&root));
                    reported.push(nodes);
                    when.push(grid.index(id));
                }
            }
            // Reported as soon as whole: at the arrival of the last tile that closes one of
            // its tiles (row-major: the latest of its tiles' neighbours).
            let closes = |t: usize| {
                let id = grid.id(t);
                AROUND
                    .iter()
                    .filter_map(|&(dr, dc)| grid.neighbour(id, dr, dc))
                    .map(|n| grid.index(n))
                    .chain([t])
                    .max()
                    .unwrap()
            };
            for (nodes, &at) in reported.iter().zip(&when) {
                let due = nodes
                    .iter()
                    .map(|&n| closes(tile_of[n as usize]))
                    .max()
                    .unwrap();
                assert_eq!(at, due, "case {case}: reported late or early");
            }
            let roots = plain.into_roots();
            let mut want: std::collections::BTreeMap<u32, Vec<u32>> = Default::default();
            for (node, &r) in roots.iter().enumerate() {
                want.entry(r).or_default().push(node as u32);
            }
            let mut want: Vec<Vec<u32>> = want.into_values().collect();
            reported.sort();
            want.sort();
            assert_eq!(reported, want, "case {case}: {w}×{h}, tile {t}");
        }
    }
}
