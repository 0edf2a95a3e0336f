//! The tonic implementation of `fare.v1.WorldActionService`: thin handlers that validate,
//! call the session manager and convert. Errors go through `From<ServerError> for Status`.

use std::sync::Arc;

use fare_proto::convert::{fare_to_proto, session_from_proto};
use fare_proto::v1;
use fare_proto::v1::world_action_service_server::WorldActionService;
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::config::FareSettings;
use crate::engine::{Engine, EngineInfo};
use crate::error::ServerError;
use crate::manager::{Readiness, SessionManager};
use crate::session::SessionShared;

/// Responses buffered per stream before the session waits for the client to read.
const STREAM_BUFFER: usize = 4;

/// Static parts of ServerInfo that come from the config, not the engine.
#[derive(Debug, Clone)]
pub struct ServiceInfo {
    /// Progress description.
    pub progress: v1::ProgressInfo,
    /// Auth on.
    pub auth_required: bool,
    /// Idle timeout reported.
    pub session_idle_timeout_s: u64,
}

/// The service.
pub struct FareService<E: Engine> {
    manager: Arc<SessionManager<E>>,
    info: ServiceInfo,
}

impl<E: Engine> std::fmt::Debug for FareService<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FareService").finish_non_exhaustive()
    }
}

impl<E: Engine> FareService<E> {
    /// A service over `manager`.
    pub fn new(manager: Arc<SessionManager<E>>, info: ServiceInfo) -> Self {
        Self { manager, info }
    }
}

fn fare_config(s: &FareSettings) -> v1::FareConfig {
    v1::FareConfig {
        enabled: s.enabled,
        settings: Some(fare_to_proto(&s.as_overrides())),
    }
}

fn session_info(s: &SessionShared) -> v1::SessionInfo {
    let st = s.status();
    v1::SessionInfo {
        session_id: s.id().to_owned(),
        instruction: s.spec.instruction.clone(),
        seed: s.spec.seed,
        next_chunk_index: st.next_chunk_index,
        cache_chunks: st.cache.chunks,
        cache_bytes: st.cache.bytes,
        interventions: st.interventions,
        has_goal: s.spec.goal.is_some(),
        fare: Some(fare_config(&s.spec.fare)),
        idle_s: s.idle().as_secs_f64(),
        next_keyframes: st.next.keyframes as u32,
        next_action_steps: st.next.action_steps as u32,
    }
}

/// ServerInfo from the engine info and the static parts.
pub fn server_info(
    info: &EngineInfo,
    svc: &ServiceInfo,
    fare: &FareSettings,
    max_sessions: usize,
    ready: bool,
) -> v1::ServerInfo {
    let m = &info.model;
    v1::ServerInfo {
        version: env!("CARGO_PKG_VERSION").to_owned(),
        cameras: info
            .cameras
            .iter()
            .map(|c| v1::CameraInfo {
                name: c.name.clone(),
                height: c.height,
                width: c.width,
            })
            .collect(),
        action_layout: Some(v1::ActionLayout {
            channels: info
                .channels
                .iter()
                .map(|c| v1::ActionChannel {
                    name: c.name.clone(),
                    arm: c.arm.clone(),
                    kind: c.kind.clone(),
                })
                .collect(),
        }),
        chunk: Some(v1::ChunkLayout {
            frame_chunk_size: info.frame_chunk_size,
            action_per_frame: info.action_per_frame,
            actions_per_chunk: info.actions_per_chunk() as u32,
            keyframes_per_chunk: info.keyframes_per_chunk,
            keyframes_after_pinned_chunk: info.keyframes_after_pinned_chunk() as u32,
            pinned_action_steps: info.pinned_action_steps() as u32,
        }),
        model: Some(v1::ModelInfo {
            source: m.source.clone(),
            family: m.family.clone(),
            layers: m.layers,
            width: m.width,
            heads: m.heads,
            video_steps: m.video_steps,
            action_steps: m.action_steps,
            guidance: m.guidance,
            device: m.device.clone(),
            ready,
            attn_window: m.attn_window,
            text_len: m.text_len,
            kv_bytes_per_chunk: m.kv_bytes_per_chunk,
            temporal_compression: info.temporal_compression,
            latent_height: m.latent_height,
            latent_width: m.latent_width,
        }),
        progress: Some(svc.progress.clone()),
        fare: Some(fare_config(fare)),
        max_sessions: max_sessions as u32,
        session_idle_timeout_s: svc.session_idle_timeout_s,
        auth_required: svc.auth_required,
    }
}

