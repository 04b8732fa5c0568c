//! The runtime half of hardening: non-finite outputs never leave as OK, a forward stops once
//! nobody waits for it, every call is counted once with its final code, and SIGTERM ends the
//! real binary within the drain timeout plus one second — during long forwards and warm-ups.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use a4a_client::{Observation, PredictOptions, StreamEvent};
use a4a_models::{LoadOptions, Policy, PolicyError};
use a4a_server::ServerOptions;
use common::{Double, PATIENCE, limits, model, obs, serve, serve_with, wait_depth, wait_serving};
use tonic::Code;

/// Working size of the tiny π0 checkpoints' cameras.
const SIDE: u32 = 224;
/// The drain timeout the binary is started with.
const DRAIN: Duration = Duration::from_secs(1);
/// What the shutdown may take beyond the drain timeout.
const EXIT_SLACK: Duration = Duration::from_secs(1);

fn checkpoint(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0").join(name)
}

fn load(name: &str) -> Arc<dyn Policy> {
    Arc::from(a4a_models::load(&checkpoint(name), &LoadOptions::default()).expect("tiny checkpoint loads"))
}

/// A π0 observation with every state value set to `state`.
fn pi0_observation(state: f32) -> Observation {
    let pixels: Vec<u8> = (0..SIDE * SIDE * 3).map(|i| (i % 251) as u8).collect();
    Observation::new()
        .rgb8("image", SIDE, SIDE, pixels.clone())
        .rgb8("wrist_image", SIDE, SIDE, pixels)
        .state(vec![state; 8])
        .instruction("pick up the red cube")
}

/// The exporter of this test binary, on a free port, installed once.
fn metrics_addr() -> SocketAddr {
    static ADDR: OnceLock<SocketAddr> = OnceLock::new();
    *ADDR.get_or_init(|| {
        // The exporter serves from the runtime it is installed on: one of its own, kept for the
        // life of the test binary (the tests' runtimes come and go).
        std::thread::spawn(move || {
            let rt = Box::leak(Box::new(tokio::runtime::Runtime::new().expect("runtime")));
            rt.block_on(async {
                let handle = a4a_server::metrics::install().expect("metrics recorder");
                let listener = a4a_server::exporter::serve("127.0.0.1:0".parse().unwrap(), handle, None)
                    .await
                    .expect("metrics listener");
                let addr = listener.local_addr();
                std::mem::forget(listener); // serves for the life of the test binary
                addr
            })
        })
        .join()
        .expect("exporter installed")
    })
}

/// `GET /metrics` of this test binary's exporter.
fn scrape() -> String {
    let addr = metrics_addr();
    let deadline = Instant::now() + PATIENCE;
    loop {
        let attempt = (|| -> std::io::Result<String> {
            let mut s = TcpStream::connect(addr)?;
            s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")?;
            let mut body = String::new();
            s.read_to_string(&mut body)?;
            Ok(body)
        })();
        match attempt {
            Ok(body) if body.starts_with("HTTP/1.1 200") => return body,
            _ if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            other => panic!("metrics endpoint did not answer: {other:?}"),
        }
    }
}

/// The value of the sample `name{labels…}` whose labels include every one of `labels`.
fn sample(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (series, value) = l.rsplit_once(' ')?;
            let (n, rest) = series.split_once('{').unwrap_or((series, ""));
            (n == name && labels.iter().all(|(k, v)| rest.contains(&format!("{k}=\"{v}\"")))).then_some(value)
        })
        .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
        .sum()
}

