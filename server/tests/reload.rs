//! Hot reload (docs/operations.md, "Hot reload") through `a4a.v1.AdminService`, in-process:
//! the new version takes over once warmed up while Predicts run, requests in flight on the old
//! version finish on it, and a reload that fails leaves the old version serving.

mod common;

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use a4a_models::{EventSink, Output, Policy, PolicySpec, Prepared, Request};
use a4a_proto::v1 as pb;
use a4a_proto::v1::admin_service_client::AdminServiceClient;
use a4a_server::ModelSpec;
use a4a_server::reload::ModelLoader;
use common::{Double, PATIENCE, channel, limits, model, obs, serve, wait_serving};
use tonic::Code;

/// Hands out the next prepared result per `load`.
struct Scripted {
    steps: Mutex<VecDeque<Result<ModelSpec, String>>>,
}

impl Scripted {
    fn new(steps: Vec<Result<ModelSpec, String>>) -> Arc<Self> {
        Arc::new(Scripted { steps: Mutex::new(steps.into()) })
    }
}

impl ModelLoader for Scripted {
    fn version(&self, _name: &str) -> Result<String, String> {
        match self.steps.lock().unwrap().front() {
            Some(Ok(spec)) => Ok(spec.version.clone()),
            Some(Err(_)) => Ok("unreadable".into()),
            None => Err("no next version scripted".into()),
        }
    }

    fn load(&self, _name: &str) -> Result<ModelSpec, String> {
        self.steps.lock().unwrap().pop_front().unwrap_or_else(|| Err("no next version scripted".into()))
    }
}

/// A model whose every forward fails, so that its warm-up does.
struct Broken(Double);

impl Policy for Broken {
    fn spec(&self) -> &PolicySpec {
        self.0.spec()
    }
    fn prepare(&self, request: &Request) -> a4a_models::Result<Prepared> {
        self.0.prepare(request)
    }
    fn forward(&self, _: &[&Prepared], _: &mut dyn EventSink) -> a4a_models::Result<Vec<Output>> {
        Err(a4a_models::PolicyError::Internal("NaN in layer 3".into()))
    }
}

fn versioned(policy: Arc<dyn Policy>, version: &str) -> ModelSpec {
    ModelSpec { version: version.into(), ..model("m", policy, limits(4, 0, 64)) }
}

async fn reload(admin: &mut AdminServiceClient<tonic::transport::Channel>, names: &[&str]) -> Vec<pb::ModelReload> {
    let request = pb::ReloadModelsRequest { models: names.iter().map(|n| n.to_string()).collect() };
    admin.reload_models(request).await.expect("reload call").into_inner().reloads
}

fn result(r: &pb::ModelReload) -> pb::ReloadResult {
    pb::ReloadResult::try_from(r.result).unwrap_or(pb::ReloadResult::Unspecified)
}

