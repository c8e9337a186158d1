"""The temporal rule at the bench: each tick of the teacher's sawtooth is a camera frame.

``MeasuredTicks`` is the temporal teacher's tick port (supervisor.runtime.temporal.TickPort)
answered by a ``Bench``: for each tick the bench is told what to hold (the inputs; from the
second tick on, the outputs too, at x_F + lambda eta (x_D - x_F) from the measured free
positions) and measures the node positions (a photo, tracked); the state's lengths are
those of the measured nodes, so each edge's ``TemporalEdge`` gets its sample from the
camera. The L the edges reach go to the bench's turnbuckles before the next frame. A model
``Physics`` of the scene (no relaxation) gives the holds, the output error and the energy
at the measured positions. Every frame is kept in the lab record (record.py).

``bench_needs`` says what a real bench must do for a schedule: the frame rate on the fast
ramp (the clamped end must be seen within tau_f), the quadrature's frame rate on the slow
ramp, and the motor speed (the rule moves L for about tau_K ln(Delta / theta) after each
fast ramp, at up to about rate (Delta - theta)). docs/LAB.md, docs/TEMPORAL.md "At a bench".
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Mapping, Optional

import numpy as np

from edge_agent.core.temporal import TemporalParams, steady_period_integral

from ..energy import Energy, edge_lengths, edge_state
from ..measure import Physics, State
from ..network import Hold
from .bench import Bench, Measurement, make_setting
from .record import LabRecord
from .service import MeasuredResult
from .trust import TRACKER_PRECISION_PX


class MeasuredTicks:
    """See the module docstring. ``L``: the turnbuckles' starting lengths (the scene's)."""

    def __init__(self, scene, bench: Bench, record_dir=None, L=None) -> None:
        self.scene, self.bench = scene, bench
        self.model = Physics(scene, noise=0.0, L=L)
        self.tunable = self.model.tunable
        self.record = LabRecord(record_dir) if record_dir is not None else None
        self.step = 0
        self.frames = 0
        self.wall_s = 0.0  # in bench.measure: setting, photograph (rehearsal: relax + render), track
        self.record_s = 0.0  # writing each frame and its markers to the lab record
        self.amplitude = 0.0  # the largest |s - s_F| of a tunable edge seen (the clamped ends')
        self.precision = 0.0  # the tracker's precision in scene units at the frames' scale (0: unknown)
        self._expected = np.array(scene.network.positions, float)
        self._energy = Energy(self.model.net)
        bench.turnbuckles({int(e): float(v) for e, v in zip(self.tunable, self.model.tunable_L)})

    @property
    def net(self):
        return self.model.net

    @property
    def tunable_L(self) -> np.ndarray:
        return self.model.tunable_L

    def begin_step(self, step: int, token: str = "") -> None:
        self.step = int(step)

    def set_tunable_L(self, values: Mapping[int, float]) -> None:
        """The L the edges reached: the bench's turnbuckles are set before the next frame."""
        before = self.model.tunable_L
        self.model.set_tunable_L(values)
        if not np.array_equal(before, self.model.tunable_L):
            self.bench.turnbuckles({int(e): float(v) for e, v in dict(values).items()})
            self._energy = self._energy.with_network(self.model.net)

    def relax_free(self, task, ftol: Optional[float] = None, measure: bool = True,
                   remember: bool = True) -> State:
        hold = self.scene.free_hold(self.model.absolute(task))
        return self._measure("free", task, hold, None, check=not remember)

    def relax_clamped(self, task, free: State, eta: float, ftol: Optional[float] = None,
                      measure: bool = True) -> State:
        state = self._measure("clamped", task, self.model.clamped_hold(task, free, eta), float(eta))
        g = self.tunable
        self.amplitude = max(self.amplitude, float(np.max(np.abs(state.s_measured[g] - free.s_measured[g]))))
        return state

    def output_error(self, task, state: State, measured: bool = True) -> float:
        return self.model.output_error(task, state, measured)

    def _measure(self, phase: str, task, hold: Hold, eta: Optional[float], check: bool = False) -> State:
        setting = make_setting(self.scene, self.step, task, phase, hold.mask, hold.values, self._expected, eta,
                               check=check)
        started = time.perf_counter()
        m = self.bench.measure(setting)
        self.wall_s += time.perf_counter() - started
        self.frames += 1
        nodes = np.asarray(m.nodes, float)
        if nodes.shape != self._expected.shape or not np.all(np.isfinite(nodes)):
            raise ValueError(f"{m.name}: node positions of shape {nodes.shape}, expected "
                             f"{self._expected.shape} finite")
        self._expected = nodes
        if m.calibration and m.calibration.get("scale"):
            self.precision = max(self.precision, TRACKER_PRECISION_PX / float(m.calibration["scale"]))
        if self.record is not None:
            started = time.perf_counter()
            self.record.write(setting, m, self.model.tunable_L.tolist())
            self.record_s += time.perf_counter() - started
        return self._state(phase, task, hold, m, eta)

    def _state(self, phase: str, task, hold: Hold, m: Measurement, eta: Optional[float]) -> State:
        net = self.model.net
        xm = np.array(m.nodes, float)
        x = np.array(m.truth, float) if m.truth is not None else xm
        slack = np.flatnonzero(edge_state(net, xm).slack)
        return State(phase, task.name, x, edge_lengths(x, net.edges), xm, edge_lengths(xm, net.edges),
                     float(self._energy.value(xm)), slack, hold,
                     MeasuredResult(math.nan, 0, f"measured ({m.source}: {m.name})"), eta)


