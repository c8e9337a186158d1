"""Temporal runs in process (supervisor/runtime/temporal.py): the scenes learn with no phase
and no stored s_F; in the regime one period moves L as one contrastive step does."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from physics_server.measure import Physics
from physics_server.scenes import load_scene
from supervisor.runtime.inproc import TrainConfig, train
from supervisor.runtime.temporal import TemporalConfig, TemporalTeacher, train_temporal


@pytest.mark.parametrize("name, options, threshold", [
    ("symmetry-sim", dict(seed=1), 1e-3),
    ("motion-divider", dict(seed=1), 0.1),
    ("random", dict(size=500, seed=0), 1e-4),
])
def test_the_scenes_learn_with_the_temporal_rule(name, options, threshold):
    scene = load_scene(name, **options)
    cfg = TemporalConfig.from_scene(scene, error_threshold=threshold, quantum=0.0, max_periods=200)
    result = train_temporal(scene, cfg)
    assert result.periods[0].error > 10 * threshold * (0.1 if name == "motion-divider" else 1)
    assert result.halted == "error-threshold"
    assert result.error <= threshold
    assert result.regime == []
    # the error is measured again after the run, independently of the teacher's last reading
    physics = Physics(scene, L=None)
    physics.set_tunable_L(dict(zip(physics.tunable.tolist(), result.L)))
    task = scene.tasks(cfg.task_set)[0]
    assert physics.output_error(task, physics.relax_free(task, remember=False)) <= threshold


def test_in_the_regime_one_period_moves_L_as_one_contrastive_step():
    """tau_f << tau_K << tau_s, theta far below the signal, the full nudge from the start:
    one period's dL is alpha (s_C - s_F) of the contrastive rule's first step."""
    scene = load_scene("symmetry-sim", seed=1)
    step = train(scene, TrainConfig.from_scene(scene, max_steps=1, quantize=False, diagnostics=False))
    contrastive = np.array(step.steps[0].dL_done)
    cfg = TemporalConfig.from_scene(scene, max_periods=1, quantum=0.0, tau_s=1e7, tau_f=1e-5, tau_K=1.0,
                                    theta=1e-7, eta_start=1.0, ticks=8)
    physics = Physics(scene)
    L0 = physics.tunable_L.copy()
    result = TemporalTeacher(physics, scene.tasks(cfg.task_set), cfg).run()
    temporal = np.array(result.L) - L0
    assert np.abs(contrastive).max() > 1e-3
    # the edges move as they learn within the period: s feels its own dL (of order alpha relative)
    np.testing.assert_allclose(temporal, contrastive, rtol=0.25, atol=0.02 * np.abs(contrastive).max())
    assert np.corrcoef(temporal, contrastive)[0, 1] > 0.98


def test_amplitudes_below_the_threshold_do_not_learn_and_the_run_says_so():
    scene = load_scene("symmetry-sim", seed=1)
    cfg = TemporalConfig.from_scene(scene, theta=1.0, max_periods=5)
    result = train_temporal(scene, cfg)
    assert result.halted == "below-range"
    assert result.L == pytest.approx(Physics(scene).tunable_L.tolist(), abs=0)


def test_a_schedule_outside_the_regime_is_reported():
    scene = load_scene("symmetry-sim", seed=1)
    result = train_temporal(scene, TemporalConfig.from_scene(scene, tau_s=2.0, tau_f=0.5, max_periods=2))
    assert any("tau_s" in p for p in result.regime) and any("tau_f" in p for p in result.regime)


def _clnet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "supervisor.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_clnet_train_rule_temporal_reports_and_records(tmp_path):
    out = tmp_path / "rec"
    r = _clnet("train", "symmetry-sim", "--seed", "1", "--rule", "temporal", "--error-threshold", "1e-3",
               "--out", str(out), "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["rule"] == "temporal" and summary["halted"] == "error-threshold"
    assert summary["error"] <= 1e-3
    rows = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
    assert len(rows) == summary["periods"] and rows[0]["error"] > 0.1
    assert "below the threshold 0.001" in r.stderr


@pytest.mark.parametrize("args, words", [
    (("--ticks", "1"), "ticks must be an integer in [2, 10000]"),
    (("--ticks", "1", "--transport", "zenoh"), "ticks must be an integer in [2, 10000]"),
])
def test_clnet_train_rule_temporal_refuses_in_one_line(args, words, tmp_path):
    r = _clnet("train", "symmetry-sim", "--rule", "temporal", "--no-record", *args)
    assert r.returncode == 2
    assert words in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args, words", [
    (("--tau-k", "0"), "tau-k"),
    (("--ticks", "1"), "ticks must be an integer in [2, 10000]"),
])
def test_the_bus_supervisor_refuses_a_bad_temporal_run_before_it_starts(args, words, tmp_path):
    r = subprocess.run([sys.executable, "-m", "supervisor", "symmetry-sim", "--run", "r1", "--rule", "temporal",
                        "--out", str(tmp_path / "out"), *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr
