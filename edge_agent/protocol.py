"""The clnet wire protocol, sans I/O: schema version, messages, msgpack codec, key expressions.

Every message is a frozen dataclass validated on construction, so an invalid message cannot
exist in memory: ``to_wire()`` gives its msgpack bytes and :func:`decode` turns bytes back
into a message or raises a :class:`~edge_agent.errors.ProtocolError` naming the problem.
The format is specified in PROTOCOL.md (top level); this module is its reference
implementation and imports only the standard library and msgpack.
"""
from __future__ import annotations

import math
import re
import sys
from array import array
from dataclasses import dataclass, fields
from typing import Any, Callable, ClassVar, Iterable, Mapping, Optional, Sequence, TypeVar

import msgpack

from edge_agent.errors import (
    InvalidId,
    MalformedMessage,
    Oversized,
    ProtocolError,
    RefusedError,
    UnknownKind,
    WrongRun,
    WrongVersion,
)

SCHEMA_VERSION = 4  # 2: the physics channel (physics_call, physics_answer, roster) and typed error codes; 3: packed;
#                    4: the relax option free_of (a clamped relax asked for before its free state's answer)
# Versions a receiver reads: a message of version 2 or 3 means what it meant (3 and 4 only added).
READ_VERSIONS = (2, 3, 4)
_KIND_SINCE = {"packed": 3}  # kinds newer than the oldest version read
_RELAX_OPTION_SINCE = {"free_of": 4}  # relax_request options newer than the oldest version read
# Per-edge messages are about 100 bytes; the default limit leaves room and refuses floods.
MAX_MESSAGE_BYTES = 1 << 16
# Receivers of RelaxDone and Batch (whole-network arrays) pass this limit explicitly.
MAX_BULK_BYTES = 1 << 26
MAX_NAME_CHARS = 128
MAX_TEXT_CHARS = 4096
_MAX_EXACT_INT = 2**53  # ints given for float fields must convert exactly
_MAX_STEP = 2**63 - 1

PHASES = ("free", "clamped")

Validator = Callable[[str, Any], Any]


class Reason:
    """Reason codes carried by :class:`Refused` (stable strings; the text explains)."""

    NOT_CONFIGURED = "not_configured"
    WRONG_RUN = "wrong_run"
    WRONG_EDGE = "wrong_edge"
    STALE_STEP = "stale_step"
    NO_FREE_LENGTH = "no_free_length"
    BAD_VALUE = "bad_value"
    BUSY = "busy"
    UNEXPECTED_KIND = "unexpected_kind"

    ALL = (NOT_CONFIGURED, WRONG_RUN, WRONG_EDGE, STALE_STEP, NO_FREE_LENGTH, BAD_VALUE, BUSY,
           UNEXPECTED_KIND)


class ErrorCode:
    """Why the physics server failed a request (``relax_done.code``, ``physics_answer.code``):
    stable strings a caller branches on; the text beside them is for people."""

    NONE = ""                     # success
    NOT_SET_UP = "not_set_up"     # the server has no run set up (it restarted): send setup
    WRONG_SCENE = "wrong_scene"   # setup for another scene (fingerprint differs)
    UNKNOWN_TASK = "unknown_task"
    UNKNOWN_STATE = "unknown_state"  # a state id the server no longer keeps (restarted or evicted)
    BAD_VALUE = "bad_value"       # a value out of its range (e.g. L outside [L_min, L_max])
    NOT_CONVERGED = "not_converged"  # the relaxation did not reach ftol
    NONE_FREE = "none_free"       # a claim found every edge held or claimed
    FAILED = "failed"             # any other physics failure (the text says what)

    ALL = (NONE, NOT_SET_UP, WRONG_SCENE, UNKNOWN_TASK, UNKNOWN_STATE, BAD_VALUE, NOT_CONVERGED, NONE_FREE, FAILED)


# ---------------------------------------------------------------- field validators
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


def _dof(where: str, value: Any) -> str:
    if type(value) is not str or value not in DOFS:
        raise MalformedMessage(f"{where} must be one of {DOFS}, got {value!r}")
    return value


# ---------------------------------------------------------------- messages
M = TypeVar("M", bound="Message")
KINDS: dict[str, type["Message"]] = {}


def _register(kind: str, phase: str) -> Callable[[type[M]], type[M]]:
    def wrap(cls: type[M]) -> type[M]:
        cls.KIND = kind
        cls.PHASE = phase
        names = {f.name for f in fields(cls)}
        assert names == set(cls.SPEC) | {"run", "step"}, f"{cls.__name__}: SPEC does not match fields"
        assert cls.OPTIONAL <= set(cls.SPEC), f"{cls.__name__}: OPTIONAL names a field not in SPEC"
        cls._DEFAULTS = {f.name: f.default for f in fields(cls) if f.name in cls.OPTIONAL}
        KINDS[kind] = cls
        cls._CHECKS = (("run", _ident), ("step", _count)) + tuple(cls.SPEC.items())
        return cls

    return wrap


