"""A robot's control session: the ``Session`` stream of ``a4a.v1.PolicyService``.

One bidirectional stream per robot (docs/sessions.md). The robot sends observations stamped with a
``sequence`` number and the absolute control step ``cursor`` it is on; the server answers each with
an action chunk whose first action is for step ``start_step`` (the observation's cursor), or with a
notice when the observation never ran (``SUPERSEDED``, ``DUPLICATE``, ``OUT_OF_ORDER``).

There are two ways to drive an open session, not to be mixed on one session:

- ``send`` / ``recv``: the raw protocol. ``send`` queues an observation and returns its sequence
  number at once; ``recv`` returns the next :class:`SessionChunk` or :class:`SessionNotice`.
- ``tick``: the control-clock helper of the Rust client (``a4a_client::Session::tick``). Called once
  per control period, it returns the action of the current absolute step (or a miss), and when the
  schedule runs low it takes an observation from the caller's function and sends it without
  waiting; chunks are merged into the schedule by absolute step as they arrive (:class:`Clock`).

:class:`Session` is blocking (a thread reads the stream); :class:`AsyncSession` is its asyncio twin.
Both are opened with ``Client.session(...)`` / ``AsyncClient.session(...)``.
"""

from __future__ import annotations

import asyncio
import collections
import enum
import queue
import threading
from dataclasses import dataclass
from typing import Any, AsyncIterator, Callable, Iterator, Sequence, Union

import grpc
import numpy as np

from a4a import errors
from a4a._types import Observation, Timing, chunk_from_proto
from a4a.v1 import policy_pb2 as pb

DELAY_WINDOW = 16
"""Delay samples the :class:`Clock`'s estimate looks back over (as the Rust client)."""

MERGED_CHUNKS_KEPT = 1024
"""Merged chunks a session keeps for :meth:`Session.merged_chunks` (the oldest are dropped)."""

CLOSE_TIMEOUT_S = 5.0
"""How long ``close`` waits for the server to end the stream after the half-close, then cancels."""


class SessionMode(enum.IntEnum):
    """How a session turns observations into chunks and how the client merges them."""

    CHUNK = pb.SESSION_MODE_CHUNK
    """Independent chunks; the client appends each after what is scheduled."""
    RTC = pb.SESSION_MODE_RTC
    """Real-time chunking (π0, π0.5): the chunk is inpainted toward the one being executed."""
    ENSEMBLE = pb.SESSION_MODE_ENSEMBLE
    """ACT-style temporal ensembling of every cached prediction for a step."""
    ALIGNED = pb.SESSION_MODE_ALIGNED
    """Step-aligned replacement from the step the client is on when the chunk arrives."""

    @classmethod
    def parse(cls, mode: "SessionMode | str | int") -> "SessionMode":
        """A mode from a member, its name (``"rtc"``, ``"RTC"``, ``"SESSION_MODE_RTC"``) or its
        proto value. ``SESSION_MODE_UNSPECIFIED`` (0) is CHUNK, as on the server."""
        if isinstance(mode, str):
            name = mode.upper().removeprefix("SESSION_MODE_")
            try:
                return cls[name]
            except KeyError:
                raise ValueError(f"open.mode: unknown session mode {mode!r}; expected one of {[m.name.lower() for m in cls]}") from None
        value = int(mode)
        if value == pb.SESSION_MODE_UNSPECIFIED:
            return cls.CHUNK
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"open.mode: unknown session mode {value}") from None


class PrefixSchedule(enum.IntEnum):
    """How the real-time chunking weights fall from 1 to 0 between the delay and the guided horizon."""

    ZEROS = pb.PREFIX_SCHEDULE_ZEROS
    ONES = pb.PREFIX_SCHEDULE_ONES
    LINEAR = pb.PREFIX_SCHEDULE_LINEAR
    EXP = pb.PREFIX_SCHEDULE_EXP

    @classmethod
    def parse(cls, schedule: "PrefixSchedule | str | int") -> "PrefixSchedule":
        """A schedule from a member, its name (``"exp"``) or its proto value (0 is LINEAR)."""
        if isinstance(schedule, str):
            try:
                return cls[schedule.upper().removeprefix("PREFIX_SCHEDULE_")]
            except KeyError:
                raise ValueError(f"open.rtc.schedule: unknown schedule {schedule!r}") from None
        value = int(schedule)
        if value == pb.PREFIX_SCHEDULE_UNSPECIFIED:
            return cls.LINEAR
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"open.rtc.schedule: unknown schedule {value}") from None


