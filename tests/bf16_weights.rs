//! `--weights bf16` (the checkpoint's values held as bf16, f32 arithmetic) on the tiny
//! checkpoints of `tests/fixtures/qwen`.
//!
//! The fixtures are f32, so `--weights bf16` rounds their matrices to bf16 at load. Its exact
//! counterpart is the dense f32 path on a copy of the checkpoint whose matrices were rounded
//! the same way (biases, norms and the patch embedding left as they are): same weights, same
//! f32 arithmetic, only the summation order differs. So, per fixture case:
//! - vision output, prefill logits and every greedy step's logits agree with that counterpart
//!   to [`SAME_MATH_REL`] of the largest value, and the greedy tokens are identical;
//! - against the `transformers` f32 reference (unrounded weights) the prefill logits stay
//!   within [`BF16_REL`] of the largest |logit| and differ from it (the rounding really
//!   happened);
//! - the decode step reads exactly half the bytes of f32.

use std::path::Path;

use bevvlm::runtime::testing::{DebugFlags, TestingHooks};
use bevvlm::runtime::{GenerateOptions, Qwen25VL, Sampling, WeightFormat};
use candle_core::{DType, Device, Tensor};

/// bf16 weights against the unrounded transformers reference, relative to the largest |logit|.
const BF16_REL: f32 = 0.04;
/// The same weights through two f32 code paths (summation order only).
const SAME_MATH_REL: f32 = 2e-5;

#[path = "common/numerics.rs"]
mod numerics;
use numerics::{fixtures, max_abs, max_value};

/// A copy of checkpoint `src` in `dst` whose 2-D `*.weight` tensors (the matrices
/// `--weights bf16` holds) are rounded to bf16 and stored back as f32.
fn rounded_copy(src: &Path, dst: &Path) {
    copy_matrices(src, dst, DType::F32)
}

/// [`rounded_copy`] with the rounded matrices stored as `stored` (bf16: as Hugging Face
/// ships a checkpoint).
fn copy_matrices(src: &Path, dst: &Path, stored: DType) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_owned();
        if p.extension().is_some_and(|x| x == "safetensors") {
            let ts = candle_core::safetensors::load(&p, &Device::Cpu).unwrap();
            let ts: std::collections::HashMap<String, Tensor> = ts
                .into_iter()
                .map(|(k, t)| {
                    let matrix = t.rank() == 2 && k.ends_with(".weight");
                    let t = if matrix {
                        t.to_dtype(DType::BF16).unwrap().to_dtype(stored).unwrap()
                    } else {
                        t
                    };
                    (k, t)
                })
                .collect();
            candle_core::safetensors::save(&ts, dst.join(&name)).unwrap();
        } else {
            std::fs::copy(&p, dst.join(&name)).unwrap();
        }
    }
}

/// Greedy generation of the case's token count, no stop token, every step's logits kept.
fn greedy_with_logits(meta: &serde_json::Value) -> GenerateOptions {
    GenerateOptions {
        max_new_tokens: meta["max_new_tokens"].as_u64().unwrap() as usize,
        sampling: Sampling::Greedy,
        stop_tokens: Some(vec![]),
        return_step_logits: true,
        ..Default::default()
    }
}

