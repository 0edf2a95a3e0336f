//! `fare demo`: drives a server with the synthetic robot of [`fare_sim`].
//!
//! It asks the server for its cameras and action layout, builds a matching scene, opens a
//! session with the goal view, streams one episode over StreamSession (the initial frame,
//! then per chunk the keyframes captured while the chunk ran, the executed actions and the
//! oracle progress hop), and prints one table row per chunk: round-trip latency, server
//! time, p_t, P_t, the trigger and the committed hypothesis.

use std::io::{Cursor, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_proto::v1::{self, Hypothesis, TriggerReason};
use image::RgbImage;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Request;

use fare_sim::{ArmChannels, Sim};

/// Seconds per action step of the synthetic robot (25 Hz control), for capture times.
pub const ACTION_DT_S: f64 = 0.04;

/// How the demo encodes camera views on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WireEncoding {
    /// Raw RGB8.
    Rgb8,
    /// PNG (lossless).
    Png,
    /// JPEG (quality 90).
    Jpeg,
}

/// JPEG quality of `--image-encoding jpeg`.
const JPEG_QUALITY: u8 = 90;

/// Demo settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Server address, e.g. `http://127.0.0.1:50051` (a bare host:port gets `http://`).
    pub server: String,
    /// Chunks to run (the initial frame's response is chunk 0).
    pub chunks: u32,
    /// Scene and session seed.
    pub seed: u64,
    /// Instruction.
    pub instruction: String,
    /// Folder for the demo's own record (rows, goal and per-chunk top views); None: none.
    pub trace_dir: Option<PathBuf>,
    /// API key for servers that require one.
    pub api_key: Option<String>,
    /// Wire encoding of views.
    pub encoding: WireEncoding,
    /// Show a progress bar (on a terminal).
    pub progress_bar: bool,
    /// Per-session FaRe overrides sent at CreateSession (see [`fare_overrides`]).
    pub fare: Option<v1::FareSettings>,
    /// Per-session master switch (None: the server's).
    pub fare_enabled: Option<bool>,
}

/// Parses `KEY=VALUE` FaRe overrides for CreateSession: the switches `trigger`, `prefix`,
/// `verification`, `score_progress`, `score_visual`, `score_motion`, `budget_without_trigger`
/// (true/false), the thresholds `epsilon_p`, `tau_a`, `tau_g`, `tau_v`, `lambda_c`,
/// `lambda_m`, `tau_m` (numbers), the counts `n_s`, `n_k`, `r_min`, `max_interventions`,
/// `cooldown_steps`, and `hypotheses=continue,prefix,reset` (a subset).
pub fn fare_overrides(pairs: &[String]) -> Result<Option<v1::FareSettings>> {
    if pairs.is_empty() {
        return Ok(None);
    }
    let mut f = v1::FareSettings::default();
    for kv in pairs {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--fare {kv:?}: expected KEY=VALUE"))?;
        let (k, v) = (k.trim(), v.trim());
        let flag = || -> Result<Option<bool>> {
            Ok(Some(v.parse().with_context(|| {
                format!("--fare {k}: expected true or false, got {v:?}")
            })?))
        };
        let num = || -> Result<Option<f32>> {
            Ok(Some(v.parse().with_context(|| {
                format!("--fare {k}: expected a number, got {v:?}")
            })?))
        };
        let count = || -> Result<Option<u32>> {
            Ok(Some(v.parse().with_context(|| {
                format!("--fare {k}: expected a count, got {v:?}")
            })?))
        };
        match k {
            "trigger" => f.trigger = flag()?,
            "prefix" => f.prefix = flag()?,
            "verification" => f.verification = flag()?,
            "score_progress" => f.score_progress = flag()?,
            "score_visual" => f.score_visual = flag()?,
            "score_motion" => f.score_motion = flag()?,
            "budget_without_trigger" => f.budget_without_trigger = flag()?,
            "epsilon_p" => f.epsilon_p = num()?,
            "tau_a" => f.tau_a = num()?,
            "tau_g" => f.tau_g = num()?,
            "tau_v" => f.tau_v = num()?,
            "lambda_c" => f.lambda_c = num()?,
            "lambda_m" => f.lambda_m = num()?,
            "tau_m" => f.tau_m = num()?,
            "n_s" => f.n_s = count()?,
            "n_k" => f.n_k = count()?,
            "r_min" => f.r_min = count()?,
            "max_interventions" => f.max_interventions = count()?,
            "cooldown_steps" => f.cooldown_steps = count()?,
            "hypotheses" => {
                f.hypotheses = v
                    .split(',')
                    .map(|h| match h.trim() {
                        "continue" => Ok(Hypothesis::Continue as i32),
                        "prefix" => Ok(Hypothesis::Prefix as i32),
                        "reset" => Ok(Hypothesis::Reset as i32),
                        other => bail!("--fare hypotheses: unknown hypothesis {other:?}"),
                    })
                    .collect::<Result<_>>()?
            }
            other => bail!("--fare: unknown key {other:?}"),
        }
    }
    Ok(Some(f))
}

