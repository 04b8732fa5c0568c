//! The offline runner contract (`a4a-server predict`) for OpenVLA and OFT: LeRobot-named inputs
//! (`observation.images.<camera>` as uint8 HWC or float CHW, `observation.state`, metadata
//! `task`), `--unnorm-key`, and the outputs `action` `[B, chunk, 7]` and `action_tokens`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use a4a_models::LoadOptions;
use a4a_models::batch_io::{self, BatchOptions};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/openvla")
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("a4a-openvla-io-{}-{name}", std::process::id()))
}

struct Input {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn write_inputs(path: &Path, inputs: &[Input], tasks: &[&str]) -> Result<()> {
    let views: Vec<(String, TensorView<'_>)> = inputs
        .iter()
        .map(|i| Ok((i.name.clone(), TensorView::new(i.dtype, i.shape.clone(), &i.data)?)))
        .collect::<Result<_>>()?;
    let meta = HashMap::from([("task".to_string(), serde_json::to_string(tasks)?)]);
    safetensors::serialize_to_file(views, Some(meta), path)?;
    Ok(())
}

fn cases() -> Result<(Value, HashMap<String, Tensor>)> {
    let dir = fixtures().join("cases");
    let json = serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json"))?)?;
    Ok((json, candle_core::safetensors::load(dir.join("cases.safetensors"), &Device::Cpu)?))
}

/// Images stacked as uint8 `[B, H, W, 3]` or float `[B, 3, H, W]` in [0, 1].
fn images(tensors: &HashMap<String, Tensor>, names: &[&str], float: bool) -> Result<(Dtype, Vec<usize>, Vec<u8>)> {
    let imgs = names.iter().map(|n| tensors.get(*n).context("image").cloned()).collect::<Result<Vec<_>>>()?;
    let t = Tensor::stack(&imgs, 0)?;
    if float {
        let t = (t.to_dtype(DType::F32)? / 255.0)?.permute((0, 3, 1, 2))?.contiguous()?;
        let bytes = t.flatten_all()?.to_vec1::<f32>()?.iter().flat_map(|v| v.to_le_bytes()).collect();
        Ok((Dtype::F32, t.dims().to_vec(), bytes))
    } else {
        Ok((Dtype::U8, t.dims().to_vec(), t.flatten_all()?.to_vec1::<u8>()?))
    }
}

fn run(model: &str, inputs: &Path, unnorm_key: Option<&str>) -> Result<HashMap<String, Tensor>> {
    let opts = LoadOptions { unnorm_key: unnorm_key.map(str::to_string), ..Default::default() };
    let policy = a4a_models::load(&fixtures().join(model), &opts)?;
    let batch_opts = BatchOptions { unnorm_key: unnorm_key.map(str::to_string), ..Default::default() };
    let requests = batch_io::read_requests(inputs, policy.as_ref(), &batch_opts)?;
    let outputs = Device::Cpu.with_context(|| batch_io::run_requests(policy.as_ref(), &requests))?;
    let out = inputs.with_extension("out.safetensors");
    batch_io::write_outputs(&out, &outputs)?;
    let t = candle_core::safetensors::load(&out, &Device::Cpu)?;
    std::fs::remove_file(&out).ok();
    Ok(t)
}

#[test]
fn openvla_runner_writes_actions_and_tokens() -> Result<()> {
    let (json, tensors) = cases()?;
    let items = json["openvla"]["items"].as_array().context("items")?;
    let tasks: Vec<&str> = items[..2].iter().filter_map(|i| i["instruction"].as_str()).collect();
    let mut outs = Vec::new();
    for float in [false, true] {
        let (dtype, shape, data) = images(&tensors, &["img0", "img1"], float)?;
        let path = tmp(&format!("openvla-{float}.safetensors"));
        write_inputs(&path, &[Input { name: "observation.images.image".into(), dtype, shape, data }], &tasks)?;
        outs.push(run("openvla_tiny", &path, Some("bridge_tiny"))?);
        std::fs::remove_file(&path).ok();
    }
    let (a, b) = (&outs[0], &outs[1]);
    assert_eq!(a["action"].dims(), [2, 1, 7]);
    assert_eq!(a["action_tokens"].dims(), [2, 7]);
    assert_eq!(a["action_tokens"].dtype(), DType::I64);
    let tokens: Vec<Vec<i64>> = a["action_tokens"].to_vec2()?;
    for (i, item) in items[..2].iter().enumerate() {
        let want: Vec<i64> =
            item["action_tokens"].as_array().context("tokens")?.iter().filter_map(Value::as_i64).collect();
        assert_eq!(tokens[i], want, "item {i}");
    }
    // Item 0's reference used bridge_tiny, the key given for the whole batch.
    let got: Vec<f32> = a["action"].get(0)?.flatten_all()?.to_vec1()?;
    let want: Vec<f32> =
        items[0]["action"].as_array().context("action")?.iter().filter_map(Value::as_f64).map(|v| v as f32).collect();
    assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-4), "{got:?} vs {want:?}");
    // Float CHW pixels that are bytes / 255 give the same result as the bytes.
    assert_eq!(a["action_tokens"].to_vec2::<i64>()?, b["action_tokens"].to_vec2::<i64>()?);
    Ok(())
}

#[test]
fn oft_runner_writes_chunks() -> Result<()> {
    let (json, tensors) = cases()?;
    let items = json["oft"]["items"].as_array().context("items")?;
    let cams = |cam: &str| -> Vec<String> {
        items.iter().filter_map(|i| i["images"][cam].as_str().map(String::from)).collect()
    };
    let (primary, wrist) = (cams("image"), cams("wrist_image"));
    let mut inputs = Vec::new();
    for (cam, names) in [("image", &primary), ("wrist_image", &wrist)] {
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let (dtype, shape, data) = images(&tensors, &names, false)?;
        inputs.push(Input { name: format!("observation.images.{cam}"), dtype, shape, data });
    }
    let states: Vec<f32> = items
        .iter()
        .flat_map(|i| i["state"].as_array().into_iter().flatten().filter_map(Value::as_f64).map(|v| v as f32))
        .collect();
    inputs.push(Input {
        name: "observation.state".into(),
        dtype: Dtype::F32,
        shape: vec![items.len(), 8],
        data: states.iter().flat_map(|v| v.to_le_bytes()).collect(),
    });
    let tasks: Vec<&str> = items.iter().filter_map(|i| i["instruction"].as_str()).collect();
    let path = tmp("oft.safetensors");
    write_inputs(&path, &inputs, &tasks)?;
    let out = run("oft_tiny", &path, None)?;
    std::fs::remove_file(&path).ok();
    assert_eq!(out["action"].dims(), [items.len(), 8, 7]);
    assert!(!out.contains_key("action_tokens"));
    for (i, item) in items.iter().enumerate() {
        let got: Vec<f32> = out["action"].get(i)?.flatten_all()?.to_vec1()?;
        let want: Vec<f32> = item["action"]
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|r| r.as_array().into_iter().flatten().filter_map(Value::as_f64).map(|v| v as f32))
            .collect();
        let d = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0.0, f32::max);
        assert!(d < 1e-4, "item {i}: {d}");
    }
    Ok(())
}
