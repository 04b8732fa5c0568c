#!/usr/bin/env python3
"""Helper of real_size.sh (π0 / π0.5 at real size, a4a against lerobot 0.6.1): runs in the
reference virtualenv of tests/parity/pi0/requirements.txt.

    real_size.py inputs OUT_DIR BATCH...          batch files, the format of bench.py
    real_size.py lerobot --kind K --model DIR --inputs IN [--dtype bfloat16] [--iters N]
                 [--warmup N] [--threads N] [--actions OUT]
                                                  one JSON line: load s, peak RSS, s per chunk
    real_size.py lerobot ... --pairs N --a4a 'CMD'
                                                  interleaved: after the load, N rounds of one
                                                  lerobot chunk then CMD (an `a4a-server bench`
                                                  line), one JSON line per round and a summary
    real_size.py compare A B                      max |Δ| of `action` in two safetensors files
    real_size.py tag K=V... < JSON                adds fields to a4a-server bench's JSON line
    real_size.py table RESULTS.jsonl --model DIR [--peak-gflops G]
                                                  the table of one run

The lerobot side times what bench.py times: preprocessor (tokenizer, normaliser) ->
predict_action_chunk(noise=...) -> postprocessor under torch.inference_mode(), the policy loaded
with the config's `dtype` set (bfloat16: lerobot's mixed layout, Gemma + expert in BF16, vision
tower, projector and norms in F32). The median is the upper one for an even count, as
`a4a-server bench` reports it (with 2 iterations: the slower). Load time is from_pretrained plus both processor pipelines;
peak RSS is ru_maxrss, after the load and at the end.

`--pairs` is for hosts whose speed drifts by tens of percent over minutes (shared vCPUs): two
processes run one after the other cannot be compared there, so the loaded policy alternates with
the a4a command round by round and each round's ratio compares chunks run seconds apart. The
policy stays loaded (the construction's F32 memory handed back with malloc_trim) while the a4a
process loads and runs: both fit at once on a 24 GB host, which two constructions would not.
"""
import argparse
import json
import math
import os
import resource
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))

# FLOPs per chunk, from the published sizes (lerobot's gemma_2b / gemma_300m / SigLIP So400m/14).
SIGLIP = dict(tokens=256, width=1152, mlp=4304, depth=27, patch_in=3 * 14 * 14)
GEMMA = dict(width=2048, q=8 * 256, kv=256, mlp=16384, depth=18)
EXPERT = dict(width=1024, q=8 * 256, kv=256, mlp=4096, depth=18)
PROMPT = {"pi0": 48, "pi05": 200}  # lerobot pads every prompt to tokenizer_max_length
CHUNK, STEPS, ACTION_DIM = 50, 10, 32

FLOPS_FORMULA = """\
FLOPs per chunk = 2 x multiply-adds of the GEMMs and attention products, per sample:
  SigLIP, per camera: N=256, D=1152, F=4304, 27 layers:
      27 (2N(4D^2 + 2DF) + 4N^2 D) + 2N*588*D (patches) + 2N*D*2048 (projector)
  prefix (PaliGemma Gemma 2B), T = cameras*256 + prompt (48 π0, 200 π0.5), W=2048, F=16384:
      18 (2T(2048W + 2*256W + 2048W + 3WF) + 4T^2*2048)
  10 denoising steps (expert), Ts = 51 (π0: state + 50 actions) or 50 (π0.5), W=1024, F=4096:
      10 * [18 (2Ts(2048W + 2*256W + 2048W + 3WF) + 4Ts(T + Ts)*2048) + time/action MLPs]
  π0, two cameras: 0.44 + 2.27 + 0.37 = 3.07 TFLOP per sample (a4a pads prompts only to the
  batch's longest and skips the last layer's attention and MLP, so it does a little less)."""


def flops_per_sample(kind, cameras=2):
    s, g, e = SIGLIP, GEMMA, EXPERT
    n, d = s["tokens"], s["width"]
    siglip = s["depth"] * (2 * n * (4 * d * d + 2 * d * s["mlp"]) + 4 * n * n * d)
    siglip += 2 * n * s["patch_in"] * d + 2 * n * d * g["width"]
    t = cameras * n + PROMPT[kind]

    def layer(m, p, ctx):
        w = p["width"]
        proj = w * p["q"] + 2 * w * p["kv"] + p["q"] * w + 3 * w * p["mlp"]
        return p["depth"] * (2 * m * proj + 4 * m * ctx * p["q"])

    prefix = layer(t, g, t)
    ts = CHUNK + (1 if kind == "pi0" else 0)
    w = EXPERT["width"]
    heads = 2 * ts * (ACTION_DIM * w + 2 * w * w + w * w + w * ACTION_DIM)
    step = layer(ts, e, t + ts) + heads
    return cameras * siglip + prefix + STEPS * step


