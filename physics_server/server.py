"""The Zenoh adapter of the physics side: owns the network, relaxes on the supervisor's request.

- ``clnet/<run>/physics/relax`` (queryable): ``RelaxRequest`` -> ``RelaxDone``. A relax of
  the learning loop (options ``deliver``) also publishes each tunable edge's length to that
  edge's key (``free`` / ``clamped``); a repeat of the last delivered request is answered
  with the same ``RelaxDone`` and re-delivers the identical per-edge messages (idempotent).
- ``clnet/<run>/physics/call`` (queryable): setup, calibrate, set_ftol, set_L, alignment,
  info (``physics_server.wire``).
- ``clnet/<run>/physics/roster`` (queryable): the run's edge ids, for ``--all-of-run`` agents.
- It subscribes to every tunable edge's ``reply`` key and takes the L the agents report
  (``configured`` / ``actuated``); ``set_L`` applies those values (the supervisor's map is
  the cross-check and the fallback).
- On (re)start it reads the agents' ``state`` so a restarted server resumes with their L.

Queries are queued by the Zenoh callback and handled one at a time by the serving thread.
"""
from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time
from collections import OrderedDict
from typing import Any, Optional

import numpy as np
import zenoh

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError
from physics_server import wire
from physics_server.errors import PhysicsError
from physics_server.measure import Physics, State

log = logging.getLogger("clnet.physics")

KEEP_STATES = 32
REPORT_WAIT_S = 1.0  # how long set_L waits for the agents' own reports before asking their state
STATE_FIFO = 16384


class _KeyPut:
    """A put on a key without a declared publisher (group keys come and go)."""

    def __init__(self, session: zenoh.Session, key: str):
        self.session, self.key = session, key

    def put(self, data: bytes) -> None:
        self.session.put(self.key, data, congestion_control=zenoh.CongestionControl.BLOCK)


def group_reply_pattern(run: str) -> str:
    return f"{p.run_prefix(run)}/group/*/reply"


def fingerprint(scene) -> str:
    """Identifies a scene's geometry (positions, edges, tunable set), not its L."""
    net = scene.network
    h = hashlib.sha256()
    for arr in (np.ascontiguousarray(net.positions, dtype=float), np.ascontiguousarray(net.edges, dtype=np.int64),
                np.asarray(scene.tunable, dtype=np.int64)):
        h.update(arr.tobytes())
    return h.hexdigest()[:16]


