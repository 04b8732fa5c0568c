#!/usr/bin/env python3
"""Builds the tiny OpenVLA and OpenVLA-OFT checkpoints and their parity cases.

Networks come from the reference libraries themselves: timm `VisionTransformer`s in the shapes of
`vit_large_patch14_reg4_dinov2` and `vit_so400m_patch14_siglip_224`, transformers
`LlamaForCausalLM`, saved under the key names of the released Prismatic checkpoints (LayerScale
`gamma` renamed `scale_factor`, prefixes `vision_backbone.featurizer.` / `.fused_featurizer.` /
`projector.` / `language_model.`). The outputs follow `predict_action` of OpenVLA (greedy
`generate` over the full vocabulary, bin centres, q01/q99 un-normalisation with the mask) and of
OpenVLA-OFT (bidirectional single pass, zeroed placeholders, the shifted action slice, the L1
MLP-ResNet head, un-normalisation with +1e-8), computed in float32 from bfloat16-rounded weights
(the proprio projector too: its .pt file holds float32, which OFT rounds to bfloat16 at load),
and once more on the references' bfloat16 path (`cases/cases_bf16.json`): every module `.to(bf16)`
(OFT's action head and proprio projector too), bf16 pixel values and proprio, outputs `.float()`.

Head dims are the real ones (DINOv2 64, SigLIP 72, Llama 128); widths and depths are tiny. The
vocabulary keeps the real layout (byte-fallback tokens at 3..258, 256 action tokens at the top of
the base vocabulary, `<PAD>` right after it, `pad_to_multiple_of` 64) at 640 base tokens instead
of 32000, so that the checkpoints stay small.

Usage: make_fixtures.py OUT_DIR   (OUT_DIR is normally fixtures/openvla)
"""
import copy
import json
import math
import os
import sys
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import timm
import torch
import torch.nn as nn
import torchvision.transforms.functional as TVF
from PIL import Image
from safetensors.torch import save_file
from timm.models.vision_transformer import LayerScale
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from torchvision.transforms import InterpolationMode
from transformers import LlamaConfig, LlamaForCausalLM

torch.set_num_threads(1)  # one reduction order, so that re-runs reproduce the fixtures exactly

OUT = sys.argv[1] if len(sys.argv) > 1 else "fixtures/openvla"

# ---- sizes ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Dims:
    """Widths and depths; head counts follow from the real head dims (64, 72, 128)."""

    dino: int = 128  # 2 heads; real 1024
    dino_depth: int = 2  # real 24
    siglip: int = 72  # 1 head; real 1152 (mlp_ratio 3.7362 kept: hidden 269)
    siglip_depth: int = 3  # real 27
    hidden: int = 128  # 1 head; real 4096
    layers: int = 2  # real 32
    ffn: int = 160  # real 11008


TINY = Dims()
BASE_VOCAB, PAD_MULT = 640, 64  # real 32000, 64
VOCAB = BASE_VOCAB + PAD_MULT  # 704 (real 32064)
PAD_ID = BASE_VOCAB
N_BINS = 256
CHUNK, ACTION_DIM, PROPRIO_DIM, NUM_IMAGES = 8, 7, 8, 2  # the LIBERO OFT constants
SPACE = "\u2581"  # SentencePiece's "▁": Llama-2 id 29871, appended to every prompt

MEANS = [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]]  # DINOv2 (ImageNet), SigLIP (0.5)
STDS = [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]]
OPENVLA_PROMPT = "In: What action should the robot take to {}?\nOut:"
CROP_SCALE = 0.9
IMG = 224


# ---- tokenizer ------------------------------------------------------------------------------
CORPUS = [
    "In: What action should the robot take to",
    "Out:",
    "pick up the black bowl and place it on the plate",
    "open the top drawer of the cabinet",
    "put both the alphabet soup and the tomato sauce in the basket",
    "turn on the stove and put the moka pot on it",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
    "close the microwave",
    "stack the cups",
]