@dataclass(frozen=True, kw_only=True)
class Message:
    """Fields every message carries: ``run`` (an id) and ``step`` (0 before the first step).

    On the wire the map also holds ``v`` (SCHEMA_VERSION) and ``kind`` (the class's KIND).
    ``PHASE`` names the phase the kind belongs to ("configure", "free", "clamped", "control").
    """

    KIND: ClassVar[str] = ""
    PHASE: ClassVar[str] = ""
    SPEC: ClassVar[dict[str, Validator]] = {}
    # fields that may be absent on the wire (then they take their default) and are left out
    # of the map when they hold it: a message that does not use them is what it was before
    OPTIONAL: ClassVar[frozenset] = frozenset()
    _DEFAULTS: ClassVar[dict] = {}
    # (field, validator) pairs: the header here, the header plus SPEC once _register has run
    _CHECKS: ClassVar[tuple] = (("run", _ident), ("step", _count))

    run: str
    step: int

    def __post_init__(self) -> None:
        # Validators are pure: run them with a blank path (the hot path builds no strings)
        # and, only when one refuses, again with the field's path for the message.
        setattr_ = object.__setattr__
        for name, check in self._CHECKS:
            value = getattr(self, name)
            try:
                checked = check("", value)
            except MalformedMessage:
                check(f"{self.KIND or type(self).__name__}.{name}", value)
                raise  # a validator that passes on the second call is a bug: keep its first error
            if checked is not value:
                setattr_(self, name, checked)

    def to_map(self) -> dict:
        """The message as a msgpack-ready map (string keys, primitive values)."""
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": self.KIND, "run": self.run, "step": self.step}
        defaults = self._DEFAULTS
        for name in self.SPEC:
            value = getattr(self, name)
            if name in defaults and value == defaults[name] and type(value) is type(defaults[name]):
                continue
            out[name] = value
        return out

    def to_wire(self) -> bytes:
        return msgpack.packb(self.to_map(), use_bin_type=True)

    @classmethod
    def _from_fields(cls: type[M], values: dict) -> M:
        return cls(**values)


@_register("configure", "configure")
@dataclass(frozen=True, kw_only=True)
class Configure(Message):
    """supervisor -> agent: parameters of the edge, and where to put its turnbuckle."""

    SPEC = {"edge": _ident, "alpha": _float, "L": _float, "L_min": _float, "L_max": _float,
            "quantum": _float, "id": _request_id, "dof": _dof, "l": _optional(_float), "slack": _bool,
            "k": _optional(_float), "k_min": _optional(_float), "k_max": _optional(_float),
            "k_quantum": _optional(_float), "alpha_k": _optional(_float)}
    OPTIONAL = frozenset(("dof", "l", "slack", "k", "k_min", "k_max", "k_quantum", "alpha_k"))
    edge: str
    alpha: float
    L: float
    L_min: float
    L_max: float
    quantum: float
    id: str = ""  # the request's id: its reply echoes it as ``re``
    # what the edge learns (PROTOCOL.md, "Degrees of freedom"): "L" (its turnbuckle, the
    # paper's), "k" (a tunable-stiffness spring) or "both". The stiffness rule needs the
    # spring's natural length ``l``, its law (``slack``: tension-only) and k's range and step.
    dof: str = "L"
    l: Optional[float] = None
    slack: bool = False
    k: Optional[float] = None
    k_min: Optional[float] = None
    k_max: Optional[float] = None
    k_quantum: Optional[float] = None
    alpha_k: Optional[float] = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dof in STIFFNESS_DOFS:
            absent = [name for name in _K_FIELDS if getattr(self, name) is None]
            if absent:
                raise MalformedMessage(f"configure with dof {self.dof!r} lacks {', '.join(absent)}")
        elif any(getattr(self, name) is not None for name in _K_FIELDS if name != "l"):
            raise MalformedMessage("configure with dof 'L' carries stiffness fields")


@_register("configured", "configure")
@dataclass(frozen=True, kw_only=True)
class Configured(Message):
    """agent -> supervisor: configured; ``L`` is where the actuator actually is."""

    SPEC = {"edge": _ident, "L": _float, "re": _request_id, "k": _optional(_float)}
    OPTIONAL = frozenset(("k",))
    edge: str
    L: float
    re: str = ""  # the id of the configure answered
    k: Optional[float] = None  # where the stiffness actuator is (an edge that learns k)


@_register("free", "free")
@dataclass(frozen=True, kw_only=True)
class FreeLength(Message):
    """physics -> agent: the edge's length ``s`` in the relaxed free state of (step, task)."""

    SPEC = {"task": _name, "edge": _ident, "s": _float, "id": _request_id}
    task: str
    edge: str
    s: float
    id: str = ""


