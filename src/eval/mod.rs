//! Evaluation tools: synthetic scenes with ground truth, and scores of a map against a truth.

/// Writing synthetic scenes to disk.
#[cfg(feature = "gdal")]
pub mod scene;
/// Precision, recall, F1, IoU and the confusion matrix of a prediction against a truth.
pub mod score;
/// Synthetic scenes with ground truth (the paper's synthetic procedure).
pub mod synth;
