"""Packed batches: many per-edge messages of one (run, step) as columns of packed arrays.

A ``packed`` payload (PROTOCOL.md section 15) means exactly the ``batch`` of its items, in
order: the same refusals, the same replies, the same request ids. It is only cheaper to
carry: each *part* is a run of items of one kind, and each field of that kind is one
*column* (by field name), sent as one constant, as little-endian float64 / int64 bytes, as
one byte per bool, or as a plain array. The columns are validated once per batch with the
very validators of the kind's fields (``SPEC``), so a field added to a message kind packs
and unpacks without new code here.

Stdlib and msgpack only (the one-edge agent imports this through protocol); a numpy side
reads a float column with ``np.frombuffer(part.f64(name), "<f8")`` and builds one with
:func:`f64` of ``array.astype("<f8").tobytes()``.
"""
from __future__ import annotations

import math
import re
import sys
import threading
from array import array
from collections.abc import Mapping as MappingABC
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Optional, Sequence

import msgpack

from edge_agent.errors import MalformedMessage, WrongRun
from edge_agent.protocol.messages import Batch, KINDS, Message, _register
from edge_agent.protocol.deliveries import LENGTH_KINDS, length_messages
from edge_agent.protocol.schema import MAX_BULK_BYTES, Validator
from edge_agent.protocol.keys import edge_key, group_key
from edge_agent.protocol import validators
from edge_agent.protocol.validators import _ID_RE, _bool, _float, _ident, _type_name
from edge_agent.protocol.codec import _unique_keys, decode, from_map

KIND = "packed"
ENCODINGS = ("c", "f8", "i8", "b", "l")   # constant, float64, int64, bools, plain array
MAX_ITEMS = 1 << 20
_LITTLE = sys.byteorder == "little"
_HEADER = ("run", "step")   # the batch's: never a column


# ------------------------------------------------------------------ columns
@dataclass(frozen=True)
class Column:
    """One field of ``n`` items: ``encoding`` (one of ENCODINGS) and its wire payload."""

    encoding: str
    payload: Any

    def to_map(self) -> dict:
        return {self.encoding: self.payload}


def const(value: Any) -> Column:
    """Every item holds ``value``."""
    return Column("c", value)


