//! `bevvlm.json`: the project's per-model-directory settings, next to the Hugging Face files.
//!
//! ```json
//! {
//!   "format": "bevvlm-model/v1",
//!   "model_id": "bevvlm/synth-tiny",
//!   "image_size": 224,
//!   "extent_m": 50.0,
//!   "pca_basis": "pca_basis.safetensors",
//!   "prompt_template": "Speed {speed} m/s, ... command {command}. Plan six waypoints.",
//!   "output": { "decimals": 2, "x_range": [-10.0, 80.0], "y_range": [-40.0, 40.0] },
//!   "max_new_tokens": 96,
//!   "kinematics": { "max_speed_mps": 30.0, "max_accel_mps2": 10.0, "max_lateral_step_m": 4.0,
//!                   "max_backward_step_m": 0.05, "max_lateral_accel_mps2": 6.0,
//!                   "max_jerk_mps3": 15.0 }
//! }
//! ```
//! Every field but `format` has a default (see [`VlmConfig::default`]); a missing file means all
//! defaults. Paths are relative to the model directory.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// File name inside a model directory.
pub const FILE_NAME: &str = "bevvlm.json";
/// Value of the `format` field this version reads.
pub const FORMAT: &str = "bevvlm-model/v1";

/// Text format of the generated waypoints: `[(x1,y1),...,(x6,y6)]` with a fixed number of
/// decimals, EGO frame (x forward, y left, metres), as GPT-Driver and OpenDriveVLA.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputFormat {
    /// Digits after the decimal point (1..=3).
    pub decimals: u32,
    /// Allowed x range, metres; the grammar only lets the model write values inside it.
    pub x_range: [f64; 2],
    /// Allowed y range, metres.
    pub y_range: [f64; 2],
}

impl Default for OutputFormat {
    fn default() -> Self {
        OutputFormat {
            decimals: 2,
            x_range: [-10.0, 99.99],
            y_range: [-50.0, 50.0],
        }
    }
}

/// Limits of the kinematic sanity check; a violation returns the baseline's trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KinematicLimits {
    /// Largest speed between consecutive waypoints, m/s.
    pub max_speed_mps: f64,
    /// Largest change of speed between consecutive segments, m/s^2 (including from the current
    /// ego speed when known).
    pub max_accel_mps2: f64,
    /// Largest sideways displacement of one step relative to the previous step's heading, m.
    pub max_lateral_step_m: f64,
    /// Largest step backwards (against the previous step's heading, or the ego's heading for
    /// the first step), m, unless the ego is reversing: a forward plan that backs up is not
    /// drivable. The default tolerates the rounding of two-decimal waypoints.
    pub max_backward_step_m: f64,
    /// Largest lateral acceleration, m/s^2: mean speed of two consecutive steps times their
    /// heading change over one step (steps shorter than 0.5 m are skipped: their heading is
    /// rounding noise). The synthetic ground truth stays below 4.
    pub max_lateral_accel_mps2: f64,
    /// Largest change of the per-step acceleration between consecutive steps, m/s^3 (the
    /// waypoints only: the status's acceleration is an instantaneous value). The synthetic
    /// ground truth is jerk-limited to 8 m/s^3 at 20 Hz; two-decimal rounding adds up to ~0.7.
    pub max_jerk_mps3: f64,
}

impl Default for KinematicLimits {
    fn default() -> Self {
        KinematicLimits {
            max_speed_mps: 30.0,
            max_accel_mps2: 10.0,
            max_lateral_step_m: 4.0,
            max_backward_step_m: 0.05,
            max_lateral_accel_mps2: 6.0,
            max_jerk_mps3: 15.0,
        }
    }
}

