"""nonlinear-39: a seeded generator of the paper's randomized nonlinear network (Sec. V).

39 nodes (13 fixed to an 80 x 60 cm frame, 26 free), 59 edges, 8 of them tunable (L1-L8),
in lab units (cm, N). Construction, deterministic in ``seed`` (docs/SCENES.md):

1. 13 frame nodes spread round the frame's perimeter (jittered), 26 free nodes drawn in
   the interior with a minimum spacing (dart throwing).
2. Delaunay triangulation; frame-frame edges dropped; then edges removed, longest-first
   with a seeded shuffle, down to 59, never leaving a free node with fewer than 3 edges or
   a frame node with none.
3. Edge types: 2 cubic compound springs (k3 = k / delta_ref^2, so the cubic term matters
   at the working extension), every other edge a tension-only extension spring with k in
   [8, 25] N/cm; 4 torsion springs at free nodes (k_theta in [50, 150] N cm/rad, at rest
   in the drawn geometry). Each edge's extension is drawn as 25-40 % of its length; the
   network is relaxed, and every edge left stretched less than 18 % gets a new, shorter
   rest length, until none is (pretension): the free states are under tension.
4. Output: the free node nearest the centre. Tunable: the 8 tension-only edges whose
   midpoints are nearest the output. The paper's tasks: task 1 stretches its input (a free
   node about 20 cm from the output) 3 cm straight away from the output (adds tension);
   task 2 pushes its input (another such node, on the other side) 3 cm straight towards
   the output (releases tension).
5. Each task's target is planted on its own, as the paper's tasks were each trainable to
   zero error alone: L*_t is drawn inside the tunable ranges separately for each task t and
   the task's output target is the output position of its free state at L*_t (variants
   "task1-solved", "task2-solved" start there). No L is known to solve both at once. The
   scene's own L is the middle of each range.
6. L7 is the tunable edge that, started too long, is slack in task 2 (not task 1) and
   is stretched further by task 2's clamped state, so the local rule keeps lengthening
   it. Variant "buckle" starts it too long (0.5 cm past the length at which it goes
   slack in task 2 with the other edges at the scene's L), with room in its range to
   grow further, reproducing the paper's failure. With a seeded draw of the other
   edges the window of lengths slack in task 2 only (under 1 cm wide) moves, so L7 may
   then start slack in both tasks, or in neither.

A seed is accepted only if every tension-only edge is taut in its task's free state at
L*_t and in both tasks' free states at the scene's L and at seeded draws, every free state is a certified minimum, and the
buckle variant is slack in task 2; otherwise the next sub-seed is tried.
"""
from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np
from scipy.spatial import Delaunay

from ..energy import edge_lengths
from ..errors import SceneError
from ..network import Hold, Network, make_network
from .model import Scene, Task

N_NODES, N_EDGES, N_FRAME, N_TUNABLE, N_CUBIC, N_TORSION = 39, 59, 13, 8, 2, 4
WIDTH, HEIGHT = 80.0, 60.0
MIN_SPACING = 8.0
STEP = 3.0                  # input displacement, cm
STRAIN = (0.25, 0.4)        # pre-stretch drawn per edge: extension / length
STRAIN_MIN = 0.18           # every edge at least this stretched in the relaxed network
PRETENSION_ROUNDS = 30
K_RANGE = (8.0, 25.0)       # N/cm
INPUT_DISTANCE = 20.0       # preferred input-output distance, cm
L_HALF_RANGE = 2.0          # tunable L in [L_mid - 2, L_mid + 2] cm (L7: more room to grow)
DRAW = (-1.5, 1.0)          # seeded starts draw L in L_mid + DRAW
PLANT = 0.9                 # L* = L_mid + U(-PLANT, PLANT)
MAX_ATTEMPTS = 50
BUCKLE_NAME = "L7"
BUCKLE_MARGIN = 0.5         # the buckle variant starts L7 this far past going slack, cm
BUCKLE_STEP = 0.25
BUCKLE_SEARCH = 8.0


def _relax(net: Network, hold: Hold, x0=None):
    from ..solvers import relax  # local: solvers import the network model, not scenes
    r = relax(net, hold, x0, method="newton", ftol=1e-10)
    if not r.success or r.is_minimum is False:
        return None
    return r


def _frame_nodes(rng: np.random.Generator) -> np.ndarray:
    perimeter = 2 * (WIDTH + HEIGHT)
    t = (np.arange(N_FRAME) + rng.uniform(-0.25, 0.25, N_FRAME)) * perimeter / N_FRAME
    t = (t + rng.uniform(0, perimeter)) % perimeter
    pts = []
    for v in t:
        if v < WIDTH:
            pts.append([v, 0.0])
        elif v < WIDTH + HEIGHT:
            pts.append([WIDTH, v - WIDTH])
        elif v < 2 * WIDTH + HEIGHT:
            pts.append([2 * WIDTH + HEIGHT - v, HEIGHT])
        else:
            pts.append([0.0, perimeter - v])
    return np.array(pts)


