//! A gRPC server on the TEST DOUBLE engine (`fare_server::testing::ScriptedEngine`) with the
//! embedded default's RoboTwin layout, for exercising clients (grpcurl smoke, Python client)
//! along the Step and stream paths before the model engine exists. Its actions are
//! pseudo-random numbers, not a model's. Never shipped: it lives in the tests package.
//!
//!   fare-test-double-server [--bind ADDR]   (default 127.0.0.1:0; prints "listening on ADDR")

use std::sync::Arc;

use fare_server::auth::ApiKeyAuth;
use fare_server::testing::{ScriptedEngine, ScriptedProgressFactory};
use fare_server::unbuilt::info_from_config;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let bind = match args.as_slice() {
        [] => fare_tests::LOOPBACK_ANY.to_owned(),
        [flag, addr] if flag == "--bind" => addr.clone(),
        _ => anyhow::bail!("usage: fare-test-double-server [--bind ADDR]"),
    };
    let cfg = fare_server::Config::embedded()?;
    let engine = Arc::new(ScriptedEngine::new(info_from_config(&cfg)));
    let server = fare_tests::start(
        engine,
        Arc::new(ScriptedProgressFactory::default()),
        ApiKeyAuth::new(None),
        None,
        |c| c.server.bind = bind.parse().expect("ADDR must be host:port"),
    )
    .await?;
    println!(
        "fare-test-double-server: listening on {} (TEST DOUBLE engine, not a model)",
        server.addr
    );
    fare_server::server::shutdown_signal().await;
    server.shutdown().await?;
    Ok(())
}
