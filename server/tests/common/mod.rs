//! Test doubles of `Policy` and helpers to run a server on 127.0.0.1:0.
//!
//! `Double` is deterministic and cheap: its chunk is a fixed function of the front camera's
//! mean pixel, the state and the noise (seeded like the real samplers), so batching, seeds
//! and conversions all show in the numbers. It records the tag (the instruction) of every job
//! that reaches `forward`, and can be held inside `forward` to fill queues deterministically.
#![allow(dead_code)]

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use a4a_models::{
    AffordanceSpec, BatchKey, CameraSpec, Event, EventSink, Family, Instruction, Output, PointTracks, Policy,
    PolicyError, PolicySpec, Prepared, Request, Stage,
};
use a4a_server::{BatchLimits, ModelSpec, RunningServer, ServerOptions};

/// Camera the double requires.
pub const FRONT: &str = "front";
/// Camera the double accepts optionally (its presence changes the batch key).
pub const WRIST: &str = "wrist";
/// Working size of both cameras.
pub const SIDE: usize = 8;
/// State length.
pub const STATE_DIM: usize = 3;
/// Action length.
pub const ACTION_DIM: usize = 2;
/// Steps per chunk.
pub const CHUNK: usize = 4;
/// Tag recorded for requests without an instruction (the warm-up).
pub const NO_TAG: &str = "<none>";

/// How long to wait for something that should happen promptly.
pub const PATIENCE: Duration = Duration::from_secs(10);

/// A gate that holds `forward` until opened, and counts entries.
#[derive(Default)]
pub struct Gate {
    state: Mutex<(bool, usize)>,
    changed: Condvar,
}

impl Gate {
    /// Closes the gate: the next forwards block.
    pub fn close(&self) {
        self.state.lock().unwrap().0 = true;
    }
    /// Opens the gate.
    pub fn open(&self) {
        self.state.lock().unwrap().0 = false;
        self.changed.notify_all();
    }
    /// Forwards entered so far (including the warm-up).
    pub fn entered(&self) -> usize {
        self.state.lock().unwrap().1
    }
    fn pass(&self) {
        let mut s = self.state.lock().unwrap();
        s.1 += 1;
        self.changed.notify_all();
        while s.0 {
            s = self.changed.wait(s).unwrap();
        }
    }
    /// Waits (on a blocking thread) until `n` forwards have entered.
    pub async fn wait_entered(self: &Arc<Self>, n: usize) {
        let gate = Arc::clone(self);
        let wait = tokio::task::spawn_blocking(move || {
            let mut s = gate.state.lock().unwrap();
            while s.1 < n {
                s = gate.changed.wait(s).unwrap();
            }
        });
        tokio::time::timeout(PATIENCE, wait).await.expect("forward entered in time").unwrap();
    }
}

/// How the double misbehaves, if at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Fault {
    /// Behaves.
    #[default]
    None,
    /// Panics in `prepare` for requests tagged "boom".
    PanicInPrepare,
    /// Panics in `forward` for batches holding a job tagged "boom".
    PanicInForward,
}

/// The deterministic test model.
pub struct Double {
    spec: PolicySpec,
    /// Sleep per forward.
    pub delay: Duration,
    /// Whether forward emits `Event::Step` (a chunk model does; else the server sends the steps).
    pub emit_steps: bool,
    /// Tags of each batch that reached forward, in order.
    pub log: Mutex<Vec<Vec<String>>>,
    /// Holds forwards while closed.
    pub gate: Arc<Gate>,
    /// Misbehaviour.
    pub fault: Fault,
}

struct Prep {
    tag: String,
    features: f32,
    noise: Vec<f32>,
    points: Option<(Vec<f32>, usize, usize, usize)>,
}

impl Double {
    /// An action model.
    pub fn action() -> Self {
        Double::with_spec(PolicySpec {
            family: Family::Pi0,
            stage: Stage::Action,
            cameras: vec![
                CameraSpec { name: FRONT.into(), height: SIDE, width: SIDE, required: true },
                CameraSpec { name: WRIST.into(), height: SIDE, width: SIDE, required: false },
            ],
            state_dim: Some(STATE_DIM),
            action_dim: ACTION_DIM,
            action_names: vec!["x".into(), "gripper".into()],
            chunk_size: CHUNK,
            history_frames: 0,
            num_steps: Some(10),
            noise_shape: Some(vec![CHUNK, ACTION_DIM]),
            affordance: None,
            needs_instruction: false,
            normalized: false,
            unnorm_keys: vec![],
            default_unnorm_key: None,
            dtype: "f32".into(),
        })
    }