@dataclass(frozen=True)
class RtcOptions:
    """Real-time chunking settings (RTC mode); zeros leave the server's defaults.

    ``guided_horizon`` is the end of the guided region in actions from the chunk's start (0:
    chunk size minus execution steps); ``max_delay`` the largest delay used (0: half the chunk);
    ``max_guidance_weight`` the clip of the guidance weight (0: 10).
    """

    schedule: PrefixSchedule | str | int | None = None
    max_guidance_weight: float = 0.0
    guided_horizon: int = 0
    max_delay: int = 0

    def to_proto(self) -> pb.RtcOptions:
        """The ``a4a.v1.RtcOptions`` message."""
        schedule = pb.PREFIX_SCHEDULE_UNSPECIFIED if self.schedule is None else int(PrefixSchedule.parse(self.schedule))
        return pb.RtcOptions(
            schedule=schedule,
            max_guidance_weight=float(self.max_guidance_weight),
            guided_horizon=int(self.guided_horizon),
            max_delay=int(self.max_delay),
        )

    @staticmethod
    def from_proto(r: pb.RtcOptions) -> "RtcOptions":
        return RtcOptions(PrefixSchedule.parse(r.schedule), float(r.max_guidance_weight), int(r.guided_horizon), int(r.max_delay))


@dataclass(frozen=True)
class SessionOpened:
    """The server's answer to the open: the session's settings after defaults."""

    session_id: str
    generation: int
    """Increases with every session the server opens; a reconnect gets a new one (cold start)."""
    model: str
    mode: SessionMode
    chunk_size: int
    action_dim: int
    execution_steps: int
    rtc: RtcOptions | None
    supported_modes: tuple[SessionMode, ...]
    idle_timeout: float
    """The server ends the session after this many seconds without a message."""

    @staticmethod
    def from_proto(o: pb.SessionOpened) -> "SessionOpened":
        return SessionOpened(
            session_id=o.session_id,
            generation=int(o.generation),
            model=o.model,
            mode=SessionMode.parse(o.mode),
            chunk_size=int(o.chunk_size),
            action_dim=int(o.action_dim),
            execution_steps=int(o.execution_steps),
            rtc=RtcOptions.from_proto(o.rtc) if o.HasField("rtc") else None,
            supported_modes=tuple(SessionMode.parse(m) for m in o.supported_modes),
            idle_timeout=o.idle_timeout_ms * 1e-3,
        )


@dataclass(frozen=True)
class SessionChunk:
    """An action chunk for one observation: ``actions[j]`` (robot units, float32) is for the
    absolute control step ``start_step + j``."""

    sequence: int
    """The observation it answers."""
    generation: int
    chunk_id: int
    """Identifies the chunk (for ``send(..., chunk_id=)``); increases within a session."""
    start_step: int
    actions: np.ndarray
    execution_steps: int
    """Actions the server expects to be executed from this chunk."""
    delay: int
    """RTC: actions pinned to the continuation, counted from ``start_step``."""
    continuation_steps: int
    """RTC: rows of the continuation used (0: none, a cold start)."""
    guided_horizon: int
    """RTC: end of the guided region used, from ``start_step``."""
    mode: SessionMode
    timing: Timing | None
    """Server-side durations in seconds (never timestamps)."""
    delay_estimate: int
    """The server's delay estimate after this chunk, in control steps."""

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def end_step(self) -> int:
        """The step after the chunk's last action."""
        return self.start_step + self.steps

    def action_at(self, step: int) -> np.ndarray | None:
        """The action for absolute ``step``, or ``None`` outside the chunk."""
        j = step - self.start_step
        return self.actions[j] if 0 <= j < self.steps else None

    @staticmethod
    def from_proto(c: pb.SessionChunk, action_dim: int | None = None) -> "SessionChunk":
        """Checks and reshapes an ``a4a.v1.SessionChunk`` (against the session's ``action_dim``)."""
        if not c.HasField("chunk"):
            raise errors.InvalidResponse(f"session chunk for sequence {c.sequence} carries no actions")
        if action_dim is not None and int(c.chunk.dim) != action_dim:
            raise errors.InvalidResponse(f"chunk of dim {c.chunk.dim}, the session has {action_dim}")
        actions = chunk_from_proto("", c.chunk, None).actions
        return SessionChunk(
            sequence=int(c.sequence),
            generation=int(c.generation),
            chunk_id=int(c.chunk_id),
            start_step=int(c.start_step),
            actions=actions,
            execution_steps=int(c.execution_steps),
            delay=int(c.delay),
            continuation_steps=int(c.continuation_steps),
            guided_horizon=int(c.guided_horizon),
            mode=SessionMode.parse(c.mode),
            timing=Timing.from_proto(c.timing) if c.HasField("timing") else None,
            delay_estimate=int(c.delay_estimate),
        )


