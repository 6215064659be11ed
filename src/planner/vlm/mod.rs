//! The Qwen2.5-VL planner: BEV-HD map image + prompt -> six waypoints, with grammar-constrained
//! decoding, a kinematic sanity check and the lane-follow baseline as explicit fallback.
//!
//! A model directory is a Hugging Face Qwen2.5-VL checkpoint plus `bevvlm.json`
//! ([`config::VlmConfig`]): image size, extent, PCA basis, prompt template, output format.

pub mod config;
pub mod format;
pub mod grammar;
pub mod kinematics;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::planner::baseline::LaneFollow;
use crate::planner::{ModelTimings, PlanInput, PlanOutput, PlanSession, Planner, PlannerInfo};
use crate::runtime::{
    Finished, GenerateOptions, Generation, Joining, LogitsProcessor, PreparedPrompt, Qwen25VL,
    RunningBatch,
};
use crate::scene::{EgoStatus, Scene, Trajectory};

use config::VlmConfig;
use grammar::{GrammarState, WaypointGrammar};

/// Default of [`VlmPlanner::set_prefill_chunk`] (`--prefill-chunk-tokens`).
pub const DEFAULT_PREFILL_CHUNK: usize = 64;

/// A loaded VLM planner.
pub struct VlmPlanner {
    model: Qwen25VL,
    cfg: VlmConfig,
    grammar: WaypointGrammar,
    dir: PathBuf,
    jump_forward: bool,
    /// Prompt tokens a running batch feeds per step while others decode (0: whole prompts
    /// at join); see [`GenerateOptions::prefill_chunk`].
    prefill_chunk: usize,
}

impl VlmPlanner {
    /// Loads the checkpoint, `bevvlm.json` and builds the grammar index.
    pub fn load(
        dir: &Path,
        dtype: candle_core::DType,
        device: &candle_core::Device,
    ) -> Result<Self> {
        Self::load_with(dir, dtype, device, crate::runtime::WeightFormat::Dense)
    }

    /// [`Self::load`] with the language model's weights in `weights` (`--weights`).
    pub fn load_with(
        dir: &Path,
        dtype: candle_core::DType,
        device: &candle_core::Device,
        weights: crate::runtime::WeightFormat,
    ) -> Result<Self> {
        let cfg = VlmConfig::load(dir)?;
        let t0 = std::time::Instant::now();
        let model = Qwen25VL::load_with(dir, dtype, device, weights)?;
        let model_s = t0.elapsed().as_secs_f64();
        let tok = model.tokenizer();
        let stop = tok
            .token_to_id("<|im_end|>")
            .or_else(|| model.stop_tokens().first().copied())
            .ok_or_else(|| {
                Error::config(dir.display().to_string(), "the tokenizer has no stop token")
            })?;
        let t1 = std::time::Instant::now();
        let grammar = WaypointGrammar::new(tok, &cfg.output, stop, model.config().text.vocab_size)?;
        tracing::info!(
            model_s,
            grammar_s = t1.elapsed().as_secs_f64(),
            weights = weights.name(),
            "planner loaded"
        );
        Ok(VlmPlanner {
            model,
            cfg,
            grammar,
            dir: dir.to_path_buf(),
            jump_forward: true,
            prefill_chunk: DEFAULT_PREFILL_CHUNK,
        })
    }

    /// Chunked prefill in the running batch (`--prefill-chunk-tokens`): at most `tokens`
    /// prompt tokens per step go through the decoder beside the decoding sequences' tokens;
    /// 0 prefills a joining prompt at once, holding up the decode of the others.
    pub fn set_prefill_chunk(&mut self, tokens: usize) {
        self.prefill_chunk = tokens;
    }

    /// Jump-forward decoding (on by default): tokens the grammar forces skip their own decoder
    /// step. Off only to measure it (`cargo bench --bench vlm_batch`): the plans are the same.
    pub fn set_jump_forward(&mut self, on: bool) {
        self.jump_forward = on;
    }

    pub fn config(&self) -> &VlmConfig {
        &self.cfg
    }

    /// The loaded Qwen2.5-VL (e.g. for its weight bytes).
    pub fn model(&self) -> &Qwen25VL {
        &self.model
    }

    /// The frozen PCA basis the model was trained with, if its directory names one.
    pub fn pca_basis_path(&self) -> Option<PathBuf> {
        self.cfg.pca_basis_path(&self.dir)
    }

    /// The image the model was trained on: its size and the EGO-frame area it shows.
    pub fn render_config(&self) -> crate::scene::render::RenderConfig {
        crate::scene::render::RenderConfig {
            image_size: self.cfg.image_size,
            extent: crate::scene::Extent::square(self.cfg.extent_m),
        }
    }

    /// The frozen PCA basis the model was trained with, loaded (`None` if it names none).
    pub fn load_pca_basis(&self) -> Result<Option<crate::scene::pca::PcaBasis>> {
        self.pca_basis_path()
            .map(|p| crate::scene::pca::PcaBasis::load(&p))
            .transpose()
    }

