//! Zone outlines along pixel edges, valid by construction (OGC simple features: every ring
//! simple, holes inside their shell, rings meeting at most at points).
//!
//! A boundary edge is a unit side of a zone pixel whose neighbour across it is not in the zone;
//! it is directed so that the zone is on its right (rows grow downward), which makes outer
//! rings positive and holes negative in the shoelace sum. At each vertex the trace takes the
//! sharpest right turn, so it never jumps between two pixels that meet only at a corner: every
//! ring bounds one 4-connected piece. Where a piece touches itself at a corner the ring passes
//! the vertex twice, and is cut there into two simple rings (one shell, one hole, or two
//! shells). Each piece is one polygon; a zone (8-connected, or 4-connected) is the
//! MultiPolygon of its pieces, which meet only at points.
//!
//! Tiles trace the edges of their own pixels (a one-pixel halo decides the turns on the
//! border): rings closed inside the tile are complete; the rest are open [`Chain`]s whose ends
//! name the edge that continues them in a neighbour tile, and [`close_chains`] joins them.
//! Output is canonical — corners only, each ring starting at its first vertex in row-major
//! order, polygons and holes sorted — so a zone's geometry is the same for every tile size.

// Vertices are hashed by the million in big zones: a fast hash, not SipHash (no untrusted
// keys here).
use rustc_hash::FxHashMap as HashMap;

use crate::algo::grid::Rect;
use crate::algo::label::Labels;

/// A pixel corner: `(column, row)` of the raster's vertex grid.
pub type Pt = (u32, u32);

/// Direction of a boundary edge (the zone on its right, rows downward).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dir {
    E,
    S,
    W,
    N,
}

impl Dir {
    const ALL: [Dir; 4] = [Dir::E, Dir::S, Dir::W, Dir::N];
    fn right(self) -> Dir {
        Dir::ALL[(self as usize + 1) % 4]
    }
    fn left(self) -> Dir {
        Dir::ALL[(self as usize + 3) % 4]
    }
    fn step(self) -> (i64, i64) {
        match self {
            Dir::E => (1, 0),
            Dir::S => (0, 1),
            Dir::W => (-1, 0),
            Dir::N => (0, -1),
        }
    }
}

/// A piece of a ring that leaves the tile: its vertices (first and last included), the
/// direction of its first edge and of the edge, in another tile, that follows its last vertex.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chain {
    pub pts: Vec<Pt>,
    pub first: Dir,
    pub next: Dir,
}

/// What one tile holds of a zone's boundary: closed rings and open chains.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Outline {
    pub rings: Vec<Vec<Pt>>,
    pub chains: Vec<Chain>,
}

impl Outline {
    pub fn append(&mut self, o: Outline) {
        self.rings.extend(o.rings);
        self.chains.extend(o.chains);
    }
}

/// One polygon of a zone, in pixel corners: a shell and its holes (rings not closed: the last
/// vertex connects to the first).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Polygon {
    pub outer: Vec<Pt>,
    pub holes: Vec<Vec<Pt>>,
}

impl Polygon {
    /// The shell, then the holes.
    pub fn rings(&self) -> impl Iterator<Item = &Vec<Pt>> {
        std::iter::once(&self.outer).chain(&self.holes)
    }
}

/// The zone mask of a tile's core and a one-pixel halo, `(core.w + 2) × (core.h + 2)`
/// (false outside the raster), and the core's zone labels.
struct TileMask<'a> {
    padded: &'a [bool],
    core: Rect,
    labels: &'a Labels,
}

impl TileMask<'_> {
    /// Whether global pixel `(x, y)` (within one pixel of the core) is in a zone.
    fn fg(&self, x: i64, y: i64) -> bool {
        let (px, py) = (x - self.core.x as i64 + 1, y - self.core.y as i64 + 1);
        self.padded[py as usize * (self.core.w + 2) + px as usize]
    }
    /// The pixel an edge from `v` in direction `d` belongs to, and whether that edge exists.
    fn edge(&self, (x, y): (i64, i64), d: Dir) -> ((i64, i64), bool) {
        let (owner, across) = match d {
            Dir::E => ((x, y), (x, y - 1)),
            Dir::S => ((x - 1, y), (x, y)),
            Dir::W => ((x - 1, y - 1), (x - 1, y)),
            Dir::N => ((x, y - 1), (x - 1, y - 1)),
        };
        (
            owner,
            self.fg(owner.0, owner.1) && !self.fg(across.0, across.1),
        )
    }
    fn in_core(&self, (x, y): (i64, i64)) -> bool {
        let c = self.core;
        x >= c.x as i64 && y >= c.y as i64 && x < (c.x + c.w) as i64 && y < (c.y + c.h) as i64
    }
    /// The edge that follows one arriving at `v` in direction `d`: the sharpest right turn.
    fn succ(&self, v: (i64, i64), d: Dir) -> Dir {
        [d.right(), d, d.left()]
            .into_iter()
            .find(|&n| self.edge(v, n).1)
            .expect("a boundary edge always continues")
    }
    /// Whether the edge arriving at the start of edge `(v, d)` belongs to this tile.
    fn pred_in_core(&self, v: (i64, i64), d: Dir) -> bool {
        for d_in in Dir::ALL {
            let (sx, sy) = d_in.step();
            let u = (v.0 - sx, v.1 - sy);
            let (owner, exists) = self.edge(u, d_in);
            if exists && self.succ(v, d_in) == d {
                return self.in_core(owner);
            }
        }
        unreachable!("a boundary edge always has a predecessor")
    }
    /// The zone label of the edge `(v, d)` of this tile (1-based).
    fn label(&self, v: (i64, i64), d: Dir) -> u32 {
        let (o, _) = self.edge(v, d);
        let (x, y) = (o.0 as usize - self.core.x, o.1 as usize - self.core.y);
        self.labels.at(x, y)
    }
}

