"""`clnet watch`: the pure model (events in, view out), the record tail, the observer's
declarations (subscribers only), the HTTP server, and the page in a real headless browser
(Debian's chromium driven by Playwright) during a bus training and on a finished record."""
from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import pytest

from edge_agent import protocol as p
from edge_agent.errors import ProtocolError
from supervisor.watch.model import WatchModel, decode_replies, scene_view

RUN = "w1"
HOSTILE = '<img src=x onerror="window.__pwned=1">&amp;</svg><script>window.__pwned=2</script>'


def _scene():
    from physics_server.scenes import load_scene
    return scene_view(load_scene("symmetry-sim", seed=1))


def _status(view: dict) -> dict:
    return {a["edge"]: a["status"] for a in view["agents"]}


def _actuated(edge: str, step: int, L: float, task: str = "y_source=eq", dL: float = 0.01) -> p.Actuated:
    return p.Actuated(run=RUN, step=step, task=task, edge=edge, L=L, dL_requested=dL, dL_done=dL, saturated=False)


# ---------------------------------------------------------------- the pure model
def test_statuses_from_tokens_and_replies():
    model = WatchModel(RUN, _scene(), sources=["bus"])
    assert set(_status(model.view()).values()) == {"missing"}  # expected edges, no token yet
    for edge in "01234":
        model.on_agent_token(edge, True)
    assert set(_status(model.view()).values()) == {"up"}
    for edge in "01234":
        model.on_reply(p.Configured(run=RUN, step=0, edge=edge, L=0.75))
    assert set(_status(model.view()).values()) == {"replied"}
    model.on_reply(p.FreeAck(run=RUN, step=1, task="y_source=eq", edge="0", s=1.2))
    view = model.view()
    assert _status(view) == {"0": "replied", "1": "up", "2": "up", "3": "up", "4": "up"}
    assert view["bus_step"] == 1 and view["bus_task"] == "y_source=eq"
    model.on_reply(p.Refused(run=RUN, step=1, edge="1", about="free", reason=p.Reason.STALE_STEP, text="late"))
    model.on_agent_token("2", False)  # the agent of edge 2 disappears
    view = model.view()
    assert _status(view)["1"] == "refused" and _status(view)["2"] == "missing"
    assert view["agents"][1]["refusal"] == {"about": "free", "reason": p.Reason.STALE_STEP, "text": "late", "step": 1}
    assert view["counts"] == {"up": 2, "replied": 1, "refused": 1, "missing": 1, "done": 0, "unknown": 0}
    # a later good reply clears the refusal (it stays counted); a token that comes back is up
    model.on_reply(_actuated("1", 1, 0.76))
    model.on_agent_token("2", True)
    view = model.view()
    assert _status(view)["1"] == "replied" and view["agents"][1]["refusals"] == 1
    assert _status(view)["2"] == "up"
    # edge 1 has answered the clamped phase of step 1: edge 0, which answered only its free
    # phase, is up again (the barrier waits for it)
    assert _status(view)["0"] == "up" and view["bus_phase"] == "clamped"


def test_L_change_since_the_configure_round_and_bus_steps():
    model = WatchModel(RUN, _scene(), sources=["bus"])
    model.on_reply(p.Configured(run=RUN, step=0, edge="3", L=0.90))
    model.on_reply(_actuated("3", 1, 0.92, dL=0.02))
    model.on_reply(_actuated("4", 1, 0.70, dL=-0.04))
    a3 = next(a for a in model.view()["agents"] if a["edge"] == "3")
    assert a3["start_from"] == "configure" and a3["dL_total"] == pytest.approx(0.02)
    a4 = next(a for a in model.view()["agents"] if a["edge"] == "4")
    # no configured seen (the watch started late): measured from the scene's seeded initial L
    assert a4["start_from"] == "scene" and a4["L_start"] == pytest.approx(_scene()["L_initial"]["4"])
    model.on_reply(_actuated("4", 1, 0.70, dL=-0.04))  # a re-sent request's answer counts once
    rows = model.view()["bus_steps"]
    assert rows == [{"step": 1, "task": "y_source=eq", "edges": 2, "mean_abs_dL": pytest.approx(0.03), "saturated": 0}]


