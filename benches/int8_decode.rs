//! `--weights int8` and `--weights bf16` against f32: the decode kernels alone on a large
//! matrix, then the whole model (the random-weight medium checkpoint of `benches/batching.rs`, text 1024 x 8 layers,
//! MLP 2816), both measured in the same run, alternating.
//!
//!     cargo bench --bench int8_decode [-- DIR] [--repeats N] [--kernel-only | --model-only]
//!
//! DIR (default `target/medium_random`, as `benches/batching.rs`) is written once if it holds no checkpoint.
//!
//! Prints:
//! - copy bandwidth (`copy_from_slice` over all cores; read + written bytes) on a 1 GiB buffer
//!   and read bandwidth on buffers the size of the weights in question (the 480 MiB L3 of some
//!   hosts holds a medium model: then the bound is the cache's, not DRAM's);
//! - kernel: ms per call and weight GB/s of the int8, int4 and bf16 mat-vecs for 1 / 2 / 4 / 8 rows
//!   and of the f32 one for 1 / 8 rows, on 65536 x 2048 and 16384 x 8192 matrices (int8 142 MB, f32
//!   537 MB each), and the % of the
//!   bound `weight bytes / copy bandwidth`;
//! - shapes: the medium model's four decoder linears alone, 1 row, int8 and f32;
//! - model: prefill ms (one 448 x 448 image, ~290 prompt tokens) and decode ms per token
//!   (median of the repeats), the decode weight bytes per token, the bound and its %, and
//!   each format's resident memory after loading (VmRSS) and peak (VmHWM), measured in child
//!   processes that load one model each.
//!
//! Timings taken while other processes use the CPUs are noise: check `uptime` first.

#[path = "common/medium_random.rs"]
mod medium_random;

use std::path::{Path, PathBuf};
use std::time::Instant;

use bevvlm::kernels::{bf16::Bf16Matrix, cpu, q4::Q4Matrix, q8::Q8Matrix};
use bevvlm::runtime::{GenerateOptions, Qwen25VL, WeightFormat};
use candle_core::{DType, Device};
use rayon::prelude::*;

const NEW_TOKENS: usize = 17;
const PROMPT: &str =
    "Plan the ego trajectory for the next three seconds as six waypoints [(x, y), ...] in meters.";

