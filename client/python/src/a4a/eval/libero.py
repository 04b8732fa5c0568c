"""LIBERO's evaluation conventions, as the reference clients (openpi's LIBERO example, OpenVLA and
OpenVLA-OFT's ``run_libero_eval``, lerobot-eval) apply them. Pure numpy: nothing here needs the
simulator, so the conventions are unit-tested without it (``client/python/tests``).

* images: both cameras are rotated by 180° (``img[::-1, ::-1]``) before anything else;
* state (8): end-effector position (3) + the axis-angle of its quaternion (3, robosuite's
  ``quat2axisangle``) + the two gripper finger positions (2);
* actions (7): ``[dx, dy, dz, dax, day, daz, gripper]`` deltas in [-1, 1], gripper -1 open /
  +1 close; OpenVLA-style models emit a 0/1 gripper that is binarised and inverted first;
* 10 no-op steps ``[0, 0, 0, 0, 0, 0, -1]`` let the objects settle before the first query;
* an episode is a success as soon as LIBERO's ``done`` (the BDDL goal) is true, and a failure
  after the suite's step budget.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

AGENTVIEW = "agentview_image"
"""LIBERO's third-person camera (observation key)."""
WRIST = "robot0_eye_in_hand_image"
"""LIBERO's wrist camera (observation key)."""
CAMERA_ALIASES = {"agentview": AGENTVIEW, "wrist": WRIST, AGENTVIEW: AGENTVIEW, WRIST: WRIST}

NUM_STEPS_WAIT = 10
"""No-op steps after the reset, before the first policy query (every reference uses 10)."""
NOOP_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
"""Hold still with the gripper open."""
ACTION_DIM = 7
STATE_DIM = 8

MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
"""Policy steps per episode (after the no-op steps), per suite: openpi's and OpenVLA's budgets."""

DEFAULT_RESOLUTION = 256
"""Camera resolution of the simulator (openpi, OpenVLA and OpenVLA-OFT render at 256 x 256)."""
DEFAULT_SEED = 7
"""``env.seed`` of openpi's LIBERO example."""

# Execution horizon (actions of each chunk executed before the next query), per model family
# (ModelInfo.family names, lower case), from the reference LIBERO clients: openpi's example
# replans every 5 steps for π0 and π0.5, OpenVLA predicts one action, OpenVLA-OFT executes 8
# (`num_open_loop_steps`). Octo has no LIBERO reference client; its whole chunk is executed.
REPLAN_STEPS = {"pi0": 5, "pi05": 5, "openvla": 1, "openvla_oft": 8}

# Gripper post-processing per family: OpenVLA and OpenVLA-OFT are trained on a 0 = close / 1 = open
# gripper, which their LIBERO clients binarise (2g - 1, sign) and invert; openpi sends π0/π0.5's
# actions to the simulator as they are.
GRIPPER_MODE = {"openvla": "openvla", "openvla_oft": "openvla"}

# Image resizing on the client: openpi's LIBERO example resizes both cameras to 224 x 224 with
# `resize_with_pad` (PIL, bilinear) before sending; the other families' images are sent at the
# simulator's resolution and resized by the server the model's way.
RESIZE_MODE = {"pi0": "pad", "pi05": "pad"}


def rotate180(image: np.ndarray) -> np.ndarray:
    """The image turned by 180° (LIBERO renders upside down and mirrored), as a contiguous array."""
    return np.ascontiguousarray(image[::-1, ::-1])


def quat2axisangle(quat: Sequence[float] | np.ndarray) -> np.ndarray:
    """Axis-angle vector (axis x angle, radians) of a unit quaternion in robosuite's ``(x, y, z, w)``
    order. Near the identity, where the axis is undefined, it is the zero vector (as robosuite's)."""
    q = np.asarray(quat, dtype=np.float64).reshape(4)
    w = min(1.0, max(-1.0, float(q[3])))
    s = math.sqrt(1.0 - w * w)
    if math.isclose(s, 0.0):
        return np.zeros(3, dtype=np.float64)
    return q[:3] * (2.0 * math.acos(w) / s)


def compose_state(obs: Mapping[str, Any]) -> np.ndarray:
    """The 8-D LIBERO state of an observation dict: eef position, eef axis-angle, gripper qpos."""
    parts = (
        np.asarray(obs["robot0_eef_pos"], dtype=np.float64).reshape(3),
        quat2axisangle(obs["robot0_eef_quat"]),
        np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64).reshape(2),
    )
    return np.concatenate(parts)


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resizes an HWC uint8 image to ``height x width`` keeping its aspect ratio (PIL bilinear),
    centred on a black canvas: openpi's client-side ``resize_with_pad``. A no-op at that size."""
    if image.shape[0] == height and image.shape[1] == width:
        return image
    from PIL import Image

    h, w = int(image.shape[0]), int(image.shape[1])
    scale = max(w / width, h / height)
    new_w, new_h = int(w / scale), int(h / scale)
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), resample=Image.BILINEAR))
    out = np.zeros((height, width, image.shape[2]), dtype=image.dtype)
    top, left = (height - new_h) // 2, (width - new_w) // 2
    out[top : top + new_h, left : left + new_w] = resized
    return out