def test_record_rows_give_error_and_cost_and_L_once_the_edges_are_known():
    model = WatchModel(None, None, sources=["record"])
    model.on_record_step({"step": 1, "task": "a", "error": 0.5, "contrast": 0.1, "errors": {"a": 0.5},
                          "L": [1.1, 2.2], "dL_done": [0.1, 0.2]})
    model.on_record_step({"step": 2, "task": "b", "error": float("nan"), "contrast": 0.05, "L": [1.2, 2.1],
                          "dL_done": [0.1, -0.1], "halted": "step-limit"})
    view = model.view()
    assert [(r["step"], r["task"], r["error"], r["cost"]) for r in view["steps"]] == [(1, "a", 0.5, 0.1),
                                                                                    (2, "b", None, 0.05)]
    assert view["tasks"] == ["a", "b"] and view["agents"] == [] and not view["finished"]
    # the summary names the tunable edges: the rows read before it now give each edge's L
    model.on_record_summary({"scene": "x", "halted": "step-limit", "halt_message": "done", "tunable": [3, 7]})
    view = model.view()
    assert [(a["edge"], a["status"], a["L"], a["start_from"]) for a in view["agents"]] == [
        ("3", "done", 1.2, "record"), ("7", "done", 2.1, "record")]  # the run has finished
    assert view["agents"][0]["dL_total"] == pytest.approx(0.2) and view["finished"]
    assert model.view(steps_from=1)["steps"][0]["step"] == 2  # the page asks only for what is new
    model.on_record_reset()
    assert model.view()["steps"] == [] and model.view()["record_epoch"] == 1


def test_record_lines_are_coerced():
    model = WatchModel(None, None, sources=["record"])
    model.on_record_step({"step": "x", "task": "t" * 1000, "error": "1", "contrast": True, "errors": [1]})
    model.on_record_step(["not", "a", "map"])
    row = model.view()["steps"][0]
    assert row["step"] is None and len(row["task"]) == p.MAX_NAME_CHARS
    assert row["error"] is None and row["cost"] is None and row["errors"] == {}
    assert model.view()["dropped"]["count"] == 1


def test_a_finished_run_shows_its_agents_done_not_missing():
    model = WatchModel(RUN, _scene(), sources=["bus"])
    for edge in "01234":
        model.on_agent_token(edge, True)
        model.on_reply(_actuated(edge, 3, 0.8))
    assert set(_status(model.view()).values()) == {"replied"}
    model.on_agent_token("1", False)  # gone before the halt: missing
    assert _status(model.view())["1"] == "missing"
    model.on_halt(p.Halt(run=RUN, step=3, reason="step-limit"))
    for edge in "01234":
        model.on_agent_token(edge, False)  # every agent exits on the halt
    view = model.view()
    assert set(_status(view).values()) == {"done"} and view["finished"] and view["counts"]["missing"] == 0


def test_a_run_nobody_serves_is_said_until_something_is_heard():
    model = WatchModel(RUN, None, sources=["bus"])
    assert not model.heard and model.view()["unserved"] is None
    model.on_bus_quiet(3.0)
    assert model.view()["unserved"] == 3.0
    model.on_supervisor_token(True)
    assert model.heard and model.view()["unserved"] is None


def test_the_record_gives_mean_abs_dL_from_its_first_step():
    model = WatchModel(None, None, sources=["record"])
    model.on_record_step({"step": 1, "task": "a", "dL_done": [0.1, -0.3]})
    model.on_record_step({"step": 2, "task": "a", "dL_done": [None, -0.2]})
    model.on_record_step({"step": 3, "task": "a"})
    assert [r["mean_abs_dL"] for r in model.view()["steps"]] == [pytest.approx(0.2), pytest.approx(0.2), None]


def test_errors_lose_the_rust_source_location():
    from supervisor.cli.cmd_watch import clean_error
    raw = ("Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout! at "
           "/build/zenoh/src/net/runtime/orchestrator.rs:388.")  # the wheel builder's path
    assert clean_error(Exception(raw)) == "Unable to connect to any of [tcp/127.0.0.1:1]. Timeout!"


def test_the_bus_access_kept_with_a_record_is_private_and_read_back(tmp_path):
    from supervisor.security.policy import make_policy
    from supervisor.watch import access
    policy = make_policy("r7", ["0", "1"])
    config = access.keep(tmp_path, policy, "tcp/127.0.0.1:7447", "symmetry-sim", 3, None)
    assert (tmp_path / "watch").stat().st_mode & 0o777 == 0o700
    assert {f.name: f.stat().st_mode & 0o777 for f in (tmp_path / "watch").iterdir()} == {
        "observer.json5": 0o600, "bus.json": 0o600}
    conf = json.loads(config.read_text())
    assert conf["transport"]["auth"]["usrpwd"] == {"user": "observer", "password": policy.role("observer").password}
    assert conf["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    bus = access.read(tmp_path)
    assert (bus.run, bus.config, bus.scene, bus.seed, bus.size) == ("r7", config, "symmetry-sim", 3, None)
    assert access.read(tmp_path / "nothing") is None and not access.finished(tmp_path)
    (tmp_path / "steps.jsonl").write_text("{}\n")
    time.sleep(0.01)
    (tmp_path / "summary.json").write_text("{}")
    assert access.finished(tmp_path)


def test_the_decoder_rejects_a_hostile_edge_id_and_lets_a_task_name_through_as_text():
    bad = msgpack.packb({"v": p.SCHEMA_VERSION, "kind": "actuated", "run": RUN, "step": 1, "task": "t",
                         "edge": "<img src=x>", "L": 1.0, "dL_requested": 0.0, "dL_done": 0.0, "saturated": False})
    with pytest.raises(ProtocolError):
        decode_replies(bad, RUN)
    with pytest.raises(ProtocolError):
        decode_replies(_actuated("1", 1, 0.8).to_wire(), "another-run")
    with pytest.raises(ProtocolError):
        decode_replies(b"\xc1 not msgpack", RUN)
    # a task name is any 1-128 characters: it passes the decoder, the model keeps it as it
    # is (data, not markup), and the page renders it as text (test_page_escapes_...)
    msgs = decode_replies(_actuated("1", 1, 0.8, task=HOSTILE).to_wire(), RUN)
    model = WatchModel(RUN, None, sources=["bus"])
    for m in msgs:
        model.on_reply(m)
    assert model.view()["bus_task"] == HOSTILE


def test_a_group_batch_of_replies_is_unpacked():
    batch = p.Batch(run=RUN, step=2, items=(_actuated("0", 2, 0.8), _actuated("1", 2, 0.9)))
    msgs = decode_replies(batch.to_wire(), RUN)
    assert [m.edge for m in msgs] == ["0", "1"]


def test_page_builds_no_markup_from_strings():
    page = (Path(__file__).parents[1] / "supervisor" / "watch" / "page.html").read_text()
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function",
                 "http://", "https://"):
        if sink == "http://":  # the SVG namespace is a name, not a resource
            assert page.count("http://") == page.count("http://www.w3.org/2000/svg"), sink
            continue
        assert sink not in page, sink