_NOTICE_KINDS = {
    pb.SessionNotice.KIND_SUPERSEDED: "SUPERSEDED",
    pb.SessionNotice.KIND_DUPLICATE: "DUPLICATE",
    pb.SessionNotice.KIND_OUT_OF_ORDER: "OUT_OF_ORDER",
}


@dataclass(frozen=True)
class SessionNotice:
    """An observation that produced no chunk and never will.

    ``kind`` is ``"SUPERSEDED"`` (a newer observation replaced it before it ran), ``"DUPLICATE"``
    (its sequence equals the last accepted one) or ``"OUT_OF_ORDER"`` (below it).
    """

    sequence: int
    kind: str
    detail: str

    @property
    def superseded(self) -> bool:
        return self.kind == "SUPERSEDED"

    @staticmethod
    def from_proto(n: pb.SessionNotice) -> "SessionNotice":
        return SessionNotice(int(n.sequence), _NOTICE_KINDS.get(n.kind, "UNSPECIFIED"), n.detail)


SessionEvent = Union[SessionChunk, SessionNotice]
"""What :meth:`Session.recv` returns."""


@dataclass(frozen=True)
class Tick:
    """What one :meth:`Session.tick` did."""

    step: int
    """The absolute step this tick stood for."""
    action: np.ndarray | None
    """The action to execute; ``None`` is a miss (no action for this step: hold the last one)."""
    chunk_id: int
    """The chunk the action came from (0 on a miss)."""
    sent: int | None
    """The sequence number of the observation sent this tick, if one was."""


def open_request(
    model: str,
    mode: SessionMode | str | int = SessionMode.CHUNK,
    *,
    control_period: float,
    execution_steps: int = 0,
    seed: int | None = None,
    num_steps: int = 0,
    rtc: RtcOptions | None = None,
    ensemble_coeff: float = 0.0,
    unnorm_key: str = "",
) -> pb.SessionRequest:
    """The first message of a session (``SessionOpen``), as ``Client.session`` sends it.
    ``control_period`` is in seconds."""
    period_us = int(round(float(control_period) * 1e6))
    if period_us <= 0:
        raise ValueError(f"open.control_period_us: the control period must be positive, got {control_period!r} s")
    open_msg = pb.SessionOpen(
        model=model,
        mode=int(SessionMode.parse(mode)),
        control_period_us=min(period_us, 2**32 - 1),
        execution_steps=int(execution_steps),
        ensemble_coeff=float(ensemble_coeff),
        unnorm_key=unnorm_key,
    )
    if seed is not None or num_steps:
        open_msg.sampling.num_steps = int(num_steps)
        if seed is not None:
            open_msg.sampling.seed = int(seed)
    if rtc is not None:
        open_msg.rtc.CopyFrom(rtc.to_proto())
    return pb.SessionRequest(open=open_msg)


