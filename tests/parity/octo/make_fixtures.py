#!/usr/bin/env python3
"""Octo parity fixtures from the reference implementation (octo's Flax modules, JAX on CPU).

Run through make_fixtures.sh, which makes the pinned virtualenv. Writes, under --out:

  octo_tiny/                 a tiny random checkpoint in the published directory layout:
                             config.json, dataset_statistics.json, example_batch.msgpack,
                             tokenizer.json (a tiny T5-style Unigram tokenizer) and
                             <step>/default/checkpoint (the Flax msgpack parameter tree)
  cases/<name>.inputs.safetensors    a batch in the offline runner's format (batch_io)
  cases/<name>.expected.safetensors  what the reference computed for it
  octo_small_1_5_params.tsv  path, shape and dtype of every leaf of octo-small-1.5 (eval_shape)
  octo_small_1_5_config.json the model part of octo-small-1.5's config.json

`bench --dir DIR` instead writes an octo-small-1.5-sized random checkpoint for tests/bench/.

Only octo's model modules are imported (not octo_model.py, which pulls in TensorFlow); the
sampling code mirrors OctoModel.sample_actions line for line and is jitted like it.
"""

import argparse
import json
import os
import sys
import tempfile
import types
from functools import partial

import numpy as np

OCTO_COMMIT = "241fb3514b7c40957a86d869fecb7c7fc353f540"
WINDOW = 2
TEXT_TOKENS = 16
TINY_STEP = 5000
REAL_STEP = 300000

T5_BASE = {
    "architectures": ["T5ForConditionalGeneration"], "d_ff": 3072, "d_kv": 64, "d_model": 768,
    "decoder_start_token_id": 0, "dropout_rate": 0.1, "eos_token_id": 1, "feed_forward_proj": "relu",
    "initializer_factor": 1.0, "is_encoder_decoder": True, "layer_norm_epsilon": 1e-06, "model_type": "t5",
    "n_positions": 512, "num_decoder_layers": 12, "num_heads": 12, "num_layers": 12, "pad_token_id": 0,
    "relative_attention_max_distance": 128, "relative_attention_num_buckets": 32, "vocab_size": 32128,
}
TINY_T5 = dict(T5_BASE, d_ff=64, d_kv=8, d_model=32, num_heads=4, num_layers=2, num_decoder_layers=2, vocab_size=64)

# Words of the tiny tokenizer; anything else falls back to single characters.
WORDS = ["pick", "up", "the", "fork", "put", "spoon", "on", "plate", "open", "close", "drawer", "red",
         "block", "into", "bowl", "move", "left", "of", "and", "then"]


def spec(module, name, **kwargs):
    return {"module": module, "name": name, "args": [], "kwargs": kwargs}


def model_config(size):
    """The `model` block of config.json: octo-small-1.5 as released, or a tiny version of it."""
    tiny = size == "tiny"
    stem = spec("octo.model.components.vit_encoders", "SmallStem16",
                **({"features": [32, 32, 32, 32], "num_features": 64} if tiny else {}))
    obs = {
        cam: spec("octo.model.components.tokenizers", "ImageTokenizer", obs_stack_keys=[f"image_{cam}"],
                  task_stack_keys=[f"image_{cam}"], encoder=stem)
        for cam in ("primary", "wrist")
    }
    head_kwargs = dict(readout_key="readout_action", use_map=False, action_horizon=4, action_dim=7,
                       n_diffusion_samples=1, dropout_rate=0.0)
    if tiny:
        head_kwargs["hidden_dim"] = 64
    return {
        "observation_tokenizers": obs,
        "task_tokenizers": {"language": spec("octo.model.components.tokenizers", "LanguageTokenizer",
                                             encoder="tiny-t5" if tiny else "t5-base", finetune_encoder=False)},
        "heads": {"action": spec("octo.model.components.action_heads", "DiffusionActionHead", **head_kwargs)},
        "readouts": {"action": 1},
        "token_embedding_size": 32 if tiny else 384,
        "transformer_kwargs": {"num_layers": 2 if tiny else 12, "mlp_dim": 64 if tiny else 1536,
                               "num_attention_heads": 2 if tiny else 6, "dropout_rate": 0.0,
                               "attention_dropout_rate": 0.0, "add_position_embedding": False},
        "max_horizon": 10,
        "repeat_task_tokens": True,
        "use_correct_attention": True,
    }