/// One printed row.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DemoRow {
    /// Chunk index.
    pub chunk: u64,
    /// Client round trip (ms).
    pub rtt_ms: f64,
    /// Server-side total (ms).
    pub server_ms: f64,
    /// p_t as the server saw it.
    pub progress: Option<f32>,
    /// P_t.
    pub accumulated: f32,
    /// Oracle Φ after the chunk ran.
    pub oracle_phi: f32,
    /// Trigger reason ("-" when there is no stagnation; "defer:WHY" when stagnation was
    /// detected but recovery was skipped: grasp = an arm mid-grasp, budget, cool).
    pub trigger: String,
    /// Committed hypothesis.
    pub choice: String,
    /// Whether recovery ran at this step.
    pub triggered: bool,
    /// Hypotheses scored.
    pub hypotheses: usize,
    /// Cache segments after the step.
    pub cache_chunks: u64,
}

fn endpoint(server: &str) -> String {
    if server.contains("://") {
        server.to_owned()
    } else {
        format!("http://{server}")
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
                "arm {name:?}: the demo robot needs 3 position, 4 quaternion and 1 gripper channels, the server has {}, {} and {}",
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
            "the demo robot has one or two arms; the server's layout has {}",
            arms.len()
        );
    }
    Ok(arms)
}

fn trigger_name(r: i32) -> String {
    match TriggerReason::try_from(r).unwrap_or(TriggerReason::None) {
        TriggerReason::None => "-".into(),
        TriggerReason::Stagnation => "s_t>=N_s".into(),
        TriggerReason::PeakStall => "k_t>=N_k".into(),
        TriggerReason::Both => "s_t&k_t".into(),
        TriggerReason::Always => "always".into(),
    }
}

/// The trigger column: the reason when recovery ran, the deferral when stagnation was
/// detected but recovery skipped, "-" otherwise.
fn trigger_cell(d: &v1::DecisionRecord) -> String {
    if d.triggered {
        return trigger_name(d.trigger_reason);
    }
    if d.trigger_reason == TriggerReason::None as i32 {
        return "-".into();
    }
    let why = d
        .skip_reasons
        .iter()
        .find_map(|r| match v1::SkipReason::try_from(*r).ok()? {
            v1::SkipReason::Inadmissible => Some("grasp"),
            v1::SkipReason::BudgetSpent => Some("budget"),
            v1::SkipReason::Cooldown => Some("cool"),
            _ => None,
        })
        .unwrap_or("?");
    format!("defer:{why}")
}

fn choice_name(h: i32) -> String {
    match Hypothesis::try_from(h).unwrap_or(Hypothesis::Unspecified) {
        Hypothesis::Continue => "continue".into(),
        Hypothesis::Prefix => "prefix".into(),
        Hypothesis::Reset => "reset".into(),
        Hypothesis::Unspecified => "?".into(),
    }
}

/// The table's header line.
pub const TABLE_HEADER: &str =
    "chunk   rtt_ms  server_ms     p_t     P_t   oracle  trigger      choice    hyp  cache";

