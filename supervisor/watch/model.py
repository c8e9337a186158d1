"""The watch's state: bus events and run-record lines folded into one JSON view.

Pure: no zenoh, no HTTP, no files, no clocks. The adapters (``bus.py``, ``tail.py``) call
the ``on_*`` methods from their threads; the HTTP server calls ``view``. One lock guards
the state, so every method may be called from any thread.

Where each piece of the view comes from:

- agent status, per tunable edge, from the bus: ``missing`` (no liveliness token
  ``clnet/<run>/agents/<edge>`` now: never seen, or gone), ``refused`` (token up, and its
  latest reply is a ``refused``), ``replied`` (token up, and it has answered the latest
  round seen on the bus: the step and phase, configure < free < clamped, of the newest
  reply from any agent), ``up`` (token up, not answered that round yet: the barrier waits
  for it); ``done`` once the run has finished (its halt, or the record's summary: the
  agents exit then, which is no fault); ``unknown`` when the watch does not listen to the
  bus (a record only) and the run has not finished;
- L per edge: the agents' ``configured`` / ``actuated`` replies on the bus, or the run
  record's ``L`` (the newer step wins); the change since the start is measured from the L
  of the ``configured`` replies (bus), else the record's first step (L - dL_done), else
  the scene's seeded initial L;
- steps on the bus: the ``actuated`` replies of each step (task, how many edges, mean
  |dL_done|); the record's rows give the same mean from the run's first step, whenever the
  watch joined;
- error and cost of each step: only the run record (``steps.jsonl``: ``error``,
  ``contrast``); the bus does not carry them (the supervisor computes them from
  ``relax_done``, a query's answer no observer sees);
- the end: the supervisor's ``halt`` on ``clnet/<run>/control``, or ``summary.json``;
- nobody there: the bus adapter's ``on_bus_quiet(seconds)`` after that long with nothing
  heard of the run (no token, no reply); the view says so until something is heard.

Everything from the bus has passed ``edge_agent.protocol.decode`` (ids match
``[A-Za-z0-9_.-]{1,64}``; a task name is any 1-128 characters: the page shows text only
as text). Record lines are coerced (strings cut to 128 characters, non-finite numbers
become null).
"""
from __future__ import annotations

import math
import threading
from typing import Any, Iterable, Mapping, Optional

from edge_agent import protocol as p
from edge_agent.core.agent import temporal_params
from supervisor.watch.sawtooth import Sawtooth

STATUSES = ("up", "replied", "refused", "missing", "done", "unknown")  # unknown: not watching the bus
MAX_NAME = p.MAX_NAME_CHARS
MAX_TEXT = 512
DROPPED_KEPT = 5


# the phase a reply answers, in the order of a step: a reply "counts" for the latest round
# (step, phase) seen on the bus when it is of that round or a later one
_PHASE_RANK = {"configured": 0, "free_ack": 1, "actuated": 2}
_ABOUT_RANK = {"configure": 0, "free": 1, "clamped": 2}
PHASE_NAMES = ("configure", "free", "clamped")


def _round(message: p.Message) -> tuple[int, int]:
    if isinstance(message, p.Refused):
        return message.step, _ABOUT_RANK.get(message.about, 0)
    return message.step, _PHASE_RANK.get(message.KIND, 0)


def decode_replies(payload: bytes, run: str) -> list[p.Message]:
    """The replies one payload on a ``reply`` key carries (a group's batch: its items).

    Raises the protocol's errors (``ProtocolError``) for anything the decoder refuses: too
    large, not msgpack, a bad id, another run."""
    return p.unpack_replies(p.decode(payload, run=run, max_bytes=p.MAX_BULK_BYTES))


def edge_order(edge: str) -> tuple:
    return (0, int(edge), "") if edge.isdigit() else (1, 0, edge)


def _number(value: Any) -> Optional[float]:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    f = float(value)
    return f if math.isfinite(f) else None


def _int(value: Any) -> Optional[int]:
    if isinstance(value, bool) or not isinstance(value, int):
        f = _number(value)
        return int(f) if f is not None and f.is_integer() else None
    return int(value)


def _text(value: Any, limit: int = MAX_NAME) -> Optional[str]:
    return None if value is None else str(value)[:limit]


def _numbers(value: Any) -> Optional[list]:
    return [_number(v) for v in value] if isinstance(value, (list, tuple)) else None


