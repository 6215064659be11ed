//! `export-sft`: a dataset (or freshly generated synthetic scenes) as a multimodal supervised
//! fine-tuning set, in the sharegpt `messages` + `images` JSONL format that LLaMA-Factory and
//! ms-swift read, and that `tools/train/train.py` trains on.
//!
//! Every image is prepared by exactly the serving code path ([`crate::engine::Preparer`] with
//! the default limits and the model's frozen PCA basis and image settings, then
//! `render::encode_png`), so a model trained on the export sees byte-identical images to what
//! the server feeds it. Prompts and targets come from `planner::vlm::format` (`render_prompt`,
//! `format_waypoints`), the same strings the planner uses.
//!
//! Output directory:
//! - `images/<scene_id>.png`: the BEV-HD map of each exported scene;
//! - `train.jsonl`: one line per scene, `{"messages": [{"role": "user", "content":
//!   "<image>PROMPT"}, {"role": "assistant", "content": "TARGET"}], "images":
//!   ["images/<scene_id>.png"], "scene_id": ..., "scenario": ...}`;
//! - `meta.jsonl`: per scene (same order) the full-precision ground truth and ego status, for
//!   evaluation scripts (L2 against the ground truth and the constant-velocity baseline), and
//!   the other agents' future boxes, for training-only perception targets;
//! - `dataset_info.json`: the LLaMA-Factory dataset registration (`--dataset <name>`);
//! - `export.json`: what was exported with which settings.
//!
//! Records with `ground_truth_valid = false` (a future cut short and padded) are skipped and
//! counted.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;

use crate::api::{self, Limits};
use crate::engine::{Prepared, Preparer};
use crate::planner::vlm::config::{self as vlm_config, VlmConfig};
use crate::planner::vlm::format::{format_waypoints, render_prompt};
use crate::proto::{self, SceneRecord};
use crate::scene::pca::PcaBasis;
use crate::scene::render::{self, RenderConfig};
use crate::scene::{Command, Extent};
use crate::synth::{self, ScenarioKind, SynthConfig};

/// The placeholder LLaMA-Factory and ms-swift replace with the image's tokens.
pub const IMAGE_PLACEHOLDER: &str = "<image>";
/// File names inside the output directory.
pub const TRAIN_FILE: &str = "train.jsonl";
pub const META_FILE: &str = "meta.jsonl";
pub const DATASET_INFO_FILE: &str = "dataset_info.json";
pub const SUMMARY_FILE: &str = "export.json";
pub const IMAGES_DIR: &str = "images";

#[derive(clap::Args, Debug)]
pub struct ExportSftArgs {
    /// Dataset directory (from `synth`, or any source in the same format).
    #[arg(
        long,
        required_unless_present = "synth_count",
        conflicts_with = "synth_count"
    )]
    pub data: Option<PathBuf>,
    /// Generate this many synthetic scenes instead of reading a dataset: the same scenes as
    /// `synth --count N --seed S` (with the same --channels / --grid), nothing written but the
    /// export.
    #[arg(long)]
    pub synth_count: Option<usize>,
    /// Base seed of the generated split (with --synth-count).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// BEV channels of generated scenes (with --synth-count).
    #[arg(long, default_value_t = 64)]
    pub channels: usize,
    /// Grid side of generated scenes, cells of 0.5 m (with --synth-count).
    #[arg(long, default_value_t = 200)]
    pub grid: usize,
    /// Output directory (created; existing files of the same names are overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// The model's `bevvlm.json` (image size, extent, prompt template, output format, PCA
    /// basis), or a model directory holding one.
    #[arg(long, value_name = "FILE")]
    pub model_config: PathBuf,
    /// Frozen PCA basis; overrides the model config's `pca_basis` (which is relative to the
    /// config's directory). Without either, PCA is fitted per frame, as the server does.
    #[arg(long)]
    pub pca_basis: Option<PathBuf>,
    /// Dataset name registered in `dataset_info.json`.
    #[arg(long, default_value = "bevvlm_sft")]
    pub name: String,
    /// Worker threads (scene generation, decoding and rendering run in parallel).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
}

/// One line of `train.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct SftLine {
    pub messages: [Message; 2],
    pub images: [String; 1],
    pub scene_id: String,
    pub scenario: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Message {
    pub role: &'static str,
    pub content: String,
}