@_register("free_ack", "free")
@dataclass(frozen=True, kw_only=True)
class FreeAck(Message):
    """agent -> physics: the free length is in memory (echoed so the sender can check)."""

    SPEC = {"task": _name, "edge": _ident, "s": _float, "re": _request_id}
    task: str
    edge: str
    s: float
    re: str = ""


@_register("clamped", "clamped")
@dataclass(frozen=True, kw_only=True)
class ClampedLength(Message):
    """physics -> agent: the edge's length ``s`` in the relaxed clamped state of (step, task)."""

    SPEC = {"task": _name, "edge": _ident, "s": _float, "id": _request_id}
    task: str
    edge: str
    s: float
    id: str = ""


@_register("actuated", "clamped")
@dataclass(frozen=True, kw_only=True)
class Actuated(Message):
    """agent -> physics: the rule was applied; ``L`` is where the actuator actually is.

    ``dL_requested`` = alpha (s_C - s_F) before any limit; ``dL_done`` = L after - L before;
    ``saturated``: the request left [L_min, L_max] and was limited to it. A quantised
    actuator may give ``dL_done == 0`` with ``dL_requested != 0``: learning has stalled.
    """

    SPEC = {"task": _name, "edge": _ident, "L": _float, "dL_requested": _float,
            "dL_done": _float, "saturated": _bool, "re": _request_id, "k": _optional(_float),
            "dk_requested": _optional(_float), "dk_done": _optional(_float), "k_saturated": _optional(_bool)}
    OPTIONAL = frozenset(("k", "dk_requested", "dk_done", "k_saturated"))
    task: str
    edge: str
    L: float
    dL_requested: float
    dL_done: float
    saturated: bool
    re: str = ""
    # an edge that learns k: dk = -(alpha_k / 2) [(s_C - l - L)^2 - (s_F - l - L)^2] likewise
    k: Optional[float] = None
    dk_requested: Optional[float] = None
    dk_done: Optional[float] = None
    k_saturated: Optional[bool] = None


@_register("refused", "control")
@dataclass(frozen=True, kw_only=True)
class Refused(Message):
    """agent -> sender: the message (of kind ``about``, at ``step``) made no sense; nothing changed."""

    SPEC = {"edge": _ident, "about": _name, "reason": _reason, "text": _text, "re": _request_id}
    edge: str
    about: str
    reason: str
    text: str
    re: str = ""  # the refused message's id: a sender counts only refusals of its own requests

    def raise_error(self) -> None:
        raise RefusedError(self.reason, f"edge {self.edge}, {self.about} at step {self.step}: {self.text}")


@_register("state", "control")
@dataclass(frozen=True, kw_only=True)
class AgentState(Message):
    """agent -> world: what the agent holds. ``step`` is the last completed step.

    ``L`` is nil before Configure; ``pending_step``/``pending_task`` name the free length in
    memory (nil when none).
    """

    SPEC = {"edge": _ident, "configured": _bool, "L": _optional(_float),
            "pending_step": _optional(_count), "pending_task": _optional(_name), "k": _optional(_float)}
    OPTIONAL = frozenset(("k",))
    edge: str
    configured: bool
    L: Optional[float]
    pending_step: Optional[int]
    pending_task: Optional[str]
    k: Optional[float] = None  # an edge that learns k: its stiffness


# relax_request.options (PROTOCOL.md section 13): all optional
RELAX_OPTIONS: dict[str, Validator] = {
    "measure": _bool,        # apply the sensor model to the state's lengths and residuals
    "remember": _bool,       # keep this free state as the next free solve's warm start
    "deliver": _bool,        # publish each tunable edge's length to its key as part of this relax
    "free": _count,          # (clamped) id of the free state to start from
    "default_ftol": _bool,   # use the server's calibrated ftol, not the ftol field
    "L": _f64_bytes,         # the tunable L reached at the last update (tunable order)...
    "L_step": _count,        # ...at this step (rides on the next request: no round trip of its own)
    "id": _request_id,       # (deliver) the id the per-edge lengths carry
    "align_alpha": _float,   # (clamped) also the alignment cosine of alpha (s_C - s_F): data.alignment
    "k": _f64_bytes,         # the stiffnesses reached at the last update (tunable order; with L, at L_step)
    "align_alpha_k": _float,  # (clamped) the alignment takes the stiffness update of alpha_k too
    "free_of": _request_id,  # (clamped, schema 4) start from the free state delivered under this request id
}


@_register("relax_request", "control")
@dataclass(frozen=True, kw_only=True)
class RelaxRequest(Message):
    """supervisor -> physics: relax the ``phase`` state of (step, task) and deliver the lengths.

    ``eta`` is the nudge (ignored for the free phase), ``ftol`` the fmax to reach, ``method``
    the solver ("auto", "newton", ...). ``options``: what the runtime asks besides (every key
    optional, RELAX_OPTIONS; an unknown key makes the request malformed).
    """

    SPEC = {"task": _name, "phase": _phase, "eta": _float, "ftol": _float, "method": _name,
            "options": _spec_map(RELAX_OPTIONS)}
    task: str
    phase: str
    eta: float
    ftol: float
    method: str
    options: dict


