//! Inputs of a progress estimate: multi-view [`Observation`]s and the per-session
//! [`EpisodeContext`].

use std::fmt;
use std::sync::{Arc, Mutex};

use image::RgbImage;

use crate::error::ProgressError;
use crate::goal::GoalState;

/// Memoised goal states, one per working resolution (width, height).
type GoalStates = Vec<((u32, u32), Arc<GoalState>)>;

/// Index of the front camera (RoboTwin `cam_high`) in an observation's views. GRM's
/// reference images are front-camera images.
pub const FRONT_VIEW: usize = 0;

/// One multi-view observation: the camera images of one instant, in camera order
/// (RoboTwin: `cam_high` (front), left wrist, right wrist).
///
/// Cheap to clone (the views sit behind an `Arc`), so the server can keep one copy per
/// chunk and hand it to several estimates. Views may differ in size from each other.
#[derive(Clone)]
pub struct Observation {
    views: Arc<[RgbImage]>,
    reported_progress: Option<f32>,
}

impl Observation {
    /// An observation from its views in camera order.
    ///
    /// Errors (field `views` / `views[i]`) when there are no views or a view is empty.
    pub fn new(views: Vec<RgbImage>) -> Result<Self, ProgressError> {
        if views.is_empty() {
            return Err(ProgressError::invalid(
                "views",
                "an observation needs at least one view",
            ));
        }
        for (i, v) in views.iter().enumerate() {
            if v.width() == 0 || v.height() == 0 {
                return Err(ProgressError::invalid(
                    format!("views[{i}]"),
                    format!("view is empty ({}x{})", v.width(), v.height()),
                ));
            }
        }
        Ok(Observation {
            views: views.into(),
            reported_progress: None,
        })
    }

    /// Attach the progress value the client reported with this observation (what the
    /// `client` backend returns). `p` must be finite and in [−1, 1]
    /// (field `reported_progress`).
    pub fn with_reported_progress(mut self, p: f32) -> Result<Self, ProgressError> {
        if !p.is_finite() || !(-1.0..=1.0).contains(&p) {
            return Err(ProgressError::invalid(
                "reported_progress",
                format!("must be a finite value in [-1, 1], got {p}"),
            ));
        }
        self.reported_progress = Some(p);
        Ok(self)
    }

    /// The views in camera order.
    pub fn views(&self) -> &[RgbImage] {
        &self.views
    }

    /// The number of views.
    pub fn num_views(&self) -> usize {
        self.views.len()
    }

    /// The front-camera view ([`FRONT_VIEW`]).
    pub fn front(&self) -> &RgbImage {
        &self.views[FRONT_VIEW]
    }

    /// The client-reported progress, if any.
    pub fn reported_progress(&self) -> Option<f32> {
        self.reported_progress
    }

    pub(crate) fn views_arc(&self) -> &Arc<[RgbImage]> {
        &self.views
    }
}

impl fmt::Debug for Observation {
    // The derived form would print every pixel.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let sizes: Vec<String> = self
            .views
            .iter()
            .map(|v| format!("{}x{}", v.width(), v.height()))
            .collect();
        f.debug_struct("Observation")
            .field("views (WxH)", &sizes)
            .field("reported_progress", &self.reported_progress)
            .finish()
    }
}

/// What a progress backend needs to know about the episode, created once per session by
/// the server (at CreateSession, or when the first observation arrives) and passed to every
/// estimate: no global state.
///
/// - `instruction`: the task ℓ (GRM's `<Task>`).
/// - `reference_start`: the episode's first observation o_0 (GRM's "reference start" image
///   is its front view; the `goal` backend's d_0 is measured on it).
/// - `goal`: the optional goal observation a simulator can provide (the `goal` backend).
///
/// It also memoises per-session derived data (the goal at the `goal` backend's working
/// resolution and d_0), so that repeated estimates do not recompute it.
pub struct EpisodeContext {
    instruction: String,
    reference_start: Observation,
    goal: Option<Observation>,
    goal_states: Mutex<GoalStates>,
}

/// One hop of an episode: BEFORE and AFTER, of the episode's camera layout (made only by
/// [`EpisodeContext::hop`]). In incremental use BEFORE is the previous observation; for a
/// hypothesis, BEFORE = o_t and AFTER = its last imagined frame.
#[derive(Debug, Clone, Copy)]
pub struct Hop<'a> {
    ctx: &'a EpisodeContext,
    before: &'a Observation,
    after: &'a Observation,
}

impl<'a> Hop<'a> {
    /// The episode (instruction, first observation, goal).
    pub fn ctx(&self) -> &'a EpisodeContext {
        self.ctx
    }

    /// The observation the hop starts from.
    pub fn before(&self) -> &'a Observation {
        self.before
    }

    /// The observation the hop ends at.
    pub fn after(&self) -> &'a Observation {
        self.after
    }
}

