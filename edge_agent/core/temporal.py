"""Temporal Contrastive Learning: one edge's implicit memory, with no phases and no stored s_F.

Falk, Strupp, Scellier and Murugan (Nature Communications 16, 2025). The teacher drives the
outputs along a sawtooth: from free to clamped fast (over ``tau_f``), back slowly (over
``tau_s``). The edge sees only its own length s(t). Its memory is integral feedback: a
trace m(t) with dm/dt = (s - m) / tau_K, so u = s - m is s(t) filtered by the kernel
K(t) = delta(t) - exp(-t / tau_K) / tau_K. The edge's turnbuckle moves at

    dL/dt = rate * g(u),   g(u) = sign(u) * max(|u| - theta, 0)   (a dead zone).

Over one period the slow ramp keeps |u| ~ tau_K |s_C - s_F| / tau_s below theta (no move);
the fast ramp makes u jump by s_C - s_F, and its decay over ~tau_K moves L by about
rate * tau_K * (Delta - theta (1 + ln(Delta / theta))), Delta = s_C - s_F: with the default
rate = alpha / tau_K, close to the contrastive alpha (s_C - s_F). docs/TEMPORAL.md derives it
and the regime (tau_f << tau_K << tau_s, theta < |Delta| < theta tau_s / tau_K).

Samples arrive as (tick, s). A tick's time is known from the schedule alone, so the edge
needs no clock and no phase signal. Between two samples s is taken as linear; on a linear
piece u relaxes exponentially and the integral of g(u) is exact (``_piece``). A lost sample
is integrated over (the line spans the gap). Pure: stdlib only, no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict
from typing import Any, Mapping, Optional

DEFAULT_TICKS = 8
# The regime needs each timescale well apart from the next; below this ratio a run says so.
REGIME_RATIO = 5.0


@dataclass(frozen=True)
class TemporalParams:
    """The rule and its schedule (times in one unit of protocol time, lengths in the scene's)."""

    tau_s: float          # slow ramp, clamped -> free
    tau_f: float          # fast ramp, free -> clamped
    tau_K: float          # the memory's time scale
    theta: float          # the response threshold (a length)
    rate: float           # dL/dt per unit of g(u) (default alpha / tau_K)
    ticks: int = DEFAULT_TICKS  # samples per period: 1 at the free end, 1 clamped, the rest on the slow ramp

    def __post_init__(self) -> None:
        for name in ("tau_s", "tau_f", "tau_K", "rate"):
            _positive(name, getattr(self, name))
        v = self.theta
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"theta must be a finite length >= 0, got {v!r}")
        if isinstance(self.ticks, bool) or not isinstance(self.ticks, int) or not 2 <= self.ticks <= 10_000:
            raise ValueError(f"ticks must be an integer in [2, 10000], got {self.ticks!r}")

    @property
    def period(self) -> float:
        return self.tau_f + self.tau_s

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_map(cls, m: Mapping[str, Any]) -> "TemporalParams":
        known = {"tau_s", "tau_f", "tau_K", "theta", "rate", "ticks"}
        extra = sorted(set(m) - known)
        if extra:
            raise ValueError(f"unknown temporal parameter(s): {', '.join(extra)}")
        missing = sorted(known - {"ticks"} - set(m))
        if missing:
            raise ValueError(f"temporal parameter(s) missing: {', '.join(missing)}")
        return cls(**{k: m[k] for k in known if k in m})

    def regime_problems(self) -> list[str]:
        """What keeps this schedule out of the learning regime (empty: inside it)."""
        out = []
        if self.tau_K < REGIME_RATIO * self.tau_f:
            out.append(f"tau_K {self.tau_K:g} is not >> tau_f {self.tau_f:g}: the fast ramp is "
                       "filtered and the jump the memory sees is smaller than s_C - s_F")
        if self.tau_s < REGIME_RATIO * self.tau_K:
            out.append(f"tau_s {self.tau_s:g} is not >> tau_K {self.tau_K:g}: the slow ramp "
                       "cancels the fast one")
        return out


