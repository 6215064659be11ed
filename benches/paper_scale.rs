//! One whole plan on a paper-scale checkpoint (random weights, 3B or 7B architecture, written
//! by `tools/qwen/paper_scale.py make DIR`): the planner's real prompt and a 448 x 448 BEV-HD
//! map in, six waypoints out (grammar-constrained, jump-forward), per candle weight format.
//! `tools/qwen/paper_scale.sh` runs it beside PyTorch bf16 (same image, prompt and number of
//! generated tokens) in alternating rounds.
//!
//!     cargo bench --bench paper_scale -- DIR [--weights int8,bf16] [--plans 2] [--plan-out F]
//!         [--cpu-matmul auto|f32|bf16]
//!
//! `--cpu-matmul` is the server's: `auto` (the default, as `serve`) runs vision and prefill
//! linears in bf16 where the CPU has AMX or AVX512-BF16 (the name gets `+amx-bf16` /
//! `+avx512-bf16`), `f32` never. The format `int8-dequant` is `int8` with the prefill's weights
//! dequantized into that path (`--int8-prefill dequant`) instead of int8 x int8 on AVX-512 VNNI.
//!
//! Each format runs in a child process of its own, so that load time (process start to ready)
//! and peak RSS are that format's alone. A child plans `--plans` times the same frame (the
//! first is reported as `cold`, the median of the rest as the result); it prints one JSON line:
//! load seconds, vision / prefill seconds, decode ms per generated token and per decoder
//! forward, generated tokens and decoder forwards, end to end, peak and after-load RSS, and the
//! bytes of weight matrices it holds. `--plan-out` writes the frame's image (PNG beside it),
//! user prompt and generated-token count for the PyTorch side.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bevvlm::api::{Limits, scene_from_request};
use bevvlm::kernels::q8::Int8Prefill;
use bevvlm::planner::vlm::{VlmPlanner, format};
use bevvlm::planner::{PlanInput, Planner};
use bevvlm::runtime::WeightFormat;
use bevvlm::scene::render::render_bev_hd;
use bevvlm::synth::{self, ScenarioKind, SynthConfig};

