//! Stage-one (affordance) OpenVLA and OpenVLA-OFT against the fixtures of
//! `tests/parity/affordance/run.sh` (the OpenVLA reference's timm / transformers networks with the
//! point interfaces of docs/model-formats.md): identical prompt and residual token ids, tracks
//! within 1e-4, batches equal to singles, shorter horizons equal to prefixes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::{
    Event, Family, Image, Instruction, LoadOptions, Observation, Output, PointQuery, PointTracks, Policy, Prepared,
    Request, Stage,
};
use anyhow::{Context, Result, bail, ensure};
use candle_core::{Device, Tensor};
use serde_json::Value;

/// Tracks must match the reference this closely (float32 on both sides).
const TOL: f32 = 1e-4;
const N: usize = 4;
const C: usize = 2;
const H: usize = 3;

fn dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/affordance").join(name)
}

struct Fixture {
    cases: Value,
    tensors: HashMap<String, Tensor>,
}

fn fixture(name: &str) -> Result<Fixture> {
    let d = dir("cases");
    let cases = serde_json::from_str(&std::fs::read_to_string(d.join(format!("{name}.json")))?)?;
    let tensors = candle_core::safetensors::load(d.join(format!("{name}.safetensors")), &Device::Cpu)?;
    Ok(Fixture { cases, tensors })
}

impl Fixture {
    fn t(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).with_context(|| format!("fixture has no {name}"))
    }

    fn image(&self, name: &str) -> Result<Image> {
        let t = self.t(name)?;
        let (h, w, _) = t.dims3()?;
        Ok(Image::rgb8(h, w, t.flatten_all()?.to_vec1::<u8>()?)?)
    }

    fn case(&self, i: usize) -> &Value {
        &self.cases["cases"][i]
    }

    fn query(&self, i: usize, horizon: usize) -> Result<PointQuery> {
        let xyz = self.t(&format!("case{i}.points"))?.flatten_all()?.to_vec1::<f32>()?;
        let valid = self.t(&format!("case{i}.valid"))?.to_vec1::<u8>()?.into_iter().map(|v| v != 0).collect();
        Ok(PointQuery { num_points: N, frames: C, xyz, valid, horizon })
    }

    fn tracks(&self, i: usize) -> Result<Vec<f32>> {
        Ok(self.t(&format!("case{i}.tracks"))?.flatten_all()?.to_vec1()?)
    }

    fn request(&self, i: usize, cameras: &[(&str, &str)], horizon: usize) -> Result<Request> {
        let case = self.case(i);
        let images = cameras.iter().map(|(cam, img)| Ok((cam.to_string(), self.image(img)?))).collect::<Result<_>>()?;
        Ok(Request {
            observation: Observation {
                images,
                instruction: Instruction::Text(case["instruction"].as_str().context("instruction")?.into()),
                ..Default::default()
            },
            points: Some(self.query(i, horizon)?),
            ..Default::default()
        })
    }
}

fn load(name: &str) -> Result<Box<dyn Policy>> {
    Ok(a4a_models::load(&dir(name), &LoadOptions::default())?)
}

