#!/usr/bin/env python3
"""Writes a real-size π0 or π0.5 LeRobot policy directory with random BF16 weights, in the
layout lerobot 0.6.1 publishes: every key and shape of `fixtures/pi0/keys_{pi0,pi05}.tsv` in one
`model.safetensors`, except `...language_model.embed_tokens.weight`, which published checkpoints
leave out (the tied `paligemma.lm_head.weight` carries the embedding; both lerobot and a4a fill
the embedding from it on load). The expert's `lm_head`, which no forward pass reads, is kept:
lerobot loads strictly and returns an unloaded model when a key is missing. Next to the weights:
the tiny fixture's config (it names the real variants, gemma_2b + gemma_300m), its processor
files and its tokenizer (ids valid in the 257152-row vocabulary).

The weights are for load and speed measurements only: scaled so that activations stay finite
(linear and convolution weights N(0, 1/fan_in), SigLIP LayerNorm weights 1, Gemma RMSNorm
weights 0 since Gemma scales by 1 + w, embeddings, biases and π0.5's adaRMS projections
N(0, 0.02²)), not a trained model. Tensors are drawn and written a slice at a time: memory stays
at a few hundred MB whatever the checkpoint size.

Usage: gen_real_size.py {pi0,pi05} OUT_DIR     (numpy only)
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
FIXTURES = os.path.normpath(os.path.join(HERE, "..", "..", "..", "fixtures", "pi0"))
EMBED = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
SLICE = 1 << 24  # elements drawn per step (64 MB of f32)
SEED = {"pi0": 11, "pi05": 12}


def read_keys(kind):
    rows = []
    with open(os.path.join(FIXTURES, f"keys_{kind}.tsv")) as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            key, shape = line.rstrip("\n").split("\t")
            if key != EMBED:
                rows.append((key, json.loads(shape)))
    return sorted(rows)


def init_of(key, shape):
    """(mean, std) of a tensor's values."""
    module, name = key.rsplit(".", 1)
    if "vision_tower" in key and ("layer_norm" in module or "post_layernorm" in module):
        return (1.0, 0.0) if name == "weight" else (0.0, 0.0)
    if module.endswith("layernorm") or module.endswith(".norm"):  # Gemma RMSNorm: x * (1 + w)
        return 0.0, 0.0
    if "lm_head" in key or "embedding" in module or ".dense" in module or name == "bias":
        return 0.0, 0.02
    return 0.0, 1.0 / math.sqrt(math.prod(shape[1:]))


def to_bf16_bits(x):
    """float32 -> bf16 bit patterns, round to nearest even."""
    bits = x.view(np.uint32)
    return ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype(np.uint16)


def write_weights(path, rows, rng):
    header, offset = {}, 0
    for key, shape in rows:
        n = math.prod(shape) * 2
        header[key] = {"dtype": "BF16", "shape": shape, "data_offsets": [offset, offset + n]}
        offset += n
    header["__metadata__"] = {"format": "pt"}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # data 8-byte aligned, as safetensors writes it
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for key, shape in rows:
            mean, std = init_of(key, shape)
            left = math.prod(shape)
            while left:
                m = min(left, SLICE)
                if std == 0.0:
                    x = np.full(m, mean, dtype=np.float32)
                else:
                    x = rng.standard_normal(m, dtype=np.float32) * np.float32(std) + np.float32(mean)
                f.write(to_bf16_bits(x).tobytes())
                left -= m
    return offset


def main():
    if len(sys.argv) != 3 or sys.argv[1] not in SEED:
        sys.exit(__doc__)
    kind, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    tiny = os.path.join(FIXTURES, f"{kind}_tiny")
    for name in sorted(os.listdir(tiny)):
        if name != "model.safetensors":
            shutil.copyfile(os.path.join(tiny, name), os.path.join(out, name))
    rows = read_keys(kind)
    t0 = time.time()
    tmp = os.path.join(out, "model.safetensors.partial")
    total = write_weights(tmp, rows, np.random.default_rng(SEED[kind]))
    os.replace(tmp, os.path.join(out, "model.safetensors"))
    params = total // 2
    print(f"wrote {out}: {len(rows)} tensors, {params / 1e9:.3f} B parameters, "
          f"{total / 1e9:.2f} GB of BF16 weights in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
