"""Field validators: pure functions ``(where, value) -> value`` that raise ``MalformedMessage`` naming the field."""
from __future__ import annotations

import re
import math
from typing import Any, Mapping
from edge_agent.errors import InvalidId, MalformedMessage
from edge_agent.protocol.schema import ErrorCode, MAX_NAME_CHARS, MAX_TEXT_CHARS, PHASES, Reason, Validator, _MAX_EXACT_INT, _MAX_STEP


# ids: runs, edges, groups (a safe Zenoh key chunk each)
_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


_VALID_IDS: set[str] = set()  # ids already checked; bounded so hostile input cannot grow it
_VALID_IDS_MAX = 1 << 16


def check_id(value: str, what: str = "id") -> str:
    """A run, edge or group id: 1-64 characters from [A-Za-z0-9_.-] (a safe Zenoh key chunk)."""
    if type(value) is not str:
        raise InvalidId(f"{what} must be a string, got {_type_name(value)}")
    if value in _VALID_IDS:
        return value
    if _ID_RE.fullmatch(value) and len(_VALID_IDS) < _VALID_IDS_MAX:
        _VALID_IDS.add(value)
        return value
    if not _ID_RE.fullmatch(value):
        raise InvalidId(f"{what} {value!r} is not 1-64 characters from A-Z a-z 0-9 _ . - "
                        "(no '/', '*', '$', '?', '#', spaces, empty)")
    return value


def _type_name(value: Any) -> str:
    return "nil" if value is None else type(value).__name__


def _count(where: str, value: Any) -> int:
    if type(value) is not int:
        raise MalformedMessage(f"{where} must be an integer, got {_type_name(value)}")
    if not 0 <= value <= _MAX_STEP:
        raise MalformedMessage(f"{where} must be in [0, 2^63), got {value}")
    return value


def _float(where: str, value: Any) -> float:
    if type(value) is int:
        if abs(value) > _MAX_EXACT_INT:
            raise MalformedMessage(f"{where} integer {value} is too large to be a float")
        return float(value)
    if type(value) is not float:
        raise MalformedMessage(f"{where} must be a float, got {_type_name(value)}")
    if not math.isfinite(value):
        raise MalformedMessage(f"{where} must be finite, got {value}")
    return value


def _bool(where: str, value: Any) -> bool:
    if type(value) is not bool:
        raise MalformedMessage(f"{where} must be a boolean, got {_type_name(value)}")
    return value


def _text(where: str, value: Any) -> str:
    if type(value) is not str:
        raise MalformedMessage(f"{where} must be a string, got {_type_name(value)}")
    if len(value) > MAX_TEXT_CHARS:
        raise MalformedMessage(f"{where} is longer than {MAX_TEXT_CHARS} characters")
    return value


def _name(where: str, value: Any) -> str:
    if type(value) is not str:
        raise MalformedMessage(f"{where} must be a string, got {_type_name(value)}")
    if not 1 <= len(value) <= MAX_NAME_CHARS:
        raise MalformedMessage(f"{where} must have 1 to {MAX_NAME_CHARS} characters, got {len(value)}")
    return value


def _ident(where: str, value: Any) -> str:
    if type(value) is not str:
        raise MalformedMessage(f"{where} must be a string, got {_type_name(value)}")
    try:
        return check_id(value, where)
    except InvalidId as exc:
        raise MalformedMessage(str(exc)) from None


def _phase(where: str, value: Any) -> str:
    if value not in PHASES or type(value) is not str:
        raise MalformedMessage(f"{where} must be one of {PHASES}, got {value!r}")
    return value


def _reason(where: str, value: Any) -> str:
    if type(value) is not str or value not in Reason.ALL:
        raise MalformedMessage(f"{where} must be one of {Reason.ALL}, got {value!r}")
    return value


def _error_code(where: str, value: Any) -> str:
    if type(value) is not str or value not in ErrorCode.ALL:
        raise MalformedMessage(f"{where} must be one of {ErrorCode.ALL}, got {value!r}")
    return value


