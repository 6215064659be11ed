//! PCA of BEV features to RGB (paper, section 3.1: "high-dimensional BEV tensors are
//! dimensionally reduced via PCA, projecting the most discriminative driving feature into RGB").
//!
//! Two modes:
//! - **Frozen** ([`PcaBasis`], fitted once with [`PcaBasis::fit`] on many frames, saved and
//!   loaded as safetensors): the same feature always gets the same colour, which a fine-tuned
//!   VLM relies on. This is the production mode.
//! - **Per-frame** (`project(grid, None)`): fitted on a subsample of the frame itself. Colours are
//!   only meaningful within one frame (the basis and its normalisation change from frame to
//!   frame); useful for inspection and when no basis has been fitted yet.
//!
//! Numerics: the covariance of the (strided, deterministic) pixel sample is accumulated in `f64`
//! from centred data; the top three eigenvectors come from Lanczos iteration with full
//! re-orthogonalisation on the `C x C` covariance (`C` up to 1024) and an implicit-QL solve of the
//! small tridiagonal matrix, with a residual-based convergence check. Everything is
//! deterministic: fixed sampling, a fixed pseudo-random start vector, a fixed sign convention.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::BevGrid;
use crate::error::{Error, Result};

/// Pixels sampled from a frame for a per-frame fit. The covariance costs `samples * C^2 / 2`
/// multiply-adds; 4096 keeps a 256-channel fit to a few milliseconds while sampling every ~10th
/// pixel of a 200 x 200 grid.
pub const PER_FRAME_SAMPLES: usize = 4096;

/// Normalisation percentiles: projections are clipped to the 1st..99th percentile before being
/// scaled to 0..255, so a few extreme cells cannot wash out the whole image.
pub const PERCENTILES: (f64, f64) = (0.01, 0.99);

/// `format` metadata value of a saved basis.
const FORMAT: &str = "bevvlm.pca_basis";
/// `version` metadata value of a saved basis; bump when the file layout or semantics change.
const VERSION: &str = "1";
/// At most this many projections per component are kept for the fit's percentiles (strided over
/// the whole sample), bounding memory for large fit sets.
const PERCENTILE_CAP: usize = 1 << 20;

/// A frozen PCA basis: `rgb_k = 255 * clamp((components[k] . (x - mean) - lo[k]) / (hi[k] - lo[k]))`.
///
/// Components are orthonormal, ordered by decreasing variance, and signed so that the entry with
/// the largest absolute value is positive (first such entry on ties): eigenvectors are only
/// defined up to sign, and a fixed convention keeps colours stable across refits. A component
/// with `hi <= lo` (no variance) maps to 0.
#[derive(Debug, Clone, PartialEq)]
pub struct PcaBasis {
    /// Per-channel mean of the fit set, `C` values.
    pub mean: Vec<f32>,
    /// Top three principal directions, `C` values each (R, G, B).
    pub components: [Vec<f32>; 3],
    /// Projection mapped to 0 (1st percentile over the fit set).
    pub lo: [f32; 3],
    /// Projection mapped to 255 (99th percentile over the fit set).
    pub hi: [f32; 3],
}

/// An RGB image of a grid's PCA projection, in the grid's own row/column orientation.
#[derive(Debug, Clone, PartialEq)]
pub struct PcaImage {
    pub rows: usize,
    pub cols: usize,
    /// `rows * cols * 3` bytes, row-major, RGB = components 0, 1, 2.
    pub rgb: Vec<u8>,
    /// Fraction of this frame's total variance (sum over channels) along each component.
    pub explained_variance: [f32; 3],
    /// Whether a frozen basis was used (false: per-frame PCA).
    pub frozen: bool,
}

impl PcaBasis {
    /// Number of feature channels the basis expects.
    pub fn channels(&self) -> usize {
        self.mean.len()
    }

