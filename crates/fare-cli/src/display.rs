//! Terminal progress display for `fare serve`: a spinner while the weights load or generate
//! and during the warm-up pass, and one spinner per step in flight showing its stage
//! (encoding, generating N hypotheses, verifying...) with the elapsed time. Drawn on stderr
//! only when it is a terminal (indicatif hides itself otherwise, e.g. in CI logs).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Duration;

use fare_server::activity::{Activity, ActivitySink};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// Spinner redraw interval.
const TICK: Duration = Duration::from_millis(120);
/// Characters of a session id shown in a step's spinner.
const SESSION_PREFIX: usize = 8;

/// Draws [`Activity`] reports as spinners.
pub struct TerminalActivity {
    multi: MultiProgress,
    style: ProgressStyle,
    warm: Mutex<Option<ProgressBar>>,
    steps: Mutex<HashMap<(String, u64), ProgressBar>>,
}

impl std::fmt::Debug for TerminalActivity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TerminalActivity")
            .field("steps", &lock(&self.steps).len())
            .finish_non_exhaustive()
    }
}

impl Default for TerminalActivity {
    fn default() -> Self {
        Self::new()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl TerminalActivity {
    /// A display on stderr.
    pub fn new() -> Self {
        Self {
            multi: MultiProgress::new(),
            style: ProgressStyle::with_template("{spinner} {msg} [{elapsed}]")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            warm: Mutex::new(None),
            steps: Mutex::new(HashMap::new()),
        }
    }

    fn spinner(&self) -> ProgressBar {
        let bar = self.multi.add(ProgressBar::new_spinner());
        bar.set_style(self.style.clone());
        bar.enable_steady_tick(TICK);
        bar
    }

    /// Prints a line above the spinners (so it is not overdrawn).
    pub fn println(&self, line: &str) {
        if self.multi.println(line).is_err() {
            eprintln!("{line}");
        }
    }
}

impl ActivitySink for TerminalActivity {
    fn report(&self, activity: Activity) {
        match activity {
            Activity::WarmUp { stage } => {
                let mut w = lock(&self.warm);
                let bar = w.get_or_insert_with(|| self.spinner());
                bar.set_message(stage);
            }
            Activity::WarmUpDone => {
                if let Some(bar) = lock(&self.warm).take() {
                    bar.finish_and_clear();
                }
            }
            Activity::Step {
                session,
                chunk,
                stage,
            } => {
                let short: String = session.chars().take(SESSION_PREFIX).collect();
                let mut steps = lock(&self.steps);
                let bar = steps
                    .entry((session, chunk))
                    .or_insert_with(|| self.spinner());
                bar.set_message(format!("session {short} chunk {chunk}: {stage}"));
            }
            Activity::StepDone { session, chunk } => {
                if let Some(bar) = lock(&self.steps).remove(&(session, chunk)) {
                    bar.finish_and_clear();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fare_server::activity::StepStage;

    #[test]
    fn spinners_come_and_go_with_their_steps() {
        let d = TerminalActivity::new();
        d.report(Activity::WarmUp {
            stage: "loading".into(),
        });
        assert!(lock(&d.warm).is_some());
        d.report(Activity::WarmUpDone);
        assert!(lock(&d.warm).is_none());
        for stage in [StepStage::Encode, StepStage::Generate { hypotheses: 3 }] {
            d.report(Activity::Step {
                session: "abcdef0123".into(),
                chunk: 2,
                stage,
            });
        }
        assert_eq!(lock(&d.steps).len(), 1);
        let msg = lock(&d.steps)[&("abcdef0123".to_string(), 2)].message();
        assert_eq!(msg, "session abcdef01 chunk 2: generating 3 hypotheses");
        d.report(Activity::StepDone {
            session: "abcdef0123".into(),
            chunk: 2,
        });
        assert!(lock(&d.steps).is_empty());
    }
}
