"""Zenoh's own user/password authentication and access control, set up by hand with the
files `clnet security init` writes (docs/SECURITY.md).

Components started with their own configuration files train to the in-process L; a client
with wrong or no credentials gets no session (an agent exits non-zero: it can neither join
the roster nor put a Configure); an agent started with another edge's credentials serves
nothing (the router drops its declarations), so the roster stays incomplete; the same set
with --tls trains over TLS.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest
import zenoh

from supervisor.cli import main as clnet
from supervisor.pytest_plugin import inproc_summary
from supervisor.runtime.launcher import Stack

EDGES = ["0", "1", "2", "3", "4"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def security_init(tmp_path, run: str, *extra: str, scheme: str = "tcp"):
    directory = tmp_path / "security"
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    assert clnet(["security", "init", str(directory), "--scene", "symmetry-sim", "--seed", "1", "--run", run,
                  "--listen", endpoint, *extra]) == 0
    return directory, endpoint


def start_by_hand(stack: Stack, sec, skip=()):
    """Router, physics server and one agent per edge, each with its own file."""
    stack.start_router(config=str(sec / "router.json5"))
    stack.start_physics("symmetry-sim", seed=1, config=str(sec / "physics.json5"))
    for edge in EDGES:
        if edge not in skip:
            stack.start_agent([edge], config=str(sec / f"agent-{edge}.json5"))


def train(stack: Stack, sec, steps: int = 4, extra=()):
    sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--steps", str(steps), "--json", *extra],
                                 config=str(sec / "supervisor.json5"), stdout=subprocess.PIPE)
    out, _ = sup.communicate(timeout=120)
    return sup.returncode, out.decode()


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_components_with_their_own_files_train_to_the_in_process_L(tmp_path, tls):
    sec, endpoint = security_init(tmp_path, f"auth-{'tls' if tls else 'tcp'}", *(["--tls"] if tls else []),
                                  scheme="tls" if tls else "tcp")
    with Stack(f"auth-{'tls' if tls else 'tcp'}", tmp_path / "stack") as stack:
        start_by_hand(stack, sec)
        code, out = train(stack, sec)
        assert code == 0, stack.log("supervisor")
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["steps"] == 4
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=1, steps=4)["L_final"],
                               rtol=0, atol=1e-12)


def test_wrong_or_no_credentials_get_no_session_and_no_agent(tmp_path):
    sec, endpoint = security_init(tmp_path, "auth")
    good = json.loads((sec / "agent-0.json5").read_text())
    with Stack("auth", tmp_path / "stack") as stack:
        stack.start_router(config=str(sec / "router.json5"))
        for name, auth in (("bad", {"user": "agent-0", "password": "wrong-password"}), ("anonymous", None)):
            conf = dict(good, transport={"auth": {"usrpwd": auth}} if auth else {})
            conf["connect"] = dict(good["connect"], timeout_ms=0)
            path = tmp_path / f"{name}.json5"
            path.write_text(json.dumps(conf))
            with pytest.raises(zenoh.ZError):
                zenoh.open(zenoh.Config.from_file(str(path)))  # so no put of a Configure is possible either
        intruder = subprocess.run([sys.executable, "-m", "edge_agent", "--edge", "0", "--run", "auth",
                                   "--config", str(tmp_path / "bad.json5"), "--state-dir", str(tmp_path / "intruder")],
                                  capture_output=True, text=True, timeout=60)
        assert intruder.returncode != 0 and "Unable to connect" in intruder.stderr


def test_another_edges_credentials_serve_nothing(tmp_path):
    """Edge 4's agent started with agent-3's user: the router drops its subscriptions,
    queryable and token, so the supervisor never sees edge 4 and names it."""
    sec, endpoint = security_init(tmp_path, "auth")
    with Stack("auth", tmp_path / "stack") as stack:
        start_by_hand(stack, sec, skip={"4"})
        stack.start_agent(["4"], config=str(sec / "agent-3.json5"), name="impostor-4")
        code, out = train(stack, sec, extra=["--start-timeout", "4"])
        assert code == 1
        assert "no agents of edge(s) 4" in stack.log("supervisor")
        assert stack.procs["impostor-4"].poll() is None  # it runs, unheard
