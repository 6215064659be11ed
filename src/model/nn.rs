//! Small building blocks shared by the vision tower and the language model.

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use std::sync::{Arc, OnceLock};

use crate::kernels::bf16::Bf16Matrix;
use crate::kernels::q4::Q4Matrix;
use crate::kernels::q8::{HostMatrix, Q8Matrix};

/// How the text decoder's linears, LM head and token embedding are held (`--weights`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum WeightFormat {
    /// As loaded, in the model dtype (`--dtype`).
    #[default]
    Dense,
    /// Int8 blocks of 32 values with an f16 scale each (GGUF Q8_0-like), quantized at load
    /// time; the dense copy is dropped. CPU and f32 only.
    Int8,
    /// 4-bit blocks of 32 values with an f16 scale each (GGUF Q4_0-like), quantized at load
    /// time: half int8's decode bytes, at a larger rounding error. CPU and f32 only
    Int4,
    /// bf16 values held once (a bf16 checkpoint's as they are, f32 ones rounded), computed in
    /// f32: half the memory and decode bytes of f32, without candle's slow bf16 CPU ops. Also
    /// the vision tower's linears. CPU and f32 activations only.
    Bf16,
}

impl WeightFormat {
    /// The `--weights` value.
    pub fn name(self) -> &'static str {
        match self {
            WeightFormat::Dense => "dense",
            WeightFormat::Int8 => "int8",
            WeightFormat::Int4 => "int4",
            WeightFormat::Bf16 => "bf16",
        }
    }
}

/// Matrices a loader can hand over without copying them: a memory-mapped checkpoint's bf16
/// tensors, used in place by `--weights bf16`.
pub trait InPlace: Sync + std::fmt::Debug {
    /// Tensor `name` as a `[n, k]` bf16 matrix over the stored bytes, if it is stored so.
    /// Its pages are not read yet; [`Self::settle`] says what becomes of them.
    fn bf16(&self, name: &str, n: usize, k: usize) -> Option<Bf16Matrix>;

    /// After views of `names` were used: `kept`, they are the weight (their pages are
    /// faulted in now, so that ready means resident); else they were copied or quantized
    /// and their pages are released (not held twice).
    fn settle(&self, names: &[&str], kept: bool);

    /// The saved blocks (int8 or int4, as `format`) of matrix `key` (the names of the tensors
    /// stacked into it, joined by `+`), `[n, k]`, used in place; `None` if none were saved.
    fn saved(&self, _key: &str, _n: usize, _k: usize, _format: WeightFormat) -> Option<Matrix> {
        None
    }

    /// Told of every matrix quantized at load (what `bevvlm quantize` saves).
    fn quantized(&self, _key: &str, _m: &Matrix) {}
}

/// How matrices are read and held: the format, the dtype the checkpoint stores them in
/// (decides what int8 quantizes from), and where bf16 can be used in place.
#[derive(Debug, Clone, Copy)]
pub struct Load<'a> {
    pub format: WeightFormat,
    pub stored: Option<DType>,
    pub in_place: Option<&'a dyn InPlace>,
    /// Whether bf16 may round a matrix the checkpoint does not store in bf16 (else that
    /// matrix stays dense: bf16 only where it changes no value).
    pub round: bool,
}

impl Load<'_> {
    /// Dense, as the model dtype.
    pub const DENSE: Load<'static> = Load {
        format: WeightFormat::Dense,
        stored: None,
        in_place: None,
        round: true,
    };

    /// The dtype the matrices are read from the checkpoint in (`None`: the model dtype):
    /// bf16 always for bf16; int8 quantizes a bf16 checkpoint's own values (an f32 one is read
    /// in f32: no rounding before quantizing).
    pub fn read_dtype(self) -> Option<DType> {
        match (self.format, self.stored) {
            (WeightFormat::Bf16, _) => Some(DType::BF16),
            (WeightFormat::Int8 | WeightFormat::Int4, Some(DType::BF16)) => Some(DType::BF16),
            _ => None,
        }
    }
}

