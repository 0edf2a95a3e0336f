//! One closed-loop episode of [`fare_sim`]'s robot against a fare server, over gRPC: the
//! loop `fare demo` prints and `fare bench-effect` aggregates (one implementation for both).
//!
//! The client side of a deployment, step by step: open a session with the goal view,
//! stream the initial frame, then per chunk execute the actions the server sent (capturing
//! the keyframes it asks for, evenly over the steps), and send the keyframes, the executed
//! actions and the oracle progress hop of the chunk with the next observation. The episode
//! ends when the block rests on the pad ([`EpisodeSpec::end_on_success`]), after
//! [`EpisodeSpec::max_chunks`] chunks or after [`EpisodeSpec::max_steps`] executed action
//! steps; the session is then closed.

use std::io::Cursor;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_proto::v1::{self, Hypothesis, TriggerReason};
use fare_sim::{ArmChannels, Event, FailureConfig, Sim};
use image::RgbImage;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Request;

/// Seconds per action step of the synthetic robot (25 Hz control), for capture times.
pub const ACTION_DT_S: f64 = 0.04;

/// JPEG quality of `--image-encoding jpeg`.
const JPEG_QUALITY: u8 = 90;

/// How camera views travel on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WireEncoding {
    /// Raw RGB8.
    Rgb8,
    /// PNG (lossless).
    Png,
    /// JPEG (quality 90).
    Jpeg,
}

/// Encodes one view for the wire.
pub fn encode_view(img: &RgbImage, enc: WireEncoding) -> Result<v1::Image> {
    let (data, encoding) = match enc {
        WireEncoding::Rgb8 => (img.as_raw().clone(), v1::ImageEncoding::Rgb8),
        WireEncoding::Png => {
            let mut buf = Vec::new();
            img.write_to(&mut Cursor::new(&mut buf), image::ImageFormat::Png)?;
            (buf, v1::ImageEncoding::Png)
        }
        WireEncoding::Jpeg => {
            let mut buf = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, JPEG_QUALITY)
                .encode_image(img)?;
            (buf, v1::ImageEncoding::Jpeg)
        }
    };
    Ok(v1::Image {
        width: img.width(),
        height: img.height(),
        encoding: encoding as i32,
        data,
    })
}

fn keyframe(views: &[RgbImage], t: f64, enc: WireEncoding) -> Result<v1::Keyframe> {
    Ok(v1::Keyframe {
        views: views
            .iter()
            .map(|v| encode_view(v, enc))
            .collect::<Result<_>>()?,
        capture_time_s: t,
    })
}

/// The arm layout as the server describes it (channels grouped by arm and kind).
pub fn arms_from_layout(layout: &v1::ActionLayout) -> Result<Vec<ArmChannels>> {
    let mut names: Vec<String> = Vec::new();
    for c in &layout.channels {
        if !c.arm.is_empty() && !names.contains(&c.arm) {
            names.push(c.arm.clone());
        }
    }
    let mut arms = Vec::new();
    for name in names {
        let of = |kind: &str| -> Vec<usize> {
            layout
                .channels
                .iter()
                .enumerate()
                .filter(|(_, c)| c.arm == name && c.kind == kind)
                .map(|(i, _)| i)
                .collect()
        };
        let (p, q, g) = (of("position"), of("quaternion"), of("gripper"));
        if p.len() != 3 || q.len() != 4 || g.len() != 1 {
            bail!(
                "arm {name:?}: the simulated robot needs 3 position, 4 quaternion and 1 gripper channels, the server has {}, {} and {}",
                p.len(),
                q.len(),
                g.len()
            );
        }
        arms.push(ArmChannels {
            name,
            position: [p[0], p[1], p[2]],
            quaternion: [q[0], q[1], q[2], q[3]],
            gripper: g[0],
        });
    }
    if arms.is_empty() || arms.len() > 2 {
        bail!(
            "the simulated robot has one or two arms; the server's layout has {}",
            arms.len()
        );
    }
    Ok(arms)
}

fn endpoint(server: &str) -> String {
    if server.contains("://") {
        server.to_owned()
    } else {
        format!("http://{server}")
    }
}