fn check(case: &str) {
    let dir = fixtures().join("cases").join(case);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let refs = candle_core::safetensors::load(dir.join("ref.safetensors"), &Device::Cpu).unwrap();
    let image = image::open(dir.join("image.png")).unwrap().to_rgb8();
    let ckpt = fixtures().join(meta["checkpoint"].as_str().unwrap());
    let prompt = meta["prompt"].as_str().unwrap();
    let tmp = std::env::temp_dir().join(format!("bevvlm-bf16-{case}-{}", std::process::id()));
    rounded_copy(&ckpt, &tmp);
    let rounded = Qwen25VL::load(&tmp, DType::F32, &Device::Cpu).unwrap();
    let bf = Qwen25VL::load_with(&ckpt, DType::F32, &Device::Cpu, WeightFormat::Bf16).unwrap();
    let f32m = Qwen25VL::load(&ckpt, DType::F32, &Device::Cpu).unwrap();
    std::fs::remove_dir_all(&tmp).ok();
    let lm = |m: &Qwen25VL| m.network().language_model.decode_weight_bytes();
    assert_eq!(
        bf.network().language_model.weight_format(),
        WeightFormat::Bf16
    );
    assert_eq!(2 * lm(&bf), lm(&f32m), "bf16 reads half the bytes of f32");

    let prepared = bf.prepare(&image, prompt).unwrap();
    let vis = |m: &Qwen25VL| {
        m.encode_images(&[&prepared.image])
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let (v_bf, v_r) = (vis(&bf), vis(&rounded));
    let d_vis = max_abs(&v_bf, &v_r);
    assert!(
        d_vis <= SAME_MATH_REL * max_value(&v_r),
        "vision output off by {d_vis} from the rounded checkpoint"
    );
    assert!(
        max_abs(&v_bf, &vis(&f32m)) > 0.0,
        "the vision tower was not rounded"
    );

    let pos: Vec<usize> = refs["prefill_positions"]
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|p| p as usize)
        .collect();
    let want: Vec<f32> = refs["prefill_logits"]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let pre = |m: &Qwen25VL| {
        m.debug_prefill_logits(&prepared, &pos, DebugFlags::default())
            .unwrap()
            .concat()
    };
    let (p_bf, p_r) = (pre(&bf), pre(&rounded));
    let scale = max_value(&want);
    let d_same = max_abs(&p_bf, &p_r);
    let d_ref = max_abs(&p_bf, &want);
    assert!(
        d_same <= SAME_MATH_REL * scale,
        "prefill logits off by {d_same} from the rounded checkpoint"
    );
    assert!(
        d_ref <= BF16_REL * scale,
        "prefill logits off by {d_ref} (scale {scale})"
    );
    assert!(d_ref > 1e-4, "the weights were not rounded (prefill = f32)");

    let opts = greedy_with_logits(&meta);
    let g_bf = bf.generate(&image, prompt, &opts).unwrap();
    let g_r = rounded.generate(&image, prompt, &opts).unwrap();
    assert_eq!(g_bf.token_ids, g_r.token_ids, "greedy tokens");
    let mut d_steps = 0f32;
    for (t, (a, b)) in g_bf.step_logits.iter().zip(&g_r.step_logits).enumerate() {
        let d = max_abs(a, b);
        d_steps = d_steps.max(d);
        assert!(d <= SAME_MATH_REL * max_value(b), "step {t}: off by {d}");
    }
    eprintln!(
        "{case} bf16: vision vs rounded {d_vis:.2e}; prefill vs rounded {d_same:.2e}, vs \
         transformers {d_ref:.2e} of scale {scale:.2} ({:.2} %); steps vs rounded {d_steps:.2e}; \
         {} tokens identical; weights {} -> {} bytes per step",
        100.0 * d_ref / scale,
        g_bf.token_ids.len(),
        lm(&f32m),
        lm(&bf)
    );
}

#[test]
fn bf16_tied_112x112() {
    check("tied_112x112");
}

#[test]
fn bf16_tied_224x168_partial_windows() {
    check("tied_224x168");
}

#[test]
fn bf16_untied_sharded_renamed_112x224() {
    check("untied_112x224");
}

