//! A plain gRPC client of a fare server: the connection with what the server says about
//! itself (cameras, action layout, chunk layout), views encoded for the wire, and the short
//! names of the decision record's fields. `fare demo` runs on it, and so do the lab's
//! simulated robot and benchmarks (crate `fare-lab`).

use std::io::Cursor;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use fare_proto::v1::world_action_service_client::WorldActionServiceClient;
use fare_proto::v1::{self, Hypothesis, TriggerReason};
use image::RgbImage;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Request, Streaming};

/// Seconds per action step of the demo robots (25 Hz control), for capture times.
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

/// One keyframe: the views in the server's camera order, captured at `t` seconds.
pub fn keyframe(views: &[RgbImage], t: f64, enc: WireEncoding) -> Result<v1::Keyframe> {
    Ok(v1::Keyframe {
        views: views
            .iter()
            .map(|v| encode_view(v, enc))
            .collect::<Result<_>>()?,
        capture_time_s: t,
    })
}

/// The server address as a URI: a bare host:port gets `http://`.
pub fn endpoint(server: &str) -> String {
    if server.contains("://") {
        server.to_owned()
    } else {
        format!("http://{server}")
    }
}

/// A connected client with what the server said about itself. A clone shares the
/// connection (tonic multiplexes the calls of its clones over it).
#[derive(Clone)]
pub struct Client {
    /// The generated gRPC client (requests built with [`Client::request`] carry the key).
    pub grpc: WorldActionServiceClient<Channel>,
    api_key: Option<String>,
    /// GetServerInfo's answer.
    pub info: v1::ServerInfo,
    /// Camera sizes (height, width), in the server's view order.
    pub cameras: Vec<(u32, u32)>,
    /// Action channels per step.
    pub channels: usize,
    /// Keyframes per chunk (the default capture count).
    pub keyframes_per_chunk: usize,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("cameras", &self.cameras)
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

impl Client {
    /// Connects to `server` (a bare host:port gets `http://`) and reads its layout.
    pub async fn connect(server: &str, api_key: Option<String>) -> Result<Self> {
        let addr = endpoint(server);
        let channel = Channel::from_shared(addr.clone())
            .with_context(|| format!("bad server address {addr}"))?
            .connect_timeout(Duration::from_secs(10))
            .connect()
            .await
            .with_context(|| format!("cannot connect to {addr} (is `fare serve` running?)"))?;
        let mut grpc = WorldActionServiceClient::new(channel)
            .max_decoding_message_size(usize::MAX)
            .max_encoding_message_size(usize::MAX);
        let info = grpc
            .get_server_info(with_key(v1::GetServerInfoRequest {}, &api_key)?)
            .await
            .context("GetServerInfo")?
            .into_inner();
        let layout = info.action_layout.clone().unwrap_or_default();
        let chunk = info.chunk.unwrap_or_default();
        if chunk.actions_per_chunk == 0 || chunk.keyframes_per_chunk == 0 {
            bail!("the server reports an empty chunk layout");
        }
        if info.cameras.is_empty() || layout.channels.is_empty() {
            bail!("the server reports no cameras or no action channels");
        }
        Ok(Self {
            cameras: info.cameras.iter().map(|c| (c.height, c.width)).collect(),
            channels: layout.channels.len(),
            keyframes_per_chunk: chunk.keyframes_per_chunk as usize,
            grpc,
            api_key,
            info,
        })
    }

    /// `msg` as a request carrying the API key, if there is one.
    pub fn request<T>(&self, msg: T) -> Result<Request<T>> {
        with_key(msg, &self.api_key)
    }

    /// Opens a session.
    pub async fn create_session(
        &mut self,
        req: v1::CreateSessionRequest,
    ) -> Result<v1::SessionInfo> {
        let req = self.request(req)?;
        Ok(self
            .grpc
            .create_session(req)
            .await
            .context("CreateSession")?
            .into_inner())
    }

