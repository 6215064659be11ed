//! The generation loop, as a batch that sequences join and leave between decoder steps
//! (iteration-level scheduling, as in Orca / vLLM / text-generation-inference).
//!
//! [`RunningBatch`] holds the live sequences, each with its own KV cache ([`SeqCache`]: no
//! padding, nothing shared), M-RoPE offset, logits processor (grammar state), sampler and
//! counters. [`RunningBatch::join`] runs the vision tower and one left-padded prefill for
//! newly arrived prompts and splits the result into their own caches;
//! [`RunningBatch::step`] picks one token per live sequence (plus, with jump-forward, the
//! tokens its grammar forces after it), retires the finished ones (dropping their caches;
//! nobody else is copied) and runs one ragged decoder forward
//! ([`crate::model::TextModel::forward_ragged`]) over every live sequence's new tokens.
//! [`Qwen25VL::generate_prepared_batch`] is the static case: everyone joins, then steps until
//! all are done.
//!
//! A sequence's tokens do not depend on who else is in the batch: every row of the linears
//! is computed as it would be alone and attention only ever reads the sequence's own cache
//! (tested on the f32 path: `tests/batch_parity.rs`).

use std::time::Instant;

use candle_core::Tensor;

use super::decode;
use super::generation::{Allowed, Generation, LogitsProcessor, Sampler, Sampling, Timings};
use super::loader::cerr;
use super::{GenerateOptions, PreparedPrompt, ProcessedImage, Qwen25VL};
use crate::model::SeqCache;
use crate::{Error, Result};

/// Room (tokens) a sequence's cache gets beyond its prompt when it joins (it grows when
/// needed).
const CACHE_ROOM: usize = 128;

/// A prompt joining a [`RunningBatch`], with the caller's tag for it.
pub struct Joining<'p, T, P> {
    pub tag: T,
    pub prompt: &'p PreparedPrompt,
    pub processor: Option<P>,
}

/// A sequence that left the batch: its tag and what it generated.
pub struct Finished<T> {
    pub tag: T,
    pub generation: Generation,
}

/// Per-sequence state besides the parallel vectors [`pick_tokens`](decode::pick_tokens)
/// reads.
struct Seq<T> {
    tag: T,
    /// M-RoPE position of a text token = its index in the sequence + delta.
    delta: i64,
    prompt_ids: Vec<u32>,
    first_logits: Vec<f32>,
    stopped: bool,
    decode_steps: usize,
    forced_tokens: usize,
    vision_ms: f64,
    prefill_ms: f64,
    /// When its prefill ended (decode time is measured from here).
    decoding_since: Instant,
}

/// The live sequences of a continuously batched generation (see the module docs). Row `i`
/// of the pending logits is sequence `i`.
pub struct RunningBatch<'m, T, P> {
    model: &'m Qwen25VL,
    opts: GenerateOptions,
    stops: Vec<u32>,
    jump: bool,
    /// One per live sequence.
    caches: Vec<SeqCache>,
    /// `[rows, vocab]`: each live sequence's next-token logits.
    logits: Option<Tensor>,
    seqs: Vec<Seq<T>>,
    generated: Vec<Vec<u32>>,
    processors: Vec<Option<P>>,
    samplers: Vec<Sampler>,
    step_logits: Vec<Vec<Vec<f32>>>,
    /// Tokens the last forward ran (one per row, or several with jump-forward).
    last_step_tokens: usize,
}

impl<'m, T, P: LogitsProcessor> RunningBatch<'m, T, P> {
    /// An empty batch generating with `opts` (shared by every sequence).
    pub fn new(model: &'m Qwen25VL, opts: GenerateOptions) -> Self {
        let stops = opts
            .stop_tokens
            .clone()
            .unwrap_or_else(|| model.stop_tokens.clone());
        let jump = opts.jump_forward
            && matches!(opts.sampling, Sampling::Greedy)
            && !opts.return_step_logits;
        RunningBatch {
            model,
            opts,
            stops,
            jump,
            caches: Vec::new(),
            logits: None,
            seqs: Vec::new(),
            generated: Vec::new(),
            processors: Vec::new(),
            samplers: Vec::new(),
            step_logits: Vec::new(),
            last_step_tokens: 0,
        }
    }

