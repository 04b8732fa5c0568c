//! The server end to end on 127.0.0.1:0 with a test double of `Policy`, driven by the client
//! crate: parity with the offline runner, streaming, batching, overflow, cancellation,
//! deadlines, health, reflection and shutdown.

mod common;

use std::sync::Arc;
use std::time::Duration;

use a4a_client::{PredictOptions, StreamEvent};
use a4a_models::batch_io;
use common::*;
use tonic::Code;

#[tokio::test]
async fn predict_equals_the_offline_runner_for_the_same_seed() {
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("m", double.clone(), limits(8, 0, 8))]).await;
    let state = [0.5, -1.0, 2.0];
    let got = client.predict_with("m", obs("a", 77, state), &PredictOptions::seeded(11)).await.unwrap();
    let offline = batch_io::run_requests(double.as_ref(), &[domain_request("a", 77, state, 11)]).unwrap();
    let a4a_models::Output::Actions(want) = &offline[0] else { panic!("not actions") };
    assert_eq!((got.chunk.steps, got.chunk.dim), (CHUNK, ACTION_DIM));
    assert_eq!(got.chunk.values, want.values);
    assert_eq!(got.timing.batch_size, 1);
    assert!(got.timing.total_us >= got.timing.inference_us);

    let other = client.predict_with("m", obs("a", 77, state), &PredictOptions::seeded(12)).await.unwrap();
    assert_ne!(other.chunk.values, want.values, "the seed reaches the model");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn predict_stream_delivers_the_same_chunk_step_by_step() {
    for emit_steps in [true, false] {
        let mut d = Double::action();
        d.emit_steps = emit_steps;
        let double = Arc::new(d);
        let (server, client) = serve(vec![model("m", double.clone(), limits(8, 0, 8))]).await;
        let state = [1.0, 2.0, 3.0];
        let unary = client.predict_with("m", obs("s", 3, state), &PredictOptions::seeded(5)).await.unwrap();
        let mut stream = client.predict_stream("m", obs("s", 3, state), &PredictOptions::seeded(5)).await.unwrap();
        let mut indices = Vec::new();
        let mut last_elapsed = Duration::ZERO;
        let mut timing = None;
        while let Some(event) = stream.next().await.unwrap() {
            match event {
                StreamEvent::Step { index, action, elapsed, .. } => {
                    assert_eq!(action, unary.chunk.step(index), "step {index}");
                    assert!(elapsed >= last_elapsed, "timestamps are monotonic");
                    last_elapsed = elapsed;
                    indices.push(index);
                }
                StreamEvent::Progress { .. } => panic!("a chunk model sends no progress"),
                StreamEvent::Done(t) => timing = Some(t),
            }
        }
        assert_eq!(indices, (0..CHUNK).collect::<Vec<_>>(), "emit_steps = {emit_steps}");
        let timing = timing.expect("the last message carries the timing");
        assert_eq!(timing.batch_size, 1);
        let collected = client.predict_stream("m", obs("s", 3, state), &PredictOptions::seeded(5)).await.unwrap();
        assert_eq!(collected.collect().await.unwrap().chunk, unary.chunk);
        server.shutdown().await.unwrap();
    }
}

#[tokio::test]
async fn eight_concurrent_clients_share_batches_and_match_singles() {
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("m", double.clone(), limits(8, 300, 16))]).await;
    wait_serving(server.local_addr(), "m").await;
    let calls = (0..8u8).map(|i| {
        let client = client.clone();
        let state = [f32::from(i), 0.25 * f32::from(i), -1.0];
        tokio::spawn(async move {
            let p = client
                .predict_with("m", obs(&format!("c{i}"), 10 * i, state), &PredictOptions::seeded(100 + u64::from(i)))
                .await
                .unwrap();
            (i, state, p)
        })
    });
    let results: Vec<_> = futures_join(calls).await;
    let max_batch = results.iter().map(|(_, _, p)| p.timing.batch_size).max().unwrap();
    assert!(max_batch > 1, "no request shared a batch");
    assert!(double.batches().iter().any(|b| b.len() > 1));
    for (i, state, p) in &results {
        let want = double.expected(&domain_request(&format!("c{i}"), 10 * i, *state, 100 + u64::from(*i)));
        assert_eq!(p.chunk.values, want, "client {i} in a batch of {}", p.timing.batch_size);
    }
    server.shutdown().await.unwrap();
}

