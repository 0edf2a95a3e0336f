//! Helpers for the end-to-end tests of the fare server (in `tests/` of this package): start
//! a real tonic server on 127.0.0.1:0 over a chosen engine, connect clients, and build
//! observations for a layout. `tests/server/model.rs` runs the real engine (`fare serve`'s
//! `WamEngine` on the `tiny` preset, the FaRe controller, fare-progress); `tests/server/e2e.rs`
//! checks the server's plumbing on the test doubles of `fare_server::testing`, named as such.
//!
//! # Layout
//! - [`start`], [`start_tiny`]: a server on an ephemeral loopback port with a shutdown handle.
//! - [`GatedEngine`]: any engine whose warm-up waits for a signal (health before warm-up).
//! - [`Clients`]: the fare, health and reflection clients of one server.
//! - [`observation`], [`observation_for`] and friends: wire observations for an [`EngineInfo`].

use std::net::SocketAddr;
use std::sync::Arc;

use fare_proto::domain::Observation;
use fare_proto::v1;
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_server::activity::ActivitySink;
use fare_server::auth::ApiKeyAuth;
use fare_server::config::{Config, ServeArgs};
use fare_server::engine::{
    CacheStats, CandidateSummary, Engine, EngineInfo, ImaginedViews, NextObservation, NoiseKey,
    ProgressFactory, Revision, SessionSpec,
};
use fare_server::error::EngineError;
use fare_server::progress::ModelProgressFactory;
use fare_server::server::{self, RunningServer, ServerParts};
use fare_server::testing::{ScriptedControllerFactory, ScriptedEngine};
use fare_server::trace::TraceSink;
use fare_server::wam::WamEngine;
use tonic::transport::Channel;
use tonic_reflection::pb::v1 as reflection;

/// `config/tiny.toml`.
pub const TINY_TOML: &str = include_str!("../../config/tiny.toml");

/// `config/tiny.toml` over the embedded default, served on 127.0.0.1:0.
pub fn tiny_config() -> anyhow::Result<Config> {
    let mut c = Config::from_layers(Some(("tiny.toml", TINY_TOML)), &ServeArgs::default())?;
    c.server.bind = LOOPBACK_ANY.parse()?;
    c.server.shutdown_grace_s = 1;
    Ok(c)
}

/// A server running `fare serve`'s engine, controller and progress backends on the `tiny`
/// preset (`config/tiny.toml`, adjusted by `tweak`).
pub async fn start_tiny(
    trace: Option<Arc<dyn TraceSink>>,
    tweak: impl FnOnce(&mut Config),
) -> anyhow::Result<RunningServer<WamEngine>> {
    let mut config = tiny_config()?;
    tweak(&mut config);
    let engine = Arc::new(WamEngine::new(&config, None)?);
    start_with(engine, config, trace, None).await
}

/// Starts a server for `engine` with `config` (its own progress backends).
pub async fn start_with<E: Engine>(
    engine: Arc<E>,
    config: Config,
    trace: Option<Arc<dyn TraceSink>>,
    activity: Option<Arc<dyn ActivitySink>>,
) -> anyhow::Result<RunningServer<E>> {
    let progress = Arc::new(ModelProgressFactory::from_config(&config)?);
    let listener = tokio::net::TcpListener::bind(config.server.bind).await?;
    let parts = ServerParts {
        config,
        progress,
        controllers: None,
        auth: ApiKeyAuth::new(None),
        trace,
        activity,
    };
    Ok(server::start_on(engine, parts, listener).await?)
}

/// Any engine whose warm-up first waits until the sender returned by [`GatedEngine::new`]
/// sends (a dropped sender fails the warm-up without running it); everything else is the
/// inner engine's.
pub struct GatedEngine<E> {
    inner: E,
    gate: std::sync::Mutex<Option<std::sync::mpsc::Receiver<()>>>,
}

impl<E> std::fmt::Debug for GatedEngine<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GatedEngine").finish_non_exhaustive()
    }
}

impl<E: Engine> GatedEngine<E> {
    /// Wraps `inner`; its warm-up starts when the sender sends.
    pub fn new(inner: E) -> (Self, std::sync::mpsc::Sender<()>) {
        let (tx, rx) = std::sync::mpsc::channel();
        (
            Self {
                inner,
                gate: std::sync::Mutex::new(Some(rx)),
            },
            tx,
        )
    }
}

impl<E: Engine> Engine for GatedEngine<E> {
    type Session = E::Session;
    type Branch = E::Branch;
    type Candidate = E::Candidate;