    /// A stage-one model: 2 points, 2 context frames, horizon 3.
    pub fn affordance() -> Self {
        let mut d = Double::action();
        d.spec.stage = Stage::Affordance;
        d.spec.state_dim = None;
        d.spec.affordance =
            Some(AffordanceSpec { num_points: 2, context_frames: 2, horizon: 3, frame: "camera".into() });
        d
    }

    fn with_spec(spec: PolicySpec) -> Self {
        Double {
            spec,
            delay: Duration::ZERO,
            emit_steps: true,
            log: Mutex::new(Vec::new()),
            gate: Arc::new(Gate::default()),
            fault: Fault::None,
        }
    }

    /// Every tag that reached forward, flattened.
    pub fn seen(&self) -> Vec<String> {
        self.log.lock().unwrap().iter().flatten().cloned().collect()
    }

    /// The batches that reached forward, without the warm-up.
    pub fn batches(&self) -> Vec<Vec<String>> {
        self.log.lock().unwrap().iter().filter(|b| b.iter().all(|t| t != NO_TAG)).cloned().collect()
    }

    /// The chunk the double computes for one request (what a batch of one returns).
    pub fn expected(&self, request: &Request) -> Vec<f32> {
        let prepared = self.prepare(request).expect("valid request");
        let outs = self.forward(&[&prepared], &mut a4a_models::NoEvents).expect("forward");
        match outs.into_iter().next() {
            Some(Output::Actions(c)) => c.values,
            other => panic!("{other:?}"),
        }
    }
}

impl Policy for Double {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn prepare(&self, request: &Request) -> a4a_models::Result<Prepared> {
        self.spec.validate(request)?;
        let obs = &request.observation;
        let tag = match &obs.instruction {
            Instruction::Text(t) => t.clone(),
            _ => NO_TAG.to_string(),
        };
        if self.fault == Fault::PanicInPrepare && tag == "boom" {
            panic!("prepare exploded");
        }
        let front = obs.image(FRONT).ok_or_else(|| PolicyError::Internal("validated".into()))?;
        let pixels = front.to_f32();
        let mean = pixels.iter().sum::<f32>() / pixels.len() as f32;
        let state: f32 = obs.state.iter().flatten().enumerate().map(|(i, s)| s * (i + 1) as f32).sum();
        let noise = match &request.sampling.noise {
            Some(n) => n.values.clone(),
            None => a4a_models::sampling::gaussian(request.sampling.seed, CHUNK * ACTION_DIM),
        };
        let has_wrist = obs.image(WRIST).is_some();
        let points = request.points.as_ref().map(|p| (p.xyz.clone(), p.num_points, p.frames, p.horizon));
        let key = BatchKey(vec![u64::from(has_wrist)]);
        Ok(Prepared::new(key, Prep { tag, features: mean + state, noise, points }))
    }

    fn forward(&self, batch: &[&Prepared], events: &mut dyn EventSink) -> a4a_models::Result<Vec<Output>> {
        let preps: Vec<&Prep> = batch.iter().map(|p| p.get::<Prep>()).collect::<a4a_models::Result<_>>()?;
        self.log.lock().unwrap().push(preps.iter().map(|p| p.tag.clone()).collect());
        self.gate.pass();
        if self.fault == Fault::PanicInForward && preps.iter().any(|p| p.tag == "boom") {
            panic!("forward exploded");
        }
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        let mut outputs = Vec::with_capacity(batch.len());
        for (item, p) in preps.iter().enumerate() {
            if let Some((xyz, n, c, h)) = &p.points {
                let mut out = Vec::with_capacity(n * h * 3);
                for point in 0..*n {
                    let last = &xyz[(point * c + c - 1) * 3..(point * c + c) * 3];
                    for step in 0..*h {
                        out.extend(last.iter().map(|v| v + 0.01 * (step + 1) as f32 + p.features));
                    }
                }
                outputs.push(Output::Tracks(PointTracks {
                    num_points: *n,
                    horizon: *h,
                    xyz: out,
                    valid: vec![true; *n],
                }));
                continue;
            }
            let values: Vec<f32> = (0..CHUNK * ACTION_DIM)
                .map(|k| p.features * (1 + k / ACTION_DIM) as f32 + p.noise[k] + (k % ACTION_DIM) as f32)
                .collect();
            if self.emit_steps {
                for index in 0..CHUNK {
                    let action = values[index * ACTION_DIM..(index + 1) * ACTION_DIM].to_vec();
                    events.emit(Event::Step { item, index, action, tokens: None });
                }
            }
            outputs.push(Output::Actions(a4a_models::ActionChunk {
                steps: CHUNK,
                dim: ACTION_DIM,
                values,
                tokens: None,
            }));
        }
        Ok(outputs)
    }
}