/// The outlines of the zones of one tile, indexed by label − 1: `padded` is the zone mask of
/// the core and a one-pixel halo (`(core.w + 2) × (core.h + 2)`, false outside the raster),
/// `labels` the core's zone labels.
pub fn trace_tile(padded: &[bool], core: Rect, labels: &Labels) -> Vec<Outline> {
    assert_eq!(padded.len(), (core.w + 2) * (core.h + 2));
    let m = TileMask {
        padded,
        core,
        labels,
    };
    let mut out = vec![Outline::default(); labels.count()];
    // The boundary edges of the core's pixels (4 bits per vertex of the core), and those not
    // yet traced.
    let vw = core.w + 1;
    let edges = boundary_edges(padded, core);
    let mut todo = edges.clone();
    let vidx = |(x, y): (i64, i64)| (y as usize - core.y) * vw + (x as usize - core.x);
    // A vertex strictly inside the core: its four pixels are the core's, so its edges are all
    // in `edges` and all the tile's own (the turn is a table look-up, not four mask reads).
    let inside = |(x, y): (i64, i64)| {
        x > core.x as i64
            && y > core.y as i64
            && x < (core.x + core.w) as i64
            && y < (core.y + core.h) as i64
    };
    // Walks from edge (v, d), clearing edges, until the ring closes or leaves the tile.
    let walk = |v0: (i64, i64), d0: Dir, todo: &mut Vec<u8>| -> (Vec<Pt>, Option<Dir>) {
        let pt = |v: (i64, i64)| (v.0 as u32, v.1 as u32);
        let mut pts = vec![pt(v0)];
        let (mut v, mut d) = (v0, d0);
        loop {
            todo[vidx(v)] &= !(1 << d as u8);
            let (sx, sy) = d.step();
            v = (v.0 + sx, v.1 + sy);
            let interior = inside(v);
            let n = if interior {
                Dir::ALL[TURNS[edges[vidx(v)] as usize][d as usize] as usize]
            } else {
                m.succ(v, d)
            };
            if (v, n) == (v0, d0) {
                return (pts, None);
            }
            if !interior && !m.in_core(m.edge(v, n).0) {
                pts.push(pt(v));
                return (pts, Some(n));
            }
            if n != d {
                pts.push(pt(v));
            }
            d = n;
        }
    };
    // Chains first (they start where the previous edge is a neighbour's, so at a border
    // vertex), then closed rings; vertices in index order both times.
    let mut visit = |i: usize, chains_only: bool, todo: &mut Vec<u8>| {
        let v = ((core.x + i % vw) as i64, (core.y + i / vw) as i64);
        for d in Dir::ALL {
            if todo[i] & (1 << d as u8) == 0 || (chains_only && m.pred_in_core(v, d)) {
                continue;
            }
            let l = m.label(v, d) as usize - 1;
            match walk(v, d, todo) {
                (pts, Some(next)) => out[l].chains.push(Chain {
                    pts,
                    first: d,
                    next,
                }),
                (pts, None) => out[l].rings.push(pts),
            }
        }
    };
    for r in 0..=core.h {
        let cols: &mut dyn Iterator<Item = usize> = match r == 0 || r == core.h {
            true => &mut (0..vw),
            false => &mut [0, core.w].into_iter(),
        };
        for c in cols {
            if todo[r * vw + c] != 0 {
                visit(r * vw + c, true, &mut todo);
            }
        }
    }
    // Eight vertices at a time where none has an edge left (most of a tile).
    let mut i = 0;
    while i < todo.len() {
        if let Some(eight) = todo.get(i..i + 8) {
            if u64::from_ne_bytes(eight.try_into().expect("8 bytes")) == 0 {
                i += 8;
                continue;
            }
        }
        if todo[i] != 0 {
            visit(i, false, &mut todo);
        }
        i += 1;
    }
    out
}

/// The edge [`TileMask::succ`] takes from a vertex whose outgoing edges are the bits of the
/// index, arriving in direction `d` (`[bits][d]`, a `Dir` as a number): the first of the right
/// turn, straight on and the left turn that exists; 4 (no direction) where none does, which a
/// boundary edge never meets.
const TURNS: [[u8; 4]; 16] = {
    let mut t = [[4u8; 4]; 16];
    let mut bits = 0;
    while bits < 16 {
        let mut d = 0;
        while d < 4 {
            // Right, straight, left: d + 1, d, d + 3 (mod 4).
            let order = [(d + 1) % 4, d, (d + 3) % 4];
            let mut k = 0;
            while k < 3 {
                if bits & (1 << order[k]) != 0 {
                    t[bits][d] = order[k] as u8;
                    break;
                }
                k += 1;
            }
            d += 1;
        }
        bits += 1;
    }
    t
};

