//! `fare demo`: a plain client of a running server, with no simulator. It asks the server
//! for its cameras and action layout, opens a session, streams synthetic camera frames (a
//! pattern that drifts with time, one per view, at the server's sizes) and reports each
//! chunk it receives as executed as sent, and prints one row per chunk: round trip, server
//! time, p_t, P_t, the trigger, the committed hypothesis and the cache. What the robot
//! would see is made up; everything the server does with it is real. The simulated robot
//! that closes the loop on a physical task is the lab's (`fare-lab demo`).

use std::io::Write;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use fare_proto::overrides::{self, OverrideValue};
use fare_proto::v1;
use image::{Rgb, RgbImage};

use crate::client::{hypothesis_name, keyframe, trigger_cell, Client, WireEncoding, ACTION_DT_S};

/// The command-line options every demo client takes (`fare demo`, `fare-lab demo`).
#[derive(Debug, Clone, clap::Args)]
pub struct ClientArgs {
    /// Server address.
    #[arg(long, env = "FARE_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Chunks to run.
    #[arg(long, default_value_t = 12)]
    pub chunks: u32,
    /// Session seed (the simulated robot's scene seed too).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Wire encoding of camera views.
    #[arg(long, value_enum, default_value_t = WireEncoding::Rgb8)]
    pub image_encoding: WireEncoding,
    /// API key, for servers started with one.
    #[arg(long, env = "FARE_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// A per-session FaRe override, e.g. `--fare trigger=false`, `--fare tau_g=10`,
    /// `--fare hypotheses=continue,reset` (repeatable).
    #[arg(long = "fare", value_name = "KEY=VALUE")]
    pub fare: Vec<String>,
    /// Switch FaRe off for the session (the base model alone).
    #[arg(long)]
    pub no_fare: bool,
}

/// What a demo client's session is: where, how long, which episode, how views travel, and
/// FaRe's per-session settings (`fare demo` and the lab's `fare-lab demo` alike).
#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Server address, e.g. `http://127.0.0.1:50051` (a bare host:port gets `http://`).
    pub server: String,
    /// Chunks to run (the initial frame's response is chunk 0).
    pub chunks: u32,
    /// Session seed (the synthetic pattern's phase; the simulated robot's scene seed).
    pub seed: u64,
    /// Instruction.
    pub instruction: String,
    /// API key for servers that require one.
    pub api_key: Option<String>,
    /// Wire encoding of views.
    pub encoding: WireEncoding,
    /// Per-session FaRe overrides sent at CreateSession (see [`fare_overrides`]).
    pub fare: Option<v1::FareSettings>,
    /// Per-session master switch (None: the server's).
    pub fare_enabled: Option<bool>,
}

impl SessionOptions {
    /// `chunks` chunks of `instruction` on `server`: seed 0, raw RGB8 views, no API key, the
    /// server's FaRe settings.
    pub fn new(server: impl Into<String>, chunks: u32, instruction: impl Into<String>) -> Self {
        SessionOptions {
            server: server.into(),
            chunks,
            seed: 0,
            instruction: instruction.into(),
            api_key: None,
            encoding: WireEncoding::Rgb8,
            fare: None,
            fare_enabled: None,
        }
    }
}

impl ClientArgs {
    /// The session these options describe, with `instruction`; a bad `--fare` is named.
    pub fn session(&self, instruction: String) -> Result<SessionOptions> {
        Ok(SessionOptions {
            server: self.server.clone(),
            chunks: self.chunks,
            seed: self.seed,
            instruction,
            api_key: self.api_key.clone(),
            encoding: self.image_encoding,
            fare: fare_overrides(&self.fare)?,
            fare_enabled: self.no_fare.then_some(false),
        })
    }
}

/// `fare demo`'s settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The session.
    pub session: SessionOptions,
    /// A progress hop reported with every observation as `client_progress` (for servers
    /// whose `progress.executed` is `client`); None: none is sent.
    pub client_progress: Option<f32>,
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
    apply_fare_overrides(&mut f, pairs)?;
    Ok(Some(f))
}