def _free_nodes(rng: np.random.Generator, frame: np.ndarray) -> np.ndarray:
    pts: list[np.ndarray] = []
    margin = 6.0
    for _ in range(20000):
        p = rng.uniform([margin, margin], [WIDTH - margin, HEIGHT - margin])
        near = np.concatenate([frame, np.array(pts).reshape(-1, 2)])
        if np.min(np.linalg.norm(near - p, axis=1)) >= MIN_SPACING:
            pts.append(p)
            if len(pts) == N_NODES - N_FRAME:
                return np.array(pts)
    raise SceneError("nonlinear-39: could not place the free nodes")


def _edges(rng: np.random.Generator, x: np.ndarray, frame: np.ndarray) -> np.ndarray:
    tri = Delaunay(x)
    pairs = np.concatenate([tri.simplices[:, [0, 1]], tri.simplices[:, [1, 2]], tri.simplices[:, [2, 0]]])
    edges = np.unique(np.sort(pairs, axis=1), axis=0)
    edges = edges[~(frame[edges[:, 0]] & frame[edges[:, 1]])]
    length = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1)
    order = np.argsort(-(length * rng.uniform(0.7, 1.3, len(edges))))
    keep = np.ones(len(edges), dtype=bool)
    degree = np.bincount(edges.ravel(), minlength=len(x))
    for e in order:
        if keep.sum() == N_EDGES:
            break
        i, j = edges[e]
        need = [3 if not frame[v] else 1 for v in (i, j)]
        if degree[i] > need[0] and degree[j] > need[1]:
            keep[e] = False
            degree[i] -= 1
            degree[j] -= 1
    if keep.sum() != N_EDGES:
        raise SceneError("nonlinear-39: could not prune to 59 edges")
    return edges[keep]


def _pretension(net: Network, rng: np.random.Generator):
    """Shorten the rest length of every edge stretched less than STRAIN_MIN (re-drawing
    its strain) and relax again, until all are: the relaxed network is under tension.
    Returns the network with positions at that equilibrium, or None."""
    x = None
    for _ in range(PRETENSION_ROUNDS):
        r = _relax(net, Hold.frame(net), x)
        if r is None:
            return None
        x = r.x
        s = edge_lengths(x, net.edges)
        low = (s - net.l) < STRAIN_MIN * s
        if not low.any():
            return net.with_positions(x)
        l = net.l.copy()
        l[low] = s[low] * (1 - rng.uniform(*STRAIN, int(low.sum())))
        net = replace(net, l=l)
    return None


def _torsion(rng: np.random.Generator, x, edges, frame, exclude) -> np.ndarray:
    candidates = [v for v in rng.permutation(len(x)) if not frame[v] and v not in exclude]
    trip = []
    for v in candidates[:N_TORSION]:
        nb = np.concatenate([edges[edges[:, 0] == v, 1], edges[edges[:, 1] == v, 0]])
        a, b = rng.choice(nb, 2, replace=False)
        trip.append([a, v, b])
    return np.array(trip, dtype=np.int64)


@lru_cache(maxsize=8)
def _generate(seed: int) -> dict:
    for attempt in range(MAX_ATTEMPTS):
        out = _attempt(np.random.default_rng([seed, attempt]))
        if out is not None:
            out["attempt"] = attempt
            return out
    raise SceneError(f"nonlinear-39: no valid network for seed {seed} in {MAX_ATTEMPTS} attempts")


