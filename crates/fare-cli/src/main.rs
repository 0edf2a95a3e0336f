//! The `fare` binary, the deployable daemon: `serve` (the gRPC daemon over the LingBot-VA
//! engine, the FaRe controller and the progress backends), `health` (a health probe for
//! containers), `demo` (a plain client streaming synthetic frames), `bench` (what a chunk, a
//! step and a recovery cost), and the tools `init-tiny` (random-weight checkpoint in the
//! reference layout), `check-parity` (model vs a parity fixture), `progress-probe` (one GRM
//! estimate) and `replay` (a trace re-run under another FaRe config). The lab's tools (the
//! simulated robot, bench-effect, plots, the learned progress model) are the `fare-lab`
//! binary's.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use fare_cli::demo::{self, DemoOptions};
use fare_cli::display::TerminalActivity;
use fare_cli::replay::ReplayArgs;
use fare_cli::tools::{self, ProbeArgs};
use fare_cli::{runtime, GlobalArgs};
use fare_server::activity::ActivitySink;
use fare_server::auth::ApiKeyAuth;
use fare_server::config::{Config, ServeArgs};
use fare_server::manager::Readiness;
use fare_server::progress::ModelProgressFactory;
use fare_server::server::{self, ServerParts};
use fare_server::wam::WamEngine;

#[derive(Parser)]
#[command(
    name = "fare",
    version,
    about = "World-action model server with FaRe recovery"
)]
struct Cli {
    #[command(flatten)]
    global: GlobalArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC server (embedded default config unless --config).
    Serve(Box<ServeArgs>),
    /// Drive a running server with synthetic camera frames (no simulator; actions reported
    /// as executed as sent) and print a per-chunk table.
    Demo(DemoArgs),
    /// What a chunk, a step and a recovery cost here: the model alone (fare-wam), then the
    /// server's own path in this process (FaRe off, on, over gRPC, a recovery against its
    /// parts), the machine and the resident memory; a table, or JSON with --json.
    Bench(fare_cli::bench::BenchArgs),
    /// Ask a server's grpc.health.v1 service; exit 0 when SERVING (for container health checks).
    Health {
        /// Server address.
        #[arg(long, env = "FARE_SERVER", default_value = "http://127.0.0.1:50051")]
        server: String,
        /// Service to ask about ("" for the whole server).
        #[arg(long, default_value = "fare.v1.WorldActionService")]
        service: String,
    },
    /// Write a random-weight checkpoint in the reference layout (transformer/, vae/,
    /// text_encoder/, tokenizer/) plus a fare.toml that serves it.
    InitTiny {
        /// tiny or small.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Check the model against a parity fixture folder (exit 1 when a tensor is off).
    CheckParity {
        /// The fixture folder; by default the reference fixture committed with the
        /// repository (crates/fare-wam/tests/fixtures/lingbot-va-tiny).
        dir: Option<PathBuf>,
        /// `cpu` (the CPU kernels) or `cuda:N` (candle's CUDA backend; a binary built with
        /// the `cuda` feature, e.g. by scripts/cuda-build.sh).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// The weights' format: f32 (1e-4 relative) or bf16 (judged against PyTorch's own
        /// bf16 error, the fixture's bf16_yardstick.json).
        #[arg(long, default_value = "f32")]
        dtype: fare_wam::Dtype,
    },
    /// Ask an OpenAI-compatible progress endpoint (GRM on vLLM) for one estimate; prints
    /// one JSON line, exit 0 when the answer held a score.
    ProgressProbe(ProbeArgs),
    /// Replay a recorded session trace through the FaRe controller under another config.
    Replay(ReplayArgs),
}

#[derive(clap::Args)]
struct DemoArgs {
    #[command(flatten)]
    client: demo::ClientArgs,
    /// Instruction.
    #[arg(
        long,
        default_value = "pick up the red block and place it on the green pad"
    )]
    instruction: String,
    /// Report this progress hop with every observation (`client_progress`, for servers whose
    /// `progress.executed` is `client`, the embedded default's): 0 stalls progress, so FaRe's
    /// trigger fires after N_s chunks.
    #[arg(long, allow_negative_numbers = true)]
    client_progress: Option<f32>,
}

/// A spinner on stderr while `work` runs (for the model tools).
fn with_spinner<T>(msg: &str, work: impl FnOnce() -> T) -> T {
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(msg.to_owned());
    bar.enable_steady_tick(Duration::from_millis(120));
    let out = work();
    bar.finish_and_clear();
    out
}

