//! Parity of the candle Qwen2.5-VL with Hugging Face transformers 4.57.6 (float32, eager), on
//! the tiny random checkpoints of `tests/fixtures/qwen` (made by tools/qwen/make_fixtures.py).
//!
//! Tolerances: pixel values 1e-5, vision output and logits 1e-4 (max abs diff); token ids and
//! 3-D position ids exact. Deliberate mistakes (1-D positions, tanh GELU) must exceed them.
//!
//! The model runs on `BEVVLM_TEST_DEVICE` (default `cpu`; `cuda` with the `cuda` feature) in
//! `BEVVLM_TEST_DTYPE` (default `f32`), as tools/gpu/check.sh runs it. In bf16 the `parity_*`
//! cases check the vision output and the prefill / first logits against the f32 references
//! within [`BF16_REL`] of the largest reference magnitude, and report (not assert) how many
//! greedy tokens match: bf16 rounding may flip a near-tie, after which the sequences differ.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use bevvlm::model::Config;
use bevvlm::runtime::testing::{DebugFlags, TestingHooks};
use bevvlm::runtime::{GenerateOptions, LogitsProcessor, Qwen25VL, Sampling};
use candle_core::{DType, Device, Tensor};

const PIXEL_TOL: f32 = 1e-5;
const TOL: f32 = 1e-4;
/// bf16 bound, relative to the largest |reference value| of the compared tensor.
const BF16_REL: f32 = 0.05;

/// The device of the model under test (`BEVVLM_TEST_DEVICE`, default cpu).
fn device() -> Device {
    let name = std::env::var("BEVVLM_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    bevvlm::runtime::parse_device(&name).expect("BEVVLM_TEST_DEVICE")
}

/// The dtype of the model under test (`BEVVLM_TEST_DTYPE`, default f32).
fn dtype() -> DType {
    let name = std::env::var("BEVVLM_TEST_DTYPE").unwrap_or_else(|_| "f32".into());
    bevvlm::runtime::parse_dtype(&name).expect("BEVVLM_TEST_DTYPE")
}

fn max_abs_value(rows: &[Vec<f32>]) -> f32 {
    rows.iter().flatten().fold(0f32, |a, &b| a.max(b.abs()))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen")
}

fn model(name: &str) -> &'static Qwen25VL {
    static TIED: OnceLock<Qwen25VL> = OnceLock::new();
    static UNTIED: OnceLock<Qwen25VL> = OnceLock::new();
    let cell = match name {
        "tied" => &TIED,
        "untied" => &UNTIED,
        other => panic!("no checkpoint {other}"),
    };
    cell.get_or_init(|| Qwen25VL::load(&fixtures().join(name), dtype(), &device()).expect("load"))
}

struct Case {
    meta: serde_json::Value,
    refs: HashMap<String, Tensor>,
    image: image::RgbImage,
}

fn case(name: &str) -> Case {
    let dir = fixtures().join("cases").join(name);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let refs = candle_core::safetensors::load(dir.join("ref.safetensors"), &Device::Cpu).unwrap();
    let image = image::open(dir.join("image.png")).unwrap().to_rgb8();
    Case { meta, refs, image }
}

impl Case {
    fn t(&self, k: &str) -> &Tensor {
        self.refs
            .get(k)
            .unwrap_or_else(|| panic!("ref tensor {k} missing"))
    }
    fn i64s(&self, k: &str) -> Vec<i64> {
        self.t(k).flatten_all().unwrap().to_vec1::<i64>().unwrap()
    }
    fn usizes(&self, k: &str) -> Vec<usize> {
        self.i64s(k).into_iter().map(|x| x as usize).collect()
    }
    fn f32_rows(&self, k: &str) -> Vec<Vec<f32>> {
        self.t(k).to_vec2::<f32>().unwrap()
    }
    fn prompt(&self) -> &str {
        self.meta["prompt"].as_str().unwrap()
    }
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn max_abs_rows(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| max_abs(x, y))
        .fold(0.0, f32::max)
}

