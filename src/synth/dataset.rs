//! On-disk scene datasets (`bevvlm-scenes/v1`).
//!
//! A dataset is one directory:
//!
//! ```text
//! <dir>/manifest.json
//! <dir>/<scene_id>.pb      one per scene
//! ```
//!
//! `<scene_id>.pb` is a single protobuf-encoded `bevvlm.v1.SceneRecord`
//! (`proto/bevvlm/v1/dataset.proto`, no length prefix): the exact `PlanRequest` a vehicle would
//! send (BEV tensor, GLOBAL-frame map, pose, status, command) plus the six EGO-frame
//! ground-truth waypoints and the agents' future boxes used by the collision metric.
//!
//! `manifest.json`:
//!
//! ```json
//! {
//!   "format": "bevvlm-scenes/v1",
//!   "count": 2,
//!   "config": {"channels": 64, "grid": 200, "cell_m": 0.5, "layout": "bevfusion",
//!              "dtype": "f16", "noise_std": 0.1},
//!   "scenes": [
//!     {"id": "synth-straight-123", "scenario": "straight", "file": "synth-straight-123.pb"},
//!     {"id": "synth-curve-456", "scenario": "curve", "file": "synth-curve-456.pb"}
//!   ]
//! }
//! ```
//!
//! - `config` is the [`SynthConfig`] the tensors were generated with: `layout` is `bevfusion`
//!   (CHW, rows = ego right, columns = forward) or `forward_up` (HWC, row 0 in front, column 0
//!   on the left); `dtype` is `f16`, `bf16` or `f32`. Each record's `BevTensor` repeats shape,
//!   dtype, layout, extent and axis directions, so a reader never needs the config to decode.
//! - `scenes` is in generation order; `file` is relative to the directory. Scene ids are unique
//!   and safe file names (`[A-Za-z0-9_.-]`).
//! - The manifest is written last (via a temporary file and a rename), so a directory with a
//!   manifest is complete.
//!
//! Any other source (e.g. converted nuScenes samples) can be stored in the same format; the
//! `config` then describes its tensors.

use std::borrow::Borrow;
use std::path::{Path, PathBuf};

use prost::Message;
use serde::{Deserialize, Serialize};

use super::{ScenarioKind, SynthConfig, SynthLayout, dtype_name, generate, parse_dtype};
use crate::proto::SceneRecord;
use crate::rng::derive;
use crate::{Error, Result};

/// The `format` string of this version: v2 adds the `generator` object (the scene
/// distribution, [`super::generator_description`]) and marks the v2 generator (ego status
/// without the future, route commands, the agent-motion BEV plane). v1 manifests still read.
pub const FORMAT: &str = "bevvlm-scenes/v2";
/// The previous version, still accepted by [`read_manifest`].
pub const FORMAT_V1: &str = "bevvlm-scenes/v1";
/// Name of the manifest file inside a dataset directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// One scene listed in the manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestEntry {
    pub id: String,
    pub scenario: String,
    /// Record file, relative to the dataset directory.
    pub file: String,
}

/// A parsed `manifest.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub count: usize,
    pub config: SynthConfig,
    pub scenes: Vec<ManifestEntry>,
    /// v2: the generator's scene distribution (absent in v1 and for non-synthetic sources).
    pub generator: Option<serde_json::Value>,
}

#[derive(Serialize, Deserialize)]
struct ConfigJson {
    channels: usize,
    grid: usize,
    cell_m: f64,
    layout: String,
    dtype: String,
    noise_std: f32,
}

#[derive(Serialize, Deserialize)]
struct ManifestJson {
    format: String,
    count: usize,
    config: ConfigJson,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    generator: Option<serde_json::Value>,
    scenes: Vec<ManifestEntry>,
}

impl Manifest {
    fn to_json(&self) -> ManifestJson {
        let c = &self.config;
        ManifestJson {
            format: self.format.clone(),
            count: self.count,
            config: ConfigJson {
                channels: c.channels,
                grid: c.grid,
                cell_m: c.cell_m,
                layout: c.layout.as_str().to_string(),
                dtype: dtype_name(c.dtype).to_string(),
                noise_std: c.noise_std,
            },
            generator: self.generator.clone(),
            scenes: self.scenes.clone(),
        }
    }

