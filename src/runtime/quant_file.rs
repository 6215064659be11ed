//! The quantized weights saved beside a checkpoint (`bevvlm quantize`), so that
//! `--weights int8` / `--weights int4` load without quantizing.
//!
//! Quantizing a 3B checkpoint at load takes 15-20 s on two cores (issue 16's load target is
//! 5 s). `bevvlm quantize --model DIR [--weights int4]` writes the blocks the loader made to
//! `DIR/bevvlm-int8.safetensors` (or `bevvlm-int4.safetensors`); a later load in that format
//! maps the file and computes from it in place, as `--weights bf16` does with the
//! checkpoint's own bytes.
//!
//! The file is plain safetensors: per matrix `KEY.qs` (the values in the kernels' chunk
//! order: int8 `I8 [n, kp]`, int4 `U8 [n, kp / 2]`, two values per byte) and `KEY.scales`
//! (`F16`, `[n, kp / 32]`), `KEY` the checkpoint names of the tensors stacked into it
//! (`...q_proj.weight+...k_proj.weight+...v_proj.weight`). We write it ourselves rather than
//! with the safetensors crate to place the data: the header is padded to 64 bytes and every
//! `qs` comes before the scales, each followed by a `KEY.pad` filler (`U8`) where its length
//! is not a multiple of 64 bytes, so each matrix's chunks are cache-line aligned in the map as
//! the kernels want. Its metadata records the format and its version, and a fingerprint of the
//! checkpoint files (name, size and a hash of each safetensors header); a file whose
//! fingerprint differs is ignored with a warning and the matrices are quantized again.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::mmap::{MmapWeights, populate};
use crate::kernels::SharedBytes;
use crate::kernels::q4::Q4Matrix;
use crate::kernels::q8::Q8Matrix;
use crate::model::WeightFormat;
use crate::model::nn::Matrix;
use crate::{Error, Result};

/// Bumped whenever the block layout or the quantization changes.
const VERSION: &str = "1";
const ALIGN: usize = 64;

/// Which blocks a file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Int8,
    Int4,
}

impl Kind {
    /// Every kind, e.g. to skip their files when listing a checkpoint's shards.
    pub const ALL: [Kind; 2] = [Kind::Int8, Kind::Int4];

    /// The kind a `--weights` format loads from, if it is a quantized one.
    pub fn of(format: WeightFormat) -> Option<Kind> {
        match format {
            WeightFormat::Int8 => Some(Kind::Int8),
            WeightFormat::Int4 => Some(Kind::Int4),
            _ => None,
        }
    }

    /// The file's name in the checkpoint directory.
    pub fn file_name(self) -> &'static str {
        match self {
            Kind::Int8 => "bevvlm-int8.safetensors",
            Kind::Int4 => "bevvlm-int4.safetensors",
        }
    }

    /// The `--weights` name.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Int8 => "int8",
            Kind::Int4 => "int4",
        }
    }

    fn format(self) -> &'static str {
        match self {
            Kind::Int8 => "bevvlm-int8",
            Kind::Int4 => "bevvlm-int4",
        }
    }

    fn qs_dtype(self) -> &'static str {
        match self {
            Kind::Int8 => "I8",
            Kind::Int4 => "U8",
        }
    }

    /// Bytes of values per row of `kp` values.
    fn row_bytes(self, kp: usize) -> usize {
        match self {
            Kind::Int8 => kp,
            Kind::Int4 => kp / 2,
        }
    }
}

/// 64-bit FNV-1a (stable across builds, unlike `std`'s hasher).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Identifies the checkpoint files the blocks were made from (their names and mapped
/// bytes, [`MmapWeights::files`]): each file's name, size and a hash of its safetensors
/// header (tensor names, dtypes, shapes and offsets). Reads only the headers' pages.
pub fn fingerprint<'a>(files: impl IntoIterator<Item = (&'a str, &'a [u8])>) -> String {
    let parts: Vec<String> = files
        .into_iter()
        .map(|(name, bytes)| {
            let n = bytes.get(..8).map_or(0, |b| {
                u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize
            });
            let header = &bytes[8.min(bytes.len())..(8 + n).min(bytes.len())];
            format!("{name}:{}:{:016x}", bytes.len(), fnv1a(header))
        })
        .collect();
    parts.join(",")
}

