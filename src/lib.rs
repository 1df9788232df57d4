//! # lcdrive
//!
//! LCDrive — "Latent Chain-of-Thought World Modeling for End-to-End Autonomous Driving"
//! (CVPR 2026) — on candle. A driving VLA maps front-camera frames and ego history to a 6.4 s,
//! 10 Hz ego trajectory of 64 discrete motion tokens, optionally reasoning first in a *latent*
//! chain of thought: action-proposal blocks interleaved with latent-world-model (LWM) tokens.
//!
//! Module map (see `README.md` for the pipeline):
//! - [`config`]: typed TOML configs with `--set a.b=value` overrides.
//! - [`geometry`]: SE(2) poses, Δ-poses, oriented boxes, polygons.
//! - [`data`]: the [`data::Clip`] type, safetensors shards + manifest, importers.
//! - [`world`]: the embedded synthetic driving benchmark (simulator, scenarios, cameras).
//! - [`codebook`]: the 1024-code motion vocabulary (k-means, closed-loop encode, decode).
//! - [`lwm`]: the latent world model (agent encoder, compressor, action-conditioned targets).
//! - [`model`]: ViT, Qwen3-style decoder, KV cache, sampling, the VLA.
//! - [`train`]: Stage 0 / 1 / 2 training loops, optimiser, checkpoints.
//! - [`eval`]: metrics, evaluator, reasoning analysis, reports.
//! - [`text`]: the Text-CoT baseline (tokenizer, variable-length teacher forcing).
//! - [`viz`]: PNG pictures (camera views, BEV plots).
//! - [`viz`]: PNG pictures (camera views, BEV plots, Fig. 4 of an evaluated row).
//! - [`report`]: RESULTS.md from eval.json files (Tables 1–2, App. B–C, claims check, figures).
//! - [`reproduce`]: the main job (`lcdrive reproduce`), a resumable plan of `lcdrive` steps.

pub mod cli;
pub mod codebook;
pub mod config;
pub mod data;
pub mod eval;
pub mod fsutil;
pub mod geometry;
pub mod lwm;
pub mod model;
pub mod nn;
pub mod report;
pub mod reproduce;
pub mod rng;
pub mod run;
pub mod text;
pub mod train;
pub mod viz;
pub mod world;