def build_tokenizer():
    """A Llama-2-style tokenizer (BPE with byte fallback, "▁" word prefix, BOS template)."""
    t = Tokenizer(models.BPE(unk_token="<unk>"))
    t.normalizer = normalizers.Sequence([normalizers.Prepend(SPACE), normalizers.Replace(" ", SPACE)])
    t.pre_tokenizer = pre_tokenizers.Metaspace(replacement=SPACE, prepend_scheme="never")
    trained_size = BASE_VOCAB - 3 - 256 - N_BINS
    t.train_from_iterator(CORPUS, trainers.BpeTrainer(vocab_size=trained_size, show_progress=False))
    trained = json.loads(t.to_str())["model"]
    vocab = OrderedDict([("<unk>", 0), ("<s>", 1), ("</s>", 2)])
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)
    for tok, _ in sorted(trained["vocab"].items(), key=lambda kv: kv[1]):
        if tok not in vocab and "\n" not in tok:
            vocab[tok] = len(vocab)
    # Unused pieces, then the 256 rarest ones that become action tokens (Llama: CJK pieces).
    filler = 0x0400
    while len(vocab) < BASE_VOCAB - N_BINS:
        vocab[chr(filler)] = len(vocab)
        filler += 1
    for k in range(N_BINS):
        vocab[chr(0x4E00 + k)] = len(vocab)
    assert len(vocab) == BASE_VOCAB, len(vocab)
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in trained["merges"]]
    tok = Tokenizer(models.BPE(vocab=dict(vocab), merges=merges, unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend(SPACE), normalizers.Replace(" ", SPACE)])
    tok.decoder = decoders.Sequence(
        [decoders.Replace(SPACE, " "), decoders.ByteFallback(), decoders.Fuse(), decoders.Strip(" ", 1, 0)]
    )
    tok.post_processor = processors.TemplateProcessing(
        single="<s>:0 $A:0", pair="<s>:0 $A:0 <s>:1 $B:1", special_tokens=[("<s>", 1)]
    )
    tok.add_special_tokens([AddedToken(s, normalized=False, special=True) for s in ["<unk>", "<s>", "</s>"]])
    tok.add_special_tokens([AddedToken("<PAD>", normalized=False, special=True)])
    assert tok.token_to_id("<PAD>") == PAD_ID and tok.token_to_id("\n") is None
    return tok


# ---- networks -------------------------------------------------------------------------------
def make_vit(name, **kw):
    m = timm.create_model(name, pretrained=False, num_classes=0, img_size=IMG, act_layer=None, **kw)
    for mod in m.modules():  # the HF export renames LayerScale.gamma to scale_factor
        if isinstance(mod, LayerScale):
            mod.scale_factor = nn.Parameter(mod.gamma.detach().clone())
            del mod.gamma
            mod.forward = (lambda self, x: x * self.scale_factor).__get__(mod)
    return m.eval()


class Projector(nn.Module):
    def __init__(self, vision_dim, llm_dim):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x):
        g = nn.functional.gelu
        return self.fc3(g(self.fc2(g(self.fc1(x)))))


class MLPResNetBlock(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    def __init__(self, llm_dim, action_dim):
        super().__init__()
        self.model = MLPResNet(2, llm_dim * action_dim, llm_dim, action_dim)


class ProprioProjector(nn.Module):
    def __init__(self, llm_dim, proprio_dim):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x):
        return self.fc2(nn.functional.gelu(self.fc1(x)))