fn status_mb(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn format_of(name: &str) -> WeightFormat {
    match name {
        "int8" | "int8-dequant" => WeightFormat::Int8,
        "int4" => WeightFormat::Int4,
        "bf16" => WeightFormat::Bf16,
        "dense" | "f32" => WeightFormat::Dense,
        other => panic!("unknown weight format {other:?} (int8, int8-dequant, int4, bf16, dense)"),
    }
}

/// Loads `dir` in `weights`, plans one fixed frame `plans` times, prints the JSON line.
fn child(
    dir: &Path,
    weights: &str,
    plans: usize,
    plan_out: Option<&Path>,
    cpu_matmul: &str,
) -> anyhow::Result<()> {
    let want = match cpu_matmul {
        "auto" => None,
        "f32" => Some(false),
        "bf16" => Some(true),
        other => anyhow::bail!("--cpu-matmul {other}: auto, f32 or bf16"),
    };
    let suffix = match bevvlm::kernels::amx::configure(want).map_err(anyhow::Error::msg)? {
        Some(b) => format!("+{}", b.name()),
        None => String::new(),
    };
    // `int8-dequant`: int8 weights with the prefill's weights dequantized into the bf16 / f32
    // path instead of int8 x int8 (`--int8-prefill dequant`).
    bevvlm::kernels::q8::set_int8_prefill(if weights == "int8-dequant" {
        Int8Prefill::Dequant
    } else {
        Int8Prefill::Int8
    });
    let t0 = Instant::now();
    let vlm = VlmPlanner::load_with(
        dir,
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
        format_of(weights),
    )?;
    let load_s = t0.elapsed().as_secs_f64();
    let rss_after_load = status_mb("VmRSS:");
    let basis = vlm.load_pca_basis()?;
    let synth_cfg = SynthConfig {
        channels: basis.as_ref().map_or(64, |b| b.channels()),
        ..Default::default()
    };
    let rec = synth::generate(ScenarioKind::ALL[0], 4242, &synth_cfg);
    let scene = scene_from_request(rec.request.as_ref().expect("a request"), &Limits::default())?;
    let image = render_bev_hd(&scene, basis.as_ref(), &vlm.render_config())?.image;
    let input = PlanInput {
        scene: &scene,
        image: &image,
    };
    let mut rows = Vec::new();
    for _ in 0..plans.max(1) {
        let t = Instant::now();
        let out = vlm.plan(&input)?;
        let e2e = t.elapsed().as_secs_f64();
        rows.push((e2e, out));
    }
    let last = &rows.last().expect("a plan").1;
    let n_tok = last.timings.generated_tokens;
    if let Some(p) = plan_out {
        let png = p.with_extension("png");
        image.save(&png)?;
        let prompt = format::render_prompt(&vlm.config().prompt_template, &scene);
        let j = serde_json::json!({"image": png, "prompt": prompt, "generated_tokens": n_tok,
            "text": last.text});
        std::fs::write(p, serde_json::to_string_pretty(&j)?)?;
    }
    let measured: Vec<_> = if rows.len() > 1 {
        rows[1..].iter().collect()
    } else {
        rows.iter().collect()
    };
    let med = |f: &dyn Fn(&(f64, bevvlm::planner::PlanOutput)) -> f64| {
        median(measured.iter().map(|r| f(r)).collect())
    };
    let t = |r: &(f64, bevvlm::planner::PlanOutput)| r.1.timings;
    let net = vlm.model().network();
    let cold = &rows[0];
    println!(
        "{}",
        serde_json::json!({
            "impl": format!("candle-{weights}{suffix}"),
            "threads": rayon::current_num_threads(),
            "load_s": load_s,
            "vision_s": med(&|r| t(r).vision_ms / 1e3),
            "prefill_s": med(&|r| t(r).prefill_ms / 1e3),
            "decode_per_token_s": med(&|r| t(r).decode_ms / 1e3 / t(r).generated_tokens.max(1) as f64),
            "decode_per_forward_s": med(&|r| t(r).decode_ms / 1e3 / t(r).decode_steps.max(1) as f64),
            "e2e_s": med(&|r| r.0),
            "cold_e2e_s": cold.0,
            "generated_tokens": n_tok,
            "decode_steps": last.timings.decode_steps,
            "fallback": last.fallback,
            "plans": rows.len(),
            "rss_after_load_mb": rss_after_load,
            "peak_rss_mb": status_mb("VmHWM:"),
            "weight_bytes": net.weight_bytes(),
            "mapped_weight_bytes": net.mapped_weight_bytes(),
            "vision_weight_bytes": net.visual.weight_bytes(),
            "decode_weight_bytes": net.language_model.decode_weight_bytes(),
        })
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1).filter(|a| a != "--bench");
    let mut dir: Option<PathBuf> = None;
    let mut formats = vec!["int8".to_string(), "bf16".to_string()];
    let mut plans = 2usize;
    let mut plan_out: Option<PathBuf> = None;
    let mut child_format: Option<String> = None;
    let mut cpu_matmul = "auto".to_string();
    while let Some(a) = args.next() {
        match a.as_str() {
            "--weights" => {
                formats = args
                    .next()
                    .expect("--weights int8,bf16")
                    .split(',')
                    .map(str::to_string)
                    .collect()
            }
            "--plans" => plans = args.next().expect("--plans N").parse()?,
            "--plan-out" => plan_out = Some(args.next().expect("--plan-out FILE").into()),
            "--child" => child_format = Some(args.next().expect("--child FORMAT")),
            "--cpu-matmul" => cpu_matmul = args.next().expect("--cpu-matmul auto|f32|bf16"),
            _ if dir.is_none() && !a.starts_with('-') => dir = Some(PathBuf::from(a)),
            _ => {}
        }
    }
    let Some(dir) = dir else {
        eprintln!("usage: cargo bench --bench paper_scale -- DIR [--weights int8,bf16]");
        eprintln!("(make DIR with: tools/qwen/paper_scale.py make DIR --arch 3b); skipping");
        return Ok(());
    };
    if let Some(w) = child_format {
        return child(&dir, &w, plans, plan_out.as_deref(), &cpu_matmul);
    }
    println!(
        "{}",
        serde_json::json!({"loadavg_before": std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default().trim()})
    );
    for (i, w) in formats.iter().enumerate() {
        let mut cmd = std::process::Command::new(std::env::current_exe()?);
        cmd.arg(&dir)
            .args(["--child", w, "--plans", &plans.to_string()])
            .args(["--cpu-matmul", &cpu_matmul]);
        if let (0, Some(p)) = (i, &plan_out) {
            cmd.arg("--plan-out").arg(p);
        }
        let out = cmd.output()?;
        let stdout = String::from_utf8_lossy(&out.stdout);
        match stdout.lines().rev().find(|l| l.starts_with('{')) {
            Some(l) => println!("{l}"),
            None => eprintln!(
                "{w}: no result ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr)
            ),
        }
    }
    Ok(())
}
