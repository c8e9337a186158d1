"""The temporal rule's sawtooth: kept in the record (supervisor/runtime/sample_trace.py) and drawn
by `clnet watch` (supervisor/watch/sawtooth.py, page.html), live from the bus and replayed.

- the record's memory (u, from the rule's memory fed the samples the edges got) equals the
  in-process agents' own memories to the bit, tick by tick; the record is bounded (edges
  spread, periods strided to MAX_ROWS ticks);
- the watch's sawtooth from bus messages equals the record's rows, also for a watch that
  joined late (its memory from a record row, then the samples it heard);
- in Debian's chromium (Playwright): during a bus run the page draws the bus's points, after
  it the record's, and every drawn s, m and L equals the record's row of its tick.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edge_agent import protocol as p
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from supervisor.runtime.sample_trace import MAX_ROWS, SampleTrace, period_stride, read_samples, watched
from supervisor.runtime.temporal import InprocEdges, TemporalConfig, TemporalTeacher
from supervisor.watch.model import WatchModel
from test_watch import _printed_watch, browser, watch_process  # noqa: F401 (fixtures)  tests/ is on sys.path


def test_the_records_memory_is_the_agents_own_to_the_bit(tmp_path):
    scene = load_scene("symmetry-sim", seed=1)
    cfg = TemporalConfig.from_scene(scene, quantum=0.0, max_periods=4)
    physics = Physics(scene)
    inner = InprocEdges(physics)
    trace = SampleTrace(inner, physics.tunable, tmp_path, cfg.max_periods)
    seen = []
    original = trace.samples

    def samples(tick, state):
        L = original(tick, state)
        seen.append((tick, [m.u for m in trace._memories], [a.memory.u for a in inner.agents],
                     [m.tick for m in trace._memories], [a.memory.tick for a in inner.agents]))
        return L
    trace.samples = samples
    TemporalTeacher(physics, scene.tasks(cfg.task_set), cfg, trace).run()
    trace.close()
    assert len(seen) == 4 * cfg.ticks
    assert all(mine == theirs and t1 == t2 for _, mine, theirs, t1, t2 in seen)
    assert any(u != 0.0 for _, mine, _, _, _ in seen for u in mine)
    header, rows = read_samples(tmp_path)
    assert header["edges"] == ["0", "1", "2", "3", "4"] and header["of"] == 5 and header["stride"] == 1
    assert [r["tick"] for r in rows] == list(range(4 * cfg.ticks))
    assert [r["u"] for r in rows] == [mine for _, mine, _, _, _ in seen]
    assert rows[-1]["L"] == [float(physics.net.L[e]) for e in physics.tunable]   # the L the agents reached


def test_the_record_is_bounded():
    ids = [str(i) for i in range(1000)]
    kept = [int(e) for e in watched(ids)]
    assert len(kept) == 8 and kept[0] == 0 and kept[-1] == 999   # spread evenly, both ends
    assert {b - a for a, b in zip(kept, kept[1:])} <= {142, 143}
    assert watched(ids[:5]) == ids[:5]
    assert period_stride(400, 8) == 1 and period_stride(2000, 8) == 4 and period_stride(10, 10000) == 25
    assert 2000 // period_stride(2000, 8) * 8 <= MAX_ROWS


def _record(tmp_path, periods=4) -> Path:
    out = tmp_path / "run"
    from supervisor.cli import main
    assert main(["train", "symmetry-sim", "--rule", "temporal", "--seed", "1", "--steps", str(periods),
                 "--quiet", "--out", str(out)]) in (0, 3)
    return out


def _feed(model: WatchModel, header: dict, rows: list, configure: bool = True) -> None:
    if configure:
        model.on_configure(p.Configure(run="r", step=0, edge="0", alpha=0.4, L=1.0, L_min=0.1, L_max=5.0, quantum=0.0,
                                       rule="temporal", **header["params"]))
    for r in rows:
        for i, e in enumerate(header["edges"]):
            model.on_sample(p.Sample(run="r", step=0, task="t", edge=e, tick=r["tick"], s=r["s"][i]))
            model.on_reply(p.Sampled(run="r", step=0, task="t", edge=e, tick=r["tick"], L=r["L"][i], dL=0.0))


def _equal_to_rows(view: dict, header: dict, rows: list) -> int:
    by_tick = {r["tick"]: r for r in rows}
    n = 0
    for point in view["points"]:
        row = by_tick[point["tick"]]
        for i, e in enumerate(header["edges"]):
            assert point["s"][e] == row["s"][i] and point["L"][e] == row["L"][i]
            assert point["m"][e] == row["s"][i] - row["u"][i]
            n += 1
    return n


def test_the_watch_from_the_bus_equals_the_record_also_when_it_joined_late(tmp_path):
    out = _record(tmp_path)
    header, rows = read_samples(out)
    model = WatchModel("r", None, sources=["bus"])
    model.sawtooth.on_tunable(header["edges"])
    _feed(model, header, rows)
    view = model.view()["sawtooth"]
    assert view["source"] == "bus" and [pt["tick"] for pt in view["points"]] == [r["tick"] for r in rows[-16:]]
    assert _equal_to_rows(view, header, rows) == 16 * 5
    # joined in period 2 without the configure: no m until the record's row (read later) seeds it
    late = WatchModel("r", None, sources=["bus", "record"])
    late.on_samples_line(header)
    _feed(late, header, rows[20:], configure=False)
    assert all(pt["m"][e] is None for pt in late.view()["sawtooth"]["points"] for e in header["edges"])
    late.on_samples_line(rows[19])   # the record's row of the tick before the first one heard
    view = late.view()["sawtooth"]
    assert view["source"] == "bus" and _equal_to_rows(view, header, rows) == 12 * 5
    # a finished run draws the record's points
    late.on_halt(p.Halt(run="r", step=0, reason="done"))
    assert late.view()["sawtooth"]["source"] == "record"


def test_a_contrastive_run_has_no_sawtooth(tmp_path):
    model = WatchModel("r", None, sources=["bus"])
    model.sawtooth.on_tunable(["0", "1"])
    model.on_configure(p.Configure(run="r", step=0, edge="0", alpha=0.4, L=1.0, L_min=0.1, L_max=5.0, quantum=0.0))
    assert model.view()["sawtooth"] is None


# ---------------------------------------------------------------- in the browser
def _drawn(page) -> dict:
    return page.evaluate("""() => { const c = document.getElementById('saw-chart');
        return { source: c.dataset.source || null, edge: c.dataset.edge || null, ticks: c.dataset.ticks || '',
                 s: c.dataset.s || '', m: c.dataset.m || '', L: c.dataset.L || '',
                 hidden: document.getElementById('sawtooth').hidden,
                 polylines: c.querySelectorAll('polyline').length }; }""")


def _check_drawn(drawn: dict, header: dict, rows: list) -> int:
    """Every drawn point equals the record's row of its tick (the edge's column); how many."""
    by_tick = {r["tick"]: r for r in rows}
    i = header["edges"].index(drawn["edge"])
    ticks = [int(t) for t in drawn["ticks"].split(",")]
    values = {n: drawn[n].split(",") for n in ("s", "m", "L")}
    complete = 0
    for k, tick in enumerate(ticks):
        row, drawn_here = by_tick[tick], {n: values[n][k] for n in values}
        for name, want in (("s", row["s"][i]), ("L", row["L"][i]), ("m", row["s"][i] - row["u"][i])):
            # "null": not heard yet (live, the newest tick's sample or reply; m before the memory caught up)
            assert drawn_here[name] == "null" or float(drawn_here[name]) == want, (tick, name)
        complete += "null" not in drawn_here.values()
    return complete


@pytest.mark.slow
def test_the_page_draws_the_runs_samples_live_and_replayed(browser, watch_process, tmp_path):
    out, err_path = tmp_path / "run", tmp_path / "train.err"
    with open(err_path, "w") as err:
        train = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "train", "symmetry-sim", "--rule", "temporal",
                                  "--transport", "zenoh", "--seed", "1", "--steps", "40", "--ticks", "32",
                                  "--error-threshold", "1e-9",
                                  "--out", str(out), "--json"], stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        command = _printed_watch(train, err_path)
        watch = watch_process(command[2:])
        page = browser.new_page(viewport={"width": 1280, "height": 1400})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(watch.url)
        live = []
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and train.poll() is None:
            drawn = _drawn(page)
            if drawn["source"] == "bus" and drawn["ticks"]:
                live.append(drawn)
            time.sleep(0.1)
        stdout, _ = train.communicate(timeout=120)
    finally:
        if train.poll() is None:
            train.kill()
            train.wait()
    assert train.returncode == 0, err_path.read_text()
    summary = json.loads(stdout.strip().splitlines()[-1])
    header, rows = read_samples(out)
    assert len(rows) == summary["periods"] * header["params"]["ticks"]
    checked = sum(_check_drawn(d, header, rows) for d in live)
    print(f"{len(live)} live views, {len({d['ticks'] for d in live})} distinct, {checked} complete points checked")
    # live: the bus's points, several views as the run went, each equal to the record's rows
    assert len(live) >= 3, len(live)
    assert len({d["ticks"] for d in live}) >= 3
    assert checked > 0
    with_m = [d for d in live if "null" not in d["m"].split(",")[:-1]]
    assert with_m, "the watch's memory never caught up"
    # after the run, on the same page, then replayed by the same command: the record's last two periods
    page.wait_for_function("() => document.getElementById('saw-chart').dataset.source === 'record'", timeout=30000)
    ticks = header["params"]["ticks"]
    last = ",".join(str(r["tick"]) for r in rows[-2 * ticks:])
    page.wait_for_function(f"() => document.getElementById('saw-chart').dataset.ticks === '{last}'")
    assert _check_drawn(_drawn(page), header, rows) == 2 * ticks
    assert not errors, errors
    watch.stop()
    again = watch_process(command[2:])
    page = browser.new_page(viewport={"width": 1280, "height": 1400})
    page.goto(again.url)
    page.wait_for_function(f"() => document.getElementById('saw-chart').dataset.ticks === '{last}'", timeout=30000)
    drawn = _drawn(page)
    assert drawn["source"] == "record" and not drawn["hidden"] and drawn["polylines"] == 2
    assert _check_drawn(drawn, header, rows) == 2 * ticks and "null" not in drawn["m"]
    page.select_option("#saw-edge", "3")   # another edge: its own column
    page.wait_for_function("() => document.getElementById('saw-chart').dataset.edge === '3'")
    assert _check_drawn(_drawn(page), header, rows) == 2 * ticks
    assert "all 5 tunable edges" in page.inner_text("#saw-note")
    page.screenshot(path=str(tmp_path / "sawtooth.png"), full_page=True)


def test_the_observer_takes_samples_from_edge_keys_and_group_batches_and_drops_forgeries():
    from edge_agent.protocol.packed import pack_batch
    from supervisor.watch.bus import BusObserver
    from test_watch import _Recorder, _Sample
    run = "w1"
    model = WatchModel(run, None, sources=["bus"])
    model.sawtooth.on_tunable(["0", "1", "2"])
    obs = BusObserver(_Recorder(), run, model)
    params = dict(tau_s=1000.0, tau_f=0.01, tau_K=1.0, theta=1e-3, rate=0.4, ticks=8)
    configure = p.Configure(run=run, step=0, edge="0", alpha=0.4, L=1.0, L_min=0.1, L_max=5.0, quantum=0.0,
                            rule="temporal", **params)
    obs._on_delivery(_Sample(f"clnet/{run}/edge/0/configure", configure.to_wire()))
    sample = lambda e, s: p.Sample(run=run, step=0, task="t", edge=e, tick=0, s=s)  # noqa: E731
    obs._on_delivery(_Sample(f"clnet/{run}/edge/0/sample", sample("0", 1.5).to_wire()))
    obs._on_delivery(_Sample(f"clnet/{run}/edge/0/sample", sample("1", 9.0).to_wire()))   # edge 1's, on edge 0's key
    obs._roster.on_member(_Sample(f"clnet/{run}/members/g/1"))   # group g serves edges 1 and 2
    obs._roster.on_member(_Sample(f"clnet/{run}/members/g/2"))
    batch = pack_batch(run, 0, [sample("1", 2.5), sample("2", 3.5)])
    obs._on_delivery(_Sample(f"clnet/{run}/group/g/batch", batch.to_wire()))
    obs._on_delivery(_Sample(f"clnet/{run}/group/h/batch", pack_batch(run, 0, [sample("2", 7.0)]).to_wire()))  # not h's
    view = model.view()
    (point,) = view["sawtooth"]["points"]
    assert point["tick"] == 0 and point["s"] == {"0": 1.5, "1": 2.5, "2": 3.5}
    assert point["m"] == point["s"]   # the memory starts at the first sample: u = 0
    assert view["dropped"]["count"] == 2
