#!/usr/bin/env python3
"""Tiny π0 / π0.5 checkpoints and parity cases made with the real lerobot 0.6.1 code (CPU, F32).

Writes, under OUT (normally fixtures/pi0/):
  pi0_tiny/, pi05_tiny/   complete LeRobot policy directories (save_pretrained of the real policy
                          and processors) plus a tiny tokenizer.json shaped like PaliGemma's;
                          weights are BF16-exact and stored as BF16 to stay small (config dtype
                          float32: lerobot computes in F32).
  pi05_openpi_layout/     the OpenPI/Hub key vintage: no `model.` prefix, no embed_tokens (filled
                          from the tied lm_head on load), F32 storage.
  cases/<name>.in.safetensors        runner inputs (LeRobot batch names, before the preprocessor)
  cases/<name>.expected.safetensors  lerobot's outputs and intermediates
  cases/resize.safetensors           resize_with_pad_torch on small images
  cases/cases.json                   what each case is
  keys_pi0.tsv, keys_pi05.tsv        every key and shape of the real-size networks

lerobot only knows the real sizes, so the size tables are patched before any model is built.
Head sizes stay real (SigLIP 72, Gemma 256 with 8 query heads and 1 KV head).
"""
import json
import os
import sys
from collections import Counter

import numpy as np
import torch

import lerobot.policies.pi0.modeling_pi0 as m0
import lerobot.policies.pi05.modeling_pi05 as m5
import lerobot.processor.tokenizer_processor as tokenizer_processor
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.common.vla_utils import (
    make_att_2d_masks,
    prepare_attention_masks_4d,
    resize_with_pad_torch,
)
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.processor.pipeline import PolicyProcessorPipeline
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer, decoders, normalizers, processors
from tokenizers.models import BPE
from transformers import PreTrainedTokenizerFast

torch.set_num_threads(1)

# Sizes of the tiny networks. `vision` is the SigLIP tower (width a multiple of 72), `vlm` the
# PaliGemma LM, `expert` the action expert (both 8 heads x 256, 1 KV head).
MAIN = dict(
    vision=dict(hidden_size=144, intermediate_size=32, num_hidden_layers=2, num_attention_heads=2),
    vlm=dict(width=16, depth=2, mlp_dim=32, num_heads=8, num_kv_heads=1, head_dim=256),
    expert=dict(width=8, depth=2, mlp_dim=16, num_heads=8, num_kv_heads=1, head_dim=256),
)
SMALL = dict(
    vision=dict(hidden_size=72, intermediate_size=32, num_hidden_layers=1, num_attention_heads=1),
    vlm=dict(width=16, depth=1, mlp_dim=32, num_heads=8, num_kv_heads=1, head_dim=256),
    expert=dict(width=8, depth=1, mlp_dim=16, num_heads=8, num_kv_heads=1, head_dim=256),
)
STATE_DIM, ACTION_DIM = 8, 7
CAMERAS = ("observation.images.image", "observation.images.wrist_image")
SUBSAMPLE = 8  # preprocessed images are stored every 8th pixel (full images are 600 kB each)

# The sizes in force while lerobot builds a model (the patched factories read them).
SIZES = {"cfg": MAIN, "vocab": None}

_RealPali = m0.PaliGemmaForConditionalGenerationWithPiGemma
_RealExpert = m0.PiGemmaForCausalLM
_real_gemma_config = m0.get_gemma_config


def _gemma_config(variant):
    if SIZES["cfg"] is None:
        return _real_gemma_config(variant)
    s = SIZES["cfg"]["vlm" if variant == "gemma_2b" else "expert"]
    return m0.GemmaConfig(**s)


def _pali(config):
    if SIZES["cfg"] is None:
        return _RealPali(config=config)
    for k, v in SIZES["cfg"]["vision"].items():
        setattr(config.vision_config, k, v)
    width = SIZES["cfg"]["vlm"]["width"]
    config.vision_config.projection_dim = width
    config.projection_dim = width
    config.text_config.vocab_size = SIZES["vocab"]
    config._vocab_size = SIZES["vocab"]
    return _RealPali(config=config)


def _expert(config):
    if SIZES["cfg"] is None:
        return _RealExpert(config=config)
    config.vocab_size = SIZES["vocab"]
    return _RealExpert(config=config)