/// A quantized matrix's saved arrays: rows, value bytes, scale bits.
fn parts_of(kind: Kind, m: &Matrix) -> Result<(usize, &[u8], &[u16])> {
    match (kind, m) {
        (Kind::Int8, Matrix::Q8(q)) => {
            let (qs, scales) = q.raw_parts();
            // SAFETY: i8 and u8 have the same size and every bit pattern.
            let b = unsafe { std::slice::from_raw_parts(qs.as_ptr().cast::<u8>(), qs.len()) };
            Ok((q.dims().0, b, scales))
        }
        (Kind::Int4, Matrix::Q4(q)) => {
            let (qs, scales) = q.raw_parts();
            Ok((q.dims().0, qs, scales))
        }
        _ => Err(Error::Internal(format!(
            "a {} file holds only {} matrices",
            kind.name(),
            kind.name()
        ))),
    }
}

/// Writes `matrices` (key, blocks of `kind`) to `dir`'s [`Kind::file_name`] (through a
/// temporary file and a rename, so a reader never sees half a file); returns its path and size.
pub fn write(
    dir: &Path,
    kind: Kind,
    matrices: &[(String, Matrix)],
    source: &str,
) -> Result<(PathBuf, u64)> {
    let parts = matrices
        .iter()
        .map(|(key, m)| parts_of(kind, m).map(|p| (key, p)))
        .collect::<Result<Vec<_>>>()?;
    let pad_of = |len: usize| len.div_ceil(ALIGN) * ALIGN - len;
    let mut header = serde_json::Map::new();
    let mut meta = serde_json::Map::new();
    meta.insert("format".into(), kind.format().into());
    meta.insert("version".into(), VERSION.into());
    meta.insert("source".into(), source.into());
    header.insert("__metadata__".into(), meta.into());
    let mut offset = 0usize;
    let mut entry = |name: String, dtype: &str, shape: [usize; 2], len: usize| {
        let e = serde_json::json!({
            "dtype": dtype,
            "shape": shape,
            "data_offsets": [offset, offset + len],
        });
        header.insert(name, e);
        offset += len;
    };
    for (key, (n, qs, _)) in &parts {
        let n = *n;
        entry(
            format!("{key}.qs"),
            kind.qs_dtype(),
            [n, qs.len() / n.max(1)],
            qs.len(),
        );
        let pad = pad_of(qs.len());
        if pad > 0 {
            entry(format!("{key}.pad"), "U8", [1, pad], pad);
        }
    }
    for (key, (n, _, scales)) in &parts {
        let cols = scales.len() / (*n).max(1);
        entry(format!("{key}.scales"), "F16", [*n, cols], 2 * scales.len());
    }
    let file_name = kind.file_name();
    let mut json = serde_json::to_vec(&serde_json::Value::Object(header))
        .map_err(|e| Error::config(file_name, e.to_string()))?;
    // Pad the header with spaces (allowed by the format) so the data starts 64-aligned.
    json.resize((8 + json.len()).div_ceil(ALIGN) * ALIGN - 8, b' ');
    let path = dir.join(file_name);
    let tmp = dir.join(format!(".{file_name}.{}.tmp", std::process::id()));
    let io = |e| Error::io(format!("writing {}", tmp.display()), e);
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 22, file);
    w.write_all(&(json.len() as u64).to_le_bytes())
        .map_err(io)?;
    w.write_all(&json).map_err(io)?;
    for (_, (_, qs, _)) in &parts {
        w.write_all(qs).map_err(io)?;
        w.write_all(&[0u8; ALIGN][..pad_of(qs.len())]).map_err(io)?;
    }
    for (_, (_, _, scales)) in &parts {
        let bytes: Vec<u8> = scales.iter().flat_map(|s| s.to_le_bytes()).collect();
        w.write_all(&bytes).map_err(io)?;
    }
    let file = w.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)?;
    drop(file);
    std::fs::rename(&tmp, &path)
        .map_err(|e| Error::io(format!("renaming to {}", path.display()), e))?;
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    Ok((path, size))
}

