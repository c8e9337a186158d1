"""Nothing of a bus run is left behind, and it never falls back to TCP (issue 22 item 4).

Whole runs (`clnet train ... --transport zenoh`) in a temp dir of the test's own (TMPDIR):
SIGKILL of the launcher, SIGTERM and SIGINT, a whole-run kill swept by the resume, a temp
dir path of 150 characters; the router stopped by SIGTERM 20 times. What remains is found
by a scan of /proc for the processes the launcher started (each carries its pid in
CLNET_PARENT_PID), independent of the run's own bookkeeping. Every process a test starts
is stopped by its pid.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

import pytest

from edge_agent.bus.lifeline import PARENT_ENV
from supervisor.runtime import launcher, rundir
from supervisor.runtime.router import READY_PREFIX

PY = sys.executable
SETTLE_S = 20.0  # longest wait for a run's processes to end; a pass takes about 3 s


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"  # a zombie has ended (its reaper may be slow)


def started_by(parent: int) -> list[int]:
    """Live processes whose environment names ``parent`` as the launcher (psutil-free)."""
    mark = f"{PARENT_ENV}={parent}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            env = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if mark in env and _alive(int(entry.name)):
            found.append(int(entry.name))
    return found


def reapers_of(work_dir: Path) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0") if entry.name.isdigit() else []
        except OSError:
            continue
        if b"supervisor.runtime.reaper" in argv and str(work_dir).encode() in argv and _alive(int(entry.name)):
            found.append(int(entry.name))
    return found


def _until(condition, what: str) -> None:
    deadline = time.monotonic() + SETTLE_S
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


def _sigint_as_on_a_terminal() -> None:
    """SIGINT acted on, even when the suite runs as a background job (which ignores it)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Launch:
    """`clnet train` as a process of its own session, its stderr in a file (no pipe to fill)."""

    def __init__(self, tmp: Path, *argv: str, env: Optional[dict] = None):
        self.tmp = tmp
        self.err = tmp / f"launch-{len(list(tmp.glob('launch-*')))}.err"
        env = {**os.environ, "TMPDIR": str(tmp), **(env or {})}
        with self.err.open("wb") as err:
            self.proc = subprocess.Popen([PY, "-m", "supervisor.cli", "train", *argv], stdout=subprocess.DEVNULL,
                                         stderr=err, stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                                         preexec_fn=_sigint_as_on_a_terminal)

    def stderr(self) -> str:
        return self.err.read_text(errors="replace")

    def wait_started(self) -> str:
        """The launcher's 'clnet: run ...' line (every component started)."""
        def line() -> Optional[str]:
            return next((x for x in self.stderr().splitlines() if x.startswith("clnet: run ") and "router" in x), None)
        _until(lambda: line() is not None or self.proc.poll() is not None, "the run did not start")
        assert line() is not None, self.stderr()[-2000:]
        return line()

    def work_dirs(self) -> list[Path]:
        return sorted(self.tmp.glob("clnet-*"))

    def owner(self) -> dict:
        (work,) = self.tmp.glob("clnet-train-*")  # the run's; a short socket dir may be beside it
        return rundir.read_owner(work)

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()


@pytest.fixture
def launches(tmp_path):
    made: list[Launch] = []

    def make(*argv: str, env: Optional[dict] = None) -> Launch:
        made.append(Launch(tmp_path, *argv, env=env))
        return made[-1]

    yield make
    for item in made:
        children = [pid for d in item.work_dirs() for pid, _ in rundir.children(rundir.read_owner(d) or {}).values()]
        item.stop()
        for pid in started_by(item.proc.pid) + children:
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def _socket(line: str) -> Path:
    endpoint = line.split("router ", 1)[1].split(",", 1)[0]
    assert endpoint.startswith("unixsock-stream/"), line
    return Path(endpoint[len("unixsock-stream/"):])


# runs until stopped: a slow rate, no quantum (so no updates-zero halt) and no error low enough
SLOW = ["--error-threshold", "1e-300", "--alpha", "0.0005", "--no-quantize"]
LONG = ["symmetry-sim", "--transport", "zenoh", "--steps", "100000", *SLOW, "--no-record"]