    /// Fits a basis on up to `samples_per_grid` pixels of each grid (evenly strided, so the
    /// result is deterministic; `usize::MAX` takes every pixel) and returns it with the
    /// fraction of the fit set's total variance each component explains.
    ///
    /// All grids must have the same channel count. `lo` / `hi` are the 1st / 99th percentiles of
    /// the fit set's projections.
    pub fn fit<'a>(
        grids: impl IntoIterator<Item = &'a BevGrid>,
        samples_per_grid: usize,
    ) -> Result<(PcaBasis, [f32; 3])> {
        let grids: Vec<&BevGrid> = grids.into_iter().collect();
        let Some(first) = grids.first() else {
            return Err(Error::invalid("grids", "no grids to fit a PCA basis on"));
        };
        if samples_per_grid == 0 {
            return Err(Error::invalid("samples_per_grid", "must be > 0"));
        }
        let c = first.channels;
        for (i, g) in grids.iter().enumerate() {
            check_grid(g, &format!("grids[{i}]"))?;
            if g.channels != c {
                return Err(Error::invalid(
                    format!("grids[{i}]"),
                    format!("has {} channels, grids[0] has {c}", g.channels),
                ));
            }
        }
        let fitted = fit_core(&grids, samples_per_grid);
        let mean: Vec<f32> = fitted.mean.iter().map(|&v| v as f32).collect();
        let components = fitted
            .components
            .clone()
            .map(|v| v.iter().map(|&x| x as f32).collect::<Vec<f32>>());

        // Percentiles of the fit set's projections (strided subset when it is very large).
        let total: usize = grids
            .iter()
            .map(|g| sample_count(g.rows * g.cols, samples_per_grid))
            .sum();
        let stride = total.div_ceil(PERCENTILE_CAP).max(1);
        let mut proj: [Vec<f32>; 3] = Default::default();
        let mut k = 0usize;
        for g in &grids {
            for p in sample_indices(g.rows * g.cols, samples_per_grid) {
                if k % stride == 0 {
                    let x = &g.data[p * c..(p + 1) * c];
                    for (comp, out) in components.iter().zip(proj.iter_mut()) {
                        out.push(centred_dot(x, &mean, comp));
                    }
                }
                k += 1;
            }
        }
        let mut lo = [0f32; 3];
        let mut hi = [0f32; 3];
        for i in 0..3 {
            (lo[i], hi[i]) = percentiles(&mut proj[i]);
        }
        let ev = fitted.explained();
        Ok((
            PcaBasis {
                mean,
                components,
                lo,
                hi,
            },
            ev,
        ))
    }

    /// Checks shapes and finiteness (what [`PcaBasis::load`] guarantees).
    pub fn validate(&self) -> Result<()> {
        let c = self.mean.len();
        let bad = |reason: String| Err(Error::Internal(format!("PCA basis: {reason}")));
        if c == 0 {
            return bad("`mean` is empty".into());
        }
        for (k, comp) in self.components.iter().enumerate() {
            if comp.len() != c {
                return bad(format!(
                    "component {k} has {} values, `mean` has {c}",
                    comp.len()
                ));
            }
        }
        let all = self
            .mean
            .iter()
            .chain(self.components.iter().flatten())
            .chain(&self.lo)
            .chain(&self.hi);
        if let Some(v) = all.into_iter().find(|v| !v.is_finite()) {
            return bad(format!("contains a non-finite value ({v})"));
        }
        for k in 0..3 {
            if self.lo[k] > self.hi[k] {
                return bad(format!(
                    "lo[{k}] = {} is above hi[{k}] = {}",
                    self.lo[k], self.hi[k]
                ));
            }
        }
        Ok(())
    }

    /// Serialises to safetensors bytes: `mean` `[C]`, `components` `[3, C]`, `lo` `[3]`, `hi`
    /// `[3]` (all F32) and metadata `format`, `version`, `channels` and, when given,
    /// `explained_variance` (a JSON array of the fit's fractions).
    pub fn to_safetensors(&self, explained_variance: Option<[f32; 3]>) -> Result<Vec<u8>> {
        self.validate()?;
        let c = self.channels();
        let bytes = |v: &mut dyn Iterator<Item = &f32>| -> Vec<u8> {
            v.flat_map(|x| x.to_le_bytes()).collect()
        };
        let mean = bytes(&mut self.mean.iter());
        let comps = bytes(&mut self.components.iter().flatten());
        let lo = bytes(&mut self.lo.iter());
        let hi = bytes(&mut self.hi.iter());
        let view = |shape: Vec<usize>, data: &[u8]| {
            TensorView::new(Dtype::F32, shape, data)
                .map_err(|e| Error::Internal(format!("PCA basis: {e}")))
        };
        let tensors = vec![
            ("mean", view(vec![c], &mean)?),
            ("components", view(vec![3, c], &comps)?),
            ("lo", view(vec![3], &lo)?),
            ("hi", view(vec![3], &hi)?),
        ];
        let mut meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("version".to_string(), VERSION.to_string()),
            ("channels".to_string(), c.to_string()),
        ]);
        if let Some(ev) = explained_variance {
            meta.insert(
                "explained_variance".to_string(),
                serde_json::to_string(&ev).map_err(|e| Error::Internal(e.to_string()))?,
            );
        }
        safetensors::serialize(tensors, Some(meta))
            .map_err(|e| Error::Internal(format!("PCA basis: serialising: {e}")))
    }

    /// Parses [`PcaBasis::to_safetensors`] bytes; validates the format tag, tensor names, dtypes,
    /// shapes and finiteness. Returns the stored explained variance when present.
    pub fn from_safetensors(bytes: &[u8]) -> Result<(PcaBasis, Option<[f32; 3]>)> {
        let bad = |reason: String| Error::Internal(format!("PCA basis: {reason}"));
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        match meta.get("format").map(String::as_str) {
            Some(FORMAT) => {}
            other => {
                return Err(bad(format!(
                    "metadata `format` is {other:?}, expected {FORMAT:?}"
                )));
            }
        }
        match meta.get("version").map(String::as_str) {
            Some(VERSION) => {}
            other => {
                return Err(bad(format!(
                    "metadata `version` is {other:?}, this build reads {VERSION:?}"
                )));
            }
        }
        let read = |name: &str| -> Result<(Vec<usize>, Vec<f32>)> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("missing tensor `{name}`")))?;
            if t.dtype() != Dtype::F32 {
                return Err(bad(format!(
                    "tensor `{name}` is {:?}, expected F32",
                    t.dtype()
                )));
            }
            let vals = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            Ok((t.shape().to_vec(), vals))
        };
        let (ms, mean) = read("mean")?;
        let (cs, comps) = read("components")?;
        let (ls, lo) = read("lo")?;
        let (hs, hi) = read("hi")?;
        let c = match ms[..] {
            [c] if c > 0 => c,
            _ => return Err(bad(format!("tensor `mean` has shape {ms:?}, expected [C > 0]"))),
        };
        if cs != [3, c] {
            return Err(bad(format!(
                "tensor `components` has shape {cs:?}, expected [3, {c}]"
            )));
        }
        for (name, s) in [("lo", &ls), ("hi", &hs)] {
            if s[..] != [3] {
                return Err(bad(format!("tensor `{name}` has shape {s:?}, expected [3]")));
            }
        }
        let basis = PcaBasis {
            mean,
            components: std::array::from_fn(|k| comps[k * c..(k + 1) * c].to_vec()),
            lo: [lo[0], lo[1], lo[2]],
            hi: [hi[0], hi[1], hi[2]],
        };
        basis.validate()?;
        let ev = match meta.get("explained_variance") {
            None => None,
            Some(s) => Some(serde_json::from_str::<[f32; 3]>(s).map_err(|e| {
                bad(format!("metadata `explained_variance` is not [f, f, f]: {e}"))
            })?),
        };
        Ok((basis, ev))
    }

    /// Writes the basis as a safetensors file (no explained variance in the metadata).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        self.save_with_explained_variance(path, None)
    }

    /// Writes the basis as a safetensors file, recording the fit's explained variance.
    pub fn save_with_explained_variance(
        &self,
        path: impl AsRef<Path>,
        explained_variance: Option<[f32; 3]>,
    ) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.to_safetensors(explained_variance)?;
        std::fs::write(path, bytes)
            .map_err(|e| Error::io(format!("writing PCA basis {}", path.display()), e))
    }

    /// Reads and validates a basis written by [`PcaBasis::save`].
    pub fn load(path: impl AsRef<Path>) -> Result<PcaBasis> {
        Ok(Self::load_with_explained_variance(path)?.0)
    }

    /// Like [`PcaBasis::load`], also returning the recorded explained variance, if any.
    pub fn load_with_explained_variance(
        path: impl AsRef<Path>,
    ) -> Result<(PcaBasis, Option<[f32; 3]>)> {
        let path = path.as_ref();
        let bytes = std::fs::read(path)
            .map_err(|e| Error::io(format!("reading PCA basis {}", path.display()), e))?;
        Self::from_safetensors(&bytes).map_err(|e| match e {
            Error::Internal(m) => Error::Internal(format!("{}: {m}", path.display())),
            e => e,
        })
    }
}

