//! The websocket front end: LingBot-VA's (openpi's) protocol beside gRPC, so its RoboTwin
//! evaluation client runs against fare unchanged (`websocket.bind`, `--ws-bind`; off by
//! default).
//!
//! A second front end over the same [`SessionManager`], actors and engine: each message
//! becomes the CreateSession / Step / CloseSession the gRPC service would make, through the
//! same validation ([`fare_proto::convert`]) and the same error type. One session per
//! connection; a closed connection closes its session at once.
//!
//! # Protocol (read from LingBot-VA's `websocket_policy_server.py`, `wan_va_server.py` and
//! `eval_polict_client_openpi.py`)
//! - Plain `ws://`, any path, one binary msgpack frame per message ([`codec`]: numpy arrays
//!   as bin-keyed maps), no compression, no pings required. `GET /healthz` on the same port
//!   answers `200 OK` once the model is warm, `503` before.
//! - Limits ([`WsSettings`], `[websocket]`): at most `max_connections` connections (one more
//!   gets `503` at once); a connection must send its request and finish the handshake within
//!   `handshake_timeout_s`, may stay silent between messages for `idle_timeout_s`, and must
//!   take each reply within `write_timeout_s`; a message decodes within twice its size plus
//!   a fixed overhead ([`codec::budget_for`]); a handshake with an `Origin` header (a web
//!   page) is refused unless the origin is in `allowed_origins`.
//! - On accept the server sends one map: its metadata (fare's server info).
//! - `{reset: true, prompt, [fare: {key: value}], [goal: OBS], [fare_enabled]}`: closes the
//!   connection's session, opens a new one (seed derived from the prompt and the episode's
//!   index on the connection: [`episode_seed`]) and answers its id and seed.
//! - `{obs: OBS, ...}` ("infer"): the first one after a reset runs chunk 0 from OBS; later ones
//!   return the chunk computed by the last `compute_kv_cache` (their OBS is a stale copy of the
//!   first frame, ignored as the reference ignores it). Answer: `{action: <f4 [C, F, A]>}`,
//!   channel-major. Chunk 0 has F = 2 with frame 0 the pinned frame as the model holds it (the
//!   client skips it); a chunk after a committed Prefix or Reset has F = 1 (its pinned frame
//!   is left out, so the unmodified client executes exactly the steps fare needs).
//! - `{obs: [OBS, ...], compute_kv_cache: true, state: <the action array it got>,
//!   [client_progress], [robot_state]}`: the keyframes captured while the chunk ran and the
//!   chunk echoed back; fare's optional extensions are the progress hop and the measured robot
//!   state in the action array's shape (see `Observation.robot_state` in the proto). fare
//!   runs the whole step here (cache construction, FaRe, the next chunk) and answers `{}`.
//! - Every answer carries `server_timing: {infer_ms, prev_total_ms}`; action answers also
//!   `fare` (the step's [`fare_proto::domain::StepDecision`], fare-controller's record
//!   inside) and `timing` (fare's breakdown). Errors: one text frame with
//!   the field-named message, then close 1011.

pub mod codec;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use fare_proto::domain::{FieldError, StepOutput};
use fare_proto::overrides::{self, OverrideValue};
use fare_proto::v1;
use futures_util::{SinkExt, StreamExt};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use crate::auth::ApiKeyAuth;
use crate::engine::Engine;
use crate::error::ServerError;
use crate::manager::{Readiness, SessionManager};

use codec::{NdArray, Value};

