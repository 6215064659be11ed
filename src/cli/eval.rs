//! `eval`: a dataset through a planner (in-process or a server), scored as in the paper, with
//! the named baselines on the same scenes.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

use crate::api::{self, Limits};
use crate::engine::{Pipeline, Preparer};
use crate::eval::ablation::{self, Ablation, MirrorStats};
use crate::eval::{self, EvalSummary, Evaluation, Outcome};
use crate::planner::baseline::{ConstantVelocity, LaneFollow};
use crate::proto::{self, SceneRecord};
use crate::scene::pca::PcaBasis;
use crate::scene::render::{self, GT_COLOR, PRED_COLOR, RenderConfig};
use crate::synth;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Dataset directory (from `synth`).
    #[arg(long, conflicts_with = "synth_count")]
    pub data: Option<PathBuf>,
    /// Instead of a directory: generate this many synthetic scenes (all scenario types).
    #[arg(long)]
    pub synth_count: Option<usize>,
    /// Seed of the generated scenes (use one the training split did not use).
    #[arg(long, default_value_t = 99_000)]
    pub seed: u64,
    /// Channels of generated scenes.
    #[arg(long, default_value_t = 64)]
    pub channels: usize,
    /// Evaluate a running server instead of an in-process planner.
    #[arg(long)]
    pub addr: Option<String>,
    /// Skip the baselines.
    #[arg(long)]
    pub no_baselines: bool,
    /// Write the summaries as JSON.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
    /// Write one JSON line per scene for the main planner (full input): scene id, scenario,
    /// command, plan, ground truth, fallback / unparseable, lateral side taken, free-road
    /// braking (`kept` / `short`).
    #[arg(long, value_name = "FILE.jsonl")]
    pub scenes_out: Option<PathBuf>,
    /// Also plan every scene with parts of its input removed or replaced (BEV only, HD map
    /// only, prompt only, another scene's BEV) and mirrored, for the model and the baselines,
    /// and print the ablation table (in-process planners only).
    #[arg(long, conflicts_with = "addr")]
    pub ablations: bool,
    /// Write a PNG grid of example scenes (one per scenario; plan green, ground truth orange).
    #[arg(long, default_value = "out/eval_examples.png")]
    pub grid_out: PathBuf,
    #[command(flatten)]
    pub planner: super::serve::PlannerArgs,
}

/// Where the main planner runs.
enum Target {
    Local(Pipeline),
    Remote {
        rt: tokio::runtime::Runtime,
        client: super::client::Client,
    },
}

struct Progress {
    total: usize,
    start: Instant,
}

impl Progress {
    fn tick(&self, done: usize) {
        let width = 30;
        let filled = (done * width).checked_div(self.total).unwrap_or(width);
        let secs = self.start.elapsed().as_secs_f64();
        let eta = if done > 0 {
            secs / done as f64 * (self.total - done) as f64
        } else {
            0.0
        };
        eprint!(
            "\r[{}{}] {done}/{} {secs:.0} s, eta {eta:.0} s ",
            "=".repeat(filled),
            " ".repeat(width - filled),
            self.total
        );
        let _ = std::io::stderr().flush();
    }
}

/// A stream of scene records.
type Records = Box<dyn Iterator<Item = anyhow::Result<SceneRecord>>>;

fn records(args: &EvalArgs) -> anyhow::Result<(usize, Records)> {
    match (&args.data, args.synth_count) {
        (Some(dir), _) => {
            let ds = synth::dataset::Dataset::open(dir)?;
            let n = ds.len();
            let it = (0..n).map(move |i| ds.load(i).map_err(anyhow::Error::from));
            Ok((n, Box::new(it)))
        }
        (None, Some(n)) => {
            let cfg = synth::SynthConfig {
                channels: args.channels,
                ..Default::default()
            };
            cfg.validate()?;
            Ok((
                n,
                Box::new(synth::generate_split(n, args.seed, &cfg).map(Ok)),
            ))
        }
        (None, None) => anyhow::bail!("give --data DIR or --synth-count N"),
    }
}

