#!/usr/bin/env python3
"""Real-time chunking parity fixtures, produced by lerobot 0.6.1's own guided sampler.

For the tiny π0 and π0.5 checkpoints of fixtures/pi0/ and the inputs of their `*_batch2` cases,
this runs `predict_action_chunk(batch, noise=…)` once without guidance (the "previous chunk"),
then `predict_action_chunk(batch, noise=…, inference_delay=d, prev_chunk_left_over=Y)` for a grid
of delays, prefix lengths (some shorter than the delay), guided horizons (lerobot's
`execution_horizon`) and prefix schedules. Y is a slice of the previous chunk in model space
(normalised, the 7 real action dims), as lerobot's rollout engine passes it.

Writes fixtures/rtc/{pi0,pi05}.safetensors: `noise` [2, 50, 32], `previous` [2, 50, 7] (model
space, sampled from `previous_noise`), `plain_normalized` (no guidance) and per case `<case>.actions_normalized` / `<case>.action` [2, 50, 7] plus the case grid
in fixtures/rtc/cases.json (offset into the previous chunk, prefix rows, delay, horizon,
schedule, max guidance weight).

Usage: python make_fixtures.py [OUT_DIR]   (run through run.sh, which provides the virtualenv)
"""
import json
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", "..", ".."))
sys.path.insert(0, os.path.join(HERE, "..", "pi0"))
import make_fixtures as pi0fx  # noqa: E402  (the tiny-network factories are patched on import)

from lerobot.configs import RTCAttentionSchedule  # noqa: E402
from lerobot.policies.rtc.configuration_rtc import RTCConfig  # noqa: E402
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action  # noqa: E402
from lerobot.processor.pipeline import PolicyProcessorPipeline  # noqa: E402
from safetensors import safe_open  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402
from transformers import PreTrainedTokenizerFast  # noqa: E402

MAX_GUIDANCE_WEIGHT = 10.0
PREVIOUS_SEED = 11

# (name, offset into the previous chunk, prefix rows, delay, guided horizon, schedule)
CASES = [
    ("d3_l10_e10_linear", 7, 10, 3, 10, "LINEAR"),
    ("d3_l10_e10_exp", 7, 10, 3, 10, "EXP"),
    ("d0_l20_e12_linear", 4, 20, 0, 12, "LINEAR"),
    ("d6_l30_e25_exp", 10, 30, 6, 25, "EXP"),
    ("d5_l3_e10_linear", 20, 3, 5, 10, "LINEAR"),  # prefix shorter than the delay
    ("d8_l5_e20_exp", 45, 5, 8, 20, "EXP"),  # prefix shorter than the delay, the chunk's tail
    ("d4_l43_e50_linear", 7, 43, 4, 50, "LINEAR"),  # horizon beyond the prefix: clamped to it
    ("d2_l10_e6_zeros", 7, 10, 2, 6, "ZEROS"),
    ("d2_l10_e6_ones", 7, 10, 2, 6, "ONES"),
]

MODELS = [("pi0", "pi0_tiny", "pi0_batch2"), ("pi05", "pi05_tiny", "pi05_batch2")]


def processors(model_dir):
    real = pi0fx.tokenizer_processor.AutoTokenizer
    pi0fx.tokenizer_processor.AutoTokenizer = pi0fx._FixedTokenizer
    pi0fx._FixedTokenizer.tokenizer = PreTrainedTokenizerFast(
        tokenizer_file=os.path.join(model_dir, "tokenizer.json"),
        bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>",
    )
    try:
        pre = PolicyProcessorPipeline.from_pretrained(model_dir, config_filename="policy_preprocessor.json")
        post = PolicyProcessorPipeline.from_pretrained(
            model_dir, config_filename="policy_postprocessor.json",
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
        )
    finally:
        pi0fx.tokenizer_processor.AutoTokenizer = real
    return pre, post


def model_batch(pre, case_path):
    """The case's stored inputs through lerobot's preprocessor, as the pi0 fixtures ran them."""
    ins = load_file(case_path)
    with safe_open(case_path, "pt") as f:
        tasks = json.loads(f.metadata()["task"])
    raw = {k: pi0fx.as_lerobot_image(v) for k, v in ins.items() if k.startswith("observation.images.")}
    raw["observation.state"] = ins["observation.state"]
    raw["task"] = tasks
    return pre(raw), ins["noise"]


def set_rtc(policy, schedule, horizon):
    policy.config.rtc_config = RTCConfig(
        prefix_attention_schedule=RTCAttentionSchedule[schedule],
        max_guidance_weight=MAX_GUIDANCE_WEIGHT,
        execution_horizon=horizon,
    )
    policy.init_rtc_processor()


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    pi0_root = os.path.join(ROOT, "fixtures", "pi0")
    tok = pi0fx.build_tokenizer()
    pi0fx.SIZES["vocab"] = tok.get_vocab_size()
    for kind, model, case in MODELS:
        model_dir = os.path.join(pi0_root, model)
        policy = pi0fx.load_policy(kind, pi0fx.MAIN, model_dir)
        pre, post = processors(model_dir)
        batch, noise = model_batch(pre, os.path.join(pi0_root, "cases", f"{case}.in.safetensors"))
        # The previous chunk comes from other noise, so that it disagrees with the plain new one.
        g = torch.Generator().manual_seed(PREVIOUS_SEED)
        previous_noise = torch.randn(noise.shape, generator=g)
        out = {"noise": noise.contiguous(), "previous_noise": previous_noise.contiguous()}
        with torch.no_grad():
            previous = policy.predict_action_chunk(batch, noise=previous_noise)
            out["plain_normalized"] = policy.predict_action_chunk(batch, noise=noise).contiguous()
        out["previous"] = previous.contiguous()
        for name, offset, rows, delay, horizon, schedule in CASES:
            set_rtc(policy, schedule, horizon)
            prefix = previous[:, offset:offset + rows].contiguous()
            assert prefix.shape[1] == rows
            with torch.no_grad():
                norm = policy.predict_action_chunk(
                    batch, noise=noise, inference_delay=delay, prev_chunk_left_over=prefix
                )
                action = post(norm)
            out[f"{name}.actions_normalized"] = norm.contiguous()
            out[f"{name}.action"] = action.contiguous()
            frozen = min(delay, horizon, rows)
            err = (norm[:, :frozen] - prefix[:, :frozen]).abs().max().item() if frozen else 0.0
            print(f"{kind} {name}: frozen-prefix max err {err:.2e}")
        policy.config.rtc_config = None
        policy.init_rtc_processor()
        save_file(out, os.path.join(out_dir, f"{kind}.safetensors"), metadata={"format": "pt"})
    grid = {
        "max_guidance_weight": MAX_GUIDANCE_WEIGHT,
        "models": {kind: {"model": model, "inputs": f"{case}.in.safetensors"} for kind, model, case in MODELS},
        "cases": [
            {"name": n, "offset": o, "rows": r, "delay": d, "horizon": e, "schedule": s}
            for n, o, r, d, e, s in CASES
        ],
    }
    with open(os.path.join(out_dir, "cases.json"), "w") as f:
        json.dump(grid, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "fixtures", "rtc"))
