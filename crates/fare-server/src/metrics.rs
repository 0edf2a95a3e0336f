//! Prometheus metrics, all named `fare_*`. The recorder is process-global, so only the
//! binary installs it (from `[metrics]`); libraries and tests just emit.
//!
//! | metric | kind | labels |
//! |---|---|---|
//! | `fare_steps_total` | counter | `outcome` (ok or the error class) |
//! | `fare_step_duration_seconds` | histogram | |
//! | `fare_sessions_active` | gauge | |
//! | `fare_sessions_created_total` | counter | |
//! | `fare_sessions_closed_total` | counter | `reason` (client, idle) |
//! | `fare_triggers_total` | counter | |
//! | `fare_recoveries_total` | counter | `choice` (prefix, reset) |
//! | `fare_rejected_total` | counter | `reason` (max_sessions, session_queue_full, engine_queue_full, unauthenticated) |
//! | `fare_engine_jobs_running` | gauge | |
//! | `fare_trace_errors_total` | counter | |

use std::net::SocketAddr;

use metrics_exporter_prometheus::PrometheusBuilder;

/// Installs the global Prometheus recorder with an HTTP listener on `bind` (`/metrics`).
/// Call from inside the tokio runtime.
pub fn install_prometheus(bind: SocketAddr) -> Result<(), String> {
    PrometheusBuilder::new()
        .with_http_listener(bind)
        .install()
        .map_err(|e| format!("cannot start the metrics exporter on {bind}: {e}"))?;
    describe();
    Ok(())
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!("fare_steps_total", "Steps served, by outcome.");
    describe_histogram!(
        "fare_step_duration_seconds",
        Unit::Seconds,
        "Arrival-to-response time of successful steps."
    );
    describe_gauge!("fare_sessions_active", "Sessions held.");
    describe_counter!("fare_sessions_created_total", "Sessions created.");
    describe_counter!("fare_sessions_closed_total", "Sessions closed, by reason.");
    describe_counter!(
        "fare_triggers_total",
        "Steps where FaRe attempted recovery."
    );
    describe_counter!(
        "fare_recoveries_total",
        "Committed recoveries (a Prefix or Reset chosen), by choice."
    );
    describe_counter!(
        "fare_rejected_total",
        "Requests refused by a limit or auth, by reason."
    );
    describe_gauge!("fare_engine_jobs_running", "Blocking engine jobs running.");
    describe_counter!(
        "fare_trace_errors_total",
        "Trace records that could not be written."
    );
}
