#!/usr/bin/env python3
"""Stage-one (A4A affordance) Octo parity fixtures from octo's own Flax modules (JAX on CPU).

The stage-one network of docs/model-formats.md is octo's `OctoModule` with one more observation
tokenizer, `points` (its one token per window step is the point state, valid at the current step
only; `OctoTransformer` adds `obs_points_projection` and `obs_points_pos_embedding` itself), and
the head `points`: octo's `DiffusionActionHead` over `[H, N·3]` residuals with the native head's
settings. Sizes, tokenizer, checkpoint writer and parameter perturbation come from the Octo
fixture script (tests/parity/octo/make_fixtures.py).

Writes under --out (normally fixtures/affordance/):
  octo_stage1/                     config.json (the native Octo config + the `a4a` block),
                                   dataset_statistics.json, tokenizer.json,
                                   <step>/default/checkpoint (Flax msgpack)
  cases/octo_stage1.in.safetensors        runner inputs (images, history, points, noise, task)
  cases/octo_stage1.expected.safetensors  readout, normalised residuals, tracks
  cases/octo_stage1.stage2.{in,expected}.safetensors
                                   after `a4a-server transfer --seed 0` ($A4A_SERVER, default
                                   `cargo run -p a4a-server`): the transferred tree restored
                                   against the native module's parameter shapes (what octo's
                                   `load_pretrained` requires), then octo's sampling on it

Run through run.sh (OCTO_SRC: a checkout of the octo source, which no package registry has).
"""

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests" / "parity" / "octo"))
import make_fixtures as of  # noqa: E402  the Octo reference: sizes, tokenizer, writers

N, C, H = 4, 2, 2  # H·N·3 = 24: the tiny head (hidden 64) keeps an exact linear path for x_t
D_S = 3 * C + 1
STEPS = 20
BATCH = 2
SEED = 7
POINT_STATS = {"mean": [0.0, -0.05, 0.6], "std": [0.2, 0.15, 0.25]}
RESIDUAL_STATS = {"normalization": "mean_std", "mean": [[0.0, 0.001, -0.001]] * H,
                  "std": [[0.01 * (h + 1), 0.012 * (h + 1), 0.009 * (h + 1)] for h in range(H)]}
TASKS = ["pick up the fork", "put the spoon on the plate"]
POINTS_MODULE = "a4a_octo_points"


def a4a_block():
    return {"format_version": 1, "stage": "affordance", "num_points": N, "context_frames": C, "horizon": H,
            "frame": "camera", "point_stats": POINT_STATS, "residual_stats": RESIDUAL_STATS}


def register_points_tokenizer():
    """`PointStateTokenizer`: observations["points_state"] (B, W, N·D_S) → one token per step,
    valid at the last (current) step only. Registered as a module so ModuleSpec can name it."""
    import flax.linen as nn
    import jax.numpy as jnp
    from octo.model.components.base import TokenGroup

    class PointStateTokenizer(nn.Module):
        @nn.compact
        def __call__(self, observations, *unused_args, **unused_kwargs):
            state = observations["points_state"]
            mask = jnp.zeros(state.shape[:2] + (1,), bool).at[:, -1].set(True)
            return TokenGroup(state[:, :, None, :], mask)

    mod = types.ModuleType(POINTS_MODULE)
    mod.PointStateTokenizer = PointStateTokenizer
    sys.modules[POINTS_MODULE] = mod


def stage_one_model_config(cfg):
    mc = json.loads(json.dumps(cfg["model"]))
    mc["observation_tokenizers"]["points"] = of.spec(POINTS_MODULE, "PointStateTokenizer")
    head = mc["heads"].pop("action")
    head["kwargs"].update(action_horizon=H, action_dim=N * 3)
    mc["heads"] = {"points": head}
    return mc


def init_params(module, cfg, seed):
    """octo's init on an example batch with a point state, every leaf perturbed (as the Octo
    fixture script does: zero biases and unit scales would hide a forgotten one)."""
    import jax
    obs, task = of.example_batch(cfg)
    obs["points_state"] = np.zeros((1, of.WINDOW, N * D_S), np.float32)
    params = module.init(jax.random.PRNGKey(seed), obs, task, obs["timestep_pad_mask"], train=False)["params"]
    params = jax.tree_util.tree_map(np.asarray, jax.device_get(params))
    rng = np.random.RandomState(seed)

    def perturb(tree):
        return {k: perturb(dict(v)) if hasattr(v, "items") else (v + rng.normal(0.0, 0.05, v.shape)).astype(np.float32)
                for k, v in sorted(tree.items())}

    params = perturb(params)
    # The Octo script's exact linear path for x_t through the score network (keyed by its head).
    params["heads_action"] = params.pop("heads_points")
    params = of.denoiser_like(params)
    params["heads_points"] = params.pop("heads_action")
    return params


def point_state(points, valid):
    mean, std = np.asarray(POINT_STATS["mean"], np.float32), np.asarray(POINT_STATS["std"], np.float32)
    s = np.concatenate([((points - mean) / std).reshape(-1, N, C * 3), np.ones((points.shape[0], N, 1), np.float32)], -1)
    return (s * valid[..., None]).reshape(points.shape[0], N * D_S).astype(np.float32)


