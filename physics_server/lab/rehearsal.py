"""A simulated bench for rehearsing a lab run: the whole loop without the table.

``RehearsalBench`` is a ``CameraBench`` whose camera photographs a simulated network: a
``physics_server.measure.Physics`` of the scene whose turnbuckles are the agents' (the L
the operator agents report, i.e. what their scripted answers say they turned, is set on the
simulated turnbuckles), relaxed in each setting's hold, drawn by
``physics_server.camera.render`` with the lab's nuisances (sensor noise, blur, uneven
light, vignette; a slightly rotated, shifted camera) and tracked by the same tracker as a
real photo, calibration found in each frame. Each measurement carries the truth, so the
record can say how far the tracker was from it.

``faults``: {frame index (1-based): "extra" | "missing"}: that frame gets a stray pink blob
or loses a marker, to rehearse a bad photo. ``slip`` (length): each turnbuckle the agents
report moved ends up off by a seeded N(0, slip^2) from what they report (a person who
miscounts a little and says "done"): the learning is error-driven, and the photos see it;
a turnbuckle seen more than half a quantum off is asked again (bench.py), and the scripted
operator then turns it as told. ``lazy``: the first ``lazy`` turnbuckles the agents report
moved are not turned at all (an operator who says "done" without turning) until asked again.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Mapping, Optional

import numpy as np

from ..camera import Nuisance, fit_camera, marker_positions, render_frame
from ..energy import Energy
from ..measure import Physics
from ..network import Hold
from ..solvers import relax
from ..measure import RelaxationFailed
from .bench import CameraBench, Measurement, Setting

FAULTS = ("extra", "missing")


class RehearsalBench(CameraBench):
    """See the module docstring. ``size``: the camera's pixels; ``seed``: its nuisances."""

    def __init__(self, scene, seed: int = 0, size=(1600, 1200), nuisance: Nuisance = Nuisance(),
                 rotation_deg: float = 1.5, joints: bool = True, faults: Optional[Mapping[int, str]] = None,
                 ftol: Optional[float] = None, slip: float = 0.0, lazy: int = 0, retries: int = 0,
                 tell=lambda s: None) -> None:
        super().__init__(scene, self._photo, tell=tell, joints=joints, retries=retries)
        self.physics = Physics(scene, noise=0.0)
        self._energy = Energy(self.physics.net)
        self.ftol = float(ftol if ftol is not None else scene.defaults.get("ftol", 1e-10))
        net = scene.network
        self.camera = fit_camera(marker_positions(net.positions, net.edges, net.L, joints), size,
                                 rotation_deg=rotation_deg, shift_px=(11.3, -7.9))
        self.size, self.nuisance, self.seed = tuple(size), nuisance, int(seed)
        self.faults = {int(k): str(v) for k, v in (faults or {}).items()}
        for v in self.faults.values():
            if v not in FAULTS:
                raise ValueError(f"rehearsal fault {v!r}: one of {', '.join(FAULTS)}")
        self.frames = 0
        if not (np.isfinite(slip) and slip >= 0):
            raise ValueError(f"rehearsal slip must be a length >= 0, got {slip!r}")
        self.slip = float(slip)
        if int(lazy) < 0:
            raise ValueError(f"rehearsal lazy must be a count >= 0, got {lazy!r}")
        self.lazy = int(lazy)
        self._rng = np.random.default_rng([self.seed, 7919])
        self._reported = {int(e): float(net.L[e]) for e in scene.tunable}
        self._x: dict[str, np.ndarray] = {}
        self._truth: Optional[np.ndarray] = None

    def turnbuckles(self, L: Mapping[int, float]) -> None:
        super().turnbuckles(L)
        net = self.physics.net
        actual = {}
        for e, v in L.items():
            e, v = int(e), float(v)
            if self.lazy > 0 and v != self._reported.get(e):
                self.lazy -= 1
                v = float(net.L[e])  # "done", and not turned
            elif self.slip > 0 and v != self._reported.get(e):
                v = float(np.clip(v + self.slip * self._rng.standard_normal(), net.L_min[e], net.L_max[e]))
            elif self.slip > 0:
                v = float(net.L[e])  # not turned: stays where it really is
            self._reported[e] = float(L[e])
            actual[e] = v
        self.physics.set_tunable_L(actual)
        self._energy = self._energy.with_network(self.physics.net)

    def turn_again(self, misses) -> None:
        """Asked again, the scripted operator turns each turnbuckle to what its agent reported."""
        self.physics.set_tunable_L({m.edge: self._reported[m.edge] for m in misses})
        self._energy = self._energy.with_network(self.physics.net)

    def _photo(self, setting: Setting) -> tuple[np.ndarray, str]:
        hold = Hold(setting.mask, setting.values)
        x0 = self._x.get(setting.task)
        result = relax(self.physics.net, hold, x0=x0, ftol=self.ftol, energy=self._energy, certify=False)
        if not result.success:
            raise RelaxationFailed(f"rehearsal bench: the {setting.name} state did not relax: {result.message}")
        x = np.asarray(result.x, float)
        if setting.phase == "free":
            self._x[setting.task] = x
        self.frames += 1
        net = self.physics.net
        fault = self.faults.get(self.frames)
        extra, omit = (), ()
        if fault == "extra":
            extra = [self.camera.to_pixel(0.5 * (x[0] + x[-1]))]
        elif fault == "missing":
            omit = [len(x) - 1]
        rendered = render_frame(x, self.camera, edges=net.edges, L=net.L, joints=self.joints, size=self.size,
                                nuisance=self.nuisance, seed=self.seed * 100003 + self.frames,
                                extra_px=extra, omit=omit)
        self._truth = x
        return rendered.frame, f"rehearsal frame {self.frames} ({setting.name})"

    def measure(self, setting: Setting) -> Measurement:
        m = super().measure(setting)
        return replace(m, source="rehearsal", truth=self._truth)
