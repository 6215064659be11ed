//! `plan`: a gRPC client for one scene, plus the helpers `demo` shares.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;

use crate::api;
use crate::planner::vlm::format::fmt_num;
use crate::proto::planner_client::PlannerClient;
use crate::proto::{self, ModelInfo, PlanResponse, SceneRecord};
use crate::scene::render::{self, GT_COLOR, PRED_COLOR, RenderConfig};

#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// Server address.
    #[arg(long, env = "BEVVLM_ADDR", default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    #[command(flatten)]
    pub source: super::SceneSource,
    /// Also write the server's BEV-HD map with the plan (green) and ground truth (orange).
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Print the response as JSON.
    #[arg(long)]
    pub json: bool,
    /// Also return the waypoints in the GLOBAL frame.
    #[arg(long)]
    pub global: bool,
    /// Per-call deadline, seconds.
    #[arg(long, default_value_t = 30.0)]
    pub timeout_s: f64,
}

pub type Client = PlannerClient<tonic::transport::Channel>;

/// Connects with message limits large enough for full-size BEV tensors.
pub async fn connect(addr: &str) -> anyhow::Result<Client> {
    let ch = tonic::transport::Endpoint::from_shared(addr.to_string())
        .with_context(|| format!("bad address {addr}"))?
        .connect_timeout(Duration::from_secs(5))
        .initial_stream_window_size(crate::proto::STREAM_WINDOW)
        .initial_connection_window_size(crate::proto::CONNECTION_WINDOW)
        .connect()
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    Ok(PlannerClient::new(ch)
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20))
}

/// Plans `rec` on the server and, if `png` is given, writes the server's rendering of it with
/// the plan and the ground truth drawn on.
pub async fn plan_and_draw(
    client: &mut Client,
    info: &ModelInfo,
    rec: &SceneRecord,
    png: Option<&Path>,
) -> anyhow::Result<PlanResponse> {
    let req = rec.request.clone().context("scene record has no request")?;
    let resp = client.plan(req.clone()).await?.into_inner();
    if let Some(path) = png {
        let r = client.render(req).await?.into_inner();
        let mut img = image::load_from_memory_with_format(&r.png, image::ImageFormat::Png)
            .context("decoding the server's PNG")?
            .to_rgb8();
        let model_input = img.clone();
        let cfg = RenderConfig {
            image_size: info.image_size,
            extent: api::extent_from_proto(info.image_extent.as_ref(), "image_extent")?,
        };
        if let Ok(gt) = api::trajectory_from_proto(&rec.ground_truth, "ground_truth") {
            render::draw_trajectory(&mut img, &cfg, &gt, GT_COLOR);
        }
        let pred = api::trajectory_from_proto(&resp.waypoints, "waypoints")?;
        render::draw_trajectory(&mut img, &cfg, &pred, PRED_COLOR);
        let fallback = resp.fallback.then(|| resp.fallback_reason.clone());
        crate::scene::debug_view::write_record_view(
            &crate::scene::debug_view::debug_path(path),
            &model_input,
            cfg.extent,
            rec,
            Some(&pred),
            fallback,
            vec![format!("planner {}", info.model_id)],
        )?;
        img.save(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(resp)
}

fn fmt_xy(w: &[proto::Waypoint]) -> String {
    w.iter()
        .map(|p| format!("({},{})", fmt_num(p.x, 2), fmt_num(p.y, 2)))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Prints one plan (and the ground truth and final-point error when the record has one).
pub fn print_plan(rec: &SceneRecord, resp: &PlanResponse) {
    let t = resp.timings.unwrap_or_default();
    println!(
        "{:<28} {:<16} plan {}  [{:.1} ms{}]",
        rec.scene_id,
        rec.scenario,
        fmt_xy(&resp.waypoints),
        t.total_ms,
        if resp.fallback {
            format!(", fallback: {}", resp.fallback_reason)
        } else {
            String::new()
        }
    );
    if rec.ground_truth.len() == resp.waypoints.len() && !rec.ground_truth.is_empty() {
        let l2: Vec<f64> = rec
            .ground_truth
            .iter()
            .zip(&resp.waypoints)
            .map(|(g, p)| (g.x - p.x).hypot(g.y - p.y))
            .collect();
        println!(
            "{:<28} {:<16} gt   {}  [L2@3s {:.2} m]",
            "",
            "",
            fmt_xy(&rec.ground_truth),
            l2.last().unwrap_or(&0.0)
        );
    }
}

pub fn plan(args: PlanArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut rec = args.source.load()?;
        if let Some(r) = rec.request.as_mut() {
            r.return_global = args.global;
        }
        let mut client = connect(&args.addr).await?;
        let info = client
            .get_model_info(proto::GetModelInfoRequest {})
            .await?
            .into_inner();
        let fut = plan_and_draw(&mut client, &info, &rec, args.render.as_deref());
        let resp = tokio::time::timeout(Duration::from_secs_f64(args.timeout_s), fut)
            .await
            .context("deadline exceeded")??;
        if args.json {
            println!("{}", response_json(&resp));
        } else {
            print_plan(&rec, &resp);
            if let Some(p) = &args.render {
                println!("wrote {}", p.display());
            }
        }
        Ok(())
    })
}

/// A PlanResponse as JSON (the proto types carry no serde derive).
pub fn response_json(r: &PlanResponse) -> serde_json::Value {
    let wp = |w: &[proto::Waypoint]| {
        w.iter()
            .map(|p| serde_json::json!({"x": p.x, "y": p.y, "t": p.t}))
            .collect::<Vec<_>>()
    };
    let t = r.timings.unwrap_or_default();
    serde_json::json!({
        "request_id": r.request_id,
        "model_id": r.model_id,
        "waypoints": wp(&r.waypoints),
        "waypoints_global": wp(&r.waypoints_global),
        "generated_text": r.generated_text,
        "fallback": r.fallback,
        "fallback_reason": r.fallback_reason,
        "pca": r.pca.as_ref().map(|p| serde_json::json!({
            "explained_variance": p.explained_variance, "frozen_basis": p.frozen_basis})),
        "timings_ms": {
            "decode": t.decode_ms, "pca": t.pca_ms, "render": t.render_ms, "queue": t.queue_ms,
            "vision": t.vision_ms, "prefill": t.prefill_ms, "decode_tokens": t.decode_tokens_ms,
            "plan": t.plan_ms, "total": t.total_ms,
        },
    })
}
