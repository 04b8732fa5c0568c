#!/usr/bin/env python3
"""Benchmark-size π0 checkpoints for the affordance benchmark (written to bench-data/, never
committed): a stage-two π0 of ~50M parameters made with lerobot 0.6.1 (the π0 fixture script's
machinery at larger sizes), and stage-one twins that share every backbone tensor with it and
differ only in the interfaces of docs/model-formats.md (N points, C frames, horizon H).

Usage: make_pi0_bench.py OUT_DIR
"""

import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests" / "parity" / "pi0"))
import make_fixtures as pf  # noqa: E402

from safetensors.torch import load_file, save_file  # noqa: E402

MEDIUM = dict(
    vision=dict(hidden_size=288, intermediate_size=1152, num_hidden_layers=4, num_attention_heads=4),
    vlm=dict(width=512, depth=6, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=256),
    expert=dict(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=256),
)
N, C = 256, 2
HORIZONS = (16, 50)  # the A4A horizon, and the stage-two chunk length for a like-for-like suffix
NATIVE = ("state_proj.", "action_in_proj.", "action_out_proj.")


def twin(stage2, out, horizon):
    """Stage two's weights with the point interfaces instead of the robot ones."""
    g = torch.Generator().manual_seed(horizon)
    sd = {k: v for k, v in load_file(str(stage2 / "model.safetensors")).items()
          if not k.removeprefix("model.").startswith(NATIVE)}
    w_e = MEDIUM["expert"]["width"]
    for name, shape in [("point_state_proj", (w_e, N * (3 * C + 1))), ("residual_in_proj", (w_e, N * 3)),
                        ("residual_out_proj", (N * 3, w_e))]:
        sd[f"model.{name}.weight"] = torch.randn(shape, generator=g) * 0.02
        sd[f"model.{name}.bias"] = torch.zeros(shape[0])
    out.mkdir(parents=True, exist_ok=True)
    save_file(sd, str(out / "model.safetensors"), metadata={"format": "pt"})
    for f in stage2.iterdir():
        if f.name not in ("model.safetensors", "config.json"):
            (out / f.name).write_bytes(f.read_bytes())
    config = json.loads((stage2 / "config.json").read_text())
    config["a4a"] = {"format_version": 1, "stage": "affordance", "num_points": N, "context_frames": C,
                     "horizon": horizon, "frame": "camera",
                     "point_stats": {"mean": [0.0, 0.0, 0.7], "std": [0.2, 0.2, 0.3]},
                     "residual_stats": {"normalization": "mean_std", "mean": [0.0, 0.0, 0.0],
                                        "std": [0.01, 0.01, 0.01]}}
    (out / "config.json").write_text(json.dumps(config, indent=4) + "\n")


def main(root):
    root = Path(root)
    tok = pf.build_tokenizer()
    pf.SIZES["vocab"] = tok.get_vocab_size()
    stage2 = root / "pi0_medium"
    pf.make_policy("pi0", MEDIUM, str(stage2), 1, tok, bf16_exact=False)
    n = sum(v.numel() for v in load_file(str(stage2 / "model.safetensors")).values())
    for h in HORIZONS:
        twin(stage2, root / f"pi0_medium_stage1_h{h}", h)
    print(f"{stage2}: {n / 1e6:.1f}M parameters; stage-one twins for H = {HORIZONS}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else ROOT / "bench-data" / "affordance")
