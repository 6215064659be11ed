//! Reading a checkpoint directory: safetensors (single or sharded, memory-mapped), tensor-name
//! variants, the tokenizer and the chat template.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde_json::Value;

use crate::{Error, Result};

/// A candle error while running the network: a runtime model failure.
pub(crate) fn cerr(e: candle_core::Error) -> Error {
    Error::Planner(format!("model: {e}"))
}

/// A candle error while building the network from the checkpoint `what`: an unusable file.
pub(crate) fn load_err(what: impl Into<String>) -> impl FnOnce(candle_core::Error) -> Error {
    let what = what.into();
    move |e| Error::config(what, e.to_string())
}

fn read_json(path: &Path) -> Result<Value> {
    let s = std::fs::read_to_string(path)
        .map_err(|e| Error::io(format!("reading {}", path.display()), e))?;
    serde_json::from_str(&s)
        .map_err(|e| Error::config(path.display().to_string(), format!("not valid JSON: {e}")))
}

/// The safetensors files of a checkpoint directory: `model.safetensors.index.json`'s shards, or
/// `model.safetensors`, or every `*.safetensors` file.
pub fn safetensors_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let index = dir.join("model.safetensors.index.json");
    if index.exists() {
        let v = read_json(&index)?;
        let map = v
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| Error::config(index.display().to_string(), "no weight_map"))?;
        let mut files: Vec<String> = map
            .values()
            .filter_map(|f| f.as_str().map(String::from))
            .collect();
        files.sort();
        files.dedup();
        let files: Vec<PathBuf> = files.into_iter().map(|f| dir.join(f)).collect();
        for f in &files {
            if !f.exists() {
                return Err(Error::config(
                    index.display().to_string(),
                    format!("shard {} is missing", f.display()),
                ));
            }
        }
        return Ok(files);
    }
    let single = dir.join("model.safetensors");
    if single.exists() {
        return Ok(vec![single]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(format!("listing {}", dir.display()), e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .filter(|p| {
            p.file_name().is_none_or(|n| {
                super::quant_file::Kind::ALL
                    .iter()
                    .all(|k| n != k.file_name())
            })
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::config(
            dir.display().to_string(),
            "no .safetensors files in the model directory",
        ));
    }
    Ok(files)
}

/// Where the three parts of the model live in the tensor names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorPrefixes {
    /// e.g. `model` or `model.language_model` or `language_model.model`.
    pub text: String,
    /// e.g. `visual` or `model.visual` or `vision_tower`.
    pub vision: String,
    /// e.g. `lm_head` or `language_model.lm_head`; `None` when the files hold no head.
    pub lm_head: Option<String>,
}

/// Detects the naming scheme from the tensor names.
pub fn detect_prefixes(names: &HashSet<String>) -> Result<TensorPrefixes> {
    let has = |n: &str| names.contains(n);
    let text = ["model.language_model", "language_model.model", "model"]
        .into_iter()
        .find(|p| has(&format!("{p}.embed_tokens.weight")))
        .ok_or_else(|| Error::config("model", "no embed_tokens.weight under a known prefix"))?;
    let vision = [
        "model.visual",
        "visual",
        "vision_tower",
        "model.vision_tower",
    ]
    .into_iter()
    .find(|p| has(&format!("{p}.patch_embed.proj.weight")))
    .ok_or_else(|| Error::config("model", "no patch_embed.proj.weight under a known prefix"))?;
    let lm_head = ["lm_head", "language_model.lm_head", "model.lm_head"]
        .into_iter()
        .find(|p| has(&format!("{p}.weight")))
        .map(String::from);
    Ok(TensorPrefixes {
        text: text.into(),
        vision: vision.into(),
        lm_head,
    })
}

/// The checkpoint's tensors as a `VarBuilder` (in `dtype` on `device`, converted as they are
/// read), their names, and the maps themselves (the matrices' stored dtype, bf16 in place).
pub fn mmap_var_builder(
    dir: &Path,
    dtype: DType,
    device: &Device,
) -> Result<(
    VarBuilder<'static>,
    HashSet<String>,
    super::mmap::MmapWeights,
)> {
    let files = safetensors_files(dir)?;
    // SAFETY: the files are memory-mapped read-only; they must not change while the model loads.
    #[allow(unsafe_code)]
    let st = unsafe { super::mmap::MmapWeights::open(&files) }
        .map_err(load_err(dir.display().to_string()))?;
    let names: HashSet<String> = st.names().cloned().collect();
    let vb = VarBuilder::from_backend(Box::new(st.clone()), dtype, device.clone());
    Ok((vb, names, st))
}

/// The fallback chat template: the official Qwen2.5-VL-Instruct one.
pub const DEFAULT_CHAT_TEMPLATE: &str = "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}{% for message in messages %}{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'video' or 'video' in content %}{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}";

/// Where a chat template was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TemplateSource {
    ChatTemplateJinja,
    ChatTemplateJson,
    TokenizerConfig,
    BuiltIn,
}