fn check_case(name: &str) {
    let c = case(name);
    let m = model(c.meta["checkpoint"].as_str().unwrap());

    // Template, tokens, grid.
    let prepared = m.prepare(&c.image, c.prompt()).unwrap();
    assert_eq!(
        prepared.text,
        c.meta["rendered_prompt"].as_str().unwrap(),
        "rendered chat template"
    );
    let ref_ids: Vec<u32> = c.i64s("input_ids").into_iter().map(|x| x as u32).collect();
    assert_eq!(prepared.input_ids, ref_ids, "prompt token ids");
    assert_eq!(
        prepared.image.grid_thw.to_vec(),
        c.usizes("image_grid_thw"),
        "image_grid_thw"
    );

    // Pixel values: the stored rows exactly, and checksums over the whole array.
    let pd = prepared.image.patch_dim;
    let rows = c.usizes("pixel_rows");
    let ref_px = c.f32_rows("pixel_values");
    let mine: Vec<Vec<f32>> = rows
        .iter()
        .map(|&r| prepared.image.pixel_values[r * pd..(r + 1) * pd].to_vec())
        .collect();
    let px_diff = max_abs_rows(&mine, &ref_px);
    let sums = c.t("pixel_sum").to_vec1::<f64>().unwrap();
    let pv = &prepared.image.pixel_values;
    let s0: f64 = pv.iter().map(|&v| v as f64).sum();
    let s1: f64 = pv.iter().map(|&v| (v as f64).abs()).sum();
    let s2: f64 = pv
        .iter()
        .enumerate()
        .map(|(i, &v)| v as f64 * ((i % 1009) as f64 + 1.0))
        .sum();
    let n = pv.len() as f64;
    let sum_diff = [
        (s0 - sums[0]).abs(),
        (s1 - sums[1]).abs(),
        (s2 - sums[2]).abs() / 1009.0,
    ];

    // Vision tower.
    let vis = m
        .encode_images(&[&prepared.image])
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let vis_diff = max_abs_rows(&vis, &c.f32_rows("vision_output"));

    // 3-D positions.
    let ri = m
        .rope_index(&prepared.input_ids, &[prepared.image.grid_thw])
        .unwrap();
    let ref_pos = c.t("position_ids").to_vec2::<i64>().unwrap();
    for (axis, want) in ref_pos.iter().enumerate() {
        assert_eq!(&ri.positions[axis], want, "position ids, axis {axis}");
    }
    assert_eq!(ri.delta, c.i64s("rope_delta")[0], "rope delta");

    // Prefill logits.
    let pos = c.usizes("prefill_positions");
    let logits = m
        .debug_prefill_logits(&prepared, &pos, DebugFlags::default())
        .unwrap();
    let logit_diff = max_abs_rows(&logits, &c.f32_rows("prefill_logits"));

    // Greedy generation (transformers ran with eos_token_id=None).
    let n_new = c.meta["max_new_tokens"].as_u64().unwrap() as usize;
    let opts = GenerateOptions {
        max_new_tokens: n_new,
        sampling: Sampling::Greedy,
        stop_tokens: Some(vec![]),
        return_step_logits: true,
        ..Default::default()
    };
    let g = m.generate(&c.image, c.prompt(), &opts).unwrap();
    let ref_tokens: Vec<u32> = c
        .i64s("greedy_tokens")
        .into_iter()
        .map(|x| x as u32)
        .collect();
    assert_eq!(g.prompt_token_ids, ref_ids);
    let steps = c.usizes("step_indices");
    let mine_steps: Vec<Vec<f32>> = steps.iter().map(|&s| g.step_logits[s].clone()).collect();
    let step_diff = max_abs_rows(&mine_steps, &c.f32_rows("step_logits"));
    let first_diff = max_abs(&g.first_logits, logits.last().unwrap());
    let decoded = m.tokenizer().decode(&g.token_ids, false).unwrap();

    eprintln!(
        "{name}: pixels {px_diff:.2e} (checksums {:.1e} {:.1e} {:.1e} over {n} values), vision {vis_diff:.2e}, \
         prefill logits {logit_diff:.2e}, decode logits {step_diff:.2e}, tokens {}/{}",
        sum_diff[0],
        sum_diff[1],
        sum_diff[2],
        g.token_ids
            .iter()
            .zip(&ref_tokens)
            .filter(|(a, b)| a == b)
            .count(),
        ref_tokens.len()
    );
    assert!(px_diff <= PIXEL_TOL, "pixel values differ by {px_diff}");
    for d in sum_diff {
        assert!(d <= 1e-3, "pixel checksum differs by {d}");
    }
    if m.dtype() != DType::F32 {
        let rel = |d: f32, scale: f32| d / scale.max(f32::MIN_POSITIVE);
        let vis_rel = rel(vis_diff, max_abs_value(&c.f32_rows("vision_output")));
        let logit_rel = rel(logit_diff, max_abs_value(&c.f32_rows("prefill_logits")));
        eprintln!(
            "{name} {:?}: vision {vis_rel:.2e}, prefill logits {logit_rel:.2e} of the largest \
             reference value (bound {BF16_REL:.0e})",
            m.dtype()
        );
        assert!(
            vis_rel <= BF16_REL,
            "vision output differs by {vis_rel} (relative)"
        );
        assert!(
            logit_rel <= BF16_REL,
            "prefill logits differ by {logit_rel} (relative)"
        );
        assert!(first_diff <= BF16_REL * max_abs_value(&c.f32_rows("prefill_logits")));
        return;
    }
    assert!(vis_diff <= TOL, "vision output differs by {vis_diff}");
    assert!(logit_diff <= TOL, "prefill logits differ by {logit_diff}");
    assert!(
        first_diff <= TOL,
        "first_logits differ from the prefill's last row by {first_diff}"
    );
    assert_eq!(g.token_ids, ref_tokens, "greedy tokens");
    assert!(step_diff <= TOL, "decode-step logits differ by {step_diff}");
    assert_eq!(
        decoded,
        c.meta["generated_text"].as_str().unwrap(),
        "decoded text"
    );
}

