//! Helpers of `tools/gpu/check.sh` (they run on any device; nothing here needs Python).
//!
//!     cargo run --release [--features cuda] --example gpu_check -- make-random \
//!         --arch medium|3b [--text-layers N] [--vision-depth N] [--vocab N] [--dtype bf16] DIR
//!     cargo run --release [--features cuda] --example gpu_check -- plan-bench \
//!         --model DIR [--device cuda] [--dtype bf16] [--sizes 1,8] [--reps 3] [--json-out F]
//!
//! `make-random` writes a random-weight Qwen2.5-VL checkpoint that the VLM planner serves:
//! the embedded model's tokenizer, prompt, output format and PCA basis (models/default) with
//! the architecture of
//! - `medium`: the speed-check configuration of `benches/batching.rs --medium-random`
//!   (text 1024 x 8 layers, 16 / 2 heads, MLP 2816, vocab 1024; vision 512 x 8, 8 heads,
//!   MLP 1376, full attention in blocks 3 and 7);
//! - `3b`: Qwen2.5-VL-3B-Instruct (text 2048 x 36 layers, 16 / 2 heads, MLP 11008, vocab
//!   151936, M-RoPE sections 16 / 24 / 24, tied; vision 1280 x 32, 16 heads, MLP 3420, full
//!   attention in blocks 7, 15, 23, 31): ~3.75 G parameters, 7.5 GB in bf16. The tokenizer has
//!   1024 tokens, so only those are ever chosen (the grammar allows no other), but every step
//!   computes the full 151936-row LM head as the real model does.
//!
//! `--text-layers` / `--vision-depth` / `--vocab` shrink the model (for a dry run of the same
//! widths on a CPU). Weights are uniform with standard deviation 0.02 (norms 1), seeded: the plans are noise
//! (grammar-valid; most fall back to the baseline), the cost is that of a real model.
//!
//! `plan-bench` loads the VLM planner on `--device` and times `plan_batch` on distinct synthetic
//! frames per batch size: the median wall time, its vision / prefill / decode split (the
//! planner's own timings), generated tokens and plans per second; one JSON object on stdout
//! (and in `--json-out`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use bevvlm::api::{Limits, scene_from_request};
use bevvlm::planner::vlm::VlmPlanner;
use bevvlm::planner::{PlanInput, Planner};
use bevvlm::runtime::generation::Rng;
use bevvlm::scene::render::render_bev_hd;
use bevvlm::synth::{self, ScenarioKind, SynthConfig};
use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;
use serde_json::json;

/// The sizes of one architecture.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Arch {
    text_hidden: usize,
    text_mlp: usize,
    text_layers: usize,
    heads: usize,
    kv_heads: usize,
    vocab: usize,
    mrope: [usize; 3],
    vision_hidden: usize,
    vision_mlp: usize,
    vision_depth: usize,
    vision_heads: usize,
    fullatt: &'static [usize],
}

const MEDIUM: Arch = Arch {
    text_hidden: 1024,
    text_mlp: 2816,
    text_layers: 8,
    heads: 16,
    kv_heads: 2,
    vocab: 1024,
    mrope: [8, 12, 12],
    vision_hidden: 512,
    vision_mlp: 1376,
    vision_depth: 8,
    vision_heads: 8,
    fullatt: &[3, 7],
};

const QWEN_3B: Arch = Arch {
    text_hidden: 2048,
    text_mlp: 11008,
    text_layers: 36,
    heads: 16,
    kv_heads: 2,
    vocab: 151936,
    mrope: [16, 24, 24],
    vision_hidden: 1280,
    vision_mlp: 3420,
    vision_depth: 32,
    vision_heads: 16,
    fullatt: &[7, 15, 23, 31],
};

impl Arch {
    fn params(&self) -> usize {
        let (h, i, hd) = (
            self.text_hidden,
            self.text_mlp,
            self.text_hidden / self.heads,
        );
        let kv = self.kv_heads * hd;
        let layer = h * h * 2 + 2 * h * kv + h + 2 * kv + 3 * h * i + 2 * h;
        let (v, vi) = (self.vision_hidden, self.vision_mlp);
        let block = 4 * v * v + 4 * v + 3 * v * vi + 2 * vi + v + 2 * v;
        self.vocab * h
            + self.text_layers * layer
            + h
            + v * 3 * 2 * 14 * 14
            + self.vision_depth * block
            + 16 * v * v
            + 4 * v
            + h * 4 * v
            + h
            + v
    }
}

