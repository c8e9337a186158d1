"""Strict decoding and encoding of per-edge messages, from PROTOCOL.md sections 1, 2, 4 and 16."""
from __future__ import annotations

import math
import re
from typing import Any, Callable

import msgpack

VERSION = 7
READ_VERSIONS = frozenset(range(2, 8))
MAX_EDGE_BYTES = 65_536
_ID = re.compile(r"[A-Za-z0-9_.\-]{1,64}\Z")


class Dropped(Exception):
    """A payload that section 1 says to log and drop, without a reply."""


def _id(v: Any) -> str:
    if not isinstance(v, str) or not _ID.match(v):
        raise Dropped(f"not an id: {v!r}")
    return v


def _id_or_empty(v: Any) -> str:
    return "" if v == "" else _id(v)


def _name(v: Any) -> str:
    if not isinstance(v, str) or not 1 <= len(v) <= 128:
        raise Dropped(f"not a name: {v!r}")
    return v


def _text(v: Any) -> str:
    if not isinstance(v, str) or len(v) > 4096:
        raise Dropped(f"not a text: {v!r}")
    return v


def _int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**63:
        raise Dropped(f"not an int: {v!r}")
    return v


def _float(v: Any) -> float:
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) <= 2**53:
        return float(v)
    if not isinstance(v, float) or not math.isfinite(v):
        raise Dropped(f"not a finite float: {v!r}")
    return v


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise Dropped(f"not a bool: {v!r}")
    return v


def _optional(check: Callable[[Any], Any]) -> Callable[[Any], Any]:
    return lambda v: None if v is None else check(v)


def _ids(v: Any) -> list:
    if not isinstance(v, list):
        raise Dropped(f"not an array of ids: {v!r}")
    return [_id(x) for x in v]


def _dof(v: Any) -> str:
    if v not in ("L", "k", "both"):
        raise Dropped(f"not a dof: {v!r}")
    return v


def _rule(v: Any) -> str:
    if v not in ("contrastive", "temporal"):
        raise Dropped(f"not a rule: {v!r}")
    return v


_HEADER = {"v": _int, "kind": _name, "run": _id, "step": _int}
# kind -> (required fields, optional fields, the version each optional field came with)
_STIFF = {"k": 3, "k_min": 3, "k_max": 3, "k_quantum": 3, "alpha_k": 3}
_TEMPORAL = {"rule": 6, "tau_s": 6, "tau_f": 6, "tau_K": 6, "theta": 6, "rate": 6, "ticks": 6}
FIELDS: dict[str, tuple[dict, dict]] = {
    "configure": (
        {"edge": _id, "alpha": _float, "L": _float, "L_min": _float, "L_max": _float,
         "quantum": _float, "id": _id_or_empty},
        {"dof": _dof, "l": _optional(_float), "slack": _bool, "k": _optional(_float),
         "k_min": _optional(_float), "k_max": _optional(_float),
         "k_quantum": _optional(_float), "alpha_k": _optional(_float),
         "rule": _rule, "tau_s": _optional(_float), "tau_f": _optional(_float),
         "tau_K": _optional(_float), "theta": _optional(_float), "rate": _optional(_float),
         "ticks": _optional(_int)},
    ),
    "free": ({"task": _name, "edge": _id, "s": _float, "id": _id_or_empty}, {}),
    "clamped": ({"task": _name, "edge": _id, "s": _float, "id": _id_or_empty}, {}),
    "halt": ({"reason": _text}, {"by": _optional(_text)}),
    "stop": ({"reason": _text}, {}),
    "unhalt": ({"reason": _text, "by": _text}, {}),
    "roster": ({"edges": _ids}, {}),  # a group's members answer (section 17)
}
_SINCE = {"dof": 3, "l": 3, "slack": 3, **_STIFF, **_TEMPORAL, "stop": 5, "unhalt": 7, "by": 7}
# kinds an agent may receive whose fields it does not check (it never serves their keys)
OTHER_KINDS = frozenset({
    "configured", "free_ack", "actuated", "refused", "state", "relax_request", "relax_done",
    "batch", "packed", "physics_call", "physics_answer", "claim", "claimed",
    "sample", "sampled"})


def _pairs(pairs: list) -> dict:
    out: dict = {}
    for key, value in pairs:
        if not isinstance(key, str) or key in out:
            raise Dropped(f"bad or repeated map key {key!r}")
        out[key] = value
    return out


def decode(payload: bytes, run: str) -> dict:
    """The message map of `payload`, every float a float; raise Dropped as section 1 orders."""
    if len(payload) > MAX_EDGE_BYTES:
        raise Dropped(f"oversized payload ({len(payload)} bytes)")
    try:
        msg = msgpack.unpackb(payload, raw=False, object_pairs_hook=_pairs, strict_map_key=False)
    except Dropped:
        raise
    except Exception as exc:  # msgpack's errors have no common base; the text names it
        raise Dropped(f"not one msgpack object: {exc}") from None
    if not isinstance(msg, dict):
        raise Dropped("not a map")
    version = msg.get("v")
    if isinstance(version, bool) or not isinstance(version, int):
        raise Dropped("v missing or not an int")
    if version not in READ_VERSIONS:
        raise Dropped(f"wrong version {version}")
    kind = msg.get("kind")
    if kind not in FIELDS:
        raise Dropped(f"unknown or unserved kind {kind!r}")
    out = _fields(msg, kind, version)
    if out["run"] != run:
        raise Dropped(f"wrong run {out['run']!r}")
    return out


def _fields(msg: dict, kind: str, version: int) -> dict:
    if _SINCE.get(kind, 2) > version:
        raise Dropped(f"{kind} is newer than version {version}")
    required, optional = FIELDS[kind]
    out = {}
    for name in msg:
        check = _HEADER.get(name) or required.get(name) or optional.get(name)
        if check is None:
            raise Dropped(f"unknown field {name!r}")
        if name in optional and _SINCE.get(name, 2) > version:
            raise Dropped(f"field {name!r} is newer than version {version}")
        out[name] = check(msg[name])
    missing = (set(_HEADER) | set(required)) - set(out)
    if missing:
        raise Dropped(f"missing fields {sorted(missing)}")
    if kind == "configure":
        _check_dof(out)
    return out


def _check_dof(msg: dict) -> None:
    """Section 16: which stiffness fields `dof` requires and refuses."""
    stiff = [f for f in _STIFF if msg.get(f) is not None]
    if msg.get("dof", "L") == "L":
        if stiff:
            raise Dropped(f"stiffness fields {stiff} with dof L")
    elif len(stiff) != len(_STIFF) or msg.get("l") is None:
        raise Dropped("dof k/both without all of l, k, k_min, k_max, k_quantum, alpha_k")


def encode(kind: str, run: str, step: int, fields: dict) -> bytes:
    """One reply map: the header first, then `fields` in their order; None fields left out."""
    body = {"v": VERSION, "kind": kind, "run": run, "step": step}
    body.update((k, v) for k, v in fields.items() if v is not None)
    return msgpack.packb(body, use_bin_type=True)