/// Projects `grid` to RGB.
///
/// With a frozen `basis`, its mean, components and `lo..hi` ranges are used as they are
/// (`bev.shape` error on a channel-count mismatch). Without one, a basis is fitted on
/// [`PER_FRAME_SAMPLES`] pixels of this frame and normalised by this frame's percentiles
/// (`frozen = false`).
///
/// `explained_variance[k]` is, in both modes, the variance of this frame's pixels along
/// component `k` divided by the frame's total variance (sum over channels), i.e. how much of
/// *this* frame the image shows.
pub fn project(grid: &BevGrid, basis: Option<&PcaBasis>) -> Result<PcaImage> {
    check_grid(grid, "bev")?;
    let c = grid.channels;
    let n = grid.rows * grid.cols;
    let owned;
    let (b, frozen) = match basis {
        Some(b) => {
            if b.channels() != c {
                return Err(Error::invalid(
                    "bev.shape",
                    format!(
                        "tensor has {c} channels but the frozen PCA basis expects {} channels",
                        b.channels()
                    ),
                ));
            }
            (b, true)
        }
        None => {
            let f = fit_core(&[grid], PER_FRAME_SAMPLES);
            owned = PcaBasis {
                mean: f.mean.iter().map(|&v| v as f32).collect(),
                components: f.components.map(|v| v.iter().map(|&x| x as f32).collect()),
                lo: [0.0; 3],
                hi: [0.0; 3],
            };
            (&owned, false)
        }
    };

    let mut proj = vec![0f32; 3 * n];
    let stats = project_all(grid, b, &mut proj);
    let total = stats.total_variance();
    let mut explained = [0f32; 3];
    for (k, e) in explained.iter_mut().enumerate() {
        let m = stats.proj_sum[k] / n as f64;
        let var = (stats.proj_sq[k] / n as f64 - m * m).max(0.0);
        *e = if total > 0.0 {
            (var / total).min(1.0) as f32
        } else {
            0.0
        };
    }

    let (lo, hi) = if frozen {
        (b.lo, b.hi)
    } else {
        let mut lo = [0f32; 3];
        let mut hi = [0f32; 3];
        let mut tmp = Vec::with_capacity(n);
        for k in 0..3 {
            tmp.clear();
            tmp.extend(proj.iter().skip(k).step_by(3));
            (lo[k], hi[k]) = percentiles(&mut tmp);
        }
        (lo, hi)
    };
    let mut scale = [0f32; 3];
    for k in 0..3 {
        scale[k] = if hi[k] > lo[k] {
            255.0 / (hi[k] - lo[k])
        } else {
            0.0
        };
    }
    let rgb = proj
        .chunks_exact(3)
        .flat_map(|p| {
            std::array::from_fn::<u8, 3, _>(|k| {
                ((p[k] - lo[k]) * scale[k]).clamp(0.0, 255.0).round() as u8
            })
        })
        .collect();
    Ok(PcaImage {
        rows: grid.rows,
        cols: grid.cols,
        rgb,
        explained_variance: explained,
        frozen,
    })
}