/// `maps` with `dir`'s saved blocks of `kind` attached, if they were made from these
/// checkpoint files; a stale file is logged and left alone (the matrices are quantized at
/// load).
pub fn attach(maps: MmapWeights, dir: &Path, kind: Kind) -> Result<MmapWeights> {
    let source = fingerprint(maps.files());
    // SAFETY: read-only map; the model directory must not change while the model lives (as
    // for the checkpoint's own maps).
    match unsafe { QuantFile::open(dir, kind, &source) }? {
        Found::None => Ok(maps),
        Found::Stale(why) => {
            tracing::warn!(
                file = %dir.join(kind.file_name()).display(),
                why,
                "ignoring the saved {} weights; quantizing at load (run `bevvlm quantize` again)",
                kind.name()
            );
            Ok(maps)
        }
        Found::Fresh(f) => {
            tracing::info!(
                matrices = f.len(),
                file = kind.file_name(),
                "{} weights from the saved file",
                kind.name()
            );
            Ok(maps.with_saved(f))
        }
    }
}

/// Byte offsets of one matrix's arrays in the map, its rows and bytes of values per row.
struct Entry {
    qs: usize,
    scales: usize,
    n: usize,
    row_bytes: usize,
}

/// A mapped file of saved blocks.
pub struct QuantFile {
    kind: Kind,
    map: Arc<memmap2::Mmap>,
    index: HashMap<String, Entry>,
}

impl std::fmt::Debug for QuantFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "QuantFile({}, {} matrices)",
            self.kind.name(),
            self.index.len()
        )
    }
}

/// What [`QuantFile::open`] found.
pub enum Found {
    /// No file.
    None,
    /// A file made from other checkpoint files, or by another format version.
    Stale(String),
    Fresh(QuantFile),
}

