"""Scene files: JSON read, validate, write (format "clnet-scene", version 2; docs/SCENES.md).

Version 2 adds what an edge learns (``learns``, ``k_range``) and force and relative tasks
(``forces``, ``relative``); version 1 files load as they did (every edge learns L).

Every error is a ``SceneError`` whose message starts with the field path, e.g.
``edges[3].k: expected a finite number >= 0, got "abc"``. Unknown keys are errors.
Export then import gives an identical network (floats are written with repr precision).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np

from ..errors import NetworkError, SceneError
from ..network import Network, signed_angles
from .model import AXES, DEFAULT_KEYS, K_RANGE_FACTOR, Scene, Task
from .ranges import (MAX_ANGLE, MAX_DEPTH, MAX_FORCE, MAX_LENGTH, MAX_RATE, MAX_STEPS, MAX_STIFFNESS,
                     depth)

FORMAT = "clnet-scene"
VERSION = 2
READS = (1, 2)
LAWS = ("linear", "tension", "cubic")
UNBOUNDED = 1e300  # make_network's stand-in for an infinite turnbuckle range

TOP_KEYS = ("format", "version", "name", "description", "units", "axes", "nodes", "edge_defaults",
            "edges", "torsion", "tunable", "task_sets", "default_task_set", "defaults", "initial",
            "goal")
REQUIRED_TOP = ("format", "version", "name", "nodes", "edges", "task_sets")
NODE_KEYS = ("x", "fixed", "name", "load")
EDGE_PARAMS = ("k", "l", "L", "range", "law", "k3", "learns", "k_range")
EDGE_KEYS = ("nodes", "name") + EDGE_PARAMS
TORSION_KEYS = ("nodes", "k", "theta0")
TASK_KEYS = ("name", "inputs", "outputs", "forces", "relative")
V2_EDGE_KEYS = ("learns", "k_range")
V2_TASK_KEYS = ("forces", "relative")
DOFS = ("L", "k", "both")


# --- small path-aware readers ---------------------------------------------------------------

SHOW_MAX = 80  # characters of a bad value quoted in an error (the message stays one short line)


def _show(value: Any) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError, RecursionError):
        text = repr(value)
    return text if len(text) <= SHOW_MAX else text[:SHOW_MAX - 3] + "..."


def _at(path: str, key: Union[str, int]) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _obj(value: Any, path: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
    if not isinstance(value, dict):
        raise SceneError(f"{path or 'scene'}: expected an object, got {_show(value)}")
    for key in value:
        if key not in allowed:
            raise SceneError(f"{_at(path, key)}: unknown key (known: {', '.join(allowed)})")
    for key in required:
        if key not in value:
            raise SceneError(f"{_at(path, key)}: missing (required)")
    return value


def _list(value: Any, path: str, length: Optional[int] = None) -> list:
    if not isinstance(value, list):
        raise SceneError(f"{path}: expected a list, got {_show(value)}")
    if length is not None and len(value) != length:
        raise SceneError(f"{path}: expected a list of {length}, got {len(value)} items")
    return value


def _num(value: Any, path: str, lo: Optional[float] = None, strict: bool = False,
         limit: float = MAX_LENGTH) -> float:
    """A finite number (above ``lo`` if given) of magnitude at most ``limit`` (ranges.py)."""
    ok = isinstance(value, int) and not isinstance(value, bool) or isinstance(value, float) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if strict else value >= lo
    if not ok:
        bound = "" if lo is None else f" {'>' if strict else '>='} {lo:g}"
        raise SceneError(f"{path}: expected a finite number{bound}, got {_show(value)}")
    _within(value, path, limit)
    return float(value)


def _within(value: Union[int, float], path: str, limit: float) -> None:
    # compared before any float(): an integer of 400 digits must not overflow first
    if abs(value) > limit:
        raise SceneError(f"{path}: {_show(value)} is beyond the physical range "
                         f"(magnitude at most {limit:g}, docs/SCENES.md \"Ranges\")")


def _int(value: Any, path: str, lo: int = 0, limit: int = MAX_STEPS) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise SceneError(f"{path}: expected an integer >= {lo}, got {_show(value)}")
    _within(value, path, limit)
    return int(value)


def _str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise SceneError(f"{path}: expected a string, got {_show(value)}")
    return value


def _ref(value: Any, path: str, count: int, names: dict[str, int], what: str) -> int:
    """A node or edge given by index or by name."""
    if isinstance(value, str):
        if value not in names:
            raise SceneError(f"{path}: no {what} named {value!r}")
        return names[value]
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < count:
        raise SceneError(f"{path}: expected a {what} index 0..{count - 1} or name, got {_show(value)}")
    return int(value)


# --- reading ------------------------------------------------------------------------------

def scene_from_dict(d: Any) -> Scene:
    """Validate a parsed scene file and build the Scene (SceneError names the bad field)."""
    _obj(d, "", TOP_KEYS, REQUIRED_TOP)
    if d["format"] != FORMAT:
        raise SceneError(f"format: expected {FORMAT!r}, got {_show(d['format'])}")
    if d["version"] not in READS or isinstance(d["version"], bool):
        raise SceneError(f"version: this clnet reads versions {', '.join(map(str, READS))}, got {_show(d['version'])}")
    if d["version"] < 2:
        _check_v1(d)
    positions, fixed, node_names, load = _read_nodes(d["nodes"])
    dim = positions.shape[1]
    axes = tuple(_str(a, _at("axes", i)) for i, a in enumerate(_list(d.get("axes", list(AXES[:dim])), "axes", dim)))
    edges = _read_edges(d["edges"], d.get("edge_defaults", {}), len(positions), node_names)
    triplets, k_theta, theta0 = _read_torsion(d.get("torsion", []), positions, node_names)
    try:
        net = Network(positions=positions, edges=edges["nodes"], k=edges["k"], l=edges["l"],
                      L=edges["L"], L_min=edges["L_min"], L_max=edges["L_max"], k3=edges["k3"],
                      tension_only=edges["tension"], fixed=fixed, triplets=triplets,
                      k_theta=k_theta, theta0=theta0, load=load)
    except NetworkError as exc:
        raise SceneError(f"network: {exc}") from exc
    edge_names = edges["names"]
    E = net.n_edges
    tunable = _read_tunable(d.get("tunable", []), E, edge_names)
    learns, k_range = _learning(edges, tunable)
    task_sets = _read_task_sets(d["task_sets"], net.n_nodes, node_names, axes, E, edge_names)
    default_set = _str(d.get("default_task_set", next(iter(task_sets), "")), "default_task_set")
    defaults = _read_defaults(d.get("defaults", {}), task_sets)
    eref = lambda v, p: _ref(v, p, E, edge_names, "edge")  # noqa: E731
    initial = _read_initial(d.get("initial", {"method": "fixed"}), eref)
    goal = _read_goal(d["goal"], eref) if d.get("goal") is not None else None
    units = _read_units(d.get("units", {}))
    return Scene(name=_str(d["name"], "name"), description=_str(d.get("description", ""), "description"),
                 network=net, units=units, task_sets=task_sets, default_task_set=default_set,
                 tunable=tunable, defaults=defaults, initial=initial, goal=goal, axes=axes,
                 node_names=node_names, edge_names=edge_names, learns=learns, k_range=k_range)


def _check_v1(d: dict) -> None:
    """A version-1 file cannot carry what version 2 added: name the first such key."""
    places = [("edge_defaults", d.get("edge_defaults", {}), V2_EDGE_KEYS)]
    places += [(_at("edges", i), e, V2_EDGE_KEYS) for i, e in enumerate(d.get("edges", []) or [])]
    for name, tasks in (d.get("task_sets") or {}).items() if isinstance(d.get("task_sets"), dict) else ():
        places += [(_at(_at("task_sets", name), i), t, V2_TASK_KEYS) for i, t in enumerate(tasks or [])]
    for path, item, keys in places:
        for key in keys:
            if isinstance(item, dict) and key in item:
                raise SceneError(f"{_at(path, key)}: needs scene format version 2 (the file says version 1)")


def _learning(edges: dict, tunable: tuple[int, ...]) -> tuple[tuple[str, ...], tuple]:
    """Per tunable edge: what it learns and its stiffness range (None: the default range)."""
    tunable_set = set(tunable)
    for e, dof in enumerate(edges["learns"]):
        if dof != "L" and e not in tunable_set:
            raise SceneError(f"edges[{e}].learns: {dof!r} on an edge that is not tunable")
    k = edges["k"]
    ranges = []
    for e in tunable:
        given = edges["k_range"][e]
        ranges.append(given if given is not None else (k[e] / K_RANGE_FACTOR, k[e] * K_RANGE_FACTOR))
    return tuple(edges["learns"][e] for e in tunable), tuple(ranges)


def _read_units(value: Any) -> dict:
    if not isinstance(value, dict):
        raise SceneError(f"units: expected an object of names, got {_show(value)}")
    return {key: _str(v, _at("units", key)) for key, v in value.items()}


def _read_nodes(nodes: Any):
    _list(nodes, "nodes")
    if not nodes:
        raise SceneError("nodes: at least one node is required")
    positions, fixed, loads, names = [], [], [], {}
    dim = None
    for i, node in enumerate(nodes):
        path = _at("nodes", i)
        _obj(node, path, NODE_KEYS, ("x",))
        x = node["x"]
        x = [x] if isinstance(x, (int, float)) and not isinstance(x, bool) else _list(x, _at(path, "x"))
        if dim is None:
            dim = len(x)
            if dim not in (1, 2, 3):
                raise SceneError(f"{path}.x: expected 1, 2 or 3 coordinates, got {dim}")
        elif len(x) != dim:
            raise SceneError(f"{path}.x: expected {dim} coordinates like nodes[0], got {len(x)}")
        positions.append([_num(v, _at(_at(path, "x"), j)) for j, v in enumerate(x)])
        fixed.append(_read_fixed(node.get("fixed", False), _at(path, "fixed"), dim))
        if "load" in node:
            load = _list(node["load"], _at(path, "load"), dim)
            loads.append([_num(v, _at(_at(path, "load"), j), limit=MAX_FORCE) for j, v in enumerate(load)])
        else:
            loads.append(None)
        if "name" in node:
            name = _str(node["name"], _at(path, "name"))
            if name in names:
                raise SceneError(f"{path}.name: {name!r} already names node {names[name]}")
            names[name] = i
    load = None
    if any(v is not None for v in loads):
        load = np.array([v if v is not None else [0.0] * dim for v in loads])
    return np.array(positions, dtype=float), np.array(fixed, dtype=bool), names, load


def _read_fixed(value: Any, path: str, dim: int) -> list[bool]:
    if isinstance(value, bool):
        return [value] * dim
    if isinstance(value, str):
        bad = [c for c in value if c not in AXES[:dim]]
        if bad or len(set(value)) != len(value):
            raise SceneError(f"{path}: expected true, false or axis letters from "
                             f"{''.join(AXES[:dim])!r}, got {_show(value)}")
        return [a in value for a in AXES[:dim]]
    items = _list(value, path, dim)
    if not all(isinstance(v, bool) for v in items):
        raise SceneError(f"{path}: expected {dim} booleans, got {_show(value)}")
    return list(items)


def _read_edges(edges: Any, defaults: Any, n: int, node_names: dict[str, int]) -> dict:
    _list(edges, "edges")
    _obj(defaults, "edge_defaults", EDGE_PARAMS)
    cols: dict[str, list] = {key: [] for key in ("nodes", "k", "l", "L", "L_min", "L_max", "k3", "tension",
                                                 "learns", "k_range")}
    names: dict[str, int] = {}
    for i, edge in enumerate(edges):
        path = _at("edges", i)
        _obj(edge, path, EDGE_KEYS, ("nodes",))
        pair = _list(edge["nodes"], _at(path, "nodes"), 2)
        ij = [_ref(v, _at(_at(path, "nodes"), j), n, node_names, "node") for j, v in enumerate(pair)]
        if ij[0] == ij[1]:
            raise SceneError(f"{path}.nodes: an edge joins two different nodes, got {_show(pair)}")
        merged = {**defaults, **edge}

        def param(key: str, reader: Callable, default: Any = None) -> Any:
            if key in edge:
                return reader(edge[key], _at(path, key))
            if key in defaults:
                return reader(defaults[key], _at("edge_defaults", key))
            if default is None:
                raise SceneError(f"{path}.{key}: missing (and no edge_defaults.{key})")
            return default

        k = param("k", lambda v, p: _num(v, p, 0.0, limit=MAX_STIFFNESS))
        l = param("l", lambda v, p: _num(v, p, 0.0))  # a natural length: >= 0 (docs/SCENES.md)
        L = param("L", _num)
        lo, hi = param("range", _read_range, (-UNBOUNDED, UNBOUNDED))
        law = param("law", _read_law, "linear")
        k3 = param("k3", lambda v, p: _num(v, p, limit=MAX_STIFFNESS), 0.0)
        if law == "linear" and k3 != 0.0:
            raise SceneError(f"{path}.k3: a linear edge has no k3 (use law \"cubic\")")
        if law == "cubic" and "k3" not in merged:
            raise SceneError(f"{path}.k3: missing (a cubic edge needs k3)")
        if not lo <= L <= hi:
            raise SceneError(f"{path}.L: {L:g} outside its range [{lo:g}, {hi:g}]")
        if not l + L >= 0:
            raise SceneError(f"{path}: the rest length l + L must be >= 0, got {l:g} + {L:g}")
        learns = param("learns", _read_learns, "L")
        k_range = param("k_range", _read_k_range, False) or None
        if k_range is not None and not k_range[0] <= k <= k_range[1]:
            raise SceneError(f"{path}.k: {k:g} outside its k_range [{k_range[0]:g}, {k_range[1]:g}]")
        for key, v in (("nodes", ij), ("k", k), ("l", l), ("L", L), ("L_min", lo), ("L_max", hi),
                       ("k3", k3), ("tension", law == "tension"), ("learns", learns), ("k_range", k_range)):
            cols[key].append(v)
        if "name" in edge:
            name = _str(edge["name"], _at(path, "name"))
            if name in names:
                raise SceneError(f"{path}.name: {name!r} already names edge {names[name]}")
            names[name] = i
    out: dict[str, Any] = {key: np.array(cols[key], dtype=float) for key in ("k", "l", "L", "L_min", "L_max", "k3")}
    out["nodes"] = np.array(cols["nodes"], dtype=np.int64).reshape(-1, 2)
    out["tension"] = np.array(cols["tension"], dtype=bool)
    out["names"] = names
    out["learns"], out["k_range"] = cols["learns"], cols["k_range"]
    return out


def _read_learns(value: Any, path: str) -> str:
    if value not in DOFS:
        raise SceneError(f"{path}: expected one of {', '.join(DOFS)}, got {_show(value)}")
    return value


def _read_k_range(value: Any, path: str) -> tuple[float, float]:
    pair = _list(value, path, 2)
    lo = _num(pair[0], _at(path, 0), 0.0, strict=True, limit=MAX_STIFFNESS)
    hi = _num(pair[1], _at(path, 1), limit=MAX_STIFFNESS)
    if not lo < hi:
        raise SceneError(f"{path}: expected [k_min, k_max] with 0 < k_min < k_max, got {_show(value)}")
    return lo, hi


def _read_range(value: Any, path: str) -> tuple[float, float]:
    pair = _list(value, path, 2)
    lo = -UNBOUNDED if pair[0] is None else _num(pair[0], _at(path, 0))
    hi = UNBOUNDED if pair[1] is None else _num(pair[1], _at(path, 1))
    if lo > hi:
        raise SceneError(f"{path}: expected [L_min, L_max] with L_min <= L_max, got {_show(value)}")
    return lo, hi


def _read_law(value: Any, path: str) -> str:
    if value not in LAWS:
        raise SceneError(f"{path}: expected one of {', '.join(LAWS)}, got {_show(value)}")
    return value


def _read_torsion(items: Any, positions: np.ndarray, node_names: dict[str, int]):
    _list(items, "torsion")
    if items and positions.shape[1] != 2:
        raise SceneError("torsion: torsion springs are supported in 2-D only")
    trip, kt, th = [], [], []
    for i, t in enumerate(items):
        path = _at("torsion", i)
        _obj(t, path, TORSION_KEYS, ("nodes", "k"))
        nodes = _list(t["nodes"], _at(path, "nodes"), 3)
        abc = [_ref(v, _at(_at(path, "nodes"), j), len(positions), node_names, "node")
               for j, v in enumerate(nodes)]
        if len(set(abc)) != 3:
            raise SceneError(f"{path}.nodes: expected three different nodes (a, vertex, b), got {_show(nodes)}")
        trip.append(abc)
        kt.append(_num(t["k"], _at(path, "k"), 0.0, limit=MAX_STIFFNESS))
        if "theta0" in t:
            th.append(_num(t["theta0"], _at(path, "theta0"), limit=MAX_ANGLE))
        else:
            th.append(float(signed_angles(positions, np.array([abc]))[0]))
    return np.array(trip, dtype=np.int64).reshape(-1, 3), np.array(kt, float), np.array(th, float)


def _read_tunable(value: Any, E: int, names: dict[str, int]) -> tuple[int, ...]:
    if value == "all":
        return tuple(range(E))
    return tuple(_ref(v, _at("tunable", i), E, names, "edge") for i, v in enumerate(_list(value, "tunable")))


def _read_dof(item: Any, path: str, value_key: str, n: int, node_names: dict[str, int],
              axes: tuple[str, ...]) -> tuple[int, int, float]:
    _obj(item, path, ("node", "axis", value_key), ("node", "axis", value_key))
    node = _ref(item["node"], _at(path, "node"), n, node_names, "node")
    axis = item["axis"]
    if isinstance(axis, str) and axis in axes:
        a = axes.index(axis)
    elif isinstance(axis, int) and not isinstance(axis, bool) and 0 <= axis < len(axes):
        a = axis
    else:
        raise SceneError(f"{path}.axis: expected one of {list(axes)} or 0..{len(axes) - 1}, got {_show(axis)}")
    return node, a, _num(item[value_key], _at(path, value_key))


def _read_task_sets(value: Any, n: int, node_names: dict[str, int], axes: tuple[str, ...], n_edges: int,
                    edge_names: dict[str, int]) -> dict:
    if not isinstance(value, dict):
        raise SceneError(f"task_sets: expected an object {{set name: [task, ...]}}, got {_show(value)}")
    out = {}
    for set_name, tasks in value.items():
        spath = _at("task_sets", set_name)
        parsed = []
        for i, task in enumerate(_list(tasks, spath)):
            path = _at(spath, i)
            _obj(task, path, TASK_KEYS, ("inputs",))
            if "outputs" not in task and "forces" not in task:
                raise SceneError(f"{_at(path, 'outputs')}: missing (a task needs outputs or forces)")
            ins = [_read_dof(v, _at(_at(path, "inputs"), j), "value", n, node_names, axes)
                   for j, v in enumerate(_list(task["inputs"], _at(path, "inputs")))]
            outs = [_read_dof(v, _at(_at(path, "outputs"), j), "target", n, node_names, axes)
                    for j, v in enumerate(_list(task.get("outputs", []), _at(path, "outputs")))]
            forces = [_read_force(v, _at(_at(path, "forces"), j), n_edges, edge_names)
                      for j, v in enumerate(_list(task.get("forces", []), _at(path, "forces")))]
            relative = task.get("relative", False)
            if not isinstance(relative, bool):
                raise SceneError(f"{_at(path, 'relative')}: expected true or false, got {_show(relative)}")
            name = _str(task.get("name", f"{set_name}[{i}]"), _at(path, "name"))
            try:
                parsed.append(Task(name, ins, outs, forces, relative))
            except SceneError as exc:
                raise SceneError(f"{path}.{exc}") from None
        out[set_name] = parsed
    return out


def _read_force(item: Any, path: str, n_edges: int, edge_names: dict[str, int]) -> tuple[int, float]:
    _obj(item, path, ("edge", "target"), ("edge", "target"))
    return _ref(item["edge"], _at(path, "edge"), n_edges, edge_names, "edge"), \
        _num(item["target"], _at(path, "target"), limit=MAX_FORCE)


_DEFAULT_READERS: dict[str, Callable] = {
    "alpha": lambda v, p: _num(v, p, 0.0, strict=True, limit=MAX_RATE),
    "eta": lambda v, p: _num(v, p, 0.0, strict=True, limit=MAX_RATE),
    "steps": lambda v, p: _int(v, p, 1),
    "ftol": lambda v, p: _num(v, p, 0.0, strict=True, limit=MAX_FORCE),
    "quantum": lambda v, p: _num(v, p, 0.0),
    "noise": lambda v, p: _num(v, p, 0.0),
    "error_threshold": lambda v, p: _num(v, p, 0.0),
    "alpha_k": lambda v, p: _num(v, p, 0.0, strict=True, limit=MAX_RATE),
    "k_quantum": lambda v, p: _num(v, p, 0.0, limit=MAX_STIFFNESS),
}


def _read_defaults(value: Any, task_sets: dict) -> dict:
    _obj(value, "defaults", DEFAULT_KEYS)
    out = {key: _DEFAULT_READERS[key](v, _at("defaults", key)) for key, v in value.items() if key != "trials"}
    if "trials" in value:
        trials = []
        for i, t in enumerate(_list(value["trials"], "defaults.trials")):
            path = _at("defaults.trials", i)
            _obj(t, path, ("task_set", "alpha", "steps"), ("task_set", "alpha"))
            if t["task_set"] not in task_sets:
                raise SceneError(f"{path}.task_set: {_show(t['task_set'])} is not a task set")
            trial = {"task_set": t["task_set"], "alpha": _DEFAULT_READERS["alpha"](t["alpha"], _at(path, "alpha"))}
            if "steps" in t:
                trial["steps"] = _int(t["steps"], _at(path, "steps"), 1)
            trials.append(trial)
        out["trials"] = trials
    return out


def _read_initial(value: Any, eref: Callable) -> dict:
    _obj(value, "initial", ("method", "low", "high", "detune", "variants"))
    out: dict[str, Any] = {"method": _str(value.get("method", "fixed"), "initial.method")}
    for key in ("low", "high"):
        if key in value:
            v = value[key]
            out[key] = ([_num(x, _at(_at("initial", key), i)) for i, x in enumerate(v)]
                        if isinstance(v, list) else _num(v, _at("initial", key)))
    if "detune" in value:
        out["detune"] = []
        for i, rule in enumerate(_list(value["detune"], "initial.detune")):
            path = _at("initial.detune", i)
            _obj(rule, path, ("edges", "min_diff"), ("edges", "min_diff"))
            edges = [eref(e, _at(_at(path, "edges"), j)) for j, e in enumerate(_list(rule["edges"], _at(path, "edges")))]
            out["detune"].append({"edges": edges, "min_diff": _num(rule["min_diff"], _at(path, "min_diff"), 0.0)})
    if "variants" in value:
        out["variants"] = {}
        if not isinstance(value["variants"], dict):
            raise SceneError(f"initial.variants: expected an object {{name: variant}}, got {_show(value['variants'])}")
        for name, variant in value["variants"].items():
            path = _at("initial.variants", name)
            _obj(variant, path, ("description", "set"), ("set",))
            pairs = []
            for j, pair in enumerate(_list(variant["set"], _at(path, "set"))):
                p = _at(_at(path, "set"), j)
                e, v = _list(pair, p, 2)
                pairs.append([eref(e, _at(p, 0)), _num(v, _at(p, 1))])
            out["variants"][name] = {"description": _str(variant.get("description", ""), _at(path, "description")),
                                     "set": pairs}
    if out["method"] == "fixed":
        extra = [k for k in ("low", "high", "detune") if k in out]
        if extra:
            raise SceneError(f"initial.{extra[0]}: only for method \"uniform\"")
    return out


def _read_goal(value: Any, eref: Callable) -> dict:
    _obj(value, "goal", ("description", "equal", "solution"))
    out: dict[str, Any] = {}
    if "description" in value:
        out["description"] = _str(value["description"], "goal.description")
    if "equal" in value:
        out["equal"] = [[eref(e, f"goal.equal[{i}][{j}]") for j, e in enumerate(_list(pair, f"goal.equal[{i}]", 2))]
                        for i, pair in enumerate(_list(value["equal"], "goal.equal"))]
    if "solution" in value:
        out["solution"] = []
        for i, pair in enumerate(_list(value["solution"], "goal.solution")):
            e, v = _list(pair, f"goal.solution[{i}]", 2)
            out["solution"].append([eref(e, f"goal.solution[{i}][0]"), _num(v, f"goal.solution[{i}][1]")])
    return out


def read_scene_file(path: Union[str, Path]) -> Scene:
    """Read and validate a scene file."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise SceneError(f"{p}: cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise SceneError(f"{p}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    return scene_from_dict(_parse(text, str(p)))


def _parse(text: str, where: str) -> Any:
    """JSON of at most MAX_DEPTH levels (the built-in scenes need 6); every failure a SceneError."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError(f"{where}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise SceneError(f"{where}: lists or objects nested too deeply (at most {MAX_DEPTH} levels)") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise SceneError(f"{where}: not valid JSON ({exc})") from None
    if depth(data) > MAX_DEPTH:
        raise SceneError(f"{where}: lists or objects nested too deeply (at most {MAX_DEPTH} levels)")
    return data


# --- writing ------------------------------------------------------------------------------

def _bound(v: float) -> Optional[float]:
    return None if abs(v) >= UNBOUNDED else float(v)


def scene_to_dict(scene: Scene) -> dict:
    """The scene as a JSON-ready dict (edge parameters shared by all edges go to edge_defaults)."""
    net = scene.network
    d: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": scene.name,
                         "description": scene.description, "units": dict(scene.units)}
    if scene.axes != AXES[: net.dim]:
        d["axes"] = list(scene.axes)
    d["nodes"] = _write_nodes(scene)
    d["edge_defaults"], d["edges"] = _write_edges(scene)
    if len(net.triplets):
        d["torsion"] = [{"nodes": [int(v) for v in t], "k": float(k), "theta0": float(th)}
                        for t, k, th in zip(net.triplets, net.k_theta, net.theta0)]
    d["tunable"] = "all" if scene.tunable == tuple(range(net.n_edges)) and net.n_edges else list(scene.tunable)
    d["task_sets"] = {name: [_write_task(t, scene.axes) for t in tasks] for name, tasks in scene.task_sets.items()}
    d["default_task_set"] = scene.default_task_set
    d["defaults"] = json.loads(json.dumps(dict(scene.defaults)))
    d["initial"] = json.loads(json.dumps(dict(scene.initial)))
    if scene.goal is not None:
        d["goal"] = json.loads(json.dumps(dict(scene.goal)))
    return d


def _write_nodes(scene: Scene) -> list[dict]:
    net = scene.network
    names = {i: name for name, i in scene.node_names.items()}
    load = net.load
    any_load = load is not None
    nodes = []
    for i in range(net.n_nodes):
        x = [float(v) for v in net.positions[i]]
        node: dict[str, Any] = {"x": x[0] if net.dim == 1 else x}
        fixed = net.fixed[i]
        if fixed.all():
            node["fixed"] = True
        elif fixed.any():
            node["fixed"] = "".join(a for a, f in zip(AXES, fixed) if f)
        if i in names:
            node["name"] = names[i]
        if any_load and (np.any(load[i] != 0) or i == 0):
            node["load"] = [float(v) for v in load[i]]
        nodes.append(node)
    return nodes


def _write_edges(scene: Scene) -> tuple[dict, list[dict]]:
    net = scene.network
    names = {i: name for name, i in scene.edge_names.items()}
    laws = net.law()
    learns: list = ["L"] * net.n_edges
    k_range: list = [None] * net.n_edges
    for e, dof, (lo, hi) in zip(scene.tunable, scene.learns, scene.k_range):
        learns[e] = dof
        if dof != "L":
            k_range[e] = [lo, hi]
    cols: dict[str, list] = {
        "k": net.k.tolist(), "l": net.l.tolist(), "L": net.L.tolist(),
        "range": [[_bound(a), _bound(b)] for a, b in zip(net.L_min, net.L_max)],
        "law": laws, "k3": [None if c == 0 else c for c in net.k3.tolist()],
        "learns": learns, "k_range": k_range,
    }
    implicit = {"range": [None, None], "law": "linear", "k3": None, "learns": "L", "k_range": None}
    shared, per_edge = {}, []
    for key, values in cols.items():
        if values and all(v == values[0] for v in values):
            if values[0] != implicit.get(key, object()):
                shared[key] = values[0]
        else:
            per_edge.append(key)
    edges = []
    for e in range(net.n_edges):
        edge: dict[str, Any] = {"nodes": [int(v) for v in net.edges[e]]}
        if e in names:
            edge["name"] = names[e]
        for key in per_edge:
            if cols[key][e] is not None and cols[key][e] != implicit.get(key, object()):
                edge[key] = cols[key][e]
        edges.append(edge)
    return shared, edges


def _write_task(task: Task, axes: tuple[str, ...]) -> dict:
    out: dict[str, Any] = {"name": task.name,
                           "inputs": [{"node": n, "axis": axes[a], "value": v} for n, a, v in task.inputs],
                           "outputs": [{"node": n, "axis": axes[a], "target": v} for n, a, v in task.outputs]}
    if task.forces:
        out["forces"] = [{"edge": e, "target": t} for e, t in task.forces]
    if task.relative:
        out["relative"] = True
    return out


def dumps_scene(scene: Scene) -> str:
    """JSON text of the scene: one edge, node or task per line, so it reads like a table."""
    d = scene_to_dict(scene)
    lines = ["{"]
    items = list(d.items())
    for i, (key, value) in enumerate(items):
        end = "," if i < len(items) - 1 else ""
        if key in ("nodes", "edges", "torsion") and value:
            rows = ",\n".join("    " + json.dumps(v) for v in value)
            lines.append(f'  {json.dumps(key)}: [\n{rows}\n  ]{end}')
        elif key == "task_sets":
            sets = ",\n".join(f"    {json.dumps(name)}: [\n" + ",\n".join("      " + json.dumps(t) for t in tasks)
                               + "\n    ]" for name, tasks in value.items())
            lines.append(f'  "task_sets": {{\n{sets}\n  }}{end}')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}{end}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def write_scene_file(scene: Scene, path: Union[str, Path]) -> None:
    """Write the scene as a scene file (format clnet-scene, version 2)."""
    Path(path).write_text(dumps_scene(scene), encoding="utf-8")
