//! An in-process fake of an OpenAI-compatible chat-completions server, bound to
//! 127.0.0.1:0, for the `openai` backend's tests and the overhead bench.
//!
//! It checks every chat request (model name, temperature, one user message, eight images in
//! order each after its expected label line, data URLs that decode as JPEG within the size
//! bound, the instruction inside `<Task>`) and records violations; a request with
//! violations gets HTTP 400. Answers come from a FIFO script, a selector closure, or a
//! default reply; bodies go with a Content-Length, or chunked without one. GET /v1/models
//! lists the configured model.

#![allow(dead_code)] // each test binary uses a different subset

use std::collections::VecDeque;
use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use base64::Engine as _;
use http_body_util::combinators::BoxBody;
use http_body_util::{BodyExt, Full};
use hyper::body::{Body, Bytes, Frame, Incoming, SizeHint};
use hyper::server::conn::http1;
use hyper::service::service_fn;
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpListener;
use tokio::sync::Notify;
use tokio::task::JoinHandle;

/// The labels of `config/grm_prompt.txt`, in GRM order, as a user of the default template
/// would expect them (written out independently of the crate).
pub const DEFAULT_LABELS: [&str; 8] = [
    "REFERENCE START, front camera, the task has just begun:",
    "REFERENCE END, front camera, the task is complete:",
    "BEFORE, front camera:",
    "BEFORE, left wrist camera:",
    "BEFORE, right wrist camera:",
    "AFTER, front camera:",
    "AFTER, left wrist camera:",
    "AFTER, right wrist camera:",
];

/// Index of the AFTER front image among the eight.
pub const AFTER_FRONT: usize = 5;
/// How long a [`Reply::Gate`] waits for its company before giving up with 503.
pub const GATE_TIMEOUT: Duration = Duration::from_secs(10);

/// What the fake answers to one chat request.
#[derive(Debug, Clone)]
pub enum Reply {
    /// HTTP 200 with a chat completion whose `choices[0].message.content` is this text.
    Answer(String),
    /// This status with this body.
    Status(u16, String),
    /// HTTP 429 with an optional Retry-After header value.
    RateLimited(Option<String>),
    /// HTTP 200 with this raw body (malformed JSON, empty choices…).
    Body(String),
    /// HTTP 200 with this raw body sent in chunks of at most this many bytes, without a
    /// Content-Length (chunked transfer encoding).
    Chunked(String, usize),
    /// HTTP 200 with a chunked body that never ends: chunks of this many spaces (JSON
    /// whitespace), for as long as the client reads.
    Endless(usize),
    /// HTTP 200 declaring this Content-Length, then never sending the body.
    DeclaredLength(u64),
    /// Never answer.
    Hang,
    /// Close the connection without answering.
    Drop,
    /// Wait until this many chat requests have been in flight at once, then reply; 503 after
    /// [`GATE_TIMEOUT`]. Proves concurrency without timing assumptions.
    Gate(usize, Box<Reply>),
}

impl Reply {
    /// A 200 answer.
    pub fn answer(s: &str) -> Self {
        Reply::Answer(s.to_owned())
    }
}

/// What the fake saw in one chat request.
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    /// The eight data URLs, in order.
    pub image_urls: Vec<String>,
    /// Decoded sizes of the eight images.
    pub image_sizes: Vec<(u32, u32)>,
    /// Mean RGB (0..255) of the decoded AFTER front image.
    pub after_front_mean: [f64; 3],
    /// Mean RGB of each decoded image.
    pub image_means: Vec<[f64; 3]>,
    /// The Authorization header, if any.
    pub authorization: Option<String>,
    /// Request body size in bytes.
    pub body_len: usize,
}

type Selector = Box<dyn Fn(&Recorded) -> Reply + Send + Sync>;

