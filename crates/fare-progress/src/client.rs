//! The `client` backend: the robot (or simulator) reports the progress of what it executed
//! together with its observation ([`Observation::with_reported_progress`]). It can only
//! serve the executed role: nobody can report the progress of an imagined frame.

use async_trait::async_trait;

use crate::backend::{BackendKind, HealthReport, ProgressBackend, ProgressEstimate};
use crate::error::ProgressError;
use crate::observation::Hop;

/// Returns the progress the AFTER observation carries.
#[derive(Debug, Clone, Copy, Default)]
pub struct ClientBackend;

#[async_trait]
impl ProgressBackend for ClientBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Client
    }

    async fn estimate(&self, hop: Hop<'_>) -> Result<ProgressEstimate, ProgressError> {
        // The value was range-checked when it was attached to the observation.
        let value = hop
            .after()
            .reported_progress()
            .ok_or(ProgressError::NotReported)?;
        Ok(ProgressEstimate {
            value,
            backend: BackendKind::Client,
            raw: None,
            attempts: 0,
            latency_ms: 0.0,
        })
    }

    async fn health(&self) -> HealthReport {
        HealthReport::local(
            BackendKind::Client,
            "progress is reported by the client with each observation",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{EpisodeContext, Observation};
    use image::RgbImage;

    #[tokio::test]
    async fn returns_the_reported_value_or_not_reported() {
        let o = Observation::new(vec![RgbImage::new(2, 2)]).unwrap();
        let ctx = EpisodeContext::new("t", o.clone(), None).unwrap();
        let after = o.clone().with_reported_progress(-0.25).unwrap();
        let est = ClientBackend
            .estimate(ctx.hop(&o, &after).unwrap())
            .await
            .unwrap();
        assert_eq!(est.value, -0.25);
        assert_eq!(est.backend, BackendKind::Client);
        assert_eq!(
            ClientBackend
                .estimate(ctx.hop(&after, &o).unwrap())
                .await
                .unwrap_err(),
            ProgressError::NotReported
        );
        let two = Observation::new(vec![RgbImage::new(2, 2); 2])
            .unwrap()
            .with_reported_progress(0.5)
            .unwrap();
        assert!(matches!(
            ctx.hop(&o, &two).unwrap_err(),
            ProgressError::InvalidInput { .. }
        ));
        assert!(ClientBackend.health().await.healthy);
    }
}
