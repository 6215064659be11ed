//! The VLM planner alone (no server): one `plan_batch` call of size 1, 2, 4 and 8 on distinct
//! synthetic frames, per-stage times, and the batch's speed-up over running its items one by
//! one in the same run.
//!
//!     cargo bench --bench vlm_batch [-- --model DIR] [--reps N] [--sizes 1,2,4,8] [--amx]
//!         [--no-jump-compare] [--batches-only]
//!
//! Prints, per batch size, the median wall time of a call (over `--reps`, default 3), its
//! vision / prefill / decode split (from the planner's own timings), ms per item, and
//! `speed-up` = (batch size x median time of a batch of 1) / median time of the batch.
//! `--amx` runs the many-row linears in bf16 on AMX tiles or AVX512-BF16 (`bevvlm::kernels::amx`).
//!
//! Then (unless `--batches-only`) a lone request as continuous batching runs it (the
//! planner's session: join, then steps, one pool call per step or one for all) against
//! `plan`, alternating; and (unless `--no-jump-compare` or `--batches-only`) jump-forward
//! decoding against plain decoding, batch 1, on each of the 8 frames: `--reps` alternating
//! rounds (jump, plain); the median time per plan of each, decoder forwards per plan, the
//! ratio, and whether every plan came out the same.

use std::path::PathBuf;
use std::time::Instant;

