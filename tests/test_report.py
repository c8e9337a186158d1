"""The end-of-run report says what the run reached: a run stopped above its threshold says
where and why and is not called learned; every error figure says when it was measured and
in which unit; the step limit reads as what it is; the summary names its record."""
from __future__ import annotations

import json

from supervisor.cli import main, report


def run_cli(capsys, *argv):
    code = main(["train", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_motion_divider_s_stall_is_said_and_not_called_learned(capsys, tmp_path):
    code, out, err = run_cli(capsys, "motion-divider", "--out", str(tmp_path / "md"), "--json")
    summary = json.loads(out)
    L1, L2 = summary["L_final"]
    # the equation of state y1 = y2/2 + (L1 - L2)/2: the error of the task a = 2 in closed form
    assert abs(summary["error_final"]["a=2.00"] - abs(2.0 - (L1 - L2) / 2)) < 1e-9
    stall = f"did not reach the threshold 0.1 cm: stalled at {summary['error_final']['a=2.00']:.3g} cm, " \
            "the turnbuckles' quantum (0.079 cm a step"
    assert code == 0 and summary["halted"] == "updates-zero" and stall in err
    assert "learned:" not in err and "not learned; where it stands" in err
    assert summary["reached_threshold"] is False and summary["record"] == str(tmp_path / "md")
    assert json.loads((tmp_path / "md" / "summary.json").read_text())["record"] == str(tmp_path / "md")


def test_every_error_figure_says_when_it_was_measured(capsys, tmp_path):
    code, out, _ = run_cli(capsys, "symmetry", "--seed", "3", "--out", str(tmp_path / "s"))
    rows = [json.loads(line) for line in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()]
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    head, errors = out.splitlines()[:2]
    n = rows[-1]["step"]
    assert summary["halted"] == "converged" and f"step {n}'s before its update" in head
    assert f"y_source=eq {rows[-1]['errors']['y_source=eq']:.3g}" in head  # the figure the rule saw
    assert summary["error_last_step"] == rows[-1]["errors"]
    first, final = summary["error_initial"]["y_source=eq"], summary["error_final"]["y_source=eq"]
    assert f"{first:.3g} cm before the first update -> {final:.3g} cm after the last update" in errors
    assert first == rows[0]["error"] and summary["reached_threshold"] is True and "  learned: L1 = L2" in out


def test_the_step_limit_reads_as_what_it_is(capsys):
    code, out, _ = run_cli(capsys, "symmetry-sim", "--steps", "3", "--no-record")
    assert code == 0 and "halted: step-limit (ran the 3 steps it was given, --steps" in out
    assert "did not reach the threshold 1e-06: at" in out and "when the step limit came" in out
    assert " cm" not in out  # simulation units: no unit is made up


def test_a_base_install_says_the_charts_need_the_plot_extra(capsys, tmp_path, monkeypatch):
    from supervisor.studies import plots
    monkeypatch.setattr(plots, "available", lambda: False)
    code, out, _ = run_cli(capsys, "motion-divider", "--steps", "2", "--out", str(tmp_path / "r"))
    assert "no charts: matplotlib is not installed (pip install 'clnet[plot]')" in out
    assert not list((tmp_path / "r").glob("*.png"))


def _run(halted, final, threshold=0.1, findings=(), quantum=0.079):
    return {"scene": "s", "steps": 4, "max_steps": 4, "halted": halted, "halt_message": "m",
            "error_initial": {"t": 1.0}, "error_final": {"t": final}, "error_threshold": threshold,
            "cost_initial": 1.0, "cost_final": 0.1, "quantum": quantum, "findings": list(findings)}


def test_the_shortfall_names_its_cause():
    stall = [{"kind": "quantisation-stall", "message": ""}]
    assert report.shortfall(_run("updates-zero", 0.2, findings=stall), " cm", 0.079).startswith(
        "did not reach the threshold 0.1 cm: stalled at 0.2 cm, the turnbuckles' quantum (0.079 cm")
    assert "tasks' updates cancel" in report.shortfall(_run("updates-zero", 0.2), "", 0.079)
    assert "step limit came" in report.shortfall(_run("step-limit", 0.2), "", 0.0)
    for reached in (_run("updates-zero", 0.05), _run("converged", 0.2), _run("updates-zero", 0.2, threshold=None),
                    _run("diverged", 0.2)):
        assert report.shortfall(reached, "", 0.079) is None


def test_trials_are_learned_only_if_every_trial_reached_its_threshold():
    good, short = _run("converged", 0.05), _run("updates-zero", 0.2)
    assert report.learned_lines({**good, "trials": [good, good]}, ["x"]) == ["  learned: x"]
    assert report.learned_lines({**good, "trials": [short, good]}, ["x"]) == ["  not learned; where it stands: x"]
    assert report.reached_threshold(_run("converged", 0.1)) is False  # below, not at


def test_the_motion_divider_reaches_its_threshold_where_its_scene_says(capsys):
    """physics_server/scenes/motion_divider.py: alpha >= 0.395 gets below 0.1 cm with half-turns."""
    code, out, _ = run_cli(capsys, "motion-divider", "--alpha", "0.4", "--no-record", "--json")
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["halted"] == "converged" and summary["reached_threshold"] is True
    assert max(summary["error_final"].values()) < 0.1
