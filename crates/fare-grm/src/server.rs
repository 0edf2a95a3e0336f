//! The OpenAI-compatible endpoint, shaped like a vLLM deployment of GRM so that fare's
//! `openai` progress backend talks to it unchanged.
//!
//! - `GET /v1/models`: the one model, `{"object":"list","data":[{"id":…,"object":"model",…}]}`;
//!   `GET /v1/models/{id}` the model object.
//! - `POST /v1/chat/completions`: the images of the messages' content parts, in order, must
//!   be exactly eight, in GRM order: reference start, reference end, BEFORE front / left
//!   wrist / right wrist, AFTER front / left wrist / right wrist. The reference end is only
//!   checked to be a readable image (this model does not use it); the text parts, the task
//!   instruction among them, are read but not used either. The answer is
//!   `<score>±NN.NN%</score>` with NN.NN = 100 · hop.
//! - `GET /health`: `ok`.
//!
//! Errors are OpenAI-style JSON, `{"error":{"message":…,"type":…,"code":…}}`, whose message
//! names the field at fault: 400 for a malformed request, 404 for another model's name or
//! an unknown path, 405 for a wrong method, 413 for a body over `max_request_bytes`, 500
//! when inference fails. Images are base64 data URLs of JPEG or PNG (the content is
//! sniffed; remote URLs are never fetched), at most [`MAX_IMAGE_SIDE`] pixels a side, a
//! limit checked from the image header before any pixel is decoded. The `Authorization`
//! header is ignored.

use std::fmt::Display;
use std::future::Future;
use std::io::Cursor;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use axum::body::Body;
use axum::extract::{Path, Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use base64::engine::general_purpose::{GeneralPurpose, GeneralPurposeConfig};
use base64::engine::DecodePaddingMode;
use base64::Engine as _;
use http_body_util::BodyExt as _;
use image::{ImageFormat, ImageReader, Limits, RgbImage};
use serde_json::{json, Map, Value};
use tokio::net::TcpListener;
use tokio::sync::Semaphore;

use crate::model::{GrmModel, HopEstimate, VIEWS};

/// The default model id, listed at `/v1/models` and required in requests.
pub const DEFAULT_MODEL_ID: &str = "fare-grm-sim";
/// The default request body limit: 8 MiB.
pub const DEFAULT_MAX_REQUEST_BYTES: usize = 8 << 20;
/// The default number of inferences run at once.
pub const DEFAULT_MAX_CONCURRENCY: usize = 2;
/// Largest accepted image side, in pixels.
pub const MAX_IMAGE_SIDE: u32 = 4096;
/// Images per request: reference start, reference end, then BEFORE and AFTER views.
pub const EXPECTED_IMAGES: usize = 2 + 2 * VIEWS;

/// Request bodies read or held at once per inference slot: at most
/// `max_concurrency · BODIES_PER_INFERENCE · max_request_bytes` of request bodies are in
/// memory, whatever the number of connections; further requests wait, unread.
const BODIES_PER_INFERENCE: usize = 4;
/// Longest time a request body may take to arrive (a client that stalls mid-body gets 408).
pub const BODY_TIMEOUT: Duration = Duration::from_secs(30);

/// Most bytes of an over-limit body read and dropped before the 413 goes out, so that a
/// client still sending sees the answer rather than a reset connection.
const DRAIN_MAX_BYTES: u64 = 64 << 20;
/// Longest time spent draining an over-limit body.
const DRAIN_TIME: Duration = Duration::from_secs(5);
/// The decoder's allocation limit: one RGBA image of the largest accepted size, twice.
const MAX_DECODE_ALLOC: u64 = 2 * 4 * (MAX_IMAGE_SIDE as u64) * (MAX_IMAGE_SIDE as u64);
/// What the images are, in order, for error messages.
const IMAGE_ROLES: [&str; EXPECTED_IMAGES] = [
    "reference start",
    "reference end",
    "BEFORE front",
    "BEFORE left wrist",
    "BEFORE right wrist",
    "AFTER front",
    "AFTER left wrist",
    "AFTER right wrist",
];

/// Settings of [`serve`] / [`router`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServeOptions {
    /// The model id requests must name (default [`DEFAULT_MODEL_ID`]).
    pub model_id: String,
    /// Largest request body accepted; larger is HTTP 413 (default 8 MiB).
    pub max_request_bytes: usize,
    /// Inferences run at once, each on a blocking thread; more requests wait their turn
    /// (default 2; 0 is taken as 1).
    pub max_concurrency: usize,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            model_id: DEFAULT_MODEL_ID.to_owned(),
            max_request_bytes: DEFAULT_MAX_REQUEST_BYTES,
            max_concurrency: DEFAULT_MAX_CONCURRENCY,
        }
    }
}

