//! `config.json` of a Qwen2.5-VL checkpoint (`preprocessor_config.json` is the runtime's:
//! [`crate::runtime::processor::PreprocessorConfig`]).
//!
//! `config.json` comes in three layouts, all accepted:
//! - (a) flat text fields, `rope_scaling = {"type": "mrope", "mrope_section": [...]}` (the official
//!   Hub files, transformers 4.49);
//! - (b) flat fields plus a duplicate `text_config`, `rope_scaling.type` rewritten to "default"
//!   (what transformers 4.5x writes);
//! - (c) text fields only under `text_config`, with `rope_parameters {rope_theta, mrope_section}`
//!   (transformers 5.x).
//!
//! Text fields are read from `text_config` when it is present, else from the top level. Fields
//! missing from the file take transformers' class defaults.

use std::path::Path;

use serde_json::Value;

use crate::{Error, Result};

/// The language model's hyper-parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub hidden_act: String,
    pub max_position_embeddings: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    /// Frequencies per axis (t, h, w); sums to `head_dim / 2`.
    pub mrope_section: [usize; 3],
    pub tie_word_embeddings: bool,
    pub use_sliding_window: bool,
}

/// The vision tower's hyper-parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    pub depth: usize,
    pub hidden_size: usize,
    pub hidden_act: String,
    pub intermediate_size: usize,
    pub num_heads: usize,
    pub in_channels: usize,
    pub patch_size: usize,
    pub spatial_merge_size: usize,
    pub temporal_patch_size: usize,
    pub window_size: usize,
    pub out_hidden_size: usize,
    pub fullatt_block_indexes: Vec<usize>,
}

/// The whole model's configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub image_token_id: u32,
    pub video_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
    /// `eos_token_id` of config.json (one id or a list), if any.
    pub eos_token_ids: Vec<u32>,
}

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.get(key).filter(|x| !x.is_null())
}

fn get_usize(v: &Value, key: &str, default: usize) -> Result<usize> {
    match get(v, key) {
        None => Ok(default),
        Some(x) => x.as_u64().map(|n| n as usize).ok_or_else(|| {
            Error::config(
                format!("config.{key}"),
                format!("expected an unsigned integer, got {x}"),
            )
        }),
    }
}

fn get_f64(v: &Value, key: &str, default: f64) -> Result<f64> {
    match get(v, key) {
        None => Ok(default),
        Some(x) => x.as_f64().ok_or_else(|| {
            Error::config(
                format!("config.{key}"),
                format!("expected a number, got {x}"),
            )
        }),
    }
}

fn get_bool(v: &Value, key: &str) -> Option<bool> {
    get(v, key).and_then(|x| x.as_bool())
}

fn get_string(v: &Value, key: &str, default: &str) -> String {
    get(v, key)
        .and_then(|x| x.as_str())
        .unwrap_or(default)
        .to_string()
}

fn get_ids(v: &Value, key: &str) -> Vec<u32> {
    match get(v, key) {
        Some(Value::Number(n)) => n.as_u64().map(|n| vec![n as u32]).unwrap_or_default(),
        Some(Value::Array(a)) => a
            .iter()
            .filter_map(|x| x.as_u64())
            .map(|n| n as u32)
            .collect(),
        _ => vec![],
    }
}

