"""Training in one process: physics, one ``EdgeAgent`` per tunable edge, the phase machine.

This is the reference path. ``Trainer`` runs the learning loop against two ports:

- ``physics``: what ``physics_server.measure.Physics`` offers, and only this: ``tunable``,
  ``net`` (its ``L``, ``L_min``, ``L_max``), ``tunable_L``, ``set_tunable_L``, ``ftol``
  (read and set), ``calibrate``, ``relax_free``, ``relax_clamped``, ``output_residual``,
  ``output_error``, ``contrast``, ``slack_tunable``, ``alignment``; states are read for
  ``s_measured`` and ``result.fmax``/``result.nit`` (supervisor.runtime.bus.RemotePhysics is the
  same port on the physics server);
- ``transport``: ``exchange(messages) -> replies``, one reply per message (any order). It
  delivers protocol messages (``Configure``, ``FreeLength``, ``ClampedLength``) to the agent
  of each message's edge and returns the agents' replies. ``InProcTransport`` calls the
  agents directly; a bus transport carries the very same message objects over Zenoh.

Per step: the phase machine picks the task; physics relaxes the free state; each agent
gets its edge's measured free length and acknowledges (barrier by edge id); physics
relaxes the clamped state warm-started from the free one; each agent gets its clamped
length, applies dL = alpha (s_C - s_F) through its actuator and reports the L reached;
physics takes those L; the halting rules decide. Edge ids on the wire are ``str(index)``.
"""
from __future__ import annotations

import logging
import math
import secrets
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from edge_agent.actuators.simulation import SimulatedTurnbuckle
from edge_agent.core.stiffness import SimulatedStiffness
from edge_agent.core.agent import STOPPED_PREFIX, EdgeAgent
from edge_agent.errors import EdgeAgentError, RefusedError
from edge_agent.protocol import (Actuated, Configure, Configured, FreeAck, Message, Reason, Refused, expect,
                                 length_messages, request_id)
from physics_server.errors import PhysicsError

from supervisor.runtime.bank_port import BankTransport, use_bank
from supervisor.runtime.halting import HaltDecision, Halting, HaltingRules
from supervisor.runtime.interrupts import interrupts_deferred
from supervisor.runtime.journal import FailedStep, MovesRefused, StepFailed, failed_step, moves_refused
from supervisor.runtime.phases import PhaseError, PhaseMachine, TaskSchedule
from supervisor.runtime.ports import PhysicsPort, Transport
from supervisor.runtime.record import EDGE_COLUMNS
from supervisor.errors import TrainingError

log = logging.getLogger("clnet.agent")  # the agents' log, as over the bus


class InProcTransport:
    """Direct calls into ``EdgeAgent.handle``: the same message objects, no bytes. With a
    ``journal`` (supervisor.runtime.journal.InProcJournal) each agent's moves are journaled
    and its state saved whenever a message changed it, as an agent process does. ``partial``
    holds the replies of the exchange under way (what a Ctrl-C in the middle leaves)."""

    def __init__(self, agents: Mapping[str, EdgeAgent], journal: Any = None):
        self.agents = dict(agents)
        self.journal = journal
        self.partial: list[Message] = []
        if journal is not None:
            for agent in self.agents.values():
                agent.on_move = journal.on_move

    def exchange(self, messages: Sequence[Message],
                 resend: Optional[Callable[[list[str]], None]] = None) -> list[Message]:  # no silent edge in process
        """One reply per message; after an actuator's stop (the operator's ``stop``) the
        edges not yet asked are not asked (refused here: their devices did not move)."""
        replies: list[Message] = []
        self.partial = replies
        stopped: Optional[Refused] = None
        journal = self.journal
        for m in messages:
            agent = self.agents.get(getattr(m, "edge", None))
            if agent is None:
                raise TrainingError(f"no agent for edge {getattr(m, 'edge', None)!r}")
            if stopped is not None:
                replies.append(Refused(run=m.run, step=m.step, edge=agent.edge, about=m.KIND, reason=Reason.BAD_VALUE,
                                       text=f"not asked: the run stopped at edge {stopped.edge}; it did not move",
                                       re=getattr(m, "id", "")))
                continue
            if journal is None:
                reply = agent.handle(m)
            else:
                before = agent.revision
                reply = agent.handle(m)
                if agent.revision != before:
                    journal.changed(agent)
            replies.append(reply)
            fault, agent.actuator_fault = agent.actuator_fault, None
            if fault is not None and isinstance(reply, Actuated):  # moved part of the way: said, as a host does
                log.warning("edge %s: actuator fault, the move stopped at L = %r: %s", agent.edge, reply.L, fault)
            if isinstance(reply, Refused) and reply.text.startswith(STOPPED_PREFIX):
                stopped = reply
        return list(replies)

    def stop(self) -> int:
        """Emergency stop (Ctrl-C in process): every agent's actuator ``stop()``; how many had one."""
        return sum(agent.stop_actuators() for agent in self.agents.values())