struct AppState {
    model: Arc<GrmModel>,
    opts: ServeOptions,
    permits: Arc<Semaphore>,
    /// Bodies being read or held at once: what bounds the memory requests take.
    bodies: Arc<Semaphore>,
    next_id: AtomicU64,
}

/// The routes, for embedding in another server; [`serve`] serves them on a listener.
pub fn router(model: Arc<GrmModel>, opts: ServeOptions) -> Router {
    let state = Arc::new(AppState {
        permits: Arc::new(Semaphore::new(opts.max_concurrency.max(1))),
        bodies: Arc::new(Semaphore::new(
            opts.max_concurrency.max(1) * BODIES_PER_INFERENCE,
        )),
        model,
        opts,
        next_id: AtomicU64::new(1),
    });
    Router::new()
        .route("/v1/models", get(list_models))
        .route("/v1/models/{*id}", get(get_model))
        .route("/v1/chat/completions", post(chat))
        .route("/health", get(health))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
}

/// Serve [`router`] on `listener` (HTTP/1.1) until `shutdown` resolves, then finish the
/// requests in flight and return.
pub async fn serve<F>(
    model: Arc<GrmModel>,
    opts: ServeOptions,
    listener: TcpListener,
    shutdown: F,
) -> std::io::Result<()>
where
    F: Future<Output = ()> + Send + 'static,
{
    let addr = listener.local_addr()?;
    tracing::info!(%addr, model = %opts.model_id, source = %model.source().display(), "serving the hop-progress model");
    axum::serve(listener, router(model, opts))
        .with_graceful_shutdown(shutdown)
        .await
}

/// The answer text for a hop: `<score>±NN.NN%</score>`, 100 · `hop` with two decimals and
/// an explicit sign (`+0.00%` for anything that rounds to 0).
pub fn score_text(hop: f64) -> String {
    let pct = (hop * 10_000.0).round() / 100.0;
    let pct = if pct == 0.0 || !pct.is_finite() {
        0.0
    } else {
        pct
    };
    format!("<score>{pct:+.2}%</score>")
}

/// An OpenAI-style error answer.
#[derive(Debug)]
struct ApiError {
    status: StatusCode,
    message: String,
    kind: &'static str,
    code: Option<&'static str>,
}

impl ApiError {
    /// 400 for `field`.
    fn invalid(field: impl Display, detail: impl Display) -> Self {
        ApiError {
            status: StatusCode::BAD_REQUEST,
            message: format!("{field}: {detail}"),
            kind: "invalid_request_error",
            code: None,
        }
    }

    fn model_not_found(model: &str, served: &str) -> Self {
        ApiError {
            status: StatusCode::NOT_FOUND,
            message: format!(
                "model: the model `{model}` does not exist (this server serves `{served}`)"
            ),
            kind: "invalid_request_error",
            code: Some("model_not_found"),
        }
    }

    fn too_large(limit: usize, declared: Option<u64>) -> Self {
        let declared = declared.map_or(String::new(), |n| format!(" (Content-Length {n})"));
        ApiError {
            status: StatusCode::PAYLOAD_TOO_LARGE,
            message: format!("body: the request body exceeds the limit of {limit} bytes{declared}"),
            kind: "invalid_request_error",
            code: Some("request_too_large"),
        }
    }

    fn internal(detail: impl Display) -> Self {
        ApiError {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            message: detail.to_string(),
            kind: "server_error",
            code: None,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = json!({
            "error": {"message": self.message, "type": self.kind, "code": self.code}
        });
        json_response(self.status, &body)
    }
}

fn json_response(status: StatusCode, body: &Value) -> Response {
    let mut resp = Response::new(Body::from(body.to_string()));
    *resp.status_mut() = status;
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    resp
}

fn model_object(id: &str) -> Value {
    json!({"id": id, "object": "model", "created": 0, "owned_by": "fare"})
}

async fn list_models(State(st): State<Arc<AppState>>) -> Response {
    tracing::debug!("GET /v1/models");
    json_response(
        StatusCode::OK,
        &json!({"object": "list", "data": [model_object(&st.opts.model_id)]}),
    )
}

async fn get_model(State(st): State<Arc<AppState>>, Path(id): Path<String>) -> Response {
    tracing::debug!(%id, "GET /v1/models/{{id}}");
    if id == st.opts.model_id {
        json_response(StatusCode::OK, &model_object(&id))
    } else {
        ApiError::model_not_found(&id, &st.opts.model_id).into_response()
    }
}

async fn health() -> &'static str {
    tracing::debug!("GET /health");
    "ok"
}