impl TextConfig {
    fn from_value(text: &Value, top: &Value) -> Result<Self> {
        let hidden_size = get_usize(text, "hidden_size", 8192)?;
        let num_attention_heads = get_usize(text, "num_attention_heads", 64)?;
        if num_attention_heads == 0 || hidden_size % num_attention_heads != 0 {
            return Err(Error::config(
                "config.num_attention_heads",
                format!(
                    "hidden_size {hidden_size} is not divisible by {num_attention_heads} heads"
                ),
            ));
        }
        let num_key_value_heads = get_usize(text, "num_key_value_heads", num_attention_heads)?;
        if num_key_value_heads == 0 || num_attention_heads % num_key_value_heads != 0 {
            return Err(Error::config(
                "config.num_key_value_heads",
                format!(
                    "{num_attention_heads} heads are not a multiple of {num_key_value_heads} kv heads"
                ),
            ));
        }
        let head_dim = hidden_size / num_attention_heads;
        // rope_theta / mrope_section: top-level field, rope_scaling (a, b) or rope_parameters (c).
        let rope_params = get(text, "rope_parameters");
        let rope_scaling = get(text, "rope_scaling");
        let mut rope_theta = get_f64(text, "rope_theta", 1_000_000.0)?;
        if let Some(rp) = rope_params
            && let Some(t) = get(rp, "rope_theta").and_then(|x| x.as_f64())
        {
            rope_theta = t;
        }
        let section = rope_params
            .and_then(|rp| get(rp, "mrope_section"))
            .or_else(|| rope_scaling.and_then(|rs| get(rs, "mrope_section")));
        let mrope_section = match section {
            Some(Value::Array(a)) if a.len() == 3 => {
                let mut s = [0usize; 3];
                for (i, x) in a.iter().enumerate() {
                    s[i] = x.as_u64().ok_or_else(|| {
                        Error::config(
                            "config.rope_scaling.mrope_section",
                            "expected three integers",
                        )
                    })? as usize;
                }
                s
            }
            Some(x) => {
                return Err(Error::config(
                    "config.rope_scaling.mrope_section",
                    format!("expected three integers, got {x}"),
                ));
            }
            None => {
                return Err(Error::config(
                    "config.rope_scaling.mrope_section",
                    "missing: neither rope_scaling nor rope_parameters has mrope_section",
                ));
            }
        };
        if mrope_section.iter().sum::<usize>() * 2 != head_dim {
            return Err(Error::config(
                "config.rope_scaling.mrope_section",
                format!(
                    "{mrope_section:?} must sum to head_dim / 2 = {}",
                    head_dim / 2
                ),
            ));
        }
        // Only plain (unscaled) M-RoPE is implemented; "mrope" and "default" mean that.
        for rs in [rope_scaling, rope_params].into_iter().flatten() {
            let ty = get(rs, "rope_type")
                .or_else(|| get(rs, "type"))
                .and_then(|x| x.as_str());
            if let Some(ty) = ty
                && ty != "default"
                && ty != "mrope"
            {
                return Err(Error::config(
                    "config.rope_scaling.type",
                    format!("rope type {ty:?} is not supported (only default / mrope)"),
                ));
            }
        }
        let tie_word_embeddings = get_bool(text, "tie_word_embeddings")
            .or_else(|| get_bool(top, "tie_word_embeddings"))
            .unwrap_or(false);
        Ok(TextConfig {
            vocab_size: get_usize(text, "vocab_size", 152064)?,
            hidden_size,
            intermediate_size: get_usize(text, "intermediate_size", 29568)?,
            num_hidden_layers: get_usize(text, "num_hidden_layers", 80)?,
            num_attention_heads,
            num_key_value_heads,
            head_dim,
            hidden_act: get_string(text, "hidden_act", "silu"),
            max_position_embeddings: get_usize(text, "max_position_embeddings", 32768)?,
            rms_norm_eps: get_f64(text, "rms_norm_eps", 1e-5)?,
            rope_theta,
            mrope_section,
            tie_word_embeddings,
            use_sliding_window: get_bool(text, "use_sliding_window").unwrap_or(false),
        })
    }
}

