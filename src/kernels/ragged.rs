//! Ragged decode attention on the host: every sequence of a running batch keeps its own
//! key/value cache ([`HostKv`], no padding) and feeds its own number of new tokens per step
//! (one, or several with jump-forward). One call per layer applies the rotary tables to the
//! new queries and keys, appends keys and values to each sequence's cache and computes the
//! causal attention of each sequence's new queries over its own cache.
//!
//! Why not candle ops: a running batch of 8 sequences would need ~15 small tensor ops per
//! sequence and layer (split, rotate, append, attend, join), whose fixed costs exceed the
//! arithmetic on small models; and a padded common cache must be copied whenever a sequence
//! joins or leaves. Here joining and leaving copy nothing, and the work of a step is one pass.
//! Attention runs through the prefill kernel ([`super::attn::causal_rows`]: blocks of query
//! rows, `gemm` products, the vectorised softmax) for decoding rows and prompt chunks alike; a
//! sequence's numbers depend only on its own cache and feed, not on who else is in the batch.

use rayon::prelude::*;

/// One sequence's keys (rotated) and values of one layer: `[kv_heads][cap][head_dim]`, the
/// first `len` positions filled.
#[derive(Debug, Clone)]
pub struct HostKv {
    k: Vec<f32>,
    v: Vec<f32>,
    kv_heads: usize,
    head_dim: usize,
    cap: usize,
    len: usize,
}

impl HostKv {
    /// A cache of `len` positions from `k` and `v` laid out `[kv_heads][len][head_dim]`,
    /// with room for `room` more.
    pub fn from_heads(
        k: &[f32],
        v: &[f32],
        kv_heads: usize,
        len: usize,
        head_dim: usize,
        room: usize,
    ) -> Self {
        assert_eq!(k.len(), kv_heads * len * head_dim);
        assert_eq!(v.len(), k.len());
        let mut c = HostKv {
            k: Vec::new(),
            v: Vec::new(),
            kv_heads,
            head_dim,
            cap: 0,
            len: 0,
        };
        c.reserve(len + room);
        let (d, cap) = (head_dim, c.cap);
        for h in 0..kv_heads {
            let src = h * len * d..(h + 1) * len * d;
            c.k[h * cap * d..h * cap * d + len * d].copy_from_slice(&k[src.clone()]);
            c.v[h * cap * d..h * cap * d + len * d].copy_from_slice(&v[src]);
        }
        c.len = len;
        c
    }

    /// Positions cached.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Grows the capacity to at least `total` positions (doubling, so appends are amortised).
    fn reserve(&mut self, total: usize) {
        if total <= self.cap {
            return;
        }
        let cap = total.max(self.cap * 2).max(16);
        let d = self.head_dim;
        let mut k = vec![0f32; self.kv_heads * cap * d];
        let mut v = vec![0f32; self.kv_heads * cap * d];
        for h in 0..self.kv_heads {
            let n = self.len * d;
            k[h * cap * d..h * cap * d + n]
                .copy_from_slice(&self.k[h * self.cap * d..h * self.cap * d + n]);
            v[h * cap * d..h * cap * d + n]
                .copy_from_slice(&self.v[h * self.cap * d..h * self.cap * d + n]);
        }
        self.k = k;
        self.v = v;
        self.cap = cap;
    }

    #[cfg(test)]
    fn key(&self, h: usize, t: usize) -> &[f32] {
        let o = (h * self.cap + t) * self.head_dim;
        &self.k[o..o + self.head_dim]
    }

    #[cfg(test)]
    fn value(&self, h: usize, t: usize) -> &[f32] {
        let o = (h * self.cap + t) * self.head_dim;
        &self.v[o..o + self.head_dim]
    }

    /// Head `h`'s first `n` keys, `[n, head_dim]` contiguous.
    fn head_keys(&self, h: usize, n: usize) -> &[f32] {
        let o = h * self.cap * self.head_dim;
        &self.k[o..o + n * self.head_dim]
    }

    /// Head `h`'s first `n` values.
    fn head_values(&self, h: usize, n: usize) -> &[f32] {
        let o = h * self.cap * self.head_dim;
        &self.v[o..o + n * self.head_dim]
    }
}

/// Geometry of one layer's attention.
#[derive(Debug, Clone, Copy)]
pub struct Heads {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub scale: f32,
}

