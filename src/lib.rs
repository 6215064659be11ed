//! BEV-VLM trajectory planning service.
//!
//! A vehicle stack sends a BEV feature tensor, vectorized HD-map polylines and the ego pose
//! ([`proto::PlanRequest`]); the service compresses the tensor to RGB by PCA, renders the
//! ego-centric BEV-HD map ([`scene`]), and a planner ([`planner`]) returns six waypoints.
//!
//! Module map:
//! - [`proto`]: the gRPC API (generated).
//! - [`api`]: proto <-> domain conversion and validation (every `INVALID_ARGUMENT` comes from here).
//! - [`scene`]: the scene pipeline (tensor decode, PCA, ego frame, map render).
//! - [`synth`]: deterministic synthetic driving scenes and the on-disk dataset format.
//! - [`planner`]: the planner trait, the named baselines.
//! - [`engine`]: the transport-free core: prepare, admission, the batcher, the planner.
//! - [`batcher`]: the bounded queue and dynamic batcher in front of the planner.
//! - [`server`]: the transport: tonic service, health, reflection, tower layers, and the
//!   mapping of errors to gRPC status codes.
//! - [`metrics`]: Prometheus metrics and the `/metrics` endpoint.
//! - [`loadtest`]: the load generator behind `bevvlm loadtest` (closed / open loop, `/metrics` deltas).
//! - [`model`]: the Qwen2.5-VL network in candle (config, vision tower, M-RoPE decoder, layers).
//! - [`runtime`]: around the network: checkpoint loader, image processor, tokenizer, chat
//!   template, the generation loop, the `generate` subcommand.
//! - [`kernels`]: the hand-written SIMD / AMX CPU kernels (all their `unsafe`) behind safe
//!   functions: decode mat-vec and attention, AMX bf16 matmul, PCA projection.
//! - [`error`]: the domain error enum.
//! - [`rng`]: the deterministic PRNGs (SplitMix64, xoshiro256**) every part of the crate uses.
//! - [`logsafe`]: client strings escaped and capped on their way into a log line.

pub mod api;
pub mod batcher;
pub mod cli;
pub mod engine;
pub mod error;
pub mod eval;
pub mod kernels;
pub mod loadtest;
pub mod logsafe;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod proto;
pub mod rng;
pub mod runtime;
pub mod scene;
pub mod server;
pub mod synth;

pub use error::{Error, Result};
