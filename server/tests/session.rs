//! The `Session` stream end to end on 127.0.0.1:0: opening and its refusals, the cap on open
//! sessions, sequence and cursor rules, the size-one mailbox (superseded observations never
//! run), batching with `Predict`, the observation history, the idle timeout.

mod session_toy;

use std::sync::Arc;
use std::time::Duration;

use a4a_models::Family;
use a4a_proto::v1 as pb;
use a4a_server::ServerOptions;
use a4a_server::batcher::BatchLimits;
use a4a_server::session::SessionLimits;
use session_toy::{Conn, Toy, open_msg, serve};
use tonic::Code;

const H: usize = 8;

fn batching(max_batch: usize, max_delay_ms: u64) -> BatchLimits {
    BatchLimits { max_batch, max_delay: Duration::from_millis(max_delay_ms), queue_capacity: 32 }
}

async fn toy_server(toy: Toy, sessions: SessionLimits) -> (a4a_server::RunningServer, a4a_client::Client, Arc<Toy>) {
    let toy = Arc::new(toy);
    let options = ServerOptions { sessions, ..Default::default() };
    let (server, client) = serve("toy", toy.clone(), batching(8, 0), options).await;
    (server, client, toy)
}

#[tokio::test]
async fn open_is_refused_with_the_reason() {
    let (_server, client, _) = toy_server(Toy::new(Family::OpenVla, H), SessionLimits::default()).await;
    let err = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.err().expect("RTC refused");
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("RTC") && err.message().contains("\"toy\""), "{}", err.message());
    let err = Conn::open(&client, open_msg("nope", pb::SessionMode::Chunk)).await.err().expect("unknown model");
    assert_eq!(err.code(), Code::NotFound);
    let mut open = open_msg("toy", pb::SessionMode::Chunk);
    open.control_period_us = 0;
    let err = Conn::open(&client, open).await.err().expect("no period");
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("open.control_period_us"), "{}", err.message());
    // Modes every family can do.
    for mode in [pb::SessionMode::Chunk, pb::SessionMode::Ensemble, pb::SessionMode::Aligned] {
        let (_conn, opened) = Conn::open(&client, open_msg("toy", mode)).await.expect("opens");
        assert_eq!(opened.mode, mode as i32);
        assert!(!opened.supported_modes.contains(&(pb::SessionMode::Rtc as i32)));
    }
}

#[tokio::test]
async fn the_cap_refuses_one_more_and_a_disconnect_frees_the_slot_at_once() {
    let limits = SessionLimits { max_sessions: 1, ..Default::default() };
    let (_server, client, _) = toy_server(Toy::new(Family::Pi0, H), limits).await;
    let (conn, first) = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.expect("opens");
    let err = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.err().expect("over the cap");
    assert_eq!(err.code(), Code::ResourceExhausted);
    drop(conn);
    let deadline = tokio::time::Instant::now() + session_toy::PATIENCE;
    let second = loop {
        match Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await {
            Ok((_, opened)) => break opened,
            Err(e) => assert_eq!(e.code(), Code::ResourceExhausted),
        }
        assert!(tokio::time::Instant::now() < deadline, "the slot was never freed");
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert!(second.generation > first.generation, "a reconnect is a new generation");
}

#[tokio::test]
async fn sequences_and_cursors_are_handled_deterministically() {
    let (_server, client, toy) = toy_server(Toy::new(Family::Pi0, H), SessionLimits::default()).await;
    let (mut conn, opened) = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.unwrap();
    conn.observe(10, 0, "a", None).await;
    let c = conn.chunk().await;
    assert_eq!((c.sequence, c.start_step, c.generation, c.continuation_steps), (10, 0, opened.generation, 0));
    assert_eq!(c.chunk.as_ref().map(|a| a.values.len()), Some(H));
    conn.observe(10, 3, "dup", None).await;
    let n = conn.notice().await;
    assert_eq!((n.sequence, n.kind), (10, pb::session_notice::Kind::Duplicate as i32));
    conn.observe(9, 3, "old", None).await;
    let n = conn.notice().await;
    assert_eq!((n.sequence, n.kind), (9, pb::session_notice::Kind::OutOfOrder as i32));
    // The next chunk continues the first one: its prefix is the first chunk from step 3 on.
    conn.observe(11, 3, "b", Some(2)).await;
    let c2 = conn.chunk().await;
    assert_eq!((c2.start_step, c2.continuation_steps, c2.delay), (3, (H - 3) as u32, 2));
    assert!(c2.chunk_id > c.chunk_id);
    let prev = &c.chunk.as_ref().unwrap().values;
    let new = &c2.chunk.as_ref().unwrap().values;
    for j in 0..2 {
        assert!((new[j] - prev[3 + j]).abs() < 0.05, "step {j} pinned: {} vs {}", new[j], prev[3 + j]);
    }
    conn.observe(12, 2, "back", None).await;
    let err = conn.next().await.expect_err("a cursor going back ends the session");
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("observation.cursor"), "{}", err.message());
    assert_eq!(toy.seen(), vec!["a", "b"], "refused observations never run");
}

