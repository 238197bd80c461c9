//! An SQLite R*-tree packed in one pass from all its boxes (Sort-Tile-Recursive), in SQLite's
//! own node format, for a GeoPackage's spatial index written whole.
//!
//! Why: SQLite inserts one box at a time, about 17 µs each (its R*-tree chooses a subtree and
//! splits nodes per box); a new zones file's two R-trees cost 0.6 s of a 72 Mpx mountain run
//! with 18 082 zones, more than any other step of writing them (`docs/PERFORMANCE.md` run AA).
//! GDAL 3.7 builds the tree in memory for the same reason; Debian's GDAL 3.6 does not.
//!
//! The format, from SQLite's `rtree.c`: a node is a blob of the table's node size; bytes 0–1
//! hold the tree's depth (root only, 0 when the root is a leaf), bytes 2–3 the number of
//! cells, then each cell: the rowid (leaf) or child node number, 8 bytes, and the box as four
//! 4-byte floats (min x, max x, min y, max y), all big-endian. The root is node 1; the
//! `_rowid` table maps each entry to its leaf, `_parent` each other node to its parent.
//! Coordinates are floats rounded outwards, as SQLite rounds what it is given
//! ([`Entry::new`]). SQLite's `rtreecheck()` verifies a tree written so (tested).

/// SQLite's limit on the cells of one node (`RTREE_MAXCELLS`).
pub const MAX_CELLS: usize = 51;
/// Bytes of one cell of a 2-D tree: an 8-byte id and four 4-byte coordinates.
pub const CELL_BYTES: usize = 8 + 4 * 4;

/// One box of the tree, its coordinates as SQLite keeps them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Entry {
    pub id: i64,
    pub min_x: f32,
    pub max_x: f32,
    pub min_y: f32,
    pub max_y: f32,
}

// SQLite's `rtreeValueDown` / `rtreeValueUp`: a double given to an R-tree becomes the float
// next to it on the outside, so the float box always contains the double one.
const TOWARDS_ZERO: f64 = 1.0 - 1.0 / 8_388_608.0;
const AWAY_FROM_ZERO: f64 = 1.0 + 1.0 / 8_388_608.0;

fn value_down(d: f64) -> f32 {
    let f = d as f32;
    if f64::from(f) > d {
        return (d * if d < 0.0 {
            AWAY_FROM_ZERO
        } else {
            TOWARDS_ZERO
        }) as f32;
    }
    f
}

fn value_up(d: f64) -> f32 {
    let f = d as f32;
    if f64::from(f) < d {
        return (d * if d < 0.0 {
            TOWARDS_ZERO
        } else {
            AWAY_FROM_ZERO
        }) as f32;
    }
    f
}

impl Entry {
    /// The entry SQLite makes of `INSERT INTO rtree VALUES (id, min_x, max_x, min_y, max_y)`.
    pub fn new(id: i64, [min_x, max_x, min_y, max_y]: [f64; 4]) -> Entry {
        Entry {
            id,
            min_x: value_down(min_x),
            max_x: value_up(max_x),
            min_y: value_down(min_y),
            max_y: value_up(max_y),
        }
    }
    fn union(self, o: Entry) -> Entry {
        Entry {
            id: self.id,
            min_x: self.min_x.min(o.min_x),
            max_x: self.max_x.max(o.max_x),
            min_y: self.min_y.min(o.min_y),
            max_y: self.max_y.max(o.max_y),
        }
    }
    fn centre(&self) -> (f64, f64) {
        (
            (f64::from(self.min_x) + f64::from(self.max_x)) / 2.0,
            (f64::from(self.min_y) + f64::from(self.max_y)) / 2.0,
        )
    }
}

/// The rows of a packed tree's three shadow tables.
#[derive(Debug, Default)]
pub struct Packed {
    /// `_node`: node number and blob; node 1 (the root) first.
    pub nodes: Vec<(i64, Vec<u8>)>,
    /// `_rowid`: entry id and its leaf.
    pub rowids: Vec<(i64, i64)>,
    /// `_parent`: node and its parent (every node but the root).
    pub parents: Vec<(i64, i64)>,
}

