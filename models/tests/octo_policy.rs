//! Octo's Policy contract on the tiny checkpoint: the instruction cache (T5 once per distinct
//! instruction, bounded, safe under concurrent forwards), request validation with field paths,
//! the history window, seeded noise and streamed steps.

use std::path::Path;

use a4a_models::policies::octo::{self, OctoPolicy};
use a4a_models::{
    Event, Frame, Image, Instruction, LoadOptions, Noise, Output, Policy, PolicyError, Prepared, Request,
};
use anyhow::Result;
use candle_core::Device;

fn policy() -> Result<OctoPolicy> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo/octo_tiny");
    Ok(octo::load(&dir, &LoadOptions::default())?)
}

fn image(size: usize, seed: u8) -> Image {
    let data = (0..size * size * 3).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)).collect();
    Image { height: size, width: size, pixels: a4a_models::Pixels::Rgb8(data) }
}

fn request(text: &str, seed: u64) -> Request {
    let mut r = Request::default();
    r.observation.images = vec![("primary".into(), image(64, 1)), ("wrist".into(), image(32, 2))];
    r.observation.instruction = Instruction::Text(text.into());
    r.sampling.seed = Some(seed);
    r.unnorm_key = Some("bridge_dataset".into());
    r
}

fn run(policy: &OctoPolicy, reqs: &[Request]) -> Result<Vec<Vec<f32>>> {
    let prepared: Vec<Prepared> = reqs.iter().map(|r| policy.prepare(r)).collect::<a4a_models::Result<_>>()?;
    let outs =
        Device::Cpu.with_context(|| policy.forward(&prepared.iter().collect::<Vec<_>>(), &mut a4a_models::NoEvents))?;
    Ok(outs
        .into_iter()
        .map(|o| match o {
            Output::Actions(a) => a.values,
            Output::Tracks(_) => Vec::new(),
        })
        .collect())
}

fn field_of(err: PolicyError) -> String {
    match err {
        PolicyError::InvalidInput { field, .. } => field,
        other => format!("not an input error: {other}"),
    }
}

#[test]
fn t5_runs_once_per_distinct_instruction() -> Result<()> {
    let p = policy()?;
    let a = run(&p, &[request("pick up the fork", 0), request("open the drawer", 1), request("pick up the fork", 2)])?;
    assert_eq!(p.cache().encoded(), 2);
    run(&p, &[request("pick up the fork", 0)])?;
    assert_eq!(p.cache().encoded(), 2, "a cached instruction is not encoded again");
    // Pre-tokenised ids of a cached instruction hit the same entry.
    let (ids, mask) = p.tokenize("open the drawer")?;
    let mut tokens = request("", 1);
    tokens.observation.instruction = Instruction::Tokens {
        ids: ids.iter().map(|&i| i64::from(i)).collect(),
        mask: mask.iter().map(|&m| m == 1).collect(),
    };
    let b = run(&p, &[tokens])?;
    assert_eq!(p.cache().encoded(), 2);
    assert_eq!(a[1], b[0], "token ids and text give the same actions");
    // Concurrent forwards of one new instruction encode it once.
    let pr = &p;
    let outs: Vec<Vec<Vec<f32>>> = std::thread::scope(|s| {
        let handles: Vec<_> =
            (0..4).map(|seed| s.spawn(move || run(pr, &[request("close the drawer", seed)]))).collect();
        handles.into_iter().map(|h| h.join().map_err(|_| anyhow::anyhow!("thread panicked"))?).collect::<Result<_>>()
    })?;
    assert_eq!(outs.len(), 4);
    assert_eq!(p.cache().encoded(), 3);
    Ok(())
}

#[test]
fn the_cache_is_bounded_and_evicts_the_least_recent() -> Result<()> {
    let p = policy()?.with_cache_capacity(2);
    run(&p, &[request("pick up the fork", 0)])?;
    run(&p, &[request("open the drawer", 0)])?;
    run(&p, &[request("pick up the fork", 0)])?;
    run(&p, &[request("close the drawer", 0)])?;
    assert_eq!((p.cache().len(), p.cache().encoded()), (2, 3));
    run(&p, &[request("pick up the fork", 0)])?;
    assert_eq!(p.cache().encoded(), 3, "the most recent entries stay");
    run(&p, &[request("open the drawer", 0)])?;
    assert_eq!(p.cache().encoded(), 4, "the least recent was evicted");
    Ok(())
}

