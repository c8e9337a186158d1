"""The temporal rule (edge_agent/core/temporal.py) against independent truths: an ODE solver's
integral of the same dynamics, the regime's closed form, the contrastive rule's limit, a
restart mid-period, and the three scenes learning in process (docs/TEMPORAL.md)."""
from __future__ import annotations

import math

import pytest
from scipy.integrate import solve_ivp

from edge_agent.core.temporal import (
    TemporalMemory, TemporalParams, learning_range, nudge_fraction, regime_period_integral,
    steady_period_integral, tick_time,
)
from edge_agent.core.temporal_agent import TemporalEdge
from edge_agent.actuators.simulation import SimulatedTurnbuckle

REGIME = TemporalParams(tau_s=1000.0, tau_f=0.01, tau_K=1.0, theta=1e-3, rate=1.0)


def _ode_period_integral(p: TemporalParams, delta: float, periods: int = 6) -> float:
    """The integral of g(u) over the last of ``periods`` sawtooth periods from u = 0, by an
    adaptive ODE solver on du/dt = ds/dt - u / tau_K, dW/dt = g(u), piece by piece."""
    def g(u):
        return math.copysign(max(abs(u) - p.theta, 0.0), u)

    u, W = 0.0, 0.0
    for k in range(periods):
        W = 0.0 if k == periods - 1 else W
        for slope, h in ((delta / p.tau_f, p.tau_f), (-delta / p.tau_s, p.tau_s)):
            sol = solve_ivp(lambda t, y: [slope - y[0] / p.tau_K, g(y[0])], (0.0, h), [u, W],
                            rtol=1e-11, atol=1e-14, method="LSODA")
            u, W = sol.y[0, -1], sol.y[1, -1]
    return W


@pytest.mark.parametrize("delta", [5e-4, 3e-3, 0.02, 0.08, 0.5, -0.02])
def test_the_period_integral_is_the_ode_solvers(delta):
    params = REGIME if abs(delta) < 0.1 else TemporalParams(tau_s=50.0, tau_f=0.2, tau_K=1.0, theta=1e-3, rate=1.0)
    exact = steady_period_integral(params, delta)
    ode = _ode_period_integral(params, delta)
    assert exact == pytest.approx(ode, rel=1e-6, abs=1e-12)


def test_the_memory_driven_by_samples_integrates_the_same_period():
    """A memory fed the sawtooth as (tick, s) samples reaches the periodic steady state's integral."""
    p = TemporalParams(tau_s=20.0, tau_f=0.05, tau_K=1.0, theta=2e-3, rate=0.7, ticks=5)
    mem, delta = TemporalMemory(p), 0.03
    moves = [mem.sample(j, 1.0 + nudge_fraction(p, j) * delta) for j in range(p.ticks * 12 + 1)]
    last = sum(moves[-p.ticks:])
    assert last == pytest.approx(p.rate * steady_period_integral(p, delta), rel=1e-9)


@pytest.mark.parametrize("ratio", [10.0, 100.0])
def test_inside_the_regime_the_period_integral_is_the_closed_form(ratio):
    """tau_f << tau_K << tau_s: tau_K (Delta - theta (1 + ln(Delta / theta))), to the
    corrections of order tau_f / tau_K and tau_K Delta / (tau_s theta)."""
    delta = ratio * REGIME.theta
    got = steady_period_integral(REGIME, delta)
    want = regime_period_integral(REGIME.tau_K, REGIME.theta, delta)
    assert got == pytest.approx(want, rel=0.05)
    assert regime_period_integral(1.0, 1e-3, 5e-4) == 0.0


def test_in_the_contrastive_limit_the_update_is_alpha_times_the_signal():
    """rate alpha / tau_K, theta / Delta -> 0 and tau_K Delta / (tau_s theta) -> 0: alpha (s_C - s_F)."""
    alpha, delta = 0.4, 0.01
    for theta, close in ((1e-4, 0.07), (1e-6, 0.002)):
        p = TemporalParams(tau_s=1e9, tau_f=1e-6, tau_K=1.0, theta=theta, rate=alpha)
        update = p.rate * steady_period_integral(p, delta)
        assert update == pytest.approx(alpha * delta, rel=close)


def test_with_no_threshold_the_slow_ramp_cancels_the_fast_one():
    """g linear: over a period in steady state the integral of u = s - m is tau_K (m(T) - m(0)) = 0."""
    p = TemporalParams(tau_s=100.0, tau_f=0.01, tau_K=1.0, theta=0.0, rate=1.0)
    assert abs(steady_period_integral(p, 0.05)) < 1e-12