use bevvlm::api::{Limits, scene_from_request};
use bevvlm::planner::pool::ComputePool;
use bevvlm::planner::vlm::VlmPlanner;
use bevvlm::planner::{PlanInput, Planner};
use bevvlm::scene::render::render_bev_hd;
use bevvlm::synth::{self, ScenarioKind, SynthConfig};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let mut model = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/models/default"));
    let mut reps = 3usize;
    let mut jump_compare = true;
    let mut batches_only = false;
    let mut sizes = vec![1usize, 2, 4, 8];
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--model" => model = it.next().expect("--model DIR").into(),
            "--amx" => bevvlm::kernels::amx::set_enabled(true).map_err(anyhow::Error::msg)?,
            "--no-jump-compare" => jump_compare = false,
            "--batches-only" => batches_only = true,
            "--reps" => reps = it.next().expect("--reps N").parse()?,
            "--sizes" => {
                sizes = it
                    .next()
                    .expect("--sizes 1,2,4,8")
                    .split(',')
                    .map(|v| v.parse())
                    .collect::<Result<_, _>>()?
            }
            _ => {}
        }
    }
    let vlm = VlmPlanner::load(&model, candle_core::DType::F32, &candle_core::Device::Cpu)?;
    let render = vlm.render_config();
    let basis = vlm.load_pca_basis()?;
    let channels = basis.as_ref().map_or(64, |b| b.channels());
    let synth_cfg = SynthConfig {
        channels,
        ..Default::default()
    };
    let scenes: Vec<_> = (0..8)
        .map(|i| {
            let kind = ScenarioKind::ALL[i % ScenarioKind::ALL.len()];
            let rec = synth::generate(kind, 500 + i as u64, &synth_cfg);
            scene_from_request(rec.request.as_ref().unwrap(), &Limits::default()).unwrap()
        })
        .collect();
    let images: Vec<_> = scenes
        .iter()
        .map(|s| render_bev_hd(s, basis.as_ref(), &render).unwrap().image)
        .collect();
    let inputs: Vec<PlanInput<'_>> = scenes
        .iter()
        .zip(&images)
        .map(|(scene, image)| PlanInput { scene, image })
        .collect();
    let pool = ComputePool::new(0, 0)?;
    println!(
        "vlm_batch: {} ({}), {} compute threads, median of {reps}",
        vlm.config().model_id,
        model.display(),
        pool.threads()
    );
    let _ = pool.install(|| vlm.plan_batch(&inputs[..2]));
    println!(
        "{:>5} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>9}",
        "batch", "wall ms", "vision", "prefill", "decode", "ms/item", "tokens", "speed-up"
    );
    let mut t1 = None;
    for bs in sizes.iter().copied().filter(|&b| (1..=8).contains(&b)) {
        let mut walls = Vec::new();
        let mut last = Vec::new();
        for _ in 0..reps {
            let t = Instant::now();
            last = pool.install(|| vlm.plan_batch(&inputs[..bs]));
            walls.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let wall = median(walls);
        let t1v = *t1.get_or_insert(wall);
        let outs: Vec<_> = last.into_iter().map(|r| r.unwrap()).collect();
        let m = |f: fn(&bevvlm::planner::ModelTimings) -> f64| {
            outs.iter().map(|o| f(&o.timings)).fold(0.0, f64::max)
        };
        let tokens: usize = outs.iter().map(|o| o.timings.generated_tokens).sum();
        println!(
            "{:>5} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>7} {:>8.2}x",
            bs,
            wall,
            m(|t| t.vision_ms),
            m(|t| t.prefill_ms),
            m(|t| t.decode_ms),
            wall / bs as f64,
            tokens,
            bs as f64 * t1v / wall
        );
    }

    if batches_only {
        return Ok(());
    }
    // A lone request as the continuous batcher runs it: join, then steps, each a pool call of
    // its own (`per_step`), or all inside one pool call, as the engine runs a busy stretch
    // (the inner calls are then direct).
    let (mut t_plan, mut t_sess, mut t_sess_in) = (Vec::new(), Vec::new(), Vec::new());
    let mut same = true;
    let session_plan = |input: &PlanInput<'_>, per_step: bool| -> anyhow::Result<_> {
        let mut sess = vlm.session().expect("the VLM planner has a session");
        let mut run = || {
            let frame = PlanInput {
                scene: input.scene,
                image: input.image,
            };
            let mut out = pool.install(|| sess.join(vec![(0, frame)]));
            while out.is_empty() && sess.live() > 0 {
                out = pool.install(|| sess.step());
            }
            out
        };
        let mut out = if per_step { run() } else { pool.install(run) };
        Ok(out.pop().map(|(_, r)| r).transpose()?)
    };
    for _ in 0..reps {
        for input in &inputs {
            let t = Instant::now();
            let a = pool.install(|| vlm.plan(input))?;
            t_plan.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let b = session_plan(input, true)?;
            t_sess.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let c = session_plan(input, false)?;
            t_sess_in.push(t.elapsed().as_secs_f64() * 1e3);
            for o in [b, c] {
                same &= o.is_some_and(|o| o.text == a.text && o.trajectory == a.trajectory);
            }
        }
    }
    let (mp, ms, mi) = (median(t_plan), median(t_sess), median(t_sess_in));
    println!(
        "lone request ({} frames x {reps} rounds, alternating): plan {mp:.1} ms, session with a \
         pool call per step {ms:.1} ms ({:.2}x), session inside one pool call {mi:.1} ms \
         ({:.2}x); same plans: {}",
        inputs.len(),
        ms / mp,
        mi / mp,
        if same { "yes" } else { "NO" }
    );
    if !jump_compare {
        return Ok(());
    }
    let mut plain = VlmPlanner::load(&model, candle_core::DType::F32, &candle_core::Device::Cpu)?;
    plain.set_jump_forward(false);
    let (mut t_jump, mut t_plain) = (Vec::new(), Vec::new());
    let (mut steps_jump, mut steps_plain, mut tokens, mut same) = (0, 0, 0, true);
    for round in 0..reps {
        for input in &inputs {
            let t = Instant::now();
            let a = pool.install(|| vlm.plan(input))?;
            t_jump.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let b = pool.install(|| plain.plan(input))?;
            t_plain.push(t.elapsed().as_secs_f64() * 1e3);
            same &= a.text == b.text && a.trajectory == b.trajectory;
            if round == 0 {
                steps_jump += a.timings.decode_steps;
                steps_plain += b.timings.decode_steps;
                tokens += a.timings.generated_tokens;
            }
        }
    }
    let n = inputs.len();
    let (mj, mp) = (median(t_jump), median(t_plain));
    println!(
        "jump-forward (batch 1, {n} frames x {reps} rounds, alternating): {mj:.1} ms vs plain \
         {mp:.1} ms per plan = {:.2}x; decoder forwards per plan {:.1} vs {:.1} ({:.1} tokens); \
         same plans: {}",
        mj / mp,
        steps_jump as f64 / n as f64,
        steps_plain as f64 / n as f64,
        tokens as f64 / n as f64,
        if same { "yes" } else { "NO" }
    );
    Ok(())
}
