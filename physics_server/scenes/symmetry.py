"""The symmetry network (paper Sec. IV and Appendix C), in lab and in simulation units.

Geometry (the paper gives only the 45 cm x 40 cm frame, so this is our choice; see
docs/SCENES.md): x = 0 is the frame's vertical midline, y = 0 its bottom rail. The four
frame nodes sit at the frame's corners, (-W/2, 0), (W/2, 0), (-W/2, H), (W/2, H). The
source (lower internal node) joins the bottom corners by edges L1 (left) and L2 (right);
the target (upper) joins the top corners by L4 (left) and L5 (right); L3 joins source and
target. Corners make the outer edges as long and as close to horizontal as the frame
allows, which gives the strongest coupling of x_source and x_target to L1 - L2 and L4 - L5
and keeps every edge in tension over the turnbuckle range.

Tasks: "two-output" holds y_source at its equilibrium value y_eq (source fully free, all
L at the middle of their range) and asks x_target = x_source = 0; "one-output" asks
x_target = 0 at y_source = y_eq and at y_source near the bottom rail (H/40 above it),
alternating. The goal is L1 = L2 and L4 = L5 (any L3).

All edges are linear springs: the paper's extension springs are pre-stretched so they
never go slack, and then the linear law is the honest minimal model.

The simulation scene is the lab network in units of 8 cm with k = 1: the lab's rest lengths
l + L in [17.5, 21.5] cm become l + L with l = 1.6875 and L in [0.5, 1.0]. Equilibrium
positions do not depend on a uniform k, so both scenes learn alike (up to the lab's
half-turn quantum and measurement noise).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..network import make_network
from .model import Scene, Task

# node indices
BL, BR, TL, TR, SOURCE, TARGET = range(6)
EDGES = [[SOURCE, BL], [SOURCE, BR], [SOURCE, TARGET], [TARGET, TL], [TARGET, TR]]


@dataclass(frozen=True)
class Units:
    name: str
    width: float
    height: float
    k: float
    l: float
    L_min: float
    L_max: float
    units: dict
    defaults: dict
    min_detune: float  # |L1 - L2| and |L4 - L5| of a seeded start at least this
    low: float         # seeded starts draw L in [low, high]
    high: float
    description: str


LAB = Units(
    name="symmetry", width=45.0, height=40.0, k=27.8, l=5.5, L_min=12.0, L_max=16.0,
    units={"length": "cm", "force": "N"},
    defaults={"alpha": 0.4, "eta": 1.0, "steps": 30, "ftol": 1e-9, "quantum": 0.079,
              "noise": 0.1, "error_threshold": 0.28},
    min_detune=0.8, low=12.0, high=16.0,
    description="Symmetry network in lab units: 45 x 40 cm frame, corner frame nodes, source and "
                "target on the midline when symmetric; k = 27.8 N/cm, l = 5.5 cm, L in [12, 16] cm "
                "(paper Sec. IV).")
SIM = Units(
    name="symmetry-sim", width=45.0 / 8, height=40.0 / 8, k=1.0, l=1.6875, L_min=0.5, L_max=1.0,
    units={"length": "1", "force": "1"},
    defaults={"alpha": 0.4, "eta": 1.0, "steps": 40, "ftol": 1e-11, "quantum": 0.0,
              "noise": 0.0, "error_threshold": 1e-6},
    min_detune=0.1, low=0.5, high=1.0,
    description="Symmetry network in the paper's simulation units (k = 1, L in [0.5, 1.0]): the lab "
                "network with lengths in units of 8 cm, l = 1.6875 so that l + L spans the lab's "
                "17.5-21.5 cm (paper Sec. IV B).")


def _symmetric_state(u: Units, L: float) -> tuple[float, float]:
    """(y_source, y_target) of the fully free symmetric network with every L equal.

    Top-bottom mirror symmetry puts y_target = H - y_source; the source's vertical force
    balance 2 T1 sin(phi1) = T3 is then one equation in y_source.
    """
    half, rest = u.width / 2, u.l + L

    def balance(ys: float) -> float:
        s1 = np.hypot(half, ys)
        return 2 * u.k * (s1 - rest) * ys / s1 - u.k * (u.height - 2 * ys - rest)

    ys = _bisect(balance, 0.0, u.height / 2)
    return ys, u.height - ys


def _bisect(f: Callable[[float], float], a: float, b: float) -> float:
    """The root of ``f`` in [a, b] (signs differ at the ends) to the last float: bisection
    until the midpoint is an end. Here rather than scipy's brentq, whose import (scipy.optimize,
    0.4 s of CPU) every process of a bus run paid for one root."""
    fa = f(a)
    while True:
        mid = 0.5 * (a + b)
        if mid in (a, b):
            return a if abs(fa) <= abs(f(b)) else b
        fm = f(mid)
        if fm == 0.0:
            return mid
        if (fm < 0.0) == (fa < 0.0):
            a, fa = mid, fm
        else:
            b = mid


def build(u: Units) -> Scene:
    mid = 0.5 * (u.L_min + u.L_max)
    ys_eq, yt_eq = _symmetric_state(u, mid)
    ys_bottom = u.height / 40
    W, H = u.width / 2, u.height
    positions = [[-W, 0.0], [W, 0.0], [-W, H], [W, H], [0.0, ys_eq], [0.0, yt_eq]]
    fixed = [[True, True]] * 4 + [[False, False]] * 2
    net = make_network(positions, EDGES, k=u.k, l=u.l, L=mid, L_min=u.L_min, L_max=u.L_max, fixed=fixed)
    x, y = 0, 1
    two = [Task("y_source=eq", inputs=[(SOURCE, y, ys_eq)], outputs=[(TARGET, x, 0.0), (SOURCE, x, 0.0)])]
    one = [Task("y_source=eq", inputs=[(SOURCE, y, ys_eq)], outputs=[(TARGET, x, 0.0)]),
           Task("y_source=bottom", inputs=[(SOURCE, y, ys_bottom)], outputs=[(TARGET, x, 0.0)])]
    return Scene(
        name=u.name, description=u.description, network=net, units=u.units,
        task_sets={"two-output": two, "one-output": one}, default_task_set="two-output",
        tunable=range(5), defaults=u.defaults,
        initial={"method": "uniform", "low": u.low, "high": u.high,
                 "detune": [{"edges": [0, 1], "min_diff": u.min_detune},
                            {"edges": [3, 4], "min_diff": u.min_detune}]},
        goal={"description": "left-right symmetric: L1 = L2 and L4 = L5 (L3 free)",
              "equal": [[0, 1], [3, 4]]},
        node_names={"bottom-left": BL, "bottom-right": BR, "top-left": TL, "top-right": TR,
                    "source": SOURCE, "target": TARGET},
        edge_names={f"L{i + 1}": i for i in range(5)},
    )


def build_lab() -> Scene:
    return build(LAB)


def build_sim() -> Scene:
    return build(SIM)
