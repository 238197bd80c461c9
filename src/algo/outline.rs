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
    // Edges of the core's pixels not yet traced: 4 bits per vertex of the core.
    let vw = core.w + 1;
    let mut todo = vec![0u8; vw * (core.h + 1)];
    let vidx = |(x, y): (i64, i64)| (y as usize - core.y) * vw + (x as usize - core.x);
    for ly in 0..core.h {
        for lx in 0..core.w {
            if labels.labels[ly * core.w + lx] == 0 {
                continue;
            }
            let (x, y) = ((core.x + lx) as i64, (core.y + ly) as i64);
            for (v, d) in [
                ((x, y), Dir::E),
                ((x + 1, y), Dir::S),
                ((x + 1, y + 1), Dir::W),
                ((x, y + 1), Dir::N),
            ] {
                if m.edge(v, d).1 {
                    todo[vidx(v)] |= 1 << d as u8;
                }
            }
        }
    }
    // Walks from edge (v, d), clearing edges, until the ring closes or leaves the tile.
    let walk = |v0: (i64, i64), d0: Dir, todo: &mut Vec<u8>| -> (Vec<Pt>, Option<Dir>) {
        let pt = |v: (i64, i64)| (v.0 as u32, v.1 as u32);
        let mut pts = vec![pt(v0)];
        let (mut v, mut d) = (v0, d0);
        loop {
            todo[vidx(v)] &= !(1 << d as u8);
            let (sx, sy) = d.step();
            v = (v.0 + sx, v.1 + sy);
            let n = m.succ(v, d);
            if (v, n) == (v0, d0) {
                return (pts, None);
            }
            if !m.in_core(m.edge(v, n).0) {
                pts.push(pt(v));
                return (pts, Some(n));
            }
            if n != d {
                pts.push(pt(v));
            }
            d = n;
        }
    };
    // Chains first (they start where the previous edge is a neighbour's), then closed rings.
    let on_border = |(x, y): (i64, i64)| {
        x == core.x as i64
            || y == core.y as i64
            || x == (core.x + core.w) as i64
            || y == (core.y + core.h) as i64
    };
    for pass in 0..2 {
        for i in 0..todo.len() {
            let v = ((core.x + i % vw) as i64, (core.y + i / vw) as i64);
            if pass == 0 && !on_border(v) {
                continue;
            }
            for d in Dir::ALL {
                if todo[i] & (1 << d as u8) == 0 || (pass == 0 && m.pred_in_core(v, d)) {
                    continue;
                }
                let l = m.label(v, d) as usize - 1;
                match walk(v, d, &mut todo) {
                    (pts, Some(next)) => out[l].chains.push(Chain {
                        pts,
                        first: d,
                        next,
                    }),
                    (pts, None) => out[l].rings.push(pts),
                }
            }
        }
    }
    out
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
    let n = ring.len();
    (0..n)
        .map(|i| {
            let (a, b) = (ring[i], ring[(i + 1) % n]);
            a.0 as i128 * b.1 as i128 - b.0 as i128 * a.1 as i128
        })
        .sum()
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
/// shell or a hole reaching further right. One sweep over the rows, the vertical edges that
/// span the current row kept ordered by column.
fn first_ring_right(rings: &[&[Pt]], holes: &[usize]) -> Vec<usize> {
    // Vertical edges: (first row, end row, column, ring).
    let mut edges: Vec<(u32, u32, u32, usize)> = Vec::new();
    for (ri, r) in rings.iter().enumerate() {
        let n = r.len();
        for i in 0..n {
            let (a, b) = (r[i], r[(i + 1) % n]);
            if a.0 == b.0 {
                edges.push((a.1.min(b.1), a.1.max(b.1), a.0, ri));
            }
        }
    }
    // Probes: (row, column of the hole's rightmost vertical edge, hole).
    let mut probes: Vec<(u32, u32, usize)> = holes
        .iter()
        .map(|&h| {
            let r = rings[h];
            let n = r.len();
            let (x, row) = (0..n)
                .filter(|&i| r[i].0 == r[(i + 1) % n].0)
                .map(|i| (r[i].0, r[i].1.min(r[(i + 1) % n].1)))
                .max()
                .expect("a closed pixel ring has a vertical edge");
            (row, x, h)
        })
        .collect();
    probes.sort_unstable();
    let mut starts: Vec<usize> = (0..edges.len()).collect();
    starts.sort_unstable_by_key(|&e| edges[e].0);
    let mut ends = starts.clone();
    ends.sort_unstable_by_key(|&e| edges[e].1);
    // Edges spanning the current row, by column (two never share a column and a row).
    let mut active: std::collections::BTreeMap<u32, usize> = Default::default();
    let (mut si, mut ei) = (0, 0);
    let mut found = vec![usize::MAX; rings.len()];
    for (row, x, h) in probes {
        while ei < ends.len() && edges[ends[ei]].1 <= row {
            let e = edges[ends[ei]];
            if active.get(&e.2) == Some(&ends[ei]) {
                active.remove(&e.2);
            }
            ei += 1;
        }
        while si < starts.len() && edges[starts[si]].0 <= row {
            let e = edges[starts[si]];
            if e.1 > row {
                active.insert(e.2, starts[si]);
            }
            si += 1;
        }
        let (_, &e) = active
            .range(x + 1..)
            .next()
            .expect("a hole has its zone's pixels to its right");
        found[h] = edges[e].3;
    }
    holes.iter().map(|&h| found[h]).collect()
}

