"""Domain types of the Python client: observations in, numpy arrays out."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Mapping, Sequence, Union

import numpy as np

from a4a.v1 import policy_pb2 as pb

if TYPE_CHECKING:  # pragma: no cover
    from PIL.Image import Image as PILImage

ImageFormat = Literal["raw", "jpeg", "png"]
"""How images travel: raw RGB8 bytes (exact, largest), or JPEG / PNG encoded by the client."""

ImageLike = Union[np.ndarray, "PILImage", bytes]
"""An HWC uint8 array (RGB, or grey HW), a PIL image, or an already encoded JPEG/PNG file."""

DEFAULT_JPEG_QUALITY = 90


def _to_rgb_array(image: Any, field_path: str) -> np.ndarray:
    """An HWC uint8 RGB array from an ndarray or a PIL image."""
    if isinstance(image, np.ndarray):
        arr = image
    elif hasattr(image, "convert") and hasattr(image, "size"):  # PIL.Image.Image, without importing PIL
        arr = np.asarray(image.convert("RGB"))
    else:
        raise TypeError(f"{field_path}: expected np.ndarray (HWC uint8), PIL.Image or bytes, got {type(image).__name__}")
    if arr.dtype != np.uint8:
        raise ValueError(f"{field_path}: image dtype must be uint8, got {arr.dtype}")
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"{field_path}: image must be HxWx3 (or HxWx4, HxW), got shape {arr.shape}")
    return np.ascontiguousarray(arr[:, :, :3])


def encode_image(image: ImageLike, field_path: str = "image", fmt: ImageFormat = "raw", jpeg_quality: int = DEFAULT_JPEG_QUALITY) -> pb.Image:
    """Builds an ``a4a.v1.Image``.

    ``bytes`` are sent as they are (the server detects JPEG or PNG). Arrays and PIL images are sent
    as raw RGB8 (``fmt="raw"``, bit-exact) or encoded by the client as JPEG / PNG (needs Pillow).
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        return pb.Image(data=bytes(image), encoding=pb.IMAGE_ENCODING_UNSPECIFIED)
    arr = _to_rgb_array(image, field_path)
    height, width = int(arr.shape[0]), int(arr.shape[1])
    if fmt == "raw":
        return pb.Image(data=arr.tobytes(), encoding=pb.IMAGE_ENCODING_RGB8, width=width, height=height)
    if fmt not in ("jpeg", "png"):
        raise ValueError(f"{field_path}: image format must be 'raw', 'jpeg' or 'png', got {fmt!r}")
    try:
        from PIL import Image as PILImageModule
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("encoding images as JPEG/PNG needs Pillow: pip install 'a4a-client[pil]'") from e
    buf = io.BytesIO()
    pil = PILImageModule.fromarray(arr)  # HxWx3 uint8 is RGB
    if fmt == "jpeg":
        pil.save(buf, format="JPEG", quality=int(jpeg_quality))
        encoding = pb.IMAGE_ENCODING_JPEG
    else:
        pil.save(buf, format="PNG")
        encoding = pb.IMAGE_ENCODING_PNG
    return pb.Image(data=buf.getvalue(), encoding=encoding, width=width, height=height)


def _floats(values: Any, field_path: str) -> list[float]:
    arr = np.asarray(values, dtype=np.float32)
    if arr.ndim != 1:
        raise ValueError(f"{field_path}: expected a 1-D array, got shape {arr.shape}")
    return arr.tolist()


@dataclass
class Observation:
    """What the robot sees and is asked to do, now.

    ``images`` maps the model's camera names (``ModelInfo.cameras``) to images; ``state`` is the
    proprioceptive state in robot units; ``history`` holds earlier frames, oldest first, for models
    with an observation window (Octo).
    """

    images: Mapping[str, ImageLike] = field(default_factory=dict)
    state: Sequence[float] | np.ndarray | None = None
    instruction: str = ""
    history: Sequence["Observation"] = ()
    image_format: ImageFormat = "raw"
    jpeg_quality: int = DEFAULT_JPEG_QUALITY

    def _images_pb(self, prefix: str) -> dict[str, pb.Image]:
        return {
            name: encode_image(img, f'{prefix}images["{name}"]', self.image_format, self.jpeg_quality)
            for name, img in self.images.items()
        }

    def to_proto(self) -> pb.Observation:
        """The ``a4a.v1.Observation`` message."""
        msg = pb.Observation(instruction=self.instruction)
        for name, img in self._images_pb("observation.").items():
            msg.images[name].CopyFrom(img)
        if self.state is not None:
            msg.state.extend(_floats(self.state, "observation.state"))
        for i, frame in enumerate(self.history):
            f = msg.history.add()
            for name, img in frame._images_pb(f"observation.history[{i}].").items():
                f.images[name].CopyFrom(img)
            if frame.state is not None:
                f.state.extend(_floats(frame.state, f"observation.history[{i}].state"))
        return msg


@dataclass(frozen=True)
class Timing:
    """Where the server spent one request's time, in seconds."""

    queue: float
    preprocess: float
    inference: float
    postprocess: float
    total: float
    batch_size: int

    @staticmethod
    def from_proto(t: pb.Timing) -> "Timing":
        us = 1e-6
        return Timing(t.queue_us * us, t.preprocess_us * us, t.inference_us * us, t.postprocess_us * us, t.total_us * us, t.batch_size)