def test_the_model_server_and_tail_import_no_zenoh():
    code = ("import sys, supervisor.watch.model, supervisor.watch.http, supervisor.watch.tail; "
            "print('zenoh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------- the record tail
def test_record_reader_follows_partial_lines_restarts_and_ignores_a_stale_summary(tmp_path):
    from supervisor.watch.tail import RecordReader
    steps, summary = tmp_path / "steps.jsonl", tmp_path / "summary.json"
    summary.write_text(json.dumps({"halted": "converged", "scene": "old"}))
    time.sleep(0.01)
    steps.write_text(json.dumps({"step": 1, "task": "a", "error": 1.0, "contrast": 2.0}) + "\n" + '{"step": 2')
    model = WatchModel(None, None, sources=["record"])
    reader = RecordReader(tmp_path, model)
    reader.poll()
    view = model.view()
    assert [r["step"] for r in view["steps"]] == [1] and view["summary"] is None  # the old run's summary
    with open(steps, "a") as fh:
        fh.write(', "task": "a", "error": 0.5, "contrast": 1.0}\nnot json\n')
    reader.poll()
    assert [r["step"] for r in model.view()["steps"]] == [1, 2] and model.view()["dropped"]["count"] == 1
    summary.write_text(json.dumps({"halted": "step-limit", "scene": "new"}))
    reader.poll()
    assert model.view()["summary"]["halted"] == "step-limit"
    steps.write_text(json.dumps({"step": 1, "task": "b", "error": 3.0, "contrast": 1.0}) + "\n")  # a new run
    reader.poll()
    view = model.view()
    assert view["record_epoch"] == 1 and [r["task"] for r in view["steps"]] == ["b"]


# ---------------------------------------------------------------- the observer only subscribes
class _Recorder:
    """A stand-in session: subscribers are recorded, anything else fails the test."""

    def __init__(self):
        self.subscribed: list[tuple[str, str]] = []

    def declare_subscriber(self, key, handler, **kw):
        self.subscribed.append(("sub", str(key)))
        return _Undeclare()

    def liveliness(self):
        outer = self

        class Live:
            def declare_subscriber(self, key, handler, **kw):
                outer.subscribed.append(("live", str(key)))
                return _Undeclare()

            def __getattr__(self, name):
                raise AssertionError(f"the observer called liveliness().{name}")
        return Live()

    def __getattr__(self, name):
        raise AssertionError(f"the observer called session.{name}")


class _Undeclare:
    def undeclare(self):
        pass


def test_the_bus_observer_declares_subscribers_only():
    from supervisor.watch.bus import BusObserver
    session = _Recorder()
    BusObserver(session, RUN, WatchModel(RUN)).close()
    assert sorted(session.subscribed) == sorted([
        ("live", f"clnet/{RUN}/agents/*"), ("live", f"clnet/{RUN}/members/*/*"), ("live", f"clnet/{RUN}/groups/*"),
        ("live", f"clnet/{RUN}/alive/physics"), ("live", f"clnet/{RUN}/alive/supervisor"),
        ("sub", f"clnet/{RUN}/edge/*/reply"), ("sub", f"clnet/{RUN}/group/*/reply"), ("sub", f"clnet/{RUN}/control"),
        # the temporal rule's sawtooth: the samples and the configures (and groups' batches of them)
        ("sub", f"clnet/{RUN}/edge/*/sample"), ("sub", f"clnet/{RUN}/edge/*/configure"),
        ("sub", f"clnet/{RUN}/group/*/batch")])


class _Sample:
    def __init__(self, key: str, payload: bytes = b"", put: bool = True):
        import zenoh
        self.key_expr, self.kind = key, zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE
        self.payload = type("Payload", (), {"to_bytes": lambda _self: payload})()


def test_the_bus_observer_drops_hostile_ids_and_misaddressed_replies():
    from supervisor.watch.bus import BusObserver
    model = WatchModel(RUN, None, sources=["bus"])
    obs = BusObserver(_Recorder(), RUN, model)
    obs._on_agent(_Sample(f"clnet/{RUN}/agents/<img src=x>"))
    obs._on_agent(_Sample(f"clnet/{RUN}/agents/2"))
    obs._on_reply(_Sample(f"clnet/{RUN}/edge/1/reply", _actuated("2", 1, 0.8).to_wire()))  # edge 2's, on edge 1's key
    obs._on_reply(_Sample(f"clnet/{RUN}/edge/2/reply", _actuated("2", 1, 0.8).to_wire()))
    obs._on_control(_Sample(f"clnet/{RUN}/control", p.Halt(run=RUN, step=1, reason=HOSTILE).to_wire()))
    view = model.view()
    assert [(a["edge"], a["status"], a["replies"]) for a in view["agents"]] == [("2", "done", 1)]  # after the halt
    assert view["dropped"]["count"] == 2 and view["halt"]["reason"] == HOSTILE and view["finished"]
    obs._on_agent(_Sample(f"clnet/{RUN}/agents/2", put=False))
    assert _status(model.view()) == {"2": "done"}  # its agent exited after the halt: no fault


# ---------------------------------------------------------------- the HTTP server
def test_server_serves_the_page_with_a_nonce_and_refuses_a_foreign_host():
    from supervisor.watch.http import WatchServer
    model = WatchModel(RUN, _scene(), sources=["bus"])
    server = WatchServer(model).start()
    try:
        assert server.url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(server.url, timeout=10) as r:
            csp = r.headers["Content-Security-Policy"]
            body = r.read().decode()
        nonce = csp.split("'nonce-")[1].split("'")[0]
        assert f'<script nonce="{nonce}">' in body and "__NONCE__" not in body and "default-src 'none'" in csp
        with urllib.request.urlopen(server.url + "view.json?steps_from=x", timeout=10) as r:
            view = json.loads(r.read())
        assert view["run"] == RUN and len(view["agents"]) == 5
        req = urllib.request.Request(server.url, headers={"Host": "attacker.example:80"})
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=10)
        assert err.value.code == 403
    finally:
        server.close()


