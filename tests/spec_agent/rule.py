"""The agent of PROTOCOL.md section 6 (and section 16's stiffness): message map in, reply out, no I/O."""
from __future__ import annotations

from typing import Optional

from .codec import VERSION
from .turnbuckle import Turnbuckle

Reply = tuple  # (kind, step, fields)
FORMAT = "clnet.edge_agent/2"


def _same(a: dict, b: dict) -> bool:
    """Rule 1's equality: every field but `v`, by value."""
    return {k: v for k, v in a.items() if k != "v"} == {k: v for k, v in b.items() if k != "v"}


class Agent:
    def __init__(self, run: str, edge: str) -> None:
        self.run, self.edge = run, edge
        self.completed = 0
        self.config: Optional[dict] = None
        self.memory: Optional[dict] = None
        self.turnbuckle: Optional[Turnbuckle] = None
        self.stiffness: Optional[Turnbuckle] = None
        self.replies: dict[str, list] = {}
        self.move: Optional[dict] = None  # section 8's journal of the last move

    # -- what it holds ------------------------------------------------------------------
    @property
    def L(self) -> Optional[float]:
        return None if self.turnbuckle is None else self.turnbuckle.position

    @property
    def k(self) -> Optional[float]:
        return None if self.stiffness is None else self.stiffness.position

    def state(self) -> Reply:
        mem = self.memory or {}
        return ("state", self.completed, {
            "edge": self.edge, "configured": self.config is not None, "L": self.L,
            "pending_step": mem.get("step"), "pending_task": mem.get("task"), "k": self.k})

    # -- section 6 ----------------------------------------------------------------------
    def handle(self, msg: dict) -> tuple[Reply, bool]:
        """The one reply to `msg` and whether the agent changed."""
        kind = msg["kind"]
        cached = self.replies.get(kind)
        if cached is not None and _same(cached[0], msg):
            return tuple(cached[1]), False
        if msg["edge"] != self.edge:
            return self._refuse(msg, "wrong_edge", f"edge {msg['edge']} is not {self.edge}"), False
        if self.config is None and kind != "configure":
            return self._refuse(msg, "not_configured", f"edge {self.edge} is not configured"), False
        reply = getattr(self, "_" + kind)(msg)
        if reply[0] == "refused":
            return reply, False
        self.replies[kind] = [msg, list(reply)]
        return reply, True

    def _refuse(self, msg: dict, reason: str, text: str) -> Reply:
        return ("refused", msg["step"], {"edge": self.edge, "about": msg["kind"],
                                         "reason": reason, "text": text, "re": msg["id"]})

    def _configure(self, msg: dict) -> Reply:
        step = msg["step"]
        if self.config is not None:
            if self.memory is not None:
                return self._refuse(msg, "busy", f"edge {self.edge} holds a free length")
            if step < self.completed or step == self.config["step"]:
                return self._refuse(msg, "stale_step", f"configure at step {step} differs "
                                    f"from the configuration of step {self.config['step']} in force")
        bad = _bad_configure(msg)
        if bad:
            return self._refuse(msg, "bad_value", f"edge {self.edge}: {bad}")
        self.config, self.memory, self.completed = msg, None, step
        self.turnbuckle = Turnbuckle("simulated_turnbuckle", msg["L"], msg["L_min"],
                                     msg["L_max"], msg["quantum"])
        self.stiffness = None
        if msg.get("dof", "L") != "L":
            self.stiffness = Turnbuckle("simulated_stiffness", msg["k"], msg["k_min"],
                                        msg["k_max"], msg["k_quantum"])
        return ("configured", step, {"edge": self.edge, "L": self.L, "re": msg["id"], "k": self.k})

    def _free(self, msg: dict) -> Reply:
        step = msg["step"]
        if msg["s"] < 0:
            return self._refuse(msg, "bad_value", f"free length s = {msg['s']} < 0")
        if step <= self.completed or (self.memory is not None and self.memory["step"] > step):
            return self._refuse(msg, "stale_step", f"free at step {step}, completed "
                                f"{self.completed}")
        self.memory = msg
        return ("free_ack", step, {"task": msg["task"], "edge": self.edge, "s": msg["s"],
                                   "re": msg["id"]})

    def _clamped(self, msg: dict) -> Reply:
        step, s_C = msg["step"], msg["s"]
        if s_C < 0:
            return self._refuse(msg, "bad_value", f"clamped length s = {s_C} < 0")
        if step <= self.completed:
            return self._refuse(msg, "stale_step", f"clamped at step {step}, completed "
                                f"{self.completed}")
        mem = self.memory
        if mem is None or mem["step"] != step or mem["task"] != msg["task"]:
            return self._refuse(msg, "no_free_length", f"no free length of step {step} "
                                f"task {msg['task']}")
        cfg, L, s_F = self.config, self.L, mem["s"]
        fields = {"task": msg["task"], "edge": self.edge}
        if cfg.get("dof", "L") == "k":
            fields.update(L=L, dL_requested=0.0, dL_done=0.0, saturated=False)
        else:
            requested = cfg["alpha"] * (s_C - s_F)
            wanted = L + requested
            target = min(max(wanted, cfg["L_min"]), cfg["L_max"])
            reached = self.turnbuckle.move_to(target)
            fields.update(L=reached, dL_requested=requested, dL_done=reached - L,
                          saturated=target != wanted)
            self.move = _journal(msg, "L", L, target, reached, requested, target != wanted)
        fields["re"] = msg["id"]
        if self.stiffness is not None:
            fields.update(self._move_k(cfg, L, s_F, s_C, msg))
        self.completed, self.memory = step, None
        return ("actuated", step, fields)

    def _move_k(self, cfg: dict, L: float, s_F: float, s_C: float, msg: dict) -> dict:
        """Section 16's stiffness rule, its float operations in the text's order."""
        rest = cfg["l"] + L
        d_F, d_C = s_F - rest, s_C - rest
        if cfg.get("slack", False):
            d_F, d_C = max(d_F, 0.0), max(d_C, 0.0)
        k = self.k
        requested = -(cfg["alpha_k"] / 2) * (d_C * d_C - d_F * d_F)
        target = min(max(k + requested, cfg["k_min"]), cfg["k_max"])
        reached = self.stiffness.move_to(target)
        L_move = self.move if cfg["dof"] == "both" else None
        self.move = _journal(msg, "k", k, target, reached, requested, target != k + requested)
        if L_move is not None:
            self.move["L_move"] = {key: L_move[key] for key in ("from", "requested", "saturated")}
        return {"k": reached, "dk_requested": requested, "dk_done": reached - k,
                "k_saturated": target != k + requested}

    # -- section 8 ----------------------------------------------------------------------
    def snapshot(self) -> dict:
        snap = {"format": FORMAT, "run": self.run, "edge": self.edge,
                "completed": self.completed, "config": self.config, "memory": self.memory,
                "L": self.L, "actuator": self.turnbuckle and self.turnbuckle.snapshot(),
                "replies": {k: [m, self._wire_map(r)] for k, (m, r) in self.replies.items()}}
        if self.move is not None:
            snap["move"] = self.move
        if self.stiffness is not None:
            snap.update(k=self.k, stiffness=self.stiffness.snapshot())
        return snap

    @classmethod
    def restore(cls, snap: dict, run: str, edge: str) -> "Agent":
        if snap.get("format") != FORMAT or snap.get("run") != run or snap.get("edge") != edge:
            raise ValueError(f"state file of {snap.get('run')!r}/{snap.get('edge')!r} "
                             f"({snap.get('format')!r}), not of run {run!r} edge {edge!r}")
        agent = cls(run, edge)
        agent.completed, agent.config, agent.memory = snap["completed"], snap["config"], snap["memory"]
        if snap.get("actuator"):
            agent.turnbuckle = Turnbuckle.restore(snap["actuator"])
        if snap.get("stiffness"):
            agent.stiffness = Turnbuckle.restore(snap["stiffness"])
        agent.replies = {k: [m, list(_from_wire_map(r))] for k, (m, r) in snap["replies"].items()}
        agent.move = snap.get("move")
        return agent

    def _wire_map(self, reply: list) -> dict:
        """A reply as section 8 keeps it: its wire map (header first, absent fields left out)."""
        kind, step, fields = reply
        body = {"v": VERSION, "kind": kind, "run": self.run, "step": step}
        body.update((k, v) for k, v in fields.items() if v is not None)
        return body