    fn from_json(j: ManifestJson, path: &Path) -> Result<Self> {
        let bad = |field: &str, e: Error| {
            Error::config(
                format!("{}: {field}", path.display()),
                match e {
                    Error::InvalidArgument { reason, .. } => reason,
                    other => other.to_string(),
                },
            )
        };
        if j.format != FORMAT && j.format != FORMAT_V1 {
            return Err(Error::config(
                format!("{}: format", path.display()),
                format!("{:?} is not {FORMAT:?} (or {FORMAT_V1:?})", j.format),
            ));
        }
        if j.count != j.scenes.len() {
            return Err(Error::config(
                format!("{}: count", path.display()),
                format!("says {} but {} scenes are listed", j.count, j.scenes.len()),
            ));
        }
        for (i, s) in j.scenes.iter().enumerate() {
            check_file_name(&s.file).map_err(|e| bad(&format!("scenes[{i}].file"), e))?;
        }
        let config = SynthConfig {
            channels: j.config.channels,
            grid: j.config.grid,
            cell_m: j.config.cell_m,
            layout: j
                .config
                .layout
                .parse::<SynthLayout>()
                .map_err(|e| bad("config.layout", e))?,
            dtype: parse_dtype(&j.config.dtype).map_err(|e| bad("config.dtype", e))?,
            noise_std: j.config.noise_std,
        };
        Ok(Manifest {
            format: j.format,
            count: j.count,
            config,
            scenes: j.scenes,
            generator: j.generator,
        })
    }
}

/// Scene ids become file names: allow only a conservative character set, no `..`.
fn check_file_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name != "."
        && name != ".."
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'));
    if ok {
        Ok(())
    } else {
        Err(Error::config(
            "scene_id",
            format!("{name:?} is not a safe file name ([A-Za-z0-9_.-])"),
        ))
    }
}

fn io_err(what: &str, path: &Path, e: std::io::Error) -> Error {
    Error::io(format!("{what} {}", path.display()), e)
}

/// Writes `records` into `dir` (created if missing): one `<scene_id>.pb` each, then
/// `manifest.json` with `cfg`. Records are streamed, so an iterator of generated scenes never
/// has to fit in memory. Existing files of the same names are overwritten.
pub fn write_dataset<I>(dir: &Path, records: I, cfg: &SynthConfig) -> Result<()>
where
    I: IntoIterator,
    I::Item: Borrow<SceneRecord>,
{
    std::fs::create_dir_all(dir).map_err(|e| io_err("creating dataset directory", dir, e))?;
    let mut scenes: Vec<ManifestEntry> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    let mut all_synth = true;
    for rec in records {
        let rec = rec.borrow();
        all_synth &=
            rec.scenario.parse::<ScenarioKind>().is_ok() && rec.scene_id.starts_with("synth-");
        check_file_name(&rec.scene_id).map_err(|e| match e {
            Error::InvalidArgument { reason, .. } => Error::config(
                format!("{}: scenes[{}].scene_id", dir.display(), scenes.len()),
                reason,
            ),
            other => other,
        })?;
        if !seen.insert(rec.scene_id.clone()) {
            return Err(Error::config(
                format!("{}: scenes[{}].scene_id", dir.display(), scenes.len()),
                format!("duplicate scene id {:?}", rec.scene_id),
            ));
        }
        let file = format!("{}.pb", rec.scene_id);
        let path = dir.join(&file);
        std::fs::write(&path, rec.encode_to_vec())
            .map_err(|e| io_err("writing scene record", &path, e))?;
        scenes.push(ManifestEntry {
            id: rec.scene_id.clone(),
            scenario: rec.scenario.clone(),
            file,
        });
    }
    let manifest = Manifest {
        format: FORMAT.to_string(),
        count: scenes.len(),
        config: cfg.clone(),
        generator: (all_synth && !scenes.is_empty()).then(super::generator_description),
        scenes,
    };
    let json = serde_json::to_vec_pretty(&manifest.to_json())
        .map_err(|e| Error::Internal(format!("serialising manifest: {e}")))?;
    let tmp = dir.join(format!("{MANIFEST_FILE}.tmp"));
    let path = dir.join(MANIFEST_FILE);
    std::fs::write(&tmp, json).map_err(|e| io_err("writing manifest", &tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| io_err("renaming manifest to", &path, e))?;
    Ok(())
}

/// Reads and checks `<dir>/manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| io_err("reading manifest", &path, e))?;
    let j: ManifestJson = serde_json::from_slice(&bytes).map_err(|e| {
        Error::config(
            path.display().to_string(),
            format!("not a {FORMAT} manifest: {e}"),
        )
    })?;
    Manifest::from_json(j, &path)
}

