//! Precision, recall, F1 and IoU of the landing class against a truth, and the confusion matrix
//! of all classes; read block row by block row, so any raster size fits in memory.

use crate::algo::mask::class;
#[cfg(feature = "gdal")]
use crate::error::{Error, Result};
#[cfg(feature = "gdal")]
use crate::io;
#[cfg(feature = "gdal")]
use gdal::Dataset;

/// Counts of (truth, prediction) class pairs over all pixels.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Confusion {
    /// `matrix[truth][pred]`, classes 0..=5 (values above 5 are counted as 5).
    pub matrix: [[u64; class::COUNT]; class::COUNT],
}

/// The scores of the landing class (1) over pixels valid (non-zero) in both rasters.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Scores {
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    pub iou: f64,
    pub true_positives: u64,
    pub false_positives: u64,
    pub false_negatives: u64,
    pub valid_pixels: u64,
    pub confusion: Confusion,
}

impl Confusion {
    pub fn add(&mut self, truth: &[u8], pred: &[u8]) {
        for (&t, &p) in truth.iter().zip(pred) {
            let last = class::COUNT - 1;
            self.matrix[(t as usize).min(last)][(p as usize).min(last)] += 1;
        }
    }

    /// Landing-class scores; a ratio with nothing to count is 0 (no landing pixel predicted
    /// gives precision 0, not NaN, so JSON stays valid).
    pub fn scores(&self) -> Scores {
        let (mut tp, mut fp, mut fn_, mut n) = (0, 0, 0, 0);
        for (t, row) in self.matrix.iter().enumerate() {
            for (p, &c) in row.iter().enumerate() {
                if t == 0 || p == 0 {
                    continue; // not valid in both
                }
                n += c;
                match (t == 1, p == 1) {
                    (true, true) => tp += c,
                    (false, true) => fp += c,
                    (true, false) => fn_ += c,
                    _ => {}
                }
            }
        }
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let precision = ratio(tp, tp + fp);
        let recall = ratio(tp, tp + fn_);
        let f1 = if precision + recall == 0.0 {
            0.0
        } else {
            2.0 * precision * recall / (precision + recall)
        };
        Scores {
            precision,
            recall,
            f1,
            iou: ratio(tp, tp + fp + fn_),
            true_positives: tp,
            false_positives: fp,
            false_negatives: fn_,
            valid_pixels: n,
            confusion: self.clone(),
        }
    }
}

/// Compares two class rasters on the same grid.
#[cfg(feature = "gdal")]
pub fn evaluate_files(pred: &str, truth: &str) -> Result<Scores> {
    let work = tempfile::tempdir().map_err(|e| Error::io("creating a temporary directory", e))?;
    let p = io::resolve("prediction", pred, work.path())?;
    let t = io::resolve("truth", truth, work.path())?;
    io::same_grid(
        &p,
        &t,
        "(a prediction is compared with a truth on the same grid)",
    )?;
    let open = |r: &io::RasterInfo| {
        Dataset::open(&r.path).map_err(|e| Error::gdal(format!("opening {}", r.given), e))
    };
    let (pd, td) = (open(&p)?, open(&t)?);
    let (pb, tb) = (
        pd.rasterband(1)
            .map_err(|e| Error::gdal("prediction band", e))?,
        td.rasterband(1).map_err(|e| Error::gdal("truth band", e))?,
    );
    let (w, h) = (p.width, p.height);
    let rows = (4 << 20) / w.max(1) + 1;
    let mut c = Confusion::default();
    let mut y = 0;
    while y < h {
        let n = rows.min(h - y);
        let read = |b: &gdal::raster::RasterBand, what: &str| {
            b.read_as::<u8>((0, y as isize), (w, n), (w, n), None)
                .map_err(|e| Error::gdal(format!("reading {what} rows {y}..{}", y + n), e))
        };
        c.add(read(&tb, "truth")?.data(), read(&pb, "prediction")?.data());
        y += n;
    }
    Ok(c.scores())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_counted_scores() {
        // truth: 1 1 1 2 2 0 3 ; pred: 1 1 2 1 2 1 1
        let mut c = Confusion::default();
        c.add(&[1, 1, 1, 2, 2, 0, 3], &[1, 1, 2, 1, 2, 1, 1]);
        let s = c.scores();
        // Valid in both: all but the 6th pixel. TP 2, FP 2 (2→1, 3→1), FN 1.
        assert_eq!(
            (
                s.true_positives,
                s.false_positives,
                s.false_negatives,
                s.valid_pixels
            ),
            (2, 2, 1, 6)
        );
        assert!((s.precision - 0.5).abs() < 1e-12);
        assert!((s.recall - 2.0 / 3.0).abs() < 1e-12);
        assert!((s.f1 - 4.0 / 7.0).abs() < 1e-12);
        assert!((s.iou - 0.4).abs() < 1e-12);
        assert_eq!(c.matrix[0][1], 1);
    }

    #[test]
    fn nothing_predicted_scores_zero_not_nan() {
        let mut c = Confusion::default();
        c.add(&[1, 2], &[2, 2]);
        let s = c.scores();
        assert_eq!((s.precision, s.recall, s.f1, s.iou), (0.0, 0.0, 0.0, 0.0));
    }
}