def observation_request(
    observation: Observation | pb.Observation,
    cursor: int,
    sequence: int,
    *,
    delay: int | None = None,
    chunk_id: int = 0,
    continuation: Any | None = None,
) -> pb.SessionRequest:
    """One ``SessionObservation`` message. ``continuation`` is a ``rows x action_dim`` array of the
    actions the robot will execute from ``cursor`` on (replaces the server's cached prefix)."""
    if cursor < 0 or sequence < 0:
        raise ValueError(f"observation.{'cursor' if cursor < 0 else 'sequence'}: must be non-negative")
    obs = observation if isinstance(observation, pb.Observation) else observation.to_proto()
    msg = pb.SessionObservation(sequence=int(sequence), cursor=int(cursor), observation=obs, chunk_id=int(chunk_id))
    if delay is not None:
        if delay < 0:
            raise ValueError(f"observation.delay: must be non-negative, got {delay}")
        msg.delay = int(delay)
    if continuation is not None:
        arr = np.asarray(continuation, dtype=np.float32)
        if arr.ndim != 2:
            raise ValueError(f"observation.continuation: expected rows x action_dim, got shape {arr.shape}")
        msg.continuation.shape.extend(int(d) for d in arr.shape)
        msg.continuation.values.extend(arr.reshape(-1).tolist())
    return pb.SessionRequest(observation=msg)


@dataclass
class _Scheduled:
    action: np.ndarray
    chunk_id: int


@dataclass
class _Outstanding:
    sequence: int
    cursor: int
    expires: int


class Clock:
    """The control clock of :meth:`Session.tick`: the executed step, the schedule by absolute step,
    the request trigger and the delay estimate. No I/O (the Rust client's ``session::Clock``).

    The delay estimate is the largest of the last :data:`DELAY_WINDOW` measured delays: the steps
    that actually passed between sending an observation and merging its chunk.
    """

    def __init__(self, mode: SessionMode | str | int, chunk_size: int, execution_steps: int, margin: int = 1):
        self.mode = SessionMode.parse(mode)
        self.chunk_size = int(chunk_size)
        self.execution_steps = min(max(int(execution_steps), 1), max(self.chunk_size, 1))
        self.margin = int(margin)
        self._step = 0
        self._schedule: dict[int, _Scheduled] = {}
        self._next_sequence = 1
        self._last_applied: int | None = None
        self._outstanding: _Outstanding | None = None
        self._delays: collections.deque[int] = collections.deque(maxlen=DELAY_WINDOW)
        self._missed = 0

    @property
    def step(self) -> int:
        """The next step to execute (the cursor)."""
        return self._step

    @property
    def missed(self) -> int:
        """Ticks that found no action."""
        return self._missed

    @property
    def delay(self) -> int | None:
        """The delay estimate in steps (``None`` before the first chunk)."""
        return max(self._delays) if self._delays else None

    @property
    def remaining(self) -> int:
        """Scheduled actions from the current step on."""
        return sum(1 for s in self._schedule if s >= self._step)

    def should_request(self) -> bool:
        """Whether an observation should be sent now: nothing outstanding (or its reply is
        overdue) and the schedule runs out before a new chunk can arrive."""
        if self._outstanding is not None and self._step < self._outstanding.expires:
            return False
        d = self.delay or 0
        refill = max(self.chunk_size - self.execution_steps, d + 1 + self.margin)
        return self.remaining <= refill

    def request_sent(self) -> tuple[int, int]:
        """Records an observation sent at the current step; returns its sequence and cursor."""
        sequence = self._next_sequence
        self._next_sequence += 1
        d = self.delay
        patience = 2 * (self.chunk_size if d is None else d) + self.chunk_size
        self._outstanding = _Outstanding(sequence, self._step, self._step + patience)
        return sequence, self._step

    def pop(self) -> tuple[int, np.ndarray | None, int]:
        """Pops the action of the current step and advances the clock: ``(step, action,
        chunk_id)``; ``action`` is ``None`` on a miss."""
        step = self._step
        got = self._schedule.pop(step, None)
        # Steps before the cursor can never run; drop what a late chunk left there.
        for s in [s for s in self._schedule if s < step]:
            del self._schedule[s]
        if got is None:
            self._missed += 1
        self._step += 1
        return (step, got.action, got.chunk_id) if got is not None else (step, None, 0)

    def notice(self, sequence: int) -> None:
        """A notice for ``sequence``: that observation will bring no chunk."""
        if self._outstanding is not None and self._outstanding.sequence == sequence:
            self._outstanding = None

    def merge(self, chunk: SessionChunk) -> bool:
        """Merges a chunk: stale or duplicated ones (``sequence`` not newer than the last merged)
        are dropped; CHUNK appends after what is scheduled, the other modes replace every step
        from the current one on. Returns whether it was merged."""
        if (self._last_applied is not None and chunk.sequence <= self._last_applied) or chunk.actions.shape[1] == 0:
            return False
        self._last_applied = chunk.sequence
        o = self._outstanding
        if o is not None and o.sequence == chunk.sequence:
            self._outstanding = None
            self._delays.append(min(max(self._step - o.cursor, 0), self.chunk_size))
        append_after = None
        if self.mode == SessionMode.CHUNK and self._schedule:
            append_after = max(self._schedule) + 1
        start = max(self._step if append_after is None else append_after, self._step)
        if append_after is None:
            self._schedule = {s: a for s, a in self._schedule.items() if self._step <= s < start}
        for j, action in enumerate(chunk.actions):
            s = chunk.start_step + j
            if s >= start:
                self._schedule[s] = _Scheduled(action, chunk.chunk_id)
        return True


