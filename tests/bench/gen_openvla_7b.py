#!/usr/bin/env python3
"""Writes a real-size OpenVLA-7B or OpenVLA-OFT-7B checkpoint with random BF16 weights, in the
published layout: every key and shape of `fixtures/openvla/openvla_7b_keys.tsv`, sharded as the
key list predicts (`model-0000N-of-0000M.safetensors` + `model.safetensors.index.json`), the
OpenVLA `config.json` with one dataset's statistics, a preprocessor config, a tokenizer (the tiny
fixture's: its ids are valid in the 32064-row vocabulary) and, for OFT, the two DDP state dicts
(`action_head--*_checkpoint.pt` in bf16, `proprio_projector--*_checkpoint.pt` in f32).

The weights are for load and speed measurements only: scaled so that activations stay finite
(linear layers N(0, 1/fan_in), norms 1, LayerScale 0.1, biases and tokens N(0, 0.02²)), not a
trained model. Tensors are generated and written a slice at a time, so memory stays at a few
hundred MB whatever the checkpoint size.

Usage: gen_openvla_7b.py {openvla,oft} OUT_DIR [--weights-from DIR]
  --weights-from DIR: copy the tensors of a checkpoint this script wrote (same key list) instead
  of drawing new ones, re-sharded for OUT_DIR's layout: I/O only, no random generation.
(torch and numpy: the reference venv of tests/parity/openvla/requirements.txt has both)
"""
import json
import math
import os
import shutil
import struct
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
KEYS = os.path.join(ROOT, "fixtures", "openvla", "openvla_7b_keys.tsv")
TOKENIZER = os.path.join(ROOT, "fixtures", "openvla", "openvla_tiny", "tokenizer.json")
SLICE = 1 << 24  # elements generated per step (64 MB of f32)
SEED = 7
HIDDEN, ACTION_DIM, PROPRIO_DIM, OFT_HEAD_STEP = 4096, 7, 8, 150000
DATASET = "libero_spatial_no_noops"


def read_keys():
    rows = []
    with open(KEYS) as f:
        for line in f:
            if line.startswith("#") or line.startswith("key\t"):
                continue
            key, shape, dtype, shard7, shard5, _unused = line.rstrip("\n").split("\t")
            assert dtype == "bf16", (key, dtype)
            rows.append((key, [int(d) for d in shape.split("x")], int(shard7), int(shard5)))
    return rows


def init_of(key, shape):
    """(mean, std) of a tensor's random values."""
    name = key.rsplit(".", 1)[-1]
    if key.endswith("scale_factor"):
        return 0.1, 0.0
    if name == "weight" and ("norm" in key or "layernorm" in key):
        return 1.0, 0.0
    if len(shape) >= 2 and name == "weight":
        return 0.0, 1.0 / math.sqrt(math.prod(shape[1:]))
    return 0.0, 0.02


def to_bf16_bits(x):
    """float32 -> bf16 bit patterns, round to nearest even."""
    bits = x.view(np.uint32)
    return ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype(np.uint16)


def source_index(src):
    """key -> (file, absolute byte offset, length) of a sharded safetensors checkpoint."""
    with open(os.path.join(src, "model.safetensors.index.json")) as f:
        files = sorted(set(json.load(f)["weight_map"].values()))
    where = {}
    for name in files:
        path = os.path.join(src, name)
        with open(path, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            header = json.loads(f.read(n))
        for key, info in header.items():
            if key != "__metadata__":
                a, b = info["data_offsets"]
                where[key] = (path, 8 + n + a, b - a)
    return where


def copy_tensor(out, where):
    path, start, left = where
    with open(path, "rb") as f:
        f.seek(start)
        while left:
            chunk = f.read(min(left, SLICE * 4))
            if not chunk:
                raise IOError(f"{path}: truncated")
            out.write(chunk)
            left -= len(chunk)


def write_shard(path, tensors, rng, source=None):
    header, offset = {}, 0
    for key, shape in tensors:
        n = math.prod(shape) * 2
        header[key] = {"dtype": "BF16", "shape": shape, "data_offsets": [offset, offset + n]}
        offset += n
    header["__metadata__"] = {"format": "pt"}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the data starts 8-byte aligned, as safetensors writes it
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for key, shape in tensors:
            if source is not None:
                copy_tensor(f, source[key])
                continue
            mean, std = init_of(key, shape)
            left = math.prod(shape)
            while left:
                m = min(left, SLICE)
                x = rng.standard_normal(m, dtype=np.float32) * np.float32(std) + np.float32(mean)
                f.write(to_bf16_bits(x).tobytes())
                left -= m
    return offset


def stats(rng, dim, mask=None):
    q01 = np.round(rng.uniform(-1.0, -0.1, dim), 4)
    q99 = np.round(rng.uniform(0.1, 1.0, dim), 4)
    st = {"q01": q01.tolist(), "q99": q99.tolist(), "min": (q01 - 0.2).tolist(), "max": (q99 + 0.2).tolist(),
          "mean": ((q01 + q99) / 2).tolist(), "std": [0.3] * dim}
    if mask is not None:
        st["mask"] = mask
    return st


def config(rng, oft):
    norm_stats = {DATASET: {"action": stats(rng, ACTION_DIM, [True] * 6 + [False]),
                            "proprio": stats(rng, PROPRIO_DIM), "num_transitions": 1, "num_trajectories": 1}}
    return {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [224, 224],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": norm_stats,
        "output_projector_states": False,
        "pad_to_multiple_of": 64,
        "pad_token_id": 32000,
        "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064},
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None],
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def preprocessor_config():
    return {
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, 224, 224], [3, 224, 224]],
        "interpolations": ["bicubic", "bicubic"],
        "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
        "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
        "use_fused_vision_backbone": True,
    }