fn template_from_value(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(s.clone()),
        // A list of named templates: take "default" (or the first).
        Value::Array(a) => {
            let named = |n: &str| {
                a.iter()
                    .find(|t| t.get("name").and_then(|x| x.as_str()) == Some(n))
                    .and_then(|t| t.get("template"))
            };
            named("default")
                .or_else(|| a.first().and_then(|t| t.get("template")))
                .and_then(|t| t.as_str())
                .map(String::from)
        }
        _ => None,
    }
}

/// Finds the chat template: `chat_template.jinja`, `chat_template.json`, then
/// `tokenizer_config.json`'s `chat_template`; the built-in Qwen template otherwise.
pub fn find_chat_template(dir: &Path) -> Result<(String, TemplateSource)> {
    let jinja = dir.join("chat_template.jinja");
    if jinja.exists() {
        let s = std::fs::read_to_string(&jinja)
            .map_err(|e| Error::io(format!("reading {}", jinja.display()), e))?;
        return Ok((s, TemplateSource::ChatTemplateJinja));
    }
    let json = dir.join("chat_template.json");
    if json.exists()
        && let Some(t) = read_json(&json)?
            .get("chat_template")
            .and_then(template_from_value)
    {
        return Ok((t, TemplateSource::ChatTemplateJson));
    }
    let tc = dir.join("tokenizer_config.json");
    if tc.exists()
        && let Some(t) = read_json(&tc)?
            .get("chat_template")
            .and_then(template_from_value)
    {
        return Ok((t, TemplateSource::TokenizerConfig));
    }
    Ok((DEFAULT_CHAT_TEMPLATE.to_string(), TemplateSource::BuiltIn))
}

/// A compiled chat template, rendered like transformers (`trim_blocks`, `lstrip_blocks`).
pub struct ChatTemplate {
    env: minijinja::Environment<'static>,
    pub source: TemplateSource,
}

impl ChatTemplate {
    pub fn new(template: String, source: TemplateSource) -> Result<Self> {
        let mut env = minijinja::Environment::new();
        env.set_syntax(
            minijinja::syntax::SyntaxConfig::builder()
                .trim_blocks(true)
                .lstrip_blocks(true)
                .build()
                .map_err(|e| Error::Internal(format!("template syntax: {e}")))?,
        );
        env.add_function(
            "raise_exception",
            |msg: String| -> std::result::Result<String, minijinja::Error> {
                Err(minijinja::Error::new(
                    minijinja::ErrorKind::InvalidOperation,
                    msg,
                ))
            },
        );
        env.add_template_owned("chat", template)
            .map_err(|e| Error::config("chat_template", format!("does not compile: {e}")))?;
        Ok(ChatTemplate { env, source })
    }

