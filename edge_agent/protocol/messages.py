"""Every message of every channel as a frozen dataclass validated on construction (``KINDS`` by kind)."""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Callable, ClassVar, Optional, TypeVar

import msgpack

from edge_agent.errors import MalformedMessage, RefusedError, UnknownKind, WrongVersion
from edge_agent.protocol.schema import (READ_VERSIONS, SCHEMA_VERSION, TEMPORAL_FIELDS, _CONFIGURE_FIELD_SINCE, _KIND_SINCE,
                                        _HALT_FIELD_SINCE,
                                        _RELAX_OPTION_SINCE, _STIFFNESS_FIELDS, _STIFFNESS_SINCE, ErrorCode,
                                        Validator)
from edge_agent.protocol.validators import STIFFNESS_DOFS, _K_FIELDS, _bool, _count, _dof, _error_code, _f64_bytes, _float, _ident, _list_of, _name, _optional, _phase, _primitive_map, _reason, _request_id, _rule, _spec_map, _text, _type_name, _value_map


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
            "k_quantum": _optional(_float), "alpha_k": _optional(_float), "rule": _rule,
            "tau_s": _optional(_float), "tau_f": _optional(_float), "tau_K": _optional(_float),
            "theta": _optional(_float), "rate": _optional(_float), "ticks": _optional(_count)}
    OPTIONAL = frozenset(("dof", "l", "slack", "k", "k_min", "k_max", "k_quantum", "alpha_k", "rule")
                         + TEMPORAL_FIELDS)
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
    # the learning rule (schema 6): "contrastive" (the paper's phases) or "temporal" (a
    # sawtooth's samples into an implicit memory, docs/TEMPORAL.md) with its parameters
    rule: str = "contrastive"
    tau_s: Optional[float] = None
    tau_f: Optional[float] = None
    tau_K: Optional[float] = None
    theta: Optional[float] = None
    rate: Optional[float] = None
    ticks: Optional[int] = None

    def __post_init__(self) -> None:
        super().__post_init__()
        given = [name for name in TEMPORAL_FIELDS if getattr(self, name) is not None]
        if self.rule == "temporal" and len(given) != len(TEMPORAL_FIELDS):
            absent = [name for name in TEMPORAL_FIELDS if name not in given]
            raise MalformedMessage(f"configure with rule 'temporal' lacks {', '.join(absent)}")
        if self.rule == "temporal" and self.dof != "L":
            raise MalformedMessage(f"configure with rule 'temporal' learns L only, got dof {self.dof!r}")
        if self.rule != "temporal" and given:
            raise MalformedMessage(f"configure with rule {self.rule!r} carries temporal fields ({', '.join(given)})")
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


@_register("sample", "temporal")
@dataclass(frozen=True, kw_only=True)
class Sample(Message):
    """physics -> agent (temporal rule): the edge's length ``s`` at protocol tick ``tick``.
    No phase: the tick's time follows from the configured schedule (docs/TEMPORAL.md)."""

    SPEC = {"task": _name, "edge": _ident, "tick": _count, "s": _float, "id": _request_id}
    task: str
    edge: str
    tick: int
    s: float
    id: str = ""


@_register("sampled", "temporal")
@dataclass(frozen=True, kw_only=True)
class Sampled(Message):
    """agent -> physics (temporal rule): the sample is integrated; ``L`` is where the actuator is
    now (the next tick is relaxed with it), ``dL`` the move the rule asked for since the last sample."""

    SPEC = {"task": _name, "edge": _ident, "tick": _count, "L": _float, "dL": _float, "re": _request_id}
    task: str
    edge: str
    tick: int
    L: float
    dL: float
    re: str = ""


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
    "tick": _count,          # (deliver, schema 6) deliver each edge's ``sample`` of this tick, not free/clamped
    "on_acks": _bool,        # (clamped ahead, schema 7) deliver once every edge acknowledged free_of's lengths
    "next_task": _name,      # (with on_acks, schema 7) the next step's task: its free state may be relaxed early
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
    """supervisor -> everyone: the run is over after ``step``; ``reason`` says why, ``by`` who
    sent it (schema 7; "" when the sender did not say). Latched: whoever heard it keeps it
    until an ``unhalt`` (PROTOCOL.md section 4)."""

    SPEC = {"reason": _text, "by": _text}
    OPTIONAL = frozenset(("by",))
    reason: str
    by: str = ""


@_register("unhalt", "control")
@dataclass(frozen=True, kw_only=True)
class Unhalt(Message):
    """supervisor -> everyone (schema 7): the operator resumes the halted run; whoever keeps
    its halt forgets it and may be driven again. ``reason`` says why, ``by`` who sent it."""

    SPEC = {"reason": _text, "by": _text}
    reason: str
    by: str


@_register("stop", "control")
@dataclass(frozen=True, kw_only=True)
class Stop(Message):
    """supervisor (or `clnet stop`) -> every agent: emergency stop, every actuator at once
    (schema 5); ``step`` is the step in progress, ``reason`` says who stopped the run."""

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
            if "edge" not in type(item).SPEC:  # PROTOCOL.md section 14: as a packed part's kind
                raise MalformedMessage(f"batch.items[{i}] is a {item.KIND}: a batch carries per-edge messages only")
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


# ---------------------------------------------------------------- a map -> a message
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
    if version < _STIFFNESS_SINCE:
        newer = [k for k in _STIFFNESS_FIELDS.get(kind, ()) if k in obj]
        if newer:
            raise WrongVersion(f"{where}: {kind} field {newer[0]!r} needs schema version {_STIFFNESS_SINCE}, "
                               f"got {version}")
    if kind == "relax_request" and isinstance(obj.get("options"), dict):
        newer = sorted(k for k in obj["options"] if isinstance(k, str) and version < _RELAX_OPTION_SINCE.get(k, 0))
        if newer:
            raise WrongVersion(f"{where}: relax option {newer[0]!r} needs schema version "
                               f"{_RELAX_OPTION_SINCE[newer[0]]}, got {version}")
    for newer_kind, since in (("configure", _CONFIGURE_FIELD_SINCE), ("halt", _HALT_FIELD_SINCE)):
        if kind != newer_kind:
            continue
        newer = sorted(k for k in obj if isinstance(k, str) and version < since.get(k, 0))
        if newer:
            raise WrongVersion(f"{where}: {kind} field {newer[0]!r} needs schema version "
                               f"{since[newer[0]]}, got {version}")
    expected = {"run", "step", *cls.SPEC}
    present = set(obj) - {"v", "kind"}
    missing = sorted(expected - present - cls.OPTIONAL)
    if missing:
        raise MalformedMessage(f"{kind} message lacks field(s) {', '.join(missing)}")
    unknown = sorted(str(k) for k in present - expected)
    if unknown:
        raise MalformedMessage(f"{kind} message has unknown field(s) {', '.join(unknown)}")
    return cls._from_fields({name: obj[name] for name in expected & present})
