//! The Qwen2.5-VL planner: BEV-HD map image + prompt -> six waypoints, with grammar-constrained
//! decoding, a kinematic sanity check and the baseline as explicit fallback.

pub mod config;
pub mod format;
pub mod kinematics;