fn require_id(id: &str, field: &str) -> Result<(), ServerError> {
    if id.is_empty() {
        Err(fare_proto::domain::FieldError::new(field, "must not be empty").into())
    } else {
        Ok(())
    }
}

#[tonic::async_trait]
impl<E: Engine> WorldActionService for FareService<E> {
    async fn get_server_info(
        &self,
        _request: Request<v1::GetServerInfoRequest>,
    ) -> Result<Response<v1::ServerInfo>, Status> {
        let m = &self.manager;
        Ok(Response::new(server_info(
            m.engine().info(),
            &self.info,
            &m.settings().fare,
            m.settings().max_sessions,
            m.readiness() == Readiness::Ready,
        )))
    }

    async fn create_session(
        &self,
        request: Request<v1::CreateSessionRequest>,
    ) -> Result<Response<v1::SessionInfo>, Status> {
        let req = request.into_inner();
        let cameras = self.manager.engine().info().cameras.clone();
        // Goal images may be JPEG/PNG: decode off the runtime.
        let parsed = tokio::task::spawn_blocking(move || session_from_proto(&req, &cameras))
            .await
            .map_err(|e| ServerError::Internal(format!("decode task failed: {e}")))?
            .map_err(ServerError::from)?;
        let shared = self.manager.create(parsed).await?;
        tracing::info!(session = %shared.id(), seed = shared.spec.seed, "session created");
        Ok(Response::new(session_info(&shared)))
    }

    type StreamSessionStream = ReceiverStream<Result<v1::StepResponse, Status>>;

    async fn stream_session(
        &self,
        request: Request<Streaming<v1::StreamSessionRequest>>,
    ) -> Result<Response<Self::StreamSessionStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(STREAM_BUFFER);
        let manager = self.manager.clone();
        tokio::spawn(async move {
            let mut bound: Option<String> = None;
            loop {
                let msg = match inbound.message().await {
                    Ok(Some(m)) => m,
                    Ok(None) => break,
                    Err(status) => {
                        tracing::debug!(%status, "stream read ended");
                        break;
                    }
                };
                let arrived = Instant::now();
                let result = async {
                    let id = match (&bound, msg.session_id.as_str()) {
                        (None, "") => {
                            return Err(ServerError::from(fare_proto::domain::FieldError::new(
                                "session_id",
                                "required on the first request of a stream",
                            )))
                        }
                        (None, id) => id.to_owned(),
                        (Some(b), "") => b.clone(),
                        (Some(b), id) if id == b => b.clone(),
                        (Some(b), id) => {
                            return Err(fare_proto::domain::FieldError::new(
                                "session_id",
                                format!("this stream is bound to session {b}, got {id}"),
                            )
                            .into())
                        }
                    };
                    bound = Some(id.clone());
                    let obs = msg.observation.ok_or_else(|| {
                        ServerError::from(fare_proto::domain::FieldError::new(
                            "observation",
                            "required",
                        ))
                    })?;
                    manager.step(&id, obs, arrived).await
                }
                .await;
                let failed = result.is_err();
                let item = result
                    .map(|o| v1::StepResponse::from(&o))
                    .map_err(Status::from);
                if tx.send(item).await.is_err() {
                    // The client left. The session stays; a new stream can resume it.
                    break;
                }
                if failed {
                    break;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn step(
        &self,
        request: Request<v1::StepRequest>,
    ) -> Result<Response<v1::StepResponse>, Status> {
        let arrived = Instant::now();
        let req = request.into_inner();
        require_id(&req.session_id, "session_id")?;
        let obs = req.observation.ok_or_else(|| {
            ServerError::from(fare_proto::domain::FieldError::new(
                "observation",
                "required",
            ))
        })?;
        let out = self.manager.step(&req.session_id, obs, arrived).await?;
        Ok(Response::new(v1::StepResponse::from(&out)))
    }

    async fn get_session(
        &self,
        request: Request<v1::GetSessionRequest>,
    ) -> Result<Response<v1::SessionInfo>, Status> {
        let req = request.into_inner();
        require_id(&req.session_id, "session_id")?;
        let shared = self.manager.get(&req.session_id)?;
        Ok(Response::new(session_info(&shared)))
    }

    async fn close_session(
        &self,
        request: Request<v1::CloseSessionRequest>,
    ) -> Result<Response<v1::CloseSessionResponse>, Status> {
        let req = request.into_inner();
        require_id(&req.session_id, "session_id")?;
        let shared = self.manager.close(&req.session_id, "client")?;
        tracing::info!(session = %shared.id(), "session closed");
        Ok(Response::new(v1::CloseSessionResponse {
            session: Some(session_info(&shared)),
        }))
    }
}
