//! Detection parameters, validated once at the boundary so the core never sees a bad value.

use std::fmt;

use thiserror::Error;

/// Which neighbours make two flat pixels part of the same zone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Connectivity {
    /// Edge neighbours only (N, S, E, W).
    #[serde(rename = "4")]
    Four,
    /// Edge and corner neighbours (the default, as in the paper).
    #[serde(rename = "8")]
    Eight,
}

impl Connectivity {
    /// The number used on the command line and in metadata (4 or 8).
    pub fn as_number(self) -> u8 {
        match self {
            Connectivity::Four => 4,
            Connectivity::Eight => 8,
        }
    }
}

impl fmt::Display for Connectivity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.as_number())
    }
}

/// When objects are removed relative to the connected-component step (SPEC.md, step 4/5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Order {
    /// The paper's order: label `flat`, filter by area, then cut objects out.
    Paper,
    /// Label `flat && !object`, so every zone is at least `min_area` of clear ground.
    Strict,
}

impl fmt::Display for Order {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Order::Paper => "paper",
            Order::Strict => "strict",
        })
    }
}

/// What a DSM gap over valid DTM (no LiDAR return: mostly water, also glass and dark roofs) is
/// (SPEC.md step 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DsmGaps {
    /// Class 4, *no surface data*: never landing, and not part of any zone (the default).
    NoSurface,
    /// The paper's rule: the gap takes the DTM's value, as if it were bare ground.
    Ground,
}

impl fmt::Display for DsmGaps {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DsmGaps::NoSurface => "no-surface",
            DsmGaps::Ground => "ground",
        })
    }
}

/// The quadtree height-variance comparator of the paper (`detect --method quadtree`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Quadtree {
    /// A block is a landing candidate when the variance of its DSM heights is at most this (m²).
    pub max_variance_m2: f64,
    /// Blocks are not split below this side (pixels, a power of two).
    pub min_block: usize,
    /// Side of the root blocks (pixels, a power of two), aligned to a grid of this size.
    pub max_block: usize,
    /// Neighbouring candidates merge when their mean heights differ by at most this (m).
    pub merge_tolerance_m: f64,
}

/// Which method classifies the pixels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Kakaletsis & Nikolaidis: slope, objects, connected components (SPEC.md).
    Paper,
    /// The quadtree height-variance comparator; ignores objects (classes 0, 1, 2 only).
    Quadtree(Quadtree),
}

/// A parameter that cannot be used, named as the user typed it.
#[derive(Debug, Error, PartialEq)]
pub enum ParamError {
    #[error("{name} must be a finite number greater than 0, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("--max-slope must be below 90 degrees, got {0}")]
    SlopeTooLarge(f64),
    #[error("{name} must be a power of two from 1 to 4096, got {value}")]
    NotPowerOfTwo { name: &'static str, value: usize },
    #[error("--min-block {min} must not exceed --max-block {max}")]
    BlockOrder { min: usize, max: usize },
    #[error("{name} must be a finite number, at least 0, got {value}")]
    Negative { name: &'static str, value: f64 },
}

/// The thresholds of the method, all in metres / degrees, checked to be usable.
///
/// Fields are private: the only way to get a `Params` is [`Params::new`], so code that holds one
/// never has to re-check for NaN, zero or negative values.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Params {
    max_slope_deg: f64,
    object_height_m: f64,
    min_area_m2: f64,
    connectivity: Connectivity,
    order: Order,
    method: Method,
    #[serde(default = "no_surface")]
    dsm_gaps: DsmGaps,
}

fn no_surface() -> DsmGaps {
    DsmGaps::NoSurface
}

fn positive(name: &'static str, value: f64) -> Result<f64, ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(ParamError::NotPositive { name, value })
    }
}

impl Params {
    /// Validates and builds the parameters.
    pub fn new(
        max_slope_deg: f64,
        object_height_m: f64,
        min_area_m2: f64,
        connectivity: Connectivity,
        order: Order,
    ) -> Result<Self, ParamError> {
        let max_slope_deg = positive("--max-slope", max_slope_deg)?;
        if max_slope_deg >= 90.0 {
            return Err(ParamError::SlopeTooLarge(max_slope_deg));
        }
        Ok(Params {
            max_slope_deg,
            object_height_m: positive("--object-height", object_height_m)?,
            min_area_m2: positive("--min-area", min_area_m2)?,
            connectivity,
            order,
            method: Method::Paper,
            dsm_gaps: DsmGaps::NoSurface,
        })
    }

    /// The same thresholds with another rule for DSM gaps.
    pub fn with_dsm_gaps(self, dsm_gaps: DsmGaps) -> Self {
        Params { dsm_gaps, ..self }
    }

    /// What DSM gaps over valid DTM are.
    pub fn dsm_gaps(&self) -> DsmGaps {
        self.dsm_gaps
    }