/// A connected client with what the server said about itself. A clone shares the
/// connection (tonic multiplexes the calls of its clones over it).
#[derive(Clone)]
pub struct Connection {
    client: WorldActionServiceClient<Channel>,
    api_key: Option<String>,
    /// GetServerInfo's answer.
    pub info: v1::ServerInfo,
    /// The robot's arms in the server's action layout.
    pub arms: Vec<ArmChannels>,
    /// Camera sizes (height, width), in the server's view order.
    pub cameras: Vec<(u32, u32)>,
    /// Action channels per step.
    pub channels: usize,
    /// Keyframes per chunk (the default capture count).
    pub keyframes_per_chunk: usize,
}

impl std::fmt::Debug for Connection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Connection")
            .field("cameras", &self.cameras)
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

impl Connection {
    /// Connects to `server` (a bare host:port gets `http://`) and reads its layout.
    pub async fn connect(server: &str, api_key: Option<String>) -> Result<Self> {
        let addr = endpoint(server);
        let channel = Channel::from_shared(addr.clone())
            .with_context(|| format!("bad server address {addr}"))?
            .connect_timeout(Duration::from_secs(10))
            .connect()
            .await
            .with_context(|| format!("cannot connect to {addr} (is `fare serve` running?)"))?;
        let mut client = WorldActionServiceClient::new(channel)
            .max_decoding_message_size(usize::MAX)
            .max_encoding_message_size(usize::MAX);
        let info = client
            .get_server_info(with_key(v1::GetServerInfoRequest {}, &api_key)?)
            .await
            .context("GetServerInfo")?
            .into_inner();
        let layout = info.action_layout.clone().unwrap_or_default();
        let chunk = info.chunk.unwrap_or_default();
        let arms = arms_from_layout(&layout)?;
        if chunk.actions_per_chunk == 0 || chunk.keyframes_per_chunk == 0 {
            bail!("the server reports an empty chunk layout");
        }
        Ok(Self {
            cameras: info.cameras.iter().map(|c| (c.height, c.width)).collect(),
            channels: layout.channels.len(),
            keyframes_per_chunk: chunk.keyframes_per_chunk as usize,
            client,
            api_key,
            arms,
            info,
        })
    }

    /// A scene for `seed` matching the server's robot, with `failures` injected.
    pub fn scene(&self, seed: u64, failures: &FailureConfig) -> Sim {
        Sim::new(seed, self.arms.clone(), self.channels).with_failures(failures.clone())
    }

    fn request<T>(&self, msg: T) -> Result<Request<T>> {
        with_key(msg, &self.api_key)
    }
}

fn with_key<T>(msg: T, key: &Option<String>) -> Result<Request<T>> {
    let mut r = Request::new(msg);
    if let Some(k) = key {
        r.metadata_mut().insert(
            "authorization",
            format!("Bearer {k}")
                .parse()
                .context("API key is not valid header text")?,
        );
    }
    Ok(r)
}

/// What one episode runs.
#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    /// Scene, failure and session seed.
    pub seed: u64,
    /// Instruction.
    pub instruction: String,
    /// Injected failures.
    pub failures: FailureConfig,
    /// Chunks at most (the initial frame's response is chunk 0).
    pub max_chunks: u32,
    /// Executed action steps at most: the episode ends when the robot has executed this
    /// many, in the middle of a chunk if need be (a horizon in time, the same for every
    /// variant whatever its chunks' lengths). `None`: chunks alone bound the episode.
    pub max_steps: Option<u64>,
    /// End the episode at the step the block comes to rest on the pad.
    pub end_on_success: bool,
    /// Per-session FaRe overrides sent at CreateSession.
    pub fare: Option<v1::FareSettings>,
    /// Per-session master switch (None: the server's).
    pub fare_enabled: Option<bool>,
    /// Wire encoding of views.
    pub encoding: WireEncoding,
    /// Send the simulator's measured state (pose reached, finger opening) per executed step
    /// as `Observation.robot_state`.
    pub robot_state: bool,
}

/// One chunk of an episode as the client saw it.
#[derive(Debug, Clone)]
pub struct ChunkOutcome {
    /// Chunk index.
    pub chunk: u64,
    /// Client round trip, from sending the observation to the response.
    pub rtt: Duration,
    /// The decision record.
    pub decision: v1::DecisionRecord,
    /// The server's timing.
    pub timing: v1::Timing,
    /// Cache segments after the step.
    pub cache_chunks: u64,
    /// Action steps executed (fewer than sent when the episode ended during the chunk).
    pub executed_steps: usize,
    /// Oracle Φ after the chunk ran.
    pub phi: f32,
}