class _End:
    """The stream ended: cleanly (``error`` is None) or with a typed error."""

    def __init__(self, error: errors.A4AError | None):
        self.error = error


_CLOSE = object()


class _Base:
    """What both handles share: the opened settings, the driver check, event conversion, tick state."""

    opened: SessionOpened
    """What the server said at open."""

    def __init__(self, margin: int):
        self._margin = margin
        self._driver: str | None = None
        self._next_sequence = 1
        self._end: _End | None = None
        self._closed = False
        self._clock: Clock | None = None
        self._merged: collections.deque[SessionChunk] = collections.deque(maxlen=MERGED_CHUNKS_KEPT)

    def _opened(self, msg: pb.SessionResponse) -> None:
        if msg.WhichOneof("msg") != "opened":
            raise errors.InvalidResponse(f"expected SessionOpened as the first message, got {msg.WhichOneof('msg')}")
        self.opened = SessionOpened.from_proto(msg.opened)
        self._clock = Clock(self.opened.mode, self.opened.chunk_size, self.opened.execution_steps, self._margin)

    def _use(self, driver: str) -> None:
        if self._driver is None:
            self._driver = driver
        elif self._driver != driver:
            raise RuntimeError("a session is driven either by send()/recv() or by tick(), not both")

    def _failure(self) -> errors.A4AError:
        if self._end is not None and self._end.error is not None:
            return self._end.error
        return errors.SessionClosed("the session is closed" if self._closed else "the server ended the session")

    def _check_open(self) -> None:
        if self._closed or self._end is not None:
            raise self._failure()

    def _event(self, msg: pb.SessionResponse) -> SessionEvent | None:
        kind = msg.WhichOneof("msg")
        if kind == "chunk":
            return SessionChunk.from_proto(msg.chunk, self.opened.action_dim)
        if kind == "notice":
            return SessionNotice.from_proto(msg.notice)
        if kind == "opened":
            raise errors.InvalidResponse("a second SessionOpened on an open session")
        return None  # a message kind newer than this client: skip it

    def _apply(self, event: SessionEvent) -> None:
        assert self._clock is not None
        if isinstance(event, SessionChunk):
            if self._clock.merge(event):
                self._merged.append(event)
        else:
            self._clock.notice(event.sequence)

    def _take_sequence(self, sequence: int | None) -> int:
        seq = self._next_sequence if sequence is None else int(sequence)
        self._next_sequence = max(self._next_sequence, seq + 1)
        return seq

    def _tick_request(self, observe: Callable[[], Observation]) -> tuple[int, pb.SessionRequest] | None:
        assert self._clock is not None
        if not self._clock.should_request():
            return None
        delay = self._clock.delay
        sequence, cursor = self._clock.request_sent()
        return sequence, observation_request(observe(), cursor, sequence, delay=delay)

    def _tick_pop(self, sent: int | None) -> Tick:
        assert self._clock is not None
        step, action, chunk_id = self._clock.pop()
        return Tick(step, action, chunk_id, sent)

    @property
    def missed(self) -> int:
        """Ticks that found no action so far."""
        return self._clock.missed if self._clock is not None else 0

    @property
    def delay(self) -> int | None:
        """The tick clock's delay estimate in steps (``None`` before the first merged chunk)."""
        return self._clock.delay if self._clock is not None else None

    @property
    def step(self) -> int:
        """The tick clock's next step."""
        return self._clock.step if self._clock is not None else 0

    def merged_chunks(self) -> list[SessionChunk]:
        """The chunks :meth:`tick` merged, oldest first (the last :data:`MERGED_CHUNKS_KEPT`)."""
        return list(self._merged)


