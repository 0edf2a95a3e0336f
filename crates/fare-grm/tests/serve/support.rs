//! What the suites share: model folders, a running server, an HTTP client, images and
//! hand-made chat requests.

use std::collections::HashMap;
use std::io::Cursor;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use base64::Engine as _;
use candle_core::Tensor;
use fare_grm::{serve, GrmConfig, GrmModel, ServeOptions};
use image::{ImageFormat, Rgb, RgbImage};
use serde_json::{json, Value};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// The model id the servers use.
pub const MODEL_ID: &str = "fare-grm-sim";

/// Deterministic weights for `cfg` from `seed`.
pub fn random_tensors(cfg: &GrmConfig, seed: u64) -> HashMap<String, Tensor> {
    fare_grm::model::random_tensors(cfg, seed)
}

/// Write `config` (as JSON) and `tensors` into `dir`.
pub fn write_folder(dir: &Path, config: &Value, tensors: &HashMap<String, Tensor>) {
    std::fs::write(dir.join("config.json"), config.to_string()).unwrap();
    candle_core::safetensors::save(tensors, dir.join("model.safetensors")).unwrap();
}

/// A model folder of the default config with random weights from `seed`.
pub fn model_folder(seed: u64) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let cfg = GrmConfig::default();
    write_folder(
        dir.path(),
        &serde_json::to_value(&cfg).unwrap(),
        &random_tensors(&cfg, seed),
    );
    dir
}

/// A loaded random model (its folder is gone once loaded).
pub fn model(seed: u64) -> Arc<GrmModel> {
    let dir = model_folder(seed);
    Arc::new(GrmModel::load(dir.path()).unwrap())
}

/// A server on 127.0.0.1:0; shut down when dropped.
pub struct Server {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<std::io::Result<()>>,
}

impl Server {
    pub async fn start(model: Arc<GrmModel>, opts: ServeOptions) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(serve(model, opts, listener, async {
            let _ = rx.await;
        }));
        Server {
            addr,
            stop: Some(tx),
            task,
        }
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://127.0.0.1:PORT/v1`.
    pub fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// Stop and wait for the server to finish.
    pub async fn shutdown(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        (&mut self.task).await.unwrap().unwrap();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }
}

/// A plain HTTP client.
pub fn http() -> reqwest::Client {
    // reqwest is built without a bundled crypto provider (as in fare-progress).
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    reqwest::Client::new()
}

/// POST `body` to the server's chat endpoint: the status and the JSON answer.
pub async fn post_chat(server: &Server, body: impl Into<reqwest::Body>) -> (u16, Value) {
    post_to(server.url("/v1/chat/completions"), body).await
}

/// POST `body` as JSON to `url`: the status and the JSON answer.
pub async fn post_to(url: String, body: impl Into<reqwest::Body>) -> (u16, Value) {
    let resp = http()
        .post(url)
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    json_answer(resp).await
}

/// The status and the JSON body of `resp`.
pub async fn json_answer(resp: reqwest::Response) -> (u16, Value) {
    let status = resp.status().as_u16();
    let bytes = resp.bytes().await.unwrap();
    let v = serde_json::from_slice(&bytes).unwrap_or_else(|e| {
        panic!(
            "answer is not JSON ({e}): {:?}",
            String::from_utf8_lossy(&bytes)
        )
    });
    (status, v)
}

/// `error.message` of an error answer, after checking its shape.
pub fn error_message(v: &Value) -> &str {
    assert!(v["error"]["type"].as_str().is_some(), "{v}");
    assert!(v["error"].get("code").is_some(), "{v}");
    v["error"]["message"]
        .as_str()
        .unwrap_or_else(|| panic!("{v}"))
}

/// A `w`×`h` gradient tinted by `c`.
pub fn image(w: u32, h: u32, c: [u8; 3]) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            c[0].wrapping_add((x * 3) as u8),
            c[1].wrapping_add((y * 5) as u8),
            c[2].wrapping_add(((x + y) * 2) as u8),
        ])
    })
}

/// Front, left wrist, right wrist at these sizes, tinted by `c`.
pub fn views(front: (u32, u32), wrist: (u32, u32), c: u8) -> [RgbImage; 3] {
    [
        image(front.0, front.1, [c, 40, 80]),
        image(wrist.0, wrist.1, [200, c, 30]),
        image(wrist.0, wrist.1, [10, 250 - c / 2, c]),
    ]
}

/// A PNG data URL of `img`.
pub fn png_url(img: &RgbImage) -> String {
    let mut bytes = Vec::new();
    img.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
        .unwrap();
    format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    )
}

/// A chat request of `model` with these image URLs, each after a label line (content
/// index of image i: 2·i + 1).
pub fn chat_request(model: &str, urls: &[String]) -> Value {
    let mut content = Vec::new();
    for (i, url) in urls.iter().enumerate() {
        let text = if i == 0 {
            "<Task>\npick up the cube\nREFERENCE START:".to_owned()
        } else {
            format!("image {i}:")
        };
        content.push(json!({"type": "text", "text": text}));
        content.push(json!({"type": "image_url", "image_url": {"url": url}}));
    }
    content.push(json!({"type": "text", "text": "Answer with <score>."}));
    json!({
        "model": model,
        "messages": [{"role": "user", "content": content}],
        "temperature": 0.0,
        "max_tokens": 16
    })
}

/// The images of one hop.
pub struct HopImages {
    pub start: RgbImage,
    pub end: RgbImage,
    pub before: [RgbImage; 3],
    pub after: [RgbImage; 3],
}

impl HopImages {
    /// Model-sized images (64×64 front, 32×32 wrists).
    pub fn sample() -> Self {
        HopImages {
            start: views((64, 64), (32, 32), 0)[0].clone(),
            end: RgbImage::from_pixel(64, 64, Rgb([255, 255, 255])),
            before: views((64, 64), (32, 32), 60),
            after: views((64, 64), (32, 32), 180),
        }
    }

    /// The eight images in GRM order.
    pub fn ordered(&self) -> Vec<&RgbImage> {
        let mut v = vec![&self.start, &self.end];
        v.extend(self.before.iter());
        v.extend(self.after.iter());
        v
    }

    /// The eight PNG data URLs.
    pub fn png_urls(&self) -> Vec<String> {
        self.ordered().into_iter().map(png_url).collect()
    }

    /// A valid PNG request for `MODEL_ID`.
    pub fn request(&self) -> Value {
        chat_request(MODEL_ID, &self.png_urls())
    }
}

/// `choices[0].message.content` of a completion.
pub fn content(v: &Value) -> &str {
    v["choices"][0]["message"]["content"]
        .as_str()
        .unwrap_or_else(|| panic!("{v}"))
}