def randomize(module, gen):
    """Replaces default inits (LayerScale 1e-5, zero tokens, unit norms, zero biases), which would
    leave whole sub-blocks invisible to a parity test."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith(("cls_token", "reg_token", "pos_embed", "latent")):
                p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
            elif name.endswith("embed_tokens.weight"):
                p.copy_(torch.randn(p.shape, generator=gen))
            elif p.ndim >= 2:
                # peaked attention (q/k 3x) makes outputs depend on the particular context
                gain = 3.0 if name.endswith(("q_proj.weight", "k_proj.weight")) else 1.0
                fan_in = math.prod(p.shape[1:])
                p.copy_(torch.randn(p.shape, generator=gen) * gain / math.sqrt(fan_in))
            elif name.endswith("scale_factor"):
                p.copy_(torch.rand(p.shape, generator=gen) + 0.5)
            elif "norm" in name and name.endswith("weight") or ".ffn.0.weight" in name:
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            else:
                p.copy_(0.2 * torch.randn(p.shape, generator=gen))


def round_bf16_(module):
    """The checkpoint stores bf16; the reference computes in f32 from the rounded values."""
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(p.to(torch.bfloat16).float())


def llama_config(dims, **kw):
    return LlamaConfig(
        vocab_size=VOCAB,
        hidden_size=dims.hidden,
        intermediate_size=dims.ffn,
        num_hidden_layers=dims.layers,
        num_attention_heads=dims.hidden // 128,
        pad_token_id=PAD_ID,
        attn_implementation="eager",
        **kw,
    )


class Prismatic:
    """The fused DINOv2 + SigLIP backbone, the projector and the Llama decoder of one checkpoint."""

    def __init__(self, seed, dims=TINY):
        gen = torch.Generator().manual_seed(seed)
        self.dims = dims
        self.dino = make_vit("vit_large_patch14_reg4_dinov2", embed_dim=dims.dino, depth=dims.dino_depth,
                             num_heads=dims.dino // 64)
        self.sig = make_vit("vit_so400m_patch14_siglip_224", embed_dim=dims.siglip, depth=dims.siglip_depth,
                            num_heads=dims.siglip // 72)
        self.projector = Projector(dims.dino + dims.siglip, dims.hidden).eval()
        self.llm = LlamaForCausalLM(llama_config(dims)).eval()
        for m in (self.dino, self.sig, self.projector, self.llm):
            randomize(m, gen)
        with torch.no_grad():  # make greedy decoding land on action tokens most of the time
            self.llm.lm_head.weight[BASE_VOCAB - N_BINS : BASE_VOCAB] *= 3.0
        for m in (self.dino, self.sig, self.projector, self.llm):
            round_bf16_(m)

    def state_dict(self):
        sd = OrderedDict()
        for prefix, m in [
            ("vision_backbone.featurizer.", self.dino),
            ("vision_backbone.fused_featurizer.", self.sig),
            ("projector.", self.projector),
            ("language_model.", self.llm),
        ]:
            for k, v in m.state_dict().items():
                sd[prefix + k] = v.detach().to(torch.bfloat16).contiguous().clone()
        return sd

    def to(self, dtype):
        """A copy with every module in `dtype` (the deploy path's `torch_dtype=torch.bfloat16`)."""
        other = copy.copy(self)
        for name in ("dino", "sig", "projector", "llm"):
            setattr(other, name, copy.deepcopy(getattr(self, name)).to(dtype))
        return other

    def patches(self, pixel_values):
        """[6, 224, 224] (DINO-normalised RGB, then SigLIP-normalised) -> projected [1, 256, H]."""
        x = pixel_values[None].to(self.llm.dtype)
        dino = self.dino.get_intermediate_layers(x[:, :3], n={len(self.dino.blocks) - 2})[0]
        sig = self.sig.get_intermediate_layers(x[:, 3:], n={len(self.sig.blocks) - 2})[0]
        return self.projector(torch.cat([dino, sig], dim=2))


# ---- pre-processing -------------------------------------------------------------------------
def tf_center_crop(u8, scale=CROP_SCALE, out=IMG):
    """`crop_and_resize` of the eval code: TF's bilinear crop_and_resize over the centred box of
    area `scale`, then `convert_image_dtype(..., uint8, saturate=True)`; float32 throughout, with
    the formula of TF's CPU kernel."""
    f32 = np.float32
    img = u8.astype(f32) * f32(1.0 / 255.0)
    h, w = img.shape[:2]
    s = f32(min(max(np.sqrt(f32(scale)), f32(0)), f32(1)))
    o = f32((f32(1) - s) / f32(2))
    lo, hi = o, f32(o + s)
    ys = f32(lo * f32(h - 1)) + np.arange(out, dtype=f32) * f32(f32(hi - lo) * f32(h - 1) / f32(out - 1))
    xs = f32(lo * f32(w - 1)) + np.arange(out, dtype=f32) * f32(f32(hi - lo) * f32(w - 1) / f32(out - 1))
    top, bot = np.floor(ys).astype(int), np.ceil(ys).astype(int)
    left, right = np.floor(xs).astype(int), np.ceil(xs).astype(int)
    yl = (ys - top.astype(f32))[:, None, None]
    xl = (xs - left.astype(f32))[None, :, None]
    tl, tr = img[top][:, left], img[top][:, right]
    bl, br = img[bot][:, left], img[bot][:, right]
    t = tl + (tr - tl) * xl
    b = bl + (br - bl) * xl
    crop = (t + (b - t) * yl).astype(f32)
    crop = np.clip(crop, f32(0), f32(1)) * f32(255.5)
    return np.clip(crop, 0, 255).astype(np.uint8)


def pixel_values(u8, center_crop):
    """`PrismaticImageProcessor` (resize-naive, bicubic) of the fused backbone -> [6, 224, 224]."""
    if center_crop:
        u8 = tf_center_crop(u8)
    img = Image.fromarray(u8).convert("RGB")
    out = []
    for mean, std in zip(MEANS, STDS):
        x = TVF.resize(img, [IMG, IMG], interpolation=InterpolationMode.BICUBIC, max_size=None, antialias=True)
        x = TVF.center_crop(x, [IMG, IMG])
        out.append(TVF.normalize(TVF.to_tensor(x), mean, std))
    return torch.vstack(out)


# ---- action (de)tokenisation ----------------------------------------------------------------
BINS = np.linspace(-1, 1, N_BINS)
CENTERS = (BINS[:-1] + BINS[1:]) / 2.0


def decode_tokens(ids):
    return CENTERS[np.clip(VOCAB - PAD_MULT - np.asarray(ids) - 1, 0, CENTERS.shape[0] - 1)]


def unnormalize(a, st, eps):
    hi, lo = np.array(st["q99"]), np.array(st["q01"])
    mask = np.array(st.get("mask", np.ones_like(st["q01"], dtype=bool)), dtype=bool)
    return np.where(mask, 0.5 * (a + 1) * (hi - lo + eps) + lo, a)


def normalize_proprio(s, st):
    hi, lo = np.array(st["q99"]), np.array(st["q01"])
    mask = np.array(st.get("mask", np.ones_like(st["q01"], dtype=bool)), dtype=bool)
    return np.clip(np.where(mask, 2 * (s - lo) / (hi - lo + 1e-8) - 1, s), a_min=-1.0, a_max=1.0)


def stats(rng, dim, mask=None, proprio=False):
    q01 = np.round(rng.uniform(-1.0, -0.1, dim), 4)
    q99 = np.round(rng.uniform(0.1, 1.0, dim), 4)
    st = {
        "mean": np.round((q01 + q99) / 2, 4).tolist(),
        "std": np.round(rng.uniform(0.1, 0.5, dim), 4).tolist(),
        "max": np.round(q99 + 0.2, 4).tolist(),
        "min": np.round(q01 - 0.2, 4).tolist(),
        "q01": q01.tolist(),
        "q99": q99.tolist(),
    }
    if mask is not None:
        st["mask"] = mask
    return st


# ---- writers --------------------------------------------------------------------------------
def write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")


def prismatic_config(norm_stats):
    """OpenVLAConfig as `save_pretrained` writes it for the released checkpoints: `text_config` holds
    only what differs from LlamaConfig's defaults, so sizes come from the tensors."""
    return {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {
            "AutoConfig": "configuration_prismatic.OpenVLAConfig",
            "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction",
        },
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [IMG, IMG],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": N_BINS,
        "norm_stats": norm_stats,
        "output_projector_states": False,
        "pad_to_multiple_of": PAD_MULT,
        "pad_token_id": PAD_ID,
        "text_config": {"model_type": "llama", "pad_token_id": PAD_ID, "torch_dtype": "bfloat16", "vocab_size": VOCAB},
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None],
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def preprocessor_config():
    return {
        "auto_map": {
            "AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
            "AutoProcessor": "processing_prismatic.PrismaticProcessor",
        },
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, IMG, IMG], [3, IMG, IMG]],
        "interpolations": ["bicubic", "bicubic"],
        "means": MEANS,
        "processor_class": "PrismaticProcessor",
        "stds": STDS,
        "use_fused_vision_backbone": True,
    }