def decode(points, valid, residuals):
    """Normalised residuals [B, H·N·3] → tracks [B, N, H, 3] (float32)."""
    x = residuals.reshape(-1, H, N, 3).astype(np.float32)
    mean = np.asarray(RESIDUAL_STATS["mean"], np.float32).reshape(1, H, 1, 3)
    std = np.asarray(RESIDUAL_STATS["std"], np.float32).reshape(1, H, 1, 3)
    r = (x * std + mean).transpose(0, 2, 1, 3)
    p, v = points[:, :, -1], points[:, :, -1] - points[:, :, -2]
    h = np.arange(1, H + 1, dtype=np.float32).reshape(1, 1, H, 1)
    tracks = p[:, :, None] + h * v[:, :, None] + r
    return np.where(valid[:, :, None, None], tracks, np.broadcast_to(p[:, :, None], tracks.shape)).astype(np.float32)


def run_transfer(src, dst):
    cmd = os.environ.get("A4A_SERVER")
    base = shlex.split(cmd) if cmd else ["cargo", "run", "--quiet", "-p", "a4a-server", "--"]
    subprocess.run(base + ["transfer", "--from", str(src), "--to", str(dst), "--seed", "0"], check=True, cwd=ROOT)


def restore_native(OctoModule, cfg, stage1_params, dst):
    """The transferred checkpoint restored against the native module's parameter shapes, as
    octo's `load_pretrained` restores it; shared leaves must be the stage-one ones."""
    import jax
    from flax import serialization
    native = OctoModule.create(**cfg["model"])
    obs, task = of.example_batch(cfg)
    shapes = jax.eval_shape(lambda: native.init(jax.random.PRNGKey(0), obs, task, obs["timestep_pad_mask"],
                                                train=False))["params"]
    (ckpt,) = sorted(Path(dst).glob("*/default/checkpoint"))
    restored = serialization.msgpack_restore(ckpt.read_bytes())
    want = {p: tuple(v.shape) for p, v in of.flatten(shapes)}
    got = {p: tuple(np.shape(v)) for p, v in of.flatten(restored)}
    assert want == got, sorted(set(want.items()) ^ set(got.items()))[:5]
    shared = dict(of.flatten(stage1_params))
    for p, v in of.flatten(restored):
        if p in shared:
            assert np.array_equal(v, shared[p]), p
    assert "a4a" not in json.loads((Path(dst) / "config.json").read_text())
    return native, restored