def _positive(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")


# ------------------------------------------------------------------------------ the schedule
def tick_phase(params: TemporalParams, tick: int) -> tuple[int, int]:
    """(period, index within it) of a tick."""
    return divmod(int(tick), params.ticks)


def tick_time(params: TemporalParams, tick: int) -> float:
    """The protocol time of a tick: index 0 is the free end, 1 the clamped end (after tau_f),
    the rest spread evenly over the slow ramp back."""
    period, i = tick_phase(params, tick)
    if i == 0:
        offset = 0.0
    else:
        offset = params.tau_f + (i - 1) * params.tau_s / (params.ticks - 1)
    return period * params.period + offset


def nudge_fraction(params: TemporalParams, tick: int) -> float:
    """lambda of a tick: the outputs are held at x_F + lambda eta (x_D - x_F); 0 is free."""
    _, i = tick_phase(params, tick)
    if i == 0:
        return 0.0
    return 1.0 - (i - 1) / (params.ticks - 1)


# ------------------------------------------------------------------------------ the integral
def _g(u: float, theta: float) -> float:
    if u > theta:
        return u - theta
    if u < -theta:
        return u + theta
    return 0.0


def _piece(u0: float, slope: float, h: float, tau: float, theta: float) -> tuple[float, float]:
    """Along s(t) = s0 + slope t, t in [0, h]: u(t) = c + (u0 - c) exp(-t / tau), c = slope tau.
    Returns (u(h), integral of g(u) over [0, h]), exactly (u is monotone on the piece, so it
    crosses each of +-theta at most once)."""
    c = slope * tau
    a = u0 - c

    def u_at(t: float) -> float:
        return c + a * math.exp(-t / tau)

    def integral_u(t0: float, t1: float) -> float:  # of u over [t0, t1]
        return c * (t1 - t0) + a * tau * (math.exp(-t0 / tau) - math.exp(-t1 / tau))

    cuts = [0.0, h]
    if a != 0.0:
        for level in (theta, -theta):
            ratio = (level - c) / a
            if 0.0 < ratio < 1.0:
                t = -tau * math.log(ratio)
                if 0.0 < t < h:
                    cuts.append(t)
    cuts.sort()
    total = 0.0
    for t0, t1 in zip(cuts, cuts[1:]):
        if t1 <= t0:
            continue
        mid = u_at(0.5 * (t0 + t1))
        if mid > theta:
            total += integral_u(t0, t1) - theta * (t1 - t0)
        elif mid < -theta:
            total += integral_u(t0, t1) + theta * (t1 - t0)
    return u_at(h), total


# ------------------------------------------------------------------------------ the memory
class TemporalMemory:
    """One edge's memory: the last sample and u = s - m there. ``sample(tick, s)`` returns the
    move the rule asks for over the time since the last sample (0.0 for the first)."""

    def __init__(self, params: TemporalParams) -> None:
        self.params = params
        self.tick: Optional[int] = None
        self.s: float = 0.0
        self.u: float = 0.0
        self.lost = 0  # samples integrated over (a gap in the ticks)

    def sample(self, tick: int, s: float) -> float:
        if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
            raise ValueError(f"tick must be an integer >= 0, got {tick!r}")
        if not (isinstance(s, (int, float)) and math.isfinite(s)):
            raise ValueError(f"a length sample must be finite, got {s!r}")
        if self.tick is None:
            self.tick, self.s, self.u = tick, float(s), 0.0
            return 0.0
        if tick <= self.tick:
            raise ValueError(f"tick {tick} is not after the last sample's tick {self.tick}")
        p = self.params
        h = tick_time(p, tick) - tick_time(p, self.tick)
        self.lost += tick - self.tick - 1
        u, area = _piece(self.u, (float(s) - self.s) / h, h, p.tau_K, p.theta)
        self.tick, self.s, self.u = tick, float(s), u
        return p.rate * area

    def snapshot(self) -> dict:
        return {"tick": self.tick, "s": self.s, "u": self.u, "lost": self.lost}

    @classmethod
    def restore(cls, params: TemporalParams, snap: Mapping[str, Any]) -> "TemporalMemory":
        mem = cls(params)
        tick = snap.get("tick")
        if tick is not None and (isinstance(tick, bool) or not isinstance(tick, int) or tick < 0):
            raise ValueError(f"a temporal memory's tick must be an integer >= 0 or none, got {tick!r}")
        for name in ("s", "u"):
            if not (isinstance(snap.get(name), (int, float)) and math.isfinite(snap[name])):
                raise ValueError(f"a temporal memory's {name} must be finite, got {snap.get(name)!r}")
        mem.tick, mem.s, mem.u = tick, float(snap["s"]), float(snap["u"])
        mem.lost = int(snap.get("lost", 0))
        return mem


# ------------------------------------------------------------------------------ theory
def steady_period_integral(params: TemporalParams, delta: float) -> float:
    """The integral of g(u) over one period for a length driven by the exact sawtooth of
    amplitude ``delta`` (s_F -> s_F + delta over tau_f, back over tau_s), in its periodic
    steady state: u at the period's start solves u0 = F_slow(F_fast(u0)), both affine."""
    p = params
    ef, es = math.exp(-p.tau_f / p.tau_K), math.exp(-p.tau_s / p.tau_K)
    cf, cs = delta / p.tau_f * p.tau_K, -delta / p.tau_s * p.tau_K
    # u1 = cf + (u0 - cf) ef ; u0 = cs + (u1 - cs) es
    u0 = (cs * (1 - es) + es * cf * (1 - ef)) / (1 - es * ef)
    u1, a1 = _piece(u0, delta / p.tau_f, p.tau_f, p.tau_K, p.theta)
    _, a2 = _piece(u1, -delta / p.tau_s, p.tau_s, p.tau_K, p.theta)
    return a1 + a2


def regime_period_integral(tau_K: float, theta: float, delta: float) -> float:
    """The same integral in the ideal regime (tau_f -> 0, tau_s -> infinity), closed form:
    tau_K (|Delta| - theta (1 + ln(|Delta| / theta))) sign(Delta) for |Delta| > theta, else 0."""
    d = abs(delta)
    if d <= theta:
        return 0.0
    inner = d if theta == 0 else d - theta * (1.0 + math.log(d / theta))
    return math.copysign(tau_K * inner, delta)


def learning_range(params: TemporalParams, efficiency: float = 0.5, decades: float = 8.0,
                   points_per_decade: int = 40) -> tuple[float, float]:
    """The amplitudes |Delta| whose period update is at least ``efficiency`` of the ideal
    rate * tau_K * |Delta| (the contrastive alpha |Delta| at the default rate), found on a
    log grid around theta; (nan, nan) if none is."""
    base = params.theta if params.theta > 0 else params.tau_K / params.tau_s
    lo = base * 10 ** (-2)
    inside = []
    n = int(decades * points_per_decade)
    for i in range(n + 1):
        d = lo * 10 ** (i / points_per_decade)
        if steady_period_integral(params, d) >= efficiency * params.tau_K * d:
            inside.append(d)
    if not inside:
        return math.nan, math.nan
    return inside[0], inside[-1]
