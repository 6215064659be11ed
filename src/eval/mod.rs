//! Evaluation of planners on a dataset: L2 and collision rate in both conventions.

pub mod metrics;
