//! The synthetic requests a load test sends, generated before the first level so the
//! generator's own cost is not measured.

use std::sync::Arc;

use anyhow::Context;
use serde::Serialize;

use crate::proto::PlanRequest;
use crate::synth::{self, ScenarioKind, SynthConfig};

/// The synthetic requests a load test cycles through.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneConfig {
    /// Distinct requests (scenario kinds alternate, seeds differ).
    pub count: usize,
    /// BEV channels (64..=512).
    pub channels: usize,
    /// Grid cells per side; the grid always covers +-50 m.
    pub grid: usize,
    pub seed: u64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            count: 16,
            channels: 64,
            grid: 200,
            seed: 0,
        }
    }
}

impl SceneConfig {
    pub fn synth_config(&self) -> SynthConfig {
        SynthConfig {
            channels: self.channels,
            grid: self.grid,
            cell_m: 100.0 / self.grid as f64,
            ..Default::default()
        }
    }
}

/// Generates `cfg.count` requests up front (scenario `i % 8`, seed `cfg.seed + i`), in
/// parallel on the available cores.
pub fn generate_scenes(cfg: &SceneConfig) -> anyhow::Result<Arc<[PlanRequest]>> {
    let synth = cfg.synth_config();
    synth.validate()?;
    let n = cfg.count.max(1);
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(n);
    let mut out: Vec<Option<PlanRequest>> = vec![None; n];
    std::thread::scope(|s| {
        for (t, chunk) in out.chunks_mut(n.div_ceil(threads)).enumerate() {
            let synth = &synth;
            let base = t * n.div_ceil(threads);
            s.spawn(move || {
                for (j, slot) in chunk.iter_mut().enumerate() {
                    let i = base + j;
                    let kind = ScenarioKind::ALL[i % ScenarioKind::ALL.len()];
                    let mut rec = synth::generate(kind, cfg.seed + i as u64, synth);
                    *slot = rec.request.take();
                }
            });
        }
    });
    out.into_iter()
        .map(|r| r.context("a synthetic scene without a request"))
        .collect::<anyhow::Result<Vec<_>>>()
        .map(Arc::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_mix_kinds_and_are_valid_requests() {
        let cfg = SceneConfig {
            count: 3,
            channels: 64,
            grid: 32,
            seed: 5,
        };
        let s = generate_scenes(&cfg).unwrap();
        assert_eq!(s.len(), 3);
        let ids: Vec<&str> = s.iter().map(|r| r.request_id.as_str()).collect();
        assert_eq!(
            ids,
            ["synth-straight-5", "synth-curve-6", "synth-turn_left-7"]
        );
        let bev = s[0].bev.as_ref().unwrap();
        assert_eq!(bev.shape.iter().product::<u32>(), 32 * 32 * 64);
    }
}
