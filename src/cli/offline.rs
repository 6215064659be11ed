//! Offline tools: `render`, `synth`, `fit-pca`. They use exactly the code the server uses
//! (`render` prepares through [`crate::engine::Preparer`]).

use std::path::PathBuf;

use anyhow::Context;

use crate::api::{self, Limits};
use crate::engine::Preparer;
use crate::scene::pca::PcaBasis;
use crate::scene::render::{self, GT_COLOR, RenderConfig};
use crate::scene::{BevGrid, DType, Extent};
use crate::synth::{self, SynthConfig, SynthLayout};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub source: super::SceneSource,
    /// Output PNG.
    #[arg(long, default_value = "bev_hd_map.png")]
    pub out: PathBuf,
    /// Frozen PCA basis; without it PCA is fitted on this frame.
    #[arg(long)]
    pub pca_basis: Option<PathBuf>,
    /// Image side, pixels (multiple of 28).
    #[arg(long, default_value_t = 448)]
    pub image_size: u32,
    /// Half-extent around the ego, metres.
    #[arg(long, default_value_t = 50.0)]
    pub extent_m: f64,
    /// Draw the record's ground-truth trajectory (orange).
    #[arg(long)]
    pub gt: bool,
}

pub fn render(args: RenderArgs) -> anyhow::Result<()> {
    let rec = args.source.load()?;
    let req = rec
        .request
        .as_ref()
        .context("scene record has no request")?;
    let basis = args.pca_basis.as_deref().map(PcaBasis::load).transpose()?;
    let cfg = RenderConfig {
        image_size: args.image_size,
        extent: Extent::square(args.extent_m),
    };
    let mut r = Preparer::new(Limits::default(), basis, cfg)?
        .prepare(req)?
        .rendered;
    if args.gt
        && let Ok(gt) = api::trajectory_from_proto(&rec.ground_truth, "ground_truth")
    {
        render::draw_trajectory(&mut r.image, &cfg, &gt, GT_COLOR);
    }
    std::fs::write(&args.out, render::encode_png(&r.image)?)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}: {} ({}x{}), PCA {} explained variance {:.3} {:.3} {:.3}, pca {:.1} ms, render {:.1} ms",
        rec.scene_id,
        args.out.display(),
        r.image.width(),
        r.image.height(),
        if r.frozen_pca { "frozen" } else { "per-frame" },
        r.explained_variance[0],
        r.explained_variance[1],
        r.explained_variance[2],
        r.pca_ms,
        r.render_ms
    );
    Ok(())
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum LayoutArg {
    /// CHW, rows to the car's right, columns forward (BEVFusion's native (C, X, Y)).
    Bevfusion,
    /// HWC, row 0 = front, column 0 = left.
    ForwardUp,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum DTypeArg {
    F32,
    F16,
    Bf16,
}

#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output directory (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes; scenario types cycle, so any count >= 8 covers all of them.
    #[arg(long, default_value_t = 64)]
    pub count: usize,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// BEV channels.
    #[arg(long, default_value_t = 64)]
    pub channels: usize,
    /// Grid side (cells); the grid covers +-grid*cell/2 m.
    #[arg(long, default_value_t = 200)]
    pub grid: usize,
    #[arg(long, value_enum, default_value = "bevfusion")]
    pub layout: LayoutArg,
    #[arg(long, value_enum, default_value = "f16")]
    pub dtype: DTypeArg,
}

pub fn synth(args: SynthArgs) -> anyhow::Result<()> {
    let cfg = SynthConfig {
        channels: args.channels,
        grid: args.grid,
        layout: match args.layout {
            LayoutArg::Bevfusion => SynthLayout::Bevfusion,
            LayoutArg::ForwardUp => SynthLayout::ForwardUp,
        },
        dtype: match args.dtype {
            DTypeArg::F32 => DType::F32,
            DTypeArg::F16 => DType::F16,
            DTypeArg::Bf16 => DType::BF16,
        },
        ..Default::default()
    };
    cfg.validate()?;
    let t = std::time::Instant::now();
    let records = synth::generate_split(args.count, args.seed, &cfg);
    synth::dataset::write_dataset(&args.out, records, &cfg)?;
    println!(
        "wrote {} scenes to {} in {:.1} s",
        args.count,
        args.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct FitPcaArgs {
    /// Dataset directory (from `synth`, or any source in the same format).
    #[arg(long)]
    pub data: PathBuf,
    /// Output basis (safetensors).
    #[arg(long, default_value = "pca_basis.safetensors")]
    pub out: PathBuf,
    /// Pixels sampled per scene.
    #[arg(long, default_value_t = 4096)]
    pub samples_per_scene: usize,
    /// Use at most this many scenes (0 = all).
    #[arg(long, default_value_t = 0)]
    pub max_scenes: usize,
}

/// Keeps an evenly strided subset of a grid's pixels, as a 1-row grid: PCA ignores layout, and
/// this bounds memory to `samples x C` per scene however large the dataset.
fn subsample(grid: &BevGrid, n: usize) -> BevGrid {
    let pixels = grid.rows * grid.cols;
    let step = (pixels / n.max(1)).max(1);
    let c = grid.channels;
    let data: Vec<f32> = (0..pixels)
        .step_by(step)
        .take(n)
        .flat_map(|p| grid.data[p * c..(p + 1) * c].iter().copied())
        .collect();
    BevGrid {
        rows: 1,
        cols: data.len() / c,
        channels: c,
        data,
        frame: grid.frame,
    }
}

pub fn fit_pca(args: FitPcaArgs) -> anyhow::Result<()> {
    let ds = synth::dataset::Dataset::open(&args.data)?;
    let limits = Limits::default();
    let mut samples = Vec::new();
    for (i, rec) in ds.iter().enumerate() {
        if args.max_scenes > 0 && i >= args.max_scenes {
            break;
        }
        let rec = rec?;
        let bev = rec
            .request
            .as_ref()
            .and_then(|r| r.bev.as_ref())
            .with_context(|| format!("{}: no BEV tensor", rec.scene_id))?;
        let grid = api::bev_from_proto(bev, &limits.tensor)
            .with_context(|| format!("decoding {}", rec.scene_id))?;
        samples.push(subsample(&grid, args.samples_per_scene));
    }
    anyhow::ensure!(!samples.is_empty(), "no scenes in {}", args.data.display());
    let (basis, ev) = PcaBasis::fit(samples.iter(), usize::MAX)?;
    basis.save_with_explained_variance(&args.out, Some(ev))?;
    println!(
        "fitted PCA on {} scenes x {} px, C = {}: explained variance {:.3} {:.3} {:.3} (sum {:.3}) -> {}",
        samples.len(),
        args.samples_per_scene,
        basis.channels(),
        ev[0],
        ev[1],
        ev[2],
        ev.iter().sum::<f32>(),
        args.out.display()
    );
    Ok(())
}