#[test]
fn parity_tied_112x112() {
    check_case("tied_112x112");
}

#[test]
fn parity_tied_224x168_partial_windows() {
    check_case("tied_224x168");
}

#[test]
fn parity_untied_sharded_renamed_112x224() {
    check_case("untied_112x224");
}

#[test]
fn loader_handles_both_naming_schemes() {
    let t = model("tied");
    assert!(t.is_tied());
    let p = t.tensor_prefixes();
    assert_eq!(
        (p.text.as_str(), p.vision.as_str(), p.lm_head.as_deref()),
        ("model", "visual", None)
    );
    assert_eq!(
        t.template_source(),
        bevvlm::runtime::loader::TemplateSource::ChatTemplateJinja
    );
    let u = model("untied");
    assert!(!u.is_tied());
    let p = u.tensor_prefixes();
    assert_eq!(
        (p.text.as_str(), p.vision.as_str(), p.lm_head.as_deref()),
        ("model.language_model", "model.visual", Some("lm_head"))
    );
    assert_eq!(
        u.template_source(),
        bevvlm::runtime::loader::TemplateSource::ChatTemplateJson
    );
    assert_eq!(u.stop_tokens(), &[992, 990]);
}

#[test]
fn config_layouts_parse_the_same() {
    let dir = fixtures().join("configs");
    let a = Config::from_file(&dir.join("layout_a_flat_mrope.json")).unwrap();
    let b = Config::from_file(&dir.join("layout_b_text_config.json")).unwrap();
    let c = Config::from_file(&dir.join("layout_c_v5.json")).unwrap();
    assert_eq!(a, b, "layout a vs b");
    assert_eq!(a.text, c.text, "layout a vs c (text)");
    assert_eq!(a.vision, c.vision, "layout a vs c (vision)");
    assert_eq!(a.image_token_id, c.image_token_id);
    let t = &a.text;
    assert_eq!(
        (
            t.hidden_size,
            t.num_hidden_layers,
            t.num_attention_heads,
            t.num_key_value_heads
        ),
        (2048, 36, 16, 2)
    );
    assert_eq!(
        (t.head_dim, t.vocab_size, t.intermediate_size),
        (128, 151936, 11008)
    );
    assert_eq!(t.mrope_section, [16, 24, 24]);
    assert_eq!(t.rope_theta, 1e6);
    assert_eq!(t.rms_norm_eps, 1e-6);
    assert!(t.tie_word_embeddings);
    let v = &a.vision;
    assert_eq!(
        (
            v.depth,
            v.hidden_size,
            v.num_heads,
            v.intermediate_size,
            v.out_hidden_size
        ),
        (32, 1280, 16, 3420, 2048)
    );
    assert_eq!(v.fullatt_block_indexes, vec![7, 15, 23, 31]);
    assert_eq!(
        (
            a.image_token_id,
            a.vision_start_token_id,
            a.vision_end_token_id
        ),
        (151655, 151652, 151653)
    );
    // The fixture checkpoints themselves: tied is layout b (4.57 save), untied is layout a.
    let tied = Config::from_file(&fixtures().join("tied/config.json")).unwrap();
    assert!(tied.text.tie_word_embeddings);
    assert_eq!(tied.text.mrope_section, [2, 3, 3]);
    let untied = Config::from_file(&fixtures().join("untied/config.json")).unwrap();
    assert!(!untied.text.tie_word_embeddings);
    assert_eq!(tied.vision, untied.vision);
}

