//! The `fare-lab` binary: the tools that measure and train the system beside the daemon.
//! `bench-effect` (FaRe against the base model in closed loop), `demo` (the simulated robot
//! of fare-sim against a server, or a checkpoint served in-process), `plot` (a traced episode
//! as the paper's Fig. 4), and the learned progress model's `progress-data`,
//! `progress-serve` and `progress-eval`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use fare_cli::demo::ClientArgs;
use fare_cli::local::LocalServer;
use fare_cli::{runtime, GlobalArgs};
use fare_lab::demo::{self, DemoOptions};
use fare_lab::plot::PlotArgs;
use fare_server::config::{Config, ServeArgs};

#[derive(Parser)]
#[command(
    name = "fare-lab",
    version,
    about = "The lab beside the fare daemon: closed-loop benchmarks, the simulated robot, plots, the learned progress model"
)]
struct Cli {
    #[command(flatten)]
    global: GlobalArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// FaRe against the base model in closed loop on fare-sim with the trained bench model:
    /// success rates with intervals, paired differences, every ablation of the paper.
    BenchEffect(fare_lab::bench_effect::BenchEffectArgs),
    /// Drive a server with the simulated two-arm robot of fare-sim and print a per-chunk
    /// table (or serve a checkpoint in this process with --model-dir).
    Demo(DemoArgs),
    /// Draw a traced episode as the paper's Fig. 4 (p_t, P_t, P*, recoveries, J terms,
    /// camera views) to a PNG or SVG.
    Plot(PlotArgs),
    /// Write frames of fare-sim (expert and bench-model episodes, real and imagined)
    /// labelled with their true progress, for training the learned progress model.
    ProgressData(fare_lab::progress_data::ProgressDataArgs),
    /// Serve the learned hop-progress model (models/grm-sim) over the OpenAI-compatible
    /// API that fare's `openai` progress backend calls, as vLLM serves GRM.
    ProgressServe(fare_lab::grm::ProgressServeArgs),
    /// Measure the learned progress model on a `fare-lab progress-data` folder of held-out
    /// seeds: Pearson r and sign accuracy of its hops, real and imagined.
    ProgressEval(fare_lab::grm::ProgressEvalArgs),
}

#[derive(clap::Args)]
struct DemoArgs {
    #[command(flatten)]
    client: ClientArgs,
    /// Instruction (the one the bench model was trained on by default).
    #[arg(long, default_value = fare_sim::INSTRUCTION)]
    instruction: String,
    /// Folder for the demo's record (rows as JSONL, the goal and each chunk's top view).
    #[arg(long)]
    trace_dir: Option<PathBuf>,
    /// Serve this checkpoint folder (with its fare.toml) inside the demo instead of
    /// connecting to --server; `--model-dir` alone serves the committed bench model
    /// (models/bench-v3).
    #[arg(long, num_args = 0..=1, default_missing_value = fare_lab::bench_effect::DEFAULT_MODEL_DIR)]
    model_dir: Option<PathBuf>,
    /// Execution failures injected into the scene: none, mix (each kind with probability
    /// 1/3), grasp_miss, slip or release_nudge (that kind, always).
    #[arg(long, default_value = "none")]
    failures: fare_sim::FailureConfig,
}

async fn run_demo(a: DemoArgs) -> Result<()> {
    let opts = DemoOptions {
        session: a.client.session(a.instruction)?,
        trace_dir: a.trace_dir,
        progress_bar: true,
        failures: a.failures,
    };
    let mut out = std::io::stdout();
    let Some(dir) = a.model_dir else {
        return demo::run(&opts, &mut out).await.map(|_| ());
    };
    let args = ServeArgs {
        model_dir: Some(dir.clone()),
        ..ServeArgs::default()
    };
    let cfg =
        Config::layered(None, &args).with_context(|| format!("--model-dir {}", dir.display()))?;
    let server = LocalServer::start(cfg).await?;
    let mut opts = opts;
    opts.session.server = server.addr().to_string();
    opts.session.api_key = None;
    let r = demo::run(&opts, &mut out).await.map(|_| ());
    server.shutdown().await?;
    r
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Plot(args) => fare_lab::plot::run(&args, &mut std::io::stdout()).map(|_| ()),
        Command::ProgressServe(args) => {
            cli.global.init_tracing();
            runtime().and_then(|rt| rt.block_on(fare_lab::grm::serve(&args)))
        }
        Command::ProgressEval(args) => fare_lab::grm::eval(&args).and_then(|r| {
            if args.json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", fare_lab::grm::table(&r));
            }
            Ok(())
        }),
        Command::ProgressData(args) => {
            cli.global.init_quiet_tracing();
            fare_lab::progress_data::run(&args)
        }
        Command::BenchEffect(args) => {
            cli.global.init_quiet_tracing();
            runtime().and_then(|rt| {
                rt.block_on(async {
                    fare_lab::bench_effect::run(&args, &mut std::io::stdout())
                        .await
                        .map(|_| ())
                })
            })
        }
        Command::Demo(a) => {
            cli.global.init_tracing();
            runtime().and_then(|rt| rt.block_on(run_demo(a)))
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fare-lab: {e:#}");
            ExitCode::FAILURE
        }
    }
}
