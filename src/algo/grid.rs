//! The tile grid: how a raster is cut into cores, and the 1-pixel halo each core is read with.

use thiserror::Error;

/// An axis-aligned block of pixels, in raster coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Rect {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

impl Rect {
    pub fn len(&self) -> usize {
        self.w * self.h
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Whether `inner` lies within this block.
    pub fn contains(&self, inner: Rect) -> bool {
        inner.x >= self.x
            && inner.y >= self.y
            && inner.x + inner.w <= self.x + self.w
            && inner.y + inner.h <= self.y + self.h
    }
    /// The values of `inner` (row-major) cut out of `values`, the row-major values of this
    /// block, which contains `inner`.
    pub fn cut<T: Copy>(&self, values: &[T], inner: Rect) -> Vec<T> {
        debug_assert!(self.contains(inner) && values.len() == self.len());
        let (ox, oy) = (inner.x - self.x, inner.y - self.y);
        let mut out = Vec::with_capacity(inner.len());
        for y in oy..oy + inner.h {
            out.extend_from_slice(&values[y * self.w + ox..][..inner.w]);
        }
        out
    }
}

/// Position of a tile in the grid (row-major index = `row * cols + col`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
pub struct TileId {
    pub row: usize,
    pub col: usize,
}

/// A tile's core and the halo around it.
///
/// The halo is always exactly one pixel on every side; where it falls outside the raster the
/// reader fills it with NaN ("not there"), so kernels never need to know where the raster ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    core: Rect,
    raster_w: usize,
    raster_h: usize,
}

impl Window {
    /// The pixels this tile owns and writes.
    pub fn core(&self) -> Rect {
        self.core
    }
    /// Size of the padded buffer: core plus one pixel each side.
    pub fn padded_size(&self) -> (usize, usize) {
        (self.core.w + 2, self.core.h + 2)
    }
    /// The part of the padded window that lies inside the raster, and where it goes in the
    /// padded buffer: `(read rect in raster coordinates, offset x, offset y in the buffer)`.
    pub fn readable(&self) -> (Rect, usize, usize) {
        let x0 = self.core.x.saturating_sub(1);
        let y0 = self.core.y.saturating_sub(1);
        let x1 = (self.core.x + self.core.w + 1).min(self.raster_w);
        let y1 = (self.core.y + self.core.h + 1).min(self.raster_h);
        let rect = Rect {
            x: x0,
            y: y0,
            w: x1 - x0,
            h: y1 - y0,
        };
        (rect, x0 + 1 - self.core.x, y0 + 1 - self.core.y)
    }
}

impl Window {
    /// The piece of the ring towards direction [`AROUND`]`[d]` that lies inside the raster,
    /// as [`Window::readable`] gives the whole window: `None` when it lies outside (then there
    /// is no neighbour tile there either: the tiles cover the raster).
    pub fn ring_piece(&self, d: usize) -> Option<(Rect, usize, usize)> {
        let (dr, dc) = AROUND[d];
        // Along one axis: the pixel before the core, the core's span, or the pixel after it.
        let span = |c: isize, start: usize, n: usize, limit: usize| match c {
            -1 => start.checked_sub(1).map(|s| (s, 1)),
            0 => Some((start, n)),
            _ => (start + n < limit).then_some((start + n, 1)),
        };
        let (x, w) = span(dc, self.core.x, self.core.w, self.raster_w)?;
        let (y, h) = span(dr, self.core.y, self.core.h, self.raster_h)?;
        Some((
            Rect { x, y, w, h },
            x + 1 - self.core.x,
            y + 1 - self.core.y,
        ))
    }

