use candle_core::{Device, Tensor};
use std::time::Instant;
fn med(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}
fn main() {
    bevvlm::model::amx::set_enabled(true).unwrap();
    for (m, k, n) in [
        (150usize, 1024usize, 1536usize),
        (1200, 1024, 1536),
        (1200, 1024, 5632),
        (1200, 2816, 1024),
        (2048, 512, 1536),
        (2048, 1376, 512),
    ] {
        let x: Vec<f32> = (0..m * k).map(|i| ((i % 13) as f32) * 0.01).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i % 97) as f32) * 0.001).collect();
        let p = bevvlm::model::amx::PackedBf16::pack(&w, n, k);
        let xt = Tensor::from_vec(x.clone(), (m, k), &Device::Cpu).unwrap();
        let wt = Tensor::from_vec(w.clone(), (n, k), &Device::Cpu).unwrap();
        let (mut ta, mut tc) = (vec![], vec![]);
        for _ in 0..15 {
            let t = Instant::now();
            std::hint::black_box(bevvlm::model::amx::matmul(&x, m, &p, None));
            ta.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            std::hint::black_box(xt.matmul(&wt.t().unwrap()).unwrap());
            tc.push(t.elapsed().as_secs_f64());
        }
        let (a, c) = (med(ta), med(tc));
        let fl = 2.0 * (m * n * k) as f64;
        println!(
            "{m}x{k}x{n}: amx {:.2} ms ({:.0} GFLOP/s)  candle f32 {:.2} ms ({:.0} GFLOP/s)  speed-up {:.1}x",
            a * 1e3,
            fl / a / 1e9,
            c * 1e3,
            fl / c / 1e9,
            c / a
        );
    }
}
