//! A bimodal flow-matching policy with an analytic velocity (spec_rtc.md §6.2 C), served behind
//! the real `Policy` trait, and helpers to drive a `Session` stream by hand.
//!
//! The chunk for an observation taken at absolute step `n0` (its state is `[n0]`) is drawn
//! from two equally likely trajectories `±(sin(2π(n0 + i)/40) + 0.3)`. The exact
//! flow-matching velocity of that distribution is
//! `v(x, t) = (x − Σ_k w_k a_k) / t`, `w = softmax_k(−|x − (1 − t) a_k|² / (2t²))`, so every
//! sample picks one mode at random: chunks sampled independently switch modes at boundaries,
//! which is what real-time chunking prevents. Guidance goes through `a4a_models::rtc`, the
//! code π0 uses.
#![allow(dead_code)]

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use a4a_models::rtc::{BatchGuidance, ItemGuidance};
use a4a_models::{
    ActionChunk, BatchKey, EventSink, Family, Instruction, Output, Policy, PolicySpec, Prepared, Request, Stage,
};
use a4a_proto::v1 as pb;
use a4a_server::{BatchLimits, ModelSpec, RunningServer, ServerOptions};
use candle_core::{Device, Tensor};
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

/// Amplitude and period of the mode trajectories.
pub const AMP: f32 = 1.0;
/// Period of the mode trajectories, steps.
pub const PERIOD: f32 = 40.0;
/// Offset that keeps the two modes apart almost everywhere.
pub const OFFSET: f32 = 0.3;
/// Euler steps.
pub const NUM_STEPS: usize = 10;
/// How long to wait for something that should happen promptly.
pub const PATIENCE: Duration = Duration::from_secs(20);

/// Mode `k` (+1 or −1) at absolute step `n`.
pub fn mode(k: f32, n: f32) -> f32 {
    k * (AMP * (2.0 * std::f32::consts::PI * n / PERIOD).sin() + OFFSET)
}

/// One job as it reached `forward`: its tag and the states of its history frames.
pub type Seen = (String, Vec<Vec<f32>>);

/// A gate that holds `forward` while closed.
#[derive(Default)]
pub struct Gate {
    closed: Mutex<(bool, usize)>,
    changed: Condvar,
}

