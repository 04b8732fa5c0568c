#!/usr/bin/env python3
"""π0 / π0.5 CPU benchmark: a4a (release build) against lerobot 0.6.1 `predict_action_chunk` in
PyTorch F32, same checkpoint, same inputs, same thread count, in one run.

    python bench.py --a4a target/release/a4a-server --out bench-data/pi0 [--threads 2]

Runs the committed tiny checkpoints (`--sizes tiny`) and builds (once, into --out, never
committed) their twins at "small" size, about 50M parameters (`--sizes small`): SigLIP 6x432 (6 heads of 72), Gemma 6x512, expert 6x256 (8x256 heads, one KV
head), vocabulary of the tiny tokenizer. Times, per model and batch size:
  lerobot  preprocessor + predict_action_chunk(noise) + postprocessor
  a4a      `a4a-server bench` (prepare + forward of the same batch file)
and prints median seconds and the ratio a4a / lerobot; then a4a with 1 and 10 Euler steps.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "parity", "pi0"))
import make_fixtures as fx  # noqa: E402  (the size patches and tiny-checkpoint builders)

SMALL = dict(
    vision=dict(hidden_size=432, intermediate_size=1728, num_hidden_layers=6, num_attention_heads=6),
    vlm=dict(width=512, depth=6, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=256),
    expert=dict(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=256),
)
TASKS = ["pick up the black bowl between the plate and the ramekin and place it on the plate",
         "put the cream cheese in the bowl", "open the top drawer of the cabinet", "turn on the stove",
         "push the plate to the front of the stove", "stack the blocks", "close the microwave",
         "put the bowl on the plate"]


def build(kind, out):
    d = os.path.join(out, f"{kind}_small")
    if not os.path.exists(os.path.join(d, "model.safetensors")):
        tok = fx.build_tokenizer()
        fx.SIZES["vocab"] = tok.get_vocab_size()
        fx.make_policy(kind, SMALL, d, 7, tok, bf16_exact=False)
    return d


def inputs(out, batch):
    path = os.path.join(out, f"in_b{batch}.safetensors")
    g = torch.Generator().manual_seed(batch)
    cams = {k: fx.rand_images(g, batch, 256, 256) for k in fx.CAMERAS}
    state = torch.randn(batch, fx.STATE_DIM, generator=g)
    noise = torch.randn(batch, 50, 32, generator=g)
    tasks = [TASKS[i % len(TASKS)] for i in range(batch)]
    from safetensors.torch import save_file

    save_file({**cams, "observation.state": state, "noise": noise}, path, metadata={"task": json.dumps(tasks)})
    return path, cams, state, noise, tasks


def time_lerobot(kind, sizes, model_dir, cams, state, noise, tasks, iters, warmup):
    fx.SIZES["vocab"] = fx.build_tokenizer().get_vocab_size()
    policy = fx.load_policy(kind, sizes, model_dir)
    real = fx.tokenizer_processor.AutoTokenizer
    fx.tokenizer_processor.AutoTokenizer = fx._FixedTokenizer
    fx._FixedTokenizer.tokenizer = fx.PreTrainedTokenizerFast(
        tokenizer_file=os.path.join(model_dir, "tokenizer.json"), bos_token="<bos>", eos_token="<eos>",
        pad_token="<pad>", unk_token="<unk>")
    try:
        pre = fx.PolicyProcessorPipeline.from_pretrained(model_dir, config_filename="policy_preprocessor.json")
        post = fx.PolicyProcessorPipeline.from_pretrained(
            model_dir, config_filename="policy_postprocessor.json",
            to_transition=fx.policy_action_to_transition, to_output=fx.transition_to_policy_action)
    finally:
        fx.tokenizer_processor.AutoTokenizer = real
    raw = {k: fx.as_lerobot_image(v) for k, v in cams.items()}
    times = []
    with torch.inference_mode():
        for i in range(warmup + iters):
            t0 = time.perf_counter()
            batch = pre({**raw, "observation.state": state.clone(), "task": list(tasks)})
            post(policy.predict_action_chunk(batch, noise=noise))
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_a4a(exe, model_dir, path, iters, warmup, threads, num_steps=None):
    cmd = [exe, "bench", "--model", model_dir, "--inputs", path, "--iters", str(iters), "--warmup", str(warmup)]
    if num_steps is not None:
        cmd += ["--num-steps", str(num_steps)]
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), RUST_LOG="warn")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])["median_s"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--a4a", required=True, help="path of the release a4a-server binary")
    ap.add_argument("--out", required=True, help="directory for generated checkpoints and inputs")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--kinds", default="pi0,pi05")
    ap.add_argument("--sizes", default="tiny,small", help="tiny = the committed fixtures, small = ~50M")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    torch.set_num_threads(a.threads)
    print(f"threads {a.threads}, iters {a.iters} (+{a.warmup} warm-up), load {os.getloadavg()}")
    print(f"{'model':<6} {'size':<5} {'batch':>5} {'lerobot s':>10} {'a4a s':>8} {'a4a/lerobot':>12}")
    fixtures = os.path.join(HERE, "..", "..", "..", "fixtures", "pi0")
    for size in a.sizes.split(","):
        for kind in a.kinds.split(","):
            if size == "tiny":
                d, sizes = os.path.join(fixtures, f"{kind}_tiny"), fx.MAIN
            else:
                d, sizes = build(kind, a.out), SMALL
            for b in map(int, a.batches.split(",")):
                path, cams, state, noise, tasks = inputs(a.out, b)
                t_ref = time_lerobot(kind, sizes, d, cams, state, noise, tasks, a.iters, a.warmup)
                t_a4a = time_a4a(a.a4a, d, path, a.iters, a.warmup, a.threads)
                print(f"{kind:<6} {size:<5} {b:>5} {t_ref:>10.3f} {t_a4a:>8.3f} {t_a4a / t_ref:>12.2f}", flush=True)
            path = inputs(a.out, 1)[0]
            t1 = time_a4a(a.a4a, d, path, a.iters, a.warmup, a.threads, num_steps=1)
            t10 = time_a4a(a.a4a, d, path, a.iters, a.warmup, a.threads, num_steps=10)
            print(f"{kind:<6} {size:<5} a4a batch 1: 1 step {t1:.3f} s, 10 steps {t10:.3f} s, ratio {t10 / t1:.2f}",
                  flush=True)
    print(f"load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
