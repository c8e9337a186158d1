"""Closed option sets and value ranges are checked by the parser: exit 2, one line naming
the option, nothing started or written (the registries are the only lists)."""
import subprocess
import sys

import pytest

from physics_server import methods, solvers
from supervisor.cli import main, options
from supervisor.studies import bench

BAD = [
    (["--solver", "foo"], "--solver"),
    (["--fmax", "-1"], "--fmax/--ftol"),
    (["--ftol", "0"], "--fmax/--ftol"),
    (["--eta", "1.5"], "--eta"),
    (["--alpha", "nan"], "--alpha"),
    (["--noise", "loud"], "--noise"),
    (["--noise", "-0.1"], "--noise"),
    (["--steps", "0"], "--steps"),
    (["--size", "-5"], "--size"),
    (["--transport", "carrier-pigeon"], "--transport"),
]


@pytest.mark.parametrize("argv,option", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_train_options_exit_2_before_anything_starts(argv, option, tmp_path, capsys):
    out = tmp_path / "record"
    assert main(["train", "symmetry-sim", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert f"argument {option}" in err[-1]
    assert not out.exists()


def test_the_bus_supervisor_checks_the_same_options():
    proc = subprocess.run([sys.executable, "-m", "supervisor", "symmetry-sim", "--run", "r", "--solver", "foo"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "argument --solver: invalid choice: 'foo'" in proc.stderr


def test_relax_checks_its_options(capsys):
    assert main(["relax", "symmetry-sim", "--solver", "foo"]) == 2
    assert main(["relax", "symmetry-sim", "--fmax=-1e-9"]) == 2
    assert "argument --fmax/--ftol: must be > 0" in capsys.readouterr().err


def test_one_registry_of_solvers():
    assert solvers.METHODS == methods.METHODS
    assert options.SOLVERS == ("auto",) + methods.METHODS
    assert bench.SOLVERS == methods.METHODS


def test_fmax_and_ftol_are_one_option(capsys):
    code = main(["relax", "motion-divider", "--fmax", "1e-9", "--json"])
    a = capsys.readouterr().out.strip().splitlines()[-1]
    code2 = main(["relax", "motion-divider", "--ftol", "1e-9", "--json"])
    b = capsys.readouterr().out.strip().splitlines()[-1]
    import json
    ja, jb = json.loads(a), json.loads(b)
    assert code == code2 == 0 and ja["ftol"] == jb["ftol"] == 1e-9


def test_a_size_beyond_the_machine_is_refused_with_the_estimate(capsys):
    from physics_server.generate import BYTES_PER_EDGE, memory_available
    size = 2 * memory_available() // BYTES_PER_EDGE  # twice what fits, whatever the machine
    assert main(["train", "random", "--size", str(size), "--no-record"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"size {size}: a training needs about" in err[0] and "choose a size below" in err[0]


def test_check_memory_against_a_given_budget():
    from physics_server.errors import NetworkError
    from physics_server.generate import check_memory, memory_needed
    check_memory(10_000, available=memory_needed(10_000))
    with pytest.raises(NetworkError, match="choose a size below about 9,999"):
        check_memory(10_000, available=memory_needed(10_000) - 1)


def test_one_spelling_of_the_scene_for_every_component(capsys):
    assert main(["train", "--scene", "motion-divider", "--steps", "2", "--no-record"]) == 0
    assert main(["train", "motion-divider", "--scene", "symmetry"]) == 2
    assert "two scenes given" in capsys.readouterr().err
    for module in ("physics_server", "supervisor"):
        for spelling in (["motion-divider"], ["--scene", "motion-divider"]):
            proc = subprocess.run([sys.executable, "-m", module, *spelling, "--run", "no/such/run"],
                                  capture_output=True, text=True, timeout=60)
            assert proc.returncode == 2 and "no/such/run" in proc.stderr, (module, spelling, proc.stderr)