/// A `[rows, cols]` weight matrix: dense (model dtype, any device), int8 blocks or bf16 (CPU,
/// f32 arithmetic).
#[derive(Debug, Clone)]
pub enum Matrix {
    Dense(Tensor),
    Q8(Arc<Q8Matrix>),
    Q4(Arc<Q4Matrix>),
    Bf16(Arc<Bf16Matrix>),
}

impl Matrix {
    /// The same matrix in `format` (dense is kept as is; int8 quantizes an f32 CPU tensor;
    /// bf16 takes a bf16 CPU tensor's values as they are and rounds an f32 one).
    pub fn into_format(self, format: WeightFormat) -> Result<Self> {
        match (self, format) {
            (Matrix::Dense(w), WeightFormat::Bf16) => {
                if !w.device().is_cpu() {
                    candle_core::bail!("bf16 weights need tensors on the CPU");
                }
                let (n, k) = w.dims2()?;
                let w = w.contiguous()?;
                use crate::kernels::cpu::cpu_slice;
                let m = match w.dtype() {
                    DType::BF16 => cpu_slice(&w, |d: &[half::bf16]| Bf16Matrix::copy_of(d, n, k)),
                    _ => cpu_slice(&w.to_dtype(DType::F32)?, |d: &[f32]| {
                        Bf16Matrix::from_f32(d, n, k)
                    }),
                };
                let Some(m) = m else {
                    candle_core::bail!("bf16 weights need a host tensor");
                };
                Ok(Matrix::Bf16(Arc::new(m)))
            }
            (Matrix::Dense(w), f @ (WeightFormat::Int8 | WeightFormat::Int4)) => {
                let name = f.name();
                if !w.device().is_cpu() {
                    candle_core::bail!("{name} weights need tensors on the CPU");
                }
                let (n, k) = w.dims2()?;
                let w = w.contiguous()?;
                // Quantized from the tensor's own storage (f32, or a bf16 checkpoint's values
                // widened one row at a time): no f32 copy of the matrix.
                use crate::kernels::cpu::cpu_slice;
                let q = match w.dtype() {
                    DType::F32 => cpu_slice(&w, |d: &[f32]| {
                        quantized(f, n, k, |j, row| {
                            row.copy_from_slice(&d[j * k..(j + 1) * k])
                        })
                    }),
                    DType::BF16 => cpu_slice(&w, |d: &[half::bf16]| {
                        quantized(f, n, k, |j, row| {
                            for (o, v) in row.iter_mut().zip(&d[j * k..(j + 1) * k]) {
                                *o = v.to_f32();
                            }
                        })
                    }),
                    other => candle_core::bail!("{name} weights from {other:?} tensors"),
                };
                let Some(q) = q else {
                    candle_core::bail!("{name} weights need a host tensor");
                };
                Ok(q)
            }
            (m, _) => Ok(m),
        }
    }

    /// The rows of `parts` stacked in order (all in one format, `cols` wide).
    pub fn concat(parts: Vec<Matrix>) -> Result<Self> {
        let mut dense = Vec::new();
        let mut q8 = Vec::new();
        let mut q4 = Vec::new();
        let mut b16 = Vec::new();
        for p in parts {
            match p {
                Matrix::Dense(t) => dense.push(t),
                Matrix::Q8(q) => q8.push(Arc::try_unwrap(q).map_err(|_| shared())?),
                Matrix::Q4(q) => q4.push(Arc::try_unwrap(q).map_err(|_| shared())?),
                Matrix::Bf16(b) => b16.push(Arc::try_unwrap(b).map_err(|_| shared())?),
            }
        }
        let kinds = [
            !dense.is_empty(),
            !q8.is_empty(),
            !q4.is_empty(),
            !b16.is_empty(),
        ];
        match kinds {
            [true, false, false, false] => Ok(Matrix::Dense(Tensor::cat(&dense, 0)?)),
            [false, true, false, false] => Ok(Matrix::Q8(Arc::new(Q8Matrix::concat(q8)))),
            [false, false, true, false] => Ok(Matrix::Q4(Arc::new(Q4Matrix::concat(q4)))),
            [false, false, false, true] => Ok(Matrix::Bf16(Arc::new(Bf16Matrix::concat(b16)))),
            _ => candle_core::bail!("matrices of different formats cannot be stacked"),
        }
    }

