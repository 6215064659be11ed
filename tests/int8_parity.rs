//! `--weights int8` (Q8_0-like weights, int8 activations in decode) on the tiny checkpoints of
//! `tests/fixtures/qwen` against the `transformers` f32 references and the f32 path.
//!
//! What is checked, per fixture case:
//! - the vision output is the f32 path's exactly (the vision tower is not quantized);
//! - the prefill logits (the fixture's positions, the many-row path: int8 x int8 on AVX-512
//!   VNNI, else dequantized weights) and the first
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
//!
//! `--weights int4` (Q4_0-like) is checked the same way with its own bound [`INT4_REL`] (its
//! rounding error is ~16x int8's: a speed / memory option whose cost to a plan `bevvlm eval`
//! measures, not a parity one) and decode bytes under 17 % of f32's.

use bevvlm::runtime::testing::{DebugFlags, TestingHooks};
use bevvlm::runtime::{GenerateOptions, Qwen25VL, Sampling, WeightFormat};
use candle_core::{DType, Device};

/// Int8 logit error bound, relative to the largest |reference logit| of the compared rows.
const INT8_REL: f32 = 0.04;
/// Int4 logit error bound, relative to the largest |reference logit| of the compared rows:
/// int8's scaled by the ratio of the rounding steps (a block's range in 16 levels instead of
/// 255: ~16x). Measured on these tiny random models: int8 1.9-3.3 %, int4 26-40 % of the
/// largest logit (their 64-wide layers average little of the error out).
const INT4_REL: f32 = 16.0 * INT8_REL;

/// A quantized format under test: the format, its logit bound and its largest decode bytes
/// as a fraction of f32's.
#[derive(Clone, Copy)]
struct Format {
    weights: WeightFormat,
    rel: f32,
    bytes: f32,
}

const INT8: Format = Format {
    weights: WeightFormat::Int8,
    rel: INT8_REL,
    bytes: 0.3,
};
const INT4: Format = Format {
    weights: WeightFormat::Int4,
    rel: INT4_REL,
    bytes: 0.17,
};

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

fn check(case: &str, f: Format) {
    let name = f.weights.name();
    let dir = fixtures().join("cases").join(case);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let refs = candle_core::safetensors::load(dir.join("ref.safetensors"), &Device::Cpu).unwrap();
    let image = image::open(dir.join("image.png")).unwrap().to_rgb8();
    let ckpt = fixtures().join(meta["checkpoint"].as_str().unwrap());
    let prompt = meta["prompt"].as_str().unwrap();
    let f32m = Qwen25VL::load(&ckpt, DType::F32, &Device::Cpu).unwrap();
    let q8 = Qwen25VL::load_with(&ckpt, DType::F32, &Device::Cpu, f.weights).unwrap();
    let lm = |m: &Qwen25VL| m.network().language_model.decode_weight_bytes();
    assert_eq!(q8.network().language_model.weight_format(), f.weights);
    assert!(
        (lm(&q8) as f32) < lm(&f32m) as f32 * f.bytes,
        "{name} reads {} bytes per step, f32 {}",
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

    // Prefill logits (many rows: int8 x int8 on VNNI, else dequantized) against transformers.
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
        let bound = f.rel * max_value(l32);
        d_steps = d_steps.max(d);
        assert!(
            d <= bound,
            "step {t}: {name} logits off by {d} (bound {bound})"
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
        "{case} {name}: prefill logits {d_pre:.2e} of scale {scale:.2} ({:.2} %), first-step \
         logits vs f32 {d_first:.2e}, step logits (shared prefix) {d_steps:.2e}; tokens checked \
         {matched}, stopped at {stopped_at:?}; common prefix with transformers {same}/{}; \
         weights {} -> {} bytes per step",
        100.0 * d_pre / scale,
        ref_tokens.len(),
        lm(&f32m),
        lm(&q8)
    );
    assert!(
        d_pre <= f.rel * scale,
        "prefill logits off by {d_pre} (scale {scale})"
    );
    assert!(d_pre > 1e-4, "the {name} path did not run (prefill = f32)");
    assert!(d_first > 0.0, "the {name} decode path did not run");
    assert!(
        matched >= 1 || stopped_at.is_some_and(|(t, _)| t == 0),
        "no token compared"
    );
}

#[test]
fn int8_tied_112x112() {
    check("tied_112x112", INT8);
}

#[test]
fn int8_tied_224x168_partial_windows() {
    check("tied_224x168", INT8);
}

#[test]
fn int8_untied_sharded_renamed_112x224() {
    check("untied_112x224", INT8);
}

#[test]
fn int4_tied_112x112() {
    check("tied_112x112", INT4);
}

#[test]
fn int4_tied_224x168_partial_windows() {
    check("tied_224x168", INT4);
}

#[test]
fn int4_untied_sharded_renamed_112x224() {
    check("untied_112x224", INT4);
}

#[test]
fn int8_needs_cpu_and_f32() {
    let ckpt = fixtures().join("tied");
    for w in [WeightFormat::Int8, WeightFormat::Int4] {
        let e = Qwen25VL::load_with(&ckpt, DType::BF16, &Device::Cpu, w);
        assert!(e.is_err(), "bf16 + {} must be refused", w.name());
    }
}
