//! TOML text as the `[progress]` and `[fare]` sections of fare's config file: parsed by serde
//! into fare-progress's ProgressConfig and fare-controller's FareConfig, then validated.
//! Nothing may panic; a config that validates must survive a TOML round trip unchanged, and
//! its worst-case progress latency must be computable and checkable against a deadline.
#![no_main]

use std::time::Duration;

use fare_controller::config::FareConfig;
use fare_progress::ProgressConfig;
use libfuzzer_sys::fuzz_target;
use serde::{Deserialize, Serialize};

#[derive(Debug, Deserialize, Serialize, PartialEq)]
struct File {
    progress: Option<ProgressConfig>,
    fare: Option<FareConfig>,
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(file) = toml::from_str::<File>(text) else {
        return;
    };
    if let Some(p) = &file.progress {
        if p.validate("progress").is_ok() {
            let worst = p.worst_case_latency();
            let deadline = Duration::from_secs(10);
            let fits = p.check_deadline("progress", deadline).is_ok();
            assert_eq!(fits, worst.is_none_or(|w| w <= deadline), "{worst:?}");
            round_trip(p);
        }
    }
    if let Some(f) = &file.fare {
        if f.validate().is_ok() {
            round_trip(f);
        }
    }
});

fn round_trip<T>(v: &T)
where
    T: Serialize + for<'de> Deserialize<'de> + PartialEq + std::fmt::Debug,
{
    #[derive(Serialize, Deserialize)]
    struct Wrap<T> {
        v: T,
    }
    let Ok(text) = toml::to_string(&Wrap { v }) else {
        return;
    };
    let back: Wrap<T> = toml::from_str(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert_eq!(&back.v, v, "{text}");
}
