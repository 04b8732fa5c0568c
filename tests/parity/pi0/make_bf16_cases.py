#!/usr/bin/env python3
"""The π0 / π0.5 parity cases of make_fixtures.py run again with lerobot 0.6.1 in bfloat16.

Reads the committed checkpoints and case inputs under OUT (normally fixtures/pi0/) and writes,
for every case of cases/cases.json, only

  cases/<name>.bf16.expected.safetensors   action, action_normalized (F32) from the same
                                           preprocessor -> predict_action_chunk(noise) ->
                                           postprocessor run, the policy loaded with
                                           `dtype="bfloat16"` (lerobot's mixed layout, spec §1.7)

Nothing else is touched: the F32 fixtures stay byte-for-byte as make_fixtures.py wrote them.
"""
import json
import os
import sys

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import make_fixtures as mf
from lerobot.configs.policies import PreTrainedConfig
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.processor.pipeline import PolicyProcessorPipeline
from transformers import PreTrainedTokenizerFast

SIZES = {"pi0_tiny": mf.MAIN, "pi05_tiny": mf.MAIN, "pi05_openpi_layout": mf.SMALL}


def load_bf16(kind, sizes, model_dir):
    mf.SIZES["cfg"] = sizes
    _, Policy, _ = mf.kind_classes(kind)
    cfg = PreTrainedConfig.from_pretrained(model_dir)
    cfg.dtype = "bfloat16"
    policy = Policy.from_pretrained(model_dir, config=cfg).eval()
    # lerobot returns an unloaded model when it cannot read the weights: make sure it did.
    stored = load_file(os.path.join(model_dir, "model.safetensors"))
    params = dict(policy.named_parameters())
    for key, value in stored.items():
        name = key if key.startswith("model.") else f"model.{key}"
        if name in params:
            p = params[name]
            assert torch.equal(p.detach(), value.to(p.dtype)), f"{name} was not loaded"
    dtypes = {str(p.dtype) for p in params.values()}
    assert dtypes == {"torch.bfloat16", "torch.float32"}, dtypes
    return policy


def processors(model_dir):
    real = mf.tokenizer_processor.AutoTokenizer
    mf.tokenizer_processor.AutoTokenizer = mf._FixedTokenizer
    mf._FixedTokenizer.tokenizer = PreTrainedTokenizerFast(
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
        mf.tokenizer_processor.AutoTokenizer = real
    return pre, post


def run_case(out_root, name, model):
    model_dir = os.path.join(out_root, model)
    kind = json.load(open(os.path.join(model_dir, "config.json")))["type"]
    policy = load_bf16(kind, SIZES[model], model_dir)
    pre, post = processors(model_dir)
    path = os.path.join(out_root, "cases", f"{name}.in.safetensors")
    ins = load_file(path)
    with safe_open(path, "pt") as f:
        meta = f.metadata() or {}
    raw = {k: mf.as_lerobot_image(v) for k, v in ins.items() if k.startswith("observation.images.")}
    raw["observation.state"] = ins["observation.state"]
    if "task" in meta:
        raw["task"] = json.loads(meta["task"])
        batch = pre(raw)
    else:
        batch = dict(raw)
        batch["observation.language.tokens"] = ins["observation.language.tokens"]
        batch["observation.language.attention_mask"] = ins["observation.language.attention_mask"].bool()
    with torch.no_grad():
        actions_norm = policy.predict_action_chunk(batch, noise=ins["noise"])
        actions = post(actions_norm)
    exp = {"action": actions.float().contiguous(), "action_normalized": actions_norm.float().contiguous()}
    save_file(exp, os.path.join(out_root, "cases", f"{name}.bf16.expected.safetensors"), metadata={"format": "pt"})
    f32 = load_file(os.path.join(out_root, "cases", f"{name}.expected.safetensors"))["action"]
    print(f"{name}: bf16 vs f32 lerobot max |Δaction| {(actions.float() - f32).abs().max().item():.3e}")


def main(out_root):
    mf.SIZES["vocab"] = mf.build_tokenizer().get_vocab_size()
    cases = json.load(open(os.path.join(out_root, "cases", "cases.json")))
    for name, case in cases.items():
        run_case(out_root, name, case["model"])


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    main(sys.argv[1] if len(sys.argv) > 1 else "fixtures/pi0")
