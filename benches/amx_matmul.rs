//! The bf16 many-row matmul (`bevvlm::kernels::amx`: AMX tiles and / or AVX512-BF16, each
//! backend this CPU has) against candle's f32 gemm on the medium and embedded models' vision
//! and prefill shapes, in the same run, alternating.
//!
//!     cargo bench --bench amx_matmul [-- --reps N]
//!
//! With int8 and int4 weights: strips dequantized into the bf16 path against int8 x int8 on
//! AVX-512 VNNI (`kernels::q8mm`).
//!
//! Prints per shape `m x k x n` the median time of each (over `--reps`, default 15), their
//! GFLOP/s and the speed-up (candle f32 / bf16). Exits with a message on CPUs with neither.

use std::time::Instant;

use bevvlm::kernels::amx;
use bevvlm::kernels::q8::{Int8Prefill, many_rows_on};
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
    let backends: Vec<amx::Backend> = [amx::Backend::Amx, amx::Backend::Avx512Bf16]
        .into_iter()
        .filter(|b| b.available())
        .collect();
    if backends.is_empty() {
        println!(
            "amx_matmul: this CPU (or kernel) has neither AMX nor AVX512-BF16: nothing to measure"
        );
        return;
    }
    println!("amx_matmul: median of {reps}; m x k x n = rows x in x out");
    // Medium model: prefill of 1 and 8 prompts (qkv, gate/up, down), vision of 8 images;
    // embedded model: vision of one 224 px image (256 patches, qkv and MLP up), prefill of one
    // prompt (~100 tokens: gate/up).
    for (m, k, n) in [
        (150usize, 1024usize, 1536usize),
        (1200, 1024, 1536),
        (1200, 1024, 5632),
        (1200, 2816, 1024),
        (2048, 512, 1536),
        (2048, 1376, 512),
        (256, 128, 384),
        (256, 128, 512),
        (110, 256, 1408),
        // 3B prefill (one plan: 308 tokens): qkv, gate/up, down.
        (308, 2048, 2560),
        (308, 2048, 22016),
        (308, 11008, 2048),
    ] {
        let x: Vec<f32> = (0..m * k).map(|i| ((i % 13) as f32 - 6.0) * 0.01).collect();
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i % 97) as f32 - 48.0) * 0.001)
            .collect();
        let packed = amx::PackedBf16::pack(&w, n, k);
        let xt = Tensor::from_vec(x.clone(), (m, k), &Device::Cpu).unwrap();
        let wt = Tensor::from_vec(w, (n, k), &Device::Cpu).unwrap();
        // `--weights bf16`: the stored bf16 matrix, widened bands + f32 gemm (the path off)
        // against AVX512-BF16 on the stored values (on).
        let wb = bevvlm::kernels::bf16::Bf16Matrix::from_f32(
            &wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            n,
            k,
        );
        // `--weights int8`: 32-row strips dequantized, rounded and packed per task.
        let wq = bevvlm::kernels::q8::Q8Matrix::quantize(
            &wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            n,
            k,
        );
        let wq4 = bevvlm::kernels::q4::Q4Matrix::quantize(
            &wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            n,
            k,
        );
        let mut t_q8 = Vec::new();
        let mut t_q8i = Vec::new();
        let (mut t_q4d, mut t_q4i) = (Vec::new(), Vec::new());
        let mut tb = vec![Vec::new(); backends.len()];
        let mut tc = Vec::new();
        let (mut t_band, mut t_row) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            amx::set_enabled(false).unwrap();
            let t = Instant::now();
            std::hint::black_box(wb.forward(&x, m, None));
            t_band.push(t.elapsed().as_secs_f64());
            if amx::available() {
                amx::set_enabled(true).unwrap();
                let t = Instant::now();
                std::hint::black_box(wb.forward(&x, m, None));
                t_row.push(t.elapsed().as_secs_f64());
                let t = Instant::now();
                std::hint::black_box(many_rows_on(&wq, &x, m, None, Int8Prefill::Dequant));
                t_q8.push(t.elapsed().as_secs_f64());
                amx::set_enabled(false).unwrap();
            }
            if bevvlm::kernels::q8mm::available() {
                let t = Instant::now();
                std::hint::black_box(many_rows_on(&wq, &x, m, None, Int8Prefill::Int8));
                t_q8i.push(t.elapsed().as_secs_f64());
                amx::set_enabled(true).unwrap();
                let t = Instant::now();
                std::hint::black_box(many_rows_on(&wq4, &x, m, None, Int8Prefill::Dequant));
                t_q4d.push(t.elapsed().as_secs_f64());
                amx::set_enabled(false).unwrap();
                let t = Instant::now();
                std::hint::black_box(many_rows_on(&wq4, &x, m, None, Int8Prefill::Int8));
                t_q4i.push(t.elapsed().as_secs_f64());
            }
            for (be, t_be) in backends.iter().zip(tb.iter_mut()) {
                let t = Instant::now();
                std::hint::black_box(amx::matmul_on(*be, &x, m, &packed, None));
                t_be.push(t.elapsed().as_secs_f64());
            }
            let t = Instant::now();
            std::hint::black_box(xt.matmul(&wt.t().unwrap()).unwrap());
            tc.push(t.elapsed().as_secs_f64());
        }
        let c = median(tc);
        // Agreement with the f32 product, relative to its largest value (bf16 rounding of
        // both operands: ~1e-3).
        let want = xt.matmul(&wt.t().unwrap()).unwrap().flatten_all().unwrap();
        let want = want.to_vec1::<f32>().unwrap();
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let max_err = |got: &[f32]| {
            got.iter()
                .zip(&want)
                .fold(0f32, |e, (g, w)| e.max((g - w).abs()))
        };
        let flop = 2.0 * (m * n * k) as f64;
        let mut line = format!(
            "{m:>5} x {k:>4} x {n:>4}: candle f32 {:>7.2} ms ({:>4.0} GFLOP/s)",
            c * 1e3,
            flop / c / 1e9
        );
        for (be, t_be) in backends.iter().zip(tb) {
            let a = median(t_be);
            let got = amx::matmul_on(*be, &x, m, &packed, None).unwrap();
            let err = max_err(&got);
            line += &format!(
                "  {} {:>7.2} ms ({:>4.0} GFLOP/s, {:.2}x, err {:.1e})",
                be.name(),
                a * 1e3,
                flop / a / 1e9,
                c / a,
                err / scale
            );
        }
        // A second-line entry: label, median time and rate.
        let entry = |label: &str, t: f64| {
            format!(
                "\n{:>20}{label} {:>7.2} ms ({:>4.0} GFLOP/s)",
                "",
                t * 1e3,
                flop / t / 1e9
            )
        };
        let band = median(t_band);
        line += &entry("bf16 weights: widened bands + gemm", band);
        if !t_row.is_empty() {
            amx::set_enabled(true).unwrap();
            let got = wb.forward(&x, m, None);
            amx::set_enabled(false).unwrap();
            let err = max_err(&got);
            let row = median(t_row);
            line += &format!(
                "  bf16 strips packed per task {:>7.2} ms ({:>4.0} GFLOP/s, {:.2}x, err {:.1e})",
                row * 1e3,
                flop / row / 1e9,
                band / row,
                err / scale
            );
        }
        let q8_dequant = (!t_q8.is_empty()).then(|| median(t_q8));
        if let Some(t) = q8_dequant {
            line += &entry("int8 weights: strips dequantized per task", t);
        }
        if !t_q8i.is_empty() {
            let got = many_rows_on(&wq, &x, m, None, Int8Prefill::Int8);
            let t = median(t_q8i);
            line += &entry("int8 weights: int8 x int8 (VNNI)", t);
            line += &format!(
                " {:.2}x the dequantized strips, err {:.1e}",
                q8_dequant.map_or(f64::NAN, |d| d / t),
                max_err(&got) / scale
            );
        }
        if !t_q4i.is_empty() {
            let (d, i) = (median(t_q4d), median(t_q4i));
            line += &entry("int4 weights: strips dequantized per task", d);
            line += &entry("int4 weights: int8 x int8 (VNNI)", i);
            line += &format!(" {:.2}x the dequantized strips", d / i);
        }
        println!("{line}");
    }
}