    /// The int8 / bf16 matrix behind the host kernels; `None` for a dense tensor.
    fn host(&self) -> Option<&dyn HostMatrix> {
        match self {
            Matrix::Dense(_) => None,
            Matrix::Q8(q) => Some(q.as_ref()),
            Matrix::Q4(q) => Some(q.as_ref()),
            Matrix::Bf16(b) => Some(b.as_ref()),
        }
    }

    /// `(rows, cols)`.
    pub fn dims(&self) -> (usize, usize) {
        match self {
            Matrix::Dense(w) => w.dims2().unwrap_or((0, 0)),
            m => m.host().expect("a host format").dims(),
        }
    }

    /// Bytes of the weights (what one decode step reads).
    pub fn bytes(&self) -> usize {
        match self {
            Matrix::Dense(w) => w.elem_count() * w.dtype().size_in_bytes(),
            m => m.host().expect("a host format").bytes(),
        }
    }

    /// Bytes used in place from a mapped file (the checkpoint's bf16, or saved int8 blocks;
    /// not copied at load), else 0.
    pub fn mapped_bytes(&self) -> usize {
        match self {
            Matrix::Bf16(b) if b.is_mapped() => b.bytes(),
            Matrix::Q8(q) if q.is_mapped() => q.bytes(),
            Matrix::Q4(q) if q.is_mapped() => q.bytes(),
            _ => 0,
        }
    }

    /// Rows `ids` (a lookup, e.g. token embeddings): `[ids.len(), cols]`.
    pub fn rows(&self, ids: &[u32], device: &Device) -> Result<Tensor> {
        match self {
            Matrix::Dense(w) => w.index_select(&Tensor::new(ids, device)?, 0),
            m => host_rows(m.host().expect("a host format"), ids, device),
        }
    }
}

/// An `[n, k]` matrix in `format`'s blocks (int4, else int8), quantized from the rows that
/// `row(j, out)` writes as f32.
fn quantized(
    format: WeightFormat,
    n: usize,
    k: usize,
    row: impl Fn(usize, &mut [f32]) + Sync,
) -> Matrix {
    match format {
        WeightFormat::Int4 => Matrix::Q4(Arc::new(Q4Matrix::quantize_rows(n, k, row))),
        _ => Matrix::Q8(Arc::new(Q8Matrix::quantize_rows(n, k, row))),
    }
}

fn shared() -> candle_core::Error {
    candle_core::Error::Msg("a shared matrix cannot be stacked".into())
}

/// Rows `ids` of a host matrix, as f32.
fn host_rows(m: &dyn HostMatrix, ids: &[u32], device: &Device) -> Result<Tensor> {
    let (n, k) = m.dims();
    let mut data = vec![0f32; ids.len() * k];
    for (&id, out) in ids.iter().zip(data.chunks_exact_mut(k)) {
        if id as usize >= n {
            candle_core::bail!("row {id} out of range of {n}");
        }
        m.dequantize_rows(id as usize, out);
    }
    Tensor::from_vec(data, (ids.len(), k), device)
}

