//! The random-weight medium checkpoint shared by the benches (`#[path]`-included).

/// Writes a random-weight Qwen2.5-VL checkpoint with the medium configuration of
/// `tools/qwen/bench_torch.py` (text 1024 x 8 layers, 16 / 2 heads, MLP 2816; vision 512 x 8,
/// 8 heads, MLP 1376, full attention in blocks 3 and 7) but the embedded model's tokenizer,
/// prompt, output format and PCA basis, so the VLM planner serves it. Weights are N(0, 0.02)
/// (norms 1), seeded: its plans are noise (grammar-valid; most fall back), its cost is a real
/// model's of that size.
pub fn make_medium_random(dir: &std::path::Path) -> anyhow::Result<()> {
    use candle_core::{DType, Device, Tensor};
    use std::collections::HashMap;
    if dir.join("model.safetensors").exists() {
        return Ok(());
    }
    let src = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/models/default"));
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
    let (ht, it, lt, nh, kv, vocab) = (1024usize, 2816usize, 8usize, 16usize, 2usize, 1024usize);
    let (hv, iv, dv, nhv) = (512usize, 1376usize, 8usize, 8usize);
    let text_keys = serde_json::json!({
        "hidden_size": ht, "intermediate_size": it, "num_hidden_layers": lt,
        "num_attention_heads": nh, "num_key_value_heads": kv,
    });
    for (k, v) in text_keys.as_object().unwrap() {
        cfg[k] = v.clone();
        cfg["text_config"][k] = v.clone();
    }
    cfg["text_config"]["layer_types"] = serde_json::json!(vec!["full_attention"; lt]);
    let vc = &mut cfg["vision_config"];
    vc["hidden_size"] = hv.into();
    vc["intermediate_size"] = iv.into();
    vc["depth"] = dv.into();
    vc["num_heads"] = nhv.into();
    vc["out_hidden_size"] = ht.into();
    vc["fullatt_block_indexes"] = serde_json::json!([3, 7]);
    cfg["text_config"]["tie_word_embeddings"] = true.into();
    std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&cfg)?)?;
    let mut bevvlm: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("bevvlm.json"))?)?;
    bevvlm["model_id"] = "bench/qwen2.5-vl-medium-random".into();
    std::fs::write(
        dir.join("bevvlm.json"),
        serde_json::to_string_pretty(&bevvlm)?,
    )?;

    let dev = Device::Cpu;
    let mut t: HashMap<String, Tensor> = HashMap::new();
    let mut rnd = |name: String, shape: &[usize]| -> anyhow::Result<()> {
        t.insert(name, Tensor::randn(0f32, 0.02, shape, &dev)?);
        Ok(())
    };
    let hd = ht / nh;
    rnd("model.embed_tokens.weight".into(), &[vocab, ht])?;
    for i in 0..lt {
        let p = format!("model.layers.{i}");
        rnd(format!("{p}.self_attn.q_proj.weight"), &[nh * hd, ht])?;
        rnd(format!("{p}.self_attn.q_proj.bias"), &[nh * hd])?;
        rnd(format!("{p}.self_attn.k_proj.weight"), &[kv * hd, ht])?;
        rnd(format!("{p}.self_attn.k_proj.bias"), &[kv * hd])?;
        rnd(format!("{p}.self_attn.v_proj.weight"), &[kv * hd, ht])?;
        rnd(format!("{p}.self_attn.v_proj.bias"), &[kv * hd])?;
        rnd(format!("{p}.self_attn.o_proj.weight"), &[ht, nh * hd])?;
        rnd(format!("{p}.mlp.gate_proj.weight"), &[it, ht])?;
        rnd(format!("{p}.mlp.up_proj.weight"), &[it, ht])?;
        rnd(format!("{p}.mlp.down_proj.weight"), &[ht, it])?;
    }
    rnd("visual.patch_embed.proj.weight".into(), &[hv, 3, 2, 14, 14])?;
    for i in 0..dv {
        let p = format!("visual.blocks.{i}");
        rnd(format!("{p}.attn.qkv.weight"), &[3 * hv, hv])?;
        rnd(format!("{p}.attn.qkv.bias"), &[3 * hv])?;
        rnd(format!("{p}.attn.proj.weight"), &[hv, hv])?;
        rnd(format!("{p}.attn.proj.bias"), &[hv])?;
        rnd(format!("{p}.mlp.gate_proj.weight"), &[iv, hv])?;
        rnd(format!("{p}.mlp.gate_proj.bias"), &[iv])?;
        rnd(format!("{p}.mlp.up_proj.weight"), &[iv, hv])?;
        rnd(format!("{p}.mlp.up_proj.bias"), &[iv])?;
        rnd(format!("{p}.mlp.down_proj.weight"), &[hv, iv])?;
        rnd(format!("{p}.mlp.down_proj.bias"), &[hv])?;
    }
    rnd("visual.merger.mlp.0.weight".into(), &[4 * hv, 4 * hv])?;
    rnd("visual.merger.mlp.0.bias".into(), &[4 * hv])?;
    rnd("visual.merger.mlp.2.weight".into(), &[ht, 4 * hv])?;
    rnd("visual.merger.mlp.2.bias".into(), &[ht])?;
    let ones = |n: usize| Tensor::ones(n, DType::F32, &dev);
    t.insert("model.norm.weight".into(), ones(ht)?);
    for i in 0..lt {
        t.insert(
            format!("model.layers.{i}.input_layernorm.weight"),
            ones(ht)?,
        );
        t.insert(
            format!("model.layers.{i}.post_attention_layernorm.weight"),
            ones(ht)?,
        );
    }
    for i in 0..dv {
        t.insert(format!("visual.blocks.{i}.norm1.weight"), ones(hv)?);
        t.insert(format!("visual.blocks.{i}.norm2.weight"), ones(hv)?);
    }
    t.insert("visual.merger.ln_q.weight".into(), ones(hv)?);
    candle_core::safetensors::save(&t, dir.join("model.safetensors"))?;
    Ok(())
}
