//! Malformed requests: each is a 4xx whose message names the field at fault, and the
//! server still answers good requests afterwards.

use std::io::Write as _;

use fare_grm::{score_text, ServeOptions};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

use crate::support::{
    self, chat_request, content, error_message, http, json_answer, post_chat, HopImages, Server,
    MODEL_ID,
};

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// A PNG that declares `w`×`h` RGB pixels and holds a few bytes of them.
fn png_header_only(w: u32, h: u32) -> Vec<u8> {
    let mut out = vec![137, 80, 78, 71, 13, 10, 26, 10];
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    png_chunk(&mut out, b"IHDR", &ihdr);
    png_chunk(&mut out, b"IDAT", &[0x78, 0x9c, 0x63, 0x00, 0x00]);
    png_chunk(&mut out, b"IEND", &[]);
    out
}

fn data_url(mime: &str, bytes: &[u8]) -> String {
    use base64::Engine as _;
    format!(
        "data:{mime};base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    )
}

/// The good request with image `i`'s URL replaced.
fn with_image(i: usize, url: &str) -> Value {
    let mut urls = HopImages::sample().png_urls();
    urls[i] = url.to_owned();
    chat_request(MODEL_ID, &urls)
}

/// The good request, edited.
fn edited(edit: impl FnOnce(&mut Value)) -> Value {
    let mut v = HopImages::sample().request();
    edit(&mut v);
    v
}

async fn assert_good(server: &Server, expected: &str) {
    let (status, v) = post_chat(server, HopImages::sample().request().to_string()).await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(content(&v), expected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_requests_are_refused_by_field() {
    let model = support::model(3);
    let server = Server::start(model.clone(), ServeOptions::default()).await;
    let hop = HopImages::sample();
    let expected = score_text(model.hop(&hop.start, &hop.before, &hop.after).unwrap().hop);
    assert_good(&server, &expected).await;

    let seven = {
        let mut urls = hop.png_urls();
        urls.pop();
        chat_request(MODEL_ID, &urls)
    };
    let nine = {
        let mut urls = hop.png_urls();
        urls.push(urls[0].clone());
        chat_request(MODEL_ID, &urls)
    };
    let cases: Vec<(&str, Vec<u8>, u16, &str)> = vec![
        ("not JSON", b"{not json".to_vec(), 400, "body: not valid JSON"),
        ("not an object", b"[1, 2]".to_vec(), 400, "body: expected a JSON object"),
        (
            "no model",
            json!({"messages": []}).to_string().into_bytes(),
            400,
            "model: missing",
        ),
        (
            "missing messages",
            json!({"model": MODEL_ID}).to_string().into_bytes(),
            400,
            "messages: missing",
        ),
        (
            "empty messages",
            json!({"model": MODEL_ID, "messages": []}).to_string().into_bytes(),
            400,
            "messages: empty",
        ),
        (
            "string content",
            json!({"model": MODEL_ID, "messages": [{"role": "user", "content": "hi"}]})
                .to_string()
                .into_bytes(),
            400,
            "messages[0].content: expected 8 images",
        ),
        (
            "7 images",
            seven.to_string().into_bytes(),
            400,
            "messages[0].content: expected 8 images (reference start, reference end, then BEFORE and AFTER each front, left wrist, right wrist), found 7",
        ),
        (
            "9 images",
            nine.to_string().into_bytes(),
            400,
            "messages[0].content: expected 8 images",
        ),
        (
            "a remote URL",
            with_image(3, "https://example.com/a.png").to_string().into_bytes(),
            400,
            "messages[0].content[7].image_url.url: not a base64 data URL",
        ),
        (
            "bad base64",
            with_image(2, "data:image/png;base64,@@@@").to_string().into_bytes(),
            400,
            "messages[0].content[5].image_url.url: bad base64",
        ),
        (
            "not an image",
            with_image(0, &data_url("image/jpeg", b"hello world"))
                .to_string()
                .into_bytes(),
            400,
            "messages[0].content[1].image_url.url: not a JPEG or PNG image (the reference start image)",
        ),
        (
            "a gif media type",
            with_image(6, "data:image/gif;base64,R0lGODlh").to_string().into_bytes(),
            400,
            "messages[0].content[13].image_url.url: unsupported media type \"image/gif\"",
        ),
        (
            "a 10000x10000 PNG",
            with_image(4, &data_url("image/png", &png_header_only(10_000, 10_000)))
                .to_string()
                .into_bytes(),
            400,
            "messages[0].content[9].image_url.url: a 10000x10000 image exceeds the limit of 4096x4096 (the BEFORE right wrist image)",
        ),
        (
            "a truncated PNG",
            with_image(7, &data_url("image/png", &png_header_only(64, 64)))
                .to_string()
                .into_bytes(),
            400,
            "messages[0].content[15].image_url.url: not a valid PNG image",
        ),
        (
            "an unknown part type",
            edited(|v| v["messages"][0]["content"][2] = json!({"type": "input_audio"}))
                .to_string()
                .into_bytes(),
            400,
            "messages[0].content[2].type: unsupported content part type \"input_audio\"",
        ),
        (
            "an image part without url",
            edited(|v| v["messages"][0]["content"][3] = json!({"type": "image_url", "image_url": {}}))
                .to_string()
                .into_bytes(),
            400,
            "messages[0].content[3].image_url.url: missing",
        ),
        (
            "a message without role",
            edited(|v| {
                v["messages"][0].as_object_mut().unwrap().remove("role");
            })
            .to_string()
            .into_bytes(),
            400,
            "messages[0].role: missing",
        ),
        (
            "streaming",
            edited(|v| v["stream"] = json!(true)).to_string().into_bytes(),
            400,
            "stream: streaming is not supported",
        ),
        (
            "a string temperature",
            edited(|v| v["temperature"] = json!("hot")).to_string().into_bytes(),
            400,
            "temperature: expected a number",
        ),
        (
            "zero max_tokens",
            edited(|v| v["max_tokens"] = json!(0)).to_string().into_bytes(),
            400,
            "max_tokens: expected a positive integer",
        ),
        (
            "wrong model",
            edited(|v| v["model"] = json!("gpt-4o")).to_string().into_bytes(),
            404,
            "model: the model `gpt-4o` does not exist",
        ),
    ];
    for (name, body, status, message) in cases {
        let (got, v) = post_chat(&server, body).await;
        assert_eq!(got, status, "{name}: {v}");
        let msg = error_message(&v);
        assert!(
            msg.starts_with(message),
            "{name}: {msg:?} does not start with {message:?}"
        );
        if status == 404 {
            assert_eq!(v["error"]["code"], "model_not_found", "{name}: {v}");
        }
    }

    // Wrong method, wrong path.
    let resp = http()
        .get(server.url("/v1/chat/completions"))
        .send()
        .await
        .unwrap();
    let (status, v) = json_answer(resp).await;
    assert_eq!(status, 405, "{v}");
    assert!(
        error_message(&v).starts_with("method: GET is not allowed"),
        "{v}"
    );
    let resp = http()
        .post(server.url("/v2/complete"))
        .send()
        .await
        .unwrap();
    let (status, v) = json_answer(resp).await;
    assert_eq!(status, 404, "{v}");
    assert!(
        error_message(&v).starts_with("path: no route for POST /v2/complete"),
        "{v}"
    );
    let resp = http()
        .get(server.url("/v1/models/other"))
        .send()
        .await
        .unwrap();
    let (status, v) = json_answer(resp).await;
    assert_eq!(
        (status, v["error"]["code"].as_str()),
        (404, Some("model_not_found"))
    );

    // A body over the default 8 MiB, with a Content-Length.
    let big = vec![b' '; 9 << 20];
    let (status, v) = post_chat(&server, big).await;
    assert_eq!(status, 413, "{v}");
    assert!(
        error_message(&v).starts_with("body: the request body exceeds the limit of 8388608 bytes"),
        "{v}"
    );

    assert_good(&server, &expected).await;

    // The other routes.
    let models = get_json(server.url("/v1/models")).await;
    assert_eq!(models["object"], "list");
    assert_eq!(models["data"][0]["id"], MODEL_ID);
    assert_eq!(models["data"][0]["object"], "model");
    assert_eq!(models["data"][0]["owned_by"], "fare");
    let one = get_json(server.url(&format!("/v1/models/{MODEL_ID}"))).await;
    assert_eq!(one["id"], MODEL_ID);
    let health = http().get(server.url("/health")).send().await.unwrap();
    assert_eq!(health.status().as_u16(), 200);
    assert_eq!(health.text().await.unwrap(), "ok");
    server.shutdown().await;
}

/// GET `url`: its JSON answer, which must be a success.
async fn get_json(url: String) -> Value {
    let (status, v) = json_answer(http().get(url).send().await.unwrap()).await;
    assert_eq!(status, 200, "{v}");
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunked_body_over_the_limit_is_413() {
    let model = support::model(5);
    let limit = 256 << 10;
    let server = Server::start(
        model.clone(),
        ServeOptions {
            max_request_bytes: limit,
            ..ServeOptions::default()
        },
    )
    .await;
    // Chunked transfer encoding: no Content-Length to refuse up front.
    let mut stream = tokio::net::TcpStream::connect(server.addr()).await.unwrap();
    let mut req = Vec::new();
    write!(
        req,
        "POST /v1/chat/completions HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n\
         Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let chunk = vec![b' '; 16 << 10];
    for _ in 0..(2 * limit / chunk.len()) {
        write!(req, "{:x}\r\n", chunk.len()).unwrap();
        req.extend_from_slice(&chunk);
        req.extend_from_slice(b"\r\n");
    }
    req.extend_from_slice(b"0\r\n\r\n");
    // A failed write (the server gave up) still leaves its answer to read.
    let _ = stream.write_all(&req).await;
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer).await;
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    let body = answer.split("\r\n\r\n").nth(1).unwrap_or_default();
    let v: Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {answer}"));
    assert_eq!(v["error"]["code"], "request_too_large");
    assert!(
        error_message(&v).starts_with(&format!(
            "body: the request body exceeds the limit of {limit} bytes"
        )),
        "{v}"
    );

    let hop = HopImages::sample();
    let body = hop.request().to_string();
    assert!(
        body.len() < limit,
        "the good request is {} bytes",
        body.len()
    );
    let expected = score_text(model.hop(&hop.start, &hop.before, &hop.after).unwrap().hop);
    assert_good(&server, &expected).await;
    server.shutdown().await;
}
