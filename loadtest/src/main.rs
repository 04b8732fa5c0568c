//! `a4a-loadtest`: open-loop gRPC load against an a4a server.
//!
//! Request i is due at `t0 + i / rate`; its latency is measured from that intended send time,
//! so a stalled server is charged for every request it delayed (no coordinated omission).
//! With `--rate 0` the load is closed-loop instead: `--concurrency` clients each send their
//! next request when the previous one returns (throughput at saturation; latencies are then
//! service times). Bounded by `--requests` and `--duration-secs`; loopback only unless
//! `--allow-remote`.
//!
//! Soak runs: `--bad-fraction` mixes in malformed, over-limit and unknown-model requests whose
//! status codes are checked, and `--window-secs` adds a time series (latency, OK and error
//! counts, and with `--server-pid` the server's resident memory) to the report.
//!
//! Scale-out runs: `--endpoints a,b,c` spreads the requests round-robin over several replicas
//! (an endpoint that answers UNAVAILABLE sits out a cool-down) and `--retries N` retries a
//! failed unary call up to N times by the client crate's retry policy; the report then counts
//! requests accepted (issued), succeeded, failed after their retries, and retried, and the time
//! series shows the retried attempts per window, so a replica's death shows as a blip.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use a4a_client::Client;
use a4a_proto::v1 as pb;
use anyhow::{Context, bail};
use clap::{Parser, ValueEnum};
use hdrhistogram::Histogram;
use serde::Serialize;
use tokio::sync::{Semaphore, mpsc};

/// Highest latency the histograms track, µs (one minute).
const MAX_TRACKED_US: u64 = 60_000_000;
/// Significant digits of the histograms.
const HISTOGRAM_DIGITS: u8 = 3;
/// Instruction sent with every request.
const INSTRUCTION: &str = "pick up the red cube";
/// Model name of the unknown-model requests.
const UNKNOWN_MODEL: &str = "a4a-loadtest-no-such-model";
/// Side of the over-limit image: its declared pixel count exceeds the default 16 Mi limit.
const OVERSIZED_SIDE: u32 = 8192;
/// Denoising steps of the over-limit requests, beyond any step limit.
const OVERSIZED_STEPS: u32 = 1_000_000;

#[derive(Parser, Debug, Clone)]
#[command(version, about = "Open-loop gRPC load generator for a4a servers")]
struct Args {
    /// Server endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    endpoint: String,
    /// Several replicas, comma-separated, used round-robin instead of `--endpoint`.
    #[arg(long, value_delimiter = ',')]
    endpoints: Vec<String>,
    /// Retries of a failed Predict (UNAVAILABLE, a broken connection; see the client crate's
    /// retry policy); 0 retries nothing. Streams are never retried.
    #[arg(long, default_value_t = 0)]
    retries: u32,
    /// Also retry RESOURCE_EXHAUSTED.
    #[arg(long)]
    retry_resource_exhausted: bool,
    /// Bound on one request's attempts and backoff sleeps together, milliseconds.
    #[arg(long, default_value_t = 10_000)]
    retry_deadline_ms: u64,
    /// Seconds an endpoint that answered UNAVAILABLE is left out of the rotation.
    #[arg(long, default_value_t = 5.0)]
    eject_secs: f64,
    /// Model to load (default: the first one the server lists).
    #[arg(long)]
    model: Option<String>,
    /// Target request rate, per second; 0 runs closed-loop clients instead.
    #[arg(long, default_value_t = 0.0)]
    rate: f64,
    /// Requests in flight at most (open loop), or clients (closed loop).
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
    /// HTTP/2 connections the requests are spread over (default: one per concurrent request, at most 64).
    #[arg(long)]
    connections: Option<usize>,
    /// Requests to send, warm-up included.
    #[arg(long, default_value_t = 200)]
    requests: usize,
    /// Leading requests left out of the statistics.
    #[arg(long, default_value_t = 10)]
    warmup: usize,
    /// Stop sending after this many seconds, whatever `--requests` says.
    #[arg(long, default_value_t = 60.0)]
    duration_secs: f64,
    /// How images travel.
    #[arg(long, value_enum, default_value_t = ImageMode::Raw)]
    images: ImageMode,
    /// Image width (default: each camera's working width).
    #[arg(long)]
    image_width: Option<u32>,
    /// Image height (default: each camera's working height).
    #[arg(long)]
    image_height: Option<u32>,
    /// Cameras to send, comma-separated (default: every camera the model reads).
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// Call PredictStream instead of Predict.
    #[arg(long)]
    stream: bool,
    /// Per-request deadline in milliseconds (sent as grpc-timeout); 0 means none.
    #[arg(long, default_value_t = 0)]
    timeout_ms: u64,
    /// Write the report as JSON to this file (`-` for stdout, after the table).
    #[arg(long)]
    json: Option<String>,
    /// Label stored in the JSON report (e.g. "batching on, 16 clients").
    #[arg(long, default_value = "")]
    label: String,
    /// Allow a non-loopback endpoint.
    #[arg(long)]
    allow_remote: bool,
    /// Fraction of requests that are bad (malformed state, over-limit image or step count,
    /// unknown model, in turn); their status codes are checked.
    #[arg(long, default_value_t = 0.0)]
    bad_fraction: f64,
    /// Width of the time-series windows, seconds; 0 reports no time series.
    #[arg(long, default_value_t = 0.0)]
    window_secs: f64,
    /// Process id of the server, whose resident memory (VmRSS) is sampled once per window.
    #[arg(long)]
    server_pid: Option<u32>,
}

