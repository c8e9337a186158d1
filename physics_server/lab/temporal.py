"""The temporal rule at the bench: each tick of the teacher's sawtooth is a camera frame.

The ticks themselves are the bench's physics service's (service.py, ``MeasuredService``): a
tick is a relax request (free at index 0, clamped at lambda eta from the measured free
positions after), which it measures instead, in process or hosted by the physics server
(supervisor/cli/lab_temporal.py).

``bench_needs`` says what a real bench must do for a schedule: the frame rate on the fast
ramp (the clamped end must be seen within tau_f), the quadrature's frame rate on the slow
ramp, and the motor speed (the rule moves L for about tau_K ln(Delta / theta) after each
fast ramp, at up to about rate (Delta - theta)). docs/LAB.md, docs/TEMPORAL.md "At a bench".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from edge_agent.core.temporal import TemporalParams, steady_period_integral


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

