//! Domain results -> wire messages: every response the service sends is built here.

use std::time::Instant;

use crate::engine::{PlanResult, Prepared, Preparer};
use crate::planner::PlannerInfo;
use crate::proto;
use crate::scene::render;

/// The small parts of a request its response needs (the tensor is not kept around).
#[derive(Debug, Clone, Default)]
pub struct RequestMeta {
    pub request_id: String,
    pub return_global: bool,
}

impl RequestMeta {
    pub fn of(req: &proto::PlanRequest) -> Self {
        RequestMeta {
            request_id: req.request_id.clone(),
            return_global: req.return_global,
        }
    }
}

fn pca_info(p: &Prepared) -> proto::PcaInfo {
    proto::PcaInfo {
        explained_variance: p.rendered.explained_variance.to_vec(),
        frozen_basis: p.rendered.frozen_pca,
    }
}

/// `Plan`'s answer; `received` is when the call arrived (for `total_ms`).
pub fn plan_response(
    req: &RequestMeta,
    model_id: &str,
    r: PlanResult,
    received: Instant,
) -> proto::PlanResponse {
    let PlanResult {
        prepared: p,
        output: out,
        plan_ms,
        queue_ms,
    } = r;
    let waypoints_global = match (&p.scene.pose, req.return_global) {
        (Some(pose), true) => super::trajectory_to_global(&out.trajectory, pose),
        _ => Vec::new(),
    };
    proto::PlanResponse {
        request_id: req.request_id.clone(),
        waypoints: super::trajectory_to_proto(&out.trajectory),
        waypoints_global,
        model_id: model_id.to_string(),
        generated_text: out.text.unwrap_or_default(),
        fallback: out.fallback.is_some(),
        fallback_reason: out.fallback.unwrap_or_default(),
        timings: Some(proto::StageTimings {
            decode_ms: p.decode_ms,
            pca_ms: p.rendered.pca_ms,
            render_ms: p.rendered.render_ms,
            queue_ms,
            vision_ms: out.timings.vision_ms,
            prefill_ms: out.timings.prefill_ms,
            decode_tokens_ms: out.timings.decode_ms,
            plan_ms,
            total_ms: received.elapsed().as_secs_f64() * 1e3,
        }),
        pca: Some(pca_info(&p)),
    }
}

/// `Render`'s answer: the BEV-HD map as PNG, exactly as the planner sees it.
pub fn render_response(
    request_id: &str,
    preparer: &Preparer,
    p: &Prepared,
    received: Instant,
) -> crate::Result<proto::RenderResponse> {
    let png = render::encode_png(&p.rendered.image)?;
    Ok(proto::RenderResponse {
        request_id: request_id.to_string(),
        png,
        width: p.rendered.image.width(),
        height: p.rendered.image.height(),
        metres_per_pixel: preparer.render_config().frame().metres_per_pixel(),
        pca: Some(pca_info(p)),
        timings: Some(proto::StageTimings {
            decode_ms: p.decode_ms,
            pca_ms: p.rendered.pca_ms,
            render_ms: p.rendered.render_ms,
            total_ms: received.elapsed().as_secs_f64() * 1e3,
            ..Default::default()
        }),
    })
}

/// `GetModelInfo`.
pub fn model_info(info: &PlannerInfo, preparer: &Preparer) -> proto::ModelInfo {
    let render = preparer.render_config();
    proto::ModelInfo {
        model_id: info.model_id.clone(),
        planner: info.kind.clone(),
        image_size: render.image_size,
        image_extent: Some(super::extent_to_proto(&render.extent)),
        expected_channels: preparer.basis().map_or(0, |b| b.channels() as u32),
        num_waypoints: crate::scene::NUM_WAYPOINTS as u32,
        waypoint_dt: crate::scene::WAYPOINT_DT,
        waypoint_format: info.waypoint_format.clone(),
        limits: Some(preparer.limits().to_proto()),
        frozen_pca: preparer.basis().is_some(),
    }
}