def full_config(size):
    """config.json as save_pretrained writes it, reduced to the keys inference reads."""
    tiny = size == "tiny"
    sizes = {"primary": [64, 64], "wrist": [32, 32]} if tiny else {"primary": [256, 256], "wrist": [128, 128]}
    return {
        "model": model_config(size),
        "window_size": WINDOW,
        "text_processor": spec("octo.data.utils.text_processing", "HFTokenizer",
                               tokenizer_name="tiny-t5" if tiny else "t5-base", encode_with_model=False,
                               tokenizer_kwargs={"max_length": TEXT_TOKENS, "padding": "max_length",
                                                 "truncation": True, "return_tensors": "np"}),
        "dataset_kwargs": {
            "action_proprio_normalization_type": "normal",
            "frame_transform_kwargs": {"resize_size": sizes},
            "traj_transform_kwargs": {"window_size": WINDOW, "action_horizon": 4},
        },
    }


def import_octo(src):
    sys.path.insert(0, os.path.abspath(src))
    # distrax is only used by DiscreteActionHead; the released models do not use it.
    sys.modules.setdefault("distrax", types.ModuleType("distrax"))
    from octo.model.octo_module import OctoModule
    return OctoModule


def build_tokenizer(path):
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors
    pieces = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0), ("\u2581", -2.0)]
    pieces += [("\u2581" + w, -3.0 - 0.01 * i) for i, w in enumerate(WORDS)]
    pieces += [(c, -8.0) for c in "abcdefghijklmnopqrstuvwxyz"]
    pieces += [("\u2581" + c, -8.5) for c in "abcdefghijklmn"]
    assert len(pieces) <= TINY_T5["vocab_size"]
    tok = Tokenizer(models.Unigram(pieces, unk_id=2, byte_fallback=False))
    tok.normalizer = normalizers.Sequence([normalizers.Replace(Regex(" {2,}"), " ")])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", pair="$A </s> $B </s>",
                                                       special_tokens=[("</s>", 1)])
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.add_special_tokens(["<pad>", "</s>", "<unk>"])
    tok.save(path)
    from transformers import PreTrainedTokenizerFast
    return PreTrainedTokenizerFast(tokenizer_file=path, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")


def example_batch(cfg, batch=1):
    sizes = cfg["dataset_kwargs"]["frame_transform_kwargs"]["resize_size"]
    obs, task = {"pad_mask_dict": {}}, {"pad_mask_dict": {}}
    for cam, (h, w) in sizes.items():
        obs[f"image_{cam}"] = np.zeros((batch, WINDOW, h, w, 3), np.uint8)
        obs["pad_mask_dict"][f"image_{cam}"] = np.ones((batch, WINDOW), bool)
        task[f"image_{cam}"] = np.zeros((batch, h, w, 3), np.uint8)
        task["pad_mask_dict"][f"image_{cam}"] = np.zeros((batch,), bool)
    obs["timestep_pad_mask"] = np.ones((batch, WINDOW), bool)
    task["language_instruction"] = {"input_ids": np.zeros((batch, TEXT_TOKENS), np.int32),
                                    "attention_mask": np.ones((batch, TEXT_TOKENS), np.int32)}
    task["pad_mask_dict"]["language_instruction"] = np.ones((batch,), bool)
    return obs, task


def flatten(tree, prefix=()):
    for k in sorted(tree):
        v = tree[k]
        if isinstance(v, dict) or hasattr(v, "items"):
            yield from flatten(dict(v), prefix + (str(k),))
        else:
            yield prefix + (str(k),), v


def init_params(module, cfg, seed):
    import jax
    obs, task = example_batch(cfg)
    params = module.init(jax.random.PRNGKey(seed), obs, task, obs["timestep_pad_mask"], train=False)["params"]
    params = jax.tree_util.tree_map(np.asarray, jax.device_get(params))
    # Zero biases and unit norm scales would hide a forgotten bias or scale: perturb every leaf.
    rng = np.random.RandomState(seed)

    def perturb(tree):
        out = {}
        for k in sorted(tree):
            v = tree[k]
            if isinstance(v, dict) or hasattr(v, "items"):
                out[k] = perturb(dict(v))
            else:
                out[k] = (v + rng.normal(0.0, 0.05, v.shape)).astype(np.float32)
        return out

    return perturb(params)


def denoiser_like(params, scale=4.0):
    """Random score networks predict eps far from the noise, so every action ends clipped at
    +-max_action and the comparison would be blind. Route x_t through an exact linear path
    (swish(u) - swish(-u) = u) so that eps ~ x_t plus an embedding-dependent term, as in a
    trained model; everything else stays random."""
    net = params["heads_action"]["diffusion_model"]["reverse_network"]
    k0 = net["Dense_0"]["kernel"]
    n_in, n_act = k0.shape[0], net["Dense_1"]["kernel"].shape[1]
    assert k0.shape[1] >= 2 * n_act + 4
    k0[:, : 2 * n_act] *= 0.1
    for j in range(n_act):
        k0[n_in - n_act + j, j] += scale
        k0[n_in - n_act + j, n_act + j] -= scale
    k1 = net["Dense_1"]["kernel"]
    k1[: 2 * n_act] = 0.0
    for j in range(n_act):
        k1[j, j] = 1.0 / scale
        k1[n_act + j, j] = -1.0 / scale
    for name, block in net.items():
        if name.startswith("MLPResNetBlock"):
            block["Dense_1"]["kernel"] *= 0.2
    return params


def write_checkpoint(params, directory, step):
    from flax import serialization
    path = os.path.join(directory, str(step), "default")
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "checkpoint"), "wb") as f:
        f.write(serialization.msgpack_serialize(params))


