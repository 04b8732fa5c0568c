#!/usr/bin/env python3
"""Stage-one (A4A affordance) OpenVLA and OpenVLA-OFT parity fixtures.

The networks are the OpenVLA reference's own (tests/parity/openvla/make_fixtures.py: timm ViTs,
transformers `LlamaForCausalLM`, the Prismatic key names, its tokenizer and pre-processing),
built smaller so the fixtures stay small, with the point interfaces of docs/model-formats.md:
  OpenVLA  `point_projector.{fc1,fc2}` (ProprioProjector-shaped) in model.safetensors; its token
           follows the patches; N·H·3 residual tokens decoded greedily (`generate`), step-major,
           with the 256-bin action tokenizer; residual_stats `bounds`.
  OFT      `point_projector--7_checkpoint.pt` in the proprio slot, H·T zeroed placeholders, the
           bidirectional pass, the shifted slice, `residual_head--7_checkpoint.pt` (the L1
           MLP-ResNet with T·L inputs and N·3 outputs) per step.
Both then run `a4a-server transfer` ($A4A_SERVER, default `cargo run -p a4a-server`), load the
result strictly into the reference networks and record stage-two outputs on it.

Writes OUT/openvla_stage1/, OUT/oft_stage1/ (checkpoints) and OUT/cases/<name>.{safetensors,json}.
Usage: python make_openvla_fixtures.py OUT_DIR   (see run.sh for the pinned environment)
"""

import json
import os
import shlex
import subprocess
import sys
import tempfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests" / "parity" / "openvla"))
import make_fixtures as ov  # noqa: E402  the OpenVLA reference's networks and pre-processing

# Smaller than the stage-two fixtures (head dims stay real: DINOv2 64, SigLIP 72, Llama 128).
DIMS = ov.Dims(dino=64, dino_depth=2, siglip=72, siglip_depth=2, hidden=128, layers=1, ffn=64)

N, C, H = 4, 2, 3
D_S = 3 * C + 1
T = 3  # OFT placeholder tokens per predicted step
STEP = 7
IMAGE = 48
POINT_STATS = {"mean": [0.0, -0.05, 0.6], "std": [0.2, 0.15, 0.25]}


def a4a_block(stats, tokens_per_step=None):
    block = {"format_version": 1, "stage": "affordance", "num_points": N, "context_frames": C, "horizon": H,
             "frame": "camera", "point_stats": POINT_STATS, "residual_stats": stats}
    if tokens_per_step is not None:
        block["tokens_per_step"] = tokens_per_step
    return block


OPENVLA_STATS = {"normalization": "bounds", "low": [-0.03, -0.02, -0.04], "high": [0.02, 0.03, 0.05]}
OFT_STATS = {"normalization": "mean_std", "mean": [[0.0, 0.001, -0.001]] * H,
             "std": [[0.01 * (h + 1), 0.012 * (h + 1), 0.009 * (h + 1)] for h in range(H)]}


class ResidualHead(torch.nn.Module):
    """OFT's L1RegressionActionHead with T·L inputs per step and N·3 outputs."""

    def __init__(self):
        super().__init__()
        self.model = ov.MLPResNet(2, T * DIMS.hidden, DIMS.hidden, N * 3)


def point_state(points, valid):
    mean, std = np.asarray(POINT_STATS["mean"], np.float32), np.asarray(POINT_STATS["std"], np.float32)
    s = np.concatenate([((points - mean) / std).reshape(N, C * 3), np.ones((N, 1), np.float32)], 1)
    return (s * valid[:, None]).reshape(-1).astype(np.float32)


