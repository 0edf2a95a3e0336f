//! The `fare` binary: `serve` (the gRPC daemon), `demo` (a synthetic robot client), `health`
//! (a health probe for containers), and the
//! model tools `init-tiny`, `check-parity`, `progress-probe` and `replay`, which arrive with
//! the model crates (issue 6 phase 2) and until then say so and exit non-zero.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use fare_cli::demo::{self, DemoOptions, WireEncoding};
use fare_server::auth::ApiKeyAuth;
use fare_server::config::{Config, ServeArgs};
use fare_server::engine::NoProgress;
use fare_server::manager::Readiness;
use fare_server::server::{self, ServerParts};
use fare_server::unbuilt::UnbuiltEngine;

/// Exit code of a subcommand that is not available in this build.
const EXIT_NOT_AVAILABLE: u8 = 2;

#[derive(Parser)]
#[command(
    name = "fare",
    version,
    about = "World-action model server with FaRe recovery"
)]
struct Cli {
    /// Log filter (tracing env-filter syntax), e.g. `info` or `fare_server=debug`.
    #[arg(long, env = "FARE_LOG", default_value = "info", global = true)]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC server (embedded default config unless --config).
    Serve(ServeArgs),
    /// Drive a running server with a synthetic two-arm robot and print a per-chunk table.
    Demo(DemoArgs),
    /// Ask a server's grpc.health.v1 service; exit 0 when SERVING (for container health checks).
    Health {
        /// Server address.
        #[arg(long, env = "FARE_SERVER", default_value = "http://127.0.0.1:50051")]
        server: String,
        /// Service to ask about ("" for the whole server).
        #[arg(long, default_value = "fare.v1.WorldActionService")]
        service: String,
    },
    /// Write a tiny random-weight checkpoint (transformer, VAE, text encoder).
    InitTiny {
        /// tiny or small.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Check the model against a parity fixture folder.
    CheckParity {
        /// The fixture folder.
        dir: PathBuf,
    },
    /// Ask a progress endpoint for one estimate.
    ProgressProbe {
        /// Everything after progress-probe.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Replay a recorded trace through the controller under another config.
    Replay {
        /// Everything after replay.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

#[derive(clap::Args)]
struct DemoArgs {
    /// Server address.
    #[arg(long, env = "FARE_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Chunks to run.
    #[arg(long, default_value_t = 12)]
    chunks: u32,
    /// Folder for the demo's record (rows as JSONL, the goal and each chunk's top view).
    #[arg(long)]
    trace_dir: Option<PathBuf>,
    /// Scene and session seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Instruction.
    #[arg(long, default_value = "put the red block on the green pad")]
    instruction: String,
    /// Wire encoding of camera views.
    #[arg(long, value_enum, default_value_t = WireEncoding::Rgb8)]
    image_encoding: WireEncoding,
    /// API key, for servers started with one.
    #[arg(long, env = "FARE_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
}

fn init_tracing(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn not_available(what: &str, issue: u32) -> ExitCode {
    eprintln!(
        "fare {what}: not available in this build. It arrives with issue {issue} and is wired into \
         the binary by issue 6 phase 2."
    );
    ExitCode::from(EXIT_NOT_AVAILABLE)
}

async fn serve(args: ServeArgs) -> Result<()> {
    let cfg = Config::layered(None, &args).context("configuration")?;
    if cfg.metrics.enabled {
        fare_server::metrics::install_prometheus(cfg.metrics.bind).map_err(anyhow::Error::msg)?;
        tracing::info!(bind = %cfg.metrics.bind, "metrics exporter on /metrics");
    }
    let auth = ApiKeyAuth::from_env(&cfg.server.api_key_env);
    if auth.enabled() {
        tracing::info!(var = %cfg.server.api_key_env, "API key required");
    }
    let engine = Arc::new(UnbuiltEngine::new(&cfg));
    let parts = ServerParts {
        config: cfg.clone(),
        progress: Arc::new(NoProgress),
        auth,
        trace: None,
    };
    let running = server::start(engine, parts).await?;
    println!("fare serve: listening on {}", running.addr);
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(format!(
        "warming up the model ({})",
        cfg.model.source_label()
    ));
    bar.enable_steady_tick(Duration::from_millis(120));
    let ready = running.manager.wait_ready().await;
    bar.finish_and_clear();
    match ready {
        Readiness::Ready => println!("fare serve: model ready, health SERVING"),
        Readiness::Failed(why) => println!(
            "fare serve: health NOT_SERVING: {why}. GetServerInfo, health and reflection work; \
             sessions are UNAVAILABLE."
        ),
        Readiness::WarmingUp => {}
    }
    server::shutdown_signal().await;
    running.shutdown().await?;
    println!("fare serve: stopped");
    Ok(())
}

/// Seconds a health probe may take.
const HEALTH_TIMEOUT_S: u64 = 5;

async fn health(server: String, service: String) -> Result<bool> {
    use tonic_health::pb::health_check_response::ServingStatus;
    let addr = if server.contains("://") {
        server
    } else {
        format!("http://{server}")
    };
    let channel = tonic::transport::Channel::from_shared(addr.clone())
        .with_context(|| format!("bad server address {addr}"))?
        .timeout(Duration::from_secs(HEALTH_TIMEOUT_S))
        .connect_timeout(Duration::from_secs(HEALTH_TIMEOUT_S))
        .connect()
        .await
        .with_context(|| format!("cannot connect to {addr}"))?;
    let resp = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest { service })
        .await
        .context("health check")?
        .into_inner();
    let status = ServingStatus::try_from(resp.status).unwrap_or(ServingStatus::Unknown);
    println!("{}", status.as_str_name());
    Ok(status == ServingStatus::Serving)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = || {
        tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .context("cannot start the async runtime")
    };
    let result = match cli.command {
        Command::InitTiny { .. } => return not_available("init-tiny", 4),
        Command::CheckParity { .. } => return not_available("check-parity", 4),
        Command::ProgressProbe { .. } => return not_available("progress-probe", 5),
        Command::Replay { .. } => return not_available("replay", 2),
        Command::Health { server, service } => {
            return match runtime().and_then(|rt| rt.block_on(health(server, service))) {
                Ok(true) => ExitCode::SUCCESS,
                Ok(false) => ExitCode::FAILURE,
                Err(e) => {
                    eprintln!("fare health: {e:#}");
                    ExitCode::FAILURE
                }
            };
        }
        Command::Serve(args) => {
            init_tracing(&cli.log);
            runtime().and_then(|rt| rt.block_on(serve(args)))
        }
        Command::Demo(a) => {
            init_tracing(&cli.log);
            let opts = DemoOptions {
                server: a.server,
                chunks: a.chunks,
                seed: a.seed,
                instruction: a.instruction,
                trace_dir: a.trace_dir,
                api_key: a.api_key,
                encoding: a.image_encoding,
                progress_bar: true,
            };
            runtime().and_then(|rt| {
                rt.block_on(async {
                    let mut out = std::io::stdout();
                    demo::run(&opts, &mut out).await.map(|_| ())
                })
            })
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fare: {e:#}");
            ExitCode::FAILURE
        }
    }
}