    /// Turns a generation into the answer: parsed and kinematically sane, or the baseline
    /// with the reason. The timings include the prompt's preparation.
    /// `lane_follow` gives the fallback trajectory, only asked for when it is used.
    fn output(
        &self,
        status: Option<&EgoStatus>,
        lane_follow: impl FnOnce() -> Trajectory,
        prepared: &PreparedPrompt,
        g: Generation,
    ) -> PlanOutput {
        let mut t = g.timings;
        prepared.add_timings_to(&mut t);
        let (trajectory, fallback) = match format::parse_waypoints(&g.text) {
            Ok(t) => match kinematics::check(&t, status, &self.cfg.kinematics) {
                Ok(()) => (t, None),
                Err(reason) => (lane_follow(), Some(reason)),
            },
            Err(e) => (lane_follow(), Some(e.to_string())),
        };
        PlanOutput {
            trajectory,
            text: Some(g.text),
            fallback,
            timings: ModelTimings {
                vision_ms: t.vision_ms,
                prefill_ms: t.prefill_ms,
                decode_ms: t.decode_ms,
                generated_tokens: g.token_ids.len(),
                decode_steps: g.decode_steps,
            },
        }
    }

    /// Generates for `prepared` in one batch (one vision pass, one padded prefill, one decoder
    /// step for all unfinished sequences), each with its own grammar state.
    fn generate(&self, prepared: &[&PreparedPrompt]) -> Result<Vec<Generation>> {
        let mut states: Vec<_> = prepared.iter().map(|_| self.grammar.start()).collect();
        let procs: Vec<Option<&mut dyn LogitsProcessor>> = states
            .iter_mut()
            .map(|s| Some(s as &mut dyn LogitsProcessor))
            .collect();
        // Jump-forward: the grammar forces about a fifth of the plan's tokens (the `,` after
        // an x, the `)` after a y, the `(` of the next waypoint, the closing `]`).
        self.model
            .generate_prepared_batch(prepared, &self.options(), procs)
    }

    /// [`output`](Self::output) for a frame whose scene is at hand.
    fn output_for(&self, scene: &Scene, prepared: &PreparedPrompt, g: Generation) -> PlanOutput {
        self.output(
            scene.status.as_ref(),
            || LaneFollow::trajectory(scene),
            prepared,
            g,
        )
    }

    fn options(&self) -> GenerateOptions {
        GenerateOptions {
            jump_forward: self.jump_forward,
            ..GenerateOptions::greedy(self.cfg.max_new_tokens)
        }
    }

    fn prepare(&self, input: &PlanInput<'_>) -> Result<PreparedPrompt> {
        let prompt = format::render_prompt(&self.cfg.prompt_template, input.scene);
        self.model.prepare(input.image, &prompt)
    }
}

impl Planner for VlmPlanner {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            model_id: self.cfg.model_id.clone(),
            kind: "qwen2_5_vl".into(),
            waypoint_format: format!(
                "[(x1,y1),...,(x6,y6)], {} decimals, EGO frame x forward / y left, metres",
                self.cfg.output.decimals
            ),
        }
    }

    fn plan(&self, input: &PlanInput<'_>) -> Result<PlanOutput> {
        let mut out = self.plan_batch(std::slice::from_ref(input));
        out.pop()
            .unwrap_or_else(|| Err(Error::Internal("plan_batch returned nothing".into())))
    }

    /// Several frames through one batched generation ([`plan`](Planner::plan) is the batch of
    /// one). A frame whose prompt cannot be prepared fails alone. If the batched run itself
    /// fails, the failure is logged and the frames are retried one by one, so that one bad
    /// frame (or a batch too large for the device) does not fail the others.
    fn plan_batch(&self, inputs: &[PlanInput<'_>]) -> Vec<Result<PlanOutput>> {
        let mut out: Vec<Option<Result<PlanOutput>>> = (0..inputs.len()).map(|_| None).collect();
        let mut idx = Vec::new();
        let mut prepared = Vec::new();
        for (k, input) in inputs.iter().enumerate() {
            match self.prepare(input) {
                Ok(p) => {
                    idx.push(k);
                    prepared.push(p);
                }
                Err(e) => out[k] = Some(Err(e)),
            }
        }
        let refs: Vec<&PreparedPrompt> = prepared.iter().collect();
        match self.generate(&refs) {
            Ok(gens) => {
                for ((&k, p), g) in idx.iter().zip(&prepared).zip(gens) {
                    out[k] = Some(Ok(self.output_for(inputs[k].scene, p, g)));
                }
            }
            Err(e) if refs.len() > 1 => {
                tracing::warn!(
                    batch = refs.len(),
                    error = %e,
                    "batched generation failed; retrying its frames one by one"
                );
                for (&k, p) in idx.iter().zip(&prepared) {
                    out[k] = Some(
                        self.generate(&[p])
                            .and_then(|mut g| {
                                g.pop().ok_or_else(|| {
                                    Error::Internal("a batch of one generated nothing".into())
                                })
                            })
                            .map(|g| self.output_for(inputs[k].scene, p, g)),
                    );
                }
            }
            Err(e) => {
                if let Some(&k) = idx.first() {
                    out[k] = Some(Err(e));
                }
            }
        }
        out.into_iter()
            .map(|o| o.unwrap_or_else(|| Err(Error::Internal("frame not planned".into()))))
            .collect()
    }

    fn session(&self) -> Option<Box<dyn PlanSession + '_>> {
        Some(Box::new(VlmSession {
            planner: self,
            batch: RunningBatch::new(
                &self.model,
                GenerateOptions {
                    prefill_chunk: self.prefill_chunk,
                    ..self.options()
                },
            ),
            frames: HashMap::new(),
        }))
    }
}

