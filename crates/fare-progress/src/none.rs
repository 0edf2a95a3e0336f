//! The `none` backend: no progress model. Every estimate is [`ProgressError::Disabled`], so
//! the trigger never fires and hypothesis scores rest on the visual and motion terms.

use async_trait::async_trait;

use crate::backend::{BackendKind, HealthReport, ProgressBackend, ProgressEstimate};
use crate::error::ProgressError;
use crate::observation::Hop;

/// Always answers [`ProgressError::Disabled`].
#[derive(Debug, Clone, Copy, Default)]
pub struct NoneBackend;

#[async_trait]
impl ProgressBackend for NoneBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::None
    }

    async fn estimate(&self, _hop: Hop<'_>) -> Result<ProgressEstimate, ProgressError> {
        Err(ProgressError::Disabled)
    }

    async fn health(&self) -> HealthReport {
        HealthReport::local(BackendKind::None, "progress is off")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{EpisodeContext, Observation};
    use image::RgbImage;

    #[tokio::test]
    async fn always_disabled() {
        let o = Observation::new(vec![RgbImage::new(1, 1)])
            .unwrap()
            .with_reported_progress(0.5)
            .unwrap();
        let ctx = EpisodeContext::new("t", o.clone(), None).unwrap();
        let e = NoneBackend
            .estimate(ctx.hop(&o, &o).unwrap())
            .await
            .unwrap_err();
        assert_eq!(e, ProgressError::Disabled);
        assert!(e.is_disabled());
    }
}
