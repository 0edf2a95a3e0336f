//! Assembling and running the gRPC server: the fare service (behind optional API-key auth),
//! `grpc.health.v1.Health` (NOT_SERVING until the engine is warm, then SERVING), server
//! reflection (v1, plus v1alpha for older clients), optional TLS (rustls, `[server.tls]`),
//! warm-up, idle-session reaping and graceful shutdown with a grace period.

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use fare_proto::v1::world_action_service_server::WorldActionServiceServer;
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch, Semaphore};
use tokio::task::JoinHandle;
use tonic::codegen::{http, Service};
use tonic::server::NamedService;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic::Status;
use tonic_health::ServingStatus;

use crate::activity::ActivitySink;
use crate::auth::{exposure_warnings, ApiKeyAuth};
use crate::config::{Config, ConfigError, TlsSection};
use crate::controller::FareControllerFactory;
use crate::engine::{ControllerFactory, Engine, ProgressFactory};
use crate::error::{oversize_to_resource_exhausted, ServerError};
use crate::manager::{ManagerSettings, Readiness, SessionManager};
use crate::pool::EnginePool;
use crate::service::{FareService, ServiceInfo};
use crate::trace::{JsonlTraceSink, TraceSink};
use crate::ws;
use fare_progress::BackendKind;

/// The health-check name of the whole server (the empty service name).
const OVERALL: &str = "";

/// Largest request header list the server takes (HTTP/2 SETTINGS_MAX_HEADER_LIST_SIZE,
/// hyper's default made explicit). See the README's grpc section for what a client
/// sending more gets.
pub const MAX_HEADER_LIST_BYTES: u32 = 16 * 1024;

/// A TLS handshake that takes longer than this drops its connection.
pub const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

fn tls_error(key: &str, message: String) -> ServerError {
    ServerError::Unavailable(
        ConfigError::Invalid {
            key: key.to_owned(),
            message,
        }
        .to_string(),
    )
}

/// Reads `[server.tls]`: None when TLS is off. Errors name the key and the file: a file
/// that cannot be read, a certificate file without a PEM certificate, a key file without a
/// PEM private key.
pub fn load_tls(t: &TlsSection) -> Result<Option<ServerTlsConfig>, ServerError> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};

    if !t.enabled() {
        return Ok(None);
    }
    let read = |key: &str, path: &Path| {
        if path.as_os_str().is_empty() {
            return Err(tls_error(key, "must be set when TLS is on".into()));
        }
        std::fs::read(path)
            .map_err(|e| tls_error(key, format!("cannot read {}: {e}", path.display())))
    };
    let cert = read("server.tls.cert", &t.cert)?;
    let key = read("server.tls.key", &t.key)?;
    let certs = CertificateDer::pem_slice_iter(&cert)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| {
            tls_error(
                "server.tls.cert",
                format!("{} is not a PEM certificate chain: {e}", t.cert.display()),
            )
        })?;
    if certs.is_empty() {
        return Err(tls_error(
            "server.tls.cert",
            format!("no PEM certificate in {}", t.cert.display()),
        ));
    }
    PrivateKeyDer::from_pem_slice(&key).map_err(|e| {
        tls_error(
            "server.tls.key",
            format!("no usable PEM private key in {}: {e}", t.key.display()),
        )
    })?;
    Ok(Some(
        ServerTlsConfig::new()
            .identity(Identity::from_pem(cert, key))
            .timeout(TLS_HANDSHAKE_TIMEOUT),
    ))
}

/// Wraps a gRPC service so that tonic's OUT_OF_RANGE for a request message over the
/// decoding limit reaches the client as RESOURCE_EXHAUSTED (the gRPC code for it), through
/// [`oversize_to_resource_exhausted`]. Every other response passes unchanged.
#[derive(Debug, Clone)]
pub struct OversizeIsResourceExhausted<S>(pub S);