class GroupMembers:
    """Which process group serves which edge (liveliness ``clnet/<run>/members/<group>/<edge>``)."""

    def __init__(self, session: zenoh.Session, run: str):
        self.run = run
        self._lock = threading.Lock()
        self._group_of: dict[str, str] = {}
        self._sub = session.liveliness().declare_subscriber(
            p.group_members_pattern(run), zenoh.handlers.Callback(self._on_token, indirect=False), history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            _, group, edge = p.parse_group_member_token(str(sample.key_expr))
        except ProtocolError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._group_of[edge] = group
            elif self._group_of.get(edge) == group:
                del self._group_of[edge]

    def split(self, edges: list[str]) -> tuple[dict[str, list[str]], list[str]]:
        """(group -> its edges, for groups of two or more) and the edges to address alone."""
        with self._lock:
            groups: dict[str, list[str]] = {}
            for edge in edges:
                groups.setdefault(self._group_of.get(edge, ""), []).append(edge)
        alone = groups.pop("", [])
        for group in [g for g, members in groups.items() if len(members) < 2]:
            alone += groups.pop(group)
        return groups, alone

    def close(self) -> None:
        self._sub.undeclare()


def decode_replies(payload: bytes, run: str) -> list[p.Message]:
    """Replies from a per-edge ``reply`` payload or a group's reply batch (items unpacked)."""
    msg = p.decode(payload, run=run, max_bytes=p.MAX_BULK_BYTES)
    return list(msg.items) if isinstance(msg, p.Batch) else [msg]


class PhysicsServer:
    """One run's physics on one Zenoh session."""

    def __init__(self, session: zenoh.Session, run: str, scene):
        self.session = session
        self.run = p.check_id(run, "run")
        self.scene = scene
        self.tunable = [int(e) for e in scene.tunable]
        self.ids = [str(e) for e in self.tunable]
        self.physics: Optional[Physics] = None
        self.tasks: dict[str, Any] = {}
        self._states: "OrderedDict[int, State]" = OrderedDict()
        self._next_id = 1
        self._last: Optional[tuple[bytes, bytes, list[tuple[zenoh.Publisher, bytes]]]] = None
        self._reported: dict[str, tuple[int, float]] = {}
        self._cond = threading.Condition()
        self._queue: "queue.SimpleQueue[Optional[zenoh.Query]]" = queue.SimpleQueue()
        self._keep: list = []
        block = zenoh.CongestionControl.BLOCK
        self._pub = {(i, ch): session.declare_publisher(p.edge_key(self.run, i, ch), congestion_control=block)
                     for i in self.ids for ch in ("free", "clamped")}
        self.groups = GroupMembers(session, self.run)

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        for key in [p.reply_key(self.run, i) for i in self.ids] + [group_reply_pattern(self.run)]:
            self._keep.append(self.session.declare_subscriber(
                key, zenoh.handlers.Callback(self._on_reply, indirect=False)))
        self._keep.append(self.session.declare_queryable(
            f"{p.run_prefix(self.run)}/physics/*", zenoh.handlers.Callback(self._on_query, indirect=False)))
        self._recover_from_agents()
        self._keep.append(self.session.liveliness().declare_token(p.physics_token(self.run)))

    def serve(self, stop: threading.Event) -> None:
        """Handle queued queries until ``stop`` is set or a Halt arrives."""
        halt = self.session.declare_subscriber(
            p.control_key(self.run), zenoh.handlers.Callback(lambda s: self._on_control(s, stop), indirect=False))
        self._keep.append(halt)
        threading.Thread(target=lambda: (stop.wait(), self._queue.put(None)), daemon=True).start()
        while True:
            query = self._queue.get()
            if query is None:
                return
            self._handle(query)

    def close(self) -> None:
        for item in reversed(self._keep):
            item.undeclare()
        self._keep.clear()
        self.groups.close()

    # --- callbacks (zenoh threads: quick) -----------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        if str(query.key_expr).endswith("/physics/roster"):
            query.reply(query.key_expr, wire.encode_roster(self.run, self.ids))
            query.drop()
            return
        self._queue.put(query)

    def _on_reply(self, sample: zenoh.Sample) -> None:
        try:
            replies = decode_replies(sample.payload.to_bytes(), self.run)
        except ProtocolError as exc:
            log.warning("dropped reply payload on %s: %s", sample.key_expr, exc)
            return
        reports = [(m.edge, m.step, m.L) for m in replies if isinstance(m, (p.Actuated, p.Configured))]
        if reports:
            with self._cond:
                for edge, step, L in reports:
                    self._reported[edge] = (step, L)
                self._cond.notify_all()

    def _on_control(self, sample: zenoh.Sample, stop: threading.Event) -> None:
        try:
            msg = p.decode(sample.payload.to_bytes(), run=self.run)
        except ProtocolError as exc:
            log.warning("dropped control payload: %s", exc)
            return
        if isinstance(msg, p.Halt):
            log.info("run %s halted at step %d: %s", self.run, msg.step, msg.reason)
            stop.set()

    # --- the serving thread ------------------------------------------------------------------
    def _handle(self, query: zenoh.Query) -> None:
        started = time.perf_counter()
        channel = str(query.key_expr).rsplit("/", 1)[-1]
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            if channel == "relax":
                answer = self._relax(payload)
            elif channel == "call":
                answer = self._call(payload)
            else:
                log.warning("dropped query on %s", query.key_expr)
                return
        except (ProtocolError, wire.WireError) as exc:
            log.warning("dropped %s query: %s: %s", channel, type(exc).__name__, exc)
            return
        query.reply(query.key_expr, answer)
        query.drop()  # finalise now: the querier's get ends without waiting for its timeout
        log.debug("%s answered in %.2f ms", channel, 1e3 * (time.perf_counter() - started))

    # --- relax ---------------------------------------------------------------------------------
    def _relax(self, payload: bytes) -> bytes:
        req = p.decode(payload, run=self.run)
        if not isinstance(req, p.RelaxRequest):
            raise ProtocolError(f"relax key takes relax_request, got {req.KIND}")
        if self._last is not None and self._last[0] == payload:
            for pub, data in self._last[2]:  # a repeat: the same lengths again, the same answer
                pub.put(data)
            return self._last[1]
        if self.physics is None:
            return self._done(req, False, "physics not set up (server restarted?): send setup")
        opts = req.options
        if "L" in opts:  # the L of the last update, carried by the next request (no round trip of its own)
            try:
                self._take_L(opts["L"], int(opts.get("L_step", -1)))
            except (PhysicsError, ValueError) as exc:
                return self._done(req, False, f"{type(exc).__name__}: {exc}")
        task = self.tasks.get(req.task)
        if task is None:
            return self._done(req, False, f"unknown task {req.task!r} (set up: {', '.join(self.tasks)})")
        ftol = None if opts.get("default_ftol", False) else req.ftol
        try:
            if req.phase == "free":
                state = self.physics.relax_free(task, ftol=ftol, measure=bool(opts.get("measure", True)),
                                                remember=bool(opts.get("remember", True)))
            else:
                free = self._states.get(int(opts.get("free", -1)))
                if free is None:
                    return self._done(req, False, f"unknown free state {opts.get('free')!r}")
                state = self.physics.relax_clamped(task, free, req.eta, ftol=ftol,
                                                   measure=bool(opts.get("measure", True)))
        except (PhysicsError, ValueError) as exc:
            return self._done(req, False, f"{type(exc).__name__}: {exc}")
        sid = self._remember(state)
        data = {"state": sid, "s": wire.pack(state.s_measured[self.tunable]),
                "res_m": wire.pack(self.physics.output_residual(task, state, True)),
                "res_t": wire.pack(self.physics.output_residual(task, state, False)),
                "slack": wire.pack(state.slack)}
        r = state.result
        answer = p.RelaxDone(run=self.run, step=req.step, task=req.task, phase=req.phase, success=True,
                             fmax=float(r.fmax), energy=float(state.energy), nit=int(r.nit),
                             message=str(r.message)[: p.MAX_TEXT_CHARS], data=data).to_wire()
        if opts.get("deliver", False):
            sent = self._deliver(req, state)
            self._last = (payload, answer, sent)
        return answer

    def _deliver(self, req: p.RelaxRequest, state: State) -> list[tuple[Any, bytes]]:
        """Each edge's length: one batch per process group serving many edges, else alone."""
        cls = p.FreeLength if req.phase == "free" else p.ClampedLength
        msgs = {i: cls(run=self.run, step=req.step, task=req.task, edge=i, s=float(state.s_measured[e]))
                for e, i in zip(self.tunable, self.ids)}
        groups, alone = self.groups.split(self.ids)
        sent: list[tuple[Any, bytes]] = []
        for group, members in groups.items():
            batch = p.Batch(run=self.run, step=req.step, items=tuple(msgs[i] for i in members))
            sent.append((_KeyPut(self.session, p.group_key(self.run, group)), batch.to_wire()))
        sent += [(self._pub[(i, req.phase)], msgs[i].to_wire()) for i in alone]
        for target, data in sent:
            target.put(data)
        return sent

    def _remember(self, state: State) -> int:
        sid = self._next_id
        self._next_id += 1
        self._states[sid] = state
        while len(self._states) > KEEP_STATES:
            self._states.popitem(last=False)
        return sid

    def _done(self, req: p.RelaxRequest, success: bool, message: str) -> bytes:
        if not success:
            log.warning("relax %s of step %d: %s", req.phase, req.step, message)
        return p.RelaxDone(run=self.run, step=req.step, task=req.task, phase=req.phase, success=success,
                           fmax=0.0, energy=0.0, nit=0, message=message[: p.MAX_TEXT_CHARS], data={}).to_wire()

    # --- calls ---------------------------------------------------------------------------------
    def _call(self, payload: bytes) -> bytes:
        call = wire.decode_call(payload, self.run)
        op, args, step = call["op"], call["args"], call["step"]
        try:
            if op != "info" and op != "setup" and self.physics is None:
                raise wire.WireError("physics not set up (server restarted?): send setup")
            if "L_update" in args and op != "setup":
                self._take_L(args["L_update"], int(args.get("L_step", -1)))
            result = getattr(self, f"_op_{op}")(args, step)
        except (PhysicsError, ValueError, KeyError, TypeError) as exc:  # WireError is a ValueError
            return wire.encode_answer(self.run, step, op, False, f"{type(exc).__name__}: {exc}")
        return wire.encode_answer(self.run, step, op, True, result=result)

    def _op_info(self, args: dict, step: int) -> dict:
        return {"scene": self.scene.name, "edges": int(self.scene.network.n_edges), "tunable": self.tunable,
                "fingerprint": fingerprint(self.scene), "ready": self.physics is not None}

    def _op_setup(self, args: dict, step: int) -> dict:
        if args.get("fingerprint") != fingerprint(self.scene):
            raise wire.WireError(f"setup is for another scene (fingerprint {args.get('fingerprint')!r}; this "
                                 f"server runs {self.scene.name!r}, {fingerprint(self.scene)}): same --scene, "
                                 "--size, --seed on both sides")
        L = wire.unpack(args["L"], "setup.L")
        L = self._agents_L(L, int(step))
        ftol = args.get("ftol")
        seed = args.get("seed")
        self.physics = Physics(self.scene, solver=str(args.get("solver", "auto")),
                               ftol=None if ftol is None else wire.finite(ftol, "setup.ftol"),
                               noise=wire.finite(args.get("noise", 0.0), "setup.noise"),
                               seed=None if seed is None else int(seed), L=L)
        self.tasks = {}
        for set_name in args.get("task_sets", [None]):
            for task in self.scene.tasks(set_name):
                self.tasks.setdefault(task.name, task)
        self._states.clear()
        self._last = None
        net = self.physics.net
        log.info("set up: %s, %d tunable edges, step %d", self.scene.name, len(self.tunable), step)
        return {"L": wire.pack(net.L), "L_min": wire.pack(net.L_min), "L_max": wire.pack(net.L_max),
                "ftol": float(self.physics.ftol)}

    def _op_calibrate(self, args: dict, step: int) -> dict:
        acc = self.physics.calibrate(self.tasks[args["task"]], wire.finite(args["eta"], "eta"),
                                     rel=wire.finite(args["rel"], "rel"))
        return {"accuracy": {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                             for k, v in acc.as_dict().items()}, "ftol": float(self.physics.ftol)}

    def _op_set_ftol(self, args: dict, step: int) -> dict:
        self.physics.ftol = wire.finite(args["ftol"], "ftol")
        return {"ftol": self.physics.ftol}

    def _op_alignment(self, args: dict, step: int) -> dict:
        state = self._states.get(int(args["state"]))
        if state is None:
            raise wire.WireError(f"unknown state {args['state']!r}")
        value = self.physics.alignment(self.tasks[args["task"]], state, wire.unpack(args["update"], "update"))
        return {"alignment": float(value)}

    def _op_set_L(self, args: dict, step: int) -> dict:
        if set(args.get("edges", self.ids)) != set(self.ids):
            raise wire.WireError("set_L must cover every tunable edge")
        self._take_L(args["L"], step)
        return {"L": wire.pack(self.physics.tunable_L)}

    def _take_L(self, packed: bytes, step: int) -> None:
        """Take the L the agents reported for ``step``; the supervisor's values cross-check."""
        given = dict(zip(self.ids, wire.unpack(packed, "L").tolist()))
        if len(given) != len(self.ids):
            raise wire.WireError(f"L of {len(given)} edges, expected {len(self.ids)}")
        def complete() -> bool:
            return all(self._reported.get(i, (-1, 0))[0] == step for i in self.ids)

        with self._cond:
            done = self._cond.wait_for(complete, timeout=REPORT_WAIT_S)
        if not done:  # e.g. this server restarted after the agents had reported: ask them
            self._recover_from_agents()
        with self._cond:
            reported = dict(self._reported)
        values = {}
        for e, i in zip(self.tunable, self.ids):
            got = reported.get(i)
            if got is None or got[0] != step:
                log.warning("edge %s: no report of step %d from its agent; using the supervisor's L", i, step)
                values[e] = given[i]
            else:
                if got[1] != given[i]:
                    log.warning("edge %s: agent reports L = %r, supervisor %r; taking the agent's", i, got[1],
                                given[i])
                values[e] = got[1]
        self.physics.set_tunable_L(values)

    # --- restart -------------------------------------------------------------------------------
    def _recover_from_agents(self) -> None:
        """Read every agent's ``state`` (a restarted server resumes with the agents' L)."""
        found = {}
        for reply in self.session.get(p.edge_pattern(self.run, "state"), zenoh.handlers.FifoChannel(STATE_FIFO),
                                      timeout=2.0):
            if reply.ok is None:
                continue
            try:
                msg = p.decode(reply.ok.payload.to_bytes(), run=self.run)
            except ProtocolError as exc:
                log.warning("dropped agent state: %s", exc)
                continue
            if isinstance(msg, p.AgentState) and msg.configured and msg.L is not None and msg.edge in self.ids:
                found[msg.edge] = (msg.step, msg.L)
        with self._cond:
            for edge, (step, L) in found.items():
                if edge not in self._reported or step > self._reported[edge][0]:
                    self._reported[edge] = (step, L)
        if found:
            log.info("read the state of %d agent(s)", len(found))

    def _agents_L(self, L: np.ndarray, step: int) -> np.ndarray:
        """The setup's L with the agents' own L where they have completed exactly ``step``."""
        L = np.array(L, dtype=float)
        with self._cond:
            reported = dict(self._reported)
        taken = 0
        for e, i in zip(self.tunable, self.ids):
            got = reported.get(i)
            if got is not None and got[0] == step:
                L[e] = got[1]
                taken += 1
        if taken:
            log.info("took L of %d edge(s) from the agents' state (step %d)", taken, step)
        return L


def main(conf: zenoh.Config, run: str, scene, stop: threading.Event) -> int:
    with zenoh.open(conf) as session:
        server = PhysicsServer(session, run, scene)
        server.start()
        log.info("physics server of run %s up: scene %s, %d tunable edges", run, scene.name, len(server.ids))
        server.serve(stop)
        server.close()
    return 0