/// Reads one `SceneRecord` file.
pub fn read_record(path: &Path) -> Result<SceneRecord> {
    let bytes = std::fs::read(path).map_err(|e| io_err("reading scene record", path, e))?;
    SceneRecord::decode(bytes.as_slice()).map_err(|e| {
        Error::config(
            path.display().to_string(),
            format!("not a SceneRecord: {e}"),
        )
    })
}

/// An opened dataset: the manifest in memory, records loaded on demand.
#[derive(Debug, Clone)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
}

impl Dataset {
    /// Opens `dir` by reading its manifest (no record is read yet).
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self> {
        let dir = dir.into();
        let manifest = read_manifest(&dir)?;
        Ok(Dataset { dir, manifest })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn config(&self) -> &SynthConfig {
        &self.manifest.config
    }

    pub fn entries(&self) -> &[ManifestEntry] {
        &self.manifest.scenes
    }

    pub fn len(&self) -> usize {
        self.manifest.scenes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.manifest.scenes.is_empty()
    }

    /// Path of scene `i`'s record file.
    pub fn path(&self, i: usize) -> Option<PathBuf> {
        self.manifest.scenes.get(i).map(|e| self.dir.join(&e.file))
    }

    /// Loads scene `i` and checks that it is the scene the manifest lists.
    pub fn load(&self, i: usize) -> Result<SceneRecord> {
        let entry = self.manifest.scenes.get(i).ok_or_else(|| {
            Error::config(
                format!("{}: scenes", self.dir.display()),
                format!("index {i} out of range (dataset has {})", self.len()),
            )
        })?;
        let path = self.dir.join(&entry.file);
        let rec = read_record(&path)?;
        if rec.scene_id != entry.id {
            return Err(Error::config(
                path.display().to_string(),
                format!(
                    "holds scene {:?}, manifest says {:?}",
                    rec.scene_id, entry.id
                ),
            ));
        }
        Ok(rec)
    }

    /// All records in manifest order, each read when the iterator reaches it.
    pub fn iter(&self) -> impl Iterator<Item = Result<SceneRecord>> + '_ {
        (0..self.len()).map(move |i| self.load(i))
    }
}

/// `n` scenes for one split: scene `i` has kind `ScenarioKind::ALL[i % 8]` (so any `n >= 8`
/// covers every kind, in equal shares up to one) and seed `derive(seed, i)`, which is stored
/// in the record so that `generate(kind, record.seed, cfg)` reproduces it. Different split
/// seeds give unrelated scenes. Scenes are generated lazily as the iterator is advanced.
///
/// # Panics
/// Like [`generate`], if `cfg` is invalid (checked once, up front).
pub fn generate_split(
    n: usize,
    seed: u64,
    cfg: &SynthConfig,
) -> impl ExactSizeIterator<Item = SceneRecord> + use<> {
    if let Err(e) = cfg.validate() {
        panic!("invalid SynthConfig: {e}");
    }
    let cfg = cfg.clone();
    (0..n).map(move |i| {
        let kind = ScenarioKind::ALL[i % ScenarioKind::ALL.len()];
        generate(kind, split_seed(seed, i), &cfg)
    })
}

/// Seed of scene `i` of a split.
pub fn split_seed(seed: u64, i: usize) -> u64 {
    derive(seed, 0x5_0117 ^ ((i as u64) << 8))
}