def write_checkpoint(model_dir, prismatic, norm_stats, tok, shards):
    os.makedirs(model_dir, exist_ok=True)
    sd = prismatic.state_dict()
    if shards == 1:
        save_file(sd, os.path.join(model_dir, "model.safetensors"), metadata={"format": "pt"})
    else:
        names = [f"model-{i + 1:05d}-of-{shards:05d}.safetensors" for i in range(shards)]
        parts = [OrderedDict() for _ in range(shards)]
        for k, v in sd.items():  # vision + projector in the first shard, the LLM in the last
            parts[-1 if k.startswith("language_model.") else 0][k] = v
        weight_map = {}
        for name, part in zip(names, parts):
            save_file(part, os.path.join(model_dir, name), metadata={"format": "pt"})
            weight_map.update({k: name for k in part})
        total = sum(v.numel() * v.element_size() for v in sd.values())
        index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
        write_json(os.path.join(model_dir, "model.safetensors.index.json"), index)
    write_json(os.path.join(model_dir, "config.json"), prismatic_config(norm_stats))
    write_json(os.path.join(model_dir, "preprocessor_config.json"), preprocessor_config())
    tok.save(os.path.join(model_dir, "tokenizer.json"))


def write_oft_heads(model_dir, action_head, proprio_projector, step):
    """DDP state dicts as finetune.py saves them: "module." prefix, bf16 head, f32 proprio projector."""
    head_sd = OrderedDict(("module." + k, v.to(torch.bfloat16).contiguous().clone())
                          for k, v in action_head.state_dict().items())
    proprio_sd = OrderedDict(("module." + k, v.float().contiguous().clone())
                             for k, v in proprio_projector.state_dict().items())
    torch.save(head_sd, os.path.join(model_dir, f"action_head--{step}_checkpoint.pt"))
    torch.save(proprio_sd, os.path.join(model_dir, f"proprio_projector--{step}_checkpoint.pt"))