    fn info(&self) -> &EngineInfo {
        self.inner.info()
    }
    fn warm_up(&self) -> Result<(), EngineError> {
        let gate = self
            .gate
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take();
        if let Some(rx) = gate {
            if rx.recv().is_err() {
                return Err(EngineError::Unavailable(
                    "the warm-up gate was dropped: not warming up".into(),
                ));
            }
        }
        self.inner.warm_up()
    }
    fn open_session(&self, spec: &SessionSpec) -> Result<Self::Session, EngineError> {
        self.inner.open_session(spec)
    }
    fn ingest(&self, s: &Self::Session, obs: &Observation) -> Result<Self::Branch, EngineError> {
        self.inner.ingest(s, obs)
    }
    fn generate(
        &self,
        b: &Self::Branch,
        plan: Revision,
        noise: NoiseKey,
    ) -> Result<Self::Candidate, EngineError> {
        self.inner.generate(b, plan, noise)
    }
    fn summary<'c>(&self, c: &'c Self::Candidate) -> &'c CandidateSummary {
        self.inner.summary(c)
    }
    fn imagined_views(&self, c: &Self::Candidate) -> Result<ImaginedViews, EngineError> {
        self.inner.imagined_views(c)
    }
    fn commit(
        &self,
        s: &mut Self::Session,
        b: Arc<Self::Branch>,
        c: Self::Candidate,
    ) -> Result<CacheStats, EngineError> {
        self.inner.commit(s, b, c)
    }
    fn cache_stats(&self, s: &Self::Session) -> CacheStats {
        self.inner.cache_stats(s)
    }
    fn next_observation(&self, s: &Self::Session) -> NextObservation {
        self.inner.next_observation(s)
    }
}

/// The loopback address with an ephemeral port.
pub const LOOPBACK_ANY: &str = "127.0.0.1:0";

/// Starts a server for the scripted test-double `engine` on 127.0.0.1:0, its sessions
/// deciding with the scripted controller, with the embedded default config (adjusted by
/// `tweak`).
pub async fn start(
    engine: Arc<ScriptedEngine>,
    progress: Arc<dyn ProgressFactory>,
    auth: ApiKeyAuth,
    trace: Option<Arc<dyn TraceSink>>,
    tweak: impl FnOnce(&mut Config),
) -> anyhow::Result<RunningServer<ScriptedEngine>> {
    let mut config = Config::embedded()?;
    config.server.bind = LOOPBACK_ANY.parse()?;
    config.server.shutdown_grace_s = 1;
    tweak(&mut config);
    let listener = tokio::net::TcpListener::bind(config.server.bind).await?;
    let parts = ServerParts {
        config,
        progress,
        controllers: Some(Arc::new(ScriptedControllerFactory)),
        auth,
        trace,
        activity: None,
    };
    Ok(server::start_on(engine, parts, listener).await?)
}

/// The scripted progress factory (test double) as the server takes it.
pub fn scripted_progress() -> Arc<dyn ProgressFactory> {
    Arc::new(fare_server::testing::ScriptedProgressFactory::default())
}

/// Starts a server over the scripted test-double engine (`small_info`) and scripted progress,
/// with `auth`, no trace and the embedded default config.
pub async fn start_scripted(auth: ApiKeyAuth) -> anyhow::Result<RunningServer<ScriptedEngine>> {
    use fare_server::testing::small_info;
    start(
        Arc::new(ScriptedEngine::new(small_info())),
        scripted_progress(),
        auth,
        None,
        |_| {},
    )
    .await
}

/// A scripted server ([`start_scripted`], no API key), warmed up, with its clients and the
/// engine's info: where most scripted end-to-end tests begin.
pub async fn ready_scripted() -> anyhow::Result<(RunningServer<ScriptedEngine>, Clients, EngineInfo)>
{
    let server = start_scripted(ApiKeyAuth::new(None)).await?;
    let c = connect(server.addr).await?;
    server.manager.wait_ready().await;
    let info = server.manager.engine().info().clone();
    Ok((server, c, info))
}

/// Clients of one server.
#[derive(Debug, Clone)]
pub struct Clients {
    /// fare.v1.
    pub fare: WorldActionServiceClient<Channel>,
    /// grpc.health.v1.
    pub health: tonic_health::pb::health_client::HealthClient<Channel>,
    /// Reflection v1.
    pub reflection:
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient<Channel>,
}

/// Connects all clients to `addr`.
pub async fn connect(addr: SocketAddr) -> anyhow::Result<Clients> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .connect()
        .await?;
    Ok(Clients {
        fare: WorldActionServiceClient::new(channel.clone())
            .max_decoding_message_size(usize::MAX)
            .max_encoding_message_size(usize::MAX),
        health: tonic_health::pb::health_client::HealthClient::new(channel.clone()),
        reflection: tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(
            channel,
        ),
    })
}