def postprocess_action(action: Sequence[float] | np.ndarray, gripper: str) -> list[float]:
    """The 7 values handed to ``env.step``. ``gripper="raw"`` passes the model's action through;
    ``"openvla"`` maps the 0/1 gripper to [-1, 1], binarises it (sign; 0 stays 0) and inverts it,
    so +1 closes, as LIBERO expects."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape[0] != ACTION_DIM:
        raise ValueError(f"LIBERO takes {ACTION_DIM}-D actions, the model returned {a.shape[0]} values per step")
    if gripper == "openvla":
        a = a.copy()
        a[-1] = -np.sign(2.0 * a[-1] - 1.0)
    elif gripper != "raw":
        raise ValueError(f"unknown gripper mode {gripper!r} (raw or openvla)")
    return a.tolist()


def family_key(family_name: str) -> str:
    """``FAMILY_PI05`` -> ``pi05`` (the keys of the per-family tables above)."""
    return family_name.lower().removeprefix("family_")


def default_replan_steps(family: str, chunk_size: int) -> int:
    """The family's execution horizon, bounded by the chunk; the whole chunk for other families."""
    steps = REPLAN_STEPS.get(family, chunk_size)
    return max(1, min(steps, chunk_size))


def resolve_replan_steps(family: str, chunk_size: int, override: int | None) -> int:
    """``override`` when given (checked against the chunk size), else the family default."""
    if override is None:
        return default_replan_steps(family, chunk_size)
    if not 1 <= override <= chunk_size:
        raise ValueError(f"--replan-steps must be between 1 and the model's chunk size {chunk_size}, got {override}")
    return override


def camera_map(model_cameras: Sequence[str], overrides: Iterable[str] = ()) -> dict[str, str]:
    """Which LIBERO camera feeds which model camera: ``{model camera: LIBERO observation key}``.

    By default the model's first camera (token order, GetModel) gets the agentview and its second
    the wrist camera; further cameras get nothing (optional cameras are masked by the server).
    ``overrides`` are ``LIBERO=MODEL`` pairs (``agentview=base_0_rgb``, ``wrist=left_wrist_0_rgb``;
    the full observation keys work too), which replace the defaults entirely.
    """
    names = list(model_cameras)
    pairs = list(overrides)
    if not pairs:
        return {name: key for name, key in zip(names, (AGENTVIEW, WRIST))}
    mapping: dict[str, str] = {}
    for pair in pairs:
        src, sep, dst = pair.partition("=")
        if not sep or not src or not dst:
            raise ValueError(f"--camera expects LIBERO=MODEL (e.g. agentview={names[0] if names else 'image'}), got {pair!r}")
        if src not in CAMERA_ALIASES:
            raise ValueError(f"--camera {pair!r}: unknown LIBERO camera {src!r} (agentview or wrist)")
        if dst not in names:
            raise ValueError(f"--camera {pair!r}: the model has no camera {dst!r} (it has {', '.join(names) or 'none'})")
        if dst in mapping:
            raise ValueError(f"--camera {pair!r}: model camera {dst!r} is mapped twice")
        mapping[dst] = CAMERA_ALIASES[src]
    return mapping


def model_images(
    obs: Mapping[str, Any], cameras: Mapping[str, str], sizes: Mapping[str, tuple[int, int]], resize: str
) -> dict[str, np.ndarray]:
    """The images of one query, ``{model camera: HWC uint8}``: each mapped LIBERO camera rotated by
    180°, then (``resize="pad"``) resized with padding to the model camera's ``(height, width)``;
    ``resize="none"`` leaves resizing to the server."""
    out = {}
    for name, key in cameras.items():
        image = rotate180(np.asarray(obs[key]))
        if resize == "pad":
            image = resize_with_pad(image, *sizes[name])
        elif resize != "none":
            raise ValueError(f"unknown resize mode {resize!r} (pad or none)")
        out[name] = image
    return out


def suite_unnorm_key(suite: str, unnorm_keys: Sequence[str]) -> str:
    """The statistics a multi-dataset checkpoint should use for ``suite``, as OpenVLA's LIBERO
    evaluation picks them: the suite's name, else ``<suite>_no_noops``; "" when it has neither."""
    for key in (suite, f"{suite}_no_noops"):
        if key in unnorm_keys:
            return key
    return ""


def parse_tasks(spec: str | None, num_tasks: int) -> list[int]:
    """Task ids from ``"0,3,5-7"`` (all tasks for ``None`` or ``"all"``), sorted and unique."""
    if spec is None or spec.strip() in ("", "all"):
        return list(range(num_tasks))
    ids: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(part), int(part))
        except ValueError:
            raise ValueError(f"--tasks: {part!r} is not a task id or a range like 2-5") from None
        if first > last or first < 0 or last >= num_tasks:
            raise ValueError(f"--tasks: {part!r} is outside 0..{num_tasks - 1}")
        ids.update(range(first, last + 1))
    return sorted(ids)
