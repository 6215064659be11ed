//! The first step of every request: validate and decode it, compress the BEV tensor by PCA,
//! render the BEV-HD map. The server, `eval`, `export-sft`, `render` and `plan` all prepare
//! through [`Preparer`], so the image a model is trained on, evaluated on and served with is
//! the same image (tested byte for byte by `tests/export_sft.rs`).

use std::time::Instant;

use crate::api::{self, Limits};
use crate::error::Result;
use crate::proto;
use crate::scene::Scene;
use crate::scene::pca::PcaBasis;
use crate::scene::render::{self, RenderConfig, Rendered};

/// A validated request with its rendered BEV-HD map.
pub struct Prepared {
    pub scene: Scene,
    pub rendered: Rendered,
    /// Validation and tensor decode, milliseconds.
    pub decode_ms: f64,
}

/// How requests are prepared: the validation limits, the frozen PCA basis (or per-frame PCA)
/// and the image settings of the planner.
#[derive(Debug, Clone)]
pub struct Preparer {
    limits: Limits,
    basis: Option<PcaBasis>,
    render: RenderConfig,
}

impl Preparer {
    /// Checks the render settings once, so that preparing can only fail on the request.
    pub fn new(limits: Limits, basis: Option<PcaBasis>, render: RenderConfig) -> Result<Self> {
        render.validate()?;
        Ok(Preparer {
            limits,
            basis,
            render,
        })
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    pub fn basis(&self) -> Option<&PcaBasis> {
        self.basis.as_ref()
    }

    pub fn render_config(&self) -> &RenderConfig {
        &self.render
    }

    /// Validate + decode, PCA, render (CPU-bound).
    pub fn prepare(&self, req: &proto::PlanRequest) -> Result<Prepared> {
        let t = Instant::now();
        let scene = api::scene_from_request(req, &self.limits)?;
        if let Some(b) = &self.basis {
            api::check_bev_channels(&scene, b.channels())?;
        }
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let rendered = self.render(&scene)?;
        Ok(Prepared {
            scene,
            rendered,
            decode_ms,
        })
    }

    /// PCA and render of an already validated scene (`eval`'s ablated and mirrored scenes).
    pub fn render(&self, scene: &Scene) -> Result<Rendered> {
        render::render_bev_hd(scene, self.basis.as_ref(), &self.render)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::synth::{self, ScenarioKind, SynthConfig};

    fn request(channels: usize) -> proto::PlanRequest {
        let cfg = SynthConfig {
            channels,
            grid: 40,
            ..Default::default()
        };
        synth::generate(ScenarioKind::Straight, 3, &cfg)
            .request
            .unwrap()
    }

    #[test]
    fn a_tensor_the_basis_was_not_fitted_for_is_invalid_argument_naming_bev_shape() {
        let fit_on = request(64);
        let grid = api::bev_from_proto(fit_on.bev.as_ref().unwrap(), &Default::default()).unwrap();
        let (basis, _) = PcaBasis::fit([&grid], 1024).unwrap();
        let render = RenderConfig {
            image_size: 112,
            ..Default::default()
        };
        let p = Preparer::new(Limits::default(), Some(basis), render).unwrap();
        let ok = p.prepare(&fit_on).unwrap();
        assert!(ok.rendered.frozen_pca);
        match p.prepare(&request(65)) {
            Err(Error::InvalidArgument { field, reason }) => {
                assert_eq!(field, "bev.shape");
                assert!(reason.contains("65 channels"), "{reason}");
            }
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("accepted"),
        }
    }

    #[test]
    fn bad_render_settings_are_a_configuration_error() {
        let render = RenderConfig {
            image_size: 100,
            ..Default::default()
        };
        let e = Preparer::new(Limits::default(), None, render)
            .err()
            .unwrap();
        assert!(matches!(e, Error::Config { .. }), "{e}");
    }
}
