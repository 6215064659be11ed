//! Batched generation (`bevvlm::runtime::Qwen25VL::generate_prepared_batch`) against one-by-one generation on the
//! tiny tied checkpoint: identical tokens, first-step logits within 1e-4 (max abs diff), with
//! prompts of different lengths, per-sequence logits processors and sequences that stop early.

use std::path::Path;

use bevvlm::runtime::{GenerateOptions, Generation, LogitsProcessor, PreparedPrompt, Qwen25VL};
use candle_core::{DType, Device};

const TOL: f32 = 1e-4;

/// `BEVVLM_TEST_DEVICE` (default cpu), as tools/gpu/check.sh runs these tests; always f32.
fn device() -> Device {
    let name = std::env::var("BEVVLM_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    bevvlm::runtime::parse_device(&name).expect("BEVVLM_TEST_DEVICE")
}

fn model() -> Qwen25VL {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied");
    Qwen25VL::load(&dir, DType::F32, &device()).expect("load")
}

fn image(seed: u32) -> image::RgbImage {
    image::RgbImage::from_fn(112, 112, |x, y| {
        let v = x
            .wrapping_mul(31 + seed)
            .wrapping_add(y.wrapping_mul(17 + 3 * seed))
            .wrapping_add(seed * 101);
        image::Rgb([
            (v % 256) as u8,
            ((v / 3) % 256) as u8,
            ((v * 7) % 256) as u8,
        ])
    })
}

/// Forces `stop` after `after` tokens and bans `ban` (so sequences differ in length / content).
struct Proc {
    after: Option<usize>,
    stop: u32,
    ban: u32,
}

impl LogitsProcessor for Proc {
    fn process(&mut self, generated: &[u32], logits: &mut [f32]) {
        logits[self.ban as usize] = f32::NEG_INFINITY;
        if self.after == Some(generated.len()) {
            logits.iter_mut().for_each(|l| *l = f32::NEG_INFINITY);
            logits[self.stop as usize] = 0.0;
        }
    }
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn check(alone: &Generation, batched: &Generation, what: &str) {
    assert_eq!(alone.token_ids, batched.token_ids, "{what}: tokens differ");
    assert_eq!(alone.stopped, batched.stopped, "{what}: stopped differs");
    let d = max_abs(&alone.first_logits, &batched.first_logits);
    assert!(d <= TOL, "{what}: first logits differ by {d}");
    assert_eq!(alone.step_logits.len(), batched.step_logits.len());
    for (i, (a, b)) in alone
        .step_logits
        .iter()
        .zip(&batched.step_logits)
        .enumerate()
    {
        let d = max_abs(a, b);
        assert!(d <= 1e-3, "{what}: step {i} logits differ by {d}");
    }
}

#[test]
fn batch_matches_one_by_one() {
    let m = model();
    let prompts = [
        "Plan.",
        "Describe the map and plan six waypoints for the ego vehicle, please.",
        "Where next?",
    ];
    let prepared: Vec<PreparedPrompt> = prompts
        .iter()
        .enumerate()
        .map(|(i, p)| m.prepare(&image(i as u32), p).unwrap())
        .collect();
    let lens: Vec<usize> = prepared.iter().map(|p| p.input_ids.len()).collect();
    assert!(
        lens[0] != lens[1],
        "prompts should differ in length: {lens:?}"
    );
    let stop = m.stop_tokens()[0];
    let afters = [Some(2), None, Some(5)];
    let mut opts = GenerateOptions::greedy(12);
    opts.return_step_logits = true;
    let mk = |i: usize| Proc {
        after: afters[i],
        stop,
        ban: 100 + i as u32,
    };

    let alone: Vec<Generation> = (0..3)
        .map(|i| {
            let mut p = mk(i);
            m.generate_prepared(&prepared[i], &opts, Some(&mut p))
                .unwrap()
        })
        .collect();
    assert_eq!(alone[0].token_ids.len(), 3);
    assert!(alone[0].stopped);

    // All three, in two orders, and a pair.
    for order in [vec![0usize, 1, 2], vec![2, 1, 0], vec![1, 0]] {
        let mut procs: Vec<Proc> = order.iter().map(|&i| mk(i)).collect();
        let refs: Vec<&PreparedPrompt> = order.iter().map(|&i| &prepared[i]).collect();
        let ps: Vec<Option<&mut dyn LogitsProcessor>> = procs
            .iter_mut()
            .map(|p| Some(p as &mut dyn LogitsProcessor))
            .collect();
        let out = m.generate_prepared_batch(&refs, &opts, ps).unwrap();
        assert_eq!(out.len(), order.len());
        for (k, &i) in order.iter().enumerate() {
            check(&alone[i], &out[k], &format!("order {order:?} item {i}"));
            assert_eq!(out[k].prompt_token_ids, prepared[i].input_ids);
        }
    }

    // Without processors, batch of one equals alone.
    let plain = GenerateOptions::greedy(6);
    let a = m.generate_prepared(&prepared[1], &plain, None).unwrap();
    let b = m
        .generate_prepared_batch(&[&prepared[1]], &plain, Vec::new())
        .unwrap();
    check(&a, &b[0], "batch of one");
}

/// Continuous batching: sequences join a running batch at different steps and leave as they
/// finish; each produces exactly the tokens it produces alone, first and step logits within
/// 1e-3. Joins prefill at once (one padded prefill) or chunked (5 prompt tokens per step
/// beside the decoding sequences, so prompts arrive over many steps).
#[test]
fn sequences_joining_and_leaving_a_running_batch_match_alone() {
    use bevvlm::runtime::{Joining, RunningBatch};
    let m = model();
    let prompts = [
        "Describe the map and plan six waypoints for the ego vehicle, please.",
        "Plan.",
        "Where next?",
        "Plan six waypoints.",
    ];
    let prepared: Vec<PreparedPrompt> = prompts
        .iter()
        .enumerate()
        .map(|(i, p)| m.prepare(&image(i as u32), p).unwrap())
        .collect();
    let stop = m.stop_tokens()[0];
    let afters = [None, Some(3), Some(9), Some(1)];
    let mut opts = GenerateOptions::greedy(14);
    opts.return_step_logits = true;
    let mk = |i: usize| Proc {
        after: afters[i],
        stop,
        ban: 100 + i as u32,
    };
    let alone: Vec<Generation> = (0..4)
        .map(|i| {
            let mut p = mk(i);
            m.generate_prepared(&prepared[i], &opts, Some(&mut p))
                .unwrap()
        })
        .collect();

    // Join schedules: (step at which it joins, which prompts); a longer prompt joining a
    // batch of shorter ones pads the running rows, a shorter one is padded itself.
    let schedules: [&[(usize, &[usize])]; 3] = [
        &[(0, &[1]), (2, &[0]), (4, &[2, 3])],
        &[(0, &[0, 2]), (1, &[1]), (6, &[3])],
        &[(0, &[3]), (3, &[0]), (3, &[1]), (12, &[2])],
    ];
    for (schedule, chunk) in schedules.iter().flat_map(|s| [0usize, 5].map(|c| (*s, c))) {
        let opts = GenerateOptions {
            prefill_chunk: chunk,
            ..opts.clone()
        };
        let mut batch = RunningBatch::new(&m, opts);
        let mut spread = false;
        let mut out: Vec<Option<Generation>> = vec![None; 4];
        let mut step = 0;
        let mut pending = schedule.to_vec();
        while !pending.is_empty() || !batch.is_empty() {
            while let Some(&(at, ids)) = pending.first()
                && (at <= step || batch.is_empty())
            {
                pending.remove(0);
                let joining = ids
                    .iter()
                    .map(|&i| Joining {
                        tag: i,
                        prompt: &prepared[i],
                        processor: Some(mk(i)),
                    })
                    .collect();
                batch.join(joining).unwrap();
            }
            let decoding = batch.len() - batch.prefilling();
            let finished = batch.step().unwrap();
            // Decoders that went on through this step's forward (only decoders finish).
            let went_on = decoding - finished.len();
            for f in finished {
                out[f.tag] = Some(f.generation);
            }
            if chunk > 0 && went_on > 0 {
                // While others decode, a step carries at most `chunk` prompt tokens.
                assert!(
                    batch.last_step_tokens() <= went_on + chunk,
                    "step {step}: {} tokens with {went_on} decoding",
                    batch.last_step_tokens()
                );
                spread |= batch.prefilling() > 0;
            }
            step += 1;
        }
        assert!(
            chunk == 0 || spread,
            "schedule {schedule:?}: no prefill spanned steps"
        );
        for (i, g) in out.iter().enumerate() {
            let g = g.as_ref().expect("finished");
            check(
                &alone[i],
                g,
                &format!("schedule {schedule:?} prefill chunk {chunk} item {i}"),
            );
        }
    }
}

/// The VLM planner's running batch (continuous batching) plans every frame exactly as
/// planning it alone does, frames joining while others decode.
#[test]
fn vlm_session_plans_match_plan() {
    use bevvlm::planner::vlm::VlmPlanner;
    use bevvlm::planner::{PlanInput, Planner};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let planner = VlmPlanner::load(&dir, DType::F32, &device()).expect("load");
    let rcfg = planner.render_config();
    let basis = planner.load_pca_basis().unwrap();
    let synth = bevvlm::synth::SynthConfig {
        channels: basis.as_ref().map_or(64, |b| b.channels()),
        ..Default::default()
    };
    let mut scenes = Vec::new();
    for (i, kind) in bevvlm::synth::ScenarioKind::ALL.iter().take(5).enumerate() {
        let req = bevvlm::synth::generate(*kind, 900 + i as u64, &synth)
            .request
            .unwrap();
        scenes.push(bevvlm::api::scene_from_request(&req, &Default::default()).unwrap());
    }
    let images: Vec<image::RgbImage> = scenes
        .iter()
        .map(|s| {
            bevvlm::scene::render::render_bev_hd(s, basis.as_ref(), &rcfg)
                .unwrap()
                .image
        })
        .collect();
    let input = |i: usize| PlanInput {
        scene: &scenes[i],
        image: &images[i],
    };
    let alone: Vec<_> = (0..5).map(|i| planner.plan(&input(i)).unwrap()).collect();
    let mut session = planner
        .session()
        .expect("the VLM planner has a running batch");
    let mut out: Vec<Option<_>> = vec![None; 5];
    let mut answered = session.join(vec![(0, input(0))]);
    let mut step = 0;
    while session.live() > 0 || step < 12 {
        match step {
            2 => answered.extend(session.join(vec![(1, input(1)), (2, input(2))])),
            5 => answered.extend(session.join(vec![(3, input(3))])),
            9 => answered.extend(session.join(vec![(4, input(4))])),
            _ => {}
        }
        if step == 7 {
            answered.extend(session.remove(&[3]));
        }
        answered.extend(session.step());
        step += 1;
        assert!(step < 1000, "the session never finished");
    }
    for (id, r) in answered {
        out[id as usize] = Some(r.unwrap());
    }
    assert!(out[3].is_none(), "a removed frame is not answered");
    for i in [0, 1, 2, 4] {
        let b = out[i].as_ref().expect("answered");
        assert_eq!(alone[i].text, b.text, "frame {i}");
        assert_eq!(alone[i].trajectory, b.trajectory, "frame {i}");
        assert_eq!(alone[i].fallback, b.fallback, "frame {i}");
    }
}

#[test]
fn vlm_plan_batch_matches_plan() {
    use bevvlm::planner::vlm::VlmPlanner;
    use bevvlm::planner::{PlanInput, Planner};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied");
    let planner = VlmPlanner::load(&dir, DType::F32, &device()).expect("load");
    let synth = bevvlm::synth::SynthConfig {
        grid: 100,
        cell_m: 1.0,
        ..Default::default()
    };
    let rcfg = bevvlm::scene::render::RenderConfig {
        image_size: planner.config().image_size,
        ..Default::default()
    };
    let mut scenes = Vec::new();
    for (i, kind) in bevvlm::synth::ScenarioKind::ALL.iter().take(3).enumerate() {
        let req = bevvlm::synth::generate(*kind, i as u64, &synth)
            .request
            .unwrap();
        scenes.push(bevvlm::api::scene_from_request(&req, &Default::default()).unwrap());
    }
    let images: Vec<image::RgbImage> = scenes
        .iter()
        .map(|s| {
            bevvlm::scene::render::render_bev_hd(s, None, &rcfg)
                .unwrap()
                .image
        })
        .collect();
    let inputs: Vec<PlanInput> = scenes
        .iter()
        .zip(&images)
        .map(|(scene, image)| PlanInput { scene, image })
        .collect();
    let alone: Vec<_> = inputs.iter().map(|i| planner.plan(i).unwrap()).collect();
    let batched = planner.plan_batch(&inputs);
    assert_eq!(batched.len(), 3);
    // The batched path (not the per-item fallback) ran: all items share the batch's timings.
    let t: Vec<f64> = batched
        .iter()
        .map(|b| b.as_ref().unwrap().timings.prefill_ms)
        .collect();
    assert!(t[0] == t[1] && t[1] == t[2], "not batched: {t:?}");
    for (a, b) in alone.iter().zip(batched) {
        let b = b.unwrap();
        assert_eq!(a.text, b.text);
        assert_eq!(a.trajectory, b.trajectory);
        assert_eq!(a.fallback, b.fallback);
        assert_eq!(a.timings.generated_tokens, b.timings.generated_tokens);
    }
}

/// Jump-forward decoding on the embedded model: the same plans as plain decoding, with fewer
/// decoder forwards (the grammar forces the punctuation between numbers).
#[test]
fn vlm_jump_forward_plans_match_plain_decoding() {
    use bevvlm::planner::vlm::VlmPlanner;
    use bevvlm::planner::{PlanInput, Planner};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let jump = VlmPlanner::load(&dir, DType::F32, &device()).expect("load");
    let mut plain = VlmPlanner::load(&dir, DType::F32, &device()).expect("load");
    plain.set_jump_forward(false);
    let rcfg = jump.render_config();
    let basis = jump.load_pca_basis().unwrap();
    let synth = bevvlm::synth::SynthConfig {
        channels: basis.as_ref().map_or(64, |b| b.channels()),
        ..Default::default()
    };
    for (i, kind) in bevvlm::synth::ScenarioKind::ALL.iter().enumerate() {
        let req = bevvlm::synth::generate(*kind, 700 + i as u64, &synth)
            .request
            .unwrap();
        let scene = bevvlm::api::scene_from_request(&req, &Default::default()).unwrap();
        let image = bevvlm::scene::render::render_bev_hd(&scene, basis.as_ref(), &rcfg)
            .unwrap()
            .image;
        let input = PlanInput {
            scene: &scene,
            image: &image,
        };
        let (a, b) = (jump.plan(&input).unwrap(), plain.plan(&input).unwrap());
        assert_eq!(a.text, b.text, "{kind:?}");
        assert_eq!(a.trajectory, b.trajectory, "{kind:?}");
        let tokens = b.timings.generated_tokens;
        assert_eq!(b.timings.decode_steps, tokens - 1, "{kind:?}");
        assert!(
            a.timings.decode_steps * 10 < b.timings.decode_steps * 9,
            "{kind:?}: {} forwards with jump-forward vs {}",
            a.timings.decode_steps,
            b.timings.decode_steps
        );
    }
}

/// Throughput of one batch of 4 against 4 sequential calls on the medium bench checkpoint
/// (`tools/qwen/bench_torch.py make target/qwen_bench`):
///
///     cargo test --test batch_parity -- --ignored --nocapture
#[test]
#[ignore]
fn batch4_throughput() {
    use std::time::Instant;
    let dir = std::env::var("QWEN_BENCH_DIR")
        .unwrap_or_else(|_| format!("{}/target/qwen_bench", env!("CARGO_MANIFEST_DIR")));
    let dir = Path::new(&dir);
    let m = Qwen25VL::load(dir, DType::F32, &device()).expect("load");
    let img = image::open(dir.join("bench.png")).unwrap().to_rgb8();
    let base = std::fs::read_to_string(dir.join("bench_prompt.txt")).unwrap();
    let prepared: Vec<PreparedPrompt> = ["", " Now.", " Carefully, please.", " Go"]
        .iter()
        .map(|s| m.prepare(&img, &format!("{}{s}", base.trim())).unwrap())
        .collect();
    let mut opts = GenerateOptions::greedy(17);
    opts.stop_tokens = Some(Vec::new());
    let _ = m.generate_prepared(&prepared[0], &opts, None).unwrap();
    let refs: Vec<&PreparedPrompt> = prepared.iter().collect();
    let (mut seq_s, mut bat_s) = (f64::INFINITY, f64::INFINITY);
    let mut same = 0;
    for _ in 0..2 {
        let t = Instant::now();
        let a: Vec<Generation> = prepared
            .iter()
            .map(|p| m.generate_prepared(p, &opts, None).unwrap())
            .collect();
        seq_s = seq_s.min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let b = m.generate_prepared_batch(&refs, &opts, Vec::new()).unwrap();
        bat_s = bat_s.min(t.elapsed().as_secs_f64());
        same = a
            .iter()
            .zip(&b)
            .filter(|(x, y)| x.token_ids == y.token_ids)
            .count();
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| max_abs(&x.first_logits, &y.first_logits))
            .fold(0.0, f32::max);
        println!("first-logits max abs diff {d:e}");
    }
    let toks = 4.0 * 17.0;
    println!(
        "{{\"prompt_tokens\":{:?},\"sequential_s\":{seq_s:.3},\"batch4_s\":{bat_s:.3},\"sequential_tok_s\":{:.2},\"batch4_tok_s\":{:.2},\"speedup\":{:.2},\"identical_token_seqs\":{same}}}",
        prepared
            .iter()
            .map(|p| p.input_ids.len())
            .collect::<Vec<_>>(),
        toks / seq_s,
        toks / bat_s,
        seq_s / bat_s
    );
}