/// One line of `meta.jsonl`: the numbers behind the strings, at full precision.
#[derive(Debug, Clone, Serialize)]
pub struct MetaLine {
    pub scene_id: String,
    pub scenario: String,
    /// EGO-frame `[x, y]` at t = 0.5 .. 3.0 s (not rounded, not clamped).
    pub ground_truth: Vec<[f64; 2]>,
    /// m/s, EGO frame (x forward, y left); zeros when the request has no ego status.
    pub velocity: [f64; 2],
    pub acceleration: [f64; 2],
    pub yaw_rate: f64,
    pub command: &'static str,
    pub prompt: String,
    pub target: String,
    /// The other road users' future boxes (EGO frame of now, t = 0.5 .. 3.0 s), the record's
    /// `agents`: what training-only perception targets are computed from (never a model input).
    pub agents: Vec<MetaAgent>,
}

/// One agent of [`MetaLine::agents`].
#[derive(Debug, Clone, Serialize)]
pub struct MetaAgent {
    /// `"vehicle"`, `"pedestrian"` or `"unspecified"`.
    pub kind: &'static str,
    /// `[x, y, yaw, length, width]` per future step.
    pub boxes: Vec<[f64; 5]>,
}

/// One exported scene.
#[derive(Debug, Clone)]
pub struct SftExample {
    pub line: SftLine,
    pub meta: MetaLine,
    /// The BEV-HD map PNG, as the server's `Render` returns it.
    pub png: Vec<u8>,
}

/// The model settings an export renders and formats with.
#[derive(Debug, Clone)]
pub struct ExportSettings {
    pub model: VlmConfig,
    /// The serving preparation with the model's basis and image settings.
    pub preparer: Preparer,
    pub basis_path: Option<PathBuf>,
}

impl ExportSettings {
    /// Reads `bevvlm.json` (a file, or a directory holding one) and the PCA basis.
    pub fn load(model_config: &Path, pca_basis: Option<&Path>) -> anyhow::Result<Self> {
        let (model, dir) = if model_config.is_dir() {
            (VlmConfig::load(model_config)?, model_config.to_path_buf())
        } else {
            let s = std::fs::read_to_string(model_config)
                .with_context(|| format!("reading {}", model_config.display()))?;
            let c: VlmConfig = serde_json::from_str(&s)
                .with_context(|| format!("parsing {}", model_config.display()))?;
            c.validate()
                .map_err(|e| anyhow::anyhow!("{}: {e}", model_config.display()))?;
            let dir = model_config
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_default();
            (c, dir)
        };
        let basis_path = match pca_basis {
            Some(p) => Some(p.to_path_buf()),
            None => model.pca_basis_path(&dir),
        };
        let basis = basis_path
            .as_deref()
            .map(|p| PcaBasis::load(p).with_context(|| format!("loading {}", p.display())))
            .transpose()?;
        let render = RenderConfig {
            image_size: model.image_size,
            extent: Extent::square(model.extent_m),
        };
        Ok(ExportSettings {
            model,
            preparer: Preparer::new(Limits::default(), basis, render)?,
            basis_path,
        })
    }
}

fn command_name(c: Option<Command>) -> &'static str {
    match c {
        None => "none",
        Some(Command::Straight) => "go straight",
        Some(Command::Left) => "turn left",
        Some(Command::Right) => "turn right",
    }
}

/// A scene id usable as a file name (what `synth` writes; other sources are checked).
fn check_id(id: &str) -> anyhow::Result<()> {
    let ok = !id.is_empty()
        && id.len() <= 200
        && !id.starts_with('.')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    anyhow::ensure!(
        ok,
        "scene id {id:?} is not a safe file name ([A-Za-z0-9._-], not starting with '.')"
    );
    Ok(())
}