/// The boundary edges of the core's zone pixels, as 4 bits (one per [`Dir`]) at the vertex
/// each edge starts from, `(core.w + 1) × (core.h + 1)`: a pixel's top edge runs east from its
/// top-left corner when the pixel above is not in the zone, its right edge south from its
/// top-right corner, its bottom edge west from its bottom-right corner, its left edge north
/// from its bottom-left corner. Row slices of the padded mask, no per-pixel calls (this was
/// most of the tracing time on tiles that are nearly all zone).
fn boundary_edges(padded: &[bool], core: Rect) -> Vec<u8> {
    let (pw, vw) = (core.w + 2, core.w + 1);
    let mut todo = vec![0u8; vw * (core.h + 1)];
    let (e, s, w, n) = (
        1u8 << Dir::E as u8,
        1u8 << Dir::S as u8,
        1u8 << Dir::W as u8,
        1u8 << Dir::N as u8,
    );
    for y in 0..core.h {
        let row = &padded[(y + 1) * pw..(y + 2) * pw];
        let up = &padded[y * pw + 1..(y + 1) * pw - 1];
        let down = &padded[(y + 2) * pw + 1..(y + 3) * pw - 1];
        let (mid, left, right) = (&row[1..pw - 1], &row[..pw - 2], &row[2..]);
        let (top, bottom) = todo.split_at_mut((y + 1) * vw);
        let (top, bottom) = (&mut top[y * vw..], &mut bottom[..vw]);
        // One side at a time, element by element over slices (which the compiler vectorises):
        // vertex x of this row takes top edges east, vertex x + 1 right edges south; vertex
        // x + 1 of the next row bottom edges west, vertex x left edges north.
        let side = |at: &mut [u8], across: &[bool], bit: u8| {
            for ((v, &m), &a) in at.iter_mut().zip(mid).zip(across) {
                *v |= bit * u8::from(m & !a);
            }
        };
        side(&mut top[..core.w], up, e);
        side(&mut top[1..], right, s);
        side(&mut bottom[1..], down, w);
        side(&mut bottom[..core.w], left, n);
    }
    todo
}

/// Joins the chains of one zone (from all its tiles) into closed rings: a chain is followed by
/// the chain whose first vertex and direction its last vertex and `next` name. `None` if some
/// chain has no successor (the pieces are not a whole zone).
pub fn close_chains(chains: Vec<Chain>) -> Option<Vec<Vec<Pt>>> {
    let starts: HashMap<(Pt, Dir), usize> = chains
        .iter()
        .enumerate()
        .map(|(i, c)| ((c.pts[0], c.first), i))
        .collect();
    let mut used = vec![false; chains.len()];
    let mut rings = Vec::new();
    for i in 0..chains.len() {
        if used[i] {
            continue;
        }
        let mut ring: Vec<Pt> = Vec::new();
        let mut j = i;
        loop {
            used[j] = true;
            let c = &chains[j];
            // The junction vertex is the previous chain's last one.
            let skip = usize::from(!ring.is_empty());
            ring.extend_from_slice(&c.pts[skip..]);
            j = *starts.get(&(*c.pts.last()?, c.next))?;
            if j == i {
                break;
            }
            if used[j] {
                return None;
            }
        }
        ring.pop(); // the first vertex again
        rings.push(ring);
    }
    Some(rings)
}

/// Drops vertices where the ring goes straight on (or repeats a vertex).
fn corners_only(ring: &[Pt]) -> Vec<Pt> {
    let n = ring.len();
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let (p, c, q) = (ring[(i + n - 1) % n], ring[i], ring[(i + 1) % n]);
        let straight = (p.0 == c.0 && c.0 == q.0) || (p.1 == c.1 && c.1 == q.1);
        if !straight {
            out.push(c);
        }
    }
    out
}

/// Cuts a ring at every vertex it passes twice into simple rings.
fn split_simple(ring: Vec<Pt>) -> Vec<Vec<Pt>> {
    let mut seen: HashMap<Pt, usize> = HashMap::default();
    let mut stack: Vec<Pt> = Vec::with_capacity(ring.len());
    let mut out = Vec::new();
    for p in ring {
        if let Some(&at) = seen.get(&p) {
            // A loop from the first visit of `p` to here: a ring of its own.
            let lp: Vec<Pt> = stack.drain(at..).collect();
            for q in &lp[1..] {
                seen.remove(q);
            }
            out.push(lp);
        }
        seen.insert(p, stack.len());
        stack.push(p);
    }
    out.push(stack);
    out.into_iter()
        .map(|r| corners_only(&r))
        .filter(|r| !r.is_empty())
        .collect()
}

/// Twice the signed area in pixel units: positive for shells, negative for holes.
fn area2(ring: &[Pt]) -> i128 {
    ring_edges(ring)
        .map(|(a, b)| a.0 as i128 * b.1 as i128 - b.0 as i128 * a.1 as i128)
        .sum()
}

/// A closed ring's edges, the last one back to the first vertex (without an index modulo per
/// vertex: the largest zones have millions).
fn ring_edges(ring: &[Pt]) -> impl Iterator<Item = (Pt, Pt)> + '_ {
    let next = ring.iter().skip(1).chain(ring.first());
    ring.iter().copied().zip(next.copied())
}

/// The ring rotated to start at its first vertex in row-major order.
fn canonical(mut ring: Vec<Pt>) -> Vec<Pt> {
    let first = (0..ring.len())
        .min_by_key(|&i| (ring[i].1, ring[i].0))
        .unwrap_or(0);
    ring.rotate_left(first);
    ring
}