for _mod in (m0, m5):
    _mod.get_gemma_config = _gemma_config
    _mod.PaliGemmaForConditionalGenerationWithPiGemma = _pali
    _mod.PiGemmaForCausalLM = _expert


# ---------------------------------------------------------------------------------------------
# Tokenizer: a small byte-fallback BPE with PaliGemma's structure (specials <pad>=0, <eos>=1,
# <bos>=2, <unk>=3; " " -> "▁" normaliser, no pre-tokenizer; "<bos> $A" template; right padding).

CORPUS = [
    "pick up the red block and place it in the bowl",
    "open the top drawer of the cabinet",
    "put the black bowl on the plate",
    "push the plate to the front of the stove",
    "turn on the stove",
    "close the microwave",
    "put the cream cheese in the bowl",
    "stack the blocks",
    "Task: , State: ;\nAction: ",
    "0 1 2 3 4 5 6 7 8 9 10 64 128 127 200 255",
]
NUM_MERGES = 64


def build_tokenizer():
    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    vocab = {t: i for i, t in enumerate(specials)}
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)
    words = [list(s.replace(" ", "▁")) for s in CORPUS]
    for ch in sorted({c for w in words for c in w}):
        if ch not in vocab:
            vocab[ch] = len(vocab)
    merges = []
    for _ in range(NUM_MERGES):  # greedy BPE, ties broken lexicographically: deterministic
        pairs = Counter()
        for w in words:
            pairs.update(zip(w, w[1:]))
        if not pairs:
            break
        best = max(pairs.items(), key=lambda kv: (kv[1], [-ord(c) for c in kv[0][0] + kv[0][1]]))[0]
        merges.append(best)
        merged = best[0] + best[1]
        vocab.setdefault(merged, len(vocab))
        for i, w in enumerate(words):
            out, j = [], 0
            while j < len(w):
                if j + 1 < len(w) and (w[j], w[j + 1]) == best:
                    out.append(merged)
                    j += 2
                else:
                    out.append(w[j])
                    j += 1
            words[i] = out
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, unk_token="<unk>", fuse_unk=True, byte_fallback=True))
    tok.add_special_tokens(specials)
    tok.normalizer = normalizers.Replace(" ", "▁")
    tok.post_processor = processors.TemplateProcessing(
        single="<bos> $A", pair="<bos> $A $B", special_tokens=[("<bos>", vocab["<bos>"])]
    )
    tok.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse()])
    return tok


def hf_tokenizer(tok):
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>"
    )


class _FixedTokenizer:
    """Stands in for AutoTokenizer: the processors ask for google/paligemma-3b-pt-224 by name
    (kept in the saved JSON, as in real checkpoints) and get the tiny tokenizer."""

    tokenizer = None

    @classmethod
    def from_pretrained(cls, *args, **kwargs):
        return cls.tokenizer


# ---------------------------------------------------------------------------------------------
# Policies


