//! Batched generation (`Qwen25VL::generate_prepared_batch`) against one-by-one generation on the
//! tiny tied checkpoint: identical tokens, first-step logits within 1e-4 (max abs diff), with
//! prompts of different lengths, per-sequence logits processors and sequences that stop early.

use std::path::Path;

use bevvlm::model::{GenerateOptions, Generation, LogitsProcessor, PreparedPrompt, Qwen25VL};
use candle_core::{DType, Device};

const TOL: f32 = 1e-4;

fn model() -> Qwen25VL {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied");
    Qwen25VL::load(&dir, DType::F32, &Device::Cpu).expect("load")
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
