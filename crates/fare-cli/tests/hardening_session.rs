//! The real `fare` binary as a process: the daemon's commands and none of the lab's, and
//! under session-side faults: SIGTERM with sessions still open must leave complete traces
//! (every chunk the client received, then a `closed` line), and a second SIGTERM during the
//! graceful shutdown exits at once.
//!
//! The test lives in fare-cli, the package of the `fare` binary, so that cargo builds the binary
//! with the tests, in the same build (`CARGO_BIN_EXE_fare`), and nothing is built twice.

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use fare_proto::v1;
use fare_server::engine::EngineInfo;
use fare_server::trace::read_trace;
use fare_tests::{connect, observation_for, tiny_config, TINY_TOML};

/// How long the tiny server may take to start and warm up (debug build, shared CPUs).
const START_TIMEOUT: Duration = Duration::from_secs(300);
/// How long it may take to stop after SIGTERM.
const STOP_TIMEOUT: Duration = Duration::from_secs(60);

/// `fare serve` on the tiny preset with traces under `trace_dir`; returns the child, its
/// address and its stdout lines.
fn serve(dir: &Path, trace_dir: &Path) -> (Child, String, mpsc::Receiver<String>) {
    let config = dir.join("tiny.toml");
    std::fs::write(&config, TINY_TOML).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_fare"))
        .args(["--log", "warn", "serve", "--config"])
        .arg(&config)
        .args(["--bind", "127.0.0.1:0", "--trace-dir"])
        .arg(trace_dir)
        .env_remove("FARE_API_KEY")
        .env_remove("FARE_CONFIG")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start fare serve");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut addr = None;
    loop {
        let line = rx
            .recv_timeout(START_TIMEOUT)
            .unwrap_or_else(|e| panic!("fare serve did not get ready: {e}"));
        if let Some(a) = line.strip_prefix("fare serve: listening on ") {
            addr = Some(a.trim().to_owned());
        }
        if line.starts_with("fare serve: model ready") {
            break;
        }
        assert!(
            !line.contains("did not warm up"),
            "fare serve failed to warm up: {line}"
        );
    }
    (child, addr.expect("listening line"), rx)
}

fn sigterm(child: &Child) {
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("run kill");
    assert!(status.success());
}

fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let until = std::time::Instant::now() + STOP_TIMEOUT;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if std::time::Instant::now() > until {
            let _ = child.kill();
            panic!("fare serve did not stop within {STOP_TIMEOUT:?} of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_flushes_the_traces_of_every_open_session() {
    let dir = tempfile::tempdir().unwrap();
    let trace_dir = dir.path().join("traces");
    let (mut child, addr, _stdout) = serve(dir.path(), &trace_dir);
    let info = EngineInfo::from_config(&tiny_config().unwrap());
    let mut c = connect(addr.parse().unwrap()).await.unwrap();
    // Two sessions, left open: 2 chunks and 1 chunk.
    let mut sessions = Vec::new();
    for (seed, chunks) in [(1u64, 2u64), (2, 1)] {
        let id = c
            .open("put the red block on the green pad", seed)
            .await
            .session_id;
        let mut next = (1, 0);
        let mut last: Option<v1::StepResponse> = None;
        for k in 0..chunks {
            let r = c
                .fare
                .step(v1::StepRequest {
                    session_id: id.clone(),
                    observation: Some(observation_for(&info, k, next, 40 + k as u8, None)),
                })
                .await
                .unwrap()
                .into_inner();
            next = (r.next_keyframes, r.next_action_steps);
            last = Some(r);
        }
        sessions.push((id, last.unwrap()));
    }
    drop(c);
    sigterm(&child);
    let status = wait_exit(&mut child);
    assert!(status.success(), "fare serve exited with {status}");
    for (id, last) in sessions {
        let lines = read_trace(&trace_dir.join(&id).join("trace.jsonl")).unwrap();
        let kinds: Vec<&str> = lines.iter().filter_map(|l| l["kind"].as_str()).collect();
        let chunks = last.chunk_index as usize + 1;
        let mut want = vec!["session"];
        want.extend(std::iter::repeat_n("chunk", chunks));
        want.push("closed");
        assert_eq!(kinds, want, "session {id}");
        // The last chunk the client received is on disk, with its actions.
        let chunk = &lines[chunks];
        assert_eq!(chunk["chunk_index"], last.chunk_index);
        let sent = last.actions.unwrap().data;
        let written: Vec<f32> = chunk["actions"]["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(written, sent);
        assert_eq!(lines.last().unwrap()["reason"], "shutdown");
    }
}

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_sigterm_exits_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let trace_dir = dir.path().join("traces");
    let (mut child, addr, _stdout) = serve(dir.path(), &trace_dir);
    let mut c = connect(addr.parse().unwrap()).await.unwrap();
    // A stream the client keeps open (and silent): the graceful shutdown waits for it, up to
    // the 10 s grace period of the tiny config.
    let (tx, rx) = tokio::sync::mpsc::channel::<v1::StreamSessionRequest>(1);
    let _responses = c
        .fare
        .stream_session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap();
    sigterm(&child);
    std::thread::sleep(Duration::from_millis(700));
    assert!(
        child.try_wait().unwrap().is_none(),
        "fare serve stopped before its open stream ended"
    );
    let t0 = std::time::Instant::now();
    sigterm(&child);
    let status = wait_exit(&mut child);
    assert!(
        t0.elapsed() < Duration::from_secs(3),
        "{:?} after the second SIGTERM",
        t0.elapsed()
    );
    assert_eq!(status.code(), Some(130), "{status}");
    drop(tx);
}

#[test]
fn the_daemon_binary_has_the_daemon_commands_and_none_of_the_lab() {
    let out = Command::new(env!("CARGO_BIN_EXE_fare"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    for cmd in [
        "serve",
        "health",
        "demo",
        "bench",
        "init-tiny",
        "check-parity",
        "progress-probe",
        "replay",
    ] {
        assert!(help.contains(cmd), "{cmd} missing from:\n{help}");
    }
    for lab in [
        "bench-effect",
        "plot",
        "progress-data",
        "progress-serve",
        "progress-eval",
    ] {
        assert!(
            !help.contains(lab),
            "{lab} is a lab command (fare-lab):\n{help}"
        );
    }
}
