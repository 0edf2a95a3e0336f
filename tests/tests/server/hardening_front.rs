//! End-to-end tests of the server's front end against hostile or unlucky clients, over real
//! gRPC on 127.0.0.1:0: cancelled CreateSession calls, requests over the message limit,
//! header lists over the limit, long ids, the API-key header forms and TLS.
//!
//! Sessions run on the TEST DOUBLES of `fare_server::testing` (ScriptedEngine and friends):
//! these tests check the transport and the admission plumbing, not a model.

use std::sync::Arc;
use std::time::Duration;

use fare_proto::v1;
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_server::auth::ApiKeyAuth;
use fare_server::engine::Engine;
use fare_server::testing::{small_info, HeldSink, ScriptedEngine};
use fare_server::trace::TraceSink;
use fare_tests::{
    connect, create, observation, scripted_progress as scripted, start, start_scripted,
};
use tokio_stream::StreamExt;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use tonic::{Code, Request};

/// Polls `cond` every 10 ms for at most 10 s (a generous bound: it only guards a hang).
async fn eventually(what: &str, mut cond: impl FnMut() -> bool) {
    for _ in 0..1000 {
        if cond() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("timed out waiting for {what}");
}

#[tokio::test]
async fn create_session_calls_cut_by_their_deadline_free_their_slots() {
    let sink = Arc::new(HeldSink::default());
    let _release = sink.release_on_drop();
    let server = start(
        Arc::new(ScriptedEngine::new(small_info())),
        scripted(),
        ApiKeyAuth::new(None),
        Some(sink.clone() as Arc<dyn TraceSink>),
        |c| c.server.max_sessions = 4,
    )
    .await
    .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    server.manager.wait_ready().await;
    // One busy session, then creates whose deadline expires while they open.
    c.fare.create_session(create("busy", 0)).await.unwrap();
    sink.hold(true);
    for seed in 1..=12 {
        let mut req = Request::new(create("cut short", seed));
        req.set_timeout(Duration::from_millis(40));
        let e = c.fare.create_session(req).await.unwrap_err();
        // The deadline (or, in the race with the server's clean-up, the limit).
        assert!(
            matches!(
                e.code(),
                Code::DeadlineExceeded | Code::Cancelled | Code::ResourceExhausted
            ),
            "{e:?}"
        );
    }
    assert!(sink.entered() >= 4);
    eventually("the cancelled creates to release their slots", || {
        server.manager.opening() == 0
    })
    .await;
    sink.hold(false);
    // All three free slots are usable, and the limit still holds.
    for seed in 20..23 {
        c.fare
            .create_session(create("after", seed))
            .await
            .unwrap_or_else(|e| panic!("slot {seed} leaked: {e:?}"));
    }
    let e = c.fare.create_session(create("over", 30)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert_eq!(server.manager.len(), 4);
    server.shutdown().await.unwrap();
}

const LIMIT: usize = 64 * 1024;

#[tokio::test]
async fn a_request_over_the_message_limit_is_resource_exhausted() {
    let server = start(
        Arc::new(ScriptedEngine::new(small_info())),
        scripted(),
        ApiKeyAuth::new(None),
        None,
        |c| c.server.max_message_bytes = LIMIT,
    )
    .await
    .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    server.manager.wait_ready().await;
    let info = server.manager.engine().info().clone();
    let id = c.open("lift", 1).await.session_id;
    let big = |h: u32| v1::Image {
        width: h,
        height: h,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data: vec![7; (h * h * 3) as usize],
    };
    // Unary Step.
    let mut obs = observation(&info, 0, 3, None);
    obs.keyframes[0].views[0] = big(200);
    let e = c
        .fare
        .step(v1::StepRequest {
            session_id: id.clone(),
            observation: Some(obs.clone()),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("server.max_message_bytes"), "{e:?}");
    // Unary CreateSession with a big goal.
    let mut req = create("lift", 2);
    req.goal = Some(v1::Keyframe {
        views: vec![big(200)],
        capture_time_s: 0.0,
    });
    let e = c.fare.create_session(req).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    // A stream turn.
    let turns = tokio_stream::iter(vec![v1::StreamSessionRequest {
        session_id: id.clone(),
        observation: Some(obs),
    }]);
    let mut replies = c.fare.stream_session(turns).await.unwrap().into_inner();
    let e = replies.next().await.unwrap().unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    // Nothing was queued; the session and the connection still work.
    let out = c
        .fare
        .step(v1::StepRequest {
            session_id: id.clone(),
            observation: Some(observation(&info, 0, 3, None)),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(out.chunk_index, 0);
    server.shutdown().await.unwrap();
}

/// A header value of `n` bytes that HPACK's Huffman code cannot shrink much.
fn header_value(n: usize) -> tonic::metadata::MetadataValue<tonic::metadata::Ascii> {
    let v: String = (0..n)
        .map(|i| char::from(b'a' + ((i * 7919) % 26) as u8))
        .collect();
    v.parse().unwrap()
}

#[tokio::test]
async fn header_lists_over_the_limit_fail_the_call_not_the_server() {
    let server = start_scripted(ApiKeyAuth::new(None)).await.unwrap();
    server.manager.wait_ready().await;
    let info = server.manager.engine().info().clone();
    let limit = fare_server::server::MAX_HEADER_LIST_BYTES as usize;
    let mut c = connect(server.addr).await.unwrap();
    let id = c.open("lift", 1).await.session_id;
    // A stream open on the same connection throughout.
    let (turns, rx) = tokio::sync::mpsc::channel(2);
    let mut replies = c
        .fare
        .stream_session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let turn = |k: u64| {
        let turns = turns.clone();
        let obs = observation(&info, k, 5, Some(0.1));
        let id = id.clone();
        async move {
            turns
                .send(v1::StreamSessionRequest {
                    session_id: id,
                    observation: Some(obs),
                })
                .await
                .unwrap();
        }
    };
    turn(0).await;
    assert_eq!(replies.next().await.unwrap().unwrap().chunk_index, 0);

    // Just under the limit: served.
    let mut req = Request::new(v1::GetServerInfoRequest {});
    req.metadata_mut()
        .insert("x-pad", header_value(limit - 1000));
    c.fare.get_server_info(req).await.unwrap();
    // Over the limit, up to 4x it (h2's abuse bound), in one header or many: h2 answers
    // that stream with HTTP 431 and the connection stays (the open stream goes on).
    let one = {
        let mut req = Request::new(v1::GetServerInfoRequest {});
        req.metadata_mut()
            .insert("x-pad", header_value(limit + 4000));
        req
    };
    let many = {
        let mut req = Request::new(v1::GetServerInfoRequest {});
        for i in 0..(2 * limit / 1000) {
            let key: tonic::metadata::MetadataKey<_> = format!("x-pad-{i}").parse().unwrap();
            req.metadata_mut().insert(key, header_value(1000));
        }
        req
    };
    for req in [one, many] {
        let e = c.fare.get_server_info(req).await.unwrap_err();
        assert!(e.message().contains("431"), "{e:?}");
    }
    turn(1).await;
    assert_eq!(replies.next().await.unwrap().unwrap().chunk_index, 1);

    // Beyond 4x the limit h2 closes the connection (GOAWAY ENHANCE_YOUR_CALM, see the
    // README): the call fails; the server, the session and new connections are fine.
    let mut req = Request::new(v1::GetServerInfoRequest {});
    req.metadata_mut().insert("x-pad", header_value(5 * limit));
    c.fare.get_server_info(req).await.unwrap_err();
    let mut c = connect(server.addr).await.unwrap();
    assert_eq!(c.session(&id).await.next_chunk_index, 2);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn long_ids_are_invalid_argument_and_never_echoed() {
    let server = start_scripted(ApiKeyAuth::new(None)).await.unwrap();
    server.manager.wait_ready().await;
    let info = server.manager.engine().info().clone();
    // A client with tonic's default limits.
    let channel = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut c = WorldActionServiceClient::new(channel);
    let huge = "z".repeat(20_000);
    let e = c
        .step(v1::StepRequest {
            session_id: huge.clone(),
            observation: Some(observation(&info, 0, 1, None)),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e
        .message()
        .starts_with("session_id: must be at most 128 bytes"));
    for e in [
        c.get_session(v1::GetSessionRequest {
            session_id: huge.clone(),
        })
        .await
        .unwrap_err(),
        c.close_session(v1::CloseSessionRequest {
            session_id: huge.clone(),
        })
        .await
        .unwrap_err(),
    ] {
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    }
    let turns = tokio_stream::iter(vec![v1::StreamSessionRequest {
        session_id: huge,
        observation: Some(observation(&info, 0, 1, None)),
    }]);
    let mut replies = c.stream_session(turns).await.unwrap().into_inner();
    let e = replies.next().await.unwrap().unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    // At the bound: NOT_FOUND, the id shortened.
    let at = "y".repeat(128);
    let e = c
        .get_session(v1::GetSessionRequest {
            session_id: at.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert!(!e.message().contains(&at));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn the_api_key_travels_in_any_accepted_form() {
    let server = start_scripted(ApiKeyAuth::new(Some("k3y".into())))
        .await
        .unwrap();
    let mut c = connect(server.addr).await.unwrap();
    for (header, value, ok) in [
        ("authorization", "Bearer k3y", true),
        ("authorization", "bearer k3y", true),
        ("authorization", "Api-Key k3y", true),
        ("authorization", "api-key k3y", true),
        ("x-api-key", "k3y", true),
        ("authorization", "Basic k3y", false),
        ("authorization", "Bearer k3yy", false),
        ("x-api-key", "k3", false),
    ] {
        let mut req = Request::new(v1::GetServerInfoRequest {});
        req.metadata_mut().insert(header, value.parse().unwrap());
        let r = c.fare.get_server_info(req).await;
        match (ok, r) {
            (true, Ok(_)) => {}
            (false, Err(e)) => assert_eq!(e.code(), Code::Unauthenticated),
            (ok, r) => panic!("{header}: {value}: expected ok={ok}, got {r:?}"),
        }
    }
    server.shutdown().await.unwrap();
}

struct TlsFiles {
    _dir: tempfile::TempDir,
    cert: std::path::PathBuf,
    key: std::path::PathBuf,
    ca_pem: String,
}

/// A self-signed certificate for `localhost` and 127.0.0.1, made now.
fn tls_files() -> TlsFiles {
    let made =
        rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cert = dir.path().join("cert.pem");
    let key = dir.path().join("key.pem");
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.signing_key.serialize_pem()).unwrap();
    TlsFiles {
        _dir: dir,
        cert,
        key,
        ca_pem: made.cert.pem(),
    }
}

#[tokio::test]
async fn tls_serves_a_client_that_trusts_the_certificate_and_refuses_plaintext() {
    let files = tls_files();
    let server = start_tls(files.cert.clone(), files.key.clone())
        .await
        .unwrap();
    let port = server.addr.port();
    let mut tls = client(port, Some(Certificate::from_pem(&files.ca_pem)))
        .await
        .unwrap();
    let info = tls
        .get_server_info(v1::GetServerInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.cameras.len(), 2);

    // Plaintext to the TLS port: the call fails (the connection may fail first).
    let plain = async {
        client(port, None)
            .await?
            .get_server_info(v1::GetServerInfoRequest {})
            .await?;
        anyhow::Ok(())
    };
    let r = tokio::time::timeout(Duration::from_secs(20), plain)
        .await
        .expect("a plaintext client gets an answer, not a hang");
    assert!(r.is_err(), "a plaintext client must not be served");

    // A client that does not trust the certificate fails too.
    let other = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
    let untrusted = async {
        client(port, Some(Certificate::from_pem(other.cert.pem())))
            .await?
            .get_server_info(v1::GetServerInfoRequest {})
            .await?;
        anyhow::Ok(())
    };
    assert!(untrusted.await.is_err());

    // The TLS client still works after both.
    tls.get_server_info(v1::GetServerInfoRequest {})
        .await
        .unwrap();
    server.shutdown().await.unwrap();
}

/// A client of 127.0.0.1:`port`: over TLS for "localhost", trusting `ca`, or in plaintext
/// (`None`).
async fn client(
    port: u16,
    ca: Option<Certificate>,
) -> anyhow::Result<WorldActionServiceClient<Channel>> {
    let endpoint = match ca {
        Some(ca) => Channel::from_shared(format!("https://127.0.0.1:{port}"))?.tls_config(
            ClientTlsConfig::new()
                .ca_certificate(ca)
                .domain_name("localhost"),
        )?,
        None => Channel::from_shared(format!("http://127.0.0.1:{port}"))?,
    };
    Ok(WorldActionServiceClient::new(endpoint.connect().await?))
}

#[tokio::test]
async fn bad_tls_files_stop_the_start_naming_the_key() {
    let files = tls_files();
    let garbage = files._dir.path().join("garbage.pem");
    std::fs::write(&garbage, "not a pem file\n").unwrap();
    let missing = files._dir.path().join("missing.pem");
    // Which of the two files is bad, what it is instead, and what the error says of it.
    let cases = [
        ("cert", missing.clone(), "cannot read"),
        ("key", missing, "cannot read"),
        ("cert", garbage.clone(), "no PEM certificate"),
        ("key", garbage, "no usable PEM private key"),
        // A certificate file given as the key.
        ("key", files.cert.clone(), ""),
    ];
    for (bad, file, detail) in cases {
        let (cert, key) = match bad {
            "cert" => (file, files.key.clone()),
            _ => (files.cert.clone(), file),
        };
        let want = format!("config key server.tls.{bad}: {detail}");
        let want = want.trim_end();
        let e = tls_start_error(cert, key).await;
        assert!(e.contains(want), "want {want:?}, got {e:?}");
    }
}

/// Starts a scripted server with `cert` and `key` as its TLS files; the start must fail,
/// and this is its error.
async fn tls_start_error(cert: std::path::PathBuf, key: std::path::PathBuf) -> String {
    start_tls(cert, key)
        .await
        .expect_err("the start must fail")
        .to_string()
}

/// Starts a scripted server with `cert` and `key` as its TLS files.
async fn start_tls(
    cert: std::path::PathBuf,
    key: std::path::PathBuf,
) -> anyhow::Result<fare_server::server::RunningServer<ScriptedEngine>> {
    start(
        Arc::new(ScriptedEngine::new(small_info())),
        scripted(),
        ApiKeyAuth::new(None),
        None,
        move |c| {
            c.server.tls.cert = cert;
            c.server.tls.key = key;
        },
    )
    .await
}

/// A key that is not the certificate's: rustls refuses the pair at start-up.
#[tokio::test]
async fn a_key_that_does_not_match_the_certificate_stops_the_start() {
    let files = tls_files();
    let other = rcgen::KeyPair::generate().unwrap();
    let wrong = files._dir.path().join("wrong-key.pem");
    std::fs::write(&wrong, other.serialize_pem()).unwrap();
    let e = tls_start_error(files.cert.clone(), wrong).await;
    assert!(e.contains("config key server.tls"), "{e}");
}