/// A checkpoint that stores its matrices in bf16 (as Hugging Face ships Qwen2.5-VL):
/// `--weights bf16` computes from the mapped file's bytes (no copy; q/k/v, which are not side
/// by side in the file, are stacked into a copy) and `--weights int8` quantizes straight from
/// them (int4 too). Both give the same bits as the same values read from an f32 file. Then
/// `bevvlm quantize` (`save_quantized`) saves the int8 (int4) blocks, a later int8 (int4) load
/// maps every language-model matrix from that file, with the same bits again, and a changed
/// checkpoint makes the file stale (quantized at load again).
#[test]
fn a_bf16_checkpoint_is_used_in_place() {
    let case = "tied_112x112";
    let dir = fixtures().join("cases").join(case);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let image = image::open(dir.join("image.png")).unwrap().to_rgb8();
    let ckpt = fixtures().join(meta["checkpoint"].as_str().unwrap());
    let prompt = meta["prompt"].as_str().unwrap();
    let tmp = std::env::temp_dir().join(format!("bevvlm-inplace-{}", std::process::id()));
    let (as_bf16, as_f32) = (tmp.join("bf16"), tmp.join("f32"));
    copy_matrices(&ckpt, &as_bf16, DType::BF16);
    rounded_copy(&ckpt, &as_f32);
    let load = |d: &Path, w| Qwen25VL::load_with(d, DType::F32, &Device::Cpu, w).unwrap();
    let opts = greedy_with_logits(&meta);
    for w in [WeightFormat::Bf16, WeightFormat::Int8, WeightFormat::Int4] {
        let (mapped, read) = (load(&as_bf16, w), load(&as_f32, w));
        let (m, r) = (mapped.network(), read.network());
        assert_eq!(
            m.language_model.weight_bytes(),
            r.language_model.weight_bytes(),
            "{w:?}"
        );
        assert_eq!(
            r.mapped_weight_bytes(),
            0,
            "{w:?}: an f32 file is converted"
        );
        let (a, b) = (
            mapped.generate(&image, prompt, &opts).unwrap(),
            read.generate(&image, prompt, &opts).unwrap(),
        );
        assert_eq!(a.token_ids, b.token_ids, "{w:?}");
        if w == WeightFormat::Bf16 {
            let (inp, all) = (m.mapped_weight_bytes(), m.weight_bytes());
            assert!(inp > all / 2 && inp < all, "{inp} of {all} bytes in place");
            assert_eq!(a.step_logits, b.step_logits, "{w:?}: the same bits");
        } else {
            // The language model quantized from the map; the tower of a bf16 checkpoint held
            // in bf16 (in place), that of an f32 file dense: the same values, two f32 paths.
            assert_eq!(m.language_model.mapped_weight_bytes(), 0, "own int8 blocks");
            assert_eq!(m.mapped_weight_bytes(), m.visual.mapped_weight_bytes());
            assert!(m.visual.mapped_weight_bytes() > 0);
            assert!(m.visual.weight_bytes() < r.visual.weight_bytes());
            for (s, (x, y)) in a.step_logits.iter().zip(&b.step_logits).enumerate() {
                let d = max_abs(x, y);
                assert!(
                    d <= SAME_MATH_REL * max_value(y),
                    "{w:?} step {s}: off by {d}"
                );
            }
        }
        if w != WeightFormat::Bf16 {
            let (path, size, n) = Qwen25VL::save_quantized(&as_bf16, w).unwrap();
            assert!(path.exists() && size > 0 && n > 0, "{path:?} {size} {n}");
            assert_eq!(
                path.file_name().unwrap().to_str().unwrap(),
                format!("bevvlm-{}.safetensors", w.name())
            );
            let saved = load(&as_bf16, w);
            let lm = &saved.network().language_model;
            assert_eq!(
                lm.mapped_weight_bytes(),
                lm.weight_bytes(),
                "all from the file"
            );
            assert!(lm.weight_bytes() > 0);
            assert_eq!(saved.network().weight_bytes(), m.weight_bytes());
            let c = saved.generate(&image, prompt, &opts).unwrap();
            assert_eq!(c.token_ids, a.token_ids);
            assert_eq!(c.step_logits, a.step_logits, "saved blocks: the same bits");
            // A checkpoint file that changed (here: rewritten with other values and a new
            // tensor, so its header differs) makes the saved blocks stale.
            let f = std::fs::read_dir(&as_bf16)
                .unwrap()
                .map(|e| e.unwrap().path())
                .find(|p| {
                    let name = p.file_name().unwrap().to_str().unwrap();
                    name.ends_with(".safetensors") && !name.starts_with("bevvlm-")
                })
                .unwrap();
            let mut ts = candle_core::safetensors::load(&f, &Device::Cpu).unwrap();
            ts.insert(
                format!("extra_{}", w.name()),
                Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
            );
            candle_core::safetensors::save(&ts, &f).unwrap();
            let stale = load(&as_bf16, w);
            assert_eq!(stale.network().language_model.mapped_weight_bytes(), 0);
        }
    }
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn bf16_weights_need_cpu_and_f32_activations() {
    let ckpt = fixtures().join("tied");
    let e = Qwen25VL::load_with(&ckpt, DType::BF16, &Device::Cpu, WeightFormat::Bf16);
    let msg = format!(
        "{}",
        e.err()
            .expect("bf16 activations + bf16 weights must be refused")
    );
    assert!(
        msg.contains("weights") && msg.contains("--dtype f32"),
        "{msg}"
    );
}