def write_oft_heads(out, seed):
    """The two state dicts as finetune.py saves them (DDP `module.` prefix)."""
    import torch

    g = torch.Generator().manual_seed(seed)

    def rand(shape, std, dtype):
        return (torch.randn(shape, generator=g) * std).to(dtype)

    inp = HIDDEN * ACTION_DIM
    head = {"module.model.layer_norm1.weight": torch.ones(inp), "module.model.layer_norm1.bias": rand([inp], 0.02, torch.float32),
            "module.model.fc1.weight": rand([HIDDEN, inp], 1 / math.sqrt(inp), torch.float32),
            "module.model.fc1.bias": rand([HIDDEN], 0.02, torch.float32)}
    for b in range(2):
        p = f"module.model.mlp_resnet_blocks.{b}.ffn"
        head.update({f"{p}.0.weight": torch.ones(HIDDEN), f"{p}.0.bias": rand([HIDDEN], 0.02, torch.float32),
                     f"{p}.1.weight": rand([HIDDEN, HIDDEN], 1 / math.sqrt(HIDDEN), torch.float32),
                     f"{p}.1.bias": rand([HIDDEN], 0.02, torch.float32)})
    head.update({"module.model.layer_norm2.weight": torch.ones(HIDDEN),
                 "module.model.layer_norm2.bias": rand([HIDDEN], 0.02, torch.float32),
                 "module.model.fc2.weight": rand([ACTION_DIM, HIDDEN], 1 / math.sqrt(HIDDEN), torch.float32),
                 "module.model.fc2.bias": rand([ACTION_DIM], 0.02, torch.float32)})
    head = {k: v.to(torch.bfloat16).contiguous() for k, v in head.items()}
    proprio = {"module.fc1.weight": rand([HIDDEN, PROPRIO_DIM], 1 / math.sqrt(PROPRIO_DIM), torch.float32),
               "module.fc1.bias": rand([HIDDEN], 0.02, torch.float32),
               "module.fc2.weight": rand([HIDDEN, HIDDEN], 1 / math.sqrt(HIDDEN), torch.float32),
               "module.fc2.bias": rand([HIDDEN], 0.02, torch.float32)}
    torch.save(head, os.path.join(out, f"action_head--{OFT_HEAD_STEP}_checkpoint.pt"))
    torch.save(proprio, os.path.join(out, f"proprio_projector--{OFT_HEAD_STEP}_checkpoint.pt"))


def main():
    args = sys.argv[1:]
    source = None
    if len(args) == 4 and args[2] == "--weights-from":
        source = source_index(args[3])
        args = args[:2]
    if len(args) != 2 or args[0] not in ("openvla", "oft"):
        sys.exit(__doc__)
    oft, out = args[0] == "oft", args[1]
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(SEED)
    rows = read_keys()
    n_shards = max(r[3] if oft else r[2] for r in rows)
    names = [f"model-{i:05d}-of-{n_shards:05d}.safetensors" for i in range(1, n_shards + 1)]
    t0, total, weight_map = time.time(), 0, {}
    for i, name in enumerate(names, start=1):
        part = [(k, s) for k, s, s7, s5 in rows if (s5 if oft else s7) == i]
        total += write_shard(os.path.join(out, name), part, rng, source)
        weight_map.update({k: name for k, _ in part})
        print(f"{name}: {len(part)} tensors, {total / 1e9:.2f} GB so far, {time.time() - t0:.0f} s", flush=True)
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    with open(os.path.join(out, "model.safetensors.index.json"), "w") as f:
        json.dump(index, f, indent=2)
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(config(rng, oft), f, indent=2)
    with open(os.path.join(out, "preprocessor_config.json"), "w") as f:
        json.dump(preprocessor_config(), f, indent=2)
    shutil.copyfile(TOKENIZER, os.path.join(out, "tokenizer.json"))
    if oft:
        write_oft_heads(out, SEED + 1)
    print(f"wrote {out}: {len(rows)} tensors, {total / 1e9:.2f} GB of weights in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
