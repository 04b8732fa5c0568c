"""The LIBERO evaluator's pure-Python parts (no simulator needed): LIBERO's conventions, the episode
loop against a scripted environment, resumable results and the report; and the loop against the
real server with the tiny LIBERO-shaped π0 (two 224x224 cameras, 8-D state, 7-D actions)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from a4a.eval import libero as conv
from a4a.eval.results import ResultStore, build_report, config_fingerprint, percentiles, render_markdown, write_report
from a4a.eval.runner import ServerPolicy, Settings, query_seed, run_episode


def _quat_xyzw(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


# ---- conventions -------------------------------------------------------------------------------


def test_quat2axisangle_recovers_axis_times_angle():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.standard_normal(3)
        angle = rng.uniform(0.05, math.pi - 0.05)
        got = conv.quat2axisangle(_quat_xyzw(axis, angle))
        np.testing.assert_allclose(got, axis / np.linalg.norm(axis) * angle, atol=1e-9)
    np.testing.assert_allclose(conv.quat2axisangle([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]), [0, 0, math.pi / 2], atol=1e-12)
    # The identity (and a w a hair above 1 from float noise) has no axis: zeros, not NaN.
    assert conv.quat2axisangle([0, 0, 0, 1]).tolist() == [0.0, 0.0, 0.0]
    assert conv.quat2axisangle([0, 0, 0, 1 + 1e-12]).tolist() == [0.0, 0.0, 0.0]


def test_state_is_eef_pos_axis_angle_gripper_qpos():
    obs = {
        "robot0_eef_pos": np.array([0.1, -0.2, 0.3]),
        "robot0_eef_quat": _quat_xyzw([1, 0, 0], math.pi / 2),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
        "robot0_joint_pos": np.zeros(7),
    }
    state = conv.compose_state(obs)
    assert state.shape == (8,)
    np.testing.assert_allclose(state, [0.1, -0.2, 0.3, math.pi / 2, 0, 0, 0.04, -0.04], atol=1e-12)


def test_images_are_rotated_180_degrees():
    img = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    out = conv.rotate180(img)
    np.testing.assert_array_equal(out, np.rot90(img, 2))
    assert out[0, 0].tolist() == img[-1, -1].tolist()
    assert out.flags["C_CONTIGUOUS"]


def test_resize_with_pad_is_pil_bilinear_centred_on_black():
    rng = np.random.default_rng(1)
    square = rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8)
    want = np.asarray(Image.fromarray(square).resize((224, 224), resample=Image.BILINEAR))
    np.testing.assert_array_equal(conv.resize_with_pad(square, 224, 224), want)
    wide = np.full((100, 200, 3), 200, dtype=np.uint8)
    out = conv.resize_with_pad(wide, 224, 224)
    assert out.shape == (224, 224, 3)
    assert (out[:56] == 0).all() and (out[168:] == 0).all()  # 112 rows of content, centred
    assert (out[56:168] == 200).all()
    assert conv.resize_with_pad(square, 256, 256) is square


def test_model_images_map_rotate_and_resize():
    rng = np.random.default_rng(2)
    obs = {conv.AGENTVIEW: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), conv.WRIST: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)}
    cams = {"base": conv.AGENTVIEW, "hand": conv.WRIST}
    sizes = {"base": (224, 224), "hand": (224, 224)}
    padded = conv.model_images(obs, cams, sizes, "pad")
    assert {k: v.shape for k, v in padded.items()} == {"base": (224, 224, 3), "hand": (224, 224, 3)}
    np.testing.assert_array_equal(padded["hand"], conv.resize_with_pad(obs[conv.WRIST][::-1, ::-1].copy(), 224, 224))
    raw = conv.model_images(obs, cams, sizes, "none")
    np.testing.assert_array_equal(raw["base"], obs[conv.AGENTVIEW][::-1, ::-1])
    with pytest.raises(ValueError):
        conv.model_images(obs, cams, sizes, "crop")


def test_gripper_post_processing():
    a = [0.1, -0.2, 0.3, 0.0, 0.5, -0.5, 0.9]
    assert conv.postprocess_action(a, "raw") == pytest.approx(a)
    # OpenVLA: 0/1 gripper (1 = open) -> binarised, inverted: -1 open, +1 close, 0.5 -> 0.
    assert conv.postprocess_action(a, "openvla")[-1] == -1.0
    assert conv.postprocess_action(a[:6] + [0.1], "openvla")[-1] == 1.0
    assert conv.postprocess_action(a[:6] + [0.5], "openvla")[-1] == 0.0
    assert conv.postprocess_action(a, "openvla")[:6] == pytest.approx(a[:6])
    with pytest.raises(ValueError, match="7-D"):
        conv.postprocess_action(a[:6], "raw")


def test_camera_mapping_defaults_and_overrides():
    assert conv.camera_map(["image", "wrist_image"]) == {"image": conv.AGENTVIEW, "wrist_image": conv.WRIST}
    assert conv.camera_map(["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]) == {
        "base_0_rgb": conv.AGENTVIEW,
        "left_wrist_0_rgb": conv.WRIST,
    }
    assert conv.camera_map(["primary"]) == {"primary": conv.AGENTVIEW}
    swapped = conv.camera_map(["a", "b"], ["wrist=a", "agentview=b"])
    assert swapped == {"a": conv.WRIST, "b": conv.AGENTVIEW}
    assert conv.camera_map(["a", "b"], [f"{conv.WRIST}=b"]) == {"b": conv.WRIST}
    for bad in (["front=a"], ["wrist=c"], ["wrist"], ["wrist=a", "agentview=a"]):
        with pytest.raises(ValueError):
            conv.camera_map(["a", "b"], bad)


def test_task_ranges_and_replan_steps():
    assert conv.parse_tasks(None, 10) == list(range(10))
    assert conv.parse_tasks("all", 3) == [0, 1, 2]
    assert conv.parse_tasks("5, 0,2-3,3", 10) == [0, 2, 3, 5]
    for bad in ("10", "3-1", "x", "-1"):
        with pytest.raises(ValueError):
            conv.parse_tasks(bad, 10)
    assert conv.family_key("FAMILY_PI05") == "pi05"
    assert conv.suite_unnorm_key("libero_object", ["bridge_orig", "libero_object_no_noops"]) == "libero_object_no_noops"
    assert conv.suite_unnorm_key("libero_goal", ["libero_goal", "libero_goal_no_noops"]) == "libero_goal"
    assert conv.suite_unnorm_key("libero_10", ["bridge_orig"]) == ""
    assert conv.resolve_replan_steps("pi0", 50, None) == 5
    assert conv.resolve_replan_steps("openvla", 1, None) == 1
    assert conv.resolve_replan_steps("openvla_oft", 8, None) == 8
    assert conv.resolve_replan_steps("octo", 4, None) == 4
    assert conv.resolve_replan_steps("pi05", 3, None) == 3  # bounded by the chunk
    assert conv.resolve_replan_steps("pi0", 50, 50) == 50
    with pytest.raises(ValueError):
        conv.resolve_replan_steps("pi0", 50, 51)


# ---- the episode loop --------------------------------------------------------------------------


class ScriptedEnv:
    """A LIBERO stand-in: the eef moves by 1 cm per unit of action; images are blank unless the
    cameras were on during the step (as LIBERO's gated sensors); ``done`` after ``done_after``
    policy steps."""

    def __init__(self, res=32, done_after=None):
        self.res, self.done_after = res, done_after
        self.live = True
        self.actions: list[list[float]] = []
        self.live_log: list[bool] = []
        self.seeds: list[int] = []

    def render_cameras(self, live):
        self.live = live

    def _obs(self):
        n = len(self.actions)
        if self.live:
            agent = np.full((self.res, self.res, 3), 1 + n % 250, np.uint8)
            agent[0, 0] = 255  # marks the raw top-left corner: after the 180° turn it is bottom-right
            wrist = np.full((self.res, self.res, 3), 100, np.uint8)
        else:
            agent = wrist = np.zeros((self.res, self.res, 3), np.uint8)
        return {
            conv.AGENTVIEW: agent,
            conv.WRIST: wrist,
            "robot0_eef_pos": self.pos.copy(),
            "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": np.array([0.04, -0.04]),
        }

    def start(self, init_state, seed):
        self.seeds.append(seed)
        self.pos = np.asarray(init_state, dtype=np.float64)[:3].copy()
        self.actions.clear()
        self.live_log.clear()
        return self._obs()

    def step(self, action):
        assert len(action) == 7
        self.actions.append(list(action))
        self.live_log.append(self.live)
        self.pos = self.pos + 0.01 * np.asarray(action[:3])
        policy_steps = len(self.actions) - conv.NUM_STEPS_WAIT
        return self._obs(), self.done_after is not None and policy_steps >= self.done_after


def _settings(**kw):
    base = dict(
        max_steps=12,
        replan_steps=5,
        gripper="raw",
        resize="none",
        cameras={"image": conv.AGENTVIEW, "wrist_image": conv.WRIST},
        sizes={"image": (32, 32), "wrist_image": (32, 32)},
        seed=7,
    )
    base.update(kw)
    return Settings(**base)


def test_episode_follows_the_protocol():
    env = ScriptedEnv()
    queries = []

    def policy(images, state, prompt, seed):
        # Never a blank (unrendered) frame, always upright, state from the current observation.
        assert images["image"].max() > 0 and images["wrist_image"].max() > 0
        assert images["image"][-1, -1].tolist() == [255, 255, 255]
        queries.append((len(env.actions), state.copy(), prompt, seed))
        chunk = np.tile(np.array([[1.0, 0, 0, 0, 0, 0, 1.0]]), (10, 1))
        chunk[:, 1] = np.arange(10) / 10  # step index, to check which prefix is executed
        return chunk, 2.5, 1.5

    record, frames = run_episode(env, policy, "pick it up", np.array([0.5, 0.0, 1.0]), _settings(sampling_seed=100), task_id=3, episode=4)
    assert env.seeds == [7]
    assert env.actions[: conv.NUM_STEPS_WAIT] == [list(conv.NOOP_ACTION)] * conv.NUM_STEPS_WAIT
    policy_actions = env.actions[conv.NUM_STEPS_WAIT :]
    assert len(policy_actions) == 12
    # Queries at policy steps 0, 5, 10; each executes the chunk's first 5 actions.
    assert [q[0] - conv.NUM_STEPS_WAIT for q in queries] == [0, 5, 10]
    assert [a[1] for a in policy_actions] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4] * 2 + [0.0, 0.1])
    # Cameras render on the last settle step and on each step before a query only.
    assert env.live_log == [False] * 9 + [True] + ([False] * 4 + [True]) * 2 + [False, False]
    np.testing.assert_allclose(queries[1][1][:3], [0.55, 0.01, 1.0], atol=1e-12)  # the state after the first 5 steps
    assert queries[0][2] == "pick it up"
    assert [q[3] for q in queries] == [query_seed(_settings(sampling_seed=100), 3, 4, i) for i in range(3)]
    assert record["task_id"] == 3 and record["episode"] == 4
    assert record["success"] is False and record["steps"] == 12 and record["queries"] == 3
    assert record["round_trip_ms"] == [2.5] * 3 and record["server_ms"] == [1.5] * 3
    assert len(record["image_sha1"]) == 3 and len(set(record["image_sha1"])) == 3  # the scene changed between queries
    want_travel = sum(0.01 * math.hypot(a[0], a[1]) for a in policy_actions)
    assert record["eef_travel_m"] == pytest.approx(want_travel, abs=1e-6)
    assert frames == []


def test_episode_stops_at_done_and_records_every_frame():
    env = ScriptedEnv(done_after=7)
    chunk = np.zeros((4, 7))
    record, frames = run_episode(env, lambda *a: (chunk, 1.0, None), "x", np.zeros(3), _settings(replan_steps=4, record_video=True))
    assert record["success"] is True and record["steps"] == 7 and record["queries"] == 2
    assert record["server_ms"] == []
    assert all(env.live_log)  # a video needs every frame
    assert len(frames) == 1 + 7 and frames[0].shape == (32, 64, 3)


def test_short_chunks_are_an_error():
    env = ScriptedEnv()
    with pytest.raises(RuntimeError, match="replan-steps"):
        run_episode(env, lambda *a: (np.zeros((3, 7)), 1.0, None), "x", np.zeros(3), _settings(replan_steps=5))


# ---- results and report ------------------------------------------------------------------------


def _record(task, ep, success, rts=(10.0, 20.0)):
    return {"task_id": task, "episode": ep, "success": success, "steps": 30, "queries": len(rts), "round_trip_ms": list(rts), "server_ms": [1.0] * len(rts)}


def test_results_resume_and_survive_a_torn_line(tmp_path):
    path = tmp_path / "episodes.jsonl"
    store = ResultStore(path, "abc")
    store.append(_record(0, 0, True))
    store.append(_record(0, 1, False))
    with open(path, "a") as f:
        f.write('{"task_id": 0, "episode": 2, "succ')  # killed mid-write
    again = ResultStore(path, "abc")
    assert again.ignored_lines == 1
    assert again.done(0, 0) and again.done(0, 1) and not again.done(0, 2)
    again.append(_record(0, 2, True))
    third = ResultStore(path, "abc")
    assert third.ignored_lines == 1 and third.done(0, 2)
    assert all(r["config"] == "abc" for r in third.records.values())
    with pytest.raises(ValueError, match="another configuration"):
        ResultStore(path, "other")


def test_fingerprint_depends_on_every_setting():
    a = config_fingerprint({"model": "m", "replan_steps": 5})
    assert a == config_fingerprint({"replan_steps": 5, "model": "m"})
    assert a != config_fingerprint({"model": "m", "replan_steps": 8})


def test_report_table_and_latencies(tmp_path):
    records = [_record(0, 0, True), _record(0, 1, False), _record(1, 0, False, rts=(30.0,)), _record(1, 1, False), _record(0, 9, True)]
    names = {0: "pick up the soup", 1: "pick up the | cheese", 2: "pick up the milk"}
    report = build_report(records, suite="libero_object", task_names=names, episodes_per_task=2, meta={"model": "m", "replan_steps": 5})
    assert [(r["task_id"], r["successes"], r["episodes"], r["rate"]) for r in report["tasks"]] == [(0, 1, 2, 0.5), (1, 0, 2, 0.0), (2, 0, 0, None)]
    assert report["mean_rate"] == 0.25  # over tasks with episodes; episode 9 is outside --episodes 2
    assert report["episodes"] == 4 and report["episodes_requested"] == 6 and report["complete"] is False
    assert report["round_trip_ms"] == percentiles([10, 20, 30, 10, 20, 10, 20])
    assert report["round_trip_ms"]["n"] == 7 and report["round_trip_ms"]["p50"] == 20.0
    assert report["model"] == "m"
    md = render_markdown(report)
    assert "| task | successes / episodes | rate |" in md
    assert "| 0: pick up the soup | 1 / 2 | 50.0% |" in md
    assert "| 1: pick up the \\| cheese | 0 / 2 | 0.0% |" in md
    assert "| **mean** | 1 / 4 | **25.0%** |" in md
    assert "Incomplete: 4 of 6" in md
    json_path, md_path = write_report(tmp_path, report)
    assert json.loads(json_path.read_text()) == report
    assert md_path.read_text() == md


def test_percentiles():
    assert percentiles([]) == {"n": 0, "p50": None, "p90": None, "p99": None}
    p = percentiles(range(1, 101))
    assert p["n"] == 100 and p["p50"] == 50.5 and p["p90"] == pytest.approx(90.1) and p["p99"] == pytest.approx(99.01)


# ---- against the server ------------------------------------------------------------------------


def test_episode_through_the_server(server):
    """The tiny π0 drives the scripted environment: the executed actions are the chunk prefixes the
    server returns for the observations sent (same seed, same request)."""
    from a4a import Client, Observation

    policy = ServerPolicy(server, "pi0_tiny")
    info = policy.client.get_model("pi0_tiny")
    cams = conv.camera_map([c.name for c in info.cameras])
    sizes = {c.name: (c.height, c.width) for c in info.cameras}
    assert len(cams) == 2 and info.state_dim == 8 and info.action_dim == 7
    settings = _settings(cameras=cams, sizes=sizes, resize="pad", sampling_seed=11, max_steps=7)
    env = ScriptedEnv(res=64)
    sent = []

    def recording(images, state, prompt, seed):
        sent.append((images, state, seed))
        return policy(images, state, prompt, seed)

    record, _ = run_episode(env, recording, "pick up the alphabet soup", np.array([0.1, 0.2, 0.9]), settings)
    policy.close()
    assert record["queries"] == 2 and record["steps"] == 7 and len(record["server_ms"]) == 2
    assert all(rt > 0 for rt in record["round_trip_ms"])
    assert all(im.shape == (224, 224, 3) for im in sent[0][0].values())
    with Client(server, timeout=60) as c:
        for i, (images, state, seed) in enumerate(sent):
            obs = Observation(images=images, state=state.astype(np.float32), instruction="pick up the alphabet soup")
            want = c.predict("pi0_tiny", obs, seed=seed).actions[: settings.replan_steps]
            got = np.array(env.actions[conv.NUM_STEPS_WAIT + 5 * i : conv.NUM_STEPS_WAIT + 5 * i + 5])
            np.testing.assert_allclose(got, want[: len(got)], rtol=0, atol=1e-6)