/// Settings of the websocket front end (`[websocket]`).
#[derive(Debug, Clone)]
pub struct WsSettings {
    /// Largest message (and frame) accepted, bytes.
    pub max_message_bytes: usize,
    /// What gives FaRe its progress signal on these connections (for the metadata and the
    /// session log): these clients send neither progress nor a goal image.
    pub progress_note: String,
    /// Seconds between keyframes, for the capture times fare's validation wants (the
    /// clients send none).
    pub keyframe_interval_s: f64,
    /// Connections open at once.
    pub max_connections: usize,
    /// Time for the request line and the whole handshake.
    pub handshake_timeout: Duration,
    /// Silence allowed between messages.
    pub idle_timeout: Duration,
    /// Time allowed to write one reply.
    pub write_timeout: Duration,
    /// Browser origins allowed (`"*"`: any); empty refuses every handshake with an `Origin`.
    pub allowed_origins: Vec<String>,
}

impl WsSettings {
    /// Whether a handshake with this `Origin` header may proceed (none: a robot client).
    pub fn origin_allowed(&self, origin: Option<&str>) -> bool {
        let Some(o) = origin else { return true };
        let o = o.trim().trim_end_matches('/');
        self.allowed_origins
            .iter()
            .any(|a| a == "*" || a.trim().trim_end_matches('/').eq_ignore_ascii_case(o))
    }
}

/// The seed of episode `index` on a connection: the first 8 bytes of
/// SHA-256(`prompt` NUL `index`), so the same client run twice gets the same actions.
pub fn episode_seed(prompt: &str, index: u64) -> u64 {
    let mut h = Sha256::new();
    h.update(prompt.as_bytes());
    h.update([0u8]);
    h.update(index.to_le_bytes());
    let d = h.finalize();
    u64::from_le_bytes(d[..8].try_into().expect("8 bytes"))
}

/// Resolves once `stopping` is true (or its sender is gone).
async fn stopped(stopping: &mut watch::Receiver<bool>) {
    let _ = stopping.wait_for(|s| *s).await;
}

