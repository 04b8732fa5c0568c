"""The LIBERO simulator side (needs the ``[libero]`` extra): the suite's tasks and official initial
states, and one task's environment with cameras rendered only when an observation is used.

Rendering both cameras is most of the cost of a LIBERO step on a CPU (software OpenGL). The
evaluator needs the images only of the steps whose observation feeds a query (and of every step
when recording a video), so each camera's robosuite sensor is wrapped once: switched off it returns
a blank frame without rendering. robosuite still samples every observable on its own clock (the
last physics substep of each control step), so the images a query sees are the ones a stock
environment returns for that step; switching the observables' ``enabled`` flag instead would
reset their clocks, and rendering again after ``step`` would be one substep late.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from a4a.eval.libero import AGENTVIEW, WRIST


def configure_rendering() -> None:
    """Headless OpenGL: EGL unless the environment says otherwise (MUJOCO_GL=osmesa works too)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def _benchmark():
    configure_rendering()
    try:
        from libero.libero import benchmark, get_libero_path
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit(
            "a4a-eval libero needs LIBERO: pip install -r client/python/requirements-libero.txt './client/python[libero]' "
            f"(Python 3.10 or 3.11) ({e})"
        ) from None
    return benchmark, get_libero_path


class Suite:
    """One LIBERO suite (``libero_object``, ``libero_spatial``, ...): task names, prompts, BDDL
    files and the official initial states (``get_task_init_states``)."""

    def __init__(self, name: str):
        benchmark, get_libero_path = _benchmark()
        suites = benchmark.get_benchmark_dict()
        if name not in suites:
            raise SystemExit(f"unknown LIBERO suite {name!r} (one of {', '.join(sorted(suites))})")
        self.name = name
        self._suite = suites[name]()
        self._bddl_root = Path(get_libero_path("bddl_files"))

    @property
    def num_tasks(self) -> int:
        return int(self._suite.get_num_tasks())

    def task_name(self, task_id: int) -> str:
        return str(self._suite.get_task(task_id).name)

    def prompt(self, task_id: int) -> str:
        """The task's language instruction (what openpi sends as ``prompt``)."""
        return str(self._suite.get_task(task_id).language)

    def bddl_file(self, task_id: int) -> Path:
        task = self._suite.get_task(task_id)
        return self._bddl_root / task.problem_folder / task.bddl_file

    def init_states(self, task_id: int) -> np.ndarray:
        return np.asarray(self._suite.get_task_init_states(task_id))


class CameraGate:
    """Switches the rendering of the wrapped camera observables on and off. A hard reset rebuilds
    robosuite's sensors, so :meth:`install` runs after every ``env.reset()``."""

    def __init__(self, keys: tuple[str, ...]):
        self.keys = keys
        self.live = True
        self._blank: dict[str, np.ndarray] = {}

    def install(self, robosuite_env: Any) -> None:
        for key in self.keys:
            self._wrap(robosuite_env, key)

    def _wrap(self, robosuite_env: Any, key: str) -> None:
        real = robosuite_env._observables[key]._sensor

        def sensor(obs_cache: dict) -> np.ndarray:
            if self.live or key not in self._blank:
                image = real(obs_cache)
                if key not in self._blank:
                    self._blank[key] = np.zeros_like(image)
                return image
            return self._blank[key]

        sensor.__modality__ = real.__modality__  # robosuite's sensor decorator contract
        robosuite_env.modify_observable(key, "sensor", sensor)

    def __call__(self, live: bool) -> None:
        self.live = bool(live)


class TaskEnv:
    """One task's environment (the reference construction: Panda, OSC_POSE, 20 Hz, agentview and
    wrist cameras at ``resolution``², hard reset). ``start`` resets it to an initial state."""

    def __init__(self, suite: Suite, task_id: int, resolution: int):
        from libero.libero.envs import OffScreenRenderEnv

        self.task_id = task_id
        self._env = OffScreenRenderEnv(
            bddl_file_name=str(suite.bddl_file(task_id)), camera_heights=resolution, camera_widths=resolution
        )
        self.render_cameras = CameraGate((AGENTVIEW, WRIST))

    def start(self, init_state: np.ndarray, seed: int) -> dict[str, Any]:
        """``env.seed(seed)``, ``env.reset()``, then the official initial state; its observation
        (rendered only if the cameras are on)."""
        self._env.seed(seed)
        self._env.reset()
        self.render_cameras.install(self._env.env)
        return self._env.set_init_state(init_state)

    def step(self, action: list[float]) -> tuple[dict[str, Any], bool]:
        """One control step; LIBERO's ``done`` is its BDDL goal check."""
        obs, _reward, done, _info = self._env.step(action)
        return obs, bool(done)

    def close(self) -> None:
        self._env.close()