    /// Closes session `session_id`; its final state.
    pub async fn close_session(&mut self, session_id: &str) -> Result<v1::SessionInfo> {
        let req = self.request(v1::CloseSessionRequest {
            session_id: session_id.to_owned(),
        })?;
        Ok(self
            .grpc
            .close_session(req)
            .await
            .context("CloseSession")?
            .into_inner()
            .session
            .unwrap_or_default())
    }

    /// One line on what the server serves: cameras, chunk layout, model.
    pub fn describe(&self) -> String {
        let info = &self.info;
        let chunk = info.chunk.unwrap_or_default();
        let cameras: Vec<String> = info
            .cameras
            .iter()
            .map(|c| format!("{} {}x{}", c.name, c.height, c.width))
            .collect();
        format!(
            "{} cameras ({}), {} actions x {} channels per chunk, {} keyframes per chunk, model {}",
            self.cameras.len(),
            cameras.join(", "),
            chunk.actions_per_chunk,
            self.channels,
            chunk.keyframes_per_chunk,
            info.model.as_ref().map_or("?".into(), |m| m.source.clone()),
        )
    }

    /// Opens session `session_id`'s StreamSession with the initial frame (`initial`, chunk
    /// 0's observation: one keyframe, no actions).
    pub async fn stream(&mut self, session_id: &str, initial: v1::Keyframe) -> Result<ChunkStream> {
        let (tx, rx) = tokio::sync::mpsc::channel::<v1::StreamSessionRequest>(1);
        tx.send(v1::StreamSessionRequest {
            session_id: session_id.to_owned(),
            observation: Some(v1::Observation {
                keyframes: vec![initial],
                executed_actions: None,
                robot_state: None,
                client_progress: None,
                expected_chunk_index: Some(0),
            }),
        })
        .await
        .context("stream closed")?;
        let sent_at = Instant::now();
        let responses = self
            .grpc
            .stream_session(self.request(ReceiverStream::new(rx))?)
            .await
            .context("StreamSession")?
            .into_inner();
        Ok(ChunkStream {
            tx,
            responses,
            sent_at,
            next: 0,
        })
    }
}

/// One session's StreamSession call: one observation out, then its chunk back, in order.
#[derive(Debug)]
pub struct ChunkStream {
    tx: tokio::sync::mpsc::Sender<v1::StreamSessionRequest>,
    responses: Streaming<v1::StepResponse>,
    sent_at: Instant,
    next: u64,
}

impl ChunkStream {
    /// The next chunk, checked to be the one expected, and the round trip since the
    /// observation it answers went out.
    pub async fn next_chunk(&mut self) -> Result<(v1::StepResponse, Duration)> {
        let k = self.next;
        let resp = self
            .responses
            .message()
            .await
            .with_context(|| format!("chunk {k}"))?
            .with_context(|| format!("the server ended the stream before chunk {k}"))?;
        let rtt = self.sent_at.elapsed();
        if resp.chunk_index != k {
            bail!(
                "expected chunk {k}, the server sent chunk {}",
                resp.chunk_index
            );
        }
        self.next = k + 1;
        Ok((resp, rtt))
    }

    /// Sends the observation after the last chunk (its `expected_chunk_index` is set here).
    pub async fn send(&mut self, observation: v1::Observation) -> Result<()> {
        self.sent_at = Instant::now();
        self.tx
            .send(v1::StreamSessionRequest {
                session_id: String::new(),
                observation: Some(v1::Observation {
                    expected_chunk_index: Some(self.next),
                    ..observation
                }),
            })
            .await
            .context("the server closed the stream")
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

/// The trigger column of the demo tables: the reason when recovery ran, `defer:WHY` when
/// stagnation was detected but recovery skipped (see [`deferral`]), "-" otherwise.
pub fn trigger_cell(d: &v1::DecisionRecord) -> String {
    match deferral(d) {
        Some(why) => format!("defer:{why}"),
        None => trigger_name(d.trigger_reason).to_owned(),
    }
}
