//! `bevvlm export-sft` (the real binary) against the real server on loopback: the exported
//! BEV-HD map PNGs must be byte-identical to what `Render` returns for the same scene with the
//! same model settings, the prompts must be the planner's prompts, and the targets must parse
//! back to the ground truth.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use bevvlm::api::{self, Limits};
use bevvlm::planner::baseline::LaneFollow;
use bevvlm::planner::vlm::config::VlmConfig;
use bevvlm::planner::vlm::format::{parse_waypoints, render_prompt};
use bevvlm::proto::planner_client::PlannerClient;
use bevvlm::proto::{AgentKind, SceneRecord};
use bevvlm::scene::Extent;
use bevvlm::scene::pca::PcaBasis;
use bevvlm::scene::render::RenderConfig;
use bevvlm::server::ServerConfig;
use bevvlm::synth::{self, SynthConfig};

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bevvlm-export-sft-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read_jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn export(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_bevvlm"))
        .arg("export-sft")
        .args(args)
        .output()
        .expect("bevvlm runs");
    assert!(
        out.status.success(),
        "export-sft failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// 100 x 100 cells at 0.5 m (+-25 m), so the scenes are small but complete.
fn synth_config() -> SynthConfig {
    SynthConfig {
        grid: 100,
        ..Default::default()
    }
}

#[tokio::test]
async fn exported_images_match_the_server_and_targets_parse_to_the_ground_truth() {
    let root = tmp_dir("main");
    let (data, model, out, out_synth) = (
        root.join("data"),
        root.join("model"),
        root.join("sft"),
        root.join("sft_synth"),
    );
    std::fs::create_dir_all(&model).unwrap();

    // Eight scenes (every scenario kind); one with its ground truth marked invalid.
    let cfg = synth_config();
    let mut records: Vec<SceneRecord> = synth::generate_split(8, 42, &cfg).collect();
    records[3].ground_truth_valid = false;
    let invalid = records.iter().filter(|r| !r.ground_truth_valid).count();
    synth::write_dataset(&data, &records, &cfg).unwrap();

    // A frozen basis fitted on them, and a model config that uses it.
    let grids: Vec<_> = records
        .iter()
        .map(|r| {
            api::bev_from_proto(
                r.request.as_ref().unwrap().bev.as_ref().unwrap(),
                &Limits::default().tensor,
            )
            .unwrap()
        })
        .collect();
    let (basis, _) = PcaBasis::fit(grids.iter(), 4096).unwrap();
    let basis_path = model.join("pca_basis.safetensors");
    basis.save(&basis_path).unwrap();
    let vlm = VlmConfig {
        image_size: 224,
        extent_m: 50.0,
        pca_basis: Some("pca_basis.safetensors".into()),
        ..Default::default()
    };
    vlm.save(&model).unwrap();
    let model_config = model.join("bevvlm.json");

    let stdout = export(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--model-config",
        model_config.to_str().unwrap(),
        "--jobs",
        "2",
    ]);
    assert!(
        stdout.contains(&format!(
            "exported {} scenes ({invalid} skipped",
            records.len() - invalid
        )),
        "{stdout}"
    );

    // The server with the same image settings and basis.
    let h = common::start_ready(
        ServerConfig {
            metrics_addr: None,
            render: RenderConfig {
                image_size: 224,
                extent: Extent::square(50.0),
            },
            pca_basis: Some(basis_path.clone()),
            limits: Limits::default(),
            ..common::loopback_config()
        },
        Arc::new(LaneFollow),
    )
    .await;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", h.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = PlannerClient::new(channel)
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(64 << 20);

    let lines = read_jsonl(&out.join("train.jsonl"));
    let metas = read_jsonl(&out.join("meta.jsonl"));
    assert_eq!(lines.len(), records.len() - invalid);
    assert_eq!(metas.len(), lines.len());
    for (line, meta) in lines.iter().zip(&metas) {
        let id = line["scene_id"].as_str().unwrap();
        assert_eq!(meta["scene_id"], line["scene_id"]);
        let rec = records.iter().find(|r| r.scene_id == id).unwrap();
        assert!(rec.ground_truth_valid, "{id}: invalid record exported");
        assert_eq!(line["scenario"], rec.scenario.as_str());

        // The image: byte-identical to the server's Render.
        let image = line["images"][0].as_str().unwrap();
        assert_eq!(image, format!("images/{id}.png"));
        let exported = std::fs::read(out.join(image)).unwrap();
        let req = rec.request.clone().unwrap();
        let served = client.render(req.clone()).await.unwrap().into_inner();
        assert_eq!((served.width, served.height), (224, 224));
        assert!(
            exported == served.png,
            "{id}: exported PNG differs from Render"
        );

        // The prompt: the planner's prompt after the image placeholder.
        let scene = api::scene_from_request(&req, &Limits::default()).unwrap();
        let msgs = line["messages"].as_array().unwrap();
        assert_eq!(msgs.len(), 2);
        assert_eq!(msgs[0]["role"], "user");
        assert_eq!(
            msgs[0]["content"].as_str().unwrap(),
            format!("<image>{}", render_prompt(&vlm.prompt_template, &scene))
        );

        // The target parses back to the ground truth (2 decimals: within 0.005 m).
        assert_eq!(msgs[1]["role"], "assistant");
        let parsed = parse_waypoints(msgs[1]["content"].as_str().unwrap()).unwrap();
        let gt = api::trajectory_from_proto(&rec.ground_truth, "ground_truth").unwrap();
        for (p, g) in parsed.iter().zip(&gt) {
            assert!(
                (p.x - g.x).abs() <= 0.005 + 1e-9 && (p.y - g.y).abs() <= 0.005 + 1e-9,
                "{id}: {p:?} vs {g:?}"
            );
            assert_eq!(p.t, g.t);
        }
        // meta.jsonl holds the unrounded values (serde_json's float parsing may be 1 ulp off).
        for (k, g) in gt.iter().enumerate() {
            let m = &meta["ground_truth"][k];
            assert!((m[0].as_f64().unwrap() - g.x).abs() < 1e-12);
            assert!((m[1].as_f64().unwrap() - g.y).abs() < 1e-12);
        }
        // ... and the other agents' future boxes, as the record has them.
        let agents = meta["agents"].as_array().unwrap();
        assert_eq!(agents.len(), rec.agents.len(), "{id}");
        for (a, r) in agents.iter().zip(&rec.agents) {
            let kind = match AgentKind::try_from(r.kind) {
                Ok(AgentKind::Vehicle) => "vehicle",
                Ok(AgentKind::Pedestrian) => "pedestrian",
                _ => "unspecified",
            };
            assert_eq!(a["kind"], kind);
            let boxes = a["boxes"].as_array().unwrap();
            assert_eq!(boxes.len(), r.boxes.len());
            for (b, rb) in boxes.iter().zip(&r.boxes) {
                let want = [rb.x, rb.y, rb.yaw, rb.length, rb.width];
                for (v, w) in b.as_array().unwrap().iter().zip(want) {
                    assert!(
                        (v.as_f64().unwrap() - w).abs() < 1e-12,
                        "{id}: {b} vs {rb:?}"
                    );
                }
            }
        }
    }
    assert!(
        metas
            .iter()
            .any(|m| !m["agents"].as_array().unwrap().is_empty()),
        "no exported scene has agents"
    );
    h.shutdown().await.unwrap();

    // LLaMA-Factory's registration.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset_info.json")).unwrap())
            .unwrap();
    assert_eq!(info["bevvlm_sft"]["file_name"], "train.jsonl");
    assert_eq!(info["bevvlm_sft"]["formatting"], "sharegpt");
    assert_eq!(info["bevvlm_sft"]["columns"]["images"], "images");

    // --synth-count generates the same scenes as `synth` (same seed, same grid): same export,
    // except for the record marked invalid above.
    export(&[
        "--synth-count",
        "8",
        "--seed",
        "42",
        "--grid",
        "100",
        "--out",
        out_synth.to_str().unwrap(),
        "--model-config",
        model.to_str().unwrap(),
    ]);
    let synth_lines = read_jsonl(&out_synth.join("train.jsonl"));
    assert_eq!(synth_lines.len(), records.len());
    for l in &lines {
        assert!(synth_lines.contains(l), "{} missing", l["scene_id"]);
        let image = l["images"][0].as_str().unwrap();
        assert!(
            std::fs::read(out.join(image)).unwrap()
                == std::fs::read(out_synth.join(image)).unwrap()
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
