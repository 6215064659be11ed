//! Scene pipeline timings on a BEVFusion-sized frame: 200 x 200 cells x 256 channels `f32`
//! (41 MB), 40 map polylines, a 448 px image.
//!
//! `cargo bench --bench scene_pipeline` (plain binary, no criterion: it only needs medians;
//! `-- request-path` prints only the last table).
//! Each stage runs 3 warm-up + 30 timed iterations from one thread (the PCA projection and the
//! resampling use the rayon pool); the report gives median, p90
//! and min in milliseconds (min is the least disturbed by other load on a shared machine) and
//! the median as a multiple of a baseline measured in the same run, so numbers from different
//! machines stay comparable:
//! - decode stages vs. `bytes.to_vec()`, i.e. allocating a fresh tensor-sized buffer and copying
//!   into it (the floor for producing a new grid; a warm `memcpy` into a reused buffer is printed
//!   too, and the gap between the two is page-fault cost);
//! - PCA stages vs. a naive triple-loop projection onto three components (pixels x components x
//!   channels, scalar accumulation) with no fitting and no normalisation;
//! - render / PNG / total vs. the same naive projection (the work PCA would cost without care);
//! - last, the request path before the model with a frozen basis (issue 16): before (decode
//!   into a fresh grid + the pre-fusion projection + render) against after (validate, project
//!   straight from the bytes, render) per element type and layout, and the render with its map
//!   lines drawn by bands in parallel against the lines drawn in turn on one thread, timed in
//!   alternating rounds, medians, minima and ratios.

use std::hint::black_box;
use std::time::Instant;

use bevvlm::scene::pca::{self, PcaBasis};
use bevvlm::scene::render::{self, RenderConfig};
use bevvlm::scene::tensor::{self, RawTensor, TensorLimits};
use bevvlm::scene::{BevGrid, DType, Extent, GridFrame, Layout, MapClass, MapElement, Scene};

const ROWS: usize = 200;
const COLS: usize = 200;
const CHANNELS: usize = 256;
const RUNS: usize = 30;
const WARMUP: usize = 3;

/// The crate's SplitMix64 in `[-1, 1)`: deterministic data.
struct Rng(bevvlm::rng::SplitMix64);

impl Rng {
    fn next(&mut self) -> f32 {
        self.0.next_signed() as f32
    }
}

/// Smooth blobs mixed into the channels plus noise: a spectrum with a few strong components,
/// like real BEV features.
fn grid(seed: u64) -> BevGrid {
    let mut rng = Rng(bevvlm::rng::SplitMix64::new(seed));
    let blobs: Vec<([f32; 2], f32)> = (0..12)
        .map(|_| {
            (
                [rng.next() * 45.0, rng.next() * 45.0],
                4.0 + 6.0 * (rng.next() + 1.0),
            )
        })
        .collect();
    let mix: Vec<f32> = (0..blobs.len() * CHANNELS).map(|_| rng.next()).collect();
    let frame = GridFrame::forward_up(Extent::default());
    let mut data = Vec::with_capacity(ROWS * COLS * CHANNELS);
    let mut act = vec![0f32; blobs.len()];
    for r in 0..ROWS {
        for c in 0..COLS {
            let p = bevvlm::scene::geometry::grid_to_ego(&frame, ROWS, COLS, r as f64, c as f64);
            for (a, (m, s)) in act.iter_mut().zip(&blobs) {
                let d2 = (p[0] as f32 - m[0]).powi(2) + (p[1] as f32 - m[1]).powi(2);
                *a = (-d2 / (2.0 * s * s)).exp();
            }
            for ch in 0..CHANNELS {
                let v: f32 = act
                    .iter()
                    .enumerate()
                    .map(|(b, a)| a * mix[b * CHANNELS + ch])
                    .sum();
                data.push(v + 0.05 * rng.next());
            }
        }
    }
    BevGrid {
        rows: ROWS,
        cols: COLS,
        channels: CHANNELS,
        data,
        frame,
    }
}