#[test]
fn deliberate_mistakes_exceed_the_tolerance() {
    let c = case("tied_224x168");
    let m = model("tied");
    let prepared = m.prepare(&c.image, c.prompt()).unwrap();
    let pos = c.usizes("prefill_positions");
    let reference = c.f32_rows("prefill_logits");
    let good = max_abs_rows(
        &m.debug_prefill_logits(&prepared, &pos, DebugFlags::default())
            .unwrap(),
        &reference,
    );
    let one_d = DebugFlags {
        one_d_positions: true,
        ..Default::default()
    };
    let bad_pos = max_abs_rows(
        &m.debug_prefill_logits(&prepared, &pos, one_d).unwrap(),
        &reference,
    );
    let tanh = DebugFlags {
        tanh_gelu: true,
        ..Default::default()
    };
    let bad_gelu_logits = max_abs_rows(
        &m.debug_prefill_logits(&prepared, &pos, tanh).unwrap(),
        &reference,
    );
    let bad_gelu_vision = max_abs_rows(
        &m.debug_vision(&prepared, tanh)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap(),
        &c.f32_rows("vision_output"),
    );
    eprintln!(
        "correct {good:.2e}; 1-D positions {bad_pos:.2e}; tanh GELU: logits {bad_gelu_logits:.2e}, vision {bad_gelu_vision:.2e}"
    );
    assert!(good <= TOL);
    assert!(
        bad_pos > 1e-3,
        "1-D positions moved logits by only {bad_pos}"
    );
    assert!(
        bad_gelu_vision > TOL,
        "tanh GELU moved the vision output by only {bad_gelu_vision}"
    );
    assert!(
        bad_gelu_logits > TOL,
        "tanh GELU moved logits by only {bad_gelu_logits}"
    );
}

#[test]
fn seeded_sampling_is_reproducible_and_logits_hook_applies() {
    let c = case("tied_112x112");
    let m = model("tied");
    let opts = GenerateOptions {
        max_new_tokens: 8,
        sampling: Sampling::Sample {
            temperature: 0.8,
            top_p: 0.9,
            seed: 42,
        },
        stop_tokens: Some(vec![]),
        return_step_logits: false,
        ..Default::default()
    };
    let a = m.generate(&c.image, c.prompt(), &opts).unwrap();
    let b = m.generate(&c.image, c.prompt(), &opts).unwrap();
    assert_eq!(a.token_ids, b.token_ids);
    assert_eq!(a.token_ids.len(), 8);
    // A hook that only allows digits' token ids (here: whatever "7" encodes to).
    let seven = m.tokenizer().token_to_id("7").unwrap();
    let mut only_seven = |_: &[u32], logits: &mut [f32]| {
        for (i, l) in logits.iter_mut().enumerate() {
            if i as u32 != seven {
                *l = f32::NEG_INFINITY;
            }
        }
    };
    let g = m
        .generate_with(
            &c.image,
            c.prompt(),
            &GenerateOptions::greedy(5),
            Some(&mut only_seven),
        )
        .unwrap();
    assert_eq!(g.token_ids, vec![seven; 5]);
    assert_eq!(g.text, "77777");
    // Stop tokens end generation and are kept in token_ids only.
    let stop = GenerateOptions {
        stop_tokens: Some(vec![seven]),
        ..GenerateOptions::greedy(5)
    };
    let g = m
        .generate_with(&c.image, c.prompt(), &stop, Some(&mut only_seven))
        .unwrap();
    assert_eq!(g.token_ids, vec![seven]);
    assert!(g.stopped);
}

/// Sizes that are not multiples of 28: smart_resize + PIL-exact bicubic resampling.
#[test]
fn pixel_parity_after_resize() {
    let m = model("tied");
    for name in ["resize_130x100", "resize_700x90", "resize_1100x1000"] {
        let c = case(name);
        let p = m.image_processor().preprocess(&c.image).unwrap();
        assert_eq!(
            p.grid_thw.to_vec(),
            c.usizes("image_grid_thw"),
            "{name}: grid"
        );
        let pd = p.patch_dim;
        let rows = c.usizes("pixel_rows");
        let mine: Vec<Vec<f32>> = rows
            .iter()
            .map(|&r| p.pixel_values[r * pd..(r + 1) * pd].to_vec())
            .collect();
        let diff = max_abs_rows(&mine, &c.f32_rows("pixel_values"));
        let sums = c.t("pixel_sum").to_vec1::<f64>().unwrap();
        let pv = &p.pixel_values;
        let s0: f64 = pv.iter().map(|&v| v as f64).sum();
        let s1: f64 = pv.iter().map(|&v| (v as f64).abs()).sum();
        let s2: f64 = pv
            .iter()
            .enumerate()
            .map(|(i, &v)| v as f64 * ((i % 1009) as f64 + 1.0))
            .sum();
        let sd = [
            (s0 - sums[0]).abs(),
            (s1 - sums[1]).abs(),
            (s2 - sums[2]).abs() / 1009.0,
        ];
        eprintln!(
            "{name}: grid {:?}, pixels {diff:.2e}, checksums {:.1e} {:.1e} {:.1e}",
            p.grid_thw, sd[0], sd[1], sd[2]
        );
        assert!(diff <= PIXEL_TOL, "{name}: pixel values differ by {diff}");
        for d in sd {
            // f64 sums of up to 15M values in another order: allow rounding relative to the size.
            let tol = 1e-3 * (1.0 + sums[1] / 1e6);
            assert!(
                d <= tol,
                "{name}: pixel checksum differs by {d} (tolerance {tol})"
            );
        }
    }
}