    /// Sets every pixel of a padded buffer that lies outside the raster to `value` (the rest is
    /// what the reader fills).
    pub fn fill_outside<T: Copy>(&self, buf: &mut [T], value: T) {
        let (pw, ph) = self.padded_size();
        let (rect, ox, oy) = self.readable();
        for y in 0..ph {
            let row = &mut buf[y * pw..(y + 1) * pw];
            if y < oy || y >= oy + rect.h {
                row.fill(value);
            } else {
                row[..ox].fill(value);
                row[ox + rect.w..].fill(value);
            }
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum GridError {
    #[error("tile size {0} is too small: a tile must be at least {MIN_TILE} pixels so its core is larger than the 1-pixel halo")]
    TileTooSmall(usize),
    #[error("tile size {0} is too large: at most {MAX_TILE} pixels")]
    TileTooLarge(usize),
    #[error("the raster is empty ({0}×{1} pixels)")]
    Empty(usize, usize),
}

/// The eight neighbour directions `(row, col)` of a tile, in row-major order (the order of
/// every per-neighbour array: `stitch`, `rim`).
pub const AROUND: [(isize, isize); 8] = [
    (-1, -1),
    (-1, 0),
    (-1, 1),
    (0, -1),
    (0, 1),
    (1, -1),
    (1, 0),
    (1, 1),
];

/// Smallest tile side accepted.
pub const MIN_TILE: usize = 3;
/// Largest tile side accepted (keeps one tile's buffers within a few GiB and labels within u32).
pub const MAX_TILE: usize = 16384;

/// A raster of `width × height` pixels cut into square tiles of `tile` pixels (the last row and
/// column of tiles may be smaller).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TileGrid {
    width: usize,
    height: usize,
    tile: usize,
}

impl TileGrid {
    pub fn new(width: usize, height: usize, tile: usize) -> Result<Self, GridError> {
        if tile < MIN_TILE {
            return Err(GridError::TileTooSmall(tile));
        }
        if tile > MAX_TILE {
            return Err(GridError::TileTooLarge(tile));
        }
        if width == 0 || height == 0 {
            return Err(GridError::Empty(width, height));
        }
        Ok(TileGrid {
            width,
            height,
            tile,
        })
    }
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn tile_size(&self) -> usize {
        self.tile
    }
    pub fn cols(&self) -> usize {
        self.width.div_ceil(self.tile)
    }
    pub fn rows(&self) -> usize {
        self.height.div_ceil(self.tile)
    }
    pub fn len(&self) -> usize {
        self.rows() * self.cols()
    }
    pub fn is_empty(&self) -> bool {
        false
    }
    pub fn index(&self, id: TileId) -> usize {
        id.row * self.cols() + id.col
    }
    pub fn id(&self, index: usize) -> TileId {
        TileId {
            row: index / self.cols(),
            col: index % self.cols(),
        }
    }
    /// All tiles, row by row (the order readers take them in, so neighbours finish close in time).
    pub fn tiles(&self) -> impl Iterator<Item = TileId> + '_ {
        (0..self.len()).map(|i| self.id(i))
    }
    /// The order tiles are read in: vertical bands about `band_px` pixels wide (at least one
    /// tile), row by row inside each band. Neighbouring windows then share source blocks within
    /// a short time, so a bounded block cache decodes each source block about once whatever
    /// the raster's width.
    pub fn reading_order(&self, band_px: usize) -> Vec<TileId> {
        let band = (band_px / self.tile).max(1);
        let mut order = Vec::with_capacity(self.len());
        for c0 in (0..self.cols()).step_by(band) {
            for row in 0..self.rows() {
                for col in c0..(c0 + band).min(self.cols()) {
                    order.push(TileId { row, col });
                }
            }
        }
        order
    }
    pub fn core(&self, id: TileId) -> Rect {
        let x = id.col * self.tile;
        let y = id.row * self.tile;
        Rect {
            x,
            y,
            w: self.tile.min(self.width - x),
            h: self.tile.min(self.height - y),
        }
    }
    pub fn window(&self, id: TileId) -> Window {
        Window {
            core: self.core(id),
            raster_w: self.width,
            raster_h: self.height,
        }
    }
    /// The tile at `(row + dr, col + dc)`, if it exists.
    pub fn neighbour(&self, id: TileId, dr: isize, dc: isize) -> Option<TileId> {
        let r = id.row.checked_add_signed(dr)?;
        let c = id.col.checked_add_signed(dc)?;
        (r < self.rows() && c < self.cols()).then_some(TileId { row: r, col: c })
    }
    /// The indices of the tiles around tile `index` (up to eight; [`AROUND`] order).
    pub fn around(&self, index: usize) -> impl Iterator<Item = usize> + '_ {
        let id = self.id(index);
        AROUND
            .iter()
            .filter_map(move |&(dr, dc)| self.neighbour(id, dr, dc))
            .map(|n| self.index(n))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_block_cut_out_of_a_block_is_its_values() {
        let outer = Rect {
            x: 3,
            y: 5,
            w: 4,
            h: 3,
        };
        let values: Vec<usize> = (0..outer.len()).collect();
        let inner = Rect {
            x: 4,
            y: 6,
            w: 2,
            h: 2,
        };
        assert!(outer.contains(inner) && outer.contains(outer));
        assert_eq!(outer.cut(&values, inner), vec![5, 6, 9, 10]);
        assert_eq!(outer.cut(&values, outer), values);
        assert!(!outer.contains(Rect { x: 2, ..inner }));
        assert!(!outer.contains(Rect { w: 4, ..inner }));
        assert!(!inner.contains(outer));
    }

    #[test]
    fn cores_partition_the_raster() {
        for (w, h, t) in [(10, 7, 3), (1, 1, 3), (1024, 1000, 1024), (5, 9, 4)] {
            let g = TileGrid::new(w, h, t).unwrap();
            let mut seen = vec![0u8; w * h];
            for id in g.tiles() {
                let c = g.core(id);
                for y in c.y..c.y + c.h {
                    for x in c.x..c.x + c.w {
                        seen[y * w + x] += 1;
                    }
                }
            }
            assert!(seen.iter().all(|&s| s == 1), "{w}x{h} tile {t}");
        }
    }

    #[test]
    fn reading_order_visits_every_tile_once_band_by_band() {
        let g = TileGrid::new(100, 30, 10).unwrap();
        let order = g.reading_order(40);
        let mut seen: Vec<usize> = order.iter().map(|&t| g.index(t)).collect();
        assert_eq!(
            order[..5],
            [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0)].map(|(row, col)| TileId { row, col })
        );
        assert_eq!(order[12], TileId { row: 0, col: 4 });
        seen.sort();
        assert_eq!(seen, (0..g.len()).collect::<Vec<_>>());
    }