@_register("relax_done", "control")
@dataclass(frozen=True, kw_only=True)
class RelaxDone(Message):
    """physics -> supervisor: the ``phase`` state of (step, task) is relaxed and every agent answered.

    ``success`` is False when the request failed: ``code`` (ErrorCode) says why for a program,
    ``message`` for a person. ``data``: metrics and arrays (packed float64, see pack_f64).
    """

    SPEC = {"task": _name, "phase": _phase, "success": _bool, "code": _error_code, "fmax": _float,
            "energy": _float, "nit": _count, "message": _text, "data": _primitive_map}
    task: str
    phase: str
    success: bool
    code: str
    fmax: float
    energy: float
    nit: int
    message: str
    data: dict


@_register("halt", "control")
@dataclass(frozen=True, kw_only=True)
class Halt(Message):
    """supervisor -> everyone: the run is over after ``step``; ``reason`` says why."""

    SPEC = {"reason": _text}
    reason: str


# ---------------------------------------------------------------- the physics channel
# the last update's L (and k, for edges that learn it), riding on any call but setup
_L_UPDATE = {"L_update": _f64_bytes, "L_step": _count, "k_update": _f64_bytes}
CALL_ARGS: dict[str, dict[str, Validator]] = {
    "info": {},
    "setup": {"fingerprint": _name, "L": _f64_bytes, "solver": _name, "ftol": _optional(_float),
              "noise": _float, "seed": _optional(_count), "task_sets": _list_of(_optional(_name), 64),
              "k": _f64_bytes},
    "calibrate": {"task": _name, "eta": _float, "rel": _float},
    "set_ftol": {"ftol": _float},
    "set_L": {"L": _f64_bytes, "k": _f64_bytes},
    "alignment": {"task": _name, "state": _count, "update": _f64_bytes, "update_k": _f64_bytes},
}
CALL_OPS = tuple(CALL_ARGS)
_CALL_OPTIONAL = {"setup": {"ftol", "seed", "k"}, "set_L": {"k"}, "alignment": {"update_k"}}


def _op(where: str, value: Any) -> str:
    if type(value) is not str or value not in CALL_ARGS:
        raise MalformedMessage(f"{where} must be one of {CALL_OPS}, got {value!r}")
    return value


@_register("physics_call", "control")
@dataclass(frozen=True, kw_only=True)
class PhysicsCall(Message):
    """supervisor -> physics: one operation besides relaxing (``CALL_ARGS`` gives each op's
    arguments, all required but those marked optional; ``L_update``/``L_step`` may ride on
    any op but setup). ``step`` is the step the caller is at."""

    SPEC = {"op": _op, "args": _value_map}  # then checked against CALL_ARGS[op]
    op: str
    args: dict

    def __post_init__(self) -> None:
        super().__post_init__()
        spec = dict(CALL_ARGS[self.op], **(_L_UPDATE if self.op != "setup" else {}))
        checked = _spec_map(spec)(f"physics_call({self.op}).args", self.args)
        missing = sorted(set(CALL_ARGS[self.op]) - set(checked) - _CALL_OPTIONAL.get(self.op, set()))
        if missing:
            raise MalformedMessage(f"physics_call({self.op}).args lacks {', '.join(missing)}")
        if ("L_update" in checked) != ("L_step" in checked):
            raise MalformedMessage(f"physics_call({self.op}).args: L_update and L_step go together")
        if "k_update" in checked and "L_update" not in checked:
            raise MalformedMessage(f"physics_call({self.op}).args: k_update rides with L_update")
        object.__setattr__(self, "args", checked)


@_register("physics_answer", "control")
@dataclass(frozen=True, kw_only=True)
class PhysicsAnswer(Message):
    """physics -> supervisor: the answer to a ``physics_call`` (``op`` echoed). ``ok`` False:
    ``code`` (ErrorCode) and ``error`` say why; ``result`` (nested primitives) otherwise."""

    SPEC = {"op": _op, "ok": _bool, "code": _error_code, "error": _text, "result": _value_map}
    op: str
    ok: bool
    code: str
    error: str
    result: dict

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ok != (self.code == ErrorCode.NONE):
            raise MalformedMessage(f"physics_answer: ok={self.ok} with code {self.code!r}")


@_register("roster", "control")
@dataclass(frozen=True, kw_only=True)
class Roster(Message):
    """physics -> anyone: the run's tunable edge ids, in the scene's order."""

    SPEC = {"edges": _list_of(_ident)}
    edges: tuple


