"""Synchronous and asyncio clients of the ``a4a.v1.PolicyService``.

Both have the same methods; :class:`AsyncClient`'s are coroutines (and ``predict_stream`` an async
iterator, ``session`` an awaitable async context manager). Arrays go in and come out as numpy; errors are the typed exceptions of
:mod:`a4a.errors`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, AsyncIterator, Iterator

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from a4a import errors
from a4a._types import (
    ActionChunk,
    Affordance,
    Observation,
    StreamEvent,
    affordance_from_proto,
    chunk_from_proto,
    point_tracks_proto,
    stream_event_from_proto,
)
from a4a.session import AsyncSession, AsyncSessionOpener, RtcOptions, Session, SessionMode, open_request
from a4a.v1 import policy_pb2 as pb
from a4a.v1 import policy_pb2_grpc as pb_grpc

MAX_MESSAGE_BYTES = 64 << 20
"""Largest message the client sends or accepts (the server's default)."""


@dataclass(frozen=True)
class Tls:
    """TLS settings: the CA that signed the server's certificate, and optionally a client identity
    for mutual TLS. Each is PEM bytes or a path to a PEM file."""

    ca: bytes | str | Path | None = None
    cert: bytes | str | Path | None = None
    key: bytes | str | Path | None = None
    server_name: str | None = None

    def credentials(self) -> grpc.ChannelCredentials:
        return grpc.ssl_channel_credentials(_pem(self.ca), _pem(self.key), _pem(self.cert))


def _pem(v: bytes | str | Path | None) -> bytes | None:
    if v is None or isinstance(v, bytes):
        return v
    return Path(v).read_bytes()


def _target(endpoint: str) -> str:
    for scheme in ("http://", "https://", "grpc://"):
        if endpoint.startswith(scheme):
            return endpoint[len(scheme) :].rstrip("/")
    return endpoint


def _channel_options(tls: Tls | None) -> list[tuple[str, Any]]:
    opts: list[tuple[str, Any]] = [
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ]
    if tls is not None and tls.server_name:
        opts.append(("grpc.ssl_target_name_override", tls.server_name))
    return opts


def _metadata(token: str | None) -> tuple[tuple[str, str], ...] | None:
    return (("authorization", f"Bearer {token}"),) if token else None


def _sampling(seed: int | None, noise: Any | None, num_steps: int) -> pb.Sampling | None:
    if seed is None and noise is None and not num_steps:
        return None
    s = pb.Sampling(num_steps=int(num_steps))
    if seed is not None:
        s.seed = int(seed)
    if noise is not None:
        arr = np.asarray(noise, dtype=np.float32)
        s.noise.shape.extend(int(d) for d in arr.shape)
        s.noise.values.extend(arr.reshape(-1).tolist())
    return s


def predict_request(
    model: str, observation: Observation, *, seed: int | None = None, noise: Any | None = None, num_steps: int = 0, unnorm_key: str = ""
) -> pb.PredictRequest:
    """The ``PredictRequest`` that :meth:`Client.predict` sends."""
    req = pb.PredictRequest(model=model, observation=observation.to_proto(), unnorm_key=unnorm_key)
    sampling = _sampling(seed, noise, num_steps)
    if sampling is not None:
        req.sampling.CopyFrom(sampling)
    return req


def affordance_request(
    model: str,
    observation: Observation,
    points: Any,
    valid: Any | None = None,
    *,
    horizon: int = 0,
    fit_rigid_motion: bool = False,
    robust: bool = False,
    inlier_threshold: float = 0.0,
    seed: int | None = None,
    noise: Any | None = None,
    num_steps: int = 0,
) -> pb.AffordanceRequest:
    """The ``AffordanceRequest`` that :meth:`Client.predict_affordance` sends."""
    req = pb.AffordanceRequest(
        model=model,
        observation=observation.to_proto(),
        query=point_tracks_proto(points, valid),
        horizon=int(horizon),
        fit_rigid_motion=bool(fit_rigid_motion),
        fit=pb.RigidFitOptions(robust=bool(robust), inlier_threshold=float(inlier_threshold)),
    )
    sampling = _sampling(seed, noise, num_steps)
    if sampling is not None:
        req.sampling.CopyFrom(sampling)
    return req


_HEALTH = {
    health_pb2.HealthCheckResponse.SERVING: "SERVING",
    health_pb2.HealthCheckResponse.NOT_SERVING: "NOT_SERVING",
    health_pb2.HealthCheckResponse.SERVICE_UNKNOWN: "SERVICE_UNKNOWN",
    health_pb2.HealthCheckResponse.UNKNOWN: "UNKNOWN",
}


class Client:
    """A blocking client.

    >>> client = Client("127.0.0.1:50051")                       # doctest: +SKIP
    >>> info = client.get_model("pi0_tiny")                       # doctest: +SKIP
    >>> obs = Observation(images={"image": frame}, state=q, instruction="pick up the cube")
    >>> chunk = client.predict("pi0_tiny", obs, seed=0)           # doctest: +SKIP
    >>> chunk.actions.shape                                       # doctest: +SKIP
    (50, 7)

    ``endpoint`` is ``host:port`` (an ``http://`` prefix is accepted); ``tls`` switches to TLS;
    ``token`` is sent as ``authorization: Bearer <token>``; ``timeout`` (seconds) is the default
    deadline of every call.
    """

    def __init__(self, endpoint: str, *, tls: Tls | None = None, token: str | None = None, timeout: float | None = 30.0):
        target = _target(endpoint)
        options = _channel_options(tls)
        if tls is None:
            self._channel = grpc.insecure_channel(target, options=options)
        else:
            self._channel = grpc.secure_channel(target, tls.credentials(), options=options)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._metadata = _metadata(token)
        self.timeout = timeout

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Closes the channel."""
        self._channel.close()

    def _call(self, method: Any, request: Any, timeout: float | None) -> Any:
        try:
            return method(request, timeout=self.timeout if timeout is None else timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Blocks until the channel is connected (raises :class:`errors.Unavailable` otherwise)."""
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise errors.Unavailable(f"server not reachable within {timeout} s") from None

    def health(self, service: str = "", timeout: float | None = None) -> str:
        """``grpc.health.v1`` status of ``service`` ("" = the whole server, or a model name)."""
        resp = self._call(self._health.Check, health_pb2.HealthCheckRequest(service=service), timeout)
        return _HEALTH.get(resp.status, "UNKNOWN")

    def list_models(self, timeout: float | None = None) -> list[pb.ModelInfo]:
        """The loaded models, in configuration order."""
        return list(self._call(self._stub.ListModels, pb.ListModelsRequest(), timeout).models)

    def get_model(self, name: str, timeout: float | None = None) -> pb.ModelInfo:
        """What ``name`` expects and returns (cameras, state_dim, chunk_size, ...)."""
        return self._call(self._stub.GetModel, pb.GetModelRequest(name=name), timeout)

    def predict(
        self,
        model: str,
        observation: Observation,
        *,
        seed: int | None = None,
        noise: Any | None = None,
        num_steps: int = 0,
        unnorm_key: str = "",
        timeout: float | None = None,
    ) -> ActionChunk:
        """One action chunk (``steps x dim`` float32, robot units) for ``observation``."""
        req = predict_request(model, observation, seed=seed, noise=noise, num_steps=num_steps, unnorm_key=unnorm_key)
        resp = self._call(self._stub.Predict, req, timeout)
        return chunk_from_proto(resp.model, resp.chunk, resp.timing if resp.HasField("timing") else None)

    def predict_stream(
        self,
        model: str,
        observation: Observation,
        *,
        seed: int | None = None,
        noise: Any | None = None,
        num_steps: int = 0,
        unnorm_key: str = "",
        timeout: float | None = None,
    ) -> Iterator[StreamEvent]:
        """The chunk step by step: :class:`StepEvent` per action (and :class:`ProgressEvent` per
        decoded dimension for autoregressive models), then one :class:`StreamEnd`."""
        req = predict_request(model, observation, seed=seed, noise=noise, num_steps=num_steps, unnorm_key=unnorm_key)
        try:
            for msg in self._stub.PredictStream(req, timeout=self.timeout if timeout is None else timeout, metadata=self._metadata):
                yield from stream_event_from_proto(msg)
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None

    def predict_affordance(
        self,
        model: str,
        observation: Observation,
        points: Any,
        valid: Any | None = None,
        *,
        horizon: int = 0,
        fit_rigid_motion: bool = False,
        robust: bool = False,
        inlier_threshold: float = 0.0,
        seed: int | None = None,
        noise: Any | None = None,
        num_steps: int = 0,
        timeout: float | None = None,
    ) -> Affordance:
        """Future 3D tracks of the query ``points`` (``N x C x 3``, last frame = now) from a
        stage-one model, and per-step rigid motions when ``fit_rigid_motion``."""
        req = affordance_request(
            model,
            observation,
            points,
            valid,
            horizon=horizon,
            fit_rigid_motion=fit_rigid_motion,
            robust=robust,
            inlier_threshold=inlier_threshold,
            seed=seed,
            noise=noise,
            num_steps=num_steps,
        )
        return affordance_from_proto(self._call(self._stub.PredictAffordance, req, timeout))

    def session(
        self,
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
        margin: int = 1,
        timeout: float | None = None,
    ) -> Session:
        """Opens a robot control session (the ``Session`` stream) and waits for the server's
        answer; use it as a context manager, which half-closes the stream on exit.

        ``mode`` is ``"chunk"``, ``"rtc"`` (π0, π0.5), ``"ensemble"`` or ``"aligned"``;
        ``control_period`` the robot's control period in seconds; ``execution_steps`` the actions
        executed per chunk (0: the server's default); with ``seed``, observation ``sequence`` is
        sampled with ``seed + sequence``; ``rtc`` and ``ensemble_coeff`` tune RTC and ENSEMBLE;
        ``margin`` is the extra steps of :meth:`Session.tick`'s request trigger; ``timeout``
        bounds the wait for the open (default: the client's timeout; the stream itself has no
        deadline). A mode the model cannot do raises :class:`errors.FailedPrecondition`, an
        unknown model :class:`errors.NotFound`, one session beyond the server's cap
        :class:`errors.ResourceExhausted`.
        """
        req = open_request(
            model,
            mode,
            control_period=control_period,
            execution_steps=execution_steps,
            seed=seed,
            num_steps=num_steps,
            rtc=rtc,
            ensemble_coeff=ensemble_coeff,
            unnorm_key=unnorm_key,
        )
        return Session(self._stub, req, metadata=self._metadata, timeout=self.timeout if timeout is None else timeout, margin=margin)


class AsyncClient:
    """The asyncio twin of :class:`Client` (``grpc.aio``); same arguments, awaitable methods."""

    def __init__(self, endpoint: str, *, tls: Tls | None = None, token: str | None = None, timeout: float | None = 30.0):
        target = _target(endpoint)
        options = _channel_options(tls)
        if tls is None:
            self._channel = grpc.aio.insecure_channel(target, options=options)
        else:
            self._channel = grpc.aio.secure_channel(target, tls.credentials(), options=options)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._metadata = _metadata(token)
        self.timeout = timeout

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def close(self) -> None:
        """Closes the channel."""
        await self._channel.close()

    async def _call(self, method: Any, request: Any, timeout: float | None) -> Any:
        try:
            return await method(request, timeout=self.timeout if timeout is None else timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None

    async def health(self, service: str = "", timeout: float | None = None) -> str:
        """``grpc.health.v1`` status of ``service``."""
        resp = await self._call(self._health.Check, health_pb2.HealthCheckRequest(service=service), timeout)
        return _HEALTH.get(resp.status, "UNKNOWN")

    async def list_models(self, timeout: float | None = None) -> list[pb.ModelInfo]:
        """The loaded models."""
        return list((await self._call(self._stub.ListModels, pb.ListModelsRequest(), timeout)).models)

    async def get_model(self, name: str, timeout: float | None = None) -> pb.ModelInfo:
        """One model's description."""
        return await self._call(self._stub.GetModel, pb.GetModelRequest(name=name), timeout)

    async def predict(self, model: str, observation: Observation, *, timeout: float | None = None, **sampling: Any) -> ActionChunk:
        """One action chunk; keyword arguments as :meth:`Client.predict`."""
        resp = await self._call(self._stub.Predict, predict_request(model, observation, **sampling), timeout)
        return chunk_from_proto(resp.model, resp.chunk, resp.timing if resp.HasField("timing") else None)

    async def predict_stream(
        self, model: str, observation: Observation, *, timeout: float | None = None, **sampling: Any
    ) -> AsyncIterator[StreamEvent]:
        """The chunk step by step, as :meth:`Client.predict_stream`."""
        call = self._stub.PredictStream(
            predict_request(model, observation, **sampling), timeout=self.timeout if timeout is None else timeout, metadata=self._metadata
        )
        try:
            async for msg in call:
                for event in stream_event_from_proto(msg):
                    yield event
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e) from None

    async def predict_affordance(
        self, model: str, observation: Observation, points: Any, valid: Any | None = None, *, timeout: float | None = None, **options: Any
    ) -> Affordance:
        """Point tracks from a stage-one model; keyword arguments as :meth:`Client.predict_affordance`."""
        req = affordance_request(model, observation, points, valid, **options)
        return affordance_from_proto(await self._call(self._stub.PredictAffordance, req, timeout))

    def session(
        self,
        model: str,
        mode: SessionMode | str | int = SessionMode.CHUNK,
        *,
        control_period: float,
        margin: int = 1,
        timeout: float | None = None,
        **options: Any,
    ) -> AsyncSessionOpener:
        """Opens a robot control session: ``async with client.session(...) as s`` (half-closed on
        exit) or ``s = await client.session(...)``; arguments as :meth:`Client.session`."""
        req = open_request(model, mode, control_period=control_period, **options)
        wait = self.timeout if timeout is None else timeout
        return AsyncSessionOpener(lambda: AsyncSession.open(self._stub, req, metadata=self._metadata, timeout=wait, margin=margin))