impl<S, B, RB> Service<http::Request<B>> for OversizeIsResourceExhausted<S>
where
    S: Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    RB: Send + 'static,
{
    type Response = http::Response<RB>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let fut = self.0.call(req);
        Box::pin(async move {
            let mut res = fut.await?;
            let remapped = Status::from_header_map(res.headers())
                .as_ref()
                .and_then(oversize_to_resource_exhausted);
            if let Some(s) = remapped {
                let _ = s.add_header(res.headers_mut());
            }
            Ok(res)
        })
    }
}

impl<S: NamedService> NamedService for OversizeIsResourceExhausted<S> {
    const NAME: &'static str = S::NAME;
}

/// Everything a server needs besides its engine.
pub struct ServerParts {
    /// The configuration.
    pub config: Config,
    /// Progress estimators for sessions.
    pub progress: Arc<dyn ProgressFactory>,
    /// Controllers for sessions (None: FaRe on `[actions]` and `[cameras]`).
    pub controllers: Option<Arc<dyn ControllerFactory>>,
    /// API-key check.
    pub auth: ApiKeyAuth,
    /// Trace sink (None: from `config.trace`).
    pub trace: Option<Arc<dyn TraceSink>>,
    /// Where step stages are reported (progress displays); None: nowhere.
    pub activity: Option<Arc<dyn ActivitySink>>,
}

impl std::fmt::Debug for ServerParts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerParts")
            .field("auth", &self.auth)
            .finish_non_exhaustive()
    }
}

/// A running server.
pub struct RunningServer<E: Engine> {
    /// The address it listens on (the real port when bound to port 0).
    pub addr: SocketAddr,
    /// Its session manager (tests inspect sessions through it).
    pub manager: Arc<SessionManager<E>>,
    /// Where the websocket front end listens, when it is on.
    pub ws_addr: Option<SocketAddr>,
    shutdown: Option<oneshot::Sender<()>>,
    join: JoinHandle<Result<(), ServerError>>,
}

impl<E: Engine> std::fmt::Debug for RunningServer<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunningServer")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl<E: Engine> RunningServer<E> {
    /// Starts a graceful shutdown and waits for the server to stop.
    pub async fn shutdown(mut self) -> Result<(), ServerError> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        self.join
            .await
            .map_err(|e| ServerError::Internal(format!("server task failed: {e}")))?
    }

    /// Waits for the server to stop on its own (it only does on an I/O error).
    pub async fn wait(self) -> Result<(), ServerError> {
        self.join
            .await
            .map_err(|e| ServerError::Internal(format!("server task failed: {e}")))?
    }
}

fn progress_info(cfg: &Config) -> fare_proto::v1::ProgressInfo {
    let p = &cfg.progress;
    let uses_openai = p.executed == BackendKind::Openai || p.imagined == BackendKind::Openai;
    fare_proto::v1::ProgressInfo {
        executed: p.executed.as_str().to_owned(),
        imagined: p.imagined.as_str().to_owned(),
        // Withheld from clients (an upstream URL); the log at start-up names it.
        openai_base_url: String::new(),
        openai_model: if uses_openai {
            p.openai.model.clone()
        } else {
            String::new()
        },
    }
}

/// Capture-time spacing the websocket front end gives keyframes (its clients send none):
/// one keyframe per 4 action steps at 25 Hz. Only their order is checked.
pub const KEYFRAME_INTERVAL_S: f64 = 0.16;

/// What gives FaRe its progress signal on websocket connections, whose clients send neither
/// progress nor a goal image.
fn ws_progress_note(cfg: &Config) -> String {
    match cfg.progress.executed {
        BackendKind::Openai => format!(
            "p_t from an OpenAI-compatible progress endpoint (model {}): FaRe can trigger",
            cfg.progress.openai.model
        ),
        BackendKind::Goal => "p_t from the goal backend, which needs a goal image on reset \
            (LingBot-VA's clients send none): without one FaRe never triggers and fare serves \
            the base model"
            .into(),
        BackendKind::Client => "p_t from client_progress on compute_kv_cache (LingBot-VA's \
            clients send none): without it FaRe never triggers and fare serves the base model"
            .into(),
        BackendKind::None => "progress off: FaRe never triggers; fare serves the base model".into(),
    }
}

