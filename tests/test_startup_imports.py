"""Start-up of a bus run: `clnet train` and the bus supervisor import no scipy, nor does the
physics server of a small scene (relaxed densely, solvers/dense.py).

scipy costs about 0.4-0.5 s of CPU a process here (BENCHMARKS.md, Bus, issue 25); only the
physics server relaxes, so only it needs it, for a scene relaxed sparsely, and then imports it
in a thread beside its start. Each check runs in a fresh interpreter and looks at what it
imported.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

# what each process imports on its way to its first word on the bus (their entry points'
# late imports included), reading the scene as it does
PATHS = {
    "clnet train (the launcher)": (
        "from supervisor.cli import build_parser; build_parser('train'); "
        "import argparse, supervisor.runtime.launcher as l; l._scene(argparse.Namespace(scene='symmetry-sim'))"),
    "the bus supervisor": (
        "import supervisor.__main__ as m, zenoh; from supervisor.runtime import bus, record, resume; "
        "from edge_agent.bus import gc_tuning; from supervisor.cli import cmd_train; "
        "cmd_train.prepare(m.build_parser().parse_args(['symmetry-sim', '--run', 'x', '--steps', '3']))"),
}


def last_line(code: str) -> str:
    """What ``code`` printed last, run in a fresh interpreter (which must succeed)."""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("name", sorted(PATHS))
def test_no_scipy_on_the_way_to_the_bus(name):
    code = PATHS[name] + "; import sys; print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))"
    assert last_line(code) == "[]", f"{name} imported scipy"


# the physics server's own way: its entry point's imports and warm-up for the scene, then a
# whole run's physics through the service's Physics (setup, calibration, a step's relaxes,
# the alignment's adjoint)
SERVER = ("import physics_server.__main__, zenoh; from physics_server import server; "
          "from physics_server.measure_late import sparse_modules, warm_up, measure; "
          "from physics_server.scenes import load_scene; scene = load_scene({scene!r}); "
          "warm_up().join(); warm_up(sparse_modules(scene.network)).join(); import sys; "
          "before = sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'); "
          "physics = measure().Physics(scene); physics.calibrate(scene.tasks()[0], 0.5); task = scene.tasks()[0]; "
          "free = physics.relax_free(task); physics.relax_clamped(task, free, 0.5); physics.cost_gradient(task, free); "
          "print(len(before), free.result.method, 'scipy.sparse.linalg' in sys.modules)")


def test_the_physics_server_of_a_small_scene_never_imports_scipy():
    assert last_line(SERVER.format(scene="symmetry-sim")) == "0 dense False"


def test_the_physics_server_of_a_larger_scene_imports_it_beside_its_start_not_before():
    """Its serving code imports no scipy; the warm-up its entry point starts once the scene is
    read does (in a thread, while the session opens), so the check above can fail."""
    code = ("from physics_server import server; import sys; "
            "before = [m for m in sys.modules if m.split('.')[0] == 'scipy']; "
            "from physics_server.measure_late import sparse_modules, warm_up; "
            "from physics_server.scenes import load_scene; "
            "warm_up(sparse_modules(load_scene('nonlinear-39').network)).join(); "
            "print(len(before), 'scipy.sparse.linalg' in sys.modules)")
    assert last_line(code) == "0 True"


def test_clnet_train_starts_the_physics_server_before_it_imports_numpy():
    """The physics server is the longest way to a ready component (bench_bus_startup.py
    --timeline): `clnet train` starts it before its own numpy (0.1 s of CPU), which it needs
    only to read the scene for the agents' edge list."""
    code = ("import sys; import supervisor.runtime.launcher as l\n"
            "def seen(self, *a, **k):\n"
            "    print('numpy' in sys.modules, flush=True); raise SystemExit(0)\n"
            "l.Stack.start_physics = seen\n"
            "from supervisor.cli import main\n"
            "main(['train', 'symmetry-sim', '--transport', 'zenoh', '--steps', '3', '--no-record'])")
    assert last_line(code) == "False"