def prompt_ids(tok, instruction):
    ids = tok.encode(OPENVLA_PROMPT.format(instruction.lower())).ids
    space = tok.token_to_id(SPACE)
    return ids + [space] if ids[-1] != space else ids


# ---- OpenVLA --------------------------------------------------------------------------------
def openvla_case(model, tok, items, norm_stats):
    """Runs in the dtype of `model`; every value written is float32."""
    emb = model.llm.get_input_embeddings()
    out = []
    for image, instruction, key in items:
        ids = prompt_ids(tok, instruction)
        with torch.no_grad():
            patches = model.patches(pixel_values(image, center_crop=False))
            e = emb(torch.tensor([ids]))
            seq = torch.cat([e[:, :1], patches, e[:, 1:]], dim=1)  # the patches go right after BOS
            step0 = model.llm(inputs_embeds=seq).logits[0, -1]
            gen = model.llm.generate(
                inputs_embeds=seq,
                attention_mask=torch.ones(seq.shape[:2], dtype=torch.long),
                max_new_tokens=ACTION_DIM,
                do_sample=False,
                pad_token_id=PAD_ID,
                eos_token_id=None,
            )[0].tolist()
        assert len(gen) == ACTION_DIM and int(step0.argmax()) == gen[0]
        normalized = decode_tokens(gen)
        actions = unnormalize(normalized, norm_stats[key]["action"], eps=0.0)
        out.append({
            "instruction": instruction,
            "unnorm_key": key,
            "input_ids": ids,
            "action_tokens": gen,
            "normalized_action": normalized.tolist(),
            "action": actions.tolist(),
            "projected_patches": patches[0].float(),
            "logits_step0": step0.float(),
        })
    return out


