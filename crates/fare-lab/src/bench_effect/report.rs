//! The results of `fare-lab bench-effect`: the summary object (results.json and `--json`), the
//! markdown table, the success plot (PNG via plotters) and the per-episode records.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use fare_sim::FailureKind;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use serde::Serialize;

use super::label::LabelSummary;
use super::{BenchEffectArgs, EpisodeRecord, Run, Variant};
use crate::demo::failures_label;
use fare_cli::stats::{self, Paired};

/// Seed of the paired bootstrap (fixed: the same outcomes give the same interval).
pub const BOOTSTRAP_SEED: u64 = 0x6661_7265;

/// A success rate with its 95% Wilson interval.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rate {
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95% Wilson interval.
    pub ci95: [f64; 2],
}

impl Rate {
    fn of<'a>(eps: impl IntoIterator<Item = &'a EpisodeRecord>) -> Self {
        let (mut n, mut k) = (0, 0);
        for e in eps {
            n += 1;
            k += usize::from(e.success);
        }
        Rate {
            episodes: n,
            successes: k,
            success_rate: if n == 0 { 0.0 } else { k as f64 / n as f64 },
            ci95: stats::wilson(k, n),
        }
    }
}

/// One variant's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VariantSummary {
    /// Episodes run.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95% Wilson interval of the rate.
    pub ci95: [f64; 2],
    /// Committed recoveries per episode.
    pub recoveries_per_episode: f64,
    /// Committed hypothesis at each recovery.
    pub chosen: BTreeMap<String, usize>,
    /// What fired each recovery.
    pub triggers: BTreeMap<String, usize>,
    /// Stagnation detected but recovery deferred, by reason.
    pub deferrals: BTreeMap<String, usize>,
    /// Recoveries that ran after the episode's first injected failure.
    pub recoveries_after_failure: usize,
    /// Recoveries that ran with no injected failure before them.
    pub recoveries_without_failure: usize,
    /// Success among the episodes in which each failure kind was injected.
    pub by_failure: BTreeMap<String, Rate>,
    /// Success among the episodes with no injected failure.
    pub no_failure: Rate,
    /// Median server time per chunk (ms).
    pub chunk_ms_p50: f64,
    /// Mean server time per chunk (ms).
    pub chunk_ms_mean: f64,
    /// 95th percentile of the server time per chunk (ms).
    pub chunk_ms_p95: f64,
    /// Mean engine time per episode (encode + model, ms).
    pub model_ms_per_episode: f64,
    /// Mean chunks per episode.
    pub chunks_per_episode: f64,
    /// Episodes in which an arm ever caught the block.
    pub grasped_rate: f64,
    /// The policy's own misses (a gripper closed with the block out of reach) per episode.
    pub closed_away_per_episode: f64,
    /// Median horizontal distance of those misses to the block (metres; 0 without any).
    pub closed_away_distance_p50_m: f64,
    /// Median end-effector height at those misses (metres).
    pub closed_away_height_p50_m: f64,
    /// Median horizontal gripper-block distance at the first time the policy closed a
    /// gripper in an episode (grasp or miss; metres; 0 without any).
    pub first_close_distance_p50_m: f64,
    /// The same over every close.
    pub close_distance_p50_m: f64,
    /// Mean oracle progress Φ at the end of an episode.
    pub final_phi_mean: f64,
    /// With `--label-hypotheses`: the counterfactual labels of the first recoveries.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub labels: Option<LabelSummary>,
    /// With `--label-hypotheses` and `base` in the run: the perfect-chooser ceiling, the
    /// success rate if every labelled episode took a hypothesis that succeeds when forced
    /// (where one does) and every other seed kept base's outcome (up to its first recovery a
    /// variant's episode is base's: the same scene and failures).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub perfect_chooser: Option<Ceiling>,
}

