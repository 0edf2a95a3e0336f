//! What the suites share: the fake endpoints, the task, the observations and a backend on a
//! manual clock.

pub mod fake_openai;

use std::sync::Arc;

use fare_progress::probe::synthetic_views;
use fare_progress::{
    EpisodeContext, ManualClock, Observation, OpenAiBackend, OpenAiConfig, OpenAiOptions,
    RecordingSleeper,
};

/// The instruction of every episode.
pub const TASK: &str = "Push the red block onto the green target.";

/// The synthetic views at task phase `t`.
pub fn obs(t: f32) -> Observation {
    Observation::new(synthetic_views(t)).unwrap()
}

/// An episode of [`TASK`] starting at phase 0, without a goal.
pub fn episode() -> EpisodeContext {
    EpisodeContext::new(TASK, obs(0.0), None).unwrap()
}

/// A backend on `cfg` whose clock and sleeper the test controls.
pub fn backend(cfg: OpenAiConfig) -> (OpenAiBackend, Arc<ManualClock>, Arc<RecordingSleeper>) {
    let clock = Arc::new(ManualClock::new());
    let sleeper = Arc::new(RecordingSleeper::new());
    let backend = OpenAiBackend::with_options(
        cfg,
        OpenAiOptions {
            field_path: "progress.executed".into(),
            openai_section: None,
            clock: clock.clone(),
            sleeper: sleeper.clone(),
        },
    )
    .expect("backend");
    (backend, clock, sleeper)
}
