"""The temporal rule's run, in process: the supervisor is only a teacher that drives the
output holds along a sawtooth (edge_agent/core/temporal.py) and starts and stops the run.

Each tick the physics relaxes the network with the outputs held at x_F + lambda eta_p
(x_D - x_F) (lambda 0: free, warm-started from the last free state; else from the period's
free state), and each edge's agent gets only its own length sample (tick, s). The agents
move as their memory says; the next tick is relaxed with the L they reached. No phase is
told and no s_F is stored.

Keeping each edge in range: the update is close to alpha (s_C - s_F) only for amplitudes
inside the learning range (theta to about theta tau_s / tau_K). The teacher scales its
nudge so that eta_p e_p (the clamp's distance from the free outputs) stays at its first
value eta_start e_0 until eta_p reaches eta: the amplitudes stay near the top of the range
while the error falls, then shrink with it; learning stops where the largest amplitude
falls below theta (the precision the rule can reach, reported as "below-range").

The state of each tick comes through a ``TickPort``: ``physics_server.measure.Physics``
relaxes it (`clnet train`); at the bench the tick is the bench service's relax, which photographs the
bench and tracks it (`clnet lab --rule temporal`); the bus's ``RemotePhysics`` asks the
physics server. The edges' side goes through an ``EdgePort``: ``InprocEdges`` (one
``TemporalEdge`` per edge in this process) or, over the bus, ``temporal_bus.BusTicks``
(each edge's agent a process of its own, or a bank). The teacher's loop is the same.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Protocol, Sequence

import numpy as np

from edge_agent.core.temporal import TemporalParams, learning_range, nudge_fraction
from edge_agent.core.temporal_agent import TemporalEdge
from physics_server.measure import Physics

# the teacher's first nudge as a fraction of the run's eta (see the module docstring)
ETA_START_FRACTION = 0.25
# theta puts the largest first-period amplitude at this fraction of the range's top
TOP_OF_RANGE = 0.5


class TickPort(Protocol):
    """Where the state of each tick comes from (a subset of ports.PhysicsPort): a state has
    ``s_measured`` (every edge) and ``energy``; ``begin_step(p)`` names the period."""

    tunable: np.ndarray
    net: Any  # L, L_min, L_max of every edge

    @property
    def tunable_L(self) -> np.ndarray: ...

    def set_tunable_L(self, values: Mapping[int, float]) -> None: ...

    def begin_step(self, step: int, token: str = "") -> None: ...

    def relax_free(self, task: Any, ftol: Optional[float] = None, measure: bool = True,
                   remember: bool = True) -> Any: ...

    def relax_clamped(self, task: Any, free: Any, eta: float) -> Any: ...

    def output_error(self, task: Any, state: Any, measured: bool = True) -> float: ...


class EdgePort(Protocol):
    """The edges' side of the ticks: relax a tick for them and send each its sample (tick, s),
    gathering the L they reach; ``start`` gives them the rule (their configure)."""

    def start(self, params: TemporalParams, quantum: float) -> None: ...

    def relax_tick(self, task: Any, tick: Optional[int], free: Any, eta: float) -> Any:
        """Tick ``tick`` relaxed with the outputs at x_F + eta (x_D - x_F), warm-started: ``free``
        None is the free end (from the last free state), else the period's free state.
        ``tick`` None: a probe of the teacher's (its samples go to no edge)."""

    def samples(self, tick: int, state: Any) -> np.ndarray:
        """Each edge's sample of ``state`` to its agent; the L they reached (tunable order),
        which the next tick is relaxed with."""

    @property
    def moved(self) -> np.ndarray:
        """Per edge, the sum of |dL| its rule has asked for."""


class InprocEdges:
    """The edges in this process: one ``TemporalEdge`` per tunable edge of ``port``."""

    def __init__(self, port: TickPort) -> None:
        self.port = port
        self.tunable = [int(e) for e in port.tunable]
        self.agents: list[TemporalEdge] = []

    def start(self, params: TemporalParams, quantum: float) -> None:
        net = self.port.net
        self.agents = [TemporalEdge(e, params, float(net.L[e]), float(net.L_min[e]), float(net.L_max[e]), quantum)
                       for e in self.tunable]

    def relax_tick(self, task: Any, tick: Optional[int], free: Any, eta: float) -> Any:
        if free is None:
            return self.port.relax_free(task)
        return self.port.relax_clamped(task, free, eta)

    def samples(self, tick: int, state: Any) -> np.ndarray:
        s = state.s_measured[self.port.tunable]
        out = np.empty(len(self.agents))
        for i, (agent, v) in enumerate(zip(self.agents, s.tolist())):
            out[i] = agent.sample(tick, v)
        self.port.set_tunable_L(dict(zip(self.tunable, out.tolist())))
        return out

    @property
    def moved(self) -> np.ndarray:
        return np.array([a.moved for a in self.agents])