fn status_mb(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with(key)).and_then(|l| {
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

/// Best-of-`reps` seconds of `f`.
fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Copy bandwidth over all cores, bytes read + written per second.
fn copy_bandwidth(bytes: usize) -> f64 {
    let n = bytes / 8;
    let src: Vec<u64> = (0..n as u64).into_par_iter().collect();
    let mut dst = vec![0u64; n];
    let chunk = n.div_ceil(rayon::current_num_threads() * 8);
    let t = best(5, || {
        dst.par_chunks_mut(chunk)
            .zip(src.par_chunks(chunk))
            .for_each(|(d, s)| d.copy_from_slice(s));
    });
    std::hint::black_box(&dst);
    2.0 * (n * 8) as f64 / t
}

/// Streaming read bandwidth over all cores on a buffer of `bytes`.
fn read_bandwidth(bytes: usize) -> f64 {
    let n = bytes / 8;
    let src: Vec<u64> = (0..n as u64).into_par_iter().collect();
    let chunk = n.div_ceil(rayon::current_num_threads() * 8);
    let t = best(5, || {
        let s: u64 = src
            .par_chunks(chunk)
            .map(|c| c.iter().fold(0u64, |a, &b| a ^ b))
            .reduce(|| 0, |a, b| a ^ b);
        std::hint::black_box(s);
    });
    (n * 8) as f64 / t
}

fn random(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut v = vec![0f32; n];
    v.par_chunks_mut(1 << 16).enumerate().for_each(|(c, ch)| {
        let mut s = seed ^ (c as u64).wrapping_mul(0x9E3779B97F4A7C15);
        for x in ch {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            *x = ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale;
        }
    });
    v
}

/// Best-of-10 ms and weight bandwidth of `f(x, rows)` for 1 / 2 / 4 / 8 activation rows of
/// width `k` (seeded `seed + rows`) on a matrix of `bytes`.
fn time_rows(
    k: usize,
    seed: u64,
    bytes: usize,
    copy_bw: f64,
    read_bw: f64,
    f: impl Fn(&[f32], usize) -> Vec<f32>,
) -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    for rows in [1usize, 2, 4, 8] {
        let x = random(rows * k, seed + rows as u64, 1.0);
        let t = best(10, || {
            std::hint::black_box(f(&x, rows));
        });
        out.push(serde_json::json!({
            "rows": rows, "ms": t * 1e3, "weight_gb_s": bytes as f64 / t / 1e9,
            "pct_of_copy_bound": 100.0 * bytes as f64 / copy_bw / t,
            "pct_of_read_bound": 100.0 * bytes as f64 / read_bw / t,
        }));
    }
    out
}

fn kernel_bench(copy_bw: f64, n: usize, k: usize) {
    let w = random(n * k, 1, 0.05);
    let q = Q8Matrix::quantize(&w, n, k);
    let (q8_bytes, read_bw_q8) = (q.bytes(), read_bandwidth(q.bytes()));
    let rows_out = time_rows(k, 2, q8_bytes, copy_bw, read_bw_q8, |x, r| {
        q.matvec(x, r, None)
    });
    drop(q);
    let q4 = Q4Matrix::quantize(&w, n, k);
    let (q4_bytes, read_bw_q4) = (q4.bytes(), read_bandwidth(q4.bytes()));
    let q4_out = time_rows(k, 2, q4_bytes, copy_bw, read_bw_q4, |x, r| {
        q4.forward(x, r, None)
    });
    drop(q4);
    let b = Bf16Matrix::from_f32(&w, n, k);
    let read_bw_bf16 = read_bandwidth(b.bytes());
    let bf16_out = time_rows(k, 4, b.bytes(), copy_bw, read_bw_bf16, |x, r| {
        b.matvec(x, r, None)
    });
    drop(b);
    let f32_bytes = (n * k * 4) as f64;
    let read_bw_f32 = read_bandwidth(n * k * 4);
    let mut f32_out = Vec::new();
    for rows in [1usize, 8] {
        let x = random(rows * k, 3, 1.0);
        let t = best(5, || {
            std::hint::black_box(cpu::matvec_rows(&x, &w, None, rows, k, n));
        });
        f32_out.push(serde_json::json!({
            "rows": rows, "ms": t * 1e3, "weight_gb_s": f32_bytes / t / 1e9,
            "pct_of_copy_bound": 100.0 * f32_bytes / copy_bw / t,
        }));
    }
    let v = serde_json::json!({
        "kernel": format!("{n} x {k}"),
        "vnni": bevvlm::kernels::q8::vnni_available(),
        "avx2": bevvlm::kernels::q8::avx2_available(),
        "int8_bytes": q8_bytes,
        "read_gb_s_int8_size": read_bw_q8 / 1e9,
        "int8": rows_out,
        "int4_bytes": q4_bytes,
        "read_gb_s_int4_size": read_bw_q4 / 1e9,
        "int4": q4_out,
        "bf16_avx2": bevvlm::kernels::bf16::avx2_available(),
        "bf16_bytes": n * k * 2,
        "read_gb_s_bf16_size": read_bw_bf16 / 1e9,
        "bf16": bf16_out,
        "f32_bytes": f32_bytes,
        "read_gb_s_f32_size": read_bw_f32 / 1e9,
        "f32": f32_out,
    });
    println!("{v}");
}

/// The medium model's decoder linears one at a time (1 row): where a decode step's time goes.
fn shapes_bench() {
    let mut out = Vec::new();
    let (mut t8, mut t32) = (0.0, 0.0);
    for (name, n, k) in [
        ("qkv", 1280usize, 1024usize),
        ("o_proj", 1024, 1024),
        ("gate_up", 5632, 1024),
        ("down", 1024, 2816),
    ] {
        let w = random(n * k, 5, 0.05);
        let q = Q8Matrix::quantize(&w, n, k);
        let x = random(k, 6, 1.0);
        let a = best(50, || {
            std::hint::black_box(q.matvec(&x, 1, None));
        });
        let b = best(50, || {
            std::hint::black_box(cpu::matvec_rows(&x, &w, None, 1, k, n));
        });
        t8 += a;
        t32 += b;
        out.push(
            serde_json::json!({"linear": name, "int8_us": a * 1e6, "f32_us": b * 1e6,
            "int8_gb_s": q.bytes() as f64 / a / 1e9, "f32_gb_s": (n * k * 4) as f64 / b / 1e9}),
        );
    }
    println!(
        "{}",
        serde_json::json!({"medium_linears_1_row": out,
            "per_layer_int8_us": t8 * 1e6, "per_layer_f32_us": t32 * 1e6})
    );
}

fn load(dir: &Path, w: WeightFormat) -> Qwen25VL {
    Qwen25VL::load_with(dir, DType::F32, &Device::Cpu, w).expect("load")
}

fn image() -> image::RgbImage {
    image::RgbImage::from_fn(448, 448, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x * y) % 239) as u8])
    })
}