async fn not_found(method: Method, uri: Uri) -> Response {
    tracing::debug!(%method, %uri, "no such route");
    ApiError {
        status: StatusCode::NOT_FOUND,
        message: format!("path: no route for {method} {}", uri.path()),
        kind: "invalid_request_error",
        code: None,
    }
    .into_response()
}

async fn method_not_allowed(method: Method, uri: Uri) -> Response {
    tracing::debug!(%method, %uri, "method not allowed");
    ApiError {
        status: StatusCode::METHOD_NOT_ALLOWED,
        message: format!("method: {method} is not allowed on {}", uri.path()),
        kind: "invalid_request_error",
        code: None,
    }
    .into_response()
}

/// What one chat request produced.
struct Answer {
    estimate: HopEstimate,
    task: Option<String>,
    decode_ms: f64,
    infer_ms: f64,
}

async fn chat(State(st): State<Arc<AppState>>, req: Request) -> Response {
    let started = Instant::now();
    match chat_inner(&st, req).await {
        Ok((answer, body)) => {
            tracing::debug!(
                phi_before = answer.estimate.phi_before,
                phi_after = answer.estimate.phi_after,
                hop = answer.estimate.hop,
                task = answer.task.as_deref().unwrap_or(""),
                decode_ms = answer.decode_ms,
                infer_ms = answer.infer_ms,
                total_ms = started.elapsed().as_secs_f64() * 1e3,
                "POST /v1/chat/completions: 200"
            );
            json_response(StatusCode::OK, &body)
        }
        Err(e) => {
            tracing::debug!(
                status = e.status.as_u16(),
                error = %e.message,
                total_ms = started.elapsed().as_secs_f64() * 1e3,
                "POST /v1/chat/completions: refused"
            );
            e.into_response()
        }
    }
}

async fn chat_inner(st: &Arc<AppState>, req: Request) -> Result<(Answer, Value), ApiError> {
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let _body_slot = st
        .bodies
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::internal("the request queue is closed"))?;
    let body = tokio::time::timeout(
        BODY_TIMEOUT,
        read_body(req.into_body(), declared, st.opts.max_request_bytes),
    )
    .await
    .map_err(|_| ApiError {
        status: StatusCode::REQUEST_TIMEOUT,
        message: format!(
            "body: the request body did not arrive within {} s",
            BODY_TIMEOUT.as_secs()
        ),
        kind: "invalid_request_error",
        code: None,
    })??;
    let permit = st
        .permits
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::internal("the inference queue is closed"))?;
    let state = st.clone();
    let answer = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        answer(&state, &body)
    })
    .await
    .map_err(|e| ApiError::internal(format!("the inference task failed: {e}")))??;
    let id = st.next_id.fetch_add(1, Ordering::Relaxed);
    let created = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let body = json!({
        "id": format!("chatcmpl-{id}"),
        "object": "chat.completion",
        "created": created,
        "model": st.opts.model_id,
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": score_text(answer.estimate.hop)},
            "finish_reason": "stop"
        }],
        "usage": {"prompt_tokens": 0, "completion_tokens": 1, "total_tokens": 1}
    });
    Ok((answer, body))
}

/// The body, at most `limit` bytes; a longer one (declared or sent) is drained, within
/// bounds, and refused with 413.
async fn read_body(
    mut body: Body,
    declared: Option<u64>,
    limit: usize,
) -> Result<Vec<u8>, ApiError> {
    if declared.is_some_and(|n| n > limit as u64) {
        drain(body).await;
        return Err(ApiError::too_large(limit, declared));
    }
    let mut buf = Vec::with_capacity(declared.map_or(0, |n| n as usize));
    while let Some(frame) = body.frame().await {
        let frame = frame
            .map_err(|e| ApiError::invalid("body", format!("cannot read the request body: {e}")))?;
        if let Ok(data) = frame.into_data() {
            if data.len() > limit - buf.len() {
                drain(body).await;
                return Err(ApiError::too_large(limit, declared));
            }
            buf.extend_from_slice(&data);
        }
    }
    Ok(buf)
}

