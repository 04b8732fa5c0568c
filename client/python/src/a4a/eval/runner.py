"""The evaluation loop: one episode against any environment and policy (:func:`run_episode`), the
a4a server as the policy (:class:`ServerPolicy`), and the evaluator that spreads the pending
episodes over ``num_envs`` simulator processes (:func:`evaluate`).

Each simulator process has its own gRPC channel, so ``num_envs`` robots query the server at once
and its batcher can group their requests, as with real robots.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import queue
import sys
import time
import traceback
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from a4a.eval import libero as conv
from a4a.eval.results import ResultStore, build_report, config_fingerprint, render_markdown, write_report

RETRIES = 5
"""Attempts of a query refused with RESOURCE_EXHAUSTED / UNAVAILABLE (queue full, restart)."""


class Env(Protocol):
    """What :func:`run_episode` needs of a simulator (:class:`a4a.eval.libero_env.TaskEnv`)."""

    def start(self, init_state: np.ndarray, seed: int) -> dict[str, Any]: ...

    def step(self, action: list[float]) -> tuple[dict[str, Any], bool]: ...

    def render_cameras(self, live: bool) -> None: ...


Policy = Callable[[dict, np.ndarray, str, "int | None"], "tuple[np.ndarray, float, float | None]"]
"""``policy(images, state, prompt, seed) -> (actions (steps x 7), round trip ms, server ms)``."""


@dataclass
class Settings:
    """Everything that decides what one episode does (and the results' fingerprint)."""

    max_steps: int
    replan_steps: int
    gripper: str
    resize: str
    cameras: dict[str, str]
    sizes: dict[str, tuple[int, int]]
    seed: int = conv.DEFAULT_SEED
    sampling_seed: int | None = None
    record_video: bool = False
    render_every_step: bool = False


def query_seed(settings: Settings, task_id: int, episode: int, query: int) -> int | None:
    """The sampling seed of one query (``None``: the server draws the noise)."""
    if settings.sampling_seed is None:
        return None
    return settings.sampling_seed + (1000 * task_id + episode) * 1000 + query


def _frame(obs: dict[str, Any]) -> np.ndarray:
    """What a video shows: the agentview and the wrist camera side by side, upright."""
    return np.concatenate([conv.rotate180(np.asarray(obs[conv.AGENTVIEW])), conv.rotate180(np.asarray(obs[conv.WRIST]))], axis=1)


def _digest(images: dict[str, np.ndarray]) -> str:
    """A short hash of one query's images (in camera order): runs are comparable across machines
    and rendering modes, since the pinned stack renders deterministically."""
    h = hashlib.sha1()
    for name in sorted(images):
        h.update(name.encode())
        h.update(np.ascontiguousarray(images[name]).tobytes())
    return h.hexdigest()[:12]


def run_episode(
    env: Env, policy: Policy, prompt: str, init_state: np.ndarray, settings: Settings, *, task_id: int = 0, episode: int = 0
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One episode of the LIBERO protocol; returns its record and (when recording) its frames.

    Seed, reset, official initial state; 10 no-op steps; then up to ``max_steps`` policy steps: a
    query whenever the executed chunk prefix is used up, of which ``replan_steps`` actions are
    executed open loop; success as soon as the simulator reports ``done``. The cameras render only
    on the steps whose observation a query (or the video) uses.
    """
    t_start = time.perf_counter()
    always = settings.record_video or settings.render_every_step
    env.render_cameras(always)
    obs = env.start(init_state, settings.seed)
    for i in range(conv.NUM_STEPS_WAIT):
        env.render_cameras(always or i == conv.NUM_STEPS_WAIT - 1)
        obs, _ = env.step(list(conv.NOOP_ACTION))
    frames = [_frame(obs)] if settings.record_video else []

    plan: deque[list[float]] = deque()
    round_trip_ms: list[float] = []
    server_ms: list[float] = []
    image_sha1: list[str] = []
    eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64).copy()
    travel = 0.0
    action_abs = 0.0
    steps = 0
    success = False
    while steps < settings.max_steps:
        if not plan:
            images = conv.model_images(obs, settings.cameras, settings.sizes, settings.resize)
            state = conv.compose_state(obs)
            image_sha1.append(_digest(images))
            actions, rt, srv = policy(images, state, prompt, query_seed(settings, task_id, episode, len(round_trip_ms)))
            actions = np.asarray(actions)
            if actions.ndim != 2 or actions.shape[0] < settings.replan_steps:
                raise RuntimeError(f"the model returned a chunk of shape {actions.shape}, fewer than --replan-steps {settings.replan_steps} steps")
            round_trip_ms.append(round(float(rt), 3))
            if srv is not None:
                server_ms.append(round(float(srv), 3))
            plan.extend(conv.postprocess_action(a, settings.gripper) for a in actions[: settings.replan_steps])
        action = plan.popleft()
        # The next observation feeds a query when this action is the last one planned.
        env.render_cameras(always or not plan)
        obs, done = env.step(action)
        steps += 1
        action_abs += float(np.abs(action).mean())
        pos = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        travel += float(np.linalg.norm(pos - eef))
        eef = pos.copy()
        if settings.record_video:
            frames.append(_frame(obs))
        if done:
            success = True
            break
    record = {
        "task_id": int(task_id),
        "episode": int(episode),
        "success": success,
        "steps": steps,
        "queries": len(round_trip_ms),
        "eef_travel_m": round(travel, 6),
        "mean_abs_action": round(action_abs / steps, 6) if steps else 0.0,
        "round_trip_ms": round_trip_ms,
        "server_ms": server_ms,
        "image_sha1": image_sha1,
        "wall_s": round(time.perf_counter() - t_start, 3),
    }
    return record, frames


class ServerPolicy:
    """The a4a server as a LIBERO policy: one ``Predict`` per query."""

    def __init__(self, endpoint: str, model: str, *, token: str | None = None, timeout: float = 120.0, unnorm_key: str = ""):
        from a4a import Client

        self.model = model
        self.unnorm_key = unnorm_key
        self.client = Client(endpoint, token=token, timeout=timeout)

    def __call__(self, images: dict, state: np.ndarray, prompt: str, seed: int | None) -> tuple[np.ndarray, float, float | None]:
        from a4a import Observation, errors

        obs = Observation(images=images, state=np.asarray(state, dtype=np.float32), instruction=prompt)
        for attempt in range(RETRIES):
            t0 = time.perf_counter()
            try:
                chunk = self.client.predict(self.model, obs, seed=seed, unnorm_key=self.unnorm_key)
            except (errors.ResourceExhausted, errors.Unavailable):
                if attempt == RETRIES - 1:
                    raise
                time.sleep(0.2 * 2**attempt)
                continue
            rt = (time.perf_counter() - t0) * 1e3
            return chunk.actions, rt, (chunk.timing.total * 1e3 if chunk.timing is not None else None)
        raise AssertionError("unreachable")

    def close(self) -> None:
        self.client.close()


@dataclass
class Job:
    """What a simulator process needs besides the episode ids."""

    endpoint: str
    model: str
    token: str | None
    timeout: float
    unnorm_key: str
    suite: str
    resolution: int
    settings: Settings
    video_dir: str | None = None
    prompts: dict[int, str] = field(default_factory=dict)


def _worker(worker: int, job: Job, todo: Any, done: Any) -> None:
    """A simulator process: runs the episodes it takes from ``todo`` until it takes ``None``,
    keeping the environment while consecutive episodes are of the same task."""
    from a4a.eval.libero_env import Suite, TaskEnv, configure_rendering
    from a4a.eval.video import write_video

    configure_rendering()
    policy = None
    env = None
    init_states = None
    try:
        suite = Suite(job.suite)
        policy = ServerPolicy(job.endpoint, job.model, token=job.token, timeout=job.timeout, unnorm_key=job.unnorm_key)
        while True:
            item = todo.get()
            if item is None:
                break
            task_id, episode = item
            try:
                if env is None or env.task_id != task_id:
                    if env is not None:
                        env.close()
                        env = None
                    env = TaskEnv(suite, task_id, job.resolution)
                    init_states = suite.init_states(task_id)
                record, frames = run_episode(
                    env, policy, job.prompts[task_id], init_states[episode], job.settings, task_id=task_id, episode=episode
                )
                if frames and job.video_dir:
                    outcome = "success" if record["success"] else "failure"
                    path = write_video(Path(job.video_dir) / f"task{task_id:02d}_ep{episode:03d}_{outcome}.mp4", frames)
                    record["video"] = str(path)
                done.put(("done", worker, record))
            except Exception:
                done.put(("error", worker, {"task_id": task_id, "episode": episode, "error": traceback.format_exc()}))
                if env is not None:  # the simulator may be in any state: start afresh
                    try:
                        env.close()
                    except Exception:
                        pass
                    env = None
    except BaseException:
        done.put(("fatal", worker, {"error": traceback.format_exc()}))
    finally:
        if env is not None:
            env.close()
        if policy is not None:
            policy.close()
        done.put(("exit", worker, None))


def run_parallel(job: Job, pending: list[tuple[int, int]], num_envs: int, on_record: Callable[[dict], None], log: Callable[[str], None]) -> int:
    """Runs ``pending`` episodes in ``num_envs`` spawned processes; ``on_record`` gets each finished
    episode in the parent. Returns the number of episodes that failed with an error."""
    ctx = mp.get_context("spawn")  # gRPC and OpenGL contexts do not survive fork
    todo, done = ctx.Queue(), ctx.Queue()
    for item in pending:
        todo.put(item)
    workers = [ctx.Process(target=_worker, args=(i, job, todo, done), daemon=True) for i in range(num_envs)]
    for _ in workers:
        todo.put(None)
    for w in workers:
        w.start()
    errors = 0
    exited: set[int] = set()
    try:
        while len(exited) < len(workers):
            try:
                kind, worker, payload = done.get(timeout=5)
            except queue.Empty:
                # A process killed outright (out of memory, a crash in native code) says nothing.
                for i, w in enumerate(workers):
                    if i not in exited and not w.is_alive() and w.exitcode not in (None, 0):
                        exited.add(i)
                        errors += 1
                        log(f"worker {i} died with exit code {w.exitcode}; its episode is not recorded")
                continue
            if kind == "done":
                on_record(payload)
            elif kind == "error":
                errors += 1
                log(f"worker {worker}: task {payload['task_id']} episode {payload['episode']} failed:\n{payload['error']}")
            elif kind == "fatal":
                errors += 1
                log(f"worker {worker} stopped:\n{payload['error']}")
            elif kind == "exit":
                exited.add(worker)
    except KeyboardInterrupt:
        # Finished episodes are already on disk; the ones running are lost and rerun next time.
        for w in workers:
            w.terminate()
        raise
    finally:
        for w in workers:
            w.join(timeout=60)
            if w.is_alive():
                w.terminate()
    return errors


def evaluate(args: Any, log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)) -> int:
    """``a4a-eval libero``: resolves the model and the settings, runs what is not yet in
    ``<out>/episodes.jsonl``, writes ``report.json`` and ``report.md``. Returns the exit status."""
    from a4a import Client
    from a4a.eval.libero_env import Suite
    from a4a.v1 import policy_pb2 as pb

    with Client(args.server, token=args.token, timeout=30.0) as client:
        client.wait_ready(timeout=args.connect_timeout)
        model = args.model
        if not model:
            actions = [m.name for m in client.list_models() if m.stage == pb.STAGE_ACTION]
            if not actions:
                raise SystemExit("the server has no action model")
            model = actions[0]
        info = client.get_model(model)
    if info.stage != pb.STAGE_ACTION:
        raise SystemExit(f"model {model!r} is a stage-one (affordance) model: LIBERO needs actions")
    family = conv.family_key(pb.Family.Name(info.family))
    if info.action_dim != conv.ACTION_DIM:
        raise SystemExit(f"model {model!r} returns {info.action_dim}-D actions; LIBERO takes {conv.ACTION_DIM}-D deltas")
    if info.state_dim not in (0, conv.STATE_DIM):
        raise SystemExit(f"model {model!r} takes a {info.state_dim}-D state; LIBERO's is {conv.STATE_DIM}-D")
    cameras = conv.camera_map([c.name for c in info.cameras], args.camera)
    missing = [c.name for c in info.cameras if c.required and c.name not in cameras]
    if missing:
        raise SystemExit(f"model {model!r} requires cameras {missing} that no --camera feeds")
    sizes = {c.name: (int(c.height), int(c.width)) for c in info.cameras}
    replan = conv.resolve_replan_steps(family, int(info.chunk_size), args.replan_steps)
    gripper = args.gripper if args.gripper != "auto" else conv.GRIPPER_MODE.get(family, "raw")
    resize = args.resize if args.resize != "auto" else conv.RESIZE_MODE.get(family, "none")
    unnorm_key = args.unnorm_key or conv.suite_unnorm_key(args.suite, list(info.unnorm_keys)) or info.default_unnorm_key
    if unnorm_key and info.unnorm_keys and unnorm_key not in info.unnorm_keys:
        raise SystemExit(f"model {model!r} has no statistics {unnorm_key!r} (it has {', '.join(info.unnorm_keys)})")
    max_steps = args.max_steps or conv.MAX_STEPS.get(args.suite)
    if not max_steps:
        raise SystemExit(f"no default step budget for suite {args.suite!r}: pass --max-steps")

    suite = Suite(args.suite)
    tasks = conv.parse_tasks(args.tasks, suite.num_tasks)
    task_names = {t: suite.prompt(t) for t in tasks}
    for t in tasks:
        available = len(suite.init_states(t))
        if args.episodes > available:
            raise SystemExit(f"task {t} has {available} initial states, --episodes {args.episodes} asks for more")

    settings = Settings(
        max_steps=int(max_steps),
        replan_steps=replan,
        gripper=gripper,
        resize=resize,
        cameras=cameras,
        sizes={k: sizes[k] for k in cameras},
        seed=args.seed,
        sampling_seed=args.sampling_seed,
        record_video=args.video,
        render_every_step=args.render == "every-step",
    )
    identity = {k: v for k, v in asdict(settings).items() if k not in ("record_video", "render_every_step")}
    identity.update(
        model=model,
        model_version=info.version,
        unnorm_key=unnorm_key,
        suite=args.suite,
        resolution=args.resolution,
        wait_steps=conv.NUM_STEPS_WAIT,
    )
    fingerprint = config_fingerprint(identity)
    out = Path(args.out)
    store = ResultStore(out / "episodes.jsonl", fingerprint)
    meta = {
        "model": model,
        "model_family": family,
        "model_version": info.version,
        "replan_steps": replan,
        "max_steps": int(max_steps),
        "seed": args.seed,
        "settings": identity,
        "config": fingerprint,
    }
    pending = [(t, e) for t in tasks for e in range(args.episodes) if not store.done(t, e)]
    log(
        f"{args.suite}: model {model} ({family}, chunk {info.chunk_size}), executing {replan} actions per query, "
        f"{max_steps} steps, cameras {cameras}, gripper {gripper}, resize {resize}; "
        f"{len(tasks) * args.episodes - len(pending)} episodes already in {store.path}, {len(pending)} to run"
    )

    def report() -> dict[str, Any]:
        r = build_report(store.records.values(), suite=args.suite, task_names=task_names, episodes_per_task=args.episodes, meta=meta)
        write_report(out, r)
        return r

    def on_record(record: dict) -> None:
        store.append(dict(record, task=task_names[record["task_id"]], suite=args.suite))
        r = report()
        log(
            f"task {record['task_id']} episode {record['episode']}: {'success' if record['success'] else 'failure'} "
            f"after {record['steps']} steps, {record['queries']} queries, {record['wall_s']:.1f} s "
            f"({r['episodes']}/{r['episodes_requested']} done, {r['successes']} successes)"
        )

    errors = 0
    if pending:
        job = Job(
            endpoint=args.server,
            model=model,
            token=args.token,
            timeout=args.timeout,
            unnorm_key=unnorm_key,
            suite=args.suite,
            resolution=args.resolution,
            settings=settings,
            video_dir=str(out / "videos") if args.video else None,
            prompts=task_names,
        )
        errors = run_parallel(job, pending, max(1, min(args.num_envs, len(pending))), on_record, log)
    final = report()
    print(render_markdown(final), end="")
    if errors:
        log(f"{errors} episodes failed with an error (not recorded: a rerun retries them)")
        return 1
    return 0