#[tokio::test]
async fn a_newer_observation_supersedes_one_still_waiting() {
    let (server, client, toy) = toy_server(Toy::new(Family::Pi0, H), SessionLimits::default()).await;
    let entered = toy.gate.entered();
    toy.gate.close();
    let (mut a, _) = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.unwrap();
    let (mut b, _) = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.unwrap();
    a.observe(1, 0, "a1", None).await;
    toy.gate.wait_entered(entered + 1).await;
    // a1 runs; a2 waits in the mailbox and a3 replaces it.
    a.observe(2, 1, "a2", None).await;
    a.observe(3, 2, "a3", None).await;
    let n = a.notice().await;
    assert_eq!((n.sequence, n.kind), (2, pb::session_notice::Kind::Superseded as i32));
    // b1 waits in the model's queue behind a1; b2 withdraws it.
    b.observe(1, 0, "b1", None).await;
    let queue = Arc::clone(&server.registry().get("toy").unwrap().queue);
    let deadline = tokio::time::Instant::now() + session_toy::PATIENCE;
    while queue.live() == 0 {
        assert!(tokio::time::Instant::now() < deadline, "b1 never queued");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    b.observe(2, 1, "b2", None).await;
    let n = b.notice().await;
    assert_eq!((n.sequence, n.kind), (1, pb::session_notice::Kind::Superseded as i32));
    toy.gate.open();
    assert_eq!(a.chunk().await.sequence, 1);
    assert_eq!(a.chunk().await.sequence, 3);
    assert_eq!(b.chunk().await.sequence, 2);
    let seen = toy.seen();
    assert!(!seen.iter().any(|t| t == "a2" || t == "b1"), "superseded observations ran: {seen:?}");
    assert_eq!(seen.len(), 3, "{seen:?}");
}

#[tokio::test]
async fn sessions_batch_with_predict() {
    let toy = Arc::new(Toy::new(Family::Pi0, H));
    let options = ServerOptions::default();
    let (_server, client) = serve("toy", toy.clone(), batching(8, 0), options).await;
    let entered = toy.gate.entered();
    toy.gate.close();
    let blocker = {
        let client = client.clone();
        tokio::spawn(async move {
            client.predict("toy", a4a_client::Observation::new().state(vec![0.0]).instruction("p0")).await
        })
    };
    toy.gate.wait_entered(entered + 1).await;
    let (mut conn, _) = Conn::open(&client, open_msg("toy", pb::SessionMode::Rtc)).await.unwrap();
    conn.observe(1, 0, "s1", None).await;
    let other = {
        let client = client.clone();
        tokio::spawn(async move {
            client.predict("toy", a4a_client::Observation::new().state(vec![0.0]).instruction("p1")).await
        })
    };
    let queue = Arc::clone(&_server.registry().get("toy").unwrap().queue);
    let deadline = tokio::time::Instant::now() + session_toy::PATIENCE;
    while queue.live() < 2 {
        assert!(tokio::time::Instant::now() < deadline, "jobs never queued");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    toy.gate.open();
    let c = conn.chunk().await;
    assert_eq!(c.timing.as_ref().map(|t| t.batch_size), Some(2));
    blocker.await.unwrap().unwrap();
    other.await.unwrap().unwrap();
    let log = toy.log.lock().unwrap();
    let last: Vec<&str> = log.last().unwrap().iter().map(|(t, _)| t.as_str()).collect();
    assert_eq!(last, vec!["s1", "p1"]);
}

#[tokio::test]
async fn the_session_keeps_the_observation_history() {
    let (_server, client, toy) = toy_server(Toy::new(Family::Octo, H).with_history(2), SessionLimits::default()).await;
    let (mut conn, _) = Conn::open(&client, open_msg("toy", pb::SessionMode::Chunk)).await.unwrap();
    for (seq, cursor) in [(1, 0), (2, 4), (3, 8)] {
        conn.observe(seq, cursor, &format!("o{seq}"), None).await;
        conn.chunk().await;
    }
    let log = toy.log.lock().unwrap();
    let histories: Vec<Vec<Vec<f32>>> =
        log.iter().flatten().filter(|(t, _)| t.starts_with('o')).map(|(_, h)| h.clone()).collect();
    assert_eq!(histories, vec![vec![], vec![vec![0.0]], vec![vec![0.0], vec![4.0]]]);
}

#[tokio::test]
async fn an_idle_session_ends() {
    let limits = SessionLimits { idle_timeout: Duration::from_millis(200), ..Default::default() };
    let (_server, client, _) = toy_server(Toy::new(Family::Pi0, H), limits).await;
    let (mut conn, opened) = Conn::open(&client, open_msg("toy", pb::SessionMode::Chunk)).await.unwrap();
    assert_eq!(opened.idle_timeout_ms, 200);
    let err = conn.next().await.expect_err("idle timeout");
    assert_eq!(err.code(), Code::DeadlineExceeded);
}
