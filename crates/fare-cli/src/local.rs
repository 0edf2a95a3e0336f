//! A fare server inside this process: the same `WamEngine`, FaRe controller, progress
//! sources and session actors as `fare serve`, listening on 127.0.0.1 with a free port, for
//! the commands that drive a checkpoint themselves (`fare bench`, and the lab's
//! `fare-lab bench-effect` and `fare-lab demo --model-dir`).

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use fare_server::auth::ApiKeyAuth;
use fare_server::config::Config;
use fare_server::manager::Readiness;
use fare_server::progress::ModelProgressFactory;
use fare_server::server::{self, RunningServer, ServerParts};
use fare_server::wam::WamEngine;

/// A started, warmed-up server.
#[derive(Debug)]
pub struct LocalServer {
    running: RunningServer<WamEngine>,
}

impl LocalServer {
    /// Loads the model of `cfg`, listens on 127.0.0.1 (a free port; `cfg.server.bind` is
    /// ignored), without metrics or API key, and waits for the warm-up.
    pub async fn start(mut cfg: Config) -> Result<Self> {
        cfg.server.bind = SocketAddr::from(([127, 0, 0, 1], 0));
        cfg.metrics.enabled = false;
        let engine = Arc::new(WamEngine::new(&cfg, None).context("model")?);
        let progress = Arc::new(ModelProgressFactory::from_config(&cfg).context("progress")?);
        let listener = tokio::net::TcpListener::bind(cfg.server.bind)
            .await
            .context("cannot listen on 127.0.0.1")?;
        let parts = ServerParts {
            config: cfg,
            progress,
            controllers: None,
            auth: ApiKeyAuth::new(None),
            trace: None,
            activity: None,
        };
        let running = server::start_on(engine, parts, listener).await?;
        if let Readiness::Failed(why) = running.manager.wait_ready().await {
            running.shutdown().await?;
            bail!("the model did not warm up: {why}");
        }
        Ok(Self { running })
    }

    /// Its session manager (`fare bench` steps sessions on it directly).
    pub fn manager(&self) -> &std::sync::Arc<fare_server::manager::SessionManager<WamEngine>> {
        &self.running.manager
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.running.addr
    }

    /// Stops it (gracefully: open sessions are closed).
    pub async fn shutdown(self) -> Result<()> {
        Ok(self.running.shutdown().await?)
    }
}
