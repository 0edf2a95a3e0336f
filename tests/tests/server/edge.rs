//! The limits of the network edge, against a real `fare serve` (scripted engine).
//! Websocket: the connection cap refuses at once, a connection that sends nothing (or half a
//! request) is closed after the handshake timeout, an idle connection after the idle timeout,
//! a handshake from a web page (an `Origin` header) is refused unless allowed, and a frame of
//! nils is refused by the decoder's byte budget with the connection's error frame. gRPC: a
//! silent connection is closed after the handshake timeout, and one over the connection cap
//! at once while the open ones keep working.

use std::sync::Arc;
use std::time::{Duration, Instant};

use fare_server::auth::ApiKeyAuth;
use fare_server::testing::{small_info, ScriptedEngine};
use fare_tests::{scripted_progress, start};
use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

async fn server(
    tweak: impl FnOnce(&mut fare_server::config::Config),
) -> fare_server::server::RunningServer<ScriptedEngine> {
    let s = start(
        Arc::new(ScriptedEngine::new(small_info())),
        scripted_progress(),
        ApiKeyAuth::new(None),
        None,
        |c| {
            c.websocket.bind = "127.0.0.1:0".into();
            tweak(c);
        },
    )
    .await
    .unwrap();
    s.manager.wait_ready().await;
    s
}