#[test]
fn seeds_reproduce_and_differ() -> Result<()> {
    let p = policy()?;
    let a = run(&p, &[request("pick up the fork", 7), request("pick up the fork", 7), request("pick up the fork", 8)])?;
    assert_eq!(a[0], a[1]);
    assert_ne!(a[0], a[2]);
    assert_eq!(a[0].len(), 4 * 7);
    Ok(())
}

#[test]
fn history_is_masked_when_missing_and_used_when_given() -> Result<()> {
    let p = policy()?;
    let plain = request("pick up the fork", 3);
    let mut with_history = plain.clone();
    with_history.observation.history =
        vec![Frame { images: vec![("primary".into(), image(64, 9)), ("wrist".into(), image(32, 4))], state: None }];
    let mut other_history = plain.clone();
    other_history.observation.history = vec![Frame { images: vec![("primary".into(), image(64, 5))], state: None }];
    let out = run(&p, &[plain, with_history, other_history])?;
    assert_ne!(out[0], out[1], "a real earlier frame is attended");
    assert_ne!(out[1], out[2]);
    Ok(())
}

#[test]
fn steps_are_streamed_and_num_steps_changes_the_sampler() -> Result<()> {
    let p = policy()?;
    let prepared = p.prepare(&request("pick up the fork", 0))?;
    let mut events: Vec<Event> = Vec::new();
    let outs = Device::Cpu.with_context(|| p.forward(&[&prepared], &mut events))?;
    let Output::Actions(chunk) = &outs[0] else { anyhow::bail!("no actions") };
    assert_eq!(events.len(), chunk.steps);
    for (i, e) in events.iter().enumerate() {
        let Event::Step { item, index, action, .. } = e else { anyhow::bail!("unexpected event") };
        assert_eq!((*item, *index, action.as_slice()), (0, i, chunk.step(i)));
    }
    let mut ten = request("pick up the fork", 0);
    ten.sampling.num_steps = Some(10);
    let key20 = prepared.batch_key().clone();
    let p10 = p.prepare(&ten)?;
    assert_ne!(p10.batch_key(), &key20, "step counts do not share a batch");
    Ok(())
}

#[test]
fn bad_requests_name_their_field() -> Result<()> {
    let p = policy()?;
    let mut r = request("pick up the fork", 0);
    r.observation.images[0].1 = image(32, 0);
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "observation.images[\"primary\"]");

    let mut r = request("pick up the fork", 0);
    r.observation.history = vec![Frame { images: vec![("goal_primary".into(), image(64, 0))], state: None }];
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "observation.history[0].images[\"goal_primary\"]");

    let mut r = request("pick up the fork", 0);
    r.observation.history = vec![Frame::default(), Frame::default()];
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "observation.history");

    let mut r = request("", 0);
    r.observation.instruction = Instruction::None;
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "observation.instruction");
    r.observation.images.push(("goal_primary".into(), image(64, 3)));
    assert!(p.prepare(&r).is_ok(), "a goal image alone is a task");

    let mut r = request("pick up the fork", 0);
    r.sampling.num_steps = Some(10);
    r.sampling.noise = Some(Noise { shape: vec![21, 4, 7], values: vec![0.0; 21 * 28] });
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "sampling.noise.shape");
    r.sampling.noise = Some(Noise { shape: vec![11, 4, 7], values: vec![0.0; 11 * 28] });
    assert!(p.prepare(&r).is_ok(), "noise follows the requested step count");

    let mut r = request("pick up the fork", 0);
    r.unnorm_key = None;
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "unnorm_key", "three datasets and no default");
    r.unnorm_key = Some("kuka".into());
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "unnorm_key");

    let mut r = request("pick up the fork", 0);
    r.observation.instruction = Instruction::Tokens { ids: vec![1000], mask: vec![true] };
    assert_eq!(field_of(p.prepare(&r).unwrap_err()), "observation.instruction");
    Ok(())
}