def dataset_statistics(rng):
    def stats(dim, mask):
        mean = rng.normal(0.0, 0.3, dim)
        std = rng.uniform(0.5, 2.0, dim)
        s = {"mean": mean, "std": std, "max": mean + 3 * std, "min": mean - 3 * std,
             "p99": mean + 2.5 * std, "p01": mean - 2.5 * std}
        s = {k: [float(np.float32(x)) for x in v] for k, v in s.items()}
        if mask is not None:
            s["mask"] = mask
        return s

    return {
        "bridge_dataset": {"action": stats(7, [True] * 6 + [False]), "proprio": stats(7, None),
                           "num_transitions": 1000, "num_trajectories": 10},
        "no_mask_dataset": {"action": stats(7, None), "num_transitions": 500, "num_trajectories": 5},
        "six_dof_dataset": {"action": stats(6, [True] * 6), "num_transitions": 200, "num_trajectories": 2},
    }


# name, instructions (None = goal only), goal cameras, cameras, history per sample,
# wrist masked in the history frame, seed, unnorm key, diffusion steps
CASES = [
    ("lang_single", ["pick up the fork"], (), ("primary", "wrist"), [False], False, 0, "bridge_dataset", 20),
    ("lang_batch", ["put the spoon on the plate", "pick up the fork", "put the spoon on the plate"], (),
     ("primary", "wrist"), [True, False, True], False, 1, "bridge_dataset", 20),
    ("primary_only", ["move the red block into the bowl and then put the fork left of the plate", "open the drawer"],
     (), ("primary",), [True, True], False, 2, "no_mask_dataset", 20),
    ("goal_only", None, ("primary", "wrist"), ("primary", "wrist"), [True], False, 3, "six_dof_dataset", 20),
    ("steps10", ["close the drawer"], (), ("primary", "wrist"), [False], False, 4, "bridge_dataset", 10),
    ("wrist_masked_history", ["pick up the red block"], ("primary",), ("primary", "wrist"), [True], True, 5,
     "bridge_dataset", 20),
]