/// 40 polylines of 20 points: lanes, boundaries, crossings, stop lines.
fn map() -> Vec<MapElement> {
    let mut out = Vec::new();
    for i in 0..40 {
        let class = MapClass::ALL[i % MapClass::ALL.len()];
        let y0 = -45.0 + 2.3 * i as f64;
        let points = if class == MapClass::PedCrossing {
            let x = -30.0 + 1.5 * i as f64;
            vec![[x, -6.0], [x + 4.0, -6.0], [x + 4.0, 6.0], [x, 6.0]]
        } else {
            (0..20)
                .map(|k| {
                    let x = -50.0 + 5.5 * k as f64;
                    [x, y0 + 3.0 * (x / 20.0).sin()]
                })
                .collect()
        };
        out.push(MapElement { class, points });
    }
    out
}

/// Naive baseline: project every pixel on three components with a scalar triple loop.
fn naive_projection(g: &BevGrid, b: &PcaBasis) -> Vec<f32> {
    let c = g.channels;
    let mut out = vec![0f32; g.rows * g.cols * 3];
    for p in 0..g.rows * g.cols {
        for k in 0..3 {
            let mut s = 0f32;
            for j in 0..c {
                s += (g.data[p * c + j] - b.mean[j]) * b.components[k][j];
            }
            out[p * 3 + k] = s;
        }
    }
    out
}

struct Stat {
    median: f64,
    p90: f64,
    min: f64,
}

fn time<T>(mut f: impl FnMut() -> T) -> Stat {
    for _ in 0..WARMUP {
        black_box(f());
    }
    let mut ms: Vec<f64> = (0..RUNS)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    Stat {
        median: ms[RUNS / 2],
        p90: ms[(RUNS * 9) / 10],
        min: ms[0],
    }
}

fn row(name: &str, s: &Stat, base: &Stat, base_name: &str) {
    println!(
        "{name:<46} median {:>8.3} ms  p90 {:>8.3} ms  min {:>8.3} ms  {:>6.2} x {base_name}",
        s.median,
        s.p90,
        s.min,
        s.median / base.median
    );
}