def f64(data: Any) -> Column:
    """Floats: little-endian float64 bytes, or any iterable of floats."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        return Column("f8", bytes(data))
    return Column("f8", _pack("d", data))


def bools(values: Iterable[bool]) -> Column:
    return Column("b", bytes(1 if v else 0 for v in values))


def plain(values: Iterable[Any]) -> Column:
    return Column("l", list(values))


def auto(values: Sequence[Any]) -> Column:
    """The cheapest exact encoding of ``values``: a constant when every item holds the same
    value of the same type (floats never: -0.0 == 0.0), packed numbers, else a plain array."""
    first = values[0]
    kind = type(first)
    same_type = all(type(v) is kind for v in values)
    if same_type and kind is not float and all(v == first for v in values):
        return const(first)
    if same_type and kind is float:
        return f64(values)
    if same_type and kind is bool:
        return bools(values)
    if same_type and kind is int and all(-(1 << 63) <= v < (1 << 63) for v in values):
        return Column("i8", _pack("q", values))
    return plain(values)


def _pack(code: str, values: Iterable[Any]) -> bytes:
    out = array(code, values)
    if not _LITTLE:
        out.byteswap()
    return out.tobytes()


def _unpack(code: str, data: bytes) -> list:
    out = array(code)
    out.frombytes(data)
    if not _LITTLE:
        out.byteswap()
    return out.tolist()


# ------------------------------------------------------------------ lazy float columns
class Values(MappingABC):
    """A part's per-item values by field: lists, except float columns kept as their
    (validated, finite) float64 bytes and made a list only when read. A receiver that
    reads floats as arrays (``Part.f64``) and a sender that writes them as bytes never pay
    for 10^4 Python floats."""

    def __init__(self, lists: Optional[dict] = None, floats: Optional[dict] = None,
                 order: Optional[Sequence[str]] = None) -> None:
        self._lists: dict = dict(lists or {})
        self._floats: dict = dict(floats or {})   # name -> little-endian float64 bytes
        self._order = tuple(order) if order is not None else (*self._lists, *self._floats)

    def __getitem__(self, name: str) -> list:
        got = self._lists.get(name)
        if got is None:
            data = self._floats[name]   # KeyError: no such column
            got = self._lists.setdefault(name, _unpack("d", data))   # (two readers: one list kept)
        return got

    def __iter__(self):
        return iter(self._order)

    def __len__(self) -> int:
        return len(self._order)


# ------------------------------------------------------------------ parts
@dataclass(frozen=True, eq=False)
class Part:
    """``n`` items of one per-edge ``kind``, one validated column per field present
    (a field the kind marks optional may be absent: every item then holds its default)."""

    kind: str
    n: int
    columns: Mapping[str, Column]
    values: Mapping[str, list]   # the validated per-item values of each column (``Values``)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Part) and (self.kind, self.n, self.values) == (other.kind, other.n, other.values)

    @property
    def cls(self) -> type:
        return KINDS[self.kind]

    @property
    def edges(self) -> list:
        return self.values["edge"]

    def column(self, name: str) -> list:
        """The items' values of field ``name`` (its default for every item when absent)."""
        got = self.values.get(name)
        return got if got is not None else [_defaults(self.cls)[name]] * self.n

    def f64(self, name: str) -> bytes:
        """A float field as little-endian float64 bytes (no copy when it came packed)."""
        column = self.columns.get(name)
        if column is not None and column.encoding == "f8":
            return column.payload
        return _pack("d", self.column(name))

    def to_map(self) -> dict:
        return {"kind": self.kind, "n": self.n, "cols": {k: c.to_map() for k, c in self.columns.items()}}

    def messages(self, run: str, step: int) -> list:
        """The items as messages. Their fields were validated with the batch; a kind with a
        check across its fields (its own ``__post_init__``) is built the ordinary way."""
        cls, names = self.cls, list(self.values)
        rows = zip(*(self.values[k] for k in names))
        if cls.__post_init__ is not Message.__post_init__:
            return [cls(run=run, step=step, **dict(zip(names, row))) for row in rows]
        defaults = _defaults(cls)
        out = []
        new = object.__new__
        for row in rows:
            msg = new(cls)
            d = msg.__dict__
            d.update(defaults)
            d["run"], d["step"] = run, step
            d.update(zip(names, row))
            out.append(msg)
        return out


def part(kind: str, columns: Mapping[str, Any], n: Optional[int] = None) -> Part:
    """A part of ``kind`` from columns by field name: a ``Column`` (const, f64, bools, plain)
    or a sequence of per-item values (encoded by ``auto``). ``n``: the item count, needed
    when every column is a constant. Raises MalformedMessage naming the problem."""
    cols = {name: (c if isinstance(c, Column) else auto(c)) for name, c in columns.items()}
    if n is None:
        n = next((_length(c) for c in cols.values() if c.encoding != "c"), None)
        if n is None:
            raise MalformedMessage(f"packed part of {kind}: every column is a constant, give n")
    return _checked_part(kind, n, cols, "packed.part")


def of_messages(messages: Sequence[Message]) -> list[Part]:
    """The parts of a run of messages: one part per stretch of one kind, in order."""
    parts: list[Part] = []
    start = 0
    for i in range(1, len(messages) + 1):
        if i == len(messages) or messages[i].KIND != messages[start].KIND:
            parts.append(_part_of(messages[start:i]))
            start = i
    return parts


def _part_of(messages: Sequence[Message]) -> Part:
    cls = type(messages[0])
    defaults = _defaults(cls)
    cols = {}
    for name in cls.SPEC:
        values = [getattr(m, name) for m in messages]
        if name in defaults and all(v == defaults[name] and type(v) is type(defaults[name]) for v in values):
            continue   # as to_map leaves a default out
        cols[name] = auto(values)
    return _checked_part(cls.KIND, len(messages), cols, "packed.part")