/// Polls the scrape until `name{labels}` reaches `want` (counters are updated as calls end).
async fn wait_sample(name: &str, labels: &[(&str, &str)], want: f64) {
    let deadline = tokio::time::Instant::now() + PATIENCE;
    loop {
        let text = tokio::task::spawn_blocking(scrape).await.unwrap();
        let got = sample(&text, name, labels);
        if got == want {
            return;
        }
        assert!(tokio::time::Instant::now() < deadline, "{name}{labels:?} is {got}, expected {want}\n{text}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test]
async fn nan_actions_are_internal_named_and_counted() {
    metrics_addr();
    let (server, client) = serve(vec![model("pi0-nan", load("pi0_tiny"), limits(4, 0, 8))]).await;
    wait_ready(server.local_addr(), "pi0-nan").await;
    // Finite but extreme state values overflow the normalised state and the whole chunk.
    let err = client.predict("pi0-nan", pi0_observation(3e38)).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Internal), "{err}");
    assert!(err.to_string().contains("non-finite") && err.to_string().contains("pi0-nan"), "{err}");

    let mut stream = client.predict_stream("pi0-nan", pi0_observation(3e38), &PredictOptions::seeded(1)).await.unwrap();
    let end = loop {
        match stream.next().await {
            Ok(Some(StreamEvent::Step { action, .. })) => {
                assert!(action.iter().all(|v| v.is_finite()), "a non-finite step was streamed: {action:?}")
            }
            Ok(Some(StreamEvent::Done(_))) | Ok(None) => panic!("the stream of a NaN chunk ended OK"),
            Ok(Some(_)) => {}
            Err(e) => break e,
        }
    };
    assert_eq!(end.code(), Some(Code::Internal), "{end}");

    // The model is not broken by it: ordinary state still gets an answer.
    let chunk = client.predict("pi0-nan", pi0_observation(0.1)).await.unwrap();
    assert!(chunk.values.iter().all(|v| v.is_finite()));
    wait_sample("a4a_nonfinite_outputs_total", &[("model", "pi0-nan")], 2.0).await;
    wait_sample("a4a_requests_total", &[("model", "pi0-nan"), ("rpc", "Predict"), ("code", "INTERNAL")], 1.0).await;
    wait_sample("a4a_requests_total", &[("model", "pi0-nan"), ("rpc", "PredictStream"), ("code", "INTERNAL")], 1.0)
        .await;
    server.shutdown().await.unwrap();
}

#[test]
fn every_family_stops_when_its_stop_condition_holds() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures");
    for dir in ["pi0/pi0_tiny", "pi0/pi05_tiny", "openvla/openvla_tiny", "openvla/oft_tiny", "octo/octo_tiny"] {
        let policy = a4a_models::load(&fixtures.join(dir), &LoadOptions::default()).expect("tiny checkpoint loads");
        let request = a4a_server::worker::warmup_request(policy.as_ref());
        let prepared = policy.prepare(&request).expect("the warm-up request is valid");
        let run = |stop: bool| {
            a4a_models::with_stop(Arc::new(move || stop), || policy.forward(&[&prepared], &mut a4a_models::NoEvents))
        };
        match run(true) {
            Err(PolicyError::Cancelled) => {}
            // Shared blocks stop between layers with a tensor error; the server reads its own
            // stop condition then.
            Err(PolicyError::Candle(e)) if e.to_string().contains("stop condition") => {}
            other => panic!("{dir}: a forward told to stop returned {other:?}"),
        }
        assert!(run(false).is_ok(), "{dir}: the same forward fails without a stop");
    }
}

/// Server options that admit the most denoising steps any model may run (long forwards).
fn most_steps() -> ServerOptions {
    let mut options = ServerOptions::default();
    options.limits.max_num_steps = Some(a4a_models::policy::MAX_NUM_STEPS);
    options
}

#[tokio::test]
async fn a_forward_whose_caller_gave_up_stops_between_steps() {
    metrics_addr();
    let (server, client) = serve_with(vec![model("pi0-stop", load("pi0_tiny"), limits(4, 0, 8))], most_steps()).await;
    wait_ready(server.local_addr(), "pi0-stop").await;
    // The most steps a request may ask for: far longer than its deadline.
    let long = PredictOptions {
        num_steps: Some(a4a_models::policy::MAX_NUM_STEPS as u32),
        // Long enough to be past preprocessing on a busy machine, far shorter than the forward.
        timeout: Some(Duration::from_secs(3)),
        ..PredictOptions::seeded(3)
    };
    let err = client.predict_with("pi0-stop", pi0_observation(0.1), &long).await.unwrap_err();
    assert!(matches!(err.code(), Some(Code::DeadlineExceeded | Code::Cancelled)), "{err}");
    wait_sample("a4a_forwards_stopped_total", &[("model", "pi0-stop")], 1.0).await;
    client.predict("pi0-stop", pi0_observation(0.1)).await.expect("the model serves again");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn every_call_is_counted_once_with_its_final_code() {
    metrics_addr();
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("acct", double.clone(), limits(1, 0, 8))]).await;
    wait_serving(server.local_addr(), "acct").await;
    client.predict("acct", obs("ok", 1, [0.0; 3])).await.unwrap();

    double.gate.close();
    // Held inside the forward past its deadline.
    let short = PredictOptions { timeout: Some(Duration::from_millis(200)), ..Default::default() };
    let err = client.predict_with("acct", obs("late", 1, [0.0; 3]), &short).await.unwrap_err();
    assert!(matches!(err.code(), Some(Code::DeadlineExceeded | Code::Cancelled)), "{err}");
    // Queued behind it, then abandoned by its caller.
    let queued = {
        let client = client.clone();
        tokio::spawn(async move { client.predict("acct", obs("abandoned", 1, [0.0; 3])).await })
    };
    wait_depth(&server, "acct", 1).await;
    queued.abort();
    // A stream the caller drops before its end.
    let stream = client.predict_stream("acct", obs("dropped", 1, [0.0; 3]), &PredictOptions::default()).await.unwrap();
    drop(stream);
    double.gate.open();
    let done = client.predict_stream("acct", obs("whole", 1, [0.0; 3]), &PredictOptions::default()).await.unwrap();
    done.collect().await.unwrap();

    let code = |rpc: &'static str, code: &'static str| [("model", "acct"), ("rpc", rpc), ("code", code)];
    wait_sample("a4a_requests_total", &code("Predict", "OK"), 1.0).await;
    wait_sample("a4a_requests_total", &code("Predict", "DEADLINE_EXCEEDED"), 1.0).await;
    wait_sample("a4a_requests_total", &code("Predict", "CANCELLED"), 1.0).await;
    wait_sample("a4a_requests_total", &code("PredictStream", "OK"), 1.0).await;
    wait_sample("a4a_requests_total", &code("PredictStream", "CANCELLED"), 1.0).await;
    wait_sample("a4a_requests_total", &[("model", "acct")], 5.0).await;
    server.shutdown().await.unwrap();
}