fn main() {
    // `cargo bench --bench scene_pipeline -- request-path`: only the before / after table.
    let only_request_path = std::env::args().any(|a| a == "request-path");
    let g = grid(42);
    let (f32_hwc, shape_hwc) = tensor::encode(&g, DType::F32, Layout::Hwc);
    let (f32_chw, shape_chw) = tensor::encode(&g, DType::F32, Layout::Chw);
    let (f16_chw, _) = tensor::encode(&g, DType::F16, Layout::Chw);
    let (bf16_hwc, _) = tensor::encode(&g, DType::BF16, Layout::Hwc);
    let limits = TensorLimits::default();
    let raw = |data, shape, dtype, layout| RawTensor {
        data,
        shape,
        dtype,
        layout,
        frame: g.frame,
    };
    // A frozen basis fitted on other frames, as in production.
    let fit_set = [grid(1), grid(2), grid(3)];
    let (basis, ev) = PcaBasis::fit(&fit_set, 4096).expect("fit");
    let scene = Scene {
        bev: g.clone().into(),
        map: map(),
        pose: None,
        status: None,
        command: None,
        timestamp_us: 0,
    };
    let cfg = RenderConfig::default();

    println!(
        "scene pipeline: {ROWS} x {COLS} x {CHANNELS} f32 ({:.1} MB), {} map polylines, {} px image; \
         {RUNS} runs after {WARMUP} warm-up on one calling thread (the PCA projection and the \
         resampling spread rows over the {}-thread rayon pool)",
        f32_hwc.len() as f64 / 1e6,
        scene.map.len(),
        cfg.image_size,
        rayon::current_num_threads()
    );
    println!(
        "frozen basis fit on 3 frames x 4096 px: explained variance {:.3} {:.3} {:.3}",
        ev[0], ev[1], ev[2]
    );
    if only_request_path {
        request_path(&g, &basis, &scene.map, &cfg);
        return;
    }

    let mut dst = vec![0u8; f32_hwc.len()];
    let memcpy = time(|| {
        dst.copy_from_slice(black_box(&f32_hwc));
        dst[dst.len() / 2]
    });
    let alloc_copy = time(|| black_box(&f32_hwc).to_vec());
    let naive = time(|| naive_projection(black_box(&g), &basis));
    println!("baselines:");
    row(
        "  memcpy of the f32 tensor bytes",
        &memcpy,
        &memcpy,
        "memcpy",
    );
    row(
        "  alloc + copy (bytes.to_vec())",
        &alloc_copy,
        &alloc_copy,
        "to_vec",
    );
    row(
        "  naive triple-loop projection (3 comps)",
        &naive,
        &naive,
        "naive",
    );

    println!(
        "decode (vs alloc + copy: a fresh 41 MB buffer costs page faults that a warm memcpy does not):"
    );
    let s = time(|| {
        tensor::decode(&raw(&f32_hwc, &shape_hwc, DType::F32, Layout::Hwc), &limits).unwrap()
    });
    row("  decode f32 HWC", &s, &alloc_copy, "to_vec");
    let s = time(|| {
        tensor::decode(
            &raw(&bf16_hwc, &shape_hwc, DType::BF16, Layout::Hwc),
            &limits,
        )
        .unwrap()
    });
    row("  decode bf16 HWC", &s, &alloc_copy, "to_vec");
    let s = time(|| {
        tensor::decode(&raw(&f32_chw, &shape_chw, DType::F32, Layout::Chw), &limits).unwrap()
    });
    row(
        "  decode f32 CHW (tiled transpose)",
        &s,
        &alloc_copy,
        "to_vec",
    );
    let s = time(|| {
        tensor::decode(&raw(&f16_chw, &shape_chw, DType::F16, Layout::Chw), &limits).unwrap()
    });
    row(
        "  decode f16 CHW (tiled transpose)",
        &s,
        &alloc_copy,
        "to_vec",
    );

    println!("PCA (vs naive projection):");
    let s = time(|| pca::project(&g, None).unwrap());
    row(
        "  per-frame PCA (fit, project, 3x3 re-diagonalise)",
        &s,
        &naive,
        "naive",
    );
    let s = time(|| pca::project(&g, Some(&basis)).unwrap());
    row(
        "  frozen-basis PCA (project + normalise)",
        &s,
        &naive,
        "naive",
    );
    let s = time(|| PcaBasis::fit([&g], 4096).unwrap());
    row("  fit only (1 frame x 4096 px)", &s, &naive, "naive");

    println!("render (vs naive projection):");
    let mut render_only = Vec::new();
    let total_frozen = time(|| {
        let r = render::render_bev_hd(&scene, Some(&basis), &cfg).unwrap();
        render_only.push(r.render_ms);
        r
    });
    render_only.sort_by(f64::total_cmp);
    let n = render_only.len();
    let render_stat = Stat {
        median: render_only[n / 2],
        p90: render_only[(n * 9) / 10],
        min: render_only[0],
    };
    row(
        "  render (resample + 40 polylines + ego)",
        &render_stat,
        &naive,
        "naive",
    );
    let img = render::render_bev_hd(&scene, Some(&basis), &cfg)
        .unwrap()
        .image;
    let s = time(|| render::encode_png(&img).unwrap());
    row("  PNG encode (448 x 448 RGB)", &s, &naive, "naive");
    row(
        "  total render + PCA, frozen basis",
        &total_frozen,
        &naive,
        "naive",
    );
    let s = time(|| render::render_bev_hd(&scene, None, &cfg).unwrap());
    row("  total render + PCA, per-frame", &s, &naive, "naive");
    let s = time(|| {
        let g =
            tensor::decode(&raw(&f32_hwc, &shape_hwc, DType::F32, Layout::Hwc), &limits).unwrap();
        // Only the map is cloned: cloning `scene` would copy its 41 MB grid too.
        let req = Scene {
            bev: g.into(),
            map: scene.map.clone(),
            pose: None,
            status: None,
            command: None,
            timestamp_us: 0,
        };
        let r = render::render_bev_hd(&req, Some(&basis), &cfg).unwrap();
        render::encode_png(&r.image).unwrap()
    });
    row(
        "  request path: decode + PCA + render + PNG",
        &s,
        &naive,
        "naive",
    );

    request_path(&g, &basis, &scene.map, &cfg);
}

/// Rounds of the before / after comparison; each round times every variant [`PER_ROUND`]
/// times, variants in turn, so slow phases of a noisy machine hit all of them alike.
const ROUNDS: usize = 10;
const PER_ROUND: usize = 5;

