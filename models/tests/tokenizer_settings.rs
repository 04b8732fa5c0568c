//! A `tokenizer.json` carries the padding and truncation of the last call made before it was
//! saved (`save_pretrained` after a padded batch writes them into the file). The references
//! override both on every call — lerobot's processor with `padding="max_length", truncation=True,
//! max_length` and masked pads, OpenVLA's processor with neither — so a checkpoint directory
//! whose tokenizer was saved that way must give the same prompts, tokens and actions as one
//! with a clean file.

use std::path::{Path, PathBuf};

use a4a_models::policies::openvla;
use a4a_models::policies::pi0::Pi0Policy;
use a4a_models::{Image, Instruction, LoadOptions, Observation, Output, Policy, Request, Sampling};
use anyhow::{Context, Result};
use candle_core::Device;
use tokenizers::{PaddingDirection, PaddingParams, PaddingStrategy, TruncationDirection, TruncationParams};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
}

/// A copy of a fixture directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn copy_of(src: &Path, tag: &str) -> Result<Self> {
        let name = src.file_name().context("no name")?.to_string_lossy();
        let dir = std::env::temp_dir().join(format!("a4a-tokenizer-{name}-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        for entry in std::fs::read_dir(src)? {
            let entry = entry?;
            if entry.file_type()?.is_file() {
                std::fs::copy(entry.path(), dir.join(entry.file_name()))?;
            }
        }
        Ok(Scratch(dir))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// How the file looks after a call with these settings, then `save`.
struct Saved {
    tag: &'static str,
    padding: PaddingParams,
    truncation: TruncationParams,
}

/// Two ways a saved file differs from the reference's per-call settings: padded longer than the
/// model's prompt length (the pads would be attended), and truncated shorter from the left.
fn saved_settings(pad_id: u32, pad_token: &str, prompt_len: usize) -> Vec<Saved> {
    let padding = |len, direction| PaddingParams {
        strategy: PaddingStrategy::Fixed(len),
        direction,
        pad_id,
        pad_token: pad_token.to_string(),
        ..Default::default()
    };
    let truncation = |len, direction| TruncationParams { max_length: len, direction, stride: 0, ..Default::default() };
    let long = prompt_len + 16;
    vec![
        Saved {
            tag: "padded",
            padding: padding(long, PaddingDirection::Right),
            truncation: truncation(long, TruncationDirection::Right),
        },
        Saved {
            tag: "short",
            padding: padding(5, PaddingDirection::Left),
            truncation: truncation(5, TruncationDirection::Left),
        },
    ]
}

/// `dir` copied, its tokenizer.json re-saved with `saved`'s settings.
fn with_saved_tokenizer(dir: &Path, saved: &Saved) -> Result<Scratch> {
    let copy = Scratch::copy_of(dir, saved.tag)?;
    let path = copy.0.join("tokenizer.json");
    let mut tok = tokenizers::Tokenizer::from_file(&path).map_err(anyhow::Error::msg)?;
    tok.with_padding(Some(saved.padding.clone()));
    tok.with_truncation(Some(saved.truncation.clone())).map_err(anyhow::Error::msg)?;
    tok.save(&path, false).map_err(anyhow::Error::msg)?;
    // The file really carries them (what a loader that trusts it would apply).
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    assert!(!json["padding"].is_null() && !json["truncation"].is_null());
    Ok(copy)
}

fn image(h: usize, w: usize, seed: usize) -> Result<Image> {
    let data = (0..h * w * 3).map(|i| ((i * 37 + seed * 101) % 251) as u8).collect();
    Ok(Image::rgb8(h, w, data)?)
}

fn run(policy: &dyn Policy, req: &Request) -> Result<Output> {
    let p = policy.prepare(req)?;
    let mut events = Vec::new();
    let mut out = Device::Cpu.with_context(|| policy.forward(&[&p], &mut events))?;
    out.pop().context("no output")
}

fn actions(out: &Output) -> Result<(Vec<f32>, Option<Vec<i64>>)> {
    match out {
        Output::Actions(a) => Ok((a.values.clone(), a.tokens.clone())),
        other => anyhow::bail!("expected actions, got {other:?}"),
    }
}

const INSTRUCTIONS: [&str; 2] = ["pick up the red block and put it in the bin", "open the drawer"];

fn pi0_request(policy: &Pi0Policy, text: &str) -> Result<Request> {
    let spec = policy.spec();
    let images = spec
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| Ok((c.name.clone(), image(c.height, c.width, i)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(Request {
        observation: Observation {
            images,
            state: spec.state_dim.map(|d| (0..d).map(|i| 0.1 * i as f32 - 0.2).collect()),
            instruction: Instruction::Text(text.into()),
            ..Default::default()
        },
        sampling: Sampling { seed: Some(7), ..Default::default() },
        ..Default::default()
    })
}

/// Prompt ids and mask as the batch carries them, and the actions.
struct Pi0Run {
    tokens: Vec<Vec<u32>>,
    mask: Vec<Vec<bool>>,
    actions: Vec<f32>,
}

fn pi0_outputs(policy: &Pi0Policy, text: &str) -> Result<Pi0Run> {
    let req = pi0_request(policy, text)?;
    let p = policy.prepare(&req)?;
    let inputs = policy.batch_inputs(&[&p])?;
    let tokens = inputs.tokens.to_vec2::<u32>()?;
    let (values, _) = actions(&run(policy, &req)?)?;
    Ok(Pi0Run { tokens, mask: inputs.lang_mask.clone(), actions: values })
}

#[test]
fn pi0_and_pi05_ignore_the_saved_padding_and_truncation() -> Result<()> {
    for model in ["pi0_tiny", "pi05_tiny"] {
        let dir = fixtures().join("pi0").join(model);
        let clean = Pi0Policy::load(&dir, None, &Device::Cpu)?;
        let tok = tokenizers::Tokenizer::from_file(dir.join("tokenizer.json")).map_err(anyhow::Error::msg)?;
        let pad_id = tok.token_to_id("<pad>").context("no <pad>")?;
        let want: Vec<_> = INSTRUCTIONS.iter().map(|t| pi0_outputs(&clean, t)).collect::<Result<_>>()?;
        for saved in saved_settings(pad_id, "<pad>", clean.max_length()) {
            let copy = with_saved_tokenizer(&dir, &saved)?;
            let policy = Pi0Policy::load(&copy.0, None, &Device::Cpu)?;
            for (text, want) in INSTRUCTIONS.iter().zip(&want) {
                let got = pi0_outputs(&policy, text)?;
                assert_eq!(got.tokens, want.tokens, "{model}, {}: prompt ids of {text:?}", saved.tag);
                assert_eq!(got.mask, want.mask, "{model}, {}: prompt mask of {text:?}", saved.tag);
                assert_eq!(got.actions, want.actions, "{model}, {}: actions of {text:?}", saved.tag);
            }
        }
    }
    Ok(())
}

#[test]
fn openvla_ignores_the_saved_padding_and_truncation() -> Result<()> {
    let dir = fixtures().join("openvla/openvla_tiny");
    let clean = openvla::load(&dir, &LoadOptions::default(), false)?;
    let tok = tokenizers::Tokenizer::from_file(dir.join("tokenizer.json")).map_err(anyhow::Error::msg)?;
    let pad_id = tok.token_to_id("<PAD>").context("no <PAD>")?;
    let request = |text: &str| -> Result<Request> {
        Ok(Request {
            observation: Observation {
                images: vec![(openvla::PRIMARY_CAMERA.into(), image(224, 224, 3)?)],
                instruction: Instruction::Text(text.into()),
                ..Default::default()
            },
            unnorm_key: Some("bridge_tiny".into()),
            ..Default::default()
        })
    };
    let mut want = Vec::new();
    for text in INSTRUCTIONS {
        let req = request(text)?;
        want.push((clean.prompt_ids(&req.observation.instruction)?, actions(&run(&clean, &req)?)?));
    }
    let prompt_len = want.iter().map(|(ids, _)| ids.len()).max().unwrap_or(0);
    for saved in saved_settings(pad_id, "<PAD>", prompt_len) {
        let copy = with_saved_tokenizer(&dir, &saved)?;
        let policy = openvla::load(&copy.0, &LoadOptions::default(), false)?;
        for (text, (want_ids, want_actions)) in INSTRUCTIONS.iter().zip(&want) {
            let req = request(text)?;
            assert_eq!(&policy.prompt_ids(&req.observation.instruction)?, want_ids, "{}: ids of {text:?}", saved.tag);
            let got = actions(&run(&policy, &req)?)?;
            assert_eq!(&got, want_actions, "{}: action tokens and values of {text:?}", saved.tag);
        }
    }
    Ok(())
}
