//! Speed benchmark of the candle Qwen2.5-VL on the random-weight medium checkpoint made by
//! `tools/qwen/bench_torch.py make DIR` (run both sides with `tools/qwen/bench.sh`).
//!
//!     cargo bench --bench qwen_speed -- DIR [--dtype f32|bf16] [--repeats N]
//!         [--weights dense|bf16|int8|int4] [--cpu-matmul f32|bf16] [--int8-prefill int8|dequant]
//!
//! Prints one JSON line: median vision (preprocessing + tower), prefill, decode (per token),
//! end-to-end seconds, and the peak RSS. `--cpu-matmul bf16` runs the many-row linears (vision,
//! prefill) on the bf16 path (AMX or AVX512-BF16, as `serve --cpu-matmul auto` where the CPU
//! has one); the default here is f32, the path proven against `transformers`. `--int8-prefill`
//! is the server's (int8 x int8 on AVX-512 VNNI by default, `dequant` the dequantizing path).

use std::path::PathBuf;
use std::time::Instant;

use bevvlm::kernels::q8::Int8Prefill;
use bevvlm::model::WeightFormat;
use bevvlm::runtime::{GenerateOptions, Qwen25VL, parse_dtype};
use candle_core::Device;

const NEW_TOKENS: usize = 17;

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn main() {
    let mut args = std::env::args().skip(1).filter(|a| a != "--bench");
    let mut dir: Option<PathBuf> = None;
    let mut dtype = "f32".to_string();
    let mut repeats = 3usize;
    let mut weights = WeightFormat::Dense;
    let mut bf16_matmul = false;
    let mut int8_prefill = Int8Prefill::Int8;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--weights" => {
                let v = args.next().expect("--weights VALUE");
                weights = clap::ValueEnum::from_str(&v, true).expect("dense, bf16, int8 or int4");
            }
            "--cpu-matmul" => {
                bf16_matmul = match args.next().expect("--cpu-matmul VALUE").as_str() {
                    "bf16" => true,
                    "f32" => false,
                    v => panic!("--cpu-matmul {v}: f32 or bf16"),
                }
            }
            "--int8-prefill" => {
                let v = args.next().expect("--int8-prefill VALUE");
                int8_prefill = clap::ValueEnum::from_str(&v, true).expect("int8 or dequant");
            }
            "--dtype" => dtype = args.next().expect("--dtype VALUE"),
            "--repeats" => repeats = args.next().expect("--repeats N").parse().expect("a number"),
            _ if dir.is_none() && !a.starts_with('-') => dir = Some(PathBuf::from(a)),
            _ => {}
        }
    }
    let Some(dir) = dir.or_else(|| std::env::var_os("QWEN_BENCH_DIR").map(PathBuf::from)) else {
        eprintln!("usage: cargo bench --bench qwen_speed -- DIR [--dtype f32|bf16] [--repeats N]");
        eprintln!("(make DIR with: .venv/bin/python tools/qwen/bench_torch.py make DIR); skipping");
        return;
    };
    bevvlm::kernels::amx::configure(Some(bf16_matmul)).expect("--cpu-matmul bf16 on this CPU");
    bevvlm::kernels::q8::set_int8_prefill(int8_prefill);
    let t = Instant::now();
    let model = Qwen25VL::load_with(&dir, parse_dtype(&dtype).unwrap(), &Device::Cpu, weights)
        .expect("load");
    let load_s = t.elapsed().as_secs_f64();
    let image = image::open(dir.join("bench.png"))
        .expect("bench.png")
        .to_rgb8();
    let prompt = std::fs::read_to_string(dir.join("bench_prompt.txt")).expect("bench_prompt.txt");
    let opts = GenerateOptions {
        stop_tokens: Some(vec![]),
        ..GenerateOptions::greedy(NEW_TOKENS)
    };
    let _ = model.generate(&image, &prompt, &opts).expect("warm-up");
    let (mut vis, mut pre, mut dec, mut e2e) = (vec![], vec![], vec![], vec![]);
    let mut last = None;
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        let g = model.generate(&image, &prompt, &opts).expect("generate");
        e2e.push(t.elapsed().as_secs_f64());
        vis.push(g.timings.vision_ms / 1e3);
        pre.push(g.timings.prefill_ms / 1e3);
        dec.push(g.timings.decode_ms / 1e3);
        last = Some(g);
    }
    let g = last.unwrap();
    let mins = serde_json::json!({
        "vision_s": min(&vis),
        "prefill_s": min(&pre),
        "decode_per_token_s": min(&dec) / (NEW_TOKENS - 1) as f64,
        "e2e_s": min(&e2e),
    });
    let decode = median(dec);
    let v = serde_json::json!({
        "impl": format!(
            "candle-{dtype}{}{}",
            match weights {
                WeightFormat::Dense => "",
                WeightFormat::Bf16 => "-w-bf16",
                WeightFormat::Int8 if int8_prefill == Int8Prefill::Dequant => "-w-int8-dequant",
                WeightFormat::Int8 => "-w-int8",
                WeightFormat::Int4 => "-w-int4",
            },
            if bf16_matmul { "+bf16mm" } else { "" }
        ),
        "threads": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "prompt_tokens": g.prompt_token_ids.len(),
        "new_tokens": g.token_ids.len(),
        "load_s": load_s,
        "vision_s": median(vis),
        "prefill_s": median(pre),
        "decode_s": decode,
        "decode_per_token_s": decode / (NEW_TOKENS - 1) as f64,
        "e2e_s": median(e2e),
        "peak_rss_mb": peak_rss_mb(),
        "min": mins,
        "tokens": g.token_ids,
    });
    println!("{v}");
}