impl Clients {
    /// One reflection stream carrying `requests`; one answer per request, in order.
    pub async fn reflect(
        &mut self,
        requests: Vec<reflection::server_reflection_request::MessageRequest>,
    ) -> Vec<reflection::server_reflection_response::MessageResponse> {
        let n = requests.len();
        let reqs = requests
            .into_iter()
            .map(|m| reflection::ServerReflectionRequest {
                host: String::new(),
                message_request: Some(m),
            });
        let mut stream = self
            .reflection
            .server_reflection_info(tokio_stream::iter(reqs))
            .await
            .expect("ServerReflectionInfo")
            .into_inner();
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let r = stream.message().await.expect("a reflection answer");
            out.push(r.and_then(|r| r.message_response).expect("an answer"));
        }
        out
    }

    /// GetServerInfo, which must succeed.
    pub async fn server_info(&mut self) -> v1::ServerInfo {
        self.fare
            .get_server_info(v1::GetServerInfoRequest {})
            .await
            .expect("GetServerInfo")
            .into_inner()
    }

    /// The services reflection lists.
    pub async fn listed_services(&mut self) -> Vec<String> {
        use reflection::server_reflection_request::MessageRequest;
        use reflection::server_reflection_response::MessageResponse;
        match self
            .reflect(vec![MessageRequest::ListServices(String::new())])
            .await
            .remove(0)
        {
            MessageResponse::ListServicesResponse(list) => {
                list.service.into_iter().map(|s| s.name).collect()
            }
            other => panic!("expected a service list, got {other:?}"),
        }
    }

    /// GetSession for `id`, which must succeed.
    pub async fn session(&mut self, id: &str) -> v1::SessionInfo {
        self.fare
            .get_session(v1::GetSessionRequest {
                session_id: id.to_owned(),
            })
            .await
            .unwrap_or_else(|e| panic!("GetSession {id}: {e}"))
            .into_inner()
    }

    /// StreamSession over `requests` (sent as they are, then the stream closes), which must
    /// be accepted: the stream of responses.
    pub async fn stream(
        &mut self,
        requests: Vec<v1::StreamSessionRequest>,
    ) -> tonic::Streaming<v1::StepResponse> {
        self.fare
            .stream_session(tokio_stream::iter(requests))
            .await
            .unwrap_or_else(|e| panic!("StreamSession: {e}"))
            .into_inner()
    }

    /// CreateSession for `instruction` and `seed` (every other field at its default), which
    /// must succeed: the opened session's info.
    pub async fn open(&mut self, instruction: &str, seed: u64) -> v1::SessionInfo {
        self.open_with(create(instruction, seed)).await
    }

    /// CreateSession with `req`, which must succeed.
    pub async fn open_with(&mut self, req: v1::CreateSessionRequest) -> v1::SessionInfo {
        let instruction = req.instruction.clone();
        self.fare
            .create_session(req)
            .await
            .unwrap_or_else(|e| panic!("CreateSession {instruction:?}: {e}"))
            .into_inner()
    }
}

/// Uniform wire images, keyframes and observations (shared with the server's own tests).
pub use fare_server::testing::wire::{image, keyframe, observation};

/// A keyframe whose views have a horizontal gradient over `v` (so the VAE sees structure).
pub fn textured_keyframe(info: &EngineInfo, v: u8, t: f64) -> v1::Keyframe {
    v1::Keyframe {
        views: info
            .cameras
            .iter()
            .map(|c| {
                let mut data = Vec::with_capacity((c.height * c.width * 3) as usize);
                for _y in 0..c.height {
                    for x in 0..c.width {
                        let g = v.saturating_add((x * 32 / c.width.max(1)) as u8);
                        data.extend_from_slice(&[g, v, 255 - g]);
                    }
                }
                v1::Image {
                    width: c.width,
                    height: c.height,
                    encoding: v1::ImageEncoding::Rgb8 as i32,
                    data,
                }
            })
            .collect(),
        capture_time_s: t,
    }
}

/// The observation of chunk `k` with what the previous response asked for (`keyframes`,
/// `action_steps`; `k = 0` is the initial frame), views shaded `v`, executed actions all
/// `action`, client progress `p`.
pub fn observation_for(
    info: &EngineInfo,
    k: u64,
    next: (u32, u32),
    v: u8,
    p: Option<f32>,
) -> v1::Observation {
    let (keyframes, steps) = next;
    let channels = info.channels.len() as u32;
    v1::Observation {
        keyframes: (0..keyframes)
            .map(|i| textured_keyframe(info, v, k as f64 + f64::from(i) * 0.01))
            .collect(),
        executed_actions: (steps > 0).then(|| v1::ActionChunk {
            data: vec![0.02; (steps * channels) as usize],
            steps,
            channels,
        }),
        robot_state: None,
        client_progress: p,
        expected_chunk_index: Some(k),
    }
}

/// A CreateSession request.
pub fn create(instruction: &str, seed: u64) -> v1::CreateSessionRequest {
    v1::CreateSessionRequest {
        instruction: instruction.into(),
        seed,
        ..Default::default()
    }
}
