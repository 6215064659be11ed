//! The generation loop, as a batch that sequences join and leave between decoder steps
//! (iteration-level scheduling, as in Orca / vLLM / text-generation-inference).
//!
//! [`RunningBatch`] holds the live sequences, each with its own KV cache ([`SeqCache`]: no
//! padding, nothing shared), M-RoPE offset, logits processor (grammar state), sampler and
//! counters. [`RunningBatch::join`] runs the vision tower for newly arrived prompts and either
//! one left-padded prefill, split into their own caches, or (chunked prefill,
//! [`GenerateOptions::prefill_chunk`]) nothing more: their prompts then go through the next
//! steps' ragged forwards beside the decoding sequences' tokens, a bounded number per step;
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
use crate::model::{RopeIndex, SeqCache};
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

/// A joined prompt not yet (wholly) in its cache (chunked prefill).
struct Prefill {
    /// The prompt's input embeddings `[len, hidden]` (text rows and image rows).
    embeds: Tensor,
    /// Its M-RoPE positions (temporal, height, width).
    positions: [Vec<i64>; 3],
    /// Prompt tokens already in the cache.
    fed: usize,
    /// When the sequence joined (its prefill time is measured from here).
    since: Instant,
}

impl Prefill {
    fn left(&self) -> usize {
        self.positions[0].len() - self.fed
    }
}

/// What one sequence runs through the next forward.
enum Feed {
    /// Decoding: the picked token and any the grammar forces after it.
    Tokens(Vec<u32>),
    /// Prefilling: `len` prompt tokens from `start`.
    Prompt { start: usize, len: usize },
}

/// Per-sequence state besides the parallel vectors [`pick_tokens`](decode::pick_tokens)
/// reads.
struct Seq<T> {
    tag: T,
    /// M-RoPE position of a text token = its index in the sequence + delta.
    delta: i64,
    /// Its row of the pending logits (`None`: it has none, it is still prefilling).
    logit_row: Option<usize>,
    /// `Some` while its prompt is not wholly cached (chunked prefill).
    prefill: Option<Prefill>,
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

/// The live sequences of a continuously batched generation (see the module docs). Each
/// decoding sequence has a row of the pending logits (`Seq::logit_row`).
pub struct RunningBatch<'m, T, P> {
    model: &'m Qwen25VL,
    opts: GenerateOptions,
    stops: Vec<u32>,
    jump: bool,
    /// One per live sequence.
    caches: Vec<SeqCache>,
    /// `[rows, vocab]`: the next-token logits of the sequences fed by the last forward (or
    /// join); stale rows of sequences that left stay until the next forward.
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

    /// Tokens cached over all live sequences (what the batch holds in memory), counting the
    /// whole prompt of a sequence still prefilling.
    pub fn cached_tokens(&self) -> usize {
        let left: usize = self
            .seqs
            .iter()
            .filter_map(|s| s.prefill.as_ref().map(Prefill::left))
            .sum();
        self.caches.iter().map(SeqCache::len).sum::<usize>() + left
    }

    /// Live sequences whose prompt is not yet wholly cached (chunked prefill).
    pub fn prefilling(&self) -> usize {
        self.seqs.iter().filter(|s| s.prefill.is_some()).count()
    }

    /// Tokens the last decoder step ran through the model (0 before the first).
    pub fn last_step_tokens(&self) -> usize {
        self.last_step_tokens
    }

    /// The tags of the live sequences, in row order.
    pub fn tags(&self) -> impl Iterator<Item = &T> {
        self.seqs.iter().map(|s| &s.tag)
    }

