"""The `random` scene: a generated 2-D network for scaling, with one allostery task.

Wraps ``physics_server.generate.random_network(n_edges, seed)`` (pruned Delaunay, hull
fixed, under tension). The task is drawn from the same seed: the free node nearest the
centre is the output, the free node farthest from it (but not on the hull) the input; the
input moves by a tenth of the typical edge length away from the output, and the output's
target is its reference position moved a twentieth of an edge length along that direction.
Every edge is tunable. Whether the target is reachable within the L range is not checked
here (large networks have many more tunable edges than output DOFs).
"""
from __future__ import annotations

import numpy as np

from ..generate import random_network
from .model import Scene, Task

DEFAULT_SIZE = 200
INPUT_STEP = 0.1    # input displacement, in typical edge lengths (~1 at unit density)
# the generated scenes' defaults (2-D and 3-D): L learns in tens of steps at these
DEFAULTS = {"alpha": 0.5, "eta": 1.0, "steps": 50, "ftol": 1e-10, "quantum": 0.0, "noise": 0.0,
            "error_threshold": 1e-4}
OUTPUT_STEP = 0.05  # output target displacement, likewise


def build(size: int | None = None, seed: int | None = None) -> Scene:
    size = DEFAULT_SIZE if size is None else size
    seed = 0 if seed is None else seed
    net = random_network(size, seed)
    x = net.positions
    inp, out = input_output(x, ~net.fixed.any(axis=1))
    away = (x[inp] - x[out]) / max(np.linalg.norm(x[inp] - x[out]), 1e-12)
    rng = np.random.default_rng([seed, 1])
    turn = rng.uniform(-np.pi / 2, np.pi / 2)
    c, s = np.cos(turn), np.sin(turn)
    out_dir = np.array([c * away[0] - s * away[1], s * away[0] + c * away[1]])
    x_in = x[inp] + INPUT_STEP * away
    x_out = x[out] + OUTPUT_STEP * out_dir
    task = Task("allostery", inputs=[(inp, 0, x_in[0]), (inp, 1, x_in[1])],
                outputs=[(out, 0, x_out[0]), (out, 1, x_out[1])])
    return Scene(
        name="random",
        description=f"Random 2-D linear-spring network, about {size} edges, seed {seed}: pruned "
                    "Delaunay, hull fixed, under tension; one allostery task, every edge tunable.",
        network=net, units={"length": "1", "force": "1"}, task_sets={"allostery": [task]},
        default_task_set="allostery", tunable=range(net.n_edges), defaults=DEFAULTS,
        initial={"method": "fixed"}, node_names={"input": inp, "output": out},
    )


def input_output(x: np.ndarray, free_nodes: np.ndarray) -> tuple[int, int]:
    """(input, output) of a generated scene's task: the output is the free node nearest the
    free nodes' centre, the input the free node at about a quarter of the network's width
    (along x) from it. The 2-D and 3-D random scenes choose alike."""
    free = np.flatnonzero(free_nodes)
    centre = x[free].mean(axis=0)
    out = int(free[np.argmin(np.linalg.norm(x[free] - centre, axis=1))])
    far = np.linalg.norm(x[free] - x[out], axis=1)
    inp = int(free[np.argmin(np.abs(far - 0.25 * np.ptp(x[:, 0])))])
    return inp, out
