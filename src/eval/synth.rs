//! Synthetic scenes with ground truth (the paper's synthetic procedure), deterministic for a seed.
//!
//! A scene is a bare-ground model built from multi-scale value noise, with levelled areas
//! (fields, terraces, car parks), narrow level lanes, buildings with flat roofs and tree
//! clusters on top; LiDAR-like noise on both models, DSM gaps, and an irregular survey edge
//! outside which both models are nodata. The truth is computed on the clean bare ground, before
//! noise: slope ≤ max slope, minus the object footprints, 8-connected components of at least the
//! minimum area.

use crate::algo::label::label;
use crate::algo::mask::class;
use crate::algo::params::{CellSize, Connectivity};
use crate::algo::slope::{horn_tan_sq, window_at};

/// The kind of terrain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Landscape {
    Rolling,
    Mountain,
    Urban,
}

impl Landscape {
    pub fn name(self) -> &'static str {
        match self {
            Landscape::Rolling => "rolling",
            Landscape::Mountain => "mountain",
            Landscape::Urban => "urban",
        }
    }
}

/// What to generate.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct SynthParams {
    pub width: usize,
    pub height: usize,
    /// Cell size in metres.
    pub res: f64,
    pub seed: u64,
    pub landscape: Landscape,
    /// Truth thresholds (SPEC defaults: 10°, 100 m²).
    pub max_slope_deg: f64,
    pub min_area_m2: f64,
    /// Objects lower than this above ground are not part of the truth's object footprint.
    pub object_height_m: f64,
    /// Compute the truth (skipped by the benchmark, which needs only the models).
    pub truth: bool,
}

impl SynthParams {
    /// Checks what a user can get wrong (exit 2): the size (at least 1 px a side, at most
    /// 4×10⁸ px), the cell size, the tile count for `tiles` files a side, and the truth's
    /// thresholds, validated as `detect` validates them.
    pub fn validate(&self, tiles: usize) -> crate::Result<()> {
        let bad = |m: String| crate::Error::Input(m);
        let (w, h) = (self.width, self.height);
        if w == 0 || h == 0 || w.saturating_mul(h) > 400_000_000 {
            return Err(bad(format!(
                "--size {w} {h}: each side must be at least 1 and the scene at most 4×10⁸ pixels"
            )));
        }
        if !(self.res.is_finite() && self.res > 0.0) {
            return Err(bad(format!(
                "--res must be a finite number greater than 0, got {}",
                self.res
            )));
        }
        if tiles == 0 || tiles > w.min(h) {
            return Err(bad(format!(
                "--tiles must be between 1 and the smaller side ({}), got {tiles}",
                w.min(h)
            )));
        }
        crate::Params::new(
            self.max_slope_deg,
            self.object_height_m,
            self.min_area_m2,
            crate::Connectivity::Eight,
            crate::Order::Strict,
        )?;
        Ok(())
    }
}

/// A generated scene: NaN marks nodata in the models.
pub struct Scene {
    pub params: SynthParams,
    pub dsm: Vec<f32>,
    pub dtm: Vec<f32>,
    /// Classes as in SPEC.md (0–3; 4 over lakes, 5 on roads); empty when `params.truth` is
    /// false.
    pub truth: Vec<u8>,
    /// The clean bare ground the truth is defined on (before noise; NaN outside the survey).
    pub ground: Vec<f32>,
    /// Road centre lines in pixel coordinates (x right, y down, 0 at the raster's corner);
    /// every pixel whose centre lies within [`ROAD_HALF_WIDTH_M`] of one is road.
    pub roads: Vec<Vec<(f64, f64)>>,
}

/// Half the width of a synthetic road: 3 m, a two-lane rural road.
pub const ROAD_HALF_WIDTH_M: f64 = 3.0;