impl EpisodeContext {
    /// Validate and build a context.
    ///
    /// Errors: `goal.views` count differing from `reference_start.views`. An empty
    /// instruction is accepted here (the `goal`, `client` and `none` backends do not read
    /// it); the `openai` backend rejects it per estimate (field `instruction`).
    pub fn new(
        instruction: impl Into<String>,
        reference_start: Observation,
        goal: Option<Observation>,
    ) -> Result<Self, ProgressError> {
        let instruction = instruction.into();
        if let Some(g) = &goal {
            if g.num_views() != reference_start.num_views() {
                return Err(ProgressError::invalid(
                    "goal.views",
                    format!(
                        "expected {} views like the first observation, got {}",
                        reference_start.num_views(),
                        g.num_views()
                    ),
                ));
            }
        }
        Ok(EpisodeContext {
            instruction,
            reference_start,
            goal,
            goal_states: Mutex::new(Vec::new()),
        })
    }

    /// The task instruction ℓ.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// The episode's first observation o_0.
    pub fn reference_start(&self) -> &Observation {
        &self.reference_start
    }

    /// The goal observation, when the session has one.
    pub fn goal(&self) -> Option<&Observation> {
        self.goal.as_ref()
    }

    /// The number of views every observation of this episode must have.
    pub fn num_views(&self) -> usize {
        self.reference_start.num_views()
    }

    /// The (BEFORE, AFTER) pair `before -> after` of this episode, checked against its camera
    /// layout: the one value a progress model scores. The error names the observation.
    pub fn hop<'a>(
        &'a self,
        before: &'a Observation,
        after: &'a Observation,
    ) -> Result<Hop<'a>, ProgressError> {
        for (name, obs) in [("before", before), ("after", after)] {
            if obs.num_views() != self.num_views() {
                return Err(ProgressError::invalid(
                    format!("{name}.views"),
                    format!(
                        "expected {} views like the episode's first observation, got {}",
                        self.num_views(),
                        obs.num_views()
                    ),
                ));
            }
        }
        Ok(Hop {
            ctx: self,
            before,
            after,
        })
    }

    /// The memoised goal state for a working resolution, computing it with `make` on first
    /// use. A failed computation is not memoised.
    pub(crate) fn goal_state(
        &self,
        size: (u32, u32),
        make: impl FnOnce() -> Result<GoalState, ProgressError>,
    ) -> Result<Arc<GoalState>, ProgressError> {
        if let Some(found) = self.lock_goal_states().iter().find(|(s, _)| *s == size) {
            return Ok(found.1.clone());
        }
        // Compute outside the lock; a concurrent duplicate computation is harmless
        // (deterministic) and the first insert wins.
        let state = Arc::new(make()?);
        let mut states = self.lock_goal_states();
        if let Some(found) = states.iter().find(|(s, _)| *s == size) {
            return Ok(found.1.clone());
        }
        states.push((size, state.clone()));
        Ok(state)
    }

    fn lock_goal_states(&self) -> std::sync::MutexGuard<'_, GoalStates> {
        // The memo holds plain data; a panic elsewhere cannot leave it inconsistent.
        self.goal_states
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

impl fmt::Debug for EpisodeContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EpisodeContext")
            .field("instruction", &self.instruction)
            .field("reference_start", &self.reference_start)
            .field("goal", &self.goal)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(w: u32, h: u32) -> RgbImage {
        RgbImage::new(w, h)
    }

    #[test]
    fn observation_validation_names_fields() {
        let e = Observation::new(vec![]).unwrap_err();
        assert!(matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "views"));
        let e = Observation::new(vec![img(4, 4), img(0, 3)]).unwrap_err();
        assert!(matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "views[1]"));
        let o = Observation::new(vec![img(4, 4)]).unwrap();
        for bad in [1.5, -1.01, f32::NAN, f32::INFINITY] {
            let e = o.clone().with_reported_progress(bad).unwrap_err();
            assert!(
                matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "reported_progress")
            );
        }
        let o = o.with_reported_progress(-1.0).unwrap();
        assert_eq!(o.reported_progress(), Some(-1.0));
        assert!(format!("{o:?}").contains("4x4"));
    }

    #[test]
    fn context_validation() {
        let start = Observation::new(vec![img(4, 4), img(2, 2)]).unwrap();
        assert_eq!(
            EpisodeContext::new("", start.clone(), None)
                .unwrap()
                .instruction(),
            ""
        );
        let goal = Observation::new(vec![img(4, 4)]).unwrap();
        let e = EpisodeContext::new("task", start.clone(), Some(goal)).unwrap_err();
        assert!(
            matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "goal.views")
        );
        let ctx = EpisodeContext::new("task", start.clone(), None).unwrap();
        let one = Observation::new(vec![img(4, 4)]).unwrap();
        let e = ctx.hop(&start, &one).unwrap_err();
        assert!(
            matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "after.views")
        );
        let e = ctx.hop(&one, &start).unwrap_err();
        assert!(
            matches!(e, ProgressError::InvalidInput { ref field, .. } if field == "before.views")
        );
        let hop = ctx.hop(&start, &start).unwrap();
        assert!(std::ptr::eq(hop.before(), &start) && std::ptr::eq(hop.ctx(), &ctx));
    }
}
