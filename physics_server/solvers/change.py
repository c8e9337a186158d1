"""The energy change between two nearby configurations, computed without cancellation.

Near a minimum a line-search step changes the energy E (thousands, in lab units) by 1e-12
of E or less: E(x + dx) - E(x) of two rounded totals is then pure round-off (eps E), and a
search on energy values stalls at fmax ~ sqrt(eps E lambda). Here the change is summed
element by element from the step itself:
- edge: s'^2 - s^2 = dv . (2 v + dv) (v the edge vector, dv its change), so
  s' - s = (s'^2 - s^2) / (s' + s); with delta the effective extension (clamped at 0 for a
  slack tension-only edge), u' - u = (delta' - delta) (delta' + delta) [k/2 + k3/4 (delta'^2 + delta^2)];
- torsion: each arm turns by atan2(a x da, a . a'), so theta' - theta needs no difference of
  angles, and u' - u = k_theta/2 (dtheta' - dtheta) (dtheta' + dtheta);
- load: -load . dx.
The error is then relative to the change, not to E.
"""
from __future__ import annotations

import numpy as np

from ..energy import EdgeState, edge_state, rowdot
from ..network import Network

_TINY = 1e-300


def energy_change(net: Network, x: np.ndarray, dx: np.ndarray, before: EdgeState | None = None,
                  after: EdgeState | None = None) -> float:
    """E(x + dx) - E(x) for (n, d) positions x and step dx, free of cancellation.

    ``before`` / ``after``: the edge states at x and x + dx when the caller has them (a
    solver just evaluated both), which saves recomputing the edge vectors.
    """
    before = edge_state(net, x) if before is None else before
    after = edge_state(net, x + dx) if after is None else after
    total = _edge_change(net, dx, before, after)
    if len(net.triplets):
        total += _torsion_change(net, x, dx)
    if net.load is not None:
        total -= float(np.sum(net.load * dx))
    return total


def _edge_change(net: Network, dx: np.ndarray, before: EdgeState, after: EdgeState) -> float:
    s, s_new = before.s, after.s
    dv = np.take(dx, net.edges[:, 1], axis=0) - np.take(dx, net.edges[:, 0], axis=0)
    v = before.unit * s[:, None]    # the edge vector, to a rounding
    ds = rowdot(dv, 2.0 * v + dv) / np.maximum(s + s_new, _TINY)
    rest = net.rest_length
    delta, delta_new = s - rest, s_new - rest
    change = ds
    if np.any(net.tension_only):
        # slack ends carry zero extension; an edge that crosses slack changes by the taut side
        taut, taut_new = delta > 0, delta_new > 0
        t = net.tension_only
        delta = np.where(t & ~taut, 0.0, delta)
        delta_new = np.where(t & ~taut_new, 0.0, delta_new)
        change = np.where(t & ~(taut & taut_new), delta_new - delta, ds)
    plus = delta + delta_new
    du = change * plus * (0.5 * net.k + 0.25 * net.k3 * (delta**2 + delta_new**2))
    return float(np.sum(du))


def _torsion_change(net: Network, x: np.ndarray, dx: np.ndarray) -> float:
    t = net.triplets
    a, b = x[t[:, 0]] - x[t[:, 1]], x[t[:, 2]] - x[t[:, 1]]
    da, db = dx[t[:, 0]] - dx[t[:, 1]], dx[t[:, 2]] - dx[t[:, 1]]
    turn = _turn(b, db) - _turn(a, da)
    theta = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.einsum("ij,ij->i", a, b))
    dtheta = np.angle(np.exp(1j * (theta - net.theta0)))   # as energy.py wraps it
    dtheta_new = dtheta + turn
    # a turn across the wrap (theta - theta0 = +-pi) changes branch: there take the plain difference
    wrapped = np.angle(np.exp(1j * dtheta_new))
    du = np.where(np.abs(wrapped - dtheta_new) > 1.0,
                  0.5 * net.k_theta * (wrapped**2 - dtheta**2),
                  0.5 * net.k_theta * turn * (dtheta + dtheta_new))
    return float(np.sum(du))


def _turn(v: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Signed angle from v to v + dv: atan2(v x dv, v . (v + dv)), no angle difference."""
    cross = v[:, 0] * dv[:, 1] - v[:, 1] * dv[:, 0]
    return np.arctan2(cross, np.einsum("ij,ij->i", v, v + dv))
