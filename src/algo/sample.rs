//! The number types windows hold: `f32` when both inputs are Float32 (national tiles: exact, and
//! half the bytes through every per-pixel loop), `f64` otherwise. Kernels compute in `f64`
//! either way, so a Float32 input gives the same bits through both.

/// A window sample.
pub trait Sample: Copy + Send + Sync + PartialEq + std::fmt::Debug + 'static {
    const NAN: Self;
    /// `f32` (true) or `f64`: the I/O layer picks GDAL's buffer type by it.
    const SINGLE: bool;
    fn to_f64(self) -> f64;
    fn from_f32(v: f32) -> Self;
    fn from_f64(v: f64) -> Self;
    fn is_nan(self) -> bool;
}

impl Sample for f32 {
    const NAN: f32 = f32::NAN;
    const SINGLE: bool = true;
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn from_f32(v: f32) -> f32 {
        v
    }
    #[inline(always)]
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    #[inline(always)]
    fn is_nan(self) -> bool {
        self.is_nan()
    }
}

impl Sample for f64 {
    const NAN: f64 = f64::NAN;
    const SINGLE: bool = false;
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn from_f32(v: f32) -> f64 {
        v as f64
    }
    #[inline(always)]
    fn from_f64(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn is_nan(self) -> bool {
        self.is_nan()
    }
}