def _length(column: Column) -> int:
    enc, data = column.encoding, column.payload
    return len(data) // 8 if enc in ("f8", "i8") else len(data)


def is_per_edge(cls: type) -> bool:
    """A kind whose every message names one edge (its ``edge`` field an id, never nil)."""
    return cls.SPEC.get("edge") is _ident


def _defaults(cls: type) -> dict:
    return getattr(cls, "_DEFAULTS", {})


# ------------------------------------------------------------------ validation (once per batch)
class _Kind:
    """What checking a part of one kind needs, worked out once per kind."""

    def __init__(self, cls: type) -> None:
        self.cls, self.spec = cls, cls.SPEC
        self.names = frozenset(cls.SPEC)
        self.required = frozenset(k for k in cls.SPEC if k not in getattr(cls, "OPTIONAL", frozenset()))
        self.per_edge = is_per_edge(cls)


_KIND_INFO: dict[str, _Kind] = {}


def _kind_info(kind: str) -> _Kind:
    info = _KIND_INFO.get(kind)
    if info is None or info.cls is not KINDS[kind]:
        info = _KIND_INFO[kind] = _Kind(KINDS[kind])
    return info


def _checked_part(kind: Any, n: Any, cols: Any, where: str) -> Part:
    if type(kind) is not str or kind not in KINDS:
        raise MalformedMessage(f"{where}.kind: unknown kind {kind!r}")
    info = _kind_info(kind)
    cls = info.cls
    if not info.per_edge:
        raise MalformedMessage(f"{where}.kind: {kind!r} is not a per-edge message kind")
    if type(n) is not int or not 1 <= n <= MAX_ITEMS:
        raise MalformedMessage(f"{where}.n must be an integer in [1, {MAX_ITEMS}], got {n!r}")
    if not isinstance(cols, Mapping):
        raise MalformedMessage(f"{where}.cols must be a map, got {type(cols).__name__}")
    present = cols.keys()
    if not (info.names >= present and present >= info.required):   # the common case: one set test each
        unknown = sorted(str(k) for k in cols if k not in cls.SPEC)
        if unknown:
            raise MalformedMessage(f"{where}: unknown column(s) {', '.join(unknown)} for {kind} "
                                   f"(its fields: {', '.join(cls.SPEC)})")
        missing = [k for k in cls.SPEC if k in info.required and k not in cols]
        raise MalformedMessage(f"{where}: {kind} lacks column(s) {', '.join(missing)}")
    columns: dict[str, Column] = {}
    lists: dict[str, list] = {}
    floats: dict[str, bytes] = {}
    spec = info.spec
    for name, raw in cols.items():
        column = raw if isinstance(raw, Column) else _column(f"{where}.cols.{name}", raw)
        columns[name] = column
        if spec[name] is _float and column.encoding == "f8" and _finite_f64(column.payload, n):
            floats[name] = column.payload   # checked as bytes: its list is made only if read
        else:
            lists[name] = _column_values(f"{where}.cols.{name}", column, n, spec[name])
    return Part(kind, n, columns, Values(lists, floats, columns))


