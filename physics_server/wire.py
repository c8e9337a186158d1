"""The supervisor <-> physics control channel besides ``relax_request`` (PROTOCOL.md section 13).

Key ``clnet/<run>/physics/call``: a query whose payload is one msgpack map
``{"v", "kind": "physics_call", "run", "step", "op", "args"}``; the answer is
``{"v", "kind": "physics_answer", "run", "step", "op", "ok", "error", "result"}``.
``args`` and ``result`` are maps of msgpack values; float arrays travel as packed
little-endian float64 (``protocol.pack_f64``). No zenoh here: codec and validation only.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

import msgpack
import numpy as np

from edge_agent import protocol as p

OPS = ("setup", "calibrate", "set_ftol", "set_L", "alignment", "info")
MAX_CALL_BYTES = p.MAX_BULK_BYTES


class WireError(ValueError):
    """A control payload that breaks the format; the message names the field."""


def call_key(run: str) -> str:
    return f"{p.run_prefix(run)}/physics/call"


def roster_key(run: str) -> str:
    return f"{p.run_prefix(run)}/physics/roster"


def encode_call(run: str, step: int, op: str, args: Mapping[str, Any]) -> bytes:
    if op not in OPS:
        raise WireError(f"op must be one of {OPS}, got {op!r}")
    return msgpack.packb({"v": p.SCHEMA_VERSION, "kind": "physics_call", "run": run, "step": int(step),
                          "op": op, "args": dict(args)}, use_bin_type=True)


def encode_answer(run: str, step: int, op: str, ok: bool, error: str = "",
                  result: Optional[Mapping[str, Any]] = None) -> bytes:
    return msgpack.packb({"v": p.SCHEMA_VERSION, "kind": "physics_answer", "run": run, "step": int(step),
                          "op": op, "ok": bool(ok), "error": str(error)[: p.MAX_TEXT_CHARS],
                          "result": dict(result or {})}, use_bin_type=True)


def encode_roster(run: str, edges: Sequence[str]) -> bytes:
    return msgpack.packb({"v": p.SCHEMA_VERSION, "kind": "roster", "run": run, "step": 0,
                          "edges": list(edges)}, use_bin_type=True)


def _decode(data: bytes, kind: str, run: str, fields: dict) -> dict:
    if len(data) > MAX_CALL_BYTES:
        raise WireError(f"{kind} payload of {len(data)} bytes exceeds {MAX_CALL_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError(f"{kind}: payload is not one msgpack object ({exc})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{kind}: payload must be a map")
    if obj.get("v") != p.SCHEMA_VERSION:
        raise WireError(f"{kind}: schema version {obj.get('v')!r}, expected {p.SCHEMA_VERSION}")
    if obj.get("kind") != kind:
        raise WireError(f"expected a {kind}, got kind {obj.get('kind')!r}")
    if obj.get("run") != run:
        raise WireError(f"{kind} is for run {obj.get('run')!r}, this is run {run!r}")
    for name, types in fields.items():
        if not isinstance(obj.get(name), types) or isinstance(obj.get(name), bool) and bool not in types:
            raise WireError(f"{kind}.{name}: missing or of type {type(obj.get(name)).__name__}")
    return obj


def decode_call(data: bytes, run: str) -> dict:
    obj = _decode(data, "physics_call", run, {"step": (int,), "op": (str,), "args": (dict,)})
    if obj["op"] not in OPS:
        raise WireError(f"physics_call.op: unknown op {obj['op']!r} (known: {', '.join(OPS)})")
    return obj


def decode_answer(data: bytes, run: str) -> dict:
    return _decode(data, "physics_answer", run, {"step": (int,), "op": (str,), "ok": (bool,),
                                                 "error": (str,), "result": (dict,)})


def pack(values: Any) -> bytes:
    return p.pack_f64(np.asarray(values, dtype=float).reshape(-1).tolist())


def unpack(data: Any, where: str) -> np.ndarray:
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"{where}: expected packed float64 bytes, got {type(data).__name__}")
    if len(data) % 8:
        raise WireError(f"{where}: {len(data)} bytes is not a whole number of float64")
    return np.frombuffer(bytes(data), dtype="<f8").astype(np.float64)


def finite(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise WireError(f"{where}: expected a finite number, got {value!r}")
    return float(value)
