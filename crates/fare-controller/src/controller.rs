//! The sans-I/O controller: a small state machine the server drives at every chunk
//! boundary.
//!
//! ```text
//! start_episode(o_0)                       chunk 0 is generated from o_0, nothing to decide
//! loop at each boundary (n chunks executed):
//!   begin_step(a_{n-1}, o_n, p_{n-1})  ->  Plan::Commit(rev)       generate rev, then commit()
//!                                      ->  Plan::Verify([revs])    generate each from one
//!                                          snapshot, submit_hypotheses(results) -> Verdict,
//!                                          then commit() the verdict's choice
//!   commit() -> DecisionRecord             the controller now knows what was committed
//!   abort_step()                           drop a pending step (state as before begin_step)
//! ```
//!
//! Nothing changes until `commit`: `begin_step` and `submit_hypotheses` only compute, so
//! a failed generation can be retried or abandoned, and any error leaves the state exactly
//! as it was.

use crate::anchor::{retrieve_anchor, AnchorParams, HistoryEntry};
use crate::config::{
    CounterPolicy, FareConfig, PeakPolicy, PrefixProgressPolicy, ResetProgressPolicy,
};
use crate::error::{Error, Phase};
use crate::motion::{admissibility, arm_motions, from_origin, max_arm_displacement};
use crate::record::{
    ChoiceBasis, DecisionRecord, HypothesisScore, PostCommit, SkipReason, TermStatus, TermStatuses,
    TriggerCause, VerificationRecord,
};
use crate::score::{score, select, ActiveTerms, ScoreParams};
use crate::trigger::{Stagnation, TriggerState};
use crate::types::{
    check_observation, check_progress, HypothesisResult, Observation, Revision, StepInput,
};
use crate::vision::{max_view_mse, mean_observation};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;

/// What the server must do for the step `begin_step` opened: the one plan type of the
/// project (fare-server's engine boundary uses it as it is).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "action", content = "revisions", rename_all = "snake_case")]
pub enum Plan {
    /// Generate this revision (no scoring needed), then call `commit`. `Continue` on the
    /// nominal path; Prefix/Reset under "no verification" or when only one hypothesis is
    /// available.
    Commit(Revision),
    /// Generate each of these from one snapshot of the cache (their cache updates are
    /// temporary), then call `submit_hypotheses` with one result per revision.
    Verify(Vec<Revision>),
}

/// The answer of `begin_step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepPlan {
    /// Decision step `t` (chunks executed so far).
    pub step: u64,
    /// What to generate.
    pub action: Plan,
}

/// The answer of `submit_hypotheses`: the choice to commit and the scores behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// `q* = argmax_q J_q`.
    pub choice: Revision,
    /// Scores of every hypothesis.
    pub verification: VerificationRecord,
}

/// Per-episode state.
#[derive(Debug, Clone, PartialEq)]
struct Episode {
    /// Decision step of the next `begin_step`.
    next_step: u64,
    /// `P`, `P*`, `s`, `k`.
    trigger: TriggerState,
    /// Chunks still in the cache whose outcome is known, oldest first, bounded.
    history: VecDeque<HistoryEntry>,
    /// Chunks in the server's cache, including the last generated one.
    cache_chunks: usize,
    /// Episode step at which the last cache chunk was generated (its outcome comes next).
    last_chunk_step: u64,
    /// The latest real observations, oldest first, for `ō_t`.
    recent: VecDeque<Arc<Observation>>,
    /// Recovery steps so far.
    interventions: u32,
    /// Decision steps still blocked by a cool-down.
    cooldown_remaining: u32,
}

/// What Eq. 6 needs of one hypothesis: `p̂_q`, `e_q`, `m_q`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ScoreInputs {
    p_hat: Option<f64>,
    e: Option<f64>,
    m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    AwaitingHypotheses,
    AwaitingCommit,
}