class Session(_Base):
    """An open session (blocking). Open it with :meth:`a4a.Client.session`; close it (or leave the
    ``with`` block) to half-close the stream, which frees the session on the server at once.

    >>> with client.session("pi0_tiny", "rtc", control_period=0.05, seed=0) as s:   # doctest: +SKIP
    ...     seq = s.send(obs, cursor=0)
    ...     chunk = s.recv(timeout=5)          # SessionChunk (or SessionNotice)
    ...     chunk.start_step, chunk.actions    # 0, (chunk_size, action_dim) float32
    """

    def __init__(self, stub: Any, open_msg: pb.SessionRequest, *, metadata: Any = None, timeout: float | None = None, margin: int = 1):
        super().__init__(margin)
        self._outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._outbox.put(open_msg)
        # No deadline on the stream: a session lasts as long as the robot runs (the server ends
        # idle ones). `timeout` bounds the wait for SessionOpened.
        self._call = stub.Session(self._requests(), metadata=metadata)
        self._reader = threading.Thread(target=self._read, name="a4a-session-reader", daemon=True)
        self._reader.start()
        try:
            first = self._inbox.get(timeout=timeout)
        except queue.Empty:
            self._abort()
            raise errors.DeadlineExceeded(f"no SessionOpened within {timeout} s", code=grpc.StatusCode.DEADLINE_EXCEEDED) from None
        try:
            if isinstance(first, _End):
                raise first.error or errors.InvalidResponse("the session ended before it opened")
            self._opened(first)
        except BaseException:
            self._abort()
            raise

    def _requests(self) -> Iterator[pb.SessionRequest]:
        while True:
            msg = self._outbox.get()
            if msg is _CLOSE:
                return  # the half-close
            yield msg

    def _read(self) -> None:
        end = _End(None)
        try:
            for msg in self._call:
                self._inbox.put(msg)
        except grpc.RpcError as e:
            if not (self._closed and e.code() == grpc.StatusCode.CANCELLED):
                end = _End(errors.from_rpc_error(e))
        except Exception as e:  # pragma: no cover - a grpcio failure, not the server's
            end = _End(errors.A4AError(f"session stream failed: {e}"))
        self._end = end
        self._inbox.put(end)
        self._outbox.put(_CLOSE)  # releases grpcio's request thread if the server ended first

    def _abort(self) -> None:
        self._closed = True
        self._call.cancel()
        self._outbox.put(_CLOSE)
        self._reader.join(CLOSE_TIMEOUT_S)

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __iter__(self) -> Iterator[SessionEvent]:
        """Every event until the stream ends (a clean end stops the iteration, an error raises)."""
        while True:
            try:
                yield self.recv()
            except errors.SessionClosed:
                return

    def send(
        self,
        observation: Observation | pb.Observation,
        cursor: int,
        *,
        sequence: int | None = None,
        delay: int | None = None,
        chunk_id: int = 0,
        continuation: Any | None = None,
    ) -> int:
        """Queues an observation taken at absolute step ``cursor`` and returns its sequence number
        at once (without waiting for the server).

        ``sequence`` defaults to one more than the largest sent so far (from 1); ``delay`` is the
        client's estimate in control steps of the actions executed before the chunk arrives
        (default: the server's own estimate); ``chunk_id`` the chunk being executed at ``cursor``
        (0: the last one sent); ``continuation`` the actions the robot will execute from
        ``cursor`` on (``rows x action_dim``). Raises the error that ended the session, or
        :class:`errors.SessionClosed`.
        """
        self._use("send")
        self._check_open()
        seq = self._take_sequence(sequence)
        self._outbox.put(observation_request(observation, cursor, seq, delay=delay, chunk_id=chunk_id, continuation=continuation))
        return seq

    def recv(self, timeout: float | None = None) -> SessionEvent:
        """The next :class:`SessionChunk` or :class:`SessionNotice`, waiting up to ``timeout``
        seconds (``None``: for ever; then :class:`TimeoutError`). Events that arrived before the
        stream ended are delivered first; then the error that ended it is raised (typed, with the
        field path), or :class:`errors.SessionClosed` for a clean end."""
        self._use("send")
        while True:
            item = self._get(timeout)
            if isinstance(item, _End):
                raise self._failure()
            event = self._event(item)
            if event is not None:
                return event

    def _get(self, timeout: float | None) -> Any:
        try:
            item = self._inbox.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"no session message within {timeout} s") from None
        if isinstance(item, _End):
            self._inbox.put(item)  # every later call sees the end too
        return item

    def tick(self, observe: Callable[[], Observation]) -> Tick:
        """One control tick: merges the chunks that arrived, sends an observation from
        ``observe()`` when the schedule runs low (taken before this tick's action executes, so its
        cursor is this step), then pops this step's action. Never waits for the network; raises
        once the stream has failed."""
        self._use("tick")
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, _End):
                self._inbox.put(item)
                raise self._failure()
            event = self._event(item)
            if event is not None:
                self._apply(event)
        self._check_open()
        sent = None
        request = self._tick_request(observe)
        if request is not None:
            sent, msg = request
            self._outbox.put(msg)
        return self._tick_pop(sent)

    def close(self, timeout: float = CLOSE_TIMEOUT_S) -> None:
        """Half-closes the stream (the server frees the session at once, dropping a job in
        flight) and waits up to ``timeout`` s for the server to end it, then cancels."""
        if self._closed:
            return
        self._closed = True
        self._outbox.put(_CLOSE)
        self._reader.join(timeout)
        if self._reader.is_alive():
            self._call.cancel()
            self._reader.join(timeout)


