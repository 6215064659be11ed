//! `--weights int8` (Q8_0-like weights, int8 activations in decode) on the tiny checkpoints of
//! `tests/fixtures/qwen` against the `transformers` f32 references and the f32 path.
//!
//! What is checked, per fixture case:
//! - the vision output is the f32 path's exactly (the vision tower is not quantized);
//! - the prefill logits (the fixture's positions, many-row dequantize + gemm path) and the first
//!   generated step's logits are within [`INT8_REL`] of the largest reference |logit| from the
//!   transformers reference, and differ from it by more than the f32 tolerance (the int8 path
//!   really ran);
//! - greedy generation: at every step where the int8 and f32 runs still share the prefix, the
//!   int8 step logits are within [`INT8_REL`] of the f32 ones, and the int8 token equals the f32
//!   (= transformers) token while the f32 top-1 / top-2 margin exceeds twice the measured max
//!   |int8 - f32| logit difference of that step (then no rounding can flip it); comparison stops
//!   at the first step whose margin is below that (a near-tie). The tiny random models have
//!   small margins (~0.1 of logits ~3): all 20 tokens of `tied_224x168` are compared, none of
//!   the other two cases (their first margin is already too small); the count is printed, and
//!   the f32 path's tokens are checked against transformers in full;
//! - the decode weight bytes of int8 are under 30 % of f32's.

use bevvlm::runtime::testing::{DebugFlags, TestingHooks};
use bevvlm::runtime::{GenerateOptions, Qwen25VL, Sampling, WeightFormat};
use candle_core::{DType, Device};

/// Int8 logit error bound, relative to the largest |reference logit| of the compared rows.
const INT8_REL: f32 = 0.04;

#[path = "common/numerics.rs"]
mod numerics;
use numerics::{fixtures, max_abs, max_value};

/// (index of the largest, largest - second largest).
fn top2(l: &[f32]) -> (usize, f32) {
    let mut best = (0, f32::NEG_INFINITY);
    let mut second = f32::NEG_INFINITY;
    for (i, &v) in l.iter().enumerate() {
        if v > best.1 {
            second = best.1;
            best = (i, v);
        } else if v > second {
            second = v;
        }
    }
    (best.0, best.1 - second)
}

fn check(case: &str) {
    let dir = fixtures().join("cases").join(case);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let refs = candle_core::safetensors::load(dir.join("ref.safetensors"), &Device::Cpu).unwrap();
    let image = image::open(dir.join("image.png")).unwrap().to_rgb8();
    let ckpt = fixtures().join(meta["checkpoint"].as_str().unwrap());
    let prompt = meta["prompt"].as_str().unwrap();
    let f32m = Qwen25VL::load(&ckpt, DType::F32, &Device::Cpu).unwrap();
    let q8 = Qwen25VL::load_with(&ckpt, DType::F32, &Device::Cpu, WeightFormat::Int8).unwrap();
    let lm = |m: &Qwen25VL| m.network().language_model.decode_weight_bytes();
    assert_eq!(
        q8.network().language_model.weight_format(),
        WeightFormat::Int8
    );
    assert!(
        lm(&q8) * 10 < lm(&f32m) * 3,
        "int8 reads {} bytes per step, f32 {}",
        lm(&q8),
        lm(&f32m)
    );

    // The vision tower is untouched.
    let prepared = q8.prepare(&image, prompt).unwrap();
    let vis = |m: &Qwen25VL| {
        m.encode_images(&[&prepared.image])
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(vis(&q8), vis(&f32m), "vision output");

    // Prefill logits (many rows: dequantized bands + gemm) against transformers.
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
    let got: Vec<f32> = q8
        .debug_prefill_logits(&prepared, &pos, DebugFlags::default())
        .unwrap()
        .concat();
    let scale = max_value(&want);
    let d_pre = max_abs(&got, &want);

    // Greedy generation, int8 and f32, with every step's logits.
    let n_new = meta["max_new_tokens"].as_u64().unwrap() as usize;
    let opts = GenerateOptions {
        max_new_tokens: n_new,
        sampling: Sampling::Greedy,
        stop_tokens: Some(vec![]),
        return_step_logits: true,
        ..Default::default()
    };
    let g8 = q8.generate(&image, prompt, &opts).unwrap();
    let g32 = f32m.generate(&image, prompt, &opts).unwrap();
    let ref_tokens: Vec<u32> = refs["greedy_tokens"]
        .flatten_all()
        .unwrap()
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|t| t as u32)
        .collect();
    assert_eq!(
        g32.token_ids, ref_tokens,
        "the f32 path matches transformers"
    );
    let d_first = max_abs(&g8.first_logits, &g32.first_logits);
    let mut matched = 0;
    let mut d_steps = 0f32;
    let mut stopped_at = None;
    for (t, (l8, l32)) in g8.step_logits.iter().zip(&g32.step_logits).enumerate() {
        let d = max_abs(l8, l32);
        let bound = INT8_REL * max_value(l32);
        d_steps = d_steps.max(d);
        assert!(
            d <= bound,
            "step {t}: int8 logits off by {d} (bound {bound})"
        );
        let (best, margin) = top2(l32);
        assert_eq!(best as u32, g32.token_ids[t]);
        if margin <= 2.0 * d {
            stopped_at = Some((t, margin));
            break;
        }
        assert_eq!(
            g8.token_ids[t], g32.token_ids[t],
            "step {t} (margin {margin})"
        );
        matched += 1;
    }
    let same = g8
        .token_ids
        .iter()
        .zip(&ref_tokens)
        .take_while(|(a, b)| a == b)
        .count();
    eprintln!(
        "{case} int8: prefill logits {d_pre:.2e} of scale {scale:.2} ({:.2} %), first-step \
         logits vs f32 {d_first:.2e}, step logits (shared prefix) {d_steps:.2e}; tokens checked \
         {matched}, stopped at {stopped_at:?}; common prefix with transformers {same}/{}; \
         weights {} -> {} bytes per step",
        100.0 * d_pre / scale,
        ref_tokens.len(),
        lm(&f32m),
        lm(&q8)
    );
    assert!(
        d_pre <= INT8_REL * scale,
        "prefill logits off by {d_pre} (scale {scale})"
    );
    assert!(d_pre > 1e-4, "the int8 path did not run (prefill = f32)");
    assert!(d_first > 0.0, "the int8 decode path did not run");
    assert!(
        matched >= 1 || stopped_at.is_some_and(|(t, _)| t == 0),
        "no token compared"
    );
}

#[test]
fn int8_tied_112x112() {
    check("tied_112x112");
}

#[test]
fn int8_tied_224x168_partial_windows() {
    check("tied_224x168");
}

#[test]
fn int8_untied_sharded_renamed_112x224() {
    check("untied_112x224");
}

#[test]
fn int8_needs_cpu_and_f32() {
    let ckpt = fixtures().join("tied");
    let e = Qwen25VL::load_with(&ckpt, DType::BF16, &Device::Cpu, WeightFormat::Int8);
    assert!(e.is_err(), "bf16 + int8 must be refused");
}
