//! The retry policy and the endpoint picker against in-process servers on 127.0.0.1:0 that
//! answer as told: UNAVAILABLE a number of times, RESOURCE_EXHAUSTED, or OK, counting calls.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use a4a_client::{Client, ConnectOptions, Observation, PredictOptions, RetryPolicy};
use a4a_proto::v1 as pb;
use a4a_proto::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use tokio_stream::Stream;
use tonic::{Code, Request, Response, Status, Streaming};

/// A policy service whose unary calls fail with `code` for the first `failures` calls.
struct Scripted {
    calls: Arc<AtomicUsize>,
    failures: usize,
    code: Code,
}

impl Scripted {
    fn answer<T>(&self, ok: T) -> Result<Response<T>, Status> {
        let n = self.calls.fetch_add(1, Ordering::SeqCst);
        if n < self.failures {
            Err(Status::new(self.code, format!("scripted failure {n}")))
        } else {
            Ok(Response::new(ok))
        }
    }
}

type Boxed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for Scripted {
    async fn list_models(&self, _: Request<pb::ListModelsRequest>) -> Result<Response<pb::ListModelsResponse>, Status> {
        self.answer(pb::ListModelsResponse { models: vec![pb::ModelInfo { name: "m".into(), ..Default::default() }] })
    }
    async fn get_model(&self, r: Request<pb::GetModelRequest>) -> Result<Response<pb::ModelInfo>, Status> {
        self.answer(pb::ModelInfo { name: r.into_inner().name, ..Default::default() })
    }
    async fn predict(&self, _: Request<pb::PredictRequest>) -> Result<Response<pb::PredictResponse>, Status> {
        let chunk = pb::ActionChunk { steps: 1, dim: 2, values: vec![1.0, 2.0], tokens: vec![] };
        self.answer(pb::PredictResponse { model: "m".into(), chunk: Some(chunk), timing: Some(Default::default()) })
    }
    type PredictStreamStream = Boxed<pb::PredictStreamResponse>;
    async fn predict_stream(
        &self,
        _: Request<pb::PredictRequest>,
    ) -> Result<Response<Self::PredictStreamStream>, Status> {
        self.answer(()).map(|_| Response::new(Box::pin(tokio_stream::empty()) as Self::PredictStreamStream))
    }
    async fn predict_affordance(
        &self,
        _: Request<pb::AffordanceRequest>,
    ) -> Result<Response<pb::AffordanceResponse>, Status> {
        self.answer(pb::AffordanceResponse::default())
    }
    type SessionStream = Boxed<pb::SessionResponse>;
    async fn session(
        &self,
        _: Request<Streaming<pb::SessionRequest>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        self.answer(()).map(|_| Response::new(Box::pin(tokio_stream::empty()) as Self::SessionStream))
    }
}

/// A running scripted server, on its own runtime and thread so that killing it closes its
/// listener and every connection at once, as SIGKILL would.
struct Replica {
    url: String,
    calls: Arc<AtomicUsize>,
    kill: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Replica {
    async fn start(failures: usize, code: Code) -> Replica {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let calls = Arc::new(AtomicUsize::new(0));
        let service = Scripted { calls: Arc::clone(&calls), failures, code };
        let (kill, killed) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener).unwrap();
                let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
                let serve = tonic::transport::Server::builder()
                    .add_service(PolicyServiceServer::new(service))
                    .serve_with_incoming(incoming);
                tokio::select! {
                    _ = serve => {}
                    _ = killed => {}
                }
            });
            // Dropping the runtime drops the connection tasks: their sockets close.
            drop(runtime);
        });
        Replica { url, calls, kill: Some(kill), thread: Some(thread) }
    }

    fn ok() -> impl Future<Output = Replica> {
        Replica::start(0, Code::Ok)
    }

    fn calls(&self) -> usize {
        self.calls.load(Ordering::SeqCst)
    }

    /// Kills it: the listener and every connection close at once.
    fn kill(mut self) {
        if let Some(kill) = self.kill.take() {
            let _ = kill.send(());
        }
        if let Some(thread) = self.thread.take() {
            thread.join().unwrap();
        }
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        if let Some(kill) = self.kill.take() {
            let _ = kill.send(());
        }
    }
}

/// Quick retries, so that the tests wait little.
fn fast(max_attempts: u32) -> RetryPolicy {
    RetryPolicy {
        initial_backoff: Duration::from_millis(2),
        max_backoff: Duration::from_millis(10),
        ..RetryPolicy::new(max_attempts)
    }
}

fn options(policy: RetryPolicy) -> ConnectOptions {
    ConnectOptions::new().retry(policy).ejection(Duration::from_secs(600))
}

fn request() -> pb::PredictRequest {
    PredictOptions::default().request("m", Observation::new().state(vec![0.0]))
}

#[tokio::test]
async fn unavailable_is_retried_until_it_answers() {
    let r = Replica::start(2, Code::Unavailable).await;
    let client = Client::connect_with(&r.url, &options(fast(4))).await.unwrap();
    let out = client.predict_request(request(), None).await;
    assert_eq!(out.result.expect("answered on the third attempt").chunk.map(|c| c.values), Some(vec![1.0, 2.0]));
    assert_eq!((out.attempts, out.retried), (3, vec![Code::Unavailable, Code::Unavailable]));
    assert_eq!(r.calls(), 3);
}