/// The websocket handshake's metadata: fare's server info as a plain map.
fn ws_metadata(
    cfg: &Config,
    info: &crate::engine::EngineInfo,
    s: &ws::WsSettings,
) -> serde_json::Value {
    serde_json::json!({
        "server": "fare",
        "version": env!("CARGO_PKG_VERSION"),
        "model": cfg.model.source_label(),
        "cameras": info.cameras.iter().map(|c| serde_json::json!({
            "name": c.name, "height": c.height, "width": c.width,
            "key": format!("observation.images.{}", c.name),
        })).collect::<Vec<_>>(),
        "action_channels": info.channels.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "action_frame": cfg.actions.frame,
        "frame_chunk_size": info.frame_chunk_size,
        "action_per_frame": info.action_per_frame,
        "keyframes_per_chunk": info.keyframes_per_chunk,
        "fare_enabled": cfg.fare.enabled,
        "progress": s.progress_note,
        "max_message_bytes": s.max_message_bytes,
        "one_session_per_connection": true,
    })
}

/// Binds `config.server.bind` and starts the server (see [`start_on`]).
pub async fn start<E: Engine>(
    engine: Arc<E>,
    parts: ServerParts,
) -> Result<RunningServer<E>, ServerError> {
    let bind = parts.config.server.bind;
    let listener = TcpListener::bind(bind)
        .await
        .map_err(|e| ServerError::Unavailable(format!("cannot listen on {bind}: {e}")))?;
    start_on(engine, parts, listener).await
}