def scene_view(scene) -> dict:
    """What the page draws of a ``Scene``: node positions (2-D; a 1-D scene on one line),
    edges, which are tunable (by edge id), the frame nodes, names, the seeded initial L."""
    net = scene.network
    pos = [[float(v) for v in row] for row in net.positions.tolist()]
    if pos and len(pos[0]) == 1:
        pos = [[row[0], 0.0] for row in pos]
    pos = [row[:2] for row in pos]
    fixed = [bool(all(row)) for row in net.fixed.tolist()]
    tunable = [int(e) for e in scene.tunable]
    names = {str(i): str(n) for n, i in scene.edge_names.items()}
    return {
        "name": str(scene.name),
        "dim": int(net.positions.shape[1]),
        "length_unit": str(scene.units.get("length", "")),
        "nodes": pos,
        "fixed": fixed,
        "edges": [[int(i), int(j)] for i, j in net.edges.tolist()],
        "tunable": [str(e) for e in tunable],
        "edge_names": names,
        "L_initial": {str(e): float(net.L[e]) for e in tunable},
    }


class _Agent:
    __slots__ = ("edge", "live", "group", "last_kind", "last_step", "last_round", "last_task", "L", "L_step", "L_start",
                 "start_from", "refusal", "refusals", "replies", "dL_requested", "dL_done", "saturated")

    def __init__(self, edge: str):
        self.edge = edge
        self.live: Optional[bool] = None   # None: never seen
        self.group: Optional[str] = None
        self.last_kind: Optional[str] = None
        self.last_step: Optional[int] = None
        self.last_round: Optional[tuple] = None
        self.last_task: Optional[str] = None
        self.L: Optional[float] = None
        self.L_step = -1                     # step of self.L (0: configured)
        self.L_start: Optional[float] = None
        self.start_from: Optional[str] = None  # "configure" | "record" | "scene"
        self.refusal: Optional[dict] = None  # the latest reply, when it was a refusal
        self.refusals = 0
        self.replies = 0
        self.dL_requested: Optional[float] = None
        self.dL_done: Optional[float] = None
        self.saturated = False


