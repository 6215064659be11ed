//! The first step of every request: validate and decode it, compress the BEV tensor by PCA,
//! render the BEV-HD map. The server, `eval`, `export-sft`, `render` and `plan` all prepare
//! through [`Preparer`], so the image a model is trained on, evaluated on and served with is
//! the same image (tested byte for byte by `tests/export_sft.rs`).

use std::time::Instant;

use crate::api::{self, Limits};
use crate::error::{Error, Result};
use crate::proto;
use crate::scene::pca::{self, PcaBasis};
use crate::scene::render::{self, RenderConfig, Rendered};
use crate::scene::tensor::RawBev;
use crate::scene::{Bev, Scene};

/// A validated request with its rendered BEV-HD map.
pub struct Prepared {
    pub scene: Scene,
    pub rendered: Rendered,
    /// Validation and tensor decode, milliseconds. With a frozen basis the tensor is projected
    /// straight from the request bytes and never decoded: this is then validation only, and
    /// reading the tensor is part of `rendered.pca_ms`.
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
    ///
    /// With a frozen basis the tensor is validated without being read, then projected straight
    /// from the request's bytes ([`pca::project_raw`]: no decoded copy, the rows spread over the
    /// current rayon pool, i.e. the prepare pool in the server); the scene keeps the bytes
    /// ([`Bev::Raw`], a reference-counted slice of the request). The image is the one
    /// [`Preparer::render`] makes of the decoded scene.
    pub fn prepare(&self, req: &proto::PlanRequest) -> Result<Prepared> {
        let t = Instant::now();
        let Some(b) = &self.basis else {
            let scene = api::scene_from_request(req, &self.limits)?;
            let decode_ms = t.elapsed().as_secs_f64() * 1e3;
            let rendered = self.render(&scene)?;
            return Ok(Prepared {
                scene,
                rendered,
                decode_ms,
            });
        };
        let mut projected = None;
        let scene = api::scene_from_request_with(req, &self.limits, |bev| {
            let checked = api::bev_check(bev, &self.limits.tensor)?;
            api::check_bev_channels(checked.channels, b.channels())?;
            let t0 = Instant::now();
            let img = pca::project_raw(&checked, b)?;
            projected = Some((img, t0.elapsed()));
            Ok(Bev::Raw(RawBev::verified(bev.data.clone(), &checked)))
        })?;
        let Some((img, pca_time)) = projected else {
            return Err(Error::Internal("the tensor was not projected".into()));
        };
        let decode_ms = t.elapsed().saturating_sub(pca_time).as_secs_f64() * 1e3;
        let pca_ms = pca_time.as_secs_f64() * 1e3;
        let rendered =
            render::render_projected(&img, pca_ms, &scene.bev.frame(), &scene.map, &self.render)?;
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

    /// With a frozen basis the request's tensor is projected from its bytes, never decoded:
    /// the image is byte-identical to rendering the decoded scene, for every element type and
    /// layout the generator writes, and the scene keeps the bytes (which render the same again).
    #[test]
    fn frozen_prepare_renders_what_the_decoded_scene_renders() {
        use crate::scene::DType;
        use crate::synth::SynthLayout;
        let render = RenderConfig {
            image_size: 112,
            ..Default::default()
        };
        for layout in [SynthLayout::Bevfusion, SynthLayout::ForwardUp] {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let cfg = SynthConfig {
                    channels: 64,
                    grid: 48,
                    layout,
                    dtype,
                    ..Default::default()
                };
                let req = synth::generate(ScenarioKind::Straight, 5, &cfg)
                    .request
                    .unwrap();
                let decoded = api::scene_from_request(&req, &Limits::default()).unwrap();
                let (basis, _) = PcaBasis::fit([&*decoded.bev.grid()], 1024).unwrap();
                let p = Preparer::new(Limits::default(), Some(basis), render).unwrap();
                let prepared = p.prepare(&req).unwrap();
                assert!(
                    matches!(prepared.scene.bev, Bev::Raw(_)),
                    "{layout:?} {dtype:?}"
                );
                assert_eq!(*prepared.scene.bev.grid(), *decoded.bev.grid());
                let want = p.render(&decoded).unwrap();
                assert_eq!(prepared.rendered.image, want.image, "{layout:?} {dtype:?}");
                assert_eq!(
                    prepared.rendered.explained_variance,
                    want.explained_variance
                );
                let again = p.render(&prepared.scene).unwrap();
                assert_eq!(again.image, want.image);
                // The other fields are those of the decoding path.
                assert_eq!(prepared.scene.map, decoded.map);
                assert_eq!(prepared.scene.status, decoded.status);
            }
        }
    }

    #[test]
    fn frozen_prepare_refuses_a_non_finite_value_naming_bev_data() {
        let mut req = request(64);
        let grid = api::bev_from_proto(req.bev.as_ref().unwrap(), &Default::default()).unwrap();
        let (basis, _) = PcaBasis::fit([&grid], 1024).unwrap();
        let p = Preparer::new(Limits::default(), Some(basis), RenderConfig::default()).unwrap();
        let bev = req.bev.as_mut().unwrap();
        let mut data = bev.data.to_vec();
        data[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
        bev.data = data.into();
        let want = api::scene_from_request(&req, &Limits::default())
            .err()
            .unwrap();
        match p.prepare(&req) {
            Err(Error::InvalidArgument { field, reason }) => {
                assert_eq!(field, "bev.data");
                assert_eq!(Error::invalid(field, reason).to_string(), want.to_string());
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