    /// The same thresholds with the quadtree comparator, validated.
    pub fn with_quadtree(self, q: Quadtree) -> Result<Self, ParamError> {
        for (name, value) in [("--min-block", q.min_block), ("--max-block", q.max_block)] {
            if !value.is_power_of_two() || value > 4096 {
                return Err(ParamError::NotPowerOfTwo { name, value });
            }
        }
        if q.min_block > q.max_block {
            return Err(ParamError::BlockOrder {
                min: q.min_block,
                max: q.max_block,
            });
        }
        for (name, value) in [
            ("--max-variance", q.max_variance_m2),
            ("--merge-tolerance", q.merge_tolerance_m),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ParamError::Negative { name, value });
            }
        }
        Ok(Params {
            method: Method::Quadtree(q),
            ..self
        })
    }

    pub fn method(&self) -> Method {
        self.method
    }

    /// The processing tile side actually used for a requested one: the quadtree needs tiles
    /// that are whole numbers of root blocks, so it rounds up to a multiple of `max_block`.
    pub fn tile_for(&self, requested: usize) -> usize {
        match self.method {
            Method::Paper => requested,
            Method::Quadtree(q) => {
                requested
                    .max(crate::algo::grid::MIN_TILE)
                    .div_ceil(q.max_block)
                    * q.max_block
            }
        }
    }

    /// The stitcher's merge tolerance: only the quadtree joins by level.
    pub fn merge_tolerance(&self) -> Option<f32> {
        match self.method {
            Method::Paper => None,
            Method::Quadtree(q) => Some(q.merge_tolerance_m as f32),
        }
    }

    /// The paper's parameters: 10°, 0.5 m, 100 m², 8-connected, in the paper's order; DSM
    /// gaps are class 4 (the paper itself fills them from the DTM:
    /// `.with_dsm_gaps(DsmGaps::Ground)`). The command line's defaults are these in strict
    /// order.
    pub fn paper_defaults() -> Self {
        Params::new(10.0, 0.5, 100.0, Connectivity::Eight, Order::Paper).expect("valid defaults")
    }

    pub fn max_slope_deg(&self) -> f64 {
        self.max_slope_deg
    }
    pub fn object_height_m(&self) -> f64 {
        self.object_height_m
    }
    pub fn min_area_m2(&self) -> f64 {
        self.min_area_m2
    }
    /// The connectivity of zones; the quadtree merges blocks that share an edge, so it is 4.
    pub fn connectivity(&self) -> Connectivity {
        match self.method {
            Method::Paper => self.connectivity,
            Method::Quadtree(_) => Connectivity::Four,
        }
    }
    pub fn order(&self) -> Order {
        self.order
    }
}

/// Size of one pixel on the ground, in metres; both sides finite and positive.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CellSize {
    dx: f64,
    dy: f64,
}

impl CellSize {
    pub fn new(dx: f64, dy: f64) -> Result<Self, ParamError> {
        Ok(CellSize {
            dx: positive("cell width", dx)?,
            dy: positive("cell height", dy)?,
        })
    }
    pub fn dx(&self) -> f64 {
        self.dx
    }
    pub fn dy(&self) -> f64 {
        self.dy
    }
    /// Ground area of one pixel in m².
    pub fn area(&self) -> f64 {
        self.dx * self.dy
    }
    /// Whether `pixels` cells make a zone of at least `min_area` (SPEC step 4).
    ///
    /// Every caller decides "large" through this one function so that the local decision (a
    /// component inside one tile) and the global one (a component across seams) cannot differ
    /// by rounding.
    pub fn is_large(&self, pixels: u64, params: &Params) -> bool {
        self.is_large_area(pixels, params.min_area_m2())
    }
    /// The same test against an explicit minimum area in m².
    pub fn is_large_area(&self, pixels: u64, min_area_m2: f64) -> bool {
        pixels as f64 * self.area() >= min_area_m2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_zero_negative_nan_and_vertical() {
        let c = Connectivity::Eight;
        let o = Order::Paper;
        assert!(Params::new(0.0, 0.5, 100.0, c, o).is_err());
        assert!(Params::new(-1.0, 0.5, 100.0, c, o).is_err());
        assert!(Params::new(f64::NAN, 0.5, 100.0, c, o).is_err());
        assert!(Params::new(90.0, 0.5, 100.0, c, o).is_err());
        assert!(Params::new(10.0, 0.0, 100.0, c, o).is_err());
        assert!(Params::new(10.0, 0.5, f64::INFINITY, c, o).is_err());
        assert!(Params::new(10.0, 0.5, -3.0, c, o).is_err());
        assert!(Params::new(10.0, 0.5, 100.0, c, o).is_ok());
    }

    #[test]
    fn large_is_inclusive() {
        let p = Params::paper_defaults();
        let cell = CellSize::new(2.0, 2.0).unwrap();
        assert!(!cell.is_large(24, &p));
        assert!(cell.is_large(25, &p));
    }
}