/// Runs `pipeline` on an already validated scene, timing render + plan.
fn plan_local(
    pipeline: &Pipeline,
    scene: &crate::scene::Scene,
) -> (Outcome, Option<image::RgbImage>) {
    let t = Instant::now();
    let rendered = match pipeline.preparer().render(scene) {
        Ok(r) => r,
        Err(_) => {
            return (
                Outcome {
                    trajectory: None,
                    fallback: false,
                    unparseable: false,
                    latency_ms: 0.0,
                },
                None,
            );
        }
    };
    let out = pipeline.plan_rendered(scene, &rendered.image);
    let latency_ms = t.elapsed().as_secs_f64() * 1e3;
    let outcome = match out {
        Ok(o) => Outcome {
            trajectory: Some(o.trajectory),
            unparseable: o
                .fallback
                .as_deref()
                .is_some_and(|r| r.starts_with("unparseable")),
            fallback: o.fallback.is_some(),
            latency_ms,
        },
        Err(_) => Outcome {
            trajectory: None,
            fallback: false,
            unparseable: false,
            latency_ms,
        },
    };
    (outcome, Some(rendered.image))
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let mut target = match &args.addr {
        Some(addr) => {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            let client = rt.block_on(super::client::connect(addr))?;
            Target::Remote { rt, client }
        }
        None => {
            let loaded = args.planner.load()?;
            let cfg = args
                .planner
                .config(&loaded, ([127, 0, 0, 1], 0).into(), None);
            let basis = cfg.pca_basis.as_deref().map(PcaBasis::load).transpose()?;
            let preparer = Preparer::new(Limits::default(), basis, cfg.render)?;
            Target::Local(Pipeline::new(loaded.planner, preparer))
        }
    };
    let main_name = match &mut target {
        Target::Local(p) => p.info().model_id.clone(),
        Target::Remote { rt, client } => {
            rt.block_on(client.get_model_info(proto::GetModelInfoRequest {}))?
                .into_inner()
                .model_id
        }
    };
    let baselines: Vec<(String, Pipeline)> = if args.no_baselines {
        vec![]
    } else {
        // The baselines read no image: the default preparation is enough.
        let prep = || Preparer::new(Limits::default(), None, RenderConfig::default());
        let all: Vec<(String, Pipeline)> = vec![
            (
                ConstantVelocity::MODEL_ID.into(),
                Pipeline::new(std::sync::Arc::new(ConstantVelocity), prep()?),
            ),
            (
                LaneFollow::MODEL_ID.into(),
                Pipeline::new(std::sync::Arc::new(LaneFollow), prep()?),
            ),
        ];
        // A baseline under evaluation is not repeated as its own comparison.
        all.into_iter().filter(|(n, _)| *n != main_name).collect()
    };
    let (total, recs) = records(&args)?;
    let progress = Progress {
        total,
        start: Instant::now(),
    };
    let mut main_eval = Evaluation::default();
    let mut base_evals = vec![Evaluation::default(); baselines.len()];
    let mut examples: Vec<(String, image::RgbImage)> = Vec::new();
    let mut seen_scenarios = std::collections::BTreeSet::new();
    // Ablations: [ablation][planner] (planner 0 = the main one, then the baselines).
    let n_planners = 1 + baselines.len();
    let mut abl_evals = vec![vec![Evaluation::default(); n_planners]; Ablation::ALL.len()];
    let mut mirror_stats = vec![MirrorStats::default(); n_planners];
    let mut prev_bev: Option<crate::scene::BevGrid> = None;
    let mut scenes_out = match &args.scenes_out {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    for (i, rec) in recs.enumerate() {
        let rec = rec?;
        let req = rec.request.as_ref().context("record without request")?;
        let scene = api::scene_from_request(req, &Limits::default())
            .with_context(|| format!("{}: invalid request", rec.scene_id))?;
        let occ = eval::occupancy(&rec);
        let want_example = seen_scenarios.insert(rec.scenario.clone());
        let (outcome, image, render_cfg) = match &mut target {
            Target::Local(p) => {
                let (o, img) = plan_local(p, &scene);
                (o, img, *p.preparer().render_config())
            }
            Target::Remote { rt, client } => {
                let t = Instant::now();
                let r = rt.block_on(client.plan(req.clone()));
                let latency_ms = t.elapsed().as_secs_f64() * 1e3;
                let o = match r {
                    Ok(r) => Outcome::from_response(&r.into_inner(), latency_ms),
                    Err(_) => Outcome {
                        trajectory: None,
                        fallback: false,
                        unparseable: false,
                        latency_ms,
                    },
                };
                let mut img = None;
                let mut cfg = RenderConfig::default();
                if want_example {
                    let r = rt.block_on(client.render(req.clone()))?.into_inner();
                    img = Some(
                        image::load_from_memory_with_format(&r.png, image::ImageFormat::Png)?
                            .to_rgb8(),
                    );
                    cfg.image_size = r.width;
                }
                (o, img, cfg)
            }
        };
        if want_example && let Some(mut img) = image {
            crate::scene::debug_view::write_record_view(
                &crate::scene::debug_view::eval_debug_path(&args.grid_out, &rec.scenario),
                &img,
                render_cfg.extent,
                &rec,
                outcome.trajectory.as_ref().map(|t| &t[..]),
                outcome
                    .fallback
                    .then(|| "fell back to the baseline".to_string()),
                Vec::new(),
            )?;
            if let Ok(gt) = api::trajectory_from_proto(&rec.ground_truth, "ground_truth") {
                render::draw_trajectory(&mut img, &render_cfg, &gt, GT_COLOR);
            }
            if let Some(t) = outcome.trajectory {
                render::draw_trajectory(&mut img, &render_cfg, &t, PRED_COLOR);
            }
            examples.push((rec.scenario.clone(), img));
        }
        main_eval.add(&rec, &occ, &outcome)?;
        if let Some(w) = &mut scenes_out {
            writeln!(w, "{}", scene_line(&rec, req, &outcome))?;
        }
        let mut full_outcomes = vec![outcome];
        for ((_, b), e) in baselines.iter().zip(base_evals.iter_mut()) {
            let (o, _) = plan_local(b, &scene);
            e.add(&rec, &occ, &o)?;
            full_outcomes.push(o);
        }
        if args.ablations
            && let Target::Local(main) = &target
        {
            let mut planners: Vec<&Pipeline> = vec![main];
            for (_, b) in &baselines {
                planners.push(b);
            }
            let mirrored = ablation::mirror(&scene);
            for (k, p) in planners.iter().enumerate() {
                for (a, evals) in Ablation::ALL.iter().zip(abl_evals.iter_mut()) {
                    let o = match a {
                        // The full input was planned above.
                        Ablation::Full => full_outcomes[k].clone(),
                        _ => match a.apply(&scene, prev_bev.as_ref()) {
                            Some(s) => plan_local(p, &s).0,
                            None => continue,
                        },
                    };
                    evals[k].add(&rec, &occ, &o)?;
                }
                let (m, _) = plan_local(p, &mirrored);
                if let (Some(plan), Some(m)) = (full_outcomes[k].trajectory, m.trajectory) {
                    mirror_stats[k].add(&plan, &m);
                }
            }
            prev_bev = Some(scene.bev.grid().into_owned());
        }
        progress.tick(i + 1);
    }
    eprintln!();
    if let (Some(w), Some(p)) = (scenes_out.take(), &args.scenes_out) {
        w.into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("writing {}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    let mut summaries = vec![main_eval.summary(&main_name)];
    for ((name, _), e) in baselines.iter().zip(&base_evals) {
        summaries.push(e.summary(name));
    }
    println!("{}", eval::report::markdown(&summaries));
    let mut ablation_json = serde_json::Value::Null;
    if args.ablations {
        let names: Vec<String> = summaries.iter().map(|s| s.planner.clone()).collect();
        let table: Vec<(Ablation, Vec<EvalSummary>)> = Ablation::ALL
            .iter()
            .zip(&abl_evals)
            .map(|(a, evals)| {
                (
                    *a,
                    evals
                        .iter()
                        .zip(&names)
                        .map(|(e, n)| e.summary(n))
                        .collect(),
                )
            })
            .collect();
        let mirror: Vec<(f64, f64)> = mirror_stats.iter().map(|m| m.summary()).collect();
        println!(
            "{}",
            eval::report::ablation_markdown(&names, &table, &mirror)
        );
        ablation_json = serde_json::json!({
            "rows": table.iter().map(|(a, s)| serde_json::json!({
                "ablation": a.name(),
                "summaries": s,
            })).collect::<Vec<_>>(),
            "mirror": names.iter().zip(&mirror).map(|(n, (mean, max))| serde_json::json!({
                "planner": n, "mean_change_m": mean, "max_change_m": max,
            })).collect::<Vec<_>>(),
        });
    }
    if let Some(p) = &args.json_out {
        let out = if args.ablations {
            serde_json::json!({"summaries": summaries, "ablations": ablation_json})
        } else {
            serde_json::to_value(&summaries)?
        };
        std::fs::write(p, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("writing {}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    if !examples.is_empty() {
        write_grid(&args.grid_out, &examples)?;
        eprintln!(
            "wrote {} ({})",
            args.grid_out.display(),
            examples
                .iter()
                .map(|(s, _)| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}

/// One `--scenes-out` line.
fn scene_line(rec: &SceneRecord, req: &proto::PlanRequest, o: &Outcome) -> serde_json::Value {
    let xy = |t: &crate::scene::Trajectory| t.iter().map(|w| [w.x, w.y]).collect::<Vec<_>>();
    let gt = api::trajectory_from_proto(&rec.ground_truth, "ground_truth").ok();
    let lateral = match (&o.trajectory, &gt) {
        (Some(p), Some(g)) => match eval::Lateral::of(p, g, req.command) {
            eval::Lateral::NotLateral => None,
            eval::Lateral::RightSide => Some("right_side"),
            eval::Lateral::WrongSide => Some("wrong_side"),
            eval::Lateral::Straight => Some("straight"),
        },
        _ => None,
    };
    let free_road = match (&o.trajectory, &gt) {
        (Some(p), Some(g)) => match eval::FreeRoad::of(p, g) {
            eval::FreeRoad::NotFreeRoad => None,
            eval::FreeRoad::Kept => Some("kept"),
            eval::FreeRoad::Short => Some("short"),
        },
        _ => None,
    };
    serde_json::json!({
        "scene_id": rec.scene_id,
        "scenario": rec.scenario,
        "command": proto::DrivingCommand::try_from(req.command)
            .map_or("invalid", |c| c.as_str_name()),
        "plan": o.trajectory.as_ref().map(xy),
        "ground_truth": gt.as_ref().map(xy),
        "fallback": o.fallback,
        "unparseable": o.unparseable,
        "lateral": lateral,
        "free_road": free_road,
        "latency_ms": o.latency_ms,
    })
}

/// Tiles the example images 4 per row, in the order given (row-major).
fn write_grid(
    path: &std::path::Path,
    examples: &[(String, image::RgbImage)],
) -> anyhow::Result<()> {
    let side = examples.iter().map(|(_, i)| i.width()).max().unwrap_or(1);
    let cols = examples.len().min(4) as u32;
    let rows = (examples.len() as u32).div_ceil(cols);
    let gap = 4;
    let mut grid = image::RgbImage::from_pixel(
        cols * (side + gap) - gap,
        rows * (side + gap) - gap,
        image::Rgb([255, 255, 255]),
    );
    for (k, (_, img)) in examples.iter().enumerate() {
        let (c, r) = (k as u32 % cols, k as u32 / cols);
        image::imageops::overlay(
            &mut grid,
            img,
            (c * (side + gap)) as i64,
            (r * (side + gap)) as i64,
        );
    }
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).ok();
    }
    grid.save(path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