/// The `weight`s of `parts` (`(vb, rows)`, all `in_dim` wide) stacked into one matrix in
/// `how`'s format. Int8 / int4: the saved blocks if there are any, else quantized (and
/// reported to [`InPlace::quantized`]). From a mapped bf16 checkpoint: bf16 computes from the file's
/// bytes where the parts lie side by side there (else one copy of the stacked rows), int8
/// quantizes straight from them. Otherwise each part is read, converted (its dense copy
/// dropped at once) and the converted rows stacked: never a dense copy of the whole matrix.
pub fn load_stacked(parts: &[(VarBuilder, usize)], in_dim: usize, how: Load) -> Result<Matrix> {
    let names: Vec<String> = parts
        .iter()
        .map(|(vb, _)| format!("{}.weight", vb.prefix()))
        .collect();
    let key = names.join("+");
    let rows: usize = parts.iter().map(|(_, n)| n).sum();
    // Saved blocks exist only for the quantized formats (`InPlace::saved` is `None` else).
    if let Some(p) = how.in_place
        && let Some(q) = p.saved(&key, rows, in_dim, how.format)
    {
        return Ok(q);
    }
    if let Some(p) = how.in_place
        && how.format != WeightFormat::Dense
        && let Some(views) = parts
            .iter()
            .zip(&names)
            .map(|((_, n), name)| p.bf16(name, *n, in_dim))
            .collect::<Option<Vec<Bf16Matrix>>>()
    {
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let m = Bf16Matrix::concat(views);
        if how.format == WeightFormat::Bf16 {
            p.settle(&names, m.is_mapped());
            return Ok(Matrix::Bf16(Arc::new(m)));
        }
        // Int8 / int4: quantized from the bf16 values, widened exactly as the tensor path
        // widens them (parts not side by side were stacked into a passing copy).
        let q = quantized(how.format, rows, in_dim, |j, row| m.dequantize_rows(j, row));
        drop(m);
        p.settle(&names, false);
        p.quantized(&key, &q);
        return Ok(q);
    }
    let how = match how.format {
        WeightFormat::Bf16 if !how.round => Load {
            format: WeightFormat::Dense,
            ..how
        },
        _ => how,
    };
    let mut ws = Vec::with_capacity(parts.len());
    for (vb, out) in parts {
        ws.push(load_matrix(vb, (*out, in_dim), how)?);
    }
    let m = if ws.len() == 1 {
        ws.pop().expect("one part")
    } else {
        Matrix::concat(ws)?
    };
    if let (Matrix::Q8(_) | Matrix::Q4(_), Some(p)) = (&m, how.in_place) {
        p.quantized(&key, &m);
    }
    Ok(m)
}

/// `vb`'s `weight` of `shape` read ([`get_weight`]) and converted to `how`'s format.
fn load_matrix(vb: &VarBuilder, shape: (usize, usize), how: Load) -> Result<Matrix> {
    Matrix::Dense(get_weight(vb, shape, how)?).into_format(how.format)
}

/// `vb`'s `weight` of `shape`, read in the dtype `how` wants (bf16: as stored, no f32 copy on
/// the way), else in the model dtype.
pub fn get_weight(vb: &VarBuilder, shape: (usize, usize), how: Load) -> Result<Tensor> {
    match how.read_dtype() {
        Some(d) if d != vb.dtype() => vb.clone().set_dtype(d).get(shape, "weight"),
        _ => vb.get(shape, "weight"),
    }
}

/// `x2 [rows, k] W^T (+ bias)` on a host matrix's kernels; `x2` must be a CPU tensor.
fn host_forward(m: &dyn HostMatrix, x2: &Tensor, bias: Option<&[f32]>) -> Result<Tensor> {
    let (rows, k) = x2.dims2()?;
    let (n, k2) = m.dims();
    if k != k2 {
        candle_core::bail!("linear of {n} x {k2} applied to {rows} x {k}");
    }
    let x2 = x2.to_dtype(DType::F32)?.contiguous()?;
    let y = crate::kernels::cpu::cpu_f32_slice(&x2, |xs| m.forward(xs, rows, bias));
    let Some(y) = y else {
        candle_core::bail!("int8 / bf16 weights need activations on the CPU");
    };
    Tensor::from_vec(y, (rows, n), x2.device())
}

/// What the AMX path keeps per layer.
#[derive(Debug)]
struct AmxWeight {
    packed: crate::kernels::amx::PackedBf16,
    bias: Option<Vec<f32>>,
}