@_register("claim", "control")
@dataclass(frozen=True, kw_only=True)
class Claim(Message):
    """agent process -> physics: hand me one tunable edge nobody holds or has been given
    (``--any-free-edge``). ``claimant`` names the asking process (asking again is idempotent)."""

    SPEC = {"claimant": _ident}
    claimant: str


@_register("claimed", "control")
@dataclass(frozen=True, kw_only=True)
class Claimed(Message):
    """physics -> claimant: the edge it may hold (``code`` none_free and ``edge`` nil when none is left)."""

    SPEC = {"claimant": _ident, "edge": _optional(_ident), "code": _error_code, "error": _text}
    claimant: str
    edge: Optional[str]
    code: str
    error: str


def _items(where: str, value: Any) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise MalformedMessage(f"{where} must be an array, got {_type_name(value)}")
    for i, item in enumerate(value):
        if not isinstance(item, Message) or item.KIND in ("batch", "packed"):
            raise MalformedMessage(f"{where}[{i}] must be a message other than a batch, got {_type_name(item)}")
    return tuple(value)


@_register("batch", "control")
@dataclass(frozen=True, kw_only=True)
class Batch(Message):
    """Many per-edge messages of one (run, step) in one payload, for a group of agents in one
    process; the reply to a batch is a batch of the replies, in the same order."""

    SPEC = {"items": _items}
    items: tuple

    def __post_init__(self) -> None:
        super().__post_init__()
        for i, item in enumerate(self.items):
            if item.run != self.run or item.step != self.step:
                raise MalformedMessage(
                    f"batch.items[{i}] is for run {item.run!r} step {item.step}, "
                    f"the batch for run {self.run!r} step {self.step}")

    def to_map(self) -> dict:
        out = super().to_map()
        out["items"] = [item.to_map() for item in self.items]
        return out

    @classmethod
    def _from_fields(cls, values: dict) -> "Batch":
        raw = values["items"]
        if not isinstance(raw, list):
            raise MalformedMessage(f"batch.items must be an array, got {_type_name(raw)}")
        return cls(**{**values, "items": tuple(_batch_item(item, i) for i, item in enumerate(raw))})


def _batch_item(obj: Any, index: int) -> Message:
    where = f"batch.items[{index}]"
    try:
        return _from_map(obj, where)
    except MalformedMessage as exc:
        text = str(exc)
        raise MalformedMessage(text if text.startswith(where) else f"{where}: {text}") from None


def phase_of(message: Message) -> str:
    """The phase a message belongs to: its kind's PHASE, or its own ``phase`` field."""
    return getattr(message, "phase", message.PHASE) if message.PHASE == "control" else message.PHASE


# ---------------------------------------------------------------- codec
def _from_map(obj: Any, where: str) -> Message:
    if not isinstance(obj, dict):
        raise MalformedMessage(f"{where} must be a msgpack map, got {_type_name(obj)}")
    if "v" not in obj:
        raise MalformedMessage(f"{where} has no field 'v' (schema version)")
    version = obj["v"]
    if type(version) is not int:
        raise MalformedMessage(f"{where}.v must be an integer, got {_type_name(version)}")
    if version not in READ_VERSIONS:
        raise WrongVersion(f"{where} has schema version {version}; this receiver speaks {SCHEMA_VERSION} "
                           f"(and reads {', '.join(map(str, READ_VERSIONS))})")
    kind = obj.get("kind")
    if type(kind) is not str:
        raise MalformedMessage(f"{where}.kind must be a string, got {_type_name(kind)}")
    cls = KINDS.get(kind)
    if cls is None:
        raise UnknownKind(f"{where} has unknown kind {kind!r}; known kinds: {', '.join(sorted(KINDS))}")
    if version < _KIND_SINCE.get(kind, 0):
        raise WrongVersion(f"{where}: kind {kind!r} needs schema version {_KIND_SINCE[kind]}, got {version}")
    if kind == "relax_request" and isinstance(obj.get("options"), dict):
        newer = sorted(k for k in obj["options"] if isinstance(k, str) and version < _RELAX_OPTION_SINCE.get(k, 0))
        if newer:
            raise WrongVersion(f"{where}: relax option {newer[0]!r} needs schema version "
                               f"{_RELAX_OPTION_SINCE[newer[0]]}, got {version}")
    expected = {"run", "step", *cls.SPEC}
    present = set(obj) - {"v", "kind"}
    missing = sorted(expected - present - cls.OPTIONAL)
    if missing:
        raise MalformedMessage(f"{kind} message lacks field(s) {', '.join(missing)}")
    unknown = sorted(str(k) for k in present - expected)
    if unknown:
        raise MalformedMessage(f"{kind} message has unknown field(s) {', '.join(unknown)}")
    return cls._from_fields({name: obj[name] for name in expected & present})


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
REPLY_KIND = {"configure": "configured", "free": "free_ack", "clamped": "actuated"}