async fn futures_join<T: Send + 'static>(handles: impl Iterator<Item = tokio::task::JoinHandle<T>>) -> Vec<T> {
    let mut out = Vec::new();
    for h in handles.collect::<Vec<_>>() {
        out.push(h.await.unwrap());
    }
    out
}

#[tokio::test]
async fn jobs_with_different_batch_keys_run_apart() {
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("m", double.clone(), limits(8, 300, 16))]).await;
    wait_serving(server.local_addr(), "m").await;
    let with_wrist = |tag: &str| obs(tag, 1, [0.0; 3]).rgb8(WRIST, SIDE as u32, SIDE as u32, front_pixels(9));
    let (a, b, c) = tokio::join!(
        client.predict("m", obs("plain1", 1, [0.0; 3])),
        client.predict("m", with_wrist("wrist1")),
        client.predict("m", obs("plain2", 1, [0.0; 3])),
    );
    a.unwrap();
    b.unwrap();
    c.unwrap();
    for batch in double.batches() {
        let wrist = batch.iter().filter(|t| t.starts_with("wrist")).count();
        assert!(wrist == 0 || wrist == batch.len(), "mixed batch {batch:?}");
    }
    server.shutdown().await.unwrap();
}

/// `client.predict("m", obs(tag, ..))` as a task, to hold a request in flight.
fn spawn_predict(
    client: &a4a_client::Client,
    tag: &str,
) -> tokio::task::JoinHandle<a4a_client::Result<a4a_client::ActionChunk>> {
    let (c, o) = (client.clone(), obs(tag, 1, [0.0; 3]));
    tokio::spawn(async move { c.predict("m", o).await })
}