#[tokio::test]
async fn attempts_are_bounded() {
    let r = Replica::start(5, Code::Unavailable).await;
    let client = Client::connect_with(&r.url, &options(fast(3))).await.unwrap();
    let out = client.predict_request(request(), None).await;
    assert_eq!(out.result.expect_err("3 attempts are not enough").code(), Some(Code::Unavailable));
    assert_eq!(out.attempts, 3);
    assert_eq!(r.calls(), 3);
    // Without a policy nothing is retried.
    let plain = Client::connect(&r.url).await.unwrap();
    assert_eq!(plain.model_info("m").await.expect_err("4th failure").code(), Some(Code::Unavailable));
    assert_eq!(r.calls(), 4);
}

#[tokio::test]
async fn the_overall_deadline_ends_the_retries() {
    let r = Replica::start(usize::MAX, Code::Unavailable).await;
    let policy = RetryPolicy {
        initial_backoff: Duration::from_millis(20),
        max_backoff: Duration::from_millis(20),
        multiplier: 1.0,
        deadline: Some(Duration::from_millis(300)),
        ..RetryPolicy::new(u32::MAX)
    };
    let client = Client::connect_with(&r.url, &options(policy)).await.unwrap();
    let out = client.predict_request(request(), None).await;
    assert_eq!(out.result.expect_err("always unavailable").code(), Some(Code::Unavailable));
    assert!(out.attempts >= 1 && out.attempts < u32::MAX, "{}", out.attempts);
    assert_eq!(r.calls(), out.attempts as usize);
}

#[tokio::test]
async fn resource_exhausted_is_retried_only_when_configured() {
    let r = Replica::start(1, Code::ResourceExhausted).await;
    let client = Client::connect_with(&r.url, &options(fast(4))).await.unwrap();
    let out = client.predict_request(request(), None).await;
    assert_eq!(out.result.expect_err("not retried").code(), Some(Code::ResourceExhausted));
    assert_eq!((out.attempts, r.calls()), (1, 1));

    let r = Replica::start(1, Code::ResourceExhausted).await;
    let client = Client::connect_with(&r.url, &options(fast(4).with_resource_exhausted())).await.unwrap();
    let out = client.predict_request(request(), None).await;
    assert!(out.result.is_ok(), "{:?}", out.result);
    assert_eq!((out.attempts, out.retried), (2, vec![Code::ResourceExhausted]));
}

#[tokio::test]
async fn other_codes_fail_at_once() {
    for code in [Code::InvalidArgument, Code::NotFound, Code::Internal, Code::DeadlineExceeded] {
        let r = Replica::start(1, code).await;
        let client = Client::connect_with(&r.url, &options(fast(4))).await.unwrap();
        assert_eq!(client.list_models().await.expect_err("not retried").code(), Some(code));
        assert_eq!(r.calls(), 1, "{code:?}");
    }
}

#[tokio::test]
async fn streams_are_never_retried() {
    let r = Replica::start(1, Code::Unavailable).await;
    let client = Client::connect_with(&r.url, &options(fast(4))).await.unwrap();
    let obs = Observation::new().state(vec![0.0]);
    let e = client.predict_stream("m", obs, &PredictOptions::default()).await.err().expect("refused");
    assert_eq!(e.code(), Some(Code::Unavailable));
    assert_eq!(r.calls(), 1);
}

#[tokio::test]
async fn endpoints_take_turns() {
    let (a, b, c) = (Replica::ok().await, Replica::ok().await, Replica::ok().await);
    let client = Client::connect_many([&a.url, &b.url, &c.url], &options(fast(3))).unwrap();
    for _ in 0..9 {
        client.model_info("m").await.unwrap();
    }
    assert_eq!((a.calls(), b.calls(), c.calls()), (3, 3, 3));
}

#[tokio::test]
async fn a_killed_endpoint_is_retried_elsewhere_then_ejected() {
    let (a, b) = (Replica::ok().await, Replica::ok().await);
    let client = Client::connect_many([&a.url, &b.url], &options(fast(3))).unwrap();
    for _ in 0..4 {
        client.predict_request(request(), None).await.result.unwrap();
    }
    assert_eq!((a.calls(), b.calls()), (2, 2));
    b.kill();
    let mut retried = Vec::new();
    for _ in 0..10 {
        let out = client.predict_request(request(), None).await;
        assert!(out.result.is_ok(), "{:?}", out.result);
        retried.extend(out.retried);
    }
    // One call found b dead and moved on; b then sat out its cool-down.
    assert_eq!(retried.len(), 1, "{retried:?}");
    assert_eq!(a.calls(), 12);
}

#[tokio::test]
async fn a_replica_down_from_the_start_does_not_fail_calls() {
    let dead = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        format!("http://{}", l.local_addr().unwrap())
    };
    let a = Replica::ok().await;
    let client = Client::connect_many([dead.as_str(), a.url.as_str()], &options(fast(2))).unwrap();
    for _ in 0..4 {
        client.list_models().await.unwrap();
    }
    assert_eq!(a.calls(), 4);
    // A single endpoint that is down fails with UNAVAILABLE after the attempts.
    let alone = Client::connect_many([dead.as_str()], &options(fast(2))).unwrap();
    assert_eq!(alone.list_models().await.expect_err("down").code(), Some(Code::Unavailable));
}