/// A whole episode.
#[derive(Debug, Clone)]
pub struct EpisodeOutcome {
    /// Session id.
    pub session_id: String,
    /// Its chunks in order.
    pub chunks: Vec<ChunkOutcome>,
    /// The action step at which the block first rested on the pad.
    pub success_step: Option<u64>,
    /// The simulator's log (grasps, releases, injected failures, success).
    pub events: Vec<Event>,
    /// Action steps executed.
    pub steps: u64,
    /// Oracle Φ at the end.
    pub final_phi: f32,
    /// Recoveries committed, as the server counted them.
    pub interventions: u32,
}

impl EpisodeOutcome {
    /// Whether the task succeeded.
    pub fn success(&self) -> bool {
        self.success_step.is_some()
    }
}

/// The trigger reason's short name.
pub fn trigger_name(r: i32) -> &'static str {
    match TriggerReason::try_from(r).unwrap_or(TriggerReason::None) {
        TriggerReason::None => "-",
        TriggerReason::Stagnation => "s_t>=N_s",
        TriggerReason::PeakStall => "k_t>=N_k",
        TriggerReason::Both => "s_t&k_t",
        TriggerReason::Always => "always",
    }
}

/// Why stagnation was detected but recovery skipped (grasp = an arm mid-grasp, budget,
/// cool = cool-down), if it was.
pub fn deferral(d: &v1::DecisionRecord) -> Option<&'static str> {
    if d.triggered || d.trigger_reason == TriggerReason::None as i32 {
        return None;
    }
    Some(
        d.skip_reasons
            .iter()
            .find_map(|r| match v1::SkipReason::try_from(*r).ok()? {
                v1::SkipReason::Inadmissible => Some("grasp"),
                v1::SkipReason::BudgetSpent => Some("budget"),
                v1::SkipReason::Cooldown => Some("cool"),
                _ => None,
            })
            .unwrap_or("other"),
    )
}

/// The hypothesis' short name.
pub fn hypothesis_name(h: i32) -> &'static str {
    match Hypothesis::try_from(h).unwrap_or(Hypothesis::Unspecified) {
        Hypothesis::Continue => "continue",
        Hypothesis::Prefix => "prefix",
        Hypothesis::Reset => "reset",
        Hypothesis::Unspecified => "?",
    }
}

/// Runs one episode on `conn`. `on_chunk` sees each chunk right after the robot executed
/// it, with the scene in its state after the chunk (for displays and traces).
pub async fn run_episode(
    conn: &mut Connection,
    spec: &EpisodeSpec,
    mut on_chunk: impl FnMut(&ChunkOutcome, &Sim) -> Result<()>,
) -> Result<EpisodeOutcome> {
    let mut sim = conn.scene(spec.seed, &spec.failures);
    let cams = conn.cameras.clone();
    let goal_views = sim.goal().render(&cams);
    let session = conn
        .client
        .create_session(conn.request(v1::CreateSessionRequest {
            instruction: spec.instruction.clone(),
            seed: spec.seed,
            goal: Some(keyframe(&goal_views, 0.0, spec.encoding)?),
            fare: spec.fare.clone(),
            fare_enabled: spec.fare_enabled,
        })?)
        .await
        .context("CreateSession")?
        .into_inner();
    let id = session.session_id.clone();
    let result = stream_episode(conn, spec, &id, &mut sim, &mut on_chunk).await;
    // Close whatever happened, so a failed episode leaves no session behind.
    let closed = conn
        .client
        .close_session(conn.request(v1::CloseSessionRequest {
            session_id: id.clone(),
        })?)
        .await;
    let chunks = result?;
    let summary = closed
        .context("CloseSession")?
        .into_inner()
        .session
        .unwrap_or_default();
    Ok(EpisodeOutcome {
        session_id: id,
        chunks,
        success_step: sim.success_step(),
        events: sim.log().to_vec(),
        steps: sim.steps_done(),
        final_phi: sim.phi(),
        interventions: summary.interventions,
    })
}

