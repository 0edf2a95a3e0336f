//! One closed-loop episode of [`fare_sim`]'s robot against a fare server, over gRPC: the
//! loop `fare-lab demo` prints and `fare-lab bench-effect` aggregates (one implementation for
//! both).
//!
//! The client side of a deployment, step by step: open a session with the goal view,
//! stream the initial frame, then per chunk execute the actions the server sent (capturing
//! the keyframes it asks for, evenly over the steps), and send the keyframes, the executed
//! actions and the oracle progress hop of the chunk with the next observation. The episode
//! ends when the block rests on the pad ([`EpisodeSpec::end_on_success`]), after
//! [`EpisodeSpec::max_chunks`] chunks or after [`EpisodeSpec::max_steps`] executed action
//! steps; the session is then closed.

use std::time::Duration;

use anyhow::{bail, Result};
pub use fare_cli::client::{deferral, hypothesis_name, trigger_name, WireEncoding};
use fare_cli::client::{keyframe, Client, ACTION_DT_S};
use fare_proto::v1;
use fare_sim::{ArmChannels, Event, FailureConfig, Sim};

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

/// A connected client and the simulated robot's arms in the server's action layout. A clone
/// shares the connection.
#[derive(Clone, Debug)]
pub struct Connection {
    /// The plain client (layout, cameras, requests with the key).
    pub client: Client,
    /// The robot's arms in the server's action layout.
    pub arms: Vec<ArmChannels>,
}

impl std::ops::Deref for Connection {
    type Target = Client;
    fn deref(&self) -> &Client {
        &self.client
    }
}

impl Connection {
    /// Connects to `server` (a bare host:port gets `http://`) and checks that the simulated
    /// robot fits its action layout.
    pub async fn connect(server: &str, api_key: Option<String>) -> Result<Self> {
        let client = Client::connect(server, api_key).await?;
        let arms = arms_from_layout(&client.info.action_layout.clone().unwrap_or_default())?;
        Ok(Self { client, arms })
    }

    /// A scene for `seed` matching the server's robot, with `failures` injected.
    pub fn scene(&self, seed: u64, failures: &FailureConfig) -> Sim {
        Sim::new(seed, self.arms.clone(), self.channels).with_failures(failures.clone())
    }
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
        .create_session(v1::CreateSessionRequest {
            instruction: spec.instruction.clone(),
            seed: spec.seed,
            goal: Some(keyframe(&goal_views, 0.0, spec.encoding)?),
            fare: spec.fare.clone(),
            fare_enabled: spec.fare_enabled,
        })
        .await?;
    let id = session.session_id.clone();
    let result = stream_episode(conn, spec, &id, &mut sim, &mut on_chunk).await;
    // Close whatever happened, so a failed episode leaves no session behind.
    let closed = conn.client.close_session(&id).await;
    let chunks = result?;
    let summary = closed?;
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
    let initial = keyframe(&sim.render(&cams), 0.0, spec.encoding)?;
    let mut stream = conn.client.stream(id, initial).await?;
    let mut chunks = Vec::new();
    for k in 0..u64::from(spec.max_chunks) {
        let (resp, rtt) = stream.next_chunk().await?;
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
        stream
            .send(v1::Observation {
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
                expected_chunk_index: None,
            })
            .await?;
    }
    Ok(chunks)
}