    /// Live sequences.
    pub fn len(&self) -> usize {
        self.seqs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.seqs.is_empty()
    }

    /// Tokens cached over all live sequences (what the batch holds in memory).
    pub fn cached_tokens(&self) -> usize {
        self.caches.iter().map(SeqCache::len).sum()
    }

    /// Tokens the last decoder step ran through the model (0 before the first).
    pub fn last_step_tokens(&self) -> usize {
        self.last_step_tokens
    }

    /// The tags of the live sequences, in row order.
    pub fn tags(&self) -> impl Iterator<Item = &T> {
        self.seqs.iter().map(|s| &s.tag)
    }

    /// Adds prompts: one vision pass over their images, one left-padded prefill (per-sequence
    /// M-RoPE positions, padding masked), split into one cache per sequence. Their first
    /// token is picked at the next [`step`](Self::step). On error the batch is unchanged.
    pub fn join(&mut self, joining: Vec<Joining<'_, T, P>>) -> Result<()> {
        if joining.is_empty() {
            return Ok(());
        }
        let model = self.model;
        let net = &model.model;
        let text = &net.language_model;
        let cfg = model.config();
        let vocab = cfg.text.vocab_size;
        let b = joining.len();
        let t0 = Instant::now();
        let images: Vec<&ProcessedImage> = joining.iter().map(|j| &j.prompt.image).collect();
        let all_embeds = model.encode_images(&images)?;
        let vision_ms = t0.elapsed().as_secs_f64() * 1e3;

        let t1 = Instant::now();
        let m = cfg.vision.spatial_merge_size;
        let lmax = joining
            .iter()
            .map(|j| j.prompt.input_ids.len())
            .max()
            .unwrap_or(1);
        let hidden = cfg.text.hidden_size;
        let mut rows = Vec::with_capacity(b);
        let mut positions: [Vec<i64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        let mut pads = Vec::with_capacity(b);
        let mut deltas = Vec::with_capacity(b);
        let mut off = 0usize;
        for j in &joining {
            let p = j.prompt;
            let n = p.image.num_tokens(m);
            let img = all_embeds.narrow(0, off, n).map_err(cerr)?;
            off += n;
            let e = net.input_embeddings(&p.input_ids, &img).map_err(cerr)?;
            let ri = model.rope_index(&p.input_ids, &[p.image.grid_thw])?;
            let pad = lmax - p.input_ids.len();
            let e = if pad > 0 {
                let z = Tensor::zeros((pad, hidden), e.dtype(), &model.device).map_err(cerr)?;
                Tensor::cat(&[&z, &e], 0).map_err(cerr)?
            } else {
                e
            };
            rows.push(e);
            for (a, pa) in positions.iter_mut().enumerate() {
                pa.extend(std::iter::repeat_n(0i64, pad));
                pa.extend_from_slice(&ri.positions[a]);
            }
            pads.push(pad);
            deltas.push(ri.delta);
        }
        let x = Tensor::stack(&rows, 0).map_err(cerr)?;
        let tables = text.rope_tables(&positions).map_err(cerr)?;
        let mask = text.attention_mask(&pads, lmax, 0).map_err(cerr)?;
        // Only the prefill writes this batched cache (it is split into per-sequence ones).
        let mut cache = net.new_cache(lmax);
        let h = net
            .forward(&x, &tables, mask.as_ref(), &mut cache)
            .map_err(cerr)?;
        let last = h.narrow(1, lmax - 1, 1).map_err(cerr)?;
        let logits = net
            .logits(&last)
            .and_then(|l| l.reshape((b, vocab)))
            .map_err(cerr)?;
        // The prompts' last rows, once per join (not per step).
        let first: Vec<Vec<f32>> = logits.to_vec2().map_err(cerr)?;

        let mut caches = Vec::with_capacity(b);
        for (row, &pad) in pads.iter().enumerate() {
            caches.push(SeqCache::from_batch_row(&cache, row, pad, CACHE_ROOM).map_err(cerr)?);
        }
        drop(cache);
        let logits = match self.logits.take() {
            Some(run) => match Tensor::cat(&[&run, &logits], 0) {
                Ok(l) => l,
                Err(e) => {
                    self.logits = Some(run);
                    return Err(cerr(e));
                }
            },
            None => logits,
        };
        self.logits = Some(logits);
        self.caches.extend(caches);
        let prefill_ms = t1.elapsed().as_secs_f64() * 1e3;
        let now = Instant::now();
        for ((j, delta), first_logits) in joining.into_iter().zip(deltas).zip(first) {
            self.seqs.push(Seq {
                tag: j.tag,
                delta,
                prompt_ids: j.prompt.input_ids.clone(),
                first_logits,
                stopped: false,
                decode_steps: 0,
                forced_tokens: 0,
                vision_ms,
                prefill_ms,
                decoding_since: now,
            });
            self.generated.push(Vec::new());
            self.processors.push(j.processor);
            self.samplers.push(Sampler::new(&self.opts.sampling));
            self.step_logits.push(Vec::new());
        }
        Ok(())
    }

    /// One iteration: picks each live sequence's next token (and, with jump-forward, the
    /// tokens its grammar forces after it), retires the sequences that finished and runs one
    /// ragged decoder forward for the others. Returns the finished ones.
    ///
    /// On error every live sequence is lost (the batch is emptied); the caller answers them.
    pub fn step(&mut self) -> Result<Vec<Finished<T>>> {
        let r = self.step_inner();
        if r.is_err() {
            self.clear();
        }
        r
    }

    fn step_inner(&mut self) -> Result<Vec<Finished<T>>> {
        let n = self.seqs.len();
        self.last_step_tokens = 0;
        if n == 0 {
            return Ok(Vec::new());
        }
        let max_new = self.opts.max_new_tokens;
        let mut done = vec![max_new == 0; n];
        // Per row: the tokens its next forward runs (the picked one, then any forced ones).
        let mut feed: Vec<Vec<u32>> = vec![Vec::new(); n];
        if max_new > 0 {
            let logits = self
                .logits
                .as_ref()
                .ok_or_else(|| Error::Internal("a live batch without logits".into()))?;
            let rows: Vec<usize> = (0..n).collect();
            let mut procs: Vec<Option<&mut dyn LogitsProcessor>> = self
                .processors
                .iter_mut()
                .map(|p| p.as_mut().map(|p| p as &mut dyn LogitsProcessor))
                .collect();
            let toks = decode::pick_tokens(
                self.model.pick_path,
                logits,
                &rows,
                &self.generated,
                &mut procs,
                &mut self.samplers,
                self.opts
                    .return_step_logits
                    .then_some(self.step_logits.as_mut_slice()),
            )
            .map_err(cerr)?;
            drop(procs);
            for (s, tok) in toks.into_iter().enumerate() {
                self.generated[s].push(tok);
                feed[s].push(tok);
                (done[s], self.seqs[s].stopped) = ends(&self.generated[s], &self.stops, max_new);
                // Jump-forward: tokens the grammar forces ride along in the same forward.
                while self.jump && !done[s] {
                    let Some(p) = self.processors[s].as_mut() else {
                        break;
                    };
                    let forced = match p.allowed(&self.generated[s]) {
                        Some(Allowed::Only(&[t])) => t,
                        _ => break,
                    };
                    self.generated[s].push(forced);
                    self.seqs[s].forced_tokens += 1;
                    feed[s].push(forced);
                    (done[s], self.seqs[s].stopped) =
                        ends(&self.generated[s], &self.stops, max_new);
                }
            }
        }
        let feed: Vec<Vec<u32>> = feed
            .into_iter()
            .zip(&done)
            .filter(|(_, d)| !**d)
            .map(|(f, _)| f)
            .collect();
        let finished = self.retire(&done)?;
        if self.seqs.is_empty() {
            return Ok(finished);
        }
        self.forward(feed)?;
        Ok(finished)
    }

    /// Removes the sequences whose tag matches (cancelled or expired ones), returning their
    /// tags; the others go on.
    pub fn remove(&mut self, mut pred: impl FnMut(&T) -> bool) -> Result<Vec<T>> {
        let drop: Vec<bool> = self.seqs.iter().map(|s| pred(&s.tag)).collect();
        if !drop.iter().any(|&d| d) {
            return Ok(Vec::new());
        }
        let keep: Vec<usize> = (0..drop.len()).filter(|&i| !drop[i]).collect();
        if let Some(l) = self.logits.take()
            && !keep.is_empty()
        {
            let idx: Vec<u32> = keep.iter().map(|&i| i as u32).collect();
            let r = Tensor::new(idx.as_slice(), l.device()).and_then(|i| l.index_select(&i, 0));
            match r {
                Ok(l) => self.logits = Some(l),
                Err(e) => {
                    self.clear();
                    return Err(cerr(e));
                }
            }
        }
        Ok(self
            .retire_rows(&drop)
            .into_iter()
            .map(|(s, ..)| s.tag)
            .collect())
    }

    /// Drops every live sequence (after an error).
    fn clear(&mut self) {
        self.caches.clear();
        self.logits = None;
        self.seqs.clear();
        self.generated.clear();
        self.processors.clear();
        self.samplers.clear();
        self.step_logits.clear();
    }

    /// Retires the sequences marked done, building their generations.
    fn retire(&mut self, done: &[bool]) -> Result<Vec<Finished<T>>> {
        if !done.iter().any(|&d| d) {
            return Ok(Vec::new());
        }
        let gone = self.retire_rows(done);
        let mut out = Vec::with_capacity(gone.len());
        for (s, token_ids, step_logits) in gone {
            let text = self
                .model
                .tokenizer
                .decode(&token_ids, true)
                .map_err(|e| Error::Planner(format!("tokenizer decode: {e}")))?;
            out.push(Finished {
                tag: s.tag,
                generation: Generation {
                    token_ids,
                    text,
                    prompt_token_ids: s.prompt_ids,
                    first_logits: s.first_logits,
                    step_logits,
                    stopped: s.stopped,
                    decode_steps: s.decode_steps,
                    forced_tokens: s.forced_tokens,
                    timings: Timings {
                        vision_ms: s.vision_ms,
                        prefill_ms: s.prefill_ms,
                        decode_ms: s.decoding_since.elapsed().as_secs_f64() * 1e3,
                        tokenize_ms: 0.0,
                    },
                },
            });
        }
        Ok(out)
    }

    /// Takes the marked sequences out (their caches are dropped; the pending logits are the
    /// caller's business).
    #[allow(clippy::type_complexity)]
    fn retire_rows(&mut self, gone: &[bool]) -> Vec<(Seq<T>, Vec<u32>, Vec<Vec<f32>>)> {
        let mut out = Vec::new();
        let seqs = std::mem::take(&mut self.seqs);
        let generated = std::mem::take(&mut self.generated);
        let processors = std::mem::take(&mut self.processors);
        let samplers = std::mem::take(&mut self.samplers);
        let step_logits = std::mem::take(&mut self.step_logits);
        let caches = std::mem::take(&mut self.caches);
        for (i, (((((s, g), p), sm), sl), c)) in seqs
            .into_iter()
            .zip(generated)
            .zip(processors)
            .zip(samplers)
            .zip(step_logits)
            .zip(caches)
            .enumerate()
        {
            if gone[i] {
                out.push((s, g, sl));
            } else {
                self.seqs.push(s);
                self.generated.push(g);
                self.processors.push(p);
                self.samplers.push(sm);
                self.step_logits.push(sl);
                self.caches.push(c);
            }
        }
        if self.seqs.is_empty() {
            self.logits = None;
        }
        out
    }

    /// One ragged decoder forward over every live sequence's new tokens in `feed` (one row
    /// each, in batch order); leaves the next logits (of each sequence's last token).
    fn forward(&mut self, feed: Vec<Vec<u32>>) -> Result<()> {
        let net = &self.model.model;
        let text = &net.language_model;
        let vocab = self.model.config().text.vocab_size;
        let n = self.seqs.len();
        if feed.len() != n || feed.iter().any(Vec::is_empty) {
            return Err(Error::Internal(
                "a decode step without a token per sequence".into(),
            ));
        }
        let segs: Vec<usize> = feed.iter().map(Vec::len).collect();
        let mut pos: Vec<i64> = Vec::with_capacity(segs.iter().sum());
        for ((s, c), &len) in self.seqs.iter().zip(&self.caches).zip(&segs) {
            let p0 = c.len() as i64 + s.delta;
            pos.extend((0..len as i64).map(|i| p0 + i));
        }
        let toks: Vec<u32> = feed.into_iter().flatten().collect();
        let tables = text
            .rope_tables(&[pos.clone(), pos.clone(), pos])
            .map_err(cerr)?;
        let x = text.embed(&toks).map_err(cerr)?;
        let mut caches: Vec<&mut SeqCache> = self.caches.iter_mut().collect();
        let h = text
            .forward_ragged(&x, &tables, &segs, &mut caches)
            .map_err(cerr)?;
        let last: Vec<u32> = segs
            .iter()
            .scan(0u32, |end, &len| {
                *end += len as u32;
                Some(*end - 1)
            })
            .collect();
        let last = Tensor::new(last.as_slice(), h.device())
            .and_then(|i| h.index_select(&i, 0))
            .map_err(cerr)?;
        self.logits = Some(
            net.logits(&last)
                .and_then(|l| l.reshape((n, vocab)))
                .map_err(cerr)?,
        );
        self.seqs.iter_mut().for_each(|s| s.decode_steps += 1);
        self.last_step_tokens = toks.len();
        Ok(())
    }
}

impl Qwen25VL {
    /// Generates for several prepared prompts at once: all join one [`RunningBatch`] (one
    /// vision pass, one left-padded prefill), then it steps until every sequence is done;
    /// each has its own logits processor, and a sequence that stops leaves the batch at once,
    /// so later steps cost only what is still generating. `processors` is empty or one per
    /// prompt. Results are in prompt order; timings are those of the whole batch, without
    /// the preparation ([`PreparedPrompt::add_timings_to`]).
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
        let mut batch = RunningBatch::new(self, opts.clone());
        let joining = prompts
            .iter()
            .zip(processors)
            .enumerate()
            .map(|(tag, (prompt, p))| Joining {
                tag,
                prompt,
                processor: p.map(Borrowed),
            })
            .collect();
        let t = Instant::now();
        batch.join(joining)?;
        let mut out: Vec<Option<Generation>> = (0..b).map(|_| None).collect();
        while !batch.is_empty() {
            for f in batch.step()? {
                out[f.tag] = Some(f.generation);
            }
        }
        // Static batch: every sequence reports the batch's decode time.
        let total_ms = t.elapsed().as_secs_f64() * 1e3;
        out.into_iter()
            .map(|g| {
                g.map(|mut g| {
                    g.timings.decode_ms = total_ms - g.timings.vision_ms - g.timings.prefill_ms;
                    g
                })
                .ok_or_else(|| Error::Internal("a sequence never finished".into()))
            })
            .collect()
    }
}

/// A borrowed processor, owned by the batch for the duration of a static generation.
struct Borrowed<'x>(&'x mut dyn LogitsProcessor);

impl LogitsProcessor for Borrowed<'_> {
    fn process(&mut self, generated: &[u32], logits: &mut [f32]) {
        self.0.process(generated, logits)
    }

    fn allowed(&mut self, generated: &[u32]) -> Option<Allowed<'_>> {
        self.0.allowed(generated)
    }
}

/// Whether a sequence that just produced its last token in `generated` is done, and whether a
/// stop token ended it.
fn ends(generated: &[u32], stops: &[u32], max_new_tokens: usize) -> (bool, bool) {
    let stopped = generated.last().is_some_and(|t| stops.contains(t));
    (stopped || generated.len() >= max_new_tokens, stopped)
}