async fn stream_episode(
    conn: &mut Connection,
    spec: &EpisodeSpec,
    id: &str,
    sim: &mut Sim,
    on_chunk: &mut impl FnMut(&ChunkOutcome, &Sim) -> Result<()>,
) -> Result<Vec<ChunkOutcome>> {
    let cams = conn.cameras.clone();
    let (tx, rx) = tokio::sync::mpsc::channel::<v1::StreamSessionRequest>(1);
    let first = v1::StreamSessionRequest {
        session_id: id.to_owned(),
        observation: Some(v1::Observation {
            keyframes: vec![keyframe(&sim.render(&cams), 0.0, spec.encoding)?],
            executed_actions: None,
            robot_state: None,
            client_progress: None,
            expected_chunk_index: Some(0),
        }),
    };
    tx.send(first).await.context("stream closed")?;
    let mut sent_at = Instant::now();
    let mut responses = conn
        .client
        .stream_session(conn.request(ReceiverStream::new(rx))?)
        .await
        .context("StreamSession")?
        .into_inner();
    let mut chunks = Vec::new();
    for k in 0..u64::from(spec.max_chunks) {
        let resp = responses
            .message()
            .await
            .with_context(|| format!("chunk {k}"))?
            .with_context(|| format!("the server ended the stream before chunk {k}"))?;
        let rtt = sent_at.elapsed();
        if resp.chunk_index != k {
            bail!(
                "expected chunk {k}, the server sent chunk {}",
                resp.chunk_index
            );
        }
        let actions = resp.actions.clone().unwrap_or_default();
        let (steps, channels) = (actions.steps as usize, actions.channels as usize);
        if channels != sim.channels() || steps == 0 || actions.data.len() != steps * channels {
            bail!(
                "chunk {k}: actions have shape [{steps}, {channels}] with {} values; the robot has {} channels",
                actions.data.len(),
                sim.channels()
            );
        }
        // Execute the chunk (a pinned chunk arrives without its pinned frame's steps),
        // capturing the keyframes the server asks for, evenly over the steps.
        let want_keyframes = if resp.next_keyframes > 0 {
            resp.next_keyframes as usize
        } else {
            conn.keyframes_per_chunk
        };
        let per_keyframe = (steps / want_keyframes.max(1)).max(1);
        let phi_before = sim.phi();
        let mut executed = Vec::with_capacity(actions.data.len());
        let mut measured = Vec::with_capacity(actions.data.len());
        let mut keyframes = Vec::new();
        let mut done = 0;
        for t in 0..steps {
            if spec.max_steps.is_some_and(|m| sim.steps_done() >= m) {
                break;
            }
            executed.extend(sim.step(&actions.data[t * channels..(t + 1) * channels]));
            if spec.robot_state {
                measured.extend(sim.measured_state());
            }
            done = t + 1;
            if spec.end_on_success && sim.succeeded() {
                break;
            }
            if (t + 1) % per_keyframe == 0 && keyframes.len() < want_keyframes {
                let time = sim.steps_done() as f64 * ACTION_DT_S;
                keyframes.push(keyframe(&sim.render(&cams), time, spec.encoding)?);
            }
        }
        let hop = fare_sim::hop(phi_before, sim.phi());
        let outcome = ChunkOutcome {
            chunk: k,
            rtt,
            decision: resp.decision.clone().unwrap_or_default(),
            timing: resp.timing.unwrap_or_default(),
            cache_chunks: resp.cache_chunks,
            executed_steps: done,
            phi: sim.phi(),
        };
        on_chunk(&outcome, sim)?;
        chunks.push(outcome);
        let out_of_steps = spec.max_steps.is_some_and(|m| sim.steps_done() >= m);
        if k + 1 == u64::from(spec.max_chunks)
            || (spec.end_on_success && sim.succeeded())
            || out_of_steps
        {
            break;
        }
        let next = v1::StreamSessionRequest {
            session_id: String::new(),
            observation: Some(v1::Observation {
                keyframes,
                executed_actions: Some(v1::ActionChunk {
                    data: executed,
                    steps: steps as u32,
                    channels: channels as u32,
                }),
                robot_state: spec.robot_state.then_some(v1::ActionChunk {
                    data: measured,
                    steps: steps as u32,
                    channels: channels as u32,
                }),
                client_progress: Some(hop),
                expected_chunk_index: Some(k + 1),
            }),
        };
        sent_at = Instant::now();
        tx.send(next)
            .await
            .context("the server closed the stream")?;
    }
    drop(tx);
    Ok(chunks)
}