/// The polygons of one zone from all its closed rings (as traced or joined): rings cut into
/// simple ones, shells and holes told apart by orientation, each hole given to the shell of
/// its own 4-connected piece (found by rays through the piece's pixels, `first_ring_right`).
/// Canonical order: polygons by their shell's first vertex, holes likewise.
pub fn polygons(rings: Vec<Vec<Pt>>) -> Vec<Polygon> {
    let mut polys: Vec<Polygon> = Vec::new();
    let mut holes: Vec<Vec<Pt>> = Vec::new();
    for r in rings
        .into_iter()
        .flat_map(|r| split_simple(corners_only(&r)))
    {
        let a = area2(&r);
        let r = canonical(r);
        if a > 0 {
            polys.push(Polygon {
                outer: r,
                holes: vec![],
            });
        } else {
            holes.push(r);
        }
    }
    if polys.len() == 1 {
        polys[0].holes = holes;
    } else if !holes.is_empty() {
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
        let mut owner = vec![usize::MAX; ns + holes.len()];
        (0..ns).for_each(|s| owner[s] = s);
        for h in 0..holes.len() {
            let mut path = vec![ns + h];
            let mut r = next[h];
            while owner[r] == usize::MAX {
                path.push(r);
                r = next[r - ns];
            }
            let o = owner[r];
            path.into_iter().for_each(|p| owner[p] = o);
        }
        for (h, ring) in holes.into_iter().enumerate() {
            polys[owner[ns + h]].holes.push(ring);
        }
    }
    for p in &mut polys {
        p.holes.sort_by_key(|h| (h[0].1, h[0].0));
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
    let at = |(c, r): Pt| {
        let (c, r) = (c as f64, r as f64);
        (gt[0] + c * gt[1] + r * gt[2], gt[3] + c * gt[4] + r * gt[5])
    };
    // Pixel shells are clockwise on a map whose rows go down (negative determinant).
    let reverse = gt[1] * gt[5] - gt[2] * gt[4] < 0.0;
    let mut b = Vec::new();
    let u32le = |b: &mut Vec<u8>, v: u32| b.extend_from_slice(&v.to_le_bytes());
    b.push(1);
    u32le(&mut b, 6);
    u32le(&mut b, polys.len() as u32);
    for p in polys {
        b.push(1);
        u32le(&mut b, 3);
        u32le(&mut b, 1 + p.holes.len() as u32);
        for ring in std::iter::once(&p.outer).chain(&p.holes) {
            // Closed: the first vertex again at the end (reversed: the same ring backwards).
            let n = ring.len();
            u32le(&mut b, n as u32 + 1);
            for i in 0..=n {
                let (x, y) = at(ring[if reverse { (n - i) % n } else { i % n }]);
                b.extend_from_slice(&x.to_le_bytes());
                b.extend_from_slice(&y.to_le_bytes());
            }
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::label::label;
    use crate::algo::params::Connectivity;

    /// Whole-raster outlines of `mask` (`w × h`) traced as one tile.
    fn whole(mask: &[bool], w: usize, h: usize, conn: Connectivity) -> Vec<Vec<Polygon>> {
        let labels = label(mask, w, h, conn);
        let mut padded = vec![false; (w + 2) * (h + 2)];
        for y in 0..h {
            for x in 0..w {
                padded[(y + 1) * (w + 2) + x + 1] = mask[y * w + x];
            }
        }
        let core = Rect { x: 0, y: 0, w, h };
        trace_tile(&padded, core, &labels)
            .into_iter()
            .map(|o| {
                assert!(o.chains.is_empty());
                polygons(o.rings)
            })
            .collect()
    }

    fn mask(rows: &[&str]) -> (Vec<bool>, usize, usize) {
        let m = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| b == b'#'))
            .collect();
        (m, rows[0].len(), rows.len())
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
}
