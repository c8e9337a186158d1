"""Start-up of a bus run: `clnet train` and the bus supervisor import no scipy.

scipy costs about 0.4-0.5 s of CPU a process here (BENCHMARKS.md, Bus, issue 25); only the
physics server relaxes, so only it needs it, and it imports it in a thread beside its start.
Each check runs in a fresh interpreter and looks at what it imported.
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


@pytest.mark.parametrize("name", sorted(PATHS))
def test_no_scipy_on_the_way_to_the_bus(name):
    code = PATHS[name] + "; import sys; print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]", f"{name} imported scipy"


def test_the_physics_server_imports_it_beside_its_start_not_before():
    """Its serving code imports no scipy; the warm-up its entry point starts first does (in a
    thread, while the session opens), so the check above can fail."""
    code = ("from physics_server import server; import sys; "
            "before = [m for m in sys.modules if m.split('.')[0] == 'scipy']; "
            "from physics_server.measure_late import warm_up; warm_up().join(); "
            "print(len(before), 'scipy.sparse.linalg' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "0 True"
