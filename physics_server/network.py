"""The network as arrays, and which degrees of freedom are held.

Shapes: n nodes in d dimensions (d = 1, 2 or 3), E edges, T torsion triplets.
Every edge is a spring (stiffness ``k``, natural rest length ``l``) in series with a
turnbuckle of length ``L``; its rest length is ``l + L``. One edge law covers the
paper's springs: with extension delta = s - (l + L),

    force  f(delta) = k delta + k3 delta**3          (k3 = 0: linear spring)
    energy u(delta) = k/2 delta**2 + k3/4 delta**4

and a tension-only edge (an extension spring that goes slack) uses max(delta, 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from .errors import NetworkError

LAWS = ("linear", "tension", "cubic")


def _as_float(name: str, a, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(a, dtype=float)
    if arr.shape != shape:
        raise NetworkError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr.ravel()))[:5].tolist()
        raise NetworkError(f"{name}: non-finite values at flat indices {bad}")
    return arr


@dataclass(frozen=True)
class Network:
    """An elastic network. Arrays are validated and copied on construction.

    positions : (n, d) initial / reference node positions
    edges     : (E, 2) node indices (i, j)
    k, l, L   : (E,) stiffness, natural rest length, turnbuckle length
    L_min, L_max : (E,) turnbuckle range
    k3        : (E,) cubic coefficient (0 for a linear law)
    tension_only : (E,) bool, True for springs that carry no compression
    fixed     : (n, d) bool, DOFs held by the frame in every state
    triplets  : (T, 3) node indices (a, vertex, b) of torsion springs (2-D only)
    k_theta, theta0 : (T,) torsion stiffness and rest angle (radians, signed, from
                 (a - vertex) to (b - vertex))
    load      : (n, d) constant external force on each node (e.g. gravity), or None
    """

    positions: np.ndarray
    edges: np.ndarray
    k: np.ndarray
    l: np.ndarray
    L: np.ndarray
    L_min: np.ndarray
    L_max: np.ndarray
    k3: np.ndarray
    tension_only: np.ndarray
    fixed: np.ndarray
    triplets: np.ndarray
    k_theta: np.ndarray
    theta0: np.ndarray
    load: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        x = np.array(self.positions, dtype=float)
        if x.ndim != 2 or x.shape[1] not in (1, 2, 3):
            raise NetworkError(f"positions: expected shape (n, d) with d in 1..3, got {x.shape}")
        x = _as_float("positions", x, x.shape)
        n, d = x.shape
        edges = np.array(self.edges, dtype=np.int64).reshape(-1, 2)
        E = len(edges)
        if E and (edges.min() < 0 or edges.max() >= n):
            raise NetworkError(f"edges: node index out of range 0..{n - 1}")
        if E and np.any(edges[:, 0] == edges[:, 1]):
            raise NetworkError(f"edges: self-loop at edge {int(np.flatnonzero(edges[:, 0] == edges[:, 1])[0])}")
        arrays = {name: _as_float(name, getattr(self, name), (E,))
                  for name in ("k", "l", "L", "L_min", "L_max", "k3")}
        if np.any(arrays["k"] < 0):
            raise NetworkError("k: stiffness must be >= 0")
        if np.any(arrays["L_min"] > arrays["L_max"]):
            e = int(np.flatnonzero(arrays["L_min"] > arrays["L_max"])[0])
            raise NetworkError(f"L_min > L_max at edge {e}")
        if np.any(arrays["l"] < 0):  # a spring's natural length (docs/SCENES.md, "Physical ranges")
            e = int(np.flatnonzero(arrays["l"] < 0)[0])
            raise NetworkError(f"l: a natural rest length must be >= 0, got {arrays['l'][e]:g} at edge {e}")
        rest = arrays["l"] + arrays["L"]
        if np.any(rest < 0):
            e = int(np.flatnonzero(rest < 0)[0])
            raise NetworkError(f"l + L: the rest length must be >= 0, got {rest[e]:g} at edge {e}")
        tension = np.array(self.tension_only, dtype=bool).reshape(E)
        fixed = np.array(self.fixed, dtype=bool)
        if fixed.shape != (n, d):
            raise NetworkError(f"fixed: expected shape {(n, d)}, got {fixed.shape}")
        trip = np.array(self.triplets, dtype=np.int64).reshape(-1, 3)
        T = len(trip)
        if T and (trip.min() < 0 or trip.max() >= n):
            raise NetworkError(f"triplets: node index out of range 0..{n - 1}")
        if T and d != 2:
            raise NetworkError("triplets: torsion springs are supported in 2-D only")
        k_theta = _as_float("k_theta", self.k_theta, (T,))
        theta0 = _as_float("theta0", self.theta0, (T,))
        load = None if self.load is None else _as_float("load", self.load, (n, d))
        for name, value in dict(positions=x, edges=edges, tension_only=tension, fixed=fixed,
                                triplets=trip, k_theta=k_theta, theta0=theta0, load=load,
                                **arrays).items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_nodes(self) -> int:
        return self.positions.shape[0]

    @property
    def dim(self) -> int:
        return self.positions.shape[1]

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    @property
    def n_dof(self) -> int:
        return self.positions.size

    @property
    def rest_length(self) -> np.ndarray:
        """(E,) total rest length l + L of each edge."""
        return self.l + self.L

    @property
    def is_linear(self) -> bool:
        """True when every edge is a plain linear spring and there are no torsion springs."""
        return not (np.any(self.k3 != 0) or np.any(self.tension_only) or len(self.triplets))

    def law(self) -> list[str]:
        """Per-edge law name, for display and scene files."""
        return ["tension" if t else ("cubic" if c != 0 else "linear")
                for t, c in zip(self.tension_only, self.k3)]

    def with_L(self, L) -> "Network":
        """The same network with new turnbuckle lengths (validated, not clipped)."""
        return replace(self, L=np.asarray(L, dtype=float))

    def with_k(self, k) -> "Network":
        """The same network with new stiffnesses (validated: finite, >= 0)."""
        return replace(self, k=np.asarray(k, dtype=float))

    def with_positions(self, x) -> "Network":
        return replace(self, positions=np.asarray(x, dtype=float))


def make_network(positions, edges, *, k=1.0, l=0.0, L=0.0, L_min=-np.inf, L_max=np.inf,
                 k3=0.0, tension_only=False, fixed=None, triplets=(), k_theta=(), theta0=None,
                 load=None) -> Network:
    """Convenience constructor: scalars broadcast over edges; ``theta0`` defaults to the
    angles of the given positions (torsion springs at rest in the initial geometry)."""
    x = np.atleast_2d(np.asarray(positions, dtype=float))
    if x.shape[0] == 1 and np.asarray(positions).ndim == 1:
        x = x.T
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    E = len(edges)

    def per_edge(v, dtype=float, name="edge array"):
        arr = np.asarray(v, dtype=dtype)
        if arr.ndim > 1 or arr.size not in (1, E):
            raise NetworkError(f"{name}: expected a scalar or shape ({E},), got shape {arr.shape}")
        return np.broadcast_to(arr.reshape(-1) if arr.ndim else arr, (E,)).copy()

    trip = np.asarray(triplets, dtype=np.int64).reshape(-1, 3)
    if theta0 is None:
        theta0 = signed_angles(x, trip) if len(trip) else np.zeros(0)
    fixed = np.zeros(x.shape, dtype=bool) if fixed is None else fixed
    L_arr = per_edge(L, name="L")
    # infinite range bounds are kept finite-free by validation: replace with huge values
    return Network(positions=x, edges=edges, k=per_edge(k, name="k"), l=per_edge(l, name="l"), L=L_arr,
                   L_min=np.nan_to_num(per_edge(L_min, name="L_min"), neginf=-1e300),
                   L_max=np.nan_to_num(per_edge(L_max, name="L_max"), posinf=1e300),
                   k3=per_edge(k3, name="k3"), tension_only=per_edge(tension_only, bool, "tension_only"), fixed=fixed,
                   triplets=trip, k_theta=np.broadcast_to(np.asarray(k_theta, float), (len(trip),)).copy(),
                   theta0=np.broadcast_to(np.asarray(theta0, float), (len(trip),)).copy(), load=load)


def signed_angles(x: np.ndarray, triplets: np.ndarray) -> np.ndarray:
    """(T,) signed angle from (x[a] - x[v]) to (x[b] - x[v]) in 2-D, in (-pi, pi]."""
    a = x[triplets[:, 0]] - x[triplets[:, 1]]
    b = x[triplets[:, 2]] - x[triplets[:, 1]]
    return np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.einsum("ij,ij->i", a, b))


@dataclass(frozen=True)
class Hold:
    """Which DOFs are held, and where: ``mask`` (n, d) bool, ``values`` (n, d) used where held.

    Free and clamped states differ only in their Hold (ASE's FixAtoms idea, per DOF).
    """

    mask: np.ndarray
    values: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        mask = np.array(self.mask, dtype=bool)
        values = np.zeros(mask.shape) if self.values is None else np.array(self.values, dtype=float)
        if values.shape != mask.shape:
            raise NetworkError(f"Hold.values: expected shape {mask.shape}, got {values.shape}")
        if not np.all(np.isfinite(values[mask])):
            raise NetworkError("Hold.values: non-finite held position")
        mask.setflags(write=False)
        values.setflags(write=False)
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "values", values)

    @classmethod
    def frame(cls, net: Network) -> "Hold":
        """Only the frame's fixed DOFs, at their reference positions."""
        return cls(net.fixed, net.positions)

    def also(self, nodes, dofs, values) -> "Hold":
        """A new Hold that additionally holds x[nodes, dofs] = values."""
        mask = self.mask.copy()
        vals = self.values.copy()
        nodes = np.asarray(nodes, dtype=np.int64)
        dofs = np.asarray(dofs, dtype=np.int64)
        mask[nodes, dofs] = True
        vals[nodes, dofs] = values
        return Hold(mask, vals)

    @property
    def free(self) -> np.ndarray:
        """(n*d,) bool mask of the free DOFs in flat (node-major) order."""
        return ~self.mask.ravel()

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Copy of x (n, d) with the held DOFs set to their values."""
        out = np.array(x, dtype=float)
        out[self.mask] = self.values[self.mask]
        return out
