//! Decoding options, token selection (greedy / seeded temperature + top-p sampling) and the
//! per-step logits hook used for constrained decoding.

/// A per-step hook on the logits before a token is chosen, e.g. a grammar that sets the logits
/// of disallowed tokens to `f32::NEG_INFINITY`.
pub trait LogitsProcessor {
    /// `generated`: the tokens produced so far in this request (not the prompt);
    /// `logits`: the next-token logits (vocab size), changed in place.
    fn process(&mut self, generated: &[u32], logits: &mut [f32]);

    /// The same step as a pure mask, for decoding with the logits on a GPU: the tokens that may
    /// come next. `Some(Allowed::Only(ids))` promises that [`process`](Self::process) would
    /// keep exactly these logits and set every other one to `-inf` (a lone allowed token may
    /// get any finite value); `Some(Allowed::Any)`, that it would change nothing. The decoder
    /// then gathers only those logits on the device and copies them (a few hundred floats for
    /// the waypoint grammar) instead of the whole vocabulary row. `None` (the default): not a
    /// mask; the row is copied to the host and `process` is called.
    fn allowed(&mut self, _generated: &[u32]) -> Option<Allowed<'_>> {
        None
    }
}

/// What a [`LogitsProcessor`] lets through at one step (see [`LogitsProcessor::allowed`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Allowed<'a> {
    /// Every token: no constraint at this step.
    Any,
    /// Only these ids, strictly increasing (any other order is treated as not a mask).
    Only(&'a [u32]),
}

impl<F: FnMut(&[u32], &mut [f32])> LogitsProcessor for F {
    fn process(&mut self, generated: &[u32], logits: &mut [f32]) {
        self(generated, logits)
    }
}

/// How tokens are chosen.
#[derive(Debug, Clone, PartialEq)]
pub enum Sampling {
    /// Arg-max (ties: the lowest id, as `torch.argmax`).
    Greedy,
    /// Softmax sampling at `temperature` within the smallest top-p nucleus, seeded.
    Sample {
        temperature: f32,
        top_p: f32,
        seed: u64,
    },
}

/// Options of one `generate` call.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateOptions {
    /// Upper bound on generated tokens (stop tokens included).
    pub max_new_tokens: usize,
    pub sampling: Sampling,
    /// Tokens that end generation (kept in `token_ids`, dropped from `text`). `None`: the model's
    /// defaults (generation_config.json / config.json eos ids, `<|im_end|>`, `<|endoftext|>`).
    pub stop_tokens: Option<Vec<u32>>,
    /// Also return the logits of every step (`Generation::step_logits`); for tests.
    pub return_step_logits: bool,
    /// Jump-forward decoding: a token the logits processor allows alone
    /// ([`LogitsProcessor::allowed`] = one id) is appended without a sampling step and goes
    /// through the decoder together with the token before it, one forward for several tokens.
    /// The same tokens as without it (a forced token is the only one the step could choose);
    /// applied to every sequence of a batch (each feeds its own number of tokens), under
    /// greedy decoding, without `return_step_logits`.
    pub jump_forward: bool,
    /// Chunked prefill in a [`RunningBatch`](super::RunningBatch): a joining prompt is not
    /// prefilled at once but fed through the running batch's ragged forwards, at most this
    /// many prompt tokens per step over all joiners while other sequences decode (so a long
    /// prompt delays their next token by a bounded amount); with nobody decoding, the whole
    /// prompt goes in one forward. 0: each join prefills its prompts at once (one padded
    /// forward).
    pub prefill_chunk: usize,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        GenerateOptions {
            max_new_tokens: 64,
            sampling: Sampling::Greedy,
            stop_tokens: None,
            return_step_logits: false,
            jump_forward: false,
            prefill_chunk: 0,
        }
    }
}

impl GenerateOptions {
    /// Greedy decoding of at most `max_new_tokens`.
    pub fn greedy(max_new_tokens: usize) -> Self {
        GenerateOptions {
            max_new_tokens,
            ..Default::default()
        }
    }
}

/// Wall-clock milliseconds per stage of one request (of its whole batch when batched). The
/// preparation ([`PreparedPrompt`](super::PreparedPrompt)) is included where the same call
/// prepared the prompt (`generate`, `generate_with`, the VLM planner), else 0.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Preprocessing + vision tower.
    pub vision_ms: f64,
    /// Prompt forward up to the first token's logits.
    pub prefill_ms: f64,
    /// All decode steps after the first token.
    pub decode_ms: f64,
    /// Tokenisation and template rendering.
    pub tokenize_ms: f64,
}

