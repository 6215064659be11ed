//! The generation loop: one vision pass, one (left-padded) prefill, then one decoder step per
//! token for the unfinished sequences. A batch of one is the single case: no padding, so no
//! mask at decode steps, exactly the tokens and the cost of a dedicated single-sequence loop.

use std::time::Instant;

use candle_core::Tensor;

use super::decode;
use super::generation::{Allowed, Generation, LogitsProcessor, Sampler, Sampling, Timings};
use super::loader::cerr;
use super::{GenerateOptions, PreparedPrompt, ProcessedImage, Qwen25VL};
use crate::{Error, Result};

impl Qwen25VL {
    /// Generates for several prepared prompts at once: one vision pass over all images, one
    /// left-padded prefill (per-sequence M-RoPE positions, padding masked, causal within each
    /// sequence) and one decoder forward per step for the unfinished sequences, each with its
    /// own logits processor. A sequence that stops is retired at once: its rows leave the KV
    /// cache and the batch, so later steps cost only what is still generating. Nobody attends
    /// across sequences. `processors` is empty or one per prompt. Timings are those of the
    /// whole batch, without the preparation ([`PreparedPrompt::add_timings_to`]).
    pub fn generate_prepared_batch(
        &self,
        prompts: &[&PreparedPrompt],
        opts: &GenerateOptions,
        mut processors: Vec<Option<&mut dyn LogitsProcessor>>,
    ) -> Result<Vec<Generation>> {
        let b = prompts.len();
        if b == 0 {
            return Ok(Vec::new());
        }
        if processors.is_empty() {
            processors = (0..b).map(|_| None).collect();
        }
        if processors.len() != b {
            return Err(Error::Internal(format!(
                "{} logits processors for {b} prompts",
                processors.len()
            )));
        }
        let net = &self.model;
        let vocab = self.config().text.vocab_size;
        let t0 = Instant::now();
        let images: Vec<&ProcessedImage> = prompts.iter().map(|p| &p.image).collect();
        let all_embeds = self.encode_images(&images)?;
        let vision_ms = t0.elapsed().as_secs_f64() * 1e3;

        // Prefill.
        let t1 = Instant::now();
        let m = self.config().vision.spatial_merge_size;
        let mut embeds = Vec::with_capacity(b);
        let mut ris = Vec::with_capacity(b);
        let mut off = 0usize;
        for p in prompts {
            let n = p.image.num_tokens(m);
            let img = all_embeds.narrow(0, off, n).map_err(cerr)?;
            off += n;
            embeds.push(net.input_embeddings(&p.input_ids, &img).map_err(cerr)?);
            ris.push(self.rope_index(&p.input_ids, &[p.image.grid_thw])?);
        }
        let lmax = prompts.iter().map(|p| p.input_ids.len()).max().unwrap_or(1);
        let pads: Vec<usize> = prompts.iter().map(|p| lmax - p.input_ids.len()).collect();
        let hidden = self.config().text.hidden_size;
        let mut rows = Vec::with_capacity(b);
        let mut positions: [Vec<i64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for s in 0..b {
            let e = if pads[s] > 0 {
                let z = Tensor::zeros((pads[s], hidden), embeds[s].dtype(), &self.device)
                    .map_err(cerr)?;
                Tensor::cat(&[&z, &embeds[s]], 0).map_err(cerr)?
            } else {
                embeds[s].clone()
            };
            rows.push(e);
            for (a, pa) in positions.iter_mut().enumerate() {
                pa.extend(std::iter::repeat_n(0i64, pads[s]));
                pa.extend_from_slice(&ris[s].positions[a]);
            }
        }
        let text = &net.language_model;
        let x = Tensor::stack(&rows, 0).map_err(cerr)?;
        let tables = text.rope_tables(&positions).map_err(cerr)?;
        let mask = text.attention_mask(&pads, lmax, 0).map_err(cerr)?;
        let mut cache = net.new_cache(lmax + opts.max_new_tokens + 1);
        let h = net
            .forward(&x, &tables, mask.as_ref(), &mut cache)
            .map_err(cerr)?;
        let last = h.narrow(1, lmax - 1, 1).map_err(cerr)?;
        let mut logits = net
            .logits(&last)
            .and_then(|l| l.reshape((b, vocab)))
            .map_err(cerr)?;
        // The prompts' last rows, once per batch (not per step).
        let mut first_logits: Vec<Vec<f32>> = logits.to_vec2().map_err(cerr)?;
        let prefill_ms = t1.elapsed().as_secs_f64() * 1e3;

        // Decode.
        let t2 = Instant::now();
        let stops: &[u32] = opts.stop_tokens.as_deref().unwrap_or(&self.stop_tokens);
        let mut samplers: Vec<Sampler> = (0..b).map(|_| Sampler::new(&opts.sampling)).collect();
        let mut step_logits: Vec<Vec<Vec<f32>>> = vec![Vec::new(); b];
        let mut generated: Vec<Vec<u32>> = vec![Vec::new(); b];
        let mut stopped = vec![false; b];
        let mut done = vec![opts.max_new_tokens == 0; b];
        let mut decode_steps = vec![0usize; b];
        let mut forced_tokens = vec![0usize; b];
        let jump = opts.jump_forward
            && matches!(opts.sampling, Sampling::Greedy)
            && !opts.return_step_logits;
        // The tokens each live row feeds the next forward: its picked token, then (with
        // jump-forward) the forced ones after it.
        let mut feed: Vec<u32> = Vec::new();
        // Batch row -> sequence index: exactly the unfinished sequences (all of them unless
        // max_new_tokens is 0); rows of finished sequences are retired.
        let mut rows: Vec<usize> = (0..b).collect();
        while !done.iter().all(|&d| d) {
            let toks = decode::pick_tokens(
                self.pick_path,
                &logits,
                &rows,
                &generated,
                &mut processors,
                &mut samplers,
                opts.return_step_logits
                    .then_some(step_logits.as_mut_slice()),
            )
            .map_err(cerr)?;
            for (&s, tok) in rows.iter().zip(toks) {
                generated[s].push(tok);
                (done[s], stopped[s]) = ends(&generated[s], stops, opts.max_new_tokens);
            }
            feed.clear();
            if jump && rows.len() == 1 {
                let s = rows[0];
                feed.push(generated[s].last().copied().unwrap_or(0));
                while !done[s] {
                    let Some(p) = processors[s].as_mut() else {
                        break;
                    };
                    let forced = match p.allowed(&generated[s]) {
                        Some(Allowed::Only(&[t])) => t,
                        _ => break,
                    };
                    generated[s].push(forced);
                    forced_tokens[s] += 1;
                    feed.push(forced);
                    (done[s], stopped[s]) = ends(&generated[s], stops, opts.max_new_tokens);
                }
            }
            if done.iter().all(|&d| d) {
                break;
            }
            if rows.iter().any(|&s| done[s]) {
                let keep: Vec<usize> = (0..rows.len()).filter(|&ri| !done[rows[ri]]).collect();
                cache.retain_rows(&keep).map_err(cerr)?;
                rows = keep.iter().map(|&ri| rows[ri]).collect();
            }
            let n = rows.len();
            let past = cache.len();
            // One token per row, or (one row, jump-forward) its picked and forced tokens.
            let toks: Vec<u32> = if feed.is_empty() {
                rows.iter()
                    .map(|&s| generated[s].last().copied().unwrap_or(0))
                    .collect()
            } else {
                std::mem::take(&mut feed)
            };
            let len = toks.len() / n;
            let pos: Vec<i64> = rows
                .iter()
                .flat_map(|&s| {
                    let p0 = (past - pads[s]) as i64 + ris[s].delta;
                    (0..len as i64).map(move |i| p0 + i)
                })
                .collect();
            let tables = text
                .rope_tables(&[pos.clone(), pos.clone(), pos])
                .map_err(cerr)?;
            let row_pads: Vec<usize> = rows.iter().map(|&s| pads[s]).collect();
            // None for one token per row without padding (always for a batch of one): the
            // step sees the whole cache; several tokens get the causal mask.
            let mask = text.attention_mask(&row_pads, len, past).map_err(cerr)?;
            let x = text
                .embed(&toks)
                .and_then(|e| e.reshape((n, len, e.dim(1)?)))
                .map_err(cerr)?;
            let h = net
                .forward(&x, &tables, mask.as_ref(), &mut cache)
                .map_err(cerr)?;
            let last = h.narrow(1, len - 1, 1).map_err(cerr)?;
            logits = net
                .logits(&last)
                .and_then(|l| l.reshape((n, vocab)))
                .map_err(cerr)?;
            for &s in &rows {
                decode_steps[s] += 1;
            }
        }
        let decode_ms = t2.elapsed().as_secs_f64() * 1e3;
        let mut out = Vec::with_capacity(b);
        for (s, p) in prompts.iter().enumerate() {
            let text = self
                .tokenizer
                .decode(&generated[s], true)
                .map_err(|e| Error::Planner(format!("tokenizer decode: {e}")))?;
            out.push(Generation {
                token_ids: std::mem::take(&mut generated[s]),
                text,
                prompt_token_ids: p.input_ids.clone(),
                first_logits: std::mem::take(&mut first_logits[s]),
                step_logits: std::mem::take(&mut step_logits[s]),
                stopped: stopped[s],
                decode_steps: decode_steps[s],
                forced_tokens: forced_tokens[s],
                timings: Timings {
                    vision_ms,
                    prefill_ms,
                    decode_ms,
                    tokenize_ms: 0.0,
                },
            });
        }
        Ok(out)
    }
}

/// Whether a sequence that just produced its last token in `generated` is done, and whether a
/// stop token ended it.
fn ends(generated: &[u32], stops: &[u32], max_new_tokens: usize) -> (bool, bool) {
    let stopped = generated.last().is_some_and(|t| stops.contains(t));
    (stopped || generated.len() >= max_new_tokens, stopped)
}