/// A step between `begin_step` and `commit`.
#[derive(Debug, Clone, PartialEq)]
struct Pending {
    stage: Stage,
    /// Trigger state after this step's progress (before after-recovery policies).
    trigger: TriggerState,
    /// The chunk that just finished, with its outcome.
    entry: HistoryEntry,
    /// `o_t`.
    observation: Arc<Observation>,
    /// The last row of the measured robot state, when the step input had one: the origin
    /// `m_q` is measured from.
    measured_pose: Option<Vec<f32>>,
    /// The hypotheses asked for (empty unless `Verify`).
    requested: Vec<Revision>,
    /// The record, `choice` and `after` final once committed.
    record: DecisionRecord,
}

/// The FaRe controller for one session. See the module docs for the protocol.
#[derive(Debug, Clone, PartialEq)]
pub struct Controller {
    config: FareConfig,
    episode: Option<Episode>,
    pending: Option<Box<Pending>>,
}

impl Controller {
    /// A controller with a validated config and no episode yet.
    pub fn new(config: FareConfig) -> Result<Self, Error> {
        config.validate()?;
        Ok(Self {
            config,
            episode: None,
            pending: None,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &FareConfig {
        &self.config
    }

    /// Where the controller is in the per-step protocol.
    pub fn phase(&self) -> Phase {
        match (&self.episode, &self.pending) {
            (None, _) => Phase::NotStarted,
            (Some(_), None) => Phase::Idle,
            (Some(_), Some(p)) => match p.stage {
                Stage::AwaitingHypotheses => Phase::AwaitingHypotheses,
                Stage::AwaitingCommit => Phase::AwaitingCommit,
            },
        }
    }

    /// Starts (or restarts) an episode from `o_0`. The server then generates chunk 0 from
    /// an empty cache; its outcome arrives with the first `begin_step`. Drops any old
    /// episode and pending step; on error nothing changes.
    pub fn start_episode(&mut self, initial: Observation) -> Result<(), Error> {
        check_observation(
            &initial,
            &self.config.observation.views,
            "initial_observation",
        )?;
        self.pending = None;
        self.episode = Some(Episode {
            next_step: 1,
            trigger: TriggerState::default(),
            history: VecDeque::new(),
            cache_chunks: 1,
            last_chunk_step: 0,
            recent: VecDeque::from([Arc::new(initial)]),
            interventions: 0,
            cooldown_remaining: 0,
        });
        Ok(())
    }

    /// Decision step of the next `begin_step` (= chunks executed so far), if started.
    pub fn next_step(&self) -> Option<u64> {
        self.episode.as_ref().map(|e| e.next_step)
    }

    /// Chunks in the server's cache as the controller sees it (positions `0..n`).
    pub fn cache_chunks(&self) -> Option<usize> {
        self.episode.as_ref().map(|e| e.cache_chunks)
    }

    /// Interventions used in the current episode.
    pub fn interventions_used(&self) -> u32 {
        self.episode.as_ref().map_or(0, |e| e.interventions)
    }

    /// The trigger's running state (`P`, `P*`, `s`, `k`).
    pub fn trigger_state(&self) -> Option<TriggerState> {
        self.episode.as_ref().map(|e| e.trigger)
    }

    /// Chunks held in the history (bounded by `observation.history_capacity`).
    pub fn history_len(&self) -> usize {
        self.episode.as_ref().map_or(0, |e| e.history.len())
    }

    /// Bytes of pixel data the episode holds (history and recent observations; shared
    /// observations counted once per holder, an upper bound).
    pub fn memory_bytes(&self) -> usize {
        self.episode.as_ref().map_or(0, |e| {
            e.history
                .iter()
                .map(|h| h.observation_after.bytes())
                .chain(e.recent.iter().map(|o| o.bytes()))
                .sum()
        })
    }

    fn wrong_phase(&self, call: &'static str) -> Error {
        match self.phase() {
            Phase::NotStarted => Error::EmptyHistory { call },
            phase => Error::WrongPhase { call, phase },
        }
    }

    /// Opens decision step `t = n` with the outcome of chunk `n - 1`: `a_{n-1}` (executed
    /// actions), `o_n` (observation) and `p_{n-1}` (progress). Runs the trigger and, when
    /// it fires, the anchor retrieval; returns what to generate.
    pub fn begin_step(&mut self, input: StepInput) -> Result<StepPlan, Error> {
        const CALL: &str = "begin_step";
        let (Some(ep), None) = (&self.episode, &self.pending) else {
            return Err(self.wrong_phase(CALL));
        };
        let cfg = &self.config;
        let layout = &cfg.motion.layout;
        input.executed_actions.check(
            layout.channels,
            cfg.motion.action_steps,
            "executed_actions",
        )?;
        if let Some(state) = &input.robot_state {
            state.check(
                layout.channels,
                Some(input.executed_actions.steps),
                "robot_state",
            )?;
        }
        check_observation(&input.observation, &cfg.observation.views, "observation")?;
        let p = check_progress(input.progress, "progress")?;

        // §III-A: P_t (Eq. 3), P*, s_t, k_t, z_t. Missing progress holds everything.
        let tc = &cfg.trigger;
        let before = ep.trigger;
        let (trigger, stagnation) = match p {
            Some(p) => {
                let t = before.advance(p, tc.epsilon_p);
                (t, t.stagnation(tc.n_s, tc.n_k))
            }
            None => (
                before,
                Stagnation {
                    z: false,
                    by_s: false,
                    by_k: false,
                },
            ),
        };
        // Admissibility g_t over the measured state during a_{t-1}, else over a_{t-1}.
        let measured = input.robot_state.as_ref();
        let arms = arm_motions(
            measured.unwrap_or(&input.executed_actions),
            layout,
            cfg.motion.displacement,
            cfg.motion.gripper,
        );
        let (admissible, blocking) = admissibility(&arms, tc.tau_a, tc.tau_g);

        // r_t = z_t g_t, with the budget and cool-down; every step without the trigger.
        let mut causes = Vec::new();
        let mut skips = Vec::new();
        let budget_binds = tc.enabled || tc.budget_without_trigger;
        if tc.enabled {
            if p.is_none() {
                skips.push(SkipReason::NoValidProgress);
            }
            if stagnation.by_s {
                causes.push(TriggerCause::Stagnation);
            }
            if stagnation.by_k {
                causes.push(TriggerCause::PeakStall);
            }
            if stagnation.z {
                if !admissible {
                    skips.push(SkipReason::Inadmissible {
                        arms: blocking.clone(),
                    });
                }
                if ep.cooldown_remaining > 0 {
                    skips.push(SkipReason::CoolDown {
                        remaining: ep.cooldown_remaining,
                    });
                }
            }
        } else {
            causes.push(TriggerCause::EveryStep);
        }
        if !causes.is_empty() && budget_binds && ep.interventions >= tc.max_interventions {
            skips.push(SkipReason::BudgetSpent {
                used: ep.interventions,
                budget: tc.max_interventions,
            });
        }
        let triggered = !causes.is_empty() && skips.is_empty();

        let step = ep.next_step;
        let measured_pose = measured.map(|s| s.data[(s.steps - 1) * s.channels..].to_vec());
        let observation = Arc::new(input.observation);
        let entry = HistoryEntry {
            position: ep.cache_chunks - 1,
            step: ep.last_chunk_step,
            progress: p,
            accumulated_after: trigger.accumulated,
            observation_after: Arc::clone(&observation),
        };

        // §III-B: anchor retrieval over the history as it will be after this step.
        let hyp = cfg.verification.hypotheses;
        let anchor = if triggered && hyp.prefix {
            let cap = cfg.observation.history_capacity;
            let all: Vec<&HistoryEntry> =
                ep.history.iter().chain(std::iter::once(&entry)).collect();
            let window = &all[all.len().saturating_sub(cap)..];
            let mut recent: Vec<&Observation> = ep.recent.iter().map(|o| o.as_ref()).collect();
            recent.push(&observation);
            let keep = cfg.anchor.reference_observations.min(recent.len());
            let recent = &recent[recent.len() - keep..];
            let reference = mean_observation(recent)?;
            Some(retrieve_anchor(
                window,
                ep.cache_chunks,
                &reference,
                keep,
                AnchorParams {
                    epsilon_p: tc.epsilon_p,
                    r_min: cfg.anchor.r_min,
                    tau_v: cfg.anchor.tau_v,
                },
            )?)
        } else {
            None
        };
        let prefix = anchor
            .as_ref()
            .and_then(|a| a.anchor)
            .map(|anchor| Revision::Prefix { anchor });

        // §III-C: which hypotheses, or a direct commit.
        let mut available = Vec::with_capacity(3);
        if hyp.continue_ {
            available.push(Revision::Continue);
        }
        available.extend(prefix);
        if hyp.reset {
            available.push(Revision::Reset);
        }
        let (action, basis) = if !triggered {
            (Plan::Commit(Revision::Continue), ChoiceBasis::Nominal)
        } else if !cfg.verification.enabled {
            // Table III (iii): the recovered prefix if an anchor exists, else a full reset.
            let choice = prefix
                .or(hyp.reset.then_some(Revision::Reset))
                .unwrap_or(Revision::Continue);
            (Plan::Commit(choice), ChoiceBasis::Unverified)
        } else if let [only] = available[..] {
            (Plan::Commit(only), ChoiceBasis::OnlyCandidate)
        } else {
            (Plan::Verify(available), ChoiceBasis::Verified)
        };
        let (requested, choice, stage) = match &action {
            Plan::Commit(r) => (Vec::new(), *r, Stage::AwaitingCommit),
            Plan::Verify(list) => (list.clone(), Revision::Continue, Stage::AwaitingHypotheses),
        };
        let used = ep.interventions.saturating_add(u32::from(triggered));
        let record = DecisionRecord {
            step,
            cache_chunks: ep.cache_chunks,
            progress: p,
            accumulated_progress: trigger.accumulated,
            peak_progress_before: before.peak,
            peak_progress: trigger.peak,
            stagnation_steps: trigger.stagnation_steps,
            peak_stall_steps: trigger.peak_stall_steps,
            stagnant: stagnation.z,
            admissible,
            arms,
            blocking_arms: blocking,
            triggered,
            trigger_causes: causes,
            skip_reasons: skips,
            interventions_used: used,
            interventions_budget: budget_binds.then_some(tc.max_interventions),
            anchor,
            hypotheses_requested: requested.clone(),
            verification: None,
            choice,
            choice_basis: basis,
            after: PostCommit {
                accumulated_progress: trigger.accumulated,
                peak_progress: trigger.peak,
                stagnation_steps: trigger.stagnation_steps,
                peak_stall_steps: trigger.peak_stall_steps,
                cache_chunks: ep.cache_chunks,
                cooldown_remaining: ep.cooldown_remaining,
            },
        };
        self.pending = Some(Box::new(Pending {
            stage,
            trigger,
            entry,
            observation,
            measured_pose,
            requested,
            record,
        }));
        Ok(StepPlan { step, action })
    }

    /// Scores the generated hypotheses (Eq. 6) and picks `q* = argmax_q J_q`. Needs exactly
    /// one result per requested revision, in any order. On error the step stays pending,
    /// so corrected results can be submitted.
    pub fn submit_hypotheses(&mut self, results: Vec<HypothesisResult>) -> Result<Verdict, Error> {
        const CALL: &str = "submit_hypotheses";
        let cfg = &self.config;
        let pending = match self.pending.as_deref_mut() {
            Some(p) if p.stage == Stage::AwaitingHypotheses => p,
            _ => return Err(self.wrong_phase(CALL)),
        };
        let layout = &cfg.motion.layout;
        let mut slots: Vec<Option<ScoreInputs>> = vec![None; pending.requested.len()];
        for (i, r) in results.iter().enumerate() {
            let Some(k) = pending.requested.iter().position(|q| *q == r.revision) else {
                return Err(Error::UnexpectedHypothesis {
                    index: i,
                    revision: r.revision,
                });
            };
            if slots[k].is_some() {
                return Err(Error::DuplicateHypothesis {
                    index: i,
                    revision: r.revision,
                });
            }
            let field = format!("hypotheses[{i}]");
            r.actions.check(
                layout.channels,
                cfg.motion.action_steps,
                &format!("{field}.actions"),
            )?;
            let p_hat =
                check_progress(r.predicted_progress, &format!("{field}.predicted_progress"))?;
            // e_q = max_v MSE(o_t^v, ô_{t,1}^v).
            let e = match &r.first_frame {
                Some(frame) => {
                    check_observation(
                        frame,
                        &cfg.observation.views,
                        &format!("{field}.first_frame"),
                    )?;
                    Some(max_view_mse(&pending.observation, frame)?)
                }
                None => None,
            };
            // m_q: maximum arm displacement within the predicted chunk, from the measured
            // pose when there is one.
            let path = pending
                .measured_pose
                .as_deref()
                .map(|origin| from_origin(origin, &r.actions));
            let m = max_arm_displacement(&arm_motions(
                path.as_ref().unwrap_or(&r.actions),
                layout,
                cfg.motion.displacement,
                cfg.motion.gripper,
            ));
            slots[k] = Some(ScoreInputs { p_hat, e, m });
        }
        let mut inputs = Vec::with_capacity(slots.len());
        for (k, slot) in slots.into_iter().enumerate() {
            match slot {
                Some(s) => inputs.push((pending.requested[k], s)),
                None => {
                    return Err(Error::MissingHypothesis {
                        revision: pending.requested[k],
                    })
                }
            }
        }

        // A term enters J only if enabled and computable for every hypothesis.
        let wanted = cfg.verification.terms;
        let status = |enabled: bool, available: bool| match (enabled, available) {
            (false, _) => TermStatus::Disabled,
            (true, true) => TermStatus::Active,
            (true, false) => TermStatus::Unavailable,
        };
        let terms = TermStatuses {
            progress: status(
                wanted.progress,
                inputs.iter().all(|(_, s)| s.p_hat.is_some()),
            ),
            visual: status(wanted.visual, inputs.iter().all(|(_, s)| s.e.is_some())),
            motion: status(wanted.motion, true),
        };
        let active = ActiveTerms {
            progress: terms.progress == TermStatus::Active,
            visual: terms.visual == TermStatus::Active,
            motion: terms.motion == TermStatus::Active,
        };
        let params = ScoreParams {
            lambda_c: cfg.verification.lambda_c,
            lambda_m: cfg.verification.lambda_m,
            tau_m: cfg.verification.tau_m,
        };
        let hypotheses: Vec<HypothesisScore> = inputs
            .into_iter()
            .map(|(revision, ScoreInputs { p_hat, e, m })| {
                let parts = score(p_hat, e, m, active, params);
                HypothesisScore {
                    revision,
                    predicted_progress: p_hat,
                    visual_discrepancy: e,
                    motion: m,
                    progress_term: parts.progress_term,
                    visual_term: parts.visual_term,
                    motion_term: parts.motion_term,
                    score: parts.score,
                }
            })
            .collect();
        let scored: Vec<(Revision, f64)> =
            hypotheses.iter().map(|h| (h.revision, h.score)).collect();
        let Some(best) = select(&scored) else {
            // Unreachable: a Verify plan always lists at least two hypotheses.
            return Err(Error::MissingHypothesis {
                revision: Revision::Continue,
            });
        };
        let verification = VerificationRecord { terms, hypotheses };
        let choice = scored[best].0;
        pending.record.choice = choice;
        pending.record.verification = Some(verification.clone());
        pending.stage = Stage::AwaitingCommit;
        Ok(Verdict {
            choice,
            verification,
        })
    }

    /// Records that the server committed the step's choice (the plan's `Commit` revision or
    /// the verdict's choice) and updates the history, counters, budget and cool-down.
    /// Returns the step's final decision record.
    pub fn commit(&mut self) -> Result<DecisionRecord, Error> {
        const CALL: &str = "commit";
        if !matches!(self.pending.as_deref(), Some(p) if p.stage == Stage::AwaitingCommit) {
            return Err(self.wrong_phase(CALL));
        }
        // A pending step implies a started episode.
        let (Some(ep), Some(pending)) = (self.episode.as_mut(), self.pending.take()) else {
            return Err(Error::EmptyHistory { call: CALL });
        };
        let Pending {
            trigger,
            entry,
            observation,
            mut record,
            ..
        } = *pending;
        let cfg = &self.config;

        ep.trigger = trigger;
        ep.history.push_back(entry);
        while ep.history.len() > cfg.observation.history_capacity {
            ep.history.pop_front();
        }
        ep.recent.push_back(observation);
        while ep.recent.len() > cfg.anchor.reference_observations {
            ep.recent.pop_front();
        }

        if record.triggered {
            ep.interventions = ep.interventions.saturating_add(1);
            ep.cooldown_remaining = cfg.trigger.cooldown_steps;
            let after = &cfg.after_recovery;
            match record.choice {
                Revision::Continue => {}
                Revision::Prefix { anchor } => {
                    // Keep cache chunks 0..=anchor.
                    if after.prefix_progress == PrefixProgressPolicy::RollBackToAnchor {
                        if let Some(a) = ep.history.iter().find(|h| h.position == anchor) {
                            ep.trigger.accumulated = a.accumulated_after;
                        }
                    }
                    ep.history.retain(|h| h.position <= anchor);
                    ep.cache_chunks = anchor + 1;
                }
                Revision::Reset => {
                    if after.reset_progress == ResetProgressPolicy::Zero {
                        ep.trigger.accumulated = 0.0;
                    }
                    ep.history.clear();
                    ep.cache_chunks = 0;
                }
            }
            if after.counters == CounterPolicy::Reset {
                ep.trigger.stagnation_steps = 0;
                ep.trigger.peak_stall_steps = 0;
            }
            ep.trigger.peak = match after.peak {
                PeakPolicy::ResetToCurrent => ep.trigger.accumulated,
                // A rollback can raise P above a peak reset at an earlier recovery; the
                // peak stays a maximum of the P values.
                PeakPolicy::Keep => ep.trigger.peak.max(ep.trigger.accumulated),
            };
        } else {
            ep.cooldown_remaining = ep.cooldown_remaining.saturating_sub(1);
        }
        // The chunk generated at this step joins the cache.
        ep.last_chunk_step = record.step;
        ep.cache_chunks += 1;
        ep.next_step += 1;

        record.after = PostCommit {
            accumulated_progress: ep.trigger.accumulated,
            peak_progress: ep.trigger.peak,
            stagnation_steps: ep.trigger.stagnation_steps,
            peak_stall_steps: ep.trigger.peak_stall_steps,
            cache_chunks: ep.cache_chunks,
            cooldown_remaining: ep.cooldown_remaining,
        };
        Ok(record)
    }

    /// Drops a pending step; the state is what it was before `begin_step`. Returns
    /// whether a step was pending.
    pub fn abort_step(&mut self) -> bool {
        self.pending.take().is_some()
    }

    /// One whole step for synchronous callers (tests, replay, a simple server loop):
    /// `begin_step`, then `generate` for the requested hypotheses if any, `submit`, and
    /// `commit`. On any error the step is aborted, so the state is unchanged.
    pub fn step_with<F>(&mut self, input: StepInput, generate: F) -> Result<DecisionRecord, Error>
    where
        F: FnOnce(&[Revision]) -> Vec<HypothesisResult>,
    {
        let plan = self.begin_step(input)?;
        if let Plan::Verify(list) = &plan.action {
            if let Err(e) = self.submit_hypotheses(generate(list)) {
                self.abort_step();
                return Err(e);
            }
        }
        self.commit()
    }
}