fn opts() -> GenerateOptions {
    GenerateOptions {
        stop_tokens: Some(vec![]),
        ..GenerateOptions::greedy(NEW_TOKENS)
    }
}

/// Child process: load one format, generate once, print the memory figures.
fn rss_child(dir: &Path, w: WeightFormat) {
    let m = load(dir, w);
    let after_load = status_mb("VmRSS:");
    let _ = m.generate(&image(), PROMPT, &opts()).expect("generate");
    println!(
        "{}",
        serde_json::json!({"rss_after_load_mb": after_load,
            "rss_after_generate_mb": status_mb("VmRSS:"), "peak_rss_mb": status_mb("VmHWM:")})
    );
}

fn rss_of(dir: &Path, w: &str) -> serde_json::Value {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--rss-child", w, dir.to_str().unwrap()])
        .output()
        .expect("child");
    let s = String::from_utf8_lossy(&out.stdout);
    s.lines()
        .last()
        .and_then(|l| serde_json::from_str(l).ok())
        .unwrap_or(serde_json::Value::Null)
}

fn model_bench(dir: &Path, repeats: usize, copy_bw: f64) {
    if !dir.join("model.safetensors").exists() {
        eprintln!("writing the medium random checkpoint to {}", dir.display());
        medium_random::make_medium_random(dir).expect("write checkpoint");
    }
    let rss = serde_json::json!({"f32": rss_of(dir, "f32"), "bf16": rss_of(dir, "bf16"),
        "int8": rss_of(dir, "int8"), "int4": rss_of(dir, "int4")});
    let models = [
        ("f32", load(dir, WeightFormat::Dense)),
        ("bf16", load(dir, WeightFormat::Bf16)),
        ("int8", load(dir, WeightFormat::Int8)),
        ("int4", load(dir, WeightFormat::Int4)),
    ];
    let img = image();
    let mut pre = [vec![], vec![], vec![], vec![]];
    let mut dec = [vec![], vec![], vec![], vec![]];
    let mut vis = [vec![], vec![], vec![], vec![]];
    let mut tokens = [vec![], vec![], vec![], vec![]];
    let mut prompt_tokens = 0;
    for (_, m) in &models {
        let _ = m.generate(&img, PROMPT, &opts()).expect("warm-up");
    }
    for _ in 0..repeats.max(1) {
        for (i, (_, m)) in models.iter().enumerate() {
            let g = m.generate(&img, PROMPT, &opts()).expect("generate");
            pre[i].push(g.timings.prefill_ms);
            vis[i].push(g.timings.vision_ms);
            dec[i].push(g.timings.decode_ms / (NEW_TOKENS - 1) as f64);
            tokens[i] = g.token_ids;
            prompt_tokens = g.prompt_token_ids.len();
        }
    }
    // The bandwidth again after the runs: on a shared machine it moves; the bound uses the mean.
    let copy_after = copy_bandwidth(1 << 30);
    let copy_bw = 0.5 * (copy_bw + copy_after);
    let mut out = serde_json::Map::new();
    out.insert("copy_gb_s_1gib_after".into(), (copy_after / 1e9).into());
    for (i, (name, m)) in models.iter().enumerate() {
        let bytes = m.network().language_model.decode_weight_bytes();
        let d = median(dec[i].clone());
        let bound_ms = bytes as f64 / copy_bw * 1e3;
        let read_bw = read_bandwidth(bytes);
        out.insert(
            name.to_string(),
            serde_json::json!({
                "vision_ms": median(vis[i].clone()),
                "prefill_ms": median(pre[i].clone()),
                "decode_ms_per_token": d,
                "decode_weight_bytes": bytes,
                "copy_bound_ms": bound_ms,
                "pct_of_copy_bound": 100.0 * bound_ms / d,
                "read_gb_s_weights_size": read_bw / 1e9,
                "pct_of_read_bound": 100.0 * bytes as f64 / read_bw * 1e3 / d,
                "memory": rss[*name],
            }),
        );
    }
    let prefix = |a: &[u32], b: &[u32]| a.iter().zip(b).take_while(|(x, y)| x == y).count();
    for (i, name) in [(1, "bf16"), (2, "int8"), (3, "int4")] {
        out.insert(
            format!("decode_speedup_{name}"),
            (median(dec[0].clone()) / median(dec[i].clone())).into(),
        );
        out.insert(
            format!("prefill_ratio_{name}_over_f32"),
            (median(pre[i].clone()) / median(pre[0].clone())).into(),
        );
        out.insert(
            format!("common_token_prefix_{name}"),
            prefix(&tokens[0], &tokens[i]).into(),
        );
    }
    out.insert("repeats".into(), repeats.into());
    out.insert("prompt_tokens".into(), prompt_tokens.into());
    println!("{}", serde_json::Value::Object(out));
}