def test_cli_needs_a_run_or_a_record(capsys):
    from supervisor.cli import main
    assert main(["watch"]) == 2
    assert main(["watch", "r1"]) == 2  # a run on the bus needs --connect or --config
    assert main(["watch", "bad/run", "--connect", "tcp/127.0.0.1:1"]) == 2
    assert main(["watch", "--record", "no/such/dir"]) == 2
    assert main(["train", "symmetry-sim", "--watch", "--no-record"]) == 2  # in process: no bus to watch
    capsys.readouterr()
    assert main(["watch", "r1", "--connect", "tcp/127.0.0.1:1"]) == 1  # no router there: said, without Rust paths
    err = capsys.readouterr().err
    assert "cannot reach the router of run r1 at tcp/127.0.0.1:1" in err and ".rs:" not in err, err


# ---------------------------------------------------------------- the page in a real browser
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--no-first-run", "--disable-sync"]


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


class WatchProcess:
    """`clnet watch ...` as a subprocess; its URL from the first stdout line; stopped by pid."""

    def __init__(self, argv: list[str]):
        code = "import sys; from supervisor.cli import main; sys.exit(main())"
        self.stderr = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe nobody drains
        self.proc = subprocess.Popen([sys.executable, "-c", code, "watch", *argv], stdout=subprocess.PIPE,
                                     stderr=self.stderr, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 60)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("clnet watch: http://127.0.0.1:"):
            self.proc.kill()
            self.proc.wait()
            self.stderr.seek(0)
            said = self.stderr.read()
            self.stop()
            raise AssertionError(f"clnet watch did not start: {line!r} {said}")
        self.url = line.split()[-1]

    def stop(self) -> int:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, 15)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, 9)
                self.proc.wait(timeout=15)
        self.proc.stdout.close()
        self.stderr.close()
        return self.proc.returncode


@pytest.fixture
def watch_process():
    started: list[WatchProcess] = []

    def start(argv):
        w = WatchProcess(argv)
        started.append(w)
        return w
    try:
        yield start
    finally:
        for w in started:
            w.stop()


class SlowAgent:
    """The test's own agent of one edge: the reference EdgeAgent behind subscribers on its
    keys, each step's `actuated` held back until the test lets that step go (``release``),
    so that the test sees the page at every step, however slow the machine."""

    def __init__(self, session, run: str, edge: str, hold_s: float = 60.0):
        from edge_agent.core.agent import EdgeAgent
        import zenoh
        self.agent, self.lock = EdgeAgent(run, edge), threading.Lock()
        self.released, self.gate, self.hold_s = 0, threading.Condition(), hold_s
        self.pub = session.declare_publisher(p.reply_key(run, edge))
        cb = lambda fn: zenoh.handlers.Callback(fn, indirect=False)  # noqa: E731
        self.keep = [session.declare_subscriber(key, cb(self._on_put))
                     for key in (p.configure_key(run, edge), p.free_key(run, edge), p.clamped_key(run, edge))]
        self.keep.append(session.declare_queryable(p.state_key(run, edge), cb(self._on_state)))
        self.keep.append(session.liveliness().declare_token(p.agent_token(run, edge)))

    def release(self, step: int) -> None:
        """Let the replies of steps up to ``step`` go."""
        with self.gate:
            self.released = max(self.released, step)
            self.gate.notify_all()

    def _on_put(self, sample) -> None:
        message = p.decode(sample.payload.to_bytes(), run=self.agent.run)
        with self.lock:
            reply = self.agent.handle(message)
        if isinstance(reply, p.Actuated):  # (a re-sent clamped length waits as its first did)
            with self.gate:  # bounded: a test that stopped releasing fails on its own asserts
                self.gate.wait_for(lambda: self.released >= reply.step, timeout=self.hold_s)
        self.pub.put(reply.to_wire())

    def _on_state(self, query) -> None:
        with self.lock:
            query.reply(p.state_key(self.agent.run, self.agent.edge), self.agent.state().to_wire())
        query.drop()

    def close(self) -> None:
        for item in reversed(self.keep):
            item.undeclare()