def features():
    inp = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for k in CAMERAS}
    inp["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    return inp, {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}


def dataset_stats():
    g = torch.Generator().manual_seed(3)
    stats = {}
    for key, n in [("observation.state", STATE_DIM), ("action", ACTION_DIM)]:
        mean = torch.randn(n, generator=g)
        std = torch.rand(n, generator=g) + 0.5
        stats[key] = {
            "mean": mean,
            "std": std,
            "min": mean - 3 * std,
            "max": mean + 3 * std,
            "q01": mean - 2 * std,
            "q99": mean + 2 * std,
            "count": torch.tensor([1000]),
        }
    return stats


def kind_classes(kind):
    if kind == "pi0":
        return PI0Config, m0.PI0Policy, make_pi0_pre_post_processors
    return PI05Config, m5.PI05Policy, make_pi05_pre_post_processors


def randomize(policy, seed, bf16_exact):
    """Random N(0, 0.05^2) weights (HF init leaves norms and adaRMS at 0), optionally BF16-exact."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in sorted(policy.named_parameters(), key=lambda kv: kv[0]):
            w = torch.randn(p.shape, generator=g) * 0.05
            p.copy_(w.to(torch.bfloat16).float() if bf16_exact else w)


def make_policy(kind, sizes, out_dir, seed, tok, bf16_exact=True):
    SIZES["cfg"] = sizes
    Cfg, Policy, make_processors = kind_classes(kind)
    inp, out = features()
    torch.manual_seed(seed)
    cfg = Cfg(device="cpu", dtype="float32", input_features=inp, output_features=out)
    policy = Policy(cfg).eval()
    randomize(policy, seed, bf16_exact)
    policy.save_pretrained(out_dir)
    _FixedTokenizer.tokenizer = hf_tokenizer(tok)
    real = tokenizer_processor.AutoTokenizer
    tokenizer_processor.AutoTokenizer = _FixedTokenizer
    try:
        pre, post = make_processors(cfg, dataset_stats=dataset_stats())
    finally:
        tokenizer_processor.AutoTokenizer = real
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    tok.save(os.path.join(out_dir, "tokenizer.json"))
    return pre, post


def store_bf16(out_dir):
    path = os.path.join(out_dir, "model.safetensors")
    sd = load_file(path)
    assert all(torch.equal(v, v.to(torch.bfloat16).float()) for v in sd.values())
    save_file({k: v.to(torch.bfloat16).contiguous() for k, v in sorted(sd.items())}, path, metadata={"format": "pt"})


def store_openpi_layout(out_dir):
    """Drop `model.` and embed_tokens; lm_head carries the (tied) embedding, as in the Hub files."""
    path = os.path.join(out_dir, "model.safetensors")
    sd = load_file(path)
    embed = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    lm_head = "model.paligemma_with_expert.paligemma.lm_head.weight"
    sd[lm_head] = sd.pop(embed)
    save_file({k.removeprefix("model."): v.contiguous() for k, v in sorted(sd.items())}, path, metadata={"format": "pt"})


def load_policy(kind, sizes, out_dir):
    SIZES["cfg"] = sizes
    _, Policy, _ = kind_classes(kind)
    return Policy.from_pretrained(out_dir).eval()


# ---------------------------------------------------------------------------------------------
# Cases


def rand_images(g, batch, h, w):
    return torch.randint(0, 256, (batch, h, w, 3), generator=g, dtype=torch.uint8)


def as_lerobot_image(img):
    """uint8 [B,H,W,3] -> float [B,3,H,W] in [0,1] as the runner computes it; float passes through."""
    if img.dtype == torch.uint8:
        return img.permute(0, 3, 1, 2).float() / 255.0
    return img


def intermediates(policy, batch, noise):
    """Preprocessed images, prefix embeddings and v(noise, t=1) with lerobot's own functions."""
    model = policy.model
    with torch.no_grad():
        images, img_masks = policy._preprocess_images(batch)
        tokens = batch["observation.language.tokens"]
        mask = batch["observation.language.attention_mask"]
        prefix, prefix_pad, prefix_att = model.embed_prefix(images, img_masks, tokens, mask)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(prefix_pad, prefix_att))
        positions = torch.cumsum(prefix_pad, dim=1) - 1
        pwe = model.paligemma_with_expert
        pwe.paligemma.model.language_model.config._attn_implementation = "eager"
        _, cache = pwe.forward(
            attention_mask=att_4d, position_ids=positions, past_key_values=None,
            inputs_embeds=[prefix, None], use_cache=True,
        )
        t1 = torch.ones(noise.shape[0], dtype=torch.float32)
        if isinstance(policy, m0.PI0Policy):
            v = model.denoise_step(policy.prepare_state(batch), prefix_pad, cache, noise, t1)
        else:
            v = model.denoise_step(prefix_pad, cache, noise, t1)
    out = {}
    for i, img in enumerate(images):
        out[f"image_{i}"] = img[:, :, ::SUBSAMPLE, ::SUBSAMPLE].contiguous()
    out["image_masks"] = torch.stack(img_masks, 1).to(torch.uint8)
    out["prefix_embs"] = prefix.contiguous()
    out["prefix_pad"] = prefix_pad.to(torch.uint8)
    out["velocity_t1"] = v.contiguous()
    return out


