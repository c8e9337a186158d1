"""How a seed draws a scene's initial turnbuckle lengths L (the ``initial`` field).

    {"method": "fixed"}                       L as written in the scene; a seed changes nothing
    {"method": "uniform",                     each tunable edge L ~ U(low, high), seeded
     "low": 0.5, "high": 1.0,                 numbers, or one per tunable edge; default: range
     "detune": [{"edges": [0, 1], "min_diff": 0.1}],   redraw until |L_a - L_b| >= min_diff
     "variants": {"buckle": {"description": "...", "set": [[6, 16.0]]}}}

Without a seed the scene's own L is used (so an exported seeded scene re-imports to the same
start). A variant's ``set`` pairs (edge, L) override the draw, e.g. the paper's buckling
failure in nonlinear-39 starts its edge L7 too long.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import numpy as np

from ..errors import SceneError

if TYPE_CHECKING:
    from .model import Scene

METHODS = ("fixed", "uniform")
KEYS = {"fixed": {"method", "variants"},
        "uniform": {"method", "low", "high", "detune", "variants"}}
MAX_DRAWS = 10_000


def _bounds(scene: "Scene") -> tuple[np.ndarray, np.ndarray]:
    spec, net = scene.initial, scene.network
    tun = np.array(scene.tunable, dtype=np.int64)
    out = []
    for key, default in (("low", net.L_min[tun]), ("high", net.L_max[tun])):
        v = spec.get(key)
        arr = default if v is None else np.broadcast_to(np.asarray(v, float), tun.shape)
        out.append(np.array(arr, dtype=float))
    return out[0], out[1]


def check_initial(scene: "Scene") -> None:
    """Validate ``scene.initial`` against the scene (names the bad field)."""
    spec, net = scene.initial, scene.network
    method = spec.get("method", "fixed")
    if method not in METHODS:
        raise SceneError(f"initial.method: expected one of {list(METHODS)}, got {method!r}")
    for key in spec:
        if key not in KEYS[method]:
            raise SceneError(f"initial.{key}: unknown key for method {method!r} "
                             f"(known: {', '.join(sorted(KEYS[method]))})")
    if method == "uniform":
        for key in ("low", "high"):
            v = spec.get(key)
            if v is not None and np.ndim(v) == 1 and len(v) != len(scene.tunable):
                raise SceneError(f"initial.{key}: expected a number or {len(scene.tunable)} numbers")
        low, high = _bounds(scene)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))) or np.any(low > high) \
                or np.any(np.abs(low) >= 1e300) or np.any(np.abs(high) >= 1e300):
            raise SceneError("initial.low/high: need finite low <= high (the edges have no finite range)")
        tun = np.array(scene.tunable, dtype=np.int64)
        if np.any(low < net.L_min[tun]) or np.any(high > net.L_max[tun]):
            raise SceneError("initial.low/high: outside the tunable edges' [L_min, L_max]")
        for i, rule in enumerate(spec.get("detune", ())):
            for e in rule["edges"]:
                if e not in scene.tunable:
                    raise SceneError(f"initial.detune[{i}].edges: edge {e} is not tunable")
    for name, variant in spec.get("variants", {}).items():
        for j, (e, value) in enumerate(variant.get("set", ())):
            where = f"initial.variants.{name}.set[{j}]"
            if not 0 <= e < net.n_edges:
                raise SceneError(f"{where}: edge {e} out of range 0..{net.n_edges - 1}")
            if not net.L_min[e] <= value <= net.L_max[e]:
                raise SceneError(f"{where}: L = {value} outside [{net.L_min[e]}, {net.L_max[e]}]")


def initial_L(scene: "Scene", seed: Optional[int] = None, variant: Optional[str] = None) -> np.ndarray:
    """(E,) initial L: the scene's own L, or a seeded draw, then the variant's overrides."""
    spec = scene.initial
    L = np.array(scene.network.L, dtype=float)
    if seed is not None and spec.get("method", "fixed") == "uniform":
        L[list(scene.tunable)] = _draw(scene, int(seed))
    if variant is not None:
        variants = spec.get("variants", {})
        if variant not in variants:
            raise SceneError(f"initial variant {variant!r} not in scene {scene.name!r} "
                             f"(known: {', '.join(variants) or 'none'})")
        for e, value in variants[variant].get("set", ()):
            L[int(e)] = float(value)
    return L


def _draw(scene: "Scene", seed: int) -> np.ndarray:
    low, high = _bounds(scene)
    index = {e: i for i, e in enumerate(scene.tunable)}
    rules = [([index[e] for e in r["edges"]], float(r["min_diff"]))
             for r in scene.initial.get("detune", ())]
    rng = np.random.default_rng(seed)
    for _ in range(MAX_DRAWS):
        L = rng.uniform(low, high)
        if all(np.ptp(L[edges]) >= gap for edges, gap in rules):
            return L
    raise SceneError(f"initial.detune: no draw of {MAX_DRAWS} met the detuning rules")
