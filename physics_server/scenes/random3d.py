"""The `random-3d` scene: a generated 3-D network with one 3-D allostery task.

Wraps ``physics_server.generate.random_network_3d(n_edges, seed)`` (pruned Delaunay
tetrahedralisation, hull fixed, relaxed under tension: the reference state is an
equilibrium). The task is chosen from the seed as the 2-D ``random`` scene chooses it: the
free node nearest the centre is the output, the free node at about a quarter of the
network's width from it the input; the input moves a tenth of a typical edge length away
from the output (all three axes held), and the output's target is its reference position
moved a twentieth of an edge length along a seeded direction in the half-space facing
away from the input (the 3-D counterpart of the 2-D scene's turn within +-90 degrees).
Every edge is tunable.
"""
from __future__ import annotations

import numpy as np

from ..generate import random_network_3d
from .model import Scene, Task
from .random_scene import DEFAULTS, INPUT_STEP, OUTPUT_STEP, input_output

DEFAULT_SIZE = 300


def build(size: int | None = None, seed: int | None = None) -> Scene:
    """The scene of about ``size`` edges (default 300) drawn from ``seed`` (default 0)."""
    size = DEFAULT_SIZE if size is None else size
    seed = 0 if seed is None else seed
    net = random_network_3d(size, seed)
    inp, out = input_output(net.positions, ~net.fixed.any(axis=1))
    x = net.positions
    away = _unit(x[inp] - x[out])
    out_dir = _half_space_direction(away, np.random.default_rng([seed, 1]))
    x_in = x[inp] + INPUT_STEP * away
    x_out = x[out] + OUTPUT_STEP * out_dir
    task = Task("allostery", inputs=[(inp, a, x_in[a]) for a in range(3)],
                outputs=[(out, a, x_out[a]) for a in range(3)])
    return Scene(
        name="random-3d",
        description=f"Random 3-D linear-spring network, about {size} edges, seed {seed}: pruned "
                    "Delaunay tetrahedralisation, hull fixed, relaxed under tension; one 3-D "
                    "allostery task, every edge tunable.",
        network=net, units={"length": "1", "force": "1"}, task_sets={"allostery": [task]},
        default_task_set="allostery", tunable=range(net.n_edges), defaults=DEFAULTS,
        initial={"method": "fixed"}, node_names={"input": inp, "output": out},
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _half_space_direction(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A unit vector uniform on the hemisphere around ``axis``."""
    v = _unit(rng.standard_normal(3))
    return v if v @ axis >= 0 else -v