# ---- OpenVLA-OFT ----------------------------------------------------------------------------
def oft_case(model, action_head, proprio_projector, tok, items, norm_stats):
    """Runs in the dtype of `model` (the heads must be in it too); values written are float32."""
    emb = model.llm.get_input_embeddings()
    n_actions = CHUNK * ACTION_DIM
    out = []
    for images, state, instruction, key in items:
        ids = prompt_ids(tok, instruction)
        num_prompt_tokens = len(ids) - 1
        oft_ids = ids + [1] * n_actions + [2]  # placeholders (values irrelevant: zeroed), then STOP
        st = norm_stats[key]
        proprio = normalize_proprio(np.asarray(state, dtype=np.float32), st["proprio"])
        with torch.no_grad():
            patches = torch.cat([model.patches(pixel_values(img, center_crop=True)) for img in images], dim=1)
            ptok = proprio_projector(torch.tensor(proprio, dtype=torch.float32)[None].to(model.llm.dtype))
            vision = torch.cat([patches, ptok[:, None]], dim=1)
            e = emb(torch.tensor([oft_ids]))
            e[:, len(ids) : len(ids) + n_actions] = 0.0
            seq = torch.cat([e[:, :1], vision, e[:, 1:]], dim=1)
            n = seq.shape[1]
            full = torch.ones(1, 1, n, n, dtype=seq.dtype)  # 4-D all-ones: every token sees every token
            hidden = model.llm(inputs_embeds=seq, attention_mask=full, output_hidden_states=True).hidden_states[-1]
            num_patches = vision.shape[1]
            start = num_patches + num_prompt_tokens  # the 29871 position: the slice is shifted by one
            actions_hidden = hidden[:, start : start + n_actions].reshape(1, CHUNK, ACTION_DIM * model.dims.hidden)
            normalized = action_head.model(actions_hidden).reshape(CHUNK, ACTION_DIM).float().numpy()
        actions = unnormalize(normalized, st["action"], eps=1e-8)
        out.append({
            "instruction": instruction,
            "unnorm_key": key,
            "state": list(map(float, state)),
            "input_ids": ids,
            "normalized_proprio": proprio.tolist(),
            "proprio_token": ptok[0].tolist(),
            "action_slice": [start, start + n_actions],
            "seq_len": n,
            "normalized_action": normalized.tolist(),
            "action": actions.tolist(),
        })
    return out