/// Read and drop the rest of `body`, at most [`DRAIN_MAX_BYTES`] for [`DRAIN_TIME`].
async fn drain(mut body: Body) {
    let read = async {
        let mut n = 0u64;
        while let Some(Ok(frame)) = body.frame().await {
            if let Some(data) = frame.data_ref() {
                n += data.len() as u64;
                if n > DRAIN_MAX_BYTES {
                    break;
                }
            }
        }
    };
    let _ = tokio::time::timeout(DRAIN_TIME, read).await;
}

/// Parse, check and run one chat request (on a blocking thread).
fn answer(st: &AppState, body: &[u8]) -> Result<Answer, ApiError> {
    let v: Value = serde_json::from_slice(body)
        .map_err(|e| ApiError::invalid("body", format!("not valid JSON: {e}")))?;
    let obj = v
        .as_object()
        .ok_or_else(|| ApiError::invalid("body", "expected a JSON object"))?;
    match obj.get("model") {
        Some(Value::String(m)) if *m == st.opts.model_id => {}
        Some(Value::String(m)) => return Err(ApiError::model_not_found(m, &st.opts.model_id)),
        Some(_) => return Err(ApiError::invalid("model", "expected a string")),
        None => return Err(ApiError::invalid("model", "missing")),
    }
    check_options(obj)?;
    let request = collect(obj)?;
    let started = Instant::now();
    // Every image but the reference end, which is only checked: this model does not use it.
    let mut images = Vec::with_capacity(EXPECTED_IMAGES - 1);
    for (i, (field, url)) in request.images.iter().enumerate() {
        let img = decode_image(url, i == 1).map_err(|detail| {
            ApiError::invalid(field, format!("{detail} (the {} image)", IMAGE_ROLES[i]))
        })?;
        images.extend(img);
    }
    let decode_ms = started.elapsed().as_secs_f64() * 1e3;
    let [start, b0, b1, b2, a0, a1, a2]: [RgbImage; EXPECTED_IMAGES - 1] = images
        .try_into()
        .map_err(|_| ApiError::internal("an image was neither decoded nor refused"))?;
    let (before, after) = ([b0, b1, b2], [a0, a1, a2]);
    let started = Instant::now();
    let estimate = st
        .model
        .hop(&start, &before, &after)
        .map_err(ApiError::internal)?;
    Ok(Answer {
        estimate,
        task: request.task,
        decode_ms,
        infer_ms: started.elapsed().as_secs_f64() * 1e3,
    })
}

/// The sampling options fare sends, checked for type; their values do not matter (the
/// model is deterministic and answers one token).
fn check_options(obj: &Map<String, Value>) -> Result<(), ApiError> {
    match obj.get("stream") {
        None | Some(Value::Null) | Some(Value::Bool(false)) => {}
        Some(Value::Bool(true)) => {
            return Err(ApiError::invalid("stream", "streaming is not supported"))
        }
        Some(_) => return Err(ApiError::invalid("stream", "expected a boolean")),
    }
    for key in ["temperature", "top_p"] {
        match obj.get(key) {
            None | Some(Value::Null) | Some(Value::Number(_)) => {}
            Some(_) => return Err(ApiError::invalid(key, "expected a number")),
        }
    }
    for key in ["max_tokens", "max_completion_tokens"] {
        match obj.get(key) {
            None | Some(Value::Null) => {}
            Some(v) if v.as_u64().is_some_and(|n| n >= 1) => {}
            Some(_) => return Err(ApiError::invalid(key, "expected a positive integer")),
        }
    }
    match obj.get("n") {
        None | Some(Value::Null) => {}
        Some(v) if v.as_u64() == Some(1) => {}
        Some(_) => return Err(ApiError::invalid("n", "only n = 1 is supported")),
    }
    Ok(())
}

/// The image URLs (with their field paths) and the task of a request's messages.
struct Collected<'a> {
    images: Vec<(String, &'a str)>,
    task: Option<String>,
}