/// A model spec for the server.
pub fn model(name: &str, policy: Arc<dyn Policy>, batching: BatchLimits) -> ModelSpec {
    ModelSpec {
        name: name.into(),
        policy,
        source: format!("test:{name}"),
        version: "test".into(),
        device: candle_core::Device::Cpu,
        batching,
    }
}

/// Batching limits.
pub fn limits(max_batch: usize, max_delay_ms: u64, queue_capacity: usize) -> BatchLimits {
    BatchLimits { max_batch, max_delay: Duration::from_millis(max_delay_ms), queue_capacity }
}

/// Starts a server on 127.0.0.1:0 and connects a client.
pub async fn serve(models: Vec<ModelSpec>) -> (RunningServer, a4a_client::Client) {
    serve_with(models, ServerOptions::default()).await
}

/// Starts a server with options (the address is replaced by 127.0.0.1:0).
pub async fn serve_with(models: Vec<ModelSpec>, mut options: ServerOptions) -> (RunningServer, a4a_client::Client) {
    options.addr = "127.0.0.1:0".parse().unwrap();
    let server = a4a_server::start(models, options).await.expect("server starts");
    let client = a4a_client::Client::connect(format!("http://{}", server.local_addr())).await.expect("connects");
    (server, client)
}

/// A front image whose pixels are all `value`.
pub fn front_pixels(value: u8) -> Vec<u8> {
    vec![value; SIDE * SIDE * 3]
}

/// A valid observation tagged `tag`.
pub fn obs(tag: &str, value: u8, state: [f32; STATE_DIM]) -> a4a_client::Observation {
    a4a_client::Observation::new()
        .rgb8(FRONT, SIDE as u32, SIDE as u32, front_pixels(value))
        .state(state.to_vec())
        .instruction(tag)
}

/// The domain request equal to `obs(tag, value, state)` with `seed`.
pub fn domain_request(tag: &str, value: u8, state: [f32; STATE_DIM], seed: u64) -> Request {
    Request {
        observation: a4a_models::Observation {
            images: vec![(FRONT.into(), a4a_models::Image::rgb8(SIDE, SIDE, front_pixels(value)).unwrap())],
            state: Some(state.to_vec()),
            instruction: Instruction::Text(tag.into()),
            history: vec![],
        },
        points: None,
        sampling: a4a_models::Sampling { seed: Some(seed), ..Default::default() },
        unnorm_key: None,
        guidance: None,
    }
}

/// Waits until the health service reports `service` as SERVING.
pub async fn wait_serving(addr: std::net::SocketAddr, service: &str) {
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel(addr).await);
    let deadline = tokio::time::Instant::now() + PATIENCE;
    loop {
        let req = tonic_health::pb::HealthCheckRequest { service: service.into() };
        let status = health.check(req).await.unwrap().into_inner().status;
        if status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32 {
            return;
        }
        assert!(tokio::time::Instant::now() < deadline, "{service} did not turn SERVING");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Waits until `model`'s queue holds `n` admitted requests.
pub async fn wait_depth(server: &RunningServer, model: &str, n: usize) {
    let queue = Arc::clone(&server.registry().get(model).unwrap().queue);
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while queue.depth() != n {
        assert!(tokio::time::Instant::now() < deadline, "queue depth {} never reached {n}", queue.depth());
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// A plain channel to the server, for the health and reflection clients.
pub async fn channel(addr: std::net::SocketAddr) -> tonic::transport::Channel {
    tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap()
}

/// Waits until `model`'s queue holds `n` jobs whose caller still waits.
pub async fn wait_live(server: &RunningServer, model: &str, n: usize) {
    let queue = Arc::clone(&server.registry().get(model).unwrap().queue);
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while queue.live() != n {
        assert!(tokio::time::Instant::now() < deadline, "live jobs {} never reached {n}", queue.live());
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}