fn arg_value(args: &mut impl Iterator<Item = String>, name: &str) -> anyhow::Result<String> {
    args.next().with_context(|| format!("{name} needs a value"))
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    match args.next().as_deref() {
        Some("make-random") => make_random(args),
        Some("plan-bench") => plan_bench(args),
        _ => bail!("usage: gpu_check make-random ... | plan-bench ... (see the file's docs)"),
    }
}

fn make_random(mut args: impl Iterator<Item = String>) -> anyhow::Result<()> {
    let mut arch = None;
    let mut dtype = DType::BF16;
    let mut dir = None;
    let (mut text_layers, mut vision_depth, mut vocab) = (None, None, None);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--arch" => {
                arch = Some(match arg_value(&mut args, "--arch")?.as_str() {
                    "medium" => MEDIUM,
                    "3b" => QWEN_3B,
                    other => bail!("unknown --arch {other} (medium, 3b)"),
                })
            }
            "--dtype" => dtype = bevvlm::runtime::parse_dtype(&arg_value(&mut args, "--dtype")?)?,
            "--text-layers" => text_layers = Some(arg_value(&mut args, &a)?.parse()?),
            "--vision-depth" => vision_depth = Some(arg_value(&mut args, &a)?.parse()?),
            "--vocab" => vocab = Some(arg_value(&mut args, &a)?.parse()?),
            _ if !a.starts_with('-') => dir = Some(PathBuf::from(a)),
            _ => bail!("unknown option {a}"),
        }
    }
    let mut arch = arch.context("--arch medium|3b")?;
    let dir = dir.context("the output DIR")?;
    if let Some(n) = text_layers {
        arch.text_layers = n;
    }
    if let Some(n) = vocab {
        if n < MEDIUM.vocab {
            bail!("--vocab {n}: the tokenizer has {} tokens", MEDIUM.vocab);
        }
        arch.vocab = n;
    }
    if let Some(n) = vision_depth {
        arch.vision_depth = n;
        if arch.fullatt.iter().any(|&b| b >= n) {
            arch.fullatt = &[];
        }
    }
    let t = Instant::now();
    write_checkpoint(&dir, &arch, dtype)?;
    println!(
        "{}",
        json!({
            "dir": dir, "params": arch.params(), "dtype": format!("{dtype:?}"),
            "text_layers": arch.text_layers, "vision_depth": arch.vision_depth,
            "seconds": t.elapsed().as_secs_f64(),
        })
    );
    Ok(())
}