class WatchModel:
    """The state of one watched run (see the module docstring for the sources)."""

    def __init__(self, run: Optional[str] = None, scene: Optional[dict] = None,
                 sources: Iterable[str] = ()):
        self.run = run
        self._lock = threading.Lock()
        self.version = 0
        self.sources = sorted(set(sources))
        self.scene: Optional[dict] = None
        self._agents: dict[str, _Agent] = {}
        self._expected: list[str] = []
        self.physics: Optional[bool] = None
        self.supervisor: Optional[bool] = None
        self.bus_step: Optional[int] = None
        self._bus_round: Optional[tuple] = None  # (step, phase rank) of the latest reply round
        self.bus_task: Optional[str] = None
        self._bus_steps: dict[int, dict] = {}
        self._bus_edges: dict[int, dict] = {}  # edge -> (|dL_done|, saturated) of the open steps
        self.halt: Optional[dict] = None
        self.record_epoch = 0
        self._rows: list[dict] = []
        self._row_L: list[tuple] = []  # (step, L, dL_done) of each record row, for edges known later
        self.summary: Optional[dict] = None
        self._tunable_ids: Optional[list[str]] = None
        self.dropped = 0
        self._dropped_last: list[str] = []
        self.sawtooth = Sawtooth()   # a temporal run's samples (sawtooth.py)
        self._heard = False     # any token or reply of the run on the bus
        self._quiet_s: Optional[float] = None
        if scene is not None:
            self.set_scene(scene)

    # ------------------------------------------------------------------ helpers
    def _changed(self) -> None:
        self.version += 1

    def _agent(self, edge: str) -> _Agent:
        agent = self._agents.get(edge)
        if agent is None:
            agent = self._agents[edge] = _Agent(edge)
            if self.scene is not None and edge in self.scene["L_initial"] and agent.L_start is None:
                agent.L_start, agent.start_from = self.scene["L_initial"][edge], "scene"
        return agent

    def _finished(self) -> bool:
        return self.halt is not None or (self.summary is not None and self.summary.get("halted") is not None)

    def _status(self, agent: _Agent) -> str:
        if self._finished():
            return "done"
        if "bus" not in self.sources:
            return "unknown"
        if agent.live is not True:
            return "missing"
        if agent.refusal is not None:
            return "refused"
        if agent.last_round is not None and self._bus_round is not None and agent.last_round >= self._bus_round:
            return "replied"
        return "up"

    def set_sources(self, sources: Iterable[str]) -> None:
        """What the watch follows after all (the bus given up: the record only)."""
        with self._lock:
            self.sources = sorted(set(sources))
            self._changed()

    # ------------------------------------------------------------------ the scene
    def set_scene(self, scene: Mapping) -> None:
        """The network to draw and its tunable edges (the expected roster)."""
        with self._lock:
            self.scene = dict(scene)
            self._expected = list(scene["tunable"])
            self.sawtooth.on_tunable(self._expected)
            for edge in self._expected:
                agent = self._agent(edge)
                if agent.L_start is None:
                    agent.L_start, agent.start_from = scene["L_initial"].get(edge), "scene"
            self._set_tunable(list(scene["tunable"]))
            self._changed()

    def _set_tunable(self, ids: list[str]) -> None:
        """The record's L arrays are in this order of edge ids; rows read before it is known
        are applied now."""
        if self._tunable_ids == ids:
            return
        self._tunable_ids = ids
        for index, (step, L, done) in enumerate(self._row_L):
            self._apply_row_L(index, step, L, done)

    # ------------------------------------------------------------------ bus events
    def on_agent_token(self, edge: str, up: bool) -> None:
        edge = p.check_id(edge, "edge")
        with self._lock:
            self._agent(edge).live = bool(up)
            self._heard = True
            self._changed()

    def on_member_token(self, group: str, edge: str, up: bool) -> None:
        edge, group = p.check_id(edge, "edge"), p.check_id(group, "group")
        with self._lock:
            agent = self._agent(edge)
            if up:
                agent.group = group
            elif agent.group == group:
                agent.group = None
            self._changed()

    def on_physics_token(self, up: bool) -> None:
        with self._lock:
            self.physics = bool(up)
            self._heard = True
            self._changed()

    def on_supervisor_token(self, up: bool) -> None:
        with self._lock:
            self.supervisor = bool(up)
            self._heard = True
            self._changed()

    def on_bus_quiet(self, seconds: float) -> None:
        """Nothing of the run heard on the bus for ``seconds`` since the watch joined (the
        adapter's clock): no one serves this run id on this router, for now."""
        with self._lock:
            self._quiet_s = float(seconds)
            self._changed()

    @property
    def heard(self) -> bool:
        with self._lock:
            return self._heard

    def on_reply(self, message: p.Message) -> None:
        """One decoded reply (``configured``, ``free_ack``, ``actuated``, ``refused``); other
        kinds on a reply key are counted as dropped."""
        with self._lock:
            edge = getattr(message, "edge", None)
            if not isinstance(message, (p.Configured, p.FreeAck, p.Actuated, p.Refused, p.Sampled)) or edge is None:
                self._drop(f"a {message.KIND} message on a reply key")
                return
            agent = self._agent(edge)
            self._heard = True
            agent.replies += 1
            agent.last_kind, agent.last_step = message.KIND, message.step
            agent.last_round = _round(message)
            if self._bus_round is None or agent.last_round > self._bus_round:
                self._bus_round = agent.last_round
            agent.last_task = getattr(message, "task", None)
            if isinstance(message, p.Refused):
                agent.refusals += 1
                agent.refusal = {"about": message.about, "reason": message.reason,
                                 "text": message.text[:MAX_TEXT], "step": message.step}
            else:
                agent.refusal = None
            if isinstance(message, p.Configured):
                self._set_L(agent, message.L, message.step)
                if message.step == 0 or agent.start_from in (None, "scene"):
                    agent.L_start, agent.start_from = message.L, "configure"
            if isinstance(message, p.Sampled):   # the temporal rule: the L reached at a tick
                agent.L = message.L
                self.sawtooth.on_sampled(message.edge, message.tick, message.L)
            if isinstance(message, p.Actuated):
                self._set_L(agent, message.L, message.step)
                agent.dL_requested, agent.dL_done, agent.saturated = (
                    message.dL_requested, message.dL_done, message.saturated)
                self._count_actuated(message)
            if message.step > 0 and (self.bus_step is None or message.step > self.bus_step):
                self.bus_step = message.step
            if message.step == self.bus_step and getattr(message, "task", None) is not None:
                self.bus_task = message.task
            if self.bus_step is None and message.step == 0:
                self.bus_step = 0
            self._changed()

    def _count_actuated(self, message: p.Actuated) -> None:
        """The bus's row of a step: each edge once (a re-sent request is answered again)."""
        step = message.step
        edges = self._bus_edges.get(step)
        if edges is None:
            if step in self._bus_steps:
                return  # a late duplicate for a step already closed
            edges = self._bus_edges[step] = {}
            self._bus_steps[step] = {"step": step, "task": message.task}
            for old in [k for k in self._bus_edges if k < step - 2]:
                del self._bus_edges[old]  # close old steps: memory stays bounded
        edges[message.edge] = (abs(message.dL_done), message.saturated)
        row = self._bus_steps[step]
        row["edges"] = len(edges)
        row["mean_abs_dL"] = sum(d for d, _ in edges.values()) / len(edges)
        row["saturated"] = sum(1 for _, sat in edges.values() if sat)

    def on_sample(self, message: p.Sample) -> None:
        """An edge's ``sample`` (the temporal rule), as the physics server put it."""
        with self._lock:
            self._heard = True
            self.sawtooth.on_sample(message.edge, message.tick, message.s)
            self._changed()

    def on_configure(self, message: p.Configure) -> None:
        """An edge's ``configure``: a temporal run's parameters (the sawtooth's memory needs them)."""
        if message.rule != "temporal":
            return
        try:
            params = temporal_params(message)
        except ValueError as exc:
            self.on_dropped(f"configure of edge {message.edge}", exc)
            return
        with self._lock:
            self.sawtooth.on_params(params)
            self._changed()

    def on_samples_line(self, line: Mapping[str, Any]) -> None:
        """One line of the record's samples.jsonl (its header, or a tick's row)."""
        with self._lock:
            try:
                if isinstance(line, Mapping) and line.get("kind") == "header":
                    self.sawtooth.on_header(line)
                elif isinstance(line, Mapping):
                    self.sawtooth.on_row(line)
                else:
                    raise ValueError("samples.jsonl: a line that is not an object")
            except ValueError as exc:
                self._drop(f"samples.jsonl: {exc}")
            self._changed()

    def on_halt(self, message: p.Halt) -> None:
        with self._lock:
            self.halt = {"reason": message.reason[:MAX_TEXT], "step": message.step, "from": "bus"}
            self._changed()

    def on_dropped(self, where: str, error: BaseException | str) -> None:
        """A payload the decoder refused (or a record line that is not JSON)."""
        with self._lock:
            self._drop(f"{where}: {type(error).__name__ if isinstance(error, BaseException) else ''} {error}")

    def _drop(self, text: str) -> None:
        self.dropped += 1
        self._dropped_last = (self._dropped_last + [text[:MAX_TEXT]])[-DROPPED_KEPT:]
        self._changed()

    @staticmethod
    def _set_L(agent: _Agent, L: float, step: int) -> None:
        if step >= agent.L_step:
            agent.L, agent.L_step = L, step

    # ------------------------------------------------------------------ the run record
    def on_record_reset(self) -> None:
        """steps.jsonl was truncated or replaced (a new run in the same directory)."""
        with self._lock:
            self._rows, self._row_L = [], []
            self.summary = None
            self.record_epoch += 1
            for agent in self._agents.values():
                if agent.start_from == "record":
                    start = self.scene["L_initial"].get(agent.edge) if self.scene is not None else None
                    agent.L_start, agent.start_from = start, ("scene" if start is not None else None)
            self._changed()

    def on_record_step(self, row: Mapping[str, Any]) -> None:
        """One line of steps.jsonl (a dict)."""
        if not isinstance(row, Mapping):
            self.on_dropped("steps.jsonl", f"a line that is not an object ({type(row).__name__})")
            return
        with self._lock:
            errors = row.get("errors")
            done = _numbers(row.get("dL_done"))
            moved = [abs(d) for d in done or () if d is not None]
            clean = {
                "n": len(self._rows) + 1,
                "step": _int(row.get("step")),
                "task": _text(row.get("task")),
                "error": _number(row.get("error")),
                "cost": _number(row.get("contrast")),
                "errors": {_text(k): _number(v) for k, v in list(errors.items())[:64]}
                if isinstance(errors, Mapping) else {},
                "halted": _text(row.get("halted")),
                "mean_abs_dL": sum(moved) / len(moved) if moved else None,  # as the bus's row has it
            }
            self._rows.append(clean)
            step = clean["step"] if clean["step"] is not None else clean["n"]
            L = _numbers(row.get("L"))
            self._row_L.append((step, L, done))
            self._apply_row_L(len(self._rows) - 1, step, L, done)
            self._changed()

    def _apply_row_L(self, index: int, step: int, L: Optional[list], done: Optional[list]) -> None:
        ids = self._tunable_ids
        if L is None or ids is None or len(L) != len(ids):
            return
        for i, edge in enumerate(ids):
            if L[i] is None:
                continue
            agent = self._agent(edge)
            self._set_L(agent, L[i], step)
            if index == 0 and agent.start_from in (None, "scene") and done is not None \
                    and len(done) == len(ids) and done[i] is not None:
                agent.L_start, agent.start_from = L[i] - done[i], "record"

    def on_record_summary(self, summary: Mapping[str, Any]) -> None:
        if not isinstance(summary, Mapping):
            self.on_dropped("summary.json", "not an object")
            return
        with self._lock:
            keep = {}
            for name in ("scene", "halted", "halt_message", "steps", "seed", "transport", "run"):
                value = summary.get(name)
                keep[name] = value if isinstance(value, (int, float)) and not isinstance(value, bool) \
                    and _number(value) is not None else _text(value, MAX_TEXT)
            for name in ("error_final", "error_initial"):
                value = summary.get(name)
                keep[name] = {_text(k): _number(v) for k, v in list(value.items())[:64]} \
                    if isinstance(value, Mapping) else None
            keep["cost_initial"] = _number(summary.get("cost_initial"))
            keep["cost_final"] = _number(summary.get("cost_final"))
            self.summary = keep
            tunable = summary.get("tunable")
            if self._tunable_ids is None and isinstance(tunable, list) and all(
                    isinstance(t, int) and not isinstance(t, bool) for t in tunable):
                self._set_tunable([str(t) for t in tunable])
                self.sawtooth.on_tunable([str(t) for t in tunable])
            self._changed()

    # ------------------------------------------------------------------ the view
    def view(self, steps_from: int = 0, bus_from: int = 0) -> dict:
        """The page's JSON: everything but the step lists whole; those from the given
        positions (the page asks only for what it has not got; ``record_epoch`` changes
        when the record starts over)."""
        with self._lock:
            edges = sorted(set(self._expected) | set(self._agents), key=edge_order)
            agents = []
            for edge in edges:
                a = self._agent(edge)
                dL = a.L - a.L_start if a.L is not None and a.L_start is not None else None
                agents.append({
                    "edge": edge, "status": self._status(a), "live": a.live, "group": a.group,
                    "expected": edge in self._expected, "last_kind": a.last_kind, "last_step": a.last_step,
                    "last_task": a.last_task, "replies": a.replies, "refusals": a.refusals,
                    "refusal": a.refusal, "L": a.L, "L_start": a.L_start, "start_from": a.start_from,
                    "dL_total": dL, "dL_requested": a.dL_requested, "dL_done": a.dL_done,
                    "saturated": a.saturated,
                })
            counts = {s: sum(1 for a in agents if a["status"] == s) for s in STATUSES}
            bus_steps = [self._bus_steps[k] for k in sorted(self._bus_steps)]
            tasks = sorted({r["task"] for r in self._rows if r["task"] is not None})
            finished = self._finished()
            return {
                "version": self.version,
                "run": self.run,
                "sources": self.sources,
                "scene": self.scene,
                "physics": _presence(self.physics),
                "supervisor": _presence(self.supervisor),
                "agents": agents,
                "counts": counts,
                "bus_step": self.bus_step,
                "bus_task": self.bus_task,
                "bus_phase": PHASE_NAMES[self._bus_round[1]] if self._bus_round is not None else None,
                "bus_steps_total": len(bus_steps),
                "bus_steps_from": max(0, int(bus_from)),
                "bus_steps": [dict(r) for r in bus_steps[max(0, int(bus_from)):]],
                "record_epoch": self.record_epoch,
                "steps_total": len(self._rows),
                "steps_from": max(0, int(steps_from)),
                "steps": [dict(r) for r in self._rows[max(0, int(steps_from)):]],
                "tasks": tasks,
                "halt": self.halt,
                "sawtooth": self.sawtooth.view(listening="bus" in self.sources and not finished),
                "summary": self.summary,
                "finished": finished,
                "unserved": self._quiet_s if self._quiet_s is not None and not self._heard and not finished else None,
                "dropped": {"count": self.dropped, "last": list(self._dropped_last)},
            }


def _presence(flag: Optional[bool]) -> str:
    return "unknown" if flag is None else ("up" if flag else "missing")