/// What turning a generation into a plan needs of a frame in a running batch: the ego status
/// (for the kinematic check) and the lane-follow baseline's trajectory (the fallback), so that
/// it does not keep its scene (the BEV tensor) alive.
struct FrameFacts {
    status: Option<EgoStatus>,
    lane_follow: Trajectory,
}

impl FrameFacts {
    fn of(scene: &Scene) -> Self {
        FrameFacts {
            status: scene.status,
            lane_follow: LaneFollow::trajectory(scene),
        }
    }
}

/// What a frame in a [`VlmSession`] keeps until it is answered.
struct Frame {
    facts: FrameFacts,
    prompt: PreparedPrompt,
}

/// The VLM planner's running batch: grammar-constrained sequences joining and leaving one
/// [`RunningBatch`].
struct VlmSession<'p> {
    planner: &'p VlmPlanner,
    batch: RunningBatch<'p, u64, GrammarState<'p>>,
    frames: HashMap<u64, Frame>,
}

impl VlmSession<'_> {
    /// Answers the frames no longer in the batch (after a failed batch call) with `e`.
    fn lost(&mut self, e: &Error, out: &mut Vec<(u64, Result<PlanOutput>)>) {
        let live: std::collections::HashSet<u64> = self.batch.tags().copied().collect();
        let gone: Vec<u64> = self
            .frames
            .keys()
            .filter(|id| !live.contains(id))
            .copied()
            .collect();
        for id in gone {
            self.frames.remove(&id);
            out.push((
                id,
                Err(Error::Planner(format!("the running batch failed: {e}"))),
            ));
        }
    }

    fn answer(&mut self, finished: Vec<Finished<u64>>, out: &mut Vec<(u64, Result<PlanOutput>)>) {
        for f in finished {
            match self.frames.remove(&f.tag) {
                Some(fr) => out.push((
                    f.tag,
                    Ok(self.planner.output(
                        fr.facts.status.as_ref(),
                        || fr.facts.lane_follow,
                        &fr.prompt,
                        f.generation,
                    )),
                )),
                None => tracing::error!(id = f.tag, "a finished sequence without its frame"),
            }
        }
    }
}

impl PlanSession for VlmSession<'_> {
    fn join(&mut self, frames: Vec<(u64, PlanInput<'_>)>) -> Vec<(u64, Result<PlanOutput>)> {
        let mut out = Vec::new();
        let mut ids = Vec::with_capacity(frames.len());
        for (id, input) in frames {
            match self.planner.prepare(&input) {
                Ok(prompt) => {
                    self.frames.insert(
                        id,
                        Frame {
                            facts: FrameFacts::of(input.scene),
                            prompt,
                        },
                    );
                    ids.push(id);
                }
                Err(e) => out.push((id, Err(e))),
            }
        }
        if ids.is_empty() {
            return out;
        }
        let joining = ids
            .iter()
            .map(|id| Joining {
                tag: *id,
                prompt: &self.frames[id].prompt,
                processor: Some(self.planner.grammar.start()),
            })
            .collect();
        if let Err(e) = self.batch.join(joining) {
            self.lost(&e, &mut out);
        }
        out
    }

    fn step(&mut self) -> Vec<(u64, Result<PlanOutput>)> {
        let mut out = Vec::new();
        match self.batch.step() {
            Ok(finished) => self.answer(finished, &mut out),
            Err(e) => self.lost(&e, &mut out),
        }
        out
    }

    fn remove(&mut self, ids: &[u64]) -> Vec<(u64, Result<PlanOutput>)> {
        let mut out = Vec::new();
        match self.batch.remove(|id| ids.contains(id)) {
            Ok(gone) => {
                for id in gone {
                    self.frames.remove(&id);
                }
            }
            Err(e) => {
                for id in ids {
                    self.frames.remove(id);
                }
                self.lost(&e, &mut out);
            }
        }
        out
    }

    fn live(&self) -> usize {
        self.batch.len()
    }

    fn cached_tokens(&self) -> usize {
        self.batch.cached_tokens()
    }

    fn last_step_tokens(&self) -> usize {
        self.batch.last_step_tokens()
    }
}