/// The perfect-chooser ceiling of a labelled variant, against base on the same seeds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Ceiling {
    /// The ceiling's success rate and interval, over the seeds both ran.
    pub rate: Rate,
    /// Base's successes on those seeds.
    pub base_successes: usize,
    /// (ceiling - base) / seeds.
    pub over_base: f64,
}

impl Ceiling {
    /// `eps`: the variant's episodes; `base`: base's, matched by seed.
    fn of(eps: &[&EpisodeRecord], base: &[&EpisodeRecord]) -> Self {
        let base: BTreeMap<u64, bool> = base.iter().map(|e| (e.seed, e.success)).collect();
        let (mut n, mut k, mut kb) = (0, 0, 0);
        for e in eps {
            let Some(&b) = base.get(&e.seed) else {
                continue;
            };
            let some = e.label.as_ref().is_some_and(|l| l.some_succeeds());
            n += 1;
            kb += usize::from(b);
            k += usize::from(b || some);
        }
        let frac = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
        Ceiling {
            rate: Rate {
                episodes: n,
                successes: k,
                success_rate: frac(k),
                ci95: stats::wilson(k, n),
            },
            base_successes: kb,
            over_base: frac(k) - frac(kb),
        }
    }
}

impl VariantSummary {
    fn of(eps: &[&EpisodeRecord]) -> Self {
        let n = eps.len();
        let rate = Rate::of(eps.iter().copied());
        let mut chosen = BTreeMap::new();
        let mut triggers = BTreeMap::new();
        let mut deferrals = BTreeMap::new();
        let (mut after, mut without) = (0, 0);
        let mut chunk_ms = Vec::new();
        for e in eps {
            let first_failure = e.failures.iter().map(|f| f.1).min();
            for (step, why, choice) in &e.recovery_steps {
                *chosen.entry(choice.clone()).or_insert(0) += 1;
                *triggers.entry(why.clone()).or_insert(0) += 1;
                match first_failure {
                    Some(f) if f < *step => after += 1,
                    _ => without += 1,
                }
            }
            for (k, v) in &e.deferrals {
                *deferrals.entry(k.clone()).or_insert(0) += v;
            }
            chunk_ms.extend_from_slice(&e.chunk_ms);
        }
        let by_failure = FailureKind::ALL
            .into_iter()
            .map(|k| {
                let with = eps
                    .iter()
                    .copied()
                    .filter(|e| e.failures.iter().any(|f| f.0 == k.name()));
                (k.name().to_owned(), Rate::of(with))
            })
            .filter(|(_, r)| r.episodes > 0)
            .collect();
        let nf = n.max(1) as f64;
        VariantSummary {
            episodes: n,
            successes: rate.successes,
            success_rate: rate.success_rate,
            ci95: rate.ci95,
            recoveries_per_episode: eps.iter().map(|e| f64::from(e.recoveries)).sum::<f64>() / nf,
            chosen,
            triggers,
            deferrals,
            recoveries_after_failure: after,
            recoveries_without_failure: without,
            by_failure,
            no_failure: Rate::of(eps.iter().copied().filter(|e| e.failures.is_empty())),
            chunk_ms_p50: stats::quantile(&chunk_ms, 0.5),
            chunk_ms_mean: stats::mean(&chunk_ms),
            chunk_ms_p95: stats::quantile(&chunk_ms, 0.95),
            model_ms_per_episode: eps.iter().map(|e| e.model_ms).sum::<f64>() / nf,
            chunks_per_episode: eps.iter().map(|e| e.chunks as f64).sum::<f64>() / nf,
            grasped_rate: eps.iter().filter(|e| e.grasped).count() as f64 / nf,
            closed_away_per_episode: eps.iter().map(|e| e.closed_away.len() as f64).sum::<f64>()
                / nf,
            closed_away_distance_p50_m: stats::quantile(
                &eps.iter()
                    .flat_map(|e| e.closed_away.iter().map(|c| f64::from(c.1)))
                    .collect::<Vec<_>>(),
                0.5,
            ),
            closed_away_height_p50_m: stats::quantile(
                &eps.iter()
                    .flat_map(|e| e.closed_away.iter().map(|c| f64::from(c.2)))
                    .collect::<Vec<_>>(),
                0.5,
            ),
            first_close_distance_p50_m: stats::quantile(
                &eps.iter()
                    .filter_map(|e| e.closes.first().map(|c| f64::from(c.1)))
                    .collect::<Vec<_>>(),
                0.5,
            ),
            close_distance_p50_m: stats::quantile(
                &eps.iter()
                    .flat_map(|e| e.closes.iter().map(|c| f64::from(c.1)))
                    .collect::<Vec<_>>(),
                0.5,
            ),
            final_phi_mean: eps.iter().map(|e| f64::from(e.final_phi)).sum::<f64>() / nf,
            labels: eps.iter().any(|e| e.label.is_some()).then(|| {
                LabelSummary::of(
                    eps.iter()
                        .filter_map(|e| e.label.as_ref().map(|l| (l, e.success))),
                )
            }),
            perfect_chooser: None,
        }
    }
}