# Page scripts are function expressions ("() => ..."): a bare expression would be polled
# through eval, which the page's Content-Security-Policy forbids (as it should)
def _statuses(page) -> dict:
    return page.evaluate("() => Object.fromEntries([...document.querySelectorAll('#agents .agent')]"
                         ".map(e => [e.dataset.edge, e.dataset.status]))")


def _points(page, chart: str = "cost-chart") -> int:
    return int(page.get_attribute(f"#{chart}", "data-points"))


@pytest.mark.slow
def test_page_follows_a_bus_training_live(clnet_run, browser, watch_process, tmp_path):
    import zenoh
    steps = 15
    # edge 0 is the test's own (slow) agent: the run waits for it, so the page is up first
    run = clnet_run("symmetry-sim", own_edges=["0"], seed=1, steps=steps)
    watch = watch_process([run.run, "--connect", run.endpoint, "--record", str(run.out_dir),
                           "--scene", "symmetry-sim", "--seed", "1"])
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(watch.url)
    page.wait_for_function("() => document.querySelectorAll('#agents .agent').length === 5")
    assert page.locator("#network line.tunable").count() == 5
    # the built-in agents come up; edge 0 has no agent yet: missing
    page.wait_for_function("""() => { const s = {}; document.querySelectorAll('#agents .agent')
        .forEach(e => s[e.dataset.edge] = e.dataset.status);
        return s['0'] === 'missing' && ['1', '2', '3', '4'].every(k => s[k] !== 'missing'); }""", timeout=60000)
    assert page.get_attribute("#run-status", "data-finished") == "false"
    with zenoh.open(run.zenoh_config()) as session:
        agent = SlowAgent(session, run.run, "0")
        try:
            counts, seen, shot = [], [], False
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                finished = page.get_attribute("#run-status", "data-finished") == "true"
                counts.append(_points(page))
                seen.append(_statuses(page))
                if not shot and counts[-1] >= steps // 2:
                    page.screenshot(path=str(tmp_path / "watch-live.png"), full_page=True)
                    shot = True
                if finished:
                    break
                agent.release(counts[-1] + 1)  # the page shows every step before the next can end
                time.sleep(0.05)
            agent.release(steps)  # (a page that stopped following must not hold the run too)
            result = run.wait()
        finally:
            agent.close()
    assert result.returncode == 0, run.stack.log("supervisor")
    assert result.summary["steps"] == steps
    page.wait_for_function(f"() => document.getElementById('cost-chart').getAttribute('data-points') === '{steps}'",
                           timeout=30000)
    assert "step-limit" in page.inner_text("#run-status")
    # the cost curve grew while the run went: several counts strictly between none and all
    during = sorted({c for c in counts if 0 < c < steps})
    assert len(during) >= 3, counts
    assert counts == sorted(counts), counts  # never shrinks
    # every agent was up and answering at some point, the slow one included
    assert any(all(s.get(e) in ("up", "replied") for e in "01234") for s in seen), seen[-5:]
    # the slow agent's own replies were seen on the bus, up to the last step's (its card, once done)
    assert set(_statuses(page).values()) == {"done"}
    assert f"last actuated at step {steps}" in page.inner_text('#agents .agent[data-edge="0"]')
    assert _points(page, "error-chart") == steps and _points(page, "dl-chart") == steps
    assert page.locator("#cost-chart circle.pt").count() == steps
    # the edges' colours follow the L change: every tunable edge moved, so none is unchanged
    assert all(float(page.get_attribute(f'#network line[data-edge="{e}"]', "data-dl") or 0) != 0 for e in "01234")
    assert not errors, errors
    assert watch.stop() == 0


@pytest.mark.slow
def test_page_shows_a_finished_run_from_its_record(browser, watch_process, tmp_path):
    from supervisor.cli import main
    out = tmp_path / "out"
    assert main(["train", "symmetry-sim", "--seed", "2", "--steps", "8", "--out", str(out)]) == 0
    watch = watch_process([str(out)])  # a record directory as RUN; no --scene: from summary.json
    page = browser.new_page()
    page.goto(watch.url)
    page.wait_for_function("() => document.getElementById('run-status').dataset.finished === 'true'", timeout=30000)
    page.wait_for_function("() => document.getElementById('cost-chart').getAttribute('data-points') === '8'")
    page.wait_for_function("() => document.querySelectorAll('#network line.tunable').length === 5")
    assert "step-limit" in page.inner_text("#run-status")
    assert page.inner_text("#scene-name") == "symmetry-sim"
    assert set(_statuses(page).values()) == {"done"}  # finished: no agent is missing
    assert _points(page, "error-chart") == 8