/// The result of one `generate` call.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// Generated ids (the stop token, if one ended generation, included).
    pub token_ids: Vec<u32>,
    /// Decoded text of the generated ids without special tokens.
    pub text: String,
    /// The full prompt after image-pad expansion.
    pub prompt_token_ids: Vec<u32>,
    /// Logits of the first generated position (the prefill's last row), before any processor.
    pub first_logits: Vec<f32>,
    /// With `return_step_logits`: the raw logits of every step (step 0 = `first_logits`).
    pub step_logits: Vec<Vec<f32>>,
    /// Whether a stop token ended generation (else `max_new_tokens` did).
    pub stopped: bool,
    /// Decoder forwards after the prefill that computed this sequence (with jump-forward
    /// fewer than `token_ids.len() - 1`).
    pub decode_steps: usize,
    /// Tokens appended by jump-forward (without a sampling step).
    pub forced_tokens: usize,
    pub timings: Timings,
}

/// Seeded sampling draws from the crate's SplitMix64 stream.
pub type Rng = crate::rng::SplitMix64;

/// Arg-max; the first maximum wins; NaN never wins.
pub fn argmax(logits: &[f32]) -> u32 {
    let mut best = 0usize;
    let mut bv = f32::NEG_INFINITY;
    for (i, &v) in logits.iter().enumerate() {
        if v > bv {
            bv = v;
            best = i;
        }
    }
    best as u32
}

/// Chooses the next token from (already processed) logits.
pub struct Sampler {
    sampling: Sampling,
    rng: Rng,
}

impl Sampler {
    pub fn new(sampling: &Sampling) -> Self {
        let seed = match sampling {
            Sampling::Sample { seed, .. } => *seed,
            Sampling::Greedy => 0,
        };
        Sampler {
            sampling: sampling.clone(),
            rng: Rng::new(seed),
        }
    }

    /// Whether [`pick`](Self::pick) is a plain arg-max (greedy, or a temperature of 0).
    pub fn is_greedy(&self) -> bool {
        match self.sampling {
            Sampling::Greedy => true,
            Sampling::Sample { temperature, .. } => temperature <= 0.0,
        }
    }

    pub fn pick(&mut self, logits: &[f32]) -> u32 {
        match self.sampling {
            Sampling::Greedy => argmax(logits),
            Sampling::Sample {
                temperature, top_p, ..
            } => {
                if temperature <= 0.0 {
                    return argmax(logits);
                }
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                if !max.is_finite() {
                    return argmax(logits);
                }
                let mut probs: Vec<(u32, f64)> = logits
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(i, &v)| (i as u32, (((v - max) / temperature) as f64).exp()))
                    .collect();
                let z: f64 = probs.iter().map(|p| p.1).sum();
                probs.iter_mut().for_each(|p| p.1 /= z);
                probs.sort_by(|a, b| {
                    b.1.partial_cmp(&a.1)
                        .unwrap_or(std::cmp::Ordering::Equal)
                        .then(a.0.cmp(&b.0))
                });
                let top_p = top_p.clamp(0.0, 1.0) as f64;
                let mut keep = probs.len();
                if top_p < 1.0 {
                    let mut acc = 0.0;
                    for (i, p) in probs.iter().enumerate() {
                        acc += p.1;
                        if acc >= top_p {
                            keep = i + 1;
                            break;
                        }
                    }
                }
                let probs = &probs[..keep.max(1)];
                let total: f64 = probs.iter().map(|p| p.1).sum();
                let mut r = self.rng.next_f64() * total;
                for p in probs {
                    r -= p.1;
                    if r < 0.0 {
                        return p.0;
                    }
                }
                probs[probs.len() - 1].0
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn greedy_takes_first_max() {
        assert_eq!(argmax(&[0.0, 2.0, 2.0, -1.0]), 1);
        assert_eq!(argmax(&[f32::NAN, 1.0]), 1);
    }

    #[test]
    fn sampling_is_seeded_and_respects_top_p() {
        let logits = [3.0f32, 2.9, -5.0, -5.0];
        let s = Sampling::Sample {
            temperature: 1.0,
            top_p: 0.9,
            seed: 7,
        };
        let a: Vec<u32> = {
            let mut sm = Sampler::new(&s);
            (0..50).map(|_| sm.pick(&logits)).collect()
        };
        let b: Vec<u32> = {
            let mut sm = Sampler::new(&s);
            (0..50).map(|_| sm.pick(&logits)).collect()
        };
        assert_eq!(a, b);
        assert!(a.iter().all(|&t| t < 2));
        assert!(a.contains(&0) && a.contains(&1));
    }
}
