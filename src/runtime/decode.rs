//! Choosing each decode step's tokens from the logits `[rows, vocab]`: on the host, or next to
//! the logits on the device with one small copy per step.
//!
//! On the CPU the rows are plain memory: they are copied out, the logits processors run on
//! them and the [`Sampler`] picks ([`PickPath::Host`]). On a GPU a vocabulary row is ~600 KB
//! (Qwen2.5: 151,936 f32), so [`PickPath::Device`] keeps it there:
//! - a processor that is a mask ([`LogitsProcessor::allowed`], e.g. the waypoint grammar) has
//!   its allowed logits gathered on the device (one `index_select` for all rows);
//! - an unconstrained greedy row is arg-maxed on the device;
//! - only a row that really needs the host (an opaque processor, unconstrained sampling, or
//!   `return_step_logits`) is copied whole.
//!
//! Everything that leaves the device in one step is concatenated into one f32 vector and
//! copied once. The tokens are those of the host path: the sampler sees the allowed logits in
//! increasing id order, as it sees them in the masked row (ties go to the lowest id, the
//! sampler draws the same random number). The one difference: an unconstrained greedy row is
//! arg-maxed by candle, whose tie-break among exactly equal maxima is the backend's.

use candle_core::{D, DType, DeviceLocation, Result, Tensor};

use super::generation::{Allowed, LogitsProcessor, Sampler};

/// Where a step's tokens are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PickPath {
    /// Copy the rows to the host, run the processors, pick (the CPU: the copy is a memcpy).
    Host,
    /// Keep the rows on the device; copy only the allowed logits / arg-max ids.
    Device,
}

impl PickPath {
    /// The path for logits that live on `loc`: the host path on the CPU, the device path on
    /// every accelerator.
    pub fn for_location(loc: DeviceLocation) -> Self {
        match loc {
            DeviceLocation::Cpu => PickPath::Host,
            _ => PickPath::Device,
        }
    }
}

/// Largest vocabulary whose ids are exact in f32 (the arg-max ids travel in the f32 copy).
const MAX_F32_EXACT: usize = 1 << 24;

/// How one row is decided on the device path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RowPlan {
    /// The allowed logits are `copy[start..start + len]`; their ids `idx[start..] - base`.
    Gathered { start: usize, len: usize, base: u32 },
    /// The token is the device arg-max, `copy[argmax_at + row]`.
    Argmax,
    /// The whole row is copied (at `copy[full_at..]`); `process` runs on it if there is one.
    Full { full_at: usize },
}

/// Whether `ids` is a usable mask for a vocabulary of `vocab`: strictly increasing, in range.
fn valid_mask(ids: &[u32], vocab: usize) -> bool {
    ids.windows(2).all(|w| w[0] < w[1]) && ids.last().is_none_or(|&l| (l as usize) < vocab)
}