@pytest.mark.slow
def test_page_escapes_what_it_shows(browser, watch_process, tmp_path):
    out = tmp_path / "hostile"
    out.mkdir()
    rows = [{"step": i, "task": HOSTILE, "error": 1.0 / i, "contrast": 0.5 / i, "errors": {HOSTILE: 1.0 / i}}
            for i in (1, 2, 3)]
    (out / "steps.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    time.sleep(0.01)
    (out / "summary.json").write_text(json.dumps({"scene": HOSTILE, "halted": "step-limit", "halt_message": HOSTILE}))
    watch = watch_process(["--record", str(out)])
    page = browser.new_page()
    page.goto(watch.url)
    page.wait_for_function("() => document.getElementById('cost-chart').getAttribute('data-points') === '3'")
    assert HOSTILE in page.inner_text("#cost-legend")  # shown, as text
    assert HOSTILE in page.inner_text("#run-status")
    assert page.evaluate("() => window.__pwned") is None
    assert page.locator("img").count() == 0 and page.locator("body script").count() == 1


# ---------------------------------------------------------------- a bus run, by the command it prints
RUN_OPTS = ["--steps", "600", "--alpha", "0.004", "--no-quantize", "--error-threshold", "1e-12", "--seed", "1"]


def _printed_watch(train: subprocess.Popen, stderr_path: Path, timeout: float = 90) -> list[str]:
    """The watch command `clnet train --transport zenoh` printed (its stderr, a file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in stderr_path.read_text(errors="replace").splitlines():
            if line.startswith("clnet: watch it: "):
                return line[len("clnet: watch it: "):].split()
        if train.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no watch command printed: {stderr_path.read_text(errors='replace')}")


def _recipe() -> str:
    """The subscriber recipe's code block in docs/WATCH.md, as written."""
    text = (Path(__file__).parents[1] / "docs" / "WATCH.md").read_text()
    return text.split("```python\n", 1)[1].split("```", 1)[0]


@pytest.mark.slow
def test_a_bus_run_is_watched_by_the_command_it_prints_during_and_after(browser, watch_process, tmp_path):
    import re
    out = tmp_path / "run"
    err_path = tmp_path / "train.err"
    with open(err_path, "w") as err:
        train = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "train", "symmetry-sim", "--transport",
                                  "zenoh", "--out", str(out), "--json", *RUN_OPTS], stdout=subprocess.PIPE,
                                 stderr=err, text=True)
    try:
        command = _printed_watch(train, err_path)
        assert command[:2] == ["clnet", "watch"] and command[2:] == ["--record", str(out)], command
        # the docs' own subscriber, with the record's observer credentials, on clnet/** (wider than the run)
        heard: list[tuple[str, str]] = []
        over = threading.Event()
        code = re.sub(r'^record = .*$', f"record = {str(out)!r}", _recipe(), count=1, flags=re.M)
        code = code.replace('f"clnet/{run}/**"', '"clnet/**"')
        recipe = threading.Thread(target=exec, args=(code, {
            "print": lambda key, kind, step: heard.append((str(key), kind)),
            "input": lambda *_: over.wait(120)}), daemon=True)
        recipe.start()
        watch = watch_process(command[2:])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(watch.url)
        seen = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            seen.append((page.inner_text("#run-status"), page.inner_text("#sources"), _points(page), _statuses(page)))
            if page.get_attribute("#run-status", "data-finished") == "true":
                break
            time.sleep(0.05)
        stdout, _ = train.communicate(timeout=120)
    finally:
        if train.poll() is None:
            os.kill(train.pid, 15)
            train.wait(timeout=30)
        over.set()
    assert train.returncode == 0, err_path.read_text()
    summary = json.loads(stdout.strip().splitlines()[-1])
    print("observed", len(seen), "views;", len(heard), "messages heard by the recipe")
    steps = summary["steps"]
    # during the run: the bus and the record, agents answering, the cost curve growing
    during = [s for s in seen if s[0] == "running"]
    assert during and all(s[1] == "bus + record" for s in during), seen[:3]
    assert len({s[2] for s in during if 0 < s[2] < steps}) >= 2, [s[2] for s in seen]
    assert any(set(s[3].values()) <= {"up", "replied"} and len(s[3]) == 5 for s in during)
    # the end, on the same page: finished, every agent done (none missing, no dashed edge), every step drawn
    page.wait_for_function(f"() => document.getElementById('cost-chart').dataset.points === '{steps}'")
    assert "finished: " + summary["halted"] in page.inner_text("#run-status")
    assert set(_statuses(page).values()) == {"done"}
    assert page.locator('#network line.tunable[stroke-dasharray="6 5"]').count() == 0
    assert _points(page, "dl-chart") == steps  # from the record's first step
    assert page.text_content("#dl-chart .x-caption") == "step"
    assert page.text_content("#error-chart .y-caption").startswith("error")
    assert not errors, errors
    # the docs' subscriber heard the run's messages on clnet/**, and no agent published its state for it
    recipe.join(30)
    kinds = {kind for _, kind in heard}
    assert {"configure", "free", "clamped", "actuated", "halt"} <= kinds, kinds
    assert not [key for key, _ in heard if key.endswith("/state")]
    run = json.loads((out / "watch" / "bus.json").read_text())["run"]
    assert heard and all(key.startswith(f"clnet/{run}/") for key, _ in heard)
    from supervisor.pytest_plugin import inproc_summary
    ref = inproc_summary("symmetry-sim", steps=600, alpha=0.004, no_quantize=True, error_threshold=1e-12, seed=1)
    assert summary["steps"] == ref["steps"] and summary["L_final"] == ref["L_final"]  # watching changed nothing
    assert watch.stop() == 0
    # after the run, the same command: the record replayed, finished
    again = watch_process(command[2:])
    page = browser.new_page()
    page.goto(again.url)
    page.wait_for_function(f"() => document.getElementById('cost-chart').dataset.points === '{steps}'")
    assert page.get_attribute("#run-status", "data-finished") == "true"
    assert page.inner_text("#sources") == "record" and set(_statuses(page).values()) == {"done"}
    assert page.locator("#network line.tunable").count() == 5