/// What a request is meant to test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// A valid request.
    Good,
    /// State one value too long: INVALID_ARGUMENT.
    Malformed,
    /// An image above the pixel limit and a step count above the step limit: INVALID_ARGUMENT.
    OverLimit,
    /// A model the server does not have: NOT_FOUND.
    UnknownModel,
}

impl Kind {
    const BAD: [Kind; 3] = [Kind::Malformed, Kind::OverLimit, Kind::UnknownModel];

    /// The kind of request `index` when `fraction` of them are bad, spread evenly.
    fn of(index: usize, fraction: f64) -> Kind {
        let bad_before = (index as f64 * fraction).floor();
        if ((index + 1) as f64 * fraction).floor() > bad_before {
            Kind::BAD[bad_before as usize % Kind::BAD.len()]
        } else {
            Kind::Good
        }
    }

    fn expected(self) -> tonic::Code {
        match self {
            Kind::Good => tonic::Code::Ok,
            Kind::Malformed | Kind::OverLimit => tonic::Code::InvalidArgument,
            Kind::UnknownModel => tonic::Code::NotFound,
        }
    }
}

/// The request of each kind.
#[derive(Clone)]
struct Requests {
    good: pb::PredictRequest,
    malformed: pb::PredictRequest,
    over_limit: pb::PredictRequest,
    unknown_model: pb::PredictRequest,
}

impl Requests {
    fn new(good: pb::PredictRequest) -> Self {
        let mut malformed = good.clone();
        if let Some(obs) = malformed.observation.as_mut() {
            obs.state.push(0.0);
        }
        let mut over_limit = good.clone();
        if let Some(image) = over_limit.observation.as_mut().and_then(|o| o.images.values_mut().next()) {
            // Only the declared size matters: the server refuses it before reading the pixels.
            image.width = OVERSIZED_SIDE;
            image.height = OVERSIZED_SIDE;
        }
        over_limit.sampling = Some(pb::Sampling { num_steps: OVERSIZED_STEPS, ..Default::default() });
        let mut unknown_model = good.clone();
        unknown_model.model = UNKNOWN_MODEL.into();
        Requests { good, malformed, over_limit, unknown_model }
    }