/// For each hole, the ring whose edge a ray from the hole's rightmost vertical edge, going
/// right through zone pixels, crosses first: a ring of the same 4-connected piece, either its
/// shell or a hole reaching further right. Only downward edges (zone to their west) can be
/// the first such edge: a ray through zone pixels leaves them there. One sweep over the rows
/// in counting-sort order, the downward edges spanning the current row kept in a bitset of
/// columns (two never share a column and a row); linear in the edges and the zone's rows.
fn first_ring_right(rings: &[&[Pt]], holes: &[usize]) -> Vec<usize> {
    let Some(&first) = rings.iter().find_map(|r| r.first()) else {
        return vec![usize::MAX; holes.len()];
    };
    let (mut c0, mut r0, mut c1, mut r1) = (first.0, first.1, first.0, first.1);
    for p in rings.iter().flat_map(|r| r.iter()) {
        (c0, r0, c1, r1) = (c0.min(p.0), r0.min(p.1), c1.max(p.0), r1.max(p.1));
    }
    // Downward edges: (first row, end row, column, ring), rows and columns from the corner.
    // At most every other edge of a pixel ring goes down: sized once, not regrown.
    let vertices: usize = rings.iter().map(|r| r.len()).sum();
    let mut edges: Vec<Edge> = Vec::with_capacity(vertices / 2);
    for (ri, r) in rings.iter().enumerate() {
        for (a, b) in ring_edges(r) {
            if a.0 == b.0 && b.1 > a.1 {
                edges.push((a.1 - r0, b.1 - r0, a.0 - c0, ri as u32));
            }
        }
    }
    // Probes: (row, column of the hole's rightmost vertical edge, hole).
    let mut probes: Vec<(u32, u32, usize)> = holes
        .iter()
        .map(|&h| {
            let (x, row) = ray_start(rings[h]);
            (row - r0, x - c0, h)
        })
        .collect();
    probes.sort_unstable();
    // The edges in order of their first row, then (end row, column, index among those) in
    // order of their end row, both copied whole: the sweep reads them in memory order (by
    // index into one array, the largest zone's sweep waited on cache misses), and at most
    // two such arrays live at once.
    let rows = (r1 - r0) as usize + 1;
    let starts = by_row(&edges, rows, |e| e.0);
    drop(edges);
    let ended: Vec<(u32, u32, u32)> = (starts.iter().enumerate())
        .map(|(i, e)| (e.1, e.2, i as u32))
        .collect();
    let ends = by_row(&ended, rows, |e| e.0);
    drop(ended);
    let columns = (c1 - c0) as usize + 1;
    let mut active = Columns::new(columns);
    // The downward edge spanning the current row in each active column, and its ring.
    let mut at_column = vec![u32::MAX; columns];
    let mut ring_at = vec![u32::MAX; columns];
    let (mut si, mut ei) = (0, 0);
    let mut found = vec![usize::MAX; rings.len()];
    for (row, x, h) in probes {
        while ei < ends.len() && ends[ei].0 <= row {
            let (_, col, id) = ends[ei];
            if at_column[col as usize] == id {
                active.clear(col as usize);
                at_column[col as usize] = u32::MAX;
            }
            ei += 1;
        }
        while si < starts.len() && starts[si].0 <= row {
            let (_, end, col, ring) = starts[si];
            if end > row {
                active.set(col as usize);
                at_column[col as usize] = si as u32;
                ring_at[col as usize] = ring;
            }
            si += 1;
        }
        let col = active
            .next_after(x as usize)
            .expect("a hole has its zone's pixels to its right");
        found[h] = ring_at[col] as usize;
    }
    holes.iter().map(|&h| found[h]).collect()
}

/// A downward edge: first row, end row, column, ring.
type Edge = (u32, u32, u32, u32);

/// Where a hole's ray starts: `(column, row)` of its rightmost vertical edge (the lowest of
/// them in that column), whose pixel to the right is the zone's.
fn ray_start(ring: &[Pt]) -> (u32, u32) {
    ring_edges(ring)
        .filter(|(a, b)| a.0 == b.0)
        .map(|(a, b)| (a.0, a.1.min(b.1)))
        .max()
        .expect("a closed pixel ring has a vertical edge")
}

/// `items` ordered by `key` (a row below `rows`), by counting sort (stable).
fn by_row<T: Copy>(items: &[T], rows: usize, key: impl Fn(&T) -> u32) -> Vec<T> {
    let mut at = vec![0u32; rows + 2];
    for e in items {
        at[key(e) as usize + 1] += 1;
    }
    for i in 1..at.len() {
        at[i] += at[i - 1];
    }
    // Every slot is written below; the first item only gives them a value to start from.
    let Some(&any) = items.first() else {
        return Vec::new();
    };
    let mut out = vec![any; items.len()];
    for e in items {
        let k = key(e) as usize;
        out[at[k] as usize] = *e;
        at[k] += 1;
    }
    out
}

/// A set of columns with "the next member after `x`" in a few word scans: one bit per column
/// and one summary bit per 64-column word.
struct Columns {
    bits: Vec<u64>,
    summary: Vec<u64>,
}

impl Columns {
    fn new(n: usize) -> Columns {
        let words = n.div_ceil(64);
        Columns {
            bits: vec![0; words],
            summary: vec![0; words.div_ceil(64)],
        }
    }
    fn set(&mut self, i: usize) {
        self.bits[i / 64] |= 1 << (i % 64);
        self.summary[i / 4096] |= 1 << (i / 64 % 64);
    }
    fn clear(&mut self, i: usize) {
        self.bits[i / 64] &= !(1 << (i % 64));
        if self.bits[i / 64] == 0 {
            self.summary[i / 4096] &= !(1 << (i / 64 % 64));
        }
    }
    /// The least member greater than `x`.
    fn next_after(&self, x: usize) -> Option<usize> {
        let i = x + 1;
        let w = i / 64;
        if w >= self.bits.len() {
            return None;
        }
        let here = self.bits[w] & (!0u64 << (i % 64));
        if here != 0 {
            return Some(w * 64 + here.trailing_zeros() as usize);
        }
        // The next non-empty word after `w`, through the summary.
        let j = w + 1;
        let mut s = j / 64;
        let mut mask = !0u64 << (j % 64);
        while s < self.summary.len() {
            let m = self.summary[s] & mask;
            if m != 0 {
                let word = s * 64 + m.trailing_zeros() as usize;
                return Some(word * 64 + self.bits[word].trailing_zeros() as usize);
            }
            s += 1;
            mask = !0;
        }
        None
    }
}