impl VisionConfig {
    fn from_value(v: &Value) -> Result<Self> {
        let fullatt = match get(v, "fullatt_block_indexes") {
            None => vec![7, 15, 23, 31],
            Some(Value::Array(a)) => a
                .iter()
                .map(|x| x.as_u64().map(|n| n as usize))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| {
                    Error::config(
                        "config.vision_config.fullatt_block_indexes",
                        "expected integers",
                    )
                })?,
            Some(x) => {
                return Err(Error::config(
                    "config.vision_config.fullatt_block_indexes",
                    format!("expected a list, got {x}"),
                ));
            }
        };
        // Official 4.49-era files say `in_chans`; transformers' field is `in_channels`.
        let in_channels = match get(v, "in_channels") {
            Some(_) => get_usize(v, "in_channels", 3)?,
            None => get_usize(v, "in_chans", 3)?,
        };
        let c = VisionConfig {
            depth: get_usize(v, "depth", 32)?,
            hidden_size: get_usize(v, "hidden_size", 3584)?,
            hidden_act: get_string(v, "hidden_act", "silu"),
            intermediate_size: get_usize(v, "intermediate_size", 3420)?,
            num_heads: get_usize(v, "num_heads", 16)?,
            in_channels,
            patch_size: get_usize(v, "patch_size", 14)?,
            spatial_merge_size: get_usize(v, "spatial_merge_size", 2)?,
            temporal_patch_size: get_usize(v, "temporal_patch_size", 2)?,
            window_size: get_usize(v, "window_size", 112)?,
            out_hidden_size: get_usize(v, "out_hidden_size", 3584)?,
            fullatt_block_indexes: fullatt,
        };
        if c.num_heads == 0
            || !c.hidden_size.is_multiple_of(c.num_heads)
            || !(c.hidden_size / c.num_heads).is_multiple_of(4)
        {
            return Err(Error::config(
                "config.vision_config.num_heads",
                format!(
                    "hidden_size {} / {} heads must give a head_dim divisible by 4",
                    c.hidden_size, c.num_heads
                ),
            ));
        }
        if c.spatial_merge_size == 0
            || c.patch_size == 0
            || !c
                .window_size
                .is_multiple_of(c.spatial_merge_size * c.patch_size)
        {
            return Err(Error::config(
                "config.vision_config.window_size",
                "window_size must be a multiple of patch_size * spatial_merge_size",
            ));
        }
        Ok(c)
    }

    /// `hidden_size / num_heads`.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }

    /// Values per patch row: channels x temporal x patch x patch (1176 for the real models).
    pub fn patch_dim(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

impl Config {
    /// Parses the text of a `config.json`.
    pub fn from_json_str(s: &str) -> Result<Self> {
        let top: Value = serde_json::from_str(s)
            .map_err(|e| Error::config("config.json", format!("not valid JSON: {e}")))?;
        Self::from_value(&top)
    }

    /// Parses a parsed `config.json`.
    pub fn from_value(top: &Value) -> Result<Self> {
        if !top.is_object() {
            return Err(Error::config("config.json", "expected a JSON object"));
        }
        let text_v = get(top, "text_config").unwrap_or(top);
        let text = TextConfig::from_value(text_v, top)?;
        let empty = Value::Object(Default::default());
        let vision = VisionConfig::from_value(get(top, "vision_config").unwrap_or(&empty))?;
        if vision.out_hidden_size != text.hidden_size {
            return Err(Error::config(
                "config.vision_config.out_hidden_size",
                format!(
                    "{} differs from the text hidden_size {}",
                    vision.out_hidden_size, text.hidden_size
                ),
            ));
        }
        let id = |k: &str, d: usize| -> Result<u32> {
            let v = match get(top, k) {
                Some(_) => get_usize(top, k, d)?,
                None => get_usize(text_v, k, d)?,
            };
            Ok(v as u32)
        };
        let mut eos_token_ids = get_ids(text_v, "eos_token_id");
        if eos_token_ids.is_empty() {
            eos_token_ids = get_ids(top, "eos_token_id");
        }
        Ok(Config {
            image_token_id: id("image_token_id", 151655)?,
            video_token_id: id("video_token_id", 151656)?,
            vision_start_token_id: id("vision_start_token_id", 151652)?,
            vision_end_token_id: id("vision_end_token_id", 151653)?,
            eos_token_ids,
            text,
            vision,
        })
    }

    /// Reads `config.json` from a file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let s = std::fs::read_to_string(path)
            .map_err(|e| Error::io(format!("reading {}", path.display()), e))?;
        Self::from_json_str(&s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_transformers() {
        let c = Config::from_json_str(
            r#"{"hidden_size": 3584, "num_attention_heads": 28, "num_key_value_heads": 4,
                "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}}"#,
        )
        .unwrap();
        assert_eq!(c.vision.hidden_size, 3584);
        assert_eq!(c.vision.hidden_act, "silu");
        assert_eq!(c.vision.fullatt_block_indexes, vec![7, 15, 23, 31]);
        assert_eq!(c.image_token_id, 151655);
        assert_eq!(c.text.head_dim, 128);
        assert!(!c.text.tie_word_embeddings);
        assert_eq!(c.text.rms_norm_eps, 1e-5);
    }

    #[test]
    fn rejects_bad_sections_and_scaled_rope() {
        let e = Config::from_json_str(
            r#"{"hidden_size": 64, "num_attention_heads": 4, "vision_config": {"out_hidden_size": 64},
                "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 4]}}"#,
        );
        assert!(e.is_err());
        let e = Config::from_json_str(
            r#"{"hidden_size": 64, "num_attention_heads": 4, "vision_config": {"out_hidden_size": 64},
                "rope_scaling": {"type": "yarn", "mrope_section": [2, 3, 3]}}"#,
        );
        assert!(e.is_err());
    }
}
