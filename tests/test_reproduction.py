"""The paper's experiments, fast versions, checked against closed forms and the paper's figures."""
import math

import numpy as np
import pytest

from physics_server.measure import Physics
from physics_server.scenes import load_scene
from supervisor.studies import reproduce as rp


# --- motion divider ----------------------------------------------------------------------------

@pytest.mark.parametrize("alpha,eta", [(0.16, 1.0), (0.48, 1.0), (0.4, 0.5)])
def test_motion_divider_error_falls_by_exactly_one_minus_alpha_eta(alpha, eta):
    e = rp.md_exact(alpha, eta, steps=20)
    assert e[0] > 0.5  # a real distance to learn
    np.testing.assert_allclose(e[1:], (1 - alpha * eta) * e[:-1], rtol=0, atol=1e-9)


def test_motion_divider_fit_of_clean_trials_recovers_a_and_the_discrete_rate():
    # fitting exp(-alpha n) to (1 - alpha)^n gives alpha_fit = -ln(1 - alpha): the closed form
    for trial in rp.md_trials(noise=0.0, quantize=False, error_threshold=1e-3):
        assert trial["a_fit"] == pytest.approx(trial["a"], abs=1e-6)
        assert trial["alpha_fit"] == pytest.approx(-math.log(1 - trial["alpha"]), rel=1e-5)


def test_motion_divider_four_lab_trials_without_reset():
    # half-turn quantisation, 0.1 cm noise, lab halting at 0.1 cm: fits near the truth,
    # with errors like the paper's (mean 12 %); five seeds, so no single lucky draw decides
    a_err, alpha_err = [], []
    for seed in range(1, 6):
        trials = rp.md_trials(noise=0.1, quantize=True, seed=seed)
        assert [t["halted"] for t in trials].count("step-limit") == 0
        for prev, t in zip(trials, trials[1:]):
            assert t["L_start"] == prev["L_end"]  # L never reset between trials
        a_err += [abs(t["a_fit"] - t["a"]) for t in trials]
        alpha_err += [abs(t["alpha_fit"] / -math.log(1 - t["alpha"]) - 1) for t in trials]
    assert np.median(a_err) < 0.15  # cm; the paper's fits were off by 0.03-0.25 cm
    assert np.median(alpha_err) < 0.35


# --- symmetry ----------------------------------------------------------------------------------

def test_symmetry_sim_learns_symmetry_fast_from_detuned_starts():
    runs = rp.symmetry_runs("symmetry-sim", range(5), alpha=0.4, eta=1.0, max_steps=15, error_threshold=0.0)
    for r in runs:
        d12, d45 = rp.asymmetry(r.L_initial)
        assert d12 >= 0.1 and d45 >= 0.1  # detuned
        f12, f45 = rp.asymmetry(r.L_final)
        assert f12 < 0.05 * d12 and f45 < 0.05 * d45
    drops = [rp.cost_drop(r) for r in runs]
    assert min(drops) >= 1e5, f"cost drops in 15 steps: {[f'{d:.1e}' for d in drops]}"


def test_lab_symmetry_converges_in_a_few_steps_to_lab_precision():
    for r in rp.symmetry_runs("symmetry", range(3)):
        assert r.halted == "converged" and len(r.steps) <= 10
        assert max(r.final.errors.values()) < 0.28  # cm, the paper's precision
        assert rp.cost_drop(r) > 30


def test_one_output_learning_rates():
    # our frame (docs/REPRODUCTION.md): alpha = 2 slow and monotone, 2.3 faster with
    # jumps up (overtraining), 2.5 fails, and the run says so
    slow = rp.one_output(2.0, steps=300)
    fast = rp.one_output(2.3, steps=300)
    fails = rp.one_output(2.5, steps=300)
    assert slow["halted"] == "step-limit" and slow["jumps_10x"] == 0
    assert slow["cost"][-1] < 1e-3 * slow["cost_initial"]
    assert fast["cost"][-1] < 1e-3 * slow["cost"][-1]
    assert fast["jumps_10x"] >= 1
    assert fails["halted"] == "updates-zero" and "stalled" in fails["message"]
    assert fails["cost_final"] > 0.5 * fails["cost_initial"]


@pytest.mark.slow
def test_one_output_convergence_step_counts():
    slow = rp.one_output(2.0, steps=4000)
    fast = rp.one_output(2.3, steps=4000)
    assert slow["halted"] == fast["halted"] == "converged"
    assert 3 * fast["steps"] < slow["steps"]
    assert fast["cost_initial"] / max(fast["cost_final"], 1e-16) > 1e10


def test_alignment_approaches_one_for_one_output_dof_and_small_eta():
    scene = load_scene("symmetry-sim", seed=2)
    task = scene.tasks("one-output")[0]
    assert len(task.outputs) == 1
    p = Physics(scene, ftol=1e-13)
    free = p.relax_free(task)
    gaps = [1 - p.alignment(task, free, p.learning_signal(free, p.relax_clamped(task, free, eta)))
            for eta in (1.0, 0.1, 0.01)]
    assert gaps[2] < 1e-4 and gaps[2] < gaps[0]


# --- nonlinear network -----------------------------------------------------------------------------

def test_nonlinear_three_trials():
    # alternating tasks, alpha = 0.84, half-turn turnbuckles: the paper's mean error fell
    # about 5x. Each task's target is planted alone (docs/SCENES.md), so the tasks compete and
    # the half-turn quantum stops the runs near 0.1-0.3 cm: the drop depends on the start
    runs = rp.nonlinear_runs((1, 2, 3))
    drops = [rp.mean_error_drop(r) for r in runs]
    assert all(d > 2 for d in drops) and max(drops) >= 4, f"mean error drops {drops}"
    assert all(max(r.final.errors.values()) < 0.3 for r in runs), [r.final.errors for r in runs]
    assert all(r.halted in ("converged", "updates-zero") for r in runs)
    assert all(len(r.steps) <= 20 for r in runs)


def test_nonlinear_buckled_edge_halts_with_divergence():
    # L7 too long: slack in task 2, its updates grow; continuous turnbuckles, so the growth
    # is not rounded away by the half-turn
    runs = rp.nonlinear_runs((1, 2, 3), variant="buckle", quantize=False, max_steps=60)
    l7 = str(load_scene("nonlinear-39", seed=1).edge_names["L7"])
    halted = [r for r in runs if r.halted == "diverged" and l7 in r.halt.edges]
    assert len(halted) >= 2, [(r.halted, r.halt.message if r.halt else r.failure) for r in runs]
    assert all(len(r.steps) < 60 for r in halted)
    assert any("slack" in r.halt.message for r in halted)
