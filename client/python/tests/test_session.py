"""Robot control sessions (the ``Session`` stream) against a running server, and the tick clock."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from a4a import AsyncClient, Client, Clock, Observation, SessionChunk, SessionMode, SessionNotice, errors
from a4a.v1 import policy_pb2 as pb

# Generous bound on any one wait for the server (a debug build); never asserted on.
WAIT_S = 60
PERIOD_S = 0.05


def _observation(info: pb.ModelInfo, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    images = {c.name: rng.integers(0, 256, size=(c.height, c.width, 3), dtype=np.uint8) for c in info.cameras}
    state = rng.standard_normal(info.state_dim).astype(np.float32)
    return Observation(images=images, state=state, instruction="pick up the red cube")


def _chunk(session, timeout: float = WAIT_S) -> SessionChunk:
    event = session.recv(timeout=timeout)
    assert isinstance(event, SessionChunk), event
    return event


def test_chunk_session_opens_and_closes(client):
    info = client.get_model("pi0_tiny")
    with client.session("pi0_tiny", "chunk", control_period=PERIOD_S) as s:
        o = s.opened
        assert o.model == "pi0_tiny"
        assert o.mode == SessionMode.CHUNK
        assert (o.chunk_size, o.action_dim) == (info.chunk_size, info.action_dim)
        assert o.execution_steps == info.chunk_size  # CHUNK's default: the whole chunk
        assert set(o.supported_modes) == set(SessionMode)  # π0 can do every mode
        assert o.generation > 0 and o.session_id
        assert o.idle_timeout > 0
        with pytest.raises(TimeoutError):
            s.recv(timeout=0)  # nothing sent, nothing to receive
    with pytest.raises(errors.SessionClosed):
        s.send(_observation(info, 0), cursor=0)
    with pytest.raises(errors.SessionClosed):
        s.recv(timeout=WAIT_S)


def test_sequence_and_cursor_round_trip(client):
    info = client.get_model("pi0_tiny")
    obs = _observation(info, 1)
    with client.session("pi0_tiny", SessionMode.CHUNK, control_period=PERIOD_S, seed=5) as s:
        assert s.send(obs, cursor=0) == 1
        a = _chunk(s)
        assert (a.sequence, a.start_step, a.generation) == (1, 0, s.opened.generation)
        assert a.actions.dtype == np.float32
        assert a.actions.shape == (info.chunk_size, info.action_dim)
        assert np.isfinite(a.actions).all()
        assert a.mode == SessionMode.CHUNK and a.continuation_steps == 0
        assert a.timing is not None and a.timing.total > 0
        np.testing.assert_array_equal(a.action_at(a.start_step), a.actions[0])
        assert a.action_at(a.end_step) is None
        # With a session seed, observation `sequence` is sampled with seed + sequence.
        np.testing.assert_array_equal(a.actions, client.predict("pi0_tiny", obs, seed=5 + 1).actions)

        assert s.send(obs, cursor=10) == 2
        b = _chunk(s)
        assert (b.sequence, b.start_step) == (2, 10)
        assert b.chunk_id > a.chunk_id
        np.testing.assert_array_equal(b.actions, client.predict("pi0_tiny", obs, seed=5 + 2).actions)

        # A repeated or older sequence is answered with a notice and never runs.
        s.send(obs, cursor=10, sequence=2)
        dup = s.recv(timeout=WAIT_S)
        assert isinstance(dup, SessionNotice) and (dup.sequence, dup.kind) == (2, "DUPLICATE")
        s.send(obs, cursor=10, sequence=1)
        old = s.recv(timeout=WAIT_S)
        assert isinstance(old, SessionNotice) and (old.sequence, old.kind) == (1, "OUT_OF_ORDER")
        assert not old.superseded
        # The session goes on; an equal cursor is fine. Iterating yields the same events.
        assert s.send(obs, cursor=10) == 3
        c = next(iter(s))
        assert isinstance(c, SessionChunk)
        assert (c.sequence, c.start_step) == (3, 10) and c.chunk_id > b.chunk_id


def test_generation_increases_with_every_session(client):
    with client.session("pi0_tiny", control_period=PERIOD_S) as first:
        g1 = first.opened.generation
    with client.session("pi05_tiny", "chunk", control_period=PERIOD_S) as second:
        g2 = second.opened.generation
        info = client.get_model("pi05_tiny")
        second.send(_observation(info, 2), cursor=0)
        assert _chunk(second).generation == g2
    assert g2 > g1


@pytest.mark.parametrize("model", ["pi0_tiny", "pi05_tiny"])
def test_rtc_session_continues_the_executed_chunk(client, model):
    info = client.get_model(model)
    h = info.chunk_size
    with client.session(model, "rtc", control_period=PERIOD_S, execution_steps=h // 2, seed=0) as s:
        assert s.opened.mode == SessionMode.RTC
        assert s.opened.execution_steps == h // 2
        assert s.opened.rtc is not None and s.opened.rtc.guided_horizon == h - h // 2
        s.send(_observation(info, 3), cursor=0)
        cold = _chunk(s)
        assert cold.mode == SessionMode.RTC
        assert cold.continuation_steps == 0  # nothing to continue yet
        # Three steps into the first chunk, with the client's delay estimate of two steps.
        s.send(_observation(info, 4), cursor=3, delay=2)
        warm = _chunk(s)
        assert warm.start_step == 3
        assert warm.continuation_steps == h - 3  # the rest of the chunk being executed
        assert warm.guided_horizon == min(h - h // 2, h - 3)
        assert warm.delay == 2
        assert np.isfinite(warm.actions).all()
        # An explicit continuation replaces the server's cached prefix.
        s.send(_observation(info, 5), cursor=4, continuation=warm.actions[1:6])
        assert _chunk(s).continuation_steps == 5


def test_session_refusals_are_typed(client):
    # Both tiny π0 checkpoints can do every mode; a stage-one model can do none.
    with pytest.raises(errors.FailedPrecondition) as e:
        client.session("pi0_affordance", "rtc", control_period=PERIOD_S)
    assert e.value.code.name == "FAILED_PRECONDITION"
    assert "pi0_affordance" in e.value.message
    with pytest.raises(errors.NotFound) as e:
        client.session("no_such_model", control_period=PERIOD_S)
    assert e.value.field == "model"
    info = client.get_model("pi0_tiny")
    with pytest.raises(errors.InvalidArgument) as e:
        client.session("pi0_tiny", "rtc", control_period=PERIOD_S, execution_steps=info.chunk_size + 1)
    assert e.value.field == "open.execution_steps"
    with pytest.raises(ValueError, match="open.control_period_us"):
        client.session("pi0_tiny", control_period=0)
    with pytest.raises(ValueError, match="open.mode"):
        client.session("pi0_tiny", "bogus", control_period=PERIOD_S)


def test_errors_end_the_session_with_the_field_path(client):
    info = client.get_model("pi0_tiny")
    with client.session("pi0_tiny", control_period=PERIOD_S) as s:
        bad = _observation(info, 6)
        bad.state = np.zeros(info.state_dim + 1, dtype=np.float32)
        s.send(bad, cursor=0)
        with pytest.raises(errors.InvalidArgument) as e:
            s.recv(timeout=WAIT_S)
        assert e.value.field == "observation.state"
        # Once ended, every later call raises the same error.
        with pytest.raises(errors.InvalidArgument):
            s.send(_observation(info, 7), cursor=1)
    with client.session("pi0_tiny", control_period=PERIOD_S) as s:
        s.send(_observation(info, 8), cursor=5)
        _chunk(s)
        s.send(_observation(info, 9), cursor=4)
        with pytest.raises(errors.InvalidArgument) as e:
            s.recv(timeout=WAIT_S)
        assert e.value.field == "observation.cursor"


def test_every_observation_is_answered_once_when_superseded(client):
    # Back-to-back observations: whichever ran no earlier than a newer one arrived is SUPERSEDED
    # (how many depends on the server's speed, so no count is asserted), every sequence gets
    # exactly one answer, and the newest always produces a chunk.
    info = client.get_model("pi0_tiny")
    n = 6
    with client.session("pi0_tiny", "rtc", control_period=PERIOD_S) as s:
        sent = [s.send(_observation(info, 10 + i), cursor=i) for i in range(n)]
        answers: dict[int, SessionChunk | SessionNotice] = {}
        while sent[-1] not in answers:
            event = s.recv(timeout=WAIT_S)
            assert event.sequence not in answers, f"sequence {event.sequence} answered twice"
            answers[event.sequence] = event
        assert sorted(answers) == sent
        assert isinstance(answers[sent[-1]], SessionChunk)
        notices = [e for e in answers.values() if isinstance(e, SessionNotice)]
        assert all(e.superseded and e.detail for e in notices)
        chunks = [e for e in answers.values() if isinstance(e, SessionChunk)]
        assert [c.chunk_id for c in chunks] == sorted(c.chunk_id for c in chunks)
        assert all(c.start_step == c.sequence - 1 for c in chunks)
        with pytest.raises(TimeoutError):
            s.recv(timeout=0)


def test_session_cap_is_resource_exhausted(one_session_server):
    with Client(one_session_server, timeout=WAIT_S) as client:
        info = client.get_model("pi0_tiny")
        with client.session("pi0_tiny", control_period=PERIOD_S) as held:
            with pytest.raises(errors.ResourceExhausted) as e:
                client.session("pi0_tiny", control_period=PERIOD_S)
            assert e.value.code.name == "RESOURCE_EXHAUSTED"
            # The open session is unaffected.
            held.send(_observation(info, 20), cursor=0)
            assert _chunk(held).sequence == 1


def test_tick_executes_merged_chunks_by_absolute_step(client):
    info = client.get_model("pi0_tiny")
    h = info.chunk_size
    observed: list[int] = []

    def observe() -> Observation:
        observed.append(len(observed))
        return _observation(info, 30 + len(observed))

    ticks = []
    with client.session("pi0_tiny", "rtc", control_period=PERIOD_S, execution_steps=h // 2, seed=1) as s:
        executed = 0
        deadline = time.monotonic() + 4 * WAIT_S  # a bound on the loop, not an assertion
        while executed < 2 * h and time.monotonic() < deadline:
            t = s.tick(observe)
            ticks.append(t)
            executed += t.action is not None
            time.sleep(0.005)
        merged = {c.chunk_id: c for c in s.merged_chunks()}
        missed, step = s.missed, s.step
        with pytest.raises(RuntimeError):
            s.recv(timeout=0)  # tick() drives this session
    assert executed == 2 * h
    assert [t.step for t in ticks] == list(range(len(ticks)))
    assert step == len(ticks) and missed == sum(t.action is None for t in ticks)
    assert ticks[0].sent == 1 and ticks[0].action is None  # the first tick asks, nothing is there yet
    sent = [t.sent for t in ticks if t.sent is not None]
    assert sent == list(range(1, len(sent) + 1)) and len(sent) == len(observed) >= 2
    assert len(merged) >= 2
    for t in ticks:
        if t.action is not None:
            np.testing.assert_array_equal(t.action, merged[t.chunk_id].action_at(t.step))
    assert s.delay is not None and 0 <= s.delay <= h


def test_clock_replaces_by_absolute_step_and_measures_the_delay():
    def chunk(sequence, chunk_id, start, base, steps):
        actions = (base + np.arange(steps, dtype=np.float32)).reshape(steps, 1)
        return SessionChunk(sequence, 1, chunk_id, start, actions, 4, 0, 0, 0, SessionMode.RTC, None, 0)

    clock = Clock("rtc", 8, 4, 1)
    assert clock.should_request()
    assert clock.request_sent() == (1, 0)
    assert not clock.should_request()  # one observation outstanding
    for _ in range(3):
        assert clock.pop()[1] is None
    assert clock.missed == 3
    assert clock.merge(chunk(1, 1, 0, 0.0, 8))
    assert clock.delay == 3
    step, action, _ = clock.pop()
    assert (step, float(action[0])) == (3, 3.0)  # steps already past are skipped
    assert clock.should_request()  # 4 remain of refill max(8 - 4, 3 + 1 + 1) = 5
    assert clock.request_sent() == (2, 4)
    clock.pop()
    clock.pop()
    assert clock.merge(chunk(2, 2, 4, 100.0, 8))
    _, action, chunk_id = clock.pop()
    assert (float(action[0]), chunk_id) == (102.0, 2)
    assert not clock.merge(chunk(1, 1, 0, 0.0, 8))  # an older chunk never overwrites a newer one
    assert float(clock.pop()[1][0]) == 103.0


def test_clock_chunk_mode_appends_and_re_requests_a_lost_reply():
    def chunk(sequence, start, base):
        actions = (base + np.arange(4, dtype=np.float32)).reshape(4, 1)
        return SessionChunk(sequence, 1, sequence, start, actions, 4, 0, 0, 0, SessionMode.CHUNK, None, 0)

    clock = Clock(SessionMode.CHUNK, 4, 4, 0)
    clock.request_sent()
    clock.merge(chunk(1, 0, 0.0))
    clock.pop()
    clock.request_sent()
    clock.merge(chunk(2, 1, 10.0))
    assert [float(clock.pop()[1][0]) for _ in range(4)] == [1.0, 2.0, 3.0, 13.0]

    clock = Clock("rtc", 4, 2, 0)
    clock.request_sent()
    waited = 0
    while not clock.should_request():
        clock.pop()
        waited += 1
    assert waited == 2 * 4 + 4
    clock.notice(99)
    seq, _ = clock.request_sent()
    clock.notice(seq)
    assert clock.should_request()  # a notice for the outstanding sequence frees the trigger


def test_async_session(server):
    async def run():
        async with AsyncClient(server, timeout=WAIT_S) as c:
            info = await c.get_model("pi0_tiny")
            obs = _observation(info, 40)
            async with c.session("pi0_tiny", "rtc", control_period=PERIOD_S, seed=3) as s:
                assert s.opened.mode == SessionMode.RTC
                assert await s.send(obs, cursor=0) == 1
                a = await s.recv(timeout=WAIT_S)
                assert isinstance(a, SessionChunk) and (a.sequence, a.start_step) == (1, 0)
                assert a.generation == s.opened.generation
                np.testing.assert_array_equal(a.actions, (await c.predict("pi0_tiny", obs, seed=3 + 1)).actions)
                await s.send(obs, cursor=2, delay=1)
                b = await s.recv(timeout=WAIT_S)
                assert isinstance(b, SessionChunk) and b.start_step == 2 and b.continuation_steps == info.chunk_size - 2
                await s.send(obs, cursor=2, sequence=2)
                async for dup in s:
                    assert isinstance(dup, SessionNotice) and (dup.sequence, dup.kind) == (2, "DUPLICATE")
                    break
                else:
                    pytest.fail("the stream ended before the notice")
            with pytest.raises(errors.SessionClosed):
                await s.send(obs, cursor=3)

            with pytest.raises(errors.FailedPrecondition):
                await c.session("pi0_affordance", control_period=PERIOD_S)
            with pytest.raises(errors.NotFound):
                async with c.session("no_such_model", control_period=PERIOD_S):
                    pass

            info05 = await c.get_model("pi05_tiny")
            s = await c.session("pi05_tiny", "chunk", control_period=PERIOD_S)
            try:
                assert s.opened.generation > a.generation
                executed = 0
                deadline = time.monotonic() + 4 * WAIT_S  # a bound on the loop, not an assertion
                ticks = []
                while executed < 3 and time.monotonic() < deadline:
                    t = await s.tick(lambda: _observation(info05, 41))
                    ticks.append(t)
                    executed += t.action is not None
                    await asyncio.sleep(0.005)
                assert executed == 3 and ticks[0].sent == 1
                merged = {m.chunk_id: m for m in s.merged_chunks()}
                for t in ticks:
                    if t.action is not None:
                        np.testing.assert_array_equal(t.action, merged[t.chunk_id].action_at(t.step))
            finally:
                await s.close()

            bad = _observation(info, 42)
            bad.state = np.zeros(info.state_dim + 1, dtype=np.float32)
            async with c.session("pi0_tiny", control_period=PERIOD_S) as s:
                await s.send(bad, cursor=0)
                with pytest.raises(errors.InvalidArgument) as e:
                    await s.recv(timeout=WAIT_S)
                assert e.value.field == "observation.state"

    asyncio.run(run())
