"""Issue 21 items 1 and 2 through `clnet train`: a device that fails once mid-step; the record
says what the devices hold; `clnet train --resume DIR` retries what the step left undone and,
the device working again, ends at the uninterrupted run's L to the bit.

The fake device is a plug-in of a package laid beside clnet (module + dist-info, as pip
installs one): a continuous motor whose position lives in a file per edge (it outlives the
process, as a real motor does), failing once on a chosen edge and move without moving."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from supervisor.runtime.record import read_steps, read_summary

FAKE = '''
import os


class Motor:
    def __init__(self, edge, L, L_min, L_max, folder, fail):
        self.edge, self.range, self.quantum, self.folder, self.fail = edge, (L_min, L_max), 0.0, folder, fail
        self._L = L

    def _file(self, name):
        return os.path.join(self.folder, f"{self.edge}.{name}")

    def _save(self):
        with open(self._file("pos"), "w") as fh:
            fh.write(repr(self._L))

    @property
    def position(self):
        return self._L

    def read_position(self):
        with open(self._file("pos")) as fh:
            return float(fh.read())

    def move_to(self, target):
        moves = int(open(self._file("moves")).read()) + 1 if os.path.exists(self._file("moves")) else 1
        with open(self._file("moves"), "w") as fh:
            fh.write(str(moves))
        if self.fail == f"{self.edge}:{moves}":
            raise OSError(f"edge {self.edge}: motor stalled")
        self._L = min(max(target, self.range[0]), self.range[1])
        self._save()
        return self._L

    def snapshot(self):
        return {"kind": "fake-motor", "L": self._L}


def plugin(*, edge, L, L_min, L_max, quantum, folder, fail="", **options):
    motor = Motor(edge, L, L_min, L_max, folder, fail)
    motor._save()
    return motor


def restore(snapshot, *, edge, L, L_min, L_max, quantum, folder, fail="", **options):
    motor = Motor(edge, L, L_min, L_max, folder, fail)
    motor._L = motor.read_position()
    return motor


plugin.restore = restore
'''


@pytest.fixture
def fake_motor(tmp_path, monkeypatch):
    site = tmp_path / "site"
    (site / "fake_motor-0.1.dist-info").mkdir(parents=True)
    (site / "fake_motor.py").write_text(FAKE)
    (site / "fake_motor-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-motor\nVersion: 0.1\n")
    (site / "fake_motor-0.1.dist-info" / "entry_points.txt").write_text(
        "[clnet.actuators]\nfake-motor = fake_motor:plugin\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]))
    folder = tmp_path / "devices"
    folder.mkdir()
    return folder


ARGS = ["symmetry-sim", "--seed", "2", "--steps", "6", "--no-quantize", "--error-threshold", "1e-12", "--json"]


def devices(folder: Path) -> list[float]:
    return [float((folder / f"{e}.pos").read_text()) for e in range(5)]


def test_a_device_fault_mid_step_then_resume_ends_at_the_uninterrupted_L(fake_motor, tmp_path, capsys):
    from supervisor.cli import main
    from supervisor.pytest_plugin import inproc_summary
    reference = inproc_summary("symmetry-sim", seed=2, steps=6, no_quantize=True, error_threshold=1e-12)
    out = tmp_path / "run"
    code = main(["train", *ARGS, "--out", str(out), "--actuator", "fake-motor",
                 "--actuator-option", f"folder={fake_motor}", "--actuator-option", "fail=2:2"])
    printed = capsys.readouterr()
    assert code == 1
    summary = read_summary(out)
    failed = summary["failed_step"]
    assert summary["halted"] == "failed" and failed["step"] == 2 and len(read_steps(out)) == 1
    assert failed["completed"] == ["0", "1", "3", "4"] and failed["not_moved"] == ["2"]
    assert failed["L"] == summary["L_final"] == devices(fake_motor)  # the record says what the devices hold
    assert "learned:" not in printed.out + printed.err  # a failed run learned nothing to speak of
    run = json.loads((out / "run.json").read_text())
    assert run["actuator"] == {"name": "fake-motor", "options": {"folder": str(fake_motor), "fail": "2:2"}}

    code = main(["train", "--resume", str(out), "--json"])
    capsys.readouterr()
    assert code == 0
    summary = read_summary(out)
    assert summary["halted"] == reference["halted"] and summary["steps"] == reference["steps"] == 6
    assert [r["step"] for r in read_steps(out)] == list(range(1, 7))
    worst = max(abs(a - b) for a, b in zip(summary["L_final"], reference["L_final"]))
    assert worst == 0.0, worst  # to the bit
    assert devices(fake_motor) == reference["L_final"]
    # the retried edge moved once more than it would have; the others never twice in step 2
    moves = [int((fake_motor / f"{e}.moves").read_text()) for e in range(5)]
    assert moves == [6, 6, 7, 6, 6]


def test_resume_refuses_a_finished_run_naming_how_it_halted(tmp_path, capsys):
    from supervisor.cli import main
    out = tmp_path / "done"
    assert main(["train", *ARGS[:-1], "--steps", "1", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["train", "--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has finished (halted: step-limit)" in err[0]


def test_over_the_bus_a_fault_leaves_the_record_with_the_devices_and_resume_ends_at_the_uninterrupted_L(
        fake_motor, tmp_path, capsys):
    from supervisor.cli import main
    from supervisor.pytest_plugin import inproc_summary
    reference = inproc_summary("symmetry-sim", seed=2, steps=6, no_quantize=True, error_threshold=1e-12)
    out = tmp_path / "bus"
    bus = ["--transport", "zenoh", "--actuator", "fake-motor",
           "--actuator-option", f"folder={fake_motor}", "--actuator-option", "fail=2:2"]
    code = main(["train", *ARGS, "--out", str(out), *bus])
    printed = capsys.readouterr()
    assert code == 1, printed.err[-3000:]
    summary = read_summary(out)
    failed = summary["failed_step"]
    assert summary["halted"] == "failed" and failed["step"] == 2 and len(read_steps(out)) == 1, summary
    assert failed["completed"] == ["0", "1", "3", "4"] and failed["not_moved"] == ["2"]
    assert failed["L"] == summary["L_final"] == devices(fake_motor)
    run = json.loads((out / "run.json").read_text())
    assert run["actuator"] == {"name": "fake-motor", "options": {"folder": str(fake_motor), "fail": "2:2"}}
    # no re-send moved edge 2 after the run failed (the finding): it moved once, in step 1
    assert int((fake_motor / "2.moves").read_text()) == 2 and devices(fake_motor)[2] == read_steps(out)[0]["L"][2]

    code = main(["train", "--resume", str(out), "--json"])
    printed = capsys.readouterr()
    assert code == 0, printed.err[-3000:]
    summary = read_summary(out)
    assert [r["step"] for r in read_steps(out)] == list(range(1, 7))
    worst = max(abs(a - b) for a, b in zip(summary["L_final"], reference["L_final"]))
    assert worst == 0.0, worst  # to the bit
    assert devices(fake_motor) == reference["L_final"]


def test_a_lab_run_with_a_device_fault_resumes_asking_again_for_the_undone_turn(fake_motor, tmp_path, capsys):
    """clnet lab (a rehearsal in process: rendered photos, tracked): the failed step cannot be
    measured again to the same lengths, so its undone move is retried with them, then the run
    goes on from the next step."""
    from supervisor.cli import main
    out = tmp_path / "lab"
    lab = ["lab", "symmetry", "--rehearse", "--transport", "inproc", "--steps", "4", "--seed", "0", "--json",
           "--quiet"]
    code = main([*lab, "--out", str(out), "--actuator", "fake-motor", "--actuator-option", f"folder={fake_motor}",
                 "--actuator-option", "fail=1:2"])
    printed = capsys.readouterr()
    assert code == 1, printed.err[-2000:]
    failed = read_summary(out)["failed_step"]
    assert failed["step"] == 2 and failed["not_moved"] == ["1"] and failed["L"] == devices(fake_motor)
    assert set(failed["undone"]) == {"1"}
    code = main(["lab", "--resume", str(out), "--rehearse", "--json", "--quiet"])
    printed = capsys.readouterr()
    assert code == 0, printed.err[-3000:]
    summary, rows = read_summary(out), read_steps(out)
    # step 2 completed by its retried move (its moves are in the journal, it has no row: it was not
    # measured whole), then on; the step limit counts the steps observed (supervisor/runtime/halting.py)
    assert [r["step"] for r in rows] == [1, 3, 4, 5]
    assert int((fake_motor / "1.moves").read_text()) == 6  # steps 1, 2 (failed), 2 again, 3, 4, 5
    retried = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
    assert [(e["step"], e["state"]) for e in retried if e["edge"] == "1" and e["step"] == 2][-2:] == \
        [(2, "intent"), (2, "done")]
    assert summary["L_final"] == devices(fake_motor) == rows[-1]["L"]


@pytest.mark.parametrize("transport", ["inproc", "zenoh"])
def test_a_stiffness_fault_mid_step_then_resume_ends_at_the_uninterrupted_L_and_k(fake_motor, tmp_path, capsys,
                                                                                   transport):
    """Issue 21's leftover: k moves are journaled as L moves are. The fake motor as the springs
    (k for L) fails once on edge 2's second move; the record says what the springs hold (over
    the bus: the supervisor's tally carries the k each agent reported), and the resume (its
    stiffness plug-in from run.json) ends at the uninterrupted run's L and k."""
    from supervisor.cli import main
    from supervisor.pytest_plugin import inproc_summary
    reference = inproc_summary("symmetry-sim", seed=2, steps=6, no_quantize=True, error_threshold=1e-12, learn="k")
    springs = tmp_path / "springs"
    springs.mkdir()
    out = tmp_path / "run"
    code = main(["train", *ARGS, "--learn", "k", "--out", str(out), "--transport", transport,
                 "--stiffness-actuator", "fake-motor", "--stiffness-actuator-option", f"folder={springs}",
                 "--stiffness-actuator-option", "fail=2:2"])
    printed = capsys.readouterr()
    assert code == 1, printed.err[-3000:]
    summary = read_summary(out)
    failed = summary["failed_step"]
    assert summary["halted"] == "failed" and failed["step"] == 2 and len(read_steps(out)) == 1, summary
    assert failed["completed"] == ["0", "1", "3", "4"] and failed["not_moved"] == ["2"]
    assert failed["k"] == summary["k_final"] == devices(springs)  # what the springs hold, to the bit
    assert devices(springs) != read_steps(out)[0]["k"]  # the completed edges' springs moved in step 2
    if transport == "inproc":  # the record's own journal (over the bus each agent keeps its own)
        journal = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
        edge2 = [(e["step"], e["state"], e["dof"]) for e in journal if e["edge"] == "2"]
        assert edge2 == [(1, "intent", "k"), (1, "done", "k"), (2, "intent", "k"), (2, "fault", "k")]
        done = {e["edge"]: e["k"] for e in journal if e["step"] == 2 and e["state"] == "done"}
        assert [done[e] for e in ("0", "1", "3", "4")] == [devices(springs)[i] for i in (0, 1, 3, 4)]
        run = json.loads((out / "run.json").read_text())
        assert run["stiffness_actuator"] == {"name": "fake-motor", "options": {"folder": str(springs), "fail": "2:2"}}

    code = main(["train", "--resume", str(out), "--json"])
    printed = capsys.readouterr()
    assert code == 0, printed.err[-3000:]
    summary = read_summary(out)
    assert [r["step"] for r in read_steps(out)] == list(range(1, 7))
    assert summary["k_final"] == reference["k_final"] == devices(springs)  # to the bit
    assert summary["L_final"] == reference["L_final"]
    if transport == "inproc":
        assert [int((springs / f"{e}.moves").read_text()) for e in range(5)] == [6, 6, 7, 6, 6]