def decode(points, valid, x, stats):
    """Normalised residuals [H, N·3] → tracks [N, H, 3] in float32."""
    x = torch.tensor(np.asarray(x, np.float32)).reshape(H, N, 3)
    if stats["normalization"] == "bounds":
        lo, hi = torch.tensor(stats["low"]).reshape(-1, 1, 3), torch.tensor(stats["high"]).reshape(-1, 1, 3)
        r = (x + 1.0) * 0.5 * (hi - lo) + lo
    else:
        r = x * torch.tensor(stats["std"]).reshape(-1, 1, 3) + torch.tensor(stats["mean"]).reshape(-1, 1, 3)
    p = torch.tensor(points)
    cur, vel = p[:, -1], p[:, -1] - p[:, -2]
    h = torch.arange(1, H + 1, dtype=torch.float32).reshape(1, H, 1)
    tracks = cur[:, None] + h * vel[:, None] + r.permute(1, 0, 2)
    return torch.where(torch.tensor(valid)[:, None, None], tracks, cur[:, None].expand_as(tracks)).numpy()


def make_points(rng, invalid=()):
    cur = np.stack([rng.uniform(-0.2, 0.2, N), rng.uniform(-0.15, 0.1, N), rng.uniform(0.4, 0.8, N)], 1)
    vel = rng.uniform(-0.01, 0.01, (N, 3))
    points = np.stack([cur - (C - 1 - c) * vel for c in range(C)], 1).astype(np.float32)  # [N, C, 3]
    valid = np.ones(N, bool)
    for i in invalid:
        valid[i] = False
        points[i] = 5.0  # an invalid point's coordinates must not matter
    return points, valid


def write_dir(path, model, extra_sd, norm_stats, tok, block, dataset_statistics=None):
    path.mkdir(parents=True, exist_ok=True)
    sd = model.state_dict()
    sd.update(extra_sd)
    save_file(sd, str(path / "model.safetensors"), metadata={"format": "pt"})
    config = ov.prismatic_config(norm_stats)
    config["a4a"] = block
    ov.write_json(str(path / "config.json"), config)
    ov.write_json(str(path / "preprocessor_config.json"), ov.preprocessor_config())
    if dataset_statistics is not None:
        ov.write_json(str(path / "dataset_statistics.json"), dataset_statistics)
    tok.save(str(path / "tokenizer.json"))
    return sd


def bf16_state_dict(module, prefix=""):
    return OrderedDict((prefix + k, v.detach().to(torch.bfloat16).contiguous().clone()) for k, v in module.state_dict().items())


def run_transfer(src, dst):
    cmd = os.environ.get("A4A_SERVER")
    base = shlex.split(cmd) if cmd else ["cargo", "run", "--quiet", "-p", "a4a-server", "--"]
    subprocess.run(base + ["transfer", "--from", str(src), "--to", str(dst)], check=True, cwd=ROOT)


def load_native(dst, stage1_sd):
    """The transferred weights, strictly, into fresh reference networks: the native key set exactly."""
    files = sorted(Path(dst).glob("model*.safetensors"))
    sd = {}
    for f in files:
        sd.update(load_file(str(f)))
    native = ov.Prismatic(seed=0, dims=DIMS)
    for prefix, module in [("vision_backbone.featurizer.", native.dino), ("vision_backbone.fused_featurizer.", native.sig),
                           ("projector.", native.projector), ("language_model.", native.llm)]:
        part = {k[len(prefix):]: v.float() for k, v in sd.items() if k.startswith(prefix)}
        module.load_state_dict(part, strict=True)
    rest = [k for k in sd if not k.startswith(("vision_backbone.", "projector.", "language_model."))]
    assert not rest, rest
    for k, v in sd.items():
        assert torch.equal(v, stage1_sd[k]), f"{k} changed in transfer"
    assert "a4a" not in json.loads((Path(dst) / "config.json").read_text())
    return native


