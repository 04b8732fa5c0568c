#!/usr/bin/env python3
"""Octo reference throughput (run by octo_bench.sh): jitted sample_actions of octo's Flax
modules on a checkpoint directory, timed after compilation. "uncached" feeds token ids (T5 runs
in every call, as OctoModel.sample_actions does); "cached" feeds precomputed T5 embeddings
(LanguageTokenizer's array path), the reference's equivalent of a4a's instruction cache.
Prints one JSON line per configuration."""

import argparse
import glob
import json
import os
import sys
import time
import types

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--octo-src", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    args = ap.parse_args()
    sys.path.insert(0, os.path.abspath(args.octo_src))
    sys.modules.setdefault("distrax", types.ModuleType("distrax"))
    import jax
    import jax.numpy as jnp
    from flax import serialization
    from octo.model.octo_module import OctoModule

    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.join(here, "..", "parity", "octo"))
    import make_fixtures  # the T5 configs served locally, as when the checkpoint was made

    model_dir = os.path.abspath(args.model)
    cfg = json.load(open(os.path.join(model_dir, "config.json")))
    ckpt = max(glob.glob(os.path.join(model_dir, "*", "default", "checkpoint")),
               key=lambda p: int(p.split(os.sep)[-3]))
    params = serialization.msgpack_restore(open(ckpt, "rb").read())
    import tempfile
    tmp = tempfile.mkdtemp()
    os.makedirs(os.path.join(tmp, "t5-base"))
    make_fixtures.write_json(os.path.join(tmp, "t5-base", "config.json"), make_fixtures.T5_BASE)
    os.chdir(tmp)
    module = OctoModule.create(**cfg["model"])
    sizes = cfg["dataset_kwargs"]["frame_transform_kwargs"]["resize_size"]

    @jax.jit
    def sample_actions(params, obs, tasks, rng):
        out = module.apply({"params": params}, obs, tasks, obs["timestep_pad_mask"], train=False,
                           method="octo_transformer")
        head = module.bind({"params": params}).heads["action"]
        return head.predict_action(out, train=False, rng=rng, embodiment_action_dim=7)

    @jax.jit
    def t5(params, lang):
        return module.apply({"params": params}, lang,
                            method=lambda m, l: m.octo_transformer.task_tokenizers["language"].hf_model(**l)
                            .last_hidden_state)

    for batch in args.batches:
        rng = np.random.RandomState(0)
        obs = {"timestep_pad_mask": np.ones((batch, 2), bool), "pad_mask_dict": {}}
        tasks = {"pad_mask_dict": {"language_instruction": np.ones(batch, bool)}}
        for cam, (h, w) in sizes.items():
            obs[f"image_{cam}"] = rng.randint(0, 256, (batch, 2, h, w, 3)).astype(np.uint8)
            obs["pad_mask_dict"][f"image_{cam}"] = np.ones((batch, 2), bool)
            tasks[f"image_{cam}"] = np.zeros((batch, h, w, 3), np.uint8)
            tasks["pad_mask_dict"][f"image_{cam}"] = np.zeros(batch, bool)
        ids = np.zeros((batch, 16), np.int32)
        ids[:, :6] = [4, 5, 6, 7, 8, 1]
        lang = {"input_ids": ids, "attention_mask": (ids > 0).astype(np.int32) | (np.arange(16) < 6)}
        for mode in ("cached", "uncached"):
            t = dict(tasks)
            t["language_instruction"] = np.asarray(t5(params, lang)) if mode == "cached" else lang
            key = jax.random.PRNGKey(0)
            t0 = time.perf_counter()
            jax.block_until_ready(sample_actions(params, obs, t, key))
            compile_s = time.perf_counter() - t0
            jax.block_until_ready(sample_actions(params, obs, t, key))
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(args.iters):
                jax.block_until_ready(sample_actions(params, obs, t, jax.random.PRNGKey(i)))
            secs = (time.perf_counter() - t0) / args.iters
            cpu = (time.process_time() - c0) / args.iters
            print(json.dumps({"impl": "jax", "batch": batch, "t5": mode, "iters": args.iters,
                              "ms_per_call": round(secs * 1e3, 1), "calls_per_s": round(1 / secs, 3),
                              "cpu_ms_per_call": round(cpu * 1e3),
                              "first_call_s": round(compile_s, 1)}), flush=True)


if __name__ == "__main__":
    main()