/// The polygons of one zone from all its closed rings (as traced or joined): rings cut into
/// simple ones, shells and holes told apart by orientation, each hole given to the shell of
/// its own 4-connected piece (found by rays through the piece's pixels, `first_ring_right`).
/// Canonical order: polygons by their shell's first vertex, holes likewise.
pub fn polygons(rings: Vec<Vec<Pt>>) -> Vec<Polygon> {
    assemble(simple_rings(rings))
}

/// Closed rings (as traced or joined) cut at every vertex they pass twice into simple rings,
/// corners only, each starting at its first vertex in row-major order: the part of
/// [`polygons`] that needs no other ring (the zones kernel does it for a tile's closed rings
/// of zones crossing seams, on every thread, so that the seam step does not).
pub fn simple_rings(rings: Vec<Vec<Pt>>) -> Vec<Vec<Pt>> {
    rings
        .into_iter()
        .flat_map(|r| split_simple(corners_only(&r)))
        .map(canonical)
        .collect()
}

/// [`polygons`] of rings that [`simple_rings`] made.
pub fn assemble(simple: Vec<Vec<Pt>>) -> Vec<Polygon> {
    let mut polys: Vec<Polygon> = Vec::new();
    let mut holes: Vec<Vec<Pt>> = Vec::new();
    for r in simple {
        let a = area2(&r);
        if a > 0 {
            polys.push(Polygon {
                outer: r,
                holes: vec![],
            });
        } else {
            holes.push(r);
        }
    }
    let mut owner = vec![0usize; holes.len()];
    if polys.len() > 1 && !holes.is_empty() {
        // Rings: shells first, then holes; each hole's chain of "first ring to the right"
        // ends at the shell of its piece.
        let ns = polys.len();
        let next = {
            let all: Vec<&[Pt]> = polys
                .iter()
                .map(|p| p.outer.as_slice())
                .chain(holes.iter().map(Vec::as_slice))
                .collect();
            let hole_ids: Vec<usize> = (ns..all.len()).collect();
            first_ring_right(&all, &hole_ids)
        };
        let mut of_ring = vec![usize::MAX; ns + holes.len()];
        (0..ns).for_each(|s| of_ring[s] = s);
        for h in 0..holes.len() {
            let mut path = vec![ns + h];
            let mut r = next[h];
            while of_ring[r] == usize::MAX {
                path.push(r);
                r = next[r - ns];
            }
            let o = of_ring[r];
            path.into_iter().for_each(|p| of_ring[p] = o);
        }
        owner.copy_from_slice(&of_ring[ns..]);
    }
    // Each shell's holes by first vertex: all holes ordered once (stable, keys read once), then
    // handed out in that order (sorting each shell's holes read every hole's first vertex at
    // each comparison: a cache miss apiece in the largest zones).
    let keys: Vec<(u32, u32)> = holes.iter().map(|h| (h[0].1, h[0].0)).collect();
    let mut order: Vec<u32> = (0..holes.len() as u32).collect();
    order.sort_by_key(|&h| keys[h as usize]);
    let mut holes: Vec<Option<Vec<Pt>>> = holes.into_iter().map(Some).collect();
    for h in order {
        let ring = holes[h as usize].take().expect("each hole handed out once");
        polys[owner[h as usize]].holes.push(ring);
    }
    polys.sort_by_key(|p| (p.outer[0].1, p.outer[0].0));
    polys
}

/// Twice the area of the polygons, in pixels (shells minus holes).
pub fn pixel_area2(polys: &[Polygon]) -> i128 {
    polys
        .iter()
        .map(|p| area2(&p.outer) + p.holes.iter().map(|h| area2(h)).sum::<i128>())
        .sum()
}

/// The polygons as an OGC WKB MultiPolygon (little-endian) in map coordinates through the
/// geotransform `gt`. Shells wind counter-clockwise and holes clockwise on the map (as RFC 7946
/// asks), whatever the sign of the geotransform.
pub fn to_wkb(polys: &[Polygon], gt: &[f64; 6]) -> Vec<u8> {
    to_wkb_on(polys, gt, 1).0
}

/// [`to_wkb`] written on up to `threads` threads when it is large (each writes a run of
/// polygons into its own part of the buffer), and [`pixel_area2`] of the polygons, taken on the
/// way: the largest zone of a nightly rerun (1.8 M vertices) was 45 ms of WKB on one thread,
/// on the path every other step waits on.
pub fn to_wkb_on(polys: &[Polygon], gt: &[f64; 6], threads: usize) -> (Vec<u8>, i128) {
    // Sized exactly: a zone of millions of vertices is not copied as the buffer grows.
    let lens: Vec<usize> = polys.iter().map(polygon_wkb_len).collect();
    let size = 9 + lens.iter().sum::<usize>();
    let runs = if size < PARALLEL_WKB_BYTES {
        1
    } else {
        threads
    };
    wkb_in_runs(polys, gt, &lens, size, runs)
}

/// [`to_wkb_on`] in `runs` runs of polygons (`lens`: each one's WKB length, `size` the
/// whole), each on a thread of its own but the first.
fn wkb_in_runs(
    polys: &[Polygon],
    gt: &[f64; 6],
    lens: &[usize],
    size: usize,
    runs: usize,
) -> (Vec<u8>, i128) {
    let runs = runs.clamp(1, polys.len().max(1));
    let mut b = vec![0u8; size];
    b[0] = 1;
    b[1..5].copy_from_slice(&6u32.to_le_bytes());
    b[5..9].copy_from_slice(&(polys.len() as u32).to_le_bytes());
    // Runs of polygons of about equal bytes, each with its part of the buffer.
    let mut parts: Vec<(&[Polygon], &mut [u8])> = Vec::with_capacity(runs);
    let (mut rest, mut out) = (polys, &mut b[9..]);
    let mut lens = lens;
    for k in (1..=runs).rev() {
        let want = out.len() / k;
        let (mut n, mut bytes) = (0, 0);
        while n < rest.len() && (bytes < want || k == 1) {
            bytes += lens[n];
            n += 1;
        }
        let (here, later) = std::mem::take(&mut out).split_at_mut(bytes);
        parts.push((&rest[..n], here));
        (rest, out, lens) = (&rest[n..], later, &lens[n..]);
    }
    let geo = WkbGeo::of(gt);
    let area = std::thread::scope(|s| {
        let mut parts = parts.into_iter();
        let first = parts.next();
        let others: Vec<_> = parts
            .map(|(ps, out)| s.spawn(move || geo.write(ps, out)))
            .collect();
        let here = first.map_or(0, |(ps, out)| geo.write(ps, out));
        here + others
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .sum::<i128>()
    });
    (b, area)
}