def greedy(model, tok, image, instruction, n, prefix_extra=None, center_crop=False):
    """[BOS, patches, (extra token), prompt] then `n` greedy tokens, as `predict_action` does."""
    ids = ov.prompt_ids(tok, instruction)
    emb = model.llm.get_input_embeddings()
    with torch.no_grad():
        patches = model.patches(ov.pixel_values(image, center_crop=center_crop))
        if prefix_extra is not None:
            patches = torch.cat([patches, prefix_extra[:, None]], 1)
        e = emb(torch.tensor([ids]))
        seq = torch.cat([e[:, :1], patches, e[:, 1:]], 1)
        gen = model.llm.generate(inputs_embeds=seq, attention_mask=torch.ones(seq.shape[:2], dtype=torch.long),
                                 max_new_tokens=n, do_sample=False, pad_token_id=ov.PAD_ID, eos_token_id=None)[0].tolist()
    assert len(gen) == n
    return ids, gen


def openvla(out, tok, rng, images):
    gen = torch.Generator().manual_seed(41)
    model = ov.Prismatic(seed=31, dims=DIMS)
    projector = ov.ProprioProjector(DIMS.hidden, N * D_S).eval()
    ov.randomize(projector, gen)
    ov.round_bf16_(projector)
    norm_stats = {"bridge_tiny": {"action": ov.stats(rng, ov.ACTION_DIM, [True] * 6 + [False]),
                                  "proprio": ov.stats(rng, 7), "num_transitions": 5, "num_trajectories": 1}}
    d = out / "openvla_stage1"
    sd = write_dir(d, model, bf16_state_dict(projector, "point_projector."), norm_stats, tok, a4a_block(OPENVLA_STATS))
    items = [("img0", "Pick up the black bowl and place it on the plate", ()), ("img1", "close the microwave", (1,))]
    tensors, cases = {}, []
    for i, (img, instruction, invalid) in enumerate(items):
        points, valid = make_points(rng, invalid)
        ps = point_state(points, valid)
        with torch.no_grad():
            ptok = projector(torch.tensor(ps)[None])
        ids, tokens = greedy(model, tok, images[img], instruction, H * N * 3, prefix_extra=ptok)
        x = ov.decode_tokens(tokens)
        tensors.update({f"case{i}.points": torch.tensor(points), f"case{i}.valid": torch.tensor(valid.astype(np.uint8)),
                        f"case{i}.point_state": torch.tensor(ps), f"case{i}.residual_tokens": torch.tensor(tokens),
                        f"case{i}.tracks": torch.tensor(decode(points, valid, x, OPENVLA_STATS))})
        cases.append({"image": img, "instruction": instruction, "input_ids": ids})
    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / "stage2"
        run_transfer(d, dst)
        native = load_native(dst, sd)
        _, tokens = greedy(native, tok, images["img0"], items[0][1], ov.ACTION_DIM)
        x = ov.decode_tokens(tokens)
        stage2 = {"image": "img0", "instruction": items[0][1], "unnorm_key": "bridge_tiny", "action_tokens": tokens,
                  "action": ov.unnormalize(x, norm_stats["bridge_tiny"]["action"], eps=0.0).tolist()}
    return d, tensors, {"cases": cases, "stage2": stage2}