fn run(policy: &dyn Policy, prepared: &[Prepared]) -> Result<(Vec<PointTracks>, Vec<Event>)> {
    let batch: Vec<&Prepared> = prepared.iter().collect();
    let mut events = Vec::new();
    let out = Device::Cpu.with_context(|| policy.forward(&batch, &mut events))?;
    let tracks = out
        .into_iter()
        .map(|o| match o {
            Output::Tracks(t) => Ok(t),
            other => bail!("expected tracks, got {other:?}"),
        })
        .collect::<Result<_>>()?;
    Ok((tracks, events))
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Token ids per item from the progress events, in decode order.
fn tokens_of(events: &[Event], items: usize) -> Vec<Vec<i64>> {
    let mut out = vec![Vec::new(); items];
    for e in events {
        if let Event::Token { item, token, .. } = e {
            out[*item].push(*token);
        }
    }
    out
}

fn openvla_cams(f: &Fixture, i: usize) -> Result<Vec<(&'static str, String)>> {
    Ok(vec![("image", f.case(i)["image"].as_str().context("image")?.to_string())])
}

#[test]
fn openvla_stage_one_matches_reference_tokens_and_tracks() -> Result<()> {
    let f = fixture("openvla_stage1")?;
    let policy = load("openvla_stage1")?;
    let spec = policy.spec();
    assert_eq!((spec.family, spec.stage), (Family::OpenVla, Stage::Affordance));
    let aff = spec.affordance.as_ref().context("no affordance spec")?;
    assert_eq!((aff.num_points, aff.context_frames, aff.horizon, aff.frame.as_str()), (N, C, H, "camera"));
    assert_eq!((spec.state_dim, spec.noise_shape.as_ref()), (None, None));

    let mut prepared = Vec::new();
    for i in 0..2 {
        let cams = openvla_cams(&f, i)?;
        let cams: Vec<(&str, &str)> = cams.iter().map(|(c, n)| (*c, n.as_str())).collect();
        let req = f.request(i, &cams, H)?;
        let p = policy.prepare(&req)?;
        let (tracks, events) = run(policy.as_ref(), std::slice::from_ref(&p))?;
        let want_tokens: Vec<i64> = f.t(&format!("case{i}.residual_tokens"))?.to_vec1()?;
        assert_eq!(tokens_of(&events, 1)[0], want_tokens, "case {i}: residual tokens");
        let t = &tracks[0];
        assert_eq!((t.num_points, t.horizon), (N, H));
        assert_eq!(t.valid, req.points.as_ref().context("points")?.valid, "case {i}: validity is the query's");
        let d = max_diff(&t.xyz, &f.tracks(i)?);
        assert!(d < TOL, "case {i}: tracks differ by {d}");
        // Progress events carry the step-major position and the residual in metres.
        for (j, e) in events.iter().filter(|e| matches!(e, Event::Token { .. })).enumerate() {
            if let Event::Token { step, dim, value, .. } = e {
                assert_eq!((*step, *dim), (j / (N * 3), j % (N * 3)));
                assert!(value.abs() < 0.1, "a residual of {value} m is outside the bounds");
            }
        }
        prepared.push(p);
    }
    assert!(f.case(0)["input_ids"] != f.case(1)["input_ids"], "prompts of different lengths");
    let (batched, events) = run(policy.as_ref(), &prepared)?;
    let tokens = tokens_of(&events, 2);
    for (i, t) in batched.iter().enumerate() {
        let want_tokens: Vec<i64> = f.t(&format!("case{i}.residual_tokens"))?.to_vec1()?;
        assert_eq!(tokens[i], want_tokens, "batched case {i}: tokens");
        let d = max_diff(&t.xyz, &f.tracks(i)?);
        assert!(d < TOL, "batched case {i}: tracks differ by {d}");
    }
    Ok(())
}

#[test]
fn openvla_shorter_horizon_decodes_a_prefix() -> Result<()> {
    let f = fixture("openvla_stage1")?;
    let policy = load("openvla_stage1")?;
    let cams = openvla_cams(&f, 0)?;
    let cams: Vec<(&str, &str)> = cams.iter().map(|(c, n)| (*c, n.as_str())).collect();
    let short = policy.prepare(&f.request(0, &cams, 1)?)?;
    let full = policy.prepare(&f.request(0, &cams, H)?)?;
    assert_ne!(short.batch_key(), full.batch_key(), "token counts differ, so do batch keys");
    let (tracks, events) = run(policy.as_ref(), std::slice::from_ref(&short))?;
    let want_tokens: Vec<i64> = f.t("case0.residual_tokens")?.to_vec1()?;
    assert_eq!(tokens_of(&events, 1)[0], want_tokens[..N * 3], "one step = the first N·3 tokens");
    let want = f.tracks(0)?;
    let first: Vec<f32> = (0..N).flat_map(|n| want[n * H * 3..n * H * 3 + 3].to_vec()).collect();
    assert_eq!(tracks[0].horizon, 1);
    assert!(max_diff(&tracks[0].xyz, &first) < TOL);
    Ok(())
}

#[test]
fn oft_stage_one_matches_reference_tracks() -> Result<()> {
    let f = fixture("oft_stage1")?;
    let policy = load("oft_stage1")?;
    let spec = policy.spec();
    assert_eq!((spec.family, spec.stage), (Family::OpenVlaOft, Stage::Affordance));
    let names: Vec<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["image", "wrist_image"], "the LIBERO platform, from the statistics");
    let mut prepared = Vec::new();
    for i in 0..2 {
        let imgs = &f.case(i)["images"];
        let cams = [
            ("image", imgs["image"].as_str().context("image")?),
            ("wrist_image", imgs["wrist_image"].as_str().context("wrist")?),
        ];
        let p = policy.prepare(&f.request(i, &cams, H)?)?;
        let (tracks, events) = run(policy.as_ref(), std::slice::from_ref(&p))?;
        assert!(events.is_empty(), "a regression head has no token progress");
        let d = max_diff(&tracks[0].xyz, &f.tracks(i)?);
        assert!(d < TOL, "case {i}: tracks differ by {d}");
        prepared.push(p);
    }
    let (batched, _) = run(policy.as_ref(), &prepared)?;
    for (i, t) in batched.iter().enumerate() {
        let d = max_diff(&t.xyz, &f.tracks(i)?);
        assert!(d < TOL, "batched case {i}: tracks differ by {d}");
    }
    // A shorter horizon is the same pass, truncated.
    let imgs = &f.case(0)["images"];
    let cams =
        [("image", imgs["image"].as_str().unwrap_or("")), ("wrist_image", imgs["wrist_image"].as_str().unwrap_or(""))];
    let (short, _) = run(policy.as_ref(), &[policy.prepare(&f.request(0, &cams, 2)?)?])?;
    let want = f.tracks(0)?;
    let two: Vec<f32> = (0..N).flat_map(|n| want[n * H * 3..n * H * 3 + 6].to_vec()).collect();
    assert!(max_diff(&short[0].xyz, &two) < TOL);
    Ok(())
}

