//! The int8 weights saved beside a checkpoint (`bevvlm quantize`), so that `--weights int8`
//! loads without quantizing.
//!
//! Quantizing a 3B checkpoint at load takes 15-20 s on two cores (issue 16's load target is
//! 5 s). `bevvlm quantize --model DIR` writes the blocks the loader made to
//! `DIR/bevvlm-int8.safetensors`; a later `--weights int8` load maps that file and computes
//! from it in place, as `--weights bf16` does with the checkpoint's own bytes.
//!
//! The file is plain safetensors: per matrix `KEY.qs` (`I8`, `[n, kp]`, the kernels' chunk
//! order) and `KEY.scales` (`F16`, `[n, kp / 32]`), `KEY` the checkpoint names of the tensors
//! stacked into it (`...q_proj.weight+...k_proj.weight+...v_proj.weight`). We write it
//! ourselves rather than with the safetensors crate to place the data: the header is padded
//! to 64 bytes and every `qs` (a multiple of 64 bytes) comes before the scales, so each
//! matrix's int8 chunks are cache-line aligned in the map as the kernels want. Its metadata
//! records the format version and a fingerprint of the checkpoint files (name, size and a
//! hash of each safetensors header); a file whose fingerprint differs is ignored with a
//! warning and the matrices are quantized again.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::mmap::{MmapWeights, populate};
use crate::kernels::SharedBytes;
use crate::kernels::q8::Q8Matrix;
use crate::{Error, Result};

/// The file's name in the checkpoint directory.
pub const FILE_NAME: &str = "bevvlm-int8.safetensors";
const FORMAT: &str = "bevvlm-int8";
/// Bumped whenever the block layout or the quantization changes.
const VERSION: &str = "1";
const ALIGN: usize = 64;

/// 64-bit FNV-1a (stable across builds, unlike `std`'s hasher).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Identifies the checkpoint files the int8 blocks were made from (their names and mapped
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

/// Writes `matrices` (key, blocks) to `dir`'s [`FILE_NAME`] (through a temporary file and a
/// rename, so a reader never sees half a file); returns its path and size.
pub fn write(
    dir: &Path,
    matrices: &[(String, Arc<Q8Matrix>)],
    source: &str,
) -> Result<(PathBuf, u64)> {
    let mut header = serde_json::Map::new();
    let mut meta = serde_json::Map::new();
    meta.insert("format".into(), FORMAT.into());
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
    for (key, m) in matrices {
        let (qs, _) = m.raw_parts();
        let n = m.dims().0;
        entry(
            format!("{key}.qs"),
            "I8",
            [n, qs.len() / n.max(1)],
            qs.len(),
        );
    }
    for (key, m) in matrices {
        let (_, scales) = m.raw_parts();
        let n = m.dims().0;
        let cols = scales.len() / n.max(1);
        entry(format!("{key}.scales"), "F16", [n, cols], 2 * scales.len());
    }
    let mut json = serde_json::to_vec(&serde_json::Value::Object(header))
        .map_err(|e| Error::config(FILE_NAME, e.to_string()))?;
    // Pad the header with spaces (allowed by the format) so the data starts 64-aligned.
    json.resize((8 + json.len()).div_ceil(ALIGN) * ALIGN - 8, b' ');
    let path = dir.join(FILE_NAME);
    let tmp = dir.join(format!(".{FILE_NAME}.{}.tmp", std::process::id()));
    let io = |e| Error::io(format!("writing {}", tmp.display()), e);
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 22, file);
    w.write_all(&(json.len() as u64).to_le_bytes())
        .map_err(io)?;
    w.write_all(&json).map_err(io)?;
    for (_, m) in matrices {
        let (qs, _) = m.raw_parts();
        // SAFETY: i8 and u8 have the same size and every bit pattern.
        let bytes = unsafe { std::slice::from_raw_parts(qs.as_ptr().cast::<u8>(), qs.len()) };
        w.write_all(bytes).map_err(io)?;
    }
    for (_, m) in matrices {
        let (_, scales) = m.raw_parts();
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

/// `maps` with `dir`'s saved int8 blocks attached, if they were made from these checkpoint
/// files; a stale file is logged and left alone (the matrices are quantized at load).
pub fn attach(maps: MmapWeights, dir: &Path) -> Result<MmapWeights> {
    let source = fingerprint(maps.files());
    // SAFETY: read-only map; the model directory must not change while the model lives (as
    // for the checkpoint's own maps).
    match unsafe { Int8File::open(dir, &source) }? {
        Found::None => Ok(maps),
        Found::Stale(why) => {
            tracing::warn!(
                file = %dir.join(FILE_NAME).display(),
                why,
                "ignoring the saved int8 weights; quantizing at load (run `bevvlm quantize` again)"
            );
            Ok(maps)
        }
        Found::Fresh(f) => {
            tracing::info!(
                matrices = f.len(),
                file = FILE_NAME,
                "int8 weights from the saved file"
            );
            Ok(maps.with_int8(f))
        }
    }
}

/// Byte offsets of one matrix's arrays in the map, and its `[n, kp]`.
struct Entry {
    qs: usize,
    scales: usize,
    n: usize,
    kp: usize,
}

/// A mapped int8 file.
pub struct Int8File {
    map: Arc<memmap2::Mmap>,
    index: HashMap<String, Entry>,
}

impl std::fmt::Debug for Int8File {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Int8File({} matrices)", self.index.len())
    }
}