def _f64_bytes(where: str, value: Any) -> bytes:
    if type(value) is not bytes:
        raise MalformedMessage(f"{where} must be bin (packed float64), got {_type_name(value)}")
    if len(value) % 8:
        raise MalformedMessage(f"{where}: {len(value)} bytes is not a whole number of float64")
    return value


def _list_of(inner: Validator, max_items: int = 1 << 20) -> Validator:
    def check(where: str, value: Any) -> tuple:
        if not isinstance(value, (list, tuple)):
            raise MalformedMessage(f"{where} must be an array, got {_type_name(value)}")
        if len(value) > max_items:
            raise MalformedMessage(f"{where} has more than {max_items} items")
        return tuple(inner(f"{where}[{i}]", item) for i, item in enumerate(value))

    return check


_MAX_DEPTH = 4


def _value(where: str, value: Any, depth: int = 0) -> Any:
    """A primitive, or an array or map of them, nested at most _MAX_DEPTH deep (results)."""
    if isinstance(value, (list, tuple)):
        if depth >= _MAX_DEPTH:
            raise MalformedMessage(f"{where} is nested deeper than {_MAX_DEPTH}")
        return tuple(_value(f"{where}[{i}]", item, depth + 1) for i, item in enumerate(value))
    if isinstance(value, Mapping):
        if depth >= _MAX_DEPTH:
            raise MalformedMessage(f"{where} is nested deeper than {_MAX_DEPTH}")
        return {_name(f"{where} key", k): _value(f"{where}[{k!r}]", v, depth + 1) for k, v in value.items()}
    return _primitive(where, value)


def _value_map(where: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise MalformedMessage(f"{where} must be a map, got {_type_name(value)}")
    return _value(where, value)


def _spec_map(spec: Mapping[str, Validator]) -> Validator:
    """A map whose keys are all optional but must be in ``spec``; each value checked by its validator."""
    def check(where: str, value: Any) -> dict:
        if not isinstance(value, Mapping):
            raise MalformedMessage(f"{where} must be a map, got {_type_name(value)}")
        unknown = sorted(str(k) for k in value if k not in spec)
        if unknown:
            raise MalformedMessage(f"{where} has unknown key(s) {', '.join(unknown)} (known: {', '.join(spec)})")
        return {k: spec[k](f"{where}.{k}", v) for k, v in value.items()}

    return check


def _request_id(where: str, value: Any) -> str:
    """A request's id, or "" (none): the id grammar, so an agent echoes it without escaping."""
    if type(value) is not str:
        raise MalformedMessage(f"{where} must be a string, got {_type_name(value)}")
    return value if value == "" else _ident(where, value)


def _optional(inner: Validator) -> Validator:
    def check(where: str, value: Any) -> Any:
        return None if value is None else inner(where, value)

    return check


def _primitive(where: str, value: Any) -> Any:
    if value is None or type(value) in (bool, str, int, bytes):
        return value
    if type(value) is float:
        return _float(where, value)
    raise MalformedMessage(f"{where} must be nil, bool, int, float, str or bytes, got {_type_name(value)}")


def _primitive_map(where: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise MalformedMessage(f"{where} must be a map, got {_type_name(value)}")
    out = {}
    for key, item in value.items():
        _name(f"{where} key", key)
        out[key] = _primitive(f"{where}[{key!r}]", item)
    return out


# what an edge learns: its turnbuckle length, its stiffness, or both (PROTOCOL.md)
DOFS = ("L", "k", "both")
STIFFNESS_DOFS = ("k", "both")
_K_FIELDS = ("l", "k", "k_min", "k_max", "k_quantum", "alpha_k")


def _rule(where: str, value: Any) -> str:
    from edge_agent.protocol.schema import RULES
    if type(value) is not str or value not in RULES:
        raise MalformedMessage(f"{where} must be one of {RULES}, got {value!r}")
    return value


def _dof(where: str, value: Any) -> str:
    if type(value) is not str or value not in DOFS:
        raise MalformedMessage(f"{where} must be one of {DOFS}, got {value!r}")
    return value


# ---------------------------------------------------------------- messages
