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
//! from shifted data (block sums of 64 products in `f32`); the top three eigenvectors come from
//! Lanczos iteration with full re-orthogonalisation on the `C x C` covariance (`C` up to 1024)
//! and an implicit-QL solve of the small tridiagonal matrix, with a residual-based convergence
//! check. Everything is deterministic: fixed sampling, a fixed pseudo-random start vector, a
//! fixed sign convention, and SSE2-only kernels ([`crate::kernels::pca`]: the same rounding on every
//! x86_64 host).

#![deny(unsafe_code)] // the SIMD loops are in `crate::kernels::pca`

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::tensor::{self, Checked};
use super::{AxisDir, BevGrid, DType, Layout};
use crate::error::{Error, Result};
use crate::kernels::pca as kernels;

mod eigen;
use eigen::{rayleigh_ritz, top3_eigen};

/// Fewest pixels a per-frame fit samples (all of them in smaller frames).
pub const PER_FRAME_SAMPLES: usize = 4096;

/// Multiply-adds (`pixels * C^2`) a per-frame fit's covariance may cost. Frames within it are
/// fitted on every pixel, so their components are exactly the top eigenvectors of the frame's
/// covariance (a 200 x 200 frame up to C = 81); larger ones on an evenly strided sample of
/// `budget / C^2` pixels (at least [`PER_FRAME_SAMPLES`]). The budget is what the 4096-pixel
/// sample of a 256-channel frame costs: a few milliseconds.
pub const PER_FRAME_GRAM_BUDGET: usize = PER_FRAME_SAMPLES * 256 * 256;

