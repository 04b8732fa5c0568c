#!/usr/bin/env python3
"""Times the PyTorch reference of OpenVLA / OpenVLA-OFT (float32, CPU) and the candle
implementation (`openvla_bench` example) on the same generated checkpoints, in one run.

Scope on both sides: one `forward` of prepared inputs, i.e. vision towers, projector and the
decoder (OpenVLA: prefill + 7 greedy tokens with the KV cache; OFT: one bidirectional pass and
the L1 head). Pre-processing (resize, tokenisation) is excluded on both sides. Batch 8 uses eight
copies of one prompt so that PyTorch can batch them too (the reference `predict_action` itself
refuses batches).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../parity/openvla"))
import make_fixtures as mf  # noqa: E402

CONFIGS = {
    "tiny": mf.TINY,
    "50m": mf.Dims(dino=384, dino_depth=6, siglip=432, siglip_depth=6, hidden=512, layers=6, ffn=1376),
}
TASK = "pick up the black bowl and place it on the plate"
BATCHES = (1, 8)


def n_params(*modules):
    return sum(p.numel() for m in modules for p in m.parameters())


def build(out, name, dims):
    """Writes OpenVLA and OFT checkpoints of size `dims` (same backbone weights) unless present."""
    rng = np.random.default_rng(5)
    tok = mf.build_tokenizer()
    stats = {"bench_libero_no_noops": {"action": mf.stats(rng, mf.ACTION_DIM, [True] * 6 + [False]),
                                       "proprio": mf.stats(rng, mf.PROPRIO_DIM)}}
    model = mf.Prismatic(seed=21, dims=dims)
    gen = torch.Generator().manual_seed(22)
    head = mf.L1RegressionActionHead(dims.hidden, mf.ACTION_DIM).eval()
    proprio = mf.ProprioProjector(dims.hidden, mf.PROPRIO_DIM).eval()
    mf.randomize(head, gen)
    mf.randomize(proprio, gen)
    mf.round_bf16_(head)
    dirs = {"openvla": os.path.join(out, f"openvla_{name}"), "oft": os.path.join(out, f"oft_{name}")}
    if not os.path.isfile(os.path.join(dirs["oft"], "config.json")):
        mf.write_checkpoint(dirs["openvla"], model, stats, tok, shards=1)
        mf.write_checkpoint(dirs["oft"], model, stats, tok, shards=1)
        mf.write_json(os.path.join(dirs["oft"], "dataset_statistics.json"), stats)
        mf.write_oft_heads(dirs["oft"], head, proprio, step=1)
    return model, head, proprio, tok, dirs


def median_ms(fn, iters):
    fn()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def torch_times(model, head, proprio, tok, batch, iters):
    img = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    pv = torch.stack([mf.pixel_values(img, center_crop=False)] * batch)
    ids = torch.tensor([mf.prompt_ids(tok, TASK)] * batch)
    emb = model.llm.get_input_embeddings()
    llm = model.llm

    def patches(x):
        dino = model.dino.get_intermediate_layers(x[:, :3], n={len(model.dino.blocks) - 2})[0]
        sig = model.sig.get_intermediate_layers(x[:, 3:], n={len(model.sig.blocks) - 2})[0]
        return model.projector(torch.cat([dino, sig], dim=2))

    def sequence(vision, text_ids):
        e = emb(text_ids)
        return torch.cat([e[:, :1], vision, e[:, 1:]], dim=1)

    def openvla():
        seq = sequence(patches(pv), ids)
        mask = torch.ones(seq.shape[:2], dtype=torch.long)
        return llm.generate(inputs_embeds=seq, attention_mask=mask, max_new_tokens=mf.ACTION_DIM, do_sample=False,
                            pad_token_id=mf.PAD_ID, eos_token_id=None)

    n_actions = mf.CHUNK * mf.ACTION_DIM
    oft_ids = torch.cat([ids, torch.ones(batch, n_actions, dtype=torch.long), torch.full((batch, 1), 2)], dim=1)
    state = torch.full((batch, mf.PROPRIO_DIM), 0.1)

    def oft():
        vision = torch.cat([patches(pv), patches(pv), proprio(state)[:, None]], dim=1)
        e = emb(oft_ids)
        e[:, ids.shape[1]:ids.shape[1] + n_actions] = 0.0
        seq = torch.cat([e[:, :1], vision, e[:, 1:]], dim=1)
        n = seq.shape[1]
        hidden = llm(inputs_embeds=seq, attention_mask=torch.ones(batch, 1, n, n), output_hidden_states=True)
        start = vision.shape[1] + ids.shape[1] - 1
        h = hidden.hidden_states[-1][:, start:start + n_actions].reshape(batch, mf.CHUNK, -1)
        return head.model(h)

    def decode(cached):
        seq = sequence(patches(pv), ids)
        out = llm(inputs_embeds=seq, use_cache=True)
        nxt = out.logits[:, -1].argmax(-1, keepdim=True)
        steps = mf.ACTION_DIM - 1
        t = time.perf_counter()
        if cached:
            past = out.past_key_values
            for _ in range(steps):
                out = llm(input_ids=nxt, past_key_values=past, use_cache=True)
                past = out.past_key_values
                nxt = out.logits[:, -1].argmax(-1, keepdim=True)
        else:
            for _ in range(steps):
                seq = torch.cat([seq, emb(nxt)], dim=1)
                nxt = llm(inputs_embeds=seq, use_cache=False).logits[:, -1].argmax(-1, keepdim=True)
        return steps * batch / (time.perf_counter() - t)

    with torch.no_grad():
        res = {"openvla_ms": median_ms(openvla, iters), "oft_ms": median_ms(oft, iters)}
        res["decode_cached_tok_s"] = statistics.median(decode(True) for _ in range(iters))
        res["decode_recomputed_tok_s"] = statistics.median(decode(False) for _ in range(iters))
    return res


def rust_times(binary, model_dir, batch, iters):
    out = subprocess.run([binary, model_dir, str(batch), str(iters)], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--rust", required=True)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--configs", default="tiny,50m")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("BENCH_TORCH_THREADS", os.cpu_count() or 1)))
    rows = []
    for name in args.configs.split(","):
        model, head, proprio, tok, dirs = build(args.out, name, CONFIGS[name])
        params = n_params(model.dino, model.sig, model.projector, model.llm)
        for batch in BATCHES:
            t = torch_times(model, head, proprio, tok, batch, args.iters)
            r_ov = rust_times(args.rust, dirs["openvla"], batch, args.iters)
            r_oft = rust_times(args.rust, dirs["oft"], batch, args.iters)
            rows.append((name, params, batch, t, r_ov, r_oft))
            print(json.dumps({"config": name, "batch": batch, "torch": t, "rust_openvla": r_ov, "rust_oft": r_oft}),
                  flush=True)
    print(f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads; candle {rows[0][4]['threads']} threads\n")
    print("| config | params | batch | OpenVLA forward ms (torch / candle / ratio) | OFT forward ms (torch / candle / ratio) "
          "| decode tok/s cached (torch / candle) | decode tok/s recomputed (torch / candle) |")
    print("|---|---|---|---|---|---|---|")
    for name, params, batch, t, ov, oft in rows:
        print(f"| {name} | {params / 1e6:.1f}M | {batch} "
              f"| {t['openvla_ms']:.1f} / {ov['forward_ms']:.1f} / {ov['forward_ms'] / t['openvla_ms']:.2f}x "
              f"| {t['oft_ms']:.1f} / {oft['forward_ms']:.1f} / {oft['forward_ms'] / t['oft_ms']:.2f}x "
              f"| {t['decode_cached_tok_s']:.0f} / {ov['decode_cached_tok_s']:.0f} "
              f"| {t['decode_recomputed_tok_s']:.0f} / {ov['decode_recomputed_tok_s']:.0f} |")


if __name__ == "__main__":
    main()