/// Uniform weights with standard deviation `std`, from a seed (parallel, reproducible).
fn random(n: usize, std: f32, seed: u64) -> Vec<f32> {
    let a = std * 3f32.sqrt();
    let mut out = vec![0f32; n];
    out.par_chunks_mut(1 << 16).enumerate().for_each(|(c, ch)| {
        let mut rng = Rng::new(seed ^ (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for v in ch {
            *v = (rng.next_f64() as f32 * 2.0 - 1.0) * a;
        }
    });
    out
}

fn write_checkpoint(dir: &Path, arch: &Arch, dtype: DType) -> anyhow::Result<()> {
    let src = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/models/default"));
    std::fs::create_dir_all(dir)?;
    for f in std::fs::read_dir(src)? {
        let f = f?;
        let name = f.file_name();
        let n = name.to_string_lossy();
        if n != "model.safetensors" && n != "config.json" && n != "README.md" {
            std::fs::copy(f.path(), dir.join(&name))?;
        }
    }
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("config.json"))?)?;
    let text_keys = json!({
        "hidden_size": arch.text_hidden, "intermediate_size": arch.text_mlp,
        "num_hidden_layers": arch.text_layers, "num_attention_heads": arch.heads,
        "num_key_value_heads": arch.kv_heads, "vocab_size": arch.vocab,
    });
    for (k, v) in text_keys.as_object().unwrap() {
        cfg[k] = v.clone();
        cfg["text_config"][k] = v.clone();
    }
    cfg["rope_scaling"]["mrope_section"] = json!(arch.mrope);
    cfg["text_config"]["rope_scaling"]["mrope_section"] = json!(arch.mrope);
    cfg["text_config"]["layer_types"] = json!(vec!["full_attention"; arch.text_layers]);
    cfg["text_config"]["tie_word_embeddings"] = true.into();
    cfg["dtype"] = if dtype == DType::F32 {
        "float32"
    } else {
        "bfloat16"
    }
    .into();
    let vc = &mut cfg["vision_config"];
    vc["hidden_size"] = arch.vision_hidden.into();
    vc["intermediate_size"] = arch.vision_mlp.into();
    vc["depth"] = arch.vision_depth.into();
    vc["num_heads"] = arch.vision_heads.into();
    vc["out_hidden_size"] = arch.text_hidden.into();
    vc["fullatt_block_indexes"] = json!(arch.fullatt);
    std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&cfg)?)?;
    let mut bevvlm: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("bevvlm.json"))?)?;
    let id = if arch.text_hidden == QWEN_3B.text_hidden {
        "check/qwen2.5-vl-3b-arch-random"
    } else {
        "check/qwen2.5-vl-medium-random"
    };
    bevvlm["model_id"] = id.into();
    std::fs::write(
        dir.join("bevvlm.json"),
        serde_json::to_string_pretty(&bevvlm)?,
    )?;

    // (name, shape, is a norm weight)
    let (ht, it, lt, nh, kv) = (
        arch.text_hidden,
        arch.text_mlp,
        arch.text_layers,
        arch.heads,
        arch.kv_heads,
    );
    let (hv, iv, dv) = (arch.vision_hidden, arch.vision_mlp, arch.vision_depth);
    let hd = ht / nh;
    let mut specs: Vec<(String, Vec<usize>, bool)> = Vec::new();
    let mut w = |name: String, shape: &[usize]| specs.push((name, shape.to_vec(), false));
    w("model.embed_tokens.weight".into(), &[arch.vocab, ht]);
    for i in 0..lt {
        let p = format!("model.layers.{i}");
        w(format!("{p}.self_attn.q_proj.weight"), &[nh * hd, ht]);
        w(format!("{p}.self_attn.q_proj.bias"), &[nh * hd]);
        w(format!("{p}.self_attn.k_proj.weight"), &[kv * hd, ht]);
        w(format!("{p}.self_attn.k_proj.bias"), &[kv * hd]);
        w(format!("{p}.self_attn.v_proj.weight"), &[kv * hd, ht]);
        w(format!("{p}.self_attn.v_proj.bias"), &[kv * hd]);
        w(format!("{p}.self_attn.o_proj.weight"), &[ht, nh * hd]);
        w(format!("{p}.mlp.gate_proj.weight"), &[it, ht]);
        w(format!("{p}.mlp.up_proj.weight"), &[it, ht]);
        w(format!("{p}.mlp.down_proj.weight"), &[ht, it]);
    }
    w("visual.patch_embed.proj.weight".into(), &[hv, 3, 2, 14, 14]);
    for i in 0..dv {
        let p = format!("visual.blocks.{i}");
        w(format!("{p}.attn.qkv.weight"), &[3 * hv, hv]);
        w(format!("{p}.attn.qkv.bias"), &[3 * hv]);
        w(format!("{p}.attn.proj.weight"), &[hv, hv]);
        w(format!("{p}.attn.proj.bias"), &[hv]);
        w(format!("{p}.mlp.gate_proj.weight"), &[iv, hv]);
        w(format!("{p}.mlp.gate_proj.bias"), &[iv]);
        w(format!("{p}.mlp.up_proj.weight"), &[iv, hv]);
        w(format!("{p}.mlp.up_proj.bias"), &[iv]);
        w(format!("{p}.mlp.down_proj.weight"), &[hv, iv]);
        w(format!("{p}.mlp.down_proj.bias"), &[hv]);
    }
    w("visual.merger.mlp.0.weight".into(), &[4 * hv, 4 * hv]);
    w("visual.merger.mlp.0.bias".into(), &[4 * hv]);
    w("visual.merger.mlp.2.weight".into(), &[ht, 4 * hv]);
    w("visual.merger.mlp.2.bias".into(), &[ht]);
    let mut n = |name: String, dim: usize| specs.push((name, vec![dim], true));
    n("model.norm.weight".into(), ht);
    for i in 0..lt {
        n(format!("model.layers.{i}.input_layernorm.weight"), ht);
        n(
            format!("model.layers.{i}.post_attention_layernorm.weight"),
            ht,
        );
    }
    for i in 0..dv {
        n(format!("visual.blocks.{i}.norm1.weight"), hv);
        n(format!("visual.blocks.{i}.norm2.weight"), hv);
    }
    n("visual.merger.ln_q.weight".into(), hv);

    let dev = Device::Cpu;
    let mut tensors: HashMap<String, Tensor> = HashMap::with_capacity(specs.len());
    for (k, (name, shape, norm)) in specs.into_iter().enumerate() {
        let count: usize = shape.iter().product();
        let data = if norm {
            vec![1f32; count]
        } else {
            random(count, 0.02, 0xB_E77 + k as u64)
        };
        let t = Tensor::from_vec(data, shape, &dev)?.to_dtype(dtype)?;
        tensors.insert(name, t);
    }
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn plan_bench(mut args: impl Iterator<Item = String>) -> anyhow::Result<()> {
    let mut model = None;
    let mut device = "cpu".to_string();
    let mut dtype = "f32".to_string();
    let mut sizes = vec![1usize, 8];
    let mut reps = 3usize;
    let mut json_out = None;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--model" => model = Some(PathBuf::from(arg_value(&mut args, &a)?)),
            "--device" => device = arg_value(&mut args, &a)?,
            "--dtype" => dtype = arg_value(&mut args, &a)?,
            "--reps" => reps = arg_value(&mut args, &a)?.parse()?,
            "--json-out" => json_out = Some(PathBuf::from(arg_value(&mut args, &a)?)),
            "--sizes" => {
                sizes = arg_value(&mut args, &a)?
                    .split(',')
                    .map(|v| v.parse())
                    .collect::<Result<_, _>>()?
            }
            _ => bail!("unknown option {a}"),
        }
    }
    let model = model.context("--model DIR")?;
    let dev = bevvlm::runtime::parse_device(&device)?;
    let dt = bevvlm::runtime::parse_dtype(&dtype)?;
    let t = Instant::now();
    let vlm = VlmPlanner::load(&model, dt, &dev)?;
    let load_s = t.elapsed().as_secs_f64();
    let render = vlm.render_config();
    let basis = vlm.load_pca_basis()?;
    let channels = basis.as_ref().map_or(64, |b| b.channels());
    let synth_cfg = SynthConfig {
        channels,
        ..Default::default()
    };
    let most = sizes.iter().copied().max().unwrap_or(1).max(2);
    let scenes: Vec<_> = (0..most)
        .map(|i| {
            let kind = ScenarioKind::ALL[i % ScenarioKind::ALL.len()];
            let rec = synth::generate(kind, 500 + i as u64, &synth_cfg);
            scene_from_request(rec.request.as_ref().unwrap(), &Limits::default()).unwrap()
        })
        .collect();
    let images: Vec<_> = scenes
        .iter()
        .map(|s| render_bev_hd(s, basis.as_ref(), &render).map(|r| r.image))
        .collect::<Result<_, _>>()?;
    let inputs: Vec<PlanInput<'_>> = scenes
        .iter()
        .zip(&images)
        .map(|(scene, image)| PlanInput { scene, image })
        .collect();
    // Warm-up (kernel JIT / cuBLAS handles / allocator) on a batch of two.
    let t = Instant::now();
    for r in vlm.plan_batch(&inputs[..2]) {
        r?;
    }
    let warmup_s = t.elapsed().as_secs_f64();
    let mut rows = Vec::new();
    let mut t1 = None;
    for bs in sizes {
        let mut walls = Vec::new();
        let mut last = Vec::new();
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            last = vlm.plan_batch(&inputs[..bs]);
            walls.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let wall = median(walls.clone());
        let outs = last.into_iter().collect::<Result<Vec<_>, _>>()?;
        let stage = |f: fn(&bevvlm::planner::ModelTimings) -> f64| {
            outs.iter().map(|o| f(&o.timings)).fold(0.0, f64::max)
        };
        let tokens: usize = outs.iter().map(|o| o.timings.generated_tokens).sum();
        let fallbacks = outs.iter().filter(|o| o.fallback.is_some()).count();
        let per_s = bs as f64 / (wall / 1e3);
        let base = *t1.get_or_insert(per_s);
        rows.push(json!({
            "batch": bs, "wall_ms": wall, "walls_ms": walls,
            "vision_ms": stage(|t| t.vision_ms), "prefill_ms": stage(|t| t.prefill_ms),
            "decode_ms": stage(|t| t.decode_ms), "generated_tokens": tokens,
            "plans_per_s": per_s, "throughput_vs_first": per_s / base,
            "waypoints": outs.iter().map(|o| o.trajectory.len()).collect::<Vec<_>>(),
            "fallbacks": fallbacks,
        }));
        eprintln!("batch {bs}: {wall:.1} ms, {per_s:.2} plans/s, {tokens} tokens");
    }
    let out = json!({
        "model": model, "model_id": vlm.config().model_id, "device": device, "dtype": dtype,
        "pick_path": format!("{:?}", bevvlm::runtime::PickPath::for_location(dev.location())),
        "load_s": load_s, "warmup_s": warmup_s, "reps": reps, "batches": rows,
    });
    let s = serde_json::to_string(&out)?;
    if let Some(p) = json_out {
        std::fs::write(&p, format!("{s}\n"))?;
    }
    println!("{s}");
    Ok(())
}