impl QuantFile {
    /// Maps `dir`'s file of `kind` if it was made from checkpoint files with fingerprint
    /// `source` by this format version.
    ///
    /// # Safety
    /// The file must not change while the value (or a matrix from it) lives, as for any map.
    pub unsafe fn open(dir: &Path, kind: Kind, source: &str) -> Result<Found> {
        let path = dir.join(kind.file_name());
        let file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Found::None),
            Err(e) => return Err(Error::io(format!("opening {}", path.display()), e)),
        };
        // SAFETY: read-only map; the caller guarantees the file is not modified.
        let map = unsafe { memmap2::MmapOptions::new().map(&file) }
            .map_err(|e| Error::io(format!("mapping {}", path.display()), e))?;
        let bad = |m: String| Error::config(path.display().to_string(), m);
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&map).map_err(|e| bad(e.to_string()))?;
        let info = meta.metadata().clone().unwrap_or_default();
        let get = |k: &str| info.get(k).map(String::as_str).unwrap_or("");
        if get("format") != kind.format() || get("version") != VERSION {
            return Ok(Found::Stale(format!(
                "format {:?} version {:?}, this build reads {} {VERSION}",
                get("format"),
                get("version"),
                kind.format()
            )));
        }
        if get("source") != source {
            return Ok(Found::Stale("made from other checkpoint files".into()));
        }
        let st = safetensors::SafeTensors::deserialize(&map).map_err(|e| bad(e.to_string()))?;
        let base = map.as_ptr() as usize;
        let mut qs = HashMap::new();
        let mut scales = HashMap::new();
        for (name, view) in st.tensors() {
            let off = view.data().as_ptr() as usize - base;
            let shape = view.shape().to_vec();
            if let (Some(key), [n, cols]) = (name.strip_suffix(".qs"), shape.as_slice()) {
                qs.insert(key.to_string(), (off, *n, *cols));
            } else if let Some(key) = name.strip_suffix(".scales") {
                scales.insert(key.to_string(), off);
            } else if name.ends_with(".pad") {
                continue;
            } else {
                return Err(bad(format!("unexpected tensor {name} of shape {shape:?}")));
            }
        }
        let mut index = HashMap::new();
        for (key, (q, n, row_bytes)) in qs {
            let s = *scales
                .get(&key)
                .ok_or_else(|| bad(format!("{key}: values without scales")))?;
            index.insert(
                key,
                Entry {
                    qs: q,
                    scales: s,
                    n,
                    row_bytes,
                },
            );
        }
        Ok(Found::Fresh(QuantFile {
            kind,
            map: Arc::new(map),
            index,
        }))
    }

    /// Number of matrices in the file.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The blocks' kind.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// Matrix `key` as `[n, k]` blocks in place, its pages made resident; `None` if the file
    /// has no such matrix (or not of that shape).
    pub fn matrix(&self, key: &str, n: usize, k: usize) -> Option<Matrix> {
        let e = self.index.get(key)?;
        // Rows are padded to 64 values (the kernels' chunk), for both kinds.
        let kp = k.div_ceil(64) * 64;
        if e.n != n || e.row_bytes != self.kind.row_bytes(kp) {
            return None;
        }
        let bytes: SharedBytes = self.map.clone();
        let m = match self.kind {
            Kind::Int8 => Matrix::Q8(Arc::new(Q8Matrix::mapped(bytes, e.qs, e.scales, n, k)?)),
            Kind::Int4 => Matrix::Q4(Arc::new(Q4Matrix::mapped(bytes, e.qs, e.scales, n, k)?)),
        };
        populate(&self.map, e.qs, n * e.row_bytes);
        populate(&self.map, e.scales, n * kp / 16);
        Some(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(n: usize, k: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n * k)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                s as f32 / u32::MAX as f32 - 0.5
            })
            .collect()
    }

    fn matrix(kind: Kind, n: usize, k: usize, seed: u32) -> Matrix {
        let w = weights(n, k, seed);
        match kind {
            Kind::Int8 => Matrix::Q8(Arc::new(Q8Matrix::quantize(&w, n, k))),
            Kind::Int4 => Matrix::Q4(Arc::new(Q4Matrix::quantize(&w, n, k))),
        }
    }

    /// The saved arrays and a two-row product of a matrix.
    fn fingerprint_of(kind: Kind, m: &Matrix) -> (Vec<u8>, Vec<u16>, Vec<f32>) {
        let (n, qs, scales) = parts_of(kind, m).unwrap();
        let k = m.dims().1;
        assert_eq!(m.dims().0, n);
        let x: Vec<f32> = (0..2 * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let y = match m {
            Matrix::Q8(q) => q.forward(&x, 2, None),
            Matrix::Q4(q) => q.forward(&x, 2, None),
            _ => unreachable!(),
        };
        (qs.to_vec(), scales.to_vec(), y)
    }

    #[test]
    fn written_blocks_map_back_in_place_and_stale_files_are_refused() {
        for kind in Kind::ALL {
            let dir = std::env::temp_dir().join(format!(
                "bevvlm-quant-file-{}-{}",
                kind.name(),
                std::process::id()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            // (3, 64) in int4 is 96 bytes of values: followed by a filler to 64-byte alignment.
            let ms: Vec<(String, Matrix)> = [(5, 100, 1), (3, 64, 2), (17, 300, 3), (1, 7, 4)]
                .into_iter()
                .map(|(n, k, s)| (format!("m{s}.weight"), matrix(kind, n, k, s)))
                .collect();
            let (path, size) = write(&dir, kind, &ms, "src-a").unwrap();
            assert!(size > 0 && path.exists());
            assert_eq!(path.file_name().unwrap(), kind.file_name());
            // The other kind's file is not there, and the wrong kind of matrix is refused.
            let other = Kind::ALL.into_iter().find(|k| *k != kind).unwrap();
            assert!(matches!(
                unsafe { QuantFile::open(&dir, other, "src-a") }.unwrap(),
                Found::None
            ));
            assert!(write(&dir, other, &ms, "src-a").is_err());
            // SAFETY: nothing writes the file while it is mapped.
            let Found::Fresh(f) = unsafe { QuantFile::open(&dir, kind, "src-a") }.unwrap() else {
                panic!("the file just written is fresh");
            };
            assert_eq!(f.len(), ms.len());
            assert_eq!(f.kind(), kind);
            for (key, m) in &ms {
                let (n, k) = m.dims();
                let got = f.matrix(key, n, k).expect("in the file");
                assert!(got.mapped_bytes() > 0, "{key}: used in place");
                assert_eq!(got.mapped_bytes(), m.bytes());
                assert_eq!(fingerprint_of(kind, &got), fingerprint_of(kind, m), "{key}");
                assert!(f.matrix(key, n + 1, k).is_none(), "wrong shape");
                assert!(f.matrix(key, n, k + 64).is_none(), "wrong width");
            }
            assert!(f.matrix("absent.weight", 5, 100).is_none());
            assert!(matches!(
                unsafe { QuantFile::open(&dir, kind, "src-b") }.unwrap(),
                Found::Stale(_)
            ));
            drop(f);
            std::fs::remove_file(&path).unwrap();
            assert!(matches!(
                unsafe { QuantFile::open(&dir, kind, "src-a") }.unwrap(),
                Found::None
            ));
            std::fs::remove_dir_all(&dir).ok();
        }
    }
}