/// Settings of the fake.
pub struct FakeOptions {
    /// The model name every request must carry (also listed at /v1/models).
    pub model: String,
    /// The temperature every request must carry.
    pub temperature: f64,
    /// The label line expected before each image.
    pub labels: Vec<String>,
    /// The instruction expected inside `<Task>` (not checked when `None`).
    pub instruction: Option<String>,
    /// Check and decode requests (off for the bench, which measures the client alone).
    pub validate: bool,
    /// Largest accepted image width…
    pub max_width: u32,
    /// …and height.
    pub max_height: u32,
    /// Reply when the script is empty and no selector is set.
    pub default_reply: Reply,
}

impl FakeOptions {
    /// Defaults: the default template's labels, temperature 0, 320×240, validation on.
    pub fn new(model: &str) -> Self {
        FakeOptions {
            model: model.to_owned(),
            temperature: 0.0,
            labels: DEFAULT_LABELS.iter().map(|s| s.to_string()).collect(),
            instruction: None,
            validate: true,
            max_width: 320,
            max_height: 240,
            default_reply: Reply::answer("<score>+10%</score>"),
        }
    }
}

struct State {
    opts: FakeOptions,
    script: Mutex<VecDeque<Reply>>,
    selector: Mutex<Option<Arc<Selector>>>,
    requests: Mutex<Vec<Recorded>>,
    violations: Mutex<Vec<String>>,
    chat_requests: AtomicUsize,
    model_requests: AtomicUsize,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
    arrivals: Notify,
}

/// A running fake; stops accepting when dropped.
pub struct FakeOpenAi {
    addr: SocketAddr,
    state: Arc<State>,
    accept: JoinHandle<()>,
}

impl Drop for FakeOpenAi {
    fn drop(&mut self) {
        self.accept.abort();
    }
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;
type ResponseBody = BoxBody<Bytes, Infallible>;

/// A body without a known length (so hyper sends it chunked): `chunks`, then `endless`
/// repeated for ever when set.
struct Chunks {
    chunks: VecDeque<Bytes>,
    endless: Option<Bytes>,
}

impl Body for Chunks {
    type Data = Bytes;
    type Error = Infallible;

    fn poll_frame(
        self: Pin<&mut Self>,
        _cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Infallible>>> {
        let this = self.get_mut();
        let next = this.chunks.pop_front().or_else(|| this.endless.clone());
        Poll::Ready(next.map(|b| Ok(Frame::data(b))))
    }
}

/// A body that declares its length (the `u64`, sent as Content-Length) and never sends any
/// of it.
struct Stalled(u64);

impl Body for Stalled {
    type Data = Bytes;
    type Error = Infallible;

    fn poll_frame(
        self: Pin<&mut Self>,
        _cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Infallible>>> {
        Poll::Pending
    }

    fn size_hint(&self) -> SizeHint {
        SizeHint::with_exact(self.0)
    }
}

impl FakeOpenAi {
    /// Bind 127.0.0.1:0 and serve.
    pub async fn start(opts: FakeOptions) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind 127.0.0.1:0");
        let addr = listener.local_addr().expect("local addr");
        let state = Arc::new(State {
            opts,
            script: Mutex::new(VecDeque::new()),
            selector: Mutex::new(None),
            requests: Mutex::new(Vec::new()),
            violations: Mutex::new(Vec::new()),
            chat_requests: AtomicUsize::new(0),
            model_requests: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
            arrivals: Notify::new(),
        });
        let st = state.clone();
        let accept = tokio::spawn(async move {
            loop {
                let Ok((stream, _)) = listener.accept().await else {
                    continue;
                };
                let st = st.clone();
                tokio::spawn(async move {
                    let svc = service_fn(move |req| handle(st.clone(), req));
                    // Errors here are the scripted drops and clients going away.
                    let _ = http1::Builder::new()
                        .serve_connection(TokioIo::new(stream), svc)
                        .await;
                });
            }
        });
        FakeOpenAi {
            addr,
            state,
            accept,
        }
    }

    /// `http://127.0.0.1:PORT/v1`.
    pub fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    /// Queue replies, consumed in arrival order.
    pub fn push(&self, replies: impl IntoIterator<Item = Reply>) {
        self.state.script.lock().unwrap().extend(replies);
    }