/// WKB above this size is written on several threads (below, starting them costs more).
const PARALLEL_WKB_BYTES: usize = 4 << 20;

/// The WKB bytes of one polygon: byte order, type, ring count, then each closed ring.
fn polygon_wkb_len(p: &Polygon) -> usize {
    9 + p.rings().map(|r| 4 + 16 * (r.len() + 1)).sum::<usize>()
}

/// Where the pixel corner `(column, row)` lies on the map by the geotransform `gt`: every
/// vertex a zone's geometry has, and so (`io::vector`) the corners of its envelope.
pub fn corner_at(gt: &[f64; 6], (c, r): Pt) -> (f64, f64) {
    let (c, r) = (c as f64, r as f64);
    (gt[0] + c * gt[1] + r * gt[2], gt[3] + c * gt[4] + r * gt[5])
}

/// Pixel corners to map coordinates, and whether rings are written backwards.
#[derive(Clone, Copy)]
struct WkbGeo {
    gt: [f64; 6],
    reverse: bool,
}

impl WkbGeo {
    fn of(gt: &[f64; 6]) -> WkbGeo {
        // Pixel shells are clockwise on a map whose rows go down (negative determinant).
        WkbGeo {
            gt: *gt,
            reverse: gt[1] * gt[5] - gt[2] * gt[4] < 0.0,
        }
    }

