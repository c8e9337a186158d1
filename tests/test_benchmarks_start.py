"""Every benchmark script BENCHMARKS.md names starts: its imports resolve against today's
code and its options parse (``--help``). bench_bank.py had imported two functions removed a
week earlier and no run had noticed. Modules without a ``__main__`` block (the shared
helpers, the ASE and jax-md peers that the scripts import when asked) are not scripts."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def scripts() -> list[Path]:
    return sorted(p for p in BENCHMARKS.glob("*.py") if 'if __name__ == "__main__"' in p.read_text())


def test_every_benchmark_script_starts_and_prints_its_usage():
    found = scripts()
    assert len(found) >= 10 and BENCHMARKS / "bench_bank.py" in found
    procs = {p.name: subprocess.Popen([sys.executable, str(p), "--help"], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True) for p in found}
    failed = {}
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=180)
            if proc.returncode != 0 or "usage" not in out.lower():
                failed[name] = (proc.returncode, err.strip().splitlines()[-1:] or out[:200])
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert not failed, failed


def test_a_benchmark_measures_the_tree_pythonpath_names(tmp_path):
    """An A/B run names its baseline tree by PYTHONPATH: no script may put its own tree before
    it (ten did, so a baseline run measured the tree it was started from)."""
    other = tmp_path / "other-tree"
    for package in ("physics_server", "supervisor", "edge_agent", "clnet"):
        (other / package).mkdir(parents=True)
        (other / package / "__init__.py").write_text("raise SystemExit('the other tree was imported')\n")
    env = {"PYTHONPATH": str(other), "PATH": str(Path(sys.executable).parent)}
    wrong, reached = {}, 0
    for script in scripts():
        done = subprocess.run([sys.executable, "-X", "importtime", str(script), "--help"], capture_output=True,
                              text=True, cwd=tmp_path, env=env, timeout=180)
        if "the other tree was imported" in done.stderr:
            reached += 1
        elif any(line.rsplit("|", 1)[-1].strip().split(".")[0] in ("physics_server", "supervisor", "edge_agent")
                 for line in done.stderr.splitlines() if line.startswith("import time:")):
            wrong[script.name] = "imported the project from its own tree"  # (scripts that import lazily: neither)
    assert not wrong, wrong
    assert reached >= 10
