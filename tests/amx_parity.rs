//! The opt-in bf16 path (`--cpu-matmul bf16`: AMX tiles, else AVX512-BF16) against the Hugging
//! Face reference.
//!
//! Its own test binary because the switch is process-wide: the f32 parity tests
//! (`qwen_parity.rs`) must never see it on. Skipped (with a message) on CPUs with neither.
//! The bf16 path is not expected to meet the f32 tolerance of 1e-4: bf16 keeps 8 significant
//! bits, so the vision output and logits may move by about 1 % of their scale. The test pins
//! that bound, and checks that the path really ran (the numbers differ from f32).

use std::path::{Path, PathBuf};

use bevvlm::kernels::amx;
use bevvlm::runtime::Qwen25VL;
use bevvlm::runtime::testing::{DebugFlags, TestingHooks};
use candle_core::{DType, Device, Tensor};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen")
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2::<f32>().unwrap()
}

/// (max |a - b|, max |b|) over all elements.
fn diff_and_scale(a: &[Vec<f32>], b: &[Vec<f32>]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let mut d = 0f32;
    let mut s = 0f32;
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.len(), y.len());
        for (p, q) in x.iter().zip(y) {
            d = d.max((p - q).abs());
            s = s.max(q.abs());
        }
    }
    (d, s)
}

#[test]
fn amx_bf16_stays_within_bf16_rounding_of_transformers() {
    if !amx::available() {
        eprintln!("neither AMX nor AVX512-BF16 on this machine: skipped");
        return;
    }
    let case = fixtures().join("cases/tied_224x168");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(case.join("case.json")).unwrap()).unwrap();
    let refs = candle_core::safetensors::load(case.join("ref.safetensors"), &Device::Cpu).unwrap();
    let image = image::open(case.join("image.png")).unwrap().to_rgb8();
    let m = Qwen25VL::load(&fixtures().join("tied"), DType::F32, &Device::Cpu).unwrap();
    let prepared = m.prepare(&image, meta["prompt"].as_str().unwrap()).unwrap();
    let pos: Vec<usize> = refs["prefill_positions"]
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|p| p as usize)
        .collect();

    let run = || {
        let vis = rows(&m.encode_images(&[&prepared.image]).unwrap());
        let logits = m
            .debug_prefill_logits(&prepared, &pos, DebugFlags::default())
            .unwrap();
        (vis, logits)
    };
    let (vis32, logits32) = run();
    amx::set_enabled(true).unwrap();
    let (vis, logits) = run();
    amx::set_enabled(false).unwrap();

    let (dv, sv) = diff_and_scale(&vis, &rows(&refs["vision_output"]));
    let (dl, sl) = diff_and_scale(&logits, &rows(&refs["prefill_logits"]));
    let (dv32, _) = diff_and_scale(&vis32, &rows(&refs["vision_output"]));
    let (dl32, _) = diff_and_scale(&logits32, &rows(&refs["prefill_logits"]));
    eprintln!(
        "bf16 ({}) vs transformers f32: vision {dv:.2e} (scale {sv:.2}), prefill logits {dl:.2e} \
         (scale {sl:.2}); f32 path vision {dv32:.2e}, logits {dl32:.2e}",
        amx::backend().map_or("none", |b| b.name())
    );
    assert!(
        dv32 <= 1e-4 && dl32 <= 1e-4,
        "the f32 path must still match: {dv32} {dl32}"
    );
    assert!(
        dv > 1e-4,
        "the bf16 path did not run (vision identical to f32)"
    );
    assert!(dv <= 0.02 * sv, "vision off by {dv} (scale {sv})");
    assert!(dl <= 0.02 * sl, "prefill logits off by {dl} (scale {sl})");
}
