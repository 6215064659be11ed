//! Test hooks, not part of the API: deliberate mistakes that show the parity tolerances catch
//! them, the prefill logits at chosen prompt positions, and the device pick path on the CPU.
//! Bring [`TestingHooks`] into scope to call them on a [`Qwen25VL`].

use candle_core::Tensor;

use super::decode::PickPath;
use super::loader::cerr;
use super::{PreparedPrompt, Qwen25VL};
use crate::Result;
use crate::model::{Gelu, RopeIndex};

/// Deliberate mistakes, only to show in tests that the tolerances catch them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DebugFlags {
    /// Use plain 1-D positions instead of the 3-D M-RoPE index.
    pub one_d_positions: bool,
    /// Use the tanh GELU approximation in the merger.
    pub tanh_gelu: bool,
}

/// Hooks into a loaded model for tests and diagnostics.
pub trait TestingHooks {
    /// Overrides [`Qwen25VL::pick_path`]: tests run the device path on the CPU.
    fn set_pick_path(&mut self, path: PickPath);

    /// Vision-tower output of a prepared prompt, optionally with a deliberate mistake.
    fn debug_vision(&self, prepared: &PreparedPrompt, flags: DebugFlags) -> Result<Tensor>;

    /// Prefill logits at prompt positions `rows`, optionally with deliberate mistakes.
    fn debug_prefill_logits(
        &self,
        prepared: &PreparedPrompt,
        rows: &[usize],
        flags: DebugFlags,
    ) -> Result<Vec<Vec<f32>>>;
}

impl TestingHooks for Qwen25VL {
    fn set_pick_path(&mut self, path: PickPath) {
        self.pick_path = path;
    }

    fn debug_vision(&self, prepared: &PreparedPrompt, flags: DebugFlags) -> Result<Tensor> {
        let gelu = if flags.tanh_gelu {
            Gelu::Tanh
        } else {
            Gelu::Erf
        };
        self.encode_images_with(&[&prepared.image], gelu)
    }

    fn debug_prefill_logits(
        &self,
        prepared: &PreparedPrompt,
        rows: &[usize],
        flags: DebugFlags,
    ) -> Result<Vec<Vec<f32>>> {
        let emb = self.debug_vision(prepared, flags)?;
        let ids = &prepared.input_ids;
        let net = &self.model;
        let ri = if flags.one_d_positions {
            RopeIndex::one_d(ids.len(), 0)
        } else {
            self.rope_index(ids, &[prepared.image.grid_thw])?
        };
        let text = &net.language_model;
        let logits = (|| {
            let x = net.input_embeddings(ids, &emb)?.unsqueeze(0)?;
            let tables = text.rope_tables(&ri.positions)?;
            let mask = text.attention_mask(&[0], ids.len(), 0)?;
            let mut cache = net.new_cache(ids.len());
            let h = net.forward(&x, &tables, mask.as_ref(), &mut cache)?;
            net.logits(&h.squeeze(0)?)
        })()
        .map_err(cerr)?;
        rows.iter()
            .map(|&r| logits.get(r).and_then(|t| t.to_vec1::<f32>()).map_err(cerr))
            .collect()
    }
}