def _assert_nothing_left(launch: Launch, socket: Path, work: list[Path]) -> None:
    _until(lambda: not started_by(launch.proc.pid), "a process of the run outlived it")
    _until(lambda: not any(reapers_of(w) for w in work), "the reaper outlived its run")
    _until(lambda: not launch.work_dirs(), "the run's directory was left")
    assert not socket.exists() and not Path(f"{socket}.lock").exists()


def test_sigkill_of_the_launcher_leaves_no_process_no_directory_no_socket(launches):
    launch = launches(*LONG)
    socket = _socket(launch.wait_started())
    work = launch.work_dirs()
    names = set(launch.owner()["children"])
    assert {"router", "physics", "supervisor"} <= names and len(names) == 3 + 5  # symmetry: 5 agents
    assert len(started_by(launch.proc.pid)) == len(names)
    _until(socket.exists, "the router never listened")  # started without waiting: the others retry
    os.kill(launch.proc.pid, signal.SIGKILL)
    launch.proc.wait()
    _assert_nothing_left(launch, socket, work)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_and_sigint_of_the_launcher_end_the_run_and_remove_it(launches, sig):
    launch = launches(*LONG)
    socket = _socket(launch.wait_started())
    work = launch.work_dirs()
    os.kill(launch.proc.pid, sig)
    assert launch.proc.wait(timeout=120) == 130
    assert not started_by(launch.proc.pid) and not launch.work_dirs() and not socket.exists()
    _until(lambda: not any(reapers_of(w) for w in work), "the reaper outlived its run")


def test_a_whole_run_kill_is_swept_by_its_resume(launches, tmp_path):
    out = tmp_path / "record"
    first = launches("symmetry-sim", "--transport", "zenoh", "--steps", "60", *SLOW, "--out", str(out))  # ~3 s of steps
    first.wait_started()
    (work,) = first.tmp.glob("clnet-train-*")
    _until(lambda: (out / "steps.jsonl").exists() and (out / "steps.jsonl").read_text().strip(),
           "no step recorded")
    kids = rundir.children(first.owner())
    os.kill(kids["supervisor"][0], signal.SIGSTOP)  # the run cannot finish while the rest is killed
    everything = [first.proc.pid, *reapers_of(work), *(pid for pid, _ in kids.values())]
    for pid in everything:
        os.kill(pid, signal.SIGKILL)
    first.proc.wait()
    _until(lambda: not any(_alive(p) for p in everything), "a killed process is still there")
    assert work.exists() and (work / "security" / "users.txt").exists()  # what a whole-run kill leaves

    again = launches("--resume", str(out))
    assert again.proc.wait(timeout=300) == 0, again.stderr()[-2000:]
    assert "of killed runs: " in again.stderr() and work.name in again.stderr()
    assert not work.exists() and not again.work_dirs()
    assert json.loads((out / "summary.json").read_text())["halted"] == "step-limit"
    assert len([row for row in (out / "steps.jsonl").read_text().splitlines() if row.strip()]) == 60


def test_a_temp_dir_of_150_characters_still_runs_on_a_unix_socket(launches, tmp_path):
    long_dir = tmp_path / ("d" * (150 - len(str(tmp_path)) - 1))
    long_dir.mkdir()
    assert len(str(long_dir)) == 150
    launch = launches("symmetry-sim", "--transport", "zenoh", "--steps", "3", "--no-record",
                      env={"TMPDIR": str(long_dir)})
    line = launch.wait_started()
    socket = _socket(line)
    assert len(os.fsencode(str(socket))) <= rundir.SUN_PATH_MAX and socket.parent.name.startswith("clnet-sock-")
    assert socket.parent.stat().st_mode & 0o077 == 0  # private: mode 0700
    assert launch.proc.wait(timeout=120) == 0
    assert not socket.parent.exists() and not list(long_dir.iterdir())