fn format_row(r: &DemoRow) -> String {
    let p = r
        .progress
        .map_or("    -".to_owned(), |p| format!("{p:+.3}"));
    format!(
        "{:>5} {:>8.1} {:>10.1} {:>7} {:>7.3} {:>8.3}  {:<11}  {:<8} {:>4} {:>6}",
        r.chunk,
        r.rtt_ms,
        r.server_ms,
        p,
        r.accumulated,
        r.oracle_phi,
        r.trigger,
        r.choice,
        r.hypotheses,
        r.cache_chunks
    )
}

/// Runs one demo episode and writes the table to `out`. Returns the rows.
pub async fn run(opts: &DemoOptions, out: &mut (dyn Write + Send)) -> Result<Vec<DemoRow>> {
    let addr = endpoint(&opts.server);
    let channel = Channel::from_shared(addr.clone())
        .with_context(|| format!("bad server address {addr}"))?
        .connect_timeout(Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("cannot connect to {addr} (is `fare serve` running?)"))?;
    let mut client = WorldActionServiceClient::new(channel)
        .max_decoding_message_size(usize::MAX)
        .max_encoding_message_size(usize::MAX);
    let key = &opts.api_key;
    let info = client
        .get_server_info(with_key(v1::GetServerInfoRequest {}, key)?)
        .await
        .context("GetServerInfo")?
        .into_inner();
    let layout = info.action_layout.clone().unwrap_or_default();
    let chunk = info.chunk.unwrap_or_default();
    let arms = arms_from_layout(&layout)?;
    let cams: Vec<(u32, u32)> = info.cameras.iter().map(|c| (c.height, c.width)).collect();
    let mut sim = Sim::new(opts.seed, arms, layout.channels.len());
    writeln!(
        out,
        "fare demo: {} cameras ({}), {} actions x {} channels per chunk, {} keyframes per chunk, model {}",
        cams.len(),
        info.cameras.iter().map(|c| format!("{} {}x{}", c.name, c.height, c.width)).collect::<Vec<_>>().join(", "),
        chunk.actions_per_chunk,
        layout.channels.len(),
        chunk.keyframes_per_chunk,
        info.model.as_ref().map_or("?".into(), |m| m.source.clone()),
    )?;
    if chunk.actions_per_chunk == 0 || chunk.keyframes_per_chunk == 0 {
        bail!("the server reports an empty chunk layout");
    }
    if let Some(dir) = &opts.trace_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let goal_views = sim.goal().render(&cams);
    if let Some(dir) = &opts.trace_dir {
        goal_views[0].save(dir.join("goal_view0.png"))?;
    }
    let session = client
        .create_session(with_key(
            v1::CreateSessionRequest {
                instruction: opts.instruction.clone(),
                seed: opts.seed,
                goal: Some(keyframe(&goal_views, 0.0, opts.encoding)?),
                fare: opts.fare.clone(),
                fare_enabled: opts.fare_enabled,
            },
            key,
        )?)
        .await
        .context("CreateSession")?
        .into_inner();
    let id = session.session_id.clone();
    writeln!(out, "session {id}: {:?}", opts.instruction)?;
    writeln!(out, "{TABLE_HEADER}")?;

    let (tx, rx) = tokio::sync::mpsc::channel::<v1::StreamSessionRequest>(1);
    let first = v1::StreamSessionRequest {
        session_id: id.clone(),
        observation: Some(v1::Observation {
            keyframes: vec![keyframe(&sim.render(&cams), 0.0, opts.encoding)?],
            executed_actions: None,
            client_progress: None,
            expected_chunk_index: Some(0),
        }),
    };
    tx.send(first).await.context("stream closed")?;
    let mut responses = client
        .stream_session(with_key(ReceiverStream::new(rx), key)?)
        .await
        .context("StreamSession")?
        .into_inner();

    let bar = if opts.progress_bar {
        indicatif::ProgressBar::new(u64::from(opts.chunks))
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} chunk {pos}/{len} {msg} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.enable_steady_tick(Duration::from_millis(120));
    let mut rows = Vec::new();
    let mut sent_at = Instant::now();
    for k in 0..u64::from(opts.chunks) {
        bar.set_message("waiting for the server");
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
            chunk.keyframes_per_chunk as usize
        };
        let per_keyframe = (steps / want_keyframes.max(1)).max(1);
        bar.set_message("robot executing");
        let phi_before = sim.phi();
        let mut executed = Vec::with_capacity(actions.data.len());
        let mut keyframes = Vec::new();
        for t in 0..steps {
            executed.extend(sim.step(&actions.data[t * channels..(t + 1) * channels]));
            if (t + 1) % per_keyframe == 0 && keyframes.len() < want_keyframes {
                let time = sim.steps_done() as f64 * ACTION_DT_S;
                keyframes.push(keyframe(&sim.render(&cams), time, opts.encoding)?);
            }
        }
        let hop = fare_sim::hop(phi_before, sim.phi());
        let d = resp.decision.clone().unwrap_or_default();
        let row = DemoRow {
            chunk: k,
            rtt_ms: rtt.as_secs_f64() * 1e3,
            server_ms: resp.timing.as_ref().map_or(0.0, |t| t.total_ms),
            progress: d.progress,
            accumulated: d.accumulated_progress,
            oracle_phi: sim.phi(),
            trigger: trigger_cell(&d),
            triggered: d.triggered,
            choice: choice_name(d.choice),
            hypotheses: d.hypotheses.len(),
            cache_chunks: resp.cache_chunks,
        };
        bar.suspend(|| writeln!(out, "{}", format_row(&row)))?;
        if let Some(dir) = &opts.trace_dir {
            sim.render(&cams)[0].save(dir.join(format!("chunk{k:03}_view0.png")))?;
            let mut f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join("demo.jsonl"))?;
            writeln!(f, "{}", serde_json::to_string(&row)?)?;
        }
        rows.push(row);
        bar.inc(1);
        if k + 1 == u64::from(opts.chunks) {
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
                client_progress: Some(hop),
                expected_chunk_index: Some(k + 1),
            }),
        };
        sent_at = Instant::now();
        tx.send(next)
            .await
            .context("the server closed the stream")?;
    }
    bar.finish_and_clear();
    drop(tx);
    let closed = client
        .close_session(with_key(v1::CloseSessionRequest { session_id: id }, key)?)
        .await
        .context("CloseSession")?
        .into_inner();
    let s = closed.session.unwrap_or_default();
    let mean_rtt = rows.iter().map(|r| r.rtt_ms).sum::<f64>() / rows.len().max(1) as f64;
    writeln!(
        out,
        "done: {} chunks, mean round trip {mean_rtt:.1} ms, {} triggers, {} interventions, oracle progress {:.3}",
        rows.len(),
        rows.iter().filter(|r| r.triggered).count(),
        s.interventions,
        sim.phi()
    )?;
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fare_overrides_parse_and_name_bad_keys() {
        assert_eq!(fare_overrides(&[]).unwrap(), None);
        let f = fare_overrides(&[
            "trigger=false".into(),
            "tau_g = 10".into(),
            "n_s=3".into(),
            "hypotheses=continue,reset".into(),
        ])
        .unwrap()
        .unwrap();
        assert_eq!(f.trigger, Some(false));
        assert_eq!(f.tau_g, Some(10.0));
        assert_eq!(f.n_s, Some(3));
        assert_eq!(
            f.hypotheses,
            vec![Hypothesis::Continue as i32, Hypothesis::Reset as i32]
        );
        for (bad, want) in [
            ("tau_x=1", "unknown key"),
            ("trigger=maybe", "expected true or false"),
            ("n_k=-1", "expected a count"),
            ("hypotheses=continue,undo", "unknown hypothesis"),
            ("trigger", "expected KEY=VALUE"),
        ] {
            let e = fare_overrides(&[bad.into()]).unwrap_err().to_string();
            assert!(e.contains(want), "{bad}: {e}");
        }
    }
}