def _check_run(transport: Transport, run: str) -> None:
    """Agents made for another run id would refuse every message (wrong_run): say so now."""
    agents = list((getattr(transport, "agents", None) or {}).values())
    bank = getattr(transport, "bank", None)
    other = sorted({a.run for a in agents + ([bank] if bank is not None else []) if a.run != run})
    if other:
        raise ValueError(f"the agents were made for run {other[0]!r} but TrainConfig.run is {run!r}: "
                         "make them with the config's run, make_agents(config.run, ...)")


def edge_id(edge: int) -> str:
    return str(int(edge))


def make_agents(run: str, edges: Sequence[int], actuator: Any = None, stiffness: Any = None) -> dict[str, EdgeAgent]:
    """One independent agent per edge, each with its own actuator: ``actuator`` is an
    ``edge_agent.actuators.plugins.ActuatorChoice`` (a plug-in by name) or a factory ``(L, L_min,
    L_max, quantum) -> Actuator``; None: a simulated turnbuckle. ``stiffness`` likewise for
    the stiffness actuator of an edge that learns k (None: a simulated tunable spring)."""
    factory = SimulatedTurnbuckle if actuator is None else actuator
    k_factory = SimulatedStiffness if stiffness is None else stiffness
    return {edge_id(e): EdgeAgent(run, edge_id(e), factory, k_factory) for e in edges}


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters and rules of one run (``from_scene`` fills them from scene defaults).

    The CLI's and clnet.train's names differ in one place: ``--steps`` is ``max_steps``.
    ``alpha`` the learning rate; ``eta`` the nudge in (0, 1]; ``max_steps`` the step limit;
    ``task_set`` (None: the scene's default); ``quantum`` one turnbuckle step (0:
    continuous); ``noise`` the sensor sigma and ``seed`` its draw; ``error_threshold``,
    ``zero_update_tol``, ``divergence_window``, ``slack_window`` the halting rules'
    (``rules``); ``solver`` and ``ftol`` the relaxation's (``calibrate``: tighten ftol until
    the signal is accurate to ``signal_rel``); ``diagnostics`` the per-step alignment
    cosine; ``run`` the run id the agents must share (``make_agents(config.run, ...)``).
    """

    alpha: float
    eta: float = 1.0
    max_steps: int = 100
    task_set: Optional[str] = None
    quantum: float = 0.0
    noise: float = 0.0
    seed: Optional[int] = None
    error_threshold: Optional[float] = None
    zero_update_tol: Optional[float] = None
    divergence_window: int = 25
    slack_window: int = 4
    solver: str = "auto"
    ftol: Optional[float] = None
    calibrate: bool = True
    signal_rel: float = 1e-6
    diagnostics: bool = True
    # every step's per-edge columns (L, dL, ...) kept in the RunResult; else only the last
    # EDGE_TAIL steps' and older steps' dL_done (clnet train: its record has them all)
    keep_edge_history: bool = True
    run: str = "inproc"
    alpha_k: Optional[float] = None   # the stiffness rule's rate (None: alpha); read where edges learn k
    k_quantum: float = 0.0            # one step of a tunable-stiffness spring (0: continuous)

    def __post_init__(self) -> None:
        for name in ("alpha", "eta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.eta > 1:
            raise ValueError(f"eta must be in (0, 1], got {self.eta}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"steps must be a positive integer, got {self.max_steps!r}")
        if not (self.noise >= 0 and math.isfinite(self.noise)):
            raise ValueError(f"noise must be a finite sigma >= 0, got {self.noise!r}")
        if not (self.quantum >= 0 and math.isfinite(self.quantum)):
            raise ValueError(f"quantum must be >= 0, got {self.quantum!r}")
        if self.alpha_k is not None and not (math.isfinite(self.alpha_k) and self.alpha_k > 0):
            raise ValueError(f"alpha_k must be a positive number, got {self.alpha_k!r}")
        if not (self.k_quantum >= 0 and math.isfinite(self.k_quantum)):
            raise ValueError(f"k_quantum must be >= 0, got {self.k_quantum!r}")

    @property
    def rate_k(self) -> float:
        """alpha_k, or alpha where none was given."""
        return float(self.alpha if self.alpha_k is None else self.alpha_k)

    @classmethod
    def from_scene(cls, scene, quantize: bool = True, **overrides: Any) -> "TrainConfig":
        """Scene defaults (except noise: off unless given), then ``overrides`` (None ignored)."""
        d = dict(scene.defaults)
        values = dict(alpha=float(d.get("alpha", 0.4)), eta=float(d.get("eta", 1.0)),
                      max_steps=int(d.get("steps", 100)),
                      quantum=float(d.get("quantum", 0.0)) if quantize else 0.0,
                      noise=0.0,  # a sensor is simulated only when asked for (not the scene's lab figure)
                      error_threshold=d.get("error_threshold"), ftol=d.get("ftol"),
                      task_set=scene.default_task_set, alpha_k=d.get("alpha_k"),
                      k_quantum=float(d.get("k_quantum", 0.0)) if quantize else 0.0)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def rules(self, L_scale: float) -> HaltingRules:
        """Halting rules; with no explicit tolerance, "zero" updates are no half-turn at all
        (quantised) or zero to rounding (continuous)."""
        tol = self.zero_update_tol
        if tol is None:
            tol = 0.5 * self.quantum if self.quantum > 0 else 1e-12 * max(1.0, L_scale)
        return HaltingRules(error_threshold=self.error_threshold, max_steps=int(self.max_steps),
                            zero_update_tol=tol, divergence_window=self.divergence_window,
                            slack_window=self.slack_window)


@dataclass
class StepRecord:
    """Metrics of one step; arrays are over the tunable edges in scene order."""

    step: int
    task: str
    error: float              # this task's output error in its free state (as measured), at L_before
    error_true: float         # the same without sensor noise
    errors: dict              # latest measured error of every task seen so far
    residual: list            # x_out - x_D per output DOF of this task (as measured)
    contrast: float           # U_C - U_F
    L: list                   # L after the update
    L_before: list            # L of the step's free and clamped states (the L ``error`` belongs to)
    dL_requested: list        # alpha (s_C - s_F) as the agents computed it
    dL_done: list             # what the actuators did
    saturated: list           # edges whose request left [L_min, L_max]
    slack: list               # tunable edges slack in the free or clamped state
    alignment: Optional[float]
    fmax_free: float
    fmax_clamped: float
    nit_free: int
    nit_clamped: int
    halted: Optional[str] = None
    # edges that learn k (None when none does): k after and before, the rule's dk, what was done
    k: Optional[list] = None
    k_before: Optional[list] = None
    dk_requested: Optional[list] = None
    dk_done: Optional[list] = None

    def compact(self) -> "StepRecord":
        """What a run keeps of an older step when not ``TrainConfig.keep_edge_history``: the
        per-edge columns dropped (None) but dL_done, as one float64 array (the stability
        diagnosis reads it at the slack edges of every step): 0.8 of 12.8 MB at 10^5 edges."""
        return replace(self, **{**dict.fromkeys(EDGE_COLUMNS), "dL_done": np.asarray(self.dL_done, dtype=np.float64)})

    def as_dict(self) -> dict:
        out = dict(self.__dict__)
        if out["alignment"] is not None and not math.isfinite(out["alignment"]):
            out["alignment"] = None
        if out["k"] is None:  # a run that learns L only keeps the rows it always had
            for key in ("k", "k_before", "dk_requested", "dk_done"):
                del out[key]
        return out


EDGE_TAIL = 8  # steps whose per-edge columns a run keeps at least: the stability diagnosis reads 6


def _drop_old_columns(steps: list) -> None:
    """The step EDGE_TAIL before the last is made compact (``StepRecord.compact``; rows of a
    resumed record, dicts mapped from it, are left as they are)."""
    i = len(steps) - EDGE_TAIL - 1
    if i >= 0 and isinstance(steps[i], StepRecord):
        steps[i] = steps[i].compact()


@dataclass(frozen=True)
class Resume:
    """Where a crashed supervisor's run stood, from its record: the rows of its completed
    steps (steps.jsonl), its start (run.json: L_initial, the initial evaluation, the
    calibration's result)."""

    rows: list
    L_initial: list
    initial: "Evaluation"
    accuracy: Optional[dict]


@dataclass
class Evaluation:
    """Noise-free error and cost (contrast at the run's eta) of every task at the current L."""

    errors: dict
    costs: dict

    @property
    def cost(self) -> float:
        return float(sum(self.costs.values()))


@dataclass
class RunResult:
    config: TrainConfig
    tasks: list
    tunable: list
    L_initial: list
    L_final: list
    initial: Evaluation
    final: Evaluation
    steps: list = field(default_factory=list)
    halt: Optional[HaltDecision] = None
    failure: Optional[str] = None
    accuracy: Optional[dict] = None
    interrupted: bool = False
    request_token: str = ""  # the ids of the run's requests are made of it (kept for a resume)
    k_initial: Optional[list] = None  # the tunable edges' k, where some learn it
    k_final: Optional[list] = None
    failed_step: Optional[FailedStep] = None  # a step left part-way: which edges moved, the devices' L

    @property
    def halted(self) -> str:
        if self.failed_step is not None and self.failed_step.why in ("stopped", "interrupted"):
            return self.failed_step.why
        if self.failure is not None:
            return "failed"
        if self.interrupted:
            return "interrupted"
        return self.halt.reason if self.halt is not None else "running"

    def summary(self, scene_name: str) -> dict:
        cfg = self.config
        return {
            "scene": scene_name, "task_set": cfg.task_set, "tasks": list(self.tasks),
            "alpha": cfg.alpha, "eta": cfg.eta, "steps": len(self.steps), "max_steps": cfg.max_steps,
            "halted": self.halted,
            "halt_message": self.failure if self.failure else (
                self.halt.message if self.halt else ("interrupted (Ctrl-C) after step "
                                                     f"{self.steps[-1].step if self.steps else 0}"
                                                     if self.interrupted else None)),
            "halt_edges": list(self.halt.edges) if self.halt else [],
            "error_initial": self.initial.errors, "error_final": self.final.errors,
            "cost_initial": self.initial.cost, "cost_final": self.final.cost,
            "cost_initial_per_task": self.initial.costs, "cost_final_per_task": self.final.costs,
            "tunable": list(self.tunable), "L_initial": list(self.L_initial), "L_final": list(self.L_final),
            "quantum": cfg.quantum, "noise": cfg.noise, "seed": cfg.seed, "solver": cfg.solver,
            "error_threshold": cfg.error_threshold, "signal_accuracy": self.accuracy,
            "failed_step": None if self.failed_step is None else self.failed_step.as_dict(),
            **({} if self.k_initial is None else {"k_initial": list(self.k_initial), "k_final": list(self.k_final or []),
                                                  "alpha_k": cfg.rate_k})
        }


def evaluate(physics: PhysicsPort, tasks: Sequence, eta: float) -> Evaluation:
    """Error and cost of every task, noise-free, leaving the physics' warm starts alone."""
    errors, costs = {}, {}
    for task in tasks:
        free = physics.relax_free(task, measure=False, remember=False)
        clamped = physics.relax_clamped(task, free, eta, measure=False)
        errors[task.name] = physics.output_error(task, free, measured=False)
        costs[task.name] = physics.contrast(free, clamped)
    return Evaluation(errors, costs)


class Trainer:
    """The learning loop over a physics port and a transport (see the module docstring)."""

    def __init__(self, physics: PhysicsPort, transport: Transport, tasks: Sequence, config: TrainConfig,
                 first_step: int = 1, L_scale: Optional[float] = None, request_token: Optional[str] = None):
        self.physics = physics
        # requests carry ids made of this token, the step and the phase: replies echo them, so
        # only replies to this Trainer's own requests count (kept in the record for a resume)
        self.request_token = request_token or secrets.token_hex(4)
        self.transport = transport
        self.config = config
        _check_run(transport, config.run)
        self.tasks = {t.name: t for t in tasks}
        self.task_order = [t.name for t in tasks]
        self.tunable = [int(e) for e in physics.tunable]
        self._gather = np.asarray(self.tunable, dtype=np.int64)  # tunable edges, as an index array
        self.ids = [edge_id(e) for e in self.tunable]
        self.machine = PhaseMachine(self.ids, TaskSchedule(tuple(self.task_order)), first_step=first_step)
        scale = float(np.max(np.abs(physics.tunable_L), initial=1.0)) if L_scale is None else L_scale
        self.L_scale = scale  # the halting rules' scale, from the L at the start (kept for a resume)
        self.halting = Halting(config.rules(scale), self.ids, self.task_order)
        self.learns = list(physics.learns)
        self.learns_k = any(dof != "L" for dof in self.learns)
        # one call a phase: an agent bank, or a transport that counts a phase by columns (the bus;
        # its ColumnTally carries the replies' k columns too)
        self._bulk = isinstance(transport, BankTransport) or getattr(transport, "bulk_phases", False)
        self.errors: dict[str, float] = {}
        self.decision: Optional[HaltDecision] = None
        self.failed: Optional[FailedStep] = None  # the step left part-way, if one was
        self._clamped_s: Optional[list] = None  # the clamped lengths of the phase under way

    # --- configuration -------------------------------------------------------------------
    def configure(self) -> None:
        """Tell every agent its alpha, range, quantum and where its turnbuckle is."""
        net, cfg, step = self.physics.net, self.config, self.machine.step
        rid = self._request_id(step, "configure")
        msgs = [Configure(run=cfg.run, step=step, edge=i, alpha=float(cfg.alpha), L=float(net.L[e]),
                          L_min=float(net.L_min[e]), L_max=float(net.L_max[e]), quantum=float(cfg.quantum), id=rid,
                          **fields)
                for e, i, fields in zip(self.tunable, self.ids, self._stiffness_fields())]
        if isinstance(self.transport, BankTransport):
            g = self._gather
            L, k = self._agents(lambda: self.transport.configure_k_all(
                step, float(cfg.alpha), net.L[g], net.L_min[g], net.L_max[g], float(cfg.quantum), rid,
                **self._stiffness_arrays()))
            self.physics.set_tunable_L(dict(zip(self.tunable, L.tolist())))
            if k is not None:
                self.physics.set_tunable_k({e: v for e, v, h in zip(self.tunable, k.tolist(), (~np.isnan(k)).tolist())
                                            if h})
            return
        reached, stiff = {}, {}
        for reply in self._exchange(msgs, Configured):
            reached[int(reply.edge)] = reply.L
            if reply.k is not None:
                stiff[int(reply.edge)] = reply.k
        self.physics.set_tunable_L(reached)
        if stiff:
            self.physics.set_tunable_k(stiff)

    def _stiffness_arrays(self) -> dict:
        """``_stiffness_fields`` as the arrays of one bank call (none when no edge learns k)."""
        if not self.learns_k:
            return {}
        physics = self.physics
        (l, slack), k = physics.springs, physics.tunable_k
        return {"dof": self.learns, "l": np.asarray(l, float), "slack": np.asarray(slack, bool),
                "k": np.asarray(k, float), "k_min": np.asarray(physics.k_min, float),
                "k_max": np.asarray(physics.k_max, float), "k_quantum": float(self.config.k_quantum),
                "alpha_k": self.config.rate_k}

    def _stiffness_fields(self) -> list[dict]:
        """Configure's stiffness fields per tunable edge (none for an edge that learns L)."""
        if not self.learns_k:
            return [{}] * len(self.tunable)
        physics = self.physics
        (l, slack), k = physics.springs, physics.tunable_k  # each read once: arrays, not per edge
        q, rate = float(self.config.k_quantum), self.config.rate_k
        return [{} if dof == "L" else
                {"dof": dof, "l": float(l[n]), "slack": bool(slack[n]), "k": float(k[n]),
                 "k_min": float(physics.k_min[n]), "k_max": float(physics.k_max[n]), "k_quantum": q, "alpha_k": rate}
                for n, dof in enumerate(self.learns)]

    # --- one step ---------------------------------------------------------------------------
    def step(self) -> StepRecord:
        cfg, physics, m = self.config, self.physics, self.machine
        plan = m.begin_step()
        physics.begin_step(plan.step, self._step_token(plan.step))
        task = self.tasks[plan.task]
        align = cfg.diagnostics and not task.relative
        options = dict(align_alpha=cfg.alpha if align else None,
                       **({"align_alpha_k": cfg.rate_k} if align and self.learns_k else {}))
        # a remote physics relaxes the clamped state while the agents take their free lengths;
        # its lengths go out only after the free barrier (ports.PhysicsPort.relax_free_then_clamped)
        both = getattr(physics, "relax_free_then_clamped", None)
        nxt = m.schedule.task_for(plan.step + 1)   # it may relax the next free state on the agents' reports
        free, ahead = both(task, cfg.eta, next_task=nxt, **options) if both is not None else \
            (physics.relax_free(task), None)
        self._free_phase(plan.step, task.name, free.s_measured[self._gather])
        m.begin_clamped()
        clamped = ahead.result() if ahead is not None else physics.relax_clamped(task, free, cfg.eta, **options)
        requested, done, saturated_mask = self._clamped_phase(plan.step, task.name, clamped.s_measured[self._gather])
        reached = m.begin_update_values()   # roster order: the tunable order
        L_before = physics.tunable_L.tolist()
        physics.set_tunable_L(reached)
        k_before = physics.tunable_k.tolist() if self.learns_k else None
        if self.learns_k:
            physics.set_tunable_k({int(i): k for i, k in self._k_reached.items()})
        saturated = [self.ids[i] for i in np.flatnonzero(saturated_mask).tolist()]
        error = physics.output_error(task, free)
        self.errors[task.name] = error
        slack = physics.slack_tunable(free, clamped)
        # decided before the record is built: a remote physics relaxes the next free state meanwhile
        decision = self.halting.observe(plan.step, task.name, self.errors, self._realised(done),
                                        [edge_id(e) for e in slack], saturated)
        if decision is None:
            self._ask_next_free()
        record = StepRecord(
            step=plan.step, task=task.name, error=error,
            error_true=physics.output_error(task, free, measured=False), errors=dict(self.errors),
            residual=physics.output_residual(task, free).tolist(),
            contrast=physics.contrast(free, clamped), L=physics.tunable_L.tolist(), L_before=L_before,
            dL_requested=requested.tolist(), dL_done=done.tolist(),
            saturated=[int(i) for i in saturated], slack=slack,
            alignment=self._alignment(task, free, clamped, requested) if align else None,
            fmax_free=float(free.result.fmax), fmax_clamped=float(clamped.result.fmax),
            nit_free=int(free.result.nit), nit_clamped=int(clamped.result.nit))
        if self.learns_k:
            record.k, record.k_before = physics.tunable_k.tolist(), k_before
            record.dk_requested, record.dk_done = self._dk[0].tolist(), self._dk[1].tolist()
        m.end_step(decision.reason if decision else None)
        if decision is not None:
            record.halted = decision.reason
            self.decision = decision
        return record

    def _ask_next_free(self) -> None:
        """A remote physics relaxes the next step's free state while this step is recorded
        (its lengths delivered only when that step asks: ports.PhysicsPort.relax_free_ahead),
        asked as soon as the halting rules have seen the update: no other request may come
        between it and that step's (the record's are local; the alignment rides on the clamped
        relax, and one asked apart voids the relax ahead, which is then relaxed again)."""
        ask = getattr(self.physics, "relax_free_ahead", None)
        if ask is not None:
            step = self.machine.step + 1
            ask(step, self.tasks[self.machine.schedule.task_for(step)])

    # --- the two phases' exchanges: per-edge messages, or one array call on an agent bank ---
    def _free_phase(self, step: int, task: str, s: np.ndarray) -> None:
        """Every agent gets its free length and acknowledges it (the barrier's first half)."""
        m, rid = self.machine, self._request_id(step, "free")
        if self._bulk:
            self._agents(self.transport.free_all, step, task, s, rid)
            m.ack_free_all(step)
            return
        sent = dict(zip(self.ids, s.tolist()))  # Python floats, as the wire carries them
        msgs = self._agents(length_messages, self.config.run, step, task, "free", sent, rid)
        for ack in self._exchange(msgs, FreeAck):
            if ack.s != sent.get(ack.edge) or ack.task != task:
                raise TrainingError(f"edge {ack.edge}: free acknowledgement does not echo what was sent")
            m.ack_free(ack.step, ack.edge)

    def _clamped_phase(self, step: int, task: str, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every agent gets its clamped length and moves; (dL_requested, dL_done, saturated)
        over the tunable edges, the L reached fed to the phase machine."""
        m, rid = self.machine, self._request_id(step, "clamped")
        self._clamped_s = s.tolist()  # what a failed step leaves undone is retried with these (journal.py)
        if self._bulk:
            try:
                update = self.transport.clamped_all(step, task, s, rid)
            except MovesRefused as refused:
                raise self._step_failed(step, task, refused) from refused
            except EdgeAgentError as exc:
                raise self._failed(exc) from exc
            m.record_updates(step, update.L)
            if not self.learns_k:
                return update.dL_requested, update.dL_done, update.saturated
            if update.k is None:
                raise TrainingError(f"step {step}: the agents' replies carry no k, the edges learn k")
            has = ~np.isnan(update.k)
            self._k_reached = {i: k for i, k, h in zip(self.ids, update.k.tolist(), has.tolist()) if h}
            # as the per-edge path's ``dk or 0.0``: none, 0.0 and -0.0 all read 0.0
            self._dk = tuple(np.where(has & (a != 0), a, 0.0) for a in (update.dk_requested, update.dk_done))
            return update.dL_requested, update.dL_done, update.saturated | (has & update.k_saturated)
        msgs = self._agents(length_messages, self.config.run, step, task, "clamped",
                            dict(zip(self.ids, s.tolist())), rid)
        replies = self.transport.exchange(msgs)
        refused = moves_refused(self.ids, replies)
        if refused is not None:
            raise self._step_failed(step, task, refused)
        acts: dict[str, Actuated] = {}
        for act in self._exchange(msgs, Actuated, replies):
            m.record_update(act.step, act.edge, act.L)
            acts[act.edge] = act
        if self.learns_k:
            self._k_reached = {i: acts[i].k for i in self.ids if acts[i].k is not None}
            self._dk = (np.array([acts[i].dk_requested or 0.0 for i in self.ids]),
                        np.array([acts[i].dk_done or 0.0 for i in self.ids]))
        saturated = [acts[i].saturated or bool(acts[i].k_saturated) for i in self.ids]
        return (np.array([acts[i].dL_requested for i in self.ids]), np.array([acts[i].dL_done for i in self.ids]),
                np.array(saturated, dtype=bool))

    def _realised(self, done: np.ndarray) -> np.ndarray:
        """The realised update per edge the halting rules watch: dL for an edge that learns L,
        dk for one that learns k only, both as one signed magnitude for one that learns both."""
        if not self.learns_k:
            return done
        dk = self._dk[1]
        learns = np.array(self.learns)
        both = np.copysign(np.hypot(done, dk), np.where(done != 0, done, dk))
        return np.where(learns == "L", done, np.where(learns == "k", dk, both))

    def _alignment(self, task, free, clamped, requested: np.ndarray) -> float:
        """The cosine of the agents' update with the true gradient: computed with the clamped
        relax from alpha (s_C - s_F) (and the k rule), the very floats the agents computed;
        asked apart only if the physics did not give it."""
        got = getattr(clamped, "alignment", None)
        if got is not None:
            return float(got)
        if self.learns_k:
            return self.physics.alignment(task, free, requested, self._dk[0])
        return self.physics.alignment(task, free, requested)

    def _step_token(self, step: int) -> str:
        return f"{self.request_token}.{step}"

    def _request_id(self, step: int, phase: str) -> str:
        return request_id(self._step_token(step), phase)

    def _agents(self, call: Callable, *args: Any) -> Any:
        """``call(*args)``, an agent's refusal or a length no message can carry (NaN) ending
        the step as a TrainingError, the same on the per-edge and the bank path."""
        try:
            return call(*args)
        except EdgeAgentError as exc:  # a refusal, or a length no message could carry
            raise self._failed(exc) from exc

    def _failed(self, exc: EdgeAgentError) -> TrainingError:
        hint = ""
        if isinstance(exc, RefusedError) and exc.reason == Reason.STALE_STEP:
            hint = (f". The agents hold a later step of run {self.config.run!r}: that run id was used before "
                    "(their state files are in each agent's --state-dir); start a new --run id, or remove those "
                    "state files to begin again")
        return TrainingError(f"step {self.machine.step}: {exc}{hint}")

    def _step_failed(self, step: int, task: str, refused: MovesRefused,
                     why: Optional[str] = None) -> StepFailed:
        """The clamped phase of ``step`` was not completed by every edge: which edges moved,
        and every device's L, taken into the physics (the model follows the hardware)."""
        # the springs' k where the transport reported it (in process and over the bus)
        k = (self.physics.tunable_k.tolist(), refused.k) if self.learns_k and refused.k is not None else None
        failed = failed_step(step, task, self.ids, self.physics.tunable_L.tolist(), refused.L, refused.refusals, why,
                             self._clamped_s, k)
        known = {int(e): L for e, L in zip(self.ids, failed.L) if L is not None}
        self.physics.set_tunable_L(known)
        if failed.k is not None:  # the springs likewise: the completed edges' moved in this step
            self.physics.set_tunable_k({int(e): v for e, v in zip(self.ids, failed.k) if v is not None})
        self.failed = failed
        return StepFailed(f"{self._failed(refused)}; {failed.text()}", failed)

    def _exchange(self, messages: Sequence[Message], kind: type, replies: Optional[list] = None) -> list:
        replies = self.transport.exchange(messages) if replies is None else replies
        if len(replies) != len(messages):
            raise TrainingError(f"{len(messages)} messages sent, {len(replies)} replies")
        return self._agents(lambda: [expect(r, kind) for r in replies])

    # --- a whole run -----------------------------------------------------------------------
    def run(self, on_step: Optional[Callable[[StepRecord], None]] = None,
            on_start: Optional[Callable[["RunResult"], None]] = None,
            resume: Optional["Resume"] = None) -> RunResult:
        """Configure, calibrate the tolerance, step until a halting rule fires or a step
        fails (then ``failure`` says why and the record so far is kept). ``on_start`` sees
        the result once calibrated and evaluated (a record keeps what a resume needs);
        ``resume`` goes on from a crashed supervisor's record instead (``Resume``)."""
        physics, cfg = self.physics, self.config
        tasks = [self.tasks[n] for n in self.task_order]
        L0 = physics.tunable_L.tolist()
        out = RunResult(cfg, list(self.task_order), list(self.tunable), L0, L0,
                        Evaluation({}, {}), Evaluation({}, {}), request_token=self.request_token)
        try:
            physics.begin_step(self.machine.step, self._step_token(self.machine.step))
            if resume is None:
                self.configure()
                out.L_initial = physics.tunable_L.tolist()
                if self.learns_k:
                    out.k_initial = physics.tunable_k.tolist()
                out.accuracy = self._calibrate(tasks) if cfg.calibrate else None
                out.initial = evaluate(physics, tasks, cfg.eta)
                if on_start is not None:
                    on_start(out)
            else:
                self._go_on(resume, out)
            while self.decision is None:
                record = self.step()
                with interrupts_deferred():  # a step and its report (the record's row) go together
                    out.steps.append(record)
                    if not cfg.keep_edge_history:
                        _drop_old_columns(out.steps)
                    if on_step is not None:
                        on_step(record)
        except (PhysicsError, TrainingError, PhaseError) as exc:
            out.failure = f"step {self.machine.step}: {type(exc).__name__}: {exc}"
            out.failed_step = self.failed
            if self.machine.phase.value != "HALTED":
                self.machine.halt(out.failure)
        except KeyboardInterrupt:  # the steps so far are the record; no final evaluation
            stop = getattr(self.transport, "stop", None)
            if callable(stop):  # in process: the emergency stop reaches the actuators here
                stop()
            out.interrupted = True
            out.failed_step = self._interrupted_moves()
            out.halt, out.L_final = self.decision, physics.tunable_L.tolist()
            out.final = Evaluation(dict(self.errors), {r.task: r.contrast for r in out.steps})  # as last seen
            return out
        out.halt = self.decision
        out.L_final = physics.tunable_L.tolist()
        if self.learns_k:
            out.k_final = physics.tunable_k.tolist()
        try:
            out.final = evaluate(physics, tasks, cfg.eta)
        except PhysicsError as exc:
            out.failure = out.failure or f"final evaluation: {exc}"
        return out

    def _interrupted_moves(self) -> Optional[FailedStep]:
        """A Ctrl-C in a clamped phase: the moves the agents had reported by then (an
        in-process transport keeps them in ``partial``; the edge being asked is unknown)."""
        partial = getattr(self.transport, "partial", None)
        if self.machine.phase.value != "CLAMPED" or partial is None:
            return None
        refused = moves_refused(self.ids, partial) or MovesRefused(Reason.BUSY, "interrupted",
                                                                   np.full(len(self.ids), np.nan), {})
        for reply in partial:
            if isinstance(reply, Actuated):
                refused.L[self.ids.index(reply.edge)] = reply.L
        return self._step_failed(self.machine.step, self.machine.task, refused, why="interrupted").failed

    def _go_on(self, resume: "Resume", out: RunResult) -> None:
        """The state a crashed supervisor had after its last recorded step: the halting
        rules' windows replayed from the rows (they are pure), the run's start from the record.
        The agents were configured then and are not configured again (that would move a
        quantised turnbuckle's grid)."""
        out.L_initial, out.initial, out.accuracy = list(resume.L_initial), resume.initial, resume.accuracy
        if self.learns_k and resume.rows:
            out.k_initial = list(resume.rows[0].get("k_before") or [])
        out.steps = list(resume.rows)
        for row in resume.rows:
            self.errors = dict(row["errors"])
            decision = self.halting.observe(int(row["step"]), row["task"], self.errors, np.asarray(row["dL_done"]),
                                            [edge_id(e) for e in row["slack"]], [edge_id(e) for e in row["saturated"]])
            if decision is not None:  # it had halted: only its summary was missing
                self.decision = decision
                self.machine.halt(decision.reason)

    def _calibrate(self, tasks) -> dict:
        """The strictest ftol any task needs for an accurate signal (see Physics.calibrate)."""
        reports = [self.physics.calibrate(t, self.config.eta, rel=self.config.signal_rel) for t in tasks]
        worst = min(reports, key=lambda r: r.ftol)
        self.physics.ftol = worst.ftol
        out = worst.as_dict()
        out["abs_error"] = max(r.abs_error for r in reports)
        out["rel_error"] = max(r.rel_error for r in reports)
        out["met"] = all(r.met for r in reports)
        out["free_is_minimum"] = None if any(r.free_is_minimum is None for r in reports) \
            else all(r.free_is_minimum for r in reports)
        return out


def build(scene, config: TrainConfig, L: Optional[Sequence[float]] = None, actuator: Any = None) -> Trainer:
    """Physics (with the config's sensor and solver), one agent per tunable edge (with
    ``actuator``, see ``make_agents``), a Trainer."""
    from physics_server.measure import Physics  # late: a bus supervisor never builds one (no scipy)
    physics = Physics(scene, solver=config.solver, ftol=config.ftol, noise=config.noise,
                      seed=config.seed, L=L)
    return Trainer(physics, inproc_transport(config.run, physics.tunable, actuator, scene.learns_k),
                   scene.tasks(config.task_set), config)


def inproc_transport(run: str, edges: Sequence[int], actuator: Any = None, learns_k: bool = False,
                     stiffness: Any = None, journal: Any = None) -> Transport:
    """The in-process agents: one bank of arrays for many edges of simulated turnbuckles and
    springs (the same replies, bit for bit: tests/test_bank.py, tests/test_bank_stiffness.py),
    else one EdgeAgent per edge (a chosen actuator or stiffness plug-in), journaled into
    ``journal`` where given (the bank's simulated turnbuckles move in memory, all of a phase
    at once: its journal is the step's row)."""
    if actuator is None and stiffness is None and use_bank(len(edges)):
        return BankTransport(run, [int(e) for e in edges])
    return InProcTransport(make_agents(run, edges, actuator, stiffness), journal)


def train(scene, config: TrainConfig, L: Optional[Sequence[float]] = None,
          on_step: Optional[Callable[[StepRecord], None]] = None) -> RunResult:
    """One in-process training run of ``scene`` from lengths ``L`` (default: the scene's)."""
    return build(scene, config, L).run(on_step)


def run_configs(scene, configs: Sequence[TrainConfig], L: Optional[Sequence[float]] = None,
                on_step: Optional[Callable[[StepRecord], None]] = None, tasks: Optional[Sequence] = None,
                transport_factory: Optional[Callable[[str, Sequence[int]], Transport]] = None,
                actuator: Any = None, on_start: Optional[Callable[[RunResult], None]] = None,
                stiffness: Any = None, journal: Any = None) -> list[RunResult]:
    """Several trainings one after another on one physics and one set of agents, without
    resetting L (the motion divider's four trials); step numbers run on across trials.
    ``tasks`` overrides each config's task set; ``transport_factory(run, tunable)`` lets the
    bus runtime supply its transport (default: in-process agents, with ``actuator``, see
    ``make_agents``, journaled into ``journal``: supervisor.runtime.journal.InProcJournal)."""
    if not configs:
        raise ValueError("run_configs: no configs")
    first = configs[0]
    from physics_server.measure import Physics
    physics = Physics(scene, solver=first.solver, ftol=first.ftol, noise=first.noise, seed=first.seed, L=L)
    if journal is not None:
        journal.attach(physics)
    if transport_factory is None:
        transport: Transport = inproc_transport(first.run, physics.tunable, actuator, scene.learns_k, stiffness,
                                                journal)
    else:
        transport = transport_factory(first.run, physics.tunable)
    return run_trials(physics, transport, scene, configs, first.run, on_step, tasks, on_start)


def run_trials(physics: PhysicsPort, transport: Transport, scene, configs: Sequence[TrainConfig], run: str,
               on_step: Optional[Callable[[StepRecord], None]] = None,
               tasks: Optional[Sequence] = None,
               on_start: Optional[Callable[[RunResult], None]] = None) -> list[RunResult]:
    """The trials in turn over given ports, L kept, step numbers running on; stops at the
    first failed trial."""
    results, step = [], 1
    for cfg in configs:
        cfg = replace(cfg, run=run)
        trainer = Trainer(physics, transport, tasks or scene.tasks(cfg.task_set), cfg, first_step=step)
        result = trainer.run(on_step, on_start if not results else None)
        results.append(result)
        if result.failure is not None or result.interrupted:
            break
        step = trainer.machine.step + 1
    return results
