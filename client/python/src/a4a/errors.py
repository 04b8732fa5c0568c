"""Typed exceptions: one class per gRPC status code the server uses, carrying the field path.

The server's error messages start with the offending field path (``observation.state: expected 8
values, got 7``); :attr:`A4AError.field` holds it, :attr:`A4AError.reason` the rest.
"""

from __future__ import annotations

import re

import grpc

# A field path as the server writes it: dotted names with optional [index] / ["key"] parts.
_FIELD = re.compile(r'^((?:[A-Za-z_][A-Za-z0-9_]*)(?:\.[A-Za-z_][A-Za-z0-9_]*|\[(?:\d+|"[^"]*")\])*): (.*)$', re.S)


class A4AError(Exception):
    """Any error the client raises. ``code`` is the gRPC status code (``None`` off the wire)."""

    code: grpc.StatusCode | None = None

    def __init__(self, message: str, *, code: grpc.StatusCode | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        m = _FIELD.match(message)
        self.field: str | None = m.group(1) if m else None
        self.reason: str = m.group(2) if m else message

    def __str__(self) -> str:
        name = self.code.name if self.code is not None else type(self).__name__
        return f"{name}: {self.message}"


class InvalidResponse(A4AError):
    """The server's answer is not what the API promises."""


class SessionClosed(A4AError):
    """The session has ended without an error: the client closed it, or the server ended the
    stream (it does so after the client's half-close)."""


class InvalidArgument(A4AError):
    """The request is malformed; ``field`` names the offending field."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class NotFound(A4AError):
    """No model of that name is loaded."""

    code = grpc.StatusCode.NOT_FOUND


class FailedPrecondition(A4AError):
    """The model cannot do this (wrong stage, unsupported option)."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class ResourceExhausted(A4AError):
    """The model's queue is full, or a message is too large: retry later or send less."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unavailable(A4AError):
    """The server is unreachable, shutting down, or the model is not serving yet."""

    code = grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(A4AError):
    """The call's timeout passed."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Cancelled(A4AError):
    """The call was cancelled."""

    code = grpc.StatusCode.CANCELLED


class Unauthenticated(A4AError):
    """No valid bearer token."""

    code = grpc.StatusCode.UNAUTHENTICATED


class PermissionDenied(A4AError):
    """The token lacks the scope this call needs."""

    code = grpc.StatusCode.PERMISSION_DENIED


class Internal(A4AError):
    """The server failed (a bug or a broken model)."""

    code = grpc.StatusCode.INTERNAL


_BY_CODE: dict[grpc.StatusCode, type[A4AError]] = {
    c.code: c
    for c in (
        InvalidArgument,
        NotFound,
        FailedPrecondition,
        ResourceExhausted,
        Unavailable,
        DeadlineExceeded,
        Cancelled,
        Unauthenticated,
        PermissionDenied,
        Internal,
    )
}


def from_rpc_error(e: grpc.RpcError) -> A4AError:
    """The typed exception for a failed call."""
    code = e.code() if hasattr(e, "code") else None
    details = (e.details() if hasattr(e, "details") else None) or str(e)
    cls = _BY_CODE.get(code, A4AError)
    return cls(details, code=code)