fn main() {
    let mut args = std::env::args().skip(1).filter(|a| a != "--bench");
    let mut dir: Option<PathBuf> = None;
    let mut repeats = 5usize;
    let (mut kernel, mut model) = (true, true);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--rss-child" => {
                let w = args.next().expect("format");
                let d = PathBuf::from(args.next().expect("dir"));
                let w = match w.as_str() {
                    "int8" => WeightFormat::Int8,
                    "int4" => WeightFormat::Int4,
                    "bf16" => WeightFormat::Bf16,
                    _ => WeightFormat::Dense,
                };
                return rss_child(&d, w);
            }
            "--repeats" => repeats = args.next().expect("N").parse().expect("a number"),
            "--kernel-only" => model = false,
            "--model-only" => kernel = false,
            _ if dir.is_none() && !a.starts_with('-') => dir = Some(PathBuf::from(a)),
            _ => {}
        }
    }
    let dir = dir.unwrap_or_else(|| {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/target/medium_random"))
    });
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let copy_bw = copy_bandwidth(1 << 30);
    println!(
        "{}",
        serde_json::json!({"threads": rayon::current_num_threads(),
            "loadavg_before": load.trim(), "copy_gb_s_1gib": copy_bw / 1e9})
    );
    if kernel {
        kernel_bench(copy_bw, 65536, 2048);
        kernel_bench(copy_bw, 16384, 8192);
        shapes_bench();
    }
    if model {
        model_bench(&dir, repeats, copy_bw);
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("{}", serde_json::json!({"loadavg_after": load.trim()}));
}