class ReplyTally:
    """Counts the replies to one round of per-edge requests (a barrier's bookkeeping, no I/O).

    Give it the requests sent (one per edge, one kind, one run and step). ``add`` takes any
    reply and says whether it counted: replies of other runs, steps, kinds or edges, repeats,
    replies whose ``re`` is not the request's ``id`` (a refusal of a message someone else
    sent: kept in ``foreign``, for the log), and a ``free_ack`` whose echo differs from the
    free length sent are ignored.
    """

    def __init__(self, requests: Iterable[Message]) -> None:
        self._requests: dict[str, Message] = {}
        for request in requests:
            if request.KIND not in REPLY_KIND:
                raise ProtocolError(f"a {request.KIND} message is not a per-edge request")
            edge = getattr(request, "edge")
            if edge in self._requests:
                raise ProtocolError(f"two requests for edge {edge!r}")
            self._requests[edge] = request
        keys = {(r.run, r.step, r.KIND) for r in self._requests.values()}
        if len(keys) > 1:
            raise ProtocolError(f"requests of one round must share run, step and kind, got {sorted(keys)}")
        self.run, self.step, self.kind = keys.pop() if keys else ("", 0, "")
        self.replies: dict[str, Message] = {}
        self.refusals: dict[str, Refused] = {}
        self.foreign: list[Refused] = []  # refusals of messages of this step that this round did not send

    def add(self, reply: Message) -> bool:
        edge = getattr(reply, "edge", None)
        request = self._requests.get(edge) if isinstance(edge, str) else None
        if request is None or reply.run != self.run or reply.step != self.step:
            return False
        if edge in self.replies or edge in self.refusals:
            return False
        if getattr(reply, "re", "") != getattr(request, "id", ""):
            if isinstance(reply, Refused) and reply.about == self.kind:
                self.foreign.append(reply)  # a refusal of a message this round did not send
            return False
        if isinstance(reply, Refused):
            if reply.about != self.kind:
                return False
            self.refusals[edge] = reply
            return True
        if reply.KIND != REPLY_KIND[self.kind] or not self._echoes(request, reply):
            return False
        self.replies[edge] = reply
        return True

    @staticmethod
    def _echoes(request: Message, reply: Message) -> bool:
        if isinstance(request, FreeLength):
            return (reply.task, reply.s) == (request.task, request.s)  # type: ignore[attr-defined]
        if isinstance(request, ClampedLength):
            return reply.task == request.task  # type: ignore[attr-defined]
        return True

    @property
    def missing(self) -> list[str]:
        """Edges that have neither answered nor refused, sorted."""
        return sorted(set(self._requests) - set(self.replies) - set(self.refusals))

    @property
    def complete(self) -> bool:
        """Every edge has answered (a refusal is an answer)."""
        return not self.missing

    @property
    def success(self) -> bool:
        """Every edge has answered and none refused."""
        return len(self.replies) == len(self._requests)

    def request(self, edge: str) -> Message:
        """The request sent to ``edge`` (re-send it unchanged)."""
        return self._requests[edge]

    def summary(self) -> str:
        return tally_summary(self.kind, self.step, self.missing, self.refusals, len(self.replies))


def edges_text(edges: Sequence[str], shown: int = 20) -> str:
    """``edge(s) a, b, ...`` naming at most ``shown`` of them (a message about 10^4 edges stays readable)."""
    edges = list(edges)
    more = f", ... ({len(edges)} in all)" if len(edges) > shown else ""
    return f"edge(s) {', '.join(edges[:shown])}{more}"


def tally_summary(kind: str, step: int, missing: Sequence[str], refusals: Mapping[str, "Refused"],
                  answered: int, shown: int = 10) -> str:
    """What a barrier saw: the silent edges and the refusals (the first ``shown`` in full)."""
    parts = [f"no {REPLY_KIND.get(kind, 'reply')} from {edges_text(missing)}"] if missing else []
    refused = sorted(refusals)
    for edge in refused[:shown]:
        refusal = refusals[edge]
        parts.append(f"edge {edge} refused {kind} ({refusal.reason}: {refusal.text})")
    if len(refused) > shown:
        parts.append(f"{len(refused) - shown} more refusals ({edges_text(refused[shown:])})")
    return "; ".join(parts) or f"all {answered} edge(s) answered {kind} of step {step}"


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


# ---------------------------------------------------------------- key expressions
ROOT = "clnet"
EDGE_CHANNELS = ("configure", "free", "clamped", "reply", "state")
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


def run_prefix(run: str) -> str:
    return f"{ROOT}/{check_id(run, 'run')}"


def edge_key(run: str, edge: str, channel: str) -> str:
    if channel not in EDGE_CHANNELS:
        raise InvalidId(f"edge channel must be one of {EDGE_CHANNELS}, got {channel!r}")
    return f"{run_prefix(run)}/edge/{check_id(edge, 'edge')}/{channel}"


def configure_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "configure")


def free_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "free")