    /// The vision tower over the joiners' images (one pass), then each prompt's input
    /// embeddings `[len, hidden]` (text and image rows) and M-RoPE index; and the vision
    /// time, ms.
    fn embed_prompts(
        &self,
        joining: &[Joining<'_, T, P>],
    ) -> Result<(Vec<(Tensor, RopeIndex)>, f64)> {
        let model = self.model;
        let m = model.config().vision.spatial_merge_size;
        let t0 = Instant::now();
        let images: Vec<&ProcessedImage> = joining.iter().map(|j| &j.prompt.image).collect();
        let all_embeds = model.encode_images(&images)?;
        let vision_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut out = Vec::with_capacity(joining.len());
        let mut off = 0usize;
        for j in joining {
            let p = j.prompt;
            let n = p.image.num_tokens(m);
            let img = all_embeds.narrow(0, off, n).map_err(cerr)?;
            off += n;
            let e = model
                .model
                .input_embeddings(&p.input_ids, &img)
                .map_err(cerr)?;
            out.push((e, model.rope_index(&p.input_ids, &[p.image.grid_thw])?));
        }
        Ok((out, vision_ms))
    }

    /// Adds prompts: one vision pass over their images, then either one left-padded prefill
    /// (per-sequence M-RoPE positions, padding masked), split into one cache per sequence,
    /// whose first tokens are picked at the next [`step`](Self::step); or, with chunked
    /// prefill, empty caches that the next steps fill. On error the batch is unchanged.
    pub fn join(&mut self, joining: Vec<Joining<'_, T, P>>) -> Result<()> {
        if joining.is_empty() {
            return Ok(());
        }
        if self.opts.prefill_chunk > 0 {
            return self.join_chunked(joining);
        }
        let model = self.model;
        let net = &model.model;
        let text = &net.language_model;
        let cfg = model.config();
        let vocab = cfg.text.vocab_size;
        let b = joining.len();
        let (embedded, vision_ms) = self.embed_prompts(&joining)?;

        let t1 = Instant::now();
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
        for (j, (e, ri)) in joining.iter().zip(embedded) {
            let p = j.prompt;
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
        let base = self
            .logits
            .as_ref()
            .map_or(Ok(0), |l| l.dim(0))
            .map_err(cerr)?;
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
        for (i, ((j, delta), first_logits)) in
            joining.into_iter().zip(deltas).zip(first).enumerate()
        {
            self.seqs.push(Seq {
                tag: j.tag,
                delta,
                logit_row: Some(base + i),
                prefill: None,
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

    /// Chunked-prefill join: the vision pass, the prompts' input embeddings and M-RoPE
    /// positions, an empty cache each; [`step`](Self::step) feeds the prompts.
    fn join_chunked(&mut self, joining: Vec<Joining<'_, T, P>>) -> Result<()> {
        let text = &self.model.model.language_model;
        let (embedded, vision_ms) = self.embed_prompts(&joining)?;
        let now = Instant::now();
        for (j, (embeds, ri)) in joining.into_iter().zip(embedded) {
            let cache = text.new_seq_cache(j.prompt.input_ids.len() + CACHE_ROOM);
            self.seqs.push(Seq {
                tag: j.tag,
                delta: ri.delta,
                logit_row: None,
                prefill: Some(Prefill {
                    embeds,
                    positions: ri.positions,
                    fed: 0,
                    since: now,
                }),
                prompt_ids: j.prompt.input_ids.clone(),
                first_logits: Vec::new(),
                stopped: false,
                decode_steps: 0,
                forced_tokens: 0,
                vision_ms,
                prefill_ms: 0.0,
                decoding_since: now,
            });
            self.caches.push(cache);
            self.generated.push(Vec::new());
            self.processors.push(j.processor);
            self.samplers.push(Sampler::new(&self.opts.sampling));
            self.step_logits.push(Vec::new());
        }
        Ok(())
    }

    /// One iteration: picks each decoding sequence's next token (and, with jump-forward, the
    /// tokens its grammar forces after it), retires the sequences that finished and runs one
    /// ragged decoder forward for the others, with the next chunks of the prompts still
    /// prefilling. Returns the finished ones.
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
        let decoding: Vec<usize> = (0..n).filter(|&s| self.seqs[s].prefill.is_none()).collect();
        let mut done = vec![false; n];
        let mut feed: Vec<Option<Feed>> = (0..n).map(|_| None).collect();
        if max_new == 0 {
            decoding.iter().for_each(|&s| done[s] = true);
        } else if !decoding.is_empty() {
            let logits = self
                .logits
                .as_ref()
                .ok_or_else(|| Error::Internal("a live batch without logits".into()))?;
            let rows: Vec<u32> = decoding
                .iter()
                .map(|&s| self.seqs[s].logit_row.map(|r| r as u32))
                .collect::<Option<_>>()
                .ok_or_else(|| Error::Internal("a decoding sequence without logits".into()))?;
            let whole = rows.len() == logits.dim(0).map_err(cerr)?
                && rows.iter().enumerate().all(|(i, &r)| r as usize == i);
            let picked_from = if whole {
                logits.clone()
            } else {
                Tensor::new(rows.as_slice(), logits.device())
                    .and_then(|i| logits.index_select(&i, 0))
                    .map_err(cerr)?
            };
            let mut procs: Vec<Option<&mut dyn LogitsProcessor>> = self
                .processors
                .iter_mut()
                .map(|p| p.as_mut().map(|p| p as &mut dyn LogitsProcessor))
                .collect();
            let toks = decode::pick_tokens(
                self.model.pick_path,
                &picked_from,
                &decoding,
                &self.generated,
                &mut procs,
                &mut self.samplers,
                self.opts
                    .return_step_logits
                    .then_some(self.step_logits.as_mut_slice()),
            )
            .map_err(cerr)?;
            drop(procs);
            for (&s, tok) in decoding.iter().zip(toks) {
                let mut fed = vec![tok];
                self.generated[s].push(tok);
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
                    fed.push(forced);
                    (done[s], self.seqs[s].stopped) =
                        ends(&self.generated[s], &self.stops, max_new);
                }
                feed[s] = Some(Feed::Tokens(fed));
            }
        }
        // Prompt chunks, oldest joiner first: a bounded number of tokens while others decode,
        // everything at once while nobody does (no one to hold up).
        let decoders = decoding.iter().filter(|&&s| !done[s]).count();
        let mut budget = if decoders > 0 {
            self.opts.prefill_chunk.max(1)
        } else {
            usize::MAX
        };
        for (s, seq) in self.seqs.iter().enumerate() {
            let Some(p) = &seq.prefill else { continue };
            let len = p.left().min(budget);
            if len == 0 {
                break;
            }
            budget -= len;
            feed[s] = Some(Feed::Prompt { start: p.fed, len });
        }
        let feed: Vec<Option<Feed>> = feed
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
        // The others keep their logits rows (`Seq::logit_row`); the stale ones stay until the
        // next forward replaces the tensor.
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

    /// One ragged decoder forward over what `feed` holds for each live sequence (one entry
    /// each, in batch order; `None`: nothing this step, a prefill waiting its turn); leaves
    /// the next logits of every fed sequence (of its last token) and moves the sequences
    /// whose prompt is now cached to decoding.
    fn forward(&mut self, feed: Vec<Option<Feed>>) -> Result<()> {
        let net = &self.model.model;
        let text = &net.language_model;
        let vocab = self.model.config().text.vocab_size;
        if feed.len() != self.seqs.len() {
            return Err(Error::Internal("a step without a feed per sequence".into()));
        }
        let fed: Vec<usize> = (0..feed.len()).filter(|&s| feed[s].is_some()).collect();
        if fed.is_empty() {
            return Err(Error::Internal("a step that feeds nothing".into()));
        }
        // One pass in batch order: positions, segment lengths, and the rows' inputs (token
        // ids of decoders; with any prompt chunk in the step, embeddings of every row).
        let prompts = feed.iter().any(|f| matches!(f, Some(Feed::Prompt { .. })));
        let mut segs: Vec<usize> = Vec::with_capacity(fed.len());
        let mut pos: [Vec<i64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        let mut toks: Vec<u32> = Vec::new();
        let mut parts: Vec<Tensor> = Vec::new();
        for &s in &fed {
            match &feed[s] {
                Some(Feed::Tokens(t)) => {
                    let p0 = self.caches[s].len() as i64 + self.seqs[s].delta;
                    for a in &mut pos {
                        a.extend((0..t.len() as i64).map(|i| p0 + i));
                    }
                    if prompts {
                        parts.push(text.embed(t).map_err(cerr)?);
                    } else {
                        toks.extend_from_slice(t);
                    }
                    segs.push(t.len());
                }
                Some(Feed::Prompt { start, len }) => {
                    let p = self.seqs[s]
                        .prefill
                        .as_ref()
                        .ok_or_else(|| Error::Internal("a prompt feed without a prefill".into()))?;
                    for (a, pa) in pos.iter_mut().zip(&p.positions) {
                        a.extend_from_slice(&pa[*start..start + len]);
                    }
                    parts.push(p.embeds.narrow(0, *start, *len).map_err(cerr)?);
                    segs.push(*len);
                }
                None => unreachable!("only fed sequences are listed"),
            }
        }
        let x = if prompts {
            parts
                .iter()
                .map(|t| t.to_dtype(candle_core::DType::F32))
                .collect::<candle_core::Result<Vec<_>>>()
                .and_then(|p| Tensor::cat(&p, 0))
                .map_err(cerr)?
        } else {
            text.embed(&toks).map_err(cerr)?
        };
        let tables = text.rope_tables(&pos).map_err(cerr)?;
        let mut caches: Vec<&mut SeqCache> = self
            .caches
            .iter_mut()
            .zip(&feed)
            .filter(|(_, f)| f.is_some())
            .map(|(c, _)| c)
            .collect();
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
        let logits = net
            .logits(&last)
            .and_then(|l| l.reshape((fed.len(), vocab)))
            .map_err(cerr)?;
        let now = Instant::now();
        for seq in self.seqs.iter_mut() {
            seq.logit_row = None;
        }
        for (row, &s) in fed.iter().enumerate() {
            let seq = &mut self.seqs[s];
            seq.logit_row = Some(row);
            match &feed[s] {
                Some(Feed::Tokens(_)) => seq.decode_steps += 1,
                Some(Feed::Prompt { len, .. }) => {
                    let Some(p) = seq.prefill.as_mut() else {
                        unreachable!("checked above")
                    };
                    p.fed += len;
                    if p.left() == 0 {
                        seq.first_logits = logits
                            .get(row)
                            .and_then(|r| r.to_dtype(candle_core::DType::F32))
                            .and_then(|r| r.to_vec1())
                            .map_err(cerr)?;
                        seq.prefill_ms = p.since.elapsed().as_secs_f64() * 1e3;
                        seq.decoding_since = now;
                        seq.prefill = None;
                    }
                }
                None => unreachable!("only fed sequences are listed"),
            }
        }
        self.logits = Some(logits);
        self.last_step_tokens = segs.iter().sum();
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
