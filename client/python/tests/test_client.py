"""The Python client against a running server: the same surface as the Rust crate."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from PIL import Image

from a4a import AsyncClient, Observation, StepEvent, StreamEnd, errors
from a4a.v1 import policy_pb2 as pb


def _observation(info: pb.ModelInfo, rng: np.random.Generator, fmt: str = "raw") -> Observation:
    images = {c.name: rng.integers(0, 256, size=(c.height, c.width, 3), dtype=np.uint8) for c in info.cameras}
    state = rng.standard_normal(info.state_dim).astype(np.float32) if info.state_dim else None
    return Observation(images=images, state=state, instruction="pick up the red cube", image_format=fmt)


def test_list_and_get_models(client):
    names = [m.name for m in client.list_models()]
    assert names == ["pi0_tiny", "pi05_tiny", "pi0_affordance"]
    info = client.get_model("pi0_tiny")
    assert info.family == pb.FAMILY_PI0
    assert info.stage == pb.STAGE_ACTION
    assert info.chunk_size > 0 and info.action_dim > 0
    assert client.health("pi0_tiny") == "SERVING"


def test_predict_returns_numpy_chunk_and_is_seeded(client):
    info = client.get_model("pi0_tiny")
    obs = _observation(info, np.random.default_rng(0))
    a = client.predict("pi0_tiny", obs, seed=7)
    b = client.predict("pi0_tiny", obs, seed=7)
    c = client.predict("pi0_tiny", obs, seed=8)
    assert a.actions.dtype == np.float32
    assert a.actions.shape == (info.chunk_size, info.action_dim)
    assert np.isfinite(a.actions).all()
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)
    assert a.timing is not None and a.timing.batch_size >= 1 and a.timing.total > 0


def test_explicit_noise_matches_across_clients(client):
    info = client.get_model("pi05_tiny")
    obs = _observation(info, np.random.default_rng(1))
    noise = np.random.default_rng(2).standard_normal(tuple(info.noise_shape)).astype(np.float32)
    a = client.predict("pi05_tiny", obs, noise=noise, num_steps=3)
    b = client.predict("pi05_tiny", obs, noise=noise, num_steps=3)
    np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_encoded_and_pil_images(client, fmt):
    info = client.get_model("pi0_tiny")
    rng = np.random.default_rng(3)
    cam = info.cameras[0]
    arr = rng.integers(0, 256, size=(cam.height, cam.width, 3), dtype=np.uint8)
    state = np.zeros(info.state_dim, dtype=np.float32)
    raw = client.predict("pi0_tiny", Observation(images={cam.name: arr}, state=state, instruction="x"), seed=1)
    # PNG is lossless: the same pixels give the same actions as raw RGB8.
    enc = client.predict("pi0_tiny", Observation(images={cam.name: Image.fromarray(arr)}, state=state, instruction="x", image_format=fmt), seed=1)
    assert enc.actions.shape == raw.actions.shape
    if fmt == "png":
        np.testing.assert_array_equal(enc.actions, raw.actions)


def test_stream_delivers_every_step_then_timing(client):
    info = client.get_model("pi0_tiny")
    obs = _observation(info, np.random.default_rng(4))
    unary = client.predict("pi0_tiny", obs, seed=11)
    events = list(client.predict_stream("pi0_tiny", obs, seed=11))
    steps = [e for e in events if isinstance(e, StepEvent)]
    assert [s.index for s in steps] == list(range(info.chunk_size))
    assert isinstance(events[-1], StreamEnd)
    np.testing.assert_allclose(np.stack([s.action for s in steps]), unary.actions, rtol=0, atol=1e-6)


def test_errors_are_typed_with_field_paths(client):
    info = client.get_model("pi0_tiny")
    obs = _observation(info, np.random.default_rng(5))
    obs.state = np.zeros(info.state_dim + 1, dtype=np.float32)
    with pytest.raises(errors.InvalidArgument) as e:
        client.predict("pi0_tiny", obs)
    assert e.value.field == "observation.state"
    assert e.value.code.name == "INVALID_ARGUMENT"
    with pytest.raises(errors.NotFound) as e:
        client.get_model("no_such_model")
    assert e.value.field == "model"
    with pytest.raises(errors.FailedPrecondition):
        client.predict_affordance("pi0_tiny", _observation(info, np.random.default_rng(6)), np.zeros((4, 2, 3), np.float32))
    with pytest.raises(errors.Unavailable):
        from a4a import Client

        Client("127.0.0.1:1", timeout=2).list_models()


def test_client_side_checks_name_the_field():
    with pytest.raises(ValueError, match=r'observation.images\["cam"\]'):
        Observation(images={"cam": np.zeros((4, 4), dtype=np.float32)}).to_proto()
    with pytest.raises(ValueError, match="observation.state"):
        Observation(state=np.zeros((2, 2))).to_proto()


def test_affordance_tracks_and_motions(client):
    info = client.get_model("pi0_affordance")
    assert info.stage == pb.STAGE_AFFORDANCE
    aff = info.affordance
    rng = np.random.default_rng(7)
    obs = _observation(info, rng)
    points = rng.uniform(-0.2, 0.2, size=(aff.num_points, aff.context_frames, 3)).astype(np.float32)
    points[:, :, 2] += 0.6
    valid = np.ones(aff.num_points, dtype=bool)
    valid[-1] = False
    out = client.predict_affordance("pi0_affordance", obs, points, valid, fit_rigid_motion=True, robust=True, seed=3)
    assert out.tracks.shape == (aff.num_points, aff.horizon, 3)
    assert np.isfinite(out.tracks).all()
    assert len(out.motions) == aff.horizon
    assert all(m.rotation.shape == (4,) and m.translation.shape == (3,) for m in out.motions)
    short = client.predict_affordance("pi0_affordance", obs, points, valid, horizon=2, seed=3)
    np.testing.assert_allclose(short.tracks, out.tracks[:, :2], atol=1e-6)


def test_async_client(server):
    async def run():
        async with AsyncClient(server, timeout=60) as c:
            assert [m.name for m in await c.list_models()][0] == "pi0_tiny"
            info = await c.get_model("pi0_tiny")
            obs = _observation(info, np.random.default_rng(8))
            # Concurrent requests from one client share the server's batcher.
            chunks = await asyncio.gather(*(c.predict("pi0_tiny", obs, seed=s) for s in range(4)))
            assert all(ch.actions.shape == (info.chunk_size, info.action_dim) for ch in chunks)
            streamed = [e async for e in c.predict_stream("pi0_tiny", obs, seed=0)]
            np.testing.assert_allclose(np.stack([e.action for e in streamed if isinstance(e, StepEvent)]), chunks[0].actions, atol=1e-6)
            with pytest.raises(errors.InvalidArgument):
                await c.predict("pi0_tiny", Observation(state=[0.0]))

    asyncio.run(run())
