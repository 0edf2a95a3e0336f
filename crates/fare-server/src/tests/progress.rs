//! Progress estimates and their deadlines: a timeout is invalid progress, not a failed step;
//! a hung endpoint opens the breaker; progress settings must fit the server's deadline.

use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::{gated_session, observation, rig_with_factory, settings};
use crate::config::{Config, TraceImages};
use crate::manager::ManagerSettings;
use crate::testing::small_info;
use crate::trace::{read_trace, JsonlTraceSink};

#[tokio::test(start_paused = true)]
async fn a_progress_timeout_is_invalid_progress_not_a_failed_step() {
    // The gate is never opened: the executed estimate never answers.
    let mut s = settings();
    s.progress_timeout = Duration::from_secs(5);
    let (r, id, info) = gated_session(s, Arc::new(tokio::sync::Semaphore::new(0))).await;
    let t0 = Instant::now();
    let out = r
        .step(&id, observation(&info, 1, 2, Some(0.5)))
        .await
        .unwrap();
    assert!(t0.elapsed() >= Duration::from_secs(5));
    assert_eq!(out.chunk_index, 1);
    assert_eq!(out.decision.progress, None);
    assert_eq!(
        fare_proto::v1::DecisionRecord::from(&out.decision).skip_reasons,
        vec![fare_proto::v1::SkipReason::NoValidProgress as i32]
    );
    assert!(out.timing.progress_ms >= 5000.0);
}

/// An endpoint that accepts TCP connections and never answers (holds them open).
async fn hanging_endpoint() -> (std::net::SocketAddr, tokio::task::JoinHandle<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let task = tokio::spawn(async move {
        let mut held = Vec::new();
        while let Ok((sock, _)) = listener.accept().await {
            held.push(sock);
        }
    });
    (addr, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hung_progress_endpoint_costs_a_few_slow_steps_then_the_breaker_opens() {
    let (addr, _endpoint) = hanging_endpoint().await;
    let text = format!(
        "[server]\nprogress_timeout_ms = 2000\n\
         [progress]\nexecuted = \"openai\"\nimagined = \"none\"\n\
         [progress.openai]\nbase_url = \"http://{addr}/v1\"\ntimeout_ms = 300\n\
         max_retries = 1\nbackoff_initial_ms = 10\nbackoff_max_ms = 10\n\
         max_retry_after_ms = 10\nbreaker_failure_threshold = 2\n\
         breaker_cooldown_ms = 600000\n"
    );
    let cfg = Config::from_layers(
        Some(("hang.toml", &text)),
        &crate::config::ServeArgs::default(),
    )
    .unwrap();
    let factory = Arc::new(crate::progress::ModelProgressFactory::from_config(&cfg).unwrap());
    let mut s = ManagerSettings::from_config(&cfg);
    s.max_sessions = 2;
    let dir = tempfile::tempdir().unwrap();
    let sink = Arc::new(JsonlTraceSink::new(dir.path(), TraceImages::Hash).unwrap());
    // GRM's prompt has three views per set (RoboTwin's cameras).
    let mut info = small_info();
    info.cameras.push(fare_proto::domain::CameraSpec {
        name: "cam_right_wrist".into(),
        height: 8,
        width: 10,
    });
    let r = rig_with_factory(info, s, factory.clone(), Some(sink));
    let id = r.open(3).await;
    let info = r.engine.info_clone();
    let steps = 8u64;
    let mut outs = Vec::new();
    for k in 0..steps {
        let obs = observation(&info, k, k as u8, None);
        outs.push(r.step(&id, obs).await.unwrap());
    }
    assert!(r.manager.shutdown(Duration::from_secs(10)).await);
    let lines = read_trace(&dir.path().join(&id).join("trace.jsonl")).unwrap();
    let reasons: Vec<String> = lines[2..2 + steps as usize - 1]
        .iter()
        .map(|l| l["progress"]["reason"].as_str().unwrap_or("").to_owned())
        .collect();
    // The breaker is open: no request reaches the endpoint any more.
    let breaker = factory
        .models()
        .backend(fare_progress::Role::Executed)
        .breaker()
        .unwrap();
    assert_eq!(breaker.state, "open", "{breaker:?} {reasons:?}");
    // Steps 1 and 2 wait for the client's own timeout (the failures the breaker counts);
    // every later step is answered at once by the open breaker.
    let slow = outs[1..]
        .iter()
        .filter(|o| o.timing.progress_ms >= 300.0)
        .count();
    assert!(slow <= 2, "{slow} slow steps: {reasons:?}");
    for (o, why) in outs[3..].iter().zip(&reasons[2..]) {
        assert!(why.contains("circuit open"), "{why}");
        assert!(o.timing.progress_ms < 300.0, "{}", o.timing.progress_ms);
    }
    // The server's deadline never cut a request short: each failure was the client's own.
    assert!(
        reasons
            .iter()
            .all(|r| !r.contains("timed out after 2000 ms")),
        "{reasons:?}"
    );
}

#[test]
fn progress_settings_that_cannot_fit_the_server_deadline_are_rejected() {
    let args = crate::config::ServeArgs::default();
    // The old defaults: 3 attempts x 8000 ms > 10000 ms.
    let text = "[progress]\nexecuted = \"openai\"\n[progress.openai]\ntimeout_ms = 8000\nmax_retries = 2\n";
    let e = Config::from_layers(Some(("f", text)), &args)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("config key progress.openai.timeout_ms:"),
        "{e}"
    );
    for k in [
        "max_retries",
        "backoff_max_ms",
        "max_retry_after_ms",
        "server.progress_timeout_ms",
    ] {
        assert!(e.contains(k), "{k} not named in {e}");
    }
    // A long Retry-After allowance counts too.
    let text = "[progress]\nimagined = \"openai\"\n[progress.openai]\nmax_retry_after_ms = 9000\n";
    assert!(Config::from_layers(Some(("f", text)), &args).is_err());
    // The defaults fit, for both roles, and so does the RoboTwin config.
    let text = "[progress]\nexecuted = \"openai\"\nimagined = \"openai\"\n";
    let c = Config::from_layers(Some(("f", text)), &args).unwrap();
    let pc = crate::config::progress_config(&c.progress).unwrap();
    match pc.executed {
        fare_progress::BackendConfig::Openai(o) => {
            assert!(
                o.worst_case_latency()
                    <= std::time::Duration::from_millis(c.server.progress_timeout_ms)
            );
        }
        other => panic!("{other:?}"),
    }
    // A progress backend that is not openai is not constrained.
    let text = "[server]\nprogress_timeout_ms = 1\n";
    assert!(Config::from_layers(Some(("f", text)), &args).is_ok());
}