/// The summary object of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// Episodes per variant.
    pub episodes: u32,
    /// Progress source of executed chunks (`oracle` or `goal`).
    pub progress: String,
    /// The injected failures.
    pub failures: String,
    /// First episode seed.
    pub seed: u64,
    /// What the seeds are for (`evaluation`, `calibration`, `training range`).
    pub seed_role: String,
    /// Executed action steps per episode at most (every variant's budget).
    pub max_steps: u64,
    /// Chunks per episode at most, when capped on top of the steps.
    pub max_chunks: Option<u32>,
    /// The model served.
    pub model: String,
    /// Variants in the order they ran.
    pub order: Vec<String>,
    /// Per variant.
    pub variants: BTreeMap<String, VariantSummary>,
    /// Per variant other than `base`, against `base` on the same seeds (present when
    /// `base` ran).
    pub paired: BTreeMap<String, Paired>,
    /// FaRe overrides on top of every variant's row (`--fare`; empty: the paper's values).
    pub overrides: Vec<String>,
    /// Whether the clients sent the measured robot state (else FaRe's motion measures read
    /// the executed actions).
    pub robot_state: bool,
    /// Wall time of the run (s).
    pub wall_s: f64,
}

impl Report {
    /// Summarises `run`.
    pub fn new(args: &BenchEffectArgs, run: &Run) -> Self {
        let of = |v: Variant| -> Vec<&EpisodeRecord> {
            run.episodes
                .iter()
                .filter(|e| e.variant == v.name())
                .collect()
        };
        let mut variants = BTreeMap::new();
        let mut paired = BTreeMap::new();
        let base_eps = of(Variant::Base);
        let base: Vec<bool> = base_eps.iter().map(|e| e.success).collect();
        for &v in &args.variants {
            let eps = of(v);
            let mut summary = VariantSummary::of(&eps);
            if summary.labels.is_some() && !base_eps.is_empty() {
                summary.perfect_chooser = Some(Ceiling::of(&eps, &base_eps));
            }
            variants.insert(v.name().to_owned(), summary);
            if v != Variant::Base && !base.is_empty() {
                let mine: Vec<bool> = eps.iter().map(|e| e.success).collect();
                paired.insert(
                    v.name().to_owned(),
                    stats::paired(&mine, &base, BOOTSTRAP_SEED),
                );
            }
        }
        Report {
            episodes: args.episodes,
            progress: args.progress.name().to_owned(),
            failures: failures_label(&args.failures),
            seed: args.seed,
            seed_role: super::seed_role(args.seed, args.episodes)
                .unwrap_or("mixed")
                .to_owned(),
            max_steps: args.max_steps,
            max_chunks: args.max_chunks,
            model: run.model.clone(),
            order: args.variants.iter().map(|v| v.name().to_owned()).collect(),
            variants,
            paired,
            overrides: args.fare.clone(),
            robot_state: !args.without_robot_state,
            wall_s: run.wall.as_secs_f64(),
        }
    }
}

