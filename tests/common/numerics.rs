//! Helpers of the model-numerics tests (`#[path]`-included): the transformers fixtures and
//! the error measures they are compared with.

use std::path::{Path, PathBuf};

/// `tests/fixtures/qwen`: tiny random checkpoints and transformers references.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen")
}

/// Largest |a - b| (same lengths).
pub fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Largest |a|.
pub fn max_value(a: &[f32]) -> f32 {
    a.iter().fold(0f32, |m, x| m.max(x.abs()))
}
