#!/usr/bin/env python3
"""Stage-one (A4A affordance) π0 / π0.5 parity fixtures, built on the real lerobot 0.6.1 modules.

The stage-one network of docs/model-formats.md is lerobot's own with the robot interfaces
re-sized and renamed: `state_proj` becomes the point-state projector (N·(3C+1) inputs),
`action_in_proj` / `action_out_proj` become the residual projections (N·3 per step) and the chunk
becomes the horizon H, so lerobot's `PI0Pytorch` runs the stage-one forward unchanged (Euler loop
included). π0.5 has no state projector: `point_state_proj` is added and its token appended to
lerobot's prefix (the one override here). Saved keys are renamed to the stage-one names. Sizes,
the tokenizer and the processors come from the π0 fixture script (tests/parity/pi0).

Writes, per variant, under OUT (normally fixtures/affordance/):
  <v>_stage1/                      config.json (native + `a4a` block), model.safetensors (BF16),
                                   lerobot's processors, tokenizer.json
  cases/<v>_stage1.in.safetensors        runner inputs: images, points, noise, `task` metadata
  cases/<v>_stage1.expected.safetensors  point state, normalised residuals, tracks
  cases/<v>_stage1.stage2.{in,expected}.safetensors
                                   after `a4a-server transfer --seed 0` ($A4A_SERVER, default
                                   `cargo run -p a4a-server`): lerobot's pipeline and
                                   `predict_action_chunk` on the transferred directory, which is
                                   first loaded with `from_pretrained` and checked tensor by tensor
Usage: python make_pi0_fixtures.py OUT_DIR   (see run.sh for the pinned environment)
"""

import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests" / "parity" / "pi0"))
import make_fixtures as pf  # noqa: E402  the π0 reference: tiny-size patches, tokenizer, processors

import lerobot.processor.tokenizer_processor as tokenizer_processor  # noqa: E402
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action  # noqa: E402
from lerobot.processor.pipeline import PolicyProcessorPipeline  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402
from transformers import PreTrainedTokenizerFast  # noqa: E402

SIZES = pf.SMALL
N, C, H = 8, 2, 4
D_S = 3 * C + 1
BATCH = 2
IMAGE = 56  # cameras smaller than 224: resize-with-pad upsamples them
PROMPT_LEN = {"pi0": 48, "pi05": 200}
RENAME = {"state_proj.": "point_state_proj.", "action_in_proj.": "residual_in_proj.",
          "action_out_proj.": "residual_out_proj."}
POINT_STATS = {"mean": [0.02, -0.05, 0.7], "std": [0.25, 0.2, 0.3]}
RESIDUAL_STATS = {
    "pi0": {"normalization": "mean_std", "mean": [[0.001 * h, -0.002, 0.0005] for h in range(H)],
            "std": [[0.01 * (h + 1), 0.015 * (h + 1), 0.008 * (h + 1)] for h in range(H)]},
    "pi05": {"normalization": "bounds", "low": [-0.05, -0.04, -0.03], "high": [0.06, 0.03, 0.05]},
}
TASKS = ["pick up the red block and place it in the bowl", "  open_the drawer\n"]


class StageOnePi05(pf.m5.PI05Pytorch):
    """π0.5 with the point-state token appended to the prefix (docs/model-formats.md, π0.5)."""

    point_state: torch.Tensor  # set per call: [B, N·D_S]

    def embed_prefix(self, images, img_masks, tokens, masks):
        embs, pad, att = super().embed_prefix(images, img_masks, tokens, masks)
        point = self.point_state_proj(self.point_state)[:, None, :].to(embs.dtype)
        ones = torch.ones(pad.shape[0], 1, dtype=pad.dtype, device=pad.device)
        zeros = torch.zeros(att.shape[0], 1, dtype=att.dtype, device=att.device)
        return torch.cat([embs, point], 1), torch.cat([pad, ones], 1), torch.cat([att, zeros], 1)