#[test]
fn stage_one_requests_need_points() -> Result<()> {
    let f = fixture("openvla_stage1")?;
    let policy = load("openvla_stage1")?;
    let mut req = f.request(0, &[("image", "img0")], H)?;
    req.points = None;
    let err = policy.prepare(&req).err().context("a request without points must fail")?.to_string();
    assert!(err.starts_with("query:"), "{err}");
    let mut req = f.request(0, &[("image", "img0")], H + 1)?;
    let err = policy.prepare(&req).err().context("a horizon beyond the model's must fail")?.to_string();
    assert!(err.starts_with("horizon:"), "{err}");
    req.points = Some(f.query(0, H)?);
    if let Some(p) = req.points.as_mut() {
        p.num_points = N + 1;
    }
    let err = policy.prepare(&req).err().context("a wrong point count must fail")?.to_string();
    assert!(err.starts_with("query.num_points:"), "{err}");
    Ok(())
}

/// A copy of a fixture directory to break in a test.
fn scratch(name: &str, tag: &str) -> Result<PathBuf> {
    let out = std::env::temp_dir().join(format!("a4a-aff-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out)?;
    for e in std::fs::read_dir(dir(name))? {
        let e = e?;
        std::fs::copy(e.path(), out.join(e.file_name()))?;
    }
    Ok(out)
}

#[test]
fn broken_stage_one_directories_fail_naming_the_problem() -> Result<()> {
    let opts = LoadOptions::default();
    // OFT without its residual head.
    let d = scratch("oft_stage1", "nohead")?;
    std::fs::remove_file(d.join("residual_head--7_checkpoint.pt"))?;
    let err = a4a_models::load(&d, &opts).err().context("must fail")?.to_string();
    assert!(err.contains("point_projector--7_checkpoint.pt") && err.contains("no residual_head--* file"), "{err}");
    // tokens_per_step disagreeing with the head.
    let d = scratch("oft_stage1", "tokens")?;
    let mut config: Value = serde_json::from_str(&std::fs::read_to_string(d.join("config.json"))?)?;
    config["a4a"]["tokens_per_step"] = Value::from(2);
    std::fs::write(d.join("config.json"), config.to_string())?;
    let err = a4a_models::load(&d, &opts).err().context("must fail")?.to_string();
    assert!(err.contains("residual_head--7_checkpoint.pt") && err.contains("maps 3 tokens"), "{err}");
    // A stage-two head left in a stage-one directory.
    let d = scratch("oft_stage1", "mixed")?;
    std::fs::copy(d.join("residual_head--7_checkpoint.pt"), d.join("action_head--7_checkpoint.pt"))?;
    let err = a4a_models::load(&d, &opts).err().context("must fail")?.to_string();
    assert!(err.contains("action_head--7_checkpoint.pt") && err.contains("stage-two heads"), "{err}");
    // OpenVLA with mean/std residual statistics (tokens need bounds).
    let d = scratch("openvla_stage1", "stats")?;
    let mut config: Value = serde_json::from_str(&std::fs::read_to_string(d.join("config.json"))?)?;
    config["a4a"]["residual_stats"] =
        serde_json::json!({"normalization": "mean_std", "mean": [0, 0, 0], "std": [1, 1, 1]});
    std::fs::write(d.join("config.json"), config.to_string())?;
    let err = a4a_models::load(&d, &opts).err().context("must fail")?.to_string();
    assert!(err.contains("config.json") && err.contains("must be bounds"), "{err}");
    // A point count that disagrees with the projector.
    let d = scratch("openvla_stage1", "points")?;
    let mut config: Value = serde_json::from_str(&std::fs::read_to_string(d.join("config.json"))?)?;
    config["a4a"]["num_points"] = Value::from(N + 1);
    std::fs::write(d.join("config.json"), config.to_string())?;
    let err = a4a_models::load(&d, &opts).err().context("must fail")?.to_string();
    assert!(err.contains("model.safetensors") && err.contains("point projector takes 28 values"), "{err}");
    ensure!(a4a_models::load(&dir("openvla_stage1"), &opts).is_ok());
    for tag in ["nohead", "tokens", "mixed", "stats", "points"] {
        std::fs::remove_dir_all(std::env::temp_dir().join(format!("a4a-aff-{}-{tag}", std::process::id()))).ok();
    }
    Ok(())
}
