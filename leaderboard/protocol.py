"""The pipe protocol between the evaluator and a sandboxed policy.

Nothing that crosses the pipe is ever unpickled: a message is a JSON header
plus, optionally, a dictionary of numpy arrays in the safetensors format.
On the wire each message is

    8 bytes   header length H, little-endian unsigned
    H bytes   the header, UTF-8 JSON (an object with at least ``"op"``)
    8 bytes   payload length P (0 when there are no arrays)
    P bytes   the arrays, ``safetensors.numpy.save`` bytes

The evaluator reads with a deadline (:func:`read_message`), so a policy that
hangs is noticed; a message larger than :data:`MAX_MESSAGE_BYTES` is refused
before it is read, so a policy cannot make the evaluator allocate without
bound.
"""

from __future__ import annotations

import json
import os
import select
import struct
import time
from typing import Any, BinaryIO

import numpy as np
from safetensors.numpy import load as load_arrays
from safetensors.numpy import save as save_arrays

MAX_MESSAGE_BYTES = 256 * 1024 * 1024
"""The largest header or payload either side accepts."""

_LENGTH = struct.Struct("<Q")


class ProtocolError(Exception):
    """The other side closed the pipe, answered too late or sent garbage."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        """``closed`` (end of file), ``timeout`` or ``malformed``."""


def encode(header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """One message as bytes (see the module docstring)."""
    head = json.dumps(header, separators=(",", ":")).encode()
    payload = save_arrays({k: np.ascontiguousarray(v) for k, v in arrays.items()}) \
        if arrays else b""
    return _LENGTH.pack(len(head)) + head + _LENGTH.pack(len(payload)) + payload


def write_message(stream: BinaryIO, header: dict[str, Any],
                  arrays: dict[str, np.ndarray] | None = None) -> None:
    stream.write(encode(header, arrays))
    stream.flush()


def _decode(head: bytes, payload: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    try:
        header = json.loads(head.decode())
        arrays = load_arrays(payload) if payload else {}
    except Exception as err:  # JSON, UTF-8 and safetensors errors alike
        raise ProtocolError("malformed", f"undecodable message: {err}") from err
    if not isinstance(header, dict) or "op" not in header:
        raise ProtocolError("malformed", "a message header must be a JSON object with 'op'")
    return header, arrays


# ---------------------------------------------------------- blocking side
def read_message_blocking(stream: BinaryIO) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read one message from a buffered stream, waiting as long as it takes
    (the sandboxed side: the evaluator never hangs)."""

    def exact(n: int) -> bytes:
        data = stream.read(n)
        if data is None or len(data) < n:
            raise ProtocolError("closed", "the pipe closed mid-message")
        return data

    head_len = _LENGTH.unpack(exact(_LENGTH.size))[0]
    _check_size(head_len)
    head = exact(head_len)
    payload_len = _LENGTH.unpack(exact(_LENGTH.size))[0]
    _check_size(payload_len)
    return _decode(head, exact(payload_len) if payload_len else b"")


# ---------------------------------------------------------- deadline side
def read_message(fd: int, deadline: float) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read one message from a raw file descriptor by ``deadline``
    (a ``time.monotonic()`` value); raises :class:`ProtocolError` with kind
    ``timeout`` when it has not fully arrived by then."""
    head_len = _LENGTH.unpack(_read_exact(fd, _LENGTH.size, deadline))[0]
    _check_size(head_len)
    head = _read_exact(fd, head_len, deadline)
    payload_len = _LENGTH.unpack(_read_exact(fd, _LENGTH.size, deadline))[0]
    _check_size(payload_len)
    payload = _read_exact(fd, payload_len, deadline) if payload_len else b""
    return _decode(head, payload)


def write_all(fd: int, data: bytes, deadline: float) -> None:
    """Write ``data`` to a non-blocking file descriptor by ``deadline``: a policy
    process that stops reading its requests cannot block the evaluator."""
    view = memoryview(data)
    while view:
        wait = deadline - time.monotonic()
        if wait <= 0 or not select.select([], [fd], [], wait)[1]:
            raise ProtocolError("timeout", "the policy process stopped reading its requests")
        try:
            sent = os.write(fd, view[:1 << 20])
        except BlockingIOError:
            continue
        except OSError as err:  # EPIPE: it closed its end
            raise ProtocolError("closed", f"the policy process closed its pipe ({err})") from None
        view = view[sent:]


def _read_exact(fd: int, n: int, deadline: float) -> bytes:
    chunks: list[bytes] = []
    remaining = n
    while remaining:
        wait = deadline - time.monotonic()
        if wait <= 0 or not select.select([fd], [], [], wait)[0]:
            raise ProtocolError("timeout", "no answer in time")
        data = os.read(fd, min(remaining, 1 << 20))
        if not data:
            raise ProtocolError("closed", "the policy process closed its pipe")
        chunks.append(data)
        remaining -= len(data)
    return b"".join(chunks)


def space_to_json(space: Any) -> dict[str, Any]:
    """A gymnasium observation space as JSON (``Dict`` of ``Box``, ``Discrete``,
    ``Text``), so the sandboxed side can rebuild it without making the env."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_json(v) for k, v in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "low": space.low.tolist(), "high": space.high.tolist(),
                "shape": list(space.shape), "dtype": str(space.dtype)}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Text):
        return {"type": "Text", "min_length": space.min_length, "max_length": space.max_length,
                "charset": "".join(sorted(space.character_set))}
    raise TypeError(f"cannot send a {type(space).__name__} space to a sandboxed policy")


def space_from_json(doc: dict[str, Any]) -> Any:
    """The inverse of :func:`space_to_json`."""
    from gymnasium import spaces

    kind = doc["type"]
    if kind == "Dict":
        return spaces.Dict({k: space_from_json(v) for k, v in doc["spaces"].items()})
    if kind == "Box":
        dtype = np.dtype(doc["dtype"])
        return spaces.Box(np.asarray(doc["low"], dtype), np.asarray(doc["high"], dtype),
                          tuple(doc["shape"]), dtype)
    if kind == "Discrete":
        return spaces.Discrete(doc["n"], start=doc["start"])
    if kind == "Text":
        return spaces.Text(doc["max_length"], min_length=doc["min_length"],
                           charset=doc["charset"])
    raise ValueError(f"unknown space type {kind!r}")


def _check_size(n: int) -> None:
    if n > MAX_MESSAGE_BYTES:
        raise ProtocolError("malformed", f"a message part of {n} bytes is over the "
                                         f"{MAX_MESSAGE_BYTES}-byte limit")