/// Cuts `items` into `n` runs of near-equal length (never more than `cap` each when
/// `n = ceil(len / cap)`), so every node but a lone root is at least half full: SQLite
/// merges a node below a third full on a later delete, never on reading.
fn runs<T>(items: &[T], n: usize) -> impl Iterator<Item = &[T]> {
    let (base, extra) = (items.len() / n, items.len() % n);
    let mut start = 0;
    (0..n).map(move |i| {
        let len = base + usize::from(i < extra);
        let run = &items[start..start + len];
        start += len;
        run
    })
}

/// Sort-Tile-Recursive order of one level: vertical slices by centre x, each by centre y, so
/// that consecutive runs of `cap` boxes are compact.
fn str_order(level: &mut [Entry], cap: usize) {
    let by = |key: fn(&Entry) -> f64| move |a: &Entry, b: &Entry| key(a).total_cmp(&key(b));
    level.sort_by(by(|e| e.centre().0));
    let nodes = level.len().div_ceil(cap);
    let slices = (nodes as f64).sqrt().ceil() as usize;
    let per_slice = slices.max(1) * cap;
    for slice in level.chunks_mut(per_slice) {
        slice.sort_by(by(|e| e.centre().1));
    }
}

fn node_blob(size: usize, depth: u16, cells: &[Entry]) -> Vec<u8> {
    let mut b = vec![0u8; size];
    b[0..2].copy_from_slice(&depth.to_be_bytes());
    b[2..4].copy_from_slice(&(cells.len() as u16).to_be_bytes());
    for (i, c) in cells.iter().enumerate() {
        let at = 4 + i * CELL_BYTES;
        b[at..at + 8].copy_from_slice(&c.id.to_be_bytes());
        for (k, v) in [c.min_x, c.max_x, c.min_y, c.max_y].iter().enumerate() {
            let o = at + 8 + 4 * k;
            b[o..o + 4].copy_from_slice(&v.to_bits().to_be_bytes());
        }
    }
    b
}

