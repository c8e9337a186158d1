"""The msgpack codec: bytes or a map -> a validated message (``decode``, ``from_map``), and float64 arrays."""
from __future__ import annotations

import sys
from array import array
from typing import Any, Iterable, Optional

import msgpack

from edge_agent.errors import MalformedMessage, Oversized, ProtocolError, WrongRun
from edge_agent.protocol.messages import M, Message, Refused, _from_map
from edge_agent.protocol.schema import MAX_MESSAGE_BYTES
from edge_agent.protocol.validators import _type_name


# ---------------------------------------------------------------- codec
def _unique_keys(pairs: list) -> dict:
    """A map with a repeated key is malformed: two readers could see two different values."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        repeated = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise MalformedMessage(f"payload has a map with the key {repeated!r} more than once")
    return out


def from_map(obj: Any) -> Message:
    """An already-unpacked map -> message, validated as :func:`decode` does (no size or run check)."""
    return _from_map(obj, "message")


def decode(data: bytes, *, run: Optional[str] = None, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Bytes -> message. Refuses oversized, malformed, wrong-version and (if ``run`` given) wrong-run payloads."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessage(f"payload must be bytes, got {_type_name(data)}")
    size = len(data)
    if size > max_bytes:
        raise Oversized(f"payload of {size} bytes exceeds the limit of {max_bytes} bytes")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True,
                              object_pairs_hook=_unique_keys)
    except MalformedMessage:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise MalformedMessage(f"payload is not one msgpack object ({type(exc).__name__}: {exc})") from None
    message = _from_map(obj, "message")
    if run is not None and message.run != run:
        raise WrongRun(f"{message.KIND} message is for run {message.run!r}, this receiver is in run {run!r}")
    return message


def expect(reply: Message, cls: type[M]) -> M:
    """For in-process callers: the reply as ``cls``; a Refused raises RefusedError."""
    if isinstance(reply, Refused):
        reply.raise_error()
    if not isinstance(reply, cls):
        raise ProtocolError(f"expected a {cls.KIND} reply, got {reply.KIND}")
    return reply


# ---------------------------------------------------------------- barrier bookkeeping
# ---------------------------------------------------------------- packed arrays
def pack_f64(values: Iterable[float]) -> bytes:
    """Floats -> little-endian float64 bytes (for arrays in RelaxDone.data / options)."""
    packed = array("d", values)
    if sys.byteorder == "big":
        packed.byteswap()
    return packed.tobytes()


def unpack_f64(data: bytes) -> array:
    """Little-endian float64 bytes -> array('d'). Length must be a multiple of 8."""
    if len(data) % 8:
        raise MalformedMessage(f"packed float64 array of {len(data)} bytes is not a multiple of 8")
    out = array("d")
    out.frombytes(bytes(data))
    if sys.byteorder == "big":
        out.byteswap()
    return out