impl Gate {
    /// Forwards block from now on.
    pub fn close(&self) {
        self.closed.lock().unwrap().0 = true;
    }
    /// Releases them.
    pub fn open(&self) {
        self.closed.lock().unwrap().0 = false;
        self.changed.notify_all();
    }
    /// Forwards entered so far.
    pub fn entered(&self) -> usize {
        self.closed.lock().unwrap().1
    }
    fn pass(&self) {
        let mut s = self.closed.lock().unwrap();
        s.1 += 1;
        self.changed.notify_all();
        while s.0 {
            s = self.changed.wait(s).unwrap();
        }
    }
    /// Waits until `n` forwards have entered.
    pub async fn wait_entered(self: &Arc<Self>, n: usize) {
        let deadline = tokio::time::Instant::now() + PATIENCE;
        while self.entered() < n {
            assert!(tokio::time::Instant::now() < deadline, "forward {n} never entered");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

/// The bimodal toy behind the `Policy` trait.
pub struct Toy {
    spec: PolicySpec,
    /// Sleep per forward (simulated inference time).
    pub delay: Duration,
    /// Holds forwards while closed.
    pub gate: Arc<Gate>,
    /// Per batch: (tag, history states) of every job that reached forward.
    pub log: Mutex<Vec<Vec<Seen>>>,
}

struct Job {
    tag: String,
    history: Vec<Vec<f32>>,
    n0: f32,
    noise: Vec<f32>,
    guidance: Option<ItemGuidance>,
}

impl Toy {
    /// A toy of `family` with chunks of `chunk_size` one-dimensional actions.
    pub fn new(family: Family, chunk_size: usize) -> Self {
        Toy {
            spec: PolicySpec {
                family,
                stage: Stage::Action,
                cameras: vec![],
                state_dim: Some(1),
                action_dim: 1,
                action_names: vec!["y".into()],
                chunk_size,
                history_frames: 0,
                num_steps: Some(NUM_STEPS),
                noise_shape: Some(vec![chunk_size, 1]),
                affordance: None,
                needs_instruction: false,
                normalized: false,
                unnorm_keys: vec![],
                default_unnorm_key: None,
                dtype: "f32".into(),
            },
            delay: Duration::ZERO,
            gate: Arc::new(Gate::default()),
            log: Mutex::new(Vec::new()),
        }
    }

    /// With an observation window of `frames` earlier frames (as Octo has).
    pub fn with_history(mut self, frames: usize) -> Self {
        self.spec.history_frames = frames;
        self
    }

    /// Every tag that reached forward (the warm-up has none).
    pub fn seen(&self) -> Vec<String> {
        self.log.lock().unwrap().iter().flatten().map(|(t, _)| t.clone()).filter(|t| !t.is_empty()).collect()
    }

    fn velocity(&self, n0: f32, x: &[f32], t: f32) -> Vec<f32> {
        let a: [Vec<f32>; 2] = [1.0f32, -1.0].map(|k| (0..x.len()).map(|i| mode(k, n0 + i as f32)).collect());
        let d2: Vec<f32> =
            a.iter().map(|ak| x.iter().zip(ak).map(|(x, a)| (x - (1.0 - t) * a).powi(2)).sum::<f32>()).collect();
        let logits: Vec<f32> = d2.iter().map(|d| -d / (2.0 * t * t)).collect();
        let m = logits[0].max(logits[1]);
        let e: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
        let w = [e[0] / (e[0] + e[1]), e[1] / (e[0] + e[1])];
        x.iter().enumerate().map(|(i, xi)| (xi - (w[0] * a[0][i] + w[1] * a[1][i])) / t).collect()
    }
}

impl Policy for Toy {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn prepare(&self, request: &Request) -> a4a_models::Result<Prepared> {
        self.spec.validate(request)?;
        let obs = &request.observation;
        let tag = match &obs.instruction {
            Instruction::Text(t) => t.clone(),
            _ => String::new(),
        };
        let n0 = obs.state.as_ref().and_then(|s| s.first().copied()).unwrap_or(0.0);
        let history = obs.history.iter().map(|f| f.state.clone().unwrap_or_default()).collect();
        let h = self.spec.chunk_size;
        let noise = match &request.sampling.noise {
            Some(n) => n.values.clone(),
            None => a4a_models::sampling::gaussian(request.sampling.seed, h),
        };
        let guidance = request.guidance.as_ref().map(|g| ItemGuidance::new(g, &g.prefix, 1, h, 1));
        Ok(Prepared::new(BatchKey::default(), Job { tag, history, n0, noise, guidance }))
    }

    fn forward(&self, batch: &[&Prepared], _events: &mut dyn EventSink) -> a4a_models::Result<Vec<Output>> {
        let jobs: Vec<&Job> = batch.iter().map(|p| p.get::<Job>()).collect::<a4a_models::Result<_>>()?;
        self.log.lock().unwrap().push(jobs.iter().map(|j| (j.tag.clone(), j.history.clone())).collect());
        self.gate.pass();
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        let (b_sz, h) = (jobs.len(), self.spec.chunk_size);
        let dev = Device::Cpu;
        let items: Vec<Option<&ItemGuidance>> = jobs.iter().map(|j| j.guidance.as_ref()).collect();
        let guidance = BatchGuidance::stack(&items, h, 1, &dev)?;
        let noise: Vec<f32> = jobs.iter().flat_map(|j| j.noise.iter().copied()).collect();
        let mut x = Tensor::from_vec(noise, (b_sz, h, 1), &dev)?;
        let dt = -1.0 / NUM_STEPS as f64;
        for step in 0..NUM_STEPS {
            let time = 1.0 + step as f64 * dt;
            let xs = x.flatten_from(1)?.to_vec2::<f32>()?;
            let v: Vec<f32> = jobs.iter().zip(&xs).flat_map(|(j, xi)| self.velocity(j.n0, xi, time as f32)).collect();
            let mut v = Tensor::from_vec(v, (b_sz, h, 1), &dev)?;
            if let Some(g) = &guidance {
                v = g.guide(&x, &v, time)?;
            }
            x = (x + (v * dt)?)?;
        }
        let rows = x.flatten_from(1)?.to_vec2::<f32>()?;
        Ok(rows
            .into_iter()
            .map(|values| Output::Actions(ActionChunk { steps: h, dim: 1, values, tokens: None }))
            .collect())
    }
}

/// Serves `policy` as `name` with `limits` and session `options`.
pub async fn serve(
    name: &str,
    policy: Arc<dyn Policy>,
    batching: BatchLimits,
    mut options: ServerOptions,
) -> (RunningServer, a4a_client::Client) {
    options.addr = "127.0.0.1:0".parse().unwrap();
    let spec = ModelSpec {
        name: name.into(),
        policy,
        source: format!("test:{name}"),
        version: "test".into(),
        device: Device::Cpu,
        batching,
    };
    let server = a4a_server::start(vec![spec], options).await.expect("server starts");
    let client = a4a_client::Client::connect(format!("http://{}", server.local_addr())).await.expect("connects");
    let model = server.registry().get(name).unwrap();
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while *model.state.borrow() != a4a_server::worker::ModelState::Ready {
        assert!(tokio::time::Instant::now() < deadline, "model never warmed up");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    (server, client)
}

/// A hand-driven session stream.
pub struct Conn {
    /// Requests to the server.
    pub tx: mpsc::Sender<pb::SessionRequest>,
    /// Responses.
    pub rx: tonic::Streaming<pb::SessionResponse>,
}

/// The `SessionOpen` of `model` in `mode` at 50 Hz.
pub fn open_msg(model: &str, mode: pb::SessionMode) -> pb::SessionOpen {
    pb::SessionOpen {
        model: model.into(),
        mode: mode.into(),
        control_period_us: 20_000,
        sampling: Some(pb::Sampling { seed: Some(7), noise: None, num_steps: 0 }),
        ..Default::default()
    }
}

/// Starts a stream with `open` as its first message; the server's answer is not read yet.
pub async fn start(client: &a4a_client::Client, open: pb::SessionOpen) -> Result<Conn, tonic::Status> {
    let (tx, rx) = mpsc::channel(16);
    tx.send(pb::SessionRequest { msg: Some(pb::session_request::Msg::Open(open)) }).await.unwrap();
    let rx = client.raw().session(ReceiverStream::new(rx)).await?.into_inner();
    Ok(Conn { tx, rx })
}

impl Conn {
    /// Opens and reads `SessionOpened`, or returns the status the server ended with.
    pub async fn open(
        client: &a4a_client::Client,
        open: pb::SessionOpen,
    ) -> Result<(Conn, pb::SessionOpened), tonic::Status> {
        let mut conn = start(client, open).await?;
        match conn.next().await? {
            Some(pb::session_response::Msg::Opened(o)) => Ok((conn, o)),
            other => panic!("expected SessionOpened, got {other:?}"),
        }
    }

    /// Sends an observation at `cursor` (state `[cursor]`), tagged `tag`.
    pub async fn observe(&self, sequence: u64, cursor: u64, tag: &str, delay: Option<u32>) {
        let observation = a4a_client::Observation::new().state(vec![cursor as f32]).instruction(tag).into_proto();
        let obs =
            pb::SessionObservation { sequence, cursor, observation: Some(observation), delay, ..Default::default() };
        self.tx.send(pb::SessionRequest { msg: Some(pb::session_request::Msg::Observation(obs)) }).await.unwrap();
    }

    /// The next message, `None` at the end of the stream, or the status it ended with.
    pub async fn next(&mut self) -> Result<Option<pb::session_response::Msg>, tonic::Status> {
        match tokio::time::timeout(PATIENCE, self.rx.next()).await.expect("a session message in time") {
            Some(Ok(m)) => Ok(m.msg),
            Some(Err(s)) => Err(s),
            None => Ok(None),
        }
    }

    /// The next message, which must be a chunk.
    pub async fn chunk(&mut self) -> pb::SessionChunk {
        match self.next().await {
            Ok(Some(pb::session_response::Msg::Chunk(c))) => c,
            other => panic!("expected a chunk, got {other:?}"),
        }
    }

    /// The next message, which must be a notice.
    pub async fn notice(&mut self) -> pb::SessionNotice {
        match self.next().await {
            Ok(Some(pb::session_response::Msg::Notice(n))) => n,
            other => panic!("expected a notice, got {other:?}"),
        }
    }
}