def clamped_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "clamped")


def reply_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "reply")


def state_key(run: str, edge: str) -> str:
    return edge_key(run, edge, "state")


def edge_channels_key(run: str, edge: str) -> str:
    """Every channel of one edge, ``clnet/<run>/edge/<edge>/*`` (the agent's one queryable)."""
    return f"{run_prefix(run)}/edge/{check_id(edge, 'edge')}/*"


def edge_pattern(run: str, channel: str) -> str:
    """Every edge's key on one channel, e.g. ``clnet/<run>/edge/*/reply``."""
    if channel not in EDGE_CHANNELS:
        raise InvalidId(f"edge channel must be one of {EDGE_CHANNELS}, got {channel!r}")
    return f"{run_prefix(run)}/edge/*/{channel}"


def parse_edge_key(key: str) -> tuple[str, str, str]:
    """``clnet/<run>/edge/<edge>/<channel>`` -> (run, edge, channel)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "edge" or parts[4] not in EDGE_CHANNELS:
        raise InvalidId(f"{key!r} is not an edge key clnet/<run>/edge/<edge>/<channel>")
    return check_id(parts[1], "run"), check_id(parts[3], "edge"), parts[4]


def agent_token(run: str, edge: str) -> str:
    """Liveliness token an agent declares while it holds ``edge``."""
    return f"{run_prefix(run)}/agents/{check_id(edge, 'edge')}"


def agents_pattern(run: str) -> str:
    return f"{run_prefix(run)}/agents/*"


def _token_of(key: str, kind: str, what: str, named: str) -> tuple[str, str]:
    """``clnet/<run>/<kind>/<id>`` -> (run, id), else InvalidId naming the expected form."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != kind:
        raise InvalidId(f"{key!r} is not {what} clnet/<run>/{kind}/<{named}>")
    return check_id(parts[1], "run"), check_id(parts[3], named)


def parse_agent_token(key: str) -> tuple[str, str]:
    """``clnet/<run>/agents/<edge>`` -> (run, edge)."""
    return _token_of(key, "agents", "an agent token", "edge")


def physics_token(run: str) -> str:
    return f"{run_prefix(run)}/alive/physics"


def supervisor_token(run: str) -> str:
    return f"{run_prefix(run)}/alive/supervisor"


def relax_key(run: str) -> str:
    """The physics server's queryable: RelaxRequest in, RelaxDone out."""
    return f"{run_prefix(run)}/physics/relax"


def control_key(run: str) -> str:
    """Broadcast of Halt (supervisor -> everyone)."""
    return f"{run_prefix(run)}/control"


def group_key(run: str, group: str) -> str:
    """Batches for a group of agents served by one process."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/batch"


def group_member_token(run: str, group: str, edge: str) -> str:
    """Liveliness token declaring that ``edge`` is served by ``group`` (beside its agent token)."""
    return f"{run_prefix(run)}/members/{check_id(group, 'group')}/{check_id(edge, 'edge')}"


def group_members_pattern(run: str) -> str:
    return f"{run_prefix(run)}/members/*/*"


def parse_group_member_token(key: str) -> tuple[str, str, str]:
    """``clnet/<run>/members/<group>/<edge>`` -> (run, group, edge)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "members":
        raise InvalidId(f"{key!r} is not a member token clnet/<run>/members/<group>/<edge>")
    return check_id(parts[1], "run"), check_id(parts[3], "group"), check_id(parts[4], "edge")


def group_reply_key(run: str, group: str) -> str:
    """Where a group publishes the batch of replies to a batch that came as a put."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/reply"


def group_reply_pattern(run: str) -> str:
    return f"{run_prefix(run)}/group/*/reply"


def group_token(run: str, group: str) -> str:
    """Liveliness token of a group that declares by group (section 17): its members are up."""
    return f"{run_prefix(run)}/groups/{check_id(group, 'group')}"


def groups_pattern(run: str) -> str:
    return f"{run_prefix(run)}/groups/*"


def parse_group_token(key: str) -> tuple[str, str]:
    """``clnet/<run>/groups/<group>`` -> (run, group)."""
    return _token_of(key, "groups", "a group token", "group")


def group_roster_key(run: str, group: str) -> str:
    """A group's queryable answering the ``roster`` of the edges it serves (section 17)."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/members"


def group_state_key(run: str, group: str) -> str:
    """Where a group that declares by group publishes its members' ``state`` (packed)."""
    return f"{run_prefix(run)}/group/{check_id(group, 'group')}/state"


def group_state_pattern(run: str) -> str:
    return f"{run_prefix(run)}/group/*/state"


def every_edge_channel(run: str) -> str:
    """``clnet/<run>/edge/*/*``: a group that declares by group serves its edges' queries here."""
    return f"{run_prefix(run)}/edge/*/*"


def physics_pattern(run: str) -> str:
    """Every queryable of the physics server (relax, call, roster, claim)."""
    return f"{run_prefix(run)}/physics/*"