/// The tree of `entries` in nodes of `node_size` bytes (the size of the table's root blob).
/// No entries: nothing to write (the empty root SQLite made stays).
pub fn pack(mut entries: Vec<Entry>, node_size: usize) -> Packed {
    let cap = MAX_CELLS
        .min(node_size.saturating_sub(4) / CELL_BYTES)
        .max(2);
    let mut out = Packed::default();
    if entries.is_empty() {
        return out;
    }
    // Levels from the leaves up; each node's cells, and the box it gets in its parent.
    let mut levels: Vec<Vec<Vec<Entry>>> = Vec::new();
    loop {
        str_order(&mut entries, cap);
        let n = entries.len().div_ceil(cap);
        let nodes: Vec<Vec<Entry>> = runs(&entries, n).map(<[Entry]>::to_vec).collect();
        levels.push(nodes);
        if n == 1 {
            break;
        }
        // The parents' cells: one per node, its box; ids are set once numbered.
        entries = levels
            .last()
            .into_iter()
            .flatten()
            .enumerate()
            .map(|(i, cells)| {
                let b = cells[1..].iter().fold(cells[0], |a, &c| a.union(c));
                Entry { id: i as i64, ..b }
            })
            .collect();
    }
    // Node numbers: the root is 1, then level by level from the top.
    let depth = levels.len() - 1;
    let mut numbers: Vec<Vec<i64>> = vec![Vec::new(); levels.len()];
    let mut next = 2i64;
    for (l, nodes) in levels.iter().enumerate().rev() {
        numbers[l] = (0..nodes.len())
            .map(|_| {
                if l == depth {
                    1
                } else {
                    next += 1;
                    next - 1
                }
            })
            .collect();
    }
    for (l, nodes) in levels.iter().enumerate().rev() {
        for (i, cells) in nodes.iter().enumerate() {
            let me = numbers[l][i];
            let cells: Vec<Entry> = match l {
                0 => {
                    out.rowids.extend(cells.iter().map(|c| (c.id, me)));
                    cells.clone()
                }
                // A parent's cells point to the nodes below, by their number.
                _ => cells
                    .iter()
                    .map(|c| {
                        let child = numbers[l - 1][c.id as usize];
                        out.parents.push((child, me));
                        Entry { id: child, ..*c }
                    })
                    .collect(),
            };
            let d = if l == depth { depth as u16 } else { 0 };
            out.nodes.push((me, node_blob(node_size, d, &cells)));
        }
    }
    // In key order, SQLite appends to its tables instead of inserting all over them: 36 000
    // `_rowid` rows in 59 ms against 77 ms shuffled (in memory, 2000 rows per `INSERT`).
    out.rowids.sort_unstable();
    out.parents.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_node(b: &[u8]) -> (u16, Vec<Entry>) {
        let depth = u16::from_be_bytes([b[0], b[1]]);
        let n = u16::from_be_bytes([b[2], b[3]]) as usize;
        let f = |o: usize| f32::from_bits(u32::from_be_bytes(b[o..o + 4].try_into().unwrap()));
        let cells = (0..n)
            .map(|i| {
                let at = 4 + i * CELL_BYTES;
                Entry {
                    id: i64::from_be_bytes(b[at..at + 8].try_into().unwrap()),
                    min_x: f(at + 8),
                    max_x: f(at + 12),
                    min_y: f(at + 16),
                    max_y: f(at + 20),
                }
            })
            .collect();
        (depth, cells)
    }

    #[test]
    fn rounding_contains_the_double_box() {
        for d in [0.1f64, -0.1, 123456.789, -98765.4321, 5e9 + 0.3, 1.0, 0.0] {
            assert!(
                f64::from(value_down(d)) <= d && f64::from(value_up(d)) >= d,
                "{d}"
            );
            // Exactly representable values stay as they are.
            let f = d as f32;
            assert_eq!(value_down(f64::from(f)), f);
            assert_eq!(value_up(f64::from(f)), f);
        }
    }

    /// Every entry is in exactly one leaf at the same depth, every cell's box contains its
    /// child's cells, node counts within SQLite's limits, parents and rowids consistent.
    #[test]
    fn packed_trees_hold_every_entry_once_inside_their_parents_boxes() {
        let mut seed = 7u64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % 100_000) as f64 / 7.0
        };
        for n in [1usize, 2, 50, 51, 52, 200, 2601, 2602, 9000] {
            let entries: Vec<Entry> = (0..n)
                .map(|i| {
                    let (x, y) = (rnd(), rnd());
                    Entry::new(i as i64 * 3 + 1, [x, x + rnd() / 50.0, y, y + 0.5])
                })
                .collect();
            let p = pack(entries.clone(), 1228);
            let nodes: std::collections::HashMap<i64, (u16, Vec<Entry>)> = p
                .nodes
                .iter()
                .map(|(k, b)| {
                    assert_eq!(b.len(), 1228);
                    (*k, read_node(b))
                })
                .collect();
            assert_eq!(p.nodes[0].0, 1, "the root first");
            let depth = nodes[&1].0 as usize;
            assert_eq!(p.parents.len(), nodes.len() - 1);
            let parent: std::collections::HashMap<i64, i64> = p.parents.iter().copied().collect();
            // Walk down from the root: boxes contain their children's cells.
            let mut found = Vec::new();
            let mut stack = vec![(1i64, depth, None::<Entry>)];
            while let Some((node, level, bound)) = stack.pop() {
                let (_, cells) = &nodes[&node];
                assert!(!cells.is_empty() && cells.len() <= MAX_CELLS);
                if node != 1 {
                    assert!(
                        cells.len() >= MAX_CELLS / 3,
                        "{n}: a node below a third full"
                    );
                }
                for c in cells {
                    if let Some(b) = bound {
                        assert!(
                            b.min_x <= c.min_x
                                && b.max_x >= c.max_x
                                && b.min_y <= c.min_y
                                && b.max_y >= c.max_y
                        );
                    }
                    if level == 0 {
                        found.push(*c);
                    } else {
                        assert_eq!(parent[&c.id], node);
                        stack.push((c.id, level - 1, Some(*c)));
                    }
                }
            }
            found.sort_by_key(|e| e.id);
            assert_eq!(found, entries, "{n}: every entry once, as given");
            assert_eq!(p.rowids.len(), n);
            for (id, leaf) in &p.rowids {
                assert!(nodes[leaf].1.iter().any(|c| c.id == *id));
            }
        }
        assert!(pack(Vec::new(), 1228).nodes.is_empty());
    }
}