/// Starts the server on `listener`: serves at once (health NOT_SERVING), warms the engine
/// up on a blocking thread, then flips health to SERVING.
pub async fn start_on<E: Engine>(
    engine: Arc<E>,
    parts: ServerParts,
    listener: TcpListener,
) -> Result<RunningServer<E>, ServerError> {
    let cfg = parts.config;
    let addr = listener
        .local_addr()
        .map_err(|e| ServerError::Internal(format!("listener has no address: {e}")))?;
    let tls = load_tls(&cfg.server.tls)?;
    for w in exposure_warnings(addr, parts.auth.enabled(), tls.is_some()) {
        tracing::warn!("{w}");
    }
    let trace = match parts.trace {
        Some(t) => Some(t),
        None => match cfg.trace.dir() {
            None => None,
            Some(dir) => Some(Arc::new(
                JsonlTraceSink::with_max_bytes(dir, cfg.trace.images, cfg.trace.max_bytes)
                    .map_err(|e| {
                        ServerError::Unavailable(format!(
                            "cannot create trace dir {}: {e}",
                            dir.display()
                        ))
                    })?,
            ) as Arc<dyn TraceSink>),
        },
    };
    let pool = Arc::new(EnginePool::new(
        cfg.server.engine_workers,
        cfg.server.engine_queue_depth,
    ));
    let manager = Arc::new(
        SessionManager::new(
            engine.clone(),
            pool,
            parts.progress,
            parts
                .controllers
                .unwrap_or_else(|| Arc::new(FareControllerFactory::from_config(&cfg))),
            trace,
            ManagerSettings::from_config(&cfg),
        )
        .with_activity(parts.activity),
    );
    let info = ServiceInfo {
        progress: progress_info(&cfg),
        auth_required: parts.auth.enabled(),
        session_idle_timeout_s: cfg.server.session_idle_timeout_s,
        decode_limit: Arc::new(Semaphore::new(cfg.server.decode.max_concurrent)),
        action_frame: cfg.actions.frame.clone(),
    };

    let (health, health_service) = tonic_health::server::health_reporter();
    for name in [OVERALL, fare_proto::SERVICE_NAME] {
        health
            .set_service_status(name, ServingStatus::NotServing)
            .await;
    }
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fare_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServerError::Internal(format!("reflection: {e}")))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fare_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .map_err(|e| ServerError::Internal(format!("reflection: {e}")))?;

    let max = cfg.server.max_message_bytes;
    let service = OversizeIsResourceExhausted(
        WorldActionServiceServer::new(FareService::new(manager.clone(), info))
            .max_decoding_message_size(max)
            .max_encoding_message_size(max),
    );
    let auth = parts.auth.clone();
    let service = InterceptedService::new(service, move |req| auth.intercept(req));

    // Warm-up off the runtime; health follows it.
    {
        let (engine, manager, health) = (engine.clone(), manager.clone(), health.clone());
        tokio::spawn(async move {
            // Once warm, the load's transient buffers are free: their pages go back to the OS.
            let r = tokio::task::spawn_blocking(move || {
                engine.warm_up().map(|()| crate::heap::release_freed_heap())
            })
            .await;
            match r {
                Ok(Ok(trimmed)) => {
                    if let Some(t) = trimmed {
                        tracing::info!(
                            rss_before_mb = t.before as f64 / 1e6,
                            rss_after_mb = t.after as f64 / 1e6,
                            "returned the heap the warm-up freed to the OS"
                        );
                    }
                    manager.set_readiness(Readiness::Ready);
                    for name in [OVERALL, fare_proto::SERVICE_NAME] {
                        health
                            .set_service_status(name, ServingStatus::Serving)
                            .await;
                    }
                    tracing::info!("engine warm: serving");
                }
                Ok(Err(e)) => {
                    tracing::error!(error = %e, "engine warm-up failed: health stays NOT_SERVING");
                    manager.set_readiness(Readiness::Failed(e.to_string()));
                }
                Err(e) => {
                    tracing::error!(error = %e, "engine warm-up panicked: health stays NOT_SERVING");
                    manager.set_readiness(Readiness::Failed(format!("warm-up panicked: {e}")));
                }
            }
        });
    }
    let reaper = manager.spawn_reaper();

    let (shutdown_tx, shutdown_rx) = oneshot::channel::<()>();
    let (stopping_tx, mut stopping_rx) = watch::channel(false);
    let ws_addr = match cfg
        .websocket
        .addr()
        .map_err(|e| ServerError::Unavailable(e.to_string()))?
    {
        None => None,
        Some(bind) => {
            let l = TcpListener::bind(bind).await.map_err(|e| {
                ServerError::Unavailable(format!("cannot listen on {bind} (websocket.bind): {e}"))
            })?;
            let at = l
                .local_addr()
                .map_err(|e| ServerError::Internal(format!("listener has no address: {e}")))?;
            for w in exposure_warnings(at, parts.auth.enabled(), false) {
                tracing::warn!("websocket.bind: {w}; the websocket is plain ws:// (no TLS)");
            }
            let w = &cfg.websocket;
            let settings = ws::WsSettings {
                max_message_bytes: w.max_message_bytes,
                progress_note: ws_progress_note(&cfg),
                keyframe_interval_s: KEYFRAME_INTERVAL_S,
                max_connections: w.max_connections,
                handshake_timeout: Duration::from_secs(w.handshake_timeout_s),
                idle_timeout: Duration::from_secs(w.idle_timeout_s),
                write_timeout: Duration::from_secs(w.write_timeout_s),
                allowed_origins: w.allowed_origins.clone(),
            };
            let metadata = ws::codec::from_json(&ws_metadata(&cfg, engine.info(), &settings));
            tokio::spawn(ws::serve(
                l,
                manager.clone(),
                parts.auth.clone(),
                settings,
                metadata,
                stopping_rx.clone(),
            ));
            tracing::info!(addr = %at, "websocket front end (LingBot-VA protocol) listening");
            Some(at)
        }
    };
    let grace = Duration::from_secs(cfg.server.shutdown_grace_s);
    let health_on_stop = health.clone();
    let signal = async move {
        let _ = shutdown_rx.await;
        for name in [OVERALL, fare_proto::SERVICE_NAME] {
            health_on_stop
                .set_service_status(name, ServingStatus::NotServing)
                .await;
        }
        let _ = stopping_tx.send(true);
        tracing::info!("shutting down: finishing in-flight calls");
    };
    let s = &cfg.server;
    let keepalive = (s.http2_keepalive_interval_s > 0)
        .then(|| Duration::from_secs(s.http2_keepalive_interval_s));
    let mut builder = tonic::transport::Server::builder()
        .http2_max_header_list_size(MAX_HEADER_LIST_BYTES)
        .max_concurrent_streams(s.max_concurrent_streams)
        .http2_keepalive_interval(keepalive)
        .http2_keepalive_timeout(Some(Duration::from_secs(s.http2_keepalive_timeout_s)));
    if let Some(tls) = tls {
        // rustls takes its crypto provider from its crate features: ring, the only one
        // this workspace links.
        builder = builder.tls_config(tls).map_err(|e| {
            tls_error(
                "server.tls",
                format!(
                    "the certificate {} and key {} do not make a usable identity: {e}",
                    cfg.server.tls.cert.display(),
                    cfg.server.tls.key.display()
                ),
            )
        })?;
    }
    let serve = builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(service)
        .serve_with_incoming_shutdown(
            crate::transport::incoming(
                listener,
                cfg.server.max_connections,
                Duration::from_secs(cfg.server.handshake_timeout_s),
            ),
            signal,
        );
    let manager_on_stop = manager.clone();
    let join = tokio::spawn(async move {
        tokio::pin!(serve);
        let grace_over = async {
            let _ = stopping_rx.wait_for(|s| *s).await;
            tokio::time::sleep(grace).await;
        };
        let result = tokio::select! {
            r = &mut serve => r.map_err(|e| ServerError::Unavailable(format!("server error: {e}"))),
            () = grace_over => {
                tracing::warn!("grace period over: dropping the remaining calls and streams");
                Ok(())
            }
        };
        if let Some(r) = reaper {
            r.abort();
        }
        // Close the sessions still open and flush their traces before the process exits.
        manager_on_stop
            .shutdown(grace.max(Duration::from_secs(1)))
            .await;
        result
    });
    tracing::info!(%addr, tls = cfg.server.tls.enabled(), "fare listening");
    let p = &cfg.progress;
    if p.executed == BackendKind::Openai || p.imagined == BackendKind::Openai {
        tracing::info!(
            url = %p.openai.base_url,
            model = %p.openai.model,
            executed = p.executed.as_str(),
            imagined = p.imagined.as_str(),
            "progress endpoint"
        );
    }
    Ok(RunningServer {
        addr,
        manager,
        ws_addr,
        shutdown: Some(shutdown_tx),
        join,
    })
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("SIGINT received"),
        () = term => tracing::info!("SIGTERM received"),
    }
}

/// Runs a server until `until` resolves, then shuts it down gracefully.
pub async fn run_until<E: Engine>(
    engine: Arc<E>,
    parts: ServerParts,
    until: impl Future<Output = ()>,
) -> Result<(), ServerError> {
    let server = start(engine, parts).await?;
    until.await;
    server.shutdown().await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clients_are_not_told_where_the_progress_endpoint_is() {
        let mut cfg = Config::embedded().unwrap();
        cfg.progress.executed = BackendKind::Openai;
        cfg.progress.openai.base_url = "http://10.1.2.3:8000/v1".into();
        cfg.progress.openai.model = "grm".into();
        let p = progress_info(&cfg);
        assert_eq!(
            (p.executed.as_str(), p.openai_model.as_str()),
            ("openai", "grm")
        );
        assert!(p.openai_base_url.is_empty());
        let note = ws_progress_note(&cfg);
        assert!(note.contains("grm") && !note.contains("10.1.2.3"), "{note}");
    }
}