@dataclass(frozen=True)
class ActionChunk:
    """One action chunk in robot units: ``actions[i]`` is step ``i`` (``steps x dim``, float32)."""

    model: str
    actions: np.ndarray
    tokens: np.ndarray | None
    timing: Timing | None

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def dim(self) -> int:
        return int(self.actions.shape[1])


def chunk_from_proto(model: str, chunk: pb.ActionChunk, timing: pb.Timing | None) -> ActionChunk:
    """Checks and reshapes an ``a4a.v1.ActionChunk``."""
    from a4a.errors import InvalidResponse

    steps, dim = int(chunk.steps), int(chunk.dim)
    values = np.asarray(chunk.values, dtype=np.float32)
    if values.size != steps * dim:
        raise InvalidResponse(f"chunk has {values.size} values, expected {steps} x {dim}")
    tokens = None
    if len(chunk.tokens):
        tokens = np.asarray(chunk.tokens, dtype=np.int64)
        if tokens.size != steps * dim:
            raise InvalidResponse(f"chunk has {tokens.size} tokens, expected {steps} x {dim}")
        tokens = tokens.reshape(steps, dim)
    return ActionChunk(model, values.reshape(steps, dim), tokens, Timing.from_proto(timing) if timing is not None else None)


@dataclass(frozen=True)
class StepEvent:
    """A finished action of a streamed chunk."""

    index: int
    action: np.ndarray
    tokens: np.ndarray | None
    elapsed: float


@dataclass(frozen=True)
class ProgressEvent:
    """An autoregressive model decoded one more action dimension."""

    step: int
    dim: int
    token: int
    value: float
    elapsed: float


@dataclass(frozen=True)
class StreamEnd:
    """The last message of a stream: the request's timing."""

    timing: Timing
    elapsed: float


StreamEvent = Union[StepEvent, ProgressEvent, StreamEnd]


def stream_event_from_proto(msg: pb.PredictStreamResponse) -> list[StreamEvent]:
    """The events one ``PredictStreamResponse`` carries (a step and/or the end)."""
    elapsed = msg.elapsed_us * 1e-6
    events: list[StreamEvent] = []
    kind = msg.WhichOneof("event")
    if kind == "step":
        tokens = np.asarray(msg.step.tokens, dtype=np.int64) if len(msg.step.tokens) else None
        events.append(StepEvent(int(msg.step.index), np.asarray(msg.step.action, dtype=np.float32), tokens, elapsed))
    elif kind == "progress":
        p = msg.progress
        events.append(ProgressEvent(int(p.step), int(p.dim), int(p.token), float(p.value), elapsed))
    if msg.HasField("timing"):
        events.append(StreamEnd(Timing.from_proto(msg.timing), elapsed))
    return events


@dataclass(frozen=True)
class RigidMotion:
    """q' = R q + t for one future step; ``rotation`` is a unit quaternion (w, x, y, z)."""

    rotation: np.ndarray
    translation: np.ndarray
    rms_residual: float
    inliers: int
    degenerate: bool


@dataclass(frozen=True)
class Affordance:
    """Predicted point tracks ``tracks[n, h]`` (N x H x 3, metres) and optional per-step motions."""

    model: str
    tracks: np.ndarray
    valid: np.ndarray
    motions: list[RigidMotion]
    timing: Timing | None


def point_tracks_proto(points: Any, valid: Any | None, field_path: str = "query") -> pb.PointTracks:
    """An ``a4a.v1.PointTracks`` from an ``N x C x 3`` array and an optional ``N`` bool mask."""
    arr = np.asarray(points, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{field_path}.xyz: expected N x C x 3 points, got shape {arr.shape}")
    msg = pb.PointTracks(num_points=arr.shape[0], frames=arr.shape[1])
    msg.xyz.extend(arr.reshape(-1).tolist())
    if valid is not None:
        mask = np.asarray(valid, dtype=bool)
        if mask.shape != (arr.shape[0],):
            raise ValueError(f"{field_path}.valid: expected {arr.shape[0]} flags, got shape {mask.shape}")
        msg.valid.extend(mask.tolist())
    return msg


def affordance_from_proto(resp: pb.AffordanceResponse) -> Affordance:
    """Checks and reshapes an ``a4a.v1.AffordanceResponse``."""
    from a4a.errors import InvalidResponse

    t = resp.tracks
    n, h = int(t.num_points), int(t.frames)
    xyz = np.asarray(t.xyz, dtype=np.float32)
    if xyz.size != n * h * 3:
        raise InvalidResponse(f"tracks have {xyz.size} values, expected {n} x {h} x 3")
    valid = np.asarray(t.valid, dtype=bool) if len(t.valid) else np.ones(n, dtype=bool)
    motions = [
        RigidMotion(
            np.asarray(m.rotation, dtype=np.float32),
            np.asarray(m.translation, dtype=np.float32),
            float(m.rms_residual),
            int(m.inliers),
            bool(m.degenerate),
        )
        for m in resp.motions
    ]
    timing = Timing.from_proto(resp.timing) if resp.HasField("timing") else None
    return Affordance(resp.model, xyz.reshape(n, h, 3), valid, motions, timing)
