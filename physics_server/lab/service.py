"""`MeasuredService`: the physics service of a real network, which measures instead of relaxing.

The same requests and answers as ``physics_server.service.PhysicsService`` (it is a
subclass: the rules about the agents' L, replays, restarts and typed errors are the same),
so the Zenoh shell (physics_server/server.py) hosts either one and the supervisor cannot
tell them apart. What differs is where a state comes from:

- free phase: the bench is told to hold the task's inputs (``Setting``), and measures;
- clamped phase: the outputs are clamped too, at x_C = x_F + eta (x_D - x_F) from the
  *measured* free positions, and the bench measures again.

The answer (``relax_done``) carries what the simulation's does: s of the tunable edges from
the measured node positions (so the agents get their free and clamped lengths exactly as in
simulation), the output residuals (measured; "true" is the same unless the bench knows the
truth, as the rehearsal bench does), slack edges, and the energy of the model (the scene's
springs at the agents' L) at the measured positions; ``fmax`` is the model's largest force
there (how well the model explains the photo), ``nit`` 0. A measurement that fails (a
``TrackingError``: a bad frame; or no answer, an unreadable file) answers ``success =
false`` with code ``failed`` and the tracker's message, so the supervisor fails the phase
naming the frame.

Measurements are cached by (phase, task, what is held, the agents' L): the trainer's
evaluation before the first step and the first step's phases ask for the same settings,
which are then measured once. Every measurement is kept in the record directory
(record.py). The model ``Physics`` (from setup) serves ``calibrate``; ``alignment`` is not
available at the bench (``unknown_state``: the supervisor records no alignment).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from edge_agent import protocol as p
from edge_agent.protocol import ErrorCode

from ..camera import TrackingError
from ..energy import Energy, edge_lengths, edge_state, fmax
from ..measure import State
from ..network import Hold
from ..service import Failure, PhysicsService
from .bench import Bench, Measurement, make_setting
from .record import LabRecord

log = logging.getLogger("clnet.lab")


@dataclass(frozen=True)
class MeasuredResult:
    """In place of a solver's RelaxResult: what the measurement says about the model."""

    fmax: float
    nit: int
    message: str
    success: bool = True


class MeasuredService(PhysicsService):
    """One run's physics from a bench: see the module docstring."""

    def __init__(self, run: str, scene: Any, bench: Bench, record_dir=None) -> None:
        super().__init__(run, scene)
        self.bench = bench
        self.record = LabRecord(record_dir) if record_dir is not None else None
        self._version = 0                      # bumps when the turnbuckles change
        self._cache: dict[tuple, Measurement] = {}
        self._expected = np.array(scene.network.positions, float)
        self.measured = 0                      # measurements taken (not counting cache hits)

    # --- the turnbuckles -----------------------------------------------------------------
    def _turned(self) -> None:
        assert self.physics is not None
        L = self.physics.tunable_L
        self.bench.turnbuckles({e: float(v) for e, v in zip(self.tunable, L)})
        self._version += 1
        self._cache.clear()
        self._energy = Energy(self.physics.net)

    def _op_setup(self, args: dict, step: int) -> dict:
        out = super()._op_setup(args, step)
        self._turned()
        return out

    def _take_L(self, packed: bytes, step: int, packed_k: Optional[bytes] = None) -> None:
        if packed_k is not None:  # a bench of turnbuckles: its springs are what they are
            raise Failure(ErrorCode.BAD_VALUE, "the bench's springs have fixed stiffness: learn L at the bench")
        assert self.physics is not None
        before = self.physics.tunable_L
        super()._take_L(packed, step)
        if not np.array_equal(before, self.physics.tunable_L):
            self._turned()

    def _speculates(self, req: p.RelaxRequest) -> bool:
        return False   # a measurement nobody asked for yet is a photo (or an operator's answer): never early

    def _op_alignment(self, args: dict, step: int) -> dict:
        raise Failure(ErrorCode.UNKNOWN_STATE, "no alignment at the bench (it needs the model's state)")

    # --- a phase ---------------------------------------------------------------------------
    def _solve(self, req: p.RelaxRequest, task: Any) -> State:
        if req.phase == "free":
            hold, eta = self.scene.free_hold(task), None
        else:
            free = self._states.get(self._free_state(req.options))
            if free is None:
                raise Failure(ErrorCode.UNKNOWN_STATE, f"unknown free state {req.options.get('free')!r} (kept: "
                              f"{', '.join(map(str, self._states)) or 'none'})")
            hold, eta = self.scene.clamped_hold(task, free.x_measured, req.eta), float(req.eta)
        key = (req.phase, task.name, hold.mask.tobytes(), hold.values[hold.mask].tobytes(), self._version)
        m = self._cache.get(key)
        if m is None:
            setting = make_setting(self.scene, req.step, task, req.phase, hold.mask, hold.values, self._expected, eta,
                                   check=not req.options.get("deliver", False))
            try:
                m = self.bench.measure(setting)
            except (TrackingError, EOFError, OSError) as exc:  # a bad frame, no answer, an unreadable file
                why = str(exc) or type(exc).__name__
                raise Failure(ErrorCode.FAILED, f"the measurement of the {req.phase} state of step {req.step} "
                                                f"failed: {why}") from None
            self._check(m, req)
            self.measured += 1
            self._cache[key] = m
            self._expected = np.array(m.nodes, float)
            if self.record is not None:
                self.record.write(setting, m, self.physics.tunable_L.tolist())  # type: ignore[union-attr]
            log.info("measured %s of step %d (%s, %s)", req.phase, req.step, m.source, m.name)
        return self._state(req.phase, task, hold, m, eta)

    def _check(self, m: Measurement, req: p.RelaxRequest) -> None:
        shape = self.scene.network.positions.shape
        nodes = np.asarray(m.nodes, float)
        if nodes.shape != shape or not np.all(np.isfinite(nodes)):
            raise Failure(ErrorCode.FAILED, f"the measurement of the {req.phase} state of step {req.step} "
                                            f"has node positions of shape {nodes.shape}, expected {shape} finite")

    def _state(self, phase: str, task: Any, hold: Hold, m: Measurement, eta: Optional[float]) -> State:
        net = self.physics.net  # type: ignore[union-attr]
        xm = np.array(m.nodes, float)
        x = np.array(m.truth, float) if m.truth is not None else xm
        e, g = self._energy.value_and_gradient(xm)
        force = fmax(g, ~hold.mask)
        slack = np.flatnonzero(edge_state(net, xm).slack)
        diag = m.diagnostics
        text = f"measured ({m.source}: {m.name})" + (
            f", every marker within {diag['max_offset']:.3g} of where it was expected" if "max_offset" in diag else "")
        return State(phase, task.name, x, edge_lengths(x, net.edges), xm, edge_lengths(xm, net.edges), float(e),
                     slack, hold, MeasuredResult(float(force), 0, text), eta)