    fn get(&self, kind: Kind) -> &pb::PredictRequest {
        match kind {
            Kind::Good => &self.good,
            Kind::Malformed => &self.malformed,
            Kind::OverLimit => &self.over_limit,
            Kind::UnknownModel => &self.unknown_model,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ImageMode {
    /// Raw RGB8 pixels.
    Raw,
    /// JPEG, encoded once before the run.
    Jpeg,
}

/// One finished request.
struct Sample {
    index: usize,
    intended: Instant,
    sent: Instant,
    done: Instant,
    /// It waited for a free slot because `concurrency` requests were in flight.
    late: bool,
    kind: Kind,
    result: Result<pb::Timing, tonic::Code>,
    /// Codes of the attempts that failed and were retried.
    retried: Vec<tonic::Code>,
}

#[derive(Serialize)]
struct Percentiles {
    p50_ms: f64,
    p90_ms: f64,
    p99_ms: f64,
    max_ms: f64,
    mean_ms: f64,
    samples: u64,
}

impl Percentiles {
    fn of(h: &Histogram<u64>) -> Self {
        let ms = |us: u64| us as f64 / 1e3;
        Percentiles {
            p50_ms: ms(h.value_at_quantile(0.5)),
            p90_ms: ms(h.value_at_quantile(0.9)),
            p99_ms: ms(h.value_at_quantile(0.99)),
            max_ms: ms(h.max()),
            mean_ms: h.mean() / 1e3,
            samples: h.len(),
        }
    }
}

#[derive(Serialize)]
struct Report {
    label: String,
    endpoint: String,
    model: String,
    rpc: &'static str,
    mode: &'static str,
    target_rate: Option<f64>,
    achieved_rate: f64,
    concurrency: usize,
    connections: usize,
    image: String,
    sent: usize,
    measured: usize,
    ok: usize,
    errors: BTreeMap<String, usize>,
    late_starts: usize,
    wall_secs: f64,
    latency: Percentiles,
    service_time: Percentiles,
    server_total: Percentiles,
    server_inference: Percentiles,
    server_queue: Percentiles,
    /// Total minus inference: everything the server adds, queueing included.
    server_overhead: Percentiles,
    /// Total minus inference minus queueing: decoding, preprocessing, transport, encoding.
    server_overhead_unqueued: Percentiles,
    mean_batch_size: f64,
    max_batch_size: u32,
    /// Bad requests sent, and those answered with another code than expected (by kind, code).
    bad: usize,
    bad_unexpected: BTreeMap<String, usize>,
    /// Retries allowed per request.
    retries: u32,
    /// Good requests issued, warm-up included: each one either succeeds or fails after its
    /// retries.
    accepted: usize,
    /// Good requests that ended OK (after retries or not).
    succeeded: usize,
    /// Good requests that failed after their last attempt.
    failed_after_retries: usize,
    /// Good requests that needed at least one retry.
    retried_requests: usize,
    /// Retried attempts, by the code they failed with.
    retried_attempts: BTreeMap<String, usize>,
    /// The time series, when `--window-secs` is set.
    windows: Vec<Window>,
}

/// One time-series window, by completion time.
#[derive(Serialize)]
struct Window {
    start_secs: f64,
    end_secs: f64,
    ok: usize,
    /// Good requests that failed, by code.
    errors: BTreeMap<String, usize>,
    /// Bad requests answered with their expected code.
    bad_expected: usize,
    /// Bad requests answered otherwise.
    bad_unexpected: usize,
    /// Attempts of good requests that failed and were retried.
    retried: usize,
    /// Latency of the good requests from their intended send time.
    p50_ms: f64,
    p99_ms: f64,
    /// The server's VmRSS at the end of the window, MiB.
    server_rss_mib: Option<f64>,
}

/// Resident memory of process `pid` in MiB (`VmRSS` of `/proc/<pid>/status`).
fn rss_mib(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn histogram() -> anyhow::Result<Histogram<u64>> {
    Histogram::new_with_bounds(1, MAX_TRACKED_US, HISTOGRAM_DIGITS).context("histogram bounds")
}

fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX).clamp(1, MAX_TRACKED_US)
}

fn is_loopback(endpoint: &str) -> bool {
    let rest = endpoint.split_once("://").map_or(endpoint, |(_, r)| r);
    let host_port = rest.split('/').next().unwrap_or(rest);
    let host = if let Some(v6) = host_port.strip_prefix('[') {
        v6.split(']').next().unwrap_or("")
    } else {
        host_port.rsplit_once(':').map_or(host_port, |(h, _)| h)
    };
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// A deterministic test pattern, different per camera.
fn pattern(width: u32, height: u32, seed: u8) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x as u8).wrapping_add(seed), (y as u8).wrapping_mul(3), ((x ^ y) as u8).wrapping_add(seed * 7)])
    })
}

