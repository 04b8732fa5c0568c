#!/usr/bin/env python3
"""A tiny T5 encoder whose attention width (num_heads x d_kv) differs from d_model, and its outputs.

Octo's text encoder is t5-base, where 12 x 64 = 768 = d_model; other T5 sizes (t5-3b: 32 x 128 =
4096 against d_model 1024) do not have that equality, and the weights carry both dimensions. The
network is transformers' own `T5EncoderModel` (PyTorch; the same computation as the
`FlaxT5EncoderModule` Octo runs), saved in the Flax layout a4a reads for Octo: Dense kernels
`(in, out)`, embeddings as `embedding`, the keys under `shared.` / `encoder.`. The expected last
hidden state is for a batch of two sequences, the second right-padded and masked.

Runs in the OpenVLA reference environment (torch + transformers, tests/parity/openvla/requirements.txt):

    ~/.cache/a4a/openvla-ref/bin/python tests/parity/octo/make_t5_fixture.py fixtures/octo/t5_wide_heads.safetensors
"""
import sys

import torch
from safetensors.torch import save_file
from transformers import T5Config, T5EncoderModel

torch.set_num_threads(1)  # one reduction order, so that re-runs reproduce the fixture exactly

OUT = sys.argv[1] if len(sys.argv) > 1 else "fixtures/octo/t5_wide_heads.safetensors"

cfg = T5Config(
    vocab_size=48,
    d_model=16,
    d_kv=6,  # 3 heads x 6 = 18 != 16
    num_heads=3,
    d_ff=24,
    num_layers=2,
    relative_attention_num_buckets=8,
    relative_attention_max_distance=128,  # the value a4a assumes (not in the weights)
    feed_forward_proj="relu",  # T5 v1.0, as t5-base
    dropout_rate=0.0,
)
torch.manual_seed(5)
model = T5EncoderModel(cfg).eval()
gen = torch.Generator().manual_seed(6)
with torch.no_grad():
    for name, p in model.named_parameters():
        if "layer_norm" in name:
            p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
        else:
            p.copy_(0.3 * torch.randn(p.shape, generator=gen))

ids = torch.tensor([[5, 17, 3, 44, 9, 1, 30, 2], [8, 8, 21, 2, 0, 0, 0, 0]])
mask = torch.tensor([[1] * 8, [1, 1, 1, 1, 0, 0, 0, 0]])
with torch.no_grad():
    hidden = model(input_ids=ids, attention_mask=mask).last_hidden_state

tensors = {}
for key, value in model.state_dict().items():
    if key == "encoder.embed_tokens.weight":
        continue  # tied to shared.weight
    if key == "shared.weight" or key.endswith("relative_attention_bias.weight"):
        key = key[: -len("weight")] + "embedding"
    elif "layer_norm" not in key:
        key, value = key[: -len("weight")] + "kernel", value.t()
    tensors[key] = value.contiguous()
tensors["case.input_ids"] = ids.to(torch.int64)
tensors["case.attention_mask"] = mask.to(torch.uint8)
tensors["case.last_hidden_state"] = hidden.contiguous()
save_file(tensors, OUT, metadata={"d_model": str(cfg.d_model), "num_heads": str(cfg.num_heads), "d_kv": str(cfg.d_kv)})
print(f"wrote {OUT}: {len(tensors)} tensors")