/// Grids built in code (not through `tensor::decode`) can be inconsistent; never index out of
/// bounds on them.
fn check_grid(g: &BevGrid, field: &str) -> Result<()> {
    let n = g
        .rows
        .checked_mul(g.cols)
        .and_then(|p| p.checked_mul(g.channels));
    if g.channels == 0 || n != Some(g.data.len()) {
        return Err(Error::invalid(
            format!("{field}.shape"),
            format!(
                "{} x {} x {} does not match {} values",
                g.rows,
                g.cols,
                g.channels,
                g.data.len()
            ),
        ));
    }
    Ok(())
}

/// How many pixels `sample_indices` yields.
fn sample_count(n: usize, per_grid: usize) -> usize {
    n.min(per_grid)
}

/// `min(n, k)` pixel indices evenly strided over `0..n` (`i * n / k`): deterministic, and a
/// non-integer step avoids sampling only a few columns of the grid.
fn sample_indices(n: usize, k: usize) -> impl Iterator<Item = usize> {
    let k = sample_count(n, k);
    (0..k).map(move |i| ((i as u128 * n as u128) / k as u128) as usize)
}

/// `(lo, hi)` percentiles ([`PERCENTILES`]) of `v` (reordered in place); `(0, 0)` when empty.
fn percentiles(v: &mut [f32]) -> (f32, f32) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let n = v.len();
    let at = |q: f64| ((q * (n - 1) as f64).round() as usize).min(n - 1);
    let (il, ih) = (at(PERCENTILES.0), at(PERCENTILES.1));
    let lo = *v.select_nth_unstable_by(il, f32::total_cmp).1;
    let hi = *v.select_nth_unstable_by(ih, f32::total_cmp).1;
    (lo, hi)
}