class AsyncSession(_Base):
    """The asyncio twin of :class:`Session` (``grpc.aio``): ``send``, ``recv``, ``tick`` and
    ``close`` are coroutines. Open it with ``async with client.session(...) as s`` or
    ``s = await client.session(...)`` on an :class:`a4a.AsyncClient`."""

    def __init__(self, margin: int = 1):
        super().__init__(margin)
        self._inbox: asyncio.Queue[Any] = asyncio.Queue()
        self._call: Any = None
        self._reader: asyncio.Task[None] | None = None

    @classmethod
    async def open(
        cls, stub: Any, open_msg: pb.SessionRequest, *, metadata: Any = None, timeout: float | None = None, margin: int = 1
    ) -> "AsyncSession":
        """Opens a session on a ``grpc.aio`` stub and waits for SessionOpened."""
        self = cls(margin)
        self._call = stub.Session(metadata=metadata)
        self._reader = asyncio.create_task(self._read())
        try:
            try:
                await self._call.write(open_msg)
            except (grpc.RpcError, asyncio.InvalidStateError):
                pass  # the call already failed: the reader has (or will have) the status
            try:
                first = await asyncio.wait_for(self._inbox.get(), timeout)
            except asyncio.TimeoutError:
                raise errors.DeadlineExceeded(f"no SessionOpened within {timeout} s", code=grpc.StatusCode.DEADLINE_EXCEEDED) from None
            if isinstance(first, _End):
                raise first.error or errors.InvalidResponse("the session ended before it opened")
            self._opened(first)
        except BaseException:
            await self._abort()
            raise
        return self

    async def _read(self) -> None:
        end = _End(None)
        try:
            while True:
                msg = await self._call.read()
                if msg is grpc.aio.EOF:
                    break
                await self._inbox.put(msg)
        except grpc.RpcError as e:
            if not (self._closed and e.code() == grpc.StatusCode.CANCELLED):
                end = _End(errors.from_rpc_error(e))
        except asyncio.CancelledError:
            pass
        self._end = end
        await self._inbox.put(end)

    async def _abort(self) -> None:
        self._closed = True
        self._call.cancel()
        if self._reader is not None:
            try:
                await asyncio.wait_for(self._reader, CLOSE_TIMEOUT_S)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass

    async def __aenter__(self) -> "AsyncSession":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def __aiter__(self) -> AsyncIterator[SessionEvent]:
        """Every event until the stream ends (a clean end stops the iteration, an error raises)."""
        while True:
            try:
                yield await self.recv()
            except errors.SessionClosed:
                return

    async def _write(self, msg: pb.SessionRequest) -> None:
        try:
            await self._call.write(msg)
        except (grpc.RpcError, asyncio.InvalidStateError):
            # The stream ended under us; the reader records why.
            if self._reader is not None:
                await asyncio.wait({self._reader}, timeout=CLOSE_TIMEOUT_S)
            raise self._failure() from None

    async def send(
        self,
        observation: Observation | pb.Observation,
        cursor: int,
        *,
        sequence: int | None = None,
        delay: int | None = None,
        chunk_id: int = 0,
        continuation: Any | None = None,
    ) -> int:
        """Writes an observation taken at absolute step ``cursor``; returns its sequence number
        without waiting for the answer. Arguments as :meth:`Session.send`."""
        self._use("send")
        self._check_open()
        seq = self._take_sequence(sequence)
        await self._write(observation_request(observation, cursor, seq, delay=delay, chunk_id=chunk_id, continuation=continuation))
        return seq

    async def recv(self, timeout: float | None = None) -> SessionEvent:
        """The next event, as :meth:`Session.recv` (:class:`TimeoutError` after ``timeout`` s)."""
        self._use("send")
        while True:
            try:
                item = await asyncio.wait_for(self._inbox.get(), timeout)
            except asyncio.TimeoutError:
                raise TimeoutError(f"no session message within {timeout} s") from None
            if isinstance(item, _End):
                self._inbox.put_nowait(item)
                raise self._failure()
            event = self._event(item)
            if event is not None:
                return event

    async def tick(self, observe: Callable[[], Observation]) -> Tick:
        """One control tick, as :meth:`Session.tick`; awaits only the write of an observation."""
        self._use("tick")
        while not self._inbox.empty():
            item = self._inbox.get_nowait()
            if isinstance(item, _End):
                self._inbox.put_nowait(item)
                raise self._failure()
            event = self._event(item)
            if event is not None:
                self._apply(event)
        self._check_open()
        sent = None
        request = self._tick_request(observe)
        if request is not None:
            sent, msg = request
            await self._write(msg)
        return self._tick_pop(sent)

    async def close(self, timeout: float = CLOSE_TIMEOUT_S) -> None:
        """Half-closes the stream and waits up to ``timeout`` s for the server to end it, then
        cancels."""
        if self._closed:
            return
        self._closed = True
        try:
            await self._call.done_writing()
        except (grpc.RpcError, asyncio.InvalidStateError):
            pass
        if self._reader is not None:
            done, _ = await asyncio.wait({self._reader}, timeout=timeout)
            if not done:
                self._call.cancel()
                await asyncio.wait({self._reader}, timeout=timeout)


class AsyncSessionOpener:
    """What :meth:`a4a.AsyncClient.session` returns: await it for an :class:`AsyncSession`, or use
    it as ``async with`` (closed on exit)."""

    def __init__(self, open: Callable[[], Any]):
        self._open = open
        self._session: AsyncSession | None = None

    def __await__(self) -> Any:
        return self._open().__await__()

    async def __aenter__(self) -> AsyncSession:
        self._session = await self._open()
        return self._session

    async def __aexit__(self, *exc: Any) -> None:
        if self._session is not None:
            await self._session.close()


__all__ = [
    "AsyncSession",
    "AsyncSessionOpener",
    "Clock",
    "PrefixSchedule",
    "RtcOptions",
    "Session",
    "SessionChunk",
    "SessionEvent",
    "SessionMode",
    "SessionNotice",
    "SessionOpened",
    "Tick",
    "observation_request",
    "open_request",
]

