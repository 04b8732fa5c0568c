//! Prometheus metrics: names, buckets, and the global recorder ([`crate::exporter`] serves it
//! on its own port).
//!
//! Without an installed recorder (tests, the offline runner) every macro is a no-op.

use std::time::Duration;

use metrics::{Unit, describe_counter, describe_gauge, describe_histogram};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

/// Requests answered, by `model`, `rpc` and status `code` (rendered with a `_total` suffix).
pub const REQUESTS: &str = "a4a_requests";
/// Receive-to-send latency per request, by `model` and `rpc`.
pub const REQUEST_DURATION: &str = "a4a_request_duration_seconds";
/// Time from enqueueing to the start of the request's batch, by `model`.
pub const QUEUE_DURATION: &str = "a4a_queue_duration_seconds";
/// Decoding, validation and `Policy::prepare` per request, by `model`.
pub const PREPROCESS_DURATION: &str = "a4a_preprocess_duration_seconds";
/// One batch's forward pass on the model thread, by `model`.
pub const INFERENCE_DURATION: &str = "a4a_inference_duration_seconds";
/// Building the response from the model output, by `model`.
pub const POSTPROCESS_DURATION: &str = "a4a_postprocess_duration_seconds";
/// Requests per forward pass, by `model`.
pub const BATCH_SIZE: &str = "a4a_batch_size";
/// Admitted requests (preprocessing or queued) not yet in a batch, by `model`.
pub const QUEUE_DEPTH: &str = "a4a_queue_depth";
/// Jobs dropped before running, by `model` and `reason` (`cancelled`, `deadline_exceeded`).
pub const JOBS_DROPPED: &str = "a4a_jobs_dropped";
/// 1 once the model has run its warm-up forward and serves, else 0, by `model`.
pub const MODEL_READY: &str = "a4a_model_ready";
/// Open connections of the openpi WebSocket endpoint.
pub const OPENPI_CONNECTIONS: &str = "a4a_openpi_connections";
/// Duration of the warm-up forward, by `model`.
pub const WARMUP_DURATION: &str = "a4a_warmup_duration_seconds";
/// Calls refused for their token, by `reason` (`missing`, `malformed`, `unknown`, `scope`).
pub const AUTH_REFUSED: &str = "a4a_auth_refused";
/// Outputs refused because they held NaN or infinity, by `model` (rendered with `_total`).
pub const NONFINITE_OUTPUTS: &str = "a4a_nonfinite_outputs";
/// Forward passes stopped before they finished (callers gone, deadlines or the drain deadline
/// passed), by `model` (rendered with `_total`).
pub const FORWARDS_STOPPED: &str = "a4a_forwards_stopped";
/// Open `Session` streams, by `model`.
pub const SESSIONS_OPEN: &str = "a4a_sessions_open";
/// Session observations replaced by a newer one before they ran, by `model`.
pub const SESSION_SUPERSEDED: &str = "a4a_session_superseded_observations";
/// Measured session turnaround in control steps (the delay estimate's samples), by `model`.
pub const SESSION_DELAY_STEPS: &str = "a4a_session_delay_steps";

/// Hot reloads, by `model` and `result` (`reloaded`, `unchanged`, `load_failed`,
/// `warmup_failed`, `refused`; rendered with `_total`).
pub const RELOADS: &str = "a4a_reloads";

/// Latency buckets, seconds: 100 µs to 60 s.
const LATENCY_BUCKETS: &[f64] = &[
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
];
/// Batch-size buckets (requests).
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0, 128.0, 256.0];

/// Delay buckets, control steps.
const DELAY_STEP_BUCKETS: &[f64] = &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 16.0, 20.0, 25.0, 32.0, 50.0];

/// Errors of the metrics recorder.
#[derive(Debug, thiserror::Error)]
#[error("metrics recorder: {0}")]
pub struct MetricsError(#[from] metrics_exporter_prometheus::BuildError);

/// Installs the global recorder (once per process) and returns the handle that renders it;
/// [`crate::exporter::serve`] serves it and runs its upkeep.
pub fn install() -> Result<PrometheusHandle, MetricsError> {
    let handle = PrometheusBuilder::new()
        .with_recommended_naming(true)
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), LATENCY_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full(BATCH_SIZE.into()), BATCH_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full(SESSION_DELAY_STEPS.into()), DELAY_STEP_BUCKETS)?
        .install_recorder()?;
    describe();
    Ok(handle)
}

fn describe() {
    describe_counter!(REQUESTS, "Requests answered, by model, rpc and gRPC status code.");
    describe_histogram!(REQUEST_DURATION, Unit::Seconds, "Receive-to-send latency per request.");
    describe_histogram!(QUEUE_DURATION, Unit::Seconds, "Time from enqueueing to the start of the batch.");
    describe_histogram!(PREPROCESS_DURATION, Unit::Seconds, "Image decoding, validation and preprocessing.");
    describe_histogram!(INFERENCE_DURATION, Unit::Seconds, "Forward pass of one batch.");
    describe_histogram!(POSTPROCESS_DURATION, Unit::Seconds, "Building the response from the model output.");
    describe_histogram!(BATCH_SIZE, Unit::Count, "Requests per forward pass.");
    describe_gauge!(QUEUE_DEPTH, Unit::Count, "Admitted requests not yet in a batch.");
    describe_counter!(JOBS_DROPPED, "Jobs dropped before running (cancelled, deadline_exceeded).");
    describe_gauge!(MODEL_READY, "1 once the model has warmed up and serves.");
    describe_gauge!(OPENPI_CONNECTIONS, Unit::Count, "Open connections of the openpi WebSocket endpoint.");
    describe_gauge!(WARMUP_DURATION, Unit::Seconds, "Duration of the warm-up forward.");
    describe_counter!(AUTH_REFUSED, "Calls refused for their bearer token, by reason.");
    describe_counter!(NONFINITE_OUTPUTS, "Outputs refused with INTERNAL because they held NaN or infinity.");
    describe_counter!(
        FORWARDS_STOPPED,
        "Forward passes stopped early: callers gone, deadlines or the drain deadline passed."
    );
    describe_gauge!(SESSIONS_OPEN, Unit::Count, "Open Session streams.");
    describe_counter!(SESSION_SUPERSEDED, "Session observations replaced by a newer one before they ran.");
    describe_counter!(RELOADS, "Hot reloads, by model and result.");
    describe_histogram!(SESSION_DELAY_STEPS, Unit::Count, "Measured session turnaround in control steps.");
}

/// Records a duration in seconds on histogram `name` for `model`.
pub fn observe(name: &'static str, model: &str, d: Duration) {
    metrics::histogram!(name, "model" => model.to_string()).record(d.as_secs_f64());
}
