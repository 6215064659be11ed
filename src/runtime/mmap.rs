//! The checkpoint's safetensors files, memory-mapped and read tensor by tensor for candle's
//! `VarBuilder`.
//!
//! candle's own backend copies each tensor out of the map, then converts it on one thread
//! (bf16 -> f32: a second full copy), and keeps every page it touched mapped until the model
//! is built, so a 3B checkpoint's 7.5 GB of file pages sat in the process beside the weights
//! made from them (peak RSS 13-15 GB for 6-7.5 GB of weights, issue 16). Here a tensor is
//! converted straight from the mapped bytes into its final dtype on all cores, and its pages
//! are then released from the process (`MADV_DONTNEED` on a read-only file mapping: they stay
//! in the page cache, a second read faults them back in), so loading holds at most the
//! weights built so far plus the tensor being read.
//!
//! `--weights bf16` on a bf16 checkpoint copies nothing: [`InPlace`] hands its matrices out
//! as views of the map (the kernels read the file's pages), so loading is a header parse and
//! those pages are the only copy of the weights.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};

use crate::kernels::bf16::Bf16Matrix;
use crate::model::WeightFormat;
use crate::model::nn::Matrix;
use half::{bf16, f16};

/// Where one tensor's bytes are.
struct Entry {
    file: usize,
    dtype: DType,
    shape: Vec<usize>,
    start: usize,
    len: usize,
}

/// Memory-mapped safetensors files (one or the shards of a checkpoint); clones share the
/// maps.
#[derive(Clone)]
pub struct MmapWeights {
    maps: Vec<Arc<memmap2::Mmap>>,
    /// The files' names, beside their maps.
    names: Arc<Vec<String>>,
    index: Arc<HashMap<String, Entry>>,
    /// Saved int8 / int4 blocks (`bevvlm quantize`) that matrices of that format are taken
    /// from.
    saved: Option<Arc<super::quant_file::QuantFile>>,
    /// Where the matrices quantized at load are kept, when they are to be saved.
    recorded: Option<Arc<Mutex<Recorded>>>,
}

/// Matrices quantized at load, by key, in load order.
type Recorded = Vec<(String, Matrix)>;

impl std::fmt::Debug for MmapWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "MmapWeights({} files, {} tensors)",
            self.maps.len(),
            self.index.len()
        )
    }
}

fn st_dtype(d: safetensors::Dtype) -> Option<DType> {
    use safetensors::Dtype as S;
    Some(match d {
        S::BF16 => DType::BF16,
        S::F16 => DType::F16,
        S::F32 => DType::F32,
        S::F64 => DType::F64,
        S::U8 => DType::U8,
        S::U32 => DType::U32,
        S::I64 => DType::I64,
        _ => return None,
    })
}

fn err(msg: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::Msg(msg.to_string())
}

/// `src` (little-endian values of `B` bytes) as a `Vec<T>`, converted by `conv`, in parallel.
fn convert<T: Send + Copy, const B: usize>(
    src: &[u8],
    conv: impl Fn([u8; B]) -> T + Sync,
) -> Vec<T> {
    crate::kernels::par_filled(src.len() / B, |start, out| {
        let s = &src[start * B..(start + out.len()) * B];
        for (v, b) in out.iter_mut().zip(s.chunks_exact(B)) {
            v.write(conv(b.try_into().expect("B bytes")));
        }
    })
}

impl MmapWeights {
    /// Maps `files` and reads their headers.
    ///
    /// # Safety
    /// The files must not change while this value lives (as for any memory map).
    pub unsafe fn open(files: &[PathBuf]) -> candle_core::Result<Self> {
        let mut maps = Vec::with_capacity(files.len());
        let mut index = HashMap::new();
        for (fi, path) in files.iter().enumerate() {
            let file =
                std::fs::File::open(path).map_err(|e| err(format!("{}: {e}", path.display())))?;
            // SAFETY: read-only map; the caller guarantees the file is not modified.
            let map = unsafe { memmap2::MmapOptions::new().map(&file) }
                .map_err(|e| err(format!("mapping {}: {e}", path.display())))?;
            let st = safetensors::SafeTensors::deserialize(&map)
                .map_err(|e| err(format!("{}: {e}", path.display())))?;
            let base = map.as_ptr() as usize;
            for (name, view) in st.tensors() {
                let dtype = st_dtype(view.dtype())
                    .ok_or_else(|| err(format!("{name}: unsupported dtype {:?}", view.dtype())))?;
                let data = view.data();
                index.insert(
                    name,
                    Entry {
                        file: fi,
                        dtype,
                        shape: view.shape().to_vec(),
                        start: data.as_ptr() as usize - base,
                        len: data.len(),
                    },
                );
            }
            maps.push(Arc::new(map));
        }
        let names = files
            .iter()
            .map(|p| {
                p.file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
            })
            .collect();
        Ok(MmapWeights {
            maps,
            names: Arc::new(names),
            index: Arc::new(index),
            saved: None,
            recorded: None,
        })
    }