/// `comp . (x - mean)` with 8 independent lanes (vectorises without fast-math).
fn centred_dot(x: &[f32], mean: &[f32], comp: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (xc, xr) = x.split_at(x.len() / 8 * 8);
    let (mc, mr) = mean.split_at(xc.len());
    let (cc, cr) = comp.split_at(xc.len());
    for ((x, m), w) in xc
        .chunks_exact(8)
        .zip(mc.chunks_exact(8))
        .zip(cc.chunks_exact(8))
    {
        for l in 0..8 {
            acc[l] += (x[l] - m[l]) * w[l];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for ((x, m), w) in xr.iter().zip(mr).zip(cr) {
        s += (x - m) * w;
    }
    s
}

/// Sums gathered in the projection pass.
struct ProjStats {
    /// Per-component sum and sum of squares of the projections.
    proj_sum: [f64; 3],
    proj_sq: [f64; 3],
    /// Sum over pixels of `|x - mean|^2`, and per-channel sums of `x - mean`.
    sq: f64,
    chan_sum: Vec<f64>,
    n: usize,
}

impl ProjStats {
    /// Total variance of the frame: `E|x - m|^2 - |E[x - m]|^2` (any `m`; the basis mean keeps
    /// the cancellation small).
    fn total_variance(&self) -> f64 {
        let n = self.n as f64;
        let bias: f64 = self.chan_sum.iter().map(|s| (s / n) * (s / n)).sum();
        (self.sq / n - bias).max(0.0)
    }
}

/// Projects every pixel onto the three components (`out`: 3 values per pixel) in one pass over
/// the grid, gathering what the explained variance needs. The inner loop runs over contiguous
/// channels with 8 independent lanes per accumulator so it vectorises; per-row `f32` partial
/// sums are flushed into `f64`.
fn project_all(grid: &BevGrid, b: &PcaBasis, out: &mut [f32]) -> ProjStats {
    let c = grid.channels;
    let split = c / 8 * 8;
    let mut stats = ProjStats {
        proj_sum: [0.0; 3],
        proj_sq: [0.0; 3],
        sq: 0.0,
        chan_sum: vec![0.0; c],
        n: grid.rows * grid.cols,
    };
    let (m, w0, w1, w2) = (
        &b.mean[..],
        &b.components[0][..],
        &b.components[1][..],
        &b.components[2][..],
    );
    let mut row_chan = vec![0f32; c];
    for (row, out_row) in grid
        .data
        .chunks_exact(grid.cols * c)
        .zip(out.chunks_exact_mut(grid.cols * 3))
    {
        row_chan.fill(0.0);
        let mut row_sq = 0f64;
        for (x, o) in row.chunks_exact(c).zip(out_row.chunks_exact_mut(3)) {
            let mut a0 = [0f32; 8];
            let mut a1 = [0f32; 8];
            let mut a2 = [0f32; 8];
            let mut aq = [0f32; 8];
            for (((((x, m), w0), w1), w2), rc) in x[..split]
                .chunks_exact(8)
                .zip(m[..split].chunks_exact(8))
                .zip(w0[..split].chunks_exact(8))
                .zip(w1[..split].chunks_exact(8))
                .zip(w2[..split].chunks_exact(8))
                .zip(row_chan[..split].chunks_exact_mut(8))
            {
                for l in 0..8 {
                    let d = x[l] - m[l];
                    a0[l] += d * w0[l];
                    a1[l] += d * w1[l];
                    a2[l] += d * w2[l];
                    aq[l] += d * d;
                    rc[l] += d;
                }
            }
            let mut p = [a0, a1, a2].map(|a| a.iter().sum::<f32>());
            let mut q: f32 = aq.iter().sum();
            for j in split..c {
                let d = x[j] - m[j];
                p[0] += d * w0[j];
                p[1] += d * w1[j];
                p[2] += d * w2[j];
                q += d * d;
                row_chan[j] += d;
            }
            o.copy_from_slice(&p);
            row_sq += q as f64;
            for k in 0..3 {
                stats.proj_sum[k] += p[k] as f64;
                stats.proj_sq[k] += (p[k] as f64) * (p[k] as f64);
            }
        }
        stats.sq += row_sq;
        for (s, r) in stats.chan_sum.iter_mut().zip(&row_chan) {
            *s += *r as f64;
        }
    }
    stats
}

/// Result of a fit, in `f64`.
struct Fitted {
    mean: Vec<f64>,
    components: [Vec<f64>; 3],
    eigenvalues: [f64; 3],
    trace: f64,
}

impl Fitted {
    fn explained(&self) -> [f32; 3] {
        self.eigenvalues.map(|l| {
            if self.trace > 0.0 {
                (l / self.trace).clamp(0.0, 1.0) as f32
            } else {
                0.0
            }
        })
    }
}

/// Samples per Gram block: products are summed in `f32` over one block (64 terms, so the
/// rounding error stays at the `f32` level of one short sum) and the block sums are accumulated
/// in `f64`. Blocking turns `samples` passes over the `C x C` matrix into `samples / 64`, which
/// is what makes `C = 512` affordable.
const GRAM_BLOCK: usize = 64;

/// Mean, covariance and top-3 eigenvectors of the strided sample of `grids`. Callers have
/// checked that all grids are consistent and share the channel count.
fn fit_core(grids: &[&BevGrid], per_grid: usize) -> Fitted {
    let c = grids[0].channels;
    let samples = || {
        grids.iter().flat_map(move |g| {
            sample_indices(g.rows * g.cols, per_grid).map(move |p| &g.data[p * c..(p + 1) * c])
        })
    };
    // Pass 1: the mean, so the Gram pass works on centred data (no catastrophic cancellation
    // for features with a large offset).
    let mut sum = vec![0f64; c];
    let mut n = 0usize;
    for x in samples() {
        for (s, v) in sum.iter_mut().zip(x) {
            *s += *v as f64;
        }
        n += 1;
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n.max(1) as f64).collect();
    let mean32: Vec<f32> = mean.iter().map(|&m| m as f32).collect();

    // Pass 2: blocked Gram matrix of the centred samples (upper triangle), channel-major blocks
    // so each entry is a contiguous dot product.
    let mut gram = vec![0f64; c * c];
    let mut dsum = vec![0f64; c];
    let mut block = vec![[0f32; GRAM_BLOCK]; c];
    let mut nb = 0;
    for x in samples() {
        for ((row, v), m) in block.iter_mut().zip(x).zip(&mean32) {
            row[nb] = v - m;
        }
        nb += 1;
        if nb == GRAM_BLOCK {
            gram_block(&block, &mut gram, &mut dsum);
            nb = 0;
        }
    }
    if nb > 0 {
        for row in block.iter_mut() {
            row[nb..].fill(0.0);
        }
        gram_block(&block, &mut gram, &mut dsum);
    }
    // Covariance (population): G / n - dbar dbar^T, dbar being the (tiny) residual mean of the
    // f32-centred data. Mirror into a full symmetric matrix for the row-wise mat-vec.
    let nf = n.max(1) as f64;
    let dbar: Vec<f64> = dsum.iter().map(|s| s / nf).collect();
    for i in 0..c {
        for j in i..c {
            let v = gram[i * c + j] / nf - dbar[i] * dbar[j];
            gram[i * c + j] = v;
            gram[j * c + i] = v;
        }
    }
    let trace: f64 = (0..c).map(|i| gram[i * c + i].max(0.0)).sum();
    let (components, eigenvalues) = top3_eigen(&gram, c);
    let mean = mean.iter().zip(&dbar).map(|(m, d)| m + d).collect();
    Fitted {
        mean,
        components,
        eigenvalues,
        trace,
    }
}

/// Adds one block's Gram matrix (upper triangle) to `gram` and its row sums to `dsum`. Four
/// columns at a time share each load of row `i`.
fn gram_block(block: &[[f32; GRAM_BLOCK]], gram: &mut [f64], dsum: &mut [f64]) {
    let c = block.len();
    for (i, a) in block.iter().enumerate() {
        dsum[i] += a.iter().map(|&v| v as f64).sum::<f64>();
        let g = &mut gram[i * c..(i + 1) * c];
        let mut j = i;
        while j + 4 <= c {
            let d = dot4(a, &block[j], &block[j + 1], &block[j + 2], &block[j + 3]);
            for (k, v) in d.iter().enumerate() {
                g[j + k] += *v as f64;
            }
            j += 4;
        }
        while j < c {
            let d = dot4(a, &block[j], &block[j], &block[j], &block[j]);
            g[j] += d[0] as f64;
            j += 1;
        }
    }
}

#[inline(always)]
fn dot4(
    a: &[f32; GRAM_BLOCK],
    b0: &[f32; GRAM_BLOCK],
    b1: &[f32; GRAM_BLOCK],
    b2: &[f32; GRAM_BLOCK],
    b3: &[f32; GRAM_BLOCK],
) -> [f32; 4] {
    let mut acc = [[0f32; 8]; 4];
    for k in (0..GRAM_BLOCK).step_by(8) {
        for l in 0..8 {
            let x = a[k + l];
            acc[0][l] += x * b0[k + l];
            acc[1][l] += x * b1[k + l];
            acc[2][l] += x * b2[k + l];
            acc[3][l] += x * b3[k + l];
        }
    }
    acc.map(|v| v.iter().sum())
}

/// Deterministic pseudo-random numbers in `[-1, 1)` (SplitMix64), for Lanczos start vectors.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

fn dot64(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0f64; 4];
    let split = a.len() / 4 * 4;
    for (x, y) in a[..split].chunks_exact(4).zip(b[..split].chunks_exact(4)) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = acc[0] + acc[1] + (acc[2] + acc[3]);
    for (x, y) in a[split..].iter().zip(&b[split..]) {
        s += x * y;
    }
    s
}

/// Subtracts from `w` its projection on every (orthonormal) vector of `q`, twice
/// ("twice is enough": one classical Gram-Schmidt pass loses orthogonality in floating point).
fn reorthogonalise(w: &mut [f64], q: &[Vec<f64>]) {
    for _ in 0..2 {
        for qi in q {
            let h = dot64(qi, w);
            for (x, y) in w.iter_mut().zip(qi) {
                *x -= h * y;
            }
        }
    }
}

/// Largest Krylov dimension Lanczos may build. Well-separated top eigenvalues converge in a few
/// dozen steps; the cap bounds the cost for adversarial, clustered spectra (the Ritz vectors are
/// then still the best the subspace offers).
const KRYLOV_MAX: usize = 192;
/// Relative residual `|A v - theta v| / theta_max` at which a Ritz pair counts as converged.
const LANCZOS_TOL: f64 = 1e-9;

/// Top three eigenpairs (descending) of the symmetric `c x c` matrix `a` (row-major): Lanczos
/// with full re-orthogonalisation, restarted with a fresh orthogonal vector on breakdown (an
/// invariant subspace, e.g. rank-deficient data), converged when the three largest Ritz pairs
/// have residual `|beta * s_last|` below [`LANCZOS_TOL`] relative to the largest. For `c < 3` the
/// missing components are zero vectors with eigenvalue 0. Signs follow the largest-entry-positive
/// convention of [`PcaBasis`].
fn top3_eigen(a: &[f64], c: usize) -> ([Vec<f64>; 3], [f64; 3]) {
    let kmax = c.min(KRYLOV_MAX);
    let mut rng = SplitMix(0x5EED_BE57_0000_0001);
    let anorm = (0..c).map(|i| a[i * c + i].abs()).fold(0.0, f64::max);
    let fresh = |rng: &mut SplitMix, q: &[Vec<f64>]| -> Option<Vec<f64>> {
        // A new direction orthogonal to the basis; a few tries cover unlucky draws.
        for _ in 0..4 {
            let mut v: Vec<f64> = (0..c).map(|_| rng.next()).collect();
            reorthogonalise(&mut v, q);
            let nrm = dot64(&v, &v).sqrt();
            if nrm > 1e-8 {
                v.iter_mut().for_each(|x| *x /= nrm);
                return Some(v);
            }
        }
        None
    };
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(kmax);
    let mut alpha: Vec<f64> = Vec::with_capacity(kmax);
    let mut beta: Vec<f64> = Vec::with_capacity(kmax);
    let mut next = fresh(&mut rng, &q);
    let mut w = vec![0f64; c];
    let mut result: Option<(Vec<f64>, Vec<f64>)> = None;
    let mut next_check = 8;
    while let Some(qj) = next.take() {
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = dot64(&a[i * c..(i + 1) * c], &qj);
        }
        let aj = dot64(&qj, &w);
        q.push(qj);
        reorthogonalise(&mut w, &q);
        alpha.push(aj);
        let b = dot64(&w, &w).sqrt();
        let m = q.len();
        let last = m == kmax;
        let breakdown = b <= 1e-12 * anorm.max(f64::MIN_POSITIVE);
        if last || m >= next_check {
            next_check = m + (m / 2).max(8);
            let (theta, z) = tridiagonal_eigen(&alpha, &beta);
            let order = descending(&theta);
            let top = &order[..3.min(m)];
            let scale = theta[order[0]].abs().max(f64::MIN_POSITIVE);
            let converged = breakdown
                || top
                    .iter()
                    .all(|&i| (b * z[(m - 1) * m + i]).abs() <= LANCZOS_TOL * scale);
            if last || (m >= 3.min(c) && converged) {
                result = Some((theta, z));
                break;
            }
        }
        if breakdown {
            next = fresh(&mut rng, &q);
            beta.push(0.0);
        } else {
            next = Some(w.iter().map(|x| x / b).collect());
            beta.push(b);
        }
        if next.is_none() {
            // The basis spans everything reachable: solve what we have.
            break;
        }
    }
    let (theta, z) = result.unwrap_or_else(|| tridiagonal_eigen(&alpha, &beta[..alpha.len() - 1]));
    let m = alpha.len();
    let order = descending(&theta);
    let mut comps: [Vec<f64>; 3] = Default::default();
    let mut vals = [0f64; 3];
    for k in 0..3 {
        let mut v = vec![0f64; c];
        if let Some(&i) = order.get(k) {
            for (j, qj) in q.iter().enumerate() {
                let s = z[j * m + i];
                for (x, y) in v.iter_mut().zip(qj) {
                    *x += s * y;
                }
            }
            let nrm = dot64(&v, &v).sqrt();
            if nrm > 0.0 {
                v.iter_mut().for_each(|x| *x /= nrm);
            }
            vals[k] = theta[i].max(0.0);
            // Sign convention: the largest |entry| (first on ties) is positive.
            let mut best = 0;
            for (j, x) in v.iter().enumerate() {
                if x.abs() > v[best].abs() {
                    best = j;
                }
            }
            if v[best] < 0.0 {
                v.iter_mut().for_each(|x| *x = -*x);
            }
        }
        comps[k] = v;
    }
    (comps, vals)
}