/// Picks the next token of every row of `logits` (`[n, vocab]`): row `ri` belongs to sequence
/// `rows[ri]`, whose tokens so far are `generated[rows[ri]]`, processor `processors[..]` and
/// sampler `samplers[..]`. With `raw`, each row's unprocessed logits are appended to
/// `raw[rows[ri]]` (tests). Returns one token per row.
pub fn pick_tokens(
    path: PickPath,
    logits: &Tensor,
    rows: &[usize],
    generated: &[Vec<u32>],
    processors: &mut [Option<&mut dyn LogitsProcessor>],
    samplers: &mut [Sampler],
    mut raw: Option<&mut [Vec<Vec<f32>>]>,
) -> Result<Vec<u32>> {
    let (n, vocab) = logits.dims2()?;
    if n != rows.len() {
        candle_core::bail!("{n} logits rows for {} sequences", rows.len());
    }
    let logits = logits.to_dtype(DType::F32)?;
    if path == PickPath::Host {
        let host = logits.to_vec2::<f32>()?;
        let mut out = Vec::with_capacity(n);
        for (mut row, &s) in host.into_iter().zip(rows) {
            if let Some(raw) = raw.as_deref_mut() {
                raw[s].push(row.clone());
            }
            if let Some(p) = processors[s].as_deref_mut() {
                p.process(&generated[s], &mut row);
            }
            out.push(samplers[s].pick(&row));
        }
        return Ok(out);
    }

    // Device: plan every row, then one gather / arg-max / row copy, then one host copy.
    let mut idx: Vec<u32> = Vec::new();
    let mut plans = Vec::with_capacity(n);
    let mut full_rows = Vec::new();
    let mut need_argmax = false;
    for (ri, &s) in rows.iter().enumerate() {
        let mut plan = None;
        if raw.is_none() {
            let allowed = match processors[s].as_deref_mut() {
                None => Some(Allowed::Any),
                Some(p) => p.allowed(&generated[s]),
            };
            let base = (ri * vocab) as u32;
            plan = match allowed {
                Some(Allowed::Any) if samplers[s].is_greedy() && vocab <= MAX_F32_EXACT => {
                    need_argmax = true;
                    Some(RowPlan::Argmax)
                }
                Some(Allowed::Only(ids)) if valid_mask(ids, vocab) => {
                    let start = idx.len();
                    idx.extend(ids.iter().map(|&t| base + t));
                    Some(RowPlan::Gathered {
                        start,
                        len: ids.len(),
                        base,
                    })
                }
                _ => None,
            };
        }
        plans.push(plan.unwrap_or_else(|| {
            full_rows.push(ri);
            RowPlan::Full { full_at: 0 }
        }));
    }
    if n * vocab > u32::MAX as usize && !idx.is_empty() {
        candle_core::bail!("{n} x {vocab} logits do not fit u32 gather indices");
    }
    let mut parts: Vec<Tensor> = Vec::new();
    if !idx.is_empty() {
        let i = Tensor::new(idx.as_slice(), logits.device())?;
        parts.push(logits.flatten_all()?.index_select(&i, 0)?);
    }
    let argmax_at = idx.len();
    if need_argmax {
        parts.push(logits.argmax(D::Minus1)?.to_dtype(DType::F32)?);
    }
    let mut at = argmax_at + if need_argmax { n } else { 0 };
    for &ri in &full_rows {
        parts.push(logits.get(ri)?);
        plans[ri] = RowPlan::Full { full_at: at };
        at += vocab;
    }
    let copy: Vec<f32> = match parts.len() {
        0 => Vec::new(),
        1 => parts[0].to_vec1()?,
        _ => Tensor::cat(&parts, 0)?.to_vec1()?,
    };

    let mut out = Vec::with_capacity(n);
    for (ri, &s) in rows.iter().enumerate() {
        let tok = match plans[ri] {
            RowPlan::Gathered { start, len, base } => {
                if len == 0 {
                    0 // as the host path: an all -inf row arg-maxes to 0
                } else {
                    let j = samplers[s].pick(&copy[start..start + len]) as usize;
                    idx[start + j] - base
                }
            }
            RowPlan::Argmax => copy[argmax_at + ri] as u32,
            RowPlan::Full { full_at } => {
                let mut row = copy[full_at..full_at + vocab].to_vec();
                if let Some(raw) = raw.as_deref_mut() {
                    raw[s].push(row.clone());
                }
                if let Some(p) = processors[s].as_deref_mut() {
                    p.process(&generated[s], &mut row);
                }
                samplers[s].pick(&row)
            }
        };
        out.push(tok);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::generation::{Rng, Sampling};
    use candle_core::Device;

    #[test]
    fn the_path_follows_the_device() {
        assert_eq!(PickPath::for_location(DeviceLocation::Cpu), PickPath::Host);
        assert_eq!(
            PickPath::for_location(DeviceLocation::Cuda { gpu_id: 0 }),
            PickPath::Device
        );
        assert_eq!(
            PickPath::for_location(DeviceLocation::Metal { gpu_id: 1 }),
            PickPath::Device
        );
    }

    #[test]
    fn masks_must_be_sorted_and_in_range() {
        assert!(valid_mask(&[], 10));
        assert!(valid_mask(&[0, 3, 9], 10));
        assert!(!valid_mask(&[0, 10], 10));
        assert!(!valid_mask(&[3, 3], 10));
        assert!(!valid_mask(&[4, 2], 10));
    }

    /// A mask processor (`allowed`) and an opaque one (`process` only), with the same effect.
    struct Mask {
        ids: Vec<u32>,
        opaque: bool,
    }

    impl LogitsProcessor for Mask {
        fn process(&mut self, _: &[u32], logits: &mut [f32]) {
            for (i, l) in logits.iter_mut().enumerate() {
                if self.ids.binary_search(&(i as u32)).is_err() {
                    *l = f32::NEG_INFINITY;
                }
            }
        }
        fn allowed(&mut self, _: &[u32]) -> Option<Allowed<'_>> {
            (!self.opaque).then_some(Allowed::Only(&self.ids))
        }
    }

    /// The device path (run here on the CPU backend) picks what the host path picks, for masks,
    /// opaque processors, none, greedy and seeded sampling, and raw logits.
    #[test]
    fn device_path_picks_as_the_host_path() {
        let dev = Device::Cpu;
        let (n, vocab) = (4usize, 300usize);
        let mut rng = Rng::new(3);
        let data: Vec<f32> = (0..n * vocab)
            .map(|_| (rng.next_f64() * 8.0 - 4.0) as f32)
            .collect();
        let logits = Tensor::from_vec(data, (n, vocab), &dev).unwrap();
        let sample = Sampling::Sample {
            temperature: 0.8,
            top_p: 0.9,
            seed: 5,
        };
        for sampling in [Sampling::Greedy, sample] {
            for keep_raw in [false, true] {
                let mut got = Vec::new();
                let mut raws = Vec::new();
                for path in [PickPath::Host, PickPath::Device] {
                    let mut procs_owned = [
                        Some(Mask {
                            ids: vec![3, 17, 18, 250],
                            opaque: false,
                        }),
                        Some(Mask {
                            ids: vec![5, 6, 7],
                            opaque: true,
                        }),
                        None,
                        Some(Mask {
                            ids: vec![],
                            opaque: false,
                        }),
                    ];
                    let mut procs: Vec<Option<&mut dyn LogitsProcessor>> = procs_owned
                        .iter_mut()
                        .map(|p| p.as_mut().map(|p| p as &mut dyn LogitsProcessor))
                        .collect();
                    let mut samplers: Vec<Sampler> =
                        (0..n).map(|_| Sampler::new(&sampling)).collect();
                    // Rows in another order than the sequences, as after retiring rows.
                    let rows = [2usize, 0, 3, 1];
                    let generated = vec![vec![1u32]; n];
                    let mut raw = vec![Vec::new(); n];
                    let mut toks = Vec::new();
                    for _ in 0..3 {
                        toks.push(
                            pick_tokens(
                                path,
                                &logits,
                                &rows,
                                &generated,
                                &mut procs,
                                &mut samplers,
                                keep_raw.then_some(raw.as_mut_slice()),
                            )
                            .unwrap(),
                        );
                    }
                    got.push(toks);
                    raws.push(raw);
                }
                assert_eq!(got[0], got[1], "{sampling:?} raw={keep_raw}");
                assert_eq!(raws[0], raws[1]);
                // Masks are respected: row 1 is sequence 0 (mask 3, 17, 18, 250).
                assert!([3, 17, 18, 250].contains(&got[1][0][1]));
                assert!([5, 6, 7].contains(&got[1][0][3]));
                assert_eq!(got[1][0][2], 0, "an empty mask picks 0, as the host path");
            }
        }
    }

    /// Whole generations on the tiny checkpoint: the device path (on the CPU backend) gives the
    /// host path's tokens, one by one and batched, with the waypoint grammar (a mask), an opaque
    /// processor, none, and seeded sampling.
    #[test]
    fn generations_match_across_paths() {
        use crate::planner::vlm::config::OutputFormat;
        use crate::planner::vlm::grammar::WaypointGrammar;
        use crate::runtime::testing::TestingHooks;
        use crate::runtime::{GenerateOptions, PreparedPrompt, Qwen25VL};
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied");
        let mut m = Qwen25VL::load(&dir, DType::F32, &Device::Cpu).unwrap();
        assert_eq!(m.pick_path(), PickPath::Host);
        let stop = m.tokenizer().token_to_id("<|im_end|>").unwrap();
        let fmt = OutputFormat {
            decimals: 1,
            x_range: [-5.0, 40.0],
            y_range: [-20.0, 20.0],
        };
        let grammar =
            WaypointGrammar::new(m.tokenizer(), &fmt, stop, m.config().text.vocab_size).unwrap();
        let img = |k: u32| {
            image::RgbImage::from_fn(112, 84, |x, y| {
                image::Rgb([
                    (x * 3 + k * 40) as u8,
                    (y * 5) as u8,
                    ((x + y + k) * 7) as u8,
                ])
            })
        };
        let prepared: Vec<PreparedPrompt> = ["Plan.", "Plan six waypoints, please."]
            .iter()
            .enumerate()
            .map(|(k, p)| m.prepare(&img(k as u32), p).unwrap())
            .collect();
        let sampled = GenerateOptions {
            sampling: Sampling::Sample {
                temperature: 0.7,
                top_p: 0.95,
                seed: 9,
            },
            ..GenerateOptions::greedy(24)
        };
        let mut runs: Vec<Vec<Vec<u32>>> = Vec::new();
        for path in [PickPath::Host, PickPath::Device] {
            m.set_pick_path(path);
            let mut toks = Vec::new();
            for opts in [GenerateOptions::greedy(24), sampled.clone()] {
                for p in &prepared {
                    // grammar (mask)
                    let mut st = grammar.start();
                    toks.push(
                        m.generate_prepared(p, &opts, Some(&mut st))
                            .unwrap()
                            .token_ids,
                    );
                    // none
                    toks.push(m.generate_prepared(p, &opts, None).unwrap().token_ids);
                    // opaque: bans token 7
                    let mut ban = |_: &[u32], l: &mut [f32]| l[7] = f32::NEG_INFINITY;
                    toks.push(
                        m.generate_prepared(p, &opts, Some(&mut ban))
                            .unwrap()
                            .token_ids,
                    );
                }
                // batched, one grammar state each
                let mut states: Vec<_> = prepared.iter().map(|_| grammar.start()).collect();
                let procs: Vec<Option<&mut dyn LogitsProcessor>> = states
                    .iter_mut()
                    .map(|s| Some(s as &mut dyn LogitsProcessor))
                    .collect();
                let refs: Vec<&PreparedPrompt> = prepared.iter().collect();
                for g in m.generate_prepared_batch(&refs, &opts, procs).unwrap() {
                    toks.push(g.token_ids);
                }
            }
            runs.push(toks);
        }
        assert_eq!(runs[0], runs[1]);
        // The grammar runs finish with the stop token (24 tokens suffice for 1 decimal).
        assert!(runs[1][0].contains(&stop) || runs[1][0].len() == 24);
    }
}