def a4a_block(kind):
    return {"format_version": 1, "stage": "affordance", "num_points": N, "context_frames": C, "horizon": H,
            "frame": "camera", "point_stats": POINT_STATS, "residual_stats": RESIDUAL_STATS[kind]}


def stage_one_policy(kind, seed):
    """lerobot's policy with the interfaces sized for points; BF16-exact random weights."""
    pf.SIZES["cfg"] = SIZES
    Cfg, Policy, _ = pf.kind_classes(kind)
    inp, _ = pf.features()
    inp["observation.state"] = pf.PolicyFeature(type=pf.FeatureType.STATE, shape=(N * D_S,))
    out = {"action": pf.PolicyFeature(type=pf.FeatureType.ACTION, shape=(N * 3,))}
    torch.manual_seed(seed)
    cfg = Cfg(device="cpu", dtype="float32", input_features=inp, output_features=out, chunk_size=H, n_action_steps=H,
              max_state_dim=N * D_S, max_action_dim=N * 3)
    policy = Policy(cfg).eval()
    if kind == "pi05":
        policy.model.__class__ = StageOnePi05
        policy.model.point_state_proj = nn.Linear(N * D_S, SIZES["vlm"]["width"])
    pf.randomize(policy, seed, bf16_exact=True)
    return policy


def stage_one_state_dict(policy):
    out = {}
    for key, value in policy.state_dict().items():
        short = key.removeprefix("model.")
        for old, new in RENAME.items():
            if short.startswith(old):
                short = new + short[len(old):]
        out["model." + short] = value.contiguous()
    return out


def write_stage_one(kind, policy, out_dir, tok):
    """The native directory lerobot writes for the stage-two robot, with the stage-one weights."""
    pf.SIZES["cfg"] = SIZES
    Cfg, _, make_processors = pf.kind_classes(kind)
    inp, outf = pf.features()
    native = Cfg(device="cpu", dtype="float32", input_features=inp, output_features=outf)
    out_dir.mkdir(parents=True, exist_ok=True)
    native._save_pretrained(out_dir)
    config = json.loads((out_dir / "config.json").read_text())
    config["a4a"] = a4a_block(kind)
    (out_dir / "config.json").write_text(json.dumps(config, indent=4) + "\n")
    sd = stage_one_state_dict(policy)
    save_file({k: v.to(torch.bfloat16) for k, v in sorted(sd.items())}, str(out_dir / "model.safetensors"),
              metadata={"format": "pt"})
    pf._FixedTokenizer.tokenizer = pf.hf_tokenizer(tok)
    real, tokenizer_processor.AutoTokenizer = tokenizer_processor.AutoTokenizer, pf._FixedTokenizer
    try:
        pre, post = make_processors(native, dataset_stats=pf.dataset_stats())
    finally:
        tokenizer_processor.AutoTokenizer = real
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    tok.save(str(out_dir / "tokenizer.json"))
    return sd


def point_state(points, valid):
    mean, std = torch.tensor(POINT_STATS["mean"]), torch.tensor(POINT_STATS["std"])
    coords = ((points - mean) / std).reshape(points.shape[0], N, C * 3)
    s = torch.cat([coords, torch.ones(points.shape[0], N, 1)], -1) * valid[..., None].float()
    return s.reshape(points.shape[0], N * D_S)


def decode(points, valid, residuals, stats):
    """Normalised residuals [B, H, N·3] → tracks [B, N, H, 3]: constant velocity + residual."""
    x = residuals.reshape(-1, H, N, 3)
    if stats["normalization"] == "mean_std":
        r = x * torch.tensor(stats["std"]).reshape(-1, 1, 3) + torch.tensor(stats["mean"]).reshape(-1, 1, 3)
    else:
        low, high = torch.tensor(stats["low"]).reshape(-1, 1, 3), torch.tensor(stats["high"]).reshape(-1, 1, 3)
        r = (x + 1.0) * 0.5 * (high - low) + low
    p = points[:, :, -1, :]
    v = p - points[:, :, -2, :]
    h = torch.arange(1, H + 1, dtype=torch.float32).reshape(1, 1, H, 1)
    tracks = p[:, :, None, :] + h * v[:, :, None, :] + r.permute(0, 2, 1, 3)
    return torch.where(valid[:, :, None, None], tracks, p[:, :, None, :].expand_as(tracks))