    /// Choose each reply from the recorded request instead of the script.
    pub fn set_selector(&self, f: impl Fn(&Recorded) -> Reply + Send + Sync + 'static) {
        *self.state.selector.lock().unwrap() = Some(Arc::new(Box::new(f)));
    }

    /// Valid chat requests recorded so far.
    pub fn requests(&self) -> Vec<Recorded> {
        self.state.requests.lock().unwrap().clone()
    }

    /// Chat requests received (valid or not).
    pub fn chat_requests(&self) -> usize {
        self.state.chat_requests.load(Ordering::SeqCst)
    }

    /// GET /v1/models requests received.
    pub fn model_requests(&self) -> usize {
        self.state.model_requests.load(Ordering::SeqCst)
    }

    /// The most chat requests in flight at once.
    pub fn max_in_flight(&self) -> usize {
        self.state.max_in_flight.load(Ordering::SeqCst)
    }

    /// Everything the fake found wrong with requests.
    pub fn violations(&self) -> Vec<String> {
        self.state.violations.lock().unwrap().clone()
    }
}

fn with_body(status: StatusCode, body: ResponseBody) -> Response<ResponseBody> {
    let mut r = Response::new(body);
    *r.status_mut() = status;
    r.headers_mut()
        .insert("content-type", "application/json".parse().unwrap());
    r
}

fn full(status: StatusCode, body: impl Into<Bytes>) -> Response<ResponseBody> {
    with_body(status, Full::new(body.into()).boxed())
}

/// The JSON of a chat completion whose `choices[0].message.content` is `content`.
pub fn completion(content: &str) -> String {
    serde_json::json!({
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "model": "fake",
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": content},
            "finish_reason": "stop"
        }],
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}
    })
    .to_string()
}

struct InFlight(Arc<State>);