@dataclass(frozen=True)
class TemporalConfig:
    """One temporal run. Timescales in protocol time; ``theta`` None: from the scene's first
    period (module docstring); ``rate`` None: alpha / tau_K."""

    alpha: float
    eta: float = 1.0
    max_periods: int = 200
    error_threshold: Optional[float] = None
    quantum: float = 0.0
    task_set: Optional[str] = None
    tau_s: float = 1000.0
    tau_f: float = 0.01
    tau_K: float = 1.0
    theta: Optional[float] = None
    rate: Optional[float] = None
    ticks: int = 8
    eta_start: Optional[float] = None

    def __post_init__(self) -> None:
        for name in ("alpha", "eta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if int(self.max_periods) != self.max_periods or self.max_periods < 1:
            raise ValueError(f"periods must be a positive integer, got {self.max_periods!r}")
        if self.eta_start is not None and not (0 < self.eta_start <= self.eta):
            raise ValueError(f"eta_start must be in (0, eta = {self.eta}], got {self.eta_start!r}")
        # the rule's own checks, with a stand-in theta and rate where they are derived
        self.params(1.0 if self.theta is None else self.theta)

    def params(self, theta: float) -> TemporalParams:
        rate = self.alpha / self.tau_K if self.rate is None else self.rate
        return TemporalParams(tau_s=self.tau_s, tau_f=self.tau_f, tau_K=self.tau_K, theta=theta,
                              rate=rate, ticks=self.ticks)

    @classmethod
    def from_scene(cls, scene, **overrides) -> "TemporalConfig":
        d = dict(scene.defaults)
        values = dict(alpha=float(d.get("alpha", 0.4)), eta=float(d.get("eta", 1.0)),
                      max_periods=int(d.get("steps", 100)) * 4, error_threshold=d.get("error_threshold"),
                      quantum=float(d.get("quantum", 0.0)), task_set=scene.default_task_set)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


@dataclass
class PeriodRecord:
    period: int
    task: str
    error: float          # at the period's free end, before its moves
    eta: float            # the teacher's nudge this period
    L: list               # after the period's moves
    moved: float          # sum over edges of |dL| this period
    in_range: float       # fraction of edges whose amplitude |s_C - s_F| is inside the learning range
    relaxes: int
    work: float = 0.0     # elastic energy the drive put in over the period (the increases between ticks)
    halted: Optional[str] = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TemporalResult:
    params: TemporalParams
    learning_range: tuple
    periods: list = field(default_factory=list)
    L: list = field(default_factory=list)
    error: float = math.nan
    halted: str = ""
    regime: list = field(default_factory=list)   # what keeps the schedule out of the regime
    samples: int = 0                               # (tick, s) samples the agents took

    def summary(self) -> dict:
        return {"rule": "temporal", "params": self.params.as_dict(),
                "learning_range": list(self.learning_range), "periods": len(self.periods),
                "error": self.error, "halted": self.halted, "regime_problems": self.regime,
                "samples": self.samples, "L": self.L}


class TemporalTeacher:
    """Runs the temporal rule on ``port`` (each tick's state) through ``edges`` (default: one
    ``TemporalEdge`` per tunable edge in this process, ``InprocEdges``)."""

    def __init__(self, port: TickPort, tasks: Sequence, config: TemporalConfig,
                 edges: Optional[EdgePort] = None) -> None:
        self.physics, self.tasks, self.config = port, list(tasks), config
        self.edges: EdgePort = edges if edges is not None else InprocEdges(port)
        self.tunable = [int(e) for e in port.tunable]
        self.eta_start = config.eta_start if config.eta_start is not None else ETA_START_FRACTION * config.eta
        theta = config.theta if config.theta is not None else self._derived_theta()
        self.params = config.params(theta)
        self.edges.start(self.params, config.quantum)
        self.range = learning_range(self.params)
        self.tick = 0
        self.e_ref: dict[str, float] = {}

    @property
    def agents(self) -> list:
        """The in-process edges (empty over the bus: they are processes of their own)."""
        return getattr(self.edges, "agents", [])

    def _derived_theta(self) -> float:
        """theta from the first period: its largest amplitude at TOP_OF_RANGE of theta tau_s / tau_K."""
        task = self.tasks[0]
        free = self.physics.relax_free(task, remember=False)
        clamped = self.edges.relax_tick(task, None, free, self.eta_start)   # a probe: no sample sent
        g = self.physics.tunable
        amp = float(np.max(np.abs(clamped.s_measured[g] - free.s_measured[g]), initial=0.0))
        if not amp > 0:
            raise ValueError("the scene's first nudge moves no tunable edge: no theta can be derived")
        c = self.config
        return amp * c.tau_K / c.tau_s / TOP_OF_RANGE

    def _feed(self, state: Any) -> None:
        self.edges.samples(self.tick, state)
        self.tick += 1

    def period(self, p: int) -> PeriodRecord:
        physics, cfg, edges = self.physics, self.config, self.edges
        task = self.tasks[p % len(self.tasks)]
        g = physics.tunable
        before = edges.moved
        physics.begin_step(p)
        free = edges.relax_tick(task, self.tick, None, 0.0)
        error = physics.output_error(task, free)
        e_ref = self.e_ref.setdefault(task.name, error)
        eta = min(cfg.eta, self.eta_start * e_ref / error) if error > 0 else cfg.eta
        self._feed(free)
        amplitude, energy, work = None, free.energy, 0.0
        for i in range(1, self.params.ticks):
            state = edges.relax_tick(task, self.tick, free, nudge_fraction(self.params, self.tick) * eta)
            if amplitude is None:
                amplitude = np.abs(state.s_measured[g] - free.s_measured[g])
            work += max(0.0, state.energy - energy)   # what the drive puts in (it takes back the rest)
            energy = state.energy
            self._feed(state)
        lo, hi = self.range
        in_range = float(np.mean((amplitude >= lo) & (amplitude <= hi))) if not math.isnan(lo) else 0.0
        moved = float(np.sum(edges.moved - before))
        return PeriodRecord(p, task.name, error, eta, physics.tunable_L.tolist(), moved, in_range,
                            self.params.ticks, work)

    def run(self, on_period: Optional[Callable[[PeriodRecord], None]] = None) -> TemporalResult:
        cfg = self.config
        result = TemporalResult(self.params, self.range, regime=self.params.regime_problems())
        e0 = None
        for p in range(cfg.max_periods):
            rec = self.period(p)
            e0 = rec.error if e0 is None else e0
            rec.halted = self._halt(rec, e0, p)
            result.periods.append(rec)
            if on_period is not None:
                on_period(rec)
            if rec.halted:
                break
        else:
            result.periods[-1].halted = "period-limit"
        result.samples = self.tick * len(self.tunable)
        result.L = self.physics.tunable_L.tolist()
        result.error = float(np.max([self.physics.output_error(t, self.physics.relax_free(t, remember=False))
                                     for t in self.tasks]))
        result.halted = result.periods[-1].halted
        return result

    def _halt(self, rec: PeriodRecord, e0: float, p: int) -> Optional[str]:
        if not math.isfinite(rec.error) or rec.error > 1e3 * max(e0, 1e-300):
            return "diverged"
        if self.config.error_threshold is not None and rec.error <= self.config.error_threshold:
            return "error-threshold"
        if rec.moved == 0.0 and p > 0:
            return "below-range"   # every amplitude under theta: the precision the rule can reach
        return None


def train_temporal(scene, config: TemporalConfig, L: Optional[Sequence[float]] = None,
                   on_period: Optional[Callable[[PeriodRecord], None]] = None, solver: str = "auto",
                   ftol: Optional[float] = None) -> TemporalResult:
    """One in-process temporal run of ``scene`` from lengths ``L`` (default: the scene's)."""
    physics = Physics(scene, solver=solver, ftol=ftol, L=L)
    return TemporalTeacher(physics, scene.tasks(config.task_set), config).run(on_period)