def make_cases(OctoModule, cfg, params, tokenizer, stats, out_dir):
    import jax
    import jax.numpy as jnp
    from safetensors.numpy import save_file

    sizes = cfg["dataset_kwargs"]["frame_transform_kwargs"]["resize_size"]
    modules = {}

    def module_for(steps):
        if steps not in modules:
            mc = json.loads(json.dumps(cfg["model"]))
            mc["heads"]["action"]["kwargs"]["diffusion_steps"] = steps
            modules[steps] = OctoModule.create(**mc)
        return modules[steps]

    @partial(jax.jit, static_argnames=("steps", "ead"))
    def sample_actions(params, obs, tasks, rng, mean, std, mask, steps, ead):
        # OctoModel.sample_actions (octo_model.py), NORMAL un-normalisation.
        module = module_for(steps)
        out = module.apply({"params": params}, obs, tasks, obs["timestep_pad_mask"], train=False,
                           method="octo_transformer")
        head = module.bind({"params": params}).heads["action"]
        action = head.predict_action(out, train=False, rng=rng, embodiment_action_dim=ead)
        normalized = action
        action = action[..., : len(mask)]
        action = jnp.where(mask, action * std + mean, action)
        # The score network alone at the first reverse step, on x_T (no clipping involved).
        _, k = jax.random.split(rng)
        x_t = jax.random.normal(k, (*out["readout_action"].tokens.shape[:2], 28))
        t = jnp.full((*x_t.shape[:-1], 1), steps - 1)
        eps = head(out, time=t, noisy_actions=x_t, train=False)
        return out["readout_action"].tokens, normalized, action, eps[:, -1]

    def t5_hidden(params, lang):
        return module_for(20).apply(
            {"params": params}, lang,
            method=lambda m, l: m.octo_transformer.task_tokenizers["language"].hf_model(**l).last_hidden_state)

    def attention_mask(params, obs, tasks):
        _, state = module_for(20).apply({"params": params}, obs, tasks, obs["timestep_pad_mask"], train=False,
                                        method="octo_transformer", mutable=["intermediates"])
        (m,) = state["intermediates"]["octo_transformer"]["BlockTransformer_0"]["attention_mask"]
        return np.asarray(m)[:, 0]

    os.makedirs(out_dir, exist_ok=True)
    for name, texts, goals, cams, history, wrist_masked, seed, key, steps in CASES:
        rng = np.random.RandomState(100 + seed)
        batch = len(history)
        obs = {"pad_mask_dict": {}}
        inputs = {}
        tsm = np.array([[h, True] for h in history], bool)
        for cam in cams:
            h, w = sizes[cam]
            cur = rng.randint(0, 256, (batch, h, w, 3)).astype(np.uint8)
            past = rng.randint(0, 256, (batch, h, w, 3)).astype(np.uint8)
            # HistoryWrapper repeats the first frame where there is no history; it is masked anyway.
            past = np.where(tsm[:, 0, None, None, None], past, cur)
            frame_mask = np.ones((batch, WINDOW), bool)
            if cam == "wrist" and wrist_masked:
                past[:] = 0
                frame_mask[:, 0] = False
            obs[f"image_{cam}"] = np.stack([past, cur], axis=1)
            obs["pad_mask_dict"][f"image_{cam}"] = frame_mask
            inputs[f"observation.images.{cam}"] = cur
            if not (cam == "wrist" and wrist_masked):
                inputs[f"history.0.observation.images.{cam}"] = np.where(tsm[:, 0, None, None, None], past, 0)
        obs["timestep_pad_mask"] = tsm
        inputs["history.0.valid"] = tsm[:, 0].astype(np.uint8)

        tasks = {"pad_mask_dict": {}}
        for cam in cams:
            h, w = sizes[cam]
            if cam in goals:
                g = rng.randint(0, 256, (batch, h, w, 3)).astype(np.uint8)
                inputs[f"observation.images.goal_{cam}"] = g
            else:
                g = np.zeros((batch, h, w, 3), np.uint8)
            tasks[f"image_{cam}"] = g
            tasks["pad_mask_dict"][f"image_{cam}"] = np.full((batch,), cam in goals)
        enc = tokenizer(texts if texts is not None else [""] * batch, max_length=TEXT_TOKENS, padding="max_length",
                        truncation=True, return_tensors="np")
        lang = {"input_ids": enc["input_ids"].astype(np.int32), "attention_mask": enc["attention_mask"].astype(np.int32)}
        tasks["language_instruction"] = lang
        tasks["pad_mask_dict"]["language_instruction"] = np.full((batch,), texts is not None)

        st = stats[key]["action"]
        mean = np.array(st["mean"])
        std = np.array(st["std"])
        mask = np.array(st.get("mask", [True] * len(st["mean"])))
        prng = jax.random.PRNGKey(seed)
        readout, normalized, action, eps = sample_actions(params, obs, tasks, prng, mean, std, mask, steps=steps,
                                                     ead=len(mean))

        # Replay predict_action's draws: one split + normal for x_T, then one per step.
        draws = []
        r = prng
        for _ in range(steps + 1):
            r, k = jax.random.split(r)
            draws.append(np.asarray(jax.random.normal(k, (batch, WINDOW, 28))))
        noise = np.stack(draws, axis=1)[:, :, -1, :].reshape(batch, steps + 1, 4, 7)
        inputs["noise"] = noise.astype(np.float32)

        metadata = {"task": json.dumps(texts)} if texts is not None else None
        save_file(inputs, os.path.join(out_dir, f"{name}.inputs.safetensors"), metadata=metadata)
        expected = {
            "action": np.asarray(action, np.float32),
            "action_normalized": np.asarray(normalized, np.float32),
            "readout": np.asarray(readout, np.float32)[:, -1, 0],
            "eps_first_step": np.asarray(eps, np.float32).reshape(batch, 4, 7),
            "t5_hidden": np.asarray(t5_hidden(params, lang), np.float32),
            "attention_mask": attention_mask(params, obs, tasks).astype(np.uint8),
            "input_ids": enc["input_ids"].astype(np.int64),
            "input_mask": enc["attention_mask"].astype(np.uint8),
        }
        save_file(expected, os.path.join(out_dir, f"{name}.expected.safetensors"),
                  # One metadata key: safetensors writes several in hash order, breaking reproducibility.
                  metadata={"case": json.dumps({"unnorm_key": key, "num_steps": steps, "octo_commit": OCTO_COMMIT},
                                               sort_keys=True)})
        print(f"{name}: batch {batch}, L {expected['attention_mask'].shape[-1]}, "
              f"clipped {np.mean(np.abs(expected['action_normalized']) >= 4.999):.2f}")