def make_points(g):
    current = torch.stack([torch.rand(BATCH, N, generator=g) * 0.4 - 0.2, torch.rand(BATCH, N, generator=g) * 0.3 - 0.1,
                           torch.rand(BATCH, N, generator=g) * 0.4 + 0.5], -1)
    velocity = (torch.rand(BATCH, N, 3, generator=g) - 0.5) * 0.02
    points = torch.stack([current - (C - 1 - c) * velocity for c in range(C)], 2)  # [B, N, C, 3]
    valid = torch.ones(BATCH, N, dtype=torch.bool)
    valid[1, 2] = valid[1, 5] = False
    points[1, 5] = 3.0  # an invalid point's coordinates must not matter
    return points.contiguous(), valid


def prompt_tokens(kind, tok):
    """What the Rust side tokenises: π0 `task + "\\n"`, π0.5 `"Task: {clean};\\nAction: "`."""
    if kind == "pi0":
        texts = [t if t.endswith("\n") else t + "\n" for t in TASKS]
    else:
        texts = [f"Task: {t.strip().replace('_', ' ').replace(chr(10), ' ')};\nAction: " for t in TASKS]
    enc = pf.hf_tokenizer(tok)(texts, max_length=PROMPT_LEN[kind], truncation=True, padding="max_length",
                               padding_side="right", return_tensors="pt")
    return enc["input_ids"], enc["attention_mask"].bool()


def run_transfer(src, dst):
    cmd = os.environ.get("A4A_SERVER")
    base = shlex.split(cmd) if cmd else ["cargo", "run", "--quiet", "-p", "a4a-server", "--"]
    subprocess.run(base + ["transfer", "--from", str(src), "--to", str(dst), "--seed", "0"], check=True, cwd=ROOT)


def check_transferred(kind, stage2_dir, stage1_sd):
    """lerobot loads the transferred directory strictly, with exactly the file's tensors."""
    pf.SIZES["cfg"] = SIZES
    policy = pf.load_policy(kind, SIZES, str(stage2_dir))
    on_disk = load_file(str(Path(stage2_dir) / "model.safetensors"))
    live = policy.state_dict()
    assert sorted(live) == sorted(on_disk), set(live) ^ set(on_disk)
    for key, value in on_disk.items():
        assert torch.equal(live[key], value.float()), key
        if key in stage1_sd:
            assert torch.equal(value.float(), stage1_sd[key]), f"{key} changed in transfer"
    new = sorted(k for k in on_disk if k not in stage1_sd)
    expected = ["model.action_in_proj.bias", "model.action_in_proj.weight", "model.action_out_proj.bias",
                "model.action_out_proj.weight"] + (["model.state_proj.bias", "model.state_proj.weight"] if kind == "pi0" else [])
    assert new == expected, new
    assert "a4a" not in json.loads((Path(stage2_dir) / "config.json").read_text())
    return policy


