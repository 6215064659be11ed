//! AMX bf16 tile matmul (`bevvlm::kernels::amx`) against candle's f32 gemm on the medium model's
//! vision and prefill shapes, in the same run.
//!
//!     cargo bench --bench amx_matmul [-- --reps N]
//!
//! Prints per shape `m x k x n` the median time of each (over `--reps`, default 15), their
//! GFLOP/s and the speed-up (candle f32 / AMX). Exits with a message on CPUs without AMX.

use std::time::Instant;

use bevvlm::kernels::amx;
use candle_core::{Device, Tensor};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let mut reps = 15usize;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        if a == "--reps" {
            reps = it.next().expect("--reps N").parse().expect("--reps N");
        }
    }
    if !amx::available() {
        println!("amx_matmul: this CPU (or kernel) has no AMX bf16: nothing to measure");
        return;
    }
    println!("amx_matmul: median of {reps}; m x k x n = rows x in x out");
    // Medium model: prefill of 1 and 8 prompts (qkv, gate/up, down), vision of 8 images.
    for (m, k, n) in [
        (150usize, 1024usize, 1536usize),
        (1200, 1024, 1536),
        (1200, 1024, 5632),
        (1200, 2816, 1024),
        (2048, 512, 1536),
        (2048, 1376, 512),
    ] {
        let x: Vec<f32> = (0..m * k).map(|i| ((i % 13) as f32 - 6.0) * 0.01).collect();
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i % 97) as f32 - 48.0) * 0.001)
            .collect();
        let packed = amx::PackedBf16::pack(&w, n, k);
        let xt = Tensor::from_vec(x.clone(), (m, k), &Device::Cpu).unwrap();
        let wt = Tensor::from_vec(w, (n, k), &Device::Cpu).unwrap();
        let (mut ta, mut tc) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            let t = Instant::now();
            std::hint::black_box(amx::matmul(&x, m, &packed, None));
            ta.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            std::hint::black_box(xt.matmul(&wt.t().unwrap()).unwrap());
            tc.push(t.elapsed().as_secs_f64());
        }
        let (a, c) = (median(ta), median(tc));
        let flop = 2.0 * (m * n * k) as f64;
        println!(
            "{m:>5} x {k:>4} x {n:>4}: AMX bf16 {:>7.2} ms ({:>4.0} GFLOP/s)  candle f32 {:>7.2} ms \
             ({:>4.0} GFLOP/s)  speed-up {:.1}x",
            a * 1e3,
            flop / a / 1e9,
            c * 1e3,
            flop / c / 1e9,
            c / a
        );
    }
}