@pytest.mark.slow
def test_a_run_id_nobody_serves_is_said_within_seconds(clnet_router, browser, watch_process):
    watch = watch_process(["nobody-here", "--connect", clnet_router])
    page = browser.new_page()
    page.goto(watch.url)
    page.wait_for_function("() => document.getElementById('run-status').textContent.startsWith('no one serves')",
                           timeout=15000)
    assert page.get_attribute("#run-status", "data-failed") == "true"
    assert watch.stop() == 0


@pytest.mark.slow
def test_train_watch_serves_the_run_and_stays_up_after_it_until_interrupted(tmp_path):
    out, err_path = tmp_path / "run", tmp_path / "train.err"
    with open(err_path, "w") as err:
        train = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "train", "symmetry-sim", "--transport",
                                  "zenoh", "--out", str(out), "--steps", "5", "--watch", "--json"],
                                 stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline, url, view = time.monotonic() + 120, None, None
        while time.monotonic() < deadline:
            text = err_path.read_text(errors="replace")
            found = [ln.split()[-1] for ln in text.splitlines() if ln.startswith("clnet: the watch: http")]
            if found and "its watch stays up until Ctrl-C" in text:
                url = found[0]
                with urllib.request.urlopen(url + "view.json", timeout=10) as r:
                    view = json.loads(r.read())
                if view["finished"]:
                    break
            assert train.poll() is None, text
            time.sleep(0.1)
        assert view is not None and view["finished"], err_path.read_text()
        assert view["summary"]["halted"] == "step-limit" and view["steps_total"] == 5
        assert set(a["status"] for a in view["agents"]) == {"done"} and "record" in view["sources"]
        os.kill(train.pid, 2)  # Ctrl-C: the watch stops, the exit status is the run's
        assert train.wait(timeout=30) == 0
    finally:
        if train.poll() is None:
            os.kill(train.pid, 9)
            train.wait()
    with pytest.raises(OSError):
        urllib.request.urlopen(url + "view.json", timeout=5)
