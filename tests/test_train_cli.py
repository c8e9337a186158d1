"""`clnet train`: the JSON contract, the run record, the transports, bad input."""
import json

import pytest

from physics_server.scenes import load_scene
from supervisor.cli import main
from supervisor.runtime.record import read_steps, read_summary

REQUIRED = {"scene", "alpha", "eta", "steps", "halted", "error_initial", "error_final", "cost_initial",
            "cost_final", "L_initial", "L_final"}


def run_cli(capsys, *argv):
    code = main(["train", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def last_json(out):
    return json.loads(out.strip().splitlines()[-1])


def test_json_summary_and_run_record(tmp_path, capsys):
    out_dir = tmp_path / "run"
    code, out, _ = run_cli(capsys, "motion-divider", "--steps", "6", "--json", "--out", str(out_dir),
                           "--error-threshold", "1e-9")
    assert code == 0
    summary = last_json(out)
    assert REQUIRED <= set(summary)
    assert summary["scene"] == "motion-divider" and summary["steps"] == 6 and summary["halted"] == "step-limit"
    scene = load_scene("motion-divider")
    assert summary["alpha"] == scene.defaults["alpha"] and summary["eta"] == scene.defaults["eta"]
    assert summary["L_initial"] == list(scene.network.L[list(scene.tunable)])
    # the record: one line per step, the same summary, charts (matplotlib is a test extra)
    steps = read_steps(out_dir)
    assert [s["step"] for s in steps] == list(range(1, 7))
    assert steps[-1]["L"] == summary["L_final"]
    assert read_summary(out_dir)["L_final"] == summary["L_final"]
    for name in ("L.png", "error.png", "cost.png"):
        assert (out_dir / name).stat().st_size > 1000
    # error_final is the error after the last update: below the last step's (pre-update) error
    task = summary["tasks"][0]
    assert summary["error_final"][task] < steps[-1]["error"]


def test_options_reach_the_run(capsys):
    code, out, _ = run_cli(capsys, "symmetry-sim", "--task", "one-output", "--alpha", "2", "--eta", "0.5",
                           "--steps", "4", "--seed", "3", "--json")
    s = last_json(out)
    assert code == 0 and s["alpha"] == 2.0 and s["eta"] == 0.5 and s["steps"] == 4
    assert s["task_set"] == "one-output" and len(s["error_final"]) == 2
    assert s["L_initial"] == list(load_scene("symmetry-sim", seed=3).network.L[:5])


def test_quantisation_follows_the_scene_and_can_be_switched_off(capsys):
    _, out, _ = run_cli(capsys, "motion-divider", "--steps", "2", "--json")
    assert last_json(out)["quantum"] == load_scene("motion-divider").defaults["quantum"]
    _, out, _ = run_cli(capsys, "motion-divider", "--steps", "2", "--json", "--no-quantize")
    assert last_json(out)["quantum"] == 0.0


def test_noise_is_off_unless_asked(capsys):
    _, quiet, _ = run_cli(capsys, "motion-divider", "--steps", "3", "--json")
    _, noisy, _ = run_cli(capsys, "motion-divider", "--steps", "3", "--json", "--noise", "0.1", "--seed", "4")
    assert last_json(quiet)["noise"] == 0.0 and last_json(noisy)["noise"] == 0.1
    _, lab, _ = run_cli(capsys, "motion-divider", "--steps", "3", "--json", "--noise", "lab", "--seed", "4")
    assert last_json(lab)["L_final"] == last_json(noisy)["L_final"]  # lab sigma is 0.1 cm


def test_trials_run_in_sequence(capsys):
    code, out, _ = run_cli(capsys, "motion-divider", "--trials", "--json")
    s = last_json(out)
    assert code == 0 and len(s["trials"]) == 4
    for prev, trial in zip(s["trials"], s["trials"][1:]):
        assert trial["L_initial"] == prev["L_final"]
    assert s["L_initial"] == s["trials"][0]["L_initial"] and s["L_final"] == s["trials"][-1]["L_final"]


def test_alignment_can_be_skipped(tmp_path, capsys):
    run_cli(capsys, "symmetry-sim", "--seed", "1", "--steps", "2", "--out", str(tmp_path / "a"))
    run_cli(capsys, "symmetry-sim", "--seed", "1", "--steps", "2", "--out", str(tmp_path / "b"), "--no-alignment")
    with_cos, without = read_steps(tmp_path / "a"), read_steps(tmp_path / "b")
    assert all(0.5 < s["alignment"] <= 1.0 for s in with_cos)
    assert all(s["alignment"] is None for s in without)
    assert [s["L"] for s in with_cos] == [s["L"] for s in without]


def test_no_progress_when_stderr_is_not_a_terminal(capsys):
    code, out, err = run_cli(capsys, "symmetry-sim", "--task", "one-output", "--alpha", "2", "--steps", "40",
                             "--seed", "0", "--json")
    assert code == 0 and "/40" not in err and "/40" not in out


def test_a_progress_bar_on_a_terminal_and_quiet_silences_it(tmp_path):
    import os
    import pty
    import subprocess
    import sys

    def on_a_terminal(*extra):
        master, slave = pty.openpty()
        proc = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "train", "symmetry-sim", "--task",
                                 "one-output", "--alpha", "2", "--steps", "40", "--seed", "0", "--no-record",
                                 "--no-alignment", *extra], stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        os.close(master)
        assert proc.wait(120) == 0
        return b"".join(chunks).decode(errors="replace")

    seen = on_a_terminal()
    assert "\r" in seen and "training [" in seen and "] 40/40 task" in seen  # redrawn in place
    assert "/40" not in on_a_terminal("--quiet")


def test_version(capsys):
    from importlib.metadata import version
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"clnet {version('clnet')}"


@pytest.mark.parametrize("argv,needle", [
    (["no-such-scene"], "no-such-scene"),
    (["motion-divider", "--noise", "loud"], "--noise"),
    (["motion-divider", "--alpha", "-1"], "alpha"),
    (["motion-divider", "--task", "nope"], "nope"),
    (["motion-divider", "--trials", "--task", "a=2.00"], "exclude"),
    (["symmetry-sim", "--trials"], "no trials"),
])
def test_bad_arguments_exit_2_with_a_clear_message(capsys, argv, needle):
    code, _, err = run_cli(capsys, *argv)
    assert code == 2 and needle in err


def test_a_quantisation_stall_is_named_in_the_summary(capsys):
    """alpha so small that every request is under half a 0.079 cm turn: nothing moves, and
    the run says why (the same case with continuous turnbuckles reports no stall)."""
    code, out, err = run_cli(capsys, "symmetry", "--seed", "1", "--alpha", "0.005", "--steps", "6",
                             "--no-alignment", "--json")
    assert len(out.strip().splitlines()) == 1  # --json: stdout is the JSON line alone
    summary = json.loads(out)
    assert code == 0 and summary["halted"] == "updates-zero"
    assert "quantisation-stall" in {f["kind"] for f in summary["findings"]}
    assert "finding: quantisation-stall" in err  # the report for people is on stderr
    code, out, _ = run_cli(capsys, "symmetry", "--seed", "1", "--alpha", "0.005", "--steps", "6",
                           "--no-alignment", "--no-quantize", "--json")
    summary = json.loads(out.strip().splitlines()[-1])
    assert "quantisation-stall" not in {f["kind"] for f in summary["findings"]}


def test_the_report_says_what_was_learned_and_where_the_record_is(capsys, tmp_path):
    out_dir = tmp_path / "sym"
    code, out, _ = run_cli(capsys, "symmetry", "--seed", "3", "--out", str(out_dir))
    assert code == 0
    learned = next(line for line in out.splitlines() if "learned:" in line)
    steps = [json.loads(line) for line in (out_dir / "steps.jsonl").read_text().splitlines()]
    L = dict(zip(json.loads((out_dir / "summary.json").read_text())["tunable"], steps[-1]["L"]))
    assert f"L1 = L2 to {abs(L[0] - L[1]):.2g} cm" in learned and f"L4 = L5 to {abs(L[3] - L[4]):.2g} cm" in learned
    assert f"record in {out_dir}" in out and "error.png" in out
    assert steps[1]["L_before"] == steps[0]["L"]  # a row's error belongs to the L before its update


def test_the_default_record_goes_under_the_runs_directory(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("CLNET_RUNS_DIR", str(tmp_path / "runs"))
    code, out, _ = run_cli(capsys, "motion-divider", "--steps", "2")
    made = list((tmp_path / "runs").iterdir())
    assert code == 0 and len(made) == 1 and made[0].name.startswith("motion-divider-")
    assert (made[0] / "summary.json").exists() and f"record in {made[0]}" in out
    code, out, _ = run_cli(capsys, "motion-divider", "--steps", "2", "--no-record")
    assert len(list((tmp_path / "runs").iterdir())) == 1 and "record" not in out



def test_the_exit_status_says_how_the_run_ended(capsys):
    """Documented codes: 0 a halting rule (converged, updates-zero, step limit), 1 failed,
    2 bad input, 3 diverged (the buckling run of docs/REPRODUCTION.md), 130 interrupted."""
    code, out, _ = run_cli(capsys, "nonlinear-39", "--seed", "2", "--variant", "buckle", "--no-quantize",
                           "--steps", "60", "--no-record", "--json")
    assert json.loads(out)["halted"] == "diverged" and code == 3
    code, out, _ = run_cli(capsys, "motion-divider", "--steps", "2", "--no-record", "--json")
    assert json.loads(out)["halted"] == "step-limit" and code == 0
    from supervisor.cli.cmd_train import EXIT_STATUS
    assert EXIT_STATUS == {"converged": 0, "updates-zero": 0, "step-limit": 0, "failed": 1, "diverged": 3,
                           "unlearnable": 3, "interrupted": 130, "stopped": 0}
    # a relative task learned with rest lengths (paper, Appendix F): its error cannot move
    code, out, _ = run_cli(capsys, "motion-divider", "--task", "relative", "--no-quantize", "--no-record", "--json")
    assert json.loads(out)["halted"] == "unlearnable" and code == 3
