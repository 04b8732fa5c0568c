"""Python client of the a4a robot-policy server (``a4a.v1`` over gRPC).

>>> from a4a import Client, Observation                     # doctest: +SKIP
>>> with Client("127.0.0.1:50051") as client:               # doctest: +SKIP
...     chunk = client.predict("pi0_tiny", Observation(images={"image": rgb}, state=q, instruction="stack the cups"))
...     chunk.actions  # (steps, dim) float32, robot units

The protobuf stubs (``a4a.v1.policy_pb2``) are generated from the repository's ``proto/`` when the
package is built. ``client.session(model, mode, control_period=...)`` opens a robot control
session (:mod:`a4a.session`).
"""

from a4a._types import (
    ActionChunk,
    Affordance,
    Observation,
    ProgressEvent,
    RigidMotion,
    StepEvent,
    StreamEnd,
    StreamEvent,
    Timing,
    encode_image,
)
from a4a.client import MAX_MESSAGE_BYTES, AsyncClient, Client, Tls, affordance_request, predict_request
from a4a.errors import A4AError
from a4a.session import (
    AsyncSession,
    Clock,
    PrefixSchedule,
    RtcOptions,
    Session,
    SessionChunk,
    SessionEvent,
    SessionMode,
    SessionNotice,
    SessionOpened,
    Tick,
)

__all__ = [
    "A4AError",
    "ActionChunk",
    "Affordance",
    "AsyncClient",
    "AsyncSession",
    "Clock",
    "Client",
    "MAX_MESSAGE_BYTES",
    "Observation",
    "PrefixSchedule",
    "ProgressEvent",
    "RigidMotion",
    "RtcOptions",
    "Session",
    "SessionChunk",
    "SessionEvent",
    "SessionMode",
    "SessionNotice",
    "SessionOpened",
    "StepEvent",
    "StreamEnd",
    "StreamEvent",
    "Tick",
    "Timing",
    "Tls",
    "affordance_request",
    "encode_image",
    "predict_request",
]
