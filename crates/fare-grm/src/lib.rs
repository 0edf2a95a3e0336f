//! A small learned hop-progress model for the fare-sim pick-and-place bench, served over an
//! OpenAI-compatible chat-completions API.
//!
//! It plays the role Robo-Dopamine GRM plays for the paper: a learned progress model behind
//! an OpenAI-compatible endpoint. The endpoint has the shape of a vLLM deployment of GRM
//! (the same routes, request and answer), so fare's `openai` progress backend
//! (`fare_progress::OpenAiBackend`) talks to it unchanged: point its `base_url` at
//! `http://HOST:PORT/v1` and its `model` at the served id.
//!
//! # The model ([`model`])
//! A CNN on candle's CPU backend, in f32, that scores one observation with
//! Φ̂ ∈ (0, 1): a top branch over the reference start's and the current front view
//! stacked as 6 channels, a wrist branch whose one set of weights sees the left and the
//! right wrist view, and an MLP head with a sigmoid. [`GrmModel::hop`] scores BEFORE and
//! AFTER in one forward pass of batch 2 and turns the two into the hop's relative progress
//! with `fare_progress::goal::hop`, the formula fare integrates back to Φ. The folder
//! (`config.json`, `model.safetensors` in PyTorch's tensor names) is written by the
//! trainer; [`GrmConfig`] documents the config and [`GrmConfig::tensor_shapes`] the tensors.
//!
//! # The endpoint ([`server`])
//! `GET /v1/models`, `POST /v1/chat/completions` and `GET /health`. A chat request carries
//! fare's eight images in GRM order (reference start, reference end, BEFORE front / left
//! wrist / right wrist, AFTER front / left wrist / right wrist) as base64 JPEG or PNG data
//! URLs; the answer is `<score>±NN.NN%</score>`, 100 · hop with two decimals. The reference
//! end and the text (the task instruction too) are read but not used by the model: it was
//! trained on one task and scores the images alone. Errors are OpenAI-style JSON naming the
//! field at fault; nothing in a request can panic the server.
//!
//! ```no_run
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! use std::sync::Arc;
//! use fare_grm::{serve, GrmModel, ServeOptions};
//! let model = Arc::new(GrmModel::load("models/grm-sim".as_ref())?);
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:8000").await?;
//! serve(model, ServeOptions::default(), listener, std::future::pending()).await?;
//! # Ok(()) }
//! ```

pub mod error;
pub mod model;
pub mod server;

pub use error::GrmError;
pub use model::{GrmConfig, GrmModel, HopEstimate, PhiInput};
pub use server::{router, score_text, serve, ServeOptions};