fn build_request(args: &Args, info: &pb::ModelInfo) -> anyhow::Result<(pb::PredictRequest, String)> {
    let mut obs = a4a_client::Observation::new();
    let mut described = Vec::new();
    if let Some(unknown) = args.cameras.iter().find(|c| !info.cameras.iter().any(|m| &m.name == *c)) {
        bail!("--cameras: the model has no camera {unknown:?}");
    }
    for (i, cam) in info.cameras.iter().enumerate() {
        if !args.cameras.is_empty() && !args.cameras.contains(&cam.name) {
            continue;
        }
        let (w, h) = (args.image_width.unwrap_or(cam.width), args.image_height.unwrap_or(cam.height));
        let img = pattern(w, h, i as u8);
        obs = match args.images {
            ImageMode::Raw => obs.image(&cam.name, &img),
            ImageMode::Jpeg => obs.jpeg_from(&cam.name, &img, a4a_client::DEFAULT_JPEG_QUALITY)?,
        };
        described.push(format!("{}:{w}x{h}", cam.name));
    }
    let state: Vec<f32> = (0..info.state_dim).map(|i| 0.1 * i as f32).collect();
    obs = obs.state(state).instruction(INSTRUCTION);
    let mode = if args.images == ImageMode::Raw { "raw" } else { "jpeg" };
    let request = a4a_client::PredictOptions::default().request(&info.name, obs);
    Ok((request, format!("{mode} {}", described.join(" "))))
}

/// One request: its timing or final code, and the codes of its retried attempts.
async fn call(
    client: &Client,
    request: pb::PredictRequest,
    stream: bool,
    timeout: Option<Duration>,
) -> (Result<pb::Timing, tonic::Code>, Vec<tonic::Code>) {
    if !stream {
        let out = client.predict_request(request, timeout).await;
        let code = |e: a4a_client::ClientError| e.code().unwrap_or(tonic::Code::Unknown);
        let result = out.result.map_err(code).and_then(|r| r.timing.ok_or(tonic::Code::Internal));
        return (result, out.retried);
    }
    (call_stream(client, request, timeout).await, Vec::new())
}