    /// Writes `polys` into `out` (exactly their WKB length); returns twice their pixel area.
    fn write(&self, polys: &[Polygon], out: &mut [u8]) -> i128 {
        let gt = &self.gt;
        let at = |p: Pt| corner_at(gt, p);
        let mut out = out;
        let mut take = |n: usize| {
            let (here, rest) = std::mem::take(&mut out).split_at_mut(n);
            out = rest;
            here
        };
        let mut area = 0i128;
        for p in polys {
            let head = take(9);
            head[0] = 1;
            head[1..5].copy_from_slice(&3u32.to_le_bytes());
            head[5..9].copy_from_slice(&(1 + p.holes.len() as u32).to_le_bytes());
            for ring in p.rings() {
                area += area2(ring);
                take(4).copy_from_slice(&(ring.len() as u32 + 1).to_le_bytes());
                let mut xy = take(16 * (ring.len() + 1)).chunks_exact_mut(16);
                let mut put = |&v: &Pt| {
                    let (x, y) = at(v);
                    let cell = xy.next().expect("sized for every vertex");
                    cell[..8].copy_from_slice(&x.to_le_bytes());
                    cell[8..].copy_from_slice(&y.to_le_bytes());
                };
                // Closed: the first vertex again at the end (reversed: the same ring
                // backwards, from the same first vertex). No index arithmetic per vertex: the
                // largest zones have millions.
                let (first, rest) = ring.split_first().expect("a ring has vertices");
                put(first);
                if self.reverse {
                    rest.iter().rev().for_each(&mut put);
                } else {
                    rest.iter().for_each(&mut put);
                }
                put(first);
            }
        }
        debug_assert!(out.is_empty());
        area
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::label::label;
    use crate::algo::params::Connectivity;

    /// Whole-raster outlines of `mask` (`w × h`) traced as one tile.
    fn whole(mask: &[bool], w: usize, h: usize, conn: Connectivity) -> Vec<Vec<Polygon>> {
        traced(mask, w, h, conn)
            .into_iter()
            .map(|o| {
                assert!(o.chains.is_empty());
                polygons(o.rings)
            })
            .collect()
    }

    /// The outlines of `mask` (`w × h`) traced as one tile, as the zones kernel gives them.
    fn traced(mask: &[bool], w: usize, h: usize, conn: Connectivity) -> Vec<Outline> {
        let labels = label(mask, w, h, conn);
        let mut padded = vec![false; (w + 2) * (h + 2)];
        for y in 0..h {
            for x in 0..w {
                padded[(y + 1) * (w + 2) + x + 1] = mask[y * w + x];
            }
        }
        trace_tile(&padded, Rect { x: 0, y: 0, w, h }, &labels)
    }

    /// The turn table is the sharpest right turn the mask itself gives, at every vertex whose
    /// four pixels are in the core, for every one of their 16 patterns and every arriving edge.
    #[test]
    fn the_turn_table_is_the_masks_own_turn_at_every_inner_vertex() {
        let core = Rect {
            x: 0,
            y: 0,
            w: 2,
            h: 2,
        };
        let labels = label(&[true; 4], 2, 2, Connectivity::Eight);
        let mut arrivals = 0;
        for pattern in 0..16u8 {
            // The four pixels around vertex (1, 1); the halo (outside the core) is empty.
            let mut padded = vec![false; 16];
            for (k, (x, y)) in [(0usize, 0usize), (1, 0), (0, 1), (1, 1)]
                .into_iter()
                .enumerate()
            {
                padded[(y + 1) * 4 + x + 1] = pattern & (1 << k) != 0;
            }
            let m = TileMask {
                padded: &padded,
                core,
                labels: &labels,
            };
            let edges = boundary_edges(&padded, core);
            let v = (1i64, 1i64);
            let bits = edges[3 + 1];
            for d in Dir::ALL {
                let (sx, sy) = d.step();
                if !m.edge((v.0 - sx, v.1 - sy), d).1 {
                    continue;
                }
                arrivals += 1;
                assert_eq!(
                    Dir::ALL[TURNS[bits as usize][d as usize] as usize],
                    m.succ(v, d),
                    "pattern {pattern:04b}, arriving {d:?}"
                );
            }
        }
        // Every pattern but the empty and the full one has edges arriving at the vertex.
        assert!(arrivals >= 14, "{arrivals}");
    }

    fn mask(rows: &[&str]) -> (Vec<bool>, usize, usize) {
        let m = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| b == b'#'))
            .collect();
        (m, rows[0].len(), rows.len())
    }

    /// A random `w × h` mask (xorshift from `seed`), `density` tenths set.
    fn random_mask(w: usize, h: usize, seed: u64, density: u64) -> Vec<bool> {
        let mut s = seed | 1;
        (0..w * h)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                s % 10 < density
            })
            .collect()
    }

    /// A MultiPolygon WKB read back as its rings' points (a reader of its own, not the writer).
    fn read_wkb(b: &[u8]) -> Vec<Vec<Vec<(f64, f64)>>> {
        struct Cursor<'a>(&'a [u8], usize);
        impl Cursor<'_> {
            fn take<const N: usize>(&mut self) -> [u8; N] {
                let v = self.0[self.1..self.1 + N].try_into().unwrap();
                self.1 += N;
                v
            }
            fn u32(&mut self) -> u32 {
                u32::from_le_bytes(self.take())
            }
            fn f64(&mut self) -> f64 {
                f64::from_le_bytes(self.take())
            }
        }
        let mut c = Cursor(b, 0);
        assert_eq!((c.take::<1>()[0], c.u32()), (1, 6));
        let polys = (0..c.u32())
            .map(|_| {
                assert_eq!((c.take::<1>()[0], c.u32()), (1, 3));
                (0..c.u32())
                    .map(|_| (0..c.u32()).map(|_| (c.f64(), c.f64())).collect())
                    .collect()
            })
            .collect();
        assert_eq!(c.1, b.len(), "nothing after the last polygon");
        polys
    }

    proptest::proptest! {
        /// WKB written in any number of runs on as many threads holds each polygon's rings
        /// closed, in map coordinates, shells counter-clockwise on the map whatever the
        /// geotransform's sign, and the area taken on the way is the polygons' pixel area.
        #[test]
        fn wkb_in_runs_holds_every_ring_in_order(
            (w, h) in (1usize..40, 1usize..40),
            seed in proptest::prelude::any::<u64>(),
            density in 2u64..9,
            runs in 1usize..6,
            north_up in proptest::prelude::any::<bool>(),
        ) {
            let m = random_mask(w, h, seed, density);
            let polys: Vec<Polygon> = whole(&m, w, h, Connectivity::Eight).into_iter().flatten().collect();
            let gt = if north_up { [500.0, 2.0, 0.0, 900.0, 0.0, -2.0] } else { [-3.0, 0.5, 0.0, 7.0, 0.0, 0.5] };
            let lens: Vec<usize> = polys.iter().map(polygon_wkb_len).collect();
            let size = 9 + lens.iter().sum::<usize>();
            let (b, area) = wkb_in_runs(&polys, &gt, &lens, size, runs);
            proptest::prop_assert_eq!(area, pixel_area2(&polys));
            let read = read_wkb(&b);
            proptest::prop_assert_eq!(read.len(), polys.len());
            for (p, got) in polys.iter().zip(&read) {
                let rings: Vec<&Vec<Pt>> = p.rings().collect();
                proptest::prop_assert_eq!(rings.len(), got.len());
                for (k, (ring, pts)) in rings.iter().zip(got).enumerate() {
                    let map = |&(c, r): &Pt| (gt[0] + c as f64 * gt[1], gt[3] + r as f64 * gt[5]);
                    let mut want: Vec<(f64, f64)> = vec![map(&ring[0])];
                    if north_up {
                        want.extend(ring[1..].iter().rev().map(map));
                    } else {
                        want.extend(ring[1..].iter().map(map));
                    }
                    want.push(map(&ring[0]));
                    proptest::prop_assert_eq!(&want, pts);
                    // Shoelace on the map: shells positive (counter-clockwise), holes negative.
                    let a: f64 = pts.windows(2).map(|q| q[0].0 * q[1].1 - q[1].0 * q[0].1).sum();
                    proptest::prop_assert_eq!(a > 0.0, k == 0, "ring {} of a polygon", k);
                }
            }
        }
    }

    #[test]
    fn one_pixel_is_a_unit_square() {
        let (m, w, h) = mask(&["...", ".#.", "..."]);
        let z = whole(&m, w, h, Connectivity::Eight);
        assert_eq!(
            z,
            vec![vec![Polygon {
                outer: vec![(1, 1), (2, 1), (2, 2), (1, 2)],
                holes: vec![]
            }]]
        );
    }

    #[test]
    fn corner_touch_makes_two_polygons_of_one_zone_or_two_zones() {
        let (m, w, h) = mask(&["#.", ".#"]);
        let eight = whole(&m, w, h, Connectivity::Eight);
        assert_eq!(eight.len(), 1);
        assert_eq!(eight[0].len(), 2, "one zone, two pieces meeting at a point");
        let four = whole(&m, w, h, Connectivity::Four);
        assert_eq!(four.len(), 2);
        assert!(four.iter().all(|z| z.len() == 1));
    }

    #[test]
    fn ring_touching_itself_becomes_shell_and_hole() {
        // A C whose tips meet at a corner: one piece enclosing a hole that touches the shell.
        let (m, w, h) = mask(&["###.", "#..#", "####"]);
        let z = whole(&m, w, h, Connectivity::Four);
        assert_eq!(z.len(), 1);
        assert_eq!(z[0].len(), 1);
        let p = &z[0][0];
        assert_eq!(p.holes.len(), 1);
        assert_eq!(p.holes[0].len(), 4, "the 2×1 hole: a rectangle");
        assert_eq!(pixel_area2(&z[0]), 2 * 9);
        // No ring passes a vertex twice.
        for r in std::iter::once(&p.outer).chain(&p.holes) {
            let mut s = r.clone();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), r.len());
        }
    }

    #[test]
    fn island_in_a_hole_is_its_own_polygon() {
        let (m, w, h) = mask(&["#####", "#...#", "#.#.#", "#...#", "#####"]);
        let z = whole(&m, w, h, Connectivity::Eight);
        assert_eq!(z.len(), 2);
        assert_eq!(z[0][0].holes.len(), 1);
        assert_eq!(pixel_area2(&z[0]), 2 * 16);
        assert_eq!(pixel_area2(&z[1]), 2);
    }

    #[test]
    fn chains_of_two_tiles_close_into_the_whole_ring() {
        // A 4×2 block split by a vertical seam at x = 2.
        let (m, w, h) = mask(&["....", ".##.", ".##.", "...."]);
        let full = whole(&m, w, h, Connectivity::Eight);
        let labels_of = |core: Rect| {
            let sub: Vec<bool> = (0..core.h)
                .flat_map(|y| (0..core.w).map(move |x| (x, y)))
                .map(|(x, y)| m[(core.y + y) * w + core.x + x])
                .collect();
            label(&sub, core.w, core.h, Connectivity::Eight)
        };
        let padded_of = |core: Rect| {
            let mut p = vec![false; (core.w + 2) * (core.h + 2)];
            for y in 0..core.h + 2 {
                for x in 0..core.w + 2 {
                    let (gx, gy) = (core.x as i64 + x as i64 - 1, core.y as i64 + y as i64 - 1);
                    if gx >= 0 && gy >= 0 && (gx as usize) < w && (gy as usize) < h {
                        p[y * (core.w + 2) + x] = m[gy as usize * w + gx as usize];
                    }
                }
            }
            p
        };
        let mut chains = vec![];
        for core in [
            Rect {
                x: 0,
                y: 0,
                w: 2,
                h: 4,
            },
            Rect {
                x: 2,
                y: 0,
                w: 2,
                h: 4,
            },
        ] {
            let o = trace_tile(&padded_of(core), core, &labels_of(core));
            assert_eq!(o.len(), 1);
            assert!(o[0].rings.is_empty());
            chains.extend(o[0].chains.clone());
        }
        let rings = close_chains(chains).unwrap();
        assert_eq!(polygons(rings), full[0]);
    }

    /// The first vertical edge of any ring to the right of each hole's probe, by looking at
    /// every edge.
    fn brute_first_right(rings: &[&[Pt]], holes: &[usize]) -> Vec<usize> {
        let mut all = vec![];
        for (ri, r) in rings.iter().enumerate() {
            let n = r.len();
            for i in 0..n {
                let (a, b) = (r[i], r[(i + 1) % n]);
                if a.0 == b.0 {
                    all.push((a.1.min(b.1), a.1.max(b.1), a.0, ri));
                }
            }
        }
        holes
            .iter()
            .map(|&h| {
                let (x, row) = ray_start(rings[h]);
                all.iter()
                    .filter(|e| e.0 <= row && row < e.1 && e.2 > x)
                    .min_by_key(|e| e.2)
                    .unwrap()
                    .3
            })
            .collect()
    }

    proptest::proptest! {
        /// The sweep finds, for every hole of every zone of random masks, the ring that
        /// looking at every edge finds.
        #[test]
        fn first_ring_right_equals_brute_force(
            (w, h) in proptest::prop_oneof![(1usize..30, 1usize..30), (60usize..300, 1usize..8)],
            seed in proptest::prelude::any::<u64>(),
            density in 2u64..9, four in proptest::prelude::any::<bool>(),
        ) {
            let m = random_mask(w, h, seed, density);
            let conn = if four { Connectivity::Four } else { Connectivity::Eight };
            for o in traced(&m, w, h, conn) {
                let simple: Vec<Vec<Pt>> = o
                    .rings
                    .into_iter()
                    .flat_map(|r| split_simple(corners_only(&r)))
                    .collect();
                let rings: Vec<&[Pt]> = simple.iter().map(Vec::as_slice).collect();
                let holes: Vec<usize> = (0..rings.len()).filter(|&i| area2(rings[i]) < 0).collect();
                proptest::prop_assert_eq!(
                    first_ring_right(&rings, &holes),
                    brute_first_right(&rings, &holes)
                );
            }
        }

        /// The column set answers "next member after x" as an ordered set does, across words
        /// and summary words.
        #[test]
        fn columns_answer_as_an_ordered_set(
            n in 1usize..20_000,
            ops in proptest::collection::vec((proptest::prelude::any::<bool>(), 0usize..20_000, 0usize..20_000), 1..400),
        ) {
            let mut c = Columns::new(n);
            let mut set = std::collections::BTreeSet::new();
            for (insert, i, q) in ops {
                let (i, q) = (i % n, q % n);
                if insert {
                    c.set(i);
                    set.insert(i);
                } else if set.remove(&i) {
                    c.clear(i);
                }
                proptest::prop_assert_eq!(c.next_after(q), set.range(q + 1..).next().copied());
            }
        }
    }
}