/// Median and min over all rounds of each variant, timed in alternation.
fn alternate(variants: &mut [(&str, &mut dyn FnMut())]) -> Vec<Stat> {
    for (_, f) in variants.iter_mut() {
        for _ in 0..WARMUP {
            f();
        }
    }
    let mut ms: Vec<Vec<f64>> = vec![Vec::new(); variants.len()];
    for _ in 0..ROUNDS {
        for (i, (_, f)) in variants.iter_mut().enumerate() {
            for _ in 0..PER_ROUND {
                let t = Instant::now();
                f();
                ms[i].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    ms.into_iter()
        .map(|mut v| {
            v.sort_by(f64::total_cmp);
            let n = v.len();
            Stat {
                median: v[n / 2],
                p90: v[(n * 9) / 10],
                min: v[0],
            }
        })
        .collect()
}

/// The request path before the model, with a frozen basis: before (decode into a fresh `f32`
/// grid, then the old one-thread SSE2 projection, then render) and after (validate the bytes,
/// project straight from them, render), for each supported element type and layout.
fn request_path(g: &BevGrid, basis: &PcaBasis, map: &[MapElement], cfg: &RenderConfig) {
    let threads = rayon::current_num_threads();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    println!(
        "request path before the model, frozen basis (validate/decode + PCA + render, no PNG): \
         {ROUNDS} alternating rounds x {PER_ROUND} runs per variant;\n  before = decode into a \
         new f32 grid + the pre-fusion one-thread SSE2 projection (pca::project_reference) + \
         today's render;\n  after = validate + fused projection from the bytes + render, on 1 \
         thread and on the {threads}-thread rayon pool"
    );
    let limits = TensorLimits::default();
    for (dtype, layout) in [
        (DType::F32, Layout::Hwc),
        (DType::BF16, Layout::Hwc),
        (DType::F16, Layout::Hwc),
        (DType::F32, Layout::Chw),
        (DType::F16, Layout::Chw),
    ] {
        let (bytes, shape) = tensor::encode(g, dtype, layout);
        let raw = RawTensor {
            data: &bytes,
            shape: &shape,
            dtype,
            layout,
            frame: g.frame,
        };
        let mut before = || {
            let grid = tensor::decode(black_box(&raw), &limits).unwrap();
            let t = Instant::now();
            let img = pca::project_reference(&grid, Some(basis)).unwrap();
            let ms = t.elapsed().as_secs_f64() * 1e3;
            black_box(render::render_projected(&img, ms, &grid.frame, map, cfg).unwrap());
        };
        let after = || {
            let t = tensor::check(black_box(&raw), &limits).unwrap();
            let t0 = Instant::now();
            let img = pca::project_raw(&t, basis).unwrap();
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            black_box(render::render_projected(&img, ms, &t.raw.frame, map, cfg).unwrap());
        };
        let mut after_1 = || one.install(after);
        let mut after_n = after;
        let mut proj_only = || {
            let t = tensor::check(black_box(&raw), &limits).unwrap();
            black_box(pca::project_raw(&t, basis).unwrap());
        };
        let img = pca::project_raw(&tensor::check(&raw, &limits).unwrap(), basis).unwrap();
        let mut render_only = || {
            black_box(render::render_projected(black_box(&img), 0.0, &g.frame, map, cfg).unwrap());
        };
        let mut render_ref = || {
            black_box(
                render::render_projected_reference(black_box(&img), &g.frame, map, cfg).unwrap(),
            );
        };
        let st = alternate(&mut [
            ("before", &mut before),
            ("after, 1 thread", &mut after_1),
            ("after", &mut after_n),
            ("after, PCA only", &mut proj_only),
            ("after, render only", &mut render_only),
            ("render, lines on one thread", &mut render_ref),
        ]);
        let name = format!("{dtype:?} {layout:?}").to_lowercase();
        let labels = [
            "before".to_string(),
            "after, 1 thread".to_string(),
            format!("after, {threads} threads"),
            format!("  (fused PCA alone, {threads} threads)"),
            format!("  (render alone, {threads} threads)"),
            "  (render, lines in turn on one thread)".to_string(),
        ];
        let (r, r_ref) = (&st[4], &st[5]);
        println!(
            "  {name:<9} render: lines by bands / lines in turn: median {:>5.2} x  min {:>5.2} x",
            r.median / r_ref.median,
            r.min / r_ref.min
        );
        for (label, s) in labels.iter().zip(&st) {
            println!(
                "  {name:<9} {label:<34} median {:>8.3} ms  min {:>8.3} ms  before/this: median {:>5.2} x  min {:>5.2} x",
                s.median,
                s.min,
                st[0].median / s.median,
                st[0].min / s.min,
            );
        }
    }
}