def write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.write("\n")


def write_model_dir(OctoModule, size, directory, seed, tokenizer_dir):
    cfg = full_config(size)
    os.makedirs(directory, exist_ok=True)
    write_json(os.path.join(directory, "config.json"), cfg)
    module = OctoModule.create(**cfg["model"])
    params = init_params(module, cfg, seed)
    if size == "tiny":
        params = denoiser_like(params)
    write_checkpoint(params, directory, TINY_STEP if size == "tiny" else REAL_STEP)
    stats = dataset_statistics(np.random.RandomState(seed))
    write_json(os.path.join(directory, "dataset_statistics.json"), stats)
    from flax import serialization
    obs, task = example_batch(cfg)
    with open(os.path.join(directory, "example_batch.msgpack"), "wb") as f:
        f.write(serialization.msgpack_serialize({"observation": obs, "task": task}))
    tokenizer = build_tokenizer(os.path.join(tokenizer_dir, "tokenizer.json"))
    return cfg, module, params, stats, tokenizer


def param_tsv(OctoModule, path):
    import jax
    cfg = full_config("small")
    module = OctoModule.create(**cfg["model"])
    obs, task = example_batch(cfg)
    shapes = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), obs, task, obs["timestep_pad_mask"],
                                                train=False))["params"]
    rows = [("/".join(p), ",".join(str(d) for d in v.shape), str(v.dtype)) for p, v in flatten(shapes)]
    with open(path, "w") as f:
        f.write("# octo-small-1.5 parameter tree (flax eval_shape of the released config): path, shape, dtype\n")
        for r in rows:
            f.write("\t".join(r) + "\n")
    write_json(path.replace("_params.tsv", "_config.json"), cfg)
    n = sum(int(np.prod([int(d) for d in r[1].split(",")])) for r in rows)
    print(f"{path}: {len(rows)} leaves, {n:,} parameters")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--octo-src", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("command", nargs="?", default="fixtures", choices=["fixtures", "bench"])
    ap.add_argument("--dir", help="bench: where to write the real-size random checkpoint")
    args = ap.parse_args()
    OctoModule = import_octo(args.octo_src)
    out = os.path.abspath(args.out)
    bench_dir = os.path.abspath(args.dir) if args.dir else None
    with tempfile.TemporaryDirectory() as tmp:
        # LanguageTokenizer calls AutoConfig.from_pretrained(encoder): serve the configs locally.
        for name, conf in (("tiny-t5", TINY_T5), ("t5-base", T5_BASE)):
            os.makedirs(os.path.join(tmp, name))
            write_json(os.path.join(tmp, name, "config.json"), conf)
        os.chdir(tmp)
        if args.command == "bench":
            if bench_dir is None:
                ap.error("bench needs --dir")
            write_model_dir(OctoModule, "small", bench_dir, 7, bench_dir)
            print(f"wrote {bench_dir}")
            return
        model_dir = os.path.join(out, "octo_tiny")
        cfg, module, params, stats, tokenizer = write_model_dir(OctoModule, "tiny", model_dir, 0, model_dir)
        make_cases(OctoModule, cfg, params, tokenizer, stats, os.path.join(out, "cases"))
        param_tsv(OctoModule, os.path.join(out, "octo_small_1_5_params.tsv"))


if __name__ == "__main__":
    main()