/// What [`Int8File::open`] found.
pub enum Found {
    /// No file.
    None,
    /// A file made from other checkpoint files, or by another format version.
    Stale(String),
    Fresh(Int8File),
}

impl Int8File {
    /// Maps `dir`'s [`FILE_NAME`] if it was made from checkpoint files with fingerprint
    /// `source` by this format version.
    ///
    /// # Safety
    /// The file must not change while the value (or a matrix from it) lives, as for any map.
    pub unsafe fn open(dir: &Path, source: &str) -> Result<Found> {
        let path = dir.join(FILE_NAME);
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
        if get("format") != FORMAT || get("version") != VERSION {
            return Ok(Found::Stale(format!(
                "format {:?} version {:?}, this build reads {FORMAT} {VERSION}",
                get("format"),
                get("version")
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
            if let (Some(key), [n, kp]) = (name.strip_suffix(".qs"), shape.as_slice()) {
                qs.insert(key.to_string(), (off, *n, *kp));
            } else if let Some(key) = name.strip_suffix(".scales") {
                scales.insert(key.to_string(), off);
            } else {
                return Err(bad(format!("unexpected tensor {name} of shape {shape:?}")));
            }
        }
        let mut index = HashMap::new();
        for (key, (q, n, kp)) in qs {
            let s = *scales
                .get(&key)
                .ok_or_else(|| bad(format!("{key}: int8 values without scales")))?;
            index.insert(
                key,
                Entry {
                    qs: q,
                    scales: s,
                    n,
                    kp,
                },
            );
        }
        Ok(Found::Fresh(Int8File {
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

    /// Matrix `key` as `[n, k]` blocks in place, its pages made resident; `None` if the file
    /// has no such matrix (or not of that shape).
    pub fn matrix(&self, key: &str, n: usize, k: usize) -> Option<Q8Matrix> {
        let e = self.index.get(key)?;
        if e.n != n || e.kp != k.div_ceil(ALIGN) * ALIGN {
            return None;
        }
        let bytes: SharedBytes = self.map.clone();
        let m = Q8Matrix::mapped(bytes, e.qs, e.scales, n, k)?;
        populate(&self.map, e.qs, n * e.kp);
        populate(&self.map, e.scales, n * e.kp / 16);
        Some(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(n: usize, k: usize, seed: u32) -> Q8Matrix {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        let w: Vec<f32> = (0..n * k)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                s as f32 / u32::MAX as f32 - 0.5
            })
            .collect();
        Q8Matrix::quantize(&w, n, k)
    }

    #[test]
    fn written_blocks_map_back_in_place_and_stale_files_are_refused() {
        let dir = std::env::temp_dir().join(format!("bevvlm-int8-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ms: Vec<(String, Arc<Q8Matrix>)> = [(5, 100, 1), (3, 64, 2), (17, 300, 3)]
            .into_iter()
            .map(|(n, k, s)| (format!("m{s}.weight"), Arc::new(matrix(n, k, s))))
            .collect();
        let (path, size) = write(&dir, &ms, "src-a").unwrap();
        assert!(size > 0 && path.exists());
        // SAFETY: nothing writes the file while it is mapped.
        let Found::Fresh(f) = unsafe { Int8File::open(&dir, "src-a") }.unwrap() else {
            panic!("the file just written is fresh");
        };
        assert_eq!(f.len(), 3);
        for (key, m) in &ms {
            let (n, k) = m.dims();
            let got = f.matrix(key, n, k).expect("in the file");
            assert!(got.is_mapped());
            assert_eq!(got.raw_parts(), m.raw_parts(), "{key}");
            let x: Vec<f32> = (0..2 * k).map(|i| (i as f32 * 0.37).sin()).collect();
            assert_eq!(got.forward(&x, 2, None), m.forward(&x, 2, None));
            assert!(f.matrix(key, n + 1, k).is_none(), "wrong shape");
        }
        assert!(f.matrix("absent.weight", 5, 100).is_none());
        assert!(matches!(
            unsafe { Int8File::open(&dir, "src-b") }.unwrap(),
            Found::Stale(_)
        ));
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(
            unsafe { Int8File::open(&dir, "src-a") }.unwrap(),
            Found::None
        ));
        std::fs::remove_dir_all(&dir).ok();
    }
}