def call_key(run: str) -> str:
    """The physics server's queryable: PhysicsCall in, PhysicsAnswer out."""
    return f"{run_prefix(run)}/physics/call"


def roster_key(run: str) -> str:
    """The physics server's queryable: the run's Roster (for ``--all-of-run`` agents)."""
    return f"{run_prefix(run)}/physics/roster"


def claim_key(run: str) -> str:
    """The physics server's queryable: Claim in, Claimed out (``--any-free-edge`` agents)."""
    return f"{run_prefix(run)}/physics/claim"


# Beyond this many edges a listener subscribes to ``edge/*/reply`` and a sender puts without
# declaring a publisher per edge: a Zenoh 1.10 declaration costs time in proportion to those
# already made (8,000 subscribers: 14 s on a lone session, 104 s through a router), so 10^4
# edges' exact keys took tens of minutes to declare. Per-edge replies are then rare (batches).
EXACT_KEYS_UP_TO = 256


# A process hosting more than this many edges declares by group (section 17): one token, one
# roster queryable and wildcard subscribers for the lot, instead of about seven declarations
# an edge (10^4 edges over eight routers never finished declaring those).
GROUP_DECLARATIONS_ABOVE = EXACT_KEYS_UP_TO


def reply_patterns(run: str, edges: Iterable[str]) -> list[str]:
    """What a listener for replies subscribes to: each edge's reply key and every group's
    (the one wildcard for all edges beyond ``EXACT_KEYS_UP_TO``)."""
    edges = list(edges)
    if len(edges) > EXACT_KEYS_UP_TO:
        return [edge_pattern(run, "reply"), group_reply_pattern(run)]
    return [reply_key(run, e) for e in edges] + [group_reply_pattern(run)]


def unpack_replies(message: Message) -> list[Message]:
    """The replies a reply payload carries: a (packed) batch's items, else the message itself."""
    return list(message.items) if message.KIND in ("batch", "packed") else [message]  # type: ignore[attr-defined]


# ---------------------------------------------------------------- the lengths of a phase
LENGTH_KINDS: dict[str, type[Message]] = {"free": FreeLength, "clamped": ClampedLength}


def length_messages(run: str, step: int, task: str, phase: str, lengths: Mapping[str, float],
                    request_id: str = "") -> list[Message]:
    """The per-edge ``free``/``clamped`` messages of one phase, in the order of ``lengths``
    (edge id -> s), all carrying ``request_id``. The one builder: the Trainer and the physics
    server both call it, so what the supervisor counts replies against is what the server
    delivered."""
    cls = LENGTH_KINDS[phase]
    fast = cls.__post_init__ is Message.__post_init__  # no check across fields
    try:  # what the messages share is checked once, each edge's id and s on their own
        shared = {"run": _ident("", run), "step": _count("", step), "task": _name("", task),
                  "id": _request_id("", request_id)}
        own = [(_ident("", edge), _float("", s)) for edge, s in lengths.items()]
    except MalformedMessage:
        fast = False
    if not fast:  # one by one: the first bad message raises its own error
        return [cls(run=run, step=step, task=task, edge=edge, s=s, id=request_id) for edge, s in lengths.items()]
    out = []
    defaults = getattr(cls, "_DEFAULTS", {})
    for edge, s in own:  # every field checked above: built without checking again
        msg = object.__new__(cls)
        msg.__dict__.update(defaults, **shared, edge=edge, s=s)
        out.append(msg)
    return out


def request_id(token: str, phase: str) -> str:
    """The id of one round's requests: the sender's token for the step, and the phase
    (``configure``, ``free``, ``clamped``), e.g. ``3fa9c2d1.7.free``."""
    return check_id(f"{token}.{phase}", "request id")


def plan_deliveries(run: str, step: int, messages: Sequence[Message],
                    group_of: Mapping[str, str]) -> list[tuple[str, Message]]:
    """(key, message) to put: one batch per group serving two or more of the edges, each
    other edge's message on its own key (``group_of``: edge -> group, from member tokens)."""
    groups: dict[str, list[Message]] = {}
    alone: list[tuple[str, Message]] = []
    for msg in messages:
        edge = msg.edge  # type: ignore[attr-defined]
        groups.setdefault(group_of.get(edge, ""), []).append(msg)
    for group, members in groups.items():
        if group and len(members) >= 2:
            continue
        alone += [(edge_key(run, m.edge, m.KIND), m) for m in members]  # type: ignore[attr-defined]
    out = [(group_key(run, g), Batch(run=run, step=step, items=tuple(ms)))
           for g, ms in groups.items() if g and len(ms) >= 2]
    return out + alone


# the packed batch (PROTOCOL.md section 15) registers its kind here, so decode knows it
from edge_agent import packed as _packed  # noqa: E402,F401  (imports this module: last)
