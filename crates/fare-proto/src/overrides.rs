//! Per-session FaRe overrides by name: the one place that maps a `KEY` and a value onto the
//! wire's [`v1::FareSettings`], for every front end that takes overrides as names (`fare
//! demo --fare KEY=VALUE`, the websocket front end's `fare: {key: value}` on reset). The
//! server validates the result exactly as a CreateSession's.

use crate::v1::{self, Hypothesis};

/// A value given for one key.
#[derive(Debug, Clone, PartialEq)]
pub enum OverrideValue {
    /// Text, parsed as the key needs (`true`, `0.05`, `continue,reset`).
    Text(String),
    /// A bool.
    Bool(bool),
    /// A number.
    Number(f64),
    /// A list of names (`hypotheses`).
    List(Vec<String>),
}

/// The keys [`set`] accepts.
pub const KEYS: &[&str] = &[
    "trigger",
    "prefix",
    "verification",
    "score_progress",
    "score_visual",
    "score_motion",
    "budget_without_trigger",
    "epsilon_p",
    "tau_a",
    "tau_g",
    "tau_v",
    "lambda_c",
    "lambda_m",
    "tau_m",
    "n_s",
    "n_k",
    "r_min",
    "max_interventions",
    "cooldown_steps",
    "hypotheses",
];

fn flag(key: &str, v: &OverrideValue) -> Result<Option<bool>, String> {
    match v {
        OverrideValue::Bool(b) => Ok(Some(*b)),
        OverrideValue::Text(t) => t
            .trim()
            .parse()
            .map(Some)
            .map_err(|_| format!("{key}: expected true or false, got {t:?}")),
        other => Err(format!("{key}: expected true or false, got {other:?}")),
    }
}

fn number(key: &str, v: &OverrideValue) -> Result<Option<f32>, String> {
    match v {
        OverrideValue::Number(n) => Ok(Some(*n as f32)),
        OverrideValue::Text(t) => t
            .trim()
            .parse()
            .map(Some)
            .map_err(|_| format!("{key}: expected a number, got {t:?}")),
        other => Err(format!("{key}: expected a number, got {other:?}")),
    }
}

fn count(key: &str, v: &OverrideValue) -> Result<Option<u32>, String> {
    match v {
        OverrideValue::Number(n) if *n >= 0.0 && n.fract() == 0.0 && *n <= f64::from(u32::MAX) => {
            Ok(Some(*n as u32))
        }
        OverrideValue::Text(t) => t
            .trim()
            .parse()
            .map(Some)
            .map_err(|_| format!("{key}: expected a count, got {t:?}")),
        other => Err(format!("{key}: expected a count, got {other:?}")),
    }
}

fn hypotheses(v: &OverrideValue) -> Result<Vec<i32>, String> {
    let names: Vec<String> = match v {
        OverrideValue::Text(t) => t.split(',').map(|s| s.trim().to_owned()).collect(),
        OverrideValue::List(l) => l.clone(),
        other => return Err(format!("hypotheses: expected names, got {other:?}")),
    };
    names
        .iter()
        .map(|h| match h.as_str() {
            "continue" => Ok(Hypothesis::Continue as i32),
            "prefix" => Ok(Hypothesis::Prefix as i32),
            "reset" => Ok(Hypothesis::Reset as i32),
            other => Err(format!("hypotheses: unknown hypothesis {other:?}")),
        })
        .collect()
}

/// Sets `key` in `f`. Errors name the key and say what it expects.
pub fn set(f: &mut v1::FareSettings, key: &str, value: &OverrideValue) -> Result<(), String> {
    match key {
        "trigger" => f.trigger = flag(key, value)?,
        "prefix" => f.prefix = flag(key, value)?,
        "verification" => f.verification = flag(key, value)?,
        "score_progress" => f.score_progress = flag(key, value)?,
        "score_visual" => f.score_visual = flag(key, value)?,
        "score_motion" => f.score_motion = flag(key, value)?,
        "budget_without_trigger" => f.budget_without_trigger = flag(key, value)?,
        "epsilon_p" => f.epsilon_p = number(key, value)?,
        "tau_a" => f.tau_a = number(key, value)?,
        "tau_g" => f.tau_g = number(key, value)?,
        "tau_v" => f.tau_v = number(key, value)?,
        "lambda_c" => f.lambda_c = number(key, value)?,
        "lambda_m" => f.lambda_m = number(key, value)?,
        "tau_m" => f.tau_m = number(key, value)?,
        "n_s" => f.n_s = count(key, value)?,
        "n_k" => f.n_k = count(key, value)?,
        "r_min" => f.r_min = count(key, value)?,
        "max_interventions" => f.max_interventions = count(key, value)?,
        "cooldown_steps" => f.cooldown_steps = count(key, value)?,
        "hypotheses" => f.hypotheses = hypotheses(value)?,
        other => {
            return Err(format!(
                "unknown key {other:?} (one of: {})",
                KEYS.join(", ")
            ))
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_take_text_and_typed_values() {
        let mut f = v1::FareSettings::default();
        set(&mut f, "trigger", &OverrideValue::Text("false".into())).unwrap();
        set(&mut f, "score_visual", &OverrideValue::Bool(true)).unwrap();
        set(&mut f, "tau_g", &OverrideValue::Number(10.0)).unwrap();
        set(&mut f, "n_s", &OverrideValue::Text(" 3 ".into())).unwrap();
        set(&mut f, "n_k", &OverrideValue::Number(4.0)).unwrap();
        set(
            &mut f,
            "hypotheses",
            &OverrideValue::List(vec!["continue".into(), "reset".into()]),
        )
        .unwrap();
        assert_eq!(f.trigger, Some(false));
        assert_eq!(f.score_visual, Some(true));
        assert_eq!(f.tau_g, Some(10.0));
        assert_eq!((f.n_s, f.n_k), (Some(3), Some(4)));
        assert_eq!(
            f.hypotheses,
            vec![Hypothesis::Continue as i32, Hypothesis::Reset as i32]
        );
        for (k, v, want) in [
            ("tau_x", OverrideValue::Bool(true), "unknown key"),
            (
                "trigger",
                OverrideValue::Text("maybe".into()),
                "expected true or false",
            ),
            ("n_k", OverrideValue::Number(-1.0), "expected a count"),
            ("n_k", OverrideValue::Number(1.5), "expected a count"),
            (
                "hypotheses",
                OverrideValue::Text("continue,undo".into()),
                "unknown hypothesis",
            ),
            ("epsilon_p", OverrideValue::Bool(true), "expected a number"),
        ] {
            let e = set(&mut f, k, &v).unwrap_err();
            assert!(
                e.contains(want) && e.contains(k.split('_').next().unwrap()),
                "{k}: {e}"
            );
        }
    }
}
