//! The tonic implementation of `fare.v1.WorldActionService`: thin handlers that validate,
//! call the session manager and convert. Errors go through `From<ServerError> for Status`.

use std::sync::Arc;

use fare_proto::convert::{fare_to_proto, session_from_proto};
use fare_proto::v1;
use fare_proto::v1::world_action_service_server::WorldActionService;
use tokio::sync::{mpsc, Semaphore};
use tokio::time::Instant;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::config::FareSettings;
use crate::engine::{Engine, EngineInfo};
use crate::error::{oversize_to_resource_exhausted, short_id, ServerError};
use crate::manager::{Readiness, SessionManager};
use crate::session::SessionShared;

/// Responses buffered per stream before the session waits for the client to read.
const STREAM_BUFFER: usize = 4;

/// Longest id a request may carry, in bytes (session ids the server makes are 32 hex
/// characters). A longer one is INVALID_ARGUMENT naming the field.
pub const MAX_ID_BYTES: usize = 128;

/// Static parts of ServerInfo that come from the config, not the engine.
#[derive(Debug, Clone)]
pub struct ServiceInfo {
    /// Progress description.
    pub progress: v1::ProgressInfo,
    /// Auth on.
    pub auth_required: bool,
    /// Idle timeout reported.
    pub session_idle_timeout_s: u64,
    /// Permits for image decodes at once, server-wide (`server.decode.max_concurrent`).
    pub decode_limit: Arc<Semaphore>,
    /// The frame of the action channels (`actions.frame`).
    pub action_frame: String,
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
            frame: svc.action_frame.clone(),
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

/// An id field must be present and at most [`MAX_ID_BYTES`] long.
fn require_id(id: &str, field: &str) -> Result<(), ServerError> {
    if id.is_empty() {
        Err(fare_proto::domain::FieldError::new(field, "must not be empty").into())
    } else {
        check_id_len(id, field)
    }
}

/// An id field, when given, is at most [`MAX_ID_BYTES`] long.
fn check_id_len(id: &str, field: &str) -> Result<(), ServerError> {
    if id.len() > MAX_ID_BYTES {
        Err(fare_proto::domain::FieldError::new(
            field,
            format!("must be at most {MAX_ID_BYTES} bytes, got {}", id.len()),
        )
        .into())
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
        // Admission first: a request the server would refuse costs no decoding. The slot is
        // released if this call fails or is cancelled at any await below.
        let slot = self.manager.reserve()?;
        let cameras = self.manager.engine().info().cameras.clone();
        // Goal images may be JPEG/PNG: decode off the runtime, at most
        // `server.decode.max_concurrent` at once server-wide. The permit moves into the
        // blocking job, so a cancelled call keeps it until its decode has really stopped.
        let permit = if req.goal.is_some() {
            Some(
                self.info
                    .decode_limit
                    .clone()
                    .acquire_owned()
                    .await
                    .map_err(|_| ServerError::Internal("decode limit closed".into()))?,
            )
        } else {
            None
        };
        let parsed = tokio::task::spawn_blocking(move || {
            let parsed = session_from_proto(&req, &cameras);
            drop(permit);
            parsed
        })
        .await
        .map_err(|e| ServerError::Internal(format!("decode task failed: {e}")))?
        .map_err(ServerError::from)?;
        let shared = self.manager.create_in(slot, parsed).await?;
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
                        // A message over the limit is RESOURCE_EXHAUSTED, as on unary calls;
                        // other read errors (a reset stream) have nobody to tell.
                        if let Some(s) = oversize_to_resource_exhausted(&status) {
                            let _ = tx.send(Err(s)).await;
                        }
                        break;
                    }
                };
                let arrived = Instant::now();
                let result = async {
                    check_id_len(&msg.session_id, "session_id")?;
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
                                format!(
                                    "this stream is bound to session {}, got {}",
                                    short_id(b),
                                    short_id(id)
                                ),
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

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::testing::{small_info, ScriptedEngine};
    use tonic::Code;

    fn service(max_sessions: usize, decodes: usize) -> FareService<ScriptedEngine> {
        FareService::new(
            crate::tests::scripted_manager(max_sessions, None),
            ServiceInfo {
                progress: v1::ProgressInfo::default(),
                auth_required: false,
                session_idle_timeout_s: 0,
                decode_limit: Arc::new(Semaphore::new(decodes)),
                action_frame: "absolute".into(),
            },
        )
    }

    fn png_goal(garbage: bool) -> v1::Keyframe {
        v1::Keyframe {
            views: small_info()
                .cameras
                .iter()
                .map(|c| {
                    let img = image::RgbImage::from_pixel(c.width, c.height, image::Rgb([9, 8, 7]));
                    let mut data = Vec::new();
                    if garbage {
                        data.extend_from_slice(b"\x89PNG\r\n\x1a\nnot really a png");
                    } else {
                        img.write_to(
                            &mut std::io::Cursor::new(&mut data),
                            image::ImageFormat::Png,
                        )
                        .unwrap();
                    }
                    v1::Image {
                        width: c.width,
                        height: c.height,
                        encoding: v1::ImageEncoding::Png as i32,
                        data,
                    }
                })
                .collect(),
            capture_time_s: 0.0,
        }
    }

    fn create(seed: u64, goal: Option<v1::Keyframe>) -> Request<v1::CreateSessionRequest> {
        Request::new(v1::CreateSessionRequest {
            instruction: "lift the cup".into(),
            seed,
            goal,
            ..Default::default()
        })
    }

    #[tokio::test]
    async fn admission_comes_before_any_decoding() {
        let svc = service(1, 2);
        // With a free slot, a goal that cannot be decoded is INVALID_ARGUMENT and frees it.
        let e = svc
            .create_session(create(1, Some(png_goal(true))))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().starts_with("goal"), "{e:?}");
        assert_eq!(svc.manager.opening(), 0);
        svc.create_session(create(2, Some(png_goal(false))))
            .await
            .unwrap();
        // Full: the same request is refused before its images are looked at.
        let e = svc
            .create_session(create(3, Some(png_goal(true))))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("server.max_sessions"), "{e:?}");
        assert_eq!(svc.manager.len(), 1);
    }

    #[tokio::test]
    async fn goal_decodes_wait_for_a_permit_and_cancelling_frees_everything() {
        let svc = Arc::new(service(4, 1));
        // Take the only decode permit: a create with a goal waits (its slot reserved) ...
        let taken = svc.info.decode_limit.clone().acquire_owned().await.unwrap();
        let s2 = svc.clone();
        let mut waiting =
            tokio::spawn(async move { s2.create_session(create(1, Some(png_goal(false)))).await });
        let r = tokio::time::timeout(Duration::from_millis(300), &mut waiting).await;
        assert!(r.is_err(), "the create should wait for the decode permit");
        assert_eq!(svc.manager.opening(), 1);
        // ... while one without images does not wait at all.
        svc.create_session(create(2, None)).await.unwrap();
        drop(taken);
        waiting.await.unwrap().unwrap();
        assert_eq!(svc.manager.len(), 2);
        assert_eq!(svc.info.decode_limit.available_permits(), 1);

        // Cancelled while waiting for the permit: the slot and the permit come back.
        let taken = svc.info.decode_limit.clone().acquire_owned().await.unwrap();
        let s2 = svc.clone();
        let waiting =
            tokio::spawn(async move { s2.create_session(create(3, Some(png_goal(false)))).await });
        while svc.manager.opening() == 0 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        waiting.abort();
        assert!(waiting.await.unwrap_err().is_cancelled());
        assert_eq!(svc.manager.opening(), 0);
        drop(taken);
        assert_eq!(svc.info.decode_limit.available_permits(), 1);
        assert_eq!(svc.manager.len(), 2);
    }

    #[tokio::test]
    async fn ids_are_bounded_and_never_echoed_whole() {
        let svc = service(2, 1);
        let long = "a".repeat(MAX_ID_BYTES + 1);
        let e = svc
            .step(Request::new(v1::StepRequest {
                session_id: long.clone(),
                observation: Some(v1::Observation::default()),
            }))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert_eq!(
            e.message(),
            format!("session_id: must be at most {MAX_ID_BYTES} bytes, got 129")
        );
        let e = svc
            .get_session(Request::new(v1::GetSessionRequest {
                session_id: "b".repeat(20_000),
            }))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().len() < 100);
        let e = svc
            .close_session(Request::new(v1::CloseSessionRequest { session_id: long }))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        // At the bound: NOT_FOUND, with the id shortened in the message.
        let at = "c".repeat(MAX_ID_BYTES);
        let e = svc
            .get_session(Request::new(v1::GetSessionRequest {
                session_id: at.clone(),
            }))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::NotFound);
        assert!(!e.message().contains(&at), "{}", e.message());
        assert!(e.message().contains("(128 bytes)"), "{}", e.message());
        // A Step to an unknown (well-formed) session is NOT_FOUND through the same mapping.
        let e = svc
            .step(Request::new(v1::StepRequest {
                session_id: "0123456789abcdef0123456789abcdef".into(),
                observation: Some(v1::Observation::default()),
            }))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::NotFound);
        assert_eq!(
            e.message(),
            "session 0123456789abcdef0123456789abcdef not found (closed, expired or never created)"
        );
    }
}