def test_no_socket_path_is_a_loud_failure_never_tcp(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(rundir, "short_bases", lambda: [])
    monkeypatch.setattr(launcher.tempfile, "tempdir", str(tmp_path / ("d" * 120)))
    (tmp_path / ("d" * 120)).mkdir()
    parser_args = launcher.argparse.Namespace(scene="symmetry-sim", steps=3, out=None)
    assert launcher.run_training(parser_args) == 1
    err = capsys.readouterr().err
    assert "no Unix socket path of at most 107 bytes" in err and "never falls back to TCP" in err
    assert "tcp/" not in err and not list((tmp_path / ("d" * 120)).iterdir())


def test_sigterm_of_the_router_leaves_no_socket_20_times(tmp_path):
    socket = tmp_path / "r.sock"
    for attempt in range(20):
        proc = subprocess.Popen([PY, "-m", "supervisor.runtime.router", "--listen", f"unixsock-stream/{socket}"],
                                stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            line = proc.stdout.readline().decode()
            assert line.startswith(READY_PREFIX) and str(socket) in line and socket.exists(), (attempt, line)
            os.kill(proc.pid, signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
            proc.stdout.close()
        assert not socket.exists() and not Path(f"{socket}.lock").exists(), attempt


# --- the sweep's rules, in process --------------------------------------------------------------

def _dead_pid() -> int:
    proc = subprocess.Popen([PY, "-c", "pass"])
    proc.wait()
    return proc.pid


def _fake_run(base: Path, name: str, owner: list, children: Optional[dict] = None,
              boot: Optional[str] = None) -> Path:
    directory = base / f"clnet-{name}-x"
    directory.mkdir()
    record = {"owner": owner, "boot": boot or rundir.boot_id(), "own": True, "children": children or {}, "also": []}
    (directory / rundir.OWNER_FILE).write_text(json.dumps(record))
    return directory


def test_the_sweep_removes_only_dead_owners_directories_and_stops_their_children(tmp_path):
    live = _fake_run(tmp_path, "live", [os.getpid(), rundir.process_start(os.getpid())])
    recycled = _fake_run(tmp_path, "recycled", [os.getpid(), 1])  # this pid, another start: a dead owner
    foreign = tmp_path / "clnet-foreign-x"
    foreign.mkdir()  # no owner file: not a run of this launcher, never touched
    orphan = subprocess.Popen([PY, "-c", "import time; time.sleep(600)"], start_new_session=True)
    bystander = subprocess.Popen([PY, "-c", "import time; time.sleep(600)"], start_new_session=True)
    try:
        dead = _fake_run(tmp_path, "dead", [_dead_pid(), None],
                         {"agent-0": [orphan.pid, rundir.process_start(orphan.pid)]})
        # a record of another boot: its owner and children are dead, whatever runs under their pids now
        other_boot = _fake_run(tmp_path, "rebooted", [os.getpid(), rundir.process_start(os.getpid())],
                               {"router": [bystander.pid, rundir.process_start(bystander.pid)]}, boot="another")
        assert sorted(rundir.sweep([tmp_path])) == sorted([recycled, dead, other_boot])
        assert orphan.wait(timeout=30) == -signal.SIGKILL
        assert bystander.poll() is None
    finally:
        for proc in (orphan, bystander):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert live.exists() and foreign.exists() and not dead.exists() and not recycled.exists()


def test_a_failed_runs_logs_go_to_its_record_and_its_directory_goes(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(launcher.tempfile, "tempdir", str(tmp_path))
    stack = launcher.Stack("failed")
    (stack.log_dir / "physics.log").write_text("the physics server's last words\n")
    out = tmp_path / "record"
    launcher._keep_logs(stack, str(out))
    stack.close()
    stack.remove()
    assert (out / "logs" / "physics.log").read_text() == "the physics server's last words\n"
    assert f"logs of every component: {out / 'logs'}" in capsys.readouterr().err
    assert not stack.work_dir.exists() and list(tmp_path.iterdir()) == [out]


# --- the lifeline alone: a child whose launcher exits --------------------------------------------

STUBBORN = ("import signal, sys, time\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a wrap-up that never ends\n"
            "from edge_agent.bus import lifeline\n"
            "print(lifeline.parent_death_signal(), flush=True)\n"
            "lifeline.watch_parent(grace_s=0.5)\n"
            "time.sleep(600)\n")


@pytest.mark.parametrize("kernel", [True, False], ids=["pdeathsig", "watch-only"])
def test_a_child_that_ignores_sigterm_still_ends_after_the_grace(tmp_path, kernel):
    """The launcher here is a middle process that starts the child and exits at once; the
    child ignores SIGTERM, so only the watch's hard exit can end it."""
    middle = ("import os, subprocess, sys\n"
              "from edge_agent.bus import lifeline\n"
              f"child = subprocess.Popen([sys.executable, '-c', {STUBBORN!r}], start_new_session=True,\n"
              f"    env={{**os.environ, lifeline.PARENT_ENV: str(os.getpid())}},\n"
              f"    preexec_fn=lifeline.die_with_parent if {kernel} else None, stdout=open({str(tmp_path / 'out')!r}, 'w'))\n"
              "print(child.pid, flush=True)\n"
              "while not open(" + repr(str(tmp_path / "out")) + ").read():\n"
              "    pass\n")
    proc = subprocess.run([PY, "-c", middle], capture_output=True, text=True, timeout=60, check=True)
    child = int(proc.stdout.strip())
    try:
        _until(lambda: not _alive(child), "the orphaned child kept running")
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)
    assert (tmp_path / "out").read_text().strip() == (str(int(signal.SIGTERM)) if kernel else "0")


# --- a Ctrl-C / SIGTERM of the launcher: every component at once, none waited on unbounded -----

SUPERVISOR_CHILD = ("import os, signal, sys, time\n"
                    "def stop(*_):\n"
                    "    while os.path.exists(sys.argv[1]):  # wraps up until the stuck agent is gone\n"
                    "        time.sleep(0.05)\n"
                    "    sys.exit(130)\n"
                    "signal.signal(signal.SIGTERM, stop)\n"
                    "print('up', flush=True)\n"
                    "time.sleep(600)\n")
STUCK_CHILD = ("import signal, sys, time\n"
               "signal.signal(signal.SIGTERM, lambda *_: open(sys.argv[1], 'w').write('term'))  # and goes on\n"
               "print('up', flush=True)\n"
               "time.sleep(600)\n")


def test_an_interrupt_signals_every_component_at_once_and_kills_the_stuck_after_their_grace(tmp_path):
    """The supervisor's wrap-up here can only end once the stuck agent is dead: so the agent
    must be SIGTERMed with it and SIGKILLed after its own grace, not after the supervisor's
    (which would then be killed too). The router is left for ``close``."""
    stack = launcher.Stack("interrupt", tmp_path / "run", lifeline=False)
    mark, term = tmp_path / "agent-alive", tmp_path / "agent-term"
    mark.write_text("")
    try:
        procs = {"supervisor": stack._spawn("supervisor", ["-c", SUPERVISOR_CHILD, str(mark)], stdout=subprocess.PIPE),
                 "agent-0": stack._spawn("agent-0", ["-c", STUCK_CHILD, str(term)], stdout=subprocess.PIPE),
                 "router": stack._spawn("router", ["-c", "import time; print('up', flush=True); time.sleep(600)"],
                                        stdout=subprocess.PIPE)}
        for proc in procs.values():
            assert proc.stdout.readline() == b"up\n"  # its handler is in place

        def watch_agent() -> None:  # what the supervisor waits for: the agent's end
            procs["agent-0"].wait()
            mark.unlink()
        import threading
        watcher = threading.Thread(target=watch_agent, daemon=True)
        watcher.start()
        stack.interrupt(wrap_up_s=120.0)
        watcher.join(30)
        assert term.read_text() == "term" and procs["agent-0"].returncode == -signal.SIGKILL
        assert procs["supervisor"].returncode == 130  # ended its wrap-up: not killed
        assert procs["router"].poll() is None  # the medium of the last words stays until close
        stack.close()
        assert procs["router"].returncode is not None
    finally:
        for proc in stack.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        stack.remove()