def cmd_inputs(a):
    sys.path.insert(0, HERE)
    import bench  # noqa: E402  (imports the parity helpers; needs the reference venv)

    for b in a.batch:
        print(bench.inputs(a.out, b)[0])


def read_inputs(path):
    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file

    ins = load_file(path)
    with safe_open(path, "pt") as f:
        tasks = json.loads((f.metadata() or {})["task"])
    cams = {k: v for k, v in ins.items() if k.startswith("observation.images.")}
    return cams, ins["observation.state"], ins["noise"].to(torch.float32), tasks


def cmd_lerobot(a):
    t_import = time.perf_counter()
    import torch

    sys.path.insert(0, os.path.join(HERE, "..", "..", "parity", "pi0"))
    import make_bf16_cases as mb  # noqa: E402  (processor loading with the fixed tokenizer)
    import make_fixtures as fx  # noqa: E402
    from lerobot.configs.policies import PreTrainedConfig
    from safetensors import safe_open
    from safetensors.torch import save_file

    torch.set_num_threads(a.threads)  # make_fixtures sets 1 on import
    import_s = time.perf_counter() - t_import
    fx.SIZES["cfg"] = None  # real sizes: the size patches step aside
    _, Policy, _ = fx.kind_classes(a.kind)

    t0 = time.perf_counter()
    cfg = PreTrainedConfig.from_pretrained(a.model)
    cfg.dtype = a.dtype
    policy = Policy.from_pretrained(a.model, config=cfg).eval()
    pre, post = mb.processors(a.model)
    load_s = time.perf_counter() - t0
    load_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    # lerobot returns an unloaded model when it cannot read the weights: check a few.
    params = dict(policy.named_parameters())
    with safe_open(os.path.join(a.model, "model.safetensors"), "pt") as f:
        keys = list(f.keys())
        for key in keys[:: max(1, len(keys) // 8)]:
            p = params[key]
            assert torch.equal(p.detach(), f.get_tensor(key).to(p.dtype)), f"{key} was not loaded"
    dtypes = sorted({str(p.dtype).removeprefix("torch.") for p in params.values()})

    cams, state, noise, tasks = read_inputs(a.inputs)
    raw = {k: fx.as_lerobot_image(v) for k, v in cams.items()}
    times, actions = [], None
    with torch.inference_mode():
        for i in range(a.warmup + a.iters):
            t = time.perf_counter()
            batch = pre({**raw, "observation.state": state.clone(), "task": list(tasks)})
            actions = post(policy.predict_action_chunk(batch, noise=noise))
            if i >= a.warmup:
                times.append(time.perf_counter() - t)
            print(f"lerobot {a.kind} batch {state.shape[0]} iteration {i}: {time.perf_counter() - t:.2f} s",
                  file=sys.stderr, flush=True)
    if a.pairs:
        interleave(a, lambda: post(policy.predict_action_chunk(
            pre({**raw, "observation.state": state.clone(), "task": list(tasks)}), noise=noise)), int(state.shape[0]))
    if a.actions:
        save_file({"action": actions.float().contiguous()}, a.actions, metadata={"format": "pt"})
    print(json.dumps({
        "side": "lerobot", "kind": a.kind, "dtype": a.dtype, "param_dtypes": dtypes, "gemm": "torch",
        "threads": torch.get_num_threads(), "batch": int(state.shape[0]), "import_s": import_s,
        "load_s": load_s, "load_peak_rss_bytes": load_rss,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "iters": len(times), "median_s": sorted(times)[len(times) // 2], "min_s": min(times), "times_s": times,
        "torch": torch.__version__,
    }), flush=True)


def interleave(a, chunk, batch):
    """`a.pairs` rounds of one timed lerobot chunk and one run of `a.a4a` (whose last JSON line
    has a4a's chunk times); prints a line per round and the summary of the ratios."""
    import ctypes
    import shlex
    import subprocess

    import torch

    ctypes.CDLL("libc.so.6").malloc_trim(0)
    rounds = []
    for r in range(a.pairs):
        with torch.inference_mode():
            t = time.perf_counter()
            chunk()
            ler = time.perf_counter() - t
        run = subprocess.run(shlex.split(a.a4a), capture_output=True, text=True, check=True)
        row = [json.loads(x) for x in run.stdout.splitlines() if x.strip().startswith("{")][-1]
        line = {"round": r, "batch": batch, "lerobot_s": ler, "a4a_median_s": row["median_s"],
                "a4a_min_s": row["min_s"], "ratio": row["median_s"] / ler,
                "load": open("/proc/loadavg").read().split()[:3]}
        rounds.append(line)
        print(json.dumps(line), flush=True)
    ratios = sorted(x["ratio"] for x in rounds)
    print(json.dumps({"side": "interleaved", "batch": batch, "rounds": len(rounds),
                      "ratio_median": ratios[len(ratios) // 2], "ratio_min": ratios[0], "ratio_max": ratios[-1],
                      "lerobot_s": sorted(x["lerobot_s"] for x in rounds),
                      "a4a_s": sorted(x["a4a_median_s"] for x in rounds)}), flush=True)


def cmd_compare(a):
    from safetensors.torch import load_file

    x, y = load_file(a.a)["action"], load_file(a.b)["action"]
    d = (x - y).abs()
    print(json.dumps({"max_abs_diff": d.max().item(), "mean_abs_diff": d.mean().item(),
                      "max_abs_action": y.abs().max().item(), "shape": list(x.shape)}))


DTYPES = {"bf16": "bf16", "bfloat16": "bf16", "f32": "f32", "float32": "f32"}


def cmd_tag(a):
    """Adds key=value fields to the last JSON line of stdin (a4a-server bench's output)."""
    line = [x for x in sys.stdin.read().splitlines() if x.strip().startswith("{")][-1]
    row = json.loads(line)
    row.update(kv.split("=", 1) for kv in a.fields)
    print(json.dumps(row))


def disk_bytes(model_dir):
    return sum(os.path.getsize(os.path.join(model_dir, f)) for f in os.listdir(model_dir))


def cmd_table(a):
    rows = [json.loads(line) for line in open(a.results) if line.strip().startswith("{")]
    disk = disk_bytes(a.model)
    kind = json.load(open(os.path.join(a.model, "config.json")))["type"]
    flops = flops_per_sample(kind)
    ref = {(r["batch"], DTYPES[r["dtype"]]): r for r in rows if r["side"] == "lerobot"}
    gib = 1024 ** 3
    print(f"{kind}: checkpoint {disk / 1e9:.2f} GB = {disk / gib:.2f} GiB on disk; "
          f"{flops / 1e12:.2f} TFLOP per sample per chunk (two cameras)")
    if a.peak_gflops:
        print(f"host GEMM peak (best BF16 rate of gemm_bench): {a.peak_gflops:.0f} GFLOP/s")
    head = ["side", "dtype", "gemm", "batch", "load s", "peak RSS GiB", "× disk", "median s / chunk",
            "best s", "a4a / lerobot (median, best)", "GFLOP/s (median, best)"]
    if a.peak_gflops:
        head.append("% of peak (median, best)")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + "|")
    for r in rows:
        rate = flops * r["batch"] / r["median_s"] / 1e9
        best = flops * r["batch"] / r["min_s"] / 1e9
        key = (r["batch"], DTYPES[r["dtype"]])
        ratio = "-"
        if r["side"] == "a4a" and key in ref:
            ratio = f"{r['median_s'] / ref[key]['median_s']:.2f}, {r['min_s'] / ref[key]['min_s']:.2f}"
        gemm = r.get("gemm") or r.get("host", "").rpartition("gemm: ")[2] or "-"
        if DTYPES[r["dtype"]] == "f32":
            gemm = "candle f32"
        cells = [r["side"], DTYPES[r["dtype"]], gemm, str(r["batch"]), f"{r['load_s']:.1f}",
                 f"{r['peak_rss_bytes'] / gib:.2f}", f"{r['peak_rss_bytes'] / disk:.2f}",
                 f"{r['median_s']:.2f}", f"{r['min_s']:.2f}", ratio, f"{rate:.0f}, {best:.0f}"]
        if a.peak_gflops:
            cells.append(f"{100 * rate / a.peak_gflops:.0f}%, {100 * best / a.peak_gflops:.0f}%")
        print("| " + " | ".join(cells) + " |")
    print(FLOPS_FORMULA)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("inputs")
    p.add_argument("out")
    p.add_argument("batch", type=int, nargs="+")
    p = sub.add_parser("lerobot")
    p.add_argument("--kind", required=True, choices=["pi0", "pi05"])
    p.add_argument("--model", required=True)
    p.add_argument("--inputs", required=True)
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    p.add_argument("--iters", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--actions", help="write the last chunk's actions here (safetensors)")
    p.add_argument("--pairs", type=int, default=0, help="interleaved rounds with --a4a after the timed chunks")
    p.add_argument("--a4a", help="the a4a-server bench command line of one round")
    p = sub.add_parser("compare")
    p.add_argument("a")
    p.add_argument("b")
    p = sub.add_parser("tag")
    p.add_argument("fields", nargs="*")
    p = sub.add_parser("table")
    p.add_argument("results")
    p.add_argument("--model", required=True)
    p.add_argument("--peak-gflops", type=float)
    a = ap.parse_args()
    {"inputs": cmd_inputs, "lerobot": cmd_lerobot, "compare": cmd_compare, "tag": cmd_tag, "table": cmd_table}[a.cmd](a)


if __name__ == "__main__":
    main()