def _attempt(rng: np.random.Generator):
    frame_pts = _frame_nodes(rng)
    x = np.concatenate([frame_pts, _free_nodes(rng, frame_pts)])
    frame = np.arange(N_NODES) < N_FRAME
    edges = _edges(rng, x, frame)
    E = len(edges)
    s0 = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1)
    k = rng.uniform(*K_RANGE, E)
    centre = np.array([WIDTH / 2, HEIGHT / 2])
    free_idx = np.flatnonzero(~frame)
    out_node = int(free_idx[np.argmin(np.linalg.norm(x[free_idx] - centre, axis=1))])
    mid = 0.5 * (x[edges[:, 0]] + x[edges[:, 1]])
    by_distance = np.argsort(np.linalg.norm(mid - x[out_node], axis=1))
    tunable = by_distance[:N_TUNABLE]
    others = np.setdiff1d(np.arange(E), tunable)
    cubic = rng.choice(others, N_CUBIC, replace=False)
    tension = np.ones(E, dtype=bool)
    tension[cubic] = False
    delta = rng.uniform(*STRAIN, E) * s0
    k3 = np.zeros(E)
    k3[cubic] = k[cubic] / delta[cubic] ** 2  # cubic term = linear term at the drawn extension
    trip = _torsion(rng, x, edges, frame, {out_node})
    base = make_network(x, edges, k=k, l=s0 - delta, L=0.0, k3=k3, tension_only=tension,
                        fixed=np.repeat(frame[:, None], 2, axis=1), triplets=trip,
                        k_theta=rng.uniform(50.0, 150.0, N_TORSION))
    base = _pretension(base, rng)
    if base is None:
        return None
    x, rest = base.positions, base.l
    spring_l = rest.copy()
    L = np.zeros(E)
    spring_l[tunable] = rest[tunable] * rng.uniform(0.3, 0.45, N_TUNABLE)  # spring; the rest is turnbuckle
    L[tunable] = rest[tunable] - spring_l[tunable]
    if np.any(L[tunable] < L_HALF_RANGE):
        return None  # a turnbuckle cannot reach a negative length: draw again
    L_min = np.full(E, -1e300)
    L_max = np.full(E, 1e300)
    L_min[others], L_max[others] = L[others], L[others]
    L_min[tunable] = L[tunable] - L_HALF_RANGE
    L_max[tunable] = L[tunable] + L_HALF_RANGE
    # inputs: free nodes about INPUT_DISTANCE from the output, on different sides
    dist = np.linalg.norm(x - x[out_node], axis=1)
    cand = [v for v in free_idx[np.argsort(np.abs(dist[free_idx] - INPUT_DISTANCE))] if v != out_node]
    in1 = int(cand[0])
    d1 = (x[in1] - x[out_node]) / dist[in1]
    in2 = next((int(v) for v in cand[1:] if np.dot((x[v] - x[out_node]) / dist[v], d1) < 0), None)
    if in2 is None:
        return None
    net = make_network(x, edges, k=k, l=spring_l, L=L, L_min=L_min, L_max=L_max, k3=k3,
                       tension_only=tension, fixed=base.fixed, triplets=trip,
                       k_theta=base.k_theta, theta0=base.theta0)
    inputs = {1: (in1, x[in1] + STEP * (x[in1] - x[out_node]) / np.linalg.norm(x[in1] - x[out_node])),
              2: (in2, x[in2] - STEP * (x[in2] - x[out_node]) / np.linalg.norm(x[in2] - x[out_node]))}
    holds = {t: Hold.frame(net).also([v, v], [0, 1], p) for t, (v, p) in inputs.items()}
    # each task's target is planted from its own L*: reachable alone, not necessarily together
    L_star, targets = {}, {}
    for t, hold in holds.items():
        L_star[t] = L.copy()
        L_star[t][tunable] = L[tunable] + rng.uniform(-PLANT, PLANT, N_TUNABLE)
        r = _relax(net.with_L(L_star[t]), hold)
        if r is None or len(r.slack_edges):
            return None
        targets[t] = r.x[out_node].copy()
    if not _taut(net, holds, tunable, rng):
        return None
    # L7: a tunable edge that, once too long, is slack in task 2 (not in task 1) and that
    # task 2's clamped state stretches further, so the local rule keeps lengthening it
    choice = _buckle_edge(net, holds, tunable, targets, out_node)
    if choice is None:
        return None
    buckle, buckle_L = choice
    L_max[buckle] = max(L_max[buckle], buckle_L + L_HALF_RANGE)
    net = replace(net, L_max=L_max)
    return dict(net=net, tunable=tunable, buckle=buckle, buckle_L=buckle_L, inputs=inputs,
                targets=targets, out_node=out_node, L_star=L_star, cubic=cubic)


def _slack_length(net: Network, hold: Hold, e: int, x0=None):
    """BUCKLE_MARGIN plus the smallest L above the scene's (to BUCKLE_STEP, by bisection) at
    which edge e is slack in the relaxed state of ``hold``; None if not within BUCKLE_SEARCH."""
    def slack(dL: float):
        r = _relax(_with(net, e, net.L[e] + dL), hold, x0)
        return None if r is None else e in r.slack_edges

    lo, hi = 0.0, BUCKLE_SEARCH
    if slack(hi) is not True:
        return None
    while hi - lo > BUCKLE_STEP:
        mid = 0.5 * (lo + hi)
        state = slack(mid)
        if state is None:
            return None
        lo, hi = (lo, mid) if state else (mid, hi)
    return float(net.L[e] + hi + BUCKLE_MARGIN)


