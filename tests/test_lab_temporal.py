"""`clnet lab --rehearse --rule temporal` (physics_server/lab/temporal.py, supervisor/cli/lab_temporal.py).

- the rehearsal learns on `symmetry`: its error falls period by period, and its final L is
  the in-process temporal run's L within the tracker's precision propagated (below);
- each tick is one tracked frame, the turnbuckles move continuously (no quantum), the
  record's rows say rule temporal;
- what a bench needs (``bench_needs``) against one edge's memory driven by a sawtooth;
- over the bus (the physics server hosting the bench's service, an agent a process) the
  final L equals the in-process rehearsal's to the bit; a fake device failing once
  mid-period ends the run (over the bus and in process), and the summary's ``failed_tick``
  holds what the devices hold;
- the operator actuator is refused in one line, before anything starts.

The tolerance. An edge's update over a period is rate times the integral of g(u); in the
regime almost all of it is the fast ramp's jump, alpha (s_1 - s_0) (docs/TEMPORAL.md), the
slow ramp's samples are ~tau_s / (ticks - 1) apart and their errors move u by ~tau_K / that
spacing of themselves. A length is the distance of two tracked nodes, each within the
tracker's precision eps = 0.2 px (physics_server/lab/trust.py) at the frame's scale, so a
sample is within 2 eps and one period's move within 4 alpha eps of the move the true
lengths would give. Over N periods (the network's response to an L error feeds back into
the later samples at first order only, and learning contracts it) the L differ by at most
N 4 alpha eps. The theta each run derives from its own first frames differs by ~eps/Delta
relatively, which moves L by ~alpha ln(Delta/theta) d(theta) a period, 1e-5 here: inside.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_agent.core.temporal import TemporalMemory, TemporalParams, tick_time
from physics_server.lab.record import LINES, tracker_error
from physics_server.lab.temporal import bench_needs
from physics_server.lab.trust import TRACKER_PRECISION_PX
from physics_server.scenes import load_scene
from supervisor.runtime.temporal import TemporalConfig, train_temporal
from test_resume_device import devices, fake_motor  # noqa: F401 (a fixture)  tests/ is on sys.path

ROOT = Path(__file__).resolve().parents[1]
PERIODS = 5
TICKS = 8


def _lab(*extra: str, out: Path | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "supervisor.cli", "lab", "symmetry", "--rehearse", "--rule", "temporal",
           "--seed", "0", *extra]
    cmd += ["--out", str(out), "--json"] if out is not None else ["--no-record"]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)


@pytest.fixture(scope="module")
def lab_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lab-temporal") / "run"
    proc = _lab("--transport", "inproc", "--steps", str(PERIODS), out=out)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    rows = [json.loads(x) for x in (out / "steps.jsonl").read_text().splitlines() if x.strip()]
    lines = [json.loads(x) for x in (out / "lab" / LINES).read_text().splitlines() if x.strip()]
    return summary, rows, lines


@pytest.fixture(scope="module")
def inproc():
    scene = load_scene("symmetry", seed=0)
    return scene, train_temporal(scene, TemporalConfig.from_scene(scene, quantum=0.0, max_periods=PERIODS))


def test_the_rehearsal_learns_and_ends_at_the_inprocess_L(lab_run, inproc):
    summary, rows, lines = lab_run
    scene, ref = inproc
    errors = [r["error"] for r in rows]
    assert len(rows) == PERIODS and all(b < a for a, b in zip(errors, errors[1:]))
    assert summary["error"] < 0.75 * errors[0]
    scale = min(float(x["calibration"]["scale"]) for x in lines)   # pixels per cm
    eps = TRACKER_PRECISION_PX / scale
    tol = PERIODS * 4 * summary["params"]["rate"] * summary["params"]["tau_K"] * eps
    lab_L, ref_L = np.array(summary["L"]), np.array(ref.L)
    L0 = np.asarray(scene.network.L, float)[list(scene.tunable)]
    assert np.max(np.abs(ref_L - L0)) > 5 * tol          # the run moves L much farther than the tolerance
    assert np.max(np.abs(lab_L - ref_L)) <= tol
    assert not np.array_equal(lab_L, ref_L)              # the lengths came from the photos
    assert summary["params"]["theta"] == pytest.approx(ref.params.theta, rel=0.05)
    # and the tracker was as good as its stated precision, against the rehearsal's truth
    assert tracker_error(lines)["max"] <= eps


def test_each_tick_is_a_tracked_frame_and_the_turnbuckles_are_continuous(lab_run, inproc):
    summary, rows, lines = lab_run
    scene, _ = inproc
    # TICKS a period, one for the final error; the two that derive theta are period 0's first
    # two settings, measured once (the bench's service keeps a setting's measurement)
    assert summary["frames"] == len(lines) == TICKS * PERIODS + 1
    assert all(r["rule"] == "temporal" for r in rows) and summary["rule"] == "temporal"
    period = [x for x in lines if x["step"] == 2 and not x["check"]]
    assert [x["phase"] for x in period] == ["free"] + ["clamped"] * (TICKS - 1)
    etas = [x["eta"] for x in period[1:]]
    assert etas == sorted(etas, reverse=True)            # the slow ramp back towards free
    L = np.array([x["L"] for x in period])[:, list(scene.tunable)]
    assert len({tuple(v) for v in L}) > 2                # L moves within a period, tick by tick
    quantum = float(scene.defaults["quantum"])
    steps = (L[1:] - L[:-1]) / quantum
    moved = np.abs(steps) > 0
    assert np.any(np.abs(steps[moved] - np.round(steps[moved])) > 0.01)   # not by quanta


def test_what_a_bench_needs_against_one_edges_memory():
    """One edge under a sawtooth of amplitude delta, sampled finely: how long L moves after
    the fast ramp and how fast, against ``bench_needs``."""
    delta = 1.0
    params = TemporalParams(tau_s=100.0, tau_f=0.01, tau_K=1.0, theta=0.05, rate=0.4, ticks=10_000)
    mem = TemporalMemory(params)
    times, moves = [], []
    for tick in range(2 * params.ticks + 1):              # two periods (the second in steady state), a free end
        t = tick_time(params, tick)
        i = tick % params.ticks
        s = 0.0 if i == 0 else delta * (1 - (t - tick_time(params, tick - i + 1)) / params.tau_s)
        moves.append(mem.sample(tick, s))
        times.append(t - tick_time(params, params.ticks))
    times, moves = np.array(times)[params.ticks:], np.array(moves)[params.ticks:]
    speed = moves[1:] / np.diff(times)
    moving = np.flatnonzero(moves[1:] > 0)
    needs = bench_needs(params, delta)
    spacing = params.tau_s / (params.ticks - 1)
    assert needs.fast_frame_interval == params.tau_f and needs.slow_frame_interval == pytest.approx(spacing)
    assert times[moving[-1] + 1] - params.tau_f == pytest.approx(needs.move_time, abs=2 * spacing)
    assert speed.max() == pytest.approx(needs.motor_speed, rel=0.02)
    assert moves.sum() == pytest.approx(needs.largest_move, rel=0.02)
    # about tau_K ln(delta / theta) = 3.0; the slow ramp's drift -tau_K delta / tau_s shortens it
    assert needs.move_time == pytest.approx(math.log((delta + 0.01) / (0.05 + 0.01)))
    # the slow ramp (delta over tau_s = 100) moves s by a precision of 0.001 in 0.1 time units
    assert bench_needs(params, delta, 0.001).end_window == pytest.approx(0.1)


def test_refused_in_one_line_before_anything_starts(tmp_path):
    out = tmp_path / "run"
    proc = _lab("--transport", "inproc", "--actuator", "operator", out=out)
    assert proc.returncode == 2
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "a person cannot turn within tau_K" in lines[0] and lines[0].startswith("clnet lab: ")
    assert not out.exists()


BUS_PERIODS = 3


@pytest.mark.slow
def test_over_the_bus_the_rehearsal_ends_at_the_inprocess_L_to_the_bit(tmp_path):
    runs = {}
    for transport in ("inproc", "zenoh"):
        proc = _lab("--transport", transport, "--steps", str(BUS_PERIODS), out=tmp_path / transport)
        assert proc.returncode == 0, proc.stderr
        runs[transport] = json.loads(proc.stdout.strip().splitlines()[-1])
    inproc, bus = runs["inproc"], runs["zenoh"]
    assert bus["transport"] == "zenoh" and bus["periods"] == inproc["periods"] == BUS_PERIODS
    assert bus["L"] == inproc["L"] and bus["error"] == inproc["error"]   # to the bit
    assert bus["params"] == inproc["params"]
    # the same frames were taken (the physics server's lab record)
    bus_lines = (tmp_path / "zenoh" / "lab" / LINES).read_text().splitlines()
    assert len(bus_lines) == inproc["frames"] == TICKS * BUS_PERIODS + 1
    L0 = np.asarray(load_scene("symmetry", seed=0).network.L, float)[[0, 1, 2, 3, 4]]
    assert np.max(np.abs(np.array(bus["L"]) - L0)) > 0.1   # it learned something


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["zenoh", "inproc"])
def test_a_device_failing_once_mid_period_leaves_a_record_of_what_the_devices_hold(fake_motor, tmp_path, transport):
    out = tmp_path / "run"
    proc = _lab("--transport", transport, "--steps", str(BUS_PERIODS), "--actuator", "fake-motor",
                "--actuator-option", f"folder={fake_motor}", "--actuator-option", "fail=2:4", out=out)
    assert proc.returncode == 1, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    failed = summary["failed_tick"]
    assert summary["halted"] == "failed"
    moves = int((fake_motor / "2.moves").read_text())
    assert moves == 4   # the failed move was the fourth (edge 2 moves on ticks 1 and 2 of a period); none after
    assert failed["tick"] % TICKS > 0 and failed["tick"] > TICKS   # mid-period, in the second period
    assert failed["not_moved"] == ["2"] and failed["completed"] == ["0", "1", "3", "4"] and failed["unknown"] == []
    assert failed["L"] == summary["L"] == devices(fake_motor)   # the record says what the devices hold
    assert "motor stalled" in failed["refusals"]["2"]
    rows = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()[1:]]
    assert rows[-1]["tick"] == failed["tick"] - 1    # the sawtooth kept up to the last tick every edge took
    assert rows[-1]["L"][2] == devices(fake_motor)[2]   # edge 2's device holds the L it reached then