/// SplitMix64: tiny, fast and good enough for terrain.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn f(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.f()
    }
    /// Standard normal (Box–Muller).
    fn normal(&mut self) -> f64 {
        let u = self.f().max(1e-300);
        let v = self.f();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// A hash of a lattice point to [0, 1).
fn lattice(seed: u64, ix: i64, iy: i64) -> f64 {
    let mut r = Rng(seed
        ^ (ix as u64).wrapping_mul(0x9E3779B97F4A7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2AE3D27D4EB4F));
    r.next();
    r.f()
}

/// Smooth value noise in [0, 1) with unit lattice spacing.
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let a = lattice(seed, ix, iy);
    let b = lattice(seed, ix + 1, iy);
    let c = lattice(seed, ix, iy + 1);
    let d = lattice(seed, ix + 1, iy + 1);
    (a + (b - a) * sx) + ((c + (d - c) * sx) - (a + (b - a) * sx)) * sy
}

/// Fractional Brownian motion: `octaves` of value noise, wavelength halving each time.
fn fbm(seed: u64, x: f64, y: f64, wavelength: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0 / wavelength);
    for o in 0..octaves {
        sum += amp * (value_noise(seed.wrapping_add(o as u64 * 7919), x * f, y * f) - 0.5);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

/// Per-landscape character: relief, and how many features per hectare.
struct Character {
    wavelength_m: f64,
    relief_m: f64,
    octaves: u32,
    levelled_per_ha: f64,
    lanes_per_ha: f64,
    buildings_per_ha: f64,
    tree_clusters_per_ha: f64,
}

fn character(l: Landscape) -> Character {
    match l {
        Landscape::Mountain => Character {
            wavelength_m: 700.0,
            relief_m: 260.0,
            octaves: 7,
            levelled_per_ha: 0.06,
            lanes_per_ha: 0.05,
            buildings_per_ha: 0.03,
            tree_clusters_per_ha: 0.6,
        },
        Landscape::Rolling => Character {
            wavelength_m: 900.0,
            relief_m: 150.0,
            octaves: 6,
            levelled_per_ha: 0.15,
            lanes_per_ha: 0.1,
            buildings_per_ha: 0.2,
            tree_clusters_per_ha: 1.0,
        },
        Landscape::Urban => Character {
            wavelength_m: 1200.0,
            relief_m: 40.0,
            octaves: 5,
            levelled_per_ha: 0.2,
            lanes_per_ha: 0.3,
            buildings_per_ha: 5.0,
            tree_clusters_per_ha: 0.3,
        },
    }
}

/// A rotated rectangle in pixel coordinates.
struct Rot {
    cx: f64,
    cy: f64,
    half_l: f64,
    half_w: f64,
    cos: f64,
    sin: f64,
}

impl Rot {
    fn random(r: &mut Rng, w: usize, h: usize, l: (f64, f64), wd: (f64, f64), res: f64) -> Rot {
        let a = r.range(0.0, std::f64::consts::PI);
        Rot {
            cx: r.range(0.0, w as f64),
            cy: r.range(0.0, h as f64),
            half_l: r.range(l.0, l.1) / res / 2.0,
            half_w: r.range(wd.0, wd.1) / res / 2.0,
            cos: a.cos(),
            sin: a.sin(),
        }
    }
    /// Pixels inside, as `(x, y)`.
    fn pixels(&self, w: usize, h: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let ext = self.half_l.hypot(self.half_w).ceil() as i64 + 1;
        let (x0, x1) = (
            (self.cx as i64 - ext).max(0),
            (self.cx as i64 + ext).min(w as i64 - 1),
        );
        let (y0, y1) = (
            (self.cy as i64 - ext).max(0),
            (self.cy as i64 + ext).min(h as i64 - 1),
        );
        (y0..=y1)
            .flat_map(move |y| (x0..=x1).map(move |x| (x, y)))
            .filter_map(move |(x, y)| {
                let (dx, dy) = (x as f64 + 0.5 - self.cx, y as f64 + 0.5 - self.cy);
                let u = dx * self.cos + dy * self.sin;
                let v = -dx * self.sin + dy * self.cos;
                (u.abs() <= self.half_l && v.abs() <= self.half_w)
                    .then_some((x as usize, y as usize))
            })
    }
}

/// How many features at `per_ha` per hectare a scene of `hectares` gets (one random draw).
fn count(per_ha: f64, hectares: f64, rng: &mut Rng) -> usize {
    (per_ha * hectares + rng.f()).floor() as usize
}

/// Generates a scene. The random draws happen in a fixed order (relief, levelled areas, lanes,
/// buildings, trees, DSM gaps), so the same seed always gives the same scene.
pub fn generate(p: &SynthParams) -> Scene {
    let n = p.width * p.height;
    let ch = character(p.landscape);
    let mut rng = Rng(p.seed ^ 0x5EED_1A4D_1A6D_0001);
    let hectares = n as f64 * p.res * p.res / 1e4;
    let mut ground = bare_ground(p, &ch, &mut rng, hectares);
    let mut above = objects(p, &ch, &mut rng, hectares, &ground);
    // Water and roads draw from a stream of their own, so the rest of a seed's scene is what it
    // was before they existed.
    let mut wr = Rng(p.seed ^ 0x3A7E_40AD_0000_0001);
    let lake = lakes(p, &mut wr, hectares, &mut ground, &mut above);
    let (road, roads) = roads(p, &mut wr, hectares, &lake, &mut above);
    // The truth is computed on exactly the values written to ground.tif.
    for g in ground.iter_mut() {
        *g = *g as f32 as f64;
    }
    let inside = survey(p);
    // Truth on the clean bare ground.
    let truth = if p.truth {
        let mut t = truth_classes(&ground, &above, &inside, p);
        for i in 0..t.len() {
            if inside[i] && road[i] {
                t[i] = class::EXCLUDED;
            } else if inside[i] && lake[i] {
                t[i] = class::NO_SURFACE;
            }
        }
        // Landing zones cut by roads and lakes must still be large on their own.
        relabel_landing(&mut t, p);
        t
    } else {
        Vec::new()
    };
    let (mut dsm, mut dtm) = observe(p, &mut rng, hectares, &ground, &above, &inside);
    // Water returns no LiDAR pulse: no DSM; the DTM is the flat water level.
    for i in 0..lake.len() {
        if lake[i] && inside[i] {
            dsm[i] = f32::NAN;
            dtm[i] = ground[i] as f32;
        }
    }
    let ground = ground
        .iter()
        .zip(&inside)
        .map(|(&g, &i)| if i { g as f32 } else { f32::NAN })
        .collect();
    Scene {
        params: *p,
        dsm,
        dtm,
        truth,
        ground,
        roads,
    }
}

/// Lakes: ellipses of flat water (the ground levelled at the centre's height), no objects on
/// them. Returns the lake mask.
fn lakes(
    p: &SynthParams,
    rng: &mut Rng,
    hectares: f64,
    ground: &mut [f64],
    above: &mut [f64],
) -> Vec<bool> {
    let (w, h, res) = (p.width, p.height, p.res);
    let mut lake = vec![false; w * h];
    for _ in 0..count(0.02, hectares, rng) {
        let rot = Rot::random(rng, w, h, (30.0, 120.0), (20.0, 80.0), res);
        let (cx, cy) = ((rot.cx as usize).min(w - 1), (rot.cy as usize).min(h - 1));
        let level = ground[cy * w + cx];
        // The rectangle's inscribed ellipse.
        for (x, y) in rot.pixels(w, h) {
            let (dx, dy) = (x as f64 + 0.5 - rot.cx, y as f64 + 0.5 - rot.cy);
            let u = (dx * rot.cos + dy * rot.sin) / rot.half_l;
            let v = (-dx * rot.sin + dy * rot.cos) / rot.half_w;
            if u * u + v * v <= 1.0 {
                let i = y * w + x;
                lake[i] = true;
                ground[i] = level;
                above[i] = 0.0;
            }
        }
    }
    lake
}

/// Roads: polylines across the scene, on the ground as it is (no objects on them, none over
/// lakes). Returns the road mask and the centre lines in pixel coordinates.
fn roads(
    p: &SynthParams,
    rng: &mut Rng,
    hectares: f64,
    lake: &[bool],
    above: &mut [f64],
) -> (Vec<bool>, Vec<Vec<(f64, f64)>>) {
    let (w, h, res) = (p.width, p.height, p.res);
    let mut road = vec![false; w * h];
    let mut lines = Vec::new();
    let hw = ROAD_HALF_WIDTH_M / res;
    for _ in 0..count(0.01, hectares, rng).max(1) {
        // From a random point on the left or top edge, heading into the scene, bending.
        let (mut x, mut y, mut a) = if rng.f() < 0.5 {
            (0.0, rng.range(0.0, h as f64), rng.range(-0.6, 0.6))
        } else {
            (rng.range(0.0, w as f64), 0.0, rng.range(0.97, 2.17))
        };
        let mut line = vec![(x, y)];
        while x >= 0.0 && y >= 0.0 && x <= w as f64 && y <= h as f64 && line.len() < 40 {
            let step = rng.range(80.0, 300.0) / res;
            a += rng.range(-0.5, 0.5);
            x += step * a.cos();
            y += step * a.sin();
            line.push((x, y));
        }
        for seg in line.windows(2) {
            mark_segment(&mut road, w, h, seg[0], seg[1], hw);
        }
        lines.push(line);
    }
    for i in 0..w * h {
        if lake[i] {
            road[i] = false;
        } else if road[i] {
            above[i] = 0.0;
        }
    }
    (road, lines)
}

/// Marks the pixels whose centres lie within `hw` pixels of the segment `a`–`b`.
fn mark_segment(mask: &mut [bool], w: usize, h: usize, a: (f64, f64), b: (f64, f64), hw: f64) {
    let x0 = (a.0.min(b.0) - hw - 1.0).max(0.0) as usize;
    let x1 = ((a.0.max(b.0) + hw + 1.0).max(0.0) as usize).min(w);
    let y0 = (a.1.min(b.1) - hw - 1.0).max(0.0) as usize;
    let y1 = ((a.1.max(b.1) + hw + 1.0).max(0.0) as usize).min(h);
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = (dx * dx + dy * dy).max(f64::MIN_POSITIVE);
    for y in y0..y1 {
        for x in x0..x1 {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let t = (((px - a.0) * dx + (py - a.1) * dy) / len2).clamp(0.0, 1.0);
            let (qx, qy) = (a.0 + t * dx - px, a.1 + t * dy - py);
            if qx * qx + qy * qy <= hw * hw {
                mask[y * w + x] = true;
            }
        }
    }
}

/// After roads and lakes took their pixels out of the truth's landing zones, the pieces left
/// must be large on their own (8-connected, ≥ the minimum area) to stay landing.
fn relabel_landing(t: &mut [u8], p: &SynthParams) {
    let (w, h) = (p.width, p.height);
    let cell = CellSize::new(p.res, p.res).expect("positive resolution");
    let mask: Vec<bool> = t.iter().map(|&c| c == class::LANDING).collect();
    let labels = label(&mask, w, h, Connectivity::Eight);
    for (c, &l) in t.iter_mut().zip(&labels.labels) {
        if l != 0 && !cell.is_large_area(labels.sizes[l as usize - 1], p.min_area_m2) {
            *c = class::NO_LANDING;
        }
    }
}

/// Bare ground: multi-scale relief plus a gentle regional tilt, with levelled areas (fields,
/// terraces, car parks) and lanes at the ground's height at their centre.
fn bare_ground(p: &SynthParams, ch: &Character, rng: &mut Rng, hectares: f64) -> Vec<f64> {
    let (w, h, res) = (p.width, p.height, p.res);
    let tilt = (rng.range(-0.01, 0.01), rng.range(-0.01, 0.01));
    let mut ground: Vec<f64> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64 * res, (i / w) as f64 * res);
            ch.relief_m * fbm(p.seed, x, y, ch.wavelength_m, ch.octaves)
                + tilt.0 * x
                + tilt.1 * y
                + 100.0
        })
        .collect();
    let level = |ground: &mut Vec<f64>, rot: &Rot| {
        let (cx, cy) = ((rot.cx as usize).min(w - 1), (rot.cy as usize).min(h - 1));
        let z = ground[cy * w + cx];
        for (x, y) in rot.pixels(w, h) {
            ground[y * w + x] = z;
        }
    };
    for _ in 0..count(ch.levelled_per_ha, hectares, rng) {
        let rot = Rot::random(rng, w, h, (15.0, 90.0), (12.0, 60.0), res);
        level(&mut ground, &rot);
    }
    for _ in 0..count(ch.lanes_per_ha, hectares, rng) {
        let rot = Rot::random(rng, w, h, (60.0, 300.0), (2.0, 4.0), res);
        level(&mut ground, &rot);
    }
    ground
}

/// Objects on the ground, as heights above it: flat-roofed buildings and tree clusters.
fn objects(
    p: &SynthParams,
    ch: &Character,
    rng: &mut Rng,
    hectares: f64,
    ground: &[f64],
) -> Vec<f64> {
    let (w, h, res) = (p.width, p.height, p.res);
    let mut above = vec![0.0f64; w * h];
    for _ in 0..count(ch.buildings_per_ha, hectares, rng) {
        let rot = Rot::random(rng, w, h, (8.0, 45.0), (6.0, 25.0), res);
        let (cx, cy) = ((rot.cx as usize).min(w - 1), (rot.cy as usize).min(h - 1));
        let roof = ground[cy * w + cx] + rng.range(3.0, 25.0);
        for (x, y) in rot.pixels(w, h) {
            let i = y * w + x;
            above[i] = above[i].max(roof - ground[i]);
        }
    }
    for _ in 0..count(ch.tree_clusters_per_ha, hectares, rng) {
        let (cx, cy) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64));
        let spread = rng.range(5.0, 30.0) / res;
        for _ in 0..(3 + (rng.f() * 25.0) as usize) {
            let tx = cx + rng.normal() * spread;
            let ty = cy + rng.normal() * spread;
            let radius = rng.range(1.5, 6.0) / res;
            let top = rng.range(2.0, 20.0);
            let r = radius.ceil() as i64;
            for y in (ty as i64 - r).max(0)..=(ty as i64 + r).min(h as i64 - 1) {
                for x in (tx as i64 - r).max(0)..=(tx as i64 + r).min(w as i64 - 1) {
                    let d = ((x as f64 + 0.5 - tx).powi(2) + (y as f64 + 0.5 - ty).powi(2)).sqrt()
                        / radius;
                    if d < 1.0 {
                        let i = y as usize * w + x as usize;
                        above[i] = above[i].max(top * (1.0 - d * d).sqrt());
                    }
                }
            }
        }
    }
    above
}

/// The survey: an irregular edge, up to 6 % of the smaller side in from the raster border.
fn survey(p: &SynthParams) -> Vec<bool> {
    let (w, h) = (p.width, p.height);
    let margin = 0.06 * w.min(h) as f64;
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let d = x.min(y).min(w - 1 - x).min(h - 1 - y) as f64;
            let m = margin * value_noise(p.seed ^ 0xED6E, x as f64 / 40.0, y as f64 / 40.0);
            d >= m
        })
        .collect()
}

/// Observed models: LiDAR noise of a few centimetres, DSM gaps, nodata outside the survey.
fn observe(
    p: &SynthParams,
    rng: &mut Rng,
    hectares: f64,
    ground: &[f64],
    above: &[f64],
    inside: &[bool],
) -> (Vec<f32>, Vec<f32>) {
    let (w, h, n) = (p.width, p.height, p.width * p.height);
    let mut dtm = vec![f32::NAN; n];
    let mut dsm = vec![f32::NAN; n];
    let mut noise = Rng(p.seed ^ 0x0015E);
    for i in 0..n {
        if inside[i] {
            dtm[i] = (ground[i] + 0.03 * noise.normal()) as f32;
            dsm[i] = (ground[i] + above[i] + 0.03 * noise.normal()) as f32;
        }
    }
    for _ in 0..count(0.5, hectares, rng) {
        let (cx, cy, r) = (
            rng.range(0.0, w as f64),
            rng.range(0.0, h as f64),
            rng.range(1.0, 5.0) / p.res,
        );
        let ri = r.ceil() as i64;
        for y in (cy as i64 - ri).max(0)..=(cy as i64 + ri).min(h as i64 - 1) {
            for x in (cx as i64 - ri).max(0)..=(cx as i64 + ri).min(w as i64 - 1) {
                if (x as f64 - cx).hypot(y as f64 - cy) <= r {
                    dsm[y as usize * w + x as usize] = f32::NAN;
                }
            }
        }
    }
    (dsm, dtm)
}

/// The truth classes, the paper's procedure on known layers: `ground` (bare ground), `above`
/// (object height over ground: buildings, canopy), `inside` (surveyed). Landing (1): 8-connected
/// components of (Horn slope of ground ≤ max slope and no object higher than the object
/// height) of at least the minimum area; object (3); other surveyed ground (2); 0 outside.
/// Uses `p.width`, `p.height`, `p.res`, `p.max_slope_deg`, `p.min_area_m2`, `p.object_height_m`.
pub fn truth_classes(ground: &[f64], above: &[f64], inside: &[bool], p: &SynthParams) -> Vec<u8> {
    let (w, h) = (p.width, p.height);
    let cell = CellSize::new(p.res, p.res).expect("positive resolution");
    let pw = w + 2;
    let mut z = vec![f64::NAN; pw * (h + 2)];
    for y in 0..h {
        for x in 0..w {
            if inside[y * w + x] {
                z[(y + 1) * pw + x + 1] = ground[y * w + x];
            }
        }
    }
    let tan2_max = p.max_slope_deg.to_radians().tan().powi(2);
    let object: Vec<bool> = above.iter().map(|&a| a > p.object_height_m).collect();
    let clear_flat: Vec<bool> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            inside[i] && !object[i] && horn_tan_sq(window_at(&z, pw, x, y), cell) <= tan2_max
        })
        .collect();
    let labels = label(&clear_flat, w, h, Connectivity::Eight);
    (0..w * h)
        .map(|i| {
            let l = labels.labels[i];
            if !inside[i] {
                class::NODATA
            } else if object[i] {
                class::OBJECT
            } else if l != 0 && cell.is_large_area(labels.sizes[l as usize - 1], p.min_area_m2) {
                class::LANDING
            } else {
                class::NO_LANDING
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(landscape: Landscape, seed: u64) -> SynthParams {
        SynthParams {
            width: 300,
            height: 200,
            res: 1.0,
            seed,
            landscape,
            max_slope_deg: 10.0,
            min_area_m2: 100.0,
            object_height_m: 0.5,
            truth: true,
        }
    }

    #[test]
    fn deterministic_for_a_seed_and_different_across_seeds() {
        let a = generate(&small(Landscape::Rolling, 7));
        let b = generate(&small(Landscape::Rolling, 7));
        let c = generate(&small(Landscape::Rolling, 8));
        assert_eq!(a.truth, b.truth);
        assert!(a
            .dsm
            .iter()
            .zip(&b.dsm)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
        assert_ne!(a.truth, c.truth);
    }

    #[test]
    fn scenes_have_every_ingredient() {
        for l in [Landscape::Rolling, Landscape::Mountain, Landscape::Urban] {
            let s = generate(&SynthParams {
                width: 600,
                height: 500,
                ..small(l, 3)
            });
            let n = s.truth.len() as f64;
            let share = |c: u8| s.truth.iter().filter(|&&t| t == c).count() as f64 / n;
            assert!(share(class::NODATA) > 0.0, "{l:?}: a survey edge");
            assert!(share(class::LANDING) > 0.02, "{l:?}: some landing ground");
            assert!(
                share(class::NO_LANDING) > 0.001,
                "{l:?}: some steep or small ground"
            );
            assert!(share(class::OBJECT) > 0.005, "{l:?}: objects");
            let gaps = s
                .dsm
                .iter()
                .zip(&s.dtm)
                .filter(|(d, t)| d.is_nan() && !t.is_nan())
                .count();
            assert!(gaps > 0, "{l:?}: DSM gaps");
        }
    }
}