#[tokio::test]
async fn a_full_queue_answers_resource_exhausted() {
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("m", double.clone(), limits(1, 0, 1))]).await;
    wait_serving(server.local_addr(), "m").await;
    double.gate.close();
    let first = spawn_predict(&client, "first");
    double.gate.wait_entered(2).await;
    let second = spawn_predict(&client, "second");
    wait_depth(&server, "m", 1).await;
    let third = client.predict("m", obs("third", 1, [0.0; 3])).await.unwrap_err();
    assert_eq!(third.code(), Some(Code::ResourceExhausted), "{third}");
    assert!(third.to_string().contains("overloaded"), "{third}");
    double.gate.open();
    first.await.unwrap().unwrap();
    second.await.unwrap().unwrap();
    assert!(!double.seen().contains(&"third".to_string()));
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_cancelled_request_never_reaches_the_model() {
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("m", double.clone(), limits(4, 0, 8))]).await;
    wait_serving(server.local_addr(), "m").await;
    double.gate.close();
    let first = spawn_predict(&client, "first");
    double.gate.wait_entered(2).await;
    // The caller gives up while its job waits behind the running batch.
    let gave_up = tokio::time::timeout(Duration::from_millis(200), client.predict("m", obs("cancelled", 1, [0.0; 3])));
    assert!(gave_up.await.is_err(), "the request should still be waiting");
    wait_depth(&server, "m", 1).await;
    wait_live(&server, "m", 0).await;
    double.gate.open();
    first.await.unwrap().unwrap();
    client.predict("m", obs("after", 1, [0.0; 3])).await.unwrap();
    let seen = double.seen();
    assert!(seen.contains(&"after".to_string()));
    assert!(!seen.contains(&"cancelled".to_string()), "{seen:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_request_past_its_deadline_is_skipped_with_deadline_exceeded() {
    let double = Arc::new(Double::action());
    let (server, client) = serve(vec![model("m", double.clone(), limits(4, 0, 8))]).await;
    wait_serving(server.local_addr(), "m").await;
    double.gate.close();
    let first = spawn_predict(&client, "first");
    double.gate.wait_entered(2).await;
    let opts = PredictOptions { timeout: Some(Duration::from_millis(150)), ..Default::default() };
    // A stream's deadline is the server's to enforce (the transport only times the headers).
    let mut stream = client.predict_stream("m", obs("late-stream", 1, [0.0; 3]), &opts).await.unwrap();
    let err = stream.next().await.unwrap_err();
    assert_eq!(err.code(), Some(Code::DeadlineExceeded), "{err}");
    // A unary deadline is also enforced by tonic's transport on both ends (which answers CANCELLED).
    let err = client.predict_with("m", obs("late-unary", 1, [0.0; 3]), &opts).await.unwrap_err();
    assert!(matches!(err.code(), Some(Code::DeadlineExceeded | Code::Cancelled)), "{err}");
    double.gate.open();
    first.await.unwrap().unwrap();
    client.predict("m", obs("after", 1, [0.0; 3])).await.unwrap();
    let seen = double.seen();
    assert!(!seen.iter().any(|t| t.starts_with("late")), "{seen:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn health_turns_serving_after_the_warm_up_forward() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let double = Arc::new(Double::action());
    double.gate.close();
    let (server, _client) = serve(vec![model("m", double.clone(), limits(4, 0, 8))]).await;
    let mut health = HealthClient::new(channel(server.local_addr()).await);
    let check = |service: &str| HealthCheckRequest { service: service.into() };
    double.gate.wait_entered(1).await;
    for service in ["", "m", "a4a.v1.PolicyService"] {
        let status = health.check(check(service)).await.unwrap().into_inner().status;
        assert_eq!(status, ServingStatus::NotServing as i32, "{service:?} during warm-up");
    }
    assert_eq!(double.seen(), vec![NO_TAG.to_string()], "the warm-up is the first forward");
    double.gate.open();
    for service in ["m", "", "a4a.v1.PolicyService"] {
        wait_serving(server.local_addr(), service).await;
    }
    let unknown = health.check(check("nope")).await.unwrap_err();
    assert_eq!(unknown.code(), Code::NotFound);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn reflection_v1_and_v1alpha_list_every_service() {
    use tokio_stream::StreamExt;
    let double = Arc::new(Double::action());
    let (server, _client) = serve(vec![model("m", double, limits(4, 0, 8))]).await;
    let want = ["a4a.v1.PolicyService", "grpc.health.v1.Health"];

    use tonic_reflection::pb::v1 as r1;
    let mut c1 = r1::server_reflection_client::ServerReflectionClient::new(channel(server.local_addr()).await);
    let req = r1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(r1::server_reflection_request::MessageRequest::ListServices(String::new())),
    };
    let mut resp = c1.server_reflection_info(tokio_stream::iter([req])).await.unwrap().into_inner();
    let Some(r1::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        resp.next().await.unwrap().unwrap().message_response
    else {
        panic!("not a service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for w in want.iter().chain(&["grpc.reflection.v1.ServerReflection"]) {
        assert!(names.iter().any(|n| n == w), "v1 lacks {w}: {names:?}");
    }

    use tonic_reflection::pb::v1alpha as ra;
    let mut ca = ra::server_reflection_client::ServerReflectionClient::new(channel(server.local_addr()).await);
    let req = ra::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(ra::server_reflection_request::MessageRequest::FileContainingSymbol(
            "a4a.v1.PolicyService".into(),
        )),
    };
    let mut resp = ca.server_reflection_info(tokio_stream::iter([req])).await.unwrap().into_inner();
    let Some(ra::server_reflection_response::MessageResponse::FileDescriptorResponse(files)) =
        resp.next().await.unwrap().unwrap().message_response
    else {
        panic!("no descriptor for a4a.v1.PolicyService over v1alpha")
    };
    assert!(!files.file_descriptor_proto.is_empty());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn shutdown_finishes_in_flight_work_and_refuses_new_calls() {
    let double = Arc::new(Double::action());
    let options = a4a_server::ServerOptions { drain_timeout: Duration::from_secs(5), ..Default::default() };
    let (server, client) = serve_with(vec![model("m", double.clone(), limits(4, 0, 8))], options).await;
    wait_serving(server.local_addr(), "m").await;
    double.gate.close();
    let in_flight = spawn_predict(&client, "in-flight");
    double.gate.wait_entered(2).await;
    let addr = server.local_addr();
    let stopping = tokio::spawn(server.shutdown());
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while tokio::net::TcpStream::connect(addr).await.is_ok() {
        assert!(tokio::time::Instant::now() < deadline, "still accepting connections");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // The open connection got GOAWAY: new calls on it fail without reaching a handler.
    let refused = client.predict("m", obs("late", 1, [0.0; 3])).await.unwrap_err();
    assert!(matches!(refused.code(), Some(Code::Unavailable | Code::Cancelled)), "{refused}");
    double.gate.open();
    in_flight.await.unwrap().expect("in-flight work completes during the drain");
    tokio::time::timeout(PATIENCE, stopping).await.expect("shutdown ends").unwrap().unwrap();
    assert!(!double.seen().contains(&"late".to_string()));
}

#[tokio::test]
async fn a_draining_service_refuses_calls_with_unavailable() {
    use a4a_proto::v1::policy_service_server::PolicyService;
    use tokio_util::sync::CancellationToken;
    let double = Arc::new(Double::action());
    let (registry, workers) =
        a4a_server::registry::Registry::start(vec![model("m", double.clone(), limits(4, 0, 8))]).unwrap();
    let registry = Arc::new(registry);
    let draining = CancellationToken::new();
    let api = a4a_server::service::PolicyApi::new(
        Arc::clone(&registry),
        Default::default(),
        1,
        draining.clone(),
        CancellationToken::new(),
    );
    let request = || {
        let observation = Some(obs("x", 1, [0.0; 3]).into_proto());
        tonic::Request::new(a4a_proto::v1::PredictRequest { model: "m".into(), observation, ..Default::default() })
    };
    api.predict(request()).await.expect("serves before the drain");
    draining.cancel();
    let status = api.predict(request()).await.unwrap_err();
    assert_eq!(status.code(), Code::Unavailable);
    assert!(status.message().contains("shutting down"), "{}", status.message());
    for m in registry.models() {
        m.queue.close();
    }
    for w in workers {
        w.join().unwrap();
    }
    assert_eq!(double.batches(), vec![vec!["x".to_string()]]);
}

#[tokio::test]
async fn the_drain_deadline_cancels_what_is_still_running() {
    let double = Arc::new(Double::action());
    let options = a4a_server::ServerOptions { drain_timeout: Duration::from_millis(200), ..Default::default() };
    let (server, client) = serve_with(vec![model("m", double.clone(), limits(4, 0, 8))], options).await;
    wait_serving(server.local_addr(), "m").await;
    double.gate.close();
    let mut stream = client.predict_stream("m", obs("stuck", 1, [0.0; 3]), &PredictOptions::default()).await.unwrap();
    double.gate.wait_entered(2).await;
    let t0 = std::time::Instant::now();
    let stopping = tokio::spawn(server.shutdown());
    let err = stream.next().await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Unavailable), "{err}");
    double.gate.open();
    tokio::time::timeout(PATIENCE, stopping).await.expect("shutdown ends").unwrap().unwrap();
    assert!(t0.elapsed() < PATIENCE);
}

#[test]
fn the_blocking_client_needs_no_runtime_of_its_own() {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let double = Arc::new(Double::action());
    let (server, _client) = runtime.block_on(serve(vec![model("m", double.clone(), limits(4, 0, 8))]));
    let client = a4a_client::blocking::Client::connect(format!("http://{}", server.local_addr())).unwrap();
    assert_eq!(client.list_models().unwrap()[0].name, "m");
    assert_eq!(client.model_info("m").unwrap().chunk_size as usize, CHUNK);
    let unary = client.predict_with("m", obs("b", 2, [1.0, 0.0, 0.0]), &PredictOptions::seeded(3)).unwrap();
    assert_eq!(unary.chunk.values, double.expected(&domain_request("b", 2, [1.0, 0.0, 0.0], 3)));
    let events: Vec<StreamEvent> = client
        .predict_stream("m", obs("b", 2, [1.0, 0.0, 0.0]), &PredictOptions::seeded(3))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert!(matches!(events.last(), Some(StreamEvent::Done(_))), "{events:?}");
    let streamed: Vec<f32> = events
        .iter()
        .filter_map(|e| if let StreamEvent::Step { action, .. } = e { Some(action.clone()) } else { None })
        .flatten()
        .collect();
    assert_eq!(streamed, unary.chunk.values);
    let err = client.predict("nope", obs("b", 2, [0.0; 3])).unwrap_err();
    assert_eq!(err.code(), Some(Code::NotFound));
    runtime.block_on(server.shutdown()).unwrap();
}