def _journal(msg: dict, dof: str, start: float, target: float, reached: float, requested: float,
             saturated: bool) -> dict:
    """A completed move's journal entry (a simulated device moves at once: no intent outlives it)."""
    return {"step": msg["step"], "task": msg["task"], "state": "done", "dof": dof, dof: reached,
            "error": None, "requested": requested, "saturated": saturated,
            "message": {**msg, "v": VERSION}, "from": start, "to": target}


def _from_wire_map(body: dict) -> Reply:
    fields = {k: v for k, v in body.items() if k not in ("v", "kind", "run", "step")}
    return body["kind"], body["step"], fields


def _bad_configure(msg: dict) -> str:
    """Rule 3's and section 16's value checks: '' if the values are in range."""
    if msg.get("rule", "contrastive") != "contrastive":
        return "this agent implements the contrastive rule only"
    if not (0 <= msg["L_min"] < msg["L_max"] and msg["L_min"] <= msg["L"] <= msg["L_max"]):
        return f"need 0 <= L_min < L_max and L_min <= L <= L_max, got {msg['L_min']}, {msg['L']}, {msg['L_max']}"
    if msg["quantum"] < 0 or msg["alpha"] < 0:
        return f"need quantum >= 0 and alpha >= 0, got {msg['quantum']}, {msg['alpha']}"
    if msg.get("dof", "L") != "L":
        if not (0 < msg["k_min"] < msg["k_max"] and msg["k_min"] <= msg["k"] <= msg["k_max"]):
            return f"need 0 < k_min < k_max and k_min <= k <= k_max"
        if msg["k_quantum"] < 0 or msg["alpha_k"] < 0:
            return "need k_quantum >= 0 and alpha_k >= 0"
    return ""