#[tokio::test]
async fn a_reload_under_load_switches_versions_without_failing_a_request() {
    let old = Arc::new(Double::action());
    let (server, client) = serve(vec![versioned(old.clone(), "v1")]).await;
    wait_serving(server.local_addr(), "m").await;
    let new = Arc::new(Double::action());
    server.reloader().set_loader(Scripted::new(vec![Ok(versioned(new.clone(), "v2"))]));
    let mut admin = AdminServiceClient::new(channel(server.local_addr()).await);
    assert_eq!(client.model_info("m").await.unwrap().version, "v1");

    // One request held inside the old version's forward, in flight through the switch.
    old.gate.close();
    let held = {
        let client = client.clone();
        tokio::spawn(async move { client.predict("m", obs("held", 1, [0.0; 3])).await })
    };
    old.gate.wait_entered(2).await;

    // Closed-loop load all along.
    let stop = Arc::new(AtomicBool::new(false));
    let failures = Arc::new(Mutex::new(Vec::new()));
    let done = Arc::new(AtomicUsize::new(0));
    let mut load = Vec::new();
    for w in 0..4 {
        let (client, stop, failures, done) = (client.clone(), stop.clone(), failures.clone(), done.clone());
        load.push(tokio::spawn(async move {
            let mut i = 0;
            while !stop.load(Ordering::SeqCst) {
                match client.predict("m", obs(&format!("load-{w}-{i}"), 2, [0.1; 3])).await {
                    Ok(_) => done.fetch_add(1, Ordering::SeqCst),
                    Err(e) => {
                        failures.lock().unwrap().push(e.to_string());
                        0
                    }
                };
                i += 1;
            }
        }));
    }

    let reloads = reload(&mut admin, &["m"]).await;
    assert_eq!(reloads.len(), 1);
    assert_eq!(result(&reloads[0]), pb::ReloadResult::Reloaded, "{:?}", reloads[0]);
    assert_eq!((reloads[0].previous_version.as_str(), reloads[0].version.as_str()), ("v1", "v2"));
    assert_eq!(client.model_info("m").await.unwrap().version, "v2");
    assert_eq!(client.list_models().await.unwrap()[0].version, "v2");

    // The old version still runs what it took: the held request and the load queued behind it.
    old.gate.open();
    let answer = tokio::time::timeout(PATIENCE, held).await.expect("held request ends").unwrap();
    assert!(answer.is_ok(), "the request in flight on the old version failed: {answer:?}");
    // New requests reach the new version.
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while new.batches().len() < 20 {
        assert!(tokio::time::Instant::now() < deadline, "the new version never took the load");
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    stop.store(true, Ordering::SeqCst);
    for task in load {
        task.await.unwrap();
    }
    assert_eq!(*failures.lock().unwrap(), Vec::<String>::new());
    assert!(done.load(Ordering::SeqCst) >= 20);
    assert!(old.seen().contains(&"held".to_string()));
    assert!(!new.seen().contains(&"held".to_string()));

    // The old version drains: its model thread lets go of it once nobody holds it.
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while Arc::strong_count(&old) > 1 {
        assert!(tokio::time::Instant::now() < deadline, "the old version was never released");
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_failed_reload_leaves_the_old_version_serving() {
    let old = Arc::new(Double::action());
    let (server, client) = serve(vec![versioned(old.clone(), "v1")]).await;
    wait_serving(server.local_addr(), "m").await;
    let mut admin = AdminServiceClient::new(channel(server.local_addr()).await);

    // Models given in-process have no directory to reload from.
    let e = admin.reload_models(pb::ReloadModelsRequest::default()).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");

    let broken: Arc<dyn Policy> = Arc::new(Broken(Double::action()));
    server.reloader().set_loader(Scripted::new(vec![
        Err("m (/models/m): model.safetensors: No such file or directory".into()),
        Ok(versioned(broken, "v2-broken")),
        Ok(versioned(Arc::new(Double::action()), "v1")),
    ]));
    let expected = [
        (pb::ReloadResult::LoadFailed, "No such file"),
        (pb::ReloadResult::WarmupFailed, "NaN in layer 3"),
        (pb::ReloadResult::Unchanged, "nothing loaded"),
    ];
    for (i, (outcome, why)) in expected.into_iter().enumerate() {
        let reloads = reload(&mut admin, &[]).await;
        assert_eq!(reloads.len(), 1);
        let r = &reloads[0];
        assert_eq!(result(r), outcome, "{r:?}");
        assert!(r.message.contains(why), "{r:?}");
        assert_eq!((r.previous_version.as_str(), r.version.as_str()), ("v1", "v1"));
        assert_eq!(client.model_info("m").await.unwrap().version, "v1");
        let tag = format!("after-{i}");
        client.predict("m", obs(&tag, 3, [0.0; 3])).await.expect("the old version serves");
        assert!(old.seen().contains(&tag));
        wait_serving(server.local_addr(), "m").await;
    }
    let status = admin.reload_status(pb::ReloadStatusRequest {}).await.unwrap().into_inner().reloads;
    assert_eq!(status.iter().map(result).collect::<Vec<_>>(), [pb::ReloadResult::Unchanged]);

    let e = admin.reload_models(pb::ReloadModelsRequest { models: vec!["nope".into()] }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");

    // A name given many times is reloaded (and its checkpoint read) once.
    server.reloader().set_loader(Scripted::new(vec![Ok(versioned(Arc::new(Double::action()), "v1"))]));
    let reloads = reload(&mut admin, &["m"; 1000]).await;
    assert_eq!(reloads.iter().map(result).collect::<Vec<_>>(), [pb::ReloadResult::Unchanged]);
    server.shutdown().await.unwrap();
}
