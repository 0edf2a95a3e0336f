//! Helpers for the end-to-end tests of the fare server (in `tests/` of this package): start
//! a real tonic server on 127.0.0.1:0 over a chosen engine, connect clients, and build
//! observations for a layout. The engines used before the model crates land are the test
//! doubles of `fare_server::testing`, named as such in every test.
//!
//! # Layout
//! - [`start`]: a server on an ephemeral loopback port with a shutdown handle.
//! - [`Clients`]: the fare, health and reflection clients of one server.
//! - [`observation`] and friends: wire observations for an [`EngineInfo`].

use std::net::SocketAddr;
use std::sync::Arc;

use fare_proto::v1;
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_server::auth::ApiKeyAuth;
use fare_server::config::Config;
use fare_server::engine::{Engine, EngineInfo, ProgressFactory};
use fare_server::server::{self, RunningServer, ServerParts};
use fare_server::trace::TraceSink;
use tonic::transport::Channel;

/// The loopback address with an ephemeral port.
pub const LOOPBACK_ANY: &str = "127.0.0.1:0";

/// Starts a server for `engine` on 127.0.0.1:0 with the embedded default config
/// (adjusted by `tweak`).
pub async fn start<E: Engine>(
    engine: Arc<E>,
    progress: Arc<dyn ProgressFactory>,
    auth: ApiKeyAuth,
    trace: Option<Arc<dyn TraceSink>>,
    tweak: impl FnOnce(&mut Config),
) -> anyhow::Result<RunningServer<E>> {
    let mut config = Config::embedded()?;
    config.server.bind = LOOPBACK_ANY.parse()?;
    config.server.shutdown_grace_s = 1;
    tweak(&mut config);
    let listener = tokio::net::TcpListener::bind(config.server.bind).await?;
    let parts = ServerParts {
        config,
        progress,
        auth,
        trace,
    };
    Ok(server::start_on(engine, parts, listener).await?)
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

/// A raw RGB8 image filled with `v`.
pub fn image(h: u32, w: u32, v: u8) -> v1::Image {
    v1::Image {
        width: w,
        height: h,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: vec![v; (h * w * 3) as usize],
    }
}

/// One keyframe of every camera, filled with `v`.
pub fn keyframe(info: &EngineInfo, v: u8, t: f64) -> v1::Keyframe {
    v1::Keyframe {
        views: info
            .cameras
            .iter()
            .map(|c| image(c.height, c.width, v))
            .collect(),
        capture_time_s: t,
    }
}

/// The observation of step `k` (0: the initial frame) with pixel value `v` and the
/// client-reported progress `p`.
pub fn observation(info: &EngineInfo, k: u64, v: u8, p: Option<f32>) -> v1::Observation {
    if k == 0 {
        return v1::Observation {
            keyframes: vec![keyframe(info, v, 0.0)],
            ..Default::default()
        };
    }
    let steps = info.actions_per_chunk();
    let channels = info.channels.len();
    v1::Observation {
        keyframes: (0..info.keyframes_per_chunk)
            .map(|i| keyframe(info, v, k as f64 + f64::from(i) * 0.01))
            .collect(),
        executed_actions: Some(v1::ActionChunk {
            data: vec![0.01; steps * channels],
            steps: steps as u32,
            channels: channels as u32,
        }),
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