/// Indices of `v` sorted by decreasing value (stable: ties keep index order).
fn descending(v: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&i, &j| v[j].total_cmp(&v[i]));
    idx
}

/// Eigen-decomposition of the symmetric tridiagonal matrix with diagonal `d` and off-diagonal
/// `e` (`e.len() == d.len() - 1`) by the implicit QL method with Wilkinson shifts (tql2 /
/// Numerical Recipes' tqli). Returns the eigenvalues (unsorted) and the eigenvectors as the
/// columns of a row-major `m x m` matrix.
fn tridiagonal_eigen(d: &[f64], e: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let n = d.len();
    let mut d = d.to_vec();
    let mut e: Vec<f64> = e.iter().copied().chain(std::iter::once(0.0)).collect();
    e.truncate(n);
    let mut z = vec![0f64; n * n];
    for i in 0..n {
        z[i * n + i] = 1.0;
    }
    for l in 0..n {
        let mut iter = 0;
        loop {
            let mut m = l;
            while m + 1 < n {
                let dd = d[m].abs() + d[m + 1].abs();
                if e[m].abs() <= f64::EPSILON * dd {
                    break;
                }
                m += 1;
            }
            if m == l {
                break;
            }
            iter += 1;
            if iter > 60 {
                // Not converging (never seen for symmetric input); keep what we have.
                break;
            }
            let mut g = (d[l + 1] - d[l]) / (2.0 * e[l]);
            let mut r = g.hypot(1.0);
            g = d[m] - d[l] + e[l] / (g + r.copysign(g));
            let (mut s, mut c, mut p) = (1.0f64, 1.0f64, 0.0f64);
            let mut i = m;
            let mut deflated = false;
            while i > l {
                i -= 1;
                let f = s * e[i];
                let b = c * e[i];
                r = f.hypot(g);
                e[i + 1] = r;
                if r == 0.0 {
                    d[i + 1] -= p;
                    e[m] = 0.0;
                    deflated = true;
                    break;
                }
                s = f / r;
                c = g / r;
                g = d[i + 1] - p;
                r = (d[i] - g) * s + 2.0 * c * b;
                p = s * r;
                d[i + 1] = g + p;
                g = c * r - b;
                for k in 0..n {
                    let zk = &mut z[k * n..(k + 1) * n];
                    let f = zk[i + 1];
                    zk[i + 1] = s * zk[i] + c * f;
                    zk[i] = c * zk[i] - s * f;
                }
            }
            if deflated {
                continue;
            }
            d[l] -= p;
            e[l] = g;
            e[m] = 0.0;
        }
    }
    (d, z)
}