/// A spawned server, killed if a test fails before it exits; `log` collects its stderr.
struct Server(Child, Arc<std::sync::Mutex<Vec<String>>>);

impl Server {
    fn log(&self) -> String {
        self.1.lock().map(|l| l.join("\n")).unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// How long the debug binary may take to load, listen and warm up on a busy machine.
const STARTUP: Duration = Duration::from_secs(120);

/// Waits until health reports `service` SERVING.
async fn wait_ready(addr: SocketAddr, service: &str) {
    let mut health = tonic_health::pb::health_client::HealthClient::new(common::channel(addr).await);
    let deadline = tokio::time::Instant::now() + STARTUP;
    loop {
        let req = tonic_health::pb::HealthCheckRequest { service: service.into() };
        let status = health.check(req).await.unwrap().into_inner().status;
        if status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32 {
            return;
        }
        assert!(tokio::time::Instant::now() < deadline, "{service} did not turn SERVING");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// `a4a-server serve` on 127.0.0.1:0 with `args`; returns the child and its gRPC address.
fn spawn_server(args: &[&str]) -> (Server, SocketAddr) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["serve", "--addr", "127.0.0.1:0", "--no-metrics", "--drain-timeout-secs"])
        .arg(DRAIN.as_secs_f64().to_string())
        .args(["--max-num-steps", &a4a_models::policy::MAX_NUM_STEPS.to_string()])
        .args(args)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("a4a-server starts");
    let stderr = child.stderr.take().expect("piped stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    let log = Arc::new(std::sync::Mutex::new(Vec::new()));
    let lines = Arc::clone(&log);
    std::thread::spawn(move || {
        let mut tx = Some(tx);
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            // The log line is `... listening addr=127.0.0.1:PORT models=[...]`.
            let line = strip_ansi(&line);
            if let Ok(mut l) = lines.lock() {
                l.push(line.clone());
            }
            if let Some(addr) = line.split("addr=").nth(1).filter(|_| line.contains("listening"))
                && let Some(tx) = tx.take()
            {
                let _ = tx.send(addr.split_whitespace().next().unwrap_or_default().to_string());
            }
        }
    });
    let child = Server(child, log);
    let addr = rx.recv_timeout(STARTUP).expect("the server logs its address");
    (child, addr.parse().expect("a socket address"))
}

/// `line` without terminal colour sequences (`ESC [ ... m`).
fn strip_ansi(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            chars.by_ref().find(|&c| c == 'm');
        } else {
            out.push(c);
        }
    }
    out
}