#[test]
fn cli_json_has_the_documented_fields() {
    let c = case("tied_112x112");
    let m = model("tied");
    let g = m
        .generate(&c.image, c.prompt(), &GenerateOptions::greedy(3))
        .unwrap();
    let v = bevvlm::runtime::cli::generation_json(&g);
    for k in [
        "token_ids",
        "text",
        "prompt_token_ids",
        "first_logits",
        "timings",
    ] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    assert_eq!(
        v["prompt_token_ids"].as_array().unwrap().len(),
        c.meta["seq_len"].as_u64().unwrap() as usize
    );
    assert_eq!(v["first_logits"].as_array().unwrap().len(), 1024);
}

/// bf16 / f16 weights load and run; logits stay close to the f32 reference (loose bound: the
/// tiny model's activations are large, and bf16 keeps 8 bits of mantissa).
#[test]
fn half_precision_runs_close_to_f32() {
    let c = case("tied_112x112");
    let reference = c.f32_rows("step_logits");
    for dtype in [DType::BF16, DType::F16] {
        let m = Qwen25VL::load(&fixtures().join("tied"), dtype, &device()).unwrap();
        let g = m
            .generate(
                &c.image,
                c.prompt(),
                &GenerateOptions {
                    stop_tokens: Some(vec![]),
                    ..GenerateOptions::greedy(2)
                },
            )
            .unwrap();
        let d = max_abs(&g.first_logits, &reference[0]);
        let scale = reference[0].iter().fold(0f32, |a, &b| a.max(b.abs()));
        eprintln!("{dtype:?}: first logits max abs diff {d:.3e} (max |logit| {scale:.2})");
        assert!(d < 0.1 * scale, "{dtype:?}: {d}");
        assert_eq!(g.token_ids.len(), 2);
    }
}

/// Forces one token at every third step (the model chooses freely at the others), like the
/// waypoint grammar forcing punctuation.
struct EveryThird(u32);

impl LogitsProcessor for EveryThird {
    fn process(&mut self, generated: &[u32], logits: &mut [f32]) {
        if generated.len() % 3 == 2 {
            for (i, l) in logits.iter_mut().enumerate() {
                if i as u32 != self.0 {
                    *l = f32::NEG_INFINITY;
                }
            }
        }
    }

    fn allowed(&mut self, generated: &[u32]) -> Option<bevvlm::runtime::Allowed<'_>> {
        Some(if generated.len() % 3 == 2 {
            bevvlm::runtime::Allowed::Only(std::slice::from_ref(&self.0))
        } else {
            bevvlm::runtime::Allowed::Any
        })
    }
}

#[test]
fn jump_forward_gives_the_same_tokens_in_fewer_decoder_steps() {
    let c = case("tied_112x112");
    let m = model("tied");
    let forced = m.tokenizer().token_to_id("7").unwrap();
    let run = |jump_forward: bool| {
        let opts = GenerateOptions {
            max_new_tokens: 12,
            stop_tokens: Some(vec![]),
            jump_forward,
            ..Default::default()
        };
        let mut p = EveryThird(forced);
        m.generate_with(&c.image, c.prompt(), &opts, Some(&mut p))
            .unwrap()
    };
    let (plain, jumped) = (run(false), run(true));
    assert_eq!(plain.token_ids, jumped.token_ids);
    assert_eq!(plain.token_ids.len(), 12);
    for k in [2usize, 5, 8, 11] {
        assert_eq!(plain.token_ids[k], forced, "step {k}");
    }
    assert_eq!((plain.decode_steps, plain.forced_tokens), (11, 0));
    // The forced tokens ride along with the token before them: 4 fewer forwards (the last
    // forced token ends generation and needs none).
    assert_eq!(jumped.forced_tokens, 4);
    assert_eq!(jumped.decode_steps, 7);
}
