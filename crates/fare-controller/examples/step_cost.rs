//! Cost of the controller per chunk boundary at the default working resolution with a
//! full history (64 chunks): a nominal step, and a recovery step (anchor retrieval over
//! the whole history + scoring three hypotheses). Prints medians over repeated runs.
//!
//! `cargo run --release -p fare-controller --example step_cost`

use fare_controller::{
    ActionChunk, Controller, FareConfig, HypothesisResult, Observation, Plan, Revision, StepInput,
    View,
};
use std::time::{Duration, Instant};

const REPEATS: usize = 200;
const STEPS: usize = 32;
const CHANNELS: usize = 16;

fn obs(cfg: &FareConfig, v: f32) -> Observation {
    Observation::new(
        cfg.observation
            .views
            .iter()
            .map(|s| View::filled(s.width, s.height, s.channels, v).unwrap())
            .collect(),
    )
}

fn actions(dx: f32) -> ActionChunk {
    let mut data = vec![0.0f32; STEPS * CHANNELS];
    for t in 0..STEPS {
        data[t * CHANNELS] = dx * t as f32 / STEPS as f32;
        data[t * CHANNELS + 7] = 1.0;
    }
    ActionChunk::new(data, STEPS, CHANNELS)
}

fn input(cfg: &FareConfig, v: f32, p: f32) -> StepInput {
    StepInput {
        executed_actions: actions(0.05),
        robot_state: None,
        observation: obs(cfg, v),
        progress: Some(p),
    }
}

fn median(mut d: Vec<Duration>) -> Duration {
    d.sort_unstable();
    d[d.len() / 2]
}

fn main() {
    let mut cfg = FareConfig::default();
    cfg.trigger.n_s = 1; // a single stall triggers
    cfg.trigger.n_k = u32::MAX; // ... and only a stall (P saturates while filling)
    cfg.anchor.tau_v = 1.0; // every candidate in range is scored
    let mut ctl = Controller::new(cfg.clone()).unwrap();
    ctl.start_episode(obs(&cfg, 0.0)).unwrap();
    // Fill the history with progressing chunks.
    for i in 0..cfg.observation.history_capacity + 4 {
        let v = (i % 10) as f32 / 10.0;
        let plan = ctl.begin_step(input(&cfg, v, 0.9)).unwrap();
        assert_eq!(plan.action, Plan::Commit(Revision::Continue));
        ctl.commit().unwrap();
    }
    println!(
        "history: {} chunks, {:.2} MB of pixels held",
        ctl.history_len(),
        ctl.memory_bytes() as f64 / 1e6
    );

    let mut nominal = Vec::with_capacity(REPEATS);
    let mut retrieval = Vec::with_capacity(REPEATS);
    let mut scoring = Vec::with_capacity(REPEATS);
    for _ in 0..REPEATS {
        // Nominal: validation, trigger update, admissibility, commit.
        let mut c = ctl.clone();
        let i = input(&cfg, 0.5, 0.9);
        let t = Instant::now();
        let plan = c.begin_step(i).unwrap();
        c.commit().unwrap();
        nominal.push(t.elapsed());
        assert_eq!(plan.action, Plan::Commit(Revision::Continue));

        // Recovery: begin_step runs the anchor retrieval over the full history.
        let mut c = ctl.clone();
        let i = input(&cfg, 0.5, 0.0);
        let t = Instant::now();
        let plan = c.begin_step(i).unwrap();
        retrieval.push(t.elapsed());
        let Plan::Verify(req) = plan.action else {
            panic!("expected verification")
        };
        let results: Vec<HypothesisResult> = req
            .iter()
            .map(|r| HypothesisResult {
                revision: *r,
                first_frame: Some(obs(&cfg, 0.4)),
                predicted_progress: Some(0.2),
                actions: actions(0.05),
            })
            .collect();
        let t = Instant::now();
        c.submit_hypotheses(results).unwrap();
        c.commit().unwrap();
        scoring.push(t.elapsed());
    }
    println!(
        "nominal step (begin_step + commit): median {:?}",
        median(nominal)
    );
    println!(
        "recovery begin_step (trigger + retrieval over {} chunks): median {:?}",
        cfg.observation.history_capacity,
        median(retrieval)
    );
    println!("submit 3 hypotheses + commit: median {:?}", median(scoring));
}