fn collect(obj: &Map<String, Value>) -> Result<Collected<'_>, ApiError> {
    let messages = match obj.get("messages") {
        Some(Value::Array(m)) if !m.is_empty() => m,
        Some(Value::Array(_)) => return Err(ApiError::invalid("messages", "empty")),
        Some(_) => return Err(ApiError::invalid("messages", "expected an array")),
        None => return Err(ApiError::invalid("messages", "missing")),
    };
    let mut out = Collected {
        images: Vec::new(),
        task: None,
    };
    for (i, m) in messages.iter().enumerate() {
        let at = format!("messages[{i}]");
        let m = m
            .as_object()
            .ok_or_else(|| ApiError::invalid(&at, "expected an object"))?;
        match m.get("role") {
            Some(Value::String(_)) => {}
            Some(_) => return Err(ApiError::invalid(format!("{at}.role"), "expected a string")),
            None => return Err(ApiError::invalid(format!("{at}.role"), "missing")),
        }
        let parts = match m.get("content") {
            None | Some(Value::Null) => continue,
            Some(Value::String(s)) => {
                see_text(s, &mut out);
                continue;
            }
            Some(Value::Array(parts)) => parts,
            Some(_) => {
                return Err(ApiError::invalid(
                    format!("{at}.content"),
                    "expected a string or an array of content parts",
                ))
            }
        };
        for (j, p) in parts.iter().enumerate() {
            let at = format!("{at}.content[{j}]");
            let p = p
                .as_object()
                .ok_or_else(|| ApiError::invalid(&at, "expected an object"))?;
            let kind = match p.get("type") {
                Some(Value::String(t)) => t.as_str(),
                Some(_) => {
                    return Err(ApiError::invalid(format!("{at}.type"), "expected a string"))
                }
                None => return Err(ApiError::invalid(format!("{at}.type"), "missing")),
            };
            match kind {
                "text" => match p.get("text") {
                    Some(Value::String(t)) => see_text(t, &mut out),
                    Some(_) => {
                        return Err(ApiError::invalid(format!("{at}.text"), "expected a string"))
                    }
                    None => return Err(ApiError::invalid(format!("{at}.text"), "missing")),
                },
                "image_url" => {
                    let url = match p.get("image_url") {
                        Some(Value::Object(o)) => match o.get("url") {
                            Some(Value::String(u)) => u.as_str(),
                            Some(_) => {
                                return Err(ApiError::invalid(
                                    format!("{at}.image_url.url"),
                                    "expected a string",
                                ))
                            }
                            None => {
                                return Err(ApiError::invalid(
                                    format!("{at}.image_url.url"),
                                    "missing",
                                ))
                            }
                        },
                        Some(Value::String(u)) => u.as_str(),
                        Some(_) => {
                            return Err(ApiError::invalid(
                                format!("{at}.image_url"),
                                "expected an object with a `url`",
                            ))
                        }
                        None => {
                            return Err(ApiError::invalid(format!("{at}.image_url"), "missing"))
                        }
                    };
                    let field = match p.get("image_url") {
                        Some(Value::Object(_)) => format!("{at}.image_url.url"),
                        _ => format!("{at}.image_url"),
                    };
                    out.images.push((field, url));
                }
                other => {
                    return Err(ApiError::invalid(
                        format!("{at}.type"),
                        format!("unsupported content part type {other:?} (text and image_url are)"),
                    ))
                }
            }
        }
    }
    if out.images.len() != EXPECTED_IMAGES {
        let field = if messages.len() == 1 {
            "messages[0].content"
        } else {
            "messages"
        };
        return Err(ApiError::invalid(
            field,
            format!(
                "expected {EXPECTED_IMAGES} images (reference start, reference end, then \
                 BEFORE and AFTER each front, left wrist, right wrist), found {}",
                out.images.len()
            ),
        ));
    }
    Ok(out)
}

/// Note the task of the first text that has one.
fn see_text(text: &str, out: &mut Collected<'_>) {
    if out.task.is_none() {
        out.task = task_of(text);
    }
}

/// The first non-empty line after `<Task>` in `text`.
fn task_of(text: &str) -> Option<String> {
    let (_, rest) = text.split_once("<Task>")?;
    rest.lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .map(str::to_owned)
}

/// base64 with or without padding.
const BASE64: GeneralPurpose = GeneralPurpose::new(
    &base64::alphabet::STANDARD,
    GeneralPurposeConfig::new().with_decode_padding_mode(DecodePaddingMode::Indifferent),
);