    /// Matrices of `file`'s format come from it (where it has them) instead of being
    /// quantized.
    pub fn with_saved(mut self, file: super::quant_file::QuantFile) -> Self {
        self.saved = Some(Arc::new(file));
        self
    }

    /// Keeps every matrix quantized at load, for [`Self::take_recorded`].
    pub fn recording(mut self) -> Self {
        self.recorded = Some(Arc::default());
        self
    }

    /// The matrices quantized at load so far (with [`Self::recording`]), in load order.
    pub fn take_recorded(&self) -> Recorded {
        self.recorded
            .as_ref()
            .map(|r| std::mem::take(&mut *r.lock().unwrap_or_else(|e| e.into_inner())))
            .unwrap_or_default()
    }

    /// Each file's name and mapped bytes.
    pub fn files(&self) -> impl Iterator<Item = (&str, &[u8])> {
        self.names
            .iter()
            .map(String::as_str)
            .zip(self.maps.iter().map(|m| &m[..]))
    }

    /// Every tensor name.
    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.index.keys()
    }

    /// The dtype most of the 2-D tensors (the matrices) are stored in, by element count.
    pub fn matrix_dtype(&self) -> Option<DType> {
        let mut count: HashMap<DType, usize> = HashMap::new();
        for e in self.index.values().filter(|e| e.shape.len() == 2) {
            *count.entry(e.dtype).or_default() += e.shape.iter().product::<usize>();
        }
        count.into_iter().max_by_key(|&(_, n)| n).map(|(d, _)| d)
    }

    /// The stored dtype of `name`.
    pub fn stored_dtype(&self, name: &str) -> Option<DType> {
        self.index.get(name).map(|e| e.dtype)
    }

    /// Tensor `name` in `dtype` on `dev` (converted on the CPU first), its pages released.
    pub fn load(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let e = self
            .index
            .get(name)
            .ok_or_else(|| err(format!("cannot find tensor {name}")))?;
        let map = &self.maps[e.file];
        let bytes = &map[e.start..e.start + e.len];
        let shape = e.shape.clone();
        let cpu = &Device::Cpu;
        let t = match (e.dtype, dtype) {
            (DType::BF16, DType::F32) => Tensor::from_vec(
                convert(bytes, |b: [u8; 2]| bf16::from_le_bytes(b).to_f32()),
                shape,
                cpu,
            )?,
            (DType::F16, DType::F32) => Tensor::from_vec(
                convert(bytes, |b: [u8; 2]| f16::from_le_bytes(b).to_f32()),
                shape,
                cpu,
            )?,
            (DType::BF16, DType::BF16) => {
                Tensor::from_vec(convert(bytes, bf16::from_le_bytes), shape, cpu)?
            }
            (DType::F32, DType::F32) => {
                Tensor::from_vec(convert(bytes, f32::from_le_bytes), shape, cpu)?
            }
            (DType::F32, DType::BF16) => Tensor::from_vec(
                convert(bytes, |b: [u8; 4]| bf16::from_f32(f32::from_le_bytes(b))),
                shape,
                cpu,
            )?,
            (stored, _) => Tensor::from_raw_buffer(bytes, stored, &shape, cpu)?.to_dtype(dtype)?,
        };
        self.release(e);
        if dev.is_cpu() {
            Ok(t)
        } else {
            t.to_device(dev)
        }
    }

    /// Drops the process's mapping of `e`'s pages (whole pages inside the tensor's bytes; a
    /// neighbour's pages stay).
    fn release(&self, e: &Entry) {
        const PAGE: usize = 4096;
        let map = &self.maps[e.file];
        let start = e.start.div_ceil(PAGE) * PAGE;
        let end = (e.start + e.len) / PAGE * PAGE;
        if end > start {
            // SAFETY: a read-only private view of a file that nobody writes (see `open`):
            // MADV_DONTNEED only unmaps the pages from this process; reading them again
            // faults the same file contents back in, so no reference sees other data.
            let _ = unsafe {
                map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start)
            };
        }
    }
}