def stage_two_case(kind, stage2_dir, policy, cams, g, cases, name):
    """lerobot's pipeline on the transferred directory: preprocessor → predict_action_chunk → postprocessor."""
    pf._FixedTokenizer.tokenizer = PreTrainedTokenizerFast(
        tokenizer_file=str(Path(stage2_dir) / "tokenizer.json"), bos_token="<bos>", eos_token="<eos>",
        pad_token="<pad>", unk_token="<unk>")
    real, tokenizer_processor.AutoTokenizer = tokenizer_processor.AutoTokenizer, pf._FixedTokenizer
    try:
        pre = PolicyProcessorPipeline.from_pretrained(str(stage2_dir), config_filename="policy_preprocessor.json")
        post = PolicyProcessorPipeline.from_pretrained(
            str(stage2_dir), config_filename="policy_postprocessor.json",
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
    finally:
        tokenizer_processor.AutoTokenizer = real
    stats = pf.dataset_stats()["observation.state"]
    state = stats["mean"] + stats["std"] * torch.randn(BATCH, pf.STATE_DIM, generator=g)
    noise = torch.randn(BATCH, policy.config.chunk_size, policy.config.max_action_dim, generator=g)
    raw = {k: pf.as_lerobot_image(v) for k, v in cams.items()}
    raw["observation.state"] = state
    raw["task"] = list(TASKS)
    with torch.no_grad():
        actions = post(policy.predict_action_chunk(pre(raw), noise=noise))
    ins = {**{k: v.contiguous() for k, v in cams.items()}, "observation.state": state, "noise": noise}
    save_file(ins, str(cases / f"{name}.stage2.in.safetensors"), metadata={"task": json.dumps(TASKS)})
    save_file({"action": actions.contiguous()}, str(cases / f"{name}.stage2.expected.safetensors"),
              metadata={"format": "pt"})


def make(kind, root, tok, seed):
    name = f"{kind}_stage1"
    policy = stage_one_policy(kind, seed)
    out = root / name
    stage1_sd = write_stage_one(kind, policy, out, tok)
    cases = root / "cases"
    cases.mkdir(parents=True, exist_ok=True)

    g = torch.Generator().manual_seed(seed + 10)
    cams = {pf.CAMERAS[0]: pf.rand_images(g, BATCH, IMAGE, IMAGE), pf.CAMERAS[1]: pf.rand_images(g, BATCH, IMAGE, 48)}
    points, valid = make_points(g)
    noise = torch.randn(BATCH, H, N * 3, generator=g)
    ps = point_state(points, valid)
    tokens, mask = prompt_tokens(kind, tok)
    batch = {k: pf.as_lerobot_image(v) for k, v in cams.items()}
    batch.update({"observation.state": ps, "observation.language.tokens": tokens,
                  "observation.language.attention_mask": mask})
    with torch.no_grad():
        if kind == "pi05":
            policy.model.point_state = ps
        residuals = policy.predict_action_chunk(batch, noise=noise)  # [B, H, N·3], normalised
    tracks = decode(points, valid, residuals, RESIDUAL_STATS[kind])
    ins = {**{k: v.contiguous() for k, v in cams.items()}, "observation.points": points,
           "observation.points_valid": valid.to(torch.uint8), "noise": noise}
    save_file(ins, str(cases / f"{name}.in.safetensors"), metadata={"task": json.dumps(TASKS)})
    save_file({"point_state": ps.contiguous(), "lang_tokens": tokens.contiguous(), "lang_mask": mask.to(torch.uint8),
               "residuals": residuals.contiguous(), "tracks": tracks.contiguous(),
               "tracks_valid": valid.to(torch.uint8)}, str(cases / f"{name}.expected.safetensors"),
              metadata={"format": "pt"})

    with tempfile.TemporaryDirectory() as tmp:
        stage2 = Path(tmp) / "stage2"
        run_transfer(out, stage2)
        native = check_transferred(kind, stage2, stage1_sd)
        stage_two_case(kind, stage2, native, cams, g, cases, name)
    print(name, "tracks", tuple(tracks.shape), "first", [round(x, 5) for x in tracks[0, 0, 0].tolist()])


def main(root):
    tok = pf.build_tokenizer()
    pf.SIZES["vocab"] = tok.get_vocab_size()
    for seed, kind in enumerate(("pi0", "pi05"), start=21):
        make(kind, Path(root), tok, seed)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else ROOT / "fixtures" / "affordance")