/// The prompt the model is given with the image. Placeholders (formatted by
/// [`super::format::prompt_vars`]): `{speed}` (m/s, 1 decimal), `{vx}`, `{vy}` (m/s, 1 decimal),
/// `{accel}` (m/s^2 forward, 1 decimal), `{yaw_rate}` (rad/s, 2 decimals), `{command}`
/// (`go straight`, `turn left`, `turn right`, `none`).
pub const DEFAULT_PROMPT: &str = "This is a BEV-HD map: the ego vehicle is at the centre facing right. Speed {speed} m/s, acceleration {accel} m/s2, yaw rate {yaw_rate} rad/s, command: {command}. Plan the next 3 seconds as six (x, y) waypoints in metres, 0.5 s apart.";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VlmConfig {
    pub format: String,
    /// Reported to clients as `model_id`.
    pub model_id: String,
    /// Side of the BEV-HD map image, pixels (multiple of 28).
    pub image_size: u32,
    /// Half-extent of the image around the ego, metres.
    pub extent_m: f64,
    /// Frozen PCA basis the model was trained with (relative to the model directory).
    pub pca_basis: Option<PathBuf>,
    pub prompt_template: String,
    pub output: OutputFormat,
    pub max_new_tokens: usize,
    pub kinematics: KinematicLimits,
}

impl Default for VlmConfig {
    fn default() -> Self {
        VlmConfig {
            format: FORMAT.into(),
            model_id: "qwen2.5-vl".into(),
            image_size: 448,
            extent_m: 50.0,
            pca_basis: None,
            prompt_template: DEFAULT_PROMPT.into(),
            output: OutputFormat::default(),
            max_new_tokens: 96,
            kinematics: KinematicLimits::default(),
        }
    }
}

impl VlmConfig {
    /// Reads `<dir>/bevvlm.json`, or the defaults when the file does not exist.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(FILE_NAME);
        let cfg: VlmConfig = match std::fs::read_to_string(&path) {
            Ok(s) => serde_json::from_str(&s)
                .map_err(|e| Error::config(path.display().to_string(), e.to_string()))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => VlmConfig::default(),
            Err(e) => return Err(Error::io(format!("reading {}", path.display()), e)),
        };
        cfg.validate()
            .map_err(|e| Error::config(path.display().to_string(), e.to_string()))?;
        Ok(cfg)
    }

    /// The PCA basis path, resolved against the model directory.
    pub fn pca_basis_path(&self, dir: &Path) -> Option<PathBuf> {
        self.pca_basis.as_ref().map(|p| dir.join(p))
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("format must be {FORMAT:?}, got {:?}", self.format));
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(28) {
            return Err(format!(
                "image_size {} is not a multiple of 28",
                self.image_size
            ));
        }
        if !(self.extent_m.is_finite() && self.extent_m > 0.0) {
            return Err("extent_m must be positive".into());
        }
        if !(1..=3).contains(&self.output.decimals) {
            return Err("output.decimals must be 1..=3".into());
        }
        for (name, r) in [
            ("x_range", self.output.x_range),
            ("y_range", self.output.y_range),
        ] {
            if !(r[0].is_finite()
                && r[1].is_finite()
                && r[0] < r[1]
                && r[0].abs() < 1000.0
                && r[1].abs() < 1000.0)
            {
                return Err(format!(
                    "output.{name} must be finite, ordered and within +-1000"
                ));
            }
        }
        if self.max_new_tokens == 0 {
            return Err("max_new_tokens must be > 0".into());
        }
        Ok(())
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join(FILE_NAME);
        let s = serde_json::to_string_pretty(self).expect("serialisable");
        std::fs::write(&path, s + "\n")
            .map_err(|e| Error::io(format!("writing {}", path.display()), e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = VlmConfig::default();
        c.validate().unwrap();
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<VlmConfig>(&s).unwrap(), c);
    }

    #[test]
    fn partial_file_takes_defaults_and_unknown_fields_are_rejected() {
        let c: VlmConfig =
            serde_json::from_str(r#"{"format":"bevvlm-model/v1","image_size":224}"#).unwrap();
        assert_eq!(c.image_size, 224);
        assert_eq!(c.output.decimals, 2);
        assert!(serde_json::from_str::<VlmConfig>(r#"{"imagesize":224}"#).is_err());
        let bad = VlmConfig {
            image_size: 230,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
    }
}
