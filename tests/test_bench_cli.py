"""`clnet bench` and the sweep behind it: accuracy judged against closed forms, the basin
test against a known second minimum, the Pareto front against brute force, bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest

from physics_server.network import make_network
from physics_server.scenes import Scene, Task, load_scene
from physics_server.solvers import relax
from supervisor.studies import bench
from supervisor.cli import main


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_motion_divider_sweep_errors_are_fmax_over_the_stiffness(capsys):
    """1-D linear springs: the energy is quadratic with stiffness k1 + k2 = 26 N/cm at the
    one free node, so a state with residual fmax is exactly fmax / 26 from the minimum, and
    the reference is the closed form y1 = y2/2 + (L1 - L2)/2."""
    rc = main(["bench", "motion-divider", "--solvers", "linear,fire,lbfgs", "--tolerances", "1e-3,1e-7",
               "--no-peers", "--repeats", "1", "--json"])
    assert rc == 0
    out = _last_json(capsys)
    sc = load_scene("motion-divider")
    net = sc.network
    case = bench.make_case(sc, seed=0)
    ref = bench.reference(case)
    assert ref.x[1, 0] == pytest.approx(net.positions[2, 0] / 2 + (net.L[0] - net.L[1]) / 2, abs=1e-12)
    labels = {p["label"] for p in out["points"]}
    assert {"linear", "lbfgs maxcor=5"} <= labels and any(lab.startswith("fire") for lab in labels)
    for p in out["points"]:
        assert p["basin"] == "same"
        if p["success"]:
            assert p["fmax"] <= p["ftol"]
        assert p["error"] == pytest.approx(p["fmax"] / (2 * 13.0), rel=1e-6, abs=1e-13)
    assert len(out["points"]) == 2 * (1 + 4 + 3)       # (linear, 4 FIRE, 3 L-BFGS settings) x 2 tolerances


def _bistable():
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.6]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    net = make_network(x, [[0, 2], [1, 2]], k=1.0, L=1.5, L_min=1.0, L_max=2.0, fixed=fixed)
    task = Task("t", inputs=[], outputs=[(2, 1, 0.0)])
    return Scene(name="bistable", description="two wells", network=net, units={"length": "1"},
                 task_sets={"t": [task]}, default_task_set="t", tunable=[0, 1], defaults={},
                 initial={"method": "fixed"})


def test_an_end_point_in_the_other_well_is_reported_and_kept_off_the_front():
    case = bench.make_case(_bistable(), perturb=0.0)
    ref = bench.reference(case)
    assert ref.x[2, 1] == pytest.approx(np.sqrt(1.25), abs=1e-10)    # the upper well, from y = 0.6
    lower = case.x0.copy()
    lower[2, 1] = -0.6
    r = relax(case.network, case.hold, x0=lower, method="newton", ftol=1e-10)
    p = bench._point(case, ref, bench.Setting("newton", "newton"), 1e-10, r, None)
    assert p.basin == "other"
    assert p.error == pytest.approx(2 * np.sqrt(1.25), abs=1e-8)
    assert p.error_own < 1e-9                                          # converged, just elsewhere
    good = bench.measure_point(case, ref, bench.Setting("newton", "newton"), 1e-10)
    assert good.basin == "same"
    assert bench.pareto_front([p, good]) == [good]


def test_pareto_front_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = [bench.Point("s", "x", f"p{i}", 1e-6, float(t), True, "", 0.0, float(e), 0.0,
                       "same" if rng.random() < 0.8 else "other", 1, 1, 0.0)
           for i, (t, e) in enumerate(rng.random((60, 2)))]
    front = bench.pareto_front(pts)
    same = [p for p in pts if p.basin == "same"]
    brute = [p for p in same if not any(q.wall_s <= p.wall_s and q.error <= p.error and q is not p
                                        and (q.wall_s < p.wall_s or q.error < p.error) for q in same)]
    assert sorted(p.label for p in front) == sorted(p.label for p in brute)


def test_bench_writes_chart_and_results(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    rc = main(["bench", "symmetry-sim", "--solvers", "newton", "--tolerances", "1e-6", "--no-peers",
               "--repeats", "1", "--learn", "--learn-steps", "3", "--learn-tolerances", "1e-4,1e-10",
               "--out", str(tmp_path), "--json"])
    assert rc == 0
    out = _last_json(capsys)
    for ext in ("png", "svg", "json"):
        assert (tmp_path / f"pareto-symmetry-sim.{ext}").stat().st_size > 0
    learned = out["learned"]
    assert learned[0]["solver"] == "reference newton" and learned[0]["dL_vs_ref"] == 0.0
    loose, tight = learned[1], learned[2]
    assert loose["steps"] == tight["steps"] == 3
    assert tight["dL_vs_ref"] < loose["dL_vs_ref"]                  # the learned L follow the tolerance


@pytest.mark.parametrize("argv,needle", [
    (["--solvers", "newton,simplex"], "--solvers"),
    (["--tolerances", "1e-6,-1"], "--tolerances"),
    (["--tolerances", "tight"], "--tolerances"),
    (["--size", "100"], "size"),
    (["--perturb", "nan"], "perturb"),
])
def test_bad_arguments_exit_2_and_name_the_problem(argv, needle, capsys):
    assert main(["bench", "symmetry-sim", *argv]) == 2
    assert needle in capsys.readouterr().err


def test_ase_fire_peer_holds_the_same_dofs_and_reaches_the_same_state():
    pytest.importorskip("ase")
    case = bench.make_case(load_scene("symmetry-sim", seed=2))
    ref = bench.reference(case)
    peer = bench.ase_fire(case, 1e-8, 100_000)
    assert peer["converged"] and peer["fmax"] <= 1e-8
    held = case.hold.mask | case.network.fixed
    assert np.array_equal(peer["x"][held], ref.x[held])              # inputs and frame did not move
    assert bench.node_distance(peer["x"], ref.x) < 1e-6