# ---- a multi-head Llama on its own (the tiny checkpoints have one 128-wide head) -------------
def llama_case(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    gen = torch.Generator().manual_seed(7)
    cfg = LlamaConfig(
        vocab_size=96,
        hidden_size=256,
        intermediate_size=64,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=2,
        rms_norm_eps=1e-5,
        rope_theta=500.0,
        max_position_embeddings=64,
        tie_word_embeddings=False,
        attn_implementation="eager",
    )
    llm = LlamaForCausalLM(cfg).eval()
    randomize(llm, gen)
    with torch.no_grad():  # weaker token embeddings: the context, not the last token, decides
        llm.model.embed_tokens.weight *= 0.3
    round_bf16_(llm)
    save_file({k: v.to(torch.bfloat16).contiguous() for k, v in llm.state_dict().items()},
              os.path.join(out_dir, "model.safetensors"), metadata={"format": "pt"})
    d = cfg.to_diff_dict()  # what save_pretrained writes
    d.pop("transformers_version", None)
    write_json(os.path.join(out_dir, "config.json"), dict(sorted(d.items())))
    prompts = [[1, 17, 42, 5, 88], [1, 3, 9, 27, 81, 50, 60, 70, 11, 12, 13, 95]]
    cases = []
    for ids in prompts:
        with torch.no_grad():
            out = llm.generate(torch.tensor([ids]), max_new_tokens=5, do_sample=False, pad_token_id=0,
                               eos_token_id=None, return_dict_in_generate=True, output_scores=True)
        new = out.sequences[0, len(ids):].tolist()
        cases.append({"input_ids": ids, "generated": new, "step_logits": [s[0].float().tolist() for s in out.scores]})
    write_json(os.path.join(out_dir, "reference.json"), {"cases": cases})


# ---- main -----------------------------------------------------------------------------------
def main():
    rng = np.random.default_rng(2024)
    tok = build_tokenizer()
    cases_dir = os.path.join(OUT, "cases")
    os.makedirs(cases_dir, exist_ok=True)

    images = {
        "img0": rng.integers(0, 256, (IMG, IMG, 3), dtype=np.uint8),
        "img1": rng.integers(0, 256, (IMG, IMG, 3), dtype=np.uint8),
        "img2": rng.integers(0, 256, (200, 240, 3), dtype=np.uint8),  # not 224: resized, aspect not kept
        "img3": rng.integers(0, 256, (IMG, IMG, 3), dtype=np.uint8),
    }
    tensors = {name: torch.from_numpy(img) for name, img in images.items()}

    # OpenVLA: two datasets (one with the gripper mask off), three prompts of different lengths.
    mask = [True] * 6 + [False]
    ov_stats = {
        "bridge_tiny": {"action": stats(rng, ACTION_DIM, mask), "proprio": stats(rng, 7),
                        "num_transitions": 10, "num_trajectories": 2},
        "fractal_tiny": {"action": stats(rng, ACTION_DIM, [True] * 7), "proprio": stats(rng, 7),
                         "num_transitions": 12, "num_trajectories": 3},
    }
    openvla = Prismatic(seed=11)
    write_checkpoint(os.path.join(OUT, "openvla_tiny"), openvla, ov_stats, tok, shards=2)
    ov_items = [
        ("img0", "Pick up the black bowl and place it on the plate", "bridge_tiny"),
        ("img1", "close the microwave", "fractal_tiny"),
        ("img2", "put both the alphabet soup and the tomato sauce in the basket", "bridge_tiny"),
    ]
    ov = openvla_case(openvla, tok, [(images[i], t, k) for i, t, k in ov_items], ov_stats)

    # OFT: merged weights + L1 head + proprio projector, two cameras, dataset_statistics.json.
    oft = Prismatic(seed=12)
    gen = torch.Generator().manual_seed(13)
    action_head = L1RegressionActionHead(TINY.hidden, ACTION_DIM).eval()
    proprio_projector = ProprioProjector(TINY.hidden, PROPRIO_DIM).eval()
    randomize(action_head, gen)
    randomize(proprio_projector, gen)
    round_bf16_(action_head)
    oft_stats = {
        "libero_tiny_no_noops": {"action": stats(rng, ACTION_DIM, mask), "proprio": stats(rng, PROPRIO_DIM),
                                 "num_transitions": 20, "num_trajectories": 4},
    }
    stale = {"libero_tiny_no_noops": {"action": stats(rng, ACTION_DIM, mask), "proprio": stats(rng, PROPRIO_DIM),
                                      "num_transitions": 1, "num_trajectories": 1}}
    oft_dir = os.path.join(OUT, "oft_tiny")
    write_checkpoint(oft_dir, oft, stale, tok, shards=1)  # dataset_statistics.json overrides these
    write_json(os.path.join(oft_dir, "dataset_statistics.json"), oft_stats)
    write_oft_heads(oft_dir, action_head, proprio_projector, step=5)
    # The .pt keeps f32 values, but OFT's get_proprio_projector casts the module to bf16 before
    # load_state_dict, so the reference runs on the rounded ones.
    round_bf16_(proprio_projector)
    lo, hi = np.array(oft_stats["libero_tiny_no_noops"]["proprio"]["q01"]), np.array(
        oft_stats["libero_tiny_no_noops"]["proprio"]["q99"])
    states = [
        np.round(rng.uniform(lo, hi), 4).astype(np.float32),
        np.round(rng.uniform(lo - 0.5, hi + 0.5), 4).astype(np.float32),  # some dims clip to [-1, 1]
    ]
    oft_items = [
        (("img0", "img1"), states[0], "open the top drawer of the cabinet", "libero_tiny_no_noops"),
        (("img3", "img0"), states[1], "Turn on the stove and put the moka pot on it", "libero_tiny_no_noops"),
    ]
    of = oft_case(oft, action_head, proprio_projector, tok,
                  [([images[c] for c in cams], s, t, k) for cams, s, t, k in oft_items], oft_stats)

    for i, c in enumerate(ov):
        patches = c.pop("projected_patches")
        if i == 0:  # one item's intermediate is enough to tell the vision tower from the decoder
            tensors["openvla.0.projected_patches"] = patches.contiguous()
        tensors[f"openvla.{i}.logits_step0"] = c.pop("logits_step0").contiguous()
        c["image"] = ov_items[i][0]
    for i, c in enumerate(of):
        c["images"] = {"image": oft_items[i][0][0], "wrist_image": oft_items[i][0][1]}
    save_file(tensors, os.path.join(cases_dir, "cases.safetensors"))
    write_json(os.path.join(cases_dir, "cases.json"), {
        "openvla": {"model": "openvla_tiny", "items": ov},
        "oft": {"model": "oft_tiny", "items": of},
    })

    # The bf16 deploy path on the same checkpoints and inputs.
    bf16 = torch.bfloat16
    ov16 = openvla_case(openvla.to(bf16), tok, [(images[i], t, k) for i, t, k in ov_items], ov_stats)
    of16 = oft_case(oft.to(bf16), copy.deepcopy(action_head).to(bf16), copy.deepcopy(proprio_projector).to(bf16), tok,
                    [([images[c] for c in cams], s, t, k) for cams, s, t, k in oft_items], oft_stats)
    tensors16 = {}
    for i, c in enumerate(ov16):
        patches = c.pop("projected_patches")
        if i == 0:
            tensors16["openvla.0.projected_patches"] = patches.contiguous()
        tensors16[f"openvla.{i}.logits_step0"] = c.pop("logits_step0").contiguous()
        c["image"] = ov_items[i][0]
    for i, c in enumerate(of16):
        c["images"] = {"image": oft_items[i][0][0], "wrist_image": oft_items[i][0][1]}
    save_file(tensors16, os.path.join(cases_dir, "cases_bf16.safetensors"))
    write_json(os.path.join(cases_dir, "cases_bf16.json"), {
        "dtype": "bfloat16",
        "openvla": {"model": "openvla_tiny", "items": ov16},
        "oft": {"model": "oft_tiny", "items": of16},
    })

    # Pre-processing on its own: PIL bicubic resizes and the TF-style centre crop, on small images.
    pre = {}
    for name, (h, w, oh, ow) in {"down": (50, 60, 29, 37), "up": (20, 30, 41, 45), "mixed": (64, 20, 24, 48)}.items():
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        pre[f"resize.{name}.input"] = torch.from_numpy(img)
        pre[f"resize.{name}.output"] = torch.from_numpy(
            np.asarray(Image.fromarray(img).resize((ow, oh), Image.Resampling.BICUBIC)).copy())
    for name, (h, w, o) in {"square": (40, 40, 16), "wide": (30, 52, 24)}.items():
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        pre[f"crop.{name}.input"] = torch.from_numpy(img)
        pre[f"crop.{name}.output"] = torch.from_numpy(np.ascontiguousarray(tf_center_crop(img, out=o)))
    save_file(pre, os.path.join(cases_dir, "preprocess.safetensors"))

    llama_case(os.path.join(OUT, "llama_2head"))
    print("OpenVLA tokens:", [c["action_tokens"] for c in ov])
    print("OFT first actions:", [np.round(c["action"][0], 4).tolist() for c in of])
    print("OpenVLA bf16 tokens:", [c["action_tokens"] for c in ov16])
    print("OFT bf16 first actions:", [np.round(c["action"][0], 4).tolist() for c in of16])


if __name__ == "__main__":
    main()