def test_the_learning_range_spans_theta_to_theta_tau_s_over_tau_K():
    lo, hi = learning_range(REGIME)
    assert REGIME.theta < lo < 20 * REGIME.theta
    top = REGIME.theta * REGIME.tau_s / REGIME.tau_K   # where the slow ramp's |u| reaches theta
    assert top < hi < 3 * top   # half the ideal update: the saturated theta tau_s is tau_K Delta / 2 at 2 top
    # beyond the top the update saturates at about theta tau_s: it grows no more with the amplitude
    sat = REGIME.theta * REGIME.tau_s
    for amplitude in (3 * top, 10 * top):
        assert steady_period_integral(REGIME, amplitude) == pytest.approx(sat, rel=0.02)


def test_outside_the_regime_the_schedule_says_so():
    fast = TemporalParams(tau_s=2.0, tau_f=0.5, tau_K=1.0, theta=1e-3, rate=1.0)
    problems = fast.regime_problems()
    assert any("tau_f" in p for p in problems) and any("tau_s" in p for p in problems)
    assert REGIME.regime_problems() == []


@pytest.mark.parametrize("field, value, words", [
    ("tau_s", 0.0, "tau_s must be a positive"), ("tau_K", math.nan, "tau_K must be"),
    ("theta", -1.0, "theta must be"), ("ticks", 1, "ticks must be an integer in [2, 10000]"),
    ("rate", math.inf, "rate must be"),
])
def test_bad_parameters_are_refused_naming_the_range(field, value, words):
    values = dict(tau_s=10.0, tau_f=0.1, tau_K=1.0, theta=1e-3, rate=1.0, ticks=4)
    values[field] = value
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        TemporalParams(**values)


def test_samples_out_of_order_or_not_finite_are_refused_and_change_nothing():
    mem = TemporalMemory(REGIME)
    mem.sample(3, 1.0)
    before = mem.snapshot()
    for tick, s in ((3, 1.1), (2, 1.0), (4, math.nan)):
        with pytest.raises(ValueError):
            mem.sample(tick, s)
    assert mem.snapshot() == before


def _driven(p: TemporalParams, ticks: int, restart_at=None, drop=()):
    """An edge in series with a soft spring, its far end driven by the sawtooth: s depends on L."""
    agent = TemporalEdge(0, p, 1.0, 0.5, 1.5)
    for j in range(ticks):
        if j in drop:
            continue
        if j == restart_at:
            snap = agent.snapshot()
            agent = TemporalEdge.restore(snap, SimulatedTurnbuckle.from_snapshot(snap["actuator"]))
        x = 2.0 + 0.05 * nudge_fraction(p, j)       # where the teacher holds the far end
        s = (x + agent.L) / 2                          # two equal springs in series, rest 0 plus L
        agent.sample(j, s)
    return agent


def test_a_restart_mid_period_ends_at_the_uninterrupted_L_to_the_bit():
    p = TemporalParams(tau_s=50.0, tau_f=0.05, tau_K=1.0, theta=1e-4, rate=0.3, ticks=6)
    whole = _driven(p, 60)
    for at in (9, 10, 31):
        assert _driven(p, 60, restart_at=at).L == whole.L
    assert whole.L != 1.0


def test_a_lost_sample_is_integrated_over_and_its_cost_is_small():
    """A sample lost on the slow ramp: the line across the gap is what s was (it is linear there)."""
    p = TemporalParams(tau_s=50.0, tau_f=0.05, tau_K=1.0, theta=1e-4, rate=0.3, ticks=6)
    whole, lossy = _driven(p, 60), _driven(p, 60, drop=(15,))
    assert lossy.memory.lost == 1
    moved = abs(whole.L - 1.0)
    assert abs(lossy.L - whole.L) < 1e-5 * moved   # measured 7e-7: s is nearly linear on the slow ramp
    # a lost clamped end (index 1) loses most of that period's update
    worst = _driven(p, 60, drop=(13,))
    assert abs(worst.L - whole.L) > 0.01 * moved   # measured 3.4 %


def test_tick_times_and_nudges_trace_the_sawtooth():
    p = TemporalParams(tau_s=10.0, tau_f=0.5, tau_K=1.0, theta=0.0, rate=1.0, ticks=6)
    times = [tick_time(p, j) for j in range(7)]
    lams = [nudge_fraction(p, j) for j in range(7)]
    assert times == pytest.approx([0.0, 0.5, 2.5, 4.5, 6.5, 8.5, 10.5])
    assert lams == pytest.approx([0.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0])
