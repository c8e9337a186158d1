"""The lengths of a phase: the one builder of per-edge length messages and their routing to groups."""
from __future__ import annotations

from typing import Mapping, Sequence
from edge_agent.errors import MalformedMessage
from edge_agent.protocol.validators import _count, _float, _ident, _name, _request_id
from edge_agent.protocol.messages import Batch, ClampedLength, FreeLength, Message, Sample
from edge_agent.protocol.keys import check_id, edge_key, group_key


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


def sample_messages(run: str, step: int, task: str, tick: int, lengths: Mapping[str, float],
                    request_id: str = "") -> list[Message]:
    """The temporal rule's per-edge ``sample`` messages of one tick, in the order of ``lengths``."""
    return [Sample(run=run, step=step, task=task, edge=edge, tick=tick, s=s, id=request_id)
            for edge, s in lengths.items()]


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
