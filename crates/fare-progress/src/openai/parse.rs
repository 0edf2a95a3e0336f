//! Reading GRM's answer: `<score>±NN%</score>`, falling back to the last `NN%` in the text,
//! clamped to [−100, 100] and divided by 100. No score means *invalid*, never 0.

/// The clamp of a GRM score, in percent.
pub const MAX_PERCENT: f64 = 100.0;

const OPEN_TAG: &str = "<score>";
const CLOSE_TAG: &str = "</score>";
/// U+2212, which models sometimes write instead of an ASCII hyphen.
const UNICODE_MINUS: char = '\u{2212}';

/// The progress value p ∈ [−1, 1] in a GRM answer, or `None` when it holds no score.
///
/// Rules, in order:
/// 1. the last `<score>…</score>` (tags matched case-insensitively) whose content is a
///    signed number with an optional `%`, e.g. `+12%`, `-5`, `0%`, `+7.5%`;
/// 2. otherwise the last signed number immediately followed by `%` anywhere in the text;
/// 3. otherwise `None`.
///
/// The percentage is clamped to [−100, 100] and divided by 100.
pub fn parse_score(answer: &str) -> Option<f32> {
    let percent = tagged_score(answer).or_else(|| last_percent(answer))?;
    Some((percent.clamp(-MAX_PERCENT, MAX_PERCENT) / MAX_PERCENT) as f32)
}

/// The last `<score>` tag with a parsable content.
fn tagged_score(answer: &str) -> Option<f64> {
    // ASCII lowercasing keeps byte offsets, so indices carry over to `answer`.
    let lower = answer.to_ascii_lowercase();
    let mut found = None;
    let mut from = 0;
    while let Some(open) = lower[from..].find(OPEN_TAG) {
        let start = from + open + OPEN_TAG.len();
        let Some(close) = lower[start..].find(CLOSE_TAG) else {
            break;
        };
        if let Some(v) = parse_signed_percent(&answer[start..start + close]) {
            found = Some(v);
        }
        from = start + close + CLOSE_TAG.len();
    }
    found
}

/// `[+|-|−] digits[.digits] [%]`, surrounded by optional whitespace.
fn parse_signed_percent(s: &str) -> Option<f64> {
    let s = s.trim();
    let s = s.strip_suffix('%').unwrap_or(s).trim_end();
    let (negative, rest) = split_sign(s);
    let rest = rest.trim_start();
    if !is_plain_number(rest) {
        return None;
    }
    let v: f64 = rest.parse().ok()?;
    Some(if negative { -v } else { v })
}

fn split_sign(s: &str) -> (bool, &str) {
    if let Some(r) = s.strip_prefix('+') {
        (false, r)
    } else if let Some(r) = s.strip_prefix('-') {
        (true, r)
    } else if let Some(r) = s.strip_prefix(UNICODE_MINUS) {
        (true, r)
    } else {
        (false, s)
    }
}

/// Digits with at most one inner decimal point (no exponent, no `inf`/`nan`).
fn is_plain_number(s: &str) -> bool {
    let mut parts = s.splitn(2, '.');
    let int = parts.next().unwrap_or("");
    let frac = parts.next();
    !int.is_empty()
        && int.bytes().all(|b| b.is_ascii_digit())
        && frac.is_none_or(|f| !f.is_empty() && f.bytes().all(|b| b.is_ascii_digit()))
}

/// The last `±NN%` (optional spaces before the `%`) in free text.
fn last_percent(answer: &str) -> Option<f64> {
    let chars: Vec<char> = answer.chars().collect();
    for pct in (0..chars.len()).rev().filter(|&i| chars[i] == '%') {
        let mut end = pct;
        while end > 0 && chars[end - 1].is_whitespace() {
            end -= 1;
        }
        let mut start = end;
        while start > 0 && (chars[start - 1].is_ascii_digit() || chars[start - 1] == '.') {
            start -= 1;
        }
        // A number glued to a word (`1e3%`, `v2%`) is not a score.
        if start > 0 && chars[start - 1].is_alphanumeric() {
            continue;
        }
        let number: String = chars[start..end].iter().collect();
        let number = number.trim_start_matches('.');
        if !is_plain_number(number) {
            continue;
        }
        let Ok(v) = number.parse::<f64>() else {
            continue;
        };
        let negative = start > 0 && matches!(chars[start - 1], '-' | UNICODE_MINUS);
        return Some(if negative { -v } else { v });
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tagged_scores() {
        assert_eq!(parse_score("<score>+35%</score>"), Some(0.35));
        assert_eq!(parse_score("<score>-12%</score>"), Some(-0.12));
        assert_eq!(parse_score("<score>0%</score>"), Some(0.0));
        assert_eq!(parse_score("<SCORE> + 7.5 % </Score>"), Some(0.075));
        assert_eq!(parse_score("<score>\u{2212}20%</score>"), Some(-0.2));
        assert_eq!(parse_score("<score>40</score>"), Some(0.4));
        // The last parsable tag wins.
        assert_eq!(
            parse_score("draft <score>+10%</score> final <score>-30%</score>"),
            Some(-0.3)
        );
        assert_eq!(
            parse_score("<score>+10%</score> then <score>n/a</score>"),
            Some(0.1)
        );
    }

    #[test]
    fn clamped() {
        assert_eq!(parse_score("<score>+150%</score>"), Some(1.0));
        assert_eq!(parse_score("<score>-250%</score>"), Some(-1.0));
        assert_eq!(parse_score("progress 99999999999999999999999%"), Some(1.0));
    }

    #[test]
    fn fallback_to_last_percent() {
        assert_eq!(parse_score("I estimate about 35% progress."), Some(0.35));
        assert_eq!(parse_score("from 10% to -20 %"), Some(-0.2));
        assert_eq!(parse_score("<score>about 15%</score>"), Some(0.15));
        assert_eq!(parse_score("<score>+5%"), Some(0.05));
        assert_eq!(parse_score("ratio 3.5% ok"), Some(0.035));
    }

    #[test]
    fn garbage_is_none() {
        for s in [
            "",
            "no idea",
            "<score>high</score>",
            "%%%",
            "<score></score>",
            "<score>+inf%</score>",
            "<score>1e3%</score>",
            ". %",
        ] {
            assert_eq!(parse_score(s), None, "{s:?}");
        }
    }
}