/// Exports one record: `None` when its ground truth is not valid.
pub fn export_record(
    rec: &SceneRecord,
    settings: &ExportSettings,
) -> anyhow::Result<Option<SftExample>> {
    if !rec.ground_truth_valid {
        return Ok(None);
    }
    check_id(&rec.scene_id)?;
    let req = rec
        .request
        .as_ref()
        .with_context(|| format!("{}: scene record has no request", rec.scene_id))?;
    let Prepared {
        scene, rendered, ..
    } = settings
        .preparer
        .prepare(req)
        .with_context(|| format!("{}: preparing the request", rec.scene_id))?;
    let gt = api::trajectory_from_proto(&rec.ground_truth, "ground_truth")
        .with_context(|| format!("{}: ground truth", rec.scene_id))?;
    let png = render::encode_png(&rendered.image)?;
    let prompt = render_prompt(&settings.model.prompt_template, &scene);
    let target = format_waypoints(&gt, &settings.model.output);
    let status = scene.status.unwrap_or_default();
    let line = SftLine {
        messages: [
            Message {
                role: "user",
                content: format!("{IMAGE_PLACEHOLDER}{prompt}"),
            },
            Message {
                role: "assistant",
                content: target.clone(),
            },
        ],
        images: [format!("{IMAGES_DIR}/{}.png", rec.scene_id)],
        scene_id: rec.scene_id.clone(),
        scenario: rec.scenario.clone(),
    };
    let meta = MetaLine {
        scene_id: rec.scene_id.clone(),
        scenario: rec.scenario.clone(),
        ground_truth: gt.iter().map(|w| [w.x, w.y]).collect(),
        velocity: status.velocity,
        acceleration: status.acceleration,
        yaw_rate: status.yaw_rate,
        command: command_name(scene.command),
        prompt,
        target,
        agents: rec
            .agents
            .iter()
            .map(|a| MetaAgent {
                kind: match proto::AgentKind::try_from(a.kind) {
                    Ok(proto::AgentKind::Vehicle) => "vehicle",
                    Ok(proto::AgentKind::Pedestrian) => "pedestrian",
                    _ => "unspecified",
                },
                boxes: a
                    .boxes
                    .iter()
                    .map(|b| [b.x, b.y, b.yaw, b.length, b.width])
                    .collect(),
            })
            .collect(),
    };
    Ok(Some(SftExample { line, meta, png }))
}

/// Where the records come from.
enum Source {
    Dataset(synth::Dataset),
    Synth {
        count: usize,
        seed: u64,
        cfg: SynthConfig,
    },
}

impl Source {
    fn len(&self) -> usize {
        match self {
            Source::Dataset(d) => d.len(),
            Source::Synth { count, .. } => *count,
        }
    }

    /// Record `i`: the dataset's, or scene `i` of `generate_split(count, seed, cfg)`.
    fn get(&self, i: usize) -> anyhow::Result<SceneRecord> {
        match self {
            Source::Dataset(d) => Ok(d.load(i)?),
            Source::Synth { seed, cfg, .. } => {
                let kind = ScenarioKind::ALL[i % ScenarioKind::ALL.len()];
                Ok(synth::generate(
                    kind,
                    synth::dataset::split_seed(*seed, i),
                    cfg,
                ))
            }
        }
    }

    fn describe(&self) -> serde_json::Value {
        match self {
            Source::Dataset(d) => serde_json::json!({"dataset": d.dir().display().to_string()}),
            Source::Synth { count, seed, cfg } => serde_json::json!({
                "synth": {"count": count, "seed": seed, "channels": cfg.channels, "grid": cfg.grid,
                          "cell_m": cfg.cell_m}
            }),
        }
    }
}

/// Summary of a finished export.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportSummary {
    pub exported: usize,
    pub skipped_invalid_gt: usize,
}