def run_case(name, kind, sizes, model_dir, cams, state, tasks, out_root, g, tokens=None):
    """cams: {feature key: uint8 [B,H,W,3]}; tasks: list of B strings or None (then `tokens`)."""
    policy = load_policy(kind, sizes, model_dir)
    real = tokenizer_processor.AutoTokenizer
    tokenizer_processor.AutoTokenizer = _FixedTokenizer
    _FixedTokenizer.tokenizer = PreTrainedTokenizerFast(tokenizer_file=os.path.join(model_dir, "tokenizer.json"),
                                                        bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                                        unk_token="<unk>")
    try:
        pre = PolicyProcessorPipeline.from_pretrained(model_dir, config_filename="policy_preprocessor.json")
        post = PolicyProcessorPipeline.from_pretrained(
            model_dir, config_filename="policy_postprocessor.json",
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
        )
    finally:
        tokenizer_processor.AutoTokenizer = real
    B = state.shape[0]
    noise = torch.randn(B, policy.config.chunk_size, policy.config.max_action_dim, generator=g)
    raw = {k: as_lerobot_image(v) for k, v in cams.items()}
    raw["observation.state"] = state
    if tasks is not None:
        raw["task"] = list(tasks)
        batch = pre(raw)
    else:
        # Pre-tokenised prompt: only the state normaliser of the pipeline would apply, and π0.5
        # reads the state only through the prompt.
        batch = dict(raw)
        batch["observation.language.tokens"], batch["observation.language.attention_mask"] = tokens
    with torch.no_grad():
        actions_norm = policy.predict_action_chunk(batch, noise=noise)
        actions = post(actions_norm)
    inter = intermediates(policy, batch, noise)

    ins = {k: v.contiguous() for k, v in cams.items()}
    ins["observation.state"] = state.contiguous()
    ins["noise"] = noise.contiguous()
    # One metadata entry only: safetensors writes the header map in no fixed order.
    meta = {"format": "pt"}
    if tasks is not None:
        meta = {"task": json.dumps(list(tasks))}
    else:
        ins["observation.language.tokens"] = tokens[0].contiguous()
        ins["observation.language.attention_mask"] = tokens[1].to(torch.uint8).contiguous()
    exp = {"action": actions.contiguous(), "action_normalized": actions_norm.contiguous(), **inter}
    exp["lang_tokens"] = batch["observation.language.tokens"].contiguous()
    exp["lang_mask"] = batch["observation.language.attention_mask"].to(torch.uint8).contiguous()
    if kind == "pi0":
        exp["state_normalized"] = batch["observation.state"].contiguous()
    cases = os.path.join(out_root, "cases")
    save_file(ins, os.path.join(cases, f"{name}.in.safetensors"), metadata=meta)
    save_file(exp, os.path.join(cases, f"{name}.expected.safetensors"), metadata={"format": "pt"})
    print(f"{name}: action {tuple(actions.shape)} first {[round(x, 5) for x in actions[0, 0].tolist()]}")


def key_list(kind, path):
    """Every state-dict key of the real-size network with its shape (meta device, no memory)."""
    SIZES["cfg"] = None
    Cfg, _, _ = kind_classes(kind)
    Net = m0.PI0Pytorch if kind == "pi0" else m5.PI05Pytorch
    inp, out = features()
    # The policy wrapper moves itself to a device, which meta tensors cannot do: build the
    # network it wraps (its `model` attribute, hence the prefix).
    with torch.device("meta"):
        net = Net(Cfg(device="cpu", dtype="float32", input_features=inp, output_features=out))
    with open(path, "w") as f:
        f.write(f"# {kind} state_dict of lerobot 0.6.1 at real size (gemma_2b + gemma_300m, SigLIP So400m/14)\n")
        for k, v in sorted(net.state_dict().items()):
            f.write(f"model.{k}\t{list(v.shape)}\n")


def resize_case(out_root):
    g = torch.Generator().manual_seed(11)
    out = {}
    for i, (h, w, th, tw) in enumerate([(30, 40, 24, 24), (50, 20, 16, 16), (7, 9, 16, 16), (24, 24, 24, 24)]):
        img = torch.rand(1, h, w, 3, generator=g)
        out[f"in_{i}"] = img[0].contiguous()
        out[f"out_{i}"] = resize_with_pad_torch(img, th, tw)[0].contiguous()  # HWC
    save_file(out, os.path.join(out_root, "cases", "resize.safetensors"), metadata={"format": "pt"})