def _buckle_edge(net: Network, holds: dict, tunable, targets: dict, out_node: int):
    """(edge, L) of the tunable edge whose slack-in-task-2 start gets the largest
    lengthening update from task 2 (s_C - s_F > 0 at eta = 1), or None."""
    best = None
    start = {t: _relax(net, h).x for t, h in holds.items()}
    clamp = holds[2].also([out_node, out_node], [0, 1], targets[2])
    for e in (int(e) for e in tunable):
        # cheap screen at the longest length searched: slack in task 2 and lengthened by it
        if _growth(net, holds[2], clamp, e, net.L[e] + BUCKLE_SEARCH, start[2]) is None:
            continue
        buckle_L = _slack_length(net, holds[2], e, start[2])
        if buckle_L is None:
            continue
        r1 = _relax(_with(net, e, buckle_L), holds[1], start[1])
        grow = _growth(net, holds[2], clamp, e, buckle_L, start[2])
        if r1 is None or e in r1.slack_edges or grow is None:
            continue
        if best is None or grow > best[2]:
            best = (e, buckle_L, grow)
    return None if best is None else best[:2]


def _with(net: Network, e: int, value: float) -> Network:
    L = net.L.copy()
    L[e] = value
    return net.with_L(L)


def _growth(net: Network, free: Hold, clamp: Hold, e: int, value: float, x0):
    """s_C - s_F of edge e at L_e = value if it is slack in the free state and grows, else None."""
    trial = _with(net, e, value)
    rf = _relax(trial, free, x0)
    if rf is None or e not in rf.slack_edges:
        return None
    rc = _relax(trial, clamp, rf.x)
    if rc is None:
        return None
    grow = float(edge_lengths(rc.x, net.edges)[e] - edge_lengths(rf.x, net.edges)[e])
    return grow if grow > 0 else None


def _taut(net: Network, holds: dict, tunable, rng: np.random.Generator) -> bool:
    """Every free state taut and a certified minimum at the scene's L and at seeded draws."""
    draws = [net.L]
    for _ in range(4):
        L = net.L.copy()
        L[tunable] += rng.uniform(*DRAW, len(tunable))
        draws.append(L)
    for L in draws:
        for hold in holds.values():
            r = _relax(net.with_L(L), hold)
            if r is None or len(r.slack_edges):
                return False
    return True


def build(seed: int = 0) -> Scene:
    g = _generate(int(seed))
    net, tunable, out_node = g["net"], [int(e) for e in g["tunable"]], g["out_node"]
    tasks = {}
    for t, name in ((1, "task1"), (2, "task2")):
        node, pos = g["inputs"][t]
        target = g["targets"][t]
        tasks[name] = Task(name, inputs=[(node, 0, pos[0]), (node, 1, pos[1])],
                           outputs=[(out_node, 0, target[0]), (out_node, 1, target[1])])
    names = [e for e in tunable if e != g["buckle"]]
    edge_names = {f"L{i + 1}": e for i, e in enumerate(names[:6])}
    edge_names[BUCKLE_NAME] = g["buckle"]
    edge_names["L8"] = names[6]
    tunable_order = [edge_names[f"L{i}"] for i in range(1, 9)]
    for i, e in enumerate(int(c) for c in g["cubic"]):
        edge_names[f"cubic{i + 1}"] = e
    low = [float(net.L[e] + DRAW[0]) for e in tunable_order]
    high = [float(net.L[e] + DRAW[1]) for e in tunable_order]
    return Scene(
        name="nonlinear-39",
        description=f"Randomized nonlinear network (paper Sec. V), generator seed {seed}: 39 nodes, "
                    "59 edges, 13 frame nodes, 8 tunable (L1-L8), tension-only, cubic and torsion "
                    "springs; two allostery tasks sharing one output node.",
        network=net, units={"length": "cm", "force": "N"},
        task_sets={"alternating": [tasks["task1"], tasks["task2"]], "task1": [tasks["task1"]],
                   "task2": [tasks["task2"]]},
        default_task_set="alternating", tunable=tunable_order,
        defaults={"alpha": 0.84, "eta": 1.0, "steps": 40, "ftol": 1e-9, "quantum": 0.079,
                  "noise": 0.1, "error_threshold": 0.1},
        initial={"method": "uniform", "low": low, "high": high,
                 "variants": {"buckle": {
                     "description": f"{BUCKLE_NAME} starts {BUCKLE_MARGIN:g} cm longer than the length at which it "
                                    "goes slack in task 2 with the other edges at the scene's L (paper Fig. 6)",
                     "set": [[g["buckle"], float(g["buckle_L"])]]},
                     **{f"{name}-solved": {
                         "description": f"the planted L*_{t} that solves {name} alone (its target is the "
                                        f"free-state output there; the other task is not solved by it)",
                         "set": [[e, float(g["L_star"][t][e])] for e in tunable_order]}
                        for t, name in ((1, "task1"), (2, "task2"))}}},
        goal={"description": "each task alone is solved by its planted L*_t (variants task1-solved, "
                             "task2-solved); no L is known to solve both at once"},
        node_names={"output": out_node, "input1": g["inputs"][1][0], "input2": g["inputs"][2][0]},
        edge_names=edge_names,
    )