async fn serve(args: ServeArgs) -> Result<bool> {
    let cfg = Config::layered(None, &args).context("configuration")?;
    if cfg.metrics.enabled {
        fare_server::metrics::install_prometheus(cfg.metrics.bind).map_err(anyhow::Error::msg)?;
        tracing::info!(bind = %cfg.metrics.bind, "metrics exporter on /metrics");
    }
    let auth = ApiKeyAuth::from_env(&cfg.server.api_key_env);
    if auth.enabled() {
        tracing::info!(var = %cfg.server.api_key_env, "API key required");
    }
    let display = Arc::new(TerminalActivity::new());
    let activity: Arc<dyn ActivitySink> = display.clone();
    let engine = Arc::new(WamEngine::new(&cfg, Some(activity.clone())).context("model")?);
    let progress = Arc::new(ModelProgressFactory::from_config(&cfg).context("progress")?);
    let parts = ServerParts {
        config: cfg.clone(),
        progress,
        controllers: None,
        auth,
        trace: None,
        activity: Some(activity),
    };
    let running = server::start(engine, parts).await?;
    println!("fare serve: listening on {}", running.addr);
    if let Some(ws) = running.ws_addr {
        println!("fare serve: websocket (LingBot-VA protocol) on {ws}");
    }
    let grace = Duration::from_secs(cfg.server.shutdown_grace_s);
    let ready = tokio::select! {
        r = running.manager.wait_ready() => r,
        () = server::shutdown_signal() => {
            stop(running, grace).await?;
            println!("fare serve: stopped during warm-up");
            return Ok(true);
        }
    };
    match ready {
        Readiness::Ready => println!(
            "fare serve: model ready ({}, {}), health SERVING",
            cfg.model.source_detail(),
            cfg.model.device
        ),
        Readiness::Failed(why) => {
            eprintln!("fare serve: the model did not warm up: {why}");
            stop(running, grace).await?;
            return Ok(false);
        }
        Readiness::WarmingUp => {}
    }
    server::shutdown_signal().await;
    stop(running, grace).await?;
    println!("fare serve: stopped");
    Ok(true)
}

/// How long past the grace period a shutdown may run before the process exits anyway.
const SHUTDOWN_MARGIN: Duration = Duration::from_secs(2);

/// Shuts the server down gracefully, within bounds: a second SIGINT/SIGTERM exits the
/// process at once, and so does a shutdown that outlasts the grace period (a blocking model
/// job cannot be interrupted; the process does not wait for it).
async fn stop<E: fare_server::engine::Engine>(
    running: server::RunningServer<E>,
    grace: Duration,
) -> Result<()> {
    tokio::select! {
        r = running.shutdown() => Ok(r?),
        () = server::shutdown_signal() => {
            eprintln!("fare serve: second signal: exiting now");
            std::process::exit(130);
        }
        () = tokio::time::sleep(grace + SHUTDOWN_MARGIN) => {
            eprintln!(
                "fare serve: shutdown outlasted the grace period ({} s, server.shutdown_grace_s): exiting now",
                grace.as_secs()
            );
            std::process::exit(1);
        }
    }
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
    let result = match cli.command {
        Command::InitTiny { preset, out, seed } => with_spinner(
            &format!("writing the {preset} checkpoint to {}", out.display()),
            || tools::init_checkpoint(&preset, seed, &out),
        )
        .map(|files| {
            for f in &files {
                println!("{}", out.join(f).display());
            }
            println!(
                "fare init-tiny: {} files; serve it with `fare serve --config {}`",
                files.len(),
                out.join(tools::CHECKPOINT_CONFIG).display()
            );
        }),
        Command::CheckParity { dir, device, dtype } => {
            let dir = dir.unwrap_or_else(fare_cli::reference_fixture_dir);
            let mut out = std::io::stdout();
            return match with_spinner("running the parity cases", || {
                tools::check_parity(&dir, &device, dtype, &mut out)
            }) {
                Ok(true) => ExitCode::SUCCESS,
                Ok(false) => ExitCode::FAILURE,
                Err(e) => {
                    eprintln!("fare check-parity: {e:#}");
                    ExitCode::FAILURE
                }
            };
        }
        Command::ProgressProbe(args) => {
            return match runtime().and_then(|rt| {
                rt.block_on(async { tools::probe(&args, &mut std::io::stdout()).await })
            }) {
                Ok(r) if r.valid => ExitCode::SUCCESS,
                Ok(_) => ExitCode::FAILURE,
                Err(e) => {
                    eprintln!("fare progress-probe: {e:#}");
                    ExitCode::from(2)
                }
            };
        }
        Command::Replay(args) => fare_cli::replay::run(&args, &mut std::io::stdout()).map(|_| ()),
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
            cli.global.init_tracing();
            // (the runtime is shut down without waiting for blocking model jobs still
            // running: they hold no state the process needs)
            let r = runtime().and_then(|rt| {
                let r = rt.block_on(serve(*args));
                rt.shutdown_timeout(SHUTDOWN_MARGIN);
                r
            });
            match r {
                Ok(true) => Ok(()),
                Ok(false) => return ExitCode::FAILURE,
                Err(e) => Err(e),
            }
        }
        Command::Bench(args) => {
            cli.global.init_quiet_tracing();
            runtime().and_then(|rt| {
                rt.block_on(async {
                    let report = fare_cli::bench::run(&args).await?;
                    if args.json {
                        println!("{}", serde_json::to_string_pretty(&report)?);
                    } else {
                        print!("{}", fare_cli::bench::table(&report));
                    }
                    Ok(())
                })
            })
        }
        Command::Demo(a) => {
            cli.global.init_tracing();
            let opts = match a.client.session(a.instruction) {
                Ok(session) => DemoOptions {
                    session,
                    client_progress: a.client_progress,
                },
                Err(e) => {
                    eprintln!("fare demo: {e:#}");
                    return ExitCode::FAILURE;
                }
            };
            runtime().and_then(|rt| {
                rt.block_on(async { demo::run(&opts, &mut std::io::stdout()).await.map(|_| ()) })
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