@dataclass(frozen=True)
class BenchNeeds:
    """What a real bench must do to run ``params`` with amplitudes up to ``amplitude``
    (times in the schedule's unit, lengths in the scene's)."""

    fast_frame_interval: float   # the clamped end's frame, after the free end's: tau_f
    slow_frame_interval: float   # the quadrature on the slow ramp: tau_s / (ticks - 1)
    move_time: float             # L moves after a fast ramp for tau_K ln((Delta + c) / (theta + c)), c = tau_K Delta / tau_s
    motor_speed: float           # the largest dL/dt of the rule, at the clamped end: about rate (Delta - theta)
    largest_move: float          # one period's |dL| at Delta: about rate tau_K (Delta - theta (1 + ln(Delta/theta)))
    end_window: float            # a free or clamped end's frame this close to it: the slow ramp moves s by < precision

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def lines(self, unit: str = "", time_unit: str = "s") -> list[str]:
        u = f" {unit}" if unit and unit != "1" else ""
        return [f"camera: a frame {self.fast_frame_interval:.3g} {time_unit} after the free end's (the clamped "
                f"end, {1 / self.fast_frame_interval:.3g} frames/{time_unit}), then one every "
                f"{self.slow_frame_interval:.3g} {time_unit} on the slow ramp; a camera triggered at the ends "
                f"has {self.end_window:.3g} {time_unit} (the slow ramp moves s by the tracker's precision)",
                f"motor: up to {self.motor_speed:.3g}{u}/{time_unit}, moving for about {self.move_time:.3g} "
                f"{time_unit} after each fast ramp (largest move {self.largest_move:.3g}{u} a period)"]


def bench_needs(params: TemporalParams, amplitude: float, precision: float = 0.0) -> BenchNeeds:
    """The frame rate and motor speed ``params`` need at the largest amplitude |s_C - s_F|;
    ``precision``: the tracker's, a length (for ``end_window``; 0: not known)."""
    delta, theta = abs(float(amplitude)), params.theta
    over = delta > theta > 0
    drift = params.tau_K * delta / params.tau_s   # -u where the slow ramp settles it: u decays towards -drift
    move_time = params.tau_K * math.log((delta + drift) / (theta + drift)) if over else 0.0
    largest = abs(params.rate * steady_period_integral(params, delta))   # the exact one for a linear ramp
    e_f = math.exp(-params.tau_f / params.tau_K)   # the memory's filter of the fast ramp
    peak = delta * params.tau_K / params.tau_f * (1 - e_f) - e_f * drift   # u at the clamped end
    return BenchNeeds(params.tau_f, params.tau_s / (params.ticks - 1), move_time,
                      params.rate * max(peak - theta, 0.0), largest,
                      precision * params.tau_s / delta if delta > 0 else math.inf)