    #[test]
    fn halo_is_clipped_at_raster_edges() {
        let g = TileGrid::new(10, 10, 4).unwrap();
        let (r, ox, oy) = g.window(TileId { row: 0, col: 0 }).readable();
        assert_eq!(
            (r, ox, oy),
            (
                Rect {
                    x: 0,
                    y: 0,
                    w: 5,
                    h: 5
                },
                1,
                1
            )
        );
        let (r, ox, oy) = g.window(TileId { row: 1, col: 1 }).readable();
        assert_eq!(
            (r, ox, oy),
            (
                Rect {
                    x: 3,
                    y: 3,
                    w: 6,
                    h: 6
                },
                0,
                0
            )
        );
        let (r, ox, oy) = g.window(TileId { row: 2, col: 2 }).readable();
        assert_eq!(
            (r, ox, oy),
            (
                Rect {
                    x: 7,
                    y: 7,
                    w: 3,
                    h: 3
                },
                0,
                0
            )
        );
        assert_eq!(g.window(TileId { row: 2, col: 2 }).padded_size(), (4, 4));
    }

    #[test]
    fn the_ring_pieces_inside_the_raster_are_the_readable_window_less_its_core() {
        // Hand-computed: the middle tile of a 10 × 10 raster in tiles of 4 (core 4..8 × 4..8).
        let g = TileGrid::new(10, 10, 4).unwrap();
        let w = g.window(TileId { row: 1, col: 1 });
        let r = |x, y, w, h| Rect { x, y, w, h };
        assert_eq!(w.ring_piece(0), Some((r(3, 3, 1, 1), 0, 0)));
        assert_eq!(w.ring_piece(1), Some((r(4, 3, 4, 1), 1, 0)));
        assert_eq!(w.ring_piece(4), Some((r(8, 4, 1, 4), 5, 1)));
        assert_eq!(w.ring_piece(7), Some((r(8, 8, 1, 1), 5, 5)));
        // Every tile: the pieces and the core cover the readable window once, each piece
        // where `readable` puts it; a piece is missing exactly where there is no neighbour.
        for g in [
            TileGrid::new(10, 10, 4).unwrap(),
            TileGrid::new(7, 5, 3).unwrap(),
        ] {
            for id in g.tiles() {
                let w = g.window(id);
                let (read, ox, oy) = w.readable();
                let mut covered = vec![0; read.len()];
                let mut mark = |p: Rect, px: usize, py: usize| {
                    for y in p.y..p.y + p.h {
                        for x in p.x..p.x + p.w {
                            assert_eq!(
                                (x - read.x + ox, y - read.y + oy),
                                (x - p.x + px, y - p.y + py)
                            );
                            covered[(y - read.y) * read.w + x - read.x] += 1;
                        }
                    }
                };
                mark(w.core(), 1, 1);
                for (d, &(dr, dc)) in AROUND.iter().enumerate() {
                    let piece = w.ring_piece(d);
                    assert_eq!(
                        piece.is_some(),
                        g.neighbour(id, dr, dc).is_some(),
                        "{id:?} {d}"
                    );
                    if let Some((p, px, py)) = piece {
                        mark(p, px, py);
                    }
                }
                assert!(covered.iter().all(|&c| c == 1), "{id:?}");
            }
        }
    }

    #[test]
    fn fill_outside_marks_exactly_the_pixels_beyond_the_raster() {
        let g = TileGrid::new(5, 4, 3).unwrap();
        for id in g.tiles() {
            let w = g.window(id);
            let (pw, ph) = w.padded_size();
            let mut buf = vec![0u8; pw * ph];
            w.fill_outside(&mut buf, 1);
            let c = w.core();
            for y in 0..ph {
                for x in 0..pw {
                    let (rx, ry) = (c.x as isize + x as isize - 1, c.y as isize + y as isize - 1);
                    let outside = rx < 0 || ry < 0 || rx >= 5 || ry >= 4;
                    assert_eq!(buf[y * pw + x] == 1, outside, "{id:?} ({x},{y})");
                }
            }
        }
    }

    #[test]
    fn the_tiles_around_a_tile_are_its_eight_neighbours_inside_the_grid() {
        let g = TileGrid::new(50, 40, 10).unwrap(); // 5 × 4 tiles
        let around = |row, col| {
            let mut a: Vec<usize> = g.around(g.index(TileId { row, col })).collect();
            a.sort();
            a
        };
        assert_eq!(around(0, 0), vec![1, 5, 6]);
        assert_eq!(around(1, 1), vec![0, 1, 2, 5, 7, 10, 11, 12]);
        assert_eq!(around(3, 4), vec![13, 14, 18]);
    }

    #[test]
    fn rejects_tiles_without_room_for_a_halo() {
        assert_eq!(TileGrid::new(10, 10, 2), Err(GridError::TileTooSmall(2)));
        assert!(TileGrid::new(0, 10, 8).is_err());
    }
}