/// Sets each `KEY=VALUE` of `pairs` in `f` (on top of what it holds); errors name the key.
pub fn apply_fare_overrides(f: &mut v1::FareSettings, pairs: &[String]) -> Result<()> {
    for kv in pairs {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--fare {kv:?}: expected KEY=VALUE"))?;
        overrides::set(f, k.trim(), &OverrideValue::Text(v.trim().to_owned()))
            .map_err(|e| anyhow::anyhow!("--fare {e}"))?;
    }
    Ok(())
}

/// One printed row (of `fare demo` and of the lab's simulated robot, `fare-lab demo`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DemoRow {
    /// Chunk index.
    pub chunk: u64,
    /// Client round trip (ms).
    pub rtt_ms: f64,
    /// Server-side total (ms).
    pub server_ms: f64,
    /// p_t as the server saw it (None: no valid estimate).
    pub progress: Option<f32>,
    /// P_t.
    pub accumulated: f32,
    /// The simulator's true progress Φ after the chunk ran (None: no simulator).
    pub oracle_phi: Option<f32>,
    /// Trigger reason (see [`trigger_cell`]).
    pub trigger: String,
    /// Committed hypothesis.
    pub choice: String,
    /// Whether recovery ran at this step.
    pub triggered: bool,
    /// Hypotheses scored.
    pub hypotheses: usize,
    /// Action steps executed.
    pub action_steps: u32,
    /// Cache segments after the step.
    pub cache_chunks: u64,
}

impl DemoRow {
    /// The row of chunk `chunk`, answered after `rtt` with decision `d`, `server_ms` of
    /// server time and `cache_chunks` segments; the robot executed `action_steps` steps of
    /// it, reaching `oracle_phi` if a simulator knows it.
    pub fn new(
        chunk: u64,
        rtt: Duration,
        d: &v1::DecisionRecord,
        server_ms: f64,
        cache_chunks: u64,
        action_steps: u32,
        oracle_phi: Option<f32>,
    ) -> Self {
        DemoRow {
            chunk,
            rtt_ms: rtt.as_secs_f64() * 1e3,
            server_ms,
            progress: d.progress,
            accumulated: d.accumulated_progress,
            oracle_phi,
            trigger: trigger_cell(d),
            choice: hypothesis_name(d.choice).to_owned(),
            triggered: d.triggered,
            hypotheses: d.hypotheses.len(),
            action_steps,
            cache_chunks,
        }
    }

    /// The row as a line under [`TABLE_HEADER`].
    pub fn line(&self) -> String {
        let p = self
            .progress
            .map_or("    -".to_owned(), |p| format!("{p:+.3}"));
        let phi = self
            .oracle_phi
            .map_or("       -".to_owned(), |p| format!("{p:>8.3}"));
        format!(
            "{:>5} {:>8.1} {:>10.1} {:>7} {:>7.3} {phi}  {:<11}  {:<8} {:>4} {:>6} {:>6}",
            self.chunk,
            self.rtt_ms,
            self.server_ms,
            p,
            self.accumulated,
            self.trigger,
            self.choice,
            self.hypotheses,
            self.action_steps,
            self.cache_chunks
        )
    }
}

/// The table's header line.
pub const TABLE_HEADER: &str =
    "chunk   rtt_ms  server_ms     p_t     P_t   oracle  trigger      choice    hyp  steps  cache";

/// View `view` of the synthetic camera at action step `step`: diagonal colour bands that
/// drift by one pixel per step, phase-shifted by the seed and the view.
pub fn synthetic_view(height: u32, width: u32, view: usize, step: u64, seed: u64) -> RgbImage {
    let shift = step
        .wrapping_add(seed.wrapping_mul(7))
        .wrapping_add(view as u64 * 13);
    RgbImage::from_fn(width, height, |x, y| {
        let d = (u64::from(x) + u64::from(y)).wrapping_add(shift);
        let band = (d / 8) % 3;
        let level = (d % 8) as u8 * 24 + 40;
        match band {
            0 => Rgb([level, 60, 200 - level / 2]),
            1 => Rgb([60, level, 120]),
            _ => Rgb([200 - level / 2, 90, level]),
        }
    })
}