    /// Renders one user turn holding one image and `prompt`, with the generation prompt.
    pub fn render_user_image(&self, prompt: &str) -> Result<String> {
        let mut image = BTreeMap::new();
        image.insert("type", minijinja::Value::from("image"));
        let mut text = BTreeMap::new();
        text.insert("type", minijinja::Value::from("text"));
        text.insert("text", minijinja::Value::from(prompt));
        let content = minijinja::Value::from(vec![
            minijinja::Value::from(image),
            minijinja::Value::from(text),
        ]);
        let mut msg = BTreeMap::new();
        msg.insert("role", minijinja::Value::from("user"));
        msg.insert("content", content);
        let mut ctx = BTreeMap::new();
        ctx.insert(
            "messages",
            minijinja::Value::from(vec![minijinja::Value::from(msg)]),
        );
        ctx.insert("add_generation_prompt", minijinja::Value::from(true));
        self.render(minijinja::Value::from(ctx))
    }

    /// Renders with an arbitrary context (`messages`, `add_generation_prompt`, ...).
    pub fn render(&self, ctx: minijinja::Value) -> Result<String> {
        let t = self
            .env
            .get_template("chat")
            .map_err(|e| Error::config("chat_template", e.to_string()))?;
        t.render(ctx)
            .map_err(|e| Error::config("chat_template", format!("rendering failed: {e}")))
    }
}

/// Stop tokens of a checkpoint: `generation_config.json`'s `eos_token_id`, config.json's, and
/// `<|im_end|>` / `<|endoftext|>` when the tokenizer has them.
pub fn stop_tokens(
    dir: &Path,
    config_eos: &[u32],
    tokenizer: &tokenizers::Tokenizer,
) -> Result<Vec<u32>> {
    let mut ids: Vec<u32> = Vec::new();
    let gc = dir.join("generation_config.json");
    if gc.exists() {
        match read_json(&gc)?.get("eos_token_id") {
            Some(Value::Number(n)) => ids.extend(n.as_u64().map(|n| n as u32)),
            Some(Value::Array(a)) => {
                ids.extend(a.iter().filter_map(|x| x.as_u64()).map(|n| n as u32))
            }
            _ => {}
        }
    }
    ids.extend_from_slice(config_eos);
    for t in ["<|im_end|>", "<|endoftext|>"] {
        ids.extend(tokenizer.token_to_id(t));
    }
    let mut seen = HashSet::new();
    ids.retain(|x| seen.insert(*x));
    Ok(ids)
}

/// Loads `tokenizer.json`.
pub fn load_tokenizer(dir: &Path) -> Result<tokenizers::Tokenizer> {
    let p = dir.join("tokenizer.json");
    if !p.exists() {
        return Err(Error::config(
            dir.display().to_string(),
            "tokenizer.json is missing",
        ));
    }
    tokenizers::Tokenizer::from_file(&p)
        .map_err(|e| Error::config(p.display().to_string(), format!("{e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_template_renders_the_qwen_prompt() {
        let t =
            ChatTemplate::new(DEFAULT_CHAT_TEMPLATE.to_string(), TemplateSource::BuiltIn).unwrap();
        let s = t.render_user_image("Plan.").unwrap();
        assert_eq!(
            s,
            "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n\
             <|vision_start|><|image_pad|><|vision_end|>Plan.<|im_end|>\n<|im_start|>assistant\n"
        );
    }

    #[test]
    fn prefixes_are_detected() {
        let names: HashSet<String> = [
            "model.language_model.embed_tokens.weight",
            "model.visual.patch_embed.proj.weight",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let p = detect_prefixes(&names).unwrap();
        assert_eq!(p.text, "model.language_model");
        assert_eq!(p.vision, "model.visual");
        assert_eq!(p.lm_head, None);
        let names: HashSet<String> = [
            "model.embed_tokens.weight",
            "visual.patch_embed.proj.weight",
            "lm_head.weight",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let p = detect_prefixes(&names).unwrap();
        assert_eq!(
            (p.text.as_str(), p.vision.as_str(), p.lm_head.as_deref()),
            ("model", "visual", Some("lm_head"))
        );
    }
}
