"""The temporal rule for a bank of edges: ``TemporalMemory`` (edge_agent/core/temporal.py)
over arrays, giving the same floats to the bit (tests/test_temporal_bus_bank.py holds it to
that, property-tested).

Same operations in the same order as the scalar code, element by element. One difference
of means, not of result: exp and log go through the C library, as ``math`` does, because
numpy's SIMD exp and log differ from it in the last bit for a few per cent of arguments.
"""
from __future__ import annotations

import math

import numpy as np

_F8, _I8 = np.float64, np.int64
_libm_exp = np.frompyfunc(math.exp, 1, 1)
_libm_log = np.frompyfunc(math.log, 1, 1)


def _exp(x: np.ndarray) -> np.ndarray:
    return _libm_exp(x).astype(_F8) if x.size else x.astype(_F8)


def _log(x: np.ndarray) -> np.ndarray:
    return _libm_log(x).astype(_F8) if x.size else x.astype(_F8)


def tick_times(tick: np.ndarray, tau_s: np.ndarray, tau_f: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """``core.temporal.tick_time`` per element (int64 ticks; per-edge schedules)."""
    period, i = np.divmod(tick, ticks)
    slow = (i - 1).astype(_F8) * tau_s / (ticks - 1).astype(_F8)
    offset = np.where(i == 0, 0.0, tau_f + slow)
    return period.astype(_F8) * (tau_f + tau_s) + offset


def pieces(u0: np.ndarray, slope: np.ndarray, h: np.ndarray, tau: np.ndarray,
           theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``core.temporal._piece`` per element: (u at h, integral of g(u) over [0, h])."""
    c = slope * tau
    a = u0 - c
    cuts = [np.zeros_like(h), h]
    with np.errstate(divide="ignore", invalid="ignore"):
        for level in (theta, -theta):
            ratio = (level - c) / a
            inside = (a != 0.0) & (ratio > 0.0) & (ratio < 1.0)
            t = np.full_like(h, np.inf)
            t[inside] = -tau[inside] * _log(ratio[inside])
            cuts.append(np.where(inside & (t > 0.0) & (t < h), t, np.inf))   # inf: no cut (sorts last)
    cut = np.sort(np.stack(cuts, axis=1), axis=1)
    total = np.zeros_like(h)
    for k in range(cut.shape[1] - 1):
        t0, t1 = cut[:, k], cut[:, k + 1]
        seg = np.isfinite(t1) & (t1 > t0)
        if not seg.any():
            continue
        s0, s1, cs, as_, taus, th = t0[seg], t1[seg], c[seg], a[seg], tau[seg], theta[seg]
        mid = cs + as_ * _exp(-(0.5 * (s0 + s1)) / taus)
        integral = cs * (s1 - s0) + as_ * taus * (_exp(-s0 / taus) - _exp(-s1 / taus))
        add = np.where(mid > th, integral - th * (s1 - s0), np.where(mid < -th, integral + th * (s1 - s0), 0.0))
        total[seg] = total[seg] + add
    return c + a * _exp(-h / tau), total


class TemporalMemories:
    """A mixin: the temporal memories of a bank's ``n`` edges (``TemporalMemory`` each) as
    per-edge arrays of the bank itself (so its one state file keeps them, by name): the last
    sample's tick (-1: none yet), s and u, the samples integrated over, the schedule; and
    the rule's side: whether the edge runs it, where it asked L to be, |dL| summed, and the
    last sample's request id, task and reply (a repeat is answered from them)."""

    def _init_temporal(self, n: int) -> None:
        self._t_on = np.zeros(n, bool)
        self._t_tick = np.full(n, -1, _I8)
        self._t_s, self._t_u = np.zeros(n, _F8), np.zeros(n, _F8)
        self._t_lost = np.zeros(n, _I8)
        self._t_tau_s, self._t_tau_f, self._t_tau_K = np.ones(n, _F8), np.ones(n, _F8), np.ones(n, _F8)
        self._t_theta, self._t_rate = np.zeros(n, _F8), np.zeros(n, _F8)
        self._t_ticks = np.full(n, 2, _I8)
        self._t_target, self._t_moved = np.zeros(n, _F8), np.zeros(n, _F8)
        self._t_id, self._t_task, self._t_L, self._t_dL = np.zeros(n, _I8), np.zeros(n, _I8), np.zeros(n, _F8), \
            np.zeros(n, _F8)

    def _t_start(self, j: np.ndarray, params, L: np.ndarray) -> None:
        """A new memory of ``params`` (a TemporalParams) for edges ``j``, their turnbuckles at ``L``."""
        for name in ("tau_s", "tau_f", "tau_K", "theta", "rate", "ticks"):
            getattr(self, f"_t_{name}")[j] = getattr(params, name)
        self._t_on[j] = True
        self._t_tick[j], self._t_s[j], self._t_u[j], self._t_lost[j] = -1, 0.0, 0.0, 0
        self._t_target[j], self._t_moved[j], self._t_id[j], self._t_dL[j] = L, 0.0, 0, 0.0

    def _t_sample(self, j: np.ndarray, tick: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``TemporalMemory.sample`` of edges ``j`` (ticks after their last, checked by the
        caller): the moves the rule asks for (0.0 for a first sample)."""
        first = self._t_tick[j] < 0
        dL = np.zeros(j.size, _F8)
        k = j[~first]
        if k.size:
            t_new, t_old = (tick_times(t, self._t_tau_s[k], self._t_tau_f[k], self._t_ticks[k])
                            for t in (tick[~first], self._t_tick[k]))
            h = t_new - t_old
            self._t_lost[k] += tick[~first] - self._t_tick[k] - 1
            u, area = pieces(self._t_u[k], (s[~first] - self._t_s[k]) / h, h, self._t_tau_K[k], self._t_theta[k])
            self._t_u[k] = u
            dL[~first] = self._t_rate[k] * area
        self._t_u[j[first]] = 0.0
        self._t_tick[j], self._t_s[j] = tick, s
        return dL

    def _t_params(self, i: int) -> dict:
        """Edge ``i``'s schedule, as configure's temporal fields."""
        out = {name: float(getattr(self, f"_t_{name}")[i]) for name in ("tau_s", "tau_f", "tau_K", "theta", "rate")}
        return dict(out, ticks=int(self._t_ticks[i]))