async fn call_stream(
    client: &Client,
    request: pb::PredictRequest,
    timeout: Option<Duration>,
) -> Result<pb::Timing, tonic::Code> {
    let mut raw = client.raw();
    let mut req = tonic::Request::new(request);
    if let Some(t) = timeout {
        req.set_timeout(t);
    }
    let mut messages = raw.predict_stream(req).await.map_err(|s| s.code())?.into_inner();
    loop {
        match messages.message().await.map_err(|s| s.code())? {
            Some(msg) if msg.timing.is_some() => return msg.timing.ok_or(tonic::Code::Internal),
            Some(_) => {}
            None => return Err(tonic::Code::Internal),
        }
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.concurrency == 0 || args.requests == 0 {
        bail!("--concurrency and --requests must be at least 1");
    }
    let rate_ok = args.rate.is_finite() && args.rate >= 0.0;
    if !rate_ok {
        bail!("--rate must be a number >= 0");
    }
    if !(args.duration_secs.is_finite() && args.duration_secs > 0.0) {
        bail!("--duration-secs must be > 0");
    }
    let connections = args.connections.unwrap_or(args.concurrency.min(64)).max(1);
    let endpoints = if args.endpoints.is_empty() { vec![args.endpoint.clone()] } else { args.endpoints.clone() };
    if let Some(remote) = endpoints.iter().find(|e| !args.allow_remote && !is_loopback(e)) {
        bail!("{remote} is not a loopback address; pass --allow-remote to load another host");
    }
    if !(args.eject_secs.is_finite() && args.eject_secs >= 0.0) {
        bail!("--eject-secs must be >= 0");
    }
    let mut policy = a4a_client::RetryPolicy::new(args.retries.saturating_add(1))
        .with_deadline(Some(Duration::from_millis(args.retry_deadline_ms)));
    policy.retry_resource_exhausted = args.retry_resource_exhausted;
    let options = a4a_client::ConnectOptions::new().retry(policy).ejection(Duration::from_secs_f64(args.eject_secs));
    let mut clients = Vec::with_capacity(connections);
    for _ in 0..connections {
        let client = if endpoints.len() == 1 {
            Client::connect_with(endpoints[0].clone(), &options).await
        } else {
            Client::connect_many(endpoints.iter().cloned(), &options)
        };
        clients.push(client.with_context(|| format!("connecting to {}", endpoints.join(",")))?);
    }
    let info = match &args.model {
        Some(name) => clients[0].model_info(name).await?,
        None => clients[0].list_models().await?.into_iter().next().context("the server lists no model")?,
    };
    if !(args.bad_fraction.is_finite() && (0.0..=1.0).contains(&args.bad_fraction)) {
        bail!("--bad-fraction must be within 0..=1");
    }
    if !(args.window_secs.is_finite() && args.window_secs >= 0.0) {
        bail!("--window-secs must be >= 0");
    }
    let (request, image) = build_request(&args, &info)?;
    let requests = Requests::new(request);
    let timeout = (args.timeout_ms > 0).then(|| Duration::from_millis(args.timeout_ms));

    let (tx, mut rx) = mpsc::unbounded_channel::<Sample>();
    let t0 = Instant::now();
    let stop_at = t0 + Duration::from_secs_f64(args.duration_secs);
    // Entry k is the server's RSS at the end of window k.
    let rss = Arc::new(std::sync::Mutex::new(Vec::<Option<f64>>::new()));
    let rss_sampler = (args.window_secs > 0.0).then(|| {
        let (window, pid, rss) = (Duration::from_secs_f64(args.window_secs), args.server_pid, Arc::clone(&rss));
        tokio::spawn(async move {
            let mut at = t0 + window;
            loop {
                tokio::time::sleep_until(at.into()).await;
                let sample = pid.and_then(rss_mib);
                rss.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(sample);
                at += window;
            }
        })
    });
    let sender = {
        let args = args.clone();
        tokio::spawn(async move {
            if args.rate > 0.0 {
                open_loop(&args, clients, requests, timeout, tx, t0, stop_at).await
            } else {
                closed_loop(&args, clients, requests, timeout, tx, stop_at).await
            }
        })
    };

    let mut samples = Vec::with_capacity(args.requests);
    while let Some(s) = rx.recv().await {
        samples.push(s);
    }
    let sent = sender.await.context("sender task")?;
    debug_assert_eq!(sent, samples.len(), "every request sent is answered or fails");
    let wall = t0.elapsed();
    if let Some(task) = rss_sampler {
        task.abort();
        // The last, partial window ends now.
        let last = args.server_pid.and_then(rss_mib);
        rss.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(last);
    }
    let rss = std::mem::take(&mut *rss.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
    let report = summarize(&args, &info.name, image, connections, sent, samples, wall, t0, &rss)?;
    print_table(&report);
    match args.json.as_deref() {
        Some("-") => println!("{}", serde_json::to_string_pretty(&report)?),
        Some(path) => std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {path}"))?,
        None => {}
    }
    Ok(())
}

/// Sends request i at `t0 + i / rate`, at most `concurrency` in flight; returns how many were sent.
async fn open_loop(
    args: &Args,
    clients: Vec<Client>,
    requests: Requests,
    timeout: Option<Duration>,
    tx: mpsc::UnboundedSender<Sample>,
    t0: Instant,
    stop_at: Instant,
) -> usize {
    let permits = Arc::new(Semaphore::new(args.concurrency));
    let interval = Duration::from_secs_f64(1.0 / args.rate);
    let mut sent = 0;
    for index in 0..args.requests {
        let intended = t0 + interval.mul_f64(index as f64);
        if intended >= stop_at {
            break;
        }
        tokio::time::sleep_until(intended.into()).await;
        let late = permits.available_permits() == 0;
        let Ok(permit) = Arc::clone(&permits).acquire_owned().await else { break };
        let client = clients[index % clients.len()].clone();
        let kind = Kind::of(index, args.bad_fraction);
        let (request, tx, stream) = (requests.get(kind).clone(), tx.clone(), args.stream);
        tokio::spawn(async move {
            let sent = Instant::now();
            let (result, retried) = call(&client, request, stream, timeout).await;
            let _ = tx.send(Sample { index, intended, sent, done: Instant::now(), late, kind, result, retried });
            drop(permit);
        });
        sent += 1;
    }
    sent
}

/// `concurrency` clients, each sending its next request when the previous one returns.
async fn closed_loop(
    args: &Args,
    clients: Vec<Client>,
    requests: Requests,
    timeout: Option<Duration>,
    tx: mpsc::UnboundedSender<Sample>,
    stop_at: Instant,
) -> usize {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let next = Arc::new(AtomicUsize::new(0));
    let issued = Arc::new(AtomicUsize::new(0));
    let total = args.requests;
    let mut workers = Vec::with_capacity(args.concurrency);
    for w in 0..args.concurrency {
        let client = clients[w % clients.len()].clone();
        let (requests, tx, stream, fraction) = (requests.clone(), tx.clone(), args.stream, args.bad_fraction);
        let (next, issued) = (Arc::clone(&next), Arc::clone(&issued));
        workers.push(tokio::spawn(async move {
            loop {
                let index = next.fetch_add(1, Ordering::Relaxed);
                if index >= total || Instant::now() >= stop_at {
                    break;
                }
                issued.fetch_add(1, Ordering::Relaxed);
                let kind = Kind::of(index, fraction);
                let sent = Instant::now();
                let (result, retried) = call(&client, requests.get(kind).clone(), stream, timeout).await;
                let done = Instant::now();
                let _ = tx.send(Sample { index, intended: sent, sent, done, late: false, kind, result, retried });
            }
        }));
    }
    drop(tx);
    for w in workers {
        let _ = w.await;
    }
    issued.load(Ordering::Relaxed)
}

#[allow(clippy::too_many_arguments)]
fn summarize(
    args: &Args,
    model: &str,
    image: String,
    connections: usize,
    sent: usize,
    mut samples: Vec<Sample>,
    wall: Duration,
    t0: Instant,
    rss: &[Option<f64>],
) -> anyhow::Result<Report> {
    samples.sort_by_key(|s| s.index);
    let good: Vec<&Sample> = samples.iter().filter(|s| s.kind == Kind::Good).collect();
    let succeeded = good.iter().filter(|s| s.result.is_ok()).count();
    let mut retried_attempts = BTreeMap::new();
    for code in good.iter().flat_map(|s| &s.retried) {
        *retried_attempts.entry(a4a_proto::code_name(*code).to_string()).or_insert(0) += 1;
    }
    let measured: Vec<&Sample> = samples.iter().filter(|s| s.index >= args.warmup).collect();
    let (mut latency, mut service) = (histogram()?, histogram()?);
    let (mut total, mut inference, mut queue) = (histogram()?, histogram()?, histogram()?);
    let (mut overhead, mut own) = (histogram()?, histogram()?);
    let mut errors = BTreeMap::new();
    let (mut ok, mut late, mut batch_sum, mut max_batch) = (0usize, 0usize, 0u64, 0u32);
    let (mut bad, mut bad_unexpected) = (0usize, BTreeMap::new());
    for s in &measured {
        late += usize::from(s.late);
        if s.kind != Kind::Good {
            bad += 1;
            let code = s.result.as_ref().map_or_else(|c| *c, |_| tonic::Code::Ok);
            if code != s.kind.expected() {
                let key = format!("{:?}: {}", s.kind, a4a_proto::code_name(code));
                *bad_unexpected.entry(key).or_insert(0) += 1;
            }
            continue;
        }
        match &s.result {
            Ok(t) => {
                ok += 1;
                latency.record(micros(s.done.duration_since(s.intended)))?;
                service.record(micros(s.done.duration_since(s.sent)))?;
                total.record(t.total_us.clamp(1, MAX_TRACKED_US))?;
                inference.record(t.inference_us.clamp(1, MAX_TRACKED_US))?;
                queue.record(t.queue_us.clamp(1, MAX_TRACKED_US))?;
                overhead.record(t.total_us.saturating_sub(t.inference_us).clamp(1, MAX_TRACKED_US))?;
                let busy = t.inference_us + t.queue_us;
                own.record(t.total_us.saturating_sub(busy).clamp(1, MAX_TRACKED_US))?;
                batch_sum += u64::from(t.batch_size);
                max_batch = max_batch.max(t.batch_size);
            }
            Err(code) => *errors.entry(a4a_proto::code_name(*code).to_string()).or_insert(0) += 1,
        }
    }
    let windows = if args.window_secs > 0.0 { time_series(&measured, t0, args.window_secs, rss)? } else { Vec::new() };
    let window = match (measured.first(), measured.iter().map(|s| s.done).max()) {
        (Some(first), Some(last)) => last.duration_since(first.intended).as_secs_f64(),
        _ => 0.0,
    };
    Ok(Report {
        label: args.label.clone(),
        endpoint: if args.endpoints.is_empty() { args.endpoint.clone() } else { args.endpoints.join(",") },
        model: model.to_string(),
        rpc: if args.stream { "PredictStream" } else { "Predict" },
        mode: if args.rate > 0.0 { "open-loop" } else { "closed-loop" },
        target_rate: (args.rate > 0.0).then_some(args.rate),
        achieved_rate: if window > 0.0 { ok as f64 / window } else { 0.0 },
        concurrency: args.concurrency,
        connections,
        image,
        sent,
        measured: measured.len(),
        ok,
        errors,
        late_starts: late,
        wall_secs: wall.as_secs_f64(),
        latency: Percentiles::of(&latency),
        service_time: Percentiles::of(&service),
        server_total: Percentiles::of(&total),
        server_inference: Percentiles::of(&inference),
        server_queue: Percentiles::of(&queue),
        server_overhead: Percentiles::of(&overhead),
        server_overhead_unqueued: Percentiles::of(&own),
        mean_batch_size: if ok > 0 { batch_sum as f64 / ok as f64 } else { 0.0 },
        max_batch_size: max_batch,
        bad,
        bad_unexpected,
        retries: args.retries,
        accepted: good.len(),
        succeeded,
        failed_after_retries: good.len() - succeeded,
        retried_requests: good.iter().filter(|s| !s.retried.is_empty()).count(),
        retried_attempts,
        windows,
    })
}

/// Buckets the samples by completion time into windows of `width` seconds from `t0`.
fn time_series(samples: &[&Sample], t0: Instant, width: f64, rss: &[Option<f64>]) -> anyhow::Result<Vec<Window>> {
    let index = |s: &Sample| (s.done.duration_since(t0).as_secs_f64() / width) as usize;
    let n = samples.iter().map(|s| index(s) + 1).max().unwrap_or(0);
    let mut windows = Vec::with_capacity(n);
    for k in 0..n {
        let mut latency = histogram()?;
        let (mut ok, mut errors, mut bad_expected, mut bad_unexpected) = (0, BTreeMap::new(), 0, 0);
        let mut retried = 0;
        for s in samples.iter().filter(|s| index(s) == k) {
            if s.kind == Kind::Good {
                retried += s.retried.len();
            }
            let code = s.result.as_ref().map_or_else(|c| *c, |_| tonic::Code::Ok);
            match (s.kind, code) {
                (Kind::Good, tonic::Code::Ok) => {
                    ok += 1;
                    latency.record(micros(s.done.duration_since(s.intended)))?;
                }
                (Kind::Good, code) => *errors.entry(a4a_proto::code_name(code).to_string()).or_insert(0) += 1,
                (kind, code) if code == kind.expected() => bad_expected += 1,
                _ => bad_unexpected += 1,
            }
        }
        let ms = |q: f64| if latency.is_empty() { 0.0 } else { latency.value_at_quantile(q) as f64 / 1e3 };
        windows.push(Window {
            start_secs: k as f64 * width,
            end_secs: (k + 1) as f64 * width,
            ok,
            errors,
            bad_expected,
            bad_unexpected,
            retried,
            p50_ms: ms(0.5),
            p99_ms: ms(0.99),
            server_rss_mib: rss.get(k).copied().flatten(),
        });
    }
    Ok(windows)
}

fn print_table(r: &Report) {
    println!("a4a-loadtest {} {} on {} ({}, {})", r.rpc, r.model, r.endpoint, r.mode, r.image);
    let target = r.target_rate.map_or("closed loop".to_string(), |t| format!("{t:.1}/s"));
    println!(
        "  rate      target {target}, achieved {:.1}/s   concurrency {}   connections {}",
        r.achieved_rate, r.concurrency, r.connections
    );
    println!(
        "  requests  sent {}, measured {} (after warm-up), ok {}, late starts {}, wall {:.1} s",
        r.sent, r.measured, r.ok, r.late_starts, r.wall_secs
    );
    if !r.errors.is_empty() {
        let list: Vec<String> = r.errors.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!("  errors    {}", list.join(", "));
    }
    if r.retries > 0 {
        let codes: Vec<String> = r.retried_attempts.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let codes = if codes.is_empty() { "none".to_string() } else { codes.join(", ") };
        println!(
            "  retries   up to {} per request: accepted {}, succeeded {}, failed after retries {}, retried {} (attempts retried: {codes})",
            r.retries, r.accepted, r.succeeded, r.failed_after_retries, r.retried_requests
        );
    }
    if r.bad > 0 {
        let wrong: Vec<String> = r.bad_unexpected.iter().map(|(k, v)| format!("{k} x{v}")).collect();
        let wrong = if wrong.is_empty() { "none".to_string() } else { wrong.join(", ") };
        println!("  bad       sent {} (malformed, over-limit, unknown model), unexpected codes: {wrong}", r.bad);
    }
    println!("  batch     mean {:.2}, max {}", r.mean_batch_size, r.max_batch_size);
    println!("  {:<36} {:>9} {:>9} {:>9} {:>9}", "ms", "p50", "p90", "p99", "max");
    for (name, p) in [
        ("latency (from intended send)", &r.latency),
        ("service time (from actual send)", &r.service_time),
        ("server total", &r.server_total),
        ("server queue", &r.server_queue),
        ("server inference", &r.server_inference),
        ("server overhead (total - inference)", &r.server_overhead),
        ("  of which not queueing", &r.server_overhead_unqueued),
    ] {
        println!("  {name:<36} {:>9.3} {:>9.3} {:>9.3} {:>9.3}", p.p50_ms, p.p90_ms, p.p99_ms, p.max_ms);
    }
    if r.windows.is_empty() {
        return;
    }
    println!(
        "  {:>11} {:>7} {:>7} {:>8} {:>8} {:>9} {:>9} {:>9} {:>9}",
        "window s", "ok", "errors", "retried", "bad ok", "bad wrong", "p50 ms", "p99 ms", "RSS MiB"
    );
    for w in &r.windows {
        let errors: usize = w.errors.values().sum();
        let rss = w.server_rss_mib.map_or("-".to_string(), |m| format!("{m:.1}"));
        println!(
            "  {:>11} {:>7} {:>7} {:>8} {:>8} {:>9} {:>9.2} {:>9.2} {:>9}",
            format!("{:.0}-{:.0}", w.start_secs, w.end_secs),
            w.ok,
            errors,
            w.retried,
            w.bad_expected,
            w.bad_unexpected,
            w.p50_ms,
            w.p99_ms,
            rss
        );
    }
    let rss: Vec<f64> = r.windows.iter().filter_map(|w| w.server_rss_mib).collect();
    if let (Some(first), Some(min), Some(max)) =
        (rss.first(), rss.iter().copied().reduce(f64::min), rss.iter().copied().reduce(f64::max))
    {
        println!(
            "  RSS       first window {first:.1} MiB, min {min:.1}, max {max:.1} ({:+.1}% of the first)",
            (max - first) / first * 100.0
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_endpoints() {
        for ok in
            ["http://127.0.0.1:50051", "127.0.0.1:1", "http://localhost:9", "http://[::1]:50051", "http://127.0.0.2:5"]
        {
            assert!(is_loopback(ok), "{ok}");
        }
        for remote in ["http://10.0.0.1:50051", "http://example.invalid:80", "http://[2001:db8::1]:1"] {
            assert!(!is_loopback(remote), "{remote}");
        }
    }

    #[test]
    fn bad_requests_are_spread_evenly_and_rotate_kinds() {
        let kinds: Vec<Kind> = (0..100).map(|i| Kind::of(i, 0.1)).collect();
        let bad: Vec<Kind> = kinds.iter().copied().filter(|k| *k != Kind::Good).collect();
        assert_eq!(bad.len(), 10);
        assert_eq!(&bad[..3], &Kind::BAD);
        assert!(kinds[..9].iter().all(|k| *k == Kind::Good), "{kinds:?}");
        assert!((0..50).all(|i| Kind::of(i, 0.0) == Kind::Good));
        assert!((0..50).all(|i| Kind::of(i, 1.0) != Kind::Good));
    }

    #[test]
    fn own_rss_is_readable() {
        let rss = rss_mib(std::process::id()).expect("VmRSS of this process");
        assert!(rss > 0.0);
    }

    #[test]
    fn percentiles_come_from_the_histogram() {
        let mut h = histogram().expect("bounds");
        for v in 1..=100u64 {
            h.record(v * 1000).expect("in range");
        }
        let p = Percentiles::of(&h);
        assert!((p.p50_ms - 50.0).abs() < 0.1, "{}", p.p50_ms);
        assert!((p.p99_ms - 99.0).abs() < 0.1, "{}", p.p99_ms);
        assert!((p.max_ms - 100.0).abs() < 0.1, "{}", p.max_ms);
    }
}