def _column(where: str, raw: Any) -> Column:
    if not isinstance(raw, Mapping) or len(raw) != 1:
        raise MalformedMessage(f"{where} must be a map of one encoding ({', '.join(ENCODINGS)}), got {raw!r:.80}")
    (encoding, payload), = raw.items()
    if encoding not in ENCODINGS:
        raise MalformedMessage(f"{where}: unknown encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    return Column(encoding, payload)


def _column_values(where: str, column: Column, n: int, check: Validator) -> list:
    enc, data = column.encoding, column.payload
    if enc == "c":
        return [_checked(where, check, data)] * n
    if enc in ("f8", "i8", "b"):
        if type(data) is not bytes:
            raise MalformedMessage(f"{where}: {enc} needs bin, got {_type_name(data)}")
        width = 1 if enc == "b" else 8
        if len(data) != width * n:
            raise MalformedMessage(f"{where}: wrong length: {len(data)} bytes for {n} items of {width} byte(s)")
        if enc == "b":
            if data.strip(b"\x00\x01"):
                raise MalformedMessage(f"{where}: bools must be bytes 0 or 1")
            values = list(map(bool, data))
        else:
            values = _unpack("d" if enc == "f8" else "q", data)
    else:
        if not isinstance(data, list):
            raise MalformedMessage(f"{where}: l needs an array, got {_type_name(data)}")
        if len(data) != n:
            raise MalformedMessage(f"{where}: wrong length: {len(data)} values for {n} items")
        values = data
    # (a float64 column whose sum is finite never gets here: _checked_part keeps it as bytes)
    if check is _bool and enc == "b":   # bytes 0 and 1, checked above: booleans
        return values
    elif check is _ident and enc == "l":
        known = ID_COLUMNS.find(values)
        if known is not None:
            return known   # a column seen before: one list comparison, nothing checked again
        if _known_ids(values) or _valid_ids(values):
            return ID_COLUMNS.add(values)
    try:
        out = [check("", v) for v in values]
    except MalformedMessage:
        i = next(i for i, v in enumerate(values) if not _passes(check, v))
        check(f"{where}[{i}]", values[i])
        raise
    return out


def _finite_f64(data: Any, n: int) -> bool:
    """``data`` is ``n`` finite little-endian float64s (False: let the item-by-item check
    say what is wrong). A sum is finite only when every term is (an inf or a nan spreads;
    a finite sum that overflows only sends the column the long way)."""
    if type(data) is not bytes or len(data) != 8 * n:
        return False
    out = array("d")
    out.frombytes(data)
    if not _LITTLE:
        out.byteswap()
    return math.isfinite(sum(out))


_STR_ONLY = {str}


def _known_ids(values: list) -> bool:
    """Every value a str that ``protocol.check_id`` has already found a valid id (its bounded
    set of those), tested as two set operations rather than a call per item; False: check
    them one by one."""
    try:
        return validators._VALID_IDS.issuperset(values)  # looked up each time: tests empty it and set(map(type, values)) <= _STR_ONLY
    except TypeError:   # an unhashable value: not an id, the item-by-item check says so
        return False


# A column of ids joined by new lines (which no id holds) as one match: 4 ms for 50,000 ids
# where checking them one by one took 20 ms (beyond check_id's bounded set of known ids, at
# 10^5 edges: about 0.1 s a step in the physics server).
_IDS_RE = re.compile(f"{_ID_RE.pattern}(?:\n{_ID_RE.pattern})*")


def _valid_ids(values: list) -> bool:
    """Every value a valid id (``protocol.check_id``'s grammar), tested in one regular
    expression match over the joined column; False: check them one by one."""
    if not values or set(map(type, values)) - _STR_ONLY:
        return False
    joined = "\n".join(values)
    return joined.count("\n") == len(values) - 1 and _IDS_RE.fullmatch(joined) is not None


class IdColumns:
    """The id columns of recent packed parts, each checked once and kept as one list.

    A group's batches name the same edges in the same order at every phase, so a column
    equal to one kept (one list comparison, about 20 ns an id) is taken as the kept list:
    no id is checked again, whether its ids are distinct is known, and a receiver can keep
    what it works out from a column (the positions of its ids) by the list's identity
    (``interned``). Kept lists are this table's own copies, handed out as a part's ``edges``
    to be read: nothing may change a part's columns.
    Bounded, since a column may come from anyone: at most ``max_columns`` lists and
    ``max_ids`` ids in all, the oldest dropped first; columns shorter than ``MIN_IDS`` are
    not kept (checking them is cheap).
    """

    MIN_IDS = 64

    def __init__(self, max_columns: int = 64, max_ids: int = 1 << 21) -> None:
        self.max_columns, self.max_ids = max_columns, max_ids
        self._by_key: dict[tuple, list] = {}          # (length, first id, last id) -> list; oldest first
        self._distinct: dict[int, tuple[list, bool]] = {}   # id(list) -> (list, its ids are distinct)
        self._ids = 0
        self._lock = threading.Lock()   # adds come from several receiving threads

    @staticmethod
    def _key(values: list) -> Optional[tuple]:
        if len(values) < IdColumns.MIN_IDS:
            return None
        first, last = values[0], values[-1]
        return (len(values), first, last) if type(first) is str and type(last) is str else None

    def find(self, values: list) -> Optional[list]:
        """The kept list equal to ``values``, or None."""
        key = self._key(values)
        known = self._by_key.get(key) if key is not None else None
        if known is not None and (known is values or known == values):
            return known
        return None

    def add(self, values: list) -> list:
        """``values`` (ids already found valid), kept when long enough: the list to use."""
        key = self._key(values)
        if key is None or len(values) > self.max_ids:
            return values
        kept = list(values)
        distinct = len(set(kept)) == len(kept)
        with self._lock:
            old = self._by_key.pop(key, None)
            if old is not None:
                self._forget(old)
            while self._by_key and (len(self._by_key) >= self.max_columns or self._ids + len(kept) > self.max_ids):
                self._forget(self._by_key.pop(next(iter(self._by_key))))
            self._by_key[key] = kept
            self._distinct[id(kept)] = (kept, distinct)
            self._ids += len(kept)
        return kept

    def _forget(self, kept: list) -> None:
        self._distinct.pop(id(kept), None)
        self._ids -= len(kept)

    def distinct(self, values: list) -> bool:
        """True when ``values`` is a kept list whose ids are distinct (False: not known)."""
        entry = self._distinct.get(id(values))
        return entry is not None and entry[0] is values and entry[1]

    def interned(self, values: list) -> bool:
        """``values`` is a kept list (its identity stands for its contents)."""
        entry = self._distinct.get(id(values))
        return entry is not None and entry[0] is values


ID_COLUMNS = IdColumns()


def _passes(check: Validator, value: Any) -> bool:
    try:
        check("", value)
        return True
    except MalformedMessage:
        return False


def _checked(where: str, check: Validator, value: Any) -> Any:
    try:
        return check("", value)
    except MalformedMessage:
        check(where, value)
        raise


def _parts(where: str, value: Any) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise MalformedMessage(f"{where} must be an array, got {_type_name(value)}")
    for i, item in enumerate(value):
        if not isinstance(item, Part):
            raise MalformedMessage(f"{where}[{i}] must be a packed part, got {_type_name(item)}")
    return tuple(value)


# ------------------------------------------------------------------ the message
@_register(KIND, "control")
@dataclass(frozen=True, kw_only=True)
class PackedBatch(Message):
    """A ``batch`` carried as columns (PROTOCOL.md section 15): its items are the parts'
    items in order, each of this batch's run and step; an edge at most once."""

    SPEC = {"parts": _parts}
    parts: tuple

    def __post_init__(self) -> None:
        super().__post_init__()
        total = sum(part.n for part in self.parts)
        if total > MAX_ITEMS:
            raise MalformedMessage(f"packed batch of {total} items exceeds {MAX_ITEMS}")
        if len(self.parts) == 1 and ID_COLUMNS.distinct(self.parts[0].edges):
            return   # a kept column whose ids were found distinct when it was kept
        edges = [e for part in self.parts for e in part.edges]
        if len(set(edges)) != len(edges):
            seen: set = set()
            repeated = next(e for e in edges if e in seen or seen.add(e))
            raise MalformedMessage(f"packed batch: repeated edge {repeated!r} (each edge at most once)")

    def __len__(self) -> int:
        return sum(part.n for part in self.parts)

    @property
    def items(self) -> tuple:
        """The items as messages (the ``batch`` this means)."""
        return tuple(m for part in self.parts for m in part.messages(self.run, self.step))

    def to_map(self) -> dict:
        out = super().to_map()
        out["parts"] = [part.to_map() for part in self.parts]
        return out

    @classmethod
    def _from_fields(cls, values: dict) -> "PackedBatch":
        raw = values["parts"]
        if not isinstance(raw, list):
            raise MalformedMessage(f"packed.parts must be an array, got {_type_name(raw)}")
        parts = []
        for i, obj in enumerate(raw):
            where = f"packed.parts[{i}]"
            if not isinstance(obj, dict) or set(obj) != {"kind", "n", "cols"}:
                raise MalformedMessage(f"{where} must be a map of kind, n and cols, got {obj!r:.80}")
            parts.append(_checked_part(obj["kind"], obj["n"], obj["cols"], where))
        return cls(**{**values, "parts": tuple(parts)})


def pack_batch(run: str, step: int, messages: Sequence[Message]) -> PackedBatch:
    """The packed form of ``Batch(run, step, messages)`` (same items, same order)."""
    for i, m in enumerate(messages):
        if m.run != run or m.step != step:
            raise MalformedMessage(f"packed item {i} is for run {m.run!r} step {m.step}, "
                                   f"the batch for run {run!r} step {step}")
    return PackedBatch(run=run, step=step, parts=tuple(of_messages(messages)))


def decode_unless(data: bytes, skip: frozenset, *, run: str, max_bytes: int = MAX_BULK_BYTES) -> Optional[Message]:
    """``protocol.decode(data, run=run, max_bytes=max_bytes)``, or None, its columns unchecked,
    for a packed batch whose every part is of a kind in ``skip``: a receiver that takes nothing
    from those kinds (the physics server, a phase's free acknowledgements) then spends no
    time checking columns it would ignore, valid or not."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) > max_bytes:
        return decode(data, run=run, max_bytes=max_bytes)   # names the problem
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True,
                              object_pairs_hook=_unique_keys)
    except (MalformedMessage, ValueError, TypeError, msgpack.UnpackException):
        return decode(data, run=run, max_bytes=max_bytes)
    if type(obj) is dict and obj.get("kind") == KIND and obj.get("run") == run:
        parts = obj.get("parts")
        if type(parts) is list and parts and all(type(x) is dict and x.get("kind") in skip for x in parts):
            return None
    message = from_map(obj)
    if message.run != run:
        raise WrongRun(f"{message.KIND} message is for run {message.run!r}, this receiver is in run {run!r}")
    return message


def as_batch(message: Message) -> Message:
    """A packed batch as the ``Batch`` it means (anything else unchanged)."""
    if isinstance(message, PackedBatch):
        return Batch(run=message.run, step=message.step, items=message.items)
    return message


# ------------------------------------------------------------------ a phase's lengths
def lengths_part(phase: str, task: str, edges: Sequence[str], s: Any, request_id: str = "") -> Part:
    """The ``free``/``clamped`` lengths of ``edges`` (s: floats or float64 bytes) as one part."""
    return part(LENGTH_KINDS[phase].KIND, {"task": const(task), "edge": plain(edges), "s": f64(s),
                                             "id": const(request_id)})


def samples_part(task: str, tick: int, edges: Sequence[str], s: Any, request_id: str = "") -> Part:
    """The ``sample`` part of the temporal rule's lengths at ``tick`` (schema 5), as ``lengths_part``."""
    return part("sample", {"task": const(task), "edge": plain(edges), "tick": const(int(tick)), "s": f64(s),
                           "id": const(request_id)})


def plan_length_deliveries(run: str, step: int, task: str, phase: str, lengths: Mapping[str, float],
                           group_of: Mapping[str, str], request_id: str = "") -> list[tuple[str, Message]]:
    """``protocol.plan_deliveries`` of ``length_messages``, with each group's lengths as one
    packed batch (no per-edge message is built for a grouped edge)."""
    groups: dict[str, list[str]] = {}
    for edge in lengths:
        groups.setdefault(group_of.get(edge, ""), []).append(edge)
    out: list[tuple[str, Message]] = []
    alone: dict[str, float] = {}
    for group, members in groups.items():
        if not group or len(members) < 2:
            alone.update((e, lengths[e]) for e in members)
            continue
        body = lengths_part(phase, task, members, [lengths[e] for e in members], request_id)
        out.append((group_key(run, group), PackedBatch(run=run, step=step, parts=(body,))))
    for msg in length_messages(run, step, task, phase, alone, request_id):
        out.append((edge_key(run, msg.edge, msg.KIND), msg))  # type: ignore[attr-defined]
    return out