fn write_json_lines<T: Serialize>(path: &Path, rows: &[T]) -> anyhow::Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(f);
    for r in rows {
        serde_json::to_writer(&mut w, r)?;
        w.write_all(b"\n")?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Runs the export (the `export-sft` subcommand without argument parsing).
fn run(
    source: &Source,
    settings: &ExportSettings,
    out: &Path,
    name: &str,
    jobs: usize,
) -> anyhow::Result<ExportSummary> {
    let images = out.join(IMAGES_DIR);
    std::fs::create_dir_all(&images).with_context(|| format!("creating {}", images.display()))?;
    let n = source.len();
    let jobs = jobs.clamp(1, n.max(1));
    let t0 = Instant::now();
    let done = AtomicUsize::new(0);
    let skipped = AtomicUsize::new(0);
    let results: Vec<anyhow::Result<Vec<(usize, SftLine, MetaLine)>>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..jobs)
                .map(|w| {
                    let (done, skipped, images) = (&done, &skipped, &images);
                    s.spawn(move || -> anyhow::Result<Vec<(usize, SftLine, MetaLine)>> {
                        let mut rows = Vec::new();
                        for i in (w..n).step_by(jobs) {
                            let rec = source.get(i)?;
                            match export_record(&rec, settings)? {
                                Some(ex) => {
                                    let path = images.join(format!("{}.png", rec.scene_id));
                                    std::fs::write(&path, &ex.png)
                                        .with_context(|| format!("writing {}", path.display()))?;
                                    rows.push((i, ex.line, ex.meta));
                                }
                                None => {
                                    skipped.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                            let k = done.fetch_add(1, Ordering::Relaxed) + 1;
                            if k % 100 == 0 || k == n {
                                let dt = t0.elapsed().as_secs_f64();
                                eprintln!(
                                    "export-sft: {k}/{n} scenes ({} skipped: invalid ground truth), {:.1} scenes/s",
                                    skipped.load(Ordering::Relaxed),
                                    k as f64 / dt.max(1e-9)
                                );
                            }
                        }
                        Ok(rows)
                    })
                })
                .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("export worker panicked"))
            .collect()
    });
    let mut rows = Vec::with_capacity(n);
    for r in results {
        rows.extend(r?);
    }
    rows.sort_by_key(|r| r.0);
    // Two scenes with one id would overwrite each other's image.
    let mut seen = std::collections::HashSet::new();
    for (_, l, _) in &rows {
        anyhow::ensure!(
            seen.insert(l.scene_id.as_str()),
            "duplicate scene id {:?}",
            l.scene_id
        );
    }
    let lines: Vec<&SftLine> = rows.iter().map(|r| &r.1).collect();
    let metas: Vec<&MetaLine> = rows.iter().map(|r| &r.2).collect();
    write_json_lines(&out.join(TRAIN_FILE), &lines)?;
    write_json_lines(&out.join(META_FILE), &metas)?;

    let info = serde_json::json!({
        name: {
            "file_name": TRAIN_FILE,
            "formatting": "sharegpt",
            "columns": {"messages": "messages", "images": "images"},
            "tags": {
                "role_tag": "role",
                "content_tag": "content",
                "user_tag": "user",
                "assistant_tag": "assistant"
            }
        }
    });
    let p = out.join(DATASET_INFO_FILE);
    std::fs::write(&p, serde_json::to_string_pretty(&info)? + "\n")
        .with_context(|| format!("writing {}", p.display()))?;

    let summary = ExportSummary {
        exported: rows.len(),
        skipped_invalid_gt: skipped.load(Ordering::Relaxed),
    };
    let s = serde_json::json!({
        "format": "bevvlm-sft/v1",
        "exported": summary.exported,
        "skipped_invalid_ground_truth": summary.skipped_invalid_gt,
        "source": source.describe(),
        "pca_basis": settings.basis_path.as_ref().map(|p| p.display().to_string()),
        "image_size": settings.preparer.render_config().image_size,
        "extent_m": settings.model.extent_m,
        "model_config": settings.model,
        "model_config_format": vlm_config::FORMAT,
        "seconds": t0.elapsed().as_secs_f64(),
    });
    let p = out.join(SUMMARY_FILE);
    std::fs::write(&p, serde_json::to_string_pretty(&s)? + "\n")
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(summary)
}

/// The `export-sft` subcommand.
pub fn export_sft(args: ExportSftArgs) -> anyhow::Result<()> {
    let settings = ExportSettings::load(&args.model_config, args.pca_basis.as_deref())?;
    if settings.preparer.basis().is_none() {
        eprintln!(
            "export-sft: warning: no PCA basis (neither --pca-basis nor pca_basis in the model config): per-frame PCA"
        );
    }
    let source = match (&args.data, args.synth_count) {
        (Some(d), _) => Source::Dataset(synth::Dataset::open(d)?),
        (None, Some(count)) => {
            let cfg = SynthConfig {
                channels: args.channels,
                grid: args.grid,
                ..Default::default()
            };
            cfg.validate()?;
            Source::Synth {
                count,
                seed: args.seed,
                cfg,
            }
        }
        (None, None) => anyhow::bail!("give --data DIR or --synth-count N"),
    };
    let t = Instant::now();
    let s = run(&source, &settings, &args.out, &args.name, args.jobs)?;
    println!(
        "exported {} scenes ({} skipped: invalid ground truth) to {} in {:.1} s",
        s.exported,
        s.skipped_invalid_gt,
        args.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