/// A linear layer `y = x W^T + b` that flattens leading dimensions into one matmul.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`.
    weight: Matrix,
    pub bias: Option<Tensor>,
    /// The bias as f32 host data, for the int8 kernels.
    bias_f32: Option<Arc<Vec<f32>>>,
    /// The weight in AMX bf16 tile layout (and the bias in f32), made on the first many-row
    /// call with AMX on.
    amx: Arc<OnceLock<Option<AmxWeight>>>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Linear {
            weight: Matrix::Dense(weight),
            bias,
            bias_f32: None,
            amx: Arc::default(),
        }
    }

    /// The weight, dense or int8.
    pub fn weight(&self) -> &Matrix {
        &self.weight
    }

    /// The same layer with its weight in `format` (int8: quantized, the dense copy dropped;
    /// bf16: the values kept once), the bias in f32.
    pub fn into_format(self, format: WeightFormat) -> Result<Self> {
        if format == WeightFormat::Dense {
            return Ok(self);
        }
        let bias = match self.bias {
            Some(b) => Some(b.to_dtype(DType::F32)?),
            None => None,
        };
        let bias_f32 = match &bias {
            Some(b) => Some(Arc::new(b.to_vec1::<f32>()?)),
            None => None,
        };
        Ok(Linear {
            weight: self.weight.into_format(format)?,
            bias,
            bias_f32,
            amx: Arc::default(),
        })
    }

    /// `x2 [rows, in] W^T + b` on AMX tiles, when enabled and the weight is an f32 CPU tensor.
    fn forward_amx(&self, x2: &Tensor) -> Result<Option<Tensor>> {
        if !crate::kernels::amx::enabled() {
            return Ok(None);
        }
        self.forward_amx_always(x2)
    }

    /// [`Self::forward_amx`] whatever the process-wide switch says (tests flip no global).
    fn forward_amx_always(&self, x2: &Tensor) -> Result<Option<Tensor>> {
        use crate::kernels::amx;
        let Matrix::Dense(weight) = &self.weight else {
            return Ok(None);
        };
        let cpu_f32 =
            |t: &Tensor| crate::kernels::cpu::cpu_kernels_apply(t.device().location(), t.dtype());
        if !amx::available() || !cpu_f32(weight) || !cpu_f32(x2) {
            return Ok(None);
        }
        let packed = self.amx.get_or_init(|| {
            let (n, k) = weight.dims2().ok()?;
            let w = weight
                .contiguous()
                .ok()?
                .flatten_all()
                .ok()?
                .to_vec1::<f32>()
                .ok()?;
            let bias = match &self.bias {
                Some(b) => Some(b.to_dtype(DType::F32).ok()?.to_vec1::<f32>().ok()?),
                None => None,
            };
            Some(AmxWeight {
                packed: amx::PackedBf16::pack(&w, n, k),
                bias,
            })
        });
        let Some(aw) = packed else { return Ok(None) };
        let p = &aw.packed;
        let (rows, in_dim) = x2.dims2()?;
        if in_dim != p.dims().1 {
            return Ok(None); // a shape error: candle's matmul reports it
        }
        let y = crate::kernels::cpu::cpu_f32_slice(x2, |xs| {
            amx::matmul(xs, rows, p, aw.bias.as_deref())
        });
        let Some(Some(y)) = y else {
            return Ok(None);
        };
        Ok(Some(Tensor::from_vec(y, (rows, p.dims().0), x2.device())?))
    }

    pub fn load(vb: &VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        Self::load_as(vb, in_dim, out_dim, bias, Load::DENSE)
    }

    /// [`Self::load`] with the weight in `format` (read from the checkpoint in the dtype it is
    /// held in; the bias in the model dtype, then f32 for the host formats).
    pub fn load_as(
        vb: &VarBuilder,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        how: Load,
    ) -> Result<Self> {
        Self::load_fused_as(&[(vb.clone(), out_dim)], in_dim, bias, how)
    }

    /// Several linears with the same input, stacked along the output (e.g. q/k/v, gate/up):
    /// one matmul instead of several.
    pub fn load_fused(parts: &[(VarBuilder, usize)], in_dim: usize, bias: bool) -> Result<Self> {
        Self::load_fused_as(parts, in_dim, bias, Load::DENSE)
    }

    /// [`Self::load_fused`] with the weight in `format`.
    pub fn load_fused_as(
        parts: &[(VarBuilder, usize)],
        in_dim: usize,
        bias: bool,
        how: Load,
    ) -> Result<Self> {
        let weight = load_stacked(parts, in_dim, how)?;
        // The format the weight came out in (bf16 without `round` can leave it dense): the
        // bias follows it.
        let format = match &weight {
            Matrix::Dense(_) => WeightFormat::Dense,
            _ => how.format,
        };
        let mut bs = Vec::with_capacity(parts.len());
        if bias {
            for (vb, out) in parts {
                bs.push(vb.get(*out, "bias")?);
            }
        }
        let bias = match bs.len() {
            0 => None,
            1 => bs.pop(),
            _ => Some(Tensor::cat(&bs, 0)?),
        };
        Linear {
            weight,
            bias,
            bias_f32: None,
            amx: Arc::default(),
        }
        .into_format(format)
    }

    pub fn out_dim(&self) -> usize {
        self.weight.dims().0
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = if x.is_contiguous() {
            x.reshape((rows, in_dim))?
        } else {
            x.contiguous()?.reshape((rows, in_dim))?
        };
        let mut out_dims = dims[..dims.len() - 1].to_vec();
        out_dims.push(self.out_dim());
        let weight = match &self.weight {
            Matrix::Dense(w) => w,
            m => {
                let h = m.host().expect("a host format");
                let bias = self.bias_f32.as_deref().map(|b| b.as_slice());
                return host_forward(h, &x2, bias)?.reshape(out_dims);
            }
        };
        // Decode steps (a few rows): the mat-vec kernel. It reads the weights once for all rows
        // and computes each row as it would alone (up to f32 rounding), so a sequence's
        // logits do not depend on the batch it runs in; gemm's small-m path is several times
        // slower here.
        if let Some(y) = crate::kernels::cpu::small_matmul_t(&x2, weight, self.bias.as_ref())? {
            return y.reshape(out_dims);
        }
        // Prefill and vision rows: AMX bf16 tiles when switched on (see `amx`).
        if let Some(y) = self.forward_amx(&x2)? {
            return y.reshape(out_dims);
        }
        let mut y = x2.matmul(&weight.t()?)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        y.reshape(out_dims)
    }
}