/// Accepts connections until `stopping` turns true.
pub async fn serve<E: Engine>(
    listener: TcpListener,
    manager: Arc<SessionManager<E>>,
    auth: ApiKeyAuth,
    settings: WsSettings,
    metadata: Value,
    mut stopping: watch::Receiver<bool>,
) {
    let slots = Arc::new(tokio::sync::Semaphore::new(settings.max_connections));
    let shared = Arc::new((manager, auth, settings, metadata));
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            () = stopped(&mut stopping) => break,
        };
        match accepted {
            Ok((mut stream, peer)) => {
                let _ = stream.set_nodelay(true);
                let Ok(slot) = slots.clone().try_acquire_owned() else {
                    // Refused at once, without reading: a flood of idle connections costs
                    // one short write each, and the open ones keep their descriptors.
                    tracing::debug!(%peer, "websocket connection refused: websocket.max_connections reached");
                    tokio::spawn(async move {
                        let body = "too many connections (websocket.max_connections)\n";
                        let resp = format!(
                            "HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                            body.len()
                        );
                        let _ = tokio::time::timeout(REFUSAL_WRITE_TIMEOUT, async {
                            let _ = stream.write_all(resp.as_bytes()).await;
                            let _ = stream.shutdown().await;
                        })
                        .await;
                    });
                    continue;
                };
                let shared = shared.clone();
                let stopping = stopping.clone();
                tokio::spawn(async move {
                    let _slot = slot;
                    let (manager, auth, settings, metadata) = &*shared;
                    connection(stream, peer, manager, auth, settings, metadata, stopping).await;
                });
            }
            Err(e) => {
                tracing::warn!(error = %e, "websocket accept failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
}

/// How long the refusal of a connection over the cap may take to write.
const REFUSAL_WRITE_TIMEOUT: Duration = Duration::from_secs(1);

/// What the first bytes of a connection ask for.
enum Request0 {
    /// `GET /healthz`: answered here.
    Health,
    /// Anything else: the websocket handshake.
    Other,
    /// Nothing arrived in time, or the peer went away: close.
    Silent,
}

/// Answers `GET /healthz` if that is what the connection asks for; waits at most until
/// `deadline` for the request line's first bytes.
async fn health_check<E: Engine>(
    stream: &mut TcpStream,
    manager: &SessionManager<E>,
    deadline: tokio::time::Instant,
) -> Request0 {
    let mut buf = [0u8; 32];
    let n = loop {
        match tokio::time::timeout_at(deadline, stream.peek(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) | Err(_) => return Request0::Silent,
            Ok(Ok(n)) if n >= 13 => break n,
            Ok(Ok(_)) => {
                if tokio::time::Instant::now() >= deadline {
                    return Request0::Silent;
                }
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        }
    };
    let line = &buf[..n];
    if !(line.starts_with(b"GET /healthz ") || line.starts_with(b"GET /healthz?")) {
        return Request0::Other;
    }
    let (status, body) = match manager.readiness() {
        Readiness::Ready => ("200 OK", "OK\n"),
        Readiness::WarmingUp => ("503 Service Unavailable", "warming up\n"),
        Readiness::Failed(_) => ("503 Service Unavailable", "the model failed to warm up\n"),
    };
    let resp = format!(
        "HTTP/1.1 {status}\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout_at(deadline, async {
        let _ = stream.write_all(resp.as_bytes()).await;
        let _ = stream.shutdown().await;
    })
    .await;
    Request0::Health
}

async fn connection<E: Engine>(
    mut stream: TcpStream,
    peer: SocketAddr,
    manager: &Arc<SessionManager<E>>,
    auth: &ApiKeyAuth,
    settings: &WsSettings,
    metadata: &Value,
    mut stopping: watch::Receiver<bool>,
) {
    let deadline = tokio::time::Instant::now() + settings.handshake_timeout;
    match health_check(&mut stream, manager, deadline).await {
        Request0::Health => return,
        Request0::Silent => {
            tracing::debug!(%peer, "websocket connection closed: no request in time");
            return;
        }
        Request0::Other => {}
    }
    let config = WebSocketConfig::default()
        .max_message_size(Some(settings.max_message_bytes))
        .max_frame_size(Some(settings.max_message_bytes));
    #[allow(clippy::result_large_err)] // the callback's type is tungstenite's
    let check = |req: &Request, resp: Response| -> Result<Response, ErrorResponse> {
        let origin = req
            .headers()
            .get("origin")
            .map(|o| o.to_str().unwrap_or("?"));
        if !settings.origin_allowed(origin) {
            let mut r = ErrorResponse::new(Some(format!(
                "origin {:?} is not allowed (websocket.allowed_origins)\n",
                origin.unwrap_or_default()
            )));
            *r.status_mut() = tokio_tungstenite::tungstenite::http::StatusCode::FORBIDDEN;
            return Err(r);
        }
        let md = tonic::metadata::MetadataMap::from_headers(req.headers().clone());
        match auth.check(&md) {
            Ok(()) => Ok(resp),
            Err(e) => {
                let mut r = ErrorResponse::new(Some(e.to_string()));
                *r.status_mut() = tokio_tungstenite::tungstenite::http::StatusCode::UNAUTHORIZED;
                Err(r)
            }
        }
    };
    let handshake = tokio_tungstenite::accept_hdr_async_with_config(stream, check, Some(config));
    let ws = match tokio::time::timeout_at(deadline, handshake).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => {
            tracing::debug!(%peer, error = %e, "websocket handshake failed");
            return;
        }
        Err(_) => {
            tracing::debug!(%peer, "websocket handshake timed out (websocket.handshake_timeout_s)");
            return;
        }
    };
    tracing::info!(%peer, "websocket connection opened");
    let mut conn = Conn {
        manager: manager.clone(),
        settings: settings.clone(),
        ws,
        session: None,
        episodes: 0,
        chunk: None,
        pending: None,
        started: false,
        clock_s: 0.0,
        prev_total_ms: None,
        guidance_noted: false,
        oversized: false,
    };
    let result = conn.run(metadata, &mut stopping).await;
    if let Some(id) = conn.session.take() {
        let _ = manager.close(&id, "websocket connection closed");
    }
    match result {
        Ok(()) => tracing::info!(%peer, "websocket connection closed"),
        Err(e) => {
            tracing::warn!(%peer, error = %e, "websocket connection ended with an error");
            let msg = e.client_message();
            // (bounded: a client that does not read cannot hold the connection open)
            let _ = tokio::time::timeout(settings.write_timeout, async {
                let _ = conn.ws.send(Message::text(msg)).await;
                let _ = conn
                    .ws
                    .send(Message::Close(Some(CloseFrame {
                        code: CloseCode::Error,
                        reason: "fare: error (message in the previous frame)".into(),
                    })))
                    .await;
                let _ = conn.ws.flush().await;
            })
            .await;
            if conn.oversized {
                // The client is still sending the rest of its message: read and drop it
                // (bounded), so its send completes and it can read why it was refused.
                drain(
                    conn.ws.get_mut(),
                    settings.max_message_bytes.saturating_mul(2),
                )
                .await;
            }
        }
    }
}

/// Reads and drops at most `limit` bytes (or for [`DRAIN_TIMEOUT`]) until the peer stops.
async fn drain(stream: &mut TcpStream, limit: usize) {
    use tokio::io::AsyncReadExt;
    let deadline = tokio::time::Instant::now() + DRAIN_TIMEOUT;
    let mut buf = vec![0u8; 64 * 1024];
    let mut total = 0usize;
    while total < limit {
        match tokio::time::timeout_at(deadline, stream.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => total += n,
            _ => break,
        }
    }
}

/// How long an oversized message's rest is read and dropped.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// The chunk last sent on a connection, as the client will echo it.
#[derive(Debug, Clone, Copy)]
struct Sent {
    /// The reply's frame 0 was the pinned frame (chunk 0): drop it from the echoed state.
    padded: bool,
    /// The chunk index.
    chunk_index: u64,
}

struct Conn<E: Engine> {
    manager: Arc<SessionManager<E>>,
    settings: WsSettings,
    ws: WebSocketStream<TcpStream>,
    session: Option<String>,
    /// Episodes opened on this connection.
    episodes: u64,
    chunk: Option<Sent>,
    /// The step computed by the last compute_kv_cache, returned by the next infer.
    pending: Option<StepOutput>,
    /// Chunk 0 ran.
    started: bool,
    clock_s: f64,
    prev_total_ms: Option<f64>,
    guidance_noted: bool,
    /// The connection failed on a message over the size limit.
    oversized: bool,
}

/// A domain record (decision, timing) as a msgpack map, through its serde form.
fn to_msgpack<T: serde::Serialize>(v: &T) -> Value {
    codec::from_json(&serde_json::to_value(v).unwrap_or(serde_json::Value::Null))
}

impl<E: Engine> Conn<E> {
    /// An array in LingBot-VA's action shape `[C, F, A]` (channel x frame x step) under
    /// `key`, as time-major rows without the padded pinned frame: `(data, steps)`. `None`
    /// when the key is absent or nil.
    fn action_array(
        &self,
        key: &str,
        v: Option<&Value>,
        padded: bool,
    ) -> Result<Option<(Vec<f32>, usize)>, ServerError> {
        let arr = match v {
            None | Some(Value::Nil) => return Ok(None),
            Some(Value::Array(a)) => a,
            Some(o) => {
                return Err(bad(
                    key,
                    format!("must be an action array, got {}", o.kind()),
                ))
            }
        };
        let info = self.manager.engine().info();
        let c = info.channels.len();
        if arr.shape.len() != 3
            || arr.shape[0] != c
            || arr.shape[2] != info.action_per_frame as usize
        {
            return Err(bad(
                key,
                format!(
                    "must be [{c}, F, {}] (channel x frame x step), got {:?}",
                    info.action_per_frame, arr.shape
                ),
            ));
        }
        let (f, a) = (arr.shape[1], arr.shape[2]);
        let values = arr.to_f64();
        let skip = usize::from(padded);
        if f <= skip {
            return Err(bad(key, format!("has {f} frames: nothing executed")));
        }
        let mut rows = Vec::with_capacity((f - skip) * a * c);
        for t in skip * a..f * a {
            for ch in 0..c {
                rows.push(values[ch * f * a + t] as f32);
            }
        }
        Ok(Some((rows, (f - skip) * a)))
    }
}

fn bad(field: &str, msg: impl Into<String>) -> ServerError {
    ServerError::InvalidArgument(FieldError::new(field, msg))
}

impl<E: Engine> Conn<E> {
    async fn send(&mut self, v: &Value) -> Result<(), ServerError> {
        let send = self.ws.send(Message::binary(codec::encode(v)));
        match tokio::time::timeout(self.settings.write_timeout, send).await {
            Ok(r) => r.map_err(|e| ServerError::Unavailable(format!("websocket send failed: {e}"))),
            Err(_) => Err(ServerError::Unavailable(format!(
                "the client did not take the reply within {} s (websocket.write_timeout_s)",
                self.settings.write_timeout.as_secs()
            ))),
        }
    }

    async fn run(
        &mut self,
        metadata: &Value,
        stopping: &mut watch::Receiver<bool>,
    ) -> Result<(), ServerError> {
        self.send(metadata).await?;
        loop {
            let idle = self.settings.idle_timeout;
            let msg = tokio::select! {
                m = tokio::time::timeout(idle, self.ws.next()) => match m {
                    Ok(m) => m,
                    Err(_) => {
                        tracing::info!(
                            "websocket connection idle for {} s (websocket.idle_timeout_s): closing",
                            idle.as_secs()
                        );
                        let close = self.ws.close(Some(CloseFrame {
                            code: CloseCode::Away,
                            reason: "idle (websocket.idle_timeout_s)".into(),
                        }));
                        let _ = tokio::time::timeout(self.settings.write_timeout, close).await;
                        return Ok(());
                    }
                },
                () = stopped(stopping) => {
                    let close = self.ws.close(Some(CloseFrame {
                        code: CloseCode::Away,
                        reason: "fare is shutting down".into(),
                    }));
                    let _ = tokio::time::timeout(self.settings.write_timeout, close).await;
                    return Ok(());
                }
            };
            let start = Instant::now();
            let bytes = match msg {
                None => return Ok(()),
                Some(Err(e)) => {
                    use tokio_tungstenite::tungstenite::Error as WsError;
                    return match e {
                        WsError::ConnectionClosed | WsError::AlreadyClosed => Ok(()),
                        WsError::Capacity(c) => {
                            self.oversized = true;
                            Err(ServerError::ResourceExhausted(format!(
                                "message too large (websocket.max_message_bytes = {}): {c}",
                                self.settings.max_message_bytes
                            )))
                        }
                        WsError::Io(_) => Ok(()),
                        other => Err(bad(
                            "message",
                            format!("not a valid websocket frame: {other}"),
                        )),
                    };
                }
                Some(Ok(Message::Binary(b))) => b,
                Some(Ok(Message::Close(_))) => return Ok(()),
                Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
                Some(Ok(Message::Text(_))) => {
                    return Err(bad("message", "expected a binary msgpack frame, got text"))
                }
            };
            let req = codec::decode(&bytes).map_err(|e| bad("message", e.0))?;
            if !matches!(req, Value::Map(_)) {
                return Err(bad(
                    "message",
                    format!("expected a map, got {}", req.kind()),
                ));
            }
            let mut reply = self.handle(&req).await?;
            let infer_ms = start.elapsed().as_secs_f64() * 1e3;
            let mut timing = vec![("infer_ms".to_owned(), Value::Float(infer_ms))];
            if let Some(p) = self.prev_total_ms {
                timing.push(("prev_total_ms".to_owned(), Value::Float(p)));
            }
            if let Value::Map(m) = &mut reply {
                m.push(("server_timing".to_owned(), Value::Map(timing)));
            }
            self.send(&reply).await?;
            self.prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
        }
    }

    async fn handle(&mut self, req: &Value) -> Result<Value, ServerError> {
        if req.flag("reset") {
            return self.reset(req).await;
        }
        if req.flag("compute_kv_cache") {
            return self.compute_kv_cache(req).await;
        }
        self.infer(req).await
    }

    fn session(&self) -> Result<String, ServerError> {
        self.session.clone().ok_or_else(|| {
            ServerError::FailedPrecondition(
                "no episode on this connection: send {reset: true, prompt: ...} first".into(),
            )
        })
    }

    async fn reset(&mut self, req: &Value) -> Result<Value, ServerError> {
        if let Some(id) = self.session.take() {
            let _ = self.manager.close(&id, "websocket reset");
        }
        self.chunk = None;
        self.pending = None;
        self.started = false;
        self.clock_s = 0.0;
        let prompt = match req.get("prompt") {
            Some(Value::Str(s)) => s.clone(),
            Some(o) => return Err(bad("prompt", format!("must be a string, got {}", o.kind()))),
            None => return Err(bad("prompt", "required on reset")),
        };
        let index = self.episodes;
        let seed = episode_seed(prompt.trim(), index);
        let fare = match req.get("fare") {
            None | Some(Value::Nil) => None,
            Some(Value::Map(m)) => {
                let mut f = v1::FareSettings::default();
                for (k, v) in m {
                    let value = match v {
                        Value::Bool(b) => OverrideValue::Bool(*b),
                        Value::Str(s) => OverrideValue::Text(s.clone()),
                        Value::List(l) => OverrideValue::List(
                            l.iter()
                                .map(|x| match x {
                                    Value::Str(s) => Ok(s.clone()),
                                    o => Err(bad(
                                        &format!("fare.{k}"),
                                        format!("expected names, got {}", o.kind()),
                                    )),
                                })
                                .collect::<Result<_, _>>()?,
                        ),
                        other => match other.as_f64() {
                            Some(n) => OverrideValue::Number(n),
                            None => {
                                return Err(bad(
                                    &format!("fare.{k}"),
                                    format!("unsupported value: {}", other.kind()),
                                ))
                            }
                        },
                    };
                    overrides::set(&mut f, k, &value).map_err(|e| bad("fare", e))?;
                }
                Some(f)
            }
            Some(o) => return Err(bad("fare", format!("must be a map, got {}", o.kind()))),
        };
        let goal = match req.get("goal") {
            None | Some(Value::Nil) => None,
            Some(o) => Some(self.keyframe(o, "goal")?),
        };
        let fare_enabled = match req.get("fare_enabled") {
            None | Some(Value::Nil) => None,
            Some(Value::Bool(b)) => Some(*b),
            Some(o) => {
                return Err(bad(
                    "fare_enabled",
                    format!("must be a bool, got {}", o.kind()),
                ))
            }
        };
        let has_goal = goal.is_some();
        let create = v1::CreateSessionRequest {
            instruction: prompt.clone(),
            seed,
            goal,
            fare,
            fare_enabled,
        };
        let slot = self.manager.reserve()?;
        let cameras = self.manager.engine().info().cameras.clone();
        let mut parsed = fare_proto::convert::session_from_proto(&create, &cameras)?;
        // RoboTwin sends 240x320: the encoder resizes as LingBot-VA does.
        parsed.any_view_size = true;
        let shared = self.manager.create_in(slot, parsed).await?;
        let id = shared.id().to_owned();
        self.episodes += 1;
        tracing::info!(
            session = %id,
            seed,
            episode = index,
            fare = shared.spec.fare.enabled,
            progress = %self.settings.progress_note,
            goal = has_goal,
            "websocket episode opened"
        );
        self.session = Some(id.clone());
        Ok(Value::Map(vec![
            ("session_id".into(), Value::Str(id)),
            ("seed".into(), Value::Int(i128::from(seed))),
            ("episode".into(), Value::Int(i128::from(index))),
            ("fare_enabled".into(), Value::Bool(shared.spec.fare.enabled)),
            (
                "progress".into(),
                Value::Str(self.settings.progress_note.clone()),
            ),
        ]))
    }

    /// One OBS map as a wire keyframe (raw RGB8 views in the server's camera order).
    fn keyframe(&mut self, obs: &Value, field: &str) -> Result<v1::Keyframe, ServerError> {
        let Value::Map(_) = obs else {
            return Err(bad(
                field,
                format!("must be a map of camera images, got {}", obs.kind()),
            ));
        };
        let cameras = self.manager.engine().info().cameras.clone();
        let mut views = Vec::with_capacity(cameras.len());
        for c in &cameras {
            let key = format!("observation.images.{}", c.name);
            let path = format!("{field}.{key}");
            let arr = match obs.get(&key) {
                Some(Value::Array(a)) => a,
                Some(o) => {
                    return Err(bad(
                        &path,
                        format!("must be a uint8 array, got {}", o.kind()),
                    ))
                }
                None => return Err(bad(&path, "missing")),
            };
            if arr.dtype != codec::Dtype::U8 || arr.shape.len() != 3 || arr.shape[2] != 3 {
                return Err(bad(
                    &path,
                    format!(
                        "must be a uint8 (H, W, 3) RGB array, got {} {:?}",
                        arr.dtype.as_str(),
                        arr.shape
                    ),
                ));
            }
            let (h, w) = (arr.shape[0], arr.shape[1]);
            if h == 0 || w == 0 {
                return Err(bad(&path, format!("is {h}x{w}: empty")));
            }
            views.push(v1::Image {
                width: u32::try_from(w).map_err(|_| bad(&path, "too wide"))?,
                height: u32::try_from(h).map_err(|_| bad(&path, "too tall"))?,
                encoding: v1::ImageEncoding::Rgb8 as i32,
                data: arr.data.clone(),
            });
        }
        let t = self.clock_s;
        self.clock_s += self.settings.keyframe_interval_s;
        Ok(v1::Keyframe {
            views,
            capture_time_s: t,
        })
    }

    async fn infer(&mut self, req: &Value) -> Result<Value, ServerError> {
        let id = self.session()?;
        if !self.guidance_noted
            && (req.get("video_guidance_scale").is_some()
                || req.get("action_guidance_scale").is_some())
        {
            self.guidance_noted = true;
            tracing::info!(
                session = %id,
                "video/action_guidance_scale are ignored: fare uses model.run.guidance and action_guidance"
            );
        }
        let out = if let Some(out) = self.pending.take() {
            out
        } else if !self.started {
            let obs = req
                .get("obs")
                .ok_or_else(|| bad("obs", "required on the first infer"))?;
            let first = match obs {
                Value::List(l) => l.first().ok_or_else(|| bad("obs", "an empty list"))?,
                o => o,
            };
            let kf = self.keyframe(first, "obs")?;
            let observation = v1::Observation {
                keyframes: vec![kf],
                executed_actions: None,
                // LingBot-VA's protocol has no proprioception field ("state" is the echo
                // of the executed actions).
                robot_state: None,
                client_progress: None,
                expected_chunk_index: Some(0),
            };
            let out = self
                .manager
                .step(&id, observation, tokio::time::Instant::now())
                .await?;
            self.started = true;
            out
        } else {
            return Err(ServerError::FailedPrecondition(
                "infer: this chunk was already sent; send {compute_kv_cache: true, obs, state} with what was executed first".into(),
            ));
        };
        Ok(self.action_reply(&out))
    }

    fn action_reply(&mut self, out: &StepOutput) -> Value {
        let info = self.manager.engine().info();
        let (c, a) = (out.actions.channels, info.action_per_frame as usize);
        // Chunk 0: the pinned frame goes first, as LingBot-VA returns it (its client skips
        // frame 0 of the first chunk only). Later pinned chunks leave it out: F = 1.
        let padded = out.chunk_index == 0 && !out.pinned_actions.is_empty();
        let mut rows = Vec::with_capacity(out.pinned_actions.len() + out.actions.data.len());
        if padded {
            rows.extend_from_slice(&out.pinned_actions);
        }
        rows.extend_from_slice(&out.actions.data);
        let steps = rows.len() / c.max(1);
        let frames = steps / a.max(1);
        // [steps, C] -> [C, F, A].
        let mut cfa = vec![0f32; c * steps];
        for t in 0..steps {
            for ch in 0..c {
                cfa[ch * steps + t] = rows[t * c + ch];
            }
        }
        self.chunk = Some(Sent {
            padded,
            chunk_index: out.chunk_index,
        });
        Value::Map(vec![
            (
                "action".into(),
                Value::Array(NdArray::from_f32(vec![c, frames, a], &cfa)),
            ),
            (
                "chunk_index".into(),
                Value::Int(i128::from(out.chunk_index)),
            ),
            (
                "pinned_steps".into(),
                Value::Int(i128::from(out.pinned_steps)),
            ),
            ("fare".into(), to_msgpack(&out.decision)),
            ("timing".into(), to_msgpack(&out.timing)),
        ])
    }

    async fn compute_kv_cache(&mut self, req: &Value) -> Result<Value, ServerError> {
        let id = self.session()?;
        let sent = self.chunk.ok_or_else(|| {
            ServerError::FailedPrecondition(
                "compute_kv_cache before any chunk was sent: infer first".into(),
            )
        })?;
        if self.pending.is_some() {
            return Err(ServerError::FailedPrecondition(
                "compute_kv_cache twice: the next chunk is already computed, infer to get it"
                    .into(),
            ));
        }
        let obs = req
            .get("obs")
            .ok_or_else(|| bad("obs", "required with compute_kv_cache"))?;
        let list: Vec<&Value> = match obs {
            Value::List(l) => l.iter().collect(),
            o => vec![o],
        };
        let mut keyframes = Vec::with_capacity(list.len());
        for (i, o) in list.into_iter().enumerate() {
            keyframes.push(self.keyframe(o, &format!("obs[{i}]"))?);
        }
        let padded = sent.padded;
        let c = self.manager.engine().info().channels.len();
        let (executed, steps) = self
            .action_array("state", req.get("state"), padded)?
            .ok_or_else(|| {
                bad(
                    "state",
                    "required with compute_kv_cache (the action array, echoed)",
                )
            })?;
        let robot_state = self
            .action_array("robot_state", req.get("robot_state"), padded)?
            .map(|(data, steps)| v1::ActionChunk {
                data,
                steps: steps as u32,
                channels: c as u32,
            });
        let client_progress = match req.get("client_progress") {
            None | Some(Value::Nil) => None,
            Some(v) => Some(v.as_f64().ok_or_else(|| {
                bad(
                    "client_progress",
                    format!("must be a number, got {}", v.kind()),
                )
            })? as f32),
        };
        let observation = v1::Observation {
            keyframes,
            executed_actions: Some(v1::ActionChunk {
                data: executed,
                steps: steps as u32,
                channels: c as u32,
            }),
            robot_state,
            client_progress,
            expected_chunk_index: Some(sent.chunk_index + 1),
        };
        let out = self
            .manager
            .step(&id, observation, tokio::time::Instant::now())
            .await?;
        self.pending = Some(out);
        Ok(Value::Map(Vec::new()))
    }
}