/// Rotate-half rotary embedding of one head vector (as `candle_nn::rotary_emb::rope`).
fn rotate(x: &[f32], cos: &[f32], sin: &[f32], out: &mut [f32]) {
    let half = x.len() / 2;
    for i in 0..half {
        let (x1, x2) = (x[i], x[i + half]);
        out[i] = x1 * cos[i] - x2 * sin[i];
        out[i + half] = x1 * sin[i] + x2 * cos[i];
    }
}

/// See the module docs. `qkv` holds the new tokens' fused projections `[T, (heads + 2 *
/// kv_heads) * head_dim]`, sequence after sequence (`segs[s]` rows each, `sum(segs) = T`);
/// `cos` / `sin` are `[T, head_dim / 2]`; `caches[s]` is sequence `s`'s cache of this layer.
/// Returns the attention output `[T, heads * head_dim]`.
pub fn attend(
    qkv: &[f32],
    cos: &[f32],
    sin: &[f32],
    segs: &[usize],
    caches: &mut [&mut HostKv],
    g: Heads,
) -> Vec<f32> {
    let (h, kvh, d) = (g.heads, g.kv_heads, g.head_dim);
    let w = (h + 2 * kvh) * d;
    let half = d / 2;
    let total: usize = segs.iter().sum();
    assert_eq!(qkv.len(), total * w, "qkv rows");
    assert_eq!(cos.len(), total * half, "rotary rows");
    assert_eq!(caches.len(), segs.len());
    let offsets: Vec<usize> = segs
        .iter()
        .scan(0, |acc, &n| {
            let o = *acc;
            *acc += n;
            Some(o)
        })
        .collect();

    // Append the new (rotated) keys and values.
    let past: Vec<usize> = caches.iter().map(|c| c.len).collect();
    caches
        .par_iter_mut()
        .zip(segs.par_iter().zip(offsets.par_iter()))
        .for_each(|(c, (&n, &off))| {
            c.reserve(c.len + n);
            let cap = c.cap;
            for i in 0..n {
                let row = &qkv[(off + i) * w..(off + i + 1) * w];
                let (cs, sn) = (
                    &cos[(off + i) * half..(off + i + 1) * half],
                    &sin[(off + i) * half..(off + i + 1) * half],
                );
                let t = c.len + i;
                for j in 0..kvh {
                    let k = &row[(h + j) * d..(h + j + 1) * d];
                    let o = (j * cap + t) * d;
                    rotate(k, cs, sn, &mut c.k[o..o + d]);
                    let v = &row[(h + kvh + j) * d..(h + kvh + j + 1) * d];
                    c.v[o..o + d].copy_from_slice(v);
                }
            }
            c.len += n;
        });

    // Attend: one task per (sequence, kv head), each for its group of query heads.
    let groups = h / kvh;
    let caches: Vec<&HostKv> = caches.iter().map(|c| &**c).collect();
    let tasks: Vec<(usize, usize)> = (0..segs.len())
        .flat_map(|s| (0..kvh).map(move |j| (s, j)))
        .collect();
    let parts: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&(s, j)| {
            let c = caches[s];
            let (n, off, p) = (segs[s], offsets[s], past[s]);
            let mut out = vec![0f32; n * groups * d];
            // Every new row of this kv head's query heads through the prefill kernel: gemm
            // products and the vectorised softmax (a dot call per key and libm `exp` per score
            // made a lone plan's decode ~1.2x slower, and were quadratic in calls for a
            // prompt chunk).
            let (keys, values) = (c.head_keys(j, p + n), c.head_values(j, p + n));
            let mut q = vec![0f32; n * d];
            for qg in 0..groups {
                let qh = j * groups + qg;
                for i in 0..n {
                    let row = &qkv[(off + i) * w..(off + i + 1) * w];
                    let (cs, sn) = (
                        &cos[(off + i) * half..(off + i + 1) * half],
                        &sin[(off + i) * half..(off + i + 1) * half],
                    );
                    rotate(
                        &row[qh * d..(qh + 1) * d],
                        cs,
                        sn,
                        &mut q[i * d..(i + 1) * d],
                    );
                }
                super::attn::causal_rows(
                    &q,
                    (n, d),
                    keys,
                    values,
                    p,
                    g.scale,
                    &mut out[qg * d..],
                    groups * d,
                );
            }
            out
        })
        .collect();
    let mut out = vec![0f32; total * h * d];
    for (&(s, j), part) in tasks.iter().zip(&parts) {
        let off = offsets[s];
        for i in 0..segs[s] {
            let dst = (off + i) * h * d + j * groups * d;
            out[dst..dst + groups * d].copy_from_slice(&part[i * groups * d..(i + 1) * groups * d]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_a_naive_causal_attention_with_joins_of_different_lengths() {
        let (h, kvh, d) = (4usize, 2usize, 8usize);
        let heads = Heads {
            heads: h,
            kv_heads: kvh,
            head_dim: d,
            scale: 0.3,
        };
        let w = (h + 2 * kvh) * d;
        let mut rng = crate::rng::SplitMix64::new(5);
        let mut rnd = |n: usize| {
            (0..n)
                .map(|_| rng.next_f64() as f32 - 0.5)
                .collect::<Vec<_>>()
        };
        // Decoding sequences (3 / 5 cached positions, then 1 and 3 new tokens) beside prompt
        // chunks (more rows than the decode kernel of `attend_host` takes): 40 rows after 5
        // cached ones, a first chunk of 20.
        let past = [3usize, 5, 5, 0];
        let segs = [1usize, 3, 40, 20];
        assert!(segs[2] > crate::kernels::cpu::MAX_QUERY_ROWS);
        let mut caches: Vec<HostKv> = past
            .iter()
            .map(|&p| {
                let (k, v) = (rnd(kvh * p * d), rnd(kvh * p * d));
                HostKv::from_heads(&k, &v, kvh, p, d, 1)
            })
            .collect();
        let before = caches.clone();
        let total: usize = segs.iter().sum();
        let qkv = rnd(total * w);
        let cos = rnd(total * d / 2);
        let sin = rnd(total * d / 2);
        let mut refs: Vec<&mut HostKv> = caches.iter_mut().collect();
        let out = attend(&qkv, &cos, &sin, &segs, &mut refs, heads);
        assert_eq!(out.len(), total * h * d);
        // Reference, element by element.
        let mut off = 0;
        for (s, &n) in segs.iter().enumerate() {
            let c = &caches[s];
            assert_eq!(c.len(), past[s] + n);
            // The cached prefix is unchanged.
            for j in 0..kvh {
                for t in 0..past[s] {
                    assert_eq!(c.key(j, t), before[s].key(j, t));
                }
            }
            for i in 0..n {
                let r = off + i;
                let row = &qkv[r * w..(r + 1) * w];
                let (cs, sn) = (
                    &cos[r * d / 2..(r + 1) * d / 2],
                    &sin[r * d / 2..(r + 1) * d / 2],
                );
                for j in 0..kvh {
                    // The new key is the rotated projection; the value is copied.
                    let mut kr = vec![0f32; d];
                    rotate(&row[(h + j) * d..(h + j + 1) * d], cs, sn, &mut kr);
                    assert_eq!(c.key(j, past[s] + i), &kr[..]);
                    assert_eq!(
                        c.value(j, past[s] + i),
                        &row[(h + kvh + j) * d..(h + kvh + j + 1) * d]
                    );
                }
                for qh in 0..h {
                    let j = qh / (h / kvh);
                    let mut q = vec![0f32; d];
                    rotate(&row[qh * d..(qh + 1) * d], cs, sn, &mut q);
                    let vis = past[s] + i + 1;
                    let sc: Vec<f64> = (0..vis)
                        .map(|t| {
                            q.iter()
                                .zip(c.key(j, t))
                                .map(|(a, b)| (*a as f64) * (*b as f64))
                                .sum::<f64>()
                                * heads.scale as f64
                        })
                        .collect();
                    let m = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = sc.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for x in 0..d {
                        let want: f64 = (0..vis).map(|t| e[t] / z * c.value(j, t)[x] as f64).sum();
                        let got = out[r * h * d + qh * d + x] as f64;
                        assert!(
                            (got - want).abs() < 1e-5,
                            "seq {s} tok {i} head {qh}: {got} vs {want}"
                        );
                    }
                }
            }
            off += n;
        }
    }

    #[test]
    fn growing_keeps_the_cached_positions() {
        let (kvh, d) = (2usize, 4usize);
        let k: Vec<f32> = (0..kvh * 3 * d).map(|i| i as f32).collect();
        let v: Vec<f32> = k.iter().map(|x| -x).collect();
        let mut c = HostKv::from_heads(&k, &v, kvh, 3, d, 0);
        let before = c.clone();
        c.reserve(100);
        assert!(c.cap >= 100);
        for j in 0..kvh {
            for t in 0..3 {
                assert_eq!(c.key(j, t), before.key(j, t));
                assert_eq!(c.value(j, t), before.value(j, t));
            }
        }
    }
}
