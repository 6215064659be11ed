//! The Qwen2.5-VL planner: BEV-HD map image + prompt -> six waypoints, with grammar-constrained
//! decoding, a kinematic sanity check and the lane-follow baseline as explicit fallback.
//!
//! A model directory is a Hugging Face Qwen2.5-VL checkpoint plus `bevvlm.json`
//! ([`config::VlmConfig`]): image size, extent, PCA basis, prompt template, output format.

pub mod config;
pub mod format;
pub mod grammar;
pub mod kinematics;

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::model::{GenerateOptions, Qwen25VL};
use crate::planner::baseline::LaneFollow;
use crate::planner::{ModelTimings, PlanInput, PlanOutput, Planner, PlannerInfo};

use config::VlmConfig;
use grammar::WaypointGrammar;

/// A loaded VLM planner.
pub struct VlmPlanner {
    model: Qwen25VL,
    cfg: VlmConfig,
    grammar: WaypointGrammar,
    dir: PathBuf,
}

impl VlmPlanner {
    /// Loads the checkpoint, `bevvlm.json` and builds the grammar index.
    pub fn load(
        dir: &Path,
        dtype: candle_core::DType,
        device: &candle_core::Device,
    ) -> Result<Self> {
        let cfg = VlmConfig::load(dir)?;
        let model = Qwen25VL::load(dir, dtype, device)?;
        let tok = model.tokenizer();
        let stop = tok
            .token_to_id("<|im_end|>")
            .or_else(|| model.stop_tokens().first().copied())
            .ok_or_else(|| Error::Internal(format!("{}: no stop token", dir.display())))?;
        let grammar = WaypointGrammar::new(tok, &cfg.output, stop, model.config().text.vocab_size)?;
        Ok(VlmPlanner {
            model,
            cfg,
            grammar,
            dir: dir.to_path_buf(),
        })
    }

    pub fn config(&self) -> &VlmConfig {
        &self.cfg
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

    /// Turns generated text into the answer: parsed and kinematically sane, or the baseline
    /// with the reason.
    fn decide(
        &self,
        input: &PlanInput<'_>,
        text: &str,
    ) -> (crate::scene::Trajectory, Option<String>) {
        match format::parse_waypoints(text) {
            Ok(t) => match kinematics::check(&t, input.scene.status.as_ref(), &self.cfg.kinematics)
            {
                Ok(()) => (t, None),
                Err(reason) => (LaneFollow::trajectory(input.scene), Some(reason)),
            },
            Err(e) => (LaneFollow::trajectory(input.scene), Some(e.to_string())),
        }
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
        let prompt = format::render_prompt(&self.cfg.prompt_template, input.scene);
        let mut state = self.grammar.start();
        let g = self.model.generate_with(
            input.image,
            &prompt,
            &GenerateOptions::greedy(self.cfg.max_new_tokens),
            Some(&mut state),
        )?;
        let (trajectory, fallback) = self.decide(input, &g.text);
        Ok(PlanOutput {
            trajectory,
            text: Some(g.text),
            fallback,
            timings: ModelTimings {
                vision_ms: g.timings.vision_ms,
                prefill_ms: g.timings.prefill_ms,
                decode_ms: g.timings.decode_ms,
                generated_tokens: g.token_ids.len(),
            },
        })
    }

    /// Several frames in one batched forward (one vision pass, one padded prefill, one decoder
    /// step for all unfinished sequences), each with its own grammar state. A batch of one, or
    /// one whose batched run fails, goes through [`plan`](Planner::plan) item by item.
    fn plan_batch(&self, inputs: &[PlanInput<'_>]) -> Vec<Result<PlanOutput>> {
        if inputs.len() <= 1 {
            return inputs.iter().map(|i| self.plan(i)).collect();
        }
        let mut out: Vec<Option<Result<PlanOutput>>> = (0..inputs.len()).map(|_| None).collect();
        let mut idx = Vec::new();
        let mut prepared = Vec::new();
        for (k, input) in inputs.iter().enumerate() {
            let prompt = format::render_prompt(&self.cfg.prompt_template, input.scene);
            match self.model.prepare(input.image, &prompt) {
                Ok(p) => {
                    idx.push(k);
                    prepared.push(p);
                }
                Err(e) => out[k] = Some(Err(e)),
            }
        }
        if prepared.len() >= 2 {
            let mut states: Vec<_> = prepared.iter().map(|_| self.grammar.start()).collect();
            let procs: Vec<Option<&mut dyn crate::model::LogitsProcessor>> = states
                .iter_mut()
                .map(|s| Some(s as &mut dyn crate::model::LogitsProcessor))
                .collect();
            let refs: Vec<&crate::model::PreparedPrompt> = prepared.iter().collect();
            let opts = GenerateOptions::greedy(self.cfg.max_new_tokens);
            if let Ok(gens) = self.model.generate_prepared_batch(&refs, &opts, procs) {
                for (&k, g) in idx.iter().zip(gens) {
                    let (trajectory, fallback) = self.decide(&inputs[k], &g.text);
                    out[k] = Some(Ok(PlanOutput {
                        trajectory,
                        text: Some(g.text),
                        fallback,
                        timings: ModelTimings {
                            vision_ms: g.timings.vision_ms,
                            prefill_ms: g.timings.prefill_ms,
                            decode_ms: g.timings.decode_ms,
                            generated_tokens: g.token_ids.len(),
                        },
                    }));
                }
            }
        }
        out.into_iter()
            .zip(inputs)
            .map(|(o, i)| o.unwrap_or_else(|| self.plan(i)))
            .collect()
    }
}