def main(out_root):
    os.makedirs(os.path.join(out_root, "cases"), exist_ok=True)
    tok = build_tokenizer()
    SIZES["vocab"] = tok.get_vocab_size()
    dirs = {k: os.path.join(out_root, k) for k in ("pi0_tiny", "pi05_tiny", "pi05_openpi_layout")}
    make_policy("pi0", MAIN, dirs["pi0_tiny"], 1, tok)
    store_bf16(dirs["pi0_tiny"])
    make_policy("pi05", MAIN, dirs["pi05_tiny"], 2, tok)
    store_bf16(dirs["pi05_tiny"])
    make_policy("pi05", SMALL, dirs["pi05_openpi_layout"], 4, tok, bf16_exact=False)
    store_openpi_layout(dirs["pi05_openpi_layout"])

    stats = dataset_stats()
    mean, std = stats["observation.state"]["mean"], stats["observation.state"]["std"]
    g = torch.Generator().manual_seed(5)
    tasks2 = ["pick up the red block and place it in the bowl", "open the drawer"]

    def robot_state(b, scale=1.0):
        return mean + std * torch.randn(b, STATE_DIM, generator=g) * scale

    cams2 = {CAMERAS[0]: rand_images(g, 2, 256, 256), CAMERAS[1]: rand_images(g, 2, 240, 320)}
    run_case("pi0_batch2", "pi0", MAIN, dirs["pi0_tiny"], cams2, robot_state(2), tasks2, out_root, g)

    # π0.5: normalised state beyond [-1, 1] on several dims (bins -1 and 255).
    state = robot_state(2)
    state[0, :3] = mean[:3] + torch.tensor([3.0, -3.0, 2.5]) * std[:3]
    state[1, 5:] = mean[5:] - torch.tensor([2.2, 4.0, 2.01]) * std[5:]
    cams2 = {CAMERAS[0]: rand_images(g, 2, 256, 256), CAMERAS[1]: rand_images(g, 2, 240, 320)}
    run_case("pi05_batch2", "pi05", MAIN, dirs["pi05_tiny"], cams2, state, ["put_the bowl\non the plate ", "stack"],
             out_root, g)

    # Missing camera: only the wrist camera, as float32 [B,3,H,W] smaller than 224 (upsampling).
    wrist = torch.rand(1, 3, 112, 150, generator=g)
    run_case("pi0_missing_camera", "pi0", MAIN, dirs["pi0_tiny"], {CAMERAS[1]: wrist},
             robot_state(1), ["close the microwave"], out_root, g)

    # OpenPI/Hub key layout, pre-tokenised prompt with padding in the middle of the batch.
    L = 200
    ids = torch.randint(4, SIZES["vocab"], (2, L), generator=g)
    ids[:, 0] = 2
    mask = torch.zeros(2, L, dtype=torch.bool)
    mask[0, :23] = True
    mask[1, :9] = True
    ids[~mask] = 0
    cams2 = {CAMERAS[0]: rand_images(g, 2, 224, 224), CAMERAS[1]: rand_images(g, 2, 224, 224)}
    run_case("pi05_openpi_layout", "pi05", SMALL, dirs["pi05_openpi_layout"], cams2, robot_state(2), None, out_root, g,
             tokens=(ids, mask))

    resize_case(out_root)
    for kind in ("pi0", "pi05"):
        key_list(kind, os.path.join(out_root, f"keys_{kind}.tsv"))
    cases = {
        "pi0_batch2": {"model": "pi0_tiny", "what": "batch 2, instructions of different lengths, 256x256 and 240x320 cameras"},
        "pi05_batch2": {"model": "pi05_tiny", "what": "batch 2, normalised state outside [-1, 1], prompt cleaning"},
        "pi0_missing_camera": {"model": "pi0_tiny",
                               "what": "first camera missing (masked by lerobot, skipped by a4a); float32 CHW 112x150 input"},
        "pi05_openpi_layout": {"model": "pi05_openpi_layout",
                               "what": "keys without `model.`, embed_tokens from lm_head, F32, pre-tokenised prompt"},
    }
    with open(os.path.join(out_root, "cases", "cases.json"), "w") as f:
        json.dump(cases, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "fixtures/pi0")