fn counts(m: &BTreeMap<String, usize>) -> String {
    if m.is_empty() {
        return "-".into();
    }
    m.iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The markdown table of a report.
pub fn markdown(r: &Report) -> String {
    let mut s = format!(
        "fare-lab bench-effect: {} episodes per variant, progress {}, failures: {}, seeds {}..{} ({}), at most {} action steps{}, robot state {}, model {}, {:.0} s\n\n",
        r.episodes,
        r.progress,
        r.failures,
        r.seed,
        r.seed + u64::from(r.episodes),
        r.seed_role,
        r.max_steps,
        r.max_chunks
            .map_or_else(String::new, |c| format!(" and {c} chunks")),
        if r.robot_state { "sent" } else { "not sent" },
        r.model,
        r.wall_s
    );
    if !r.overrides.is_empty() {
        s.push_str(&format!(
            "FaRe overrides on every variant with FaRe on: {} (not the paper's defaults)\n\n",
            r.overrides.join(", ")
        ));
    }
    s.push_str("| variant | success | 95% CI | vs base (95% CI) | wins/losses, McNemar p | recoveries/ep | chosen | triggers | deferred | after failure / without | chunk ms p50 / p95 | model s/ep |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for name in &r.order {
        let v = &r.variants[name];
        let vs = r.paired.get(name).map_or_else(
            || ("-".to_owned(), "-".to_owned()),
            |p| {
                (
                    format!("{:+.3} ({:+.3}, {:+.3})", p.diff, p.ci95[0], p.ci95[1]),
                    format!("{}/{}, p={:.3}", p.wins, p.losses, p.mcnemar_p),
                )
            },
        );
        s.push_str(&format!(
            "| {name} | {}/{} = {:.3} | {:.3}-{:.3} | {} | {} | {:.2} | {} | {} | {} | {} / {} | {:.0} / {:.0} | {:.2} |\n",
            v.successes,
            v.episodes,
            v.success_rate,
            v.ci95[0],
            v.ci95[1],
            vs.0,
            vs.1,
            v.recoveries_per_episode,
            counts(&v.chosen),
            counts(&v.triggers),
            counts(&v.deferrals),
            v.recoveries_after_failure,
            v.recoveries_without_failure,
            v.chunk_ms_p50,
            v.chunk_ms_p95,
            v.model_ms_per_episode / 1e3,
        ));
    }
    s.push_str("\nWhat the policy did (ground truth from the simulator):\n\n| variant | grasped | first close: distance p50 (cm) | own misses/ep | miss distance p50 (cm) | miss height p50 (cm) | final Φ mean | chunks/ep |\n|---|---|---|---|---|---|---|---|\n");
    for name in &r.order {
        let v = &r.variants[name];
        s.push_str(&format!(
            "| {name} | {:.2} | {:.1} | {:.2} | {:.1} | {:.1} | {:.3} | {:.1} |\n",
            v.grasped_rate,
            v.first_close_distance_p50_m * 100.0,
            v.closed_away_per_episode,
            v.closed_away_distance_p50_m * 100.0,
            v.closed_away_height_p50_m * 100.0,
            v.final_phi_mean,
            v.chunks_per_episode
        ));
    }
    if r.variants.values().any(|v| v.labels.is_some()) {
        s.push_str("\nCounterfactual labels of each recovered episode's first recovery (`--label-hypotheses`: the episode run again with that hypothesis forced there and no recovery after it; Prefix counts only where an anchor qualified):\n\n| variant | labelled | success if continue | if prefix (no anchor) | if reset | some succeeds | chosen succeeds | chosen is a best | variant succeeded | inconsistent | perfect chooser (95% CI), vs base |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
        for name in &r.order {
            let Some(l) = &r.variants[name].labels else {
                continue;
            };
            let n = l.episodes - l.inconsistent;
            let of = |k: &str| format!("{}/{n}", l.success_if.get(k).copied().unwrap_or(0));
            let ceiling = r.variants[name].perfect_chooser.as_ref().map_or_else(
                || "-".to_owned(),
                |c| {
                    format!(
                        "{}/{} = {:.3} ({:.3}-{:.3}), {:+.3}",
                        c.rate.successes,
                        c.rate.episodes,
                        c.rate.success_rate,
                        c.rate.ci95[0],
                        c.rate.ci95[1],
                        c.over_base
                    )
                },
            );
            s.push_str(&format!(
                "| {name} | {} | {} | {} ({}) | {} | {}/{n} | {}/{n} | {}/{n} | {}/{n} | {} | {ceiling} |\n",
                l.episodes,
                of("continue"),
                of("prefix"),
                l.prefix_without_anchor,
                of("reset"),
                l.some_succeeds,
                l.chosen_succeeds,
                l.chosen_is_best,
                l.variant_successes,
                l.inconsistent
            ));
        }
    }
    let kinds: Vec<&str> = FailureKind::ALL.iter().map(|k| k.name()).collect();
    if r.variants.values().any(|v| !v.by_failure.is_empty()) {
        s.push_str("\nSuccess by injected failure (episodes with that kind; a mixed episode counts under each of its kinds):\n\n");
        s.push_str(&format!(
            "| variant | no failure | {} |\n",
            kinds.join(" | ")
        ));
        s.push_str(&format!("|---|---|{}\n", "---|".repeat(kinds.len())));
        let cell = |r: Option<&Rate>| {
            r.map_or("-".to_owned(), |r| {
                format!(
                    "{}/{} ({:.2}-{:.2})",
                    r.successes, r.episodes, r.ci95[0], r.ci95[1]
                )
            })
        };
        for name in &r.order {
            let v = &r.variants[name];
            let row: Vec<String> = kinds.iter().map(|k| cell(v.by_failure.get(*k))).collect();
            s.push_str(&format!(
                "| {name} | {} | {} |\n",
                cell((v.no_failure.episodes > 0).then_some(&v.no_failure)),
                row.join(" | ")
            ));
        }
    }
    s
}

/// Draws success rates with their Wilson intervals, one bar per variant, to a PNG.
pub fn plot_success(r: &Report, path: &Path) -> Result<()> {
    crate::plot::register_fonts();
    let n = r.order.len();
    let width = (160 + 70 * n as u32).max(480);
    let height = 360u32;
    let mut buf = vec![0u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing: {e:?}");
        root.fill(&WHITE).map_err(err)?;
        let title = format!(
            "task success, 95% Wilson intervals ({} episodes, progress {}, failures: {})",
            r.episodes, r.progress, r.failures
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (crate::plot::FONT, 14))
            .margin(12)
            .x_label_area_size(60)
            .y_label_area_size(48)
            .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..1f64)
            .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
        let order = r.order.clone();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n.max(1))
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    order.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc("success rate")
            .label_style((crate::plot::FONT, 12))
            .draw()
            .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
        let base = r.variants.get("base").map(|v| v.success_rate);
        for (i, name) in r.order.iter().enumerate() {
            let v = &r.variants[name];
            let x = i as f64;
            let colour = if name == "base" {
                RGBColor(150, 150, 150)
            } else {
                RGBColor(46, 110, 180)
            };
            chart
                .draw_series([Rectangle::new(
                    [(x - 0.3, 0.0), (x + 0.3, v.success_rate)],
                    colour.filled(),
                )])
                .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
            chart
                .draw_series([
                    PathElement::new(vec![(x, v.ci95[0]), (x, v.ci95[1])], BLACK.stroke_width(2)),
                    PathElement::new(vec![(x - 0.1, v.ci95[0]), (x + 0.1, v.ci95[0])], BLACK),
                    PathElement::new(vec![(x - 0.1, v.ci95[1]), (x + 0.1, v.ci95[1])], BLACK),
                ])
                .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
        }
        if let Some(b) = base {
            chart
                .draw_series([DashedPathElement::new(
                    vec![(-0.5, b), (n as f64 - 0.5, b)],
                    5,
                    4,
                    RGBColor(120, 120, 120),
                )])
                .map_err(|e| anyhow::anyhow!("drawing: {e:?}"))?;
        }
        root.present().map_err(err)?;
    }
    image::save_buffer(path, &buf, width, height, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Writes results.json, results.md, success.png and episodes.jsonl into `dir`.
pub fn write_all(dir: &Path, r: &Report, episodes: &[EpisodeRecord]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(
        dir.join("results.json"),
        serde_json::to_string_pretty(r)? + "\n",
    )
    .with_context(|| format!("cannot write {}/results.json", dir.display()))?;
    std::fs::write(dir.join("results.md"), markdown(r))
        .with_context(|| format!("cannot write {}/results.md", dir.display()))?;
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(dir.join("episodes.jsonl"))
            .with_context(|| format!("cannot write {}/episodes.jsonl", dir.display()))?,
    );
    for e in episodes {
        writeln!(f, "{}", serde_json::to_string(e)?)?;
    }
    f.flush()?;
    plot_success(r, &dir.join("success.png"))
}

#[cfg(test)]
mod tests {
    use super::super::label::{Forced, HypothesisLabel};
    use super::*;

    fn episode(seed: u64, success: bool, label: Option<HypothesisLabel>) -> EpisodeRecord {
        EpisodeRecord {
            variant: if label.is_some() { "fare" } else { "base" }.into(),
            seed,
            success,
            success_step: None,
            steps: 0,
            chunks: 0,
            recoveries: u32::from(label.is_some()),
            failures: Vec::new(),
            recovery_steps: Vec::new(),
            deferrals: BTreeMap::new(),
            final_phi: 0.0,
            grasped: false,
            closed_away: Vec::new(),
            closes: Vec::new(),
            chunk_ms: Vec::new(),
            model_ms: 0.0,
            label,
        }
    }

    fn label(chunk_of_reset: u64, reset_succeeds: bool) -> HypothesisLabel {
        let forced = |chunk, committed: &str, success| Forced {
            chunk: Some(chunk),
            committed: committed.into(),
            success,
            final_phi: 0.0,
        };
        HypothesisLabel {
            chunk: 2,
            chosen: "continue".into(),
            forced: [
                ("continue".to_owned(), forced(2, "continue", false)),
                ("prefix".to_owned(), forced(2, "continue", true)),
                (
                    "reset".to_owned(),
                    forced(chunk_of_reset, "reset", reset_succeeds),
                ),
            ]
            .into(),
        }
    }

    #[test]
    fn the_perfect_chooser_takes_the_best_forced_run_or_base() {
        let base = [
            episode(10, true, None),
            episode(11, false, None),
            episode(12, false, None),
            episode(13, false, None),
            episode(14, false, None),
        ];
        let fare = [
            // Unlabelled: base's outcome stands (a success here).
            episode(10, false, None),
            // A forced Reset succeeds: the ceiling gains it.
            episode(11, false, Some(label(2, true))),
            // Only the anchorless Prefix (a Continue in truth) "succeeded": no gain.
            episode(12, false, Some(label(2, false))),
            // Inconsistent label (the forced Reset recovered elsewhere): no gain.
            episode(13, false, Some(label(3, true))),
            // A seed base did not run is left out.
            episode(99, true, Some(label(2, true))),
        ];
        let c = Ceiling::of(
            &fare.iter().collect::<Vec<_>>(),
            &base.iter().collect::<Vec<_>>(),
        );
        assert_eq!(
            (c.rate.episodes, c.rate.successes, c.base_successes),
            (4, 2, 1)
        );
        assert!((c.over_base - 0.25).abs() < 1e-12);
        assert_eq!(c.rate.ci95, stats::wilson(2, 4));
    }
}
