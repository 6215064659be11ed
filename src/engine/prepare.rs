//! The first step of every request: validate and decode it, compress the BEV tensor by PCA,
//! render the BEV-HD map. The server, `eval`, `export-sft`, `render` and `plan` all prepare
//! through [`Preparer`], so the image a model is trained on, evaluated on and served with is
//! the same image (tested byte for byte by `tests/export_sft.rs`).

use std::time::Instant;

use crate::api::{self, Limits};
use crate::error::Result;
use crate::proto;
use crate::scene::Scene;
use crate::scene::geometry::ImageFrame;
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

    /// The pixel grid of the rendered image.
    pub fn image_frame(&self) -> ImageFrame {
        ImageFrame::new(self.render.image_size, self.render.extent)
    }

    /// Validate + decode, PCA, render (CPU-bound).
    pub fn prepare(&self, req: &proto::PlanRequest) -> Result<Prepared> {
        let t = Instant::now();
        let scene = api::scene_from_request(req, &self.limits)?;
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