impl InFlight {
    fn enter(st: &Arc<State>) -> Self {
        let now = st.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
        st.max_in_flight.fetch_max(now, Ordering::SeqCst);
        st.arrivals.notify_waiters();
        InFlight(st.clone())
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

async fn handle(
    st: Arc<State>,
    req: Request<Incoming>,
) -> Result<Response<ResponseBody>, std::io::Error> {
    let path = req.uri().path().to_owned();
    match (req.method().clone(), path.as_str()) {
        (Method::GET, "/v1/models") => {
            st.model_requests.fetch_add(1, Ordering::SeqCst);
            let body = serde_json::json!({
                "object": "list",
                "data": [{"id": st.opts.model, "object": "model", "owned_by": "fake"}]
            });
            Ok(full(StatusCode::OK, body.to_string()))
        }
        (Method::POST, "/v1/chat/completions") => chat(st, req).await,
        _ => Ok(full(StatusCode::NOT_FOUND, "{\"error\":\"not found\"}")),
    }
}

async fn chat(
    st: Arc<State>,
    req: Request<Incoming>,
) -> Result<Response<ResponseBody>, std::io::Error> {
    st.chat_requests.fetch_add(1, Ordering::SeqCst);
    let _guard = InFlight::enter(&st);
    let authorization = req
        .headers()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let body = match req.into_body().collect().await {
        Ok(b) => b.to_bytes(),
        Err(e) => return Err(std::io::Error::other(e)),
    };
    let mut rec = Recorded {
        authorization,
        body_len: body.len(),
        ..Recorded::default()
    };
    if st.opts.validate {
        let problems = validate(&st.opts, &body, &mut rec);
        if !problems.is_empty() {
            let msg = problems.join("; ");
            st.violations.lock().unwrap().extend(problems);
            return Ok(full(
                StatusCode::BAD_REQUEST,
                serde_json::json!({ "error": msg }).to_string(),
            ));
        }
    }
    st.requests.lock().unwrap().push(rec.clone());
    let selector = st.selector.lock().unwrap().clone();
    let reply = match selector {
        Some(f) => f(&rec),
        None => st
            .script
            .lock()
            .unwrap()
            .pop_front()
            .unwrap_or_else(|| st.opts.default_reply.clone()),
    };
    respond(st.clone(), reply).await
}

fn respond(
    st: Arc<State>,
    reply: Reply,
) -> BoxFuture<Result<Response<ResponseBody>, std::io::Error>> {
    Box::pin(async move {
        match reply {
            Reply::Answer(text) => Ok(full(StatusCode::OK, completion(&text))),
            Reply::Status(code, body) => Ok(full(
                StatusCode::from_u16(code).expect("valid status"),
                body,
            )),
            Reply::RateLimited(retry_after) => {
                let mut r = full(
                    StatusCode::TOO_MANY_REQUESTS,
                    "{\"error\":\"rate limited\"}",
                );
                if let Some(v) = retry_after {
                    r.headers_mut().insert("retry-after", v.parse().unwrap());
                }
                Ok(r)
            }
            Reply::Body(b) => Ok(full(StatusCode::OK, b)),
            Reply::Chunked(b, size) => {
                let chunks = b
                    .as_bytes()
                    .chunks(size.max(1))
                    .map(Bytes::copy_from_slice)
                    .collect();
                let body = Chunks {
                    chunks,
                    endless: None,
                };
                Ok(with_body(StatusCode::OK, body.boxed()))
            }
            Reply::Endless(size) => {
                let body = Chunks {
                    chunks: VecDeque::new(),
                    endless: Some(Bytes::from(vec![b' '; size.max(1)])),
                };
                Ok(with_body(StatusCode::OK, body.boxed()))
            }
            Reply::DeclaredLength(n) => Ok(with_body(StatusCode::OK, Stalled(n).boxed())),
            Reply::Hang => {
                std::future::pending::<Infallible>().await;
                unreachable!()
            }
            Reply::Drop => Err(std::io::Error::new(
                std::io::ErrorKind::ConnectionAborted,
                "scripted drop",
            )),
            Reply::Gate(n, then) => {
                let wait = async {
                    loop {
                        let notified = st.arrivals.notified();
                        // The peak, not the current count: an early finisher must not
                        // strand the others.
                        if st.max_in_flight.load(Ordering::SeqCst) >= n {
                            return;
                        }
                        notified.await;
                    }
                };
                if tokio::time::timeout(GATE_TIMEOUT, wait).await.is_err() {
                    return Ok(full(StatusCode::SERVICE_UNAVAILABLE, "gate timeout"));
                }
                respond(st.clone(), *then).await
            }
        }
    })
}

fn mean_rgb(img: &image::RgbImage) -> [f64; 3] {
    let mut acc = [0f64; 3];
    for p in img.pixels() {
        for (a, &v) in acc.iter_mut().zip(&p.0) {
            *a += f64::from(v);
        }
    }
    let n = f64::from(img.width() * img.height()).max(1.0);
    acc.map(|a| a / n)
}

/// Check one request; fills `rec` with what it found.
fn validate(opts: &FakeOptions, body: &[u8], rec: &mut Recorded) -> Vec<String> {
    let mut problems = Vec::new();
    let v: serde_json::Value = match serde_json::from_slice(body) {
        Ok(v) => v,
        Err(e) => return vec![format!("body is not JSON: {e}")],
    };
    if v["model"] != serde_json::json!(opts.model) {
        problems.push(format!(
            "model: expected {:?}, got {}",
            opts.model, v["model"]
        ));
    }
    match v["temperature"].as_f64() {
        Some(t) if (t - opts.temperature).abs() < 1e-9 => {}
        _ => problems.push(format!(
            "temperature: expected {}, got {}",
            opts.temperature, v["temperature"]
        )),
    }
    if v["max_tokens"].as_u64().is_none_or(|m| m < 1) {
        problems.push(format!("max_tokens: got {}", v["max_tokens"]));
    }
    let Some(messages) = v["messages"].as_array() else {
        problems.push("messages: not an array".into());
        return problems;
    };
    if messages.len() != 1 || messages[0]["role"] != "user" {
        problems.push(format!(
            "messages: expected one user message, got {messages:?}"
        ));
        return problems;
    }
    let Some(content) = messages[0]["content"].as_array() else {
        problems.push("messages[0].content: not an array".into());
        return problems;
    };
    let mut last_text = String::new();
    let mut all_text = String::new();
    for part in content {
        match part["type"].as_str() {
            Some("text") => {
                last_text = part["text"].as_str().unwrap_or_default().to_owned();
                all_text.push_str(&last_text);
            }
            Some("image_url") => {
                let i = rec.image_urls.len();
                let url = part["image_url"]["url"].as_str().unwrap_or_default();
                match opts.labels.get(i) {
                    Some(label) if last_text.trim_end().ends_with(label.as_str()) => {}
                    Some(label) => problems.push(format!(
                        "image {i}: expected label {label:?} before it, text ends with {:?}",
                        last_text
                            .trim_end()
                            .chars()
                            .rev()
                            .take(60)
                            .collect::<String>()
                            .chars()
                            .rev()
                            .collect::<String>()
                    )),
                    None => problems.push(format!("image {i}: more images than labels")),
                }
                // Each label belongs to one image only.
                last_text.clear();
                match decode_jpeg_url(url) {
                    Ok(img) => {
                        let (w, h) = img.dimensions();
                        if w > opts.max_width || h > opts.max_height {
                            problems.push(format!(
                                "image {i}: {w}x{h} exceeds {}x{}",
                                opts.max_width, opts.max_height
                            ));
                        }
                        rec.image_sizes.push((w, h));
                        rec.image_means.push(mean_rgb(&img));
                        if i == AFTER_FRONT {
                            rec.after_front_mean = mean_rgb(&img);
                        }
                    }
                    Err(e) => problems.push(format!("image {i}: {e}")),
                }
                rec.image_urls.push(url.to_owned());
            }
            other => problems.push(format!("content part of unknown type {other:?}")),
        }
    }
    if rec.image_urls.len() != opts.labels.len() {
        problems.push(format!(
            "expected {} images, got {}",
            opts.labels.len(),
            rec.image_urls.len()
        ));
    }
    if let Some(instr) = &opts.instruction {
        if !all_text.contains(&format!("<Task>\n{instr}\n")) {
            problems.push(format!("instruction {instr:?} not inside <Task>"));
        }
    }
    problems
}

/// Decode a `data:image/jpeg;base64,` URL.
pub fn decode_jpeg_url(url: &str) -> Result<image::RgbImage, String> {
    let b64 = url
        .strip_prefix("data:image/jpeg;base64,")
        .ok_or_else(|| format!("not a JPEG data URL: {:?}", &url[..url.len().min(40)]))?;
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(b64)
        .map_err(|e| format!("bad base64: {e}"))?;
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map(|i| i.to_rgb8())
        .map_err(|e| format!("not a JPEG: {e}"))
}

/// A TCP endpoint that accepts connections and then neither reads nor answers: a hung
/// server (a wedged vLLM, a black-holing proxy). Stops accepting when dropped.
pub struct SilentEndpoint {
    addr: SocketAddr,
    accepted: Arc<AtomicUsize>,
    accept: JoinHandle<()>,
}

impl Drop for SilentEndpoint {
    fn drop(&mut self) {
        self.accept.abort();
    }
}

impl SilentEndpoint {
    /// Bind 127.0.0.1:0 and hold every accepted connection open, silent.
    pub async fn start() -> Self {
        let listener = TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind 127.0.0.1:0");
        let addr = listener.local_addr().expect("local addr");
        let accepted = Arc::new(AtomicUsize::new(0));
        let count = accepted.clone();
        let accept = tokio::spawn(async move {
            let mut held = Vec::new();
            loop {
                if let Ok((stream, _)) = listener.accept().await {
                    count.fetch_add(1, Ordering::SeqCst);
                    held.push(stream);
                }
            }
        });
        SilentEndpoint {
            addr,
            accepted,
            accept,
        }
    }

    /// `http://127.0.0.1:PORT/v1`.
    pub fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    /// Connections accepted so far.
    pub fn accepted(&self) -> usize {
        self.accepted.load(Ordering::SeqCst)
    }
}