/// The bytes of a `data:image/jpeg;base64,…` or `data:image/png;base64,…` URL.
fn data_url_bytes(url: &str) -> Result<Vec<u8>, String> {
    let not_data = || {
        "not a base64 data URL (data:image/jpeg;base64,… or data:image/png;base64,…; \
         remote URLs are not fetched)"
            .to_owned()
    };
    let head = url.get(..5).ok_or_else(not_data)?;
    if !head.eq_ignore_ascii_case("data:") {
        return Err(not_data());
    }
    let (meta, payload) = url[5..].split_once(',').ok_or_else(not_data)?;
    let mut params = meta.split(';');
    let media = params.next().unwrap_or("").trim().to_ascii_lowercase();
    if !params.any(|p| p.trim().eq_ignore_ascii_case("base64")) {
        return Err(not_data());
    }
    if !matches!(media.as_str(), "image/jpeg" | "image/jpg" | "image/png") {
        return Err(format!(
            "unsupported media type {media:?} (image/jpeg or image/png)"
        ));
    }
    BASE64
        .decode(payload.trim())
        .map_err(|e| format!("bad base64: {e}"))
}

/// Decode an image data URL to RGB; with `header_only`, check it and return `None`. The
/// size limit is checked from the header before any pixel is decoded.
fn decode_image(url: &str, header_only: bool) -> Result<Option<RgbImage>, String> {
    let bytes = data_url_bytes(url)?;
    let format = ImageReader::new(Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read the image: {e}"))?
        .format();
    let format = match format {
        Some(f @ (ImageFormat::Jpeg | ImageFormat::Png)) => f,
        Some(f) => return Err(format!("a {f:?} image; only JPEG and PNG are accepted")),
        None => return Err("not a JPEG or PNG image".into()),
    };
    let name = if format == ImageFormat::Png {
        "PNG"
    } else {
        "JPEG"
    };
    let invalid = |e: image::ImageError| match e {
        image::ImageError::Limits(e) => format!(
            "the {name} image exceeds the decoder's limits ({MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE} \
             pixels, {MAX_DECODE_ALLOC} bytes): {e}"
        ),
        e => format!("not a valid {name} image: {e}"),
    };
    let (w, h) = ImageReader::with_format(Cursor::new(&bytes), format)
        .into_dimensions()
        .map_err(invalid)?;
    if w == 0 || h == 0 {
        return Err(format!("an empty {w}x{h} image"));
    }
    if w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
        return Err(format!(
            "a {w}x{h} image exceeds the limit of {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE}"
        ));
    }
    if header_only {
        return Ok(None);
    }
    let mut reader = ImageReader::with_format(Cursor::new(&bytes), format);
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_ALLOC);
    reader.limits(limits);
    let img = reader.decode().map_err(invalid)?;
    Ok(Some(img.to_rgb8()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_have_a_sign_and_two_decimals() {
        assert_eq!(score_text(0.0), "<score>+0.00%</score>");
        assert_eq!(score_text(-0.0), "<score>+0.00%</score>");
        assert_eq!(score_text(-0.000_01), "<score>+0.00%</score>");
        assert_eq!(score_text(0.123_44), "<score>+12.34%</score>");
        assert_eq!(score_text(0.123_46), "<score>+12.35%</score>");
        assert_eq!(score_text(-0.5), "<score>-50.00%</score>");
        assert_eq!(score_text(1.0), "<score>+100.00%</score>");
        assert_eq!(score_text(-1.0), "<score>-100.00%</score>");
        for hop in [0.0, 0.123_4, -0.987_6, 1.0, -0.000_1] {
            let p = fare_progress::openai::parse::parse_score(&score_text(hop)).unwrap();
            assert!((f64::from(p) - hop).abs() < 1e-6, "{hop} {p}");
        }
    }

    #[test]
    fn data_urls() {
        assert_eq!(
            data_url_bytes("data:image/png;base64,AAEC").unwrap(),
            [0, 1, 2]
        );
        assert_eq!(
            data_url_bytes("DATA:image/JPEG;base64,AAE").unwrap(),
            [0, 1]
        );
        assert!(data_url_bytes("https://x/y.png")
            .unwrap_err()
            .contains("not a base64 data URL"));
        assert!(data_url_bytes("data:image/png,AAEC")
            .unwrap_err()
            .contains("not a base64 data URL"));
        assert!(data_url_bytes("data:image/gif;base64,AAEC")
            .unwrap_err()
            .contains("unsupported media type \"image/gif\""));
        assert!(data_url_bytes("data:image/png;base64,@@@")
            .unwrap_err()
            .contains("bad base64"));
        assert!(data_url_bytes("dat").is_err());
        assert!(data_url_bytes("").is_err());
        assert!(data_url_bytes("daté:x").is_err());
    }

    #[test]
    fn tasks() {
        assert_eq!(
            task_of("judge\n<Task>\n  stack the bowls \nReference").as_deref(),
            Some("stack the bowls")
        );
        assert_eq!(task_of("no task here"), None);
    }
}
