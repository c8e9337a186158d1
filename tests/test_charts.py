"""The run charts: an updates-applied axis whose last point is the final value, units, the
threshold line, quantile bands (and named edges) for many edges; a Ctrl-C while they are
drawn keeps the whole ones and says so in one line."""
from __future__ import annotations

import numpy as np
import pytest

plots = pytest.importorskip("supervisor.studies.plots")
if not plots.available():
    pytest.skip("matplotlib is not installed", allow_module_level=True)


def _rows(edges: int, steps: int = 4, seed: int = 1) -> list[dict]:
    rng = np.random.default_rng(seed)
    L = rng.uniform(0.5, 1.0, edges)
    rows = []
    for n in range(1, steps + 1):
        before, L = L, L + rng.normal(0, 0.01, edges)
        rows.append({"step": n, "task": "t", "error": 0.5 ** n, "contrast": 0.25 ** n, "L_before": before.tolist(),
                     "L": L.tolist()})
    return rows


@pytest.fixture
def figures(monkeypatch):
    """The figures plot_run saves, kept open for reading (by file name)."""
    seen = {}

    def keep(fig, path, plt):
        seen[path.name] = fig
        fig.savefig(path, dpi=30)  # drawn, so its texts are laid out; not closed
        return path
    monkeypatch.setattr(plots, "_save", keep)
    yield seen
    import matplotlib.pyplot as plt
    plt.close("all")


def test_the_last_point_is_the_final_value_and_the_threshold_is_drawn(tmp_path, figures):
    rows = _rows(5)
    final = {"error_final": {"t": 0.03}, "cost_final": 0.002}
    plots.plot_run(rows, tmp_path, title="s", unit="cm", threshold=0.1, final=final, energy_unit="N cm")
    error = figures["error.png"].axes[0]
    task = next(line for line in error.get_lines() if line.get_label() == "task t")
    assert list(task.get_xdata()) == [0, 1, 2, 3, 4] and task.get_ydata()[-1] == 0.03  # after the 4th update
    assert list(task.get_ydata()[:-1]) == [r["error"] for r in rows]  # each before its step's update
    threshold = next(line for line in error.get_lines() if line.get_label().startswith("threshold"))
    assert set(threshold.get_ydata()) == {0.1} and threshold.get_label() == "threshold 0.1 cm"
    assert "(cm, log scale)" in error.get_ylabel() and "updates applied" in error.get_xlabel()
    L = figures["L.png"].axes[0]
    first = L.get_lines()[0]
    assert first.get_ydata()[0] == rows[0]["L_before"][0] and first.get_ydata()[-1] == rows[-1]["L"][0]
    assert "(cm)" in L.get_ylabel() and L.get_xlabel()
    cost = figures["cost.png"].axes[0]
    assert cost.get_lines()[0].get_ydata()[-1] == 0.002 and "(N cm, log scale)" in cost.get_ylabel()


def test_many_edges_are_quantile_bands_and_the_named_edges(tmp_path, figures):
    rows = _rows(60)
    labels = [f"edge {i}" for i in range(60)]
    labels[7] = "L7"
    plots.plot_run(rows, tmp_path, edge_labels=labels, named=[7])
    ax = figures["L.png"].axes[0]
    drawn = {line.get_label(): line for line in ax.get_lines()}
    assert set(drawn) == {"median", "L7"} and len(ax.collections) == 2  # min-max and 10-90 % bands
    L0 = np.asarray(rows[0]["L_before"])
    want = [0.0] + [float(np.median(np.asarray(r["L"]) - L0)) for r in rows]
    np.testing.assert_allclose(drawn["median"].get_ydata(), want, rtol=0, atol=1e-15)
    assert drawn["L7"].get_ydata()[-1] == pytest.approx(rows[-1]["L"][7] - L0[7], abs=1e-15)
    assert "(simulation units)" in ax.get_ylabel() and "60 edges" in ax.get_title()
    plots.plot_run(rows, tmp_path / "unnamed")  # no names: the most changed edges, labelled
    lines = [line.get_label() for line in figures["L.png"].axes[0].get_lines()]
    assert len(lines) == 1 + plots.NAMED_LINES and all(label.startswith("L") for label in lines[1:])


def test_a_ctrl_c_while_drawing_keeps_the_whole_charts(tmp_path, monkeypatch):
    save, calls = plots._save, []

    def second_interrupted(fig, path, plt):
        calls.append(path.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return save(fig, path, plt)
    monkeypatch.setattr(plots, "_save", second_interrupted)
    with pytest.raises(plots.ChartsInterrupted) as caught:
        plots.plot_run(_rows(3), tmp_path)
    assert [p.name for p in caught.value.written] == ["error.png"] and caught.value.total == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["error.png"]  # no half-written file


def test_clnet_train_says_it_in_one_line_and_exits_130(tmp_path, monkeypatch, capsys):
    from supervisor.cli import main
    save, calls = plots._save, []

    def third_interrupted(fig, path, plt):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return save(fig, path, plt)
    monkeypatch.setattr(plots, "_save", third_interrupted)
    code = main(["train", "motion-divider", "--steps", "2", "--out", str(tmp_path / "r")])
    out, err = capsys.readouterr()
    assert code == 130 and err.strip().splitlines() == [
        "clnet: interrupted while drawing the charts; kept error.png, L.png"]
    assert "charts interrupted (Ctrl-C): 2 of 3 drawn" in out and "Traceback" not in out + err
    assert (tmp_path / "r" / "L.png").is_file() and not (tmp_path / "r" / "cost.png").exists()
    assert (tmp_path / "r" / "summary.json").is_file()


def test_a_saved_chart_is_a_png(tmp_path):
    for path in plots.plot_run(_rows(3), tmp_path):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