def oft(out, tok, rng, images):
    gen = torch.Generator().manual_seed(42)
    model = ov.Prismatic(seed=32, dims=DIMS)
    projector = ov.ProprioProjector(DIMS.hidden, N * D_S).eval()
    head = ResidualHead().eval()
    for m in (projector, head):
        ov.randomize(m, gen)
    ov.round_bf16_(head)
    mask = [True] * 6 + [False]
    stats = {"libero_tiny_no_noops": {"action": ov.stats(rng, ov.ACTION_DIM, mask), "proprio": ov.stats(rng, ov.PROPRIO_DIM),
                                      "num_transitions": 9, "num_trajectories": 2}}
    d = out / "oft_stage1"
    sd = write_dir(d, model, {}, stats, tok, a4a_block(OFT_STATS, T), dataset_statistics=stats)
    # As finetune.py saves components: DDP "module." prefix, bf16 head, f32 projector.
    torch.save(OrderedDict(("module." + k, v.float().contiguous().clone()) for k, v in projector.state_dict().items()),
               d / f"point_projector--{STEP}_checkpoint.pt")
    torch.save(OrderedDict(("module." + k, v.to(torch.bfloat16).contiguous().clone()) for k, v in head.state_dict().items()),
               d / f"residual_head--{STEP}_checkpoint.pt")
    emb = model.llm.get_input_embeddings()
    n_ph = H * T
    items = [(("img0", "img1"), "open the top drawer of the cabinet", ()), (("img2", "img0"), "stack the cups", (0, 3))]
    tensors, cases = {}, []
    for i, (cams, instruction, invalid) in enumerate(items):
        points, valid = make_points(rng, invalid)
        ps = point_state(points, valid)
        ids = ov.prompt_ids(tok, instruction)
        seq_ids = ids + [1] * n_ph + [2]  # placeholders (zeroed), then STOP
        with torch.no_grad():
            patches = torch.cat([model.patches(ov.pixel_values(images[c], center_crop=True)) for c in cams], 1)
            vision = torch.cat([patches, projector(torch.tensor(ps)[None])[:, None]], 1)
            e = emb(torch.tensor([seq_ids]))
            e[:, len(ids): len(ids) + n_ph] = 0.0
            seq = torch.cat([e[:, :1], vision, e[:, 1:]], 1)
            n = seq.shape[1]
            hidden = model.llm(inputs_embeds=seq, attention_mask=torch.ones(1, 1, n, n),
                               output_hidden_states=True).hidden_states[-1]
            start = vision.shape[1] + len(ids) - 1  # the shifted slice: from the last prompt token
            x = head.model(hidden[:, start: start + n_ph].reshape(1, H, T * DIMS.hidden)).reshape(H, N * 3).float().numpy()
        tensors.update({f"case{i}.points": torch.tensor(points), f"case{i}.valid": torch.tensor(valid.astype(np.uint8)),
                        f"case{i}.point_state": torch.tensor(ps), f"case{i}.residuals": torch.tensor(x),
                        f"case{i}.tracks": torch.tensor(decode(points, valid, x, OFT_STATS))})
        cases.append({"images": {"image": cams[0], "wrist_image": cams[1]}, "instruction": instruction, "input_ids": ids})
    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / "stage2"
        run_transfer(d, dst)
        left = sorted(p.name for p in dst.iterdir() if p.name.startswith(("point_projector--", "residual_head--")))
        assert not left, left
        native = load_native(dst, sd)
        # Without its heads the backbone is an OpenVLA (finetuning adds them); a LIBERO-only
        # checkpoint gets the centre crop.
        _, tokens = greedy(native, tok, images["img0"], items[0][1], ov.ACTION_DIM, center_crop=True)
        x = ov.decode_tokens(tokens)
        key = "libero_tiny_no_noops"
        stage2 = {"image": "img0", "instruction": items[0][1], "unnorm_key": key, "action_tokens": tokens,
                  "action": ov.unnormalize(x, stats[key]["action"], eps=0.0).tolist()}
    return d, tensors, {"cases": cases, "stage2": stage2}


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else ROOT / "fixtures" / "affordance")
    rng = np.random.default_rng(77)
    tok = ov.build_tokenizer()
    # Small images: the reference resizes them (PIL bicubic) or centre-crops them (TF) to 224.
    images = {name: rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8) for name in ("img0", "img1", "img2")}
    for make in (openvla, oft):
        d, tensors, cases = make(out, tok, rng, images)
        tensors.update({name: torch.from_numpy(img) for name, img in images.items()})
        (out / "cases").mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(out / "cases" / f"{d.name}.safetensors"))
        ov.write_json(str(out / "cases" / f"{d.name}.json"), cases)
        print(d.name, "stage-two tokens", cases["stage2"]["action_tokens"])


if __name__ == "__main__":
    main()