impl crate::model::InPlace for MmapWeights {
    fn saved(&self, key: &str, n: usize, k: usize, format: WeightFormat) -> Option<Matrix> {
        let f = self.saved.as_ref()?;
        if super::quant_file::Kind::of(format) != Some(f.kind()) {
            return None;
        }
        f.matrix(key, n, k)
    }

    fn quantized(&self, key: &str, m: &Matrix) {
        if let Some(r) = &self.recorded {
            r.lock()
                .unwrap_or_else(|e| e.into_inner())
                .push((key.to_string(), m.clone()));
        }
    }

    fn bf16(&self, name: &str, n: usize, k: usize) -> Option<Bf16Matrix> {
        let e = self.index.get(name)?;
        if e.dtype != DType::BF16 || e.shape != [n, k] {
            return None;
        }
        let bytes: crate::kernels::SharedBytes = self.maps[e.file].clone();
        Bf16Matrix::mapped(bytes, e.start, n, k)
    }

    fn settle(&self, names: &[&str], kept: bool) {
        for e in names.iter().filter_map(|n| self.index.get(*n)) {
            if !kept {
                self.release(e);
                continue;
            }
            // Faulted in now (read from disk if not cached): ready means resident and the
            // first plan pays no page faults.
            populate(&self.maps[e.file], e.start, e.len);
        }
    }
}

/// Faults `len` bytes at `start` of `map` in now (`MADV_POPULATE_READ`; read-ahead advice
/// where the kernel is older than 5.14). Advice only: a failure moves the faults to first use.
pub(super) fn populate(map: &memmap2::Mmap, start: usize, len: usize) {
    if map
        .advise_range(memmap2::Advice::PopulateRead, start, len)
        .is_err()
    {
        let _ = map.advise_range(memmap2::Advice::WillNeed, start, len);
    }
}

impl candle_nn::var_builder::SimpleBackend for MmapWeights {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.load(name, dtype, dev)?;
        if t.shape() != &s {
            return Err(candle_core::Error::UnexpectedShape {
                msg: format!("shape mismatch for {name}"),
                expected: s,
                got: t.shape().clone(),
            }
            .bt());
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
}

/// [`MmapWeights::open`] for one path (tests).
#[cfg(test)]
fn open_one(p: &std::path::Path) -> MmapWeights {
    // SAFETY: test files are not modified while mapped.
    unsafe { MmapWeights::open(&[p.to_path_buf()]) }.unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_match_candles() {
        let dev = Device::Cpu;
        let a = Tensor::randn(0f32, 1.0, (37, 129), &dev).unwrap();
        let mut m = HashMap::new();
        m.insert("f32".to_string(), a.clone());
        m.insert("bf16".to_string(), a.to_dtype(DType::BF16).unwrap());
        m.insert("f16".to_string(), a.to_dtype(DType::F16).unwrap());
        let dir = std::env::temp_dir().join(format!("bevvlm-mmap-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.safetensors");
        candle_core::safetensors::save(&m, &p).unwrap();
        let w = open_one(&p);
        for (name, t) in &m {
            for dtype in [DType::F32, DType::BF16, DType::F16] {
                let want = t.to_dtype(dtype).unwrap();
                let got = w.load(name, dtype, &dev).unwrap();
                assert_eq!(got.dtype(), dtype);
                let (g, x) = (
                    got.to_dtype(DType::F32).unwrap().to_vec2::<f32>().unwrap(),
                    want.to_dtype(DType::F32).unwrap().to_vec2::<f32>().unwrap(),
                );
                assert_eq!(g, x, "{name} -> {dtype:?}");
                // A second read (pages released after the first) gives the same values.
                let again = w.load(name, dtype, &dev).unwrap();
                assert_eq!(
                    again
                        .to_dtype(DType::F32)
                        .unwrap()
                        .to_vec2::<f32>()
                        .unwrap(),
                    g
                );
            }
            assert_eq!(w.stored_dtype(name), Some(t.dtype()));
        }
        // Three 37 x 129 matrices of different dtypes: a tie, any of them.
        assert!(w.matrix_dtype().is_some());
        assert!(w.load("missing", DType::F32, &dev).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