/// Pixels a per-frame fit of an `n`-pixel, `c`-channel frame uses.
pub fn per_frame_samples(n: usize, c: usize) -> usize {
    (PER_FRAME_GRAM_BUDGET / (c * c).max(1))
        .max(PER_FRAME_SAMPLES)
        .min(n)
}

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
            return Err(Error::config("grids", "no grids to fit a PCA basis on"));
        };
        if samples_per_grid == 0 {
            return Err(Error::config("samples_per_grid", "must be > 0"));
        }
        let c = first.channels;
        for (i, g) in grids.iter().enumerate() {
            check_grid(g, &format!("grids[{i}]"))?;
            if g.channels != c {
                return Err(Error::config(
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
        let w = [&components[0][..], &components[1][..], &components[2][..]];
        let mut scratch = vec![0f32; c];
        for g in &grids {
            for p in sample_indices(g, samples_per_grid) {
                if k.is_multiple_of(stride) {
                    let x = &g.data[p * c..(p + 1) * c];
                    let v = kernels::pixel(x, &mean, w, &mut scratch);
                    for (out, v) in proj.iter_mut().zip(v) {
                        out.push(v);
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
        fn view(shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>> {
            TensorView::new(Dtype::F32, shape, data)
                .map_err(|e| Error::Internal(format!("PCA basis: {e}")))
        }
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
            _ => {
                return Err(bad(format!(
                    "tensor `mean` has shape {ms:?}, expected [C > 0]"
                )));
            }
        };
        if cs != [3, c] {
            return Err(bad(format!(
                "tensor `components` has shape {cs:?}, expected [3, {c}]"
            )));
        }
        for (name, s) in [("lo", &ls), ("hi", &hs)] {
            if s[..] != [3] {
                return Err(bad(format!(
                    "tensor `{name}` has shape {s:?}, expected [3]"
                )));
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
                bad(format!(
                    "metadata `explained_variance` is not [f, f, f]: {e}"
                ))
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
/// (`bev.shape` error on a channel-count mismatch). Without one, a basis is fitted on this
/// frame (every pixel, or [`per_frame_samples`] of them in a large frame) and normalised by
/// this frame's percentiles (`frozen = false`); the three components are then re-diagonalised
/// on every pixel of the frame (Rayleigh-Ritz in their span), so they are ordered by the
/// variance the image actually shows: per-frame `explained_variance` is always descending, and
/// where the fit took every pixel the components are the top three eigenvectors of the
/// frame's covariance.
///
/// `explained_variance[k]` is, in both modes, the variance of this frame's pixels along
/// component `k` divided by the frame's total variance (sum over channels), i.e. how much of
/// *this* frame the image shows. (With a frozen basis it follows the basis's order, which
/// need not be this frame's.)
pub fn project(grid: &BevGrid, basis: Option<&PcaBasis>) -> Result<PcaImage> {
    project_impl(grid, basis).map(|(img, _)| img)
}

/// [`project`] with a frozen basis, straight from a checked tensor's little-endian bytes (any
/// dtype, HWC or CHW): the decoded `f32` grid is never materialised (CHW is transposed one
/// block of pixels at a time into a small buffer). The result is bit-identical to decoding
/// with [`tensor::decode`] and calling [`project`] (same kernel, same
/// summation order). A non-finite value is the `bev.data` error `decode` gives; a channel
/// count other than the basis's is an internal error, as in [`project`] (requests are checked
/// first).
pub fn project_raw(t: &Checked, basis: &PcaBasis) -> Result<PcaImage> {
    check_channels(t.channels, basis)?;
    let n = t.pixels();
    let mut proj = vec![0f32; 3 * n];
    let (stats, suspect) = project_all(&Pixels::Raw(t), basis, &mut proj);
    // A non-finite value makes its pixel's |d|^2 non-finite; so does a finite one large enough
    // to overflow it (which `decode` accepts), hence the exact scan before refusing.
    if suspect && let Some(e) = tensor::find_non_finite(t) {
        return Err(e);
    }
    Ok(finish(proj, &stats, basis, true, t.rows, t.cols).0)
}

/// The frozen basis (its channel count checked), or one fitted on `grid` alone; and whether
/// it was frozen.
fn basis_or_fit<'b>(
    grid: &BevGrid,
    basis: Option<&'b PcaBasis>,
) -> Result<(std::borrow::Cow<'b, PcaBasis>, bool)> {
    let (c, n) = (grid.channels, grid.rows * grid.cols);
    Ok(match basis {
        Some(b) => {
            check_channels(c, b)?;
            (std::borrow::Cow::Borrowed(b), true)
        }
        None => {
            let f = fit_core(&[grid], per_frame_samples(n, c));
            let fitted = PcaBasis {
                mean: f.mean.iter().map(|&v| v as f32).collect(),
                components: f.components.map(|v| v.iter().map(|&x| x as f32).collect()),
                lo: [0.0; 3],
                hi: [0.0; 3],
            };
            (std::borrow::Cow::Owned(fitted), false)
        }
    })
}

/// The projection as it was before the fused path (issue 16): one thread, 4-lane SSE2 sums
/// ([`kernels::pixel`]) over a decoded grid. Kept as the baseline of `benches/scene_pipeline.rs`
/// and the reference the equivalence tests compare [`project`] / [`project_raw`] with; not
/// used by the service.
#[doc(hidden)]
pub fn project_reference(grid: &BevGrid, basis: Option<&PcaBasis>) -> Result<PcaImage> {
    check_grid(grid, "bev")?;
    let c = grid.channels;
    let n = grid.rows * grid.cols;
    let (b, frozen) = basis_or_fit(grid, basis)?;
    let b: &PcaBasis = &b;
    let mut stats = ProjStats::new(c, n);
    let mut proj = vec![0f32; 3 * n];
    let m = &b.mean[..];
    let w = [
        &b.components[0][..],
        &b.components[1][..],
        &b.components[2][..],
    ];
    let mut row_chan = vec![0f32; c];
    for (row, out_row) in grid
        .data
        .chunks_exact(grid.cols * c)
        .zip(proj.chunks_exact_mut(grid.cols * 3))
    {
        row_chan.fill(0.0);
        let mut row_sq = 0f64;
        for (x, o) in row.chunks_exact(c).zip(out_row.chunks_exact_mut(3)) {
            let [p0, p1, p2, q] = kernels::pixel(x, m, w, &mut row_chan);
            let p = [p0, p1, p2];
            o.copy_from_slice(&p);
            row_sq += q as f64;
            stats.add_projection(p);
        }
        stats.add_row(row_sq, &row_chan);
    }
    Ok(finish(proj, &stats, b, frozen, grid.rows, grid.cols).0)
}

/// The frozen basis must have the tensor's channel count.
fn check_channels(c: usize, b: &PcaBasis) -> Result<()> {
    // Requests are checked against the basis by `api::check_bev_channels` first.
    if b.channels() != c {
        return Err(Error::Internal(format!(
            "bev.shape: tensor has {c} channels but the frozen PCA basis expects {} channels",
            b.channels()
        )));
    }
    Ok(())
}

/// [`project`], also returning the per-frame components (after re-diagonalisation; `None`
/// with a frozen basis).
fn project_impl(
    grid: &BevGrid,
    basis: Option<&PcaBasis>,
) -> Result<(PcaImage, Option<[Vec<f64>; 3]>)> {
    check_grid(grid, "bev")?;
    let n = grid.rows * grid.cols;
    let (b, frozen) = basis_or_fit(grid, basis)?;
    let b: &PcaBasis = &b;

    let mut proj = vec![0f32; 3 * n];
    let (stats, _) = project_all(&Pixels::Grid(grid), b, &mut proj);
    Ok(finish(proj, &stats, b, frozen, grid.rows, grid.cols))
}

/// Per-frame re-diagonalisation (when not `frozen`), explained variance and normalisation to
/// RGB of the projections `proj` (3 per pixel) of a `rows x cols` frame.
fn finish(
    mut proj: Vec<f32>,
    stats: &ProjStats,
    b: &PcaBasis,
    frozen: bool,
    rows: usize,
    cols: usize,
) -> (PcaImage, Option<[Vec<f64>; 3]>) {
    let n = rows * cols;
    let total = stats.total_variance();
    let cov = stats.covariance();
    let mut per_frame = None;
    let var = if frozen {
        [cov[0][0], cov[1][1], cov[2][2]]
    } else {
        let (vals, rot, dirs) = rayleigh_ritz(&cov, &b.components);
        per_frame = Some(dirs);
        for p in proj.chunks_exact_mut(3) {
            let q = [p[0] as f64, p[1] as f64, p[2] as f64];
            for (k, out) in p.iter_mut().enumerate() {
                *out = (rot[0][k] * q[0] + rot[1][k] * q[1] + rot[2][k] * q[2]) as f32;
            }
        }
        vals
    };
    let explained = var.map(|v| {
        if total > 0.0 {
            (v.max(0.0) / total).min(1.0) as f32
        } else {
            0.0
        }
    });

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
    let mut rgb = vec![0u8; proj.len()];
    for (o, p) in rgb.chunks_exact_mut(3).zip(proj.chunks_exact(3)) {
        for (k, o) in o.iter_mut().enumerate() {
            *o = to_byte((p[k] - lo[k]) * scale[k]);
        }
    }
    (
        PcaImage {
            rows,
            cols,
            rgb,
            explained_variance: explained,
            frozen,
        },
        per_frame,
    )
}

/// `v.clamp(0, 255).round() as u8` (round half away from zero; NaN -> 0) without the `roundf`
/// call the x86_64 baseline compiles `round` to: for `0 <= v <= 255`, `v + 0.5` is exact in
/// `f64` and truncating it is rounding half up, which is half away from zero for `v >= 0`.
#[inline]
fn to_byte(v: f32) -> u8 {
    (v.clamp(0.0, 255.0) as f64 + 0.5) as u8
}

/// Grids built in code (not through `tensor::decode`) can be inconsistent; never index out of
/// bounds on them.
fn check_grid(g: &BevGrid, field: &str) -> Result<()> {
    let n = g
        .rows
        .checked_mul(g.cols)
        .and_then(|p| p.checked_mul(g.channels));
    // Grids come from the validating decoder: a mismatch here is a bug, not bad input.
    if g.channels == 0 || n != Some(g.data.len()) {
        return Err(Error::Internal(format!(
            "{field}.shape: {} x {} x {} does not match {} values",
            g.rows,
            g.cols,
            g.channels,
            g.data.len()
        )));
    }
    Ok(())
}

/// How many pixels `sample_indices` yields.
fn sample_count(n: usize, per_grid: usize) -> usize {
    n.min(per_grid)
}

/// `min(rows * cols, k)` pixel indices (into `g.data` / `c`), evenly strided (`i * n / k`) over
/// the cells in a *canonical ego order* (front to back, then left to right) rather than the
/// grid's storage order: the same scene stored in another orientation (forward-up HWC,
/// BEVFusion CHW, ...) samples the same cells, so a per-frame fit and the image come out the
/// same. Deterministic; the non-integer step avoids sampling only a few columns.
fn sample_indices(g: &BevGrid, k: usize) -> impl Iterator<Item = usize> + '_ {
    let n = g.rows * g.cols;
    let k = sample_count(n, k);
    let f = &g.frame;
    // Canonical order: outer index along EGO x from the front, inner along EGO y from the left.
    let (nx, ny) = if f.row_dir.is_x() {
        (g.rows, g.cols)
    } else {
        (g.cols, g.rows)
    };
    let along = |dir: AxisDir, n: usize, i: usize| match dir {
        // Index grows toward the back / the right: canonical order already.
        AxisDir::Backward | AxisDir::Right => i,
        AxisDir::Forward | AxisDir::Left => n - 1 - i,
    };
    (0..k).map(move |i| {
        let q = ((i as u128 * n as u128) / k as u128) as usize;
        let (ix, iy) = (q / ny, q % ny);
        let (r, c) = if f.row_dir.is_x() {
            (along(f.row_dir, nx, ix), along(f.col_dir, ny, iy))
        } else {
            (along(f.row_dir, ny, iy), along(f.col_dir, nx, ix))
        };
        r * g.cols + c
    })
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

/// Sums gathered in the projection pass.
struct ProjStats {
    /// Per-component sum and sum of squares of the projections.
    proj_sum: [f64; 3],
    proj_sq: [f64; 3],
    /// Sums of the products of projections 0*1, 0*2, 1*2.
    proj_cross: [f64; 3],
    /// Sum over pixels of `|x - mean|^2`, and per-channel sums of `x - mean`.
    sq: f64,
    chan_sum: Vec<f64>,
    n: usize,
}

impl ProjStats {
    /// Empty sums for `c` channels over `n` pixels.
    fn new(c: usize, n: usize) -> Self {
        ProjStats {
            proj_sum: [0.0; 3],
            proj_sq: [0.0; 3],
            proj_cross: [0.0; 3],
            sq: 0.0,
            chan_sum: vec![0.0; c],
            n,
        }
    }

    /// One pixel's three projections.
    fn add_projection(&mut self, p: [f32; 3]) {
        let d = p.map(|v| v as f64);
        for (k, &v) in d.iter().enumerate() {
            self.proj_sum[k] += v;
            self.proj_sq[k] += v * v;
        }
        self.proj_cross[0] += d[0] * d[1];
        self.proj_cross[1] += d[0] * d[2];
        self.proj_cross[2] += d[1] * d[2];
    }

    /// One row's sum of `|x - mean|^2` and its per-channel `f32` sums of `x - mean`.
    fn add_row(&mut self, row_sq: f64, row_chan: &[f32]) {
        self.sq += row_sq;
        for (s, r) in self.chan_sum.iter_mut().zip(row_chan) {
            *s += *r as f64;
        }
    }

    /// Adds another part's sums (the pixel count stays this one's).
    fn merge(&mut self, o: &ProjStats) {
        for k in 0..3 {
            self.proj_sum[k] += o.proj_sum[k];
            self.proj_sq[k] += o.proj_sq[k];
            self.proj_cross[k] += o.proj_cross[k];
        }
        self.sq += o.sq;
        for (s, v) in self.chan_sum.iter_mut().zip(&o.chan_sum) {
            *s += v;
        }
    }

    /// Total variance of the frame: `E|x - m|^2 - |E[x - m]|^2` (any `m`; the basis mean keeps
    /// the cancellation small).
    fn total_variance(&self) -> f64 {
        let n = self.n as f64;
        let bias: f64 = self.chan_sum.iter().map(|s| (s / n) * (s / n)).sum();
        (self.sq / n - bias).max(0.0)
    }

    /// Covariance of the three projections over the frame's pixels.
    fn covariance(&self) -> [[f64; 3]; 3] {
        let n = self.n.max(1) as f64;
        let m = self.proj_sum.map(|s| s / n);
        let mut c = [[0f64; 3]; 3];
        for k in 0..3 {
            c[k][k] = self.proj_sq[k] / n - m[k] * m[k];
        }
        for (x, (i, j)) in [(0, 1), (0, 2), (1, 2)].into_iter().enumerate() {
            let v = self.proj_cross[x] / n - m[i] * m[j];
            c[i][j] = v;
            c[j][i] = v;
        }
        c
    }
}

/// Where [`project_all`] reads pixels: a decoded grid, or a checked tensor's bytes.
enum Pixels<'a> {
    Grid(&'a BevGrid),
    Raw(&'a Checked<'a>),
}

impl Pixels<'_> {
    fn dims(&self) -> (usize, usize, usize) {
        match self {
            Pixels::Grid(g) => (g.rows, g.cols, g.channels),
            Pixels::Raw(t) => (t.rows, t.cols, t.channels),
        }
    }

    /// Row `r` as HWC values: a slice of the grid or of the HWC bytes, or (CHW) transposed
    /// into `scratch` (one row at a time: the transposed row is still in cache when it is
    /// projected; a band of rows would not fit in L2).
    fn row<'s>(&'s self, r: usize, scratch: &'s mut Vec<f32>) -> kernels::Src<'s> {
        let (_, cols, c) = self.dims();
        let (a, b) = (r * cols * c, (r + 1) * cols * c);
        match self {
            Pixels::Grid(g) => kernels::Src::F32(&g.data[a..b]),
            Pixels::Raw(t) => match t.raw.layout {
                Layout::Hwc => {
                    let size = t.raw.dtype.size();
                    let bytes = &t.raw.data[a * size..b * size];
                    match t.raw.dtype {
                        DType::F32 => kernels::Src::LeF32(bytes),
                        DType::F16 => kernels::Src::LeF16(bytes),
                        DType::BF16 => kernels::Src::LeBf16(bytes),
                    }
                }
                Layout::Chw => {
                    scratch.resize(b - a, 0.0);
                    // Finiteness is left to the projection (see `project_raw`).
                    tensor::chw_block_to_hwc(t, r * cols, cols, scratch);
                    kernels::Src::F32(scratch)
                }
            },
        }
    }
}

/// Rows per parallel task of [`project_all`]. Partial sums are combined task by task in row
/// order, so the result does not depend on the number of threads.
const ROWS_PER_TASK: usize = 4;

/// Projects every pixel onto the three components (`out`: 3 values per pixel) in one pass over
/// the pixels, gathering what the explained variance needs. The per-pixel work is
/// [`kernels::project_pixels`] (16-lane, reading `f32`, `f16` or `bf16` directly), one row at
/// a time; per-row `f32` channel sums are flushed into `f64`. Rows are shared out over the
/// current rayon pool in tasks of [`ROWS_PER_TASK`]. Also returns whether some pixel's
/// `|x - mean|^2` is not finite (a non-finite value, or an overflowing finite one).
fn project_all(px: &Pixels, b: &PcaBasis, out: &mut [f32]) -> (ProjStats, bool) {
    use rayon::prelude::*;
    let (rows, cols, c) = px.dims();
    let m = &b.mean[..];
    let w = [
        &b.components[0][..],
        &b.components[1][..],
        &b.components[2][..],
    ];
    // One task's sums (pixel count unused) and whether it saw a non-finite `|x - mean|^2`.
    let parts: Vec<(ProjStats, bool)> = out
        .par_chunks_mut(ROWS_PER_TASK * cols * 3)
        .enumerate()
        .map(|(task, out_rows)| {
            let mut part = ProjStats::new(c, 0);
            let mut suspect = false;
            let mut row_chan = vec![0f32; c];
            let mut pix = vec![[0f32; 4]; cols];
            let mut scratch = Vec::new();
            let r0 = task * ROWS_PER_TASK;
            for (i, out_row) in out_rows.chunks_exact_mut(cols * 3).enumerate() {
                let src = px.row(r0 + i, &mut scratch);
                row_chan.fill(0.0);
                kernels::project_pixels(src, m, w, &mut pix, &mut row_chan);
                let mut row_sq = 0f64;
                for (o, &[p0, p1, p2, q]) in out_row.chunks_exact_mut(3).zip(&pix) {
                    let p = [p0, p1, p2];
                    o.copy_from_slice(&p);
                    suspect |= !q.is_finite();
                    row_sq += q as f64;
                    part.add_projection(p);
                }
                part.add_row(row_sq, &row_chan);
            }
            (part, suspect)
        })
        .collect();
    let mut stats = ProjStats::new(c, rows * cols);
    let mut suspect = false;
    for (p, s) in &parts {
        stats.merge(p);
        suspect |= s;
    }
    (stats, suspect)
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

// Samples per Gram block: products are summed in `f32` over one block (64 terms, so the
// rounding error stays at the `f32` level of one short sum) and the block sums are accumulated
// in `f64`. Blocking turns `samples` passes over the `C x C` matrix into `samples / 64`, which
// is what makes `C = 512` affordable. (The kernel that sums one block lives with it.)
use crate::kernels::pca::GRAM_BLOCK;
/// Pixels averaged for the Gram pass's shift (see `fit_core`).
const SHIFT_SAMPLES: usize = 256;

/// Mean, covariance and top-3 eigenvectors of the strided sample of `grids`. Callers have
/// checked that all grids are consistent and share the channel count.
fn fit_core(grids: &[&BevGrid], per_grid: usize) -> Fitted {
    let c = grids[0].channels;
    let samples = || {
        grids.iter().flat_map(move |g| {
            sample_indices(g, per_grid).map(move |p| &g.data[p * c..(p + 1) * c])
        })
    };
    // Shift: the mean of a small strided sub-sample of the first grid. The Gram pass works on
    // x - shift, and cov = E[(x - s)(x - s)^T] - (m - s)(m - s)^T is exact for any s; with s
    // close to the mean m the correction is small, so features with a large common offset do
    // not lose precision to cancellation. This saves a full pass over the samples (a cache and
    // TLB miss per sampled pixel) compared to computing the exact mean first.
    let mut shift = vec![0f64; c];
    let mut ns = 0usize;
    for p in sample_indices(grids[0], per_grid.min(SHIFT_SAMPLES)) {
        for (s, v) in shift.iter_mut().zip(&grids[0].data[p * c..(p + 1) * c]) {
            *s += *v as f64;
        }
        ns += 1;
    }
    let shift32: Vec<f32> = shift
        .iter()
        .map(|s| (s / ns.max(1) as f64) as f32)
        .collect();

    // One pass: blocked Gram matrix of the shifted samples (upper triangle), channel-major
    // blocks so each entry is a contiguous dot product; the block row sums give the mean.
    let mut gram = vec![0f64; c * c];
    let mut dsum = vec![0f64; c];
    let mut block = vec![[0f32; GRAM_BLOCK]; c];
    let mut nb = 0;
    let mut n = 0usize;
    for x in samples() {
        for ((row, v), m) in block.iter_mut().zip(x).zip(&shift32) {
            row[nb] = v - m;
        }
        nb += 1;
        n += 1;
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
    // Covariance (population): G / n - dbar dbar^T, dbar = mean - shift. Mirror into a full
    // symmetric matrix for the row-wise mat-vec.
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
    let mean = shift32
        .iter()
        .zip(&dbar)
        .map(|(&s, d)| s as f64 + d)
        .collect();
    Fitted {
        mean,
        components,
        eigenvalues,
        trace,
    }
}

/// Adds one block's Gram matrix (upper triangle, plus a few harmless lower entries) to `gram`
/// and its row sums to `dsum`. Rows are taken in pairs against four columns at a time
/// ([`kernels::dot2x4`]): six loads per 32 multiply-adds instead of two per four.
fn gram_block(block: &[[f32; GRAM_BLOCK]], gram: &mut [f64], dsum: &mut [f64]) {
    let c = block.len();
    for (s, a) in dsum.iter_mut().zip(block) {
        *s += a.iter().map(|&v| v as f64).sum::<f64>();
    }
    let mut i = 0;
    while i < c {
        let i1 = (i + 1).min(c - 1);
        let (a0, a1) = (&block[i], &block[i1]);
        let mut j = i;
        while j < c {
            let cols = [
                j,
                (j + 1).min(c - 1),
                (j + 2).min(c - 1),
                (j + 3).min(c - 1),
            ];
            let d = kernels::dot2x4(a0, a1, cols.map(|k| &block[k]));
            for (k, &col) in cols.iter().enumerate().take(c - j) {
                gram[i * c + col] += d[0][k] as f64;
                if i1 != i {
                    gram[i1 * c + col] += d[1][k] as f64;
                }
            }
            j += 4;
        }
        i += 2;
    }
}

#[cfg(test)]
mod tests {
    use super::eigen::*;
    use super::*;
    use crate::rng::SplitMix64 as SplitMix;
    use crate::scene::{Extent, GridFrame};

    fn unit(v: &mut [f64]) {
        let n = dot64(v, v).sqrt();
        v.iter_mut().for_each(|x| *x /= n);
    }

    /// `k` random orthonormal vectors in `c` dimensions (Gram-Schmidt).
    fn orthonormal(rng: &mut SplitMix, k: usize, c: usize) -> Vec<Vec<f64>> {
        let mut q: Vec<Vec<f64>> = Vec::new();
        for _ in 0..k {
            let mut v: Vec<f64> = (0..c).map(|_| rng.next_signed()).collect();
            reorthogonalise(&mut v, &q);
            unit(&mut v);
            q.push(v);
        }
        q
    }

    /// Approximately Gaussian (sum of 4 uniforms, unit variance).
    fn gauss(rng: &mut SplitMix) -> f64 {
        (0..4).map(|_| rng.next_signed()).sum::<f64>() * (3.0f64 / 4.0).sqrt()
    }

    /// A 64 x 64 grid of `c` channels: offset + coefficients with standard deviations `sd` along
    /// a random orthonormal basis, plus isotropic noise. Returns the grid and the basis.
    fn planted(c: usize, sd: [f64; 3], noise: f64, seed: u64) -> (BevGrid, Vec<Vec<f64>>) {
        let mut rng = SplitMix::new(seed);
        let u = orthonormal(&mut rng, 3, c);
        let offset: Vec<f64> = (0..c).map(|_| 10.0 * rng.next_signed()).collect();
        let (rows, cols) = (64, 64);
        let mut data = Vec::with_capacity(rows * cols * c);
        for _ in 0..rows * cols {
            let a = sd.map(|s| s * gauss(&mut rng));
            for j in 0..c {
                let v = offset[j]
                    + a[0] * u[0][j]
                    + a[1] * u[1][j]
                    + a[2] * u[2][j]
                    + noise * gauss(&mut rng);
                data.push(v as f32);
            }
        }
        let g = BevGrid {
            rows,
            cols,
            channels: c,
            data,
            frame: GridFrame::forward_up(Extent::default()),
        };
        (g, u)
    }

    fn cos(a: &[f32], b: &[f64]) -> f64 {
        let a: Vec<f64> = a.iter().map(|&x| x as f64).collect();
        dot64(&a, b) / (dot64(&a, &a) * dot64(b, b)).sqrt()
    }

    /// The generator of `tools/pca/make_fixtures.py`: counter-based SplitMix64, Box-Muller.
    mod numpy_ref {
        use crate::rng::{GAMMA, mix64};

        fn mix(seed: u64, i: u64) -> u64 {
            mix64(seed.wrapping_add(i.wrapping_mul(GAMMA)))
        }

        fn uniform(seed: u64, i: u64) -> f64 {
            ((mix(seed, i) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }

        fn gaussian(seed: u64, i: u64) -> f64 {
            let (u1, u2) = (uniform(seed, 2 * i), uniform(seed, 2 * i + 1));
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }

        fn dct(c: usize, k: usize, ch: usize) -> f64 {
            let v = (std::f64::consts::PI * (ch as f64 + 0.5) * k as f64 / c as f64).cos();
            v * if k == 0 {
                (1.0 / c as f64).sqrt()
            } else {
                (2.0 / c as f64).sqrt()
            }
        }

        /// `n` pixels x `c` channels, as `tensor()` in the script.
        pub fn tensor(kind: &str, c: usize, n: usize, seed: u64) -> Vec<f32> {
            let (sd, noise, offset): (Option<[f64; 3]>, f64, f64) = match kind {
                "random" => (None, 1.0, 0.0),
                "low_rank" => (Some([4.0, 2.5, 1.5]), 0.1, 0.0),
                "near_degenerate" => (Some([2.0, 1.995, 1.2]), 0.1, 0.0),
                "large_offset" => (Some([4.0, 2.5, 1.5]), 0.1, 1000.0),
                other => panic!("unknown case kind {other}"),
            };
            let dirs: Vec<[f64; 3]> = (0..c)
                .map(|ch| [dct(c, 0, ch), dct(c, 1, ch), dct(c, 2, ch)])
                .collect();
            let mut out = Vec::with_capacity(n * c);
            for p in 0..n {
                let lat =
                    sd.map(|sd| [0, 1, 2].map(|j| gaussian(seed + 1, (p * 3 + j) as u64) * sd[j]));
                for (ch, dir) in dirs.iter().enumerate() {
                    let mut x = noise * gaussian(seed, (p * c + ch) as u64);
                    if let Some(l) = lat {
                        for j in 0..3 {
                            x += l[j] * dir[j];
                        }
                    }
                    if offset != 0.0 {
                        x += offset * (1.0 + ch as f64 / c as f64);
                    }
                    out.push(x as f32);
                }
            }
            out
        }
    }

    /// Components with an eigenvalue separated from its neighbours by at least this fraction
    /// of the largest are compared by direction; closer ones are only defined as a subspace.
    const SEPARATED: f64 = 1e-3;

    #[test]
    fn matches_numpy_eigh() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/pca/eigh.json");
        let text = std::fs::read_to_string(path).expect("run tools/pca/make_fixtures.py");
        let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
        let mut report = Vec::new();
        for case in fx["cases"].as_array().unwrap() {
            let kind = case["kind"].as_str().unwrap();
            let c = case["channels"].as_u64().unwrap() as usize;
            let rows = case["rows"].as_u64().unwrap() as usize;
            let cols = case["cols"].as_u64().unwrap() as usize;
            let seed = case["seed"].as_u64().unwrap();
            let name = format!("{kind} C={c} {rows}x{cols}");
            let data = numpy_ref::tensor(kind, c, rows * cols, seed);
            // The same numbers as numpy's.
            let sum: f64 = data.iter().map(|&v| v as f64).sum();
            let want_sum = case["checksum"]["sum"].as_f64().unwrap();
            let want_sq = case["checksum"]["sum_sq"].as_f64().unwrap();
            let sq: f64 = data.iter().map(|&v| (v as f64) * (v as f64)).sum();
            assert!(
                (sum - want_sum).abs() <= 1e-9 * want_sq.sqrt() * (data.len() as f64).sqrt()
                    && (sq - want_sq).abs() <= 1e-9 * want_sq,
                "{name}: tensor differs from numpy's ({sum} vs {want_sum}, {sq} vs {want_sq})"
            );
            for (i, f) in case["checksum"]["first"]
                .as_array()
                .unwrap()
                .iter()
                .enumerate()
            {
                assert_eq!(data[i], f.as_f64().unwrap() as f32, "{name}: value {i}");
            }
            let ev: Vec<f64> = case["explained"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let comps: Vec<Vec<f64>> = case["components"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| {
                    v.as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect()
                })
                .collect();
            let separated = |k: usize| {
                let left = k == 0 || ev[k - 1] - ev[k] >= SEPARATED * ev[0];
                let right = k + 1 >= ev.len() || ev[k] - ev[k + 1] >= SEPARATED * ev[0];
                left && right
            };
            let grid = BevGrid {
                rows,
                cols,
                channels: c,
                data,
                frame: GridFrame::forward_up(Extent::default()),
            };

            // Frozen fit on every pixel: numpy's top three, in order, signed by convention.
            let (basis, fit_ev) = PcaBasis::fit([&grid], usize::MAX).unwrap();
            let mut worst_ev = 0f64;
            let mut worst_cos = 1f64;
            for k in 0..3.min(c) {
                let d = (fit_ev[k] as f64 - ev[k]).abs();
                worst_ev = worst_ev.max(d);
                assert!(
                    d <= 1e-4,
                    "{name}: frozen fit explained[{k}] {} vs numpy {}",
                    fit_ev[k],
                    ev[k]
                );
                if separated(k) {
                    let ck = cos(&basis.components[k], &comps[k]).abs();
                    worst_cos = worst_cos.min(ck);
                    assert!(ck >= 0.9999, "{name}: frozen fit component {k}: cos {ck}");
                }
            }
            assert!(
                fit_ev[0] >= fit_ev[1] && fit_ev[1] >= fit_ev[2],
                "{name}: {fit_ev:?}"
            );

            // Per-frame: always descending; numpy's values where the fit takes every pixel;
            // in a large frame (a strided sample) Ritz values, never above numpy's.
            let (img, pf_comps) = project_impl(&grid, None).unwrap();
            let pf_comps = pf_comps.unwrap();
            let pf = img.explained_variance;
            assert!(pf[0] >= pf[1] && pf[1] >= pf[2], "{name}: per-frame {pf:?}");
            let exact = per_frame_samples(rows * cols, c) == rows * cols;
            let mut worst_pf = 0f64;
            let mut worst_pf_cos = 1f64;
            for k in 0..3.min(c) {
                let d = pf[k] as f64 - ev[k];
                worst_pf = worst_pf.max(d.abs());
                // A strided sample finds a structured spectrum's directions as well (measured:
                // within 6e-5); an isotropic one's top three are sample noise (4.7e-4 below).
                if exact || kind != "random" {
                    assert!(
                        d.abs() <= 1e-4,
                        "{name}: per-frame explained[{k}] {} vs {}",
                        pf[k],
                        ev[k]
                    );
                    if separated(k) {
                        let v: Vec<f32> = pf_comps[k].iter().map(|&x| x as f32).collect();
                        // |cos|: with two entries of (nearly) equal largest magnitude, as DCT
                        // directions have, the sign convention picks either.
                        let ck = cos(&v, &comps[k]).abs();
                        worst_pf_cos = worst_pf_cos.min(ck);
                        let top = v
                            .iter()
                            .copied()
                            .fold(0f32, |m, x| if x.abs() > m.abs() { x } else { m });
                        assert!(top > 0.0, "{name}: per-frame component {k} sign convention");
                        let want = if exact { 0.9999 } else { 0.999 };
                        assert!(ck >= want, "{name}: per-frame component {k}: cos {ck}");
                    }
                } else {
                    assert!(
                        d <= 1e-5,
                        "{name}: per-frame explained[{k}] {} above numpy {}",
                        pf[k],
                        ev[k]
                    );
                }
            }
            report.push(format!(
                "{name:<28} frozen |dEV| {worst_ev:.1e} min cos {worst_cos:.7}  per-frame ({}) |dEV| {worst_pf:.1e} min cos {worst_pf_cos:.7}",
                if exact { "every pixel" } else { "sampled" }
            ));
        }
        println!("{}", report.join("\n"));
    }

    /// A `rows x cols x c` grid of planted structure with noise and an offset.
    fn random_grid(rows: usize, cols: usize, c: usize, seed: u64) -> BevGrid {
        let mut rng = SplitMix::new(seed);
        let u = orthonormal(&mut rng, 3, c);
        let offset: Vec<f64> = (0..c).map(|_| 3.0 * rng.next_signed()).collect();
        let mut data = Vec::with_capacity(rows * cols * c);
        for _ in 0..rows * cols {
            let a = [4.0, 2.0, 1.0].map(|s| s * gauss(&mut rng));
            for j in 0..c {
                let v = offset[j]
                    + a[0] * u[0][j]
                    + a[1] * u[1][j]
                    + a[2] * u[2][j]
                    + 0.3 * gauss(&mut rng);
                data.push(v as f32);
            }
        }
        BevGrid {
            rows,
            cols,
            channels: c,
            data,
            frame: GridFrame::bevfusion(Extent::default()),
        }
    }

    fn checked<'a>(bytes: &'a [u8], shape: &'a [u32], dtype: DType, layout: Layout) -> Checked<'a> {
        let raw = tensor::RawTensor {
            data: bytes,
            shape,
            dtype,
            layout,
            frame: GridFrame::bevfusion(Extent::default()),
        };
        tensor::check(&raw, &Default::default()).unwrap()
    }

    /// The fused path (bytes -> projection) is bit-identical to decoding and projecting, for
    /// every element type and layout, channel counts on and off the 16-lane width, and any
    /// number of threads.
    #[test]
    fn fused_projection_is_bit_identical_to_decode_then_project() {
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        for (i, (rows, cols, c)) in [(13, 9, 3), (7, 70, 17), (21, 11, 64), (9, 10, 259)]
            .into_iter()
            .enumerate()
        {
            let g = random_grid(rows, cols, c, 40 + i as u64);
            let (basis, _) =
                PcaBasis::fit([&random_grid(rows, cols, c, 90 + i as u64)], 4096).unwrap();
            for layout in [Layout::Hwc, Layout::Chw] {
                for dtype in [DType::F32, DType::F16, DType::BF16] {
                    let (bytes, shape) = tensor::encode(&g, dtype, layout);
                    let t = checked(&bytes, &shape, dtype, layout);
                    let decoded = tensor::decode_checked(&t).unwrap();
                    let want = project(&decoded, Some(&basis)).unwrap();
                    assert!(want.frozen);
                    let got = one.install(|| project_raw(&t, &basis)).unwrap();
                    assert_eq!(got, want, "{rows}x{cols}x{c} {dtype:?} {layout:?}");
                    let got = three.install(|| project_raw(&t, &basis)).unwrap();
                    assert_eq!(
                        got, want,
                        "{rows}x{cols}x{c} {dtype:?} {layout:?}, 3 threads"
                    );
                }
            }
        }
    }

    /// The new projection against the one it replaced ([`project_reference`]: 4-lane SSE2
    /// sums, one thread): the same image up to float rounding. Tolerance: every RGB byte within
    /// 1 and at most 0.5 % of them different (a projection within rounding of a quantisation
    /// boundary), explained variance within 1e-5 (frozen) / 1e-4 (per-frame).
    #[test]
    fn projection_matches_the_pre_fusion_reference() {
        for (i, (rows, cols, c)) in [(40, 37, 3), (33, 30, 17), (50, 50, 64), (24, 25, 256)]
            .into_iter()
            .enumerate()
        {
            let g = random_grid(rows, cols, c, 7 + i as u64);
            let (basis, _) =
                PcaBasis::fit([&random_grid(rows, cols, c, 70 + i as u64)], 4096).unwrap();
            for (b, tol) in [(Some(&basis), 1e-5f32), (None, 1e-4)] {
                let new = project(&g, b).unwrap();
                let old = project_reference(&g, b).unwrap();
                let name = format!("{rows}x{cols}x{c} frozen {}", b.is_some());
                assert_eq!(
                    (new.rows, new.cols, new.frozen),
                    (old.rows, old.cols, old.frozen)
                );
                let mut differ = 0usize;
                for (a, o) in new.rgb.iter().zip(&old.rgb) {
                    assert!(a.abs_diff(*o) <= 1, "{name}: {a} vs {o}");
                    differ += (a != o) as usize;
                }
                assert!(
                    differ as f64 <= 0.005 * new.rgb.len() as f64,
                    "{name}: {differ} of {} bytes differ",
                    new.rgb.len()
                );
                for k in 0..3 {
                    let d = (new.explained_variance[k] - old.explained_variance[k]).abs();
                    assert!(d <= tol, "{name}: explained[{k}] {d}");
                }
            }
        }
    }

    /// A non-finite value is refused by the fused path with exactly the error `decode` gives;
    /// huge finite values (whose squares overflow) are accepted by both.
    #[test]
    fn fused_projection_refuses_non_finite_values_like_decode() {
        let (rows, cols, c) = (6, 5, 20);
        let mut g = random_grid(rows, cols, c, 3);
        let (basis, _) = PcaBasis::fit([&g], 4096).unwrap();
        g.data[(4 * cols + 2) * c + 17] = f32::INFINITY;
        g.data[(5 * cols + 1) * c + 3] = f32::NAN;
        for layout in [Layout::Hwc, Layout::Chw] {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let (bytes, shape) = tensor::encode(&g, dtype, layout);
                let t = checked(&bytes, &shape, dtype, layout);
                let want = tensor::decode_checked(&t).unwrap_err().to_string();
                let got = project_raw(&t, &basis).unwrap_err().to_string();
                assert_eq!(got, want, "{dtype:?} {layout:?}");
                assert!(
                    got.contains("bev.data") && got.contains("not finite"),
                    "{got}"
                );
            }
        }
        let mut big = random_grid(rows, cols, c, 4);
        big.data[7] = 3e38;
        let (bytes, shape) = tensor::encode(&big, DType::F32, Layout::Hwc);
        let t = checked(&bytes, &shape, DType::F32, Layout::Hwc);
        let want = project(&tensor::decode_checked(&t).unwrap(), Some(&basis)).unwrap();
        assert_eq!(project_raw(&t, &basis).unwrap(), want);
        // A channel mismatch is a caller bug: an error, never a panic.
        let (b8, _) = PcaBasis::fit([&random_grid(4, 4, 8, 1)], 64).unwrap();
        assert!(matches!(project_raw(&t, &b8), Err(Error::Internal(_))));
    }

    #[test]
    fn to_byte_is_clamp_and_round() {
        let mut rng = SplitMix::new(8);
        let special = [
            -1.0f32,
            -0.0,
            0.0,
            0.5,
            0.49999997,
            1.5,
            2.5,
            254.5,
            254.49998,
            255.0,
            255.5,
            300.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        let vals = special
            .into_iter()
            .chain((0..100_000).map(|_| (rng.next_signed() * 300.0) as f32))
            .chain((0..=510).map(|i| i as f32 * 0.5));
        for v in vals {
            assert_eq!(to_byte(v), v.clamp(0.0, 255.0).round() as u8, "{v}");
        }
    }

    #[test]
    fn sym3_eigen_sorts_and_diagonalises() {
        // Q diag(1, 5, 3) Q^T for a rotation Q: eigenvalues 5, 3, 1 in that order.
        let (c, s) = (0.6f64, 0.8f64);
        let q = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let d = [1.0, 5.0, 3.0];
        let mut a = [[0f64; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] = (0..3).map(|k| q[i][k] * d[k] * q[j][k]).sum();
            }
        }
        let (vals, vecs) = sym3_eigen(a);
        for (got, want) in vals.iter().zip([5.0, 3.0, 1.0]) {
            assert!((got - want).abs() < 1e-12, "{vals:?}");
        }
        for k in 0..3 {
            // A v = lambda v.
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| a[i][j] * vecs[j][k]).sum();
                assert!((av - vals[k] * vecs[i][k]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn recovers_a_planted_subspace_and_its_variance() {
        let c = 64;
        let sd = [5.0, 3.0, 2.0];
        let noise = 0.1;
        let (g, u) = planted(c, sd, noise, 7);
        let total = sd.iter().map(|s| s * s).sum::<f64>() + c as f64 * noise * noise;
        let want = sd.map(|s| s * s / total);
        let (basis, ev) = PcaBasis::fit([&g], usize::MAX).unwrap();
        for k in 0..3 {
            let ck = cos(&basis.components[k], &u[k]).abs();
            assert!(ck > 0.99, "component {k}: |cos| = {ck}");
            // In the span: the projection onto the planted basis keeps the norm.
            let in_span: f64 = u
                .iter()
                .map(|uj| cos(&basis.components[k], uj).powi(2))
                .sum();
            assert!(
                in_span > 0.99,
                "component {k}: {in_span} of its norm in the span"
            );
            assert!((ev[k] as f64 - want[k]).abs() < 0.03, "{ev:?} vs {want:?}");
        }
        // Per-frame and frozen projections report the same shares for this frame.
        let per_frame = project(&g, None).unwrap();
        let frozen = project(&g, Some(&basis)).unwrap();
        assert!(!per_frame.frozen && frozen.frozen);
        for k in 0..3 {
            assert!((per_frame.explained_variance[k] as f64 - want[k]).abs() < 0.03);
            assert!(
                (frozen.explained_variance[k] - ev[k]).abs() < 1e-3,
                "{frozen:?}"
            );
        }
    }

    #[test]
    fn frozen_explained_variance_ignores_a_mean_shift() {
        let (a, _) = planted(32, [4.0, 2.0, 1.0], 0.1, 21);
        let (basis, ev) = PcaBasis::fit([&a], usize::MAX).unwrap();
        // The same frame with every channel offset by 3: the same variance, away from the
        // basis mean.
        let b = BevGrid {
            data: a.data.iter().map(|v| v + 3.0).collect(),
            ..a.clone()
        };
        let p = project(&b, Some(&basis)).unwrap();
        for k in 0..3 {
            assert!(
                (p.explained_variance[k] - ev[k]).abs() < 1e-3,
                "{p:?} vs {ev:?}"
            );
        }
    }

    #[test]
    fn sampling_is_strided_and_orientation_free() {
        use crate::scene::geometry::grid_to_ego;
        let ext = Extent::default();
        let grid = |frame| BevGrid {
            rows: 50,
            cols: 40,
            channels: 1,
            data: vec![0.0; 2000],
            frame,
        };
        let frames = [
            GridFrame::forward_up(ext),
            GridFrame::bevfusion(ext),
            GridFrame {
                extent: ext,
                row_dir: AxisDir::Left,
                col_dir: AxisDir::Forward,
            },
        ];
        // All pixels: a permutation.
        let mut all: Vec<usize> = sample_indices(&grid(frames[1]), usize::MAX).collect();
        all.sort_unstable();
        assert_eq!(all, (0..2000).collect::<Vec<_>>());
        // 100 samples: spread over the whole grid, and the same EGO cells in every orientation
        // (rows and columns swap roles, so the grid shapes follow the frame).
        let cells = |frame: GridFrame| -> Vec<[i64; 2]> {
            let (rows, cols) = if frame.row_dir.is_x() {
                (50, 40)
            } else {
                (40, 50)
            };
            let g = BevGrid {
                rows,
                cols,
                ..grid(frame)
            };
            sample_indices(&g, 100)
                .map(|p| {
                    let e = grid_to_ego(&frame, rows, cols, (p / cols) as f64, (p % cols) as f64);
                    [(e[0] * 100.0).round() as i64, (e[1] * 100.0).round() as i64]
                })
                .collect()
        };
        let reference = cells(frames[0]);
        assert_eq!(reference.len(), 100);
        let xs: Vec<i64> = reference.iter().map(|c| c[0]).collect();
        assert!(
            xs.iter().max().unwrap() - xs.iter().min().unwrap() > 9000,
            "{xs:?}"
        );
        for f in &frames[1..] {
            assert_eq!(cells(*f), reference, "{f:?}");
        }
    }

    #[test]
    fn components_are_orthonormal_and_sign_normalised() {
        let (g, _) = planted(48, [4.0, 2.0, 1.0], 0.3, 11);
        let (b, _) = PcaBasis::fit([&g], 1000).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let d: f32 = b.components[i]
                    .iter()
                    .zip(&b.components[j])
                    .map(|(x, y)| x * y)
                    .sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((d - want).abs() < 1e-5, "<{i},{j}> = {d}");
            }
            let big = b.components[i]
                .iter()
                .copied()
                .max_by(|x, y| x.abs().total_cmp(&y.abs()))
                .unwrap();
            assert!(big > 0.0, "component {i}: largest entry {big}");
        }
    }

    #[test]
    fn lanczos_matches_a_known_spectrum() {
        let c = 50;
        let mut rng = SplitMix::new(3);
        let q = orthonormal(&mut rng, c, c);
        let lambda: Vec<f64> = (0..c)
            .map(|i| match i {
                0 => 10.0,
                1 => 7.0,
                2 => 5.0,
                _ => 1.0 / (i as f64),
            })
            .collect();
        let mut a = vec![0f64; c * c];
        for i in 0..c {
            for j in 0..c {
                a[i * c + j] = (0..c).map(|k| lambda[k] * q[k][i] * q[k][j]).sum();
            }
        }
        let (v, l) = top3_eigen(&a, c);
        for k in 0..3 {
            assert!((l[k] - lambda[k]).abs() < 1e-9, "{l:?}");
            assert!((dot64(&v[k], &q[k]).abs() - 1.0).abs() < 1e-9);
        }
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        // Fewer than three channels: missing components are zero.
        let (g, _) = planted(2, [3.0, 1.0, 0.0], 0.0, 5);
        let (b, ev) = PcaBasis::fit([&g], 500).unwrap();
        assert!(b.components[2].iter().all(|&x| x == 0.0));
        assert!((ev[0] + ev[1] - 1.0).abs() < 1e-3 && ev[2] == 0.0, "{ev:?}");
        assert!(project(&g, None).is_ok());
        // A constant frame: no variance, a black image.
        let g = BevGrid {
            rows: 4,
            cols: 5,
            channels: 8,
            data: vec![3.0; 160],
            frame: GridFrame::forward_up(Extent::default()),
        };
        let p = project(&g, None).unwrap();
        assert_eq!(p.explained_variance, [0.0; 3]);
        assert!(p.rgb.iter().all(|&v| v == 0));
        // Inconsistent hand-built grids are errors, not panics.
        let bad = BevGrid {
            data: vec![0.0; 10],
            ..g
        };
        assert!(project(&bad, None).is_err());
        assert!(PcaBasis::fit([&bad], 10).is_err());
        assert!(PcaBasis::fit(std::iter::empty(), 10).is_err());
    }

    #[test]
    fn per_frame_normalisation_clips_at_the_percentiles() {
        let (g, _) = planted(16, [3.0, 2.0, 1.0], 0.1, 9);
        let p = project(&g, None).unwrap();
        let n = (p.rows * p.cols) as f64;
        for k in 0..3 {
            let zeros = p.rgb.iter().skip(k).step_by(3).filter(|&&v| v == 0).count() as f64;
            let full = p
                .rgb
                .iter()
                .skip(k)
                .step_by(3)
                .filter(|&&v| v == 255)
                .count() as f64;
            assert!((0.005..0.02).contains(&(zeros / n)), "{k}: {zeros}");
            assert!((0.005..0.02).contains(&(full / n)), "{k}: {full}");
        }
    }

    #[test]
    fn frozen_basis_rejects_a_channel_mismatch() {
        // Requests are refused earlier (`api::check_bev_channels`, INVALID_ARGUMENT); here a
        // mismatch is a caller bug and must still not project garbage.
        let (g, _) = planted(16, [3.0, 2.0, 1.0], 0.1, 1);
        let (b, _) = PcaBasis::fit([&g], 256).unwrap();
        let (g8, _) = planted(8, [3.0, 2.0, 1.0], 0.1, 1);
        match project(&g8, Some(&b)) {
            Err(Error::Internal(msg)) => {
                assert!(msg.contains("expects 16 channels"), "{msg}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn fit_is_deterministic() {
        let (g1, _) = planted(32, [3.0, 2.0, 1.0], 0.2, 2);
        let (g2, _) = planted(32, [3.0, 2.0, 1.0], 0.2, 4);
        let a = PcaBasis::fit([&g1, &g2], 700).unwrap();
        let b = PcaBasis::fit(vec![&g1, &g2], 700).unwrap();
        assert_eq!(a, b);
        assert_eq!(project(&g1, None).unwrap(), project(&g1, None).unwrap());
    }

    #[test]
    fn save_load_round_trip() {
        let (g, _) = planted(24, [3.0, 2.0, 1.0], 0.2, 6);
        let (b, ev) = PcaBasis::fit([&g], 1024).unwrap();
        let path =
            std::env::temp_dir().join(format!("bevvlm-pca-{}.safetensors", std::process::id()));
        b.save_with_explained_variance(&path, Some(ev)).unwrap();
        let (back, ev_back) = PcaBasis::load_with_explained_variance(&path).unwrap();
        assert_eq!(back, b);
        assert_eq!(ev_back, Some(ev));
        b.save(&path).unwrap();
        assert_eq!(PcaBasis::load(&path).unwrap(), b);
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(PcaBasis::load(&path), Err(Error::Io { .. })));
    }

    #[test]
    fn load_rejects_malformed_files() {
        let b = PcaBasis {
            mean: vec![0.0; 4],
            components: [
                vec![1.0, 0.0, 0.0, 0.0],
                vec![0.0, 1.0, 0.0, 0.0],
                vec![0.0, 0.0, 1.0, 0.0],
            ],
            lo: [-1.0; 3],
            hi: [1.0; 3],
        };
        let good = b.to_safetensors(None).unwrap();
        assert_eq!(PcaBasis::from_safetensors(&good).unwrap().0, b);
        let msg = |bytes: &[u8]| match PcaBasis::from_safetensors(bytes) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("accepted"),
        };
        assert!(msg(b"not a file").contains("not a safetensors file"));
        // Hand-built files with a wrong shape, a missing tensor, a non-finite value.
        let write = |tensors: Vec<(&str, Vec<usize>, Vec<f32>)>, format: &str| {
            let data: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
                .into_iter()
                .map(|(n, s, v)| {
                    (
                        n.to_string(),
                        s,
                        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    )
                })
                .collect();
            let views: Vec<(String, TensorView)> = data
                .iter()
                .map(|(n, s, d)| {
                    (
                        n.clone(),
                        TensorView::new(Dtype::F32, s.clone(), d).unwrap(),
                    )
                })
                .collect();
            let meta = HashMap::from([
                ("format".to_string(), format.to_string()),
                ("version".to_string(), VERSION.to_string()),
            ]);
            safetensors::serialize(views, Some(meta)).unwrap()
        };
        let ok = || {
            vec![
                ("mean", vec![4], vec![0.0; 4]),
                ("components", vec![3, 4], vec![0.5; 12]),
                ("lo", vec![3], vec![-1.0; 3]),
                ("hi", vec![3], vec![1.0; 3]),
            ]
        };
        assert!(PcaBasis::from_safetensors(&write(ok(), FORMAT)).is_ok());
        assert!(msg(&write(ok(), "something.else")).contains("format"));
        let mut t = ok();
        t[1] = ("components", vec![2, 4], vec![0.5; 8]);
        assert!(msg(&write(t, FORMAT)).contains("expected [3, 4]"));
        let mut t = ok();
        t.remove(3);
        assert!(msg(&write(t, FORMAT)).contains("missing tensor `hi`"));
        let mut t = ok();
        t[0].2[2] = f32::NAN;
        assert!(msg(&write(t, FORMAT)).contains("non-finite"));
        let mut t = ok();
        t[2].2[0] = 5.0;
        assert!(msg(&write(t, FORMAT)).contains("lo[0]"));
    }
}
