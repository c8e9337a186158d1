"""Halting rules, each against a trajectory whose outcome is known by construction."""
import math

import pytest

from supervisor.runtime.halting import Halting, HaltingRules

EDGES = (0, 1)


def feed(h, steps):
    """steps: (task, errors dict, update, slack); returns the first decision and its step."""
    for n, (task, errors, update, slack) in enumerate(steps, start=1):
        d = h.observe(n, task, errors, update, slack)
        if d is not None:
            return d
    return None


def test_converged_needs_every_task_below_threshold():
    h = Halting(HaltingRules(error_threshold=0.1, max_steps=100), EDGES, ("a", "b"))
    # task a is low at once, but b has not been measured: no halt
    assert h.observe(1, "a", {"a": 0.05}, [0.3, 0.1]) is None
    assert h.observe(2, "b", {"a": 0.05, "b": 0.2}, [0.2, 0.1]) is None
    d = h.observe(3, "a", {"a": 0.04, "b": 0.09}, [0.1, 0.1])
    assert d.reason == "converged" and d.step == 3


def test_geometric_convergence_halts_at_the_predicted_step():
    # e_n = 0.5^n: below 1e-3 first at n = 10
    h = Halting(HaltingRules(error_threshold=1e-3, max_steps=100), EDGES, ("a",))
    d = feed(h, [("a", {"a": 0.5**n}, [0.5**n, -0.5**n], ()) for n in range(1, 50)])
    assert d.reason == "converged" and d.step == 10


def test_updates_cancelling_over_two_steps():
    # alternating tasks pull one edge back and forth: mean over two steps is zero
    h = Halting(HaltingRules(zero_update_tol=1e-6, max_steps=100), EDGES, ("a", "b"))
    steps = [("a", {"a": 1.0, "b": 1.0}, [0.3, 0.2], ()),
             ("b", {"a": 1.0, "b": 1.0}, [-0.3, 0.1], ()),   # edge 1 does not cancel
             ("a", {"a": 1.0, "b": 1.0}, [0.3, -0.1], ()),
             ("b", {"a": 1.0, "b": 1.0}, [-0.3, 0.1], ())]
    d = feed(h, steps)
    assert d.reason == "updates-zero" and d.step == 3


def test_step_limit():
    h = Halting(HaltingRules(max_steps=5), EDGES, ("a",))
    d = feed(h, [("a", {"a": 1.0 / n}, [1.0 / n, 0.0], ()) for n in range(1, 20)])
    assert d.reason == "step-limit" and d.step == 5


def test_buckled_edge_divergence_names_the_edge():
    # edge 1 is slack in task b: its update grows while b's error stays put; task a learns
    rules = HaltingRules(error_threshold=1e-3, max_steps=100, divergence_window=4)
    h = Halting(rules, EDGES, ("a", "b"))
    steps = []
    for n in range(1, 30):
        if n % 2:
            steps.append(("a", {"a": 0.5**n, "b": 0.4}, [0.1 * 0.5**n, 0.0], ()))
        else:
            steps.append(("b", {"a": 0.5**n, "b": 0.4}, [0.0, 0.01 * 1.3**n], (1,)))
    d = feed(h, steps)
    assert d.reason == "diverged"
    assert d.edges == (1,) and "slack: [1]" in d.message
    assert d.step == 8  # the 4th step of task b


def test_growing_updates_with_falling_error_are_not_divergence():
    # updates grow for a while (a spike) but the error falls fast: keep going
    h = Halting(HaltingRules(max_steps=12, divergence_window=3), EDGES, ("a",))
    d = feed(h, [("a", {"a": 0.5**n}, [0.1 * n, 0.0], ()) for n in range(1, 30)])
    assert d.reason == "step-limit"


def test_nonfinite_is_divergence():
    h = Halting(HaltingRules(max_steps=10), EDGES, ("a",))
    assert h.observe(1, "a", {"a": 1.0}, [0.1, 0.1]) is None
    d = h.observe(2, "a", {"a": math.nan}, [0.1, 0.1])
    assert d.reason == "diverged" and "non-finite" in d.message


def test_bad_input_is_refused():
    h = Halting(HaltingRules(max_steps=10), EDGES, ("a",))
    with pytest.raises(ValueError, match="expected 2 values"):
        h.observe(1, "a", {"a": 1.0}, [0.1])
    with pytest.raises(ValueError, match="not one of"):
        h.observe(1, "zzz", {"a": 1.0}, [0.1, 0.1])
    with pytest.raises(ValueError, match="max_steps"):
        HaltingRules(max_steps=0)
    with pytest.raises(ValueError, match="zero_update_tol"):
        HaltingRules(zero_update_tol=-1.0)


def test_step_limit_counts_steps_not_step_numbers():
    # a later trial numbers its steps from 41 on: the limit still allows max_steps of them
    h = Halting(HaltingRules(max_steps=3), EDGES, ("a",))
    decisions = [h.observe(n, "a", {"a": 1.0 / n}, [1.0 / n, 0.0]) for n in (41, 42, 43)]
    assert decisions[:2] == [None, None] and decisions[2].reason == "step-limit"


def test_transient_growth_of_a_taut_edge_is_tolerated_longer_than_a_slack_one():
    # same growing update and flat error; slack: halts after slack_window steps, taut: after
    # divergence_window steps
    rules = HaltingRules(max_steps=100, divergence_window=10, slack_window=4)
    for slack, expected in (((1,), 4), ((), 10)):
        h = Halting(rules, EDGES, ("a",))
        d = feed(h, [("a", {"a": 0.4}, [0.0, 0.01 * 1.2**n], slack) for n in range(1, 30)])
        assert d.reason == "diverged" and d.step == expected and d.edges == (1,)


def test_stalled_learning_says_the_error_is_still_high():
    h = Halting(HaltingRules(error_threshold=0.1, zero_update_tol=1e-9, max_steps=50), EDGES, ("a",))
    h.observe(1, "a", {"a": 0.5}, [0.0, 0.0], saturated=(0,))
    d = h.observe(2, "a", {"a": 0.5}, [0.0, 0.0], saturated=(0,))
    assert d.reason == "updates-zero" and "stalled" in d.message and "range end" in d.message


def test_slack_edge_lengthened_without_converging_is_divergence():
    # the buckled edge of the paper: slack, lengthened step after step by a steady update
    rules = HaltingRules(max_steps=100, slack_window=4)
    h = Halting(rules, EDGES, ("a",))
    d = feed(h, [("a", {"a": 0.3}, [0.0, 0.01 * 0.98**n], (1,)) for n in range(1, 30)])
    assert d.reason == "diverged" and d.step == 4 and d.edges == (1,) and "lengthened" in d.message
    # a slack edge whose updates die out (halving each step) is left alone
    h = Halting(rules, EDGES, ("a",))
    assert feed(h, [("a", {"a": 0.3}, [0.0, 0.01 * 0.5**n], (1,)) for n in range(1, 12)]) is None
    # and so is one being shortened (taking up its slack: recovering)
    h = Halting(rules, EDGES, ("a",))
    assert feed(h, [("a", {"a": 0.3}, [0.0, -0.01], (1,)) for n in range(1, 12)]) is None
    # and so is one whose task is learning (error falling)
    h = Halting(rules, EDGES, ("a",))
    assert feed(h, [("a", {"a": 0.3 * 0.8**n}, [0.0, 0.01], (1,)) for n in range(1, 12)]) is None