/// Sends SIGTERM and returns the exit status and how long the process took to exit.
fn terminate(server: &mut Server) -> (std::process::ExitStatus, Duration, String) {
    let child = &mut server.0;
    let t0 = Instant::now();
    let sent = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().expect("kill runs");
    assert!(sent.success());
    loop {
        if let Some(status) = child.try_wait().expect("wait on the server") {
            let took = t0.elapsed();
            // The reader thread sees the last lines once the pipe closes.
            std::thread::sleep(Duration::from_millis(100));
            return (status, took, server.log());
        }
        assert!(t0.elapsed() < DRAIN + PATIENCE, "the server did not exit after SIGTERM");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[tokio::test]
async fn sigterm_during_long_forwards_exits_within_the_drain_timeout() {
    let (mut child, addr) = tokio::task::spawn_blocking(|| spawn_server(&[])).await.unwrap();
    wait_ready(addr, "pi0_tiny").await;
    let client = a4a_client::Client::connect(format!("http://{addr}")).await.unwrap();
    let long =
        PredictOptions { num_steps: Some(a4a_models::policy::MAX_NUM_STEPS as u32), ..PredictOptions::seeded(5) };
    let calls: Vec<_> = (0..3)
        .map(|_| {
            let (client, long) = (client.clone(), long.clone());
            tokio::spawn(async move { client.predict_with("pi0_tiny", pi0_observation(0.1), &long).await })
        })
        .collect();
    // Let the batch start.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (status, took, log) = tokio::task::spawn_blocking(move || terminate(&mut child)).await.unwrap();
    assert!(status.success(), "exit status {status}\n{log}");
    assert!(took < DRAIN + EXIT_SLACK, "exited {took:?} after SIGTERM, drain timeout {DRAIN:?}\n{log}");
    for call in calls {
        let err = call.await.unwrap().expect_err("a forward cut short by the drain deadline must not answer OK");
        assert!(matches!(err.code(), Some(Code::Unavailable | Code::Cancelled)), "{err}");
    }
}

#[tokio::test]
async fn sigterm_during_a_long_warm_up_exits_within_the_drain_timeout() {
    // A valid checkpoint whose default step count makes the warm-up forward long.
    let dir = std::env::temp_dir().join(format!("a4a-long-warmup-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(checkpoint("pi0_tiny")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.join(path.file_name().unwrap())).unwrap();
    }
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    config["num_inference_steps"] = a4a_models::policy::MAX_NUM_STEPS.into();
    std::fs::write(dir.join("config.json"), config.to_string()).unwrap();

    let spec = format!("slow={}", dir.display());
    let (mut child, addr) = tokio::task::spawn_blocking(move || spawn_server(&["--model", &spec])).await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(common::channel(addr).await);
    let status = health.check(tonic_health::pb::HealthCheckRequest { service: "slow".into() }).await.unwrap();
    assert_eq!(
        status.into_inner().status,
        tonic_health::pb::health_check_response::ServingStatus::NotServing as i32,
        "the warm-up should still run"
    );
    let (status, took, log) = tokio::task::spawn_blocking(move || terminate(&mut child)).await.unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(status.success(), "exit status {status}\n{log}");
    assert!(took < DRAIN + EXIT_SLACK, "exited {took:?} after SIGTERM, drain timeout {DRAIN:?}\n{log}");
}

/// A copy of fixture checkpoint `rel` (under fixtures/) in a fresh temporary directory.
fn copy_fixture(rel: &str, tag: &str) -> PathBuf {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let path = entry.unwrap().path();
            let target = to.join(path.file_name().unwrap());
            if path.is_dir() { copy(&path, &target) } else { std::fs::copy(&path, &target).map(drop).unwrap() }
        }
    }
    let dir = std::env::temp_dir().join(format!("a4a-bad-stats-{tag}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    copy(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures").join(rel), &dir);
    dir
}

fn load_error(dir: &Path) -> String {
    match a4a_models::load(dir, &LoadOptions::default()) {
        Ok(_) => panic!("{} loaded despite invalid statistics", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn edit_json(path: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(path, v.to_string()).unwrap();
}

#[test]
fn checkpoint_statistics_that_would_serve_nan_are_load_errors() {
    // LeRobot: a NaN in the state normaliser's statistics, written the way safetensors holds it.
    let dir = copy_fixture("pi0/pi0_tiny", "lerobot");
    let file = "policy_preprocessor_step_6_normalizer_processor.safetensors";
    let mut stats = candle_core::safetensors::load(dir.join(file), &candle_core::Device::Cpu).unwrap();
    for (name, t) in stats.iter_mut().filter(|(n, _)| n.starts_with("observation.state.")) {
        let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[0] = f32::NAN;
        *t = candle_core::Tensor::from_vec(v, t.shape(), &candle_core::Device::Cpu).unwrap();
        assert!(!name.is_empty());
    }
    candle_core::safetensors::save(&stats, dir.join(file)).unwrap();
    let err = load_error(&dir);
    assert!(err.contains(file) && err.contains("observation.state.") && err.contains("not finite"), "{err}");
    std::fs::remove_dir_all(&dir).ok();

    // Octo: a negative std in dataset_statistics.json.
    let dir = copy_fixture("octo/octo_tiny", "octo");
    edit_json(&dir.join("dataset_statistics.json"), |v| v["bridge_dataset"]["action"]["std"][0] = (-1.0).into());
    let err = load_error(&dir);
    assert!(err.contains("dataset_statistics.json") && err.contains("bridge_dataset.action.std[0]"), "{err}");
    std::fs::remove_dir_all(&dir).ok();

    // OpenVLA: q01 above q99 in the config's norm_stats.
    let dir = copy_fixture("openvla/openvla_tiny", "openvla");
    edit_json(&dir.join("config.json"), |v| {
        let action = &mut v["norm_stats"]["bridge_tiny"]["action"];
        let hi = action["q99"][0].as_f64().unwrap();
        action["q01"][0] = (hi + 1.0).into();
    });
    let err = load_error(&dir);
    assert!(err.contains("config.json") && err.contains("bridge_tiny.action.q01[0]"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
