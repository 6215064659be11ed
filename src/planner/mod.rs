//! The planner abstraction: everything that turns a rendered scene into six waypoints sits
//! behind [`Planner`]. The named baselines live in [`baseline`]; the Qwen2.5-VL planner plugs in
//! the same way.

pub mod baseline;
pub mod pool;
pub mod vlm;

use crate::Result;
use crate::scene::{Scene, Trajectory};

/// What a planner is given for one frame.
pub struct PlanInput<'a> {
    /// The validated frame (map already in the EGO frame).
    pub scene: &'a Scene,
    /// The BEV-HD map image exactly as `Render` returns it.
    pub image: &'a image::RgbImage,
}

/// Per-stage model timings, milliseconds (zero for stages a planner does not have).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ModelTimings {
    pub vision_ms: f64,
    pub prefill_ms: f64,
    pub decode_ms: f64,
    pub generated_tokens: usize,
    /// Decoder forwards after the prefill (fewer than the tokens with jump-forward).
    pub decode_steps: usize,
}

/// A planner's answer for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutput {
    /// EGO-frame waypoints at t = 0.5 .. 3.0 s.
    pub trajectory: Trajectory,
    /// Raw generated text, for VLM planners.
    pub text: Option<String>,
    /// Set when a fallback replaced the planner's own output: why.
    pub fallback: Option<String>,
    pub timings: ModelTimings,
}

/// Static description of a loaded planner.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerInfo {
    /// Model or baseline id reported to clients, e.g. `baseline/constant-velocity`.
    pub model_id: String,
    /// Planner kind, e.g. `constant_velocity`, `qwen2_5_vl`.
    pub kind: String,
    /// Text format of generated waypoints (empty for non-VLM planners).
    pub waypoint_format: String,
}

/// A trajectory planner. Implementations are shared across requests (`&self`) and must be
/// thread-safe; `plan_batch` lets batching planners run many frames in one forward pass.
pub trait Planner: Send + Sync {
    fn info(&self) -> PlannerInfo;

    /// Plans one frame.
    fn plan(&self, input: &PlanInput<'_>) -> Result<PlanOutput>;

    /// Plans several frames; the default runs them one by one. Results are in input order.
    fn plan_batch(&self, inputs: &[PlanInput<'_>]) -> Vec<Result<PlanOutput>> {
        inputs.iter().map(|i| self.plan(i)).collect()
    }

    /// Runs one throw-away plan so that the first real request is not slow.
    fn warm_up(&self, input: &PlanInput<'_>) -> Result<()> {
        self.plan(input).map(|_| ())
    }

    /// A running batch that frames join and leave between decoder steps (iteration-level
    /// scheduling), for planners that decode step by step; `None` (the default): the planner
    /// only plans whole batches ([`plan_batch`](Self::plan_batch)).
    fn session(&self) -> Option<Box<dyn PlanSession + '_>> {
        None
    }
}

/// Frames of a running batch (see [`Planner::session`]), named by the caller's ids. Every
/// call returns the frames that left the batch with their answers: finished plans, frames
/// that failed, and, if the batch itself failed, every frame it held. A frame leaves exactly
/// once.
pub trait PlanSession: Send {
    /// Frames join: their prompts are prepared and prefilled now, their first token comes at
    /// the next [`step`](Self::step).
    fn join(&mut self, frames: Vec<(u64, PlanInput<'_>)>) -> Vec<(u64, Result<PlanOutput>)>;

    /// One decoder step for every live frame.
    fn step(&mut self) -> Vec<(u64, Result<PlanOutput>)>;

    /// Withdraws frames (cancelled, expired) without an answer for them.
    fn remove(&mut self, ids: &[u64]) -> Vec<(u64, Result<PlanOutput>)>;

    /// Frames in the batch.
    fn live(&self) -> usize;

    /// Tokens the frames hold in their KV caches.
    fn cached_tokens(&self) -> usize {
        0
    }

    /// Tokens the last step ran through the model.
    fn last_step_tokens(&self) -> usize;
}