/// Reads until the peer closes or `limit` passes; what was read, and whether it closed.
async fn read_until_closed(s: &mut TcpStream, limit: Duration) -> (Vec<u8>, bool) {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let end = tokio::time::Instant::now() + limit;
    loop {
        match tokio::time::timeout_at(end, s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return (got, true),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => return (got, false),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_cap_are_refused_at_once() {
    let s = server(|c| c.websocket.max_connections = 2).await;
    let addr = s.ws_addr.unwrap();
    let _a = TcpStream::connect(addr).await.unwrap();
    let _b = TcpStream::connect(addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut c = TcpStream::connect(addr).await.unwrap();
    let t0 = Instant::now();
    let (got, closed) = read_until_closed(&mut c, Duration::from_secs(5)).await;
    let text = String::from_utf8_lossy(&got);
    assert!(closed && text.starts_with("HTTP/1.1 503"), "{text:?}");
    assert!(text.contains("websocket.max_connections"), "{text}");
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    // A slot comes back when a connection goes.
    drop(_a);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (ws, _) = tokio_tungstenite::client_async(
        format!("ws://{addr}/").into_client_request().unwrap(),
        TcpStream::connect(addr).await.unwrap(),
    )
    .await
    .expect("a freed slot takes a new connection");
    drop(ws);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_half_open_and_idle_connections_are_closed() {
    let s = server(|c| {
        c.websocket.handshake_timeout_s = 1;
        c.websocket.idle_timeout_s = 1;
    })
    .await;
    let addr = s.ws_addr.unwrap();
    // Nothing at all.
    let mut silent = TcpStream::connect(addr).await.unwrap();
    let t0 = Instant::now();
    let (_, closed) = read_until_closed(&mut silent, Duration::from_secs(5)).await;
    assert!(closed, "a silent connection stayed open");
    let took = t0.elapsed();
    assert!(
        took >= Duration::from_millis(800) && took < Duration::from_secs(4),
        "{took:?}"
    );
    // Half a request.
    let mut half = TcpStream::connect(addr).await.unwrap();
    half.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let (_, closed) = read_until_closed(&mut half, Duration::from_secs(5)).await;
    assert!(closed, "a half-sent handshake stayed open");
    // A complete handshake, then silence: the metadata, then a close frame.
    let (mut ws, _) = tokio_tungstenite::client_async(
        format!("ws://{addr}/").into_client_request().unwrap(),
        TcpStream::connect(addr).await.unwrap(),
    )
    .await
    .unwrap();
    let first = ws.next().await.unwrap().unwrap();
    assert!(matches!(first, Message::Binary(_)), "{first:?}");
    let t0 = Instant::now();
    let next = tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .expect("the idle connection was closed");
    match next {
        Some(Ok(Message::Close(Some(f)))) => assert!(f.reason.contains("idle"), "{f:?}"),
        other => panic!("expected a close frame, got {other:?}"),
    }
    assert!(t0.elapsed() < Duration::from_secs(4));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_origins_are_refused_unless_allowed() {
    let s = server(|c| c.websocket.allowed_origins = vec!["https://lab.example".into()]).await;
    let addr = s.ws_addr.unwrap();
    let handshake = |origin: Option<&'static str>| async move {
        let mut req = format!("ws://{addr}/").into_client_request().unwrap();
        if let Some(o) = origin {
            req.headers_mut().insert("origin", o.parse().unwrap());
        }
        tokio_tungstenite::client_async(req, TcpStream::connect(addr).await.unwrap()).await
    };
    let e = handshake(Some("http://evil.example")).await.unwrap_err();
    assert!(e.to_string().contains("403"), "{e}");
    let (mut ok, _) = handshake(Some("https://lab.example/")).await.unwrap();
    assert!(matches!(
        ok.next().await.unwrap().unwrap(),
        Message::Binary(_)
    ));
    let (mut robot, _) = handshake(None).await.unwrap();
    assert!(matches!(
        robot.next().await.unwrap().unwrap(),
        Message::Binary(_)
    ));
    // Refused by default: the embedded config allows no origin.
    let d = server(|_| {}).await;
    let addr = d.ws_addr.unwrap();
    let mut req = format!("ws://{addr}/").into_client_request().unwrap();
    req.headers_mut()
        .insert("origin", "https://lab.example".parse().unwrap());
    let e = tokio_tungstenite::client_async(req, TcpStream::connect(addr).await.unwrap())
        .await
        .unwrap_err();
    assert!(e.to_string().contains("403"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_of_nils_is_refused_by_the_byte_budget() {
    let s = server(|_| {}).await;
    let addr = s.ws_addr.unwrap();
    let (mut ws, _) = tokio_tungstenite::client_async(
        format!("ws://{addr}/").into_client_request().unwrap(),
        TcpStream::connect(addr).await.unwrap(),
    )
    .await
    .unwrap();
    let _metadata = ws.next().await.unwrap().unwrap();
    let n = 1 << 20;
    let mut frame = vec![0xdd];
    frame.extend_from_slice(&(n as u32).to_be_bytes());
    frame.resize(5 + n, 0xc0);
    ws.send(Message::binary(frame)).await.unwrap();
    match ws.next().await.unwrap().unwrap() {
        Message::Text(t) => assert!(t.contains("decodes to more than"), "{t}"),
        other => panic!("expected the error frame, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_connections_are_capped_and_silent_ones_closed() {
    let s = server(|c| {
        c.server.max_connections = 2;
        c.server.handshake_timeout_s = 1;
    })
    .await;
    let addr = s.addr;
    // Silent: closed after the timeout, and its slot comes back.
    let mut silent = TcpStream::connect(addr).await.unwrap();
    let t0 = Instant::now();
    let (_, closed) = read_until_closed(&mut silent, Duration::from_secs(5)).await;
    assert!(closed, "a silent gRPC connection stayed open");
    assert!(
        t0.elapsed() >= Duration::from_millis(800),
        "{:?}",
        t0.elapsed()
    );
    // Two working channels fill the cap.
    let mut a = fare_tests::connect(addr).await.unwrap();
    let mut b = fare_tests::connect(addr).await.unwrap();
    a.server_info().await;
    b.server_info().await;
    // A third connection is closed at once, before it is read.
    let mut third = TcpStream::connect(addr).await.unwrap();
    let _ = third.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").await;
    let t0 = Instant::now();
    let (got, closed) = read_until_closed(&mut third, Duration::from_secs(5)).await;
    assert!(closed && got.is_empty(), "{got:?}");
    assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
    // The open ones keep working.
    a.server_info().await;
    b.server_info().await;
}
