"""Runs the tests start write their default records under a temporary directory, not ./runs."""
import pytest


@pytest.fixture(autouse=True, scope="session")
def _runs_dir(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("CLNET_RUNS_DIR", str(tmp_path_factory.mktemp("runs")))
    yield
    mp.undo()