def make(OctoModule, out):
    import jax
    import jax.numpy as jnp
    from safetensors.numpy import save_file

    cfg = of.full_config("tiny")
    d = out / "octo_stage1"
    d.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(cfg))
    config["a4a"] = a4a_block()
    of.write_json(str(d / "config.json"), config)
    module = OctoModule.create(**stage_one_model_config(cfg))
    params = init_params(module, cfg, SEED)
    of.write_checkpoint(params, str(d), of.TINY_STEP)
    of.write_json(str(d / "dataset_statistics.json"), of.dataset_statistics(np.random.RandomState(SEED)))
    tokenizer = of.build_tokenizer(str(d / "tokenizer.json"))

    rng = np.random.RandomState(SEED + 100)
    sizes = cfg["dataset_kwargs"]["frame_transform_kwargs"]["resize_size"]
    history = [True, False]  # item 1 starts an episode: padded history, masked
    tsm = np.array([[h, True] for h in history], bool)
    obs, inputs = {"pad_mask_dict": {}}, {}
    for cam in ("primary", "wrist"):
        h, w = sizes[cam]
        cur = rng.randint(0, 256, (BATCH, h, w, 3)).astype(np.uint8)
        past = np.where(tsm[:, 0, None, None, None], rng.randint(0, 256, (BATCH, h, w, 3)).astype(np.uint8), cur)
        obs[f"image_{cam}"] = np.stack([past, cur], 1)
        obs["pad_mask_dict"][f"image_{cam}"] = np.ones((BATCH, of.WINDOW), bool)
        inputs[f"observation.images.{cam}"] = cur
        inputs[f"history.0.observation.images.{cam}"] = np.where(tsm[:, 0, None, None, None], past, 0)
    obs["timestep_pad_mask"] = tsm
    inputs["history.0.valid"] = tsm[:, 0].astype(np.uint8)

    cur = np.stack([rng.uniform(-0.2, 0.2, (BATCH, N)), rng.uniform(-0.15, 0.1, (BATCH, N)),
                    rng.uniform(0.4, 0.8, (BATCH, N))], -1)
    vel = rng.uniform(-0.01, 0.01, (BATCH, N, 3))
    points = np.stack([cur - (C - 1 - c) * vel for c in range(C)], 2).astype(np.float32)  # [B, N, C, 3]
    valid = np.ones((BATCH, N), bool)
    valid[1, 1] = False
    points[1, 1] = 4.0  # an invalid point's coordinates must not matter
    ps = point_state(points, valid)
    state_seq = np.zeros((BATCH, of.WINDOW, N * D_S), np.float32)
    state_seq[:, -1] = ps
    obs["points_state"] = state_seq

    tasks = {"pad_mask_dict": {}}
    for cam in ("primary", "wrist"):
        h, w = sizes[cam]
        tasks[f"image_{cam}"] = np.zeros((BATCH, h, w, 3), np.uint8)
        tasks["pad_mask_dict"][f"image_{cam}"] = np.zeros((BATCH,), bool)
    enc = tokenizer(TASKS, max_length=of.TEXT_TOKENS, padding="max_length", truncation=True, return_tensors="np")
    tasks["language_instruction"] = {"input_ids": enc["input_ids"].astype(np.int32),
                                     "attention_mask": enc["attention_mask"].astype(np.int32)}
    tasks["pad_mask_dict"]["language_instruction"] = np.ones((BATCH,), bool)

    prng = jax.random.PRNGKey(SEED)

    @jax.jit
    def sample(params, obs, tasks, rng):
        # OctoModel.sample_actions without un-normalisation: the residuals stay normalised.
        out = module.apply({"params": params}, obs, tasks, obs["timestep_pad_mask"], train=False,
                           method="octo_transformer")
        head = module.bind({"params": params}).heads["points"]
        return out["readout_action"].tokens, head.predict_action(out, train=False, rng=rng)

    readout, residuals = sample(params, obs, tasks, prng)
    residuals = np.asarray(residuals, np.float32).reshape(BATCH, H * N * 3)
    # Replay predict_action's draws: one split + normal for x_T, then one per step.
    draws, r = [], prng
    for _ in range(STEPS + 1):
        r, k = jax.random.split(r)
        draws.append(np.asarray(jax.random.normal(k, (BATCH, of.WINDOW, H * N * 3))))
    inputs["noise"] = np.stack(draws, 1)[:, :, -1, :].reshape(BATCH, STEPS + 1, H, N * 3).astype(np.float32)
    inputs["observation.points"] = points
    inputs["observation.points_valid"] = valid.astype(np.uint8)
    cases = out / "cases"
    cases.mkdir(parents=True, exist_ok=True)
    save_file(inputs, str(cases / "octo_stage1.in.safetensors"), metadata={"task": json.dumps(TASKS)})
    save_file({"readout": np.asarray(readout, np.float32)[:, -1, 0], "point_state": ps, "residuals": residuals,
               "tracks": decode(points, valid, residuals), "tracks_valid": valid.astype(np.uint8)},
              str(cases / "octo_stage1.expected.safetensors"), metadata={"format": "np"})
    clipped = np.mean(np.abs(residuals) >= 4.999)
    print(f"octo_stage1: residuals {residuals.shape}, clipped {clipped:.2f}")

    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / "stage2"
        run_transfer(d, dst)
        native, restored = restore_native(OctoModule, cfg, params, dst)
        stats = json.loads((dst / "dataset_statistics.json").read_text())["bridge_dataset"]["action"]
        mean, std, mask = (np.asarray(stats[k]) for k in ("mean", "std", "mask"))
        del obs["points_state"]

        @jax.jit
        def sample_native(params, obs, tasks, rng):
            # OctoModel.sample_actions, NORMAL un-normalisation.
            out = native.apply({"params": params}, obs, tasks, obs["timestep_pad_mask"], train=False,
                               method="octo_transformer")
            head = native.bind({"params": params}).heads["action"]
            a = head.predict_action(out, train=False, rng=rng, embodiment_action_dim=len(mean))[..., : len(mask)]
            return jnp.where(mask, a * std + mean, a)

        action = np.asarray(sample_native(restored, obs, tasks, prng), np.float32)
        draws, r = [], prng
        for _ in range(STEPS + 1):
            r, k = jax.random.split(r)
            draws.append(np.asarray(jax.random.normal(k, (BATCH, of.WINDOW, 28))))
        stage2_in = {k: v for k, v in inputs.items() if not k.startswith("observation.points")}
        stage2_in["noise"] = np.stack(draws, 1)[:, :, -1, :].reshape(BATCH, STEPS + 1, 4, 7).astype(np.float32)
        save_file(stage2_in, str(cases / "octo_stage1.stage2.in.safetensors"), metadata={"task": json.dumps(TASKS)})
        save_file({"action": action}, str(cases / "octo_stage1.stage2.expected.safetensors"),
                  metadata={"unnorm_key": "bridge_dataset"})
    print(f"octo_stage1: transferred, stage-two action {action.shape}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--octo-src", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    OctoModule = of.import_octo(args.octo_src)
    register_points_tokenizer()
    out = Path(args.out).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        # LanguageTokenizer calls AutoConfig.from_pretrained(encoder): serve the config locally.
        os.makedirs(os.path.join(tmp, "tiny-t5"))
        of.write_json(os.path.join(tmp, "tiny-t5", "config.json"), of.TINY_T5)
        os.chdir(tmp)
        make(OctoModule, out)


if __name__ == "__main__":
    main()