fn views(client: &Client, step: u64, seed: u64) -> Vec<RgbImage> {
    client
        .cameras
        .iter()
        .enumerate()
        .map(|(i, &(h, w))| synthetic_view(h, w, i, step, seed))
        .collect()
}

/// Runs the demo and writes the table to `out`. Returns the rows. The session is closed
/// whatever happens.
pub async fn run(opts: &DemoOptions, out: &mut (dyn Write + Send)) -> Result<Vec<DemoRow>> {
    if opts.session.chunks == 0 {
        bail!("--chunks must be at least 1");
    }
    let mut client = Client::connect(&opts.session.server, opts.session.api_key.clone()).await?;
    writeln!(out, "fare demo: {}; synthetic frames", client.describe())?;
    let session = client
        .create_session(v1::CreateSessionRequest {
            instruction: opts.session.instruction.clone(),
            seed: opts.session.seed,
            goal: None,
            fare: opts.session.fare.clone(),
            fare_enabled: opts.session.fare_enabled,
        })
        .await?;
    let id = session.session_id;
    writeln!(
        out,
        "session {id}, {:?}, seed {}",
        opts.session.instruction, opts.session.seed
    )?;
    writeln!(out, "{TABLE_HEADER}")?;
    let rows = stream(&mut client, opts, &id, out).await;
    // Close whatever happened, so a failed demo leaves no session behind.
    let closed = client.close_session(&id).await;
    let rows = rows?;
    let summary = closed?;
    let mean_rtt = rows.iter().map(|r| r.rtt_ms).sum::<f64>() / rows.len().max(1) as f64;
    writeln!(
        out,
        "done: {} chunks, mean round trip {mean_rtt:.1} ms, {} triggers, {} interventions",
        rows.len(),
        rows.iter().filter(|r| r.triggered).count(),
        summary.interventions,
    )?;
    Ok(rows)
}

async fn stream(
    client: &mut Client,
    opts: &DemoOptions,
    id: &str,
    out: &mut (dyn Write + Send),
) -> Result<Vec<DemoRow>> {
    let initial = keyframe(
        &views(client, 0, opts.session.seed),
        0.0,
        opts.session.encoding,
    )?;
    let mut stream = client.stream(id, initial).await?;
    let mut rows = Vec::new();
    let mut step = 0u64;
    for k in 0..u64::from(opts.session.chunks) {
        let (resp, rtt) = stream.next_chunk().await?;
        let actions = resp.actions.clone().unwrap_or_default();
        let steps = u64::from(actions.steps);
        if steps == 0 || actions.channels as usize != client.channels {
            bail!(
                "chunk {k}: actions have shape [{}, {}]; the server's layout has {} channels",
                actions.steps,
                actions.channels,
                client.channels
            );
        }
        let d = resp.decision.clone().unwrap_or_default();
        let server_ms = resp.timing.unwrap_or_default().total_ms;
        let row = DemoRow::new(
            k,
            rtt,
            &d,
            server_ms,
            resp.cache_chunks,
            actions.steps,
            None,
        );
        writeln!(out, "{}", row.line())?;
        rows.push(row);
        if k + 1 == u64::from(opts.session.chunks) {
            break;
        }
        // The chunk "runs": the camera captures the keyframes the server asks for, evenly
        // over its steps, and the actions are reported as executed as sent.
        let want = if resp.next_keyframes > 0 {
            u64::from(resp.next_keyframes)
        } else {
            client.keyframes_per_chunk as u64
        };
        let per = (steps / want.max(1)).max(1);
        let keyframes = (1..=want)
            .map(|i| {
                let at = step + (i * per).min(steps);
                keyframe(
                    &views(client, at, opts.session.seed),
                    at as f64 * ACTION_DT_S,
                    opts.session.encoding,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        step += steps;
        stream
            .send(v1::Observation {
                keyframes,
                executed_actions: Some(actions),
                robot_state: None,
                client_progress: opts.client_progress,
                expected_chunk_index: None,
            })
            .await?;
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fare_proto::v1::Hypothesis;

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
