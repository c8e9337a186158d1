"""The lab (physics_server/lab, `clnet lab`): the measured network against the simulated one.

- MeasuredService answers what PhysicsService answers on the same state, within the
  tracker's error (the rehearsal bench photographs a simulated network and tracks it);
- what the bench is told to hold (inputs; outputs clamped at x_F + eta (x_D - x_F) from the
  measured free positions), typed-in positions, a photo file;
- a bad frame fails its phase with the tracker's message, in the service and in a run;
- the rehearsal over the bus converges on `symmetry` as the simulation does.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.protocol import ErrorCode
from physics_server.camera.image import write_image
from physics_server.lab import CameraBench, MeasuredService, RehearsalBench, TypedBench
from physics_server.lab.record import LINES, tracker_error
from physics_server.scenes import load_scene
from physics_server.service import PhysicsService, Reply, fingerprint

RUN = "lab"
TRACKER_CM = 0.02  # the tracker's error on node positions in these frames is below 0.01 cm
ROOT = Path(__file__).resolve().parents[1]


def setup_call(sc):
    args = {"fingerprint": fingerprint(sc), "L": p.pack_f64(sc.network.L.tolist()), "solver": "auto",
            "noise": 0.0, "task_sets": [None], "ftol": 1e-10}
    return p.PhysicsCall(run=RUN, step=0, op="setup", args=args)


def relax(task, phase="free", step=1, eta=1.0, **options):
    return p.RelaxRequest(run=RUN, step=step, task=task, phase=phase, eta=eta, ftol=1e-10, method="auto",
                          options={"deliver": True, **options})


def unpack(b):
    return np.frombuffer(b, dtype="<f8")


def ready(service):
    out = service.handle(setup_call(service.scene))
    assert isinstance(out, Reply) and out.answer.ok, out
    return service


class Spy:
    """A bench that keeps the settings it was given and measures with another bench."""

    def __init__(self, inner):
        self.inner, self.settings = inner, []

    def turnbuckles(self, L):
        self.inner.turnbuckles(L)

    def measure(self, setting):
        self.settings.append(setting)
        return self.inner.measure(setting)


@pytest.mark.parametrize("seed", [0, 2])
def test_measured_answers_match_the_simulation_on_the_same_state(seed, tmp_path):
    sc = load_scene("symmetry", seed=seed)
    sim = ready(PhysicsService(RUN, sc))
    lab = ready(MeasuredService(RUN, sc, RehearsalBench(sc, seed=seed), tmp_path))
    task = sc.tasks()[0].name
    a, b = sim.handle(relax(task)), lab.handle(relax(task))
    assert b.answer.success, b.answer.message
    np.testing.assert_allclose(unpack(b.answer.data["s"]), unpack(a.answer.data["s"]), atol=TRACKER_CM)
    np.testing.assert_allclose(unpack(b.answer.data["res_m"]), unpack(a.answer.data["res_m"]), atol=TRACKER_CM)
    np.testing.assert_allclose(unpack(b.answer.data["res_t"]), unpack(a.answer.data["res_t"]), atol=1e-6)
    assert b.answer.energy == pytest.approx(a.answer.energy, rel=1e-3)
    # the agents get their lengths exactly as in simulation: same keys, the answer's s
    assert [k for k, _ in b.deliveries] == [k for k, _ in a.deliveries]
    assert [m.s for _, m in b.deliveries] == unpack(b.answer.data["s"]).tolist()
    a2 = sim.handle(relax(task, "clamped", free=a.answer.data["state"]))
    b2 = lab.handle(relax(task, "clamped", free=b.answer.data["state"]))
    assert b2.answer.success, b2.answer.message
    np.testing.assert_allclose(unpack(b2.answer.data["s"]), unpack(a2.answer.data["s"]), atol=TRACKER_CM)
    # the learning signal s_C - s_F, what an agent acts on
    np.testing.assert_allclose(unpack(b2.answer.data["s"]) - unpack(b.answer.data["s"]),
                               unpack(a2.answer.data["s"]) - unpack(a.answer.data["s"]), atol=2 * TRACKER_CM)
    lines = [json.loads(x) for x in (tmp_path / LINES).read_text().splitlines()]
    assert [ln["phase"] for ln in lines] == ["free", "clamped"]
    assert all((tmp_path / ln["frame"]).exists() and len(ln["marker_px"]) == 11 for ln in lines)
    assert tracker_error(lines)["max"] < TRACKER_CM


def test_the_bench_is_told_the_inputs_then_the_clamps_from_the_measured_free_state(tmp_path):
    sc = load_scene("symmetry", seed=1)
    spy = Spy(RehearsalBench(sc, seed=1))
    lab = ready(MeasuredService(RUN, sc, spy))
    task = sc.tasks()[0]
    free = lab.handle(relax(task.name)).answer
    lab.handle(relax(task.name, "clamped", eta=0.5, free=free.data["state"]))
    s_free, s_clamped = spy.settings
    assert [(h.node, h.axis, h.kind) for h in s_free.held] == [(n, a, "input") for n, a, _ in task.inputs]
    x_free = lab._states[free.data["state"]].x_measured
    clamps = [h for h in s_clamped.held if h.kind == "clamp"]
    assert [(h.node, h.axis) for h in clamps] == [(n, a) for n, a, _ in task.outputs]
    for h, (node, axis, target) in zip(clamps, task.outputs):
        assert h.value == pytest.approx(x_free[node, axis] + 0.5 * (target - x_free[node, axis]), abs=1e-12)
    text = "\n".join(s_clamped.lines())
    assert "clamp" in text and "cm from the left rail" in text and "from the bottom rail" in text
    # the same setting again (no turnbuckle turned): measured once
    lab.handle(relax(task.name, step=2))
    assert len(spy.settings) == 2 and lab.measured == 2


def test_typed_positions_and_a_photo_file_are_measurements_too(tmp_path):
    sc = load_scene("symmetry", seed=0)
    sim = ready(PhysicsService(RUN, sc))
    task = sc.tasks()[0].name
    truth = sim.physics.relax_free(sc.tasks()[0], remember=False).x
    answers = iter(f"{x:.4f} {y:.4f}" for x, y in truth[[4, 5]])
    typed = ready(MeasuredService(RUN, sc, TypedBench(sc, lambda prompt: next(answers))))
    out = typed.handle(relax(task)).answer
    assert out.success
    np.testing.assert_allclose(unpack(out.data["s"]), unpack(sim.handle(relax(task)).answer.data["s"]), atol=2e-4)
    # a person's camera bench: the photo is a file, tracked as `clnet track` would
    rehearsal = RehearsalBench(sc, seed=0)
    photo = tmp_path / "photo.png"

    def capture(setting):
        write_image(photo, rehearsal._photo(setting)[0])
        return str(photo)
    told = []
    camera = ready(MeasuredService(RUN, sc, CameraBench(sc, capture, told.append)))
    out = camera.handle(relax(task)).answer
    assert out.success and str(photo) in out.message
    np.testing.assert_allclose(unpack(out.data["s"]), unpack(sim.handle(relax(task)).answer.data["s"]),
                               atol=TRACKER_CM)
    assert told[0].startswith("step 1 free")


@pytest.mark.parametrize("fault, words", [("extra", "extra blob"), ("missing", "missing marker")])
def test_a_bad_frame_fails_the_phase_naming_the_frame_and_the_problem(fault, words):
    sc = load_scene("symmetry", seed=0)
    lab = ready(MeasuredService(RUN, sc, RehearsalBench(sc, seed=0, faults={1: fault})))
    out = lab.handle(relax(sc.tasks()[0].name))
    assert isinstance(out, Reply) and not out.answer.success
    assert out.answer.code == ErrorCode.FAILED and not out.deliveries
    assert "the measurement of the free state of step 1 failed" in out.answer.message
    assert words in out.answer.message and "step 1 free" in out.answer.message


def test_a_run_with_a_bad_frame_exits_1_with_the_message(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "supervisor.cli", "lab", "symmetry", "--rehearse", "--transport",
                           "inproc", "--lab-option", "fault=3:missing", "--out", str(tmp_path / "r"), "--json"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 1, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["halted"] == "failed" and "missing marker" in summary["halt_message"]
    assert "rehearsal frame 3" in summary["halt_message"]


def _sim_steps(seed: int) -> dict:
    out = subprocess.run([sys.executable, "-m", "supervisor.cli", "train", "symmetry", "--seed", str(seed), "--json",
                          "--no-record"], capture_output=True, text=True, timeout=120, cwd=ROOT, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_the_rehearsal_over_the_bus_converges_as_the_simulation(tmp_path):
    seed = 1
    sim = _sim_steps(seed)
    out = tmp_path / "rehearsal"
    proc = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "lab", "symmetry", "--rehearse", "--seed",
                             str(seed), "--json", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:  # the launcher stops every component it started on SIGTERM
            os.killpg(proc.pid, signal.SIGTERM)
            proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["transport"] == "zenoh" and summary["halted"] == "converged"
    task = "y_source=eq"
    assert summary["error_final"][task] < 0.28
    assert summary["steps"] <= sim["steps"] + 2
    assert set(summary) >= set(sim)  # the same summary as a simulated run (plus the bus figures)
    assert (out / "steps.jsonl").exists() and (out / "summary.json").exists()
    lines = [json.loads(x) for x in (out / "lab" / LINES).read_text().splitlines()]
    assert len(lines) == 2 * summary["steps"] + 2  # each step's two phases and the final evaluation
    assert tracker_error(lines)["max"] < TRACKER_CM
    assert all((out / "lab" / ln["frame"]).exists() for ln in lines)


def test_the_lab_core_imports_no_zenoh():
    code = "import sys, physics_server.lab; print('zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"


def test_a_slipping_operator_leaves_the_rehearsal_turnbuckles_off_what_the_agents_report():
    sc = load_scene("symmetry", seed=0)
    bench = RehearsalBench(sc, seed=0, slip=0.079)
    L = {int(e): float(sc.network.L[e]) for e in sc.tunable}
    bench.turnbuckles(L)  # as configured: nothing turned, nothing slips
    np.testing.assert_array_equal(bench.physics.tunable_L, [L[e] for e in sc.tunable])
    turned = {**L, 0: L[0] + 0.158}
    bench.turnbuckles(turned)
    off = bench.physics.tunable_L - np.array([turned[e] for e in sc.tunable])
    assert off[0] != 0 and abs(off[0]) < 0.5 and np.all(off[1:] == 0)


def test_at_the_bench_the_terminal_says_what_to_hold_and_keeps_the_measurements(tmp_path):
    """A person's run with typed positions on stdio: Enter to every question (the turnbuckles
    set as told, every node where it is expected): the prompts, the record, exit 0."""
    out = tmp_path / "bench"
    proc = subprocess.run([sys.executable, "-m", "supervisor.cli", "lab", "symmetry", "--bench", "typed",
                           "--terminal", "stdio", "--steps", "2", "--out", str(out), "--json"],
                          input="\n" * 100, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    said = proc.stdout + proc.stderr
    assert "edge L1: set L to" in said and "check before step 1 free (y_source=eq): hold the inputs" in said
    assert "clamp  x of node 5 (target) = 0.000 cm: 22.50 cm from the left rail" in said
    # stdio is the person's terminal here, so the questions share stdout; the JSON is its end
    assert json.loads(proc.stdout[proc.stdout.rindex('{"scene"'):])["scene"] == "symmetry"
    lines = [json.loads(x) for x in (out / "lab" / LINES).read_text().splitlines()]
    assert [(ln["source"], ln["phase"]) for ln in lines] == [("typed", "free"), ("typed", "clamped")]
    assert (out / "steps.jsonl").exists() and (out / "summary.json").exists()