/// `h [rows, k] W^T` for an LM head (f32 logits `[rows, n]`).
pub fn head_logits(head: &Matrix, h2: &Tensor) -> Result<Tensor> {
    match head {
        Matrix::Dense(w) => match crate::kernels::cpu::small_matmul_t(h2, w, None)? {
            Some(l) => Ok(l),
            None => h2.matmul(&w.t()?)?.to_dtype(DType::F32),
        },
        m => host_forward(m.host().expect("a host format"), h2, None),
    }
}

/// RMSNorm computed in f32 (as `Qwen2RMSNorm`), scaled by `weight` in the model dtype.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn load(vb: &VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(RmsNorm {
            weight: vb.get(dim, "weight")?,
            eps,
        })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        if dtype == DType::F32 {
            let x = if x.is_contiguous() {
                x.clone()
            } else {
                x.contiguous()?
            };
            return candle_nn::ops::rms_norm(&x, &self.weight, self.eps as f32);
        }
        // transformers: normalise in f32, cast back, then multiply by the weight.
        let xf = x.to_dtype(DType::F32)?;
        let var = xf.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = xf.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed.to_dtype(dtype)?.broadcast_mul(&self.weight)
    }
}

/// Exact (erf) or tanh-approximated GELU; the merger uses the exact one. The tanh variant only
/// exists to show in tests that the difference is visible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gelu {
    #[default]
    Erf,
    Tanh,
}

impl Gelu {
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Gelu::Erf => x.gelu_erf(),
            Gelu::Tanh => x.gelu(),
        }
    }
}

/// An activation by its transformers name.
pub fn activation(name: &str, x: &Tensor) -> Result<Tensor> {
    match name {
        "silu" | "swish" => candle_nn::ops::silu(x),
        "gelu" => x.gelu_erf(),
        "gelu_pytorch_tanh" | "gelu_new" => x.gelu(),
        "relu" => x.relu(),
        "quick_gelu" => x.broadcast_mul(&candle_nn::ops::sigmoid(&(x * 1.702)?)?),
        other => candle_core::bail!("unsupported activation {other}"),
    }
}

/// `act(gate) * up` from the fused gate/up linear's output `gu` `[..., 2 i]` -> `[..., i]`:
/// silu on a contiguous host f32 tensor in one pass ([`crate::kernels::attn::silu_mul`]),
/// candle's ops otherwise.
pub fn gated(act: &str, gu: &Tensor, i: usize) -> Result<Tensor> {
    let last = gu.rank() - 1;
    if matches!(act, "silu" | "swish") && gu.dim(last)? == 2 * i && i > 0 {
        let rows = gu.elem_count() / (2 * i);
        if let Some(v) =
            crate::kernels::cpu::cpu_f32_slice(gu, |s| crate::kernels::attn::silu_mul(s, rows, i))
        {
            let mut dims = gu.dims().to_vec();
            dims[last] = i;
            return Tensor::from_vec(v, dims, gu.device());
        }
    }
    let g = activation(act, &gu.narrow(last, 0, i)?)?;
    g * gu.narrow(last, i, i)?
}

/// Bidirectional softmax attention over `q`, `k`, `v` of shape `[batch, len, head_dim]`.
/// Query rows are processed in chunks so that the score matrix stays bounded.
pub fn sdpa_bidirectional(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Result<Tensor> {
    const MAX_SCORES: usize = 64 << 20; // elements per chunk of scores
    let (b, len, _) = q.dims3()?;
    let kv_len = k.dim(1)?;
    let kt = k.transpose(1, 2)?;
    let chunk = (MAX_SCORES / (b * kv_len).max(1)).max(1);
    if chunk >= len {
        return attend(q, &kt, v, scale, None);
    }
    let mut outs = Vec::new();
    let mut start = 0;
    while start < len {
        let n = chunk.min(len - start);
        outs.push(attend(&q.narrow(1, start, n)?, &kt, v, scale, None)?);
        start += n;
    }
    Tensor::cat(&outs, 1)
}

/// `softmax(q k^T * scale + mask) v` with `kt` already transposed; softmax in f32.
pub fn attend(
    q: &Tensor,
    kt: &Tensor,
    v: &Tensor,
    scale: f64,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    if let Some(o) = crate::kernels::cpu::attend_host(q, kt, v, scale as f32, mask)? {
        return Ok(o);
    }
    let dtype = q.dtype();
    let mut s = (q.matmul(kt)? * scale)?;
    if dtype != DType::F32 {
        s = s.to_dtype(DType::F32)?;
    }
    if let Some(m) = mask {
        s = s.broadcast_add(m)?;
    }
    let mut p = candle_nn::ops::softmax_last_dim(&s)?;
    if dtype != DType::F32 {
        p = p.to_dtype(dtype)?;
    }
    p.matmul(v)
}

/// Builds a `[rows, cols]` f32 tensor on `device` from row-major data.
pub fn tensor2(data: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Result<Tensor> {
    Tensor::from_vec(data, (rows, cols), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amx_linear_matches_f32_within_bf16_rounding() {
        if !crate::kernels::amx::available() {
            eprintln!("no AMX on this machine: skipped");
            return;
        }
        let dev = Device::Cpu;
        let (rows, k, n) = (37, 300, 70);
        let x = Tensor::randn(0f32, 1.0, (rows, k), &dev).unwrap();
        let w = Tensor::randn(0f32, 0.05, (n, k), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let lin = Linear::new(w, Some(b));
        let want = lin.forward(&x).unwrap();
        let got = lin.forward_amx_always(&x).unwrap().expect("AMX path taken");
        let diff = crate::kernels::cpu::max_abs_diff(&want, &got);
        // bf16 keeps 8 significant bits: |x w| sums of 300 terms of size ~0.05 -> ~1e-2.
        assert!(diff > 0.0 && diff < 3e-2, "max |diff| {diff}");
        // And the packed weight is reused: a second call gives the same numbers.
        let again = lin.forward_amx_always(&x).unwrap().unwrap();
        assert_eq!(
            got.to_vec2::<f32>().unwrap(),
            again.to_vec2::<f32>().unwrap()
        );
    }
}
